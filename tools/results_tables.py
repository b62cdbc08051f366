#!/usr/bin/env python
"""Write the README's number tables from the JSON results in the repo; ``--check`` fails when one is stale.

Every generated table sits between two markers in README.md,

    <!-- table:NAME -->
    ...generated...
    <!-- /table:NAME -->

and is made here from committed JSON only (results/ from ``evaluate.py``, benchmarks/results/ from the
benchmarks), so no number in them is typed by hand. The commands that made each JSON are in
``results/README.md`` and in the JSON itself.

    python tools/results_tables.py           # rewrite the tables in README.md
    python tools/results_tables.py --check   # exit 1 naming the stale tables (tests/test_results_tables.py)
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
README = ROOT / "README.md"
sys.path.insert(0, str(ROOT))

from fnn_torch.claims import format_claims, paper_claims  # noqa: E402

SIMULATION = RESULTS / "simulation"  # <scenario>/metrics.json: evaluate.py runs=<the 5-seed sweep> scenario=<scenario>
SIM_METRICS = (("case1_sine", "rmse"), ("case1_sine", "nyquist_energy"), ("case2_decoupling", "coupling_index"),
               ("case3_step", "overshoot"), ("case3_step", "settling_time"), ("case3_step", "steady_state_error"),
               ("case3_step", "nyquist_energy"))


def _load(path: Path) -> dict:
    if not path.is_file():
        raise SystemExit(f"error: {path.relative_to(ROOT)} does not exist; run the command in results/README.md")
    return json.loads(path.read_text())


def _benchmark(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec.loader.exec_module(module)
    return module


def _pm(i: dict) -> str:
    if i is None or i.get("n", 0) == 0 or i.get("mean") is None:
        return "—"
    if i["n"] < 2 or not math.isfinite(i.get("half_width") or math.nan):
        return f"{i['mean']:.3g}" + (f" (n = {i['n']})" if i["n"] < 2 else "")
    return f"{i['mean']:.3g} ± {i['half_width']:.2g}"


def _simulation() -> list[dict]:
    paths = sorted(SIMULATION.glob("*/metrics.json"))
    if not paths:
        raise SystemExit(f"error: no {SIMULATION.relative_to(ROOT)}/<scenario>/metrics.json; run the commands in "
                         "results/README.md")
    return [_load(p) for p in paths]


def claims_table() -> str:
    return format_claims(paper_claims(_simulation(), None))


def simulation_table() -> str:
    """Mean ± 95 % half-width over the seeds, per controller and joint, for the headline metrics of each scenario."""
    aggregates = [m["aggregate"] for m in _simulation()]
    agg = aggregates[0]
    by_name = {s["scenario"]: s for a in aggregates for s in a["scenarios"]}
    cols = [(sc, m) for sc, m in SIM_METRICS if sc in by_name]
    names = []
    for sc, _ in cols:
        names += [n for n in by_name[sc]["controllers"] if n not in names]
    dof = len(next(iter(by_name[cols[0][0]]["controllers"].values()))["rmse"])
    header = "| controller | " + " | ".join(f"{sc} {m} j{j}" for sc, m in cols for j in range(dof)) + " |"
    lines = [header, "|---|" + "---:|" * (len(cols) * dof)]
    for n in names:
        cells = []
        for sc, m in cols:
            values = (by_name[sc]["controllers"].get(n) or {}).get(m) or [None] * dof
            cells += [_pm(v) for v in values]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    seeds = agg["seeds"]
    lines.append("")
    lines.append(f"Seeds {', '.join(map(str, seeds))}; {agg['confidence']:.0%} Student-t intervals.")
    return "\n".join(lines)


def convergence_table() -> str:
    return _benchmark("convergence").tables(_load(ROOT / "benchmarks" / "results" / "convergence.json"))


def gradients_table() -> str:
    return _benchmark("gradients").tables(_load(ROOT / "benchmarks" / "results" / "gradients.json"))


TRAINING_GRADIENTS = RESULTS / "simulation" / "training_gradients.json"


def collect_gradients(sweep: Path) -> dict:
    """The logged stage-2 gradient norms (``<stage>/grad_norm``, before clipping) of every run of a sweep dir."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runs = []
    for run in sorted(p for p in sweep.iterdir() if (p / "tb").is_dir()):
        events = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0})
        events.Reload()
        norms = {tag.split("/")[0]: [e.value for e in events.Scalars(tag)]
                 for tag in events.Tags()["scalars"] if tag.endswith("/grad_norm")}
        runs.append({"run": run.name, "grad_norm": norms})
    return {"command": f"python tools/results_tables.py --collect-gradients {sweep}", "runs": runs}


def training_gradients_table() -> str:
    """Per run and stage: the median, the largest epoch and its ratio to the median; the FN-GS over the PID."""
    data = _load(TRAINING_GRADIENTS)
    lines = ["| run | stage | epochs | median norm | max norm | max / median | median / PID's median |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for run in data["runs"]:
        pid = run["grad_norm"].get("pid")
        pid_median = sorted(pid)[len(pid) // 2] if pid else None
        for stage, norms in run["grad_norm"].items():
            ordered = sorted(norms)
            median = ordered[len(ordered) // 2]
            ratio = f"{median / pid_median:.3g}" if pid_median else "—"
            lines.append(f"| {run['run']} | {stage} | {len(norms)} | {median:.3g} | {max(norms):.3g} | "
                         f"{max(norms) / median:.3g} | {ratio} |")
    return "\n".join(lines)


TABLES = {"training_gradients": training_gradients_table, "claims": claims_table, "simulation": simulation_table,
          "convergence": convergence_table,
          "gradients": gradients_table}
BLOCK = re.compile(r"(<!-- table:(?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- /table:(?P=name) -->)", re.S)


def present(text: str) -> list[str]:
    """The names of the tables ``text`` marks."""
    return [m.group("name") for m in BLOCK.finditer(text)]


def render(text: str) -> tuple[str, list[str]]:
    """(README with every marked table regenerated, names of the tables whose text changed)."""
    changed = []

    def fill(match):
        name = match.group("name")
        if name not in TABLES:
            raise SystemExit(f"error: README.md marks an unknown table {name!r}; known: {', '.join(TABLES)}")
        body = TABLES[name]().rstrip("\n") + "\n"
        if body != match.group("body"):
            changed.append(name)
        return match.group(1) + body + match.group(4)

    return BLOCK.sub(fill, text), changed


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="fail if a table in README.md is not what the JSON gives")
    parser.add_argument("--collect-gradients", metavar="SWEEP", help="write results/simulation/training_gradients.json "
                        "from the TensorBoard logs of a train.py sweep dir, then the tables")
    args = parser.parse_args(argv)
    if args.collect_gradients:
        TRAINING_GRADIENTS.parent.mkdir(parents=True, exist_ok=True)
        TRAINING_GRADIENTS.write_text(json.dumps(collect_gradients(Path(args.collect_gradients)), indent=1) + "\n")
    text = README.read_text()
    new, changed = render(text)
    if args.check:
        if changed:
            print(f"stale table(s) in README.md: {', '.join(changed)}; run python tools/results_tables.py")
            return 1
        print("README.md tables match the JSON results")
        return 0
    README.write_text(new)
    print(f"rewrote {len(changed)} table(s): {', '.join(changed) or 'none changed'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
