#!/usr/bin/env python
"""Rollout benchmark: the paper's case on ``fnn_torch`` against MuJoCo.

Case: ``two_link`` (``fnn_torch.load_robot``), torque-mode plant (``plant.make_plant(robot,
"torque")``, default viscous + smoothed-Coulomb friction), computed-torque PID on the exact
nominal model (``ComputedTorque(robot, kp=[100, 100], ki=KI)``, k_v = 2 sqrt(k_p)), sine
reference (``reference.sine``: 1 deg amplitude, 1 rad/s), 1 ms integration step, 2 ms control
period, integrators ``rk4`` and ``semi_implicit``, batch 1 / 64 / 1024, float64 and float32.

Measured per configuration (one fresh subprocess per (integrator, batch, dtype)):

* ``fwd``: ``simulate`` under ``torch.no_grad()``.
* ``fwd+bwd``: ``simulate`` with grad, ``loss = mean((q_ref - q)^2)``, ``loss.backward()``
  w.r.t. the controller's ``kp`` tensor (``requires_grad=True``; a fresh controller per run,
  because k_v = 2 sqrt(k_p) is built in its constructor).
* ``fwd+bwd ckpt``: the same with ``checkpoint_every=250`` (control steps).

Horizons. A 10 s eager rollout takes tens of seconds to minutes here, so by default each
measurement runs a short horizon (fwd 0.5 s, fwd+bwd 0.2 s, checkpointed exactly one 250-step
segment = 0.5 s; at batch >= 1024: 0.2 s, 0.1 s, 0.1 s; ``--horizon`` overrides) and the wall time
is extrapolated *linearly* to the 10 s paper horizon (the eager per-step cost does not depend on
t; a 10 s checkpointed run is 20 such segments).
Env-steps/s = batch x integration steps / wall time of the measured run (no extrapolation).
``--full`` runs the real 10 s horizon everywhere. Every JSON record says which horizon it ran.

Memory. ``tracemalloc`` does not see torch's allocations, so peak memory is the peak *resident
set size* of the worker process: before each measurement the worker runs a short warm-up,
``gc.collect()`` + ``malloc_trim(0)``, reads VmRSS (the baseline) and resets the kernel's
high-water mark (``echo 5 > /proc/self/clear_refs``); after it, VmHWM - baseline is the peak
extra memory of that measurement (fallback where clear_refs is unavailable:
``getrusage(RUSAGE_SELF).ru_maxrss`` - baseline, which can only over-read earlier peaks). Modes
run in increasing-memory order (fwd, ckpt, full bwd) in the same worker; the reference (an
input) is allocated before the baseline. The 10 s estimate splits the peak into what is *held*
after the forward (RSS - baseline read between forward and backward: the autograd graph, or the
checkpoint residue, plus the trajectory; O(T), scaled linearly to 10 s) and the backward's
transient on top of it (peak - held; one segment's recompute with checkpointing; not scaled). On
CUDA the same with ``torch.cuda.memory_allocated`` / ``max_memory_allocated``.

MuJoCo baseline (same process type, single thread): an equivalent MJCF (hinge joints about x,
links along y, the URDF's masses / COMs / inertias, ``timestep=0.001``, RK4 or Euler, contacts
off, motors clamped to +-30 N m like the plant's torque limit). The same computed-torque PID in
numpy in a Python loop: every 2 ms ``mj_forward`` (RK4) / ``mj_step1`` (Euler), M from
``mj_fullM``, bias from ``qfrc_bias``, ``tau = M f' + bias``; the plant friction
``-(F_v qd + F_c tanh(qd / eps))`` is applied through ``qfrc_applied`` before every 1 ms step
(held over the RK4 stages, which the torch plant re-evaluates per stage). Batch = a Python loop
over B independent ``MjData``. MuJoCo's Euler is semi-implicit, so it is compared with torch's
``semi_implicit``; a cross-check reports max |q_mujoco - q_torch| over 0.5 s at batch 1.
``mujoco.rollout`` (C++, open loop, zero torque, no friction term) gives raw stepping throughput
for B = 1024 on the calling thread and on ``os.cpu_count()`` threads: clearly *not* closed loop.

``torch.compile``: one control step (controller + ZOH + 2 integration steps, the same pieces
``simulate`` uses) is compiled (inductor, ``fullgraph=True``, static shapes) in a subprocess with
a fresh inductor cache (cold compile time) and timed against the same step run eagerly; dropped if
it compiles for longer than ``--compile-timeout`` (180 s).

Threads: torch intra-op threads default to 1 (``--threads``), which is both the fair comparison
with the single-thread MuJoCo loop and much faster than 2 threads on this 2-core machine when
other jobs share it. The load average is recorded before and after; wall and CPU time are both
kept (wall >> CPU means the machine was contended).

Usage::

    python benchmarks/rollout.py                 # default run (<= ~10 min on 2 cores)
    python benchmarks/rollout.py --quick         # smoke run (~1-2 min)
    python benchmarks/rollout.py --full          # real 10 s horizons (hours at batch 1024)
    python benchmarks/rollout.py --device cuda --out /tmp/rollout_cuda.json
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import gc
import hashlib
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "rollout.json"

# The paper's case
ROBOT = "two_link"
DT = 1e-3  # s, integration step
TC = 2e-3  # s, control period
SUBSTEPS = round(TC / DT)
PAPER_HORIZON = 10.0  # s
KP = (100.0, 100.0)
KI = (10.0, 10.0)
AMPLITUDE = math.radians(1.0)  # rad
OMEGA = 1.0  # rad/s
CHECKPOINT_EVERY = 250  # control steps
MUJOCO_INTEGRATOR = {"rk4": "RK4", "semi_implicit": "Euler"}

# Targets to report against
TARGET_FWD_B1_S = 1.0  # batch-1 forward 10 s rollout <= 1 s
TARGET_BWD_RATIO = 3.0  # fwd+bwd <= 3x fwd
TARGET_B1024_VS_MUJOCO = 10.0  # batch-1024 env-steps/s >= 10x MuJoCo single-thread Python loop


# =============================================================================================
# Memory helpers (Linux)
# =============================================================================================
def _status_kb(field: str) -> float | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return float(line.split()[1])
    except OSError:
        pass
    return None


def _trim():
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class PeakRSS:
    """Peak extra resident memory (MB) of the code run inside the ``with`` block."""

    def __enter__(self):
        _trim()
        self.baseline_kb = _status_kb("VmRSS") or 0.0
        self.method = "VmHWM after clear_refs"
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")
        except OSError:
            self.method = "ru_maxrss"
        return self

    def __exit__(self, *exc):
        if self.method == "ru_maxrss":
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        else:
            peak = _status_kb("VmHWM") or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        self.peak_kb = peak
        self.delta_mb = max(0.0, peak - self.baseline_kb) / 1024.0
        return False


# =============================================================================================
# torch worker
# =============================================================================================
def _torch_setup(cfg):
    import torch

    torch.set_num_threads(cfg["threads"])
    import fnn_torch
    from fnn_torch import plant as plant_mod
    from fnn_torch import reference as reference_mod

    dtype = getattr(torch, cfg["dtype"])
    device = torch.device(cfg["device"])
    robot = fnn_torch.load_robot(ROBOT, dtype=dtype, device=device)
    plant = plant_mod.make_plant(robot, "torque")
    return torch, robot, plant, reference_mod, dtype, device


def _sync(torch, device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def worker_torch(cfg):
    """One (integrator, batch, dtype): fwd / ckpt / bwd, in that order, each after a warm-up."""
    torch, robot, plant, reference_mod, dtype, device = _torch_setup(cfg)
    from fnn_torch.controllers import ComputedTorque
    from fnn_torch.rollout import simulate

    B, integrator = cfg["batch"], cfg["integrator"]
    cuda = device.type == "cuda"

    def make_ref(horizon):
        T = max(1, round(horizon / TC))
        t = torch.arange(T, dtype=dtype, device=device) * TC
        return reference_mod.sine(t, batch=B, dof=robot.dof, amplitude=AMPLITUDE, omega=OMEGA), T

    def controller(grad):
        kp = torch.tensor(KP, dtype=dtype, device=device, requires_grad=grad)
        return ComputedTorque(robot, kp=kp, ki=torch.tensor(KI, dtype=dtype, device=device), dt=TC), kp

    def held_kb():
        """Memory held right now: RSS after malloc_trim (CPU) or allocated CUDA memory, in kB."""
        if cuda:
            return torch.cuda.memory_allocated() / 1024.0
        _trim()  # return the forward's freed temporaries to the OS, so RSS ~ live memory
        return _status_kb("VmRSS") or 0.0

    def run(mode, ref, ckpt):
        if mode == "fwd":
            c, _ = controller(False)
            with torch.no_grad():
                t0, c0 = time.perf_counter(), time.process_time()
                traj = simulate(plant, c, ref, dt=DT, control_dt=TC, integrator=integrator)
                _sync(torch, device)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            held = held_kb()
            loss = float(traj.error.pow(2).mean())
            return {"wall_s": wall, "cpu_s": cpu, "loss": loss, "held_kb": held}
        c, kp = controller(True)
        t0, c0 = time.perf_counter(), time.process_time()
        traj = simulate(plant, c, ref, dt=DT, control_dt=TC, integrator=integrator, checkpoint_every=ckpt)
        loss = traj.error.pow(2).mean()
        _sync(torch, device)
        t1, c1 = time.perf_counter(), time.process_time()
        held = held_kb()  # graph + trajectory held between forward and backward (not timed)
        t1b, c1b = time.perf_counter(), time.process_time()
        loss.backward()
        _sync(torch, device)
        t2, c2 = time.perf_counter(), time.process_time()
        return {"wall_s": (t1 - t0) + (t2 - t1b), "cpu_s": (c1 - c0) + (c2 - c1b), "fwd_grad_s": t1 - t0, "bwd_s": t2 - t1b,
                "loss": float(loss.detach()), "grad_kp": kp.grad.tolist(), "held_kb": held}

    out = {"config": cfg, "modes": {}}
    for mode in cfg["modes"]:
        horizon = cfg["horizons"][mode]
        ckpt = CHECKPOINT_EVERY if mode == "ckpt" else None
        warm_ref, _ = make_ref(5 * TC)
        run("fwd" if mode == "fwd" else "bwd", warm_ref, 2 if ckpt else None)  # warm-up (lazy init, allocator)
        ref, T = make_ref(horizon)
        if cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
        with PeakRSS() as mem:
            res = run("fwd" if mode == "fwd" else "bwd", ref, ckpt)
        del ref
        steps = T * SUBSTEPS
        scale = PAPER_HORIZON / (T * TC)
        res.update({
            "horizon_s": T * TC, "control_steps": T, "integration_steps": steps,
            "extrapolation_factor_to_10s": scale,
            "wall_s_per_10s": res["wall_s"] * scale,
            "env_steps_per_s": B * steps / res["wall_s"],
            "env_steps_per_cpu_s": B * steps / max(res["cpu_s"], 1e-9),
            "ms_per_control_step": 1e3 * res["wall_s"] / T,
            "peak_rss_mb": mem.delta_mb, "baseline_rss_mb": mem.baseline_kb / 1024.0,
            "memory_method": mem.method,
        })
        if ckpt:
            res["checkpoint_every"] = ckpt
            res["segments"] = math.ceil(T / ckpt)
        if cuda:
            res["peak_cuda_mb"] = (torch.cuda.max_memory_allocated() - base) / 2**20
        peak = res.get("peak_cuda_mb", res["peak_rss_mb"])
        # What is held after the forward (graph / checkpoint residue + trajectory) grows linearly with
        # the horizon; the backward's transient on top of it (one segment's recompute) does not.
        base_kb = base / 1024.0 if cuda else mem.baseline_kb
        held = max(0.0, res.pop("held_kb") - base_kb) / 1024.0
        res["held_after_fwd_mb"] = held
        res["backward_transient_mb"] = max(0.0, peak - held)
        res["peak_mb_10s_estimate"] = held * scale + res["backward_transient_mb"]
        out["modes"][mode] = res
    return out


# =============================================================================================
# profile worker: where the time goes
# =============================================================================================
def worker_profile(cfg):
    torch, robot, plant, reference_mod, dtype, device = _torch_setup(cfg)
    from torch.profiler import ProfilerActivity, profile

    from fnn_torch.controllers import ComputedTorque
    from fnn_torch.rollout import simulate

    out = {"config": cfg, "runs": []}
    for integrator in cfg["integrators"]:
        for B in cfg["batches"]:
            T = cfg["control_steps"]
            t = torch.arange(T, dtype=dtype, device=device) * TC
            ref = reference_mod.sine(t, batch=B, dof=robot.dof, amplitude=AMPLITUDE, omega=OMEGA)
            c = ComputedTorque(robot, kp=list(KP), ki=list(KI), dt=TC)
            with torch.no_grad():
                simulate(plant, c, ref, dt=DT, control_dt=TC, integrator=integrator)  # warm-up
                t0 = time.perf_counter()
                simulate(plant, c, ref, dt=DT, control_dt=TC, integrator=integrator)
                wall = time.perf_counter() - t0
                with profile(activities=[ProfilerActivity.CPU]) as prof:
                    t0 = time.perf_counter()
                    simulate(plant, c, ref, dt=DT, control_dt=TC, integrator=integrator)
                    wall_prof = time.perf_counter() - t0
            # the same forward with the CRBA + Cholesky forward dynamics instead of ABA
            plant_crba = dataclasses.replace(plant, fd_method="crba")
            with torch.no_grad():
                simulate(plant_crba, c, ref, dt=DT, control_dt=TC, integrator=integrator)
                t0 = time.perf_counter()
                tr_crba = simulate(plant_crba, c, ref, dt=DT, control_dt=TC, integrator=integrator)
                wall_crba = time.perf_counter() - t0
                tr_aba = simulate(plant, c, ref, dt=DT, control_dt=TC, integrator=integrator)
            events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
            n_ops = sum(e.count for e in events)
            self_us = sum(e.self_cpu_time_total for e in events)  # self time: no double counting of nested ops
            top = sorted(events, key=lambda e: -e.self_cpu_time_total)[:6]
            out["runs"].append({
                "integrator": integrator, "batch": B, "control_steps": T,
                "wall_s_unprofiled": wall, "us_per_control_step": 1e6 * wall / T,
                "aten_calls_per_control_step": n_ops / T,  # including nested calls (matmul -> bmm)
                "wall_us_per_aten_call": 1e6 * wall / max(n_ops, 1),
                "aten_self_time_fraction_of_profiled_wall": self_us / (1e6 * wall_prof),
                "crba_us_per_control_step": 1e6 * wall_crba / T,
                "crba_max_abs_dq_vs_aba": float((tr_crba.q - tr_aba.q).abs().max()),
                "top_ops": [{"op": e.key, "calls_per_step": e.count / T, "self_ms": e.self_cpu_time_total / 1e3} for e in top],
            })
    return out


# =============================================================================================
# torch.compile worker
# =============================================================================================
def worker_compile(cfg):
    torch, robot, plant, reference_mod, dtype, device = _torch_setup(cfg)
    from fnn_torch.controllers import ComputedTorque
    from fnn_torch.integrators import get_integrator
    from fnn_torch.rollout import simulate

    B, integrator = cfg["batch"], cfg["integrator"]
    c = ComputedTorque(robot, kp=list(KP), ki=list(KI), dt=TC)
    friction = plant.friction_params()
    step = get_integrator(integrator)

    def control_step(q, qd, integral, q_r, qd_r, qdd_r):
        u, state, _ = c({"integral": integral}, (q_r, qd_r, qdd_r), (q, qd))
        f = lambda q_, qd_: plant.acceleration(q_, qd_, u, None, friction)  # noqa: E731
        for _ in range(SUBSTEPS):
            q, qd, _, _ = step(f, q, qd, DT)
        return q, qd, state["integral"], u

    T = cfg["control_steps"]
    t = torch.arange(T, dtype=dtype, device=device) * TC
    ref = reference_mod.sine(t, batch=B, dof=robot.dof, amplitude=AMPLITUDE, omega=OMEGA)

    def loop(fn):
        q, qd = ref.q[0], ref.qd[0]
        integral = torch.zeros(B, robot.dof, dtype=dtype, device=device)
        qs = []
        for k in range(T):
            qs.append(q)
            q, qd, integral, _ = fn(q, qd, integral, ref.q[k], ref.qd[k], ref.qdd[k])
        _sync(torch, device)
        return torch.stack(qs)

    res = {"config": cfg}
    with torch.no_grad():
        loop(control_step)
        t0 = time.perf_counter()
        q_eager = loop(control_step)
        res["eager_step_loop_ms_per_control_step"] = 1e3 * (time.perf_counter() - t0) / T
        warm = reference_mod.sine(t[:5], batch=B, dof=robot.dof, amplitude=AMPLITUDE, omega=OMEGA)
        simulate(plant, c, warm, dt=DT, control_dt=TC, integrator=integrator)
        t0 = time.perf_counter()
        traj = simulate(plant, c, ref, dt=DT, control_dt=TC, integrator=integrator)
        res["simulate_ms_per_control_step"] = 1e3 * (time.perf_counter() - t0) / T
        compiled = torch.compile(control_step, fullgraph=True, dynamic=False)
        z = torch.zeros(B, robot.dof, dtype=dtype, device=device)
        t0 = time.perf_counter()
        compiled(ref.q[0], ref.qd[0], z, ref.q[0], ref.qd[0], ref.qdd[0])
        _sync(torch, device)
        res["compile_s"] = time.perf_counter() - t0
        loop(compiled)
        t0 = time.perf_counter()
        q_comp = loop(compiled)
        res["compiled_ms_per_control_step"] = 1e3 * (time.perf_counter() - t0) / T
    res["max_abs_diff_compiled_vs_eager"] = float((q_comp - q_eager).abs().max())
    res["max_abs_diff_steploop_vs_simulate"] = float((q_eager - traj.q).abs().max())
    res["speedup_vs_eager_step"] = res["eager_step_loop_ms_per_control_step"] / res["compiled_ms_per_control_step"]
    res["speedup_vs_simulate"] = res["simulate_ms_per_control_step"] / res["compiled_ms_per_control_step"]
    res["compiled_fwd_s_per_10s"] = res["compiled_ms_per_control_step"] * 1e-3 * PAPER_HORIZON / TC
    res["compiled_env_steps_per_s"] = B * SUBSTEPS / (res["compiled_ms_per_control_step"] * 1e-3)
    return res


# =============================================================================================
# MuJoCo worker
# =============================================================================================
def _mjcf(integrator: str, inertial) -> str:
    bodies = ""
    (m1, c1, d1), (m2, c2, d2) = inertial
    fmt = lambda v: " ".join(f"{x:.17g}" for x in v)  # noqa: E731
    bodies = f"""
    <body name="link1" pos="0 0 0">
      <joint name="joint1" type="hinge" axis="1 0 0"/>
      <inertial pos="{fmt(c1)}" mass="{m1:.17g}" diaginertia="{fmt(d1)}"/>
      <body name="link2" pos="0 0.5 0">
        <joint name="joint2" type="hinge" axis="1 0 0"/>
        <inertial pos="{fmt(c2)}" mass="{m2:.17g}" diaginertia="{fmt(d2)}"/>
      </body>
    </body>"""
    return f"""<mujoco model="two_link">
  <option timestep="{DT}" integrator="{integrator}" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <worldbody>{bodies}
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

    urdf = Path(fnn_torch.__file__).parent / "robots" / f"{ROBOT}.urdf"
    root = ET.parse(urdf).getroot()
    out = []
    for name in ("link1", "link2"):
        link = root.find(f"link[@name='{name}']")
        inert = link.find("inertial")
        com = [float(x) for x in inert.find("origin").get("xyz").split()]
        mass = float(inert.find("mass").get("value"))
        I = inert.find("inertia")
        out.append((mass, com, [float(I.get(k)) for k in ("ixx", "iyy", "izz")]))
    return out


