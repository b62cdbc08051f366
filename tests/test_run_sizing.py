"""Sized before it starts (issue 23, item 4): train.py, evaluate.py and ``simulate`` refuse in one line what would
not fit the memory or would run for days, before anything is allocated.

* every config of ``conf/`` passes (each group option, every scenario for evaluate.py on a 2- and a 6-joint arm),
  and so do the paper's experiment and a 6-axis arm at batch 1024 for 10 s with the budget raised to hold it;
* the canonical cases of the issue (``task.horizon=1e6``, ``task.batch=1000000``, ``timing.train.dt=1e-9`` and
  0.1's ``trainer.dt=1e-9``, ``evaluate.py horizon=1e6``) are refused with the numbers, checked against the
  product written out here, and the keys that fix them;
* the estimate against what is not the estimate: the bytes of a real rollout's records, the autograd graph of one
  control step (``estimate_step_memory``) and the controllers' diagnostics of every registry controller;
* ``simulate`` itself refuses an absurd T x B (a broadcast reference of 1e8 elements) before it allocates;
* two scripts as the user runs them: rc 1, one ``error:`` line, no traceback, within seconds.
"""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from fnn_torch.control.registry import CONTROLLERS, build_ffnn
from fnn_torch.eval.optimal import LINEARIZE_ELEMENTS
from fnn_torch.eval.task import Scenario
from fnn_torch.run import evaluate as evaluate_lib
from fnn_torch.run.checkpoint import save_checkpoint
from fnn_torch.run.config import (
    ConfigError,
    check_scenario_size,
    check_training_size,
    nominal_dof,
    validate,
    validate_evaluate,
    validate_scenario,
)
from fnn_torch.run.experiment import build_experiment
from fnn_torch.run.serialization import controller_to_dict
from fnn_torch.sim import rollout
from fnn_torch.sim.reference import Reference, sine
from fnn_torch.sim.rollout import (
    BACKWARD_FACTOR,
    INFO_WORDS,
    RECORD_FACTOR,
    RECORD_FIELDS,
    STEP_WORDS,
    LoopState,
    StepInputs,
    Timing,
    estimate_step_memory,
    format_bytes,
    memory_limit,
    rollout_bytes,
    simulate,
)

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
URDF = REPO / "fnn_torch" / "robots" / "two_link.urdf"
GiB = 2**30
LAPTOP = 16 * GiB  # available memory of the machine the defaults must fit (half of it is the limit)
SECONDS = 60  # a refusal comes long before this (the scripts start in ~5-10 s on the shared 2-core CI)


# Every config the tests start from, composed once (Hydra's compose costs ~0.5 s each on the shared CI); a case
# with a changed key edits a copy (``edited``), as its command-line override would.
SENSIBLE = {  # a real user's settings: the default recipe, the paper's protocol and experiment, an own 6-axis arm
    "default": [], "smoke": ["trainer=smoke"], "paper protocol": ["task=paper_protocol"],
    "paper experiment": ["robot=puma560", "experiment=paper_experiment"],
    "own arm": ["experiment=own_arm", f"robot.name={URDF}"], "puma560": ["robot=puma560", "scenario=arm_sine"],
}
OTHERS = {"pid smoke": ["trainer=smoke", "controller=pid"], "one_link smoke": ["trainer=smoke", "robot=one_link",
                                                                               "scenario=arm_sine"]}


@pytest.fixture(scope="module")
def configs() -> dict[str, dict]:
    cases = {**SENSIBLE, **OTHERS}
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return {name: validate(OmegaConf.to_container(compose("train", overrides=o), resolve=True))
                for name, o in cases.items()}


def edited(cfg: dict, **keys) -> dict:
    """A copy of ``cfg`` with ``keys`` ("task.horizon": 1e6) set, as ``python train.py task.horizon=1e6`` does."""
    cfg = copy.deepcopy(cfg)
    for key, value in keys.items():
        *path, last = key.split("__")
        node = cfg
        for part in path:
            node = node[part]
        node[last] = value
    return cfg


