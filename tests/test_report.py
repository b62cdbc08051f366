"""fnn_torch.eval.report: evaluate.py's report.md, metrics.csv and metrics.json from hand-made results.

Every expected line is written out here, from the result dicts below (not from the renderer), so a change in
what evaluate.py writes fails here first. Also: the entry scripts stay short (issue 21: <= 200 lines).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from fnn_torch.eval import report
from fnn_torch.eval.task import Scenario

REPO = Path(__file__).resolve().parents[1]
NAN = float("nan")

# One run, one scenario: evaluation.evaluate_scenario's layout, two joints.
RESULT = {"scenario": "sine", "robot": "two_link",
          "controllers": {"fnn": {"rmse": [0.01, 0.02], "effort": [1.5, 2.0], "nyquist_energy": [0.0, 0.0]},
                          "pid": {"rmse": [0.02, 0.04], "effort": [1.0, 3.0], "nyquist_energy": [0.0, 0.0]}},
          "status": {"fnn": "ok", "pid": "ok"}}
SINE, STEP = Scenario("sine"), Scenario("step", reference={"kind": "step"}, step=True)


def test_report_metrics_are_those_of_the_scenario_kind_that_the_result_has():
    assert report.report_metrics(SINE, RESULT) == ["rmse", "effort"]  # nyquist_energy: not a report column
    assert report.report_metrics(STEP, RESULT) == ["rmse"]


def test_run_report_of_one_scenario():
    lines = report.run_report("runs/a", None, [SINE], [RESULT], ["scenario case9 is defined for robot puma560"])
    assert lines == [
        "# Closed-loop evaluation", "", "run: `runs/a`", "",
        "## sine", "",
        "| controller | rmse j0 [rad] | rmse j1 [rad] | effort j0 [u² s] | effort j1 [u² s] | status |\n"
        "|---|---:|---:|---:|---:|---|\n"
        "| fnn | **0.01** | **0.02** | 1.5 | **2** | ok |\n"
        "| pid | 0.02 | 0.04 | **1** | 3 | ok |", "",
        "Lowest mean RMSE: **fnn** (0.015 rad). Tuned PID / proposed mean RMSE = 2.00: the proposed controller is "
        "better.", "",
        "## skipped", "", "- scenario case9 is defined for robot puma560", "",
    ]
    unfinished = report.run_report("runs/a", "unfinished (stage pid, epoch 2)", [SINE], [RESULT])
    assert unfinished[2] == "run: `runs/a` — **unfinished (stage pid, epoch 2)**"
    assert "## skipped" not in unfinished and unfinished[-1] == ""


def test_run_rows_hold_every_metric_per_joint():
    assert report.run_rows([SINE], [RESULT], "two_link", 2) == [
        ["scenario", "robot", "controller", "metric", "j0", "j1"],
        ["sine", "two_link", "fnn", "rmse", 0.01, 0.02],
        ["sine", "two_link", "fnn", "effort", 1.5, 2.0],
        ["sine", "two_link", "fnn", "nyquist_energy", 0.0, 0.0],
        ["sine", "two_link", "pid", "rmse", 0.02, 0.04],
        ["sine", "two_link", "pid", "effort", 1.0, 3.0],
        ["sine", "two_link", "pid", "nyquist_energy", 0.0, 0.0],
    ]


# Two seeds, one joint: statistics.aggregate_runs' layout, written by hand.
def _interval(n, mean, low=None, high=None):
    return {"n": n, "mean": mean, "low": low, "high": high, "half_width": None if low is None else (high - low) / 2}


PER_RUN = [{"run_dir": "runs/0", "seed": 0, "status": None,
            "scenarios": [{"scenario": "sine", "robot": "one_link", "controllers": {"fnn": {"rmse": [0.01]}}}]},
           {"run_dir": "runs/1", "seed": 1, "status": "unfinished (stage pid, epoch 2)", "scenarios": []}]
AGGREGATE = {"confidence": 0.95, "main": "fnn", "seeds": [0, 1], "runs": ["runs/0", "runs/1"], "scenarios": [{
    "scenario": "sine", "robot": "one_link",
    "controllers": {"fnn": {"rmse": [_interval(2, 0.01, 0.005, 0.015)]}, "pid": {"rmse": [_interval(1, 0.03)]}},
    "paired": {"pid": {"rmse": [{"difference": _interval(2, -0.02, -0.03, -0.01),
                                 "ratio": _interval(2, 0.5, 0.25, 0.75), "verdict": "better"}]}},
    "optimal": {"rmse": [_interval(2, 2.0, 1.5, 2.5)]},
    "status": {"fnn": ["ok", "ok"], "pid": ["ok", None]}, "diverged": {"pid": 1}}]}


def test_aggregate_report_over_two_seeds():
    lines = report.aggregate_report(AGGREGATE, PER_RUN, [SINE], ["a skipped scenario"])
    assert lines == [
        "# Closed-loop evaluation over seeds", "",
        "2 runs of one experiment (seeds 0, 1); cells are the mean over seeds ± the half-width of its 95 % Student-t "
        "interval (n: runs where the metric is defined).", "",
        "- seed 0: `runs/0`", "- seed 1: `runs/1` — **unfinished (stage pid, epoch 2)**", "",
        "## sine", "",
        "| controller | rmse j0 [rad] | status |", "|---|---:|---|",
        "| fnn | 0.01 ± 0.005 (2) | ok (2/2) |",
        "| pid | 0.03 (1) | ok (1/2), n/a (1/2) |", "",
        "- pid diverged in 1 of 2 runs (left out of its n)", "",
        "Paired over seeds, RMSE: Δ = fnn − baseline (mean [95 % interval] (n)), ratio = fnn / baseline; verdict: "
        "does Δ's interval exclude 0?", "",
        "| baseline | Δ rmse j0 [rad] | fnn/baseline j0 | verdict j0 |", "|---|---:|---:|---|",
        "| pid | -0.02 [-0.03, -0.01] (2) | 0.5 [0.25, 0.75] (2) | better |", "",
        "fnn RMSE × optimal: j0 2 [1.5, 2.5] (2)", "",
        "## skipped", "", "- a skipped scenario", "",
    ]


def test_aggregate_rows_one_per_statistic_undefined_empty():
    rows = report.aggregate_rows(AGGREGATE)
    assert rows[0] == ["scenario", "robot", "controller", "versus", "quantity", "metric", "joint", "statistic", "value"]
    key = ["sine", "one_link"]
    assert rows[1:] == [
        [*key, "fnn", "", "value", "rmse", "j0", "n", 2], [*key, "fnn", "", "value", "rmse", "j0", "mean", 0.01],
        [*key, "fnn", "", "value", "rmse", "j0", "low", 0.005], [*key, "fnn", "", "value", "rmse", "j0", "high", 0.015],
        [*key, "pid", "", "value", "rmse", "j0", "n", 1], [*key, "pid", "", "value", "rmse", "j0", "mean", 0.03],
        [*key, "pid", "", "value", "rmse", "j0", "low", ""], [*key, "pid", "", "value", "rmse", "j0", "high", ""],
        [*key, "fnn", "pid", "difference", "rmse", "j0", "n", 2],
        [*key, "fnn", "pid", "difference", "rmse", "j0", "mean", -0.02],
        [*key, "fnn", "pid", "difference", "rmse", "j0", "low", -0.03],
        [*key, "fnn", "pid", "difference", "rmse", "j0", "high", -0.01],
        [*key, "fnn", "pid", "difference", "rmse", "j0", "verdict", "better"],
        [*key, "fnn", "pid", "ratio", "rmse", "j0", "n", 2], [*key, "fnn", "pid", "ratio", "rmse", "j0", "mean", 0.5],
        [*key, "fnn", "pid", "ratio", "rmse", "j0", "low", 0.25],
        [*key, "fnn", "pid", "ratio", "rmse", "j0", "high", 0.75],
        [*key, "fnn", "optimal", "ratio", "rmse", "j0", "n", 2],
        [*key, "fnn", "optimal", "ratio", "rmse", "j0", "mean", 2.0],
        [*key, "fnn", "optimal", "ratio", "rmse", "j0", "low", 1.5],
        [*key, "fnn", "optimal", "ratio", "rmse", "j0", "high", 2.5],
    ]


def test_write_outputs_strict_json_csv_and_the_printed_report(tmp_path, capsys):
    out = {"controllers": {"fnn": {"settling_time": [NAN, 0.5], "change": [math.inf, -math.inf]}}}
    rows = [["scenario", "j0"], ["sine", 0.25], ["step", ""]]
    returned = report.write_outputs(tmp_path, out, rows, ["# Closed-loop evaluation", "", "ok", ""])
    assert returned is out
    assert json.loads((tmp_path / "metrics.json").read_text()) == {
        "controllers": {"fnn": {"settling_time": [None, 0.5], "change": [None, None]}}}
    assert (tmp_path / "metrics.csv").read_bytes() == b"scenario,j0\r\nsine,0.25\r\nstep,\r\n"  # csv's line end
    with open(tmp_path / "metrics.csv", newline="") as f:
        assert list(csv.reader(f)) == [["scenario", "j0"], ["sine", "0.25"], ["step", ""]]
    assert (tmp_path / "report.md").read_text() == "# Closed-loop evaluation\n\nok\n"
    assert capsys.readouterr().out == f"# Closed-loop evaluation\n\nok\n\noutputs: {tmp_path}\n"


def test_entry_scripts_stay_short():
    """Issue 21: the scripts hold the Hydra entry point and the wiring; the library holds the rest."""
    for script in ("evaluate.py", "train.py"):
        lines = (REPO / script).read_text().count("\n")
        assert lines <= 200, f"{script} has {lines} lines; keep it <= 200 (move library logic into fnn_torch/)"


def test_grid_report_per_cell_over_runs():
    """A robustness result with the optimal row per cell: every cell's line, written out by hand."""
    points = [{"payload": 0.0, "friction_scale": 1.0, "inertia_scale": 1.0},
              {"payload": 2.0, "friction_scale": 1.0, "inertia_scale": 1.0}]

    def run(fnn, lost):
        return {"scenario": "robustness", "grid": {"points": points, "feasible": [True, False],
                                                    "rmse": {"fnn": fnn, "optimal": [1e-10, 0.05]},
                                                    "lost": {"fnn": lost, "optimal": [False, True]}}}

    lines = report.grid_report([run([1e-4, 0.1], [False, True]), run([3e-4, 0.2], [False, True])], "fnn")
    assert lines[2:6] == [
        "| payload | friction_scale | inertia_scale | optimal tracks | optimal RMSE [rad] | fnn RMSE [rad] | "
        "fnn / optimal | fnn lost |",
        "|---:|---:|---:|---|---:|---:|---:|---|",
        "| 0 | 1 | 1 | yes | 1e-10 | 0.0002 | 2e+06 | 0/2 |",
        "| 2 | 1 | 1 | no | 0.05 | 0.15 | 3 | 2/2 |",
    ]
    assert lines[-2] == "1 of 2 cells are tracked by the optimal row; fnn loses 0 of them in some run."
    assert report.grid_report([{"scenario": "robustness", "grid": {"points": points, "rmse": {}}}]) == []
    assert report.grid_report([RESULT]) == []
