"""python train.py — offline training of the proposed controller and the tuned PID baseline (SPEC §6).

Reads top to bottom: seed, build the arm and plant, stage 1 (FF-NN on the model's inverse
dynamics, eq. 10-14), stage 2 (FN-GS by back-propagation through the closed loop, eq. 28), the
PID baseline tuned with the same optimizer, loss and budget, then a closed-loop evaluation table
on the default scenario (the evaluator's own code path). TensorBoard under ``<run>/tb``,
checkpoints under ``<run>/checkpoints`` (``ffnn.pt``, ``fngs.pt``, ``pid.pt``, ``last.pt``).

    python train.py                                   # the paper's 2-link case
    python train.py robot=puma560 experiment=paper_experiment
    python train.py trainer=smoke                     # seconds
    python train.py resume=true hydra.run.dir=outputs/train/two_link-paper_simulation/<time>
"""

from __future__ import annotations

import random
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from fnn_torch import figures
from fnn_torch.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from fnn_torch.config import (ConfigError, build_baseline, build_ffnn, build_fngs, build_fnn_controller, build_pid, build_plant,
                              build_randomization, build_robot, build_scenario, dtype_of, pid_feedback, validate)
from fnn_torch.evaluation import Scenario, evaluate_scenario, format_table, scenario_reference
from fnn_torch.plant import randomize_plant
from fnn_torch.reference import make_reference, time_grid
from fnn_torch.rollout import simulate, worth_compiling
from fnn_torch.serialization import controller_from_dict, controller_to_dict
from fnn_torch.training import ClosedLoopTrainer, ffnn_targets, fit_ffnn


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class Run:
    """Where a run writes, and its checkpoints: one place that knows the layout (SPEC §7)."""

    def __init__(self, run_dir: Path, config: dict, fingerprint: dict):
        self.dir, self.config, self.fingerprint = run_dir, config, fingerprint
        self.ckpt = run_dir / "checkpoints"

    def save_module(self, name: str, module, train_state: dict, metrics: dict | None = None) -> Path:
        data = controller_to_dict(module)
        return save_checkpoint(self.ckpt / f"{name}.pt", {**data, "config": self.config, "robot": self.fingerprint,
                                                          "train_state": train_state, "metrics": metrics or {}})

    def save_last(self, state: dict) -> Path:
        return save_checkpoint(self.ckpt / "last.pt", {"kind": "last", "config": self.config, "robot": self.fingerprint,
                                                       "train_state": state, "metrics": {}})

    def load_last(self) -> dict:
        data = load_checkpoint(self.ckpt / "last.pt", kind="last", robot=self.fingerprint)
        return data["train_state"]


def main_controller_needs(name: str) -> tuple[bool, str | None]:
    """(uses an FF-NN, which feedback is trained in stage 2) for controller.name."""
    return {"fnn": (True, "fngs"), "ffnn_pid": (True, "pid"), "pid": (False, "pid"),
            "ctc": (False, None), "mrgs": (False, None)}[name]


