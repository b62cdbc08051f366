#!/usr/bin/env python
"""The paper's rollout through ``fnn_torch.sim.rollout.simulate``, eager and compiled, against MuJoCo.

Case (conf/): scenario/case1_sine (two_link, 1° / 1 rad/s sine, 10 s), plant/torque, trainer/default (1 ms step,
2 ms control, memory_budget_gb); ComputedTorque(kp=100, ki=10, k_v = 2 √k_p) on the exact model; one thread;
float64; loss mean((q_ref - q)²), fwd+bwd w.r.t. kp. Each job is a fresh process; harness.Bench, best block.
1. eager, B = 1, 64, 1024, semi-implicit and RK4 (float32 as the budget allows): short horizons scaled to 10 s.
2. compiled (chunk K): cold = a fresh TORCHINDUCTOR_CACHE_DIR, its first call (3K steps), then 10 s; warm start
   = a second process on that cache. K = 2, 4, 8 at B = 1; C++ wrapper off, B = 1024 and RK4 at K = 4.
3. MuJoCo: the same closed loop in numpy over B MjData (Euler = semi-implicit, RK4; friction as qfrc_applied),
   one thread, cross-checked against simulate; mujoco.rollout open loop for raw stepping. vs MuJoCo =
   env-steps/s (B × integration steps / s) over the loop's at B = 1.
4. memory, 10 s B = 1024 fwd+bwd with memory_budget (two of the segments simulate picks) and without: peak =
   VmHWM after a clear_refs reset - VmRSS before; at 10 s = what the forward holds, scaled, + the bwd transient.
Optional jobs that would overrun --budget are skipped (--quick: 45 s, no compile; --budget 200 adds it).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import harness
import numpy as np
import torch
import yaml

import fnn_torch
from fnn_torch import reference
from fnn_torch.control.controllers import ComputedTorque
from fnn_torch.run.experiment import build_plant
from fnn_torch.sim import rollout

SCENARIO, PLANT, TRAINER = (harness.conf(n) for n in ("scenario/case1_sine", "plant/torque", "trainer/default"))
ROBOT, HORIZON = SCENARIO["robot"], float(SCENARIO["horizon"])  # two_link, 10 s
AMPLITUDE, OMEGA = SCENARIO["reference"]["amplitude"], SCENARIO["reference"]["omega"]  # rad, rad/s
DT, TC = harness.conf("timing/default", "eval.dt"), harness.conf("timing/default", "train.control_dt")  # s
SUBSTEPS, THREADS = round(TC / DT), 1
MEMORY_BUDGET = TRAINER["memory_budget_gb"] * 2**30  # bytes
KP, KI = (100.0, 100.0), (10.0, 10.0)
MUJOCO_INTEGRATOR = {"semi_implicit": "Euler", "rk4": "RK4"}
TARGETS = {"B=1 10 s forward, compiled warm <= 0.25 s": 0.25, "B=1 10 s forward, eager <= 1 s": 1.0,
           "cold compile <= 60 s": 60.0, "warm start <= 5 s": 5.0, "B=1024 env-steps/s >= 10x MuJoCo loop": 10.0,
           "fwd+bwd <= 3x fwd": 3.0}
EAGER_HORIZONS = {1: (2.0, 1.0), 64: (1.0, 0.5), 1024: (0.4, 0.2)}  # s measured (fwd, fwd+bwd): 1-3 s of wall
QUICK_HORIZONS = {1: (0.2, 0.1), 64: (0.1, 0.05), 1024: (0.04, 0.02)}


def _status_kb(field: str) -> float:  # tracemalloc does not see torch's allocator: resident set size instead
    return next(float(ln.split()[1]) for ln in Path("/proc/self/status").read_text().splitlines() if
                ln.startswith(field + ":"))


def _trim():  # return freed memory to the OS, so that RSS ~ live memory
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def worker_torch(cfg):
    """The runs in ``cfg["runs"]`` of one (integrator, batch, dtype, compile setting), in order."""
    torch.set_num_threads(THREADS)
    out = {"config": cfg, "import_s": time.time() - cfg["spawn_time"], "loadavg_start": os.getloadavg(),
           "fnn_torch_source_sha256_16": harness.source_digest(), "runs": []}
    dtype, B = getattr(torch, cfg["dtype"]), cfg["batch"]
    robot = fnn_torch.load_robot(ROBOT, dtype=dtype)
    plant, bench = build_plant(PLANT, robot, {}), harness.Bench()
    rollout.COMPILE_OPTIONS["cpp_wrapper_on_cpu"] = cfg["cpp_wrapper"]

    def ref(T):
        t = torch.arange(T, dtype=dtype) * TC
        return reference.sine(t, batch=B, dof=robot.dof, amplitude=AMPLITUDE, omega=OMEGA)

    def loss_of(r, grad, **kw):
        kp = torch.tensor(KP, dtype=dtype, requires_grad=grad)  # a fresh controller: k_v = 2 √k_p follows kp
        with torch.set_grad_enabled(grad):
            traj = rollout.simulate(plant, ComputedTorque(robot, kp=kp, ki=list(KI), dt=TC), r, dt=DT, control_dt=TC,
                                    integrator=cfg["integrator"], compile=cfg["compile"], chunk=cfg["chunk"], **kw)
            return traj.error.pow(2).mean(), kp

    def call(r, grad, last, **kw):
        def run():  # one rollout (and backward); its loss and gradient go to ``last``
            loss, kp = loss_of(r, grad, **kw)
            if grad:
                loss.backward()
                last["grad_kp"] = kp.grad.tolist()
            last["loss"] = float(loss.detach())
        return run

    class Chosen(Exception):
        pass

    def budget_segment():
        """The checkpoint_every that simulate(memory_budget=...) picks for 10 s, caught from its own call."""
        def spy(*args):
            raise Chosen(choose(*args))  # chosen: the 10 s rollout itself is not needed

        choose, rollout.choose_checkpoint_every = rollout.choose_checkpoint_every, spy
        try:
            loss_of(ref(round(HORIZON / TC)), True, memory_budget=MEMORY_BUDGET)
        except Chosen as chosen:
            return chosen.args[0]
        finally:
            rollout.choose_checkpoint_every = choose
        raise RuntimeError("simulate(memory_budget=...) did not choose a checkpoint segment")

    def memory_run(r, **kw):
        """Peak RSS added (VmHWM after a clear_refs reset - VmRSS before) and what the forward holds, MB."""
        _trim()
        base = _status_kb("VmRSS")
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")  # reset the high-water mark to the current RSS
        t0, c0 = time.perf_counter(), time.process_time()
        loss, kp = loss_of(r, True, **kw)
        t1, c1 = time.perf_counter(), time.process_time()
        _trim()
        held = max(0.0, _status_kb("VmRSS") - base) / 1024  # the graph or checkpoints + records
        t2, c2 = time.perf_counter(), time.process_time()
        loss.backward()
        t3, c3 = time.perf_counter(), time.process_time()
        peak = max(0.0, _status_kb("VmHWM") - base) / 1024
        return {"wall_s": t1 - t0 + t3 - t2, "cpu_s": c1 - c0 + c3 - c2, "fwd_s": t1 - t0, "bwd_s": t3 - t2,
                "loss": float(loss.detach()), "grad_kp": kp.grad.tolist(), "peak_mb": peak, "held_after_fwd_mb": held,
                "backward_transient_mb": max(0.0, peak - held)}

    # simulate falls back to eager with a RuntimeWarning when compiling fails: recorded, the report flags it
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for run in cfg["runs"]:
            grad, last = run["mode"] == "fwd+bwd", {}
            kw = {"checkpoint_every": budget_segment()} if run.get("checkpoint") == "budget" else {}
            T = run["segments"] * kw["checkpoint_every"] if "segments" in run else max(1, round(run["horizon"] / TC))
            if run.get("memory"):
                call(ref(run["warmup"]), grad, {}, **kw)()  # lazy init, allocator
                rec = memory_run(ref(T), **kw)
            elif run["label"] == "first call":
                rec = harness.time_once(call(ref(T), grad, last, **kw))
            else:
                timing = bench(call(ref(T), grad, last, **kw), min_run_time=run.get("min_time", 0.0))
                rec = {"wall_s": timing["min_s"], "cpu_s": timing["cpu_s"], "timing": timing}
            scale, steps = HORIZON / (T * TC), B * T * SUBSTEPS
            rec.update(last, label=run["label"], mode=run["mode"], horizon_s=T * TC, control_steps=T,
                       since_spawn_s=time.time() - cfg["spawn_time"], wall_s_per_10s=rec["wall_s"] * scale,
                       extrapolation_factor_to_10s=scale, env_steps_per_s=steps / rec["wall_s"],
                       env_steps_per_cpu_s=steps / max(rec["cpu_s"], 1e-9), ms_per_control_step=1e3 * rec["wall_s"] / T,
                       **kw)
            if run.get("memory"):
                rec["peak_mb_10s_estimate"] = rec["held_after_fwd_mb"] * scale + rec["backward_transient_mb"]
            out["runs"].append(rec)
    out["warnings"] = sorted({str(w.message)[:400] for w in caught})
    if cfg["compile"]:  # did the warm start hit the on-disk cache?
        from torch._dynamo.utils import counters
        out["cache_counters"] = {k: {n: v for n, v in counters[k].items() if "cache" in n}
                                 for k in ("inductor", "aot_autograd")}
    out["loadavg_end"] = os.getloadavg()
    return out


def _mjcf(integrator: str) -> str:
    """two_link as MJCF: masses, COMs and (diagonal) inertias from its URDF."""
    root = ET.parse(Path(fnn_torch.__file__).parent / "robots" / f"{ROBOT}.urdf").getroot()
    v = lambda xs: " ".join(f"{float(x):.17g}" for x in xs)
    body = {}
    for name in ("link1", "link2"):
        i = root.find(f"link[@name='{name}']").find("inertial")
        body[name] = (f'<inertial pos="{v(i.find("origin").get("xyz").split())}" '
                      f'mass="{v([i.find("mass").get("value")])}" '
                      f'diaginertia="{v(i.find("inertia").get(k) for k in ("ixx", "iyy", "izz"))}"/>')
    return f"""<mujoco model="two_link">
  <option timestep="{DT}" integrator="{integrator}" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <worldbody><body name="link1" pos="0 0 0"><joint name="joint1" type="hinge" axis="1 0 0"/>{body["link1"]}
    <body name="link2" pos="0 0.5 0"><joint name="joint2" type="hinge" axis="1 0 0"/>{body["link2"]}</body></body>
  </worldbody>
  <actuator><motor name="m1" joint="joint1" ctrllimited="true" ctrlrange="-30 30"/>
    <motor name="m2" joint="joint2" ctrllimited="true" ctrlrange="-30 30"/></actuator>
