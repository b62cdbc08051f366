#!/usr/bin/env python
"""µs per sample of fnn_torch.model.dynamics (inverse_dynamics, mass_matrix, forward_dynamics aba / crba) vs Pinocchio.

Forward only and forward + backward (grad of the outputs' sum w.r.t. q and qd), puma560 and chain7
(tests/urdf_gen.random_chain_urdf(0, 7); Pinocchio loads the same file), batch 1 / 256 / 4096, float32 /
float64, torch's default threads (and 1 thread at batch 4096), eager and torch.compile(dynamic=False)
with a cold inductor cache (its first call is the compile time; compiled configurations run in priority
order, batch 4096 float32 first, until --compile-budget s are spent). Timings: harness.Bench, median.
Pinocchio (float64): rnea / crba / aba per call in a Python loop, and rnea / abaInParallel with 1 and 2
threads at batch 4096. vs_pin_* = Pinocchio µs / our fwd µs (> 1: we are faster); noise = median / min
of the row's timings (! > 1.5); C = other processes used > 0.4 cores meanwhile.
--quick: eager float32 and Pinocchio only (~20 s).
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
import traceback
from itertools import product
from pathlib import Path

import harness
import numpy as np
import torch

import fnn_torch
from fnn_torch.model.dynamics import forward_dynamics, inverse_dynamics, mass_matrix

sys.path.insert(0, str(harness.ROOT / "tests"))
from urdf_gen import random_chain_urdf, write_urdf  # noqa: E402

ROBOTS = ("puma560", "chain7")
FNS = ("inverse_dynamics", "mass_matrix", "forward_dynamics_aba", "forward_dynamics_crba")
DTYPES = {"float32": torch.float32, "float64": torch.float64}
BATCHES = (1, 256, 4096)
PIN_REF = {"inverse_dynamics": "rnea", "mass_matrix": "crba", "forward_dynamics_aba": "aba",
           "forward_dynamics_crba": "aba"}  # the Pinocchio function each of ours is compared with


def make_fn(fn: str, robot):
    if fn == "inverse_dynamics":
        return lambda q, qd, qdd: inverse_dynamics(robot, q, qd, qdd, check=False)
    if fn == "mass_matrix":
        return lambda q: mass_matrix(robot, q, check=False)
    return lambda q, qd, tau: forward_dynamics(robot, q, qd, tau, method=fn.rsplit("_", 1)[1], check=False)


def make_call(f, fn: str, robot, batch: int, device, grad: bool):
    """f on seeded random inputs; with ``grad``, forward + gradient of the sum w.r.t. q (and qd)."""
    g, n = torch.Generator().manual_seed(0), robot.dof
    q = (torch.rand(batch, n, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    qd = torch.randn(batch, n, generator=g, dtype=torch.float64)
    x = torch.randn(batch, n, generator=g, dtype=torch.float64) * (10.0 if fn.startswith("forward") else 1.0)
    q, qd, x = (t.to(dtype=robot.dtype, device=device).requires_grad_(grad and i < 2) for i, t in enumerate((q, qd, x)))
    args, wrt = ((q,), (q,)) if fn == "mass_matrix" else ((q, qd, x), (q, qd))
    return (lambda: torch.autograd.grad(f(*args).sum(), wrt)) if grad else (lambda: f(*args))


def bench_pinocchio(paths, robots, bench, n_states: int, B: int) -> dict:
    try:
        import pinocchio as pin
    except ImportError as e:
        return {"error": f"{type(e).__name__}: {e}"}
    out = {"version": pin.__version__, "robots": {}}
    for name, path in paths.items():
        robot, model = robots[name], pin.buildModelFromUrdf(str(path))
        data, n, joints = model.createData(), robot.dof, [model.joints[model.getJointId(j)] for j in robot.joint_names]
        iv = np.array([j.idx_v for j in joints])  # our joint i is Pinocchio's velocity iv[i]
        model.armature[:] = 0.0
        model.armature[iv] = robot.armature.cpu().numpy()
        rng, N = np.random.default_rng(0), max(n_states, B)
        q, v, a = rng.uniform(-math.pi, math.pi, (N, n)), rng.normal(size=(N, n)), rng.normal(size=(N, n))
        tau = 10.0 * rng.normal(size=(N, n))
        Q, (V, A, T) = np.zeros((model.nq, N), order="F"), (np.zeros((model.nv, N), order="F") for _ in range(3))
        for i, j in enumerate(joints):  # continuous joints hold (cos, sin)
            Q[j.idx_q:j.idx_q + j.nq] = [q[:, i]] if j.nq == 1 else [np.cos(q[:, i]), np.sin(q[:, i])]
        V[iv], A[iv], T[iv] = v.T, a.T, tau.T
        qs, vs, as_, ts = ([np.ascontiguousarray(X[:, i]) for i in range(n_states)] for X in (Q, V, A, T))

        def loop(f, *cols):
            def run():
                for args in zip(*cols):
                    f(model, data, *args)
            return run

        loops = {"rnea": (pin.rnea, qs, vs, as_), "crba": (pin.crba, qs), "aba": (pin.aba, qs, vs, ts)}
        res = {"nq": model.nq, "nv": model.nv, "parallel_batch": B, "parallel_us_per_sample": {},
               "per_call_us": {k: bench(loop(*c))["median_s"] / n_states * 1e6 for k, c in loops.items()}}
        k, sym = 8, lambda M: (np.triu(M) + np.triu(M, 1).T)[np.ix_(iv, iv)]  # crba fills the upper triangle
        qt, vt, at, tt = (torch.as_tensor(x[:k]) for x in (q, v, a, tau))
        pins = {"rnea": [pin.rnea(model, data, *s)[iv] for s in zip(qs[:k], vs, as_)],
                "crba": [sym(pin.crba(model, data, s)) for s in qs[:k]],
                "aba": [pin.aba(model, data, *s)[iv] for s in zip(qs[:k], vs, ts)]}
        ours = {"rnea": inverse_dynamics(robot, qt, vt, at, check=False), "crba": mass_matrix(robot, qt, check=False),
                "aba": forward_dynamics(robot, qt, vt, tt, check=False)}
        res["check"] = {f"{key}_max_abs_diff": float(np.abs(ours[key].numpy() - np.stack(pins[key])).max())
                        for key in ours}
        Qb, Vb, Ab, Tb, out_tau = (np.asfortranarray(X[:, :B]) for X in (Q, V, A, T, np.zeros((model.nv, B))))
        for threads in (1, 2):
            pool = pin.ModelPool(model, threads)
            res["parallel_us_per_sample"][f"{threads}_threads"] = {
                key: bench(lambda f=f, x=x: f(threads, pool, Qb, Vb, x, out_tau))["median_s"] / B * 1e6
                for key, f, x in (("rnea", pin.rneaInParallel, Ab), ("aba", pin.abaInParallel, Tb))}
        out["robots"][name] = res
    return out


def rel_diff(a, b) -> float:
    if isinstance(a, (tuple, list)):
        return max(rel_diff(x, y) for x, y in zip(a, b))
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def bench_row(robot, name: str, fn: str, dtype: str, batch: int, device: str, bench, compiled=False) -> dict:
    """One row: forward and forward + backward, eager or compiled (compile time, difference to eager)."""
    row = {"robot": name, "fn": fn, "dtype": dtype, "batch": batch, "mode": "compiled" if compiled else "eager",
           "threads": torch.get_num_threads(), "loadavg_1min": os.getloadavg()[0]}
    f = make_fn(fn, robot)
    for key, grad in (("fwd", False), ("fwd_bwd", True)):
        call = make_call(f, fn, robot, batch, device, grad)
        try:
            if compiled:
                torch._dynamo.reset()
                eager, call = call, make_call(torch.compile(f, dynamic=False), fn, robot, batch, device, grad)
                row[f"compile_{key}_s"] = harness.time_once(call)["wall_s"]
                row["grad_rel_diff_vs_eager" if grad else "fwd_rel_diff_vs_eager"] = rel_diff(call(), eager())
            row[f"{key}_timing"] = t = bench(call)
            row[f"{key}_us_per_sample"] = t["median_s"] / batch * 1e6
        except Exception:
            if not compiled:
                raise
            row[f"{key}_error"] = traceback.format_exc()[-6000:]
    if compiled:
        torch._dynamo.reset()
    return row


def profile_eager(robot, name: str, batch: int, device: str, calls: int = 10) -> dict:
    """Where eager inverse_dynamics time goes: torch.profiler's op table, per call."""
    from torch.profiler import ProfilerActivity, profile

    call = make_call(make_fn("inverse_dynamics", robot), "inverse_dynamics", robot, batch, device, False)
    for _ in range(3):
        call()
    with profile(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device == "cuda" else [])) as prof:
        for _ in range(calls):
            call()
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = max(sum(e.self_cpu_time_total for e in events) / calls, 1e-9)
    return {"robot": name, "batch": batch, "dtype": str(robot.dtype)[6:], "calls": calls,
            "threads": torch.get_num_threads(), "self_cpu_us_per_call": total,
            "aten_ops_per_call": sum(e.count for e in events if e.key.startswith("aten::")) / calls,
            "top_ops": [{"op": e.key, "calls_per_call": e.count / calls, "self_cpu_us_per_call":
                         e.self_cpu_time_total / calls, "self_cpu_pct": 100 * e.self_cpu_time_total / calls / total}
                        for e in events[:20]]}


