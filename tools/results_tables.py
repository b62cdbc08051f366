#!/usr/bin/env python
"""Write the number tables of README.md and docs/ from the JSON results in the repo; ``--check`` fails on a stale one.

Every generated table sits between two markers in README.md or a page under docs/,

    <!-- table:NAME -->
    ...generated...
    <!-- /table:NAME -->

and is made here from committed JSON only (results/ from ``evaluate.py`` and ``identify.py``,
benchmarks/results/ from the benchmarks, through each benchmark's own ``report``/``tables``), or, for the
robots' facts, from ``load_robot``; so no number in them is typed by hand. The commands that made each JSON
are in ``results/README.md`` (and in the JSON itself where the script records them).

    python tools/results_tables.py           # rewrite the tables in README.md and docs/**/*.md
    python tools/results_tables.py --check   # exit 1 naming the stale tables (tests/test_results_tables.py)
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import math
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
README = ROOT / "README.md"
DOCS = ROOT / "docs"
BENCHMARK_RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))

from fnn_torch.eval.claims import format_claims, paper_claims  # noqa: E402

SIMULATION = RESULTS / "simulation"  # <scenario>/metrics.json: evaluate.py runs=<the 5-seed sweep> scenario=<scenario>
EXPERIMENT = RESULTS / "experiment"  # the same for the PUMA 560 experiment's sweep (experiment=paper_experiment)
SIM_METRICS = (("case1_sine", "rmse"), ("case1_sine", "nyquist_energy"), ("case2_decoupling", "coupling_index"),
               ("case3_step", "overshoot"), ("case3_step", "settling_time"), ("case3_step", "steady_state_error"),
               ("case3_step", "nyquist_energy"), ("robustness", "rmse"))


def _load(path: Path) -> dict:
    if not path.is_file():
        raise SystemExit(f"error: {path.relative_to(ROOT)} does not exist; run the command in results/README.md")
    return json.loads(path.read_text())


@functools.cache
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


def _experiment() -> list[dict] | None:
    """The experiment's evaluations (results/experiment/<scenario>/metrics.json), or None before any."""
    return [_load(p) for p in sorted(EXPERIMENT.glob("*/metrics.json"))] or None


def claims_table() -> str:
    return format_claims(paper_claims(_simulation(), _experiment()))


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
    return _benchmark("convergence").tables(_load(BENCHMARK_RESULTS / "convergence.json"))


def gradients_table() -> str:
    return _benchmark("gradients").tables(_load(BENCHMARK_RESULTS / "gradients.json"))


def fgs_pid_clamp_table() -> str:
    return _benchmark("fgs_pid_clamp").tables(_load(BENCHMARK_RESULTS / "fgs_pid_clamp.json"))


def _measured(machine: dict | None) -> str:
    """One line: when, at which commit, on what, under which load the JSON was measured (what it records)."""
    machine = machine or {}
    parts = [f"measured {machine['date'][:16].replace('T', ' ')}"] if machine.get("date") else []
    if machine.get("git_commit"):
        parts.append(f"commit `{machine['git_commit'][:7]}`")
    if machine.get("os_cpu_count"):
        parts.append(f"{machine['os_cpu_count']} CPUs ({machine.get('cpu_model') or 'unknown model'})")
    if machine.get("torch"):
        parts.append(f"torch {machine['torch']}")
    load = [machine.get(k) for k in ("loadavg_start", "loadavg_end")]
    if all(load):
        parts.append(f"load average {load[0][0]:.2f} at the start, {load[1][0]:.2f} at the end")
    return ("JSON " + ", ".join(parts) + ".") if parts else ""


def _benchmark_report(name: str) -> str:
    """``benchmarks/<name>.py``'s own report of its committed JSON, under a line saying where it was measured."""
    result = _load(BENCHMARK_RESULTS / f"{name}.json")
    machine = result.get("machine") or {"date": (result.get("meta") or {}).get("date")}
    line = _measured(machine)
    return (f"`benchmarks/results/{name}.json`" + (f"; {line[5:]}" if line else "") + "\n\n"
            + _benchmark(name).report(result))


def deploy_table() -> str:
    return _benchmark_report("deploy")


def dynamics_table() -> str:
    return _benchmark_report("dynamics")


def rollout_table() -> str:
    return _benchmark_report("rollout")


def step_ops_table() -> str:
    return _benchmark_report("step_ops")


def _cells(values, spec: str = ".4g") -> str:
    return ", ".join(format(v, spec) for v in values)


