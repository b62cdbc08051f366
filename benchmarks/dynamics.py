#!/usr/bin/env python
"""Benchmark the batched rigid-body dynamics of :mod:`fnn_torch.dynamics` against Pinocchio.

Measures microseconds per sample of ``inverse_dynamics``, ``mass_matrix`` and ``forward_dynamics``
(``method="aba"`` and ``"crba"``), forward only and forward + backward (gradient of the sum of the
outputs w.r.t. ``q`` and ``qd``, both requiring grad), for

* robots: the built-in ``puma560`` and a seeded random 7-joint revolute chain (URDF written to a
  temporary directory; Pinocchio is built from the very same file),
* batch sizes 1, 256 and 4096, float32 and float64,
* eager mode and ``torch.compile(fn, dynamic=False)`` of a closure calling the function with
  ``check=False``; the first call (tracing + code generation + C++ build) is reported separately
  as the compile time. Each compiled configuration is compiled cold: a fresh inductor cache
  directory per run and ``torch._dynamo.reset()`` before each compile.

In the same run: Pinocchio per call (``pin.rnea``, ``pin.crba``, ``pin.aba`` in a Python loop over
random states, µs per call, Python call overhead included) and batched ``pin.rneaInParallel`` /
``pin.abaInParallel`` (Pinocchio 3/4 signature ``(num_threads, ModelPool, q, v, a)`` with
column-major ``(nq, batch)`` arrays) with 1 and 2 threads at batch 4096. Pinocchio is float64
only; float32 rows are compared against the same float64 Pinocchio numbers.

Timing: warm-up first, then the median over several repeats of a timed block of calls that lasts
at least ``--min-time`` seconds; ``torch.set_num_threads`` is left at its default (``--threads``
overrides it), and the full run also times eager mode at the largest batch with 1 thread
(``--extra-threads``). ``pin.*InParallel`` calls ``omp_set_num_threads``, which is torch's thread
count too, so it is restored after the Pinocchio section.

Shared machines: with other processes on the CPUs, OpenMP timings are inflated many-fold. Each
timed block records the foreign CPU load (from /proc/stat); blocks with more than 0.4 cores of it
are retried, rows where most blocks stayed disturbed are flagged ``C`` (``contended``) and should be
re-measured. With ``--threads 1 --clock cpu`` the numbers stay close to the uncontended ones.

Compiling costs 20-100 s per configuration on a 2-core machine, so the whole compiled matrix
(96 compiles) takes about an hour. By default the compiled configurations are visited in priority
order (batch 4096 float32 first, inverse dynamics first) until ``--compile-budget`` seconds of
compiling are spent; the rest are recorded as skipped. ``--compile-budget inf`` compiles all.

Usage::

    python benchmarks/dynamics.py                 # full run (~10 min on 2 cores)
    python benchmarks/dynamics.py --quick         # ~1 min, eager float32 + Pinocchio, no compile
    python benchmarks/dynamics.py --device cuda   # our functions on the GPU (Pinocchio stays on CPU)
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from importlib import resources
from pathlib import Path

import numpy as np
import torch

import fnn_torch
from fnn_torch.dynamics import forward_dynamics, inverse_dynamics, mass_matrix

HERE = Path(__file__).resolve().parent
ROBOTS = ("puma560", "chain7")
FNS = ("inverse_dynamics", "mass_matrix", "forward_dynamics_aba", "forward_dynamics_crba")
DTYPES = {"float32": torch.float32, "float64": torch.float64}
BATCHES = (1, 256, 4096)
# Pinocchio reference of each function (per call and, where Pinocchio has one, in parallel)
PIN_REF = {"inverse_dynamics": "rnea", "mass_matrix": "crba", "forward_dynamics_aba": "aba", "forward_dynamics_crba": "aba"}
PIN_PAR = {"rnea": "rneaInParallel", "aba": "abaInParallel"}


# ---------------------------------------------------------------------------------------------
# Robots
# ---------------------------------------------------------------------------------------------
def chain_urdf(n: int = 7, seed: int = 0) -> str:
    """A serial chain of ``n`` revolute joints with random axes, origins and inertias (seeded)."""
    rng = np.random.default_rng(seed)
    f = lambda v: " ".join(f"{x:.10g}" for x in v)  # noqa: E731
    parts = [f'<?xml version="1.0"?>\n<robot name="chain{n}">\n  <link name="base_link"/>\n']
    parent = "base_link"
    for i in range(1, n + 1):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        xyz = rng.uniform(-0.3, 0.3, size=3)
        rpy = rng.uniform(-math.pi, math.pi, size=3)
        mass = rng.uniform(0.5, 5.0)
        com = rng.uniform(-0.15, 0.15, size=3)
        com_rpy = rng.uniform(-math.pi, math.pi, size=3)
        # principal moments satisfying the triangle inequality (a physically realisable body)
        a, b, c = rng.uniform(0.05, 1.0, size=3)  # squared semi-axes of an equivalent box, m²
        ixx, iyy, izz = mass * (b + c) / 12, mass * (a + c) / 12, mass * (a + b) / 12
        parts.append(
            f'  <joint name="j{i}" type="revolute">\n    <parent link="{parent}"/>\n    <child link="l{i}"/>\n'
            f'    <origin xyz="{f(xyz)}" rpy="{f(rpy)}"/>\n    <axis xyz="{f(axis)}"/>\n'
            f'    <limit lower="-3.14159" upper="3.14159" effort="100" velocity="5"/>\n  </joint>\n'
            f'  <link name="l{i}">\n    <inertial>\n      <origin xyz="{f(com)}" rpy="{f(com_rpy)}"/>\n'
            f'      <mass value="{mass:.10g}"/>\n'
            f'      <inertia ixx="{ixx:.10g}" ixy="0" ixz="0" iyy="{iyy:.10g}" iyz="0" izz="{izz:.10g}"/>\n'
            f"    </inertial>\n  </link>\n"
        )
        parent = f"l{i}"
    parts.append("</robot>\n")
    return "".join(parts)


def robot_paths(tmp: Path, seed: int) -> dict[str, Path]:
    chain = tmp / "chain7.urdf"
    chain.write_text(chain_urdf(7, seed))
    return {"puma560": Path(str(resources.files("fnn_torch") / "robots" / "puma560.urdf")), "chain7": chain}


def load(name: str, path: Path, dtype, device):
    return fnn_torch.load_robot(name if name in fnn_torch.robot.BUILTIN_ROBOTS else path, dtype=dtype, device=device)


# ---------------------------------------------------------------------------------------------
# Functions under test: closure factories and inputs
# ---------------------------------------------------------------------------------------------
def make_fn(fn: str, robot):
    if fn == "inverse_dynamics":
        return lambda q, qd, qdd: inverse_dynamics(robot, q, qd, qdd, check=False)
    if fn == "mass_matrix":
        return lambda q: mass_matrix(robot, q, check=False)
    method = fn.rsplit("_", 1)[1]
    return lambda q, qd, tau: forward_dynamics(robot, q, qd, tau, method=method, check=False)


def make_inputs(fn: str, n: int, batch: int, dtype, device, seed: int, grad: bool):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(batch, n, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    qd = torch.randn(batch, n, generator=g, dtype=torch.float64)
    x = torch.randn(batch, n, generator=g, dtype=torch.float64) * (10.0 if fn.startswith("forward") else 1.0)
    q, qd, x = (t.to(dtype=dtype, device=device) for t in (q, qd, x))
    if grad:
        q.requires_grad_(True)
        qd.requires_grad_(True)
    args = (q,) if fn == "mass_matrix" else (q, qd, x)
    wrt = (q,) if fn == "mass_matrix" else (q, qd)  # mass_matrix does not depend on qd
    return args, wrt


def fwd_bwd_call(f, args, wrt):
    def call():
        out = f(*args)
        return torch.autograd.grad(out.sum(), wrt)

    return call


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------
_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _busy_cpu_s() -> tuple[float, float]:
    """(CPU seconds all processes have used, CPU seconds this process has used) so far; (nan, nan) off Linux."""
    try:
        with open("/proc/stat") as fh:
            fields = [int(x) for x in fh.readline().split()[1:]]
        user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
        t = os.times()
        return (user + nice + system + irq + softirq + steal) / _CLK_TCK, t.user + t.system
    except (OSError, ValueError):
        return math.nan, math.nan


class Timer:
    """Times a call by wall clock and by process CPU time (all threads of this process).

    On a machine that other processes load, multi-threaded (OpenMP) timings are inflated many-fold
    (threads spin while a descheduled peer holds up a parallel region). Each timed block therefore
    also measures the *foreign* CPU load during it (busy CPU time of the whole machine from
    /proc/stat minus this process's, in cores); blocks with more than ``max_foreign`` cores of
    foreign load are set aside and retried (up to ``3 x repeats`` blocks). The statistics use the
    clean blocks when at least half of ``repeats`` are clean, otherwise all blocks, and the result
    is marked ``contended``; a contended measurement is retried after a short wait while the run's
    retry budget lasts. With one thread, the CPU time stays close to the uncontended cost.
    """

    def __init__(self, device: str, min_time: float, repeats: int, warmup: int, stat: str = "median",
                 warm_time: float = 0.0, clock: str = "wall", max_foreign: float = 0.4, retry_budget_s: float = 0.0,
                 retry_wait_s: float = 3.0):
        self.stat, self.warm_time, self.clock, self.max_foreign = stat, warm_time, clock, max_foreign
        self.retry_budget_s, self.retry_wait_s = retry_budget_s, retry_wait_s
        self.sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
        self.min_time, self.repeats, self.warmup = min_time, repeats, warmup

    def block(self, call, n: int) -> tuple[float, float, float]:
        """(wall s, process CPU s, foreign load in cores) of n calls."""
        self.sync()
        b0, o0 = _busy_cpu_s()
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n):
            call()
        self.sync()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        b1, o1 = _busy_cpu_s()
        foreign = max(0.0, (b1 - b0) - (o1 - o0)) / max(wall, 1e-9)
        return wall, cpu, foreign

    def __call__(self, call) -> dict:
        """Seconds per call, median and min over ``repeats`` blocks of ``n`` calls (each block >= min_time)."""
        # warm-up by count and by time (allocator, caches, lazy initialisation)
        t0 = time.perf_counter()
        k = 0
        while k < self.warmup or time.perf_counter() - t0 < self.warm_time:
            call()
            k += 1
        self.sync()
        n = 1
        while True:  # calibration doubles as further warm-up
            dt = self.block(call, n)[0]
            if dt >= self.min_time or n >= 1 << 20:
                break
            n = min(1 << 20, max(2 * n, int(math.ceil(n * 1.2 * self.min_time / max(dt, 1e-9)))))
        attempts = 0
        while True:
            t_attempt = time.perf_counter()
            blocks, clean = [], []
            while len(clean) < self.repeats and len(blocks) < 3 * self.repeats:
                blk = self.block(call, n)
                blocks.append(blk)
                # contaminated: > max_foreign cores on average and more than 2 clock ticks (/proc/stat's resolution)
                if not (blk[2] > self.max_foreign and blk[2] * blk[0] > 2.5 / _CLK_TCK):  # nan (no /proc/stat) = clean
                    clean.append(blk)
            contended = len(clean) < max(1, (self.repeats + 1) // 2)
            if not contended or self.retry_budget_s <= 0:
                break
            # wait for the other load to pass, then measure again (within a per-run retry budget)
            time.sleep(min(self.retry_wait_s, self.retry_budget_s))
            self.retry_budget_s -= self.retry_wait_s + (time.perf_counter() - t_attempt)
            attempts += 1
        use = blocks if contended else clean
        wall = [w / n for w, _, _ in use]
        cpu = [c / n for _, c, _ in use]
        res = {"wall_median_s": statistics.median(wall), "wall_min_s": min(wall), "wall_max_s": max(wall),
               "cpu_median_s": statistics.median(cpu), "cpu_min_s": min(cpu), "calls_per_block": n, "repeats": self.repeats,
               "blocks": len(blocks), "clean_blocks": len(clean), "contended": contended, "retries": attempts,
               "foreign_cores": [round(f, 3) for _, _, f in blocks]}
        res["s"] = res[f"{self.clock}_{self.stat}_s"]
        res["reported"] = f"{self.clock}_{self.stat}"
        return res


def first_call(call, sync) -> float:
    sync()
    t0 = time.perf_counter()
    call()
    sync()
    return time.perf_counter() - t0


def max_diff(a, b) -> float:
    if isinstance(a, (tuple, list)):
        return max(max_diff(x, y) for x, y in zip(a, b))
    return float((a.detach().double().cpu() - b.detach().double().cpu()).abs().max())


def rel_diff(a, b) -> float:
    if isinstance(a, (tuple, list)):
        return max(rel_diff(x, y) for x, y in zip(a, b))
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def short_error(e: BaseException) -> str:
    msg = f"{type(e).__name__}: {e}"
    return msg if len(msg) < 4000 else msg[:4000] + " ..."


# ---------------------------------------------------------------------------------------------
# Pinocchio
# ---------------------------------------------------------------------------------------------
def bench_pinocchio(paths: dict, robots_fp64: dict, timer: Timer, n_states: int, par_batch: int, seed: int) -> dict:
    try:
        import pinocchio as pin
    except Exception as e:  # noqa: BLE001
        return {"error": short_error(e)}
    out = {"version": pin.__version__, "robots": {}}
    for name, path in paths.items():
        robot = robots_fp64[name]
        model = pin.buildModelFromUrdf(str(path))
        model.armature = robot.armature.cpu().numpy().astype(np.float64)
        data = model.createData()
        n = model.nv
        rng = np.random.default_rng(seed)
        Q = np.asfortranarray(rng.uniform(-math.pi, math.pi, size=(model.nq, max(n_states, par_batch))))
        V = np.asfortranarray(rng.normal(size=(n, Q.shape[1])))
        A = np.asfortranarray(rng.normal(size=(n, Q.shape[1])))
        T = np.asfortranarray(10.0 * rng.normal(size=(n, Q.shape[1])))
        qs = [np.ascontiguousarray(Q[:, i]) for i in range(n_states)]
        vs = [np.ascontiguousarray(V[:, i]) for i in range(n_states)]
        as_ = [np.ascontiguousarray(A[:, i]) for i in range(n_states)]
        ts = [np.ascontiguousarray(T[:, i]) for i in range(n_states)]
        res = {"nq": model.nq, "nv": n, "per_call_us": {}, "parallel_us_per_sample": {}, "check": {}}

        def loop_rnea():
            for i in range(n_states):
                pin.rnea(model, data, qs[i], vs[i], as_[i])

        def loop_crba():
            for i in range(n_states):
                pin.crba(model, data, qs[i])

        def loop_aba():
            for i in range(n_states):
                pin.aba(model, data, qs[i], vs[i], ts[i])

        for key, loop in (("rnea", loop_rnea), ("crba", loop_crba), ("aba", loop_aba)):
            r = timer(loop)
            res["per_call_us"][key] = r["s"] / n_states * 1e6

        # same numbers as ours? (float64, a few states)
        k = 8
        qt, vt, at, tt = (torch.as_tensor(np.ascontiguousarray(X[:, :k].T)) for X in (Q, V, A, T))
        tau_ours = inverse_dynamics(robot, qt, vt, at, check=False)
        M_ours = mass_matrix(robot, qt, check=False)
        qdd_ours = forward_dynamics(robot, qt, vt, tt, check=False)
        tau_pin = np.stack([pin.rnea(model, data, qs[i], vs[i], as_[i]).copy() for i in range(k)])
        M_pin = []
        for i in range(k):
            M = pin.crba(model, data, qs[i]).copy()
            M_pin.append(np.triu(M) + np.triu(M, 1).T)
        qdd_pin = np.stack([pin.aba(model, data, qs[i], vs[i], ts[i]).copy() for i in range(k)])
        res["check"] = {
            "rnea_max_abs_diff": float(np.abs(tau_ours.numpy() - tau_pin).max()),
            "crba_max_abs_diff": float(np.abs(M_ours.numpy() - np.stack(M_pin)).max()),
            "aba_max_abs_diff": float(np.abs(qdd_ours.numpy() - qdd_pin).max()),
        }

        B = par_batch
        Qb, Vb, Ab, Tb = (np.asfortranarray(X[:, :B]) for X in (Q, V, A, T))
        out_tau = np.asfortranarray(np.zeros((n, B)))
        for threads in (1, 2):
            pool = pin.ModelPool(model, threads)
            entry = {}
            for key, fn_name, third in (("rnea", "rneaInParallel", Ab), ("aba", "abaInParallel", Tb)):
                fn = getattr(pin, fn_name, None)
                if fn is None:
                    entry[key] = None
                    continue
                try:
                    r = timer(lambda: fn(threads, pool, Qb, Vb, third, out_tau))
                except Exception:  # noqa: BLE001 - older bindings without the output argument
                    r = timer(lambda: fn(threads, pool, Qb, Vb, third))
                entry[key] = r["s"] / B * 1e6
            res["parallel_us_per_sample"][f"{threads}_threads"] = entry
        res["parallel_batch"] = B
        res["parallel_signature"] = "pin.rneaInParallel(num_threads, pin.ModelPool(model, num_threads), q, v, a[, tau_out]), q: (nq, batch) column-major"
        out["robots"][name] = res
    return out


# ---------------------------------------------------------------------------------------------
# Ours
# ---------------------------------------------------------------------------------------------
def compile_plan(robots, fns, dtypes, batches):
    """Compiled configurations in priority order: batch 4096 float32 first, then float64, smaller batches."""
    order_b = sorted(batches, key=lambda b: -b)
    order_d = sorted(dtypes, key=lambda d: d != "float32")
    plan = []
    for b in order_b:
        for d in order_d:
            for fn in fns:
                for r in robots:
                    plan.append((r, fn, d, b))
    return plan


def bench_eager(robot, name, fn, dtype_name, batch, device, timer, seed) -> dict:
    n = robot.dof
    f = make_fn(fn, robot)
    row = {"robot": name, "fn": fn, "dtype": dtype_name, "batch": batch, "mode": "eager", "threads": torch.get_num_threads(),
           "loadavg_1min": os.getloadavg()[0]}
    args, _ = make_inputs(fn, n, batch, robot.dtype, device, seed, grad=False)
    r = timer(lambda: f(*args))
    row["fwd_us_per_sample"] = r["s"] / batch * 1e6
    row["fwd_timing"] = r
    gargs, wrt = make_inputs(fn, n, batch, robot.dtype, device, seed, grad=True)
    r = timer(fwd_bwd_call(f, gargs, wrt))
    row["fwd_bwd_us_per_sample"] = r["s"] / batch * 1e6
    row["fwd_bwd_timing"] = r
    return row


def bench_compiled(robot, name, fn, dtype_name, batch, device, timer, seed) -> dict:
    n = robot.dof
    row = {"robot": name, "fn": fn, "dtype": dtype_name, "batch": batch, "mode": "compiled", "threads": torch.get_num_threads(),
           "loadavg_1min": os.getloadavg()[0]}
    f = make_fn(fn, robot)
    # forward only
    args, _ = make_inputs(fn, n, batch, robot.dtype, device, seed, grad=False)
    try:
        torch._dynamo.reset()
        cf = torch.compile(f, dynamic=False)
        row["compile_fwd_s"] = first_call(lambda: cf(*args), timer.sync)
        row["fwd_rel_diff_vs_eager"] = rel_diff(cf(*args), f(*args))
        r = timer(lambda: cf(*args))
        row["fwd_us_per_sample"] = r["s"] / batch * 1e6
        row["fwd_timing"] = r
    except Exception as e:  # noqa: BLE001
        row["fwd_error"] = short_error(e)
        row["fwd_traceback"] = traceback.format_exc()[-6000:]
    # forward + backward
    gargs, wrt = make_inputs(fn, n, batch, robot.dtype, device, seed, grad=True)
    try:
        torch._dynamo.reset()
        cf = torch.compile(f, dynamic=False)
        call = fwd_bwd_call(cf, gargs, wrt)
        row["compile_fwd_bwd_s"] = first_call(call, timer.sync)
        row["grad_rel_diff_vs_eager"] = rel_diff(call(), fwd_bwd_call(f, gargs, wrt)())
        r = timer(call)
        row["fwd_bwd_us_per_sample"] = r["s"] / batch * 1e6
        row["fwd_bwd_timing"] = r
    except Exception as e:  # noqa: BLE001
        row["fwd_bwd_error"] = short_error(e)
        row["fwd_bwd_traceback"] = traceback.format_exc()[-6000:]
    torch._dynamo.reset()
    return row


def profile_eager(robot, name, batch, device, seed, calls: int = 10) -> dict:
    """Where eager time goes in inverse_dynamics: torch.profiler op table, per call."""
    from torch.profiler import ProfilerActivity, profile

    f = make_fn("inverse_dynamics", robot)
    args, _ = make_inputs("inverse_dynamics", robot.dof, batch, robot.dtype, device, seed, grad=False)
    for _ in range(3):
        f(*args)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device == "cuda" else [])
    with profile(activities=acts) as prof:
        for _ in range(calls):
            f(*args)
    events = prof.key_averages()
    total_self = sum(e.self_cpu_time_total for e in events)
    n_ops = sum(e.count for e in events if e.key.startswith("aten::")) / calls
    top = sorted(events, key=lambda e: -e.self_cpu_time_total)[:20]
    table = [{"op": e.key, "calls_per_call": e.count / calls, "self_cpu_us_per_call": e.self_cpu_time_total / calls,
              "self_cpu_pct": 100.0 * e.self_cpu_time_total / max(total_self, 1e-9)} for e in top]
    return {"robot": name, "batch": batch, "dtype": str(robot.dtype).replace("torch.", ""), "calls": calls,
            "threads": torch.get_num_threads(),
            "aten_ops_per_call": n_ops, "self_cpu_us_per_call": total_self / calls, "top_ops": table}


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def fmt(x, spec=".3g"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec)


def annotate(rows, pin_res):
    for row in rows:
        p = (pin_res.get("robots") or {}).get(row["robot"]) if isinstance(pin_res, dict) else None
        f, fb = row.get("fwd_us_per_sample"), row.get("fwd_bwd_us_per_sample")
        row["fwd_bwd_over_fwd"] = fb / f if f and fb else None
        spread = [t["wall_median_s"] / t["wall_min_s"] for k, t in row.items() if k.endswith("_timing") and t["wall_min_s"] > 0]
        row["noise_median_over_min"] = max(spread) if spread else None
        row["contended"] = any(t.get("contended") for k, t in row.items() if k.endswith("_timing"))
        ref = PIN_REF[row["fn"]]
        row["pin_ref"] = ref
        row["vs_pin_per_call"] = p["per_call_us"][ref] / f if p and f else None
        par = (p or {}).get("parallel_us_per_sample", {}).get("2_threads", {}).get(ref) if p else None
        row["vs_pin_parallel_2t"] = par / f if par and f else None
        par1 = (p or {}).get("parallel_us_per_sample", {}).get("1_threads", {}).get(ref) if p else None
        row["vs_pin_parallel_1t"] = par1 / f if par1 and f else None


def table(rows) -> str:
    head = ["robot", "fn", "dtype", "batch", "mode", "thr", "fwd µs/s", "f+b µs/s", "(f+b)/f", "pin/ours", "pin∥2/ours", "noise",
            "compile s f|f+b"]
    lines = []
    for r in rows:
        comp = ""
        if r["mode"] == "compiled":
            comp = f"{fmt(r.get('compile_fwd_s'), '.1f')}|{fmt(r.get('compile_fwd_bwd_s'), '.1f')}"
            if r.get("fwd_error") or r.get("fwd_bwd_error"):
                comp += " ERROR"
        fn = r["fn"].replace("forward_dynamics_", "fd_").replace("inverse_dynamics", "id").replace("mass_matrix", "M")
        lines.append([r["robot"], fn, r["dtype"].replace("float", "f"), str(r["batch"]), r["mode"], str(r["threads"]),
                      fmt(r.get("fwd_us_per_sample")), fmt(r.get("fwd_bwd_us_per_sample")), fmt(r.get("fwd_bwd_over_fwd"), ".2f"),
                      fmt(r.get("vs_pin_per_call"), ".2f"), fmt(r.get("vs_pin_parallel_2t"), ".2f"),
                      fmt(r.get("noise_median_over_min"), ".2f") + ("!" if (r.get("noise_median_over_min") or 0) > 1.5 else " ")
                      + ("C" if r.get("contended") else " "), comp])
    widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(head)]
    out = ["  ".join(h.ljust(w) for h, w in zip(head, widths)), "  ".join("-" * w for w in widths)]
    out += ["  ".join(c.rjust(w) if i >= 3 else c.ljust(w) for i, (c, w) in enumerate(zip(line, widths))) for line in lines]
    return "\n".join(out)


def pin_table(pin_res) -> str:
    if "error" in pin_res:
        return f"pinocchio unavailable: {pin_res['error']}"
    lines = [f"Pinocchio {pin_res['version']} (float64; per call includes the Python call overhead)",
             "robot    fn    per-call µs  ∥1 thread µs/sample  ∥2 threads µs/sample  (parallel batch)"]
    for name, r in pin_res["robots"].items():
        for key in ("rnea", "crba", "aba"):
            p1 = r["parallel_us_per_sample"]["1_threads"].get(key)
            p2 = r["parallel_us_per_sample"]["2_threads"].get(key)
            lines.append(f"{name:8s} {key:5s} {fmt(r['per_call_us'][key]):>11s}  {fmt(p1):>19s}  {fmt(p2):>20s}  ({r['parallel_batch']})")
        c = r["check"]
        lines.append(f"{name:8s} check vs ours (float64): |Δτ| {c['rnea_max_abs_diff']:.2e}  |ΔM| {c['crba_max_abs_diff']:.2e}  "
                     f"|Δq̈| {c['aba_max_abs_diff']:.2e}")
    return "\n".join(lines)


def summary(rows, pin_res, big) -> list[str]:
    out = []
    for r in rows:
        if r["fn"] == "inverse_dynamics" and r["dtype"] == "float32" and r["batch"] == big and "fwd_timing" in r:
            t, tb = r["fwd_timing"], r.get("fwd_bwd_timing")
            us = lambda t, k: f"{t[k] / big * 1e6:.3g}"  # noqa: E731
            out.append(f"{r['robot']:8s} id f32 B={big} {r['mode']:8s} thr {r['threads']}: fwd wall median {us(t, 'wall_median_s')} / min "
                       f"{us(t, 'wall_min_s')} / cpu {us(t, 'cpu_median_s')} µs/sample" +
                       (f"; fwd+bwd wall median {us(tb, 'wall_median_s')} / min {us(tb, 'wall_min_s')} / cpu "
                        f"{us(tb, 'cpu_median_s')}" if tb else ""))
            out.append(f"{r['robot']:8s} id f32 B={big} {r['mode']:8s} thr {r['threads']}: {fmt(r.get('fwd_us_per_sample'))} µs/sample; "
                       f"pin.rnea/ours = {fmt(r.get('vs_pin_per_call'), '.2f')} (target ≥1, aim ≥5); "
                       f"rneaInParallel(2)/ours = {fmt(r.get('vs_pin_parallel_2t'), '.2f')} (aim ≥2); "
                       f"(f+b)/f = {fmt(r.get('fwd_bwd_over_fwd'), '.2f')} (target ≤3)")
    return out


def machine_info(device: str) -> dict:
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=HERE, capture_output=True, text=True, timeout=10).stdout.strip()
    except Exception:  # noqa: BLE001
        commit = ""
    info = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": np.__version__,
        "torch_num_threads": torch.get_num_threads(),
        "torch_num_interop_threads": torch.get_num_interop_threads(),
        "os_cpu_count": os.cpu_count(),
        "cpu_model": cpu,
        "platform": platform.platform(),
        "device": device,
        "git_commit": commit,
        "loadavg_start": os.getloadavg(),
    }
    if device == "cuda":
        info["gpu"] = torch.cuda.get_device_name()
        info["cuda"] = torch.version.cuda
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fast run: float32 only, short timings, no compile (~1 min)")
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--out", type=Path, default=None, help="JSON output (default benchmarks/results/dynamics.json, "
                                                           "dynamics_quick.json with --quick)")
    ap.add_argument("--robots", nargs="+", choices=ROBOTS, default=list(ROBOTS))
    ap.add_argument("--fns", nargs="+", choices=FNS, default=list(FNS))
    ap.add_argument("--dtypes", nargs="+", choices=tuple(DTYPES), default=None)
    ap.add_argument("--batches", nargs="+", type=int, default=list(BATCHES))
    ap.add_argument("--compile-budget", type=float, default=None,
                    help="seconds of compiling to spend, in priority order (default 330, 0 with --quick; inf = all)")
    ap.add_argument("--min-time", type=float, default=None, help="seconds per timed block (default 0.06, 0.01 quick)")
    ap.add_argument("--repeats", type=int, default=None, help="timed blocks per measurement (default 9, 5 quick)")
    ap.add_argument("--stat", choices=("median", "min"), default="median",
                    help="statistic over the repeats used for the table and ratios (JSON keeps both)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="clock for the table and ratios: wall time, or process CPU time (robust on a loaded machine "
                         "with --threads 1; JSON keeps both)")
    ap.add_argument("--retry-budget", type=float, default=None,
                    help="seconds per run to spend re-measuring timings disturbed by other processes (default 60, 0 quick)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: leave torch's default)")
    ap.add_argument("--extra-threads", type=int, nargs="*", default=None,
                    help="also time eager mode at the largest batch with these thread counts (default: 1; none with --quick)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warm-cache", action="store_true", help="reuse the default inductor cache (compile times then not cold)")
    args = ap.parse_args(argv)

    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda but torch.cuda.is_available() is False")
    dtypes = args.dtypes or (["float32"] if args.quick else list(DTYPES))
    if args.retry_budget is None:
        args.retry_budget = 0.0 if args.quick else 60.0
    budget = args.compile_budget if args.compile_budget is not None else (0.0 if args.quick else 330.0)
    min_time = args.min_time or (0.01 if args.quick else 0.06)
    repeats = args.repeats or (5 if args.quick else 9)
    out_path = args.out or HERE / "results" / ("dynamics_quick.json" if args.quick else "dynamics.json")
    if not args.warm_cache:
        cache_tmp = tempfile.TemporaryDirectory(prefix="inductor_cold_")
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache_tmp.name
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    extra_threads = [t for t in (args.extra_threads if args.extra_threads is not None else ([] if args.quick else [1]))
                     if t != threads]
    timer = Timer(args.device, min_time, repeats, warmup=2 if args.quick else 3, stat=args.stat,
                  warm_time=0.05 if args.quick else 0.25, clock=args.clock, retry_budget_s=args.retry_budget)
    t_start = time.perf_counter()
    info = machine_info(args.device)
    info.update({"retry_budget_s": args.retry_budget, "clock": args.clock, "stat": args.stat, "quick": args.quick, "min_time_s": min_time, "repeats": repeats, "compile_budget_s": budget})
    info["torch_num_threads"] = torch.get_num_threads()
    print(f"torch {info['torch']}  threads {info['torch_num_threads']}  cpu {info['cpu_model']}  device {args.device}  "
          f"load {tuple(round(x, 2) for x in info['loadavg_start'])}", flush=True)
    if info["loadavg_start"][0] > 0.5 * (os.cpu_count() or 1):
        print(f"WARNING: 1-min load average {info['loadavg_start'][0]:.2f} on {os.cpu_count()} cores: other processes compete "
              "for the CPUs; multi-threaded (OpenMP) timings can then be inflated many-fold (see the noise column, "
              "median/min). Prefer a quiet machine, or compare with --threads 1.", flush=True)

    with tempfile.TemporaryDirectory(prefix="fnn_bench_") as tmp:
        paths = {k: v for k, v in robot_paths(Path(tmp), args.seed).items() if k in args.robots}
        robots = {(name, d): load(name, path, DTYPES[d], args.device) for name, path in paths.items() for d in dtypes}
        robots_fp64 = {name: load(name, path, torch.float64, "cpu") for name, path in paths.items()}
        chain_text = (Path(tmp) / "chain7.urdf").read_text()

        # Pinocchio -----------------------------------------------------------------------------
        print("pinocchio ...", flush=True)
        threads = torch.get_num_threads()
        pin_res = bench_pinocchio(paths, robots_fp64, Timer("cpu", min_time, repeats, 2, args.stat, clock=args.clock),
                                  n_states=256 if args.quick else 1000, par_batch=max(args.batches), seed=args.seed)
        # pin.*InParallel calls omp_set_num_threads, which is torch's thread count too: restore it
        pin_res["torch_threads_after_pinocchio"] = torch.get_num_threads()
        torch.set_num_threads(threads)
        print(pin_table(pin_res), flush=True)

        # eager ---------------------------------------------------------------------------------
        rows = []
        for name in paths:
            for fn in args.fns:
                for d in dtypes:
                    for b in args.batches:
                        row = bench_eager(robots[name, d], name, fn, d, b, args.device, timer, args.seed)
                        rows.append(row)
                        print(f"  eager    {name:8s} {fn:22s} {d} B={b:5d}: fwd {row['fwd_us_per_sample']:9.3f}  "
                              f"fwd+bwd {row['fwd_bwd_us_per_sample']:9.3f} µs/sample", flush=True)
        # eager at other thread counts, largest batch (a reference that survives a loaded machine) -------
        big = max(args.batches)
        for t in extra_threads:
            torch.set_num_threads(t)
            for name in paths:
                for fn in args.fns:
                    for d in dtypes:
                        row = bench_eager(robots[name, d], name, fn, d, big, args.device, timer, args.seed)
                        rows.append(row)
                        print(f"  eager    {name:8s} {fn:22s} {d} B={big:5d} threads {t}: fwd {row['fwd_us_per_sample']:9.3f}  "
                              f"fwd+bwd {row['fwd_bwd_us_per_sample']:9.3f} µs/sample", flush=True)
            torch.set_num_threads(threads)
        t_eager = time.perf_counter() - t_start

        # profile -------------------------------------------------------------------------------
        prof = []
        if not args.quick:
            for t in [threads, *extra_threads]:
                torch.set_num_threads(t)
                for name in paths:
                    d = "float32" if "float32" in dtypes else dtypes[0]
                    prof.append(profile_eager(robots[name, d], name, big, args.device, args.seed))
            torch.set_num_threads(threads)

        # compiled ------------------------------------------------------------------------------
        spent, skipped, est = 0.0, [], {}
        for name, fn, d, b in compile_plan(list(paths), args.fns, dtypes, args.batches):
            guess = est.get(fn, 60.0)
            if spent + guess > budget:
                skipped.append({"robot": name, "fn": fn, "dtype": d, "batch": b})
                continue
            t0 = time.perf_counter()
            row = bench_compiled(robots[name, d], name, fn, d, b, args.device, timer, args.seed)
            dt = time.perf_counter() - t0
            spent += dt
            est[fn] = max(est.get(fn, 0.0), dt)
            row["wall_s"] = dt
            rows.append(row)
            err = " ERROR " + (row.get("fwd_error") or row.get("fwd_bwd_error")) if row.get("fwd_error") or row.get("fwd_bwd_error") else ""
            print(f"  compiled {name:8s} {fn:22s} {d} B={b:5d}: fwd {fmt(row.get('fwd_us_per_sample'), '9.3f')}  "
                  f"fwd+bwd {fmt(row.get('fwd_bwd_us_per_sample'), '9.3f')} µs/sample  compile "
                  f"{fmt(row.get('compile_fwd_s'), '.1f')} + {fmt(row.get('compile_fwd_bwd_s'), '.1f')} s{err[:300]}", flush=True)

    annotate(rows, pin_res)
    order = {k: i for i, k in enumerate(ROBOTS)}
    rows.sort(key=lambda r: (order[r["robot"]], FNS.index(r["fn"]), r["dtype"], r["batch"], r["mode"] != "eager",
                             -r["threads"]))
    info["loadavg_end"] = os.getloadavg()
    info["wall_s"] = {"total": time.perf_counter() - t_start, "eager_and_pinocchio": t_eager, "compile": spent}
    result = {
        "benchmark": "fnn_torch.dynamics vs pinocchio, µs per sample",
        "machine": info,
        "columns": {
            "fwd_us_per_sample": "time of one call / batch (machine.clock, machine.stat over the repeats), forward only "
                                 "(inputs without grad); *_timing hold wall and CPU, median and min, s per call",
            "fwd_bwd_us_per_sample": "forward + torch.autograd.grad(out.sum(), (q, qd)) (mass_matrix: (q,)) / batch",
            "fwd_bwd_over_fwd": "fwd_bwd_us_per_sample / fwd_us_per_sample",
            "vs_pin_per_call": "pinocchio per-call µs (pin_ref, float64, Python loop) / our fwd µs per sample; >1 = we are faster",
            "vs_pin_parallel_2t": "pinocchio *InParallel 2 threads µs per sample at the largest batch / our fwd µs per sample",
            "vs_pin_parallel_1t": "the same with 1 Pinocchio thread",
            "compile_fwd_s, compile_fwd_bwd_s": "first-call time of the compiled closure (cold inductor cache)",
            "noise_median_over_min": "largest median/min over the repeats of the row's timings; >1.5 (flagged !) = "
                                     "disturbed by other load (see machine.loadavg_*)",
            "contended": "fewer than half the timed blocks ran with < max_foreign cores of other processes' load "
                         "(flagged C; the timings then use all blocks and are unreliable, rerun on a quiet machine)",
        },
        "robots": {name: {"dof": robots_fp64[name].dof, "source": "fnn_torch built-in" if name == "puma560" else
                          f"random revolute chain, seed {args.seed}"} for name in paths},
        "chain7_urdf": chain_text if "chain7" in paths else None,
        "pinocchio": pin_res,
        "rows": rows,
        "compile_skipped": skipped,
        "profile_inverse_dynamics": prof,
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1, default=str))

    print(f"\nµs per sample: {args.clock} time, {args.stat} of {repeats} blocks; thr = torch threads; "
          f"pin/ours, pin∥2/ours > 1 = we are faster; noise = wall median/min (! > 1.5; C = contended: other "
          f"processes used > {timer.max_foreign} cores during most blocks)")
    print(table(rows))
    if skipped:
        print(f"\ncompiled configurations skipped (compile budget {budget:.0f} s spent): {len(skipped)}")
    for p in prof:
        print(f"\neager inverse_dynamics profile, {p['robot']} B={p['batch']} {p['dtype']} threads {p['threads']}: "
              f"{p['aten_ops_per_call']:.0f} aten ops "
              f"per call, {p['self_cpu_us_per_call']:.0f} µs self CPU per call")
        for e in p["top_ops"][:10]:
            print(f"  {e['op']:40s} {e['calls_per_call']:6.0f}×  {e['self_cpu_us_per_call']:8.0f} µs  {e['self_cpu_pct']:5.1f}%")
    print()
    for line in summary(rows, pin_res, max(args.batches)):
        print(line)
    print(f"\nwrote {out_path}  ({info['wall_s']['total']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
