#!/usr/bin/env python
"""Latency of one B=1 controller step, exported (fnn_torch.run.export: NumPy, numba) vs the torch module itself.

Cases (issue 13's targets): the proposed controller in servo mode on two_link (u = u_FF + u_FN, target
<= 20 µs) and in torque mode on the PUMA 560 with the decoupling τ = FFNN + M̂(q) u_FN (target <= 50 µs),
p99 <= 2 x p50. Weights are random (seeded); the inputs cycle through 1000 random (q, q̇, q_ref, q̇_ref,
q̈_ref) samples so every branch of the fuzzy rules is visited. Each step is timed alone
(``time.perf_counter_ns`` around one call, the clock's own cost subtracted) after a warm-up, so the
percentiles are of single calls; the exported step includes its input checks and the copy of u. The
formats are measured in 5 interleaved rounds; p50 / p99 / max pool the rounds, and the median over rounds
of each round's p99 is given beside (a burst of load from other processes inflates one round, not all).
torch: ``controller(state, ref, meas)`` on (1, n) float64 tensors, ``torch.no_grad()``, one thread.
numba: compile time at export and load time from its cache are reported beside the latencies.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import harness
import numpy as np
import torch

import fnn_torch
from fnn_torch.control.ffnn import FFNN
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.proposed import FNNController
from fnn_torch.run.export import export_controller, load_exported

CONTROL_DT = harness.conf("timing/default", "train.control_dt")  # s
FNGS_CONF = harness.conf("controller/fnn")["fngs"]
TARGETS_US = {"servo two_link fnn": 20.0, "torque puma560 fnn (decoupled)": 50.0}
SAMPLES = 1000  # distinct inputs, cycled
ROUNDS = 5  # each format measured in 5 interleaved rounds


def perturbed(module, seed: int):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.3 * p.abs().mean().clamp(min=0.1) * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return module


def cases():
    """(name, controller, nominal, mode): the conf/controller/fnn.yaml FN-GS with perturbed weights."""
    out = []
    for name, robot_name, mode in (("servo two_link fnn", "two_link", "servo"),
                                   ("torque puma560 fnn (decoupled)", "puma560", "torque")):
        nominal = fnn_torch.load_robot(robot_name)
        n, s = nominal.dof, FNGS_CONF
        fngs = FNGS(n, error_scale=s["error_scale"], rate_scale=s["rate_scale"], centers=s["centers"],
                    width=s["width"], membership=s["membership"], use_table1=s["use_table1"], dt=CONTROL_DT,
                    integral_limit=s["integral_limit"], **s["gains"][mode])
        controller = FNNController(perturbed(FFNN(n, bias=True, seed=0), 0), perturbed(fngs, 1),
                                   nominal=nominal if mode == "torque" else None, mode=mode)
        out.append((name, controller, nominal, mode))
    return out


def latencies(fn, inputs, reps: int, warmup: int) -> np.ndarray:
    """Seconds of each of ``reps`` single calls ``fn(*inputs[k % len])``, after ``warmup`` calls."""
    m = len(inputs)
    for k in range(warmup):
        fn(*inputs[k % m])
    clock = time.perf_counter_ns
    overhead = min(-(clock() - clock()) for _ in range(1000))  # one clock read
    out = np.empty(reps)
    for k in range(reps):
        x = inputs[k % m]
        t0 = clock()
        fn(*x)
        out[k] = clock() - t0 - overhead
    return out * 1e-9


def stats(t: np.ndarray) -> dict:
    us = t * 1e6
    p50, p99 = np.percentile(us, 50), np.percentile(us, 99)
    return {"p50_us": round(float(p50), 2), "p99_us": round(float(p99), 2), "p999_us": round(float(
        np.percentile(us, 99.9)), 2), "max_us": round(float(us.max()), 2), "mean_us": round(float(us.mean()), 2),
        "p99_over_p50": round(float(p99 / p50), 2), "calls": int(len(us))}


def measure(args, save) -> dict:
    torch.set_num_threads(1)
    machine, rows = harness.machine_info(quick=args.quick), []
    reps = {"torch": 300 if args.quick else 5000, "numpy": 1000 if args.quick else 20000,
            "numba": 5000 if args.quick else 200000}
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for name, controller, nominal, mode in cases():
            n = nominal.dof
            inputs = [tuple(0.1 * rng.standard_normal(n) for _ in range(5)) for _ in range(SAMPLES)]
            tensors = [tuple(torch.from_numpy(x).unsqueeze(0) for x in xs) for xs in inputs]
            state = [controller.init_state((1,))]

            def torch_step(q, qd, q_ref, qd_ref, qdd_ref):
                u, state[0], _ = controller(state[0], (q_ref, qd_ref, qdd_ref), (q, qd))
                return u

            steps, extra = {"torch": (torch_step, tensors)}, {"torch": {}}
            for fmt in ("numpy", "numba"):
                t0 = time.perf_counter()
                out = export_controller(controller, nominal, mode, Path(tmp) / f"{mode}-{fmt}", fmt)
                export_s = time.perf_counter() - t0
                t0 = time.perf_counter()
                ctrl = load_exported(out)
                extra[fmt] = {"export_s": round(export_s, 3), "load_s": round(time.perf_counter() - t0, 3),
                              "target_us": TARGETS_US[name] if fmt == "numba" else None}
                if fmt == "numba":
                    extra[fmt]["compile_s"] = json.loads((out / "manifest.json").read_text())["compile_s"]
                steps[fmt] = (ctrl.step, inputs)
            times = {fmt: [] for fmt in steps}
            with torch.no_grad():
                for _ in range(ROUNDS):  # the formats interleaved, so a burst of load hits them alike
                    for fmt, (fn, xs) in steps.items():
                        times[fmt].append(latencies(fn, xs, reps[fmt] // ROUNDS, warmup=200))
            for fmt, rounds in times.items():
                label = "torch (module, B=1)" if fmt == "torch" else fmt
                per_round = [stats(t) for t in rounds]
                rows.append({"case": name, "format": label, **stats(np.concatenate(rounds)),
                             "p99_us_median_round": float(np.median([r["p99_us"] for r in per_round])),
                             "p50_us_median_round": float(np.median([r["p50_us"] for r in per_round])),
                             **extra[fmt]})
                print(f"{name:32s} {label:22s} p50 {rows[-1]['p50_us']:8.2f} µs  p99 {rows[-1]['p99_us']:8.2f} µs",
                      flush=True)
    machine["loadavg_end"] = harness.load_check("end")
    return {"machine": machine, "rounds": ROUNDS, "rows": rows}


def report(result: dict) -> str:
    f = harness.fmt
    rows = [[r["case"], r["format"], f(r["p50_us"], ".1f"), f(r["p99_us"], ".1f"),
             f(r.get("p99_us_median_round"), ".1f"), f(r["max_us"], ".0f"), f(r["p99_over_p50"], ".2f"),
             f(r.get("target_us"), ".0f"), f(r.get("compile_s"), ".2f"), f(r.get("load_s"), ".2f"), r["calls"]]
            for r in result["rows"]]
    return harness.markdown(["case", "format", "p50 µs", "p99 µs", "p99 µs (median round)", "max µs", "p99/p50",
                             "target µs", "compile s", "load s", "calls"], rows, left=2)


if __name__ == "__main__":
    raise SystemExit(harness.main("deploy", __doc__, measure, report))
