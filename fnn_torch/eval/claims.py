"""The paper's claims, measured: one row per claim of the simulation section and the experiment.

Reads the ``metrics.json`` of ``evaluate.py runs=<sweep> scenario=all`` (the per-seed results under
``"runs"``) for the two-link simulation and for the PUMA 560 experiment, and judges each claim on
the per-seed values with a Student-t 95 % interval (:mod:`fnn_torch.eval.statistics`):

* **holds**: the interval lies on the claimed side of the bound for every joint;
* **does not**: the mean lies on the wrong side for every joint;
* **partly**: anything between (one joint of two, or an interval that straddles the bound).

A claim whose scenario or controller is missing from the results is reported as "not measured".
A claim where the proposed controller sits at its actuator limit more than half of the time says
so, with the optimal row's share: without an optimal row the limit decides; with one, its RMSE
(the claims' "× optimal") says how much the limit leaves to the controller.

    python -m fnn_torch.eval.claims --simulation outputs/evaluate/<sim> --experiment outputs/evaluate/<exp> [<exp2> ...]
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..control.registry import role
from .evaluation import OPTIMAL
from .statistics import Interval, mean_interval

__all__ = ["Claim", "CLAIMS", "paper_claims", "format_claims", "runs_by_scenario", "judge"]

# the controllers each claim compares, by the role the registry gives them
MAIN, PID, ABLATION, MRGS, FFNN_ALONE, CTC = (role(r) for r in ("proposed", "tuned PID", "FF-NN + PID", "MRGS", "FF-NN",
                                                                "CTC"))
SATURATED = 0.5


def runs_by_scenario(metrics: dict) -> dict[str, list[dict]]:
    """``{scenario: [result of each run]}`` from an aggregated ``metrics.json`` (or one run's)."""
    if "runs" in metrics:
        out: dict[str, list[dict]] = {}
        for run in metrics["runs"]:
            for result in run["scenarios"]:
                out.setdefault(result["scenario"], []).append(result)
        return out
    results = metrics["scenarios"] if "scenarios" in metrics else [metrics]
    return {r["scenario"]: [r] for r in results}


def _value(result: dict, name: str, metric: str, joint: int):
    values = (result["controllers"].get(name) or {}).get(metric)
    return None if values is None else values[joint]


def _dof(results: list[dict]) -> int:
    return len(next(iter(results[0]["controllers"].values()))["rmse"])


def _per_joint(results: list[dict], value: Callable[[dict, int], float | None]) -> list[Interval]:
    """The interval over the runs of ``value(result, joint)`` for every joint."""
    return [mean_interval([value(r, j) for r in results]) for j in range(_dof(results))]


def _ratio(a: str, b: str, metric: str, absolute: bool = False):
    def value(result, j):
        x, y = _value(result, a, metric, j), _value(result, b, metric, j)
        if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)) or y == 0:
            return None
        return abs(x) / abs(y) if absolute else x / y
    return value


def _metric(name: str, metric: str):
    return lambda result, j: _value(result, name, metric, j)


def judge(intervals: list[Interval], bound: float) -> str:
    """holds / partly / does not, for a claim "the quantity is below ``bound``" on every joint."""
    usable = [i for i in intervals if i.n > 0]
    if not usable:
        return "not measured"
    holds = [i.n >= 2 and i.high < bound for i in usable]
    fails = [i.mean >= bound for i in usable]
    if all(holds) and len(usable) == len(intervals):
        return "holds"
    if all(fails):
        return "does not"
    return "partly"


@dataclass(frozen=True)
class Claim:
    """One claim: where the paper makes it, what it says, and how it is measured."""

    source: str  # the paper's figure or section
    text: str  # the claim in words
    part: str  # "simulation" or "experiment": which results it reads
    scenarios: tuple[str, ...]  # the scenarios it needs
    quantity: str  # what is measured, in words
    bound: float  # the claim holds when the quantity is below it
    measure: Callable[[dict[str, list[dict]]], list[Interval]]  # per joint
    undefined_fails: bool = False  # a seed without a value (a step that never settles) fails the claim


def _on(scenario: str, value) -> Callable[[dict[str, list[dict]]], list[Interval]]:
    return lambda runs: _per_joint(runs[scenario], value)


def _payload_ratio(runs):
    loaded, free = runs["experiment_payload"], runs["experiment_sine"]
    return [mean_interval([_ratio_of(a, b, j) for a, b in zip(loaded, free)]) for j in range(_dof(free))]


def _ratio_of(loaded: dict, free: dict, j: int):
    x, y = _value(loaded, MAIN, "rmse", j), _value(free, MAIN, "rmse", j)
    return None if x is None or y is None or y == 0 else x / y


def _worst_cell(result: dict, j: int):
    """The proposed controller's worst grid-point RMSE over its nominal point's (payload 0, scales 1)."""
    grid = result.get("grid") or {}
    rmse = (grid.get("rmse") or {}).get(MAIN)
    if rmse is None:
        return None
    nominal = [k for k, p in enumerate(grid["points"])
               if p["payload"] == 0 and p["friction_scale"] == 1 and p["inertia_scale"] == 1]
    if not nominal or rmse[nominal[0]] == 0:
        return None
    return max(rmse) / rmse[nominal[0]]


