"""``evaluate.py`` end to end on one smoke training run (subprocesses, as a user runs them).

One ``python train.py trainer=smoke`` run (module fixture) is evaluated on case 1 (every output
and its schema: metrics.json, metrics.csv, report.md, figures, TensorBoard), case 3 (step
metrics), case 2 (coupling index), the robustness grid, ``checkpoint=`` instead of ``run_dir=``
(same numbers), and ``scenario=all`` (the experiment scenarios, defined for puma560/one_link,
listed as skipped). Refusals: a scenario for another robot, a run dir whose config names another
robot than its checkpoints, a checkpoint carrying pickled code (refused by ``weights_only=True``
without running it), and neither ``run_dir`` nor ``checkpoint`` given.

Cost: a smoke training takes ~20 s and an evaluation ~5-15 s on 2 cores (imports, eager
rollouts, figures), so horizons are 0.2-0.3 s and the evaluations are started together, two at a
time, when the module's first test asks for one (only those the selected tests declare with
``@uses``); each test waits for its own.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
import yaml

from fnn_torch import load_robot
from fnn_torch.run.checkpoint import CheckpointError, load_checkpoint

REPO = Path(__file__).resolve().parents[1]
CONTROLLERS = ["fnn", "pid", "fgs_pid", "ctc", "mrgs", "ffnn_pid", "ffnn"]
ERRORS = ["rmse", "max_abs_error", "iae", "ise", "itae"]
TRACKING = ERRORS + ["effort", "peak_u", "saturation_fraction"]
STEP = ["overshoot", "rise_time", "settling_time", "steady_state_error"]
DOF = 2  # two_link
WORKERS = 2  # concurrent evaluations (2 cores)
TIMEOUT = 300  # s, per subprocess


def run_script(script: str, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, script, *overrides], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=TIMEOUT)


def describe(proc: subprocess.CompletedProcess) -> str:
    return f"exit {proc.returncode}\n--- stdout\n{proc.stdout[-4000:]}\n--- stderr\n{proc.stderr[-4000:]}"


class Payload:
    """Unpickling this calls ``open(marker, "w")``: a stand-in for arbitrary code in a checkpoint."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def plant_code(path: Path, evil) -> None:
    """Rewrite the checkpoint at ``path`` with an extra entry that only full unpickling can restore."""
    data = torch.load(path, weights_only=True)
    torch.save({**data, "evil": evil}, path)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "run"
    proc = run_script("train.py", "trainer=smoke", f"hydra.run.dir={out}")
    assert proc.returncode == 0, describe(proc)
    for name in ("ffnn", "fngs", "pid", "last"):
        assert (out / "checkpoints" / f"{name}.pt").is_file(), name
    assert (out / ".hydra" / "config.yaml").is_file()
    return out


@pytest.fixture(scope="module")
def prepared(run_dir, tmp_path_factory) -> dict[str, Path]:
    """Altered copies of the smoke run: config for another robot, a checkpoint with pickled code."""
    root = tmp_path_factory.mktemp("prepared")
    other = root / "other_robot"
    shutil.copytree(run_dir, other)
    config_file = other / ".hydra" / "config.yaml"
    config = yaml.safe_load(config_file.read_text())
    assert config["robot"]["name"] == "two_link"
    config["robot"]["name"] = "one_link"
    config_file.write_text(yaml.safe_dump(config, sort_keys=False))

    evil = root / "evil"
    shutil.copytree(run_dir, evil)
    marker = root / "evil_ran"
    plant_code(evil / "checkpoints" / "fngs.pt", Payload(marker))
    return {"other_robot": other, "evil": evil, "marker": marker}


def uses(*jobs: str):
    """Declare the evaluations a test reads, so that the module fixture starts only the selected tests' jobs."""
    def mark(fn):
        fn.evaluations = jobs
        return fn
    return mark


class Evaluations:
    """name → Future of (CompletedProcess, output dir); a job not prefetched is submitted when first asked for."""

    def __init__(self, jobs: dict[str, list[str]], root: Path):
        self.jobs, self.root, self.futures = jobs, root, {}
        self.pool = ThreadPoolExecutor(max_workers=WORKERS)

    def _run(self, name: str):
        out = self.root / name
        return run_script("evaluate.py", *self.jobs[name], f"hydra.run.dir={out}"), out

    def __getitem__(self, name: str) -> Future:
        if name not in self.futures:
            self.futures[name] = self.pool.submit(self._run, name)
        return self.futures[name]