# -- the defaults pass --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SENSIBLE)
def test_sensible_configs_pass_the_training_check(configs, name):
    """validate() ran the check on this machine already (the configs fixture); here on a 16 GiB one. Every other
    option of conf/ passes validate() in tests/test_train.py::test_every_group_option_composes_and_validates."""
    cfg = configs[name]
    check_training_size(cfg, nominal_dof(cfg["robot"]), available=LAPTOP)


def _exp(dof: int, check: bool = True, **plant):
    """The parts of a run's Experiment that check_scenario_size reads."""
    plant = types.SimpleNamespace(**{"sensor_noise": 0.0, "velocity_noise": 0.0, "disturbance": None, **plant})
    return types.SimpleNamespace(dof=dof, dtype=torch.float64, device=torch.device("cpu"), plant=plant,
                                 config={"timing": {"eval": {"check": check}}})


def configs_scenario(name: str) -> dict:
    """conf/scenario/<name>.yaml as evaluate.py composes it."""
    return OmegaConf.to_container(OmegaConf.load(CONF / "scenario" / f"{name}.yaml"), resolve=True)


def _scenarios() -> list[dict]:
    return [validate_scenario(OmegaConf.to_container(OmegaConf.load(p), resolve=True))
            for p in sorted((CONF / "scenario").glob("*.yaml")) if p.stem != "all"]


EVALUATE = {"horizon": None, "dt": None, "check_convergence": None,
            "optimal": {"max_iterations": 30, "tolerance": 0.001}}  # conf/evaluate.yaml's keys the check reads
TIMING_EVAL = Timing(0.001, 0.002, "rk4")  # conf/timing/default.yaml's timing.eval


@pytest.mark.parametrize("dof", [2, 6])
def test_every_scenario_passes_the_evaluation_check(dof):
    """evaluate.py's defaults (the optimal row, the convergence check) on every scenario, a 2- and a 6-joint arm."""
    for section in _scenarios():
        scenario = Scenario(**{k: v for k, v in section.items() if k != "grid"})
        check_scenario_size(scenario, section.get("grid"), _exp(dof), TIMING_EVAL, EVALUATE, len(CONTROLLERS),
                            available=LAPTOP)


def test_a_six_axis_arm_at_batch_1024_for_10_s(configs):
    """Fits a 64 GiB machine once the budget holds its records; the default 2 GiB budget is refused with the
    budget that would do; a 16 GiB machine is refused by its own memory."""
    cfg = edited(configs["puma560"], task__batch=1024, task__horizon=10.0, trainer__memory_budget_gb=16.0)
    assert nominal_dof(cfg["robot"]) == 6
    check_training_size(cfg, 6, available=64 * GiB)
    # the backward written out: 5001 steps x 1024 x 6 joints x (6 + 14) numbers x 2 (RECORD_FACTOR) x 8 B of records
    # and one control step's graph
    backward = 5001 * 1024 * 6 * (RECORD_FIELDS + INFO_WORDS) * RECORD_FACTOR * 8 + 1024 * 6 * 1600 * 8
    assert 9.2 * GiB < backward < 9.3 * GiB
    small = copy.deepcopy(cfg)
    small["trainer"]["memory_budget_gb"] = 2.0
    with pytest.raises(ConfigError) as err:
        check_training_size(small, 6, available=64 * GiB)
    msg = str(err.value)
    assert "task.horizon = 10 s at task.batch = 1024" in msg and "5e+03 steps x 1024 x 6 joints x 40 numbers" in msg
    assert "the limit is 2 GiB (trainer.memory_budget_gb = 2)" in msg
    assert "lower task.horizon or task.batch, or raise trainer.memory_budget_gb above 9.3" in msg
    with pytest.raises(ConfigError, match=r"the limit is 8 GiB \(50 % of the 16 GiB available\)"):
        check_training_size(cfg, 6, available=LAPTOP)


