"""Inputs that used to give a silently wrong model (or a NaN, or an unrelated error) now give one
clear error: broken URDFs, broken actuator YAMLs, unphysical ``RobotModel`` parameters and a
mass matrix that is not positive definite.

One table, ``CASES``: each case builds the bad input (files under ``tmp_path``), names the
exception it must raise and the fragments its message must contain: the file, the element (link,
joint), the key and the value, as they apply. Every message must be a single line.
"""

from __future__ import annotations

import math
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
import torch

from fnn_torch import dynamics as D
from fnn_torch import load_robot
from fnn_torch.model.actuators import ServoLoop

sys.path.insert(0, str(Path(__file__).parent))
from urdf_gen import random_chain_urdf, write_urdf  # noqa: E402

F64 = torch.float64
EYE = torch.eye(3, dtype=torch.bool)
LinAlgError = torch.linalg.LinAlgError


# ---------------------------------------------------------------------------------------------
# Small URDFs
# ---------------------------------------------------------------------------------------------
def _link(name, mass="1.0", xyz="0 0 0.1", rpy="0 0 0", ixx="0.01", iyz="0", izz="0.01"):
    return (f'<link name="{name}"><inertial><origin xyz="{xyz}" rpy="{rpy}"/><mass value="{mass}"/>'
            f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="0.01" iyz="{iyz}" izz="{izz}"/></inertial></link>')


def _joint(name, parent, child, xyz="0 0 0.2", rpy="0 0 0", axis="0 1 0", lower="-1"):
    return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>'
            f'<limit lower="{lower}" upper="1" effort="1" velocity="1"/></joint>')


def _urdf(*parts):
    return '<?xml version="1.0"?><robot name="arm"><link name="base"/>' + "".join(parts) + "</robot>"


def _two_link(link_b=None, joint_2=None):
    return _urdf(_link("a"), link_b or _link("b"), _joint("j1", "base", "a"), joint_2 or _joint("j2", "a", "b"))


def _write(tmp_path: Path, urdf: str, yaml_text: str | None = None, stem: str = "arm") -> Path:
    path = tmp_path / f"{stem}.urdf"
    path.write_text(urdf)
    if yaml_text is not None:
        path.with_suffix(".yaml").write_text(yaml_text)
    return path


def _load(urdf: str, yaml_text: str | None = None):
    """A case body: write ``arm.urdf`` (and ``arm.yaml``) under tmp_path; the call loads it."""
    def body(tmp):
        path = _write(tmp, urdf, yaml_text)
        return lambda: load_robot(path)
    return body


def _bad_urdf(**kwargs):
    """load_robot on a two-link URDF with one link or joint replaced."""
    return _load(_two_link(**kwargs))


def _bad_yaml(text: str):
    """load_robot on a good two-link URDF with the actuator YAML ``text`` beside it."""
    return _load(_two_link(), text)


def _generated_chain_with_nan_origin(tmp):
    """A chain from tests/urdf_gen.py whose third joint's origin has a nan."""
    root = ET.fromstring(random_chain_urdf(3, 5))
    joint = root.findall("joint")[2]
    joint.find("origin").set("xyz", "0.1 nan 0.0")
    path = write_urdf(tmp, ET.tostring(root, encoding="unicode"), name="generated")
    return lambda: load_robot(path), [path.name, f"joint {joint.get('name')!r}", "origin xyz", "nan"]


# ---------------------------------------------------------------------------------------------
# The RobotModel API and the dynamics
# ---------------------------------------------------------------------------------------------
def _two_link_model():
    return load_robot("two_link")


def _with(**changes):
    """A case body: two_link.replace(**changes), changes computed from the model."""
    return lambda tmp: (lambda: _two_link_model().replace(**{k: f(_two_link_model()) for k, f in changes.items()}))


def _singular(method: str):
    """forward_dynamics on a two-link arm whose second body has no mass, inertia or armature."""
    def body(tmp):
        r = _two_link_model()
        r = r.replace(mass=torch.tensor([1.0, 0.0], dtype=F64), inertia=torch.zeros_like(r.inertia))
        q = torch.full((4, 2), 0.3, dtype=F64)
        return lambda: D.forward_dynamics(r, q, q, q, method=method)
    return body