@pytest.fixture(scope="module")
def evaluations(request, run_dir, prepared, tmp_path_factory):
    """Every evaluation the selected tests use, started together (longest first), two at a time."""
    root = tmp_path_factory.mktemp("eval")
    ckpt = run_dir / "checkpoints" / "fngs.pt"
    jobs = {
        "all": [f"run_dir={run_dir}", "scenario=all", "horizon=0.2", "optimal=null"],
        "case2": [f"run_dir={run_dir}", "scenario=case2_decoupling", "horizon=0.2", "optimal=null"],
        "case1": [f"run_dir={run_dir}", "horizon=0.3"],
        "case3": [f"run_dir={run_dir}", "scenario=case3_step", "horizon=0.3", "optimal=null"],
        "checkpoint": [f"checkpoint={ckpt}", "horizon=0.3"],
        "robustness": [f"run_dir={run_dir}", "scenario=robustness", "horizon=0.2", "optimal=null"],
        "wrong_scenario": [f"run_dir={run_dir}", "scenario=experiment_sine", "horizon=0.2"],
        "other_robot": [f"run_dir={prepared['other_robot']}", "horizon=0.2"],
        "evil": [f"run_dir={prepared['evil']}", "horizon=0.2"],
        "missing_both": ["horizon=0.2"],
        "missing_run_dir": [f"run_dir={root / 'no_such_run'}", "horizon=0.2"],
        "missing_checkpoint": [f"checkpoint={root / 'no_such.pt'}", "horizon=0.2"],
        "bad_compile": [f"run_dir={run_dir}", "horizon=0.2", "compile=yes"],
    }
    wanted = {job for item in request.session.items if item.path == request.path
              for job in getattr(getattr(item, "function", None), "evaluations", ())}
    evals = Evaluations(jobs, root)
    for name in jobs:
        if name in wanted:
            evals[name]
    yield evals
    evals.pool.shutdown(wait=True, cancel_futures=True)


def succeeded(evaluations, name) -> Path:
    proc, out = evaluations[name].result()
    assert proc.returncode == 0, describe(proc)
    return out


def failed(evaluations, name) -> str:
    proc, _ = evaluations[name].result()
    assert proc.returncode != 0, describe(proc)
    assert "Traceback" not in proc.stderr, describe(proc)  # a clear message, not a crash
    return proc.stderr + proc.stdout


def load_json(path: Path):
    """Parse metrics.json (strictness is checked by test_metrics_json_is_strict_json)."""
    return json.loads(path.read_text())


# NaN (JSON null) where undefined: a settling time past the horizon; the reversal error of a reference without a
# velocity reversal (a 0.3 s slice of a 10 s sine has none), the lag of a response that does not move
STEP_UNDEFINED = {"overshoot", "rise_time", "settling_time", "steady_state_error", "reversal_rmse",
                  "reversal_max_error", "lag"}


def check_result(result: dict, scenario: str, metrics: list[str]) -> None:
    assert result["scenario"] == scenario
    assert result["robot"] == "two_link"
    names = list(result["controllers"])
    assert names == CONTROLLERS + (["optimal"] if "optimal" in result else []), names
    for name, values in result["controllers"].items():
        for metric in metrics:
            assert metric in values, (name, metric)
        for metric, per_joint in values.items():
            assert isinstance(per_joint, list) and len(per_joint) == DOF, (name, metric)
            # a number, or null where the metric is undefined (a step that never settles within the horizon)
            assert all(isinstance(v, float) or (v is None and metric in STEP_UNDEFINED) for v in per_joint), \
                (name, metric, per_joint)
        # a rollout always has finite, non-negative tracking and effort metrics
        for metric in set(TRACKING) & set(values):
            assert all(math.isfinite(v) and v >= 0 for v in values[metric]), (name, metric)
        assert all(0 <= v <= 1 for v in values.get("saturation_fraction", []))
        assert all(m <= p for m, p in zip(values["rmse"], values["max_abs_error"]))


