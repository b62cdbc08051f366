"""Measured logs (``data=``): the format, its checks, the Savitzky–Golay differentiator, stage 1 from logs.

* the differentiator equals scipy.signal.savgol_filter inside the run and differentiates a cubic
  exactly (an independent closed form);
* CSV and NPZ round-trip, columns by joint name or index, a directory is several runs;
* every bad log (missing column, non-monotonic or non-uniform time, NaN, text, bad shapes) fails
  with one line naming the file and the row;
* logs simulated from the Table 2 servo with 0.05° encoder noise give the FF-NN of the model:
  its eq. 10 coefficients within 2 % of the FF-NN fitted on the model's own inverse (stage 1);
* ``train.py data=`` runs end to end, records the held-out RMSE, and refuses bad logs up front.
"""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scipy.signal import savgol_filter

from fnn_torch.control.controllers import PID
from fnn_torch.control.registry import build_ffnn
from fnn_torch.learn.logs import (
    LogError,
    LogRun,
    load_logs,
    record_log,
    samples,
    savgol_coefficients,
    smooth,
    write_log,
)
from fnn_torch.learn.training import fit_ffnn
from fnn_torch.run.checkpoint import load_checkpoint
from fnn_torch.run.config import ConfigError, validate
from fnn_torch.run.experiment import build_experiment
from fnn_torch.run.stages import _model_samples, log_samples
from fnn_torch.sim.reference import make_reference, time_grid

REPO = Path(__file__).resolve().parents[1]
NOISE = math.radians(0.05)  # the 0.05° encoder noise, rad


def grid(n, dt=0.002):
    return torch.arange(n, dtype=torch.float64) * dt


# -- the differentiator ---------------------------------------------------------------------------
@pytest.mark.parametrize("window,order", [(5, 2), (21, 3), (31, 4)])
def test_savgol_equals_scipy_inside_the_run(window, order):
    x = torch.randn(300, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(window))
    m = smooth(LogRun(Path("x.csv"), grid(300), x, x), window, order)
    half = window // 2
    for d, ours in enumerate((m.q, m.qd, m.qdd)):
        ref = savgol_filter(x.numpy(), window, order, deriv=d, delta=0.002, axis=0)[half:-half]
        assert np.abs(ours.numpy() - ref).max() <= 1e-10 * np.abs(ref).max()  # scipy's weights are good to ~3e-13
    assert torch.equal(m.t, grid(300)[half:-half]) and torch.equal(m.u_raw, x[half:-half])
    assert torch.equal(m.u, m.q)  # the inputs go through the same smoothing filter as the positions


def _exact_weights(window, order, deriv):
    """The Savitzky–Golay weights in exact rational arithmetic: d! · row d of (AᵀA)⁻¹Aᵀ, A_ip = k_i^p."""
    m, n = window // 2, order + 1
    A = [[Fraction(k) ** p for p in range(n)] for k in range(-m, m + 1)]
    M = [[sum(a[r] * a[c] for a in A) for c in range(n)] + [Fraction(int(r == c)) for c in range(n)] for r in range(n)]
    for c in range(n):  # Gauss-Jordan on [AᵀA | I]
        M[c] = [x / M[c][c] for x in M[c]]
        for r in range(n):
            if r != c:
                M[r] = [x - M[r][c] * y for x, y in zip(M[r], M[c])]
    inverse_row = [M[deriv][n + j] for j in range(n)]
    return [float(math.factorial(deriv) * sum(w * a[j] for j, w in enumerate(inverse_row))) for a in A]


@pytest.mark.parametrize("window,order", [(5, 2), (31, 4), (51, 3)])
def test_savgol_weights_equal_exact_rational_weights(window, order):
    for d in range(3):
        exact = torch.tensor(_exact_weights(window, order, d), dtype=torch.float64)
        ours = savgol_coefficients(window, order, d)
        assert float((ours - exact).abs().max()) <= 1e-15 * float(exact.abs().max()) * window


