"""An evaluation rendered for files and the terminal: report.md, metrics.csv and metrics.json (evaluate.py's outputs).

Pure functions of plain-data results: one run's results in
:func:`fnn_torch.eval.evaluation.evaluate_scenario`'s layout, one per scenario; statistics over seeds in
:func:`fnn_torch.eval.statistics.aggregate_runs`'s layout. Each returns the lines of report.md or the rows of
metrics.csv; :func:`write_outputs` writes the three files and prints the report. Undefined numbers (None, NaN,
±inf) read "n/a" in the report, are empty cells in the CSV and null in the JSON.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

from ..control.registry import role
from ..schema import kill_point
from .evaluation import FEASIBLE_FRACTION, OPTIMAL, format_table, verdict
from .metrics import METRIC_UNITS

__all__ = ["REPORT_METRICS", "report_metrics", "run_report", "run_rows", "aggregate_report", "aggregate_rows",
           "nan_to_null", "write_outputs"]

# The columns of a scenario's table: tracking metrics, or step-response metrics for a step (Scenario.step).
REPORT_METRICS = {False: ("rmse", "max_abs_error", "iae", "ise", "coupling_index", "reversal_rmse", "lag", "effort",
                          "saturation_fraction"),
                  True: ("overshoot", "rise_time", "settling_time", "steady_state_error", "rmse")}


def report_metrics(scenario, result: dict) -> list[str]:
    """The metrics a report table shows for ``scenario``: those of REPORT_METRICS the result has."""
    first = next(iter(result["controllers"].values()))
    return [m for m in REPORT_METRICS[scenario.step] if m in first]


def _skipped(skipped: list[str]) -> list[str]:
    """The report's last section: why each scenario not evaluated was skipped (scenario=all)."""
    return ["## skipped", "", *[f"- {s}" for s in skipped], ""] if skipped else []


# -- one run ----------------------------------------------------------------------------------------
def run_report(run_path, status: str | None, scenarios: list, results: list[dict],
               skipped: list[str] = ()) -> list[str]:
    """report.md of one run: per scenario its table (format_table without the title line) and verdict."""
    header = f"run: `{run_path}`" + (f" — **{status}**" if status else "")
    lines = ["# Closed-loop evaluation", "", header, ""]
    for scenario, result in zip(scenarios, results):
        table = format_table(result, report_metrics(scenario, result))
        lines += [f"## {scenario.name}", "", table.split("\n", 1)[1], "", verdict(result), ""]
        lines += grid_report([result])
    return lines + _skipped(skipped)


def grid_report(results: list[dict], main: str | None = None) -> list[str]:
    """Per cell of a robustness grid (over the runs ``results`` of it): whether the optimal row tracks it, its
    RMSE, the main controller's RMSE (mean over runs), their ratio and in how many runs the controller lost the
    cell. [] for a result without a grid or without the optimal row per cell."""
    grids = [r.get("grid") for r in results]
    if not grids[0] or "feasible" not in grids[0]:
        return []
    g0, k = grids[0], len(grids)
    if main is None:
        main = role("proposed") if role("proposed") in g0["rmse"] else next(n for n in g0["rmse"] if n != OPTIMAL)
    axes = list(g0["points"][0])
    lines = [f"Per cell: the optimal row (the best input on that arm) tracks it when its RMSE is within "
             f"{100 * FEASIBLE_FRACTION:g} % of not moving on every joint; RMSE mean over joints"
             + (f", {main}'s the mean over {k} runs" if k > 1 else "") + ".", "",
             "| " + " | ".join(axes) + f" | optimal tracks | optimal RMSE [rad] | {main} RMSE [rad] | "
             f"{main} / optimal | {main} lost |",
             "|" + "---:|" * len(axes) + "---|---:|---:|---:|---|"]
    for c, point in enumerate(g0["points"]):
        opt = g0["rmse"][OPTIMAL][c]
        values = [g["rmse"][main][c] for g in grids if main in g["rmse"]]
        mean = sum(values) / len(values) if values else math.nan
        lost = sum(bool(g["lost"][main][c]) for g in grids if main in g["lost"])
        ratio = mean / opt if opt > 0 else math.inf
        lines.append("| " + " | ".join(f"{point[a]:g}" for a in axes)
                     + f" | {'yes' if g0['feasible'][c] else 'no'} | {_num(opt)} | {_num(mean)} | {_num(ratio)} | "
                     + (f"{lost}/{len(values)}" if k > 1 else ("yes" if lost else "no")) + " |")
    lost_feasible = [c for c in range(len(g0["points"])) if g0["feasible"][c]
                     and any(main in g["lost"] and g["lost"][main][c] for g in grids)]
    lines += ["", f"{sum(g0['feasible'])} of {len(g0['points'])} cells are tracked by the optimal row; {main} loses "
              f"{len(lost_feasible)} of them" + (" in some run" if k > 1 else "") + ".", ""]
    return lines