def _tensor(*values):
    return torch.tensor(values, dtype=F64)


@dataclass
class Case:
    id: str
    body: Callable  # tmp_path -> the call that must raise, or (that call, more fragments known only then)
    exc: type
    fragments: tuple[str, ...]  # must all appear in the message


NAN, INF = "nan", "inf"
CASES = [
    # URDF: numbers the parser accepts
    Case("urdf_joint_origin_xyz_nan", _bad_urdf(joint_2=_joint("j2", "a", "b", xyz="0 nan 0.2")), ValueError,
         ("arm.urdf", "joint 'j2'", "origin xyz", "nan")),
    Case("urdf_joint_origin_rpy_inf", _bad_urdf(joint_2=_joint("j2", "a", "b", rpy="0 inf 0")), ValueError,
         ("arm.urdf", "joint 'j2'", "origin rpy", "inf")),
    Case("urdf_joint_axis_nan", _bad_urdf(joint_2=_joint("j2", "a", "b", axis="nan 1 0")), ValueError,
         ("arm.urdf", "joint 'j2'", "axis", "nan")),
    Case("urdf_joint_limit_lower_above_upper", _bad_urdf(joint_2=_joint("j2", "a", "b", lower="2")), ValueError,
         ("arm.urdf", "joint 'j2'", "lower = 2 is above upper = 1", "lower <= upper")),
    Case("urdf_joint_limit_nan", _bad_urdf(joint_2=_joint("j2", "a", "b", lower="nan")), ValueError,
         ("arm.urdf", "joint 'j2'", "limit lower", "nan")),
    Case("urdf_inertial_origin_xyz_inf", _bad_urdf(link_b=_link("b", xyz="0 -inf 0")), ValueError,
         ("arm.urdf", "link 'b'", "inertial origin xyz", "-inf")),
    Case("urdf_inertial_origin_rpy_nan", _bad_urdf(link_b=_link("b", rpy="nan 0 0")), ValueError,
         ("arm.urdf", "link 'b'", "inertial origin rpy", "nan")),
    Case("urdf_inertia_ixx_nan", _bad_urdf(link_b=_link("b", ixx=NAN)), ValueError,
         ("arm.urdf", "link 'b'", "inertia ixx", "nan")),
    Case("urdf_inertia_iyz_inf", _bad_urdf(link_b=_link("b", iyz=INF)), ValueError,
         ("arm.urdf", "link 'b'", "inertia iyz", "inf")),
    Case("urdf_mass_nan", _bad_urdf(link_b=_link("b", mass=NAN)), ValueError, ("arm.urdf", "link 'b'", "mass nan")),
    Case("urdf_mass_inf", _bad_urdf(link_b=_link("b", mass=INF)), ValueError, ("arm.urdf", "link 'b'", "mass inf")),
    Case("urdf_mass_negative", _bad_urdf(link_b=_link("b", mass="-2")), ValueError,
         ("arm.urdf", "link 'b'", "mass -2.0")),
    Case("urdf_inertia_indefinite", _bad_urdf(link_b=_link("b", izz="-0.5")), ValueError,
         ("arm.urdf", "link 'b'", "not positive (semi-)definite")),
    Case("urdf_generated_chain_nan_origin", _generated_chain_with_nan_origin, ValueError, ()),
    # URDF: names
    Case("urdf_duplicate_link", _load(_urdf(_link("a"), _link("a", mass="3"), _joint("j1", "base", "a"))),
         ValueError, ("arm.urdf", "duplicate link name 'a'")),
    Case("urdf_duplicate_joint",
         _load(_urdf(_link("a"), _link("b"), _joint("j1", "base", "a"), _joint("j1", "a", "b"))),
         ValueError, ("arm.urdf", "duplicate joint name 'j1'")),
    # actuator YAML
    Case("yaml_motor_constant_zero", _bad_yaml("joints:\n  j2:\n    motor_constant: 0\n"), ValueError,
         ("arm.yaml", "joint 'j2'", "motor_constant = 0.0", "must be > 0")),
    Case("yaml_motor_constant_negative", _bad_yaml("joints:\n  j1:\n    motor_constant: -3\n"), ValueError,
         ("arm.yaml", "joint 'j1'", "motor_constant = -3.0", "must be > 0")),
    Case("yaml_gear_ratio_zero", _bad_yaml("joints:\n  j1:\n    gear_ratio: 0\n"), ValueError,
         ("arm.yaml", "joint 'j1'", "gear_ratio = 0.0", "nonzero")),
    Case("yaml_rotor_inertia_nan", _bad_yaml("joints:\n  j2:\n    rotor_inertia: .nan\n"), ValueError,
         ("arm.yaml", "joint 'j2'", "rotor_inertia = nan")),
    Case("yaml_viscous_inf", _bad_yaml("joints:\n  j1:\n    viscous: .inf\n"), ValueError,
         ("arm.yaml", "joint 'j1'", "viscous = inf", "finite")),
    Case("yaml_torque_limit_zero", _bad_yaml("joints:\n  j1:\n    torque_limit: 0\n"), ValueError,
         ("arm.yaml", "joint 'j1'", "torque_limit = 0.0", "> 0")),
    Case("yaml_unknown_key", _bad_yaml("joints:\n  j2:\n    gear: 2\n"), ValueError,
         ("arm.yaml", "joint 'j2'", "unknown key 'gear'")),
    Case("yaml_string_value", _bad_yaml("joints:\n  j1:\n    coulomb: strong\n"), ValueError,
         ("arm.yaml", "joint 'j1'", "coulomb = 'strong'", "must be a number")),
    Case("yaml_bool_value", _bad_yaml("joints:\n  j1:\n    gear_ratio: yes\n"), ValueError,
         ("arm.yaml", "joint 'j1'", "gear_ratio = True", "must be a number")),
    Case("yaml_empty_value", _bad_yaml("joints:\n  j1:\n    static:\n"), ValueError,
         ("arm.yaml", "joint 'j1'", "static = None", "must be a number")),
    Case("yaml_joint_entry_not_mapping", _bad_yaml("joints:\n  j1: [1, 2]\n"), ValueError,
         ("arm.yaml", "joint 'j1'", "[1, 2]")),
    Case("yaml_joints_not_mapping", _bad_yaml("joints: [j1, j2]\n"), ValueError, ("arm.yaml", "joints", "list")),
    Case("yaml_tool_link_not_string", _bad_yaml("tool_link: 7\n"), ValueError, ("arm.yaml", "tool_link = 7")),
    Case("yaml_syntax_error", _bad_yaml("joints: {j1: [\n"), ValueError, ("arm.yaml", "not valid YAML", "line 2")),
    # RobotModel.replace / with_payload / lock_joints
    Case("replace_mass_int", _with(mass=lambda r: -5), ValueError, ("mass", "-5", "torch.Tensor")),
    Case("replace_mass_negative", _with(mass=lambda r: _tensor(1.0, -5.0)), ValueError,
         ("mass", "-5", ">= 0", "joint2")),
    Case("replace_mass_nan", _with(mass=lambda r: _tensor(math.nan, 1.0)), ValueError, ("mass", "nan", "joint1")),
    Case("replace_inertia_negative", _with(inertia=lambda r: -r.inertia), ValueError,
         ("inertia", "positive semi-definite", "-0.0208", "joint1")),
    Case("replace_inertia_nan", _with(inertia=lambda r: torch.where(EYE, math.nan, r.inertia)), ValueError,
         ("inertia", "finite", "nan", "joint1")),
    Case("replace_inertia_asymmetric", _with(inertia=lambda r: r.inertia + 1e-3 * torch.triu(~EYE, 1)), ValueError,
         ("inertia", "symmetric", "0.001")),
    Case("replace_com_inf", _with(com=lambda r: torch.where(r.com == 0, math.inf, r.com)), ValueError,
         ("com", "inf", "finite")),
    Case("replace_armature_negative", _with(armature=lambda r: _tensor(0.0, -0.1)), ValueError,
         ("armature", "-0.1", "joint2")),
    Case("replace_mass_float32", _with(mass=lambda r: r.mass.float()), ValueError, ("mass", "torch.float32")),
    Case("replace_mass_wrong_shape", _with(mass=lambda r: _tensor(1.0, 1.0, 1.0)), ValueError, ("mass", "(3,)")),
    Case("payload_nan", lambda tmp: (lambda: _two_link_model().with_payload(math.nan)), ValueError,
         ("payload mass", "nan")),
    Case("payload_negative", lambda tmp: (lambda: _two_link_model().with_payload(-0.5)), ValueError,
         ("payload mass", "-0.5", ">= 0")),
    Case("payload_batch_inf", lambda tmp: (lambda: _two_link_model().with_payload(_tensor(1.0, math.inf))),
         ValueError, ("payload mass", "inf", "index [1]")),
    Case("payload_offset_nan", lambda tmp: (lambda: _two_link_model().with_payload(1.0, offset=(0.0, math.nan, 0.0))),
         ValueError, ("payload offset", "nan")),
    Case("lock_joint_nan", lambda tmp: (lambda: _two_link_model().lock_joints({"joint2": math.nan})), ValueError,
         ("joint 'joint2'", "nan")),
    Case("servo_gain_nan", lambda tmp: (lambda: ServoLoop(kp=math.nan)), ValueError, ("servo kp", "nan")),
    # forward dynamics of a mass matrix that is not positive definite
    Case("aba_singular_mass_matrix", _singular("aba"), LinAlgError,
         ("'aba'", "two_link", "not positive definite", "joint 'joint2'", "D = ", "batch index (0,)")),
    Case("crba_singular_mass_matrix", _singular("crba"), LinAlgError,
         ("'crba'", "two_link", "not positive definite", "joint 'joint2'", "batch index (0,)")),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_raises_one_clear_error(case: Case, tmp_path):
    built = case.body(tmp_path)
    call, extra = built if isinstance(built, tuple) else (built, [])
    with pytest.raises(case.exc) as info:
        call()
    message = str(info.value)
    assert "\n" not in message, f"not a single line:\n{message}"
    for fragment in (*case.fragments, *extra):
        assert fragment in message, f"{fragment!r} not named in: {message}"


def test_enough_cases():
    assert len(CASES) >= 25 and len({c.id for c in CASES}) == len(CASES)


def test_duplicate_link_no_longer_doubles_the_mass(tmp_path):
    """The case that motivated the check: two <link name="a"> used to merge into one body of twice the mass."""
    good = load_robot(_write(tmp_path, _urdf(_link("a"), _joint("j1", "base", "a")), stem="good"))
    assert float(good.mass[0]) == 1.0
    with pytest.raises(ValueError, match="duplicate link name 'a'"):
        load_robot(_write(tmp_path, _urdf(_link("a"), _link("a"), _joint("j1", "base", "a")), stem="twice"))


@pytest.mark.parametrize("layout", ("6d", "component_first"))
def test_singular_aba_check_in_both_layouts_and_unchecked_path_is_nan(layout, monkeypatch):
    """The pivot check runs in both ABA layouts; with check=False the ABA raises nothing (no host
    sync on the hot path) and its q̈ is non-finite, which the rollout reports as a SimulationError."""
    start = 1 if layout == "component_first" else 10**12
    table = {device: dict.fromkeys(algorithms, start) for device, algorithms in D._COMPONENT_FIRST_FROM.items()}
    monkeypatch.setattr(D, "_COMPONENT_FIRST_FROM", table)
    call = _singular("aba")(None)
    with pytest.raises(LinAlgError, match=r"pivot D = .* at joint 'joint2' at batch index \(0,\)"):
        call()
    r = _two_link_model()
    r = r.replace(mass=torch.tensor([1.0, 0.0], dtype=F64), inertia=torch.zeros_like(r.inertia))
    q = torch.full((4, 2), 0.3, dtype=F64)
    assert not torch.isfinite(D.forward_dynamics(r, q, q, q, check=False)).all()
    # a massless body that still has armature (rotor inertia) is fine
    geared = r.replace(armature=_tensor(0.0, 0.01))
    assert torch.isfinite(D.forward_dynamics(geared, q, q, q)).all()