def check_report(report: str, result: dict) -> None:
    lines = report.splitlines()
    header = [i for i, line in enumerate(lines) if line.startswith("| controller |")]
    assert header, report
    i = header[0]
    assert lines[i + 1].startswith("|---|")
    rows = [line.split("|")[1].strip() for line in lines[i + 2:i + 2 + len(CONTROLLERS)]]
    assert rows == CONTROLLERS, report
    assert set(result["status"]) == set(CONTROLLERS) | ({"optimal"} if "optimal" in result else set()), \
        result.get("status")
    tracking = {n: v for n, v in result["controllers"].items()
                if "lost" not in result["status"][n] and n != "optimal"}  # the optimal row is no controller
    if not tracking:  # never a winner among controllers that all lost the reference
        assert any(line.startswith("Every controller lost the reference") for line in lines), report
        return
    mean = {n: sum(v["rmse"]) / DOF for n, v in tracking.items()}
    best = min(mean, key=mean.get)
    verdicts = [line for line in lines if line.startswith("Lowest mean RMSE:")]
    assert len(verdicts) == 1, report
    assert verdicts[0].startswith(f"Lowest mean RMSE: **{best}**")  # the best of those that track
    if {"fnn", "pid"} <= set(tracking):  # ... and compares the proposed controller with the PID
        assert "pid" in verdicts[0].split(").", 1)[1].lower()


def check_png(path: Path) -> None:
    data = path.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n", path


# -- case 1: every output and its schema --------------------------------------------------------
@uses("case1")
def test_case1_writes_every_output(evaluations):
    out = succeeded(evaluations, "case1")
    result = load_json(out / "metrics.json")
    # the optimal row by default, and the convergence check (timing.eval.check: true)
    assert set(result) == {"scenario", "robot", "controllers", "status", "optimal", "convergence"}
    check = result["convergence"]
    assert set(check) == {"dt", "check_dt", "tolerance", "controllers"} and check["tolerance"] == 0.01
    assert set(check["controllers"]) == set(result["controllers"]) - {"optimal"}
    assert all(set(c) == {"change", "where", "converged"} for c in check["controllers"].values())
    check_result(result, "case1_sine", TRACKING)
    assert set(result["optimal"]) == {"iterations", "converged", "tolerance", "method", "warm_start"}
    best = result["controllers"]["optimal"]["rmse"]
    for name in CONTROLLERS:  # the best achievable is no worse than any controller, joint by joint
        assert all(o <= c for o, c in zip(best, result["controllers"][name]["rmse"])), name
    assert "rmse/opt j0" in (out / "report.md").read_text()
    for values in result["controllers"].values():
        assert not set(values) & set(STEP) and "coupling_index" not in values

    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["scenario", "robot", "controller", "metric", "j0", "j1"]
    assert len(rows) == 1 + sum(len(values) for values in result["controllers"].values())
    assert len(rows) > 1 + (len(CONTROLLERS) + 1) * len(TRACKING)  # and the reversal error and lag
    for scenario, robot, name, metric, *joints in rows[1:]:
        assert (scenario, robot) == ("case1_sine", "two_link")
        assert [None if v in ("", "nan") else float(v) for v in joints] == result["controllers"][name][metric]

    report = (out / "report.md").read_text()
    assert "## case1_sine" in report
    check_report(report, result)

    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    expected = {f"case1_sine_{n}.png" for n in CONTROLLERS} | {"case1_sine_comparison.png", "case1_sine_fnn_gains.png"}
    assert expected <= set(figs), figs
    for p in (out / "figures").glob("*.png"):
        check_png(p)

    events = list((out / "tb").glob("events.out.tfevents.*"))
    assert events and all(p.stat().st_size > 0 for p in events)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    for name in CONTROLLERS:
        for j in range(DOF):
            (event,) = acc.Scalars(f"eval/case1_sine/{name}_rmse_j{j}")
            assert event.value == pytest.approx(result["controllers"][name]["rmse"][j], rel=1e-6)
        assert f"case1_sine/{name}" in acc.Tags()["images"]


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
@uses("checkpoint", "case1")
def test_checkpoint_argument_gives_the_same_evaluation(evaluations):
    out = succeeded(evaluations, "checkpoint")
    result = load_json(out / "metrics.json")
    check_result(result, "case1_sine", TRACKING)
    reference = load_json(succeeded(evaluations, "case1") / "metrics.json")
    assert result == reference  # same run, same horizon: deterministic
    for name in ("metrics.csv", "report.md"):
        assert (out / name).is_file()
    assert list((out / "figures").glob("*.png")) and list((out / "tb").glob("events.out.tfevents.*"))


