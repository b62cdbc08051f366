#!/usr/bin/env python
"""The fuzzy PID baseline's integral: positional against incremental, and the clamp of the incremental state.

Why the clamp ``baselines.fgs_pid.integral_limit`` is what conf/controller/fgs_pid.yaml says, measured on stage 2's
own training batches of that baseline (stages._training_set with the fuzzy PID's seed offset, epochs 0 .. N-1: the
references of the scenario families and randomized plants it is tuned on, never an evaluation reference).

Case: conf/train.yaml as composed (two_link, Table-2 servo plant, task/default: 1 s = 500 control steps, B = 24;
timing.train: RK4 at 2 ms; trainer.loss), the fuzzy PID at its initial weights (conf/controller/fgs_pid.yaml's
ranges, kd_max auto), float64, one thread. For each variant: the training loss of a full-BPTT rollout and the
norm of its gradient w.r.t. every trainable weight (what the clip sees) per batch, and their means / maxima.
Variants: the paper's positional law (K_i ∫e) at the clamp 1 rad s, and the incremental form (z = ∫ K_i e dt,
clamped at integral_limit · K_p,min² / (max α · K_d,max)) at integral_limit in LIMITS. The configured value is
marked; the lowest mean loss among the incremental variants is the one the config should hold.
--quick: one batch, three limits.
"""

from __future__ import annotations

import math
import statistics
import sys
import time

import harness
import torch

from fnn_torch.control.registry import CONTROLLERS
from fnn_torch.learn.training import closed_loop_loss
from fnn_torch.run import stages
from fnn_torch.run.config import validate
from fnn_torch.run.experiment import build_experiment
from fnn_torch.sim.rollout import SimulationError, simulate

LIMITS = (1.0, 0.3, 0.1, 0.03, 0.01)  # rad s: integral_limit of the incremental form
QUICK_LIMITS = (1.0, 0.1, 0.03)
POSITIONAL_LIMIT = 1.0  # rad s: the positional law at the clamp the baseline had before the incremental form


def composed(overrides=()) -> dict:
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(harness.ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides))
    return validate(OmegaConf.to_container(cfg, resolve=True))


def variant(config: dict, batches: int, integral: str, limit: float) -> dict:
    section = {**config["baselines"]["fgs_pid"], "integral": integral, "integral_limit": limit}
    exp = build_experiment({**config, "dtype": "float64", "device": "cpu"})
    controller, trainable = exp.build_controller("fgs_pid", section)
    options = stages.rollout_options(exp, False)
    plant_for_epoch, reference_for_epoch = stages._training_set(exp, CONTROLLERS["fgs_pid"].tuned.seed_offset)
    params = [p for p in trainable.parameters() if p.requires_grad]
    rows = []
    for epoch in range(batches):
        t0 = time.perf_counter()
        try:
            traj = simulate(plant_for_epoch(epoch), controller, reference_for_epoch(epoch), seed=epoch, **options)
            loss = closed_loop_loss(traj, effort_weight=config["trainer"]["effort_weight"],
                                    loss=config["trainer"]["loss"])
            grads = torch.autograd.grad(loss, params)
            norm = float(torch.cat([g.flatten() for g in grads]).norm())
            row = {"epoch": epoch, "loss": float(loss.detach()), "grad_norm": norm if math.isfinite(norm) else None}
        except SimulationError as exc:
            row = {"epoch": epoch, "loss": None, "grad_norm": None, "error": str(exc)}
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        print(f"  {integral} {limit:g}: batch {epoch} loss {harness.fmt(row['loss'], '.4g')} |g| "
              f"{harness.fmt(row['grad_norm'])} ({row['wall_s']:.1f} s)", flush=True)
    losses = [r["loss"] for r in rows if r["loss"] is not None]
    norms = [r["grad_norm"] for r in rows]
    floor = trainable.integral_gain_floor.detach().tolist()
    return {"integral": integral, "integral_limit": limit, "batches": rows,
            "state_bound": [limit * f for f in floor] if integral == "incremental" else None,
            "mean_loss": statistics.mean(losses) if len(losses) == len(rows) else None,
            "max_grad_norm": None if None in norms else max(norms)}


def measure(args, save):
    torch.set_num_threads(1)
    config = composed()
    batches, limits = (1, QUICK_LIMITS) if args.quick else (3, LIMITS)
    out = {"meta": {"benchmark": "fgs_pid_clamp", "quick": args.quick, "doc": __doc__, "env": harness.machine_info(),
                    "batches": batches, "configured": {k: config["baselines"]["fgs_pid"][k]
                                                       for k in ("integral", "integral_limit")},
                    "loss": config["trainer"]["loss"], "timing": dict(config["timing"]["train"])},
           "variants": []}
    for integral, limit in (("positional", POSITIONAL_LIMIT), *(("incremental", v) for v in limits)):
        out["variants"].append(variant(config, batches, integral, limit))
        save(out)
    incremental = [v for v in out["variants"] if v["integral"] == "incremental" and v["mean_loss"] is not None]
    best = min(incremental, key=lambda v: v["mean_loss"]) if incremental else None
    out["best_incremental_limit"] = best and best["integral_limit"]
    out["meta"]["env"].update(loadavg_end=harness.load_check("end"))
    return out


def tables(out) -> str:
    meta, f = out["meta"], harness.fmt
    conf = meta["configured"]
    head = ["integral", "integral_limit [rad s]", "bound of z [rad]", *[f"loss, batch {b}" for b in
                                                                       range(meta["batches"])],
            "mean loss", "max gradient norm", ""]
    rows = []
    for v in out["variants"]:
        mark = "configured" if (v["integral"], v["integral_limit"]) == (conf["integral"], conf["integral_limit"]) \
            else ""
        bound = "/".join(f(x, ".3g") for x in v["state_bound"]) if v["state_bound"] else "-"
        rows.append([v["integral"], f(v["integral_limit"], "g"), bound, *[f(r["loss"], ".4g") for r in v["batches"]],
                     f(v["mean_loss"], ".4g"), f(v["max_grad_norm"]), mark])
    text = [f"Fuzzy PID at its initial weights on {meta['batches']} stage-2 training batch(es) of its own (B = 24, "
            f"1 s; RK4 {meta['timing']['dt'] * 1e3:g} ms; loss {meta['loss']}; full BPTT)"
            f"{' (--quick)' if meta.get('quick') else ''}:", "", harness.markdown(head, rows, left=1), "",
            "- lowest mean loss of the incremental form at integral_limit = "
            f"{f(out.get('best_incremental_limit'), 'g')} "
            f"rad s; configured: {conf['integral']}, {conf['integral_limit']:g} rad s"]
    return "\n".join(text)


if __name__ == "__main__":
    sys.exit(harness.main("fgs_pid_clamp", __doc__, measure, tables))
