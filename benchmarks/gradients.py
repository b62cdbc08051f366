#!/usr/bin/env python
"""Stage-2 BPTT gradients against the BPTT window: are they bounded? (issue "Bounded gradients, measured")

Case: conf/train.yaml as composed (Hydra's compose API): two_link, Table-2 servo plant, task/default (1 s horizon
= 500 control steps, B = 24 references of the scenario families on randomized plants), trainer/default (its dt,
integrator, loss and effort weight: 2 ms RK4, relative loss when this was written). With --run-dir: the run's own
.hydra/config.yaml and its checkpoints (see ``run_config``). One thread, float64.
1. |g| = ||∇_w L||_2 of the training loss (training.closed_loop_loss, trainer.loss, trainer.effort_weight) w.r.t.
   every trainable weight of (a) the FN-GS inside the proposed controller, (b) the tuned PID baseline and (c) the
   fuzzy gain-scheduled PID baseline (its configured integral form and, at the initial weights, the paper's
   positional K_i ∫e when that is not the configured one), for
   truncate_every = 25, 50, 100, 250, 500 control steps and full BPTT (None), each a fresh rollout of
   rollout.simulate with the trainer's rollout options (stages.rollout_options, compile off). The batches are
   stage 2's own (stages._training_set, epochs 0 .. N-1: seed offset 0 for the FN-GS, each baseline's own).
   |g| is what training's clip (trainer.clip) sees and TensorBoard logs as <name>/grad_norm.
2. At the initial weights (what train.py starts stage 2 from: the config's gains; the FF-NN: without --run-dir
   fitted by stages.train_ffnn exactly as stage 1 of a fresh run, same seed and iterations, into a throwaway run
   dir; with --run-dir the run's ffnn.pt) and, with --run-dir, at the trained weights (rundir.load_controllers).
3. cos(g_K, g_full) of each window against full BPTT (the converged reference), and on the first batch full BPTT
   with RK4 at half the step against the trainer's integrator (a check that the reference itself converged).
4. The one-step closed-loop Jacobian (rollout.spectral_radii, every 10 control steps) along each batch: max
   spectral radius, the fraction of sampled instants with rho > 1 (and > 1.01: an integrator's pole sits at ~1),
   the most negative real eigenvalue (< -1: a flip, Nyquist-frequency, instability).
5. Summary per weights set: max over windows of median |g| FN-GS / median |g| PID (target <= 10; FN-GS and PID
   draw different batches, so medians are compared, not batches); whether full BPTT is finite on every batch.
Full run (not --quick): also a 2 s horizon (twice task.horizon) on the first batch, windows 25, 100, 500, full.
--quick: 1 batch, no 2 s variant (about 1.5 min per weights set on one core).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import harness
import torch

from fnn_torch.control.registry import CONTROLLERS, build_pid, controller_spec
from fnn_torch.learn.training import closed_loop_loss
from fnn_torch.run import stages
from fnn_torch.run.config import validate
from fnn_torch.run.experiment import build_experiment
from fnn_torch.run.rundir import RUN_SECTIONS, RunDir, load_controllers, read_run_dir
from fnn_torch.run.serialization import kind_of
from fnn_torch.schema import ConfigError
from fnn_torch.sim.rollout import SimulationError, simulate, spectral_radii

WINDOWS = (25, 50, 100, 250, 500, None)  # control steps between detaches; None = full BPTT
LONG_WINDOWS = (25, 100, 500, None)  # of the 2 s variant
SEED_OFFSETS = {"fngs": 0, "pid": CONTROLLERS["pid"].tuned.seed_offset,  # stages: the main controller's epochs,
                "fgs_pid": CONTROLLERS["fgs_pid"].tuned.seed_offset,      # the PID baseline's, the fuzzy PID's
                "fgs_pid_positional": CONTROLLERS["fgs_pid"].tuned.seed_offset}
SPECTRAL_EVERY = 10  # control steps between sampled Jacobians
RATIO_TARGET = 10.0  # max over windows of median |g| FN-GS / median |g| PID
NAMES = {"fngs": "FN-GS", "pid": "PID", "fgs_pid": "fuzzy PID", "fgs_pid_positional": "fuzzy PID, positional"}


def label(K) -> str:
    return "full" if K is None else str(K)


# -- the experiment ---------------------------------------------------------------------------------
def composed(overrides=()) -> dict:
    """conf/train.yaml composed with ``overrides``, resolved, as plain data (not validated)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(harness.ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def run_config(run_dir: Path) -> tuple[Path, dict, str]:
    """(checkpoint dir, validated config, what was validated) of a train run dir, from its .hydra/config.yaml.

    The whole config is validated when it can be (the schema gives keys added since an old run their former
    behaviour as defaults); else only what this benchmark reads (rundir.RUN_SECTIONS, task, scenario, seed).
    """
    ckpt_dir, cfg = read_run_dir(Path(run_dir))
    cfg.pop("hydra", None)
    try:
        return ckpt_dir, validate(cfg), "the whole config"
    except ConfigError as exc:
        sections = [*RUN_SECTIONS, "task", "scenario"]
        checked = validate(cfg, sections=sections)
        return ckpt_dir, {**{k: checked[k] for k in sections}, "seed": cfg["seed"]}, (
            f"{', '.join(sections)} only (the whole config failed: {exc})")



def experiment(config: dict):
    torch.manual_seed(config["seed"])
    config = {**config, "trainer": {**config["trainer"], "progress": False}, "dtype": "float64", "device": "cpu"}
    return build_experiment(config)


class _NullWriter:
    def add_scalar(self, *args, **kwargs):
        pass

    def flush(self):
        pass


def fitted_ffnn(exp):
    """Stage 1 of a fresh run (stages.train_ffnn: same samples, seed and iterations) into a throwaway run dir."""
    with tempfile.TemporaryDirectory(prefix="fnn_gradients_") as d, \
            RunDir(Path(d), exp.config, exp.nominal.fingerprint()) as run, contextlib.redirect_stdout(io.StringIO()):
        return stages.train_ffnn(exp, run, _NullWriter(), run.open(False, False))


def weight_sets(exp, ckpt_dir: Path | None):
    """[(weights, {"fngs": (controller, trainable), "pid": (controller, trainable)}), ...] and the FF-NN's source."""
    config = exp.config
    name = config["controller"]["name"]
    spec = controller_spec(name)
    if spec.kind != "fngs":
        raise ConfigError(f"controller {name} has no FN-GS to measure; this benchmark is for controller=fnn")
    if ckpt_dir is None:
        ffnn, source = fitted_ffnn(exp), f"fitted: stages.train_ffnn, {config['trainer']['ffnn']['iterations']} its"
    else:
        from fnn_torch.run.checkpoint import load_controller

        ffnn = load_controller(ckpt_dir / "ffnn.pt", kind="ffnn", robot=exp.nominal.fingerprint(), dof=exp.dof)
        source = f"run checkpoint {ckpt_dir / 'ffnn.pt'}"
    ffnn.requires_grad_(False)
    initial = exp.build_controller(name, config["controller"], ffnn)
    pid = build_pid(config["baselines"]["pid"], exp.nominal, exp.plant.mode, exp.control_dt, servo=exp.plant.servo)
    fgs = config["baselines"]["fgs_pid"]
    fuzzy = {"fgs_pid": exp.build_controller("fgs_pid", fgs)}  # the configured form, and the paper's own law
    if fgs["integral"] != "positional":
        fuzzy["fgs_pid_positional"] = exp.build_controller("fgs_pid", {**fgs, "integral": "positional"})
    sets = [("initial", {"fngs": initial, "pid": (pid, pid), **fuzzy})]
    if ckpt_dir is not None:
        found = load_controllers(ckpt_dir, exp)
        main = found[name]
        main.requires_grad_(True)
        for m in main.modules():
            if kind_of(m) == "ffnn":
                m.requires_grad_(False)
        fngs = next(m for m in main.modules() if kind_of(m) == spec.kind)
        trained = {"fngs": (main, fngs), "pid": (found["pid"], found["pid"])}
        if "fgs_pid" in found:
            trained["fgs_pid"] = (found["fgs_pid"], found["fgs_pid"])
        sets.append(("trained", trained))
    return sets, source


# -- measuring --------------------------------------------------------------------------------------
def _params(trainable) -> list[tuple[str, torch.nn.Parameter]]:
    return [(n, p) for n, p in trainable.named_parameters() if p.requires_grad]


def gradient(plant, controller, trainable, ref, options: dict, seed: int, loss_kw: dict, **override) -> tuple:
    """(record, flat gradient or None) of one rollout + backward."""
    named = _params(trainable)
    t0 = time.perf_counter()
    try:
        traj = simulate(plant, controller, ref, seed=seed, **{**options, **override})
        loss = closed_loop_loss(traj, **loss_kw)
        grads = torch.autograd.grad(loss, [p for _, p in named], allow_unused=True)
    except SimulationError as exc:
        return {"error": f"SimulationError: {exc}", "finite": False, "wall_s": time.perf_counter() - t0}, None
    grads = [torch.zeros_like(p) if g is None else g for (_, p), g in zip(named, grads)]
    flat = torch.cat([g.detach().flatten() for g in grads]).double()
    finite = bool(torch.isfinite(flat).all()) and math.isfinite(float(loss.detach()))
    fin = lambda x: x if math.isfinite(x) else None  # noqa: E731 (JSON has no NaN)
    rec = {"loss": fin(float(loss.detach())), "norm": fin(float(flat.norm())), "finite": finite,
           "param_norms": {n: fin(float(g.norm())) for (n, _), g in zip(named, grads)},
           "wall_s": time.perf_counter() - t0}
    return rec, flat if finite else None


def cosine(a, b):
    if a is None or b is None:
        return None
    den = float(a.norm() * b.norm())
    return float(a @ b) / den if den > 0 else None


def spectral(plant, controller, ref, options: dict, families: list[str] | None) -> dict:
    t0 = time.perf_counter()
    with torch.no_grad():
        out = spectral_radii(plant, controller, ref, dt=options["dt"], control_dt=options["control_dt"],
                             integrator=options["integrator"], every=SPECTRAL_EVERY)
    rho, low, t = out["radius"], out["min_real"], out["t"]  # (K, B), (K, B), (K,)
    k, b = divmod(int(rho.argmax()), rho.shape[1])
    rec = {"samples": int(rho.numel()), "radius_max": float(rho.max()), "t_of_max": float(t[k]), "element_of_max": b,
           "frac_radius_gt_1": float((rho > 1).double().mean()), "frac_radius_gt_1.01": float((rho > 1.01).double()
                                                                                               .mean()),
           "min_real": float(low.min()) if bool(torch.isfinite(low).any()) else None,  # inf: no real eigenvalue
           "frac_min_real_lt_-1": float((low < -1).double().mean()),
           "element_radius_max": rho.amax(0).tolist(), "element_min_real": [x if math.isfinite(x) else None
                                                                             for x in low.amin(0).tolist()],
           "wall_s": time.perf_counter() - t0}
    if families:
        rec["by_family"] = {}
        for i, fam in enumerate(families):
            cols = list(range(i, rho.shape[1], len(families)))
            r, lo = rho[:, cols], low[:, cols]
            rec["by_family"][fam] = {"radius_max": float(r.max()), "frac_radius_gt_1": float((r > 1).double().mean()),
                                     "min_real": float(lo.min()) if bool(torch.isfinite(lo).any()) else None}
    return rec


def measure_controller(exp, which: str, controller, trainable, batches: int, windows, options: dict, loss_kw: dict,
                       rk4_check: bool, with_spectral: bool) -> dict:
    """Every window's gradient on ``batches`` stage-2 batches of ``which`` (a key of :data:`NAMES`)."""
    config, task = exp.config, exp.config["task"]
    plant_for_epoch, reference_for_epoch = stages._training_set(exp, SEED_OFFSETS[which])
    mix = task["reference"]["kind"] == "scenario_mix" and task["protocol"] != "paper"
    families = list(task["reference"]["families"]) if mix else None
    named = _params(trainable)
    out = {"controller": which, "trainable": type(trainable).__name__,
           "parameters": {n: list(p.shape) for n, p in named}, "n_parameters": sum(p.numel() for _, p in named),
           "seed_offset": SEED_OFFSETS[which], "batches": []}
    for epoch in range(batches):
        plant, ref = plant_for_epoch(epoch), reference_for_epoch(epoch)
        batch = {"epoch": epoch, "seed": config["seed"] * 100_003 + SEED_OFFSETS[which] + epoch,
                 "shape": list(ref.q.shape), "windows": {}}
        grads = {}
        for K in windows:
            rec, grads[label(K)] = gradient(plant, controller, trainable, ref, options, epoch, loss_kw,
                                            truncate_every=K)
            batch["windows"][label(K)] = rec
            print(f"  {NAMES[which]} epoch {epoch} window {label(K)}: |g| = {harness.fmt(rec.get('norm'))} "
                  f"({rec['wall_s']:.1f} s)", flush=True)
        full = grads.get("full")
        for K in windows:
            batch["windows"][label(K)]["cosine_to_full"] = cosine(grads[label(K)], full)
        losses = [r["loss"] for r in batch["windows"].values() if r.get("loss") is not None]
        batch["loss"] = batch["windows"].get("full", {}).get("loss")
        batch["loss_spread"] = max(losses) - min(losses) if losses else None  # the forward is one and the same
        if rk4_check and epoch == 0:
            rec, g = gradient(plant, controller, trainable, ref, options, epoch, loss_kw, truncate_every=None,
                              integrator="rk4", dt=options["dt"] / 2)
            rec.update(integrator="rk4", dt=options["dt"] / 2, cosine_to_full=cosine(g, full),
                       norm_over_full=(rec["norm"] / batch["windows"]["full"]["norm"]
                                       if rec.get("norm") and batch["windows"].get("full", {}).get("norm") else None))
            batch["rk4_check"] = rec
            print(f"  {NAMES[which]} epoch {epoch} RK4 dt/2 full: |g| = {harness.fmt(rec.get('norm'))}, cos to "
                  f"{options['integrator']} dt = {harness.fmt(rec['cosine_to_full'], '.6f')}", flush=True)
        if with_spectral:
            batch["spectral"] = spectral(plant, controller, ref, options, families)
            print(f"  {NAMES[which]} epoch {epoch} spectral radius max {batch['spectral']['radius_max']:.4f}, "
                  f"min real {harness.fmt(batch['spectral']['min_real'], '.4f')}", flush=True)
        out["batches"].append(batch)
    out["summary"] = summarize(out, windows)
    return out


def _median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def summarize(res: dict, windows) -> dict:
    per = lambda key, K: [b["windows"][label(K)].get(key) for b in res["batches"]]  # noqa: E731
    s = {"median_norm": {label(K): _median(per("norm", K)) for K in windows},
         "max_norm": {label(K): max((x for x in per("norm", K) if x is not None), default=None) for K in windows},
         "median_cosine_to_full": {label(K): _median(per("cosine_to_full", K)) for K in windows},
         "min_cosine_to_full": {label(K): min((x for x in per("cosine_to_full", K) if x is not None), default=None)
                                for K in windows},
         "all_finite": {label(K): all(per("finite", K)) for K in windows},
         "median_loss": _median([b["loss"] for b in res["batches"]])}
    s["full_bptt_finite"] = s["all_finite"].get("full")
    spec = [b["spectral"] for b in res["batches"] if "spectral" in b]
    if spec:
        n = sum(x["samples"] for x in spec)
        lows = [x["min_real"] for x in spec if x["min_real"] is not None]
        s["spectral"] = {"radius_max": max(x["radius_max"] for x in spec),
                         "frac_radius_gt_1": sum(x["frac_radius_gt_1"] * x["samples"] for x in spec) / n,
                         "frac_radius_gt_1.01": sum(x["frac_radius_gt_1.01"] * x["samples"] for x in spec) / n,
                         "min_real": min(lows) if lows else None,
                         "frac_min_real_lt_-1": sum(x["frac_min_real_lt_-1"] * x["samples"] for x in spec) / n}
        if "by_family" in spec[0]:
            s["spectral"]["by_family"] = {
                fam: {"radius_max": max(x["by_family"][fam]["radius_max"] for x in spec),
                      "min_real": min((x["by_family"][fam]["min_real"] for x in spec
                                       if x["by_family"][fam]["min_real"] is not None), default=None)}
                for fam in spec[0]["by_family"]}
    return s


def ratios(fngs: dict, pid: dict, windows) -> dict:
    a, b = fngs["summary"]["median_norm"], pid["summary"]["median_norm"]
    per = {label(K): (a[label(K)] / b[label(K)] if a[label(K)] is not None and b[label(K)] else None)
           for K in windows}
    vals = [v for v in per.values() if v is not None]
    worst = max(vals) if len(vals) == len(per) else None  # a missing window: no verdict
    return {"fngs_over_pid": per, "max_over_windows": worst, "target": RATIO_TARGET,
            "pass": None if worst is None else worst <= RATIO_TARGET,
            "full_bptt_finite": bool(fngs["summary"]["full_bptt_finite"] and pid["summary"]["full_bptt_finite"])}


def measure(args, save):
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    quick = args.quick
    batches = args.batches or (1 if quick else 4)
    if args.run_dir:
        ckpt_dir, config, validated = run_config(args.run_dir)
        source = str(Path(args.run_dir).resolve() / ".hydra" / "config.yaml")
    else:
        ckpt_dir, config, validated = None, validate(composed()), "the whole config"
        source = "conf/train.yaml (hydra compose, no overrides)"
    exp = experiment(config)
    options = {**stages.rollout_options(exp, False), "truncate_every": None}
    timing = options.pop("timing")  # simulate's keyword form of it: plain numbers in the JSON
    options.update(dt=timing.dt, control_dt=timing.control_dt, integrator=timing.integrator)
    loss_kw = {"loss": config["trainer"]["loss"], "effort_weight": config["trainer"]["effort_weight"]}
    steps = round(config["task"]["horizon"] / exp.control_dt)
    out = {"meta": {"benchmark": "gradients", "quick": quick, "doc": __doc__,
                    "env": harness.machine_info(),
                    "config_source": source, "run_dir": str(args.run_dir) if args.run_dir else None,
                    "validated": validated, "batches": batches, "timing": {}},
           "config": exp.config,
           "method": {"windows": list(WINDOWS), "windows_note": "control steps between detaches "
                      "(rollout.simulate truncate_every); null = full BPTT", "horizon_s": config["task"]["horizon"],
                      "control_steps": steps, "batch": config["task"]["batch"], "rollout_options": options,
                      "loss": loss_kw, "clip": config["trainer"]["clip"], "dtype": "float64", "threads": 1,
                      "spectral_every": SPECTRAL_EVERY, "seed_offsets": SEED_OFFSETS,
                      "rk4_check": {"integrator": "rk4", "dt": options["dt"] / 2, "batches": "the first"},
                      "protocol": config["task"]["protocol"],
                      "gradient": "L2 norm over every trainable weight (requires_grad) of the FN-GS / the PID"},
           "sets": [], "summary": {}}
    print(f"[setup] {source}; {batches} batch(es) per controller", flush=True)
    sets, ffnn_source = weight_sets(exp, ckpt_dir)
    out["meta"]["ffnn"] = ffnn_source
    out["meta"]["timing"]["setup_s"] = time.perf_counter() - t_start  # config, experiment, FF-NN, checkpoints
    elapsed = lambda: time.perf_counter() - t_start  # noqa: E731
    for weights, ctrls in sets:
        results = {}
        for which, (controller, trainable) in ctrls.items():
            print(f"[{weights} {NAMES[which]}]", flush=True)
            t0 = time.perf_counter()
            res = measure_controller(exp, which, controller, trainable, batches, WINDOWS, options, loss_kw,
                                     rk4_check=True, with_spectral=True)
            res.update(weights=weights, wall_s=time.perf_counter() - t0)
            out["sets"].append(res)
            results[which] = res
            out["meta"]["timing"]["elapsed_s"] = elapsed()
            save(out)
        out["summary"][weights] = ratios(results["fngs"], results["pid"], WINDOWS)
    if not quick and config["task"]["protocol"] != "paper":  # the 2 s variant: the first batch, fewer windows
        long_exp = dataclasses.replace(exp, config={**exp.config, "task": {**exp.config["task"],
                                                                           "horizon": 2 * config["task"]["horizon"]}})
        out["long_horizon"] = {"horizon_s": 2 * config["task"]["horizon"], "windows": list(LONG_WINDOWS),
                               "batches": 1, "sets": [], "summary": {}}
        for weights, ctrls in sets:
            results = {}
            for which, (controller, trainable) in ctrls.items():
                print(f"[{weights} {NAMES[which]}, {2 * config['task']['horizon']:g} s]", flush=True)
                t0 = time.perf_counter()
                res = measure_controller(long_exp, which, controller, trainable, 1, LONG_WINDOWS, options, loss_kw,
                                         rk4_check=False, with_spectral=False)
                res.update(weights=weights, wall_s=time.perf_counter() - t0)
                out["long_horizon"]["sets"].append(res)
                results[which] = res
                out["meta"]["timing"]["elapsed_s"] = elapsed()
                save(out)
            out["long_horizon"]["summary"][weights] = ratios(results["fngs"], results["pid"], LONG_WINDOWS)
    out["meta"]["timing"]["elapsed_s"] = elapsed()
    out["meta"]["env"].update(loadavg_end=harness.load_check("end"),
                              fnn_torch_source_sha256_16_end=harness.source_digest())
    return out


# -- report -----------------------------------------------------------------------------------------
def _tables(sets: list, summary: dict, windows: list, f) -> list[str]:
    labels = [label(K) for K in windows]
    head = ["controller", "weights", *labels, "loss (median)"]
    rows = [[NAMES[r["controller"]], r["weights"], *[f(r["summary"]["median_norm"][k]) for k in labels],
             f(r["summary"]["median_loss"], ".4g")] for r in sets]
    rows += [["FN-GS / PID", w, *[f(s["fngs_over_pid"][k], ".2f") for k in labels], ""] for w, s in summary.items()]
    text = [harness.markdown(head, rows, left=2), ""]
    cos = lambda s, k: f"{f(s['median_cosine_to_full'][k], '.3f')} ({f(s['min_cosine_to_full'][k], '.3f')})"  # noqa: E731
    rows = [[NAMES[r["controller"]], r["weights"], *[cos(r["summary"], k) for k in labels]] for r in sets]
    text += ["cos(g_window, g_full), median (min) over batches:", "",
             harness.markdown(["controller", "weights", *labels], rows, left=2), ""]
    return text


def tables(out) -> str:
    """Markdown: the norm, cosine and spectral tables, the integrator check, the 2 s variant and the verdicts; from
    the JSON alone (for docs generators)."""
    meta, m, f = out["meta"], out["method"], harness.fmt
    o = m["rollout_options"]
    text = [f"Stage-2 BPTT gradient norm ||grad_w L|| (median over {meta['batches']} batch(es) of B = {m['batch']}, "
            f"{m['horizon_s']:g} s = {m['control_steps']} control steps; {o['integrator']} dt = {o['dt'] * 1e3:g} ms, "
            f"control {o['control_dt'] * 1e3:g} ms; loss {m['loss']['loss']}; columns: truncate_every; "
            f"training clips at {m['clip']:g}){' (--quick)' if meta.get('quick') else ''}.",
            f"Config: {meta['config_source']}; FF-NN: {meta['ffnn']}.", ""]
    if meta.get("validated", "the whole config") != "the whole config":
        text += [f"- validated: {meta['validated']}", ""]
    text += _tables(out["sets"], out["summary"], m["windows"], f)
    rows = []
    for r in out["sets"]:
        s = r["summary"].get("spectral")
        if not s:
            continue
        fam = s.get("by_family", {})
        rows.append([NAMES[r["controller"]], r["weights"], f(s["radius_max"], ".4f"), f(s["frac_radius_gt_1"], ".3f"),
                     f(s["frac_radius_gt_1.01"], ".3f"), f(s["min_real"], ".4f"), f(s["frac_min_real_lt_-1"], ".3f"),
                     "; ".join(f"{k} {f(v['radius_max'], '.4f')} / {f(v['min_real'], '.3f')}" for k, v in fam.items())])
    if rows:
        text += [f"One-step closed-loop Jacobian along the same batches (every {m['spectral_every']} control steps):",
                 "",
                 harness.markdown(["controller", "weights", "max rho", "frac rho > 1", "frac rho > 1.01",
                                   "min real eig", "frac real < -1", "by family: max rho / min real"], rows, left=2),
                 ""]
    for r in out["sets"]:
        chk = next((b["rk4_check"] for b in r["batches"] if "rk4_check" in b), None)
        if chk:
            text.append(f"- RK4 dt = {chk['dt'] * 1e3:g} ms full BPTT, {NAMES[r['controller']]} {r['weights']}, "
                        f"first batch: |g| = {f(chk.get('norm'))} ({f(chk.get('norm_over_full'), '.4f')} x "
                        f"{o['integrator']} {o['dt'] * 1e3:g} ms), cos = {f(chk.get('cosine_to_full'), '.6f')}")
    long = out.get("long_horizon")
    if long and long["sets"]:
        text += ["", f"{long['horizon_s']:g} s horizon ({round(long['horizon_s'] / o['control_dt'])} control steps), "
                 "first batch:", ""]
        text += _tables(long["sets"], long["summary"], long["windows"], f)
    text.append("")
    for weights, s in out["summary"].items():
        verdict = {True: "PASS", False: "FAIL", None: "n/a"}[s["pass"]]
        worst = max((k for k, v in s["fngs_over_pid"].items() if v is not None),
                    key=lambda k: s["fngs_over_pid"][k], default=None)
        text.append(f"- **{weights} weights: max over windows of FN-GS / PID median |g| <= {s['target']:g}**: "
                    f"{verdict} ({f(s['max_over_windows'], '.2f')}, at window {worst}); full BPTT finite on every "
                    f"batch: {'yes' if s['full_bptt_finite'] else 'NO'}")
    return "\n".join(text)


def report(out) -> str:
    meta, env = out["meta"], out["meta"]["env"]
    load = lambda a: "/".join(f"{x:.2f}" for x in a or ())  # noqa: E731
    return tables(out) + (f"\n- {meta['timing'].get('elapsed_s', 0):.0f} s in all (setup "
                          f"{meta['timing'].get('setup_s', 0):.0f} s), {env.get('torch_num_threads')} torch thread; "
                          f"load average {load(env.get('loadavg_start'))} -> {load(env.get('loadavg_end'))} on "
                          f"{env.get('os_cpu_count')} cores")


if __name__ == "__main__":
    sys.exit(harness.main("gradients", __doc__, measure, report, [
        (("--run-dir",), {"type": Path, "help": "a train run dir: its config, and its checkpoints as trained weights"}),
        (("--batches",), {"type": int, "help": "stage-2 batches (epochs) per controller (4; --quick 1)"})]))
