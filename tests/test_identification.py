"""Identification of the nominal model from logs (issue 13 items 2 and 6): fnn_torch.learn.identification, identify.py.

The logs are simulated from a known arm: the two_link URDF as the prior (with geared-arm friction
in its YAML: F_v = 0.2 N m s/rad, F_c = 0.5 N m, F_s = 0.8 N m), the true arm's masses, COMs,
inertias and friction 10-30 % away from it, 0.05° encoder noise, a multi-sine reference tracked by
computed torque on the prior model (torque mode) or through the servo loop of eq. 9 (servo mode,
Stribeck friction). Everything is compared with the true arm's values (not with earlier outputs):

* the regressor is the RNEA (Y π = τ to 1e-10), two_link and puma560;
* identifiable inertials within 5 %, the planar arm's base parameters (closed form) within 5 %,
  viscous and Coulomb friction within 10 %; the held-out fit RMSE no worse than the true model's;
* the written URDF + YAML reload to the identified dynamics (RNEA to 1e-10), and train.py's
  build_experiment accepts them; identify.py end to end, its refusals and one-line config errors;
* computed torque + friction feed-forward with the identified model tracks within 1.2x of the same law on
  the true model (and the prior's does not).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest
import torch
import yaml

from fnn_torch import dynamics, load_robot
from fnn_torch.control.controllers import ComputedTorque, TorqueToServo
from fnn_torch.learn import identification as ident
from fnn_torch.learn.logs import load_logs, record_log, write_log
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.model.friction import FrictionParams, friction_torque
from fnn_torch.schema import ConfigError
from fnn_torch.sim.plant import Plant
from fnn_torch.sim.reference import multisine, time_grid
from fnn_torch.sim.rollout import simulate

REPO = Path(__file__).resolve().parents[1]
NOISE = math.radians(0.05)  # rad, encoder noise (std)
DT = 2e-3  # s, control period = integration step of the simulated logs
SECONDS = 12.0  # s per run
RUNS = 3  # runs (36 s) for the closed-loop target (slow test); the parameter targets are met with one
WINDOW, ORDER = 101, 5  # conf/identify.yaml's differentiator (logs.window, logs.order)
SETTINGS = {"prior_std": 1.0, "tolerance": 0.05, "armature": True, "adam_iterations": 0, "lr": 1e-3,
            "lbfgs_iterations": 100}
FRICTION = {"torque": ("viscous", "coulomb"), "servo": ("viscous", "stribeck")}
L1 = 0.5  # m, two_link's first link (joint2's offset along y)


@pytest.fixture(scope="module")
def arm_dir(tmp_path_factory) -> Path:
    """The prior: two_link.urdf with a YAML whose friction is a geared arm's (identifiable at 0.05° noise)."""
    d = tmp_path_factory.mktemp("arm")
    shutil.copy(str(resources.files("fnn_torch") / "robots" / "two_link.urdf"), d / "arm.urdf")
    spec = yaml.safe_load((resources.files("fnn_torch") / "robots" / "two_link.yaml").read_text())
    for joint in spec["joints"].values():
        joint.update(viscous=0.2, coulomb=0.5, static=0.8)
    (d / "arm.yaml").write_text(yaml.safe_dump(spec))
    return d


@pytest.fixture(scope="module")
def prior(arm_dir):
    return load_robot(arm_dir / "arm.urdf")


@pytest.fixture(scope="module")
def truth(prior):
    """The true arm: every mass, COM, inertia and friction coefficient 10-30 % off the prior."""
    f64 = dict(dtype=torch.float64)
    robot = prior.replace(mass=prior.mass * torch.tensor([1.2, 0.8], **f64),
                          com=prior.com * torch.tensor([1.1, 0.9], **f64)[:, None],
                          inertia=prior.inertia * torch.tensor([1.25, 0.75], **f64)[:, None, None])
    a = prior.actuators
    return dataclasses.replace(robot, actuators=dataclasses.replace(a, viscous=a.viscous * 1.3,
                                                                    coulomb=a.coulomb * 0.8, static=a.static * 1.2))


