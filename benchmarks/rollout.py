#!/usr/bin/env python
"""Rollout benchmark: the paper's case through ``fnn_torch.rollout.simulate``, eager and compiled, against MuJoCo.

Case: ``two_link``, torque plant (``make_plant(robot, "torque")``, default viscous + smoothed
Coulomb friction), computed-torque PID on the exact model (``ComputedTorque(robot, kp=100,
ki=10)``, k_v = 2 √k_p), 1° / 1 rad/s sine, 1 ms step (``semi_implicit``, also ``rk4``), 2 ms
control, 10 s horizon, one torch thread (``--threads``), float64. Every torch number is a call
of ``simulate``; the loss is ``mean((q_ref - q)²)`` and fwd+bwd differentiates it w.r.t. ``kp``.

Each job runs in a fresh subprocess; every JSON record keeps its horizon, wall and CPU time and
the load average (wall >> CPU time means other jobs shared the machine).

1. **eager** ``simulate(compile=False)``: forward (no_grad) and fwd+bwd at B = 1, 64, 1024, both
   integrators (float32 while the budget lasts). Short horizons, after a 5-step warm-up,
   extrapolated *linearly* to 10 s (the eager per-step cost does not depend on t).
2. **compiled** ``simulate(compile=True, chunk=K)``. *Cold*: a subprocess with a fresh, empty
   ``TORCHINDUCTOR_CACHE_DIR``; its first forward call (3K steps) is the compile time, then
   the real 10 s (best of 3); the same for fwd+bwd (whose first call compiles the grad graphs).
   *Warm start*: a second subprocess on the same cache: seconds from process start, and from the
   first call, to the first result (dynamo re-traces; inductor's kernels come from the cache; the
   worker records inductor's and AOTAutograd's cache hit / miss counters). CPU time is the
   worker's own: inductor compiles in helper processes, so a cold call's wall >> CPU time.
   K = 2, 4, 8 at B = 1, C++ wrapper off at K = 4, B = 1024 at K = 4.
3. **MuJoCo**: the same closed loop as numpy computed-torque PID in a Python loop over B
   ``MjData`` (an MJCF built from the URDF; RK4 or Euler, which is semi-implicit; friction
   through ``qfrc_applied``), single thread; a cross-check against ``simulate`` at B = 1; and
   ``mujoco.rollout`` open loop (zero torque) for raw stepping throughput. "vs MuJoCo" divides
   env-steps/s (B x integration steps / wall s) by the loop's at B = 1, same integrator.
4. **memory** of a 10 s B = 1024 fwd+bwd (semi-implicit, eager) with
   ``memory_budget = 2 GiB`` against without. The segment ``simulate`` picks for the 10 s horizon
   is read from its own ``choose_checkpoint_every`` call; the run then measures two such
   segments. Peak = VmHWM after a ``clear_refs`` reset minus the VmRSS baseline (after gc +
   ``malloc_trim``), i.e. the resident memory the run added. The 10 s estimate splits it into
   what is held after the forward (records, graph or checkpoint boundaries: linear in T, scaled
   to 10 s) and the backward's transient on top (one segment's recompute: not scaled).

Jobs run in priority order and are skipped when their estimated cost would overrun ``--budget``.

Usage::

    python benchmarks/rollout.py            # default (~15 min on 2 cores)
    python benchmarks/rollout.py --quick    # smoke run (~2 min)
    python benchmarks/rollout.py --table    # print the Markdown tables of the last JSON
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import hashlib
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "rollout.json"

# The paper's case
ROBOT = "two_link"
DT = 1e-3  # s, integration step
TC = 2e-3  # s, control period
SUBSTEPS = round(TC / DT)
HORIZON = 10.0  # s
KP = (100.0, 100.0)
KI = (10.0, 10.0)
AMPLITUDE = math.radians(1.0)  # rad
OMEGA = 1.0  # rad/s
MEMORY_BUDGET = 2 * 2**30  # bytes
MUJOCO_INTEGRATOR = {"rk4": "RK4", "semi_implicit": "Euler"}

TARGETS = {
    "B=1 10 s forward, compiled warm <= 0.25 s": 0.25,
    "B=1 10 s forward, eager <= 1 s": 1.0,
    "cold compile <= 60 s": 60.0,
    "warm start <= 5 s": 5.0,
    "B=1024 env-steps/s >= 10x MuJoCo loop": 10.0,
    "fwd+bwd <= 3x fwd": 3.0,
}

# Measured horizons (s) per batch: (fwd, fwd+bwd); about 1-3 s of wall time each.
EAGER_HORIZONS = {1: (2.0, 1.0), 64: (1.0, 0.5), 1024: (0.4, 0.2)}
QUICK_HORIZONS = {1: (0.2, 0.1), 64: (0.1, 0.05), 1024: (0.04, 0.02)}


# =============================================================================================
# Memory (Linux): tracemalloc does not see torch's allocator, so resident set size
# =============================================================================================
def _status_kb(field: str) -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return float(line.split()[1])
    return 0.0


def _trim():
    """Return freed memory to the OS, so that RSS ~ live memory."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


class PeakRSS:
    """Peak resident memory (kB) added by the ``with`` block: VmHWM after a clear_refs reset - baseline VmRSS."""

    def __enter__(self):
        _trim()
        self.baseline_kb = _status_kb("VmRSS")
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")  # reset the high-water mark to the current RSS
        return self

    def __exit__(self, *exc):
        self.peak_kb = max(0.0, _status_kb("VmHWM") - self.baseline_kb)
        return False