def test_savgol_differentiates_a_cubic_exactly():
    t = grid(200, 0.01)
    q = (0.3 - 0.5 * t + 2.0 * t**2 - 0.7 * t**3)[:, None]
    m = smooth(LogRun(Path("x.csv"), t, q, q), 11, 3)
    tt = m.t[:, None]
    torch.testing.assert_close(m.qd, -0.5 + 4.0 * tt - 2.1 * tt**2, rtol=0, atol=1e-10)
    torch.testing.assert_close(m.qdd, 4.0 - 4.2 * tt, rtol=0, atol=1e-8)


def test_correlate_of_a_long_signal_equals_numpys():
    """Long signals go through the FFT: the same valid-part correlation as numpy's, to rounding."""
    from fnn_torch.learn.logs import correlate

    x = torch.randn(60000, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)  # past the FFT size
    w = savgol_coefficients(101, 5, 2)
    got = correlate(x, w)
    for j in range(3):
        want = np.correlate(x[:, j].numpy(), w.numpy(), mode="valid")
        assert np.abs(got[:, j].numpy() - want).max() <= 1e-12 * np.abs(want).max()


def test_savgol_coefficients_refuse_bad_settings():
    with pytest.raises(ValueError, match="order"):
        savgol_coefficients(5, 5, 0)
    with pytest.raises(ValueError, match="odd"):
        savgol_coefficients(6, 2, 0)


