"""The exported controller (fnn_torch.run.export) against the torch controller it came from.

Each exported step (NumPy and numba) replays the measurements and references a torch controller saw
over a 10 s closed loop and must give the same u at every control step, to 1e-12 of u's scale (float64),
with the integral clamp and (where configured) the output limit's conditional integration exercised.
Weights are random (seeded), not the initial ones. An exported step also drives a genuine closed loop.
Bad inputs and refused exports give one-line errors. numba compiles once per export dir (~3 s here).
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

import fnn_torch
from fnn_torch.control.controllers import ComputedTorque, TorqueToServo, TunablePID
from fnn_torch.control.ffnn import FFNN
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.fuzzy_pid import FuzzyGainPID
from fnn_torch.control.proposed import FNNController, NoFeedback
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.run.checkpoint import save_checkpoint
from fnn_torch.run.config import ConfigError
from fnn_torch.run.export import ExportError, export_controller, export_run, load_exported
from fnn_torch.run.serialization import controller_to_dict
from fnn_torch.sim.plant import make_plant
from fnn_torch.sim.reference import multisine, time_grid
from fnn_torch.sim.rollout import simulate

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
DT, CONTROL_DT = 1e-3, 2e-3  # s, integration step and control period
TOL = 1e-12  # |u_export - u_torch| / scale of u
SLOW = pytest.mark.slow  # numba but for the PUMA: the same compiled code (the flags pick the branch), 3-5 s each
ROBOTS = {}


def robot(name: str):
    if name not in ROBOTS:
        ROBOTS[name] = fnn_torch.load_robot(name)
    return ROBOTS[name]


def perturbed(module, seed: int, scale: float = 0.3):
    """``module`` with every parameter moved by a seeded random amount (trained-looking, not initial, weights)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            size = p.abs() + 0.1 * p.abs().mean().clamp(min=0.1)  # relative, so that no gain collapses to its floor
            p.add_(scale * size * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return module


def fnn(robot_name: str, mode: str, seed: int = 0, ffnn: dict | None = None, fngs: dict | None = None, **kw):
    nominal = robot(robot_name)
    n = nominal.dof
    ff = perturbed(FFNN(n, seed=seed, **({"bias": True} | (ffnn or {}))), seed)
    gains = dict(kp=2.0, ki=10.0, kv=0.1) if mode == "servo" else dict(kp=400.0, ki=400.0, kv=40.0)
    fb = perturbed(FNGS(n, dt=CONTROL_DT, error_scale=0.02, rate_scale=0.2, integral_limit=2e-3,
                        **(gains | (fngs or {}))), seed + 1)
    torque = mode == "torque"
    return FNNController(ff, fb, nominal=nominal if torque and kw.get("decoupling", True) else None, mode=mode,
                         nominal_bias=torque and kw.get("nominal_bias", False))


def pid(robot_name: str, mode: str, seed: int = 0, **kw):
    n = robot(robot_name).dof
    gains = (20.0, 40.0, 0.5) if mode == "servo" else (400.0, 400.0, 40.0)
    return perturbed(TunablePID(*gains, dof=n, dt=CONTROL_DT, feedforward="position" if mode == "servo" else "none",
                                integral_limit=2e-3, **kw), seed)


def fgs_pid(robot_name: str, mode: str, seed: int = 0, **kw):
    n = robot(robot_name).dof
    kp, kd = ((2.0, 3.0), (0.1, 0.2)) if mode == "servo" else ((200.0, 400.0), (20.0, 40.0))  # conf/controller
    return perturbed(FuzzyGainPID(kp, kd, error_scale=0.05, rate_scale=0.5, dof=n, dt=CONTROL_DT,
                                  feedforward="position" if mode == "servo" else "none", integral_limit=2e-3, **kw),
                     seed)


def ffnn_pid(robot_name: str, mode: str, seed: int = 0):
    n = robot(robot_name).dof
    ff = perturbed(FFNN(n, seed=seed, bias=True), seed)
    fb = perturbed(TunablePID(400.0, 400.0, 40.0, dof=n, dt=CONTROL_DT, integral_limit=2e-3), seed + 1)
    return FNNController(ff, fb, nominal=robot(robot_name), mode=mode)


class Recorder:
    """A torch controller that records what it saw and said, step by step (B = 1)."""

    def __init__(self, inner):
        self.inner, self.dof, self.dt, self.steps = inner, inner.dof, inner.dt, []

    def init_state(self, *args, **kw):
        return self.inner.init_state(*args, **kw)

    def __call__(self, state, ref, meas):
        u, state, info = self.inner(state, ref, meas)
        u_fb = info.get("u_fb", u)  # the feedback part (after its output limit), or the PID's u
        self.steps.append([x[0].detach().numpy().copy() for x in (*meas, *ref, u, u_fb)])
        return u, state, info


class Exported:
    """An exported controller behind the torch controller interface, for ``simulate`` (B = 1)."""

    def __init__(self, ctrl):
        self.ctrl, self.dof, self.dt = ctrl, ctrl.dof, ctrl.dt

    def init_state(self, *args, **kw):
        self.ctrl.reset()
        return {}

    def __call__(self, state, ref, meas):
        x = [t[0].detach().numpy() for t in (*meas, *ref)]
        return torch.from_numpy(self.ctrl.step(*x)).unsqueeze(0), state, {}


def plant_for(robot_name: str, mode: str):
    """The true plant: a payload the nominal model lacks, friction, sensor noise (rich measurements)."""
    payload = 1.0 if robot_name == "puma560" else 0.2
    return make_plant(robot(robot_name), mode=mode, payload=payload, friction=("viscous", "coulomb"),
                      sensor_noise=1e-4, velocity_noise=1e-3)


def reference(n: int, horizon: float):
    t = time_grid(horizon, CONTROL_DT, dtype=torch.float64)
    return multisine(t, batch=1, dof=n, amplitudes=(0.2, 0.05, 0.02), omegas=(1.0, 4.0, 11.0))


def closed_loop(robot_name, mode, controller, horizon=10.0, seed=0):
    rec = Recorder(controller)
    with torch.no_grad():
        traj = simulate(plant_for(robot_name, mode), rec, reference(robot(robot_name).dof, horizon), dt=DT,
                        control_dt=CONTROL_DT, integrator="semi_implicit", seed=seed)
    return np.array(rec.steps), traj  # (T, 7, n): q, qd, q_ref, qd_ref, qdd_ref, u, u_fb


def replay(ctrl, steps) -> tuple[float, float]:
    """(max |u_export - u_torch| / scale of u, max |∫e| / integral limit) over the recorded steps."""
    ctrl.reset()
    scale = np.abs(steps[:, 5]).max()
    err, top = 0.0, 0.0
    for q, qd, q_ref, qd_ref, qdd_ref, u, _ in steps:
        err = max(err, float(np.abs(ctrl.step(q, qd, q_ref, qd_ref, qdd_ref) - u).max()) / scale)
        top = max(top, float(np.abs(ctrl.integral).max()))
    return err, top


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """Export dirs on demand, one per (case, format), shared by the module's tests."""
    root, made = tmp_path_factory.mktemp("export"), {}

    def get(case: str, fmt: str):
        key = (case, fmt)
        if key not in made:
            robot_name, mode, controller = CASES[case]()
            out = export_controller(controller, robot(robot_name), mode, root / f"{case}-{fmt}", fmt)
            made[key] = (controller, out)
        return made[key]
    return get


CASES = {
    "servo_two_link_fnn": lambda: ("two_link", "servo", fnn("two_link", "servo")),
    "torque_puma560_fnn": lambda: ("puma560", "torque", fnn("puma560", "torque")),
    "servo_two_link_pid": lambda: ("two_link", "servo", pid("two_link", "servo")),
    "torque_two_link_ffnn_pid": lambda: ("two_link", "torque", ffnn_pid("two_link", "torque")),
    "servo_two_link_fgs_pid": lambda: ("two_link", "servo", fgs_pid("two_link", "servo")),
}
LOOPS = {}
# the 10 s loops of the default suite: the proposed controller in servo mode, FF-NN + PID in torque mode, the PUMA
# compiled (the other cases are slow: 12-32 s each on 2 busy cores)
DEFAULT_LOOPS = {("servo_two_link_fnn", "numpy"), ("torque_two_link_ffnn_pid", "numpy"),
                 ("torque_puma560_fnn", "numba")}


def recorded(case: str):
    if case not in LOOPS:
        robot_name, mode, controller = CASES[case]()
        LOOPS[case] = closed_loop(robot_name, mode, controller)
    return LOOPS[case]


@pytest.mark.parametrize("case, fmt", [(c, f) if (c, f) in DEFAULT_LOOPS else pytest.param(c, f, marks=SLOW)
                                       for c in CASES for f in ("numpy", "numba")])
def test_exported_step_equals_torch_over_a_10s_closed_loop(case, fmt, exports):
    steps, traj = recorded(case)
    assert steps.shape[0] == 5001 and np.isfinite(steps).all()
    _, out = exports(case, fmt)
    ctrl = load_exported(out)
    err, top = replay(ctrl, steps)
    assert err <= TOL, f"{case} {fmt}: max |Δu| / scale = {err:.3g}"
    assert top == pytest.approx(2e-3, rel=1e-12), f"{case}: the integral clamp was never reached ({top:.3g})"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format"] == fmt and manifest["dof"] == traj.q.shape[-1]


def test_exported_step_drives_a_closed_loop(exports):
    """1 s closed loop on the torque PUMA 560, driven by the numba step: the trajectory of the torch controller's."""
    controller, out = exports("torque_puma560_fnn", "numba")
    with torch.no_grad():
        ref, plant = reference(6, 1.0), plant_for("puma560", "torque")
        kw = dict(dt=DT, control_dt=CONTROL_DT, integrator="semi_implicit", seed=3)
        ours, theirs = simulate(plant, Exported(load_exported(out)), ref, **kw), simulate(plant, controller, ref, **kw)
    assert float((theirs.q - ref.q).abs().max()) > 1e-4  # it tracks with an error: not a trivial loop
    assert float((ours.q - theirs.q).abs().max()) <= 1e-10
    assert float((ours.u - theirs.u).abs().max()) <= 1e-9 * float(theirs.u.abs().max())


SLOW_VARIANTS = {"fgs_pid_incremental_torque_limit"}  # the default suite keeps fgs_pid_incremental (servo)
VARIANTS = {  # every option that changes the math, as (robot, mode, controller)
    "tanh_all_joints": lambda: ("two_link", "servo", fnn("two_link", "servo", ffnn=dict(activation="tanh",
                                                                                       all_joints=True))),
    "linear_no_bias": lambda: ("two_link", "servo", fnn("two_link", "servo", ffnn=dict(bias=False))),
    "bell_full_rules": lambda: ("two_link", "servo", fnn("two_link", "servo",
                                                         fngs=dict(membership="bell", use_table1=False))),
    "triangular_min_width": lambda: ("two_link", "servo", fnn("two_link", "servo",
                                                               fngs=dict(membership="triangular", min_width=0.05))),
    "output_limit": lambda: ("two_link", "servo", fnn("two_link", "servo", fngs=dict(output_limit=0.01))),
    "incremental_kv_max": lambda: ("two_link", "servo", fnn("two_link", "servo",
                                                             fngs=dict(integral="incremental", kv_max=0.17,
                                                                       min_width=0.25))),
    "incremental_torque": lambda: ("puma560", "torque", fnn("puma560", "torque",
                                                            fngs=dict(integral="incremental", kv_max=500.0))),
    "torque_nominal_bias": lambda: ("puma560", "torque", fnn("puma560", "torque", nominal_bias=True)),
    "torque_no_decoupling": lambda: ("two_link", "torque", fnn("two_link", "torque", decoupling=False)),
    "pid_output_limit": lambda: ("two_link", "servo", pid("two_link", "servo", output_limit=0.3)),
    "fgs_pid_incremental": lambda: ("two_link", "servo", fgs_pid("two_link", "servo", integral="incremental")),
    "fgs_pid_incremental_torque_limit": lambda: ("two_link", "torque", fgs_pid("two_link", "torque",
                                                                               integral="incremental",
                                                                               output_limit=20.0)),
    "fgs_pid_paper_torque_limit": lambda: ("two_link", "torque", fgs_pid("two_link", "torque", output_limit=20.0,
                                                                         defuzzification="paper")),
    "ffnn_alone": lambda: ("two_link", "servo", FNNController(perturbed(FFNN(2, seed=4, bias=True), 4),
                                                              NoFeedback(2, CONTROL_DT), mode="servo")),
}


@pytest.mark.parametrize("variant", [pytest.param(v, marks=SLOW) if v in SLOW_VARIANTS else v for v in VARIANTS])
def test_every_option_exports_exactly(variant, tmp_path):
    """2 s closed loops, NumPy format (the numba step is the same code, compiled)."""
    robot_name, mode, controller = VARIANTS[variant]()
    steps, _ = closed_loop(robot_name, mode, controller, horizon=2.0)
    ctrl = load_exported(export_controller(controller, robot(robot_name), mode, tmp_path / "x", "numpy"))
    err, top = replay(ctrl, steps)
    assert err <= TOL, f"{variant}: max |Δu| / scale = {err:.3g}"
    limit = getattr(getattr(controller, "feedback", controller), "output_limit", None)
    if limit is not None:  # the limit was reached, so conditional integration ran
        assert np.abs(steps[:, 6]).max() == limit


def random_replay(controller, ctrl, n: int, steps: int = 300, seed: int = 0) -> float:
    """max |u_export - u_torch| / scale of u over random measurements and references (errors of ~0.1 rad)."""
    gen = torch.Generator().manual_seed(seed)
    state, us, outs = controller.init_state((1,)), [], []
    ctrl.reset()
    for _ in range(steps):
        x = [0.3 * torch.randn(1, n, generator=gen, dtype=torch.float64) for _ in range(5)]
        with torch.no_grad():
            u, state, _ = controller(state, (x[2], x[3], x[4]), (x[0], x[1]))
        us.append(u[0].numpy())
        outs.append(ctrl.step(*[t[0].numpy() for t in x]))
    us, outs = np.array(us), np.array(outs)
    return float(np.abs(outs - us).max() / np.abs(us).max())


@pytest.mark.parametrize("nominal_bias", [False, True], ids=["mass_matrix", "rnea"])
@pytest.mark.parametrize("arm, fmt", [("mimic_prismatic", "numpy"), ("tree_fixed_links", "numpy"),
                                      ("locked_puma560", "numpy"),
                                      pytest.param("mimic_prismatic", "numba", marks=SLOW)])
def test_decoupling_of_any_tree_equals_torch(arm, fmt, nominal_bias, tmp_path):
    """M̂(q) u_FN and RNEA(q, q̇, u_FN) on mimic (q_full = J q + o, τ = Jᵀ τ_full) and prismatic joints with
    armature, a branching tree with merged fixed links, and a PUMA 560 with two joints locked."""
    import warnings

    from urdf_gen import random_actuators, random_chain_urdf, shipped_arm_urdf, write_urdf

    if arm == "locked_puma560":
        nominal = robot("puma560").lock_joints({"joint4": 0.3, "joint6": -0.2})
    else:
        text = shipped_arm_urdf(3, 3, mimic_chain=True) if arm == "mimic_prismatic" else random_chain_urdf(
            5, 6, tree=True)
        path = write_urdf(tmp_path, text.encode(), random_actuators(text, 3))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            nominal = fnn_torch.load_robot(str(path))
    if arm == "mimic_prismatic":
        assert nominal.mimic is not None and any(nominal.is_prismatic) and float(nominal.armature.max()) > 0
    n = nominal.dof
    fb = perturbed(FNGS(n, kp=30.0, ki=5.0, kv=3.0, dt=CONTROL_DT, integral_limit=0.05), 2)
    controller = FNNController(perturbed(FFNN(n, bias=True, seed=2), 2), fb, nominal=nominal, mode="torque",
                               nominal_bias=nominal_bias)
    ctrl = load_exported(export_controller(controller, nominal, "torque", tmp_path / "x", fmt))
    assert random_replay(controller, ctrl, n) <= TOL


@pytest.mark.parametrize("case, fmt", [("servo_two_link_fnn", "numpy"), ("torque_puma560_fnn", "numba")])
def test_bad_inputs_are_refused(case, fmt, exports):
    ctrl = load_exported(exports(case, fmt)[1])
    n = ctrl.dof
    good = [np.full(n, 0.1)] * 5
    ctrl.step(*good)
    before = ctrl.integral
    nan, inf = np.zeros(n), np.zeros(n)
    nan[1], inf[0] = np.nan, np.inf
    for k, name in enumerate(("q", "qd", "q_ref", "qd_ref", "qdd_ref")):
        for bad, expect in ((np.zeros(n + 1), rf"shape \({n},\).*got shape \({n + 1},\)"),
                            (np.zeros((1, n)), rf"got shape \(1, {n}\)"), (0.0, r"got shape \(\)"),
                            (nan, r"\[1\] is nan"), (inf, r"\[0\] is inf"), (-inf, r"\[0\] is -inf")):
            args = list(good)
            args[k] = bad
            with pytest.raises(ValueError, match=rf"^{name}\b.*{expect}"):
                ctrl.step(*args)
    assert np.array_equal(ctrl.integral, before)  # a refused step leaves the state alone


def test_refused_exports(exports, tmp_path):
    controller, out = exports("servo_two_link_fnn", "numpy")
    two = robot("two_link")
    with pytest.raises(ExportError, match="already exists; choose another out= or pass overwrite=true"):
        export_controller(controller, two, "servo", out, "numpy")
    (tmp_path / "other").mkdir()
    with pytest.raises(ExportError, match="is not an export dir"):
        export_controller(controller, two, "servo", tmp_path / "other", "numpy", overwrite=True)
    with pytest.raises(ExportError, match='unknown export format "onnx"; choose one of numpy, numba'):
        export_controller(controller, two, "servo", tmp_path / "a", "onnx")
    with pytest.raises(ExportError, match='built for mode "servo", but mode "torque"'):
        export_controller(controller, two, "torque", tmp_path / "b")
    with pytest.raises(ExportError, match="ComputedTorque cannot be exported; exportable"):
        export_controller(ComputedTorque(two, kp=100.0, dt=CONTROL_DT), two, "torque", tmp_path / "c")
    with pytest.raises(ExportError, match="TorqueToServo cannot be exported"):
        wrapped = TorqueToServo(ComputedTorque(two, kp=100.0, dt=CONTROL_DT), ServoLoop(), two.actuators.motor_constant)
        export_controller(wrapped, two, "servo", tmp_path / "d")
    with pytest.raises(ExportError, match="batched dynamic parameters"):
        batched = two.replace(mass=two.mass.expand(3, 2).clone())
        export_controller(pid("two_link", "servo"), batched, "servo", tmp_path / "e")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other"]  # nothing half-written


def test_overwrite_replaces_a_previous_export(tmp_path):
    two = robot("two_link")
    out = export_controller(pid("two_link", "servo", seed=1), two, "servo", tmp_path / "x")
    first = (out / "params.npz").read_bytes()
    export_controller(pid("two_link", "servo", seed=2), two, "servo", out, overwrite=True)
    assert (out / "params.npz").read_bytes() != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]