def exciting_reference(seconds: float, run: int = 0):
    """Three sines per joint, incommensurate frequencies (0.9-6.7 rad/s), up to ±1.75 rad; phases per run."""
    t = time_grid(seconds, DT)
    A = torch.tensor([[0.8, 0.4, 0.2], [1.0, 0.5, 0.25]], dtype=torch.float64)  # rad
    w = torch.tensor([[0.9, 2.3, 5.1], [1.3, 3.1, 6.7]], dtype=torch.float64)  # rad/s
    phi = torch.tensor([[0.0, 1.0, 2.0], [0.5, 2.5, 4.0]], dtype=torch.float64) + 1.3 * run  # rad
    return multisine(t, 1, 2, amplitudes=A, omegas=w, phases=phi)


def controller(model, mode: str, kp: float = 100.0):
    """Computed torque on ``model``; in servo mode through the servo inverse (the YAML's motor constants)."""
    ctc = ComputedTorque(model, kp=kp, dt=DT)
    return ctc if mode == "torque" else TorqueToServo(ctc, ServoLoop(), model.actuators.motor_constant)


def simulate_logs(truth, prior, mode: str, directory: Path, runs: range, suffix: str) -> list:
    """Runs of the true arm under computed torque on the prior, as a logger writes them; the runs read back."""
    plant = Plant(truth, mode=mode, friction=FRICTION[mode], sensor_noise=NOISE)
    # Stribeck friction near q̇ = 0 is stiff (F_s/ε = 48 N m s/rad on joint 2's 0.06 kg m²): 1 ms RK4 steps there
    dt = DT if mode == "torque" else DT / 2
    directory.mkdir(exist_ok=True)
    for k in runs:
        log = record_log(plant, controller(prior, mode), exciting_reference(SECONDS, k), dt=dt, control_dt=DT,
                         seed=1 + k)
        write_log(directory / f"run{k}.{suffix}", log["t"], log["q"], log["u"], joints=prior.joint_names,
                  mode=log["mode"])
    return load_logs(directory, joints=prior.joint_names)


@pytest.fixture(scope="module")
def logs(prior, truth, tmp_path_factory):
    """{mode: (log dir, [LogRun])}: one 12 s run each, torque mode as NPZ, servo mode as CSV."""
    d = tmp_path_factory.mktemp("logs")
    return {mode: (d / mode, simulate_logs(truth, prior, mode, d / mode, range(1), suffix))
            for mode, suffix in (("torque", "npz"), ("servo", "csv"))}


@pytest.fixture(scope="module")
def identified(prior, truth, logs):
    """{mode: Identification} from the logs, the prior's plant structure (mode, friction law)."""
    out = {}
    for mode in ("torque", "servo"):
        plant = Plant(prior, mode=mode, friction=FRICTION[mode])
        fit, val = ident.torque_samples(logs[mode][1], plant, WINDOW, ORDER, held_out=0.2)
        out[mode] = ident.identify(prior, plant, fit, val, SETTINGS, WINDOW, ORDER, truth=truth)
    return out


def states(robot, N: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(N, robot.dof, generator=g, dtype=torch.float64) for _ in range(3)]


# -- the regressor ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["two_link", "puma560"])
@pytest.mark.parametrize("law", [("viscous", "coulomb"), ("viscous", "stribeck")])
def test_regressor_times_parameters_is_the_rnea_plus_friction(name, law):
    robot = load_robot(name)
    q, qd, qdd = states(robot, 64)
    Y = ident.regressor(robot, q, qd, qdd, law, 0.02, 0.05)
    pi = ident.standard_parameters(robot, law)
    assert Y.shape == (64, robot.dof, len(ident.parameter_names(robot, law))) == (64, robot.dof, pi.shape[0])
    a = robot.actuators
    tau = dynamics.inverse_dynamics(robot, q, qd, qdd) + friction_torque(
        law, qd, FrictionParams(a.viscous, a.coulomb, a.static, 0.02, 0.05))
    assert torch.allclose(Y @ pi, tau, rtol=0, atol=1e-10 * float(tau.abs().max()))


