"""Real robot descriptions load as shipped: bytes with an encoding declaration, ROS noise ignored
quietly, one-line errors naming file and element, a floating base loaded fixed, and one warning
when no actuator YAML is beside the URDF.

Every URDF that loads is compared with Pinocchio built from the very same file
(``urdf_gen.PinTwin``: ``pin.buildModelFromUrdf(path, mimic=True)``; rnea, crba, generalized
gravity, nonLinearEffects, and ``pin.aba`` for robots without mimic joints, else
``solve(crba, τ - nle)``). Pinocchio turns a floating joint into a free flyer (nq 7), so for the
floating-base case its model is built from the same URDF with that joint made fixed, which is
what our loader does (``urdf_gen.floating_to_fixed``).

Tolerance: absolute error <= 1e-9 and normalised error max|err| / max(1, max|ref|) <= 1e-12.
"""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import fnn_torch
from fnn_torch import dynamics as D
from fnn_torch.model.robot import _ACTUATOR_KEYS, ActuatorFileWarning, load_robot, robot_from_urdf

sys.path.insert(0, str(Path(__file__).parent))
from urdf_gen import (  # noqa: E402
    ErrorLog,
    PinTwin,
    floating_to_fixed,
    independent_joint_names,
    shipped_arm_urdf,
    write_urdf,
)

T = torch.tensor
ABS_TOL, REL_TOL = 1e-9, 1e-12


# worst errors per quantity, written to $FNN_SHIPPED_REPORT if set (for the README)
_LOG = ErrorLog("FNN_SHIPPED_REPORT", "max errors vs pinocchio (as shipped)", ABS_TOL, REL_TOL)
assert_close = _LOG.assert_close


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    _LOG.write()


# name: (seed, arm joints, gripper, floating base, encoding of the declaration and the bytes)
SHIPPED = {
    "arm6-utf8": (10, 6, False, False, "utf-8"),
    "arm7-gripper-utf8": (11, 7, True, False, "utf-8"),
    "arm14-gripper": (12, 14, True, False, "UTF-8"),
    "floating-arm6-gripper": (13, 6, True, True, "utf-8"),
    "arm6-latin1": (14, 6, False, False, "ISO-8859-1"),
    "arm6-no-encoding": (15, 6, True, False, None),
}


def _write_shipped(case: str, tmp_dir: Path, actuators: bool = True) -> tuple[Path, str]:
    seed, n_arm, gripper, floating, encoding = SHIPPED[case]
    text = shipped_arm_urdf(seed, n_arm, gripper=gripper, floating_base=floating, encoding=encoding)
    data = text.encode(encoding or "utf-8")
    spec = {j: {"gear_ratio": 10.0 + k, "rotor_inertia": 1e-4 * (k + 1)}
            for k, j in enumerate(independent_joint_names(data))} if actuators else None
    return write_urdf(tmp_dir, data, spec), text