# -- the canonical cases of the issue -----------------------------------------------------------------
def _budget_bytes(T: int, B: int, n: int, substeps: int = 1) -> int:
    """A stage-2 backward written out: records (6 fields + 14 diagnostics, x 2) and one control step's graph."""
    return math.ceil(T * B * n * 40 * 8 + B * n * substeps * STEP_WORDS * BACKWARD_FACTOR * 8)


@pytest.mark.parametrize("key, expected", [
    ({"task__horizon": 1e6}, ["the backward of a stage-2 epoch of task.horizon = 1e+06 s at task.batch = 24",
                              f"needs {format_bytes(_budget_bytes(500_000_001, 24, 2))} (5e+08 steps x 24 x 2 joints",
                              "TiB", "the limit is 2 GiB (trainer.memory_budget_gb = 2): lower task.horizon or "
                              "task.batch", "training runs 9.15e+10 integration steps one after another"]),
    ({"task__batch": 1_000_000}, [f"needs {format_bytes(_budget_bytes(501, 1_000_000, 2))} (501 steps x 1000000",
                                  "at task.batch = 1000000", "lower task.horizon or task.batch"]),
    ({"timing__train__dt": 1e-9}, [f"needs {format_bytes(_budget_bytes(501, 24, 2, 2_000_000))}",
                                   "one control step's graph: 2000000 substeps x 24 x 2 x 1.6e+03 x 8 B",
                                   "raise timing.train.dt", "runs 2.16e+11 integration steps one after another",
                                   "x 2e+06 substeps of timing.train.dt = 1e-09 s (the limit is 1e+10"]),
])
def test_canonical_training_cases_are_refused(configs, key, expected):
    with pytest.raises(ConfigError) as err:
        validate(edited(configs["default"], **key))
    msg = str(err.value)
    assert "\n" not in msg
    for part in expected:
        assert part in msg, f"{part!r} not in {msg!r}"


def test_a_0_1_config_with_trainer_dt_is_refused_naming_both_keys(configs):
    """0.1 kept the timing under trainer (upgrade_config moves it): the message names the key as the file spells it."""
    old = copy.deepcopy(configs["default"])
    timing = old.pop("timing")
    old["trainer"].update(dt=1e-9, control_dt=timing["train"]["control_dt"], integrator="rk4",
                          eval_dt=timing["eval"]["dt"], eval_integrator="rk4", eval_check=True)
    with pytest.raises(ConfigError) as err:
        validate(old)
    msg = str(err.value)
    assert "timing.train.dt = 1e-09 s" in msg and msg.endswith("(timing.train.dt is 0.1's trainer.dt)")


def test_without_a_budget_the_whole_graph_counts(configs):
    cfg = edited(configs["default"], trainer__memory_budget_gb=None, task__horizon=100.0)
    with pytest.raises(ConfigError) as err:
        check_training_size(cfg, 2, available=LAPTOP)
    T = 50_001
    whole = math.ceil(T * 24 * 2 * (3 + 40 + STEP_WORDS * BACKWARD_FACTOR) * 8)
    msg = str(err.value)
    assert f"a stage-2 epoch of task.horizon = 100 s at task.batch = 24 needs {format_bytes(whole)}" in msg
    assert "or set trainer.memory_budget_gb (gradient checkpointing)" in msg


def test_the_other_parts_of_a_run_are_sized_too(configs):
    for key, part in (({"trainer__eval_horizon": 1e6}, "the evaluation table of trainer.eval_horizon = 1e+06 s"),
                      ({"task__ffnn_samples": 10**10}, "stage 1 on task.ffnn_samples = 1e+10 samples needs"),
                      ({"scenario__horizon": 1e6}, "the scenario reference of scenario.horizon = 1e+06 s"),
                      ({"task__val_batch": 10**7}, "a validation rollout of task.horizon = 1 s at task.val_batch")):
        with pytest.raises(ConfigError) as err:
            check_training_size(edited(configs["default"], **key), 2, available=LAPTOP)
        assert part in str(err.value)