# -- the format -----------------------------------------------------------------------------------
def _arrays(n=50, dof=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return grid(n), torch.randn(n, dof, generator=g, dtype=torch.float64), torch.randn(n, dof, generator=g,
                                                                                       dtype=torch.float64)


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_round_trip(tmp_path, suffix):
    t, q, u = _arrays()
    qd = 2 * q
    write_log(tmp_path / f"a{suffix}", t, q, u, qd=qd, joints=("shoulder", "elbow"))
    (run,) = load_logs(tmp_path / f"a{suffix}", joints=("shoulder", "elbow"))
    for a, b in ((run.t, t), (run.q, q), (run.u, u), (run.qd, qd)):
        assert torch.equal(a, b)  # %.17g text is exact for float64


def test_csv_columns_by_index_other_columns_ignored_and_comments(tmp_path):
    path = tmp_path / "a.csv"
    path.write_text("# logged on the bench\nt,temp,q_0,q_1,u_0,u_1\n0,20,1,2,3,4\n0.5,21,5,6,7,8\n1.0,22,9,10,11,12\n")
    (run,) = load_logs(path, joints=("a", "b"))
    assert run.qd is None
    assert run.q.tolist() == [[1, 2], [5, 6], [9, 10]] and run.u[:, 1].tolist() == [4, 8, 12]


def test_npz_columns_follow_its_joint_names(tmp_path):
    t, q, u = _arrays(20)
    write_log(tmp_path / "a.npz", t, q, u, joints=("elbow", "shoulder"))
    (run,) = load_logs(tmp_path / "a.npz", joints=("shoulder", "elbow"))
    assert torch.equal(run.q, q.flip(-1)) and torch.equal(run.u, u.flip(-1)) and run.joints == ("shoulder", "elbow")
    with pytest.raises(LogError, match=r"a\.npz: its joints \['elbow', 'shoulder'\] are not the robot's \['a', 'b'\]"):
        load_logs(tmp_path / "a.npz", joints=("a", "b"))


def test_a_directory_is_several_runs_differentiated_apart(tmp_path):
    t, q, u = _arrays(60)
    write_log(tmp_path / "b.npz", t, q + 100.0, u)  # a jump between the runs must not leak into derivatives
    write_log(tmp_path / "a.csv", t, q, u)
    runs = load_logs(tmp_path)
    assert [r.path.name for r in runs] == ["a.csv", "b.npz"]
    fit, held = samples(runs, 11, 3, held_out=0.25)
    per_run = 60 - 10
    assert fit.t.shape[0] + held.t.shape[0] == 2 * per_run
    assert held.t.shape[0] == 2 * round(0.25 * per_run)
    assert float(fit.qd.abs().max()) < 1e3  # a derivative across the 100 rad jump would be ~ 1e4 rad/s


# -- bad logs: one line naming the file and the row ----------------------------------------------
CSV_HEAD = "t,q_0,u_0\n"


@pytest.mark.parametrize("body,match", [
    ("t,q_0\n0,1\n0.1,2\n", r"a\.csv: missing columns .*u_0"),
    ("q_0,u_0\n1,2\n", r"a\.csv, row 1: missing column t"),
    (CSV_HEAD + "0,1,2\n0.1,1,2\n0.1,1,2\n", r"a\.csv, row 4: time 0\.1 s does not increase"),
    (CSV_HEAD + "0,1,2\n0.1,nan,2\n", r"a\.csv, row 3: column q_0 is nan"),
    (CSV_HEAD + "0,1,2\n0.1,1,inf\n", r"a\.csv, row 3: column u_0 is inf"),
    (CSV_HEAD + "0,1,2\n0.1,oops,2\n", r"a\.csv, row 3: column q_0 is 'oops', not a number"),
    (CSV_HEAD + "0,1,2\n0.1,1\n", r"a\.csv, row 3: 2 values"),
    (CSV_HEAD + "0,1,2\n0.1,1,2\n0.2,1,2\n0.4,1,2\n0.5,1,2\n", r"a\.csv, row 5: sampling step 0\.2 s differs"),
    ("", r"a\.csv: empty file"),
])
def test_bad_csv_names_file_and_row(tmp_path, body, match):
    (tmp_path / "a.csv").write_text(body)
    with pytest.raises(LogError, match=match) as info:
        load_logs(tmp_path / "a.csv", dof=1)
    assert "\n" not in str(info.value)


def test_bad_npz_names_file_and_row(tmp_path):
    t, q, u = _arrays(10, 1)
    np.savez(tmp_path / "a.npz", t=t.numpy(), q=q.numpy())
    with pytest.raises(LogError, match=r"a\.npz: missing array 'u'"):
        load_logs(tmp_path / "a.npz")
    q[7, 0] = float("nan")
    np.savez(tmp_path / "a.npz", t=t.numpy(), q=q.numpy(), u=u.numpy())
    with pytest.raises(LogError, match=r"a\.npz, row 7: q is \[nan\]"):
        load_logs(tmp_path / "a.npz")
    np.savez(tmp_path / "a.npz", t=t.numpy(), q=np.zeros((10, 2)), u=np.zeros((10, 2)))
    with pytest.raises(LogError, match=r"a\.npz: q has 2 columns, the robot 3 joint\(s\) \(too few joints\); "
                                       r"q must have shape \(10, 3\)"):
        load_logs(tmp_path / "a.npz", dof=3)
    (tmp_path / "b.npz").write_text("not a zip")
    with pytest.raises(LogError, match=r"b\.npz: not a readable NPZ"):
        load_logs(tmp_path / "b.npz")


def test_bad_paths_and_short_runs(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        load_logs(tmp_path / "missing.csv")
    with pytest.raises(LogError, match=r"no \.csv or \.npz files"):
        load_logs(tmp_path)
    (tmp_path / "a.txt").write_text("")
    with pytest.raises(LogError, match="unknown format '.txt'"):
        load_logs(tmp_path / "a.txt")
    t, q, u = _arrays(8, 1)
    write_log(tmp_path / "a.csv", t, q, u)
    with pytest.raises(LogError, match=r"a\.csv: 8 rows, fewer than the differentiator's window of 11"):
        samples(load_logs(tmp_path / "a.csv"), 11, 3)
    with pytest.raises(LogError, match="no qd_<j> columns"):
        samples(load_logs(tmp_path / "a.csv"), 5, 2, velocity="measured")


# -- stage 1 from logs ----------------------------------------------------------------------------
def _config(*overrides):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides))
    return validate(OmegaConf.to_container(cfg, resolve=True))


