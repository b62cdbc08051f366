"""Real robot descriptions load as shipped: bytes with an encoding declaration, ROS noise ignored
quietly, one-line errors naming file and element, a floating base loaded fixed, and one warning
when no actuator YAML is beside the URDF.

Every URDF that loads is compared with Pinocchio built from the very same file
(``urdf_gen.PinTwin``: ``pin.buildModelFromUrdf(path, mimic=True)``; rnea, crba, generalized
gravity, nonLinearEffects, and ``pin.aba`` for robots without mimic joints, else
``solve(crba, τ - nle)``). Pinocchio turns a floating joint into a free flyer (nq 7), so for the
floating-base case its model is built from the same URDF with that joint made fixed, which is
what our loader does (``urdf_gen.floating_to_fixed``).

Tolerance: absolute error <= 1e-9 and normalised error max|err| / max(1, max|ref|) <= 1e-12
(forward dynamics of the published robots: scaled by cond(M), see the test).

The 69 URDFs of example-robot-data 6.0.0 (a dev dependency) as shipped: the table ``ERD`` says of
each whether it loads (then it agrees with Pinocchio, whose mimic model refuses talos' grippers: there
``urdf_gen.PinProjected``, Pinocchio's plain model projected by hand) or is refused, and for what;
``docs/guides/own-arm.md`` carries the table ``erd_docs_table()`` makes of it. Then inertias (round-off
relative to the inertia's own scale accepted with an ``InertiaWarning``, the rest refused) and joints
that move no mass (refused at load, before any training, unless rotor inertia carries them).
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
from fnn_torch.model.robot import (
    _ACTUATOR_KEYS,
    INERTIA_ROUNDOFF,
    INERTIA_ZERO,
    ActuatorFileWarning,
    InertiaWarning,
    LearnableRobot,
    load_robot,
    robot_from_urdf,
)

sys.path.insert(0, str(Path(__file__).parent))
from urdf_gen import (  # noqa: E402
    ErrorLog,
    PinTwin,
    floating_to_fixed,
    independent_joint_names,
    pin_twin,
    shipped_arm_urdf,
    write_urdf,
)

T = torch.tensor
ABS_TOL, REL_TOL = 1e-9, 1e-12


# worst errors per quantity, written to $FNN_SHIPPED_REPORT if set (for the README)
_LOG = ErrorLog("FNN_SHIPPED_REPORT", "max errors vs pinocchio (as shipped)", ABS_TOL, REL_TOL)
assert_close = _LOG.assert_close


def agree_with_pinocchio(tag: str, robot, p, q, qd, qdd) -> None:
    """Inverse dynamics, mass matrix, gravity and bias torques at one state against Pinocchio's (``p``)."""
    assert_close(f"{tag}_rnea", D.inverse_dynamics(robot, T(q), T(qd), T(qdd)), p.rnea(q, qd, qdd))
    assert_close(f"{tag}_crba", D.mass_matrix(robot, T(q)), p.crba(q))
    assert_close(f"{tag}_gravity", D.gravity_torques(robot, T(q)), p.gravity(q))
    assert_close(f"{tag}_bias", D.bias_torques(robot, T(q), T(qd)), p.nle(q, qd))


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
        agree_with_pinocchio("shipped", robot, p, q, qd, qdd)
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