@uses("case3")
def test_case3_step_metrics(evaluations):
    out = succeeded(evaluations, "case3")
    result = load_json(out / "metrics.json")
    check_result(result, "case3_step", TRACKING + STEP)
    for name, values in result["controllers"].items():
        for metric in STEP:
            for v in values[metric]:
                assert v is None or v >= 0, (name, metric, v)
        for v in values["rise_time"] + values["settling_time"]:
            assert v is None or v <= 0.2 + 1e-9  # the step is at 0.1 s of the 0.3 s horizon
        # |r_final − q(T)| ≤ max |e| with r_final = 0.5 rad
        assert all(s <= m + 1e-12 for s, m in zip(values["steady_state_error"], values["max_abs_error"]))
        if name != "ffnn":  # feedback holds q(0.1 s) = 0; the FF-NN alone drifts (its bias) before the step
            # e = 0.5 rad right after the step; with an FF-NN its bias moves the arm < 1 mrad before feedback holds it
            slack = 1e-3 if name in ("fnn", "ffnn_pid") else 1e-9
            assert all(m >= 0.5 - slack for m in values["max_abs_error"]), (name, values["max_abs_error"])
    report = (out / "report.md").read_text()
    assert "overshoot j0 [%]" in report and "settling_time j1 [s]" in report
    check_report(report, result)
    rows = list(csv.reader(open(out / "metrics.csv", newline="")))
    assert {r[3] for r in rows[1:]} >= set(STEP)
    check_png(out / "figures" / "case3_step_comparison.png")


@uses("case2")
def test_case2_coupling_index(evaluations):
    out = succeeded(evaluations, "case2")
    result = load_json(out / "metrics.json")
    check_result(result, "case2_decoupling", TRACKING + ["coupling_index"])
    for values in result["controllers"].values():
        assert all(math.isfinite(v) and v >= 0 for v in values["coupling_index"])
    rows = list(csv.reader(open(out / "metrics.csv", newline="")))
    assert sum(r[3] == "coupling_index" for r in rows[1:]) == len(CONTROLLERS)
    check_report((out / "report.md").read_text(), result)


@uses("robustness")
def test_robustness_grid(evaluations):
    out = succeeded(evaluations, "robustness")
    result = load_json(out / "metrics.json")
    check_result(result, "robustness", ERRORS)  # the grid reports tracking errors only
    grid = result["grid"]
    assert len(grid["points"]) == 27  # 3 payloads × 3 friction scales × 3 inertia scales
    assert {tuple(sorted(p)) for p in grid["points"]} == {("friction_scale", "inertia_scale", "payload")}
    assert {(p["payload"], p["friction_scale"], p["inertia_scale"]) for p in grid["points"]} == {
        (a, b, c) for a in (0.0, 1.0, 2.0) for b in (0.5, 1.0, 3.0) for c in (0.7, 1.0, 1.3)}
    assert list(grid["rmse"]) == CONTROLLERS
    for name, per_point in grid["rmse"].items():
        assert len(per_point) == 27 and all(math.isfinite(v) and v >= 0 for v in per_point)
        # the controller's summary is the grid mean
        assert sum(result["controllers"][name]["rmse"]) / DOF == pytest.approx(sum(per_point) / 27, rel=1e-9)
    check_png(out / "figures" / "robustness.png")
    check_report((out / "report.md").read_text(), result)