def _servo_log(exp, path, seconds=12.0, seed=3):
    """A bench log of the Table 2 servo: a PID tracking a random smooth reference, 0.05° encoder noise."""
    plant = exp.plant
    t = time_grid(seconds, exp.control_dt)
    ref = make_reference("random_smooth", t, batch=1, dof=exp.dof, amplitude=0.4, bandwidth=1.5, n_components=6,
                         seed=seed)
    pid = PID(kp=2.0, kd=0.05, dof=exp.dof, dt=exp.control_dt, feedforward="position")
    log = record_log(plant, pid, ref, dt=0.001, control_dt=exp.control_dt, seed=seed)
    return write_log(path, log["t"], log["q"], log["u"], joints=exp.nominal.joint_names, mode=log["mode"])


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_ffnn_from_logs_matches_the_ffnn_from_the_model(tmp_path):
    """The paper's stage 1 on the bench: eq. 10's c = [1, k_v/k_p, J/k_p] from noisy logs, within 2 %."""
    config = _config("robot=one_link", "scenario=experiment_sine", f"plant.sensor_noise={NOISE}",
                     f"data={tmp_path}")
    exp = build_experiment(config)
    _servo_log(exp, tmp_path / "run0.csv")
    fit, held_out = log_samples(exp)
    section = config["controller"]["ffnn"]

    def fitted(q, qd, qdd, target):
        scale = torch.stack([q, qd, qdd], -1).std(0)
        net = build_ffnn(section, exp.dof, input_scale=scale, output_scale=target.std(0), seed=0)
        fit_ffnn(net, (q, qd, qdd), target, 4000, lr=0.01, batch_size=256, seed=0)
        return net.effective_coefficients()[0].detach()

    from_logs = fitted(fit.q, fit.qd, fit.qdd, fit.u)
    from_model = fitted(*_model_samples(exp))
    servo, k_tau, J = exp.plant.servo, float(exp.nominal.actuators.motor_constant[0]), 0.149  # one_link.urdf
    kp, kv = k_tau * servo.ka * servo.kp, k_tau * servo.ka * servo.kv
    eq10 = torch.tensor([1.0, kv / kp, J / kp], dtype=torch.float64)
    # the model's own FF-NN is eq. 10 up to friction (Coulomb and Stribeck, linearised, add 2.4 % to k_v/k_p)
    assert torch.allclose(from_model, eq10, rtol=0.03), (from_model, eq10)
    rel = (from_logs - from_model).abs() / from_model.abs()
    assert float(rel.max()) <= 0.02, (from_logs, from_model, rel)
    assert held_out is not None and held_out.t.shape[0] > 1000


def test_saturated_samples_are_left_out(tmp_path):
    config = _config("robot=one_link", "scenario=experiment_sine", f"data={tmp_path}")
    exp = build_experiment(config)
    t = grid(400)
    q = 0.1 * torch.sin(3 * t)[:, None]
    u = q.clone()
    u[100:150] += 5.0  # a 5 rad position error: 12 V and more, the amplifier saturates
    write_log(tmp_path / "a.npz", t, q, u, mode="servo")
    fit, held_out = log_samples(exp)
    assert fit.t.shape[0] + held_out.t.shape[0] == 400 - (config["logs"]["window"] - 1) - 50  # edges, saturated
    assert not bool(((fit.t >= t[100]) & (fit.t <= t[149])).any())


