"""Actuators sized from the arm (:mod:`fnn_torch.model.sizing`, ``python -m fnn_torch.model.actuators``).

The arm: a heavy 6-axis industrial layout written here (base yaw, shoulder and elbow pitch, wrist
roll-pitch-roll; 18 kg of links, the shoulder carrying 10 kg out to 1.1 m), every COM on the line
of the stretched arm, so the worst gravity torque of each pitch joint has a closed form: the arm
stretched horizontally beyond it, ``g Σ_k m_k r_k`` (r_k: distance of COM k from the joint axis),
60.2 N m on the shoulder. The base yaw (vertical axis) and the flange (its load on its axis) hold
no gravity. Checked against something that is not us:

* the closed form, and Pinocchio's ``computeGeneralizedGravity`` / ``crba`` on random
  configurations of the URDF's joint ranges (the sizing's worst cases are at least these);
* the written YAML: every value line commented, loadable by ``load_robot`` with exactly the
  values written (and the same tool frame as without a YAML), refused when it exists, bad paths
  in one line, the command line end to end;
* closed loop on the Table 2 servo plant: computed torque holding the stretched arm against
  gravity stays unsaturated with the sized YAML (needed torque < K_τ V_c) and falls with the
  loader's defaults (K_τ = 1 N m/V: 12 N m available, 60 N m needed).
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch
import yaml

from fnn_torch import dynamics as D
from fnn_torch import load_robot
from fnn_torch.control.controllers import ComputedTorque, TorqueToServo
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.model.robot import robot_from_urdf
from fnn_torch.model.sizing import ACCELERATION, ARMATURE_FRACTION, MARGIN, size_actuators, write_actuator_yaml
from fnn_torch.sim.plant import make_plant
from fnn_torch.sim.reference import Reference
from fnn_torch.sim.rollout import simulate

sys.path.insert(0, str(Path(__file__).parent))
from urdf_gen import random_chain_urdf, write_urdf  # noqa: E402

G0 = 9.81
# name, type, axis, origin xyz (in the parent link), lower, upper, velocity (rad/s); None: no <limit>
JOINTS = [
    ("base_yaw", "continuous", "0 0 1", "0 0 0.4", None, None, 2.0),
    ("shoulder", "revolute", "0 1 0", "0 0 0.2", -2.0, 2.0, 2.0),
    ("elbow", "revolute", "0 1 0", "0.5 0 0", -2.5, 2.5, 2.5),
    ("wrist_roll", "continuous", "1 0 0", "0.4 0 0", None, None, 4.0),
    ("wrist_pitch", "revolute", "0 1 0", "0.1 0 0", -2.0, 2.0, 4.0),
    ("flange", "continuous", "1 0 0", "0.1 0 0", None, None, None),
]
# child link of each joint: mass (kg), COM x (m) on the link's x axis (the base link's COM is up z), principal moments
LINKS = [
    ("column", 8.0, (0.0, 0.0, 0.1), (0.08, 0.08, 0.05)),
    ("upper_arm", 4.0, (0.25, 0.0, 0.0), (0.01, 0.09, 0.09)),
    ("forearm", 3.0, (0.2, 0.0, 0.0), (0.008, 0.045, 0.045)),
    ("wrist1", 1.5, (0.05, 0.0, 0.0), (0.003, 0.004, 0.004)),
    ("wrist2", 1.0, (0.05, 0.0, 0.0), (0.002, 0.003, 0.003)),
    ("flange_link", 0.5, (0.02, 0.0, 0.0), (0.001, 0.0012, 0.0012)),
]
# closed-form worst |G_i| (N m): stretched horizontally beyond the joint
CLOSED_FORM = {
    "base_yaw": 0.0,
    "shoulder": G0 * (4.0 * 0.25 + 3.0 * 0.7 + 1.5 * 0.95 + 1.0 * 1.05 + 0.5 * 1.12),  # 60.18
    "elbow": G0 * (3.0 * 0.2 + 1.5 * 0.45 + 1.0 * 0.55 + 0.5 * 0.62),  # 20.94
    "wrist_roll": G0 * (1.0 * 0.05 + 0.5 * 0.12),  # wrist pitched 90°: the load off the roll axis
    "wrist_pitch": G0 * (1.0 * 0.05 + 0.5 * 0.12),
    "flange": 0.0,
}
# closed-form worst M_22 (kg m²), the stretched arm about the shoulder axis: Σ_k (m_k r_k² + I_yy,k)
SHOULDER_INERTIA = 4.0 * 0.25**2 + 0.09 + 3.0 * 0.7**2 + 0.045 + 1.5 * 0.95**2 + 0.004 + 1.0 * 1.05**2 + 0.003 + \
    0.5 * 1.12**2 + 0.0012  # 4.947
STRETCHED = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # rad: the arm straight out along x, horizontal


def heavy_arm_urdf() -> str:
    links = ['  <link name="base"/>\n']
    for name, m, c, (ixx, iyy, izz) in LINKS:
        links.append(f'  <link name="{name}">\n    <inertial>\n      <origin xyz="{c[0]} {c[1]} {c[2]}" rpy="0 0 0"/>\n'
                     f'      <mass value="{m}"/>\n      <inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" '
                     f'izz="{izz}"/>\n    </inertial>\n  </link>\n')
    links.append('  <link name="tool"/>\n')
    joints, parent = [], "base"
    for (name, kind, axis, xyz, lo, hi, vel), (child, *_) in zip(JOINTS, LINKS):
        limit = ""
        if kind == "revolute":
            limit = f'    <limit lower="{lo}" upper="{hi}" effort="500" velocity="{vel}"/>\n'
        elif vel is not None:
            limit = f'    <limit effort="500" velocity="{vel}"/>\n'
        joints.append(f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n'
                      f'    <child link="{child}"/>\n    <origin xyz="{xyz}" rpy="0 0 0"/>\n'
                      f'    <axis xyz="{axis}"/>\n{limit}  </joint>\n')
        parent = child
    joints.append('  <joint name="tool_mount" type="fixed">\n    <parent link="flange_link"/>\n'
                  '    <child link="tool"/>\n    <origin xyz="0.05 0 0" rpy="0 0 0"/>\n  </joint>\n')
    return '<?xml version="1.0"?>\n<robot name="heavy_arm">\n' + "".join(links + joints) + "</robot>\n"


@pytest.fixture(scope="module")
def arm_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("heavy_arm")
    (d / "heavy_arm.urdf").write_text(heavy_arm_urdf())
    write_actuator_yaml(d / "heavy_arm.urdf")
    return d


@pytest.fixture(scope="module")
def bare():
    """The arm as the loader builds it without a YAML (no armature, K_τ = 1, no limits)."""
    return robot_from_urdf(heavy_arm_urdf(), name="heavy_arm")


@pytest.fixture(scope="module")
def sized(bare):
    return size_actuators(bare)


def brute_force_pinocchio(urdf_text: str, q: np.ndarray) -> tuple[dict, dict]:
    """Max |G_i| and max M_ii over the configurations q (N, n) (our joint order), computed by Pinocchio."""
    robot = robot_from_urdf(urdf_text)
    model = pin.buildModelFromXML(urdf_text)
    data = model.createData()
    joints = [model.joints[model.getJointId(name)] for name in robot.joint_names]
    assert all(j.nq in (1, 2) and j.nv == 1 for j in joints)
    idx_v = [j.idx_v for j in joints]
    g_max, m_max = np.zeros(robot.dof), np.zeros(robot.dof)
    for row in q:
        qp = np.zeros(model.nq)
        for qi, j in zip(row, joints):
            if j.nq == 2:  # Pinocchio's unbounded revolute: (cos θ, sin θ)
                qp[j.idx_q], qp[j.idx_q + 1] = math.cos(qi), math.sin(qi)
            else:
                qp[j.idx_q] = qi
        g_max = np.maximum(g_max, np.abs(pin.computeGeneralizedGravity(model, data, qp)[idx_v]))
        m_max = np.maximum(m_max, np.diag(pin.crba(model, data, qp))[idx_v])
    return dict(zip(robot.joint_names, g_max)), dict(zip(robot.joint_names, m_max))


def uniform_in_ranges(robot, count: int, seed: int) -> np.ndarray:
    """Configurations (count, n) uniform within the URDF limits (±π rad, ±0.5 m where a side is unbounded)."""
    rng = np.random.default_rng(seed)
    half = np.where(robot.is_prismatic, 0.5, math.pi)
    lo, hi = robot.lower.numpy(), robot.upper.numpy()
    lo = np.where(np.isfinite(lo), lo, -half)
    hi = np.where(np.isfinite(hi), hi, half)
    return rng.uniform(lo, hi, (count, robot.dof))


@pytest.fixture(scope="module")
def pinocchio_worst(bare):
    """Brute force: 1500 random configurations and the closed-form poses."""
    q = np.vstack([uniform_in_ranges(bare, 1500, seed=7), STRETCHED, [0, 0, 0, 0, math.pi / 2, 0],
                   [0, 0, 0, math.pi / 2, math.pi / 2, 0]])
    return brute_force_pinocchio(heavy_arm_urdf(), q)


# ---------------------------------------------------------------------------------------------
# The sized values against the closed form and Pinocchio
# ---------------------------------------------------------------------------------------------
def test_worst_gravity_matches_closed_form(sized):
    for name, expected in CLOSED_FORM.items():
        found = sized["basis"][name]["gravity"]
        assert abs(found - expected) <= 1e-6 * max(1.0, expected), (name, found, expected)
    assert 59.0 < sized["basis"]["shoulder"]["gravity"] < 61.0
    assert sized["basis"]["shoulder"]["inertia"] == pytest.approx(SHOULDER_INERTIA, rel=1e-9)


def test_worst_cases_cover_pinocchio_brute_force(sized, pinocchio_worst):
    g_pin, m_pin = pinocchio_worst
    for name in g_pin:
        basis = sized["basis"][name]
        assert basis["gravity"] >= g_pin[name] * (1 - 1e-9) - 1e-9, (name, basis["gravity"], g_pin[name])
        assert basis["inertia"] >= m_pin[name] * (1 - 1e-9), (name, basis["inertia"], m_pin[name])
        # and no larger than a value some configuration really has (the sampled brute force is within a few %)
        assert basis["inertia"] <= 1.05 * m_pin[name], (name, basis["inertia"], m_pin[name])


def test_torque_limit_rule(sized, pinocchio_worst):
    g_pin, m_pin = pinocchio_worst
    for name, values in sized["joints"].items():
        tau = values["torque_limit"]
        # the margin over the worst gravity (closed form and Pinocchio) and the reference acceleration on top
        assert tau >= MARGIN * CLOSED_FORM[name] + ACCELERATION * (1 + ARMATURE_FRACTION) * m_pin[name], name
        assert tau >= MARGIN * g_pin[name], name
        exact = MARGIN * sized["basis"][name]["gravity"] + ACCELERATION * (1 + ARMATURE_FRACTION) * \
            sized["basis"][name]["inertia"]
        assert exact <= tau <= exact * (1 + 1e-2), (name, tau, exact)  # rounded up to 3 significant digits
        # the servo (Table 2, V_c = 12 V) delivers the torque limit at full voltage
        assert values["motor_constant"] * values["voltage_limit"] >= tau
        assert values["motor_constant"] * values["voltage_limit"] <= tau * (1 + 1e-3)
        # armature = ρ max M_ii; friction a small fraction of the limit; static >= coulomb
        armature = values["gear_ratio"] ** 2 * values["rotor_inertia"]
        assert armature == pytest.approx(ARMATURE_FRACTION * sized["basis"][name]["inertia"], rel=1e-2)
        assert 0 < values["coulomb"] <= 0.05 * tau and values["static"] >= values["coulomb"]
        assert 0 < values["viscous"] * sized["basis"][name]["velocity"] <= 0.05 * tau
    assert sized["joints"]["shoulder"]["torque_limit"] > 120.0  # the shoulder holds 60 N m, twice over


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_arguments_scale_the_sizing(bare, sized):
    stiff = size_actuators(bare, margin=1.5, acceleration=0.5, voltage_limit=24.0, samples=256)
    for name, values in stiff["joints"].items():
        g, m = sized["basis"][name]["gravity"], sized["basis"][name]["inertia"]
        assert values["torque_limit"] == pytest.approx(1.5 * g + 0.5 * 1.5 * m, rel=1e-2), name
        assert values["motor_constant"] == pytest.approx(values["torque_limit"] / 24.0, rel=1e-3)
    loaded = size_actuators(bare, payload=2.0, samples=256)
    extra = G0 * 2.0 * 1.15  # 2 kg at the tool, 1.15 m from the shoulder
    assert loaded["basis"]["shoulder"]["gravity"] == pytest.approx(CLOSED_FORM["shoulder"] + extra, rel=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    ({"margin": 0.5}, "margin must be a finite number >= 1"),
    ({"acceleration": 0.0}, "acceleration must be a finite number > 0 rad/s²"),
    ({"voltage_limit": math.inf}, "voltage_limit must be a finite number > 0 V"),
    ({"payload": -1.0}, "payload must be a finite number >= 0 kg"),
    ({"samples": 0}, "samples must be an integer >= 1"),
])
def test_size_actuators_rejects_bad_arguments(bare, kwargs, match):
    with pytest.raises(ValueError, match=re.escape(match)):
        size_actuators(bare, **kwargs)


def test_joint_without_mass_is_refused():
    text = re.sub(r'<link name="flange_link">.*?</link>', '<link name="flange_link"/>', heavy_arm_urdf(), flags=re.S)
    with pytest.raises(ValueError, match="joint 'flange' of robot .* moves no mass"):
        size_actuators(robot_from_urdf(text), samples=64)


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
@pytest.mark.parametrize("seed, tree", [(0, False), (1, False), (2, True)])
def test_random_urdfs_sized_written_and_loaded(tmp_path, seed, tree):
    """Random chains and trees from urdf_gen (unaligned axes, prismatic and continuous joints, fixed and
    massless links): worst cases at least Pinocchio's brute force, YAML round trip, the default tool frame kept."""
    text = random_chain_urdf(seed, 7 if tree else 5, tree=tree, name=f"arm_{seed}")
    path = write_urdf(tmp_path, text)
    bare_robot = robot_from_urdf(text)
    sized = size_actuators(bare_robot, samples=512)
    g_pin, m_pin = brute_force_pinocchio(text, uniform_in_ranges(bare_robot, 300, seed))
    for name in bare_robot.joint_names:
        assert sized["basis"][name]["gravity"] >= g_pin[name] * (1 - 1e-9) - 1e-9, name
        assert sized["basis"][name]["inertia"] >= m_pin[name] * (1 - 1e-9), name
        assert sized["joints"][name]["torque_limit"] >= MARGIN * g_pin[name], name
    write_actuator_yaml(path, samples=512)
    robot = load_robot(path)
    for i, name in enumerate(robot.joint_names):
        for key, value in sized["joints"][name].items():
            assert float(getattr(robot.actuators, key)[i]) == value, (name, key)
    assert robot.tool_body == bare_robot.tool_body
    torch.testing.assert_close(robot.tool_pos, bare_robot.tool_pos, rtol=0, atol=1e-15)
    torch.testing.assert_close(robot.tool_rot, bare_robot.tool_rot, rtol=0, atol=1e-15)


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_tool_link_when_the_last_link_is_not_on_the_last_body(tmp_path):
    """The loader's default tool is the URDF's last link only when it hangs from the last moving body;
    with the base link written last it is the last joint's child link, and the YAML names that one."""
    base = '  <link name="base"/>\n'
    text = heavy_arm_urdf().replace(base, "").replace("</robot>", base + "</robot>")
    path = write_urdf(tmp_path, text)
    write_actuator_yaml(path, samples=64)
    assert yaml.safe_load(path.with_suffix(".yaml").read_text())["tool_link"] == "flange_link"
    bare_robot, robot = robot_from_urdf(text), load_robot(path)
    assert robot.tool_body == bare_robot.tool_body == 5
    torch.testing.assert_close(robot.tool_pos, bare_robot.tool_pos, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------
# The YAML file
# ---------------------------------------------------------------------------------------------
VALUE_LINE = re.compile(r"^\s*[\w\"'.-]+:\s*[^\s#]")  # key: value (not a mapping header)


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_yaml_every_value_commented(arm_dir):
    text = (arm_dir / "heavy_arm.yaml").read_text()
    value_lines = [line for line in text.splitlines() if VALUE_LINE.match(line)]
    assert len(value_lines) == 1 + 6 * 8  # tool_link + 8 keys per joint
    for line in value_lines:
        assert re.search(r"\S\s+#\s+\S", line), f"value without a comment: {line!r}"
    for line in text.splitlines():
        assert line.startswith("#") or "#" in line, f"line without a comment: {line!r}"
    # units named on each value line
    for key, unit in (("torque_limit", "N m"), ("voltage_limit", "V"), ("motor_constant", "N m / V"),
                      ("rotor_inertia", "kg m^2"), ("viscous", "N m s / rad"), ("coulomb", "N m"), ("static", "N m")):
        lines = [line for line in value_lines if line.strip().startswith(key + ":")]
        assert len(lines) == 6 and all(unit in line.split("#", 1)[1] for line in lines), key


def test_yaml_round_trips_through_load_robot(arm_dir, sized, bare):
    robot = load_robot(arm_dir / "heavy_arm.urdf")
    spec = yaml.safe_load((arm_dir / "heavy_arm.yaml").read_text())
    assert set(spec) == {"tool_link", "joints"} and spec["tool_link"] == "tool"
    act = robot.actuators
    for i, name in enumerate(robot.joint_names):
        for key, value in sized["joints"][name].items():
            assert float(getattr(act, key)[i]) == value, (name, key)
            assert float(spec["joints"][name][key]) == value, (name, key)
    armature = act.gear_ratio**2 * act.rotor_inertia
    torch.testing.assert_close(robot.armature, armature, rtol=1e-15, atol=0)
    # the written tool link is the loader's default tool frame
    assert robot.tool_body == bare.tool_body
    torch.testing.assert_close(robot.tool_pos, bare.tool_pos, rtol=0, atol=1e-15)


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_write_refuses_to_overwrite_and_force_replaces(arm_dir, tmp_path):
    path = tmp_path / "heavy_arm.urdf"
    path.write_text(heavy_arm_urdf())
    written = write_actuator_yaml(path, samples=64)
    assert written == tmp_path / "heavy_arm.yaml"
    written.write_text("joints: {bogus: {gear_ratio: 0}}\n")  # an old, broken YAML
    with pytest.raises(ValueError, match="already exists; pass --force"):
        write_actuator_yaml(path, samples=64)
    assert written.read_text().startswith("joints: {bogus")
    write_actuator_yaml(path, samples=64, force=True)  # sized without reading the old file
    assert load_robot(path).actuators.torque_limit[1] > 120.0
    other = write_actuator_yaml(path, tmp_path / "elsewhere.yaml", samples=64)
    assert other.is_file()


@pytest.mark.parametrize("case, match", [
    ("missing", r"URDF .*nowhere\.urdf does not exist"),
    ("not_urdf", r"give the path of an existing \.urdf file"),
    ("directory", r"URDF .*dir\.urdf is not a file"),
    ("bad_xml", r"URDF .*broken\.urdf: not (valid|well-formed) XML"),
    ("out_suffix", r"must end in \.yaml"),
    ("out_dir_missing", r"directory .*no_such_dir does not exist"),
])
def test_bad_paths_one_line(tmp_path, case, match):
    good = tmp_path / "heavy_arm.urdf"
    good.write_text(heavy_arm_urdf())
    (tmp_path / "dir.urdf").mkdir()
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link name='a'>")
    (tmp_path / "arm.txt").write_text("x")
    args = {
        "missing": (tmp_path / "nowhere.urdf", None),
        "not_urdf": (tmp_path / "arm.txt", None),
        "directory": (tmp_path / "dir.urdf", None),
        "bad_xml": (tmp_path / "broken.urdf", None),
        "out_suffix": (good, tmp_path / "heavy_arm.urdf"),
        "out_dir_missing": (good, tmp_path / "no_such_dir" / "a.yaml"),
    }[case]
    with pytest.raises(ValueError, match=match) as info:
        write_actuator_yaml(*args, samples=64)
    assert "\n" not in str(info.value)
    assert good.read_text() == heavy_arm_urdf()  # never overwritten


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "fnn_torch.model.actuators", *map(str, args)], capture_output=True,
                          text=True)


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_command_line(tmp_path):
    path = tmp_path / "heavy_arm.urdf"
    path.write_text(heavy_arm_urdf())
    run = _cli(path, "--margin", "1.5", "--acceleration", "5", "--samples", "256")
    assert run.returncode == 0, run.stderr
    assert run.stderr.strip() == f"wrote {tmp_path / 'heavy_arm.yaml'}"  # no traceback, no runpy warning
    assert run.stdout == (tmp_path / "heavy_arm.yaml").read_text()
    assert "margin 1.5, reference acceleration 5 rad/s^2" in run.stdout
    shoulder = float(load_robot(path).actuators.torque_limit[1])
    assert 1.5 * CLOSED_FORM["shoulder"] + 5 * 1.5 * SHOULDER_INERTIA <= shoulder <= 128.0  # 127.4 rounded up
    again = _cli(path, "--samples", "256")
    assert again.returncode == 1 and again.stdout == ""
    assert again.stderr.count("\n") == 1 and again.stderr.startswith("error: output ") and "--force" in again.stderr