# =============================================================================================
# torch worker: timed simulate() calls
# =============================================================================================
def worker_torch(cfg):
    """The runs in ``cfg["runs"]`` of one (integrator, batch, dtype, compile setting), in order."""
    import torch

    torch.set_num_threads(cfg["threads"])
    import fnn_torch
    from fnn_torch import plant as plant_mod
    from fnn_torch import reference as reference_mod
    from fnn_torch import rollout
    from fnn_torch.controllers import ComputedTorque

    out = {"config": cfg, "import_s": time.time() - cfg["spawn_time"], "loadavg_start": os.getloadavg(),
           "fnn_torch_source_sha256_16": _source_digest(), "runs": []}
    dtype = getattr(torch, cfg["dtype"])
    B, integrator = cfg["batch"], cfg["integrator"]
    robot = fnn_torch.load_robot(ROBOT, dtype=dtype)
    plant = plant_mod.make_plant(robot, "torque")
    rollout.COMPILE_OPTIONS["cpp_wrapper_on_cpu"] = cfg["cpp_wrapper"]

    def reference(T):
        return reference_mod.sine(torch.arange(T, dtype=dtype) * TC, batch=B, dof=robot.dof, amplitude=AMPLITUDE, omega=OMEGA)

    def run_simulate(ref, grad, **kw):
        kp = torch.tensor(KP, dtype=dtype, requires_grad=grad)  # a fresh controller: k_v = 2 √k_p follows kp
        controller = ComputedTorque(robot, kp=kp, ki=list(KI), dt=TC)
        with torch.set_grad_enabled(grad):
            traj = rollout.simulate(plant, controller, ref, dt=DT, control_dt=TC, integrator=integrator,
                                    compile=cfg["compile"], chunk=cfg["chunk"], **kw)
            return traj.error.pow(2).mean(), kp

    def budget_segment():
        """The checkpoint_every that simulate(memory_budget=...) picks for the 10 s horizon, read from its own call."""
        class Chosen(Exception):
            pass

        def spy(*args):
            raise Chosen(choose(*args))  # the choice is made; the 10 s rollout itself is not needed

        choose, rollout.choose_checkpoint_every = rollout.choose_checkpoint_every, spy
        try:
            run_simulate(reference(round(HORIZON / TC)), True, memory_budget=MEMORY_BUDGET)
        except Chosen as chosen:
            return chosen.args[0]
        finally:
            rollout.choose_checkpoint_every = choose
        raise RuntimeError("simulate(memory_budget=...) did not choose a checkpoint segment")

    def timed(T, grad, memory, **kw):
        ref = reference(T)  # an input: allocated before the memory baseline, and not timed
        with PeakRSS() if memory else contextlib.nullcontext() as mem:
            t0, c0 = time.perf_counter(), time.process_time()
            loss, kp = run_simulate(ref, grad, **kw)
            t1, c1 = time.perf_counter(), time.process_time()
            if memory:
                _trim()
                held_kb = _status_kb("VmRSS") - mem.baseline_kb  # graph or checkpoints + records (untimed)
            t1b, c1b = time.perf_counter(), time.process_time()
            if grad:
                loss.backward()
            t2, c2 = time.perf_counter(), time.process_time()
        rec = {"wall_s": (t1 - t0) + (t2 - t1b), "cpu_s": (c1 - c0) + (c2 - c1b), "since_spawn_s": time.time() - cfg["spawn_time"],
               "loss": float(loss.detach())}
        if grad:
            rec.update(fwd_s=t1 - t0, bwd_s=t2 - t1b, grad_kp=kp.grad.tolist())
        if memory:
            rec.update(peak_mb=mem.peak_kb / 1024, held_after_fwd_mb=max(0.0, held_kb) / 1024)
        return rec

    # simulate falls back to eager with a RuntimeWarning when compilation fails: keep it, or eager passes for compiled
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for run in cfg["runs"]:
            grad = run["mode"] == "fwd+bwd"
            kw = {}
            if run.get("checkpoint") == "budget":
                kw["checkpoint_every"] = budget_segment()
            T = run["segments"] * kw["checkpoint_every"] if "segments" in run else max(1, round(run["horizon"] / TC))
            if run.get("warmup"):  # lazy init, allocator
                loss, _ = run_simulate(reference(run["warmup"]), grad, **kw)
                if grad:
                    loss.backward()
            recs = [timed(T, grad, run.get("memory", False), **kw) for _ in range(run.get("repeats", 1))]
            rec = min(recs, key=lambda r: r["wall_s"])
            scale = HORIZON / (T * TC)
            rec.update(label=run["label"], mode=run["mode"], horizon_s=T * TC, control_steps=T, wall_s_all=[r["wall_s"] for r in recs],
                       wall_s_per_10s=rec["wall_s"] * scale, extrapolation_factor_to_10s=scale,
                       env_steps_per_s=B * T * SUBSTEPS / rec["wall_s"], env_steps_per_cpu_s=B * T * SUBSTEPS / max(rec["cpu_s"], 1e-9),
                       ms_per_control_step=1e3 * rec["wall_s"] / T, **kw)
            if "peak_mb" in rec:
                rec["backward_transient_mb"] = max(0.0, rec["peak_mb"] - rec["held_after_fwd_mb"])
                rec["peak_mb_10s_estimate"] = rec["held_after_fwd_mb"] * scale + rec["backward_transient_mb"]
            out["runs"].append(rec)
    out["warnings"] = sorted({str(w.message)[:400] for w in caught})
    if cfg["compile"]:  # did the warm start hit the on-disk cache?
        from torch._dynamo.utils import counters

        out["cache_counters"] = {k: {n: c for n, c in counters[k].items() if "cache" in n} for k in ("inductor", "aot_autograd")}
    out["loadavg_end"] = os.getloadavg()
    return out