# ---------------------------------------------------------------------------------------------
# example-robot-data 6.0.0 as shipped: every URDF loads (and agrees with Pinocchio) or is refused
# ---------------------------------------------------------------------------------------------
ERD_VERSION = "6.0.0"
# every URDF of the package: "loads", or "refused: <a fragment of the one-line error>"
ERD = {
    "a1_description/urdf/a1.urdf": "loads",
    "alex_description/urdf/alex_nub_hands.urdf": "loads",
    "alex_description/urdf/alex_psyonic_hands.urdf":
        "refused: joint 'Left_index_q2' mimics joint 'index_q1', which is not in the URDF (did you mean one "
        "of ['Left_index_q1', 'Right_index_q1']?)",
    "alex_description/urdf/alex_sake_hands.urdf": "loads",
    "alexander_description/urdf/alexander_v1.lowerBodyOnly.urdf": "loads",
    "allegro_hand_description/urdf/allegro_left_hand.urdf": "loads",
    "allegro_hand_description/urdf/allegro_right_hand.urdf": "loads",
    "anymal_b_simple_description/robots/anymal-kinova.urdf": "loads",
    "anymal_b_simple_description/robots/anymal.urdf": "loads",
    "anymal_c_simple_description/urdf/anymal.urdf": "loads",
    "asr_twodof_description/urdf/TwoDofs.urdf": "loads",
    "b1_description/urdf/b1-z1.urdf": "loads",
    "b1_description/urdf/b1.urdf": "loads",
    "baxter_description/urdf/baxter.urdf": "loads",
    "bolt_description/robots/bolt.urdf": "loads",
    "borinot_description/urdf/borinot_flying_arm_2.urdf": "loads",
    "centauro_description/urdf/centauro.urdf": "loads",
    "double_pendulum_description/urdf/double_pendulum.urdf": "loads",
    "double_pendulum_description/urdf/double_pendulum_continuous.urdf": "loads",
    "double_pendulum_description/urdf/double_pendulum_simple.urdf": "loads",
    "finger_edu_description/robots/finger_edu.urdf": "loads",
    "g1_description/urdf/g1_29dof_rev_1_0.urdf": "loads",
    "g1_description/urdf/g1_29dof_with_hand_rev_1_0.urdf": "loads",
    "go1_description/urdf/go1.urdf": "loads",
    "go2_description/urdf/go2.urdf": "loads",
    "hector_description/robots/quadrotor_base.urdf": "refused: URDF has no moving joint",
    "hextilt_description/urdf/hextilt_flying_arm_5.urdf": "loads",
    "human_description/robots/human.urdf": "loads",
    "hyq_description/robots/hyq_no_sensors.urdf": "loads",
    "icub_description/robots/icub.urdf": "loads",
    "icub_description/robots/icub_reduced.urdf": "loads",
    "iris_description/robots/iris.urdf": "loads",
    "iris_description/robots/iris_simple.urdf": "refused: URDF has no moving joint",
    "kinova_description/robots/kinova.urdf": "loads",
    "laikago_description/urdf/laikago.urdf": "loads",
    "panda_description/urdf/panda.urdf": "loads",
    "panda_description/urdf/panda_collision.urdf": "loads",
    "pr2_description/urdf/pr2.urdf": "loads",
    "quadruped_description/urdf/quadruped.urdf": "loads",
    "romeo_description/urdf/romeo.urdf": "refused: joints 'LHand', 'RHand' of robot 'romeo' move no mass",
    "romeo_description/urdf/romeo_laas_small.urdf":
        "refused: link 'LHipPitch_link' has an inertia that is not positive (semi-)definite (eigenvalues "
        "[-0.00272042, 0.0395126, 0.0540499] kg m²",
    "romeo_description/urdf/romeo_small.urdf": "loads",
    "simple_humanoid_description/urdf/simple_humanoid.urdf": "loads",
    "simple_humanoid_description/urdf/simple_humanoid_classical.urdf": "loads",
    "so_arm_description/urdf/so100.urdf": "loads",
    "so_arm_description/urdf/so101.urdf": "loads",
    "solo_description/robots/solo.urdf": "loads",
    "solo_description/robots/solo12.urdf": "loads",
    "talos_data/robots/talos_full_v2.urdf": "loads",
    "talos_data/robots/talos_full_v2_box.urdf": "loads",
    "talos_data/robots/talos_left_arm.urdf": "loads",
    "talos_data/robots/talos_reduced.urdf": "loads",
    "talos_data/robots/talos_reduced_box.urdf": "loads",
    "talos_data/robots/talos_reduced_corrected.urdf": "loads",
    "tiago_description/robots/tiago.urdf": "loads",
    "tiago_description/robots/tiago_dual.urdf": "loads",
    "tiago_description/robots/tiago_no_hand.urdf": "loads",
    "tiago_pro_description/robots/tiago_pro.urdf": "loads",
    "ur_description/urdf/ur10_joint_limited_robot.urdf": "loads",
    "ur_description/urdf/ur10_robot.urdf": "loads",
    "ur_description/urdf/ur3.urdf": "refused: URDF has no <link>",
    "ur_description/urdf/ur3_gripper.urdf": "loads",
    "ur_description/urdf/ur3_joint_limited_robot.urdf": "loads",
    "ur_description/urdf/ur3_robot.urdf": "loads",
    "ur_description/urdf/ur5_gripper.urdf": "loads",
    "ur_description/urdf/ur5_joint_limited_robot.urdf": "loads",
    "ur_description/urdf/ur5_robot.urdf": "loads",
    "xarm_description/urdf/xarm7.urdf": "loads",
    "z1_description/urdf/z1.urdf": "loads",
}
# why a roboticist would refuse them too (the docs table, docs/guides/own-arm.md)
ERD_WHY = {
    "alex_description/urdf/alex_psyonic_hands.urdf":
        "its fingers' `<mimic joint=\"index_q1\">` name a joint the file does not have (the joints were "
        "prefixed `Left_`/`Right_`, the mimic tags were not); which hand a finger follows is ambiguous, and "
        "Pinocchio's `mimic=True` refuses the file as well",
    "hector_description/robots/quadrotor_base.urdf":
        "a single rigid body (a quadrotor): no joint coordinate to control, only a floating base",
    "iris_description/robots/iris_simple.urdf":
        "a quadrotor whose rotors are fixed joints: no joint coordinate to control, only a floating base",
    "romeo_description/urdf/romeo.urdf":
        "the hand joints `LHand`, `RHand` (and the finger joints that mimic them) carry only massless links: "
        "M(q) has zero rows for them (Pinocchio's too), so q̈ is undefined; `romeo_small.urdf` is the same "
        "robot without the hands, and rotor inertia for the two joints in `romeo.yaml` would make it load",
    "romeo_description/urdf/romeo_laas_small.urdf":
        "the inertias of `LHipPitch_link` and `RHipPitch_link` have eigenvalues of -5 % of their largest: "
        "not round-off, no rigid body has them (kinetic energy would be negative)",
    "ur_description/urdf/ur3.urdf":
        "an empty `<robot>` (a xacro left-over without links; `ur3_robot.urdf` is the arm)",
}
# files that load with an InertiaWarning, and the links it names
ERD_WARNS = {
    f"tiago_description/robots/{stem}.urdf": ("base_antenna_left_link", "base_antenna_right_link")
    for stem in ("tiago", "tiago_dual", "tiago_no_hand")
}
ERD_DOCS = Path(__file__).parents[1] / "docs" / "guides" / "own-arm.md"
ERD_BEGIN = "<!-- example-robot-data table: written by `python tests/test_urdf_as_shipped.py` -->"
ERD_END = "<!-- end of the example-robot-data table -->"


