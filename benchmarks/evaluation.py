"""How long ``python evaluate.py scenario=all`` takes on one train run: the issue-22 targets, measured.

    python benchmarks/evaluation.py --run-dir outputs/train/multirun/sweep-sim/0-two_link-seed0
    python benchmarks/evaluation.py --run-dir <run> --quick          # horizon 0.5 s: a smoke run

Three timed runs of the real script (a subprocess each, wall clock, its own output dir):

1. ``cold``: an empty optimal-row cache (the first evaluation of a run);
2. ``warm``: the same again, the cache now filled (the second run of a sweep: every optimal row is read back);
3. ``solo``: warm cache, but ``FNN_TORCH_SOLO_ROLLOUTS=1`` runs each controller in its own rollout (as
   evaluate.py did before the side-by-side batching), so ``solo / warm`` is what the batching buys.

Each row records the estimate evaluate.py printed before it started, so the estimate's error is measured
too. Targets (issue 22, 2 cores): cold <= 120 s, warm <= 60 s.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import harness

TARGETS_S = {"cold": 120.0, "warm": 60.0}
ESTIMATE = re.compile(r"estimate: about ([\d.]+) (s|min)")


def run_once(run_dir: str, out: Path, cache: Path, horizon: float | None, solo: bool) -> dict:
    cmd = [sys.executable, "evaluate.py", f"run_dir={run_dir}", "scenario=all", f"cache_dir={cache}",
           f"hydra.run.dir={out}", "progress=false"] + ([f"horizon={horizon}"] if horizon else [])
    env = dict(os.environ, **({"FNN_TORCH_SOLO_ROLLOUTS": "1"} if solo else {}))
    (b0, _), t0 = harness.busy_cpu_s(), time.perf_counter()
    proc = subprocess.run(cmd, cwd=harness.ROOT, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    (b1, _) = harness.busy_cpu_s()
    if proc.returncode:
        raise SystemExit(f"error: evaluate.py failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
    m = ESTIMATE.search(proc.stdout)
    estimate = None if m is None else float(m.group(1)) * (60 if m.group(2) == "min" else 1)
    return {"wall_s": round(wall, 1), "estimate_s": estimate, "cores_busy": round((b1 - b0) / wall, 2)}


def measure(args, save) -> dict:
    machine = harness.machine_info(quick=args.quick)
    horizon = 0.5 if args.quick else None
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        for name, solo in (("cold", False), ("warm", False), ("solo", True)):
            rows[name] = run_once(args.run_dir, Path(tmp) / name, cache, horizon, solo)
            rows[name]["target_s"] = None if args.quick else TARGETS_S.get(name)
            print(f"{name:5s} {rows[name]['wall_s']:7.1f} s (estimate {rows[name]['estimate_s']} s)", flush=True)
            save({"machine": machine, "run_dir": args.run_dir, "horizon": horizon, "rows": rows})
    machine["loadavg_end"] = harness.load_check("end")
    return {"machine": machine, "run_dir": args.run_dir, "horizon": horizon, "rows": rows,
            "solo_over_warm": round(rows["solo"]["wall_s"] / rows["warm"]["wall_s"], 2)}


def report(result: dict) -> str:
    f = harness.fmt
    rows = [[name, f(r["wall_s"], ".0f"), f(r.get("estimate_s"), ".0f"), f(r.get("target_s"), ".0f"),
             f(r.get("cores_busy"), ".2f")] for name, r in result["rows"].items()]
    table = harness.markdown(["evaluate.py scenario=all", "wall s", "estimate s (rollouts)", "target s",
                              "cores busy"], rows)
    ratio = result.get("solo_over_warm")
    return table + ("" if ratio is None else f"\n\nOne rollout per controller / side by side (warm cache): {ratio}×")


FLAGS = [(("--run-dir",), {"required": True, "help": "a finished train run dir"})]

if __name__ == "__main__":
    raise SystemExit(harness.main("evaluation", __doc__, measure, report, flags=FLAGS))