def train(config: dict, run_dir: Path) -> float:
    t_start = time.perf_counter()
    T, task = config["trainer"], config["task"]
    dtype, device = dtype_of(config["dtype"]), torch.device(config["device"])
    seed = config["seed"]
    seed_everything(seed)
    if config["num_threads"]:
        torch.set_num_threads(config["num_threads"])

    # -- build: true plant (payload, locked joints) and the controllers' nominal model ----------
    full_robot, locked = build_robot(config["robot"], dtype, device)
    plant = build_plant(config["plant"], full_robot, locked)
    nominal = full_robot.lock_joints(locked) if locked else full_robot
    mode, n, dt, control_dt = plant.mode, plant.dof, T["dt"], T["control_dt"]
    run = Run(run_dir, config, nominal.fingerprint())
    ctrl_cfg = config["controller"]
    uses_ffnn, stage2 = main_controller_needs(ctrl_cfg["name"])
    main_file = {"fnn": "fngs", "ffnn_pid": "ffnn_pid", "pid": "pid"}.get(ctrl_cfg["name"])  # checkpoint of the stage-2 part
    randomization = build_randomization(task["randomization"])
    budget = T["memory_budget_gb"]
    steps = round(task["horizon"] / control_dt) + 1  # control instants per stage-2 rollout
    rollout = {"dt": dt, "control_dt": control_dt, "integrator": T["integrator"],
               "truncate_every": T["truncate_every"], "checkpoint_every": T["checkpoint_every"],
               "memory_budget": None if budget is None else budget * 2**30,
               "compile": worth_compiling(T["compile"], device, steps * max(T["fngs"]["epochs"], T["pid"]["epochs"]))}
    n_ffnn = T["ffnn"]["iterations"] if uses_ffnn else 0
    n_main = T["fngs"]["epochs"] if stage2 == "fngs" else T["pid"]["epochs"] if stage2 else 0
    tune_baseline = stage2 != "pid" or uses_ffnn  # the plain PID baseline, unless it is the main controller
    n_pid = T["pid"]["epochs"] if tune_baseline else 0

    state = {"stage": "ffnn", "epoch": 0}
    if config["resume"]:
        state = run.load_last()
        print(f"resuming {run_dir} at stage {state['stage']}, epoch {state['epoch']}")
    global_step = {"ffnn": 0, "main": n_ffnn, "pid": n_ffnn + n_main, "done": n_ffnn + n_main + n_pid}[state["stage"]] + state["epoch"]
    writer = SummaryWriter(str(run_dir / "tb"), purge_step=global_step if config["resume"] else None)

    def reference_for_epoch(epoch: int, base: int):
        ref = dict(task["reference"])
        kind = ref.pop("kind")
        t = time_grid(task["horizon"], control_dt, dtype=dtype, device=device)
        params = {**ref, "seed": seed * 100_003 + base + epoch} if kind == "random_smooth" else ref
        return make_reference(kind, t, batch=task["batch"], dof=n, **params)

    def plant_for_epoch(epoch: int, base: int):
        return randomize_plant(plant, task["batch"], seed=seed * 100_003 + base + epoch, randomization=randomization)

    scenario = build_scenario(config["scenario"])
    val_scenario = Scenario(**{**scenario.__dict__, "horizon": min(scenario.horizon, T["val_horizon"])})
    val_ref = scenario_reference(val_scenario, n, control_dt, dtype, device)

    # -- stage 1: FF-NN (eq. 10-14) --------------------------------------------------------------
    ffnn = None
    if uses_ffnn:
        if state["stage"] == "ffnn":
            ffnn = stage1_ffnn(plant, ctrl_cfg["ffnn"], task, T, n, seed, writer, dtype, device)
            run.save_module("ffnn", ffnn, {"stage": "ffnn", "iterations": n_ffnn})
            state = {"stage": "main", "epoch": 0}
            run.save_last(state)
        else:
            ffnn = controller_from_dict(load_checkpoint(run.ckpt / "ffnn.pt", kind="ffnn", robot=run.fingerprint), "ffnn", n)
        ffnn.requires_grad_(False)
    elif state["stage"] == "ffnn":
        state = {"stage": "main", "epoch": 0}

    # -- stage 2: the main controller's feedback by BPTT (eq. 28) ----------------------------------
    main_ctrl, feedback = build_main(ctrl_cfg, config["baselines"], ffnn, nominal, plant, control_dt)
    if stage2 and state["stage"] == "main":
        state = closed_loop_stage("main", main_file, main_ctrl, feedback, T[stage2], T, state, run, writer,
                                  lambda e: plant_for_epoch(e, 0), lambda e: reference_for_epoch(e, 0), rollout,
                                  val_ref, plant, n_ffnn, next_stage="pid")
        if state is None:
            return float("nan")
    elif stage2 and state["stage"] in ("pid", "done"):
        feedback.load_state_dict(load_checkpoint(run.ckpt / f"{main_file}.pt", kind=stage2, robot=run.fingerprint)["state_dict"])
    if state["stage"] == "main":
        state = {"stage": "pid", "epoch": 0}

    # -- the PID baseline, tuned with the same optimizer, loss and budget --------------------------
    pid = build_pid(config["baselines"]["pid"], nominal, mode, control_dt)
    if tune_baseline and state["stage"] == "pid":
        state = closed_loop_stage("pid", "pid", pid, pid, T["pid"], T, state, run, writer,
                                  lambda e: plant_for_epoch(e, 50_000), lambda e: reference_for_epoch(e, 50_000), rollout,
                                  val_ref, plant, n_ffnn + n_main, next_stage="done", epochs_before=n_main)
        if state is None:
            return float("nan")
    elif tune_baseline:
        pid.load_state_dict(load_checkpoint(run.ckpt / "pid.pt", kind="pid", robot=run.fingerprint)["state_dict"])
    state = {"stage": "done", "epoch": 0}
    run.save_last(state)

    # -- evaluation on the default scenario (the evaluator's code path) ---------------------------
    controllers = {ctrl_cfg["name"]: main_ctrl}
    if tune_baseline:
        controllers["pid"] = pid
    for name in ("ctc", "mrgs"):
        if name not in controllers:
            controllers[name] = build_baseline(name, config["baselines"][name], nominal, plant, control_dt)
    if ffnn is not None and "ffnn_pid" not in controllers:
        controllers["ffnn_pid"] = build_fnn_controller(ffnn, pid_feedback(pid, nominal, mode, control_dt), nominal, mode,
                                                       decoupling=False)
    eval_scenario = Scenario(**{**scenario.__dict__, "horizon": T["eval_horizon"]})
    result = evaluate_scenario(eval_scenario, plant, controllers, dt=T["eval_dt"], control_dt=control_dt,
                               integrator=T["eval_integrator"], compile=T["compile"])
    table = format_table(result)
    print(table)
    (run_dir / "eval.md").write_text(table + "\n")
    main_rmse = float(np.mean(result["controllers"][ctrl_cfg["name"]]["rmse"]))
    for name, values in result["controllers"].items():
        for j, v in enumerate(values["rmse"]):
            writer.add_scalar(f"eval/{name}_rmse_j{j}", v, n_ffnn + n_main + n_pid)
    writer.add_hparams(hparams(config), {"hparam/eval_rmse": main_rmse}, run_name="hparams")
    writer.close()
    print(f"run dir: {run_dir}  ({time.perf_counter() - t_start:.1f} s)")
    return main_rmse