def erd_robots_dir() -> Path:
    """``share/example-robot-data/robots`` of the installed package (a dev dependency, never skipped)."""
    from importlib import metadata

    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        raise AssertionError(f"example-robot-data=={ERD_VERSION} is a dev dependency: pip install -e '.[dev]'")
    assert dist.version == ERD_VERSION, f"example-robot-data {dist.version} installed; the table is for {ERD_VERSION}"
    marker = "share/example-robot-data/robots/"
    urdf = next(str(f) for f in dist.files if marker in str(f) and str(f).endswith(".urdf"))
    return Path(dist.locate_file(urdf[: urdf.index(marker) + len(marker)]))


def erd_docs_table() -> str:
    """The docs' block: the refused files and why, the files that load with a warning."""
    refused = sorted(k for k, v in ERD.items() if v != "loads")
    lines = [ERD_BEGIN, "",
             f"Of the {len(ERD)} URDFs of example-robot-data {ERD_VERSION}, {len(ERD) - len(refused)} load and "
             "agree with Pinocchio built from the same file (`tests/test_urdf_as_shipped.py`, which also fails "
             f"when a file is added, removed or changes outcome). {len(refused)} are refused, in one line:", "",
             "| file | refused because | the error says |", "|---|---|---|"]
    lines += [f"| `{k}` | {ERD_WHY[k]} | `{ERD[k].removeprefix('refused: ')}` |" for k in refused]
    lines += ["", "Loaded with an `InertiaWarning`:", "", "| file | links | what |", "|---|---|---|"]
    lines += [f"| `{k}` | {', '.join(f'`{n}`' for n in v)} | an inertia that is not PSD (eigenvalue -3.5e-8 "
              "kg m², -39 % of its largest) on links welded to the fixed base: ignored, they do not enter the "
              "dynamics |" for k, v in sorted(ERD_WARNS.items())]
    return "\n".join([*lines, "", ERD_END])