def _lost_where_feasible(result: dict, j: int):
    """How many grid cells the proposed controller loses (RMSE above standstill on a joint) that the optimal row
    tracks (:data:`~fnn_torch.eval.evaluation.FEASIBLE_FRACTION`); None without the optimal row per cell."""
    grid = result.get("grid") or {}
    feasible, lost = grid.get("feasible"), (grid.get("lost") or {}).get(MAIN)
    if feasible is None or lost is None:
        return None
    return float(sum(f and x for f, x in zip(feasible, lost)))


CLAIMS = (
    Claim("Fig. 6 (case 1)", "the proposed controller tracks the 1° sine better than a PID", "simulation",
          ("case1_sine",), "RMSE proposed / tuned PID", 1.0, _on("case1_sine", _ratio(MAIN, PID, "rmse"))),
    Claim("issue target (case 1)", "... by ten times or more", "simulation", ("case1_sine",),
          "RMSE proposed / tuned PID", 0.1, _on("case1_sine", _ratio(MAIN, PID, "rmse"))),
    Claim("Fig. 6 (case 1)", "the FN-GS adds to the FF-NN (proposed at least as good as FF-NN + tuned PID)",
          "simulation", ("case1_sine",), "RMSE proposed / FF-NN + PID", 1.0,
          _on("case1_sine", _ratio(MAIN, ABLATION, "rmse"))),
    Claim("Fig. 7 (case 2)", "decoupling: a link is not disturbed by the other's motion", "simulation",
          ("case2_decoupling",), "coupling index proposed / tuned PID", 1.0,
          _on("case2_decoupling", _ratio(MAIN, PID, "coupling_index"))),
    Claim("Fig. 8 (case 3)", "the 0.5 rad step starts up without overshoot (≤ 5 %)", "simulation", ("case3_step",),
          "overshoot of the proposed controller [%]", 5.0, _on("case3_step", _metric(MAIN, "overshoot"))),
    Claim("Fig. 8 (case 3)", "the start-up is favorable against model-referenced GS", "simulation", ("case3_step",),
          "2 % settling time proposed / MRGS", 1.0, _on("case3_step", _ratio(MAIN, MRGS, "settling_time")),
          undefined_fails=True),
    Claim("Fig. 8 (case 3)", "the start-up is favorable against PID", "simulation", ("case3_step",),
          "2 % settling time proposed / tuned PID", 1.0, _on("case3_step", _ratio(MAIN, PID, "settling_time")),
          undefined_fails=True),
    Claim("robustness grid", "payload, friction and inertia changes are absorbed (worst cell ≤ 2× nominal)",
          "simulation", ("robustness",), "worst grid RMSE / nominal-point RMSE (proposed)", 2.0,
          _on("robustness", lambda r, j: _worst_cell(r, j) if j == 0 else None)),
    Claim("issue target (robustness)", "no grid cell is lost where the optimal row tracks it", "simulation",
          ("robustness",), "feasible cells the proposed controller loses (count)", 0.5,
          _on("robustness", lambda r, j: _lost_where_feasible(r, j) if j == 0 else None)),
    Claim("Fig. 10 (experiment)", "the FF-NN alone follows the 30° 1 Hz sine with the phase lag improved",
          "experiment", ("experiment_sine",), "|lag| FF-NN alone / |lag| tuned PID", 1.0,
          _on("experiment_sine", _ratio(FFNN_ALONE, PID, "lag", absolute=True))),
    Claim("Fig. 11 (experiment)", "the FN-GS removes the stationary friction error near the peaks", "experiment",
          ("experiment_sine",), "error at velocity reversals, proposed / FF-NN alone", 1.0,
          _on("experiment_sine", _ratio(MAIN, FFNN_ALONE, "reversal_rmse"))),
    Claim("Fig. 12 (experiment)", "a 1 kg payload is suppressed (RMSE rises ≤ 1.2×)", "experiment",
          ("experiment_sine", "experiment_payload"), "RMSE with / without the payload (proposed)", 1.2,
          _payload_ratio),
    Claim("issue target (experiment)", "the FN-GS adds to the FF-NN on the arm (proposed at least as good as FF-NN + "
          "tuned PID)", "experiment", ("experiment_sine",), "RMSE proposed / FF-NN + PID", 1.0,
          _on("experiment_sine", _ratio(MAIN, ABLATION, "rmse"))),
    Claim("issue target (experiment)", "the proposed controller tracks at least as well as computed torque on the "
          "nominal model", "experiment", ("experiment_sine",), "RMSE proposed / CTC", 1.0,
          _on("experiment_sine", _ratio(MAIN, CTC, "rmse"))),
    Claim("issue target (experiment)", "the proposed controller is within 1.2× of the best achievable", "experiment",
          ("experiment_sine",), "RMSE proposed / optimal row", 1.2,
          _on("experiment_sine", _ratio(MAIN, OPTIMAL, "rmse"))),
)