def _friction_constants():
    import yaml

    import fnn_torch
    from fnn_torch.plant import Plant

    data = yaml.safe_load((Path(fnn_torch.__file__).parent / "robots" / f"{ROBOT}.yaml").read_text())
    j = data["joints"]["joint1"]
    eps = Plant.__dataclass_fields__["friction_eps"].default
    return float(j["viscous"]), float(j["coulomb"]), float(eps)


def _mj_closed_loop(mujoco, np, m, B, T, ref, friction, record=False):
    """Computed-torque PID in numpy, Python loop over B independent MjData, ZOH, friction per step."""
    q_r, qd_r, qdd_r = ref
    kp, ki = np.array(KP), np.array(KI)
    kv = 2.0 * np.sqrt(kp)
    fv, fc, eps = friction
    euler = m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    M = np.zeros((m.nv, m.nv))
    fullM = mujoco.mj_fullM
    try:  # MuJoCo >= 3.3: mj_fullM(m, d, dst); before: mj_fullM(m, dst, d.qM)
        d0 = mujoco.MjData(m)
        mujoco.mj_forward(m, d0)
        fullM(m, d0, M)
        full = lambda d: fullM(m, d, M)  # noqa: E731
    except TypeError:
        full = lambda d: fullM(m, M, d.qM)  # noqa: E731
    datas = [mujoco.MjData(m) for _ in range(B)]
    trace = np.zeros((T, m.nq)) if record else None
    step, step1, step2, forward = mujoco.mj_step, mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_forward
    tanh = np.tanh
    t0, c0 = time.perf_counter(), time.process_time()
    for b, d in enumerate(datas):
        d.qpos[:] = q_r[0]
        d.qvel[:] = qd_r[0]
        integral = np.zeros(m.nv)
        qpos, qvel, ctrl, qfrc_applied, bias = d.qpos, d.qvel, d.ctrl, d.qfrc_applied, d.qfrc_bias
        for k in range(T):
            if record and b == 0:
                trace[k] = qpos
            if euler:
                step1(m, d)  # positions/velocities: M, bias at the control instant
            else:
                forward(m, d)
            e = q_r[k] - qpos
            f = qdd_r[k] + kv * (qd_r[k] - qvel) + kp * e + ki * integral
            full(d)
            ctrl[:] = M @ f + bias
            integral += e * TC
            for s in range(SUBSTEPS):
                qfrc_applied[:] = -(fv * qvel + fc * tanh(qvel / eps))
                if euler and s == 0:
                    step2(m, d)
                else:
                    step(m, d)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return wall, cpu, trace