@pytest.fixture(scope="module")
def erd():
    """{relative path: (path, RobotModel or the ValueError's message, [warning messages])} of every URDF."""
    root = erd_robots_dir()
    out = {}
    for path in sorted(root.rglob("*.urdf")):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                result = load_robot(path)
            except ValueError as exc:
                result = str(exc)
        seen = [f"{w.category.__name__}: {w.message}" for w in caught if w.category is not ActuatorFileWarning]
        out[path.relative_to(root).as_posix()] = (path, result, seen)
    return out


def test_erd_table_lists_every_file_and_its_outcome(erd):
    assert sorted(erd) == sorted(ERD) and len(ERD) == 69, (sorted(set(erd) ^ set(ERD)))
    for rel, (path, result, seen) in erd.items():
        if ERD[rel] == "loads":
            assert not isinstance(result, str), (rel, result)
            expected = [f"InertiaWarning: URDF {path}: link {link!r} has an inertia that is not positive "
                        "semi-definite" for link in ERD_WARNS.get(rel, ())]
            assert len(seen) == len(expected) and all(w.startswith(e) for w, e in zip(seen, expected)), (rel, seen)
            if rel in ERD_WARNS:
                assert all("ignored: the link is welded to the fixed base" in w for w in seen), seen
        else:
            assert isinstance(result, str), f"{rel} loads; the table says {ERD[rel]!r}"
            assert result.startswith(f"URDF {path}: ") and "\n" not in result, result
            assert ERD[rel].removeprefix("refused: ") in result, (rel, result)
    assert sorted(ERD_WHY) == sorted(k for k, v in ERD.items() if v != "loads")
    assert sum(v == "loads" for v in ERD.values()) == 63


@pytest.mark.parametrize("rel", sorted(k for k, v in ERD.items() if v == "loads"))
def test_erd_loaded_agree_with_pinocchio(rel, erd):
    """One random state of each, against Pinocchio's model of the file (its projected plain model
    where Pinocchio's mimic model refuses the file: talos' grippers list mimics before their master)."""
    path, robot, _ = erd[rel]
    p = pin_twin(robot, path)
    rng = np.random.default_rng([sorted(ERD).index(rel), 2])
    q, qd, qdd = p.random_state(rng)
    agree_with_pinocchio("erd", robot, p, q, qd, qdd)
    tau = p.rnea(q, qd, qdd)
    # q̈ = M⁻¹(...) is as well conditioned as M: fingers of 1e-6 kg m² on a 50 kg trunk cost digits
    cond = float(np.linalg.cond(p.crba(q)))
    assert_close("erd_fd", D.forward_dynamics(robot, T(q), T(qd), T(tau)), p.fd(q, qd, tau),
                 abs_tol=max(ABS_TOL, 1e-15 * cond), rel_tol=max(REL_TOL, 1e-15 * cond))


def test_erd_docs_table_is_the_test_table():
    text = ERD_DOCS.read_text(encoding="utf-8")
    assert ERD_BEGIN in text and ERD_END in text, f"{ERD_DOCS} has no example-robot-data table"
    block = text[text.index(ERD_BEGIN): text.index(ERD_END) + len(ERD_END)]
    assert block == erd_docs_table(), "docs table out of date: run `python tests/test_urdf_as_shipped.py`"