def _saturation(runs: dict[str, list[dict]], scenarios, name: str = MAIN) -> float | None:
    """The mean over runs of ``name``'s most saturated joint, in the claim's scenarios."""
    values = [max(v for v in sat if v is not None) for s in scenarios for r in runs.get(s, [])
              if (sat := (r["controllers"].get(name) or {}).get("saturation_fraction")) and any(
                  v is not None for v in sat)]
    return sum(values) / len(values) if values else None


def _saturation_note(runs: dict[str, list[dict]], scenarios) -> str:
    """Facts, when the proposed controller sits at its limit most of the time: how often, and the optimal row's
    share (an optimal row as saturated but far better says the controller decides, not the limit)."""
    sat = _saturation(runs, scenarios)
    if sat is None or sat <= SATURATED:
        return ""
    best = _saturation(runs, scenarios, OPTIMAL)
    if best is None:
        return f"the proposed controller is at its actuator limit {100 * sat:.0f} % of the time: the limit decides"
    return (f"the proposed controller is at its actuator limit {100 * sat:.0f} % of the time, "
            f"the optimal row {100 * best:.0f} %")


def _needs(claim: Claim, runs: dict[str, list[dict]]) -> str | None:
    for s in claim.scenarios:
        if s not in runs:
            return f"scenario {s} not evaluated"
    return None


def _merged(metrics) -> dict[str, list[dict]]:
    """runs_by_scenario of one metrics dict or of several (evaluations of different scenarios)."""
    out: dict[str, list[dict]] = {}
    for m in ([] if metrics is None else [metrics] if isinstance(metrics, dict) else metrics):
        out.update(runs_by_scenario(m))
    return out


def paper_claims(simulation, experiment) -> list[dict]:
    """One row per claim of :data:`CLAIMS`: intervals per joint, verdict, saturation note.

    ``simulation`` and ``experiment``: a ``metrics.json`` dict, a list of them (one evaluate.py call per
    scenario), or None."""
    parts = {"simulation": _merged(simulation), "experiment": _merged(experiment)}
    rows = []
    for claim in CLAIMS:
        runs = parts[claim.part]
        missing = _needs(claim, runs)
        row = {"source": claim.source, "claim": claim.text, "quantity": claim.quantity, "bound": claim.bound}
        if missing:
            rows.append({**row, "intervals": [], "verdict": "not measured", "note": missing})
            continue
        intervals = [i for i in claim.measure(runs) if i.n > 0]
        verdict = judge(intervals, claim.bound)
        note = _saturation_note(runs, claim.scenarios)
        seeds = len(runs[claim.scenarios[0]])
        short = [j for j, i in enumerate(claim.measure(runs)) if i.n < seeds]
        if claim.undefined_fails and short:
            verdict = "does not"
            note = "; ".join(filter(None, [f"joint(s) {', '.join(f'j{j}' for j in short)} undefined in some seeds "
                                           "(never within the band before the horizon)", note]))
        rows.append({**row, "intervals": [i.as_dict() for i in intervals], "verdict": verdict, "note": note,
                     "runs": len(runs[claim.scenarios[0]])})
    return rows


def _interval(i: dict, seeds: int = 0) -> str:
    of = f" (n = {i['n']})" if i["n"] < seeds or i["n"] < 2 else ""
    if i["n"] < 2:
        return f"{i['mean']:.3g}{of}"
    return f"{i['mean']:.3g} [{i['low']:.3g}, {i['high']:.3g}]{of}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")  # a literal | (as in |lag|) would split the Markdown cell


def format_claims(rows: list[dict]) -> str:
    """The claims table in Markdown: mean and 95 % interval per joint over the seeds."""
    lines = ["| paper | claim | measured quantity | mean [95 % interval] per joint | bound | seeds | verdict |",
             "|---|---|---|---|---:|---:|---|"]
    for r in rows:
        measured = "; ".join(f"j{j}: {_interval(i, r.get('runs', 0))}" for j, i in enumerate(r["intervals"])) or "—"
        verdict = r["verdict"] + (f" ({r['note']})" if r["note"] else "")
        lines.append(f"| {_cell(r['source'])} | {_cell(r['claim'])} | {_cell(r['quantity'])} | {measured} | "
                     f"{r['bound']:g} | {r.get('runs', 0)} | {_cell(verdict)} |")
    return "\n".join(lines)


def _load(path: str) -> dict:
    p = Path(path)
    p = p / "metrics.json" if p.is_dir() else p
    if not p.is_file():
        raise SystemExit(f"error: {p} does not exist (give an evaluate.py output dir or its metrics.json)")
    return json.loads(p.read_text())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m fnn_torch.eval.claims", description=__doc__.split("\n\n")[0])
    parser.add_argument("--simulation", nargs="+", help="evaluate.py output dir(s) of the two-link runs")
    parser.add_argument("--experiment", nargs="+", help="evaluate.py output dir(s) of the PUMA 560 experiment runs")
    parser.add_argument("--out", help="also write the table to this file")
    args = parser.parse_args(argv)
    table = format_claims(paper_claims([_load(d) for d in args.simulation or []],
                                       [_load(d) for d in args.experiment or []]))
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")


if __name__ == "__main__":
    main()