@pytest.mark.parametrize("argv", [["{tmp}/nowhere.urdf"], ["{arm}", "--margin", "0.5"], ["{arm}", "--margin", "two"],
                                  [], ["{arm}", "--out", "{tmp}/arm.urdf"], ["{arm}", "--bogus"]])
@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_command_line_errors_one_line(tmp_path, capsys, argv):
    from fnn_torch.model.sizing import main

    arm = tmp_path / "heavy_arm.urdf"
    arm.write_text(heavy_arm_urdf())
    argv = [a.format(tmp=tmp_path, arm=arm) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    out, err = capsys.readouterr()
    assert rc == 1 and out == "", (argv, out)
    assert err.count("\n") == 1 and err.startswith("error: "), (argv, err)
    assert not (tmp_path / "heavy_arm.yaml").exists()
    forced = main([str(arm), "--samples", "64", "--force"])
    assert forced == 0 and (tmp_path / "heavy_arm.yaml").is_file()


# ---------------------------------------------------------------------------------------------
# Closed loop: the Table 2 servo holding the stretched arm
# ---------------------------------------------------------------------------------------------
def _hold(robot, seconds=1.0):
    """Computed torque (k_p = 100 /s², critically damped) through the nominal servo inverse, lifting the stretched
    arm from rest 0.02 rad below the pose and holding it; (trajectory, available torque min(K_τ V_c, τ_max))."""
    servo = ServoLoop(kp=10.0, ka=1.2, kv=2.5, voltage_limit=12.0)  # Table 2
    plant = make_plant(robot, mode="servo", servo=servo)
    k_tau = robot.actuators.motor_constant
    controller = TorqueToServo(ComputedTorque(robot, kp=100.0, ki=0.0, dt=2e-3), servo, k_tau)
    T = int(round(seconds / 2e-3)) + 1
    q = torch.tensor(STRETCHED, dtype=torch.float64).expand(T, 1, 6).contiguous()
    ref = Reference(torch.arange(T, dtype=torch.float64) * 2e-3, q, torch.zeros_like(q), torch.zeros_like(q))
    available = torch.minimum(k_tau * servo.voltage_limit, robot.actuators.torque_limit)
    q0 = q[0] + torch.tensor([0.0, 0.02, 0.02, 0.0, 0.0, 0.0], dtype=torch.float64)  # drooping 1° at shoulder and elbow
    return simulate(plant, controller, ref, dt=1e-3, control_dt=2e-3, q0=q0), available


def test_sized_servo_holds_the_arm_where_defaults_fail(arm_dir, bare):
    q_hold = torch.tensor([STRETCHED], dtype=torch.float64)
    sized_robot = load_robot(arm_dir / "heavy_arm.urdf")
    needed = D.gravity_torques(sized_robot, q_hold)[0].abs()  # torque to hold still (armature: no effect at rest)
    run, available = _hold(sized_robot)
    assert torch.all(needed < available)
    assert torch.all(needed[1:3] < 0.6 * available[1:3])  # shoulder and elbow: the margin is there
    # unsaturated from start to end: every torque strictly inside the servo's reach, and the pose held
    assert torch.all(run.tau.abs() < 0.9 * available)
    # what is left is the Coulomb friction computed torque does not compensate: F_c / (M_ii k_p) <= 0.035 rad
    assert float(run.error.abs().max()) <= 0.02 + 1e-12
    assert float(run.error[-1].abs().max()) < 0.02
    assert float(run.error[-1, 0, 1:3].abs().max()) < 5e-3  # shoulder and elbow lifted back to the pose

    # the loader's defaults: K_τ = 1 N m/V, so 12 N m at 12 V against 60 N m of gravity on the shoulder
    assert float(bare.actuators.motor_constant[1]) == 1.0
    needed_bare = D.gravity_torques(bare, q_hold)[0].abs()
    assert needed_bare[1] > 12.0 * 1.0 and needed_bare[2] > 12.0
    run_bare, available_bare = _hold(bare)
    assert float(available_bare[1]) == 12.0
    assert torch.all(run_bare.tau[:, 0, 1].abs()[5:] >= 12.0 - 1e-9)  # pinned at the voltage limit
    assert float(run_bare.error[-1, 0, 1].abs()) > 0.5  # the shoulder falls