def worker_mujoco(cfg):
    import mujoco
    import numpy as np

    inertial = _urdf_inertials()
    friction = _friction_constants()
    out = {"config": cfg, "mujoco_version": mujoco.__version__, "loop": [], "rollout": [], "cross_check": []}

    def sine(T):
        t = np.arange(T) * TC
        s, co = np.sin(OMEGA * t), np.cos(OMEGA * t)
        one = np.ones(2)
        return (np.outer(s, one) * AMPLITUDE, np.outer(co, one) * AMPLITUDE * OMEGA, -np.outer(s, one) * AMPLITUDE * OMEGA**2)

    for integ in cfg["integrators"]:
        m = mujoco.MjModel.from_xml_string(_mjcf(MUJOCO_INTEGRATOR[integ], inertial))
        _mj_closed_loop(mujoco, np, m, 1, 50, sine(50), friction)  # warm-up
        for B in cfg["batches"]:
            T = max(1, round(cfg["horizons"][str(B)] / TC))
            with PeakRSS() as mem:
                wall, cpu, _ = _mj_closed_loop(mujoco, np, m, B, T, sine(T), friction)
            steps = T * SUBSTEPS
            out["loop"].append({
                "integrator": integ, "mujoco_integrator": MUJOCO_INTEGRATOR[integ], "batch": B,
                "horizon_s": T * TC, "integration_steps": steps, "wall_s": wall, "cpu_s": cpu,
                "wall_s_per_10s_per_env": wall / B * PAPER_HORIZON / (T * TC),
                "wall_s_per_10s": wall * PAPER_HORIZON / (T * TC),
                "env_steps_per_s": B * steps / wall, "env_steps_per_cpu_s": B * steps / max(cpu, 1e-9),
                "peak_rss_mb": mem.delta_mb,
            })
        # open-loop raw stepping throughput with mujoco.rollout
        try:
            from mujoco import rollout as mj_rollout
        except ImportError as exc:  # pragma: no cover - depends on the installed MuJoCo
            out["rollout"].append({"integrator": integ, "error": f"mujoco.rollout unavailable: {exc}"})
            mj_rollout = None
        if mj_rollout is not None and cfg.get("rollout_batch"):
            B, nstep = cfg["rollout_batch"], max(1, round(cfg["rollout_horizon"] / DT))
            spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
            d = mujoco.MjData(m)
            state0 = np.zeros(mujoco.mj_stateSize(m, spec))
            mujoco.mj_getState(m, d, state0, spec)
            init = np.tile(state0, (B, 1))
            control = np.zeros((B, nstep, m.nu))
            for nthread in sorted({0, os.cpu_count() or 1}):
                try:
                    with mj_rollout.Rollout(nthread=nthread) as pool:
                        datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
                        pool.rollout(m, datas, init[:8], control[:8, :10])  # warm-up
                        with PeakRSS() as mem:
                            t0 = time.perf_counter()
                            state, _ = pool.rollout(m, datas, init, control)
                            wall = time.perf_counter() - t0
                    finite = bool(np.isfinite(state).all())
                    del state
                    out["rollout"].append({
                        "integrator": integ, "mujoco_integrator": MUJOCO_INTEGRATOR[integ], "batch": B,
                        "threads": max(1, nthread), "calling_thread": nthread == 0, "open_loop": True,
                        "control": "zero torque (open loop, no friction term)", "horizon_s": nstep * DT,
                        "integration_steps": nstep, "wall_s": wall,
                        "wall_s_per_10s": wall * PAPER_HORIZON / (nstep * DT),
                        "env_steps_per_s": B * nstep / wall, "peak_rss_mb": mem.delta_mb, "finite": finite,
                    })
                except Exception as exc:  # noqa: BLE001 - report, don't die
                    out["rollout"].append({"integrator": integ, "threads": nthread, "error": repr(exc)})
    # cross-check against the torch rollout (batch 1, float64): the two simulate the same system
    if cfg.get("cross_check_horizon"):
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
        t = torch.arange(T, dtype=torch.float64) * TC
        ref = reference_mod.sine(t, batch=1, dof=2, amplitude=AMPLITUDE, omega=OMEGA)
        for integ in cfg["integrators"]:
            m = mujoco.MjModel.from_xml_string(_mjcf(MUJOCO_INTEGRATOR[integ], inertial))
            _, _, trace = _mj_closed_loop(mujoco, np, m, 1, T, sine(T), friction, record=True)
            with torch.no_grad():
                c = ComputedTorque(robot, kp=list(KP), ki=list(KI), dt=TC)
                traj = simulate(plant, c, ref, dt=DT, control_dt=TC, integrator=integ)
            q_t = traj.q[:, 0].numpy()
            out["cross_check"].append({
                "integrator": integ, "mujoco_integrator": MUJOCO_INTEGRATOR[integ], "horizon_s": T * TC,
                "max_abs_dq_rad": float(np.abs(q_t - trace).max()),
                "max_abs_tracking_error_torch_rad": float(traj.error.abs().max()),
                "max_abs_tracking_error_mujoco_rad": float(np.abs(ref.q[:, 0].numpy() - trace).max()),
            })
    return out