# =============================================================================================
# MuJoCo worker
# =============================================================================================
def _mjcf(integrator: str, inertial) -> str:
    (m1, c1, d1), (m2, c2, d2) = inertial
    fmt = lambda v: " ".join(f"{x:.17g}" for x in v)
    return f"""<mujoco model="two_link">
  <option timestep="{DT}" integrator="{integrator}" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="joint1" type="hinge" axis="1 0 0"/>
      <inertial pos="{fmt(c1)}" mass="{m1:.17g}" diaginertia="{fmt(d1)}"/>
      <body name="link2" pos="0 0.5 0">
        <joint name="joint2" type="hinge" axis="1 0 0"/>
        <inertial pos="{fmt(c2)}" mass="{m2:.17g}" diaginertia="{fmt(d2)}"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m1" joint="joint1" ctrllimited="true" ctrlrange="-30 30"/>
    <motor name="m2" joint="joint2" ctrllimited="true" ctrlrange="-30 30"/>
  </actuator>
</mujoco>"""


def _urdf_inertials():
    """(mass, com, diag inertia) per link from the URDF (both links are diagonal about their COM)."""
    import xml.etree.ElementTree as ET

    import fnn_torch

    root = ET.parse(Path(fnn_torch.__file__).parent / "robots" / f"{ROBOT}.urdf").getroot()
    out = []
    for name in ("link1", "link2"):
        inert = root.find(f"link[@name='{name}']").find("inertial")
        I = inert.find("inertia")
        out.append((float(inert.find("mass").get("value")), [float(x) for x in inert.find("origin").get("xyz").split()],
                    [float(I.get(k)) for k in ("ixx", "iyy", "izz")]))
    return out


def _friction_constants():
    import yaml

    import fnn_torch
    from fnn_torch.plant import Plant

    j = yaml.safe_load((Path(fnn_torch.__file__).parent / "robots" / f"{ROBOT}.yaml").read_text())["joints"]["joint1"]
    return float(j["viscous"]), float(j["coulomb"]), float(Plant.__dataclass_fields__["friction_eps"].default)


def _mj_closed_loop(mujoco, np, m, B, T, ref, friction, record=False):
    """Computed-torque PID in numpy, Python loop over B independent MjData, ZOH, friction per 1 ms step."""
    q_r, qd_r, qdd_r = ref
    kp, ki = np.array(KP), np.array(KI)
    kv = 2.0 * np.sqrt(kp)
    fv, fc, eps = friction
    euler = m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    M = np.zeros((m.nv, m.nv))
    try:  # MuJoCo >= 3.3: mj_fullM(m, d, dst); before: mj_fullM(m, dst, d.qM)
        d0 = mujoco.MjData(m)
        mujoco.mj_forward(m, d0)
        mujoco.mj_fullM(m, d0, M)
        full = lambda d: mujoco.mj_fullM(m, d, M)
    except TypeError:
        full = lambda d: mujoco.mj_fullM(m, M, d.qM)
    datas = [mujoco.MjData(m) for _ in range(B)]
    trace = np.zeros((T, m.nq)) if record else None
    t0, c0 = time.perf_counter(), time.process_time()
    for b, d in enumerate(datas):
        d.qpos[:], d.qvel[:] = q_r[0], qd_r[0]
        integral = np.zeros(m.nv)
        qpos, qvel, ctrl, qfrc_applied, bias = d.qpos, d.qvel, d.ctrl, d.qfrc_applied, d.qfrc_bias
        for k in range(T):
            if record and b == 0:
                trace[k] = qpos
            (mujoco.mj_step1 if euler else mujoco.mj_forward)(m, d)  # M, bias at the control instant
            e = q_r[k] - qpos
            f = qdd_r[k] + kv * (qd_r[k] - qvel) + kp * e + ki * integral  # eq. 3
            full(d)
            ctrl[:] = M @ f + bias
            integral += e * TC
            for s in range(SUBSTEPS):
                qfrc_applied[:] = -(fv * qvel + fc * np.tanh(qvel / eps))
                (mujoco.mj_step2 if euler and s == 0 else mujoco.mj_step)(m, d)
    return time.perf_counter() - t0, time.process_time() - c0, trace