def annotate(row, pin_res) -> dict:
    p = (pin_res.get("robots") or {}).get(row["robot"])
    f, fb, ref = row.get("fwd_us_per_sample"), row.get("fwd_bwd_us_per_sample"), PIN_REF[row["fn"]]
    timings = [t for k, t in row.items() if k.endswith("_timing")]
    row.update(fwd_bwd_over_fwd=fb / f if f and fb else None, contended=any(t["contended"] for t in timings),
               noise_median_over_min=max((t["median_s"] / t["min_s"] for t in timings), default=None),
               pin_ref=ref, vs_pin_per_call=p["per_call_us"][ref] / f if p and f else None)
    for t in (1, 2):
        par = p and p["parallel_us_per_sample"][f"{t}_threads"].get(ref)
        row[f"vs_pin_parallel_{t}t"] = par / f if par and f else None
    return row


def report(result: dict) -> str:
    pin_res, rows, fmt = result["pinocchio"], result["rows"], harness.fmt
    text = ["µs per sample: wall time, median over the blocks; thr = torch threads; pin/ours, pin∥2/ours > 1 = we "
            "are faster; noise = median/min (! > 1.5; C = contended: other processes used the CPUs)", ""]
    if "error" in pin_res:
        text.append(f"pinocchio unavailable: {pin_res['error']}")
    else:
        prow = [[name, key, fmt(r["per_call_us"][key])] + [fmt(r["parallel_us_per_sample"][f"{t}_threads"].get(key))
                                                          for t in (1, 2)] + [r["parallel_batch"]]
                for name, r in pin_res["robots"].items() for key in ("rnea", "crba", "aba")]
        text += [f"Pinocchio {pin_res['version']} (float64; per call includes the Python call overhead)", "",
                 harness.markdown(["robot", "fn", "per-call µs", "∥1 thread µs/sample", "∥2 threads µs/sample",
                                   "batch"], prow, left=2)]
        text += [f"{name:8s} check vs ours (float64): |Δτ| {c['rnea_max_abs_diff']:.2e}  |ΔM| "
                 f"{c['crba_max_abs_diff']:.2e}  |Δq̈| {c['aba_max_abs_diff']:.2e}"
                 for name, c in ((n, r["check"]) for n, r in pin_res["robots"].items())]
    table = []
    for r in rows:
        noise, err = r.get("noise_median_over_min"), " ERROR" if r.get("fwd_error") or r.get("fwd_bwd_error") else ""
        comp = f"{fmt(r.get('compile_fwd_s'), '.1f')}/{fmt(r.get('compile_fwd_bwd_s'), '.1f')}{err}"
        table.append([r["robot"], r["fn"], r["dtype"], r["batch"], r["mode"], r["threads"],
                      *(fmt(r.get(k)) for k in ("fwd_us_per_sample", "fwd_bwd_us_per_sample")),
                      *(fmt(r.get(k), ".2f") for k in ("fwd_bwd_over_fwd", "vs_pin_per_call", "vs_pin_parallel_2t")),
                      fmt(noise, ".2f") + ("!" if (noise or 0) > 1.5 else "") + (" C" if r.get("contended") else ""),
                      comp if r["mode"] != "eager" else ""])
    text += ["", harness.markdown(["robot", "fn", "dtype", "batch", "mode", "thr", "fwd µs/s", "f+b µs/s", "(f+b)/f",
                                   "pin/ours", "pin∥2/ours", "noise", "compile s f/f+b"], table, left=3)]
    if result["compile_skipped"]:
        text.append(f"\ncompiled configurations skipped (compile budget {result['machine'].get('compile_budget_s')} "
                    f"s spent): {len(result['compile_skipped'])}")
    for p in result["profile_inverse_dynamics"]:
        text.append(f"\neager inverse_dynamics profile, {p['robot']} B={p['batch']} {p['dtype']} threads "
                    f"{p['threads']}: {p['aten_ops_per_call']:.0f} aten ops, {p['self_cpu_us_per_call']:.0f} µs self "
                    "CPU per call")
        text += [f"  {e['op']:40s} {e['calls_per_call']:6.0f}×  {e['self_cpu_us_per_call']:8.0f} µs  "
                 f"{e['self_cpu_pct']:5.1f}%" for e in p["top_ops"][:10]]
    big = max(r["batch"] for r in rows)
    text += [f"{r['robot']:8s} id f32 B={big} {r['mode']:8s} thr {r['threads']}: {fmt(r.get('fwd_us_per_sample'))} "
             f"µs/sample; pin.rnea/ours = {fmt(r.get('vs_pin_per_call'), '.2f')} (target ≥1, aim ≥5); "
             f"rneaInParallel(2)/ours = {fmt(r.get('vs_pin_parallel_2t'), '.2f')} (aim ≥2); "
             f"(f+b)/f = {fmt(r.get('fwd_bwd_over_fwd'), '.2f')} (target ≤3)" for r in rows
             if (r["fn"], r["dtype"], r["batch"]) == ("inverse_dynamics", "float32", big) and "fwd_timing" in r]
    return "\n".join(text)


