"""Honest tables and scenarios for any arm (issue 9, items 4-6).

* the "lost" bar is the RMSE of not moving at all, checked against its closed form for a sine;
* ``status`` marks lost and saturated joints; ``verdict`` never calls a controller better when
  every one fails, and says when the actuator limit decides — on a plant whose torque limit is
  below the gravity torque it must hold (so no controller can track, by physics, not by ranking);
* home poses, the URDF-limit check of references, the one scenario rule, and run dirs that a
  refused start leaves behind.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from fnn_torch import dynamics, load_robot, make_plant
from fnn_torch.control.controllers import PID, ComputedTorque
from fnn_torch.eval.evaluation import (
    Scenario,
    check_limits,
    evaluate_scenario,
    home_pose,
    scenario_applies,
    scenario_reference,
    standstill_rmse,
    status,
    verdict,
)
from fnn_torch.run.config import robot_dir_name
from fnn_torch.run.rundir import removed_if_left_empty

F64 = torch.float64


def test_standstill_rmse_of_a_sine_is_its_closed_form():
    """q_d = A sin(ωt) held at q_d(0) = 0: RMSE² = A² (1/2 - sin(2ωT) / (4ωT)) over [0, T]."""
    amplitude, omega, horizon = 0.3, 1.7, 6.0
    ref = scenario_reference(Scenario("s", reference={"kind": "sine", "amplitude": amplitude, "omega": omega},
                                      horizon=horizon), 2, 1e-4)
    expected = amplitude * math.sqrt(0.5 - math.sin(2 * omega * horizon) / (4 * omega * horizon))
    got = standstill_rmse(ref)
    assert got.shape == (2,)
    torch.testing.assert_close(got, torch.full((2,), expected, dtype=F64), rtol=2e-4, atol=0)


@pytest.mark.parametrize("metrics, expected", [
    ({"rmse": [0.01, 0.01], "saturation_fraction": [0.0, 0.1]}, "ok"),
    ({"rmse": [0.2, 0.01], "saturation_fraction": [0.0, 0.0]}, "lost j0"),
    ({"rmse": [0.01, 0.01], "saturation_fraction": [0.0, 0.873]}, "saturated 87 % j1"),
    ({"rmse": [0.5, 0.5], "saturation_fraction": [1.0, 0.2]}, "lost j0; saturated 100 % j0; lost j1"),
    ({"rmse": [None, None], "saturation_fraction": [None, None]}, "ok"),
])
def test_status_marks_lost_and_saturated_joints(metrics, expected):
    assert status(metrics, [0.1, 0.1]) == expected


def _result(rmse: dict, states: dict) -> dict:
    return {"scenario": "s", "robot": "r", "status": states,
            "controllers": {n: {"rmse": v, "saturation_fraction": [0.0] * len(v)} for n, v in rmse.items()}}


def test_verdict_never_crowns_a_controller_that_lost():
    every_lost = _result({"fnn": [1.0], "pid": [2.0]}, {"fnn": "lost j0", "pid": "lost j0"})
    assert verdict(every_lost).startswith("Every controller lost the reference")
    assert "better" not in verdict(every_lost).replace("none is better", "")
    fnn_lost = _result({"fnn": [0.5], "pid": [0.9], "ctc": [0.7]}, {"fnn": "lost j0", "pid": "ok", "ctc": "ok"})
    text = verdict(fnn_lost)
    assert text.startswith("Lowest mean RMSE: **ctc**") and "proposed controller lost" in text, text
    fine = _result({"fnn": [0.1], "pid": [0.2]}, {"fnn": "ok", "pid": "ok"})
    assert "Tuned PID / proposed mean RMSE = 2.00: the proposed controller is better." in verdict(fine)


def test_a_torque_limit_below_gravity_is_reported_as_the_actuators_fault():
    """two_link in torque mode whose torque limit is 20 % of the gravity torque at the home pose: by physics
    no controller can hold the arm, so every row must be marked and no controller called better."""
    robot = load_robot("two_link")
    gravity = dynamics.gravity_torques(robot, torch.tensor([math.pi / 2, 0.0], dtype=F64)).abs()
    weak = robot.replace(actuators=robot.actuators.__class__(**{**robot.actuators.__dict__,
                                                                "torque_limit": 0.2 * gravity.max().expand(2)}))
    plant = make_plant(weak, mode="torque", friction=())
    scenario = Scenario("hold", reference={"kind": "sine", "amplitude": 0.05, "omega": 1.0}, horizon=1.0)
    kp = torch.full((2,), 400.0, dtype=F64)
    controllers = {"pid": PID(kp * 2, 0.0, kp / 10, dt=2e-3), "ctc": ComputedTorque(weak, kp=kp, dt=2e-3)}
    q0 = {"q0": torch.tensor([[math.pi / 2, 0.0]], dtype=F64)}  # horizontal: the most gravity torque
    result = evaluate_scenario(scenario, plant, controllers, dt=1e-3, control_dt=2e-3, **q0)
    assert all("saturated" in s and "lost" in s for s in result["status"].values()), result["status"]
    text = verdict(result)
    assert text.startswith("Every controller lost the reference") and "actuator limit decides" in text, text


def test_home_pose_is_the_middle_of_each_joints_limits():
    puma = load_robot("puma560")
    home = home_pose(puma, "mid_range")
    expected = (puma.lower + puma.upper) / 2
    torch.testing.assert_close(home, expected, rtol=0, atol=1e-15)
    assert float(home[1]) == pytest.approx(math.radians((-45 + 225) / 2))  # joint 2: -45 deg .. 225 deg
    assert torch.equal(home_pose(puma, "zero"), torch.zeros(6, dtype=F64))


def test_references_outside_the_urdf_limits_are_refused_naming_the_joint():
    puma = load_robot("puma560")
    big = Scenario("big_sine", reference={"kind": "sine", "amplitude": 1.0, "omega": 1.0}, horizon=2.0)
    with pytest.raises(ValueError, match=r"^scenario big_sine: the reference of joint joint3 reaches "
                                         r"1 rad, beyond its upper limit 0.7854 rad \(URDF\)"):
        scenario_reference(big, 6, 2e-3, robot=puma)
    fast = Scenario("fast", reference={"kind": "sine", "amplitude": 0.1, "omega": 80.0}, horizon=0.5, home="mid_range")
    with pytest.raises(ValueError, match="beyond its velocity limit"):
        scenario_reference(fast, 6, 1e-3, robot=puma)
    about_home = Scenario("ok", reference={"kind": "sine", "amplitude": 1.0, "omega": 1.0}, horizon=2.0,
                          home="mid_range")
    ref = scenario_reference(about_home, 6, 2e-3, robot=puma)
    check_limits(ref, puma, "again")  # the same reference about the home pose stays inside
    torch.testing.assert_close(ref.q[0, 0], home_pose(puma, "mid_range"))


def test_one_rule_for_which_scenarios_apply():
    assert scenario_applies(None, "my_arm") and scenario_applies("two_link", "two_link")
    assert scenario_applies(["puma560", "one_link"], "one_link") and not scenario_applies("two_link", "my_arm")


def test_run_dir_names_use_the_robots_name():
    assert robot_dir_name("/home/me/arms/ur5e.urdf") == "ur5e" and robot_dir_name("two_link") == "two_link"


def test_a_refused_start_leaves_no_empty_directories(tmp_path):
    top, run_dir = tmp_path, tmp_path / "outputs" / "train" / "arm-x" / "time"
    run_dir.mkdir(parents=True)
    with pytest.raises(ValueError), removed_if_left_empty(run_dir, top=top):
        raise ValueError("refused")
    assert not (tmp_path / "outputs").exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "eval.md").write_text("a run's output\n")
    with pytest.raises(ValueError), removed_if_left_empty(kept, top=top):
        raise ValueError("refused")
    assert (kept / "eval.md").is_file(), "a directory with output must never be removed"


def test_scenarios_for_any_arm_apply_to_a_user_arm(tmp_path):
    """The conf/scenario files with robot: null are about each joint's home pose and inside its limits."""
    from omegaconf import OmegaConf

    puma = load_robot("puma560")
    conf = Path(__file__).resolve().parents[1] / "conf" / "scenario"
    names = []
    for path in sorted(conf.glob("*.yaml")):
        cfg = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
        if path.stem == "all" or cfg["robot"] is not None:
            continue
        names.append(path.stem)
        scenario = Scenario(**{k: v for k, v in cfg.items() if k != "grid"})
        scenario_reference(scenario, 6, 2e-3, robot=puma)  # no error: inside puma560's limits
    assert {"arm_sine", "arm_step", "arm_payload", "robustness"} <= set(names)


@pytest.mark.parametrize("override", ["robot.locked={joint2: 0.3, joint3: -0.2}", "+robot.locked.joint2=0.3",
                                      "robot.active=[joint1,joint4,joint5,joint6]"])
def test_locking_works_from_the_command_line(override):
    """robot.locked / robot.active with the URDF's joint names, as a user types them (Hydra overrides)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from fnn_torch.run.config import validate
    from fnn_torch.run.experiment import build_experiment

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose("train", overrides=["robot=puma560", "scenario=arm_sine", override])
    exp = build_experiment(validate(OmegaConf.to_container(cfg, resolve=True)))
    assert "joint2" in exp.locked and "joint2" not in exp.nominal.joint_names
    assert exp.plant.dof == exp.nominal.dof == (4 if "joint3" in override or "active" in override else 5)