@pytest.mark.parametrize("name", ["two_link", "puma560"])
def test_regressor_at_rest_is_the_mass_matrix_times_qdd(name):
    """``qd=None``: the regressor of M(q) q̈ alone (design's second part), against the CRBA's M q̈."""
    robot = load_robot(name)
    q, _, qdd = states(robot, 40, seed=2)
    law = ("viscous", "stribeck")
    Y = ident.regressor(robot, q, None, qdd, law, 0.02, 0.05)
    pi = ident.standard_parameters(robot, law)
    want = (dynamics.mass_matrix(robot, q) @ qdd[..., None])[..., 0]
    assert torch.allclose(Y @ pi, want, rtol=0, atol=1e-10 * float(want.abs().max()))


def test_identifiability_covariance_equals_the_lag_sum():
    """The Bartlett-weighted covariance by moving sums equals Newey-West's sum over lags, written out."""
    g = torch.Generator().manual_seed(4)
    for N, lags in ((400, 25), (20, 40)):
        A = torch.randn(2 * N, 6, generator=g, dtype=torch.float64)
        A[:, 5] = A[:, 4]  # a direction the data do not see
        r = torch.cumsum(torch.randn(2 * N, generator=g, dtype=torch.float64), 0)  # correlated in time
        U, S, Vh = torch.linalg.svd(A, full_matrices=False)
        D = S > 1e-10 * S[0]
        h = (((U[:, D] * r[:, None]).reshape(-1, 2, int(D.sum())).sum(1) / S[D]) @ Vh[D]).T  # (P, N)
        want = h @ h.T
        for lag in range(1, min(lags, N - 1) + 1):
            c = h[:, :-lag] @ h[:, lag:].T
            want = want + (1 - lag / (lags + 1)) * (c + c.T)
        rel, _, cov = ident._relative_std(A, torch.linalg.qr(A, mode="r").R, r, 2, lags)
        assert torch.allclose(cov, want, rtol=0, atol=1e-12 * float(want.abs().max()))
        assert bool(torch.isinf(rel[4:]).all()) and bool(torch.isfinite(rel[:4]).all())


def test_acceleration_kernel_reproduces_the_savitzky_golay_second_derivative():
    from fnn_torch.learn.logs import savgol_coefficients

    K = ident.acceleration_kernel(WINDOW, ORDER)
    c2 = savgol_coefficients(WINDOW, ORDER, 2)
    second_difference = torch.tensor([1.0, -2.0, 1.0], dtype=torch.float64)
    assert torch.allclose(torch.nn.functional.conv1d(K.view(1, 1, -1), second_difference.view(1, 1, -1),
                                                     padding=2).flatten(), c2, atol=1e-15)
    assert float(K.sum()) == pytest.approx(1.0, abs=1e-12)


# -- parameters against the true arm --------------------------------------------------------------
def base_parameters(pi: torch.Tensor, names: list[str]) -> dict[str, float]:
    """The planar 2R arm's identifiable combinations (closed form, two_link.urdf's docstring, axes along x):
    i_o,1 + m_2 l_1² + armature_1 about joint 1, and the first moment h_y,1 + m_2 l_1 of gravity on joint 1."""
    p = dict(zip(names, pi.tolist()))
    return {"ixx1 + m2 l1^2 + a1": p["joint1.ixx"] + p["joint2.m"] * L1**2 + p["joint1.armature"],
            "hy1 + m2 l1": p["joint1.hy"] + p["joint2.m"] * L1}