def measure(args, save) -> dict:
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda but torch.cuda.is_available() is False")
    quick, device, t_start = args.quick, args.device, time.perf_counter()
    dtypes = ["float32"] if quick else list(DTYPES)
    budget = args.compile_budget if args.compile_budget is not None else (0.0 if quick else 330.0)
    cache = tempfile.TemporaryDirectory(prefix="inductor_cold_")  # cold compiles; removed at exit
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache.name
    threads, big = torch.get_num_threads(), max(BATCHES)
    extra = [] if quick or threads == 1 else [1]  # eager at the largest batch with 1 thread too
    bench = harness.Bench(0.05 if quick else 0.5)
    info = harness.machine_info(device, clock="wall", stat="median", quick=quick, min_run_time_s=bench.min_run_time,
                                compile_budget_s=budget)
    with tempfile.TemporaryDirectory(prefix="fnn_bench_") as tmp:
        paths = {"puma560": Path(fnn_torch.load_robot("puma560").source),
                 "chain7": write_urdf(Path(tmp), random_chain_urdf(0, 7, name="chain7"))}
        load = lambda name, dtype, dev: fnn_torch.load_robot(name if name == "puma560" else paths[name],
                                                            dtype=dtype, device=dev)
        robots = {(name, d): load(name, DTYPES[d], device) for name in ROBOTS for d in dtypes}
        robots64 = {name: load(name, torch.float64, "cpu") for name in ROBOTS}
        print("pinocchio ...", flush=True)
        pin_res = bench_pinocchio(paths, robots64, bench, 256 if quick else 1000, big)
        pin_res["torch_threads_after_pinocchio"] = torch.get_num_threads()  # *InParallel set OpenMP's
        rows, fmt = [], harness.fmt

        def run(name, fn, d, b, compiled=False):
            t0 = time.perf_counter()
            rows.append(row := bench_row(robots[name, d], name, fn, d, b, device, bench, compiled))
            row["wall_s"] = time.perf_counter() - t0
            err = "".join((row.get("fwd_error") or row.get("fwd_bwd_error") or "").strip().splitlines()[-1:])
            print(f"  {row['mode']:8s} {name:8s} {fn:22s} {d} B={b:5d} thr {row['threads']}: µs/sample fwd "
                  f"{fmt(row.get('fwd_us_per_sample'))}, fwd+bwd {fmt(row.get('fwd_bwd_us_per_sample'))}; compile s "
                  f"{fmt(row.get('compile_fwd_s'), '.1f')} + {fmt(row.get('compile_fwd_bwd_s'), '.1f')} {err}",
                  flush=True)
            return row["wall_s"]

        for t, b, name, fn, d in [(threads, b, *c) for b in BATCHES for c in product(ROBOTS, FNS, dtypes)] + [
                (t, big, *c) for t in extra for c in product(ROBOTS, FNS, dtypes)]:
            torch.set_num_threads(t)
            run(name, fn, d, b)
        t_eager, prof = time.perf_counter() - t_start, []
        for t in [] if quick else [threads, *extra]:
            torch.set_num_threads(t)
            prof += [profile_eager(robots[name, "float32"], name, big, device) for name in ROBOTS]
        torch.set_num_threads(threads)
        spent, skipped, est = 0.0, [], {}  # compiled, in priority order: largest batch, float32 first
        for b, d, fn, name in product(sorted(BATCHES, reverse=True), sorted(dtypes, key=lambda d: d != "float32"),
                                      FNS, ROBOTS):
            if spent + est.get(fn, 60.0) > budget:
                skipped.append({"robot": name, "fn": fn, "dtype": d, "batch": b})
                continue
            dt = run(name, fn, d, b, compiled=True)
            spent, est[fn] = spent + dt, max(est.get(fn, 0.0), dt)
        chain_text = paths["chain7"].read_text()
    rows.sort(key=lambda r: (ROBOTS.index(r["robot"]), FNS.index(r["fn"]), r["dtype"], r["batch"],
                             r["mode"] != "eager", -r["threads"]))
    info.update(loadavg_end=harness.load_check("end"),
                wall_s={"total": time.perf_counter() - t_start, "eager_and_pinocchio": t_eager, "compile": spent})
    source = {"puma560": "fnn_torch built-in", "chain7": "tests/urdf_gen.random_chain_urdf(0, 7)"}
    return {"benchmark": "fnn_torch.model.dynamics vs pinocchio, µs per sample", "machine": info,
            "chain7_urdf": chain_text,
            "robots": {name: {"dof": robots64[name].dof, "source": source[name]} for name in ROBOTS},
            "pinocchio": pin_res, "rows": [annotate(r, pin_res) for r in rows], "compile_skipped": skipped,
            "profile_inverse_dynamics": prof}


if __name__ == "__main__":
    sys.exit(harness.main("dynamics", __doc__, measure, report, [
        (("--device",), {"choices": ("cpu", "cuda"), "default": "cpu", "help": "our functions on the GPU"}),
        (("--compile-budget",), {"type": float, "default": None,
                                 "help": "seconds of compiling, in priority order (default 330; --quick 0)"})]))