def robots_table() -> str:
    """Facts of the built-in arms, from ``load_robot`` and the arm's own dynamics (not from a run)."""
    import torch

    from fnn_torch.model import dynamics
    from fnn_torch.model.robot import BUILTIN_ROBOTS, load_robot

    lines = ["| name | dof | joints | link mass (kg) | diag M(q = 0) (kg m², armature included) | gear ratio | "
             "torque limit (N m) | voltage limit (V) |", "|---|---:|---|---|---|---|---|---|"]
    for name in BUILTIN_ROBOTS:
        robot = load_robot(name)
        act = robot.actuators
        M = dynamics.mass_matrix(robot, torch.zeros(robot.dof, dtype=robot.dtype))  # (n, n)
        lines.append(f"| `{name}` | {robot.dof} | {', '.join(robot.joint_names)} | {_cells(robot.mass.tolist())} | "
                     f"{_cells(torch.diagonal(M).tolist())} | {_cells(act.gear_ratio.tolist())} | "
                     f"{_cells(act.torque_limit.tolist())} | {_cells(act.voltage_limit.tolist())} |")
    return "\n".join(lines)


def _reference(ref: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in ref.items())


def scenarios_table() -> str:
    """``conf/scenario/*.yaml`` as a table: the YAML's header comment, its robot, reference and settings."""
    import yaml

    lines = ["| scenario | what (the YAML's header) | robot | reference (rad, rad/s, s) | horizon (s) | payload (kg) | "
             "home | grid |", "|---|---|---|---|---:|---:|---|---|"]
    for path in sorted((ROOT / "conf" / "scenario").glob("*.yaml")):
        text = path.read_text()
        head = text.splitlines()[0].lstrip("# ").strip()
        sc = yaml.safe_load(text)
        robot = sc.get("robot") or "any"
        robot = ", ".join(robot) if isinstance(robot, list) else robot
        grid = "; ".join(f"{k} {v}" for k, v in (sc.get("grid") or {}).items()) or ""
        if sc["name"] == "all":
            lines.append(f"| `all` | {head} | | | | | | |")
            continue
        lines.append(f"| `{sc['name']}` | {head} | {robot} | {_reference(sc['reference'])} | {sc['horizon']:g} | "
                     f"{sc['payload']:g} | {sc.get('home', 'zero')} | {grid} |")
    return "\n".join(lines)


IDENTIFICATION = RESULTS / "identification" / "two_link_torque" / "identification.json"  # identify.py, results/README


def identification_fit_table() -> str:
    """The identified and the prior model's inverse-dynamics residual RMSE, on the fitted and the held-out samples."""
    data = _load(IDENTIFICATION)
    rmse = data["rmse"]
    joints = [f"j{j}" for j in range(len(rmse["train"]["identified"]))]
    head = [f"{part} {j}" for part in ("train", "held-out") for j in joints]
    lines = ["| model | " + " | ".join(head) + " |", "|---|" + "---:|" * len(head)]
    for model in ("identified", "prior"):
        cells = [f"{v:.4g}" for part in ("train", "held_out") for v in rmse[part][model]]
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    lines += ["", f"RMSE in N m; {data['samples']['train']} samples fitted, {data['samples']['held_out']} held out "
              f"(`results/identification/two_link_torque/identification.json`, {data['seconds']:.1f} s of fitting)."]
    return "\n".join(lines)


def _sigma(x) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def _ratio(identified: float, prior: float) -> str:
    return f"{identified / prior:.4f}" if prior else "—"


def identification_table() -> str:
    """The parameters the data fix alone, then the base parameters (the combinations the data determine)."""
    data = _load(IDENTIFICATION)
    params = [p for p in data["parameters"] if p.get("identifiable")]
    lines = [f"Identifiable parameters ({len(params)} of {len(data['parameters'])}):", "",
             "| parameter | unit | prior (URDF) | identified | identified / prior | data-only σ |",
             "|---|---|---:|---:|---:|---:|"]
    lines += [f"| {p['name']} | {p['unit']} | {p['prior']:.6g} | {p['identified']:.6g} | "
              f"{_ratio(p['identified'], p['prior'])} | {_sigma(p['rel_std'])} |" for p in params]
    base = data.get("base_parameters") or []
    claimed = sum(bool(b.get("identifiable")) for b in base)
    lines += ["", f"Base parameters ({claimed} of {len(base)} claimed):", "",
              "| base parameter | prior | identified | identified / prior | data-only σ | claimed |",
              "|---|---:|---:|---:|---:|---|"]
    lines += [f"| {b['name']} | {b['prior']:.6g} | {b['identified']:.6g} | {_ratio(b['identified'], b['prior'])} | "
              f"{_sigma(b.get('rel_std'))} | {'yes' if b.get('identifiable') else 'no'} |" for b in base]
    return "\n".join(lines)


TRAINING_GRADIENTS = RESULTS / "simulation" / "training_gradients.json"


PAUSE_S = 600.0  # s: a longer gap between two logged scalars is a stopped run resumed (or restarted) later