def run_rows(scenarios: list, results: list[dict], robot: str, dof: int) -> list[list]:
    """metrics.csv of one run: a header, then one row per scenario, controller and metric, one column per joint."""
    rows = [["scenario", "robot", "controller", "metric", *[f"j{j}" for j in range(dof)]]]
    for scenario, result in zip(scenarios, results):
        for name, values in result["controllers"].items():
            for metric, per_joint in values.items():
                rows.append([scenario.name, robot, name, metric, *per_joint])
    return rows


# -- statistics over seeds --------------------------------------------------------------------------
def _num(v) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.3g}"


def _mean_pm(s: dict) -> str:
    """"mean ± half-width (n)"; the mean alone where n < 2."""
    if s["n"] < 2:
        return f"{_num(s['mean'])} ({s['n']})"
    return f"{_num(s['mean'])} ± {_num(s['half_width'])} ({s['n']})"


def _mean_interval(s: dict) -> str:
    """"mean [low, high] (n)"."""
    if s["n"] < 2:
        return f"{_num(s['mean'])} ({s['n']})"
    return f"{_num(s['mean'])} [{_num(s['low'])}, {_num(s['high'])}] ({s['n']})"


def _status_counts(states: list) -> str:
    """"ok (2/3), lost j1 (1/3)": each status and in how many runs."""
    counts = {}
    for s in states:
        counts[s or "n/a"] = counts.get(s or "n/a", 0) + 1
    return ", ".join(f"{s} ({k}/{len(states)})" for s, k in counts.items())


def aggregate_report(agg: dict, per_run: list[dict], scenarios: list, skipped: list[str] = ()) -> list[str]:
    """report.md over seeds: per scenario, mean ± half-width (n) per controller, then the paired RMSE table.

    ``per_run``: ``[{"run_dir", "seed", "status", "scenarios": [result]}]``, the input of ``aggregate_runs``;
    ``scenarios``: the Scenario of each result, in order (which metrics each table shows).
    """
    metrics = {sc.name: report_metrics(sc, result) for sc, result in zip(scenarios, per_run[0]["scenarios"])}
    pct, main = f"{100 * agg['confidence']:g} %", agg["main"]
    lines = ["# Closed-loop evaluation over seeds", "",
             f"{len(per_run)} runs of one experiment (seeds {', '.join(map(str, agg['seeds']))}); cells are the "
             f"mean over seeds ± the half-width of its {pct} Student-t interval (n: runs where the metric is defined).",
             "", *[f"- seed {r['seed']}: `{r['run_dir']}`" + (f" — **{r['status']}**" if r["status"] else "")
                   for r in per_run], ""]
    for sc in agg["scenarios"]:
        names = list(sc["controllers"])
        dof = len(sc["controllers"][names[0]]["rmse"])
        cols = [(m, j) for m in metrics[sc["scenario"]] for j in range(dof)]
        lines += [f"## {sc['scenario']}", "",
                  "| controller | " + " | ".join(f"{m} j{j} [{METRIC_UNITS.get(m, '')}]" for m, j in cols)
                  + " | status |", "|---|" + "---:|" * len(cols) + "---|"]
        for n in names:
            cells = [_mean_pm(sc["controllers"][n][m][j]) if m in sc["controllers"][n] else "n/a" for m, j in cols]
            lines.append(f"| {n} | " + " | ".join(cells) + f" | {_status_counts(sc['status'][n])} |")
        diverged = sc.get("diverged", {})
        if diverged:
            lines += ["", *[f"- {n} diverged in {k} of {len(per_run)} runs (left out of its n)"
                            for n, k in diverged.items()]]
        if sc["paired"]:
            lines += ["", f"Paired over seeds, RMSE: Δ = {main} − baseline (mean [{pct} interval] (n)), "
                          f"ratio = {main} / baseline; verdict: does Δ's interval exclude 0?", "",
                      "| baseline | " + " | ".join(f"Δ rmse j{j} [rad] | {main}/baseline j{j} | verdict j{j}"
                                                   for j in range(dof)) + " |",
                      "|---|" + "---:|---:|---|" * dof]
            for b, per_metric in sc["paired"].items():
                cells = [f"{_mean_interval(p['difference'])} | {_mean_interval(p['ratio'])} | {p['verdict']}"
                         for p in per_metric["rmse"]]
                lines.append(f"| {b} | " + " | ".join(cells) + " |")
        if "optimal" in sc:
            lines += ["", f"{main} RMSE × optimal: "
                      + ", ".join(f"j{j} {_mean_interval(r)}" for j, r in enumerate(sc["optimal"]["rmse"]))]
        lines.append("")
        same = [r for run in per_run for r in run["scenarios"] if r["scenario"] == sc["scenario"]]
        lines += grid_report(same, main)
    return lines + _skipped(skipped)