def worker_mujoco(cfg):
    import mujoco
    import numpy as np

    inertial, friction = _urdf_inertials(), _friction_constants()
    out = {"config": cfg, "mujoco_version": mujoco.__version__, "loadavg_start": os.getloadavg(),
           "loop": [], "rollout": [], "cross_check": []}

    def sine(T):
        t = np.arange(T) * TC
        s, c = np.outer(np.sin(OMEGA * t), np.ones(2)), np.outer(np.cos(OMEGA * t), np.ones(2))
        return s * AMPLITUDE, c * AMPLITUDE * OMEGA, -s * AMPLITUDE * OMEGA**2

    models = {i: mujoco.MjModel.from_xml_string(_mjcf(MUJOCO_INTEGRATOR[i], inertial)) for i in cfg["integrators"]}
    for integ, m in models.items():
        _mj_closed_loop(mujoco, np, m, 1, 50, sine(50), friction)  # warm-up
        for B, horizon in cfg["horizons"]:
            T = round(horizon / TC)
            wall, cpu, _ = _mj_closed_loop(mujoco, np, m, B, T, sine(T), friction)
            out["loop"].append({"integrator": integ, "mujoco_integrator": MUJOCO_INTEGRATOR[integ], "batch": B,
                                "horizon_s": T * TC, "wall_s": wall, "cpu_s": cpu, "wall_s_per_10s": wall * HORIZON / (T * TC),
                                "env_steps_per_s": B * T * SUBSTEPS / wall, "env_steps_per_cpu_s": B * T * SUBSTEPS / cpu})
        # raw stepping throughput, open loop: not the closed loop above
        from mujoco import rollout as mj_rollout

        B, nstep = cfg["rollout_batch"], round(cfg["rollout_horizon"] / DT)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state0 = np.zeros(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, mujoco.MjData(m), state0, spec)
        init, control = np.tile(state0, (B, 1)), np.zeros((B, nstep, m.nu))
        for nthread in sorted({0, os.cpu_count() or 1}):
            with mj_rollout.Rollout(nthread=nthread) as pool:
                datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
                pool.rollout(m, datas, init[:8], control[:8, :10])  # warm-up
                t0 = time.perf_counter()
                pool.rollout(m, datas, init, control)
                wall = time.perf_counter() - t0
            out["rollout"].append({"integrator": integ, "mujoco_integrator": MUJOCO_INTEGRATOR[integ], "batch": B,
                                   "threads": max(1, nthread), "open_loop": True, "horizon_s": nstep * DT, "wall_s": wall,
                                   "wall_s_per_10s": wall * HORIZON / (nstep * DT), "env_steps_per_s": B * nstep / wall})

    # the two simulate the same system: max |q_mujoco - q_torch| at B = 1
    import torch

    torch.set_num_threads(1)
    import fnn_torch
    from fnn_torch import plant as plant_mod
    from fnn_torch import reference as reference_mod
    from fnn_torch.controllers import ComputedTorque
    from fnn_torch.rollout import simulate

    T = round(cfg["cross_check_horizon"] / TC)
    robot = fnn_torch.load_robot(ROBOT, dtype=torch.float64)
    plant = plant_mod.make_plant(robot, "torque")
    ref = reference_mod.sine(torch.arange(T, dtype=torch.float64) * TC, batch=1, dof=2, amplitude=AMPLITUDE, omega=OMEGA)
    for integ, m in models.items():
        _, _, trace = _mj_closed_loop(mujoco, np, m, 1, T, sine(T), friction, record=True)
        with torch.no_grad():
            traj = simulate(plant, ComputedTorque(robot, kp=list(KP), ki=list(KI), dt=TC), ref, dt=DT, control_dt=TC, integrator=integ)
        out["cross_check"].append({"integrator": integ, "mujoco_integrator": MUJOCO_INTEGRATOR[integ], "horizon_s": T * TC,
                                   "max_abs_dq_rad": float(np.abs(traj.q[:, 0].numpy() - trace).max()),
                                   "max_abs_tracking_error_rad": float(traj.error.abs().max())})
    out["loadavg_end"] = os.getloadavg()
    return out


WORKERS = {"torch": worker_torch, "mujoco": worker_mujoco}


# =============================================================================================
# Orchestration
# =============================================================================================
def _spawn(kind, cfg, threads, timeout, extra_env=None):
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), PYTHONUNBUFFERED="1", **(extra_env or {}))
    cfg = dict(cfg, spawn_time=time.time())
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, json.dumps(cfg)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"config": cfg, "error": f"timed out after {timeout} s", "elapsed_s": time.perf_counter() - t0}
    elapsed = time.perf_counter() - t0
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("@@RESULT "):
            return dict(json.loads(line[len("@@RESULT "):]), elapsed_s=elapsed)
    return {"config": cfg, "error": f"worker exited {proc.returncode}", "stderr": proc.stderr[-3000:], "elapsed_s": elapsed}


def _source_digest():
    h = hashlib.sha256()
    for p in sorted((ROOT / "fnn_torch").rglob("*")):
        if p.is_file() and p.suffix in (".py", ".urdf", ".yaml"):
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()[:16]