def test_exported_module_needs_neither_torch_nor_fnn_torch(exports):
    _, out = exports("torque_puma560_fnn", "numba")
    code = (f"import sys; sys.path.insert(0, {str(out)!r}); import numpy as np, controller; c = controller.load(); "
            "u = c.step(*[np.full(6, 0.1)] * 5); "
            "assert 'torch' not in sys.modules and 'fnn_torch' not in sys.modules, 'imported torch'; "
            "print(c.compile_s, u.tolist())")
    proc = subprocess.run([sys.executable, "-c", code], cwd=out, capture_output=True, text=True, timeout=60,
                          env={"PATH": "/usr/bin:/bin", "HOME": str(Path.home()), "PYTHONNOUSERSITE": "1"})
    assert proc.returncode == 0, proc.stderr
    compile_s, u = proc.stdout.split(maxsplit=1)
    other = ("import importlib.util, numpy as np; "  # imported under another name: numba's cache still loads
             f"spec = importlib.util.spec_from_file_location('robot_ctrl', {str(out / 'controller.py')!r}); "
             "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m); c = m.load(); "
             "print(c.compile_s, c.step(*[np.full(6, 0.1)] * 5).tolist())")
    proc = subprocess.run([sys.executable, "-c", other], cwd=out, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert float(proc.stdout.split()[0]) < 2.0 and proc.stdout.split(maxsplit=1)[1].strip() == u.strip()
    assert float(compile_s) < 2.0  # loaded from the cache written at export, not recompiled
    assert len(json.loads(u)) == 6
    ruff = subprocess.run([sys.executable, "-m", "ruff", "check", "--config", str(ROOT / "pyproject.toml"),
                           str(out / "controller.py")], capture_output=True, text=True)
    assert ruff.returncode == 0, ruff.stdout


# -- export_run and export.py: a run dir made of a composed config and checkpoints of built controllers -------
def fake_run(tmp_path: Path, *overrides: str) -> tuple[Path, dict]:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides))
    with open_dict(cfg):
        cfg.pop("hydra", None)
    config = OmegaConf.to_container(cfg, resolve=True)
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(config))
    return run, config