@pytest.mark.parametrize("mode", ["torque", "servo"])
def test_identified_parameters_match_the_true_arm(mode, identified, truth):
    res = identified[mode]
    true = ident.standard_parameters(truth, FRICTION[mode])
    names = res.names
    idx = {name: k for k, name in enumerate(names)}
    # what a planar arm with excitation must identify, and what it cannot
    for name in ("joint2.hy", "joint2.ixx", "joint1.viscous", "joint2.viscous", "joint1.coulomb", "joint2.coulomb"):
        assert bool(res.identifiable[idx[name]]), (name, float(res.rel_std[idx[name]]))
    for name in ("joint1.m", "joint2.m", "joint1.iyy", "joint2.izz", "joint1.armature"):
        assert not bool(res.identifiable[idx[name]]), name
    n_inertial = 10 * truth.n_bodies + truth.dof
    for k in torch.nonzero(res.identifiable[:n_inertial]).flatten().tolist():
        err = float(res.identified[k] - true[k])
        ref = abs(float(true[k])) if abs(float(true[k])) > 0 else float(res.scale[k])
        assert abs(err) <= 0.05 * ref, (names[k], float(res.identified[k]), float(true[k]))
    got, want = base_parameters(res.identified, names), base_parameters(true, names)
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=0.05), key
    for name in ("joint1.viscous", "joint2.viscous", "joint1.coulomb", "joint2.coulomb"):
        assert float(res.identified[idx[name]]) == pytest.approx(float(true[idx[name]]), rel=0.10), name
    # the identified robot is physical and carries the identified friction in its actuators
    assert bool((res.robot.mass > 0).all())
    assert bool((torch.linalg.eigvalsh(res.robot.inertia) >= 0).all())
    a = res.robot.actuators
    assert bool((a.viscous >= 0).all() and (a.coulomb >= 0).all() and (a.static >= a.coulomb).all())


@pytest.mark.parametrize("mode", ["torque", "servo"])
def test_base_parameters_are_the_closed_form_combinations(mode, identified, truth):
    """The automatic base parameters of the planar 2R arm are its closed-form combinations (axis x, l_1 = 0.5 m),
    one per informative direction; the claimed ones are within 5 % of the true arm's."""
    res = identified[mode]
    base = res.base
    assert len(base.names) == int((res.singular_values > 1e-10 * res.singular_values[0]).sum())
    assert "joint1.ixx + 0.25 joint2.m + 1 joint1.armature" in base.names
    assert "joint1.hy + 0.5 joint2.m" in base.names
    true = ident.standard_parameters(truth, FRICTION[mode])
    closed = base_parameters(true, res.names)
    for name, key in (("joint1.ixx + 0.25 joint2.m + 1 joint1.armature", "ixx1 + m2 l1^2 + a1"),
                      ("joint1.hy + 0.5 joint2.m", "hy1 + m2 l1")):
        k = base.names.index(name)
        assert float(base.T[k] @ true) == pytest.approx(closed[key], rel=1e-12)
        assert bool(base.identifiable[k]), name
    beta, beta_true = base.T @ res.identified, base.T @ true
    for k in torch.nonzero(base.identifiable).flatten().tolist():
        if "static" in base.names[k]:
            continue  # the Stribeck level: reported, not held to the 5 % (module docstring)
        if abs(float(beta_true[k])) > 1e-9:
            assert float(beta[k]) == pytest.approx(float(beta_true[k]), rel=0.05), base.names[k]


@pytest.mark.slow
def test_puma560_base_parameters_within_5_percent(tmp_path):
    """A 6-joint arm: no single link inertial is identifiable, but the base parameters are (2 runs × 12 s,
    inertials 1.2× and friction 1.3× the URDF's, 0.05° noise). Measured: 26 of 52 claimed, inertial
    combinations within 2.6 % (3 runs; README)."""
    from fnn_torch.sim.plant import randomize_plant
    from fnn_torch.sim.reference import random_smooth

    prior = load_robot("puma560")
    plant = Plant(prior, mode="torque", sensor_noise=NOISE)
    one = torch.ones(1, dtype=torch.float64)
    true_plant = randomize_plant(plant, 1, values={"inertia_scale": 1.2 * one, "friction_scale": 1.3 * one})
    for k in range(2):
        ref = random_smooth(time_grid(SECONDS, DT), 1, 6, amplitude=0.6, bandwidth=1.0, n_components=6, seed=k)
        log = record_log(true_plant, ComputedTorque(prior, kp=100.0, dt=DT), ref, dt=DT / 2, control_dt=DT, seed=k)
        write_log(tmp_path / f"run{k}.npz", log["t"], log["q"], log["u"], joints=prior.joint_names, mode="torque")
    fit, val = ident.torque_samples(load_logs(tmp_path, joints=prior.joint_names), plant, WINDOW, ORDER, held_out=0.2)
    res = ident.identify(prior, plant, fit, val, SETTINGS, WINDOW, ORDER)
    nb, n = prior.n_bodies, prior.dof
    true = res.prior.clone()
    true[:10 * nb] *= 1.2  # masses, first moments and inertias (armature unchanged)
    true[10 * nb + n:] *= 1.3  # friction
    beta, beta_true = res.base.T @ res.identified, res.base.T @ true
    claimed = torch.nonzero(res.base.identifiable).flatten().tolist()
    inertial = [k for k in claimed if "armature" not in res.base.names[k] and "viscous" not in res.base.names[k]
                and "coulomb" not in res.base.names[k] and abs(float(beta_true[k])) > 1e-3]
    assert len(inertial) >= 4, [res.base.names[k] for k in claimed]
    for k in claimed:
        if abs(float(beta_true[k])) > 1e-3:
            tol = 0.10 if "viscous" in res.base.names[k] or "coulomb" in res.base.names[k] else 0.05
            assert float(beta[k]) == pytest.approx(float(beta_true[k]), rel=tol), res.base.names[k]