@pytest.fixture(scope="module", params=tuple(SHIPPED))
def shipped(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(request.param)
    path, text = _write_shipped(request.param, tmp)
    floating = SHIPPED[request.param][3]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        robot = load_robot(path)
    assert [str(w.message) for w in caught if "floating" in str(w.message)] == (
        [f"URDF {path}: floating joint(s) ['world_to_base'] from the root link 'world' (a floating base) loaded "
         "as fixed to the world at their <origin>: the base does not move"] if floating else [])
    assert len(caught) == int(floating), [str(w.message) for w in caught]  # and nothing else
    pin_path = path
    if floating:
        pin_path = tmp / "fixed" / path.name
        pin_path.parent.mkdir()
        pin_path.write_text(floating_to_fixed(text), encoding="utf-8")
    return request.param, robot, PinTwin(robot, pin_path)


def test_shipped_urdf_vs_pinocchio(shipped):
    case, robot, p = shipped
    seed, n_arm, gripper, _, _ = SHIPPED[case]
    assert robot.dof == n_arm + 2 * gripper and (robot.mimic is not None) == gripper
    assert float(robot.armature.max()) > 0
    rng = np.random.default_rng([seed, 1])
    for _ in range(3):
        q, qd, qdd = p.random_state(rng)
        assert_close("shipped_rnea", D.inverse_dynamics(robot, T(q), T(qd), T(qdd)), p.rnea(q, qd, qdd))
        assert_close("shipped_crba", D.mass_matrix(robot, T(q)), p.crba(q))
        assert_close("shipped_gravity", D.gravity_torques(robot, T(q)), p.gravity(q))
        assert_close("shipped_bias", D.bias_torques(robot, T(q), T(qd)), p.nle(q, qd))
        tau = p.rnea(q, qd, qdd)
        for method in ("aba", "crba"):
            assert_close(f"shipped_fd_{method}", D.forward_dynamics(robot, T(q), T(qd), T(tau), method=method),
                         p.fd(q, qd, tau))


def test_loader_prints_nothing(tmp_path, capfd):
    """Meshes, materials (a texture without filename), transmissions (one without <type>), gazebo,
    sensors, comments: not a line on stdout or stderr, and no warning with the YAML beside."""
    for case in SHIPPED:
        if SHIPPED[case][3]:
            continue  # the floating base warns, by design
        path, _ = _write_shipped(case, tmp_path / case)
        capfd.readouterr()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            load_robot(path)
        out, err = capfd.readouterr()
        assert out == "" and err == "", (case, out[:500], err[:500])


def test_the_bundled_parser_alone_would_not_load_them(capfd):
    """Why the loader reduces the tree first (so the test above is not vacuous): the parser bundled
    with pytorch-kinematics aborts on a <texture> without filename and a <transmission> without
    <type>, and prints a line for every element it does not model."""
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    text = shipped_arm_urdf(10, 6, gripper=False).split("\n", 1)[1]  # lxml refuses a str with a declaration
    with pytest.raises(Exception, match="Required (attribute|element) not set in XML: (filename|type)"):
        URDF.from_xml_string(text)
    URDF.from_xml_string(_robot(_link("a"), _joint("j1", "base", "a"), '<sensor name="s"><parent link="a"/></sensor>')
                         .split("\n", 1)[1])
    assert 'Unknown tag "sensor"' in capfd.readouterr().err


def test_encodings_bytes_and_str_give_the_same_model(tmp_path):
    text = shipped_arm_urdf(20, 6, encoding="utf-8")
    ref = robot_from_urdf(text.encode("utf-8"))
    variants = {
        "str with declaration": text,
        "utf-8 with BOM": b"\xef\xbb\xbf" + text.encode("utf-8"),
        "latin-1": text.replace('encoding="utf-8"', 'encoding="ISO-8859-1"').encode("latin-1"),
        "utf-16": text.replace('encoding="utf-8"', 'encoding="UTF-16"').encode("utf-16"),
        "no declaration": text.split("\n", 1)[1],
    }
    for label, data in variants.items():
        assert robot_from_urdf(data).fingerprint() == ref.fingerprint(), label
    path = tmp_path / "arm.urdf"
    path.write_bytes(text.encode("utf-8"))
    with pytest.warns(ActuatorFileWarning):
        robot = load_robot(path)
    assert robot.fingerprint() == {**ref.fingerprint(), "name": "arm"}
    assert robot.name == "arm" and robot.urdf_name == "shipped_arm_20" == ref.name == ref.urdf_name


# ---------------------------------------------------------------------------------------------
# Errors: one line, naming the file and the element
# ---------------------------------------------------------------------------------------------
def _link(name):
    return (f'<link name="{name}"><inertial><mass value="1"/>'
            '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>')


def _joint(name, parent, child, jtype="revolute", extra="", origin='<origin xyz="0 0 0.2"/>'):
    return (f'<joint name="{name}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>{origin}'
            f'<axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>{extra}</joint>')


def _robot(*parts):
    return '<?xml version="1.0" encoding="utf-8"?>\n<robot name="bad"><link name="base"/>' + "".join(parts) + "</robot>"


A, B = _link("a"), _link("b")
BAD = {
    "not_well_formed": ("<robot name='x'><link name='a'></robot>", r"not well-formed XML: Opening and ending tag"),
    "empty_file": ("", r"not well-formed XML: Document is empty"),
    "not_a_robot": ("<sdf version='1.6'><model name='m'/></sdf>", r"the root element is <sdf>"),
    "no_link": ('<robot name="x"/>', r"URDF has no <link>"),
    "jointless": ('<?xml version="1.0" encoding="utf-8"?><robot name="x"><link name="only"/></robot>',
                  r"URDF has no moving joint"),
    "only_fixed": (_robot(A, _joint("jf", "base", "a", "fixed")), r"URDF has no moving joint"),
    "only_floating": (_robot(A, _joint("jfl", "base", "a", "floating")), r"URDF has no moving joint"),
    "two_roots": (_robot(A, _link("island"), _joint("j1", "base", "a")), r"single root link; root links found: "
                                                                          r"\['base', 'island'\]"),
    "loop": (_robot(A, B, _joint("j1", "base", "a"), _joint("j2", "a", "b"), _joint("j3", "b", "a")),
             r"joint 'j3' is not part of a serial/tree chain: link 'a' already has parent joint 'j1'"),
    "floating_inside": (_robot(A, B, _joint("j1", "base", "a"), _joint("jfl", "a", "b", "floating")),
                        r"joint 'jfl' has unsupported type 'floating'.*accepted only from the root link 'base'"),
    "planar": (_robot(A, _joint("jp", "base", "a", "planar")), r"joint 'jp' has unsupported type 'planar'"),
    "spherical": (_robot(A, _joint("js", "base", "a", "spherical")),
                  r"/robot\[@name='bad'\]/joint\[@name='js'\]: Invalid joint type: spherical"),
    "bad_number": (_robot(A, _joint("j1", "base", "a", origin='<origin xyz="0 0 abc"/>')),
                   r"joint\[@name='j1'\]/origin\[@xyz\]: could not convert string to float: 'abc'"),
    "short_vector": (_robot(A, _joint("j1", "base", "a", origin='<origin xyz="0 0"/>')),
                     r"joint\[@name='j1'\]/origin\[@xyz\]: Invalid vector length"),
    "no_parent": (_robot(A, '<joint name="j1" type="revolute"><child link="a"/></joint>'),
                  r"joint\[@name='j1'\]: Required element not set in XML: parent"),
    "parent_without_link": (_robot(A, '<joint name="j1" type="revolute"><parent/><child link="a"/></joint>'),
                            r"joint 'j1' <parent> has no link= attribute"),
    "joint_without_name": (_robot(A, '<joint type="revolute"><parent link="base"/><child link="a"/></joint>'),
                           r"/robot\[@name='bad'\]/joint\[1\]: Required attribute not set in XML: name"),
    "two_origins": (_robot(A, _joint("j1", "base", "a", extra='<origin xyz="1 0 0"/>')),
                    r"joint 'j1' has more than one <origin>; URDF allows one"),
    "two_inertials": (_robot('<link name="a"><inertial><mass value="1"/></inertial><inertial><mass value="2"/>'
                             '</inertial></link>', _joint("j1", "base", "a")),
                      r"link 'a' has more than one <inertial>"),
    "mass_not_a_number": (_robot('<link name="a"><inertial><mass value="heavy"/></inertial></link>',
                                 _joint("j1", "base", "a")),
                          r"link 'a' <inertial> <mass> value = 'heavy'; must be a number"),
    "inertia_incomplete": (_robot('<link name="a"><inertial><mass value="1"/><inertia ixx="1"/></inertial></link>',
                                  _joint("j1", "base", "a")),
                           r"link\[@name='a'\]/inertial/inertia: Required attribute not set in XML: ixy"),
    "limit_not_a_number": (_robot(A, _joint("j1", "base", "a").replace('lower="-1"', 'lower="low"')),
                           r"joint\[@name='j1'\]/limit\[@lower\]: could not convert string to float: 'low'"),
}


@pytest.mark.parametrize("case", tuple(BAD))
def test_bad_urdf_one_line_naming_file_and_element(case, tmp_path, capfd):
    text, msg = BAD[case]
    path = tmp_path / f"{case}.urdf"
    path.write_bytes(text.encode("utf-8"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # only_floating warns before it fails
        with pytest.raises(ValueError, match=msg) as info:
            load_robot(path)
        assert str(info.value).startswith(f"URDF {path}: ") and "\n" not in str(info.value), str(info.value)
        with pytest.raises(ValueError, match=msg) as info:
            robot_from_urdf(text)
        assert str(info.value).startswith("URDF (text): ") and "\n" not in str(info.value)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_urdf_text_of_another_type():
    with pytest.raises(ValueError, match=r"URDF \(text\): URDF text must be str or bytes, got int"):
        robot_from_urdf(42)


def test_floating_base_warns_once_and_loads_the_rest_fixed():
    text = _robot(A, B, _joint("free", "base", "a", "floating", origin='<origin xyz="0.1 0 0.5"/>'),
                  _joint("j1", "a", "b"))
    with pytest.warns(UserWarning, match=r"floating joint\(s\) \['free'\] from the root link 'base'") as record:
        robot = robot_from_urdf(text)
    assert len(record) == 1
    assert robot.joint_names == ("j1",) and robot.n_bodies == 1
    # the floating joint's origin places the arm: joint j1 sits at (0.1, 0, 0.5) + (0, 0, 0.2)
    torch.testing.assert_close(robot.tree_pos[0], T([0.1, 0.0, 0.7], dtype=torch.float64), rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# No actuator YAML beside the URDF
# ---------------------------------------------------------------------------------------------
def test_missing_actuator_yaml_warns_once_naming_the_defaults_and_the_fix(tmp_path):
    path, _ = _write_shipped("arm7-gripper-utf8", tmp_path, actuators=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        robot = load_robot(path)
    assert len(caught) == 1 and caught[0].category is ActuatorFileWarning
    assert issubclass(ActuatorFileWarning, UserWarning)
    message = str(caught[0].message)
    for part in (f"no actuator file {path.with_suffix('.yaml')} beside the URDF", "gear ratio 1",
                 "no rotor inertia (armature 0)", "motor constant 1 N m/V", "no friction (viscous, Coulomb and "
                 "static 0)", "no torque or voltage limits", f"`python -m fnn_torch.model.actuators {path}`"):
        assert part in message, (part, message)
    # ... and these are the defaults really assumed
    a = robot.actuators
    assert _ACTUATOR_KEYS["gear_ratio"] == 1.0 and bool((a.gear_ratio == 1).all())
    assert bool((a.rotor_inertia == 0).all()) and bool((robot.armature == 0).all())
    assert bool((a.motor_constant == 1).all())
    assert all(bool((getattr(a, k) == 0).all()) for k in ("viscous", "coulomb", "static"))
    assert all(bool(torch.isinf(getattr(a, k)).all()) for k in ("torque_limit", "voltage_limit"))
    # an explicit actuator_path=None is a choice, not an oversight: silent
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        robot_from_urdf(path.read_bytes())


def test_builtin_robots_and_urdfs_with_yaml_do_not_warn(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in fnn_torch.BUILTIN_ROBOTS:
            load_robot(name)
        load_robot(_write_shipped("arm6-utf8", tmp_path)[0])


def test_many_joints_and_locking_by_any_urdf_joint_name(tmp_path):
    """A 14-joint arm with a gripper (16 coordinates, 20 bodies); lock_joints takes URDF joint names."""
    path, _ = _write_shipped("arm14-gripper", tmp_path)
    robot = load_robot(path)
    assert robot.dof == 16 and robot.n_bodies == 20
    held = robot.lock_joints({f"joint{k}": 0.1 * k for k in range(2, 15)})
    assert held.joint_names == ("joint1", "finger_joint", "left_knuckle_joint")
    q = T(np.linspace(-0.2, 0.2, held.dof))
    assert bool(torch.isfinite(D.forward_dynamics(held, q, q, q)).all())
    with pytest.raises(ValueError, match=r"cannot lock unknown joint\(s\) \['joint15'\]"):
        robot.lock_joints({"joint15": 0.0})
    assert math.isfinite(float(D.potential_energy(robot, torch.zeros(robot.dof, dtype=torch.float64))))