@pytest.mark.parametrize("overrides, expected", [
    ({"horizon": 1e6}, ["evaluating scenario case1_sine (1e+06 s) needs", "TiB", "lower horizon=, or optimal=null",
                        "integration steps one after another"]),
    ({"horizon": 1e6, "optimal": None}, ["5e+08 steps x 1 x 2 joints", "lower horizon=;"]),
    ({"dt": 1e-9}, ["runs 7.25e+11 integration steps", "72.5 rollouts of 5e+03 control steps x 2e+06 substeps of "
                    "dt = 1e-09 s", "or raise dt=, or optimal=null"]),
])
def test_canonical_evaluation_cases_are_refused(overrides, expected):
    cfg = {**EVALUATE, **overrides}
    section = next(s for s in _scenarios() if s["name"] == "case1_sine")
    scenario = Scenario(**{k: v for k, v in section.items() if k != "grid"})
    if cfg["horizon"]:
        scenario = Scenario(**{**scenario.__dict__, "horizon": cfg["horizon"]})
    timing = TIMING_EVAL.replace(dt=cfg["dt"]) if cfg["dt"] else TIMING_EVAL
    with pytest.raises(ConfigError) as err:
        check_scenario_size(scenario, None, _exp(2), timing, cfg, 7, available=LAPTOP)
    msg = str(err.value)
    assert "\n" not in msg
    for part in expected:
        assert part in msg, f"{part!r} not in {msg!r}"


def test_a_robustness_grid_counts_its_points():
    section = next(s for s in _scenarios() if s["name"] == "robustness")
    grid = {"payload": [0.0] * 100, "friction_scale": [1.0] * 100, "inertia_scale": [1.0] * 100}  # 1e6 points
    scenario = Scenario(**{k: v for k, v in section.items() if k != "grid"})
    with pytest.raises(ConfigError) as err:
        check_scenario_size(scenario, grid, _exp(2), TIMING_EVAL, EVALUATE, 7, available=LAPTOP)
    msg = str(err.value)
    # 7 controllers side by side: the reference and a copy for each, and each one's trajectory; the optimal row over
    # every point at once (its linearisation: LINEARIZE_ELEMENTS instants x points at a time)
    row = STEP_WORDS * BACKWARD_FACTOR * 2 * LINEARIZE_ELEMENTS / (5001 * 1_000_000) + 8 * 2 + 21
    want = math.ceil(5001 * 1_000_000 * 2 * (3 * (1 + 7) + 7 * (RECORD_FIELDS + INFO_WORDS) + row) * 8)
    assert f"scenario robustness (10 s, 1000000 grid points) needs {format_bytes(want)}" in msg
    assert "or the grid's points (scenario.grid), or optimal=null" in msg