def _logged_seconds(times: list[float]) -> float:
    """Seconds from the first to the last logged scalar, less every gap over :data:`PAUSE_S`."""
    times = sorted(times)
    return sum(b - a for a, b in zip(times, times[1:]) if b - a <= PAUSE_S)


def collect_gradients(sweep: Path) -> dict:
    """The logged stage-2 gradient norms (``<stage>/grad_norm``, before clipping) of every run of a sweep dir, and
    each run's ``wall_s``: seconds from its first to its last logged scalar (the run's length, less its set-up),
    less the pauses of a run stopped and resumed (``restart_at``) later; ``stage_s``: the same per stage."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runs = []
    for run in sorted(p for p in sweep.iterdir() if (p / "tb").is_dir()):
        events = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0})
        events.Reload()
        tags = events.Tags()["scalars"]
        norms = {tag.split("/")[0]: [e.value for e in events.Scalars(tag)]
                 for tag in tags if tag.endswith("/grad_norm")}
        times = {tag: [e.wall_time for e in events.Scalars(tag)] for tag in tags}
        stages = {tag.split("/")[0] for tag in norms_tags(tags)}
        stage_s = {stage: round(_logged_seconds([t for tag, ts in times.items() if tag.split("/")[0] == stage
                                                 for t in ts]), 1) for stage in sorted(stages)}
        runs.append({"run": run.name, "grad_norm": norms,
                     "wall_s": round(_logged_seconds([t for ts in times.values() for t in ts]), 1),
                     "stage_s": stage_s})
    return {"command": f"python tools/results_tables.py --collect-gradients {sweep}", "runs": runs}


def norms_tags(tags) -> list[str]:
    return [tag for tag in tags if tag.endswith("/grad_norm")]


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
          "convergence": convergence_table, "gradients": gradients_table, "fgs_pid_clamp": fgs_pid_clamp_table,
          "deploy": deploy_table,
          "dynamics": dynamics_table, "rollout": rollout_table, "step_ops": step_ops_table, "robots": robots_table,
          "scenarios": scenarios_table,
          "identification_fit": identification_fit_table, "identification": identification_table}
BLOCK = re.compile(r"(<!-- table:(?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- /table:(?P=name) -->)", re.S)


def present(text: str) -> list[str]:
    """The names of the tables ``text`` marks."""
    return [m.group("name") for m in BLOCK.finditer(text)]


def pages() -> list[Path]:
    """Every file whose tables are generated: README.md and each Markdown page under docs/."""
    return [README, *sorted(DOCS.rglob("*.md"))]


@functools.cache
def table(name: str) -> str:
    """The generated body of table ``name`` (made once per process: README and a docs page may show the same)."""
    return TABLES[name]().rstrip("\n") + "\n"


def render(text: str, where: str = "README.md") -> tuple[str, list[str]]:
    """(``text`` with every marked table regenerated, names of the tables whose text changed)."""
    changed = []

    def fill(match):
        name = match.group("name")
        if name not in TABLES:
            raise SystemExit(f"error: {where} marks an unknown table {name!r}; known: {', '.join(TABLES)}")
        body = table(name)
        if body != match.group("body"):
            changed.append(name)
        return match.group(1) + body + match.group(4)

    return BLOCK.sub(fill, text), changed


def stale() -> dict[str, list[str]]:
    """{page relative to the repo: names of its stale tables}, for every page with one."""
    out = {}
    for page in pages():
        _, changed = render(page.read_text(), str(page.relative_to(ROOT)))
        if changed:
            out[str(page.relative_to(ROOT))] = changed
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="fail if a table in README.md or docs/ is not what the JSON gives")
    parser.add_argument("--collect-gradients", metavar="SWEEP", help="write results/simulation/training_gradients.json "
                        "from the TensorBoard logs of a train.py sweep dir, then the tables")
    args = parser.parse_args(argv)
    if args.collect_gradients:
        TRAINING_GRADIENTS.parent.mkdir(parents=True, exist_ok=True)
        TRAINING_GRADIENTS.write_text(json.dumps(collect_gradients(Path(args.collect_gradients)), indent=1) + "\n")
    if args.check:
        found = stale()
        for page, names in found.items():
            print(f"stale table(s) in {page}: {', '.join(names)}; run python tools/results_tables.py")
        if not found:
            print(f"the tables of README.md and docs/ ({len(pages())} pages) match the JSON results")
        return 1 if found else 0
    rewrote = []
    for page in pages():
        text = page.read_text()
        new, changed = render(text, str(page.relative_to(ROOT)))
        if new != text:
            page.write_text(new)
        rewrote += [f"{page.relative_to(ROOT)}:{name}" for name in changed]
    print(f"rewrote {len(rewrote)} table(s): {', '.join(rewrote) or 'none changed'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