</mujoco>"""


def _mj_closed_loop(mujoco, m, B, T, ref, friction, record=False):
    """Computed-torque PID in numpy, Python loop over B independent MjData, ZOH, friction per 1 ms step."""
    q_r, qd_r, qdd_r = ref
    kp, ki = np.array(KP), np.array(KI)
    kv, (fv, fc, eps) = 2.0 * np.sqrt(kp), friction
    euler = m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    M = np.zeros((m.nv, m.nv))
    try:  # MuJoCo >= 3.3: mj_fullM(m, d, dst); before: mj_fullM(m, dst, d.qM)
        mujoco.mj_fullM(m, mujoco.MjData(m), M)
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
    from mujoco import rollout as mj_rollout

    torch.set_num_threads(THREADS)
    j = yaml.safe_load((Path(fnn_torch.__file__).parent / "robots" / f"{ROBOT}.yaml").read_text())["joints"]["joint1"]
    friction = float(j["viscous"]), float(j["coulomb"]), float(PLANT["friction_eps"])
    out = {"config": cfg, "mujoco_version": mujoco.__version__, "loadavg_start": os.getloadavg(),
           "loop": [], "rollout": [], "cross_check": []}

    def sine(T):
        t = np.arange(T) * TC
        s, c = np.outer(np.sin(OMEGA * t), np.ones(2)), np.outer(np.cos(OMEGA * t), np.ones(2))
        return s * AMPLITUDE, c * AMPLITUDE * OMEGA, -s * AMPLITUDE * OMEGA**2

    models = {i: mujoco.MjModel.from_xml_string(_mjcf(MUJOCO_INTEGRATOR[i])) for i in cfg["integrators"]}
    for integ, m in models.items():
        tag = {"integrator": integ, "mujoco_integrator": MUJOCO_INTEGRATOR[integ]}
        _mj_closed_loop(mujoco, m, 1, 50, sine(50), friction)  # warm-up
        for B, horizon in cfg["horizons"]:
            T = round(horizon / TC)
            wall, cpu, _ = _mj_closed_loop(mujoco, m, B, T, sine(T), friction)
            out["loop"].append({**tag, "batch": B, "horizon_s": T * TC, "wall_s": wall, "cpu_s": cpu,
                                "wall_s_per_10s": wall * HORIZON / (T * TC), "env_steps_per_s": B * T * SUBSTEPS / wall,
                                "env_steps_per_cpu_s": B * T * SUBSTEPS / cpu})
        B, nstep = cfg["rollout_batch"], round(cfg["rollout_horizon"] / DT)  # raw stepping, open loop
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state0 = np.zeros(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, mujoco.MjData(m), state0, spec)
        init, control = np.tile(state0, (B, 1)), np.zeros((B, nstep, m.nu))
        for nthread in sorted({0, os.cpu_count() or 1}):
            with mj_rollout.Rollout(nthread=nthread) as pool:
                datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
                pool.rollout(m, datas, init[:8], control[:8, :10])  # warm-up
                wall = harness.time_once(lambda: pool.rollout(m, datas, init, control))["wall_s"]
            out["rollout"].append({**tag, "batch": B, "threads": max(1, nthread), "open_loop": True,
                                   "horizon_s": nstep * DT, "wall_s": wall, "env_steps_per_s": B * nstep / wall,
                                   "wall_s_per_10s": wall * HORIZON / (nstep * DT)})
    T = round(cfg["cross_check_horizon"] / TC)  # the two simulate the same system: max |q_mujoco - q_torch|, B = 1
    robot = fnn_torch.load_robot(ROBOT, dtype=torch.float64)
    ctc = ComputedTorque(robot, kp=list(KP), ki=list(KI), dt=TC)
    ref = reference.sine(torch.arange(T, dtype=torch.float64) * TC, batch=1, dof=2, amplitude=AMPLITUDE, omega=OMEGA)
    for integ, m in models.items():
        _, _, trace = _mj_closed_loop(mujoco, m, 1, T, sine(T), friction, record=True)
        with torch.no_grad():
            traj = rollout.simulate(build_plant(PLANT, robot, {}), ctc, ref, dt=DT, control_dt=TC, integrator=integ)
        out["cross_check"].append({"integrator": integ, "mujoco_integrator": MUJOCO_INTEGRATOR[integ],
                                   "horizon_s": T * TC, "max_abs_tracking_error_rad": float(traj.error.abs().max()),
                                   "max_abs_dq_rad": float(np.abs(traj.q[:, 0].numpy() - trace).max())})
    out["loadavg_end"] = os.getloadavg()
    return out


def spawn(kind, cfg, timeout=900, extra_env=None):
    """``worker_<kind>(cfg)`` in a fresh process; its result, or an error record."""
    env = dict(os.environ, OMP_NUM_THREADS=str(THREADS), MKL_NUM_THREADS=str(THREADS), PYTHONUNBUFFERED="1",
               **(extra_env or {}))
    cfg, t0 = dict(cfg, spawn_time=time.time()), time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", kind, json.dumps(cfg)],
                              check=False, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"config": cfg, "error": f"timed out after {timeout} s", "elapsed_s": time.perf_counter() - t0}
    res = next((json.loads(ln[9:]) for ln in reversed(proc.stdout.splitlines()) if ln.startswith("@@RESULT ")),
               {"config": cfg, "error": f"worker exited {proc.returncode}", "stderr": proc.stderr[-3000:]})
    res["elapsed_s"] = time.perf_counter() - t0
    if "error" in res:
        print("  FAILED:", res["error"], res.get("stderr", "")[-1500:], flush=True)
    for r in res.get("runs", []):
        print(f"  {r['label']:10s} {r['mode']:7s} {r['horizon_s']:6.3g} s: {r['wall_s']:8.3f} s wall, "
              f"{r['wall_s_per_10s']:8.3f} s per 10 s, since process start {r['since_spawn_s']:.1f} s"
              + (f", peak {r['peak_mb']:.0f} MB" if "peak_mb" in r else ""), flush=True)
    for w in res.get("warnings", []):
        print("  warning:", w, flush=True)
    return res


def measure(args, save):
    t_start, quick, K = time.perf_counter(), args.quick, int(rollout.COMPILE_OPTIONS["chunk"])
    elapsed = lambda: time.perf_counter() - t_start
    budget = args.budget or (45.0 if quick else 840.0)
    case = {"robot": ROBOT, "plant": PLANT, "reference": SCENARIO["reference"], "kp": KP, "ki": KI, "dt_s": DT,
            "control_dt_s": TC, "horizon_s": HORIZON, "memory_budget_bytes": MEMORY_BUDGET}
    method = {"description": __doc__, "threads": THREADS, "compile_options": dict(rollout.COMPILE_OPTIONS)}
    out = {"meta": {"benchmark": "benchmarks/rollout.py", "argv": sys.argv[1:], "quick": quick, "method": method,
                    "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "case": case, "env": harness.machine_info(),
                    "targets": TARGETS, "budget_s": budget, "skipped": []},
           "mujoco": None, "eager": [], "compiled": [], "memory": None}

    def torch_job(runs, integrator="semi_implicit", B=1, dtype="float64", chunk=None, cpp_wrapper=True, cache=None):
        cfg = {"integrator": integrator, "batch": B, "dtype": dtype, "threads": THREADS, "compile": chunk is not None,
               "chunk": chunk, "cpp_wrapper": cpp_wrapper, "runs": runs}
        print(f"[torch] {integrator} B={B} {dtype}" + (f" compiled K={chunk} C++ wrapper {cpp_wrapper}, cache "
              f"{cache}" if chunk else " eager") + f": {[r['label'] + ' ' + r['mode'] for r in runs]}", flush=True)
        return spawn("torch", cfg, extra_env=cache and {"TORCHINDUCTOR_CACHE_DIR": cache})

    def eager(integrator, B, dtype="float64"):
        modes = zip(("fwd", "fwd+bwd"), (QUICK_HORIZONS if quick else EAGER_HORIZONS)[B])
        out["eager"].append(torch_job([{"label": "eager", "mode": m, "horizon": h} for m, h in modes], integrator, B,
                                      dtype))

    def compiled(k, B=1, modes=("fwd", "fwd+bwd"), cpp_wrapper=True, integrator="semi_implicit", warm_start=True):
        """Cold (a fresh inductor cache: first call, then warm calls), then a warm start on the same cache."""
        horizon, min_time = (HORIZON, 2.0) if B == 1 else (0.2 if quick else 1.0, 0.0)
        runs = [r for m in modes for r in ({"label": "first call", "mode": m, "horizon": 3 * k * TC},
                                           {"label": "warm", "mode": m, "horizon": horizon, "min_time": min_time})]
        job = {"chunk": k, "batch": B, "integrator": integrator, "cpp_wrapper": cpp_wrapper, "modes": list(modes)}
        with tempfile.TemporaryDirectory(prefix="fnn_inductor_cold_") as cache:
            job["cold"] = torch_job(runs, integrator, B, "float64", k, cpp_wrapper, cache)
            if warm_start and "error" not in job["cold"]:  # runs[::2]: the first calls
                job["warm_start"] = torch_job(runs[::2], integrator, B, "float64", k, cpp_wrapper, cache)
        out["compiled"].append(job)
        return job["cold"].get("elapsed_s", 0.0) + job.get("warm_start", {}).get("elapsed_s", 0.0)

    def mujoco():
        print("[mujoco] closed-loop Python loop, mujoco.rollout open loop, cross-check ...", flush=True)
        out["mujoco"] = spawn("mujoco", {
            "integrators": list(MUJOCO_INTEGRATOR), "rollout_batch": 1024, "rollout_horizon": 0.2 if quick else 1.0,
            "horizons": [(1, 2.0), (1024, 0.04)] if quick else [(1, HORIZON), (64, 0.5), (1024, 0.2)],
            "cross_check_horizon": 0.2 if quick else 0.5})

    def memory():  # memory_budget (checkpoint segments as simulate picks them) against none
        run = {"mode": "fwd+bwd", "memory": True, "warmup": 5}
        out["memory"] = torch_job([{**run, "label": "budget", "checkpoint": "budget", "segments": 1 if quick else 2},
                                   {**run, "label": "no budget", "horizon": 0.1 if quick else 0.4}], B=1024)

    cost = {}  # s of the default K's cold compile and warm start: the estimates of the other compiled jobs
    per_k = lambda: cost.get("K", 0.0) / (2.2 * K)  # s of cold forward compile per control step
    jobs = [("mujoco", None, mujoco), *[(f"eager {i} B={B}", None, lambda i=i, B=B: eager(i, B))
                                        for i in MUJOCO_INTEGRATOR for B in (1, 64, 1024)],
            (f"compiled K={K} fwd", (lambda: 60.0) if quick else None,
             lambda: cost.update(K=compiled(K, modes=("fwd",) if quick else ("fwd", "fwd+bwd")))),
            ("memory", None, memory)]
    jobs += [] if quick else [  # optional: (name, estimated s, job)
        ("compiled B=1024 fwd", lambda: 1.2 * per_k() * K + 30, lambda: compiled(K, 1024, ("fwd",), warm_start=False)),
        *[(f"compiled K={k} fwd", lambda k=k: 1.3 * per_k() * k + 15, lambda k=k: compiled(k, modes=("fwd",)))
          for k in (2, 8)],
        ("compiled K=4 fwd, no cpp_wrapper", lambda: per_k() * K + 15,
         lambda: compiled(K, modes=("fwd",), cpp_wrapper=False)),
        *[(f"compiled K={k} fwd+bwd", lambda k=k: 1.3 * per_k() * k + 15, lambda k=k: compiled(k, modes=("fwd+bwd",)))
          for k in (2, 8)],
        ("compiled rk4 fwd", lambda: 1.5 * per_k() * K,
         lambda: compiled(K, modes=("fwd",), integrator="rk4", warm_start=False)),
        *[(f"eager float32 {i} B={B}", lambda c=c: c, lambda i=i, B=B: eager(i, B, "float32"))  # c: s, measured
          for i, B, c in (("semi_implicit", 1, 15), ("rk4", 1, 20), ("semi_implicit", 1024, 30), ("rk4", 1024, 60))]]
    for name, estimate, job in jobs:
        if estimate is not None and elapsed() + estimate() > budget:
            out["meta"]["skipped"].append(f"{name}: estimated {estimate():.0f} s would overrun the {budget:.0f} s "
                                          f"budget at {elapsed():.0f} s")
            print("[skip]", out["meta"]["skipped"][-1], flush=True)
            continue
        job()
        out["meta"].update(elapsed_s=elapsed())
        out["meta"]["env"]["loadavg_end"] = os.getloadavg()
        save(out)
    out["targets_check"] = check_targets(out)
    out["meta"]["env"].update(fnn_torch_source_sha256_16_end=harness.source_digest(),  # differs if fnn_torch changed
                              loadavg_end=harness.load_check("end"))
    return out


# -- report ------------------------------------------------------------------------------------
def _runs(res, label=None, mode=None):
    return [r for r in (res or {}).get("runs", []) if label in (None, r["label"]) and mode in (None, r["mode"])]


def _one(res, label, mode):
    return next(iter(_runs(res, label, mode)), None)


def _mujoco_rate(out, integrator):
    return next((r["env_steps_per_s"] for r in (out.get("mujoco") or {}).get("loop", [])
                 if r["integrator"] == integrator and r["batch"] == 1), None)


def _compiled(out, K, B=1, cpp_wrapper=True, integrator="semi_implicit", mode="fwd"):
    """(cold, warm start) records of the compiled job whose cold run measured ``mode``."""
    return next(((j["cold"], j.get("warm_start")) for j in out.get("compiled", []) if mode in j["modes"]
                 and (j["chunk"], j["batch"], j["cpp_wrapper"], j["integrator"]) == (K, B, cpp_wrapper, integrator)),
                (None, None))


def _eager(out, **want):
    return [res for res in out.get("eager", []) if all(res.get("config", {}).get(k) == v for k, v in want.items())]


def check_targets(out):
    """TARGETS: (value, detail) of each that was measured; PASS when the value meets it."""
    K, found = out["meta"]["method"]["compile_options"]["chunk"], {}
    cold, warm = _compiled(out, K)
    fwd, grad = _one(cold, "warm", "fwd"), _one(cold, "warm", "fwd+bwd")
    first, first_grad = _one(cold, "first call", "fwd"), _one(cold, "first call", "fwd+bwd")
    ws = _one(warm, "first call", "fwd")
    if fwd:
        best_k, best = min(((j["chunk"], r["wall_s_per_10s"]) for j in out["compiled"] if j["batch"] == 1
                            and j["integrator"] == "semi_implicit" for r in _runs(j["cold"], "warm", "fwd")),
                           key=lambda x: x[1])
        found["B=1 10 s forward, compiled warm <= 0.25 s"] = (
            fwd["wall_s_per_10s"], f"K={K}: {fwd['wall_s_per_10s']:.3f} s; best K={best_k}: {best:.3f} s")
    eager_b1 = [(r, res["config"]) for res in _eager(out, batch=1) for r in _runs(res, "eager", "fwd")]
    if eager_b1:
        r, c = min(eager_b1, key=lambda x: x[0]["wall_s_per_10s"])
        found["B=1 10 s forward, eager <= 1 s"] = (r["wall_s_per_10s"], f"best {r['wall_s_per_10s']:.2f} s "
                                                   f"({c['integrator']} {c['dtype']})")
    if first:
        found["cold compile <= 60 s"] = first["wall_s"], f"K={K} forward {first['wall_s']:.1f} s" + (
            f"; fwd+bwd graphs {first_grad['wall_s']:.1f} s more" if first_grad else "")
    if ws:
        found["warm start <= 5 s"] = ws["since_spawn_s"], (
            f"K={K}: process start to first forward result {ws['since_spawn_s']:.1f} s "
            f"(first call {ws['wall_s']:.1f} s)")
    parts = []
    for integ in MUJOCO_INTEGRATOR:
        rate = _mujoco_rate(out, integ)
        cands = [r for e in _eager(out, batch=1024, integrator=integ, dtype="float64") for r in _runs(e, mode="fwd")]
        cands += _runs(_compiled(out, K, 1024, integrator=integ)[0], "warm", "fwd")
        if rate and cands:
            best = max(cands, key=lambda r: r["env_steps_per_s"])
            parts.append((best["env_steps_per_s"] / rate, f"{integ}: {best['env_steps_per_s'] / rate:.1f}x "
                          f"({'eager' if best['label'] == 'eager' else f'compiled K={K}'})"))
    if parts:
        found["B=1024 env-steps/s >= 10x MuJoCo loop"] = min(x for x, _ in parts), "; ".join(p for _, p in parts)
    ratios = [(b["wall_s_per_10s"] / f["wall_s_per_10s"], f"eager {c['integrator']} B={c['batch']} {c['dtype']}")
              for res in _eager(out) for c, f, b in [(res["config"], _one(res, "eager", "fwd"),
                                                      _one(res, "eager", "fwd+bwd"))] if f and b]
    ratios += [(grad["wall_s_per_10s"] / fwd["wall_s_per_10s"], f"compiled K={K} B=1")] if fwd and grad else []
    n_ok = sum(x <= 3.0 for x, _ in ratios)
    if ratios:
        found["fwd+bwd <= 3x fwd"] = max(x for x, _ in ratios), (f"{n_ok}/{len(ratios)} configurations; "
                                                                 + ", ".join(f"{n} {x:.2f}" for x, n in ratios))
    checks = {name: {"verdict": "PASS" if (v <= TARGETS[name] if "<=" in name else v >= TARGETS[name]) else "FAIL",
                     "value": v, "detail": detail} for name, (v, detail) in found.items()}
    if 0 < n_ok < len(ratios):
        checks["fwd+bwd <= 3x fwd"]["verdict"] = "PARTIAL"
    return checks


def report(out):
    """The README tables: speed, compile, memory, targets."""
    meta, env, f = out["meta"], out["meta"]["env"], lambda x, spec=".3g": harness.fmt(x, spec, none="")
    K, load = meta["method"]["compile_options"]["chunk"], lambda a: "/".join(f"{x:.2f}" for x in a or ())
    failed = lambda res: any("torch.compile failed" in w for w in res.get("warnings", []))
    text = [f"Two-link paper case, 10 s horizon, {meta['method']['threads']} torch thread(s), float64 unless noted; "
            f"load average (1/5/15 min) {load(env['loadavg_start'])} -> {load(env.get('loadavg_end'))} on "
            f"{env.get('os_cpu_count', env.get('cpu_count'))} cores{' (--quick)' if meta.get('quick') else ''}.", ""]
    mj = out.get("mujoco") or {}
    rows = [[f"mujoco.rollout OPEN LOOP, {r['threads']} thr" if r.get("open_loop") else "MuJoCo Python loop",
             r["mujoco_integrator"], r["batch"], f(r["horizon_s"], "g"), f(r["wall_s_per_10s"]), "", "",
             f(r["env_steps_per_s"], ",.0f"), f(r["env_steps_per_s"] / _mujoco_rate(out, r["integrator"]), ".2f")]
            for r in mj.get("loop", []) + mj.get("rollout", [])]
    torch_rows = [("eager" + ("" if c["dtype"] == "float64" else " float32"), res, c["integrator"], c["batch"], "eager")
                  for res in out.get("eager", []) for c in [res["config"]]]
    torch_rows += [(f"compiled K={j['chunk']}", j["cold"], j["integrator"], j["batch"], "warm")
                   for j in out.get("compiled", []) if j["chunk"] == K and j["cpp_wrapper"]]
    for name, res, integ, B, label in torch_rows:
        if "error" in res:
            rows.append([f"{name} FAILED: {res['error']}", integ, B] + [""] * 6)
            continue
        fw, b, rate = _one(res, label, "fwd"), _one(res, label, "fwd+bwd"), _mujoco_rate(out, integ)
        rows.append([name + (" (compile FAILED: ran eager)" if failed(res) else ""), integ, B,
                     "/".join(f(r["horizon_s"], "g") for r in (fw, b) if r), f(fw and fw["wall_s_per_10s"]),
                     f(b and b["wall_s_per_10s"]), f(fw and b and b["wall_s_per_10s"] / fw["wall_s_per_10s"], ".2f"),
                     f(fw and fw["env_steps_per_s"], ",.0f"), f(fw and rate and fw["env_steps_per_s"] / rate, ".2f")])
    text += [harness.markdown(["path", "integrator", "B", "measured s", "fwd s / 10 s", "fwd+bwd s / 10 s",
                               "fwd+bwd / fwd", "env-steps/s (fwd)", "vs MuJoCo loop"], rows), ""]
    rows = []
    for j in (j for j in out.get("compiled", []) if j["batch"] == 1 and j["integrator"] == "semi_implicit"):
        for mode in j["modes"]:
            label = mode + (" (after fwd)" if mode != j["modes"][0] else "")
            wrapper = "on" if j["cpp_wrapper"] else "off"
            first, warm, ws = (_one(j["cold"], "first call", mode), _one(j["cold"], "warm", mode),
                               _one(j.get("warm_start"), "first call", mode))
            if "error" in j["cold"] or not first:
                rows.append([j["chunk"], wrapper, label, f"FAILED: {j['cold'].get('error')}", "", "", ""])
                continue
            rows.append([j["chunk"], wrapper, label + (" (compile FAILED: ran eager)" if failed(j["cold"]) else ""),
                         f(first["wall_s"], ".1f"), f"{ws['since_spawn_s']:.1f} / {ws['wall_s']:.1f}" if ws else "",
                         f(warm and warm["wall_s_per_10s"]), f(warm and warm["ms_per_control_step"])])
    if rows:
        text += ["Compiled, B = 1, semi-implicit (cold: fresh TORCHINDUCTOR_CACHE_DIR, its first call; warm start: a "
                 "second process on the same cache; 'after fwd': that process compiled or loaded the forward first):",
                 "", harness.markdown(["K", "C++ wrapper", "mode", "cold compile s", "warm start s (process / first "
                                       "call)", "warm s / 10 s", "ms / control step"], sorted(rows, key=lambda r: (
                                           r[2], r[0], r[1]))), ""]
    mem = out.get("memory")
    if mem and "error" not in mem:
        budget = meta["case"]["memory_budget_bytes"] / 2**30
        rows = [[f"memory_budget = {budget:g} GiB" if r["label"] == "budget" else "no budget",
                 r.get("checkpoint_every") or "none", f(r["horizon_s"], "g"), f(r["peak_mb"], ".0f"),
                 f(r["held_after_fwd_mb"], ".0f"), f(r["backward_transient_mb"], ".0f"),
                 f(r["peak_mb_10s_estimate"] / 1024, ".2f"), f(r["wall_s_per_10s"])] for r in mem["runs"]]
        text += [harness.markdown(["B = 1024 fwd+bwd, semi-implicit, eager", "checkpoint_every", "measured s",
                                   "peak MB", "held after fwd MB", "bwd transient MB", "peak GiB at 10 s (est.)",
                                   "fwd+bwd s / 10 s"], rows), ""]
    text += [f"- **{name}**: {c['verdict']} ({c['detail']})" for name, c in (out.get("targets_check")
                                                                               or check_targets(out)).items()]
    return "\n".join(text + [f"- skipped: {s}" for s in meta.get("skipped", [])])


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:
        print("@@RESULT " + json.dumps({"torch": worker_torch, "mujoco": worker_mujoco}[sys.argv[2]](
            json.loads(sys.argv[3]))))
        sys.exit(0)
    sys.exit(harness.main("rollout", __doc__, measure, report, [
        (("--budget",), {"type": float, "help": "s: skip optional jobs that would overrun it (840; --quick 45)"})]))