# ---------------------------------------------------------------------------------------------
# Inertias: round-off accepted relative to the inertia's own scale, the rest refused
# ---------------------------------------------------------------------------------------------
def _inertia(eigenvalues, rpy=(0.3, -0.2, 0.5)):
    """A symmetric inertia with these eigenvalues (kg m²), rotated so that no entry is zero."""
    from fnn_torch.model.robot import _rpy_matrix

    R = _rpy_matrix(rpy)
    I = R @ np.diag(eigenvalues) @ R.T
    return 0.5 * (I + I.T)  # exactly symmetric, as a URDF's six numbers are


def _inertial(I, mass=1.0):
    I = np.asarray(I).tolist()  # Python floats: their repr is the shortest that reads back exactly
    return (f'<inertial><origin xyz="0 0 0.1"/><mass value="{mass!r}"/><inertia ixx="{I[0][0]!r}" ixy="{I[0][1]!r}" '
            f'ixz="{I[0][2]!r}" iyy="{I[1][1]!r}" iyz="{I[1][2]!r}" izz="{I[2][2]!r}"/></inertial>')


def _two_joint_urdf(link_b="", extra=""):
    """base -> j1 -> a -> j2 -> b (b's inertial given), plus ``extra`` (links and joints)."""
    return _robot(_link("a"), f'<link name="b">{link_b}</link>', _joint("j1", "base", "a"),
                  _joint("j2", "a", "b", origin='<origin xyz="0.1 0 0.2" rpy="0.2 0 0"/>').replace(
                      'xyz="0 1 0"', 'xyz="1 0 0"'), extra)