def stage1_ffnn(plant, section, task, T, n, seed, writer, dtype, device):
    """Samples of (r, ṙ, r̈) from random smooth references and the plant input that realises them."""
    ref_cfg = dict(task["ffnn_reference"])
    kind = ref_cfg.pop("kind")
    samples = task["ffnn_samples"]
    t = time_grid(samples * 0.01 - 0.01, 0.01, dtype=dtype, device=device)  # one long reference, 10 ms apart
    ref = make_reference(kind, t, batch=1, dof=n, **({**ref_cfg, "seed": seed} if kind == "random_smooth" else ref_cfg))
    q, qd, qdd = (x[:, 0] for x in (ref.q, ref.qd, ref.qdd))  # (N, n)
    with torch.no_grad():
        target = ffnn_targets(plant, q, qd, qdd, section["target"])
    feats = torch.stack([q, qd, qdd], -1)  # (N, n, 3)
    input_scale = feats.std(0).clamp_min(1e-6)
    if section["all_joints"]:
        input_scale = input_scale.transpose(0, 1).reshape(1, 3 * n).expand(n, 3 * n)
    ffnn = build_ffnn(section, n, input_scale=input_scale, output_scale=target.std(0).clamp_min(1e-6), seed=seed)
    iterations = T["ffnn"]["iterations"]
    bar = tqdm(total=iterations, desc="stage 1 FF-NN", disable=not T["progress"])

    def log(it, loss):
        bar.update(1)
        if it % 10 == 0 or it == iterations - 1:
            writer.add_scalar("ffnn/loss", loss, it)
            bar.set_postfix(loss=f"{loss:.3g}")

    fit_ffnn(ffnn, (q, qd, qdd), target, iterations, lr=T["ffnn"]["lr"], batch_size=T["ffnn"]["batch_size"], seed=seed, on_step=log)
    bar.close()
    if ffnn.activation == "linear":
        offsets = ffnn.effective_offset().tolist()
        for j, row in enumerate(ffnn.effective_coefficients().tolist()):
            print(f"FF-NN joint {j}: u_FF = {' + '.join(f'{c:.5g} {x}' for c, x in zip(row, ('r', 'dr', 'ddr')))} + {offsets[j]:.5g}")
    return ffnn


def build_main(ctrl_cfg, baselines, ffnn, nominal, plant, control_dt):
    """(the main controller, its trainable feedback part) for controller.name."""
    name, mode = ctrl_cfg["name"], plant.mode
    if name == "fnn":
        fngs = build_fngs(ctrl_cfg["fngs"], nominal.dof, mode, control_dt)
        return build_fnn_controller(ffnn, fngs, nominal, mode, ctrl_cfg["decoupling"], ctrl_cfg["nominal_bias"]), fngs
    if name == "ffnn_pid":
        pid = build_pid({"gains": ctrl_cfg["gains"], "integral_limit": ctrl_cfg["integral_limit"]}, nominal, mode,
                        control_dt, feedback_only=ctrl_cfg["decoupling"])
        return build_fnn_controller(ffnn, pid, nominal, mode, ctrl_cfg["decoupling"]), pid
    if name == "pid":
        pid = build_pid(ctrl_cfg, nominal, mode, control_dt)
        return pid, pid
    return build_baseline(name, ctrl_cfg, nominal, plant, control_dt), None