@pytest.mark.parametrize("mode", ["torque", "servo"])
def test_held_out_fit_is_as_good_as_the_true_model(mode, identified):
    rm = identified[mode].rmse
    for j in range(2):
        assert rm["held_out"]["identified"][j] <= 1.05 * rm["held_out"]["true"][j]
        assert rm["held_out"]["identified"][j] < 0.5 * rm["held_out"]["prior"][j]
    assert identified[mode].samples["held_out"] > 0.15 * identified[mode].samples["train"]


# -- closed loop: the target ---------------------------------------------------------------
class FrictionCompensated:
    """Computed torque on a model plus the model's friction at the reference velocity:
    ``τ = M̂(q) f' + ĥ(q, q̇) + F̂(q̇_d)``: every identified parameter enters the control law."""

    def __init__(self, model, kp: float, ki: float = 0.0):
        self.ctc = ComputedTorque(model, kp=kp, ki=ki, dt=DT)
        a = model.actuators
        self.friction = FrictionParams(a.viscous, a.coulomb, a.static)
        self.dof, self.dt = model.dof, DT

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu"):
        return self.ctc.init_state(batch_shape, dtype=dtype, device=device)

    def __call__(self, state, ref, meas):
        tau, state, info = self.ctc(state, ref, meas)
        return tau + friction_torque(FRICTION["torque"], ref[1], self.friction), state, info


def eval_reference():
    """4 s, other frequencies and phases than the logs' excitation."""
    t = time_grid(4.0, DT)
    A = torch.tensor([[0.6, 0.3], [0.7, 0.2]], dtype=torch.float64)  # rad
    w = torch.tensor([[1.7, 4.3], [2.1, 5.9]], dtype=torch.float64)  # rad/s
    return multisine(t, 1, 2, amplitudes=A, omegas=w, phases=torch.tensor([[0.3, 0.0], [1.1, 2.0]]))


def closed_loop_rmse(truth, models: dict) -> dict:
    """RMSE (rad) of computed torque + friction feed-forward (k_p = 400 1/s², conf/controller/ctc.yaml) on each
    model, driving the true noisy plant along :func:`eval_reference`."""
    plant = Plant(truth, mode="torque", friction=FRICTION["torque"], sensor_noise=NOISE)
    ref = eval_reference()
    return {name: float(simulate(plant, FrictionCompensated(model, kp=400.0), ref, dt=DT, control_dt=DT,
                                 seed=3).error.pow(2).mean().sqrt()) for name, model in models.items()}


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_identification_removes_the_model_error_of_the_prior_in_closed_loop(identified, prior, truth):
    """From one 12 s run: closed-loop RMSE with the identified model ≤ 1.2x with the true model (the issue's
    target), and its excess over the true model's under 2 % of the prior's. The true model's RMSE is the noise
    floor (about 0.2 mrad), where a torque error of a few mN m shows: the ratio moves by ±20 % with the
    differentiator's settings (81/3: 1.2 on 36 s of logs), the excess stays under 1 % of the prior's."""
    rmse = closed_loop_rmse(truth, {"true": truth, "identified": identified["torque"].robot, "prior": prior})
    print(f"closed-loop RMSE (rad), 12 s of logs: {rmse}; identified/true {rmse['identified'] / rmse['true']:.3f}")
    assert rmse["identified"] <= 1.2 * rmse["true"], rmse
    assert rmse["identified"] - rmse["true"] <= 0.02 * (rmse["prior"] - rmse["true"]), rmse


