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

SIMULATION = RESULTS / "simulation" / "metrics.json"  # evaluate.py runs=<the 5-seed sweep> scenario=all
SCENARIOS = {"case1_sine": ("rmse", "case 1 RMSE"), "case2_decoupling": ("coupling_index", "case 2 coupling"),
             "case3_step": ("overshoot", "case 3 overshoot [%]")}
SIM_METRICS = (("case1_sine", "rmse"), ("case2_decoupling", "coupling_index"), ("case3_step", "overshoot"),
               ("case3_step", "settling_time"), ("case3_step", "steady_state_error"))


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


def claims_table() -> str:
    return format_claims(paper_claims([_load(SIMULATION)], None))


def simulation_table() -> str:
    """Mean ± 95 % half-width over the seeds, per controller and joint, for the headline metric of each scenario."""
    agg = _load(SIMULATION)["aggregate"]
    by_name = {s["scenario"]: s for s in agg["scenarios"]}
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
    return _benchmark("gradients").report(_load(ROOT / "benchmarks" / "results" / "gradients.json"))


TABLES = {"claims": claims_table, "simulation": simulation_table, "convergence": convergence_table,
          "gradients": gradients_table}
BLOCK = re.compile(r"(<!-- table:(?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- /table:(?P=name) -->)", re.S)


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
    args = parser.parse_args(argv)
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