WORKERS = {"torch": worker_torch, "mujoco": worker_mujoco, "compile": worker_compile, "profile": worker_profile}


# =============================================================================================
# Orchestration
# =============================================================================================
def _spawn(kind, cfg, threads, timeout, extra_env=None):
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"})
    env.update(extra_env or {})
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, json.dumps(cfg)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s", "timeout": True, "elapsed_s": time.perf_counter() - t0}
    elapsed = time.perf_counter() - t0
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("@@RESULT "):
            res = json.loads(line[len("@@RESULT "):])
            res["elapsed_s"] = elapsed
            return res
    return {"error": f"worker exited {proc.returncode}", "stderr": proc.stderr[-3000:], "elapsed_s": elapsed}


def _loadavg():
    try:
        return [float(x) for x in open("/proc/loadavg").read().split()[:3]]
    except OSError:
        return None


def _source_digest():
    h = hashlib.sha256()
    for p in sorted((ROOT / "fnn_torch").rglob("*")):
        if p.is_file() and p.suffix in (".py", ".urdf", ".yaml"):
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _git(*args):
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except Exception:  # noqa: BLE001
        return ""


def _fmt(x, spec=".3g", none="-"):
    return none if x is None else format(x, spec)


def _table(out, mj_rate, mj_cpu):
    head = ["config", "batch", "dtype", "integrator", "horizon s", "fwd s/10s", "fwd+bwd s/10s", "bwd/fwd",
            "env-steps/s", "peak MB", "peak MB@10s", "vs MuJoCo loop", "(cpu time)"]
    rows = []
    mj = out.get("mujoco") or {}
    for r in mj.get("loop", []):
        rows.append(["mujoco python loop (1 thr)", r["batch"], "f64", f"{r['mujoco_integrator']}", _fmt(r["horizon_s"], "g"),
                     _fmt(r["wall_s_per_10s"], ".3g"), "", "", _fmt(r["env_steps_per_s"], ",.0f"), _fmt(r["peak_rss_mb"], ".1f"),
                     "", "1.00" if r["batch"] == 1 else _fmt(r["env_steps_per_s"] / mj_rate[(r["integrator"], 1)], ".2f"),
                     "1.00" if r["batch"] == 1 else _fmt(r["env_steps_per_cpu_s"] / mj_cpu[(r["integrator"], 1)], ".2f")])
    for r in mj.get("rollout", []):
        if "error" in r:
            continue
        rows.append([f"mujoco.rollout OPEN LOOP ({r['threads']} thr)", r["batch"], "f64", r["mujoco_integrator"],
                     _fmt(r["horizon_s"], "g"), _fmt(r["wall_s_per_10s"], ".3g"), "", "", _fmt(r["env_steps_per_s"], ",.0f"),
                     _fmt(r["peak_rss_mb"], ".1f"), "", _fmt(r["env_steps_per_s"] / mj_rate[(r["integrator"], 1)], ".2f"), ""])
    for r in out["torch"]:
        c = r["config"]
        if "error" in r:
            rows.append([f"torch FAILED: {r['error'][:30]}", c["batch"], c["dtype"].replace("float", "f"), c["integrator"]] + [""] * 9)
            continue
        fwd = r["modes"].get("fwd")
        for mode, name in (("fwd", "torch fwd (no_grad)"), ("bwd", "torch fwd+bwd"), ("ckpt", "torch fwd+bwd ckpt250")):
            m = r["modes"].get(mode)
            if m is None:
                continue
            ratio = m["wall_s_per_10s"] / fwd["wall_s_per_10s"] if (mode != "fwd" and fwd) else None
            rate, rate_cpu = mj_rate.get((c["integrator"], 1)), mj_cpu.get((c["integrator"], 1))
            peak = m.get("peak_cuda_mb", m["peak_rss_mb"])
            peak10 = m.get("peak_mb_10s_estimate")
            seg = f" ({m['segments']} seg)" if mode == "ckpt" else ""
            rows.append([name + seg, c["batch"], c["dtype"].replace("float", "f"), c["integrator"], _fmt(m["horizon_s"], "g"),
                         _fmt(m["wall_s_per_10s"], ".3g") if mode == "fwd" else "",
                         "" if mode == "fwd" else _fmt(m["wall_s_per_10s"], ".3g"),
                         _fmt(ratio, ".2f") if ratio else "", _fmt(m["env_steps_per_s"], ",.0f"),
                         _fmt(peak, ".1f"), _fmt(peak10, ".0f") if peak10 is not None else "",
                         _fmt(m["env_steps_per_s"] / rate if rate else None, ".3g"),
                         _fmt(m["env_steps_per_cpu_s"] / rate_cpu if rate_cpu else None, ".3g")])
    for r in out.get("compile", []):
        c = r["config"]
        if "error" in r or "compiled_ms_per_control_step" not in r:
            rows.append([f"torch.compile step: {r.get('error', '?')[:30]}", c["batch"], "f64", c["integrator"]] + [""] * 9)
            continue
        rate = mj_rate.get((c["integrator"], 1))
        rows.append([f"torch.compile step (compile {r['compile_s']:.0f} s)", c["batch"], "f64", c["integrator"],
                     _fmt(c["control_steps"] * TC, "g"), _fmt(r["compiled_fwd_s_per_10s"], ".3g"), "", "",
                     _fmt(r["compiled_env_steps_per_s"], ",.0f"), "", "",
                     _fmt(r["compiled_env_steps_per_s"] / rate if rate else None, ".3g"), ""])
    return head, rows