# -- the estimate against what is not the estimate ------------------------------------------------------
def test_the_estimate_bounds_real_rollouts(configs):
    """Records: the bytes of a real Trajectory, exactly. Graph and diagnostics: STEP_WORDS and INFO_WORDS bound
    estimate_step_memory and Trajectory.info of every registry controller, on a 2-joint and a 1-joint arm."""
    for config in (configs["smoke"], configs["one_link smoke"]):
        exp = build_experiment(config)
        n, timing = exp.dof, exp.timing
        t = torch.arange(6, dtype=torch.float64) * timing.control_dt
        ref = sine(t, batch=3, dof=n, amplitude=0.01, omega=1.0)
        ffnn = build_ffnn(config["controller"]["ffnn"], n, input_scale=torch.ones(n, 3), output_scale=torch.ones(n))
        # the FN-GS and every baseline of the config (ffnn_pid and ffnn are the FF-NN and these PIDs' parts)
        for name, section in {"fnn": config["controller"], **config["baselines"]}.items():
            ctrl, _ = exp.build_controller(name, section, ffnn)
            with torch.no_grad():
                traj = simulate(exp.plant, ctrl, ref, timing=timing)
            info = sum(v.shape[-1] for v in traj.info.values()) / n
            assert info <= INFO_WORDS, f"{name} records {info} diagnostics per joint"
            held = sum(getattr(traj, f).numel() * 8 for f in ("q", "qd", "qdd", "u", "tau", "q_meas"))
            held += sum(v.numel() * 8 for v in traj.info.values())
            assert held == rollout_bytes(6, 3, n, inputs=0, info=info)[0]
            state = LoopState(ref.q[0], ref.qd[0], ctrl.init_state((3,), dtype=torch.float64))
            step = estimate_step_memory(exp.plant, ctrl, state, StepInputs((ref.q[0], ref.qd[0], ref.qdd[0])), timing)
            assert 0 < step <= STEP_WORDS * 3 * n * timing.substeps * 8, f"{name}: {step} B per control step"


def test_memory_limit_is_half_of_what_is_available():
    assert memory_limit(available=10 * GiB) == (5 * GiB, "50 % of the 10 GiB available")
    assert rollout.available_memory() > 0  # read from /proc/meminfo (or sysconf) here
    assert format_bytes(512) == "512 B" and format_bytes(2.5 * 2**40) == "2.5 TiB"


# -- the library entry ---------------------------------------------------------------------------------
def test_simulate_refuses_an_absurd_rollout_before_allocating(configs):
    exp = build_experiment(configs["smoke"])
    pid, _ = exp.build_controller("pid", exp.config["baselines"]["pid"])
    t = torch.arange(11, dtype=torch.float64) * exp.control_dt
    one = sine(t, batch=1, dof=2, amplitude=0.01, omega=1.0)
    wide = Reference(t, *(x.expand(11, 10**8, 2) for x in (one.q, one.qd, one.qdd)))  # views: nothing held
    start = time.perf_counter()
    with pytest.raises(ValueError) as err:
        simulate(exp.plant, pid, wide, timing=exp.timing)  # pid's gains require grad: the whole graph counts
    assert time.perf_counter() - start < 1.0
    msg = str(err.value)
    whole = math.ceil(11 * 10**8 * 2 * (RECORD_FIELDS * RECORD_FACTOR + STEP_WORDS * BACKWARD_FACTOR) * 8)
    assert msg.startswith(f"simulate: this rollout needs {format_bytes(whole)} (11 steps x 100000000 x 2 joints")
    assert "give memory_budget= or checkpoint_every=" in msg and "\n" not in msg
    with torch.no_grad(), pytest.raises(ValueError, match=r"needs .* x 6 numbers x 8 B"):
        simulate(exp.plant, pid, wide, timing=exp.timing)  # without grad: the records alone
    long = sine(torch.arange(10_001, dtype=torch.float64) * exp.control_dt, batch=1, dof=2, amplitude=0.01, omega=1)
    with torch.no_grad(), pytest.raises(ValueError, match=r"runs 2e\+10 integration steps \(10001 control steps x "
                                                          r"2000000 substeps of dt = 1e-09 s; the limit is 1e\+10\)"):
        simulate(exp.plant, pid, long, timing=Timing(1e-9, exp.control_dt, "rk4"))
    assert simulate(exp.plant, pid, one, timing=exp.timing).q.shape == (11, 1, 2)  # a sane one runs


# -- the scripts, as the user runs them ------------------------------------------------------------------
def _script(*args: str) -> tuple[subprocess.CompletedProcess, float]:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    return proc, time.perf_counter() - start


def _refused(proc: subprocess.CompletedProcess, seconds: float, *parts: str) -> None:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr + proc.stdout
    for part in parts:
        assert part in lines[0], f"{part!r} not in {lines[0]!r}"
    assert seconds < SECONDS, f"refused after {seconds:.0f} s"