@uses("all")
def test_all_scenarios_skip_those_for_other_robots(evaluations):
    out = succeeded(evaluations, "all")
    doc = load_json(out / "metrics.json")
    assert set(doc) == {"scenarios"}
    names = [r["scenario"] for r in doc["scenarios"]]
    # the paper's two_link cases and the scenarios for any arm (in file-name order)
    assert names == ["arm_payload", "arm_sine", "arm_step", "case1_sine", "case2_decoupling", "case3_step",
                     "robustness"]
    for result in doc["scenarios"]:
        check_result(result, result["scenario"], ERRORS if result["scenario"] == "robustness" else TRACKING)
    report = (out / "report.md").read_text()
    skipped = report.split("## skipped", 1)
    assert len(skipped) == 2, report
    for name in ("experiment_sine", "experiment_payload"):
        assert name in skipped[1] and f"## {name}" not in report
        assert name not in names
    assert "two_link" in skipped[1] and "puma560" in skipped[1] and "one_link" in skipped[1]
    for name in names:
        assert f"## {name}" in skipped[0]
    rows = list(csv.reader(open(out / "metrics.csv", newline="")))
    assert {r[0] for r in rows[1:]} == set(names)
    check_png(out / "figures" / "robustness.png")
    check_png(out / "figures" / "case3_step_comparison.png")


@uses("case3")
def test_metrics_json_is_strict_json(evaluations):
    """Undefined metrics (e.g. a settling time beyond the horizon) must be valid JSON, i.e. null."""
    out = succeeded(evaluations, "case3")
    text = (out / "metrics.json").read_text()

    def reject(token):
        raise ValueError(f"{token} is not JSON")

    strict = json.loads(text, parse_constant=reject)  # NaN/Infinity tokens would raise
    # at horizon 0.3 s some step never settles: its settling time is undefined, written as null
    assert any(v is None for c in strict["controllers"].values() for vs in c.values() for v in vs)


# -- refusals -------------------------------------------------------------------------------------
@uses("wrong_scenario")
def test_scenario_for_another_robot_is_refused(evaluations):
    msg = failed(evaluations, "wrong_scenario")
    assert "experiment_sine" in msg and "two_link" in msg and "puma560" in msg and "one_link" in msg, msg


@uses("other_robot")
def test_run_dir_for_another_robot_is_refused(evaluations):
    msg = failed(evaluations, "other_robot")
    assert "two_link" in msg and "one_link" in msg, msg  # checkpoints made for two_link, config says one_link
    assert "checkpoints" in msg, msg


@uses("evil")
def test_checkpoint_with_pickled_code_is_refused(evaluations, prepared):
    msg = failed(evaluations, "evil")
    assert str(prepared["evil"] / "checkpoints" / "fngs.pt") in msg, msg
    assert "weights_only" in msg, msg
    assert not prepared["marker"].exists()  # the payload never ran


@pytest.mark.parametrize("evil", ["function", "object"])
def test_load_checkpoint_refuses_pickled_code(run_dir, tmp_path, evil):
    marker = tmp_path / "ran"
    path = tmp_path / "fngs.pt"
    shutil.copy(run_dir / "checkpoints" / "fngs.pt", path)
    plant_code(path, os.system if evil == "function" else Payload(marker))
    with pytest.raises(CheckpointError, match="fngs.pt") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)
    assert not marker.exists()
    if evil == "object":  # the payload is live: full unpickling would have run it
        torch.load(path, weights_only=False)["evil"].close()
        assert marker.exists()


def test_load_checkpoint_for_another_robot_or_kind(run_dir):
    path = run_dir / "checkpoints" / "fngs.pt"
    two_link = load_robot("two_link").fingerprint()
    assert load_checkpoint(path, kind="fngs", robot=two_link)["kind"] == "fngs"
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, kind="fngs", robot=load_robot("one_link").fingerprint())
    assert "two_link" in str(info.value) and "one_link" in str(info.value) and "fngs.pt" in str(info.value)
    with pytest.raises(CheckpointError, match="'ffnn'"):
        load_checkpoint(path, kind="ffnn")


@pytest.mark.parametrize("case, expected", [
    ("missing_both", "run_dir="),
    ("missing_run_dir", "no_such_run"),
    ("missing_checkpoint", "no_such.pt"),
    ("bad_compile", "config key compile is 'yes'; allowed: one of true, false, auto or null"),
])
@uses("missing_both", "missing_run_dir", "missing_checkpoint", "bad_compile")
def test_missing_inputs_give_a_clear_error(evaluations, case, expected):
    msg = failed(evaluations, case)
    assert msg.lstrip().startswith("error:") or "\nerror:" in msg, msg
    assert expected in msg, msg
    if case == "missing_both":
        assert "checkpoint=" in msg, msg