@pytest.mark.slow
def test_model_based_control_with_the_identified_model_tracks_like_with_the_true_model(logs, prior, truth):
    """The same target from 36 s of logs (3 runs): closed-loop RMSE with the identified model ≤ 1.2x with the
    true model (torque mode, the true noisy plant, :func:`eval_reference`)."""
    runs = logs["torque"][1] + simulate_logs(truth, prior, "torque", logs["torque"][0].parent / "torque3",
                                             range(1, RUNS), "npz")
    plant = Plant(prior, mode="torque", friction=FRICTION["torque"])
    fit, val = ident.torque_samples(runs, plant, WINDOW, ORDER, held_out=0.2)
    model = ident.identify(prior, plant, fit, val, SETTINGS, WINDOW, ORDER).robot
    rmse = closed_loop_rmse(truth, {"true": truth, "identified": model, "prior": prior})
    print(f"closed-loop RMSE (rad), 36 s of logs: {rmse}; identified/true {rmse['identified'] / rmse['true']:.3f}, "
          f"prior/true {rmse['prior'] / rmse['true']:.3f}")
    assert rmse["identified"] <= 1.2 * rmse["true"], rmse
    assert rmse["prior"] > 1.2 * rmse["true"], rmse  # the check can tell a wrong model


# -- the written model -----------------------------------------------------------------------------
def test_written_urdf_and_yaml_reload_to_the_identified_dynamics(identified, arm_dir, tmp_path):
    res = identified["servo"]
    urdf = ident.write_identified(res.robot, tmp_path, arm_dir / "arm.urdf", stem="arm")
    back = load_robot(urdf)
    assert back.joint_names == res.robot.joint_names
    q, qd, qdd = states(back, 32, seed=5)
    tau = dynamics.inverse_dynamics(res.robot, q, qd, qdd)
    assert torch.allclose(dynamics.inverse_dynamics(back, q, qd, qdd), tau, rtol=0, atol=1e-10)
    for key in ("viscous", "coulomb", "static", "motor_constant", "torque_limit", "voltage_limit"):
        assert torch.allclose(getattr(back.actuators, key), getattr(res.robot.actuators, key), rtol=1e-12), key
    assert torch.allclose(back.armature, res.robot.armature, rtol=0, atol=1e-15)
    assert torch.allclose(back.tool_pos, res.robot.tool_pos) and back.tool_body == res.robot.tool_body
    with pytest.raises(ValueError, match="already exists"):
        ident.write_identified(res.robot, tmp_path, arm_dir / "arm.urdf", stem="arm")


def test_writer_round_trips_a_3d_arm_with_merged_fixed_links(tmp_path):
    """puma560 (rotated joint frames, fixed links merged, armature): written and reloaded, the same dynamics."""
    robot = load_robot("puma560")
    src = Path(str(resources.files("fnn_torch") / "robots" / "puma560.urdf"))
    back = load_robot(ident.write_identified(robot, tmp_path, src, stem="puma"))
    q, qd, qdd = states(robot, 32, seed=7)
    assert torch.allclose(dynamics.inverse_dynamics(back, q, qd, qdd), dynamics.inverse_dynamics(robot, q, qd, qdd),
                          rtol=0, atol=1e-10)
    assert torch.allclose(back.armature, robot.armature, rtol=1e-12)