def test_train_py_refuses_a_horizon_of_1e6_s_in_one_line(tmp_path):
    run = tmp_path / "run"
    proc, seconds = _script("train.py", "task.horizon=1e6", f"hydra.run.dir={run}")
    _refused(proc, seconds, "task.horizon = 1e+06 s at task.batch = 24", "TiB", "lower task.horizon or task.batch")
    assert not run.exists()  # nothing written


@pytest.fixture(scope="module")
def pid_run(configs, tmp_path_factory) -> Path:
    """A train run dir of the tuned PID alone (its checkpoint written here, no training)."""
    config = configs["pid smoke"]
    exp = build_experiment(config)
    _, pid = exp.build_controller("pid", config["controller"])
    run = tmp_path_factory.mktemp("pid_run")
    (run / ".hydra").mkdir()
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    save_checkpoint(run / "checkpoints" / "pid.pt", {**controller_to_dict(pid), "config": config,
                                                     "robot": exp.nominal.fingerprint(),
                                                     "train_state": {"stage": "pid", "epoch": 3}, "metrics": {}})
    return run


def test_evaluate_prepare_refuses_before_any_rollout(pid_run, monkeypatch):
    """evaluate.py's library half: the run is rebuilt, then each scenario is sized before its reference exists."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("evaluate", overrides=[f"run_dir={pid_run}", "scenario=all"]),
                                     resolve=True)
    (run,) = evaluate_lib.resolve_runs(validate_evaluate(cfg), CONF / "scenario")  # the defaults pass
    assert len(run.scenarios) >= 6 and len(run.controllers) == 3
    cfg = {**cfg, "horizon": 1e6, "scenario": configs_scenario("case1_sine")}
    built = []
    monkeypatch.setattr(evaluate_lib, "scenario_reference", lambda *a, **k: built.append(a))
    with pytest.raises(ConfigError) as err:
        evaluate_lib.resolve_runs(validate_evaluate(cfg), CONF / "scenario")
    assert not built  # refused before the scenario's reference was built
    # pid, fgs_pid (not saved: absent), ctc, mrgs: 3 controllers side by side on 1 + 3 copies of the reference,
    # their 3 trajectories and 3 of the check step, and the optimal row at trainer=smoke's timing.eval.dt = 2 ms
    # (one substep)
    # (one substep; its linearisation holds LINEARIZE_ELEMENTS instants at once, spread over the steps)
    row = STEP_WORDS * BACKWARD_FACTOR * 1 * LINEARIZE_ELEMENTS / 500_000_001 + 8 * 2 + 21
    need = math.ceil(500_000_001 * 2 * (3 * (1 + 6) + 6 * (RECORD_FIELDS + INFO_WORDS) + row) * 8)
    msg = str(err.value)
    assert msg.startswith(f"evaluating scenario case1_sine (1e+06 s) needs {format_bytes(need)} (5e+08 steps x 1 x "
                          "2 joints"), msg
    assert "lower horizon=, or optimal=null" in msg
    # 3 rollouts, 6 at the check step dt / 2 = 1 ms, 2 + 2 x 30 of the optimal row, of 5e8 control steps
    assert f"runs {71 * 500_000_001:.3g} integration steps one after another" in msg


@pytest.mark.slow  # a second script start (~10-25 s on the shared 2-core CI); train.py's is in the default suite
def test_evaluate_py_refuses_a_horizon_of_1e6_s_in_one_line(pid_run, tmp_path):
    """The run of the tuned PID alone, evaluated over 1e6 s."""
    out = tmp_path / "out"
    proc, seconds = _script("evaluate.py", f"run_dir={pid_run}", "horizon=1e6", f"hydra.run.dir={out}")
    _refused(proc, seconds, "evaluating scenario case1_sine (1e+06 s) needs", "TiB", "lower horizon=",
             "optimal=null")
    assert not out.exists()