def _train_script():
    """``train.py`` as a module, for a run in this process (the repo root is not on sys.path under ``pytest``)."""
    spec = importlib.util.spec_from_file_location("train_script", REPO / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _train(*args, cwd=REPO):
    return subprocess.run([sys.executable, "train.py", *args], cwd=cwd, capture_output=True, text=True, timeout=600)


def test_train_py_data_end_to_end_and_refusals(tmp_path, capsys):
    train = _train_script()  # the training run in this process (the command line is checked below)

    config = _config("robot=one_link", "scenario=experiment_sine", "trainer=smoke", f"data={tmp_path / 'logs'}")
    (tmp_path / "logs").mkdir()
    _servo_log(build_experiment(config), tmp_path / "logs" / "run0.npz", seconds=6.0)
    run_dir = tmp_path / "run"
    train.train(config, run_dir)
    assert "FF-NN from logs: held-out RMSE j0" in capsys.readouterr().out
    metrics = load_checkpoint(run_dir / "checkpoints" / "ffnn.pt")["metrics"]
    assert metrics["data"] == str(tmp_path / "logs") and metrics["samples"] > 1000
    assert len(metrics["held_out_rmse"]) == 1 and 0 < metrics["held_out_rmse"][0] < 0.1  # rad, u is a position

    bad = tmp_path / "bad.csv"  # the command line: one error line, no run dir left behind
    bad.write_text("t,q_joint1,u_joint1\n0,0,0\n0.002,nan,0\n")
    out = _train("robot=one_link", "scenario=experiment_sine", "trainer=smoke", f"data={bad}",
                 f"hydra.run.dir={tmp_path / 'refused'}")
    expected = f"error: log {bad}, row 3: column q_joint1 is nan; every value must be finite"
    assert out.returncode != 0 and out.stderr.strip() == expected, out.stderr
    assert not (tmp_path / "refused").exists()


def test_data_refusals_before_any_work(tmp_path):
    train = _train_script()

    bad = tmp_path / "bad.csv"
    bad.write_text("t,q_joint1,u_joint1\n0,0,0\n0.002,0,0\n")
    config = _config("robot=one_link", "scenario=experiment_sine", "trainer=smoke", f"data={bad}", "controller=pid")
    with pytest.raises(ConfigError, match="config key data is .*controller pid has no FF-NN to fit"):
        train.train(config, tmp_path / "run")
    assert not (tmp_path / "run").exists()
    for override, message in (("logs.order=90", r"config key logs.order is 90; allowed: an integer in \[2, "),
                              ("logs.window=4", "config key logs.window is 4; allowed: an odd number"),
                              ("logs.held_out=1.0", "config key logs.held_out is 1.0")):
        with pytest.raises(ConfigError, match=message):
            _config(f"data={bad}", override)


def test_data_config_rule():
    with pytest.raises(ConfigError, match="config key data is ''"):
        _config("data=''")


def test_plant_saturated_in_both_modes():
    from fnn_torch.model.actuators import ServoLoop
    from fnn_torch.model.robot import load_robot
    from fnn_torch.sim.plant import make_plant

    robot = load_robot("one_link")  # torque limit 9.6 N m, K_tau 0.8 N m/V, V_c 12 V
    torque = make_plant(robot, mode="torque")
    u = torch.tensor([[9.0], [9.6], [-10.0]], dtype=torch.float64)
    zero = torch.zeros_like(u)
    assert torque.saturated(u, zero, zero)[:, 0].tolist() == [False, True, True]
    servo = make_plant(robot, mode="servo", servo=ServoLoop(kp=10.0, ka=1.2, kv=2.5, voltage_limit=12.0))
    # V = K_a (K_p (u - q) - K_v q̇): 0.99 rad -> 11.88 V, 1 rad -> 12 V; q̇ = -0.1 rad/s adds 0.3 V
    u = torch.tensor([[0.99], [1.0], [0.99]], dtype=torch.float64)
    qd = torch.tensor([[0.0], [0.0], [-0.1]], dtype=torch.float64)
    assert servo.saturated(u, zero, qd)[:, 0].tolist() == [False, True, True]
