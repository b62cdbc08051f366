"""The stages of a training run, each "resume or run": stage 1 (FF-NN), stage 2 (closed loop), logging.

A stage reads the run's progress (``last.pt``): a finished stage loads its checkpoint, a stage
stopped midway continues from the weights, optimizer and RNG state saved there, any other starts
afresh. TensorBoard's x-axis runs through the stages in order (:class:`Plan`): stage 1's
iterations, then the main controller's epochs, then the PID baseline's, then the fuzzy PID's.
Training seeds: epoch e of the main controller draws from ``seed·100003 + e``, the PID's from
``+ 50000 + e``, the fuzzy PID's from ``+ 70000 + e``; the held-out validation set from
:data:`VALIDATION_SEED` (``+ 90000``), the same for all three.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tqdm import tqdm

from ..control.fuzzy import FNGS
from ..control.registry import build_ffnn
from ..eval import figures
from ..eval.task import scenario_plant, scenario_reference
from ..learn.logs import LogError, load_logs, samples
from ..learn.training import ClosedLoopTrainer, ffnn_targets, fit_ffnn
from ..sim.plant import randomize_plant
from ..sim.rollout import simulate
from .experiment import Experiment, build_randomization, build_scenario, reference
from .rundir import STAGES, RunDir
from .serialization import kind_of

__all__ = ["Plan", "finished", "log_samples", "train_ffnn", "train_closed_loop", "hparams"]


@dataclass(frozen=True)
class Plan:
    """Steps per stage: stage-1 iterations, epochs of the main controller, and ``tuned``, ``{stage: epochs}`` of
    each tuned baseline (its stage is its checkpoint's name; one left out is not tuned)."""

    ffnn: int
    main: int
    tuned: dict = field(default_factory=dict)

    def first_step(self, stage: str) -> int:
        """Where ``stage`` starts on TensorBoard's x-axis (the stages in the order of :data:`STAGES`)."""
        steps = {"ffnn": self.ffnn, "main": self.main, **self.tuned}
        order = [(s, steps.get(s, 0)) for s in STAGES]
        step = 0
        for name, steps in order:
            if name == stage:
                return step
            step += steps
        return step


def finished(progress: dict, stage: str) -> bool:
    """Whether the run's progress is past ``stage``."""
    return STAGES.index(progress["stage"]) > STAGES.index(stage)


def _resume_state(progress: dict, stage: str) -> dict | None:
    return progress if progress["stage"] == stage and progress.get("epoch", 0) > 0 else None


def _save_progress(run: RunDir, writer, stage: str, done: int, module=None, optimizer=None, best=None) -> None:
    """``last.pt`` at ``done`` steps into ``stage`` (weights, optimizer and RNG when mid-stage).

    TensorBoard is flushed first, so a kill after this point loses no event before it (those after
    it are written again on resume and the resumed writer's purge_step drops the first copies).
    """
    writer.flush()
    state = {"stage": stage, "epoch": done}
    if module is not None:
        state.update(module={k: v.detach().clone() for k, v in module.state_dict().items()},
                     optimizer=optimizer.state_dict(), rng=torch.get_rng_state())
        if best is not None:
            state["best"] = best
    run.save_progress(state)


# -- stage 1 ----------------------------------------------------------------------------------------
def log_samples(exp: Experiment):
    """Stage 1's samples from the measured logs of ``data=``: (fit, held_out) :class:`~fnn_torch.learn.logs.Motion`.

    The logs are read and checked (one-line errors naming file and row), differentiated by
    Savitzky–Golay (``logs.window``, ``logs.order``) and split in time (``logs.held_out``); with
    ``logs.exclude_saturated`` the samples where any joint's actuator sat at its limit are dropped,
    since there the input no longer realises the motion. Called before the run dir is touched.
    """
    config, settings = exp.config, exp.config["logs"]
    runs = load_logs(config["data"], joints=exp.nominal.joint_names, dof=exp.dof, control_dt=exp.control_dt,
                     plant_mode=exp.plant.mode, mode=settings["mode"], resample=settings["resample"],
                     limits=(exp.nominal.lower, exp.nominal.upper), locked=tuple(exp.locked),
                     say=print)  # checked for what they claim
    fit, held_out = samples(runs, settings["window"], settings["order"], settings["velocity"], settings["held_out"],
                            settings["input_delay"])
    parts = []
    for name, part in (("fit", fit), ("held-out", held_out)):
        if part is not None and settings["exclude_saturated"]:
            plant = exp.plant.to(dtype=part.q.dtype)
            keep = ~plant.saturated(part.u_raw, part.q_raw, part.qd).any(-1)
            if not bool(keep.any()):
                raise LogError(f"log {config['data']}: every {name} sample has an actuator at its limit; nothing "
                               "to fit (set logs.exclude_saturated=false to fit them anyway)")
            part = part.select(keep)
        parts.append(part)
    return tuple(None if p is None else p.to(dtype=exp.dtype, device=exp.device) for p in parts)


def _model_samples(exp: Experiment):
    """Stage 1's samples from the model: (r, ṙ, r̈) of one long random smooth reference and the input realising it."""
    config, task = exp.config, exp.config["task"]
    ref = reference(task["ffnn_reference"], task["ffnn_samples"] * 0.01 - 0.01, 0.01, exp, batch=1,
                    seed=config["seed"], home=task["home"])
    q, qd, qdd = (x[:, 0] for x in (ref.q, ref.qd, ref.qdd))  # (N, n), one long reference 10 ms apart
    with torch.no_grad():
        target = ffnn_targets(exp.plant, q, qd, qdd, config["controller"]["ffnn"]["target"])
    return q, qd, qdd, target


def train_ffnn(exp: Experiment, run: RunDir, writer, progress: dict, data=None):
    """Stage 1 (eq. 10-14): the FF-NN on samples (r, ṙ, r̈) and the plant input Φ realising them.

    The samples come from the model (random smooth references, :func:`_model_samples`) or, with
    ``data`` = (fit, held_out) from :func:`log_samples`, from the arm's measured logs: the
    smoothed motion and the logged input. The held-out part's RMSE is logged as ``ffnn/val_rmse``.
    """
    if finished(progress, "ffnn"):
        return run.load_module("ffnn", "ffnn", exp.dof)
    config, fit = exp.config, exp.config["trainer"]["ffnn"]
    section, seed = config["controller"]["ffnn"], config["seed"]
    held_out = None
    if data is None:
        q, qd, qdd, target = _model_samples(exp)
    else:
        (measured, held_out) = data
        q, qd, qdd, target = measured.q, measured.qd, measured.qdd, measured.u
    input_scale = torch.stack([q, qd, qdd], -1).std(0).clamp_min(1e-6)  # (n, 3)
    if section["all_joints"]:
        input_scale = input_scale.transpose(0, 1).reshape(1, 3 * exp.dof).expand(exp.dof, 3 * exp.dof)
    ffnn = build_ffnn(section, exp.dof, input_scale=input_scale, output_scale=target.std(0).clamp_min(1e-6), seed=seed)
    optimizer = torch.optim.Adam(ffnn.parameters(), lr=fit["lr"])
    iterations, start = fit["iterations"], 0
    resumed = _resume_state(progress, "ffnn")
    if resumed:
        ffnn.load_state_dict(resumed["module"])
        optimizer.load_state_dict(resumed["optimizer"])
        start = resumed["epoch"]
    bar = tqdm(total=iterations, initial=start, desc="stage 1 FF-NN", disable=not config["trainer"]["progress"])

    def log(it, loss):
        bar.update(1)
        if it % 10 == 0 or it == iterations - 1:
            writer.add_scalar("ffnn/loss", loss, it)
            bar.set_postfix(loss=f"{loss:.3g}")

    every = max(1, iterations // 10)  # stage 1 saves its progress ten times
    for begin in range(start, iterations, every):
        end = min(begin + every, iterations)
        fit_ffnn(ffnn, (q, qd, qdd), target, end, batch_size=fit["batch_size"], seed=seed, on_step=log,
                 optimizer=optimizer, start=begin)
        if end < iterations:
            _save_progress(run, writer, "ffnn", end, ffnn, optimizer)
    bar.close()
    metrics = {}
    if data is not None:
        metrics = {"data": str(config["data"]), "samples": int(q.shape[0])}
        if held_out is not None:
            with torch.no_grad():
                err = ffnn(held_out.q, held_out.qd, held_out.qdd) - held_out.u
            rmse = err.pow(2).mean(0).sqrt()
            metrics.update(held_out_samples=int(err.shape[0]), held_out_rmse=rmse.tolist())
            for j, v in enumerate(rmse.tolist()):
                writer.add_scalar(f"ffnn/val_rmse_j{j}", v, max(iterations - 1, 0))
            print("FF-NN from logs: held-out RMSE " + ", ".join(f"j{j} {v:.4g}" for j, v in enumerate(rmse.tolist()))
                  + f" ({err.shape[0]} samples, {q.shape[0]} fitted)")
    run.save_module("ffnn", ffnn, {"stage": "ffnn", "iterations": iterations}, metrics)
    _save_progress(run, writer, "main", 0)
    if ffnn.activation == "linear":
        offsets = ffnn.effective_offset().tolist()
        for j, row in enumerate(ffnn.effective_coefficients().tolist()):
            terms = " + ".join(f"{c:.5g} {x}" for c, x in zip(row, ("r", "dr", "ddr")))
            print(f"FF-NN joint {j}: u_FF = {terms} + {offsets[j]:.5g}")
    return ffnn


# -- stage 2 ----------------------------------------------------------------------------------------
def rollout_options(exp: Experiment, compile_mode) -> dict:
    """:func:`~fnn_torch.sim.rollout.simulate` options of the training rollouts: ``exp.timing`` (timing.train) and
    the trainer's memory settings."""
    t = exp.config["trainer"]
    budget = t["memory_budget_gb"]
    return {"timing": exp.timing, "truncate_every": t["truncate_every"], "checkpoint_every": t["checkpoint_every"],
            "memory_budget": None if budget is None else budget * 2**30, "compile": compile_mode}


VALIDATION_SEED = 90_000  # held-out set: seed·100003 + 90000, never a training epoch's seed (those are < 90000 apart)


def _training_set(exp: Experiment, seed_offset: int):
    """(plant_for_epoch, reference_for_epoch) of stage 2 under ``task.protocol``.

    held_out: every epoch draws ``task.batch`` references of the scenario families and as many randomized
    plants from its own seed; paper: the scenario's target trajectory on the true plant (with the scenario's
    payload) every epoch, as the paper trained (N = 50).
    """
    config, task, seed = exp.config, exp.config["task"], exp.config["seed"]
    if task["protocol"] == "paper":
        scenario = build_scenario(config["scenario"])
        plant = scenario_plant(scenario, exp.plant)
        target = scenario_reference(scenario, exp.dof, exp.control_dt, exp.dtype, exp.device, robot=exp.nominal)
        return (lambda epoch: plant), (lambda epoch: target)
    randomization = build_randomization(task["randomization"])

    def plant_for_epoch(epoch):
        return randomize_plant(exp.plant, task["batch"], seed=seed * 100_003 + seed_offset + epoch,
                               randomization=randomization)

    def reference_for_epoch(epoch):
        return reference(task["reference"], task["horizon"], exp.control_dt, exp, task["batch"],
                         seed=seed * 100_003 + seed_offset + epoch, home=task["home"])

    return plant_for_epoch, reference_for_epoch


def validation_set(exp: Experiment):
    """The held-out set that picks the best epoch: ``task.val_batch`` references of the training families and
    randomized plants from :data:`VALIDATION_SEED` (the same for the main controller and the baselines), never
    an evaluation reference. None under the paper protocol (its target is the evaluation reference)."""
    task, seed = exp.config["task"], exp.config["seed"]
    if task["protocol"] == "paper":
        return None
    val_seed = seed * 100_003 + VALIDATION_SEED
    plant = randomize_plant(exp.plant, task["val_batch"], seed=val_seed,
                            randomization=build_randomization(task["randomization"]))
    ref = reference(task["reference"], task["horizon"], exp.control_dt, exp, task["val_batch"], seed=val_seed,
                    home=task["home"])
    return plant, ref


def train_closed_loop(exp: Experiment, run: RunDir, writer, progress: dict, stage: str, name: str, controller,
                      trainable, fit: dict, plan: Plan, val_ref, rollout: dict, seed_offset: int,
                      epochs_before: int = 0) -> bool:
    """Stage 2 (eq. 28): ``fit["epochs"]`` epochs of BPTT of ``trainable`` inside ``controller``.

    ``name`` is the checkpoint and TensorBoard namespace (fngs, ffnn_pid or pid). Every ``val_every``
    epochs (and after the last) the held-out validation loss is measured; with ``trainer.select:
    best_val`` the checkpoint keeps the best epoch's weights (the paper protocol keeps the last).
    ``val_ref`` is the scenario reference whose curves are logged for watching (``scenario/*``), never
    for selection. Returns False when ``trainer.stop_after`` stopped the run (a testing aid: as if
    killed after a checkpoint).
    """
    if finished(progress, stage):
        saved = run.load_module(name, kind_of(trainable), exp.dof)
        trainable.load_state_dict(saved.state_dict())
        return True
    t = exp.config["trainer"]
    plant_for_epoch, reference_for_epoch = _training_set(exp, seed_offset)
    validation = validation_set(exp)
    select_best = validation is not None and t["select"] == "best_val"
    epochs = fit["epochs"]
    trainer = ClosedLoopTrainer(controller, list(trainable.parameters()), plant_for_epoch, reference_for_epoch,
                                lr=fit["lr"], clip=t["clip"], effort_weight=t["effort_weight"], rollout=rollout,
                                stage=f"stage 2 {name}" if stage == "main" else f"{name} baseline", loss=t["loss"],
                                lr_schedule=t["lr_schedule"], epochs=epochs, lr_final=t["lr_final"])
    start, best = 0, None
    resumed = _resume_state(progress, stage)
    if resumed:  # weights, optimizer, RNG and the best epoch so far as they were
        trainable.load_state_dict(resumed["module"])
        trainer.optimizer.load_state_dict(resumed["optimizer"])
        torch.set_rng_state(resumed["rng"])
        start, best = resumed["epoch"], resumed.get("best")
    desc = f"stage 2 {name}" if stage == "main" else f"{name} baseline"
    stats = {}
    for epoch in tqdm(range(start, epochs), desc=desc, disable=not t["progress"]):
        if validation is not None and epoch % t["val_every"] == 0:  # the weights before this epoch's step
            best = _validate(trainer, validation, name, writer, plan.first_step(stage) + epoch, epoch, trainable, best)
        stats = trainer.epoch(epoch)
        step, last = plan.first_step(stage) + epoch, epoch == epochs - 1
        for key in ("loss", "grad_norm", "lr"):
            writer.add_scalar(f"{name}/{key}", stats[key], step)
        if epoch % t["val_every"] == 0 or last:
            log_scenario(name, controller, exp.plant, val_ref, rollout, writer, step, trainable,
                         figures_now=epoch % t["figures_every"] == 0 or last)
        if epoch % t["histograms_every"] == 0 or last:
            for pname, p in trainable.named_parameters():
                writer.add_histogram(f"{name}/{pname}", p.detach(), step)
        if isinstance(trainable, FNGS):  # an FN-GS
            log_memberships(trainable, writer, step)
        done = epoch + 1
        if done % t["save_every"] == 0 and not last:
            run.save_module(name, trainable, {"stage": stage, "epoch": done}, {"loss": stats["loss"]})
            _save_progress(run, writer, stage, done, trainable, trainer.optimizer, best)
        if t["stop_after"] is not None and epochs_before + done >= t["stop_after"] and not last:
            print(f"stopping after {t['stop_after']} closed-loop epochs (trainer.stop_after)")
            return False
    if validation is not None and epochs > start:  # the weights after the last step
        best = _validate(trainer, validation, name, writer, plan.first_step(stage) + epochs, epochs, trainable, best)
    metrics = {"loss": stats["loss"]} if stats else {}
    if best is not None:
        metrics.update(val_loss=best["loss"], best_epoch=best["epoch"])
        if select_best:
            trainable.load_state_dict(best["module"])
            print(f"{desc}: kept epoch {best['epoch']} of {epochs} (validation loss {best['loss']:.4g})")
    run.save_module(name, trainable, {"stage": stage, "epoch": epochs}, metrics)
    _save_progress(run, writer, STAGES[STAGES.index(stage) + 1], 0)
    return True


def _validate(trainer, validation, name, writer, step, epoch, trainable, best):
    """Log the held-out loss of the current weights (``epoch`` steps done); the best so far, updated."""
    plant, ref = validation
    stats = trainer.validation_loss(plant, ref)
    loss = stats["loss"]
    for key, value in stats.items():
        writer.add_scalar(f"val/{name}_{key}", value, step)
    if best is None or loss < best["loss"]:
        weights = {k: v.detach().clone() for k, v in trainable.state_dict().items()}
        return {"loss": loss, "epoch": epoch, "module": weights}
    return best


# -- logging ----------------------------------------------------------------------------------------
def log_scenario(tag, controller, plant, val_ref, rollout, writer, step, trainable, figures_now):
    """The scenario reference's per-joint RMSE and mean gains (``scenario/*``, ``gains/*``), figures: for watching."""
    with torch.no_grad():
        traj = simulate(plant, controller, val_ref, timing=rollout["timing"])
    for j, v in enumerate(traj.error.pow(2).mean((0, 1)).sqrt().tolist()):
        writer.add_scalar(f"scenario/{tag}_rmse_j{j}", v, step)
    for key in ("Kp", "Ki", "Kv", "Kd"):
        if key in traj.info:
            for j, v in enumerate(traj.info[key].mean((0, 1)).tolist()):
                writer.add_scalar(f"gains/{tag}_{key}_j{j}", v, step)
    if figures_now:
        writer.add_figure(f"{tag}/trajectory", figures.plot_trajectory(traj), step)
        if isinstance(trainable, FNGS):
            writer.add_figure("fngs/membership_functions", figures.plot_membership_functions(trainable, 0), step)
            writer.add_figure("fngs/control_surface", figures.plot_control_surface(trainable, 0), step)


def log_memberships(fngs, writer, step):
    centers, widths = fngs.centers.detach(), fngs.widths.detach()
    for j in range(fngs.dof):
        for k, inp in enumerate(("ep", "ev")):
            for s, set_name in enumerate(("NB", "S", "PB")):
                writer.add_scalar(f"fngs/center_j{j}_{inp}_{set_name}", float(centers[j, k, s]), step)
                writer.add_scalar(f"fngs/width_j{j}_{inp}_{set_name}", float(widths[j, k, s]), step)


def hparams(config: dict) -> dict:
    """The config's scalar leaves as TensorBoard hparams (``trainer.fngs.lr`` ...)."""
    flat = {}

    def walk(prefix, value):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else k, v)
        elif isinstance(value, (int, float, str, bool)):
            flat[prefix] = value

    for section in ("seed", "dtype", "robot", "plant", "controller", "trainer", "timing", "task"):
        walk(section, config.get(section))
    return flat