@pytest.mark.parametrize("scale", (0.02, 20.0))
def test_inertia_round_off_is_kept_as_shipped_with_one_warning(scale, tmp_path):
    """λ_min = -1e-7 λ_max, at two scales: the same outcome (the tolerance is relative), one
    InertiaWarning naming link, eigenvalue and tolerance; the value as shipped, so Pinocchio agrees."""
    I = _inertia([scale, 0.75 * scale, -1e-7 * scale])
    path = tmp_path / "arm.urdf"
    path.write_text(_two_joint_urdf(_inertial(I)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        robot = load_robot(path)
    ours = [str(w.message) for w in caught if w.category is InertiaWarning]
    assert len(ours) == 1 and len(caught) == 2, [str(w.message) for w in caught]  # + no actuator YAML
    assert ours[0] == (f"URDF {path}: link 'b' inertia has eigenvalue {-1e-7 * scale:.3g} kg m², within round-off "
                       f"of its scale (tolerance -1e-06 x {scale:.3g} = {-1e-6 * scale:.3g} kg m²): loaded as shipped")
    np.testing.assert_array_equal(robot.inertia[1].numpy(), I)  # not projected onto the PSD cone
    p = PinTwin(robot, path)
    q, qd, qdd = p.random_state(np.random.default_rng(3))
    assert_close("roundoff_rnea", D.inverse_dynamics(robot, T(q), T(qd), T(qdd)), p.rnea(q, qd, qdd))
    assert_close("roundoff_crba", D.mass_matrix(robot, T(q)), p.crba(q))
    # what the loader accepts, the rest of the library accepts: replace() and the learnable parameters
    robot.replace(inertia=robot.inertia.clone())
    learned = LearnableRobot(robot).model()
    assert float((learned.inertia.detach() - robot.inertia).abs().max()) <= 2e-7 * scale


@pytest.mark.parametrize("scale", (0.02, 20.0))
def test_inertia_clearly_not_psd_is_refused_in_one_line(scale, tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(_two_joint_urdf(_inertial(_inertia([scale, 0.75 * scale, -1e-4 * scale]))))
    with pytest.raises(ValueError) as info:
        load_robot(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"URDF {path}: link 'b' has an inertia that is not positive "
                                                      "(semi-)definite (eigenvalues ["), message
    for part in (f"{-1e-4 * scale:.6g}", f"round-off tolerance {-1e-6 * scale:.3g} = -1e-06 x the largest"):
        assert part in message, (part, message)


def test_inertia_zero_written_with_round_off_is_silent():
    """Entries of 1e-20 kg m² (icub writes such zeros) are below any physical inertia (INERTIA_ZERO)."""
    I = _inertia([2e-20, 1e-20, -3e-20])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        robot = robot_from_urdf(_two_joint_urdf(_inertial(I)))
    np.testing.assert_array_equal(robot.inertia[1].numpy(), I)
    assert INERTIA_ZERO == 1e-12 and INERTIA_ROUNDOFF == 1e-6


def test_a_link_with_inertia_but_no_mass_loads_silently_as_published_models_write_it(tmp_path):
    """Mass 0 with a rotational inertia (the bundled puma560's link 1, bolt's feet): the inertia acts, no warning."""
    path = tmp_path / "arm.urdf"
    path.write_text(_two_joint_urdf(_inertial(_inertia([0.02, 0.015, 0.01]), mass=0.0)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", ActuatorFileWarning)  # no actuator YAML beside it: its own warning
        robot = load_robot(path)
    M = D.mass_matrix(robot, torch.zeros(2, dtype=torch.float64))
    assert float(M[1, 1]) > float(robot.armature[1])  # the massless link's inertia is in M(q)


def test_invalid_inertia_welded_to_the_base_is_ignored_with_a_warning(tmp_path):
    """tiago's antenna (as shipped): not PSD, but on a link fixed to the base, so not in the dynamics."""
    antenna = ('<inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.000001"/><inertia ixx="0.00000002371" '
               'ixy="0.00000006119" ixz="0.00000001179" iyy="0.00000002833" iyz="0.00000000774" izz="0.00000003849"/>'
               '</inertial>')
    fixed = _joint("antenna_joint", "base", "antenna", "fixed")
    path = tmp_path / "arm.urdf"
    path.write_text(_two_joint_urdf(_inertial(_inertia([0.02, 0.015, 0.01])), f'<link name="antenna">{antenna}</link>'
                                    + fixed))
    with pytest.warns(InertiaWarning) as record:
        robot = load_robot(path)
    record = [w for w in record if w.category is not ActuatorFileWarning]
    assert len(record) == 1 and str(record[0].message).startswith(
        f"URDF {path}: link 'antenna' has an inertia that is not positive semi-definite (eigenvalues [-3.53486e-08, "
        "3.50085e-08, 9.08701e-08] kg m², tolerance -1e-12); ignored: the link is welded to the fixed base")
    without = robot_from_urdf(path.read_text().replace(antenna, ""), name="arm")
    assert robot.fingerprint() == without.fingerprint()
    # the same link welded to a moving body enters the dynamics: refused
    with pytest.raises(ValueError, match=r"link 'antenna' has an inertia that is not positive \(semi-\)definite"):
        robot_from_urdf(path.read_text().replace('<parent link="base"/><child link="antenna"/>',
                                                 '<parent link="b"/><child link="antenna"/>'))


# ---------------------------------------------------------------------------------------------
# Joints that move no mass: refused before any training, in one line
# ---------------------------------------------------------------------------------------------
_BARE = '<link name="{}"/>'


def _chain(links, axes=("0 1 0", "1 0 0", "0 1 0"), origins=("0 0 0.2", "0.1 0 0.2", "0 0.1 0.2"), jtypes=None):
    """base -> j1 -> links[0] -> j2 -> links[1] ...; each entry of ``links`` is a <link> element."""
    names = [f"l{k}" for k in range(len(links))]
    joints = [_joint(f"j{k + 1}", (["base"] + names)[k], names[k], (jtypes or ["revolute"] * 3)[k],
                     origin=f'<origin xyz="{origins[k]}"/>').replace('xyz="0 1 0"', f'xyz="{axes[k]}"')
              for k in range(len(links))]
    return _robot(*[body.format(n) for body, n in zip(links, names)], *joints)


_MASSIVE = '<link name="{}">' + _inertial(_inertia([0.02, 0.015, 0.01])) + "</link>"
_POINT = '<link name="{}"><inertial><mass value="1"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>' \
         '</inertial></link>'
_INERTIA_ONLY = '<link name="{}"><inertial><mass value="0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" ' \
                'izz="0.01"/></inertial></link>'
_ZERO = '<link name="{}"><inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>' \
        '</inertial></link>'
ROTOR = {"rotor_inertia": 1e-4, "gear_ratio": 50.0}
# case: (URDF, actuator YAML joints, the error's fragments; None: loads and agrees with Pinocchio)
MASSLESS = {
    "no_inertial_at_all": (_chain([_BARE] * 3), None, (
        "no moving link has mass (no <inertial> on links ['l0', 'l1', 'l2']); the dynamics would be zero",
        "add <inertial> with <mass> and <inertia> to the moving links")),
    "inertials_of_mass_0": (_chain([_ZERO, _BARE, _ZERO]), None, (
        "no moving link has mass (no <inertial> on links ['l1']; mass 0 and inertia 0 on links ['l0', 'l2'])",)),
    "all_massless_but_rotor_inertia": (_chain([_BARE] * 3), {f"j{k}": ROTOR for k in (1, 2, 3)},
                                       ("no moving link has mass",)),
    "massless_subtree": (_chain([_MASSIVE, _BARE, _BARE]), None, (
        "joints 'j2', 'j3' of robot 'arm' move no mass: every link beyond is massless",
        "give it rotor inertia (rotor_inertia in the actuator file", "arm.yaml)")),
    "massless_subtree_half_geared": (_chain([_MASSIVE, _BARE, _BARE]), {"j3": ROTOR}, (
        "joint 'j2' of robot 'arm' moves no mass",)),
    "point_mass_on_the_axis": (_chain([_MASSIVE, _POINT], origins=("0 0 0.2", "0 0 0")), None, (
        "the mass matrix is singular at the sample configuration q = [", "M_jj = 0 for joint(s) ['j2']")),
    "prismatic_moving_inertia_only": (_chain([_MASSIVE, _INERTIA_ONLY], jtypes=["revolute", "prismatic"]), None, (
        "M_jj = 0 for joint(s) ['j2']", "no mass along a prismatic axis")),
    "same_axis_through_a_massless_link": (_chain([_BARE, _MASSIVE], axes=("0 1 0", "0 1 0"),
                                                 origins=("0 0 0.2", "0 0 0")), None, (
        "the mass matrix is not positive definite at the sample configuration", "joints ['j1', 'j2'] can move "
        "together without moving any mass")),
    # loads: massless frames between joints (a wrist), and massless links carried by rotor inertia
    "massless_wrist_frames": (_chain([_BARE, _BARE, _MASSIVE]), None, None),
    "massless_subtree_geared": (_chain([_MASSIVE, _BARE, _BARE]), {"j2": ROTOR, "j3": ROTOR}, None),
    "point_mass_on_the_axis_geared": (_chain([_MASSIVE, _POINT], origins=("0 0 0.2", "0 0 0")), {"j2": ROTOR},
                                      None),
}


@pytest.mark.parametrize("case", tuple(MASSLESS))
def test_joints_that_move_no_mass(case, tmp_path):
    text, joints, fragments = MASSLESS[case]
    path = write_urdf(tmp_path, text.replace('name="bad"', 'name="arm"'), joints, name="arm")
    if fragments is None:
        robot = load_robot(path)
        assert bool((torch.linalg.eigvalsh(D.mass_matrix(robot, T(np.full(robot.dof, 0.4)))) > 0).all())
        p = PinTwin(robot, path)
        q, qd, qdd = p.random_state(np.random.default_rng(4))
        assert_close("massless_crba", D.mass_matrix(robot, T(q)), p.crba(q))
        tau = p.rnea(q, qd, qdd)
        assert_close("massless_fd", D.forward_dynamics(robot, T(q), T(qd), T(tau)), p.fd(q, qd, tau),
                     abs_tol=1e-8, rel_tol=1e-10)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ActuatorFileWarning)
        with pytest.raises(ValueError) as info:
            load_robot(path)
    message = str(info.value)
    assert message.startswith(f"URDF {path}: ") and "\n" not in message, message
    for part in fragments:
        assert part in message, (part, message)


if __name__ == "__main__":  # rewrite the docs' table from ERD
    text = ERD_DOCS.read_text(encoding="utf-8")
    start, end = text.index(ERD_BEGIN), text.index(ERD_END) + len(ERD_END)
    ERD_DOCS.write_text(text[:start] + erd_docs_table() + text[end:], encoding="utf-8")
    print(f"wrote the example-robot-data table of {ERD_DOCS}")