def aggregate_rows(agg: dict) -> list[list]:
    """metrics.csv over seeds: one row per scenario, controller, versus, quantity, metric, joint and statistic.

    ``quantity`` is ``value`` (the controller's metric; ``versus`` empty), ``difference`` or ``ratio``
    (the main controller against ``versus``); undefined numbers are empty cells.
    """
    rows = [["scenario", "robot", "controller", "versus", "quantity", "metric", "joint", "statistic", "value"]]

    def add(sc, name, versus, quantity, metric, per_joint, verdicts=None):
        for j, s in enumerate(per_joint):
            for stat in ("n", "mean", "low", "high"):
                v = s[stat]
                rows.append([sc["scenario"], sc["robot"], name, versus, quantity, metric, f"j{j}", stat,
                             "" if v is None or (isinstance(v, float) and math.isnan(v)) else v])
            if verdicts:
                rows.append([sc["scenario"], sc["robot"], name, versus, quantity, metric, f"j{j}", "verdict",
                             verdicts[j]])

    for sc in agg["scenarios"]:
        for name, per_metric in sc["controllers"].items():
            for metric, per_joint in per_metric.items():
                add(sc, name, "", "value", metric, per_joint)
        for b, per_metric in sc["paired"].items():
            for metric, per_joint in per_metric.items():
                verdicts = [p["verdict"] for p in per_joint] if "verdict" in per_joint[0] else None
                add(sc, agg["main"], b, "difference", metric, [p["difference"] for p in per_joint], verdicts)
                add(sc, agg["main"], b, "ratio", metric, [p["ratio"] for p in per_joint])
        for metric, per_joint in sc.get("optimal", {}).items():
            add(sc, agg["main"], "optimal", "ratio", metric, per_joint)
    return rows


# -- the files --------------------------------------------------------------------------------------
def nan_to_null(x):
    """NaN (e.g. a settling time past the horizon) and ±inf (a convergence check whose rollout diverged) as JSON
    null: strict JSON has neither."""
    if isinstance(x, dict):
        return {k: nan_to_null(v) for k, v in x.items()}
    if isinstance(x, list):
        return [nan_to_null(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def write_outputs(out_dir: Path, out: dict, rows: list[list], report: list[str]) -> dict:
    """``out`` as strict JSON in metrics.json, ``rows`` in metrics.csv, ``report`` in report.md (and printed).

    Each file is written to a temp file ``.<name>.<pid>.tmp`` and renamed into place, report.md last: an
    evaluation is complete when its report.md exists, and a kill at any point leaves no half-written file.
    """
    def write(name: str, text: str) -> None:
        tmp = out_dir / f".{name}.{os.getpid()}.tmp"
        with open(tmp, "w", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        kill_point(f"evaluate:{name}")  # tests only: the temp file written, not yet renamed
        os.replace(tmp, out_dir / name)

    kill_point("evaluate:outputs")  # tests only: figures and tb/ written, no metrics yet
    write("metrics.json", json.dumps(nan_to_null(out), indent=2, allow_nan=False))
    table = io.StringIO()
    csv.writer(table).writerows(rows)
    write("metrics.csv", table.getvalue())
    write("report.md", "\n".join(report))
    print("\n".join(report))
    print(f"outputs: {out_dir}")
    return out
