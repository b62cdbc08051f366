"""``evaluate.py runs=``: statistics over seeds, end to end (subprocesses, as a user runs them).

One ``python train.py -m seed=0,1,2 trainer=smoke`` sweep (module fixture, ~20 s) is aggregated
with a sweep dir (case 1, checked against the three runs evaluated one by one with ``run_dir=``:
the same per-run numbers, and the aggregate against the mean and t interval by hand, scipy's t)
and with a list of run dirs (case 3, whose settling times are partly undefined: left out of n).
Refusals: one run (a list of one, a sweep dir holding one), runs for different robots, and
``run_dir`` with ``runs``. The helpers and the two-at-a-time job pool are test_evaluate's.
"""

from __future__ import annotations

import csv
import math
import shutil
import statistics as stdlib
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scipy import stats as scipy_stats
from test_evaluate import DOF, REPO, Evaluations, describe, failed, load_json, run_script, succeeded

from fnn_torch.run.config import ConfigError, validate_evaluate

SEEDS = (0, 1, 2)
MAIN = "fnn"  # the runs' controller

pytestmark = pytest.mark.slow  # a 3-seed sweep trained and evaluated (~5 min on 2 cores): run with -m slow


def names(doc: dict) -> tuple[list[str], list[str]]:
    """(every controller of the runs' results, the baselines: all but the main one and "optimal")."""
    controllers = list(doc["runs"][0]["scenarios"][0]["controllers"])
    assert controllers[0] == MAIN and {"pid", "ctc", "mrgs", "ffnn_pid"} <= set(controllers), controllers
    return controllers, [c for c in controllers if c not in (MAIN, "optimal")]
TOL = {"rel": 1e-9, "abs": 1e-14}  # the aggregate against the same numbers by hand


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    """A Hydra multirun of three smoke trainings: <sweep>/<num>-two_link-seed<seed>/."""
    sweep = tmp_path_factory.mktemp("train") / "multirun"
    proc = run_script("train.py", "-m", f"seed={','.join(map(str, SEEDS))}", "trainer=smoke",
                      f"hydra.sweep.dir={sweep}")
    assert proc.returncode == 0, describe(proc)
    return sweep


def job_dirs(sweep: Path) -> list[Path]:
    return [sweep / f"{i}-two_link-seed{s}" for i, s in enumerate(SEEDS)]