def _cpu_name():
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as fh:
        for line in fh:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run (~2 min): short horizons, forward-only compile at K=4")
    ap.add_argument("--table", action="store_true", help="print the Markdown tables of --out and exit")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT.relative_to(ROOT)})")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, like the MuJoCo loop)")
    ap.add_argument("--budget", type=float, default=None, help="seconds; jobs that would overrun are skipped (default 840, quick 200)")
    ap.add_argument("--worker", nargs=2, metavar=("KIND", "CONFIG"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print("@@RESULT " + json.dumps(WORKERS[args.worker[0]](json.loads(args.worker[1]))))
        return 0
    out_path = Path(args.out)
    if args.table:
        print(markdown(json.loads(out_path.read_text())))
        return 0

    import mujoco
    import torch

    from fnn_torch.rollout import COMPILE_OPTIONS

    t_start = time.perf_counter()
    elapsed = lambda: time.perf_counter() - t_start
    quick = args.quick
    budget = args.budget or (200.0 if quick else 840.0)
    default_k = int(COMPILE_OPTIONS["chunk"])
    out = {
        "meta": {
            "benchmark": "benchmarks/rollout.py", "argv": sys.argv[1:], "quick": quick, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "case": {"robot": ROBOT, "plant": "make_plant(robot, 'torque'), default friction",
                     "controller": f"ComputedTorque(exact model, kp={list(KP)}, ki={list(KI)}, kv=2 sqrt(kp))",
                     "reference": "sine(1 deg, 1 rad/s)", "dt_s": DT, "control_dt_s": TC, "horizon_s": HORIZON,
                     "loss": "mean((q_ref - q)^2); fwd+bwd: backward w.r.t. kp", "memory_budget_bytes": MEMORY_BUDGET},
            "method": {
                "eager": "simulate(compile=False), one subprocess per (integrator, B, dtype), 5-step warm-up, short horizon "
                         "(horizon_s) extrapolated linearly: wall_s_per_10s = wall_s * 10 / horizon_s",
                "compiled": "simulate(compile=True, chunk=K). cold: fresh empty TORCHINDUCTOR_CACHE_DIR, 'first call' (3K steps) = "
                            "compile; 'warm' = the real 10 s, best of 3 (B=1024: 1 s). warm start: a second subprocess on the "
                            "same cache, since_spawn_s = process start to first result",
                "mujoco": "numpy computed-torque PID in a Python loop over B MjData, single thread; ratios against its B=1 "
                          "env-steps/s with the matching integrator (rk4-RK4, semi_implicit-Euler)",
                "memory": "peak RSS added (VmHWM after clear_refs - VmRSS baseline); peak_mb_10s_estimate = held after the "
                          "forward * 10 s / horizon + backward transient; checkpoint_every = simulate's own choice for 10 s",
                "threads": args.threads, "compile_options": dict(COMPILE_OPTIONS),
            },
            "env": {"python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "processor": _cpu_name(), "torch": torch.__version__, "mujoco": mujoco.__version__,
                    "fnn_torch_source_sha256_16": _source_digest(), "loadavg_start": os.getloadavg()},
            "targets": TARGETS, "budget_s": budget, "skipped": [],
        },
        "mujoco": None, "eager": [], "compiled": [], "memory": None,
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)

    def save():
        out["meta"]["elapsed_s"] = elapsed()
        out["meta"]["env"]["loadavg_end"] = os.getloadavg()
        out_path.write_text(json.dumps(out, indent=1))

    def affordable(name, estimate):
        if elapsed() + estimate <= budget:
            return True
        out["meta"]["skipped"].append(f"{name}: estimated {estimate:.0f} s would overrun the {budget:.0f} s budget at {elapsed():.0f} s")
        print("[skip]", out["meta"]["skipped"][-1], flush=True)
        return False

    def torch_cfg(integrator, B, dtype, runs, compiled=False, chunk=None, cpp_wrapper=True):
        return {"integrator": integrator, "batch": B, "dtype": dtype, "threads": args.threads, "compile": compiled,
                "chunk": chunk, "cpp_wrapper": cpp_wrapper, "runs": runs}

    def report(res):
        if "error" in res:
            print("  FAILED:", res["error"], res.get("stderr", "")[-1500:], flush=True)
            return
        for r in res["runs"]:
            line = f"  {r['label']:10s} {r['mode']:7s} {r['horizon_s']:6.3g} s: {r['wall_s']:8.3f} s wall ({r['cpu_s']:.3f} cpu)"
            if r["label"] == "first call":
                line += f", first result {r['since_spawn_s']:.1f} s after process start"
            else:
                line += f" -> {r['wall_s_per_10s']:8.3f} s per 10 s, {r['env_steps_per_s']:11,.0f} env-steps/s"
            if "peak_mb" in r:
                line += f", peak {r['peak_mb']:.0f} MB (10 s est. {r['peak_mb_10s_estimate']:.0f} MB)"
            print(line, flush=True)
        for w in res.get("warnings", []):
            print("  warning:", w, flush=True)
        if "cache_counters" in res:
            print("  cache:", res["cache_counters"], flush=True)

    # --- jobs, in priority order ------------------------------------------------------------
    def mujoco_job():
        cfg = {"integrators": ["semi_implicit", "rk4"], "rollout_batch": 1024, "rollout_horizon": 0.2 if quick else 1.0,
               "horizons": [(1, 2.0), (1024, 0.04)] if quick else [(1, HORIZON), (64, 0.5), (1024, 0.2)],
               "cross_check_horizon": 0.2 if quick else 0.5}
        print(f"[mujoco] closed-loop Python loop {cfg['horizons']}, mujoco.rollout open loop, cross-check ...", flush=True)
        out["mujoco"] = res = _spawn("mujoco", cfg, 1, 900)
        if "error" in res:
            print("  FAILED:", res["error"], res.get("stderr", "")[-1500:])
            return
        for r in res["loop"] + res["rollout"]:
            kind = "rollout OPEN LOOP" if "open_loop" in r else "loop"
            print(f"  {kind} {r['mujoco_integrator']} B={r['batch']}: {r['env_steps_per_s']:,.0f} env-steps/s")
        for r in res["cross_check"]:
            print(f"  cross-check {r['integrator']} vs {r['mujoco_integrator']}: max|dq| = {r['max_abs_dq_rad']:.2e} rad")

    def eager_job(integrator, B, dtype="float64"):
        h_fwd, h_bwd = (QUICK_HORIZONS if quick else EAGER_HORIZONS)[B]
        runs = [{"label": "eager", "mode": "fwd", "horizon": h_fwd, "warmup": 5},
                {"label": "eager", "mode": "fwd+bwd", "horizon": h_bwd, "warmup": 5}]
        print(f"[eager] {integrator} B={B} {dtype} ...", flush=True)
        res = _spawn("torch", torch_cfg(integrator, B, dtype, runs), args.threads, 900)
        out["eager"].append(res)
        report(res)

    def compiled_job(K, B=1, modes=("fwd", "fwd+bwd"), cpp_wrapper=True, integrator="semi_implicit", warm_start=True):
        horizon, repeats = (HORIZON, 3) if B == 1 else (0.2 if quick else 1.0, 1)
        runs = [r for m in modes for r in ({"label": "first call", "mode": m, "horizon": 3 * K * TC},
                                           {"label": "warm", "mode": m, "horizon": horizon, "repeats": repeats})]
        job = {"chunk": K, "batch": B, "integrator": integrator, "cpp_wrapper": cpp_wrapper, "modes": list(modes)}
        with tempfile.TemporaryDirectory(prefix="fnn_inductor_cold_") as cache:
            env = {"TORCHINDUCTOR_CACHE_DIR": cache}
            print(f"[compiled] cold: {job} ...", flush=True)
            job["cold"] = _spawn("torch", torch_cfg(integrator, B, "float64", runs, True, K, cpp_wrapper), args.threads, 900, env)
            report(job["cold"])
            if warm_start and "error" not in job["cold"]:
                print("[compiled] warm start, same cache ...", flush=True)
                firsts = [r for r in runs if r["label"] == "first call"]
                job["warm_start"] = _spawn("torch", torch_cfg(integrator, B, "float64", firsts, True, K, cpp_wrapper),
                                           args.threads, 600, env)
                report(job["warm_start"])
        out["compiled"].append(job)
        return job["cold"].get("elapsed_s", 0.0) + job.get("warm_start", {}).get("elapsed_s", 0.0)

    def memory_job():
        runs = [{"label": "budget", "mode": "fwd+bwd", "checkpoint": "budget", "segments": 1 if quick else 2, "memory": True, "warmup": 5},
                {"label": "no budget", "mode": "fwd+bwd", "horizon": 0.1 if quick else 0.4, "memory": True, "warmup": 5}]
        print(f"[memory] B=1024 semi_implicit fwd+bwd, memory_budget={MEMORY_BUDGET / 2**30:.0f} GiB vs none ...", flush=True)
        out["memory"] = res = _spawn("torch", torch_cfg("semi_implicit", 1024, "float64", runs), args.threads, 900)
        report(res)

    mujoco_job()
    save()
    for integrator in ("semi_implicit", "rk4"):
        for B in (1, 64, 1024):
            eager_job(integrator, B)
            save()
    # the default K, both modes, cold and warm start; then what the budget allows
    cost_k = compiled_job(default_k, modes=("fwd",) if quick else ("fwd", "fwd+bwd"))
    save()
    memory_job()
    save()
    per_k = cost_k / (2.2 * default_k)  # s of cold forward compile per control step of a chunk (fwd+bwd: ~1.2x more)
    f32_cost = {("semi_implicit", 1): 15, ("rk4", 1): 20, ("semi_implicit", 1024): 30, ("rk4", 1024): 60}  # s, measured
    optional = [] if quick else [
        ("compiled B=1024 fwd", 1.2 * per_k * default_k + 30, lambda: compiled_job(default_k, B=1024, modes=("fwd",), warm_start=False)),
        *[(f"compiled K={k} fwd", 1.3 * per_k * k + 15, lambda k=k: compiled_job(k, modes=("fwd",))) for k in (2, 8)],
        ("compiled K=4 fwd, no cpp_wrapper", per_k * default_k + 15, lambda: compiled_job(default_k, modes=("fwd",), cpp_wrapper=False)),
        *[(f"compiled K={k} fwd+bwd", 1.3 * per_k * k + 15, lambda k=k: compiled_job(k, modes=("fwd+bwd",))) for k in (2, 8)],
        ("compiled rk4 fwd", 1.5 * per_k * default_k, lambda: compiled_job(default_k, modes=("fwd",), integrator="rk4", warm_start=False)),
        *[(f"eager float32 {i} B={B}", cost, lambda i=i, B=B: eager_job(i, B, "float32")) for (i, B), cost in f32_cost.items()],
    ]
    for name, estimate, job in optional:
        if affordable(name, estimate):
            job()
            save()

    out["targets_check"] = check_targets(out)
    out["meta"]["env"]["fnn_torch_source_sha256_16_end"] = _source_digest()  # differs if fnn_torch changed during the run
    save()
    print("\n" + markdown(out))
    print(f"\nwrote {out_path} ({elapsed():.0f} s; load average {_load(out['meta']['env']['loadavg_start'])} -> "
          f"{_load(out['meta']['env']['loadavg_end'])})")
    return 0


# =============================================================================================
# Summary: targets and Markdown tables
# =============================================================================================
def _runs(res, label=None, mode=None):
    return [r for r in (res or {}).get("runs", []) if (label is None or r["label"] == label) and (mode is None or r["mode"] == mode)]


def _one(res, label, mode):
    runs = _runs(res, label, mode)
    return runs[0] if runs else None


def _mujoco_rate(out, integrator):
    for r in (out.get("mujoco") or {}).get("loop", []):
        if r["integrator"] == integrator and r["batch"] == 1:
            return r["env_steps_per_s"]
    return None


def _compiled(out, K, B=1, cpp_wrapper=True, integrator="semi_implicit", mode="fwd"):
    """(cold, warm start) records of a compiled job whose cold run measured ``mode``."""
    for job in out.get("compiled", []):
        if (job["chunk"], job["batch"], job["cpp_wrapper"], job["integrator"]) == (K, B, cpp_wrapper, integrator) and mode in job["modes"]:
            return job["cold"], job.get("warm_start")
    return None, None


def check_targets(out):
    K = out["meta"]["method"]["compile_options"]["chunk"]
    checks = {}

    def verdict(name, value, ok, detail):
        checks[name] = {"verdict": "PASS" if ok else "FAIL", "value": value, "detail": detail}

    cold, warm = _compiled(out, K)
    fwd = _one(cold, "warm", "fwd")
    if fwd:
        best_k, best = min(((job["chunk"], r) for job in out["compiled"] if job["batch"] == 1 and job["integrator"] == "semi_implicit"
                            for r in _runs(job["cold"], "warm", "fwd")), key=lambda x: x[1]["wall_s_per_10s"])
        verdict("B=1 10 s forward, compiled warm <= 0.25 s", fwd["wall_s_per_10s"], fwd["wall_s_per_10s"] <= 0.25,
                f"K={K}: {fwd['wall_s_per_10s']:.3f} s; best K={best_k}: {best['wall_s_per_10s']:.3f} s")
    eager_b1 = [(r, res["config"]) for res in out["eager"] if res.get("config", {}).get("batch") == 1 for r in _runs(res, "eager", "fwd")]
    if eager_b1:
        r, c = min(eager_b1, key=lambda x: x[0]["wall_s_per_10s"])
        verdict("B=1 10 s forward, eager <= 1 s", r["wall_s_per_10s"], r["wall_s_per_10s"] <= 1.0,
                f"best {r['wall_s_per_10s']:.2f} s ({c['integrator']} {c['dtype']})")
    first = _one(cold, "first call", "fwd")
    if first:
        grad = _one(cold, "first call", "fwd+bwd")
        verdict("cold compile <= 60 s", first["wall_s"], first["wall_s"] <= 60.0, f"K={K} forward {first['wall_s']:.1f} s"
                + (f"; fwd+bwd graphs {grad['wall_s']:.1f} s more" if grad else ""))
    wfirst = _one(warm, "first call", "fwd")
    if wfirst:
        verdict("warm start <= 5 s", wfirst["since_spawn_s"], wfirst["since_spawn_s"] <= 5.0,
                f"K={K}: process start to first forward result {wfirst['since_spawn_s']:.1f} s (first call {wfirst['wall_s']:.1f} s)")
    parts, oks = [], []
    for integ in ("semi_implicit", "rk4"):
        rate = _mujoco_rate(out, integ)
        cands = [r for res in out["eager"] if res.get("config", {}).get("batch") == 1024 and res["config"]["integrator"] == integ
                 and res["config"]["dtype"] == "float64" for r in _runs(res, "eager", "fwd")]
        ccold, _ = _compiled(out, K, B=1024, integrator=integ)
        cands += _runs(ccold, "warm", "fwd")
        if rate and cands:
            best = max(cands, key=lambda r: r["env_steps_per_s"])
            oks.append(best["env_steps_per_s"] / rate >= 10.0)
            parts.append(f"{integ}: {best['env_steps_per_s'] / rate:.1f}x ({'eager' if best['label'] == 'eager' else f'compiled K={K}'})")
    if parts:
        verdict("B=1024 env-steps/s >= 10x MuJoCo loop", None, all(oks), "; ".join(parts))
    ratios = []
    for res in out["eager"]:
        f, b = _one(res, "eager", "fwd"), _one(res, "eager", "fwd+bwd")
        if f and b:
            c = res["config"]
            ratios.append((b["wall_s_per_10s"] / f["wall_s_per_10s"], f"eager {c['integrator']} B={c['batch']} {c['dtype']}"))
    b = _one(cold, "warm", "fwd+bwd")
    if fwd and b:
        ratios.append((b["wall_s_per_10s"] / fwd["wall_s_per_10s"], f"compiled K={K} B=1"))
    if ratios:
        n_ok = sum(x <= 3.0 for x, _ in ratios)
        checks["fwd+bwd <= 3x fwd"] = {"verdict": "PASS" if n_ok == len(ratios) else ("PARTIAL" if n_ok else "FAIL"),
                                       "value": max(x for x, _ in ratios),
                                       "detail": f"{n_ok}/{len(ratios)} configurations; " + ", ".join(f"{n} {x:.2f}" for x, n in ratios)}
    return checks


def _f(x, spec=".3g"):
    return "" if x is None else format(x, spec)


def _load(avg):
    return "/".join(f"{x:.2f}" for x in avg or ())


def _md(head, rows):
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "|".join("---" if i == 0 else "---:" for i in range(len(head))) + "|"]
                     + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def markdown(out):
    """The README tables: speed, compile, memory, targets."""
    meta = out["meta"]
    K = meta["method"]["compile_options"]["chunk"]
    text = [f"Two-link paper case, 10 s horizon, {meta['method']['threads']} torch thread(s), float64 unless noted; "
            f"load average (1/5/15 min) {_load(meta['env']['loadavg_start'])} -> {_load(meta['env'].get('loadavg_end'))} "
            f"on {meta['env']['cpu_count']} cores"
            + (" (--quick)" if meta.get("quick") else "") + ".", ""]
    head = ["path", "integrator", "B", "measured s", "fwd s / 10 s", "fwd+bwd s / 10 s", "fwd+bwd / fwd", "env-steps/s (fwd)", "vs MuJoCo loop"]
    rows = []
    for r in (out.get("mujoco") or {}).get("loop", []) + (out.get("mujoco") or {}).get("rollout", []):
        rate = _mujoco_rate(out, r["integrator"])
        name = f"mujoco.rollout OPEN LOOP, {r['threads']} thr" if r.get("open_loop") else "MuJoCo Python loop"
        rows.append([name, r["mujoco_integrator"], r["batch"], _f(r["horizon_s"], "g"), _f(r["wall_s_per_10s"]), "", "",
                     _f(r["env_steps_per_s"], ",.0f"), _f(r["env_steps_per_s"] / rate, ".2f")])

    def torch_row(name, res, integ, B, f, b):
        if any("torch.compile failed" in w for w in res.get("warnings", [])):
            name += " (compile FAILED: ran eager)"
        rate = _mujoco_rate(out, integ)
        horizon = "/".join(_f(r["horizon_s"], "g") for r in (f, b) if r)
        rows.append([name, integ, B, horizon, _f(f and f["wall_s_per_10s"]), _f(b and b["wall_s_per_10s"]),
                     _f(b["wall_s_per_10s"] / f["wall_s_per_10s"], ".2f") if f and b else "",
                     _f(f and f["env_steps_per_s"], ",.0f"), _f(f["env_steps_per_s"] / rate, ".2f") if f and rate else ""])

    for res in out.get("eager", []):
        c = res["config"]
        name = "eager" + ("" if c["dtype"] == "float64" else " float32")
        if "error" in res:
            rows.append([f"{name} FAILED: {res['error']}", c["integrator"], c["batch"]] + [""] * 6)
            continue
        torch_row(name, res, c["integrator"], c["batch"], _one(res, "eager", "fwd"), _one(res, "eager", "fwd+bwd"))
    for job in out.get("compiled", []):
        if job["chunk"] == K and job["cpp_wrapper"]:
            torch_row(f"compiled K={job['chunk']}", job["cold"], job["integrator"], job["batch"], _one(job["cold"], "warm", "fwd"),
                      _one(job["cold"], "warm", "fwd+bwd"))
    text += [_md(head, rows), ""]

    head = ["K", "C++ wrapper", "mode", "cold compile s", "warm start s (process / first call)", "warm s / 10 s", "ms / control step"]
    rows = []
    for job in out.get("compiled", []):
        if job["batch"] != 1 or job["integrator"] != "semi_implicit":
            continue
        for mode in job["modes"]:
            label = mode + (" (after fwd)" if mode != job["modes"][0] else "")
            first, warm = _one(job["cold"], "first call", mode), _one(job["cold"], "warm", mode)
            ws = _one(job.get("warm_start"), "first call", mode)
            if "error" in job["cold"] or not first:
                rows.append([job["chunk"], "on" if job["cpp_wrapper"] else "off", label, f"FAILED: {job['cold'].get('error')}", "", "", ""])
                continue
            if any("torch.compile failed" in w for w in job["cold"].get("warnings", [])):
                label += " (compile FAILED: ran eager)"
            rows.append([job["chunk"], "on" if job["cpp_wrapper"] else "off", label, _f(first["wall_s"], ".1f"),
                         f"{ws['since_spawn_s']:.1f} / {ws['wall_s']:.1f}" if ws else "", _f(warm and warm["wall_s_per_10s"]),
                         _f(warm and warm["ms_per_control_step"])])
    rows.sort(key=lambda r: (r[2], r[0], r[1]))
    caption = ("Compiled, B = 1, semi-implicit (cold: fresh TORCHINDUCTOR_CACHE_DIR, its first call; warm start: a second "
               "process on the same cache; 'after fwd': that process compiled or loaded the forward first):")
    text += [caption, "", _md(head, rows), ""]

    mem = out.get("memory")
    if mem and "error" not in mem:
        head = ["B = 1024 fwd+bwd, semi-implicit, eager", "checkpoint_every", "measured s", "peak MB", "held after fwd MB",
                "bwd transient MB", "peak GiB at 10 s (est.)", "fwd+bwd s / 10 s"]
        rows = [[f"memory_budget = {MEMORY_BUDGET / 2**30:.0f} GiB" if r["label"] == "budget" else "no budget",
                 r.get("checkpoint_every") or "none", _f(r["horizon_s"], "g"), _f(r["peak_mb"], ".0f"), _f(r["held_after_fwd_mb"], ".0f"),
                 _f(r["backward_transient_mb"], ".0f"), _f(r["peak_mb_10s_estimate"] / 1024, ".2f"), _f(r["wall_s_per_10s"])]
                for r in mem["runs"]]
        text += [_md(head, rows), ""]
    checks = out.get("targets_check") or check_targets(out)
    text += [f"- **{name}**: {c['verdict']} ({c['detail']})" for name, c in checks.items()]
    text += [f"- skipped: {s}" for s in meta.get("skipped", [])]
    return "\n".join(text)


if __name__ == "__main__":
    sys.exit(main())