def _print_table(head, rows):
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) if rows else len(h) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    print(line(head))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print(line(r))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run: 0.1 s horizons, batch 1 and 1024, float64, no compile")
    ap.add_argument("--full", action="store_true", help="run the real 10 s horizon everywhere (slow: hours)")
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda); MuJoCo always runs on the CPU")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output path (default {DEFAULT_OUT.relative_to(ROOT)})")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: single thread like the MuJoCo loop)")
    ap.add_argument("--horizon", type=float, default=None, help="measured horizon (s) for every torch mode (overrides the defaults)")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (default 1,64,1024)")
    ap.add_argument("--dtypes", default=None, help="comma-separated dtypes (default float64,float32; float32 only while the budget lasts)")
    ap.add_argument("--integrators", default="rk4,semi_implicit")
    ap.add_argument("--budget", type=float, default=540.0,
                    help="seconds: optional jobs (float32, torch.compile) are skipped when they would overrun (default 540; ignored by --full)")
    ap.add_argument("--no-mujoco", action="store_true")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--compile-timeout", type=float, default=180.0, help="drop torch.compile if it compiles for longer (s)")
    ap.add_argument("--worker", nargs=2, metavar=("KIND", "CONFIG"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        kind, cfg = args.worker
        res = WORKERS[kind](json.loads(cfg))
        print("@@RESULT " + json.dumps(res))
        return 0

    t_start = time.perf_counter()
    batches = [int(b) for b in (args.batches or ("1,1024" if args.quick else "1,64,1024")).split(",")]
    dtypes = (args.dtypes or ("float64" if args.quick else "float64,float32")).split(",")
    integrators = args.integrators.split(",")
    budget = math.inf if args.full else args.budget
    seg_s = CHECKPOINT_EVERY * TC

    def horizons(B):
        """Measured horizons (s) per mode. A checkpointed run of exactly one 250-step segment costs
        1/20 of a 10 s run, so small batches measure one full segment; batch >= 1024 a shorter one."""
        if args.full:
            return {"fwd": PAPER_HORIZON, "bwd": PAPER_HORIZON, "ckpt": PAPER_HORIZON}
        if args.horizon:
            return {"fwd": args.horizon, "bwd": args.horizon, "ckpt": args.horizon}
        if args.quick:
            return {"fwd": 0.1, "bwd": 0.1, "ckpt": 0.1}
        big = B >= 1024
        return {"fwd": 0.2 if big else 0.5, "bwd": 0.1 if big else 0.2, "ckpt": 0.1 if big else seg_s}

    meta = {
        "benchmark": "benchmarks/rollout.py", "argv": sys.argv[1:], "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "case": {"robot": ROBOT, "plant": "make_plant(robot, 'torque') (default friction: viscous + smoothed coulomb)",
                 "controller": f"ComputedTorque(exact nominal model, kp={list(KP)}, ki={list(KI)}, kv=2 sqrt(kp))",
                 "reference": f"sine(amplitude={AMPLITUDE:.6f} rad (1 deg), omega={OMEGA} rad/s)",
                 "dt_s": DT, "control_dt_s": TC, "paper_horizon_s": PAPER_HORIZON,
                 "loss": "mean((q_ref - q)^2), backward w.r.t. controller kp", "checkpoint_every": CHECKPOINT_EVERY},
        "method": {
            "horizons": ("real 10 s horizons (--full)" if args.full else
                         "short measured horizons (horizon_s in every record); wall time extrapolated LINEARLY to 10 s "
                         "(wall_s_per_10s = wall_s * 10 / horizon_s); --full runs 10 s"),
            "env_steps_per_s": "batch * integration steps / wall time of the measured run",
            "bwd_fwd_ratio": "wall(fwd with grad + backward) / wall(no-grad fwd), both per 10 s",
            "memory": "peak RSS delta in a fresh subprocess per (integrator, batch, dtype): VmHWM after a clear_refs "
                      "reset minus the VmRSS baseline after gc + malloc_trim, after a short warm-up (CUDA: "
                      "max_memory_allocated); modes in increasing-memory order fwd, ckpt, bwd. peak MB@10s estimate = "
                      "(memory held after the forward: graph or checkpoint residue + trajectory) x 10 s / horizon + "
                      "(backward transient = peak - held), i.e. linear in the horizon except one segment's recompute",
            "mujoco_loop": "numpy computed-torque PID in a Python loop over B MjData, single thread; mj_fullM + qfrc_bias; "
                           "friction through qfrc_applied every 1 ms step",
            "mujoco_rollout": "mujoco.rollout, OPEN LOOP zero torque, calling thread and cpu_count threads",
            "torch_threads": args.threads,
            "vs_mujoco_loop": "env-steps/s / MuJoCo Python-loop env-steps/s at batch 1, matching integrator "
                              "(rk4 <-> RK4, semi_implicit <-> Euler, which is semi-implicit in MuJoCo); '(cpu time)' "
                              "is the same ratio on process CPU time, less sensitive to other jobs on the machine",
        },
        "env": {"python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count(),
                "processor": _cpu_name(), "git_commit": _git("rev-parse", "HEAD"),
                "git_dirty_fnn_torch": bool(_git("status", "--porcelain", "fnn_torch")),
                "fnn_torch_source_sha256_16": _source_digest(), "loadavg_start": _loadavg()},
        "targets": {"fwd_b1_10s_s": TARGET_FWD_B1_S, "fwd_bwd_over_fwd": TARGET_BWD_RATIO,
                    "b1024_env_steps_over_mujoco_loop": TARGET_B1024_VS_MUJOCO},
        "skipped": [],
    }
    try:
        import torch

        meta["env"]["torch"] = torch.__version__
        del torch
    except ImportError:
        pass
    try:
        import mujoco

        meta["env"]["mujoco"] = mujoco.__version__
        del mujoco
    except ImportError:
        pass

    out = {"meta": meta, "torch": [], "mujoco": None, "compile": [], "profile": None}
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    elapsed = lambda: time.perf_counter() - t_start  # noqa: E731

    def save():
        out["meta"]["elapsed_s"] = elapsed()
        out["meta"]["env"]["loadavg_end"] = _loadavg()
        out_path.write_text(json.dumps(out, indent=1))

    def affordable(name, estimate):
        if elapsed() + estimate <= budget:
            return True
        meta["skipped"].append(f"{name}: estimated {estimate:.0f} s would overrun the {budget:.0f} s budget at {elapsed():.0f} s")
        print(f"[skip] {meta['skipped'][-1]}", flush=True)
        return False

    # --- MuJoCo first (cheap), so the ratio column can be filled in --------------------------
    mj_rate, mj_cpu = {}, {}
    if not args.no_mujoco:
        mj_batches = sorted({1, *[b for b in batches if b in (64, 1024)]})
        mj_h = {"1": 2.0 if args.quick else PAPER_HORIZON,  # batch 1: the real 10 s (under a second)
                "64": PAPER_HORIZON if args.full else 0.5,
                "1024": PAPER_HORIZON if args.full else (0.05 if args.quick else 0.2)}
        cfg = {"integrators": integrators, "batches": mj_batches, "horizons": mj_h, "rollout_batch": 1024,
               "rollout_horizon": PAPER_HORIZON if args.full else 1.0, "cross_check_horizon": 0.5}
        print(f"[mujoco] closed-loop Python loop B={mj_batches}, mujoco.rollout open loop, cross-check ...", flush=True)
        res = _spawn("mujoco", cfg, 1, 4 * 3600 if args.full else 600)
        out["mujoco"] = res
        if "error" in res:
            print("  mujoco failed:", res["error"], res.get("stderr", "")[-800:])
        else:
            for r in res["loop"]:
                mj_rate[(r["integrator"], r["batch"])] = r["env_steps_per_s"]
                mj_cpu[(r["integrator"], r["batch"])] = r["env_steps_per_cpu_s"]
                print(f"  loop {r['mujoco_integrator']:5s} B={r['batch']:5d}: {r['env_steps_per_s']:12,.0f} env-steps/s "
                      f"({r['wall_s_per_10s_per_env']:.3f} s per env per 10 s)")
            for r in res["rollout"]:
                if "error" in r:
                    print("  rollout:", r["error"])
                else:
                    print(f"  mujoco.rollout OPEN LOOP {r['mujoco_integrator']:5s} B={r['batch']} threads={r['threads']}: "
                          f"{r['env_steps_per_s']:12,.0f} env-steps/s")
            for r in res["cross_check"]:
                print(f"  cross-check torch {r['integrator']} vs MuJoCo {r['mujoco_integrator']} ({r['horizon_s']} s, B=1): "
                      f"max|dq| = {r['max_abs_dq_rad']:.2e} rad (tracking error {r['max_abs_tracking_error_torch_rad']:.2e} rad)")
        save()

    def run_torch(dtype, integ, B):
        cfg = {"integrator": integ, "batch": B, "dtype": dtype, "device": args.device, "threads": args.threads,
               "horizons": horizons(B), "modes": ["fwd", "ckpt", "bwd"]}
        print(f"[torch] {integ} B={B} {dtype} horizons={cfg['horizons']} ...", flush=True)
        res = _spawn("torch", cfg, args.threads, 24 * 3600 if args.full else 900)
        res.setdefault("config", cfg)
        out["torch"].append(res)
        if "error" in res:
            print("  failed:", res["error"], res.get("stderr", "")[-800:])
        else:
            f, b, k = (res["modes"][m] for m in ("fwd", "bwd", "ckpt"))
            print(f"  per 10 s: fwd {f['wall_s_per_10s']:.2f} s  fwd+bwd {b['wall_s_per_10s']:.2f} s  ckpt {k['wall_s_per_10s']:.2f} s  "
                  f"| {f['env_steps_per_s']:,.0f} env-steps/s | peak {f['peak_rss_mb']:.0f}/{b['peak_rss_mb']:.0f}/"
                  f"{k['peak_rss_mb']:.0f} MB ({res['elapsed_s']:.0f} s)", flush=True)
        save()
        return res.get("elapsed_s", 0.0)

    def run_compile(B):
        cfg = {"integrator": "rk4", "batch": B, "dtype": "float64", "device": args.device, "threads": args.threads,
               "control_steps": 250 if B < 1024 else 50}
        print(f"[compile] torch.compile one rk4 control step, B={B} (drop after {args.compile_timeout:.0f} s) ...", flush=True)
        with tempfile.TemporaryDirectory(prefix="inductor_cache_") as cache:
            res = _spawn("compile", cfg, args.threads, args.compile_timeout + 90,
                         {"TORCHINDUCTOR_CACHE_DIR": cache, "TRITON_CACHE_DIR": cache})
        res.setdefault("config", cfg)
        if res.get("timeout"):
            res["dropped"] = f"worker (compile + timing) exceeded {args.compile_timeout + 90:.0f} s; compile > ~3 min, dropped"
        elif "error" not in res and res.get("compile_s", 0) > args.compile_timeout:
            res["dropped"] = f"compile took {res['compile_s']:.0f} s > {args.compile_timeout:.0f} s"
        out["compile"].append(res)
        if "error" in res:
            print("  compile failed/dropped:", res["error"], res.get("stderr", "")[-500:])
        else:
            print(f"  compile {res['compile_s']:.1f} s; simulate {res['simulate_ms_per_control_step']:.3f} ms/step, eager step "
                  f"{res['eager_step_loop_ms_per_control_step']:.3f}, compiled {res['compiled_ms_per_control_step']:.3f} ms/step "
                  f"-> {res['speedup_vs_simulate']:.1f}x vs simulate, {res['compiled_fwd_s_per_10s']:.2f} s per 10 s", flush=True)
        save()
        return res.get("elapsed_s", 0.0)

    # --- torch: the first dtype always, in full ---------------------------------------------
    cost = {}
    for integ in integrators:
        for B in batches:
            cost[(integ, B)] = run_torch(dtypes[0], integ, B)

    # --- where the time goes ----------------------------------------------------------------
    prof_cfg = {"integrators": integrators, "batches": [b for b in (1, 1024) if b in batches] or batches[:1],
                "control_steps": 10 if args.quick else 25, "dtype": "float64", "device": args.device, "threads": args.threads}
    print("[profile] torch.profiler op counts, ABA vs CRBA ...", flush=True)
    out["profile"] = _spawn("profile", prof_cfg, args.threads, 600)
    save()

    # --- optional, while the budget lasts: compile B=1, other dtypes, compile B=1024 ----------
    compile_batches = [] if (args.no_compile or args.quick) else [b for b in (1, 1024) if b in batches]
    compile_cost = 150.0
    if compile_batches and compile_batches[0] == 1 and affordable("torch.compile B=1", compile_cost):
        compile_cost = max(90.0, 1.6 * run_compile(1))  # B=1024 compiles and times slower than B=1
        compile_batches = compile_batches[1:]
    for dtype in dtypes[1:]:
        for integ in integrators:
            for B in batches:
                if affordable(f"torch {integ} B={B} {dtype}", cost[(integ, B)]):
                    run_torch(dtype, integ, B)
    for B in compile_batches:
        if affordable(f"torch.compile B={B}", compile_cost):
            run_compile(B)

    # --- MuJoCo batch-1 loop again, to show how the machine's load drifted during the run ----
    if not args.no_mujoco and mj_rate:
        cfg = {"integrators": integrators, "batches": [1], "horizons": {"1": 2.0 if args.quick else PAPER_HORIZON}}
        res = _spawn("mujoco", cfg, 1, 600)
        out["mujoco_end"] = res
        for r in res.get("loop", []):
            r0 = mj_rate[(r["integrator"], 1)]
            print(f"[mujoco again] loop {r['mujoco_integrator']} B=1: {r['env_steps_per_s']:,.0f} env-steps/s "
                  f"(start of run: {r0:,.0f}; ratios below use the start value)")
        save()

    # --- summary ----------------------------------------------------------------------------
    head, rows = _table(out, mj_rate, mj_cpu)
    print()
    print(f"Wall times per 10 s rollout ({'measured' if args.full else 'extrapolated linearly from the horizon column'}); "
          f"torch threads={args.threads}, device={args.device}; 'vs MuJoCo loop' = env-steps/s over the MuJoCo "
          f"Python-loop env-steps/s at B=1, same integrator")
    _print_table(head, rows)
    out["table"] = {"columns": head, "rows": rows}
    out["targets_check"] = _targets(out, mj_rate, mj_cpu)
    print()
    for name, t in out["targets_check"].items():
        print(f"target {name}: {t['verdict']} ({t['detail']})")
    for line in meta["skipped"]:
        print("skipped:", line)
    save()
    print(f"\nwrote {out_path} ({out['meta']['elapsed_s']:.0f} s; load average {meta['env']['loadavg_start']} -> "
          f"{out['meta']['env']['loadavg_end']})")
    return 0


def _targets(out, mj_rate, mj_cpu):
    checks = {}
    ok = [r for r in out["torch"] if "error" not in r]
    compiled = {r["config"]["batch"]: r for r in out.get("compile", []) if "compiled_fwd_s_per_10s" in r and "dropped" not in r}
    b1 = [r for r in ok if r["config"]["batch"] == 1]
    if b1:
        best = min(b1, key=lambda r: r["modes"]["fwd"]["wall_s_per_10s"])
        v, c = best["modes"]["fwd"]["wall_s_per_10s"], best["config"]
        detail = f"best eager {v:.2f} s ({c['integrator']}, {c['dtype']})"
        if 1 in compiled:
            detail += f"; torch.compile'd rk4 f64 step loop {compiled[1]['compiled_fwd_s_per_10s']:.2f} s"
        checks["batch-1 fwd 10 s <= 1 s"] = {"verdict": "PASS" if v <= TARGET_FWD_B1_S else "FAIL", "value": v, "detail": detail}
    ratios = [(r["modes"]["bwd"]["wall_s_per_10s"] / r["modes"]["fwd"]["wall_s_per_10s"],
               r["modes"]["ckpt"]["wall_s_per_10s"] / r["modes"]["fwd"]["wall_s_per_10s"], r["config"]) for r in ok]
    if ratios:
        worst = max(ratios, key=lambda x: x[0])
        best = min(ratios, key=lambda x: x[0])
        n_ok = sum(x[0] <= TARGET_BWD_RATIO for x in ratios)
        checks["fwd+bwd <= 3x fwd"] = {
            "verdict": "PASS" if n_ok == len(ratios) else ("PARTIAL" if n_ok else "FAIL"), "value": worst[0],
            "detail": f"{n_ok}/{len(ratios)} configs meet it; ratio {best[0]:.2f} (best: {best[2]['integrator']} B={best[2]['batch']} "
                      f"{best[2]['dtype']}) .. {worst[0]:.2f} (worst: {worst[2]['integrator']} B={worst[2]['batch']} {worst[2]['dtype']}); "
                      f"with checkpoint_every=250: {min(x[1] for x in ratios):.2f} .. {max(x[1] for x in ratios):.2f}"}
    b1024 = [r for r in ok if r["config"]["batch"] == 1024]
    if b1024 and mj_rate:
        parts, verdicts = [], []
        for r in b1024:
            c = r["config"]
            x = r["modes"]["fwd"]["env_steps_per_s"] / mj_rate[(c["integrator"], 1)]
            xc = r["modes"]["fwd"]["env_steps_per_cpu_s"] / mj_cpu[(c["integrator"], 1)]
            verdicts.append(x >= TARGET_B1024_VS_MUJOCO)
            parts.append(f"{c['integrator']}/{c['dtype']} {x:.2f}x (cpu time {xc:.2f}x)")
        if 1024 in compiled:
            parts.append(f"torch.compile'd rk4/float64 step {compiled[1024]['compiled_env_steps_per_s'] / mj_rate[('rk4', 1)]:.2f}x")
        checks["B=1024 env-steps/s >= 10x MuJoCo python loop"] = {
            "verdict": "PASS" if all(verdicts) else ("PARTIAL" if any(verdicts) else "FAIL"), "detail": ", ".join(parts)}
    return checks


def _cpu_name():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


if __name__ == "__main__":
    sys.exit(main())