@pytest.fixture(scope="module")
def evaluations(sweep, tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    runs = job_dirs(sweep)
    other = root / "run_one_link"  # seed 1's run, its config saying another robot
    shutil.copytree(runs[1], other)
    config = yaml.safe_load((other / ".hydra" / "config.yaml").read_text())
    config["robot"]["name"] = "one_link"
    (other / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    lonely = root / "lonely_sweep"
    shutil.copytree(runs[0], lonely / runs[0].name)
    jobs = {
        "sweep": [f"runs={sweep}", "horizon=0.2"],
        "list": [f"runs=[{','.join(map(str, runs))}]", "scenario=case3_step", "horizon=0.3"],
        **{f"seed{s}": [f"run_dir={r}", "horizon=0.2"] for s, r in zip(SEEDS, runs)},
        "one_run": [f"runs=[{runs[0]}]"],
        "sweep_of_one": [f"runs={lonely}"],
        "other_robot": [f"runs=[{runs[0]},{other}]"],
        "both": [f"run_dir={runs[0]}", f"runs={sweep}"],
    }
    evals = Evaluations(jobs, root)
    for name in jobs:  # longest first, two at a time
        evals[name]
    yield evals
    evals.pool.shutdown(wait=True, cancel_futures=True)


def by_hand(values: list) -> dict:
    """n, mean and the 95 % t interval of the defined values, written out (stdlib stdev, scipy's t)."""
    x = [v for v in values if v is not None and math.isfinite(v)]
    n = len(x)
    mean = sum(x) / n if n else math.nan
    half = scipy_stats.t.ppf(0.975, n - 1) * stdlib.stdev(x) / math.sqrt(n) if n > 1 else math.nan
    return {"n": n, "mean": mean, "low": mean - half, "high": mean + half}


def assert_stat(got: dict, values: list, what) -> None:
    want = by_hand(values)
    assert got["n"] == want["n"], (what, got, values)
    for key in ("mean", "low", "high"):
        if math.isnan(want[key]):
            assert got[key] is None, (what, key, got)  # JSON null
        else:
            assert got[key] == pytest.approx(want[key], **TOL), (what, key, got, want)


def check_aggregate(doc: dict, scenario: str) -> None:
    """Every statistic of the aggregate against the per-run results by hand."""
    (sc,) = doc["aggregate"]["scenarios"]
    controllers, baselines = names(doc)
    assert sc["scenario"] == scenario and list(sc["controllers"]) == controllers
    results = [run["scenarios"][0] for run in doc["runs"]]
    for name in controllers:
        for metric, per_joint in sc["controllers"][name].items():
            assert len(per_joint) == DOF
            for j, stat in enumerate(per_joint):
                assert_stat(stat, [r["controllers"][name][metric][j] for r in results], (name, metric, j))
    assert list(sc["paired"]) == baselines  # every baseline against the main controller
    for b, per_metric in sc["paired"].items():
        for metric, per_joint in per_metric.items():
            for j, p in enumerate(per_joint):
                pairs = [(r["controllers"][MAIN][metric][j], r["controllers"][b][metric][j]) for r in results]
                pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
                assert_stat(p["difference"], [x - y for x, y in pairs], (b, metric, j))
                assert_stat(p["ratio"], [x / y for x, y in pairs if y != 0], (b, metric, j))
                if metric == "rmse":
                    d = p["difference"]
                    assert p["verdict"] == ("better" if d["high"] < 0 else "worse" if d["low"] > 0
                                            else "no difference at 95 %"), p
                else:
                    assert "verdict" not in p


def check_csv(out: Path, doc: dict) -> None:
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    (sc,) = doc["aggregate"]["scenarios"]
    controllers, baselines = names(doc)
    value = {(r["controller"], r["metric"], r["joint"], r["statistic"]): r["value"]
             for r in rows if r["quantity"] == "value"}
    for name in controllers:
        for metric, per_joint in sc["controllers"][name].items():
            for j, stat in enumerate(per_joint):
                for key in ("n", "mean", "low", "high"):
                    cell = value[(name, metric, f"j{j}", key)]
                    assert (cell == "" if stat[key] is None else float(cell) == stat[key]), (name, metric, key)
    verdicts = {(r["versus"], r["joint"]): r["value"] for r in rows if r["statistic"] == "verdict"}
    assert verdicts == {(b, f"j{j}"): sc["paired"][b]["rmse"][j]["verdict"] for b in baselines for j in range(DOF)}


def check_report(out: Path, doc: dict, scenario: str, stdout: str) -> None:
    report = (out / "report.md").read_text()
    assert report.strip() in stdout  # printed too
    (sc,) = doc["aggregate"]["scenarios"]
    controllers, baselines = names(doc)
    assert f"## {scenario}" in report and "| controller | " in report and "| baseline | Δ rmse j0 [rad]" in report
    for name in controllers:
        rmse = sc["controllers"][name]["rmse"][0]
        assert f"| {name} | " in report
        assert f"{rmse['mean']:.3g} ± {rmse['half_width']:.3g} ({rmse['n']})" in report, (name, rmse)
    for b in baselines:  # | baseline | Δ j0 | ratio j0 | verdict j0 | Δ j1 | ...
        row = next(line for line in report.splitlines() if line.startswith(f"| {b} | ") and "[" in line)
        cells = [c.strip() for c in row.split("|")[1:-1]]
        assert cells[3::3] == [p["verdict"] for p in sc["paired"][b]["rmse"]], row


def test_sweep_dir_aggregate_equals_the_runs_by_hand(evaluations):
    proc, out = evaluations["sweep"].result()
    assert proc.returncode == 0, describe(proc)
    doc = load_json(out / "metrics.json")
    assert set(doc) == {"runs", "aggregate"}
    assert [r["seed"] for r in doc["runs"]] == list(SEEDS) == doc["aggregate"]["seeds"]
    assert doc["aggregate"]["main"] == MAIN and doc["aggregate"]["confidence"] == 0.95
    for seed, run in zip(SEEDS, doc["runs"]):  # each run evaluated as evaluate.py run_dir= does
        alone = load_json(succeeded(evaluations, f"seed{seed}") / "metrics.json")
        assert run["scenarios"] == [alone] and run["status"] is None
    check_aggregate(doc, "case1_sine")
    check_csv(out, doc)
    check_report(out, doc, "case1_sine", proc.stdout)
    assert (out / "figures" / "case1_sine_comparison.png").is_file()  # the first run's figures


def test_list_of_runs_leaves_undefined_metrics_out_of_n(evaluations):
    proc, out = evaluations["list"].result()
    assert proc.returncode == 0, describe(proc)
    doc = load_json(out / "metrics.json")
    assert [r["run_dir"] for r in doc["runs"]] == doc["aggregate"]["runs"]
    check_aggregate(doc, "case3_step")
    check_csv(out, doc)
    check_report(out, doc, "case3_step", proc.stdout)
    # at horizon 0.3 s some steps never settle (null): their n is below the number of runs
    ns = [s["n"] for per_joint in doc["aggregate"]["scenarios"][0]["controllers"][MAIN].values() for s in per_joint]
    assert min(ns) < len(SEEDS) and max(ns) == len(SEEDS), ns


@pytest.mark.parametrize("case, expected", [
    ("one_run", "config key runs is ['"),
    ("sweep_of_one", "holds 1 train run dir(s)"),
    ("other_robot", "differ in robot.name: 'two_link' -> 'one_link'"),
    ("both", "config keys run_dir="),
])
def test_bad_runs_give_one_line(evaluations, case, expected):
    msg = failed(evaluations, case)
    proc, out = evaluations[case].result()
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), msg
    assert expected in lines[0], lines[0]
    if case == "one_run":
        assert "at least 2" in lines[0]
    if case == "both":
        assert "runs=" in lines[0] and "give one of run_dir" in lines[0]
    assert not out.exists()  # refused before any output


@pytest.mark.parametrize("given, expected", [
    ({"runs": []}, "config key runs is []; allowed: a sweep dir (train.py -m) or a list of at least 2 train run dirs"),
    ({"runs": ["a"]}, "config key runs is ['a']; allowed"),
    ({"runs": ["a", ""]}, "config key runs is ['a', '']"),
    ({"runs": 3}, "config key runs is 3"),
    ({"runs": "sweep", "checkpoint": "a.pt"}, "config keys checkpoint='a.pt' and runs='sweep' are given together"),
    ({"runs": "sweep", "run_dir": "r", "checkpoint": "a.pt"},
     "config keys run_dir='r' and checkpoint='a.pt' and runs='sweep' are given together; give one of run_dir"),
])
def test_runs_key_is_validated(given, expected):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("evaluate"), resolve=True)
    assert cfg["runs"] is None
    assert validate_evaluate({**cfg, "runs": ["a", "b"]})["runs"] == ["a", "b"]
    with pytest.raises(ConfigError) as info:
        validate_evaluate({**cfg, **given})
    assert str(info.value).startswith(expected) and "\n" not in str(info.value), str(info.value)