def save_modules(run: Path, config: dict, nominal, **modules) -> None:
    for name, module in modules.items():
        save_checkpoint(run / "checkpoints" / f"{name}.pt", {**controller_to_dict(module), "config": config,
                                                            "robot": nominal.fingerprint(), "train_state": {},
                                                            "metrics": {}})


def save_last(run: Path, config: dict, nominal, stage: str = "done", epoch: int | None = None) -> None:
    """last.pt as train.py writes it: the stage the run is in (``done``: finished)."""
    state = {"stage": stage, **({} if epoch is None else {"epoch": epoch})}
    save_checkpoint(run / "checkpoints" / "last.pt", {"kind": "last", "config": config,
                                                      "robot": nominal.fingerprint(), "train_state": state,
                                                      "metrics": {}})


def test_export_run_rebuilds_the_runs_controller(tmp_path):
    run, config = fake_run(tmp_path, "robot=two_link", "plant.mode=servo")
    two = robot("two_link")
    controller = fnn("two_link", "servo", seed=5)
    s = config["controller"]
    controller.feedforward = perturbed(FFNN(2, hidden=s["ffnn"]["hidden"], bias=s["ffnn"]["bias"], seed=5), 5)
    fb = FNGS(2, dt=config["timing"]["train"]["control_dt"], integral_limit=s["fngs"]["integral_limit"])
    controller.feedback = perturbed(fb, 6)
    save_modules(run, config, two, ffnn=controller.feedforward, fngs=controller.feedback)
    save_last(run, config, two)
    out = export_run(run, "numpy", out_dir=tmp_path / "out")
    ctrl = load_exported(out)
    steps, _ = closed_loop("two_link", "servo", controller, horizon=1.0)
    err, _ = replay(ctrl, steps)
    assert err <= TOL
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["controller"] == "fnn" and manifest["source"] == str(run.resolve())
    with pytest.raises(ExportError, match="'ctc' .* not exported yet; exportable: fnn, ffnn_pid, pid, fgs_pid, ffnn"):
        export_run(run, controller="ctc", out_dir=tmp_path / "out2")
    with pytest.raises(ValueError, match="lacks the checkpoints of controller 'pid'"):
        export_run(run, controller="pid", out_dir=tmp_path / "out3")
    with pytest.raises(ConfigError, match="has no .hydra/config.yaml"):  # read as evaluate.py reads a run dir
        export_run(tmp_path, out_dir=tmp_path / "out4")

    # the script: exports, then refuses to overwrite (one line, exit 1)
    cmd = [sys.executable, "export.py", f"run_dir={run}", f"out={tmp_path / 'cli'}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "exported fnn (servo mode, 2 joints joint1, joint2, dt = 0.002 s" in proc.stdout
    assert (tmp_path / "cli" / "controller.py").is_file()
    proc = subprocess.run(cmd + ["controller=fnn", "format=numba"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "already exists; choose another out= or pass overwrite=true" in proc.stderr


def test_realtime_loop_example_reports_its_stats(exports, capsys):
    """examples/realtime_loop.py for 0.5 s (in this process); no timing is asserted, only that it reports."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("realtime_loop", ROOT / "examples" / "realtime_loop.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    _, out = exports("servo_two_link_fnn", "numpy")
    threads = torch.get_num_threads()
    try:
        assert example.main(["--export", str(out), "--duration", "0.5"]) == 0
    finally:
        torch.set_num_threads(threads)  # the example runs torch on one thread
    text = capsys.readouterr().out
    for word in ("period jitter", "p50", "p99", "max", "deadline misses", "controller step"):
        assert word in text, text
    assert re.search(r"500 Hz for 0.5 s: 250 periods", text), text
    assert re.search(r"deadline misses: \d+ of 250", text), text
    rmse = re.search(r"tracking RMSE = (\S+) rad", text)
    assert rmse and math.isfinite(float(rmse.group(1))), text
