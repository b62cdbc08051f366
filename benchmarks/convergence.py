#!/usr/bin/env python
"""Converged numerics, checked: each scenario's metrics and the sampled loop's spectral radius against the step.

Case (conf/): the train config's defaults (two_link, plant/paper_table2: the Table 2 servo plant, 2 ms control
period, zero-order hold), composed with Hydra; scenarios case1_sine (10 s) and case3_step (3 s) from
conf/scenario/ (case2_decoupling with --scenarios: its coupling index costs 1 + dof rollouts). Controllers:
fixed-gain PIDs (kp = 2, ki = 10, kd = 0.1 and 0.3 s; 0.3 s is near the 2 ms ZOH flip limit of
fnn_torch.control.controllers.derivative_flip_limit), CTC and MRGS as the registry builds them, and with --run-dir every
controller of that train run on its own plant and config (the run's CTC/MRGS only where they differ from conf/'s).

For every (scenario, controller, scheme, integration step h): fnn_torch.eval.evaluation.evaluate_scenario with
dt = h, control_dt = 2 ms, integrator = scheme (eager, float64, one thread, no grad), and
fnn_torch.sim.rollout.spectral_radii over the scenario's first 1 s (every 50 control steps): max spectral radius of the
one-step (one control period) Jacobian and its most negative real eigenvalue (< -1: flip, chatter at Nyquist).
Steps h = 2, 1, 0.5 ms (semi-implicit, cheaper, also 0.25 ms; --quick: 2, 1 ms and 2 s horizons); schemes
semi_implicit and rk4 (euler with --schemes).
Headline metrics: rmse per joint; overshoot and settling_time for a step scenario; coupling_index for case 2.
Relative change of a metric = |m - m'| / max(|m'|, floor) (floors: FLOORS); vs h/2: m' = the same scheme at h/2
("converged": every headline metric and joint < 1 %); vs reference: m' = the finest RK4 step ("matches_reference").
A metric undefined in both (settling_time: never settled) counts as unchanged, in one only as not converged.
Seconds: wall of one evaluate_scenario call (one rollout; a coupling scenario: 1 + dof) after an untimed warm-up.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import harness
import torch

from fnn_torch.control.controllers import PID, derivative_flip_limit
from fnn_torch.control.registry import CONTROLLERS
from fnn_torch.eval.evaluation import evaluate_scenario, scenario_applies, scenario_plant, scenario_reference
from fnn_torch.run.config import validate
from fnn_torch.run.experiment import build_experiment, build_scenario
from fnn_torch.run.rundir import RUN_SECTIONS, config_diff, load_controllers, read_run_dir, run_experiment
from fnn_torch.sim.rollout import spectral_radii

THREADS = 1
CONTROL_DT = float(harness.conf("timing/default", "train.control_dt"))  # s, the ZOH period (2 ms)
# s: h, h/2, h/4 (each divides the control period); the Euler schemes, cheap, also h/8; --quick: h, h/2
STEPS = {"semi_implicit": (2e-3, 1e-3, 5e-4, 2.5e-4), "euler": (2e-3, 1e-3, 5e-4, 2.5e-4), "rk4": (2e-3, 1e-3, 5e-4)}
QUICK_STEPS = (2e-3, 1e-3)
SCHEMES, ALL_SCHEMES = ("semi_implicit", "rk4"), ("semi_implicit", "rk4", "euler")
SCENARIOS, ALL_SCENARIOS = ("case1_sine", "case3_step"), ("case1_sine", "case2_decoupling", "case3_step")
QUICK_HORIZON = 2.0  # s, --quick caps every horizon here
STRETCH, EVERY = 1.0, 50  # s of each scenario's start for spectral_radii; control steps between Jacobians
TOLERANCE = 0.01  # "converged": every headline metric changes less than this (relative)
# rad, % points (a near-zero overshoot moves relative to 1 point), s, -; as evaluation.CONVERGENCE_METRICS
FLOORS = {"rmse": 1e-9, "overshoot": 1.0, "settling_time": 0.01, "coupling_index": 1e-3}
SHORT = {"rmse": "rmse", "overshoot": "os", "settling_time": "ts", "coupling_index": "ci"}
PID_GAINS = {"kp": 2.0, "ki": 10.0}  # rad/rad, 1/s (conf/controller/pid.yaml servo gains)
PID_KD = (0.1, 0.3)  # s
CONTENDED = 0.4  # other processes' cores during a rollout above which its seconds are flagged
WARMUP = 0.02  # s of horizon of the untimed first call per (controller, scheme)


def _finite(x):
    return x if isinstance(x, (int, float)) and math.isfinite(x) else None


def _clean(metrics: dict) -> dict:
    """Per-joint metric lists with NaN / inf (undefined: never settled, diverged) as None."""
    return {m: [_finite(v) for v in vals] if isinstance(vals, list) else _finite(vals) for m, vals in metrics.items()}


def headline(scenario) -> list[str]:
    return ["rmse"] + (["overshoot", "settling_time"] if scenario.step else []) + (
        ["coupling_index"] if scenario.coupling else [])


def rel_change(a, b, floor: float):
    """|a - b| / max(|b|, floor); 0 when both are undefined (None), None when only one is."""
    if a is None and b is None:
        return 0.0
    if a is None or b is None:
        return None
    return abs(a - b) / max(abs(b), floor)


def changes(row: dict, other: dict, names: list[str]) -> tuple[dict, float | None, str | None]:
    """({metric: [per joint change]}, the worst change (None: undefined), the worst metric) of row vs other."""
    if row["diverged"] or other["diverged"]:
        return {m: None for m in names}, None, None
    out, worst, which = {}, 0.0, None
    for m in names:
        out[m] = [rel_change(a, b, FLOORS.get(m, 1e-9)) for a, b in zip(row["metrics"][m], other["metrics"][m])]
        for c in out[m]:
            if c is None:
                return out, None, m
            if c >= worst:
                worst, which = c, m
    return out, worst, which


# -- the cases -----------------------------------------------------------------------------------
def compose(overrides=()) -> dict:
    """conf/train.yaml with ``overrides``, composed by Hydra and resolved to plain data."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(harness.ROOT / "conf"), version_base="1.3"):
        cfg = hydra_compose("train", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def group_info(exp, timing: dict, source: str) -> dict:
    plant = exp.plant
    flip = (derivative_flip_limit(exp.nominal, plant.mode, exp.control_dt, servo=getattr(plant, "servo", None))
            if plant.mode in ("servo", "torque") else None)
    return {"source": source, "robot": exp.robot.name, "dof": exp.dof, "plant_mode": plant.mode,
            "control_dt": exp.control_dt, "flip_limit": flip,
            "flip_limit_unit": "s" if plant.mode == "servo" else "1/s",
            "defaults": {use: {"integrator": timing[use]["integrator"], "dt": timing[use]["dt"]}
                         for use in ("train", "eval")}}


def conf_controllers(config: dict, exp) -> dict:
    """{name: (controller, description)}: the fixed-gain PIDs, CTC and MRGS on conf/'s experiment."""
    out = {}
    if exp.plant.mode == "servo":
        for kd in PID_KD:
            out[f"pid_kd{kd:g}"] = (PID(PID_GAINS["kp"], PID_GAINS["ki"], kd, dof=exp.dof, dt=exp.control_dt,
                                        feedforward="position"),
                                    f"PID(kp={PID_GAINS['kp']:g}, ki={PID_GAINS['ki']:g}, kd={kd:g} s), position ff")
    for name in ("ctc", "mrgs"):
        section = config["baselines"][name]
        out[name] = (CONTROLLERS[name].build(section, exp.nominal, exp.plant, exp.timing, None)[0],
                     f"registry {name} " + ", ".join(f"{k}={v}" for k, v in section.items() if k != "name"))
    return out


def run_controllers(run_dir: Path, conf_config: dict) -> tuple[dict, dict, dict, list[str]]:
    """(experiment, train config, {name: (controller, description)}, notes) of a train run dir."""
    ckpt_dir, train_cfg = read_run_dir(run_dir, key="--run-dir")
    train_cfg = validate(train_cfg, sections=list(RUN_SECTIONS))
    exp = run_experiment(train_cfg, "float64", "cpu")
    loaded, out, notes = load_controllers(ckpt_dir, exp, require_main=False), {}, []
    for name, ctrl in loaded.items():
        period = lambda c: c["timing"]["train"]["control_dt"]  # noqa: E731
        if name in ("ctc", "mrgs") and not config_diff(
                {k: conf_config[k] for k in ("robot", "plant")} | {"b": conf_config["baselines"][name],
                                                                   "control_dt": period(conf_config)},
                {k: train_cfg[k] for k in ("robot", "plant")} | {"b": train_cfg["baselines"][name],
                                                                 "control_dt": period(train_cfg)}):
            notes.append(f"the run's {name} is conf/'s (same robot, plant, gains): measured once, as {name}")
            continue
        out[f"run/{name}"] = (ctrl, f"{type(ctrl).__name__} from {run_dir}")
    return exp, train_cfg, out, notes


def scenario_of(name: str, cap: float | None) -> tuple[object, float]:
    """(conf/scenario/<name> with its horizon capped at ``cap`` s, its own horizon)."""
    sc = build_scenario(compose([f"scenario={name}"])["scenario"])
    return (dataclasses.replace(sc, horizon=min(cap, sc.horizon)) if cap else sc), sc.horizon


# -- measuring -----------------------------------------------------------------------------------
def measure_one(scenario, exp, ctrl, integrator: str, dt: float, every: int = EVERY) -> dict:
    """One evaluate_scenario rollout (timed) and the spectral radii over the scenario's first STRETCH s."""
    (b0, o0), c0, t0 = harness.busy_cpu_s(), time.process_time(), time.perf_counter()
    res = evaluate_scenario(scenario, exp.plant, {"c": ctrl}, dt=dt, control_dt=exp.control_dt,
                            integrator=integrator, compile=False)
    wall, cpu, (b1, o1) = time.perf_counter() - t0, time.process_time() - c0, harness.busy_cpu_s()
    rollouts = 1 + (exp.dof if scenario.coupling and exp.dof > 1 else 0)
    row = {"integrator": integrator, "dt": dt, "substeps": round(exp.control_dt / dt),
           "metrics": _clean(res["controllers"]["c"]), "status": res["status"]["c"],
           "diverged": (res.get("diverged") or {}).get("c"), "wall_s": wall, "cpu_s": cpu, "rollouts": rollouts,
           "rollout_s": wall / rollouts, "rollout_s_per_sim_s": wall / rollouts / scenario.horizon,
           "foreign_cores": _finite(round(max(0.0, (b1 - b0) - (o1 - o0)) / max(wall, 1e-9), 3))}
    stretch = dataclasses.replace(scenario, horizon=min(STRETCH, scenario.horizon))
    plant = scenario_plant(stretch, exp.plant)
    ref = scenario_reference(stretch, exp.dof, exp.control_dt, exp.dtype, exp.device, robot=exp.nominal)
    t0 = time.perf_counter()
    try:
        s = spectral_radii(plant, ctrl, ref, dt=dt, control_dt=exp.control_dt, integrator=integrator, every=every)
        radius, low = s["radius"].amax(-1), s["min_real"].amin(-1)  # (K,): over the batch
        k = int(radius.argmax())
        row["spectral"] = {"stretch_s": stretch.horizon, "every": every, "samples": int(radius.shape[0]),
                           "rho_max": _finite(float(radius.max())), "t_rho_max": float(s["t"][k]),
                           "min_real": _finite(float(low.min())), "radius": [_finite(float(x)) for x in radius],
                           "wall_s": time.perf_counter() - t0}
    except (RuntimeError, FloatingPointError, ValueError) as exc:  # a non-finite state: eigvals fails
        row["spectral"] = {"stretch_s": stretch.horizon, "every": every, "error": f"{type(exc).__name__}: {exc}",
                           "rho_max": None, "min_real": None, "wall_s": time.perf_counter() - t0}
    return row


def compare(entry: dict, names: list[str], reference: tuple[str, float]) -> None:
    """Adds each row's change vs h/2 (same scheme) and vs the reference row, and the per-scheme summary."""
    runs = entry["runs"]
    by = {(r["integrator"], r["dt"]): r for r in runs}
    ref = by.get(reference)
    for r in runs:
        half = by.get((r["integrator"], r["dt"] / 2))
        if half is None:
            half = next((by[(r["integrator"], d)] for i, d in sorted(by, key=lambda x: -x[1])
                         if i == r["integrator"] and d < r["dt"] * (1 - 1e-9)), None)
        if half is not None:
            r["change_vs_half"], r["max_change_vs_half"], r["worst_vs_half"] = changes(r, half, names)
            r["half_dt"] = half["dt"]
            r["converged"] = r["max_change_vs_half"] is not None and r["max_change_vs_half"] < TOLERANCE
        else:
            r.update(change_vs_half=None, max_change_vs_half=None, worst_vs_half=None, half_dt=None, converged=None)
        if ref is not None and r is not ref:
            r["change_vs_ref"], r["max_change_vs_ref"], r["worst_vs_ref"] = changes(r, ref, names)
            r["matches_reference"] = r["max_change_vs_ref"] is not None and r["max_change_vs_ref"] < TOLERANCE
        else:
            r.update(change_vs_ref=None, max_change_vs_ref=None, worst_vs_ref=None,
                     matches_reference=None if ref is None else True)
    summary = {}
    for scheme in dict.fromkeys(r["integrator"] for r in runs):
        rows = sorted((r for r in runs if r["integrator"] == scheme), key=lambda r: r["dt"])  # finest first
        match = conv = None
        for r in rows:  # the coarsest step from which every finer one also matches
            if not r["matches_reference"]:
                break
            match = r
        for r in rows:
            if r["converged"] is False:
                break
            conv = r if r["converged"] else conv
        stable = [r for r in rows if "error" not in r["spectral"] and not r["diverged"]
                  and (r["spectral"]["min_real"] is None or r["spectral"]["min_real"] >= -1)]
        summary[scheme] = {"coarsest_matching_dt": match and match["dt"],
                           "matching_rollout_s_per_sim_s": match and match["rollout_s_per_sim_s"],
                           "coarsest_converged_dt": conv and conv["dt"],
                           "coarsest_flip_free_dt": max((r["dt"] for r in stable), default=None)}
    entry["summary"] = summary


def measure(args, save):
    torch.set_num_threads(THREADS)
    quick = args.quick
    schemes = tuple(args.schemes.split(",")) if args.schemes else SCHEMES
    names = tuple(args.scenarios.split(",")) if args.scenarios else SCENARIOS
    bad = [s for s in schemes if s not in ALL_SCHEMES]
    if bad:
        raise SystemExit(f"unknown scheme(s) {bad}; choose from {', '.join(ALL_SCHEMES)}")
    given = tuple(float(x) for x in args.steps.split(",")) if args.steps else None
    steps = {s: tuple(sorted(given or (QUICK_STEPS if quick else STEPS[s]), reverse=True)) for s in schemes}
    for h in {h for hs in steps.values() for h in hs}:
        ratio = CONTROL_DT / h
        if not (h > 0 and abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1):
            raise SystemExit(f"step {h} s does not divide the control period {CONTROL_DT} s")
    ref_scheme = "rk4" if "rk4" in schemes else schemes[0]
    reference = (ref_scheme, min(steps[ref_scheme]))
    horizon_cap = args.horizon or (QUICK_HORIZON if quick else None)
    t_start = time.perf_counter()

    config = validate(compose())
    exp = build_experiment(config)
    groups = {"conf": (exp, config["timing"], conf_controllers(config, exp))}
    out = {"meta": {"quick": quick, "env": harness.machine_info(), "notes": [],
                    "method": {"threads": THREADS, "dtype": "float64", "control_dt": CONTROL_DT, "steps": steps,
                               "schemes": list(schemes), "scenarios": list(names), "reference": list(reference),
                               "tolerance": TOLERANCE, "floors": FLOORS, "spectral_stretch_s": STRETCH,
                               "spectral_every": args.every, "horizon_cap_s": horizon_cap, "compile": False}},
           "groups": {"conf": group_info(exp, config["timing"], "conf/ (train.yaml defaults)")}, "scenarios": {}}
    if args.run_dir:
        rexp, rcfg, rctrls, notes = run_controllers(Path(args.run_dir), config)
        groups["run"] = (rexp, rcfg["timing"], rctrls)
        out["groups"]["run"] = group_info(rexp, rcfg["timing"], str(args.run_dir))
        out["meta"]["notes"] += notes
    wanted = set(args.controllers.split(",")) if args.controllers else None

    for sc_name in names:
        scenario, own = scenario_of(sc_name, horizon_cap)
        sc_out = out["scenarios"][sc_name] = {"horizon": scenario.horizon, "own_horizon": own, "step": scenario.step,
                                              "coupling": scenario.coupling, "headline": headline(scenario),
                                              "reference": {"integrator": reference[0], "dt": reference[1]},
                                              "controllers": {}}
        for group, (gexp, _timing, ctrls) in groups.items():
            if not scenario_applies(scenario.robot, gexp.robot.name):
                out["meta"]["notes"].append(f"{sc_name} is defined for {scenario.robot}, not the {group} group's "
                                            f"{gexp.robot.name}: skipped")
                continue
            defaults = out["groups"][group]["defaults"]
            for name, (ctrl, description) in ctrls.items():
                if wanted and name not in wanted:
                    continue
                entry = sc_out["controllers"][name] = {"group": group, "description": description, "runs": []}
                for scheme in schemes:
                    warm = dataclasses.replace(scenario, horizon=WARMUP, coupling=False)
                    evaluate_scenario(warm, gexp.plant, {"c": ctrl}, dt=steps[scheme][0], control_dt=gexp.control_dt,
                                      integrator=scheme, compile=False)
                    for h in steps[scheme]:
                        row = measure_one(scenario, gexp, ctrl, scheme, h, args.every)
                        row["default"] = [k for k, d in defaults.items() if d["integrator"] == scheme
                                          and math.isclose(d["dt"], h, rel_tol=1e-9)]
                        entry["runs"].append(row)
                        sp = row["spectral"]
                        print(f"[{sc_name}] {name:>12} {scheme:>13} h={h * 1e3:g} ms: rmse "
                              + "/".join(harness.fmt(v, ".4g") for v in row["metrics"]["rmse"])
                              + f" rho {harness.fmt(sp['rho_max'], '.4f')} min Re {harness.fmt(sp['min_real'], '.3f')}"
                              f" {row['wall_s']:.2f} s + {sp['wall_s']:.2f} s ({row['status']})", flush=True)
                compare(entry, sc_out["headline"], reference)
                out["meta"]["elapsed_s"] = time.perf_counter() - t_start
                save(out)
    out["meta"]["env"].update(loadavg_end=harness.load_check("end"),
                              fnn_torch_source_sha256_16_end=harness.source_digest())
    out["meta"]["elapsed_s"] = time.perf_counter() - t_start
    return out


# -- report --------------------------------------------------------------------------------------
def _pct(x, which=None) -> str:
    if x is None:
        return "undef." + (f" ({SHORT.get(which, which)})" if which else "")
    return f"{100 * x:.2g} %" + (f" ({SHORT.get(which, which)})" if which and which != "rmse" else "")


def _ms(dt) -> str:
    return "-" if dt is None else f"{dt * 1e3:g}"


def tables(result: dict) -> str:
    """Markdown: one table per scenario (rows controller x scheme x h) and the summary; for docs generators."""
    meta, groups = result["meta"], result.get("groups", {})
    f, text = harness.fmt, []
    for sc_name, sc in result.get("scenarios", {}).items():
        names, ref = sc["headline"], sc["reference"]
        dof = next((len(r["metrics"]["rmse"]) for c in sc["controllers"].values() for r in c["runs"]), 0)
        cols = [(m, j) for m in names for j in range(dof)]
        head = ["controller", "scheme", "h ms", "default", *[f"{SHORT[m]} j{j}" for m, j in cols],
                "vs h/2", "conv.", f"vs ref ({ref['integrator']} {_ms(ref['dt'])} ms)", "ρ max", "min Re λ",
                "s / rollout"]
        rows = []
        for cname, c in sc["controllers"].items():
            for r in c["runs"]:
                cells = ["diverged" if r["diverged"] else f(r["metrics"][m][j], ".4g", none="n/a") for m, j in cols]
                sp = r["spectral"]
                rows.append([cname, r["integrator"], _ms(r["dt"]), ", ".join(r.get("default") or []), *cells,
                             "-" if r.get("half_dt") is None else _pct(r["max_change_vs_half"], r["worst_vs_half"]),
                             {True: "yes", False: "**no**", None: "-"}[r.get("converged")],
                             "ref" if r.get("matches_reference") and r.get("change_vs_ref") is None else
                             "-" if r.get("change_vs_ref") is None else _pct(r["max_change_vs_ref"], r["worst_vs_ref"]),
                             f(sp.get("rho_max"), ".4f"),
                             (lambda v: f(v, ".3f") if v is None or v >= -1 else f"**{v:.3f}**")(sp.get("min_real")),
                             f(r["rollout_s"], ".2f")])
        text += [f"### {sc_name} ({f(sc['horizon'], 'g')} s"
                 + ("" if sc["horizon"] == sc.get("own_horizon", sc["horizon"]) else
                    f" of its {f(sc['own_horizon'], 'g')} s") + ")", "",
                 harness.markdown(head, rows, left=4), ""]
    rows = []
    for sc_name, sc in result.get("scenarios", {}).items():
        for cname, c in sc["controllers"].items():
            for scheme, s in c.get("summary", {}).items():
                is_ref = [scheme, s["coarsest_matching_dt"]] == [sc["reference"]["integrator"], sc["reference"]["dt"]]
                rows.append([sc_name, cname, scheme, _ms(s["coarsest_matching_dt"]) + (" (ref)" if is_ref else ""),
                             f(s["matching_rollout_s_per_sim_s"], ".2f"), _ms(s["coarsest_converged_dt"]),
                             _ms(s["coarsest_flip_free_dt"])])
    if rows:
        text += ["### Summary", "", "Per scheme: the coarsest step h from which every finer step measured stays "
                 f"within {100 * meta['method']['tolerance']:g} % of the reference (finest RK4) on every headline "
                 "metric, its cost (rollout s per simulated s), the coarsest step that changes < 1 % at h/2, and the "
                 "coarsest step with no real eigenvalue below -1 (no flip) over the first "
                 f"{meta['method']['spectral_stretch_s']:g} s.", "",
                 harness.markdown(["scenario", "controller", "scheme", "h within 1 % of ref (ms)", "s / sim s",
                                   "h converged (ms)", "h flip-free (ms)"], rows, left=3), ""]
    text += _verdicts(result) + [""]
    for g, info in groups.items():
        d = info["defaults"]
        text.append(f"- group **{g}** ({info['source']}): {info['robot']}, {info['plant_mode']} plant, control period "
                    f"{_ms(info['control_dt'])} ms, ZOH derivative flip limit {f(info.get('flip_limit'), '.3g')} "
                    f"{info.get('flip_limit_unit', '')}; defaults: train {d['train']['integrator']} "
                    f"{_ms(d['train']['dt'])} ms, eval {d['eval']['integrator']} {_ms(d['eval']['dt'])} ms")
    return "\n".join(text)


def _verdicts(result: dict) -> list[str]:
    """One line per group default (train, eval): where it is within tolerance of the reference, where not."""
    lines = []
    for g, info in result.get("groups", {}).items():
        for use, d in info["defaults"].items():
            ok, bad, itself = [], [], []
            for sc_name, sc in result.get("scenarios", {}).items():
                for cname, c in sc["controllers"].items():
                    row = next((r for r in c["runs"] if c["group"] == g and use in (r.get("default") or [])), None)
                    if row is None:
                        continue
                    if row["change_vs_ref"] is None and row["matches_reference"]:
                        itself.append(f"{cname}/{sc_name}")
                    elif row["matches_reference"]:
                        ok.append(f"{cname}/{sc_name}")
                    else:
                        bad.append(f"{cname}/{sc_name} ({_pct(row['max_change_vs_ref'], row['worst_vs_ref'])})")
            if itself:
                lines.append(f"- {g} {use} default ({d['integrator']} {_ms(d['dt'])} ms): is the reference "
                             f"(unchecked) for {len(itself)} case(s)")
            if ok or bad:
                lines.append(f"- {g} {use} default ({d['integrator']} {_ms(d['dt'])} ms): within "
                             f"{100 * result['meta']['method']['tolerance']:g} % of the reference for "
                             f"{len(ok)}/{len(ok) + len(bad)}" + (f"; not for {', '.join(bad)}" if bad else ""))
    return lines


def report(result: dict) -> str:
    meta, env = result["meta"], result["meta"]["env"]
    load = lambda a: "/".join(f"{x:.2f}" for x in a or ())
    steps = meta["method"]["steps"]
    steps = steps if isinstance(steps, dict) else {s: steps for s in meta["method"]["schemes"]}
    text = ["Convergence in the integration step: " + "; ".join(
                f"{s} at h = {', '.join(_ms(h) for h in hs)} ms" for s, hs in steps.items())
            + f", control period "
            f"{_ms(meta['method']['control_dt'])} ms (ZOH), {meta['method']['threads']} torch thread, float64, eager; "
            f"load average {load(env.get('loadavg_start'))} -> {load(env.get('loadavg_end'))} on "
            f"{env.get('os_cpu_count')} cores; {harness.fmt(meta.get('elapsed_s'), '.0f')} s in all"
            f"{' (--quick)' if meta.get('quick') else ''}. Headline metrics: rmse [rad] (os: overshoot [%], "
            "ts: settling time [s], ci: coupling index); 'vs h/2' and 'vs ref': the worst relative change over "
            "headline metrics and joints (the metric named when not rmse); ρ max, min Re λ: the one-step Jacobian "
            f"over the first {meta['method']['spectral_stretch_s']:g} s (bold: < -1, a flip).", "", tables(result)]
    rows = [r for sc in result.get("scenarios", {}).values() for c in sc["controllers"].values() for r in c["runs"]]
    busy = [r for r in rows if (r.get("foreign_cores") or 0) > CONTENDED]
    if busy:
        text.append(f"- timing: {len(busy)} of {len(rows)} rollouts ran while other processes used > {CONTENDED:g} "
                    "core(s): their seconds are inflated; compare costs on a quiet machine")
    text += [f"- note: {n}" for n in meta.get("notes", [])]
    return "\n".join(text)


if __name__ == "__main__":
    os.environ.setdefault("HYDRA_FULL_ERROR", "1")
    sys.exit(harness.main("convergence", __doc__, measure, report, [
        (("--run-dir",), {"help": "a train run dir: add every controller of that run (its own config and plant)"}),
        (("--scenarios",), {"help": f"comma list (default {','.join(SCENARIOS)}; also case2_decoupling)"}),
        (("--schemes",), {"help": f"comma list (default {','.join(SCHEMES)}; also euler)"}),
        (("--steps",), {"help": "comma list of integration steps in s for every scheme (default rk4 2e-3,1e-3,5e-4, "
                                   "the Euler schemes also 2.5e-4; --quick 2e-3,1e-3)"}),
        (("--horizon",), {"type": float, "help": "s, caps every scenario's horizon (--quick: 2)"}),
        (("--every",), {"type": int, "default": EVERY, "help": f"control steps between Jacobians ({EVERY})"}),
        (("--controllers",), {"help": "comma list of controller names to keep (e.g. pid_kd0.3,run/fnn)"})]))