def closed_loop_stage(stage, name, controller, trainable, opt_cfg, T, state, run, writer, plant_for_epoch,
                      reference_for_epoch, rollout, val_ref, plant, step0, next_stage, epochs_before=0):
    """Epochs of BPTT with checkpoints every ``save_every`` epochs; returns the next state (None if stopped)."""
    trainer = ClosedLoopTrainer(controller, list(trainable.parameters()), plant_for_epoch, reference_for_epoch,
                                lr=opt_cfg["lr"], clip=T["clip"], effort_weight=T["effort_weight"], rollout=rollout)
    start = state["epoch"]
    if start > 0:  # resume mid-stage: weights, optimizer and RNG as they were
        trainable.load_state_dict(state["module"])
        trainer.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"])
    epochs = opt_cfg["epochs"]
    tag = name  # TensorBoard namespace and checkpoint name: fngs, ffnn_pid or pid
    bar = tqdm(range(start, epochs), desc=f"stage {'2 ' + name if stage == 'main' else 'PID baseline'}",
               disable=not T["progress"])
    for epoch in bar:
        stats = trainer.epoch(epoch)
        step = step0 + epoch
        writer.add_scalar(f"{tag}/loss", stats["loss"], step)
        writer.add_scalar(f"{tag}/grad_norm", stats["grad_norm"], step)
        bar.set_postfix(loss=f"{stats['loss']:.3g}")
        last = epoch == epochs - 1
        if epoch % T["val_every"] == 0 or last:
            validate_and_log(tag, controller, plant, val_ref, rollout, writer, step,
                             figures_now=epoch % T["figures_every"] == 0 or last, trainable=trainable)
        if epoch % T["histograms_every"] == 0 or last:
            for pname, p in trainable.named_parameters():
                writer.add_histogram(f"{tag}/{pname}", p.detach(), step)
        if hasattr(trainable, "memberships"):  # an FN-GS
            log_memberships(trainable, writer, step)
        done = epoch + 1
        if done % T["save_every"] == 0 or last:
            run.save_module(name, trainable, {"stage": stage, "epoch": done},
                            {"loss": stats["loss"]})
            nxt = {"stage": next_stage, "epoch": 0} if last else {
                "stage": stage, "epoch": done, "module": {k: v.detach().clone() for k, v in trainable.state_dict().items()},
                "optimizer": trainer.optimizer.state_dict(), "rng": torch.get_rng_state()}
            run.save_last(nxt)
        if T["stop_after"] is not None and epochs_before + done >= T["stop_after"] and not last:
            print(f"stopping after {T['stop_after']} closed-loop epochs (trainer.stop_after)")
            writer.close()
            return None
    return {"stage": next_stage, "epoch": 0}


def validate_and_log(tag, controller, plant, val_ref, rollout, writer, step, figures_now, trainable):
    with torch.no_grad():
        traj = simulate(plant, controller, val_ref, **{k: v for k, v in rollout.items() if k in ("dt", "control_dt", "integrator")})
    rmse = traj.error.pow(2).mean((0, 1)).sqrt()
    for j, v in enumerate(rmse.tolist()):
        writer.add_scalar(f"val/{tag}_rmse_j{j}", v, step)
    for key in ("Kp", "Ki", "Kv", "Kd"):
        if key in traj.info:
            for j, v in enumerate(traj.info[key].mean((0, 1)).tolist()):
                writer.add_scalar(f"gains/{tag}_{key}_j{j}", v, step)
    if figures_now:
        writer.add_figure(f"{tag}/trajectory", figures.plot_trajectory(traj), step)
        if hasattr(trainable, "memberships"):
            writer.add_figure("fngs/membership_functions", figures.plot_membership_functions(trainable, 0), step)
            writer.add_figure("fngs/control_surface", figures.plot_control_surface(trainable, 0), step)


def log_memberships(fngs, writer, step):
    names = ("NB", "S", "PB")
    centers, widths = fngs.centers.detach(), fngs.widths.detach()
    for j in range(fngs.dof):
        for k, inp in enumerate(("ep", "ev")):
            for s, set_name in enumerate(names):
                writer.add_scalar(f"fngs/center_j{j}_{inp}_{set_name}", float(centers[j, k, s]), step)
                writer.add_scalar(f"fngs/width_j{j}_{inp}_{set_name}", float(widths[j, k, s]), step)


def hparams(config: dict) -> dict:
    flat = {}

    def walk(prefix, value):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else k, v)
        elif isinstance(value, (int, float, str, bool)):
            flat[prefix] = value

    for section in ("seed", "dtype", "robot", "plant", "controller", "trainer", "task"):
        walk(section, config.get(section))
    return {k: v for k, v in flat.items() if not k.startswith("hydra")}


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float:
    try:
        config = validate(OmegaConf.to_container(cfg, resolve=True))
        return train(config, Path(HydraConfig.get().runtime.output_dir))
    except (CheckpointError, ConfigError) as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    main()