def test_train_build_experiment_accepts_the_identified_model(identified, arm_dir, tmp_path):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from fnn_torch.run.config import validate
    from fnn_torch.run.experiment import build_experiment

    urdf = ident.write_identified(identified["torque"].robot, tmp_path, arm_dir / "arm.urdf", stem="arm")
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=["robot=urdf", f"robot.name={urdf}", "trainer=smoke", "plant=torque",
                                          "scenario=arm_sine"])
    exp = build_experiment(validate(OmegaConf.to_container(cfg, resolve=True)))
    q, qd, qdd = states(exp.nominal, 8, seed=9)
    assert torch.allclose(dynamics.inverse_dynamics(exp.nominal, q, qd, qdd),
                          dynamics.inverse_dynamics(identified["torque"].robot, q, qd, qdd), rtol=0, atol=1e-10)


# -- identify.py ----------------------------------------------------------------------------------
def _script():
    spec = importlib.util.spec_from_file_location("identify_script", REPO / "identify.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _config(**changes) -> dict:
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    overrides = ["data=logs/run.csv", *(f"{k}={v}" for k, v in changes.items())]
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        return OmegaConf.to_container(compose("identify", overrides=overrides), resolve=True)


@pytest.mark.parametrize("changes, message", [
    ({"identify.prior_std": -1.0}, "config key identify.prior_std is -1.0; allowed: a finite number > 0"),
    ({"identify.tolerance": 0}, "config key identify.tolerance is 0.0; allowed: a finite number > 0"),
    ({"identify.lbfgs_iterations": -3}, "config key identify.lbfgs_iterations is -3; allowed: an integer >= 0"),
    ({"identify.armature": "maybe"}, "config key identify.armature"),
    ({"logs.window": 80}, "config key logs.window is 80; allowed: an odd number of samples >= 5"),
    ({"logs.order": 101}, "config key logs.order is 101; allowed: an integer in [2, logs.window)"),
    ({"logs.held_out": 1.0}, "config key logs.held_out is 1.0; allowed: a fraction in [0, 1)"),
    ({"plant.payload": 1.0}, "config key plant.payload is 1.0; allowed: 0"),
    ({"plant.mode": "hydraulic"}, "config key plant.mode is 'hydraulic'; allowed: one of servo, torque"),
    ({"+bogus": 1}, "config key bogus is unknown"),
])
def test_bad_config_values_are_one_line_errors(changes, message):
    script = _script()
    with pytest.raises(ConfigError) as err:
        script.check(_config(**changes))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_bad_identify_section_is_a_one_line_error_in_the_library():
    with pytest.raises(ConfigError, match=r"^config key identify.lr is 0.0; allowed: a finite number > 0$"):
        ident.check_settings({**SETTINGS, "lr": 0.0})
    with pytest.raises(ConfigError, match="config key identify.bogus is unknown"):
        ident.check_settings({**SETTINGS, "bogus": 1})


def _identify(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, "identify.py", *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)


def test_identify_script_writes_the_model_report_and_refuses_to_overwrite(logs, arm_dir, truth, tmp_path):
    (tmp_path / "truth").mkdir()
    true_urdf = ident.write_identified(truth, tmp_path / "truth", arm_dir / "arm.urdf", stem="true_arm")
    out = tmp_path / "run"
    args = (f"data={logs['torque'][0] / 'run0.npz'}", "robot=urdf", f"robot.name={arm_dir / 'arm.urdf'}",
            f"truth={true_urdf}", f"hydra.run.dir={out}")
    done = _identify(*args)
    assert done.returncode == 0, done.stderr
    for name in ("arm.urdf", "arm.yaml", "identification.json", "report.md", ".hydra/config.yaml"):
        assert (out / name).is_file(), name
    result = json.loads((out / "identification.json").read_text())
    params = {p["name"]: p for p in result["parameters"]}
    assert params["joint2.ixx"]["identifiable"] and not params["joint1.m"]["identifiable"]
    assert params["joint2.ixx"]["identified"] == pytest.approx(params["joint2.ixx"]["true"], rel=0.05)
    assert len(result["rmse"]["held_out"]["identified"]) == 2
    assert "| joint2.ixx |" in (out / "report.md").read_text()
    again = _identify(*args)
    assert again.returncode == 1 and "already holds an identification" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1
    bad = _identify("data=/no/such/log.csv", "robot=two_link", f"hydra.run.dir={tmp_path / 'bad'}")
    assert bad.returncode == 1 and bad.stderr.startswith("error: config key data")
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()

