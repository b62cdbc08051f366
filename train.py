"""python train.py — offline training of the proposed controller and the tuned PID baseline (SPEC §6).

Reads top to bottom: seed, build the arm and plant, stage 1 (FF-NN on the model's inverse
dynamics, eq. 10-14, or on the arm's measured logs with ``data=``), stage 2 (FN-GS by
back-propagation through the closed loop, eq. 28), the PID baseline and the fuzzy gain-scheduled
PID (Zhao et al. 1993) tuned with the same optimizer, loss and budget, then a closed-loop
evaluation table on the default scenario (the evaluator's own code path). Every stage is "resume or run": a
finished stage loads its checkpoint, a stopped one continues where ``last.pt`` left it.
TensorBoard under ``<run>/tb``, checkpoints under ``<run>/checkpoints``.

    python train.py                                   # the paper's 2-link case
    python train.py robot=puma560 experiment=paper_experiment
    python train.py trainer=smoke                     # seconds
    python train.py data=logs/                        # stage 1 on measured logs (fnn_torch/learn/logs.py)
    python train.py resume=true hydra.run.dir=outputs/train/two_link-paper_simulation/<time>
    python train.py resume=true restart_at=fgs_pid hydra.run.dir=<run>   # that baseline (and the table) again
"""

from __future__ import annotations

import dataclasses
import random
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter

from fnn_torch.control.registry import CONTROLLERS, TUNED_BASELINES, compared_controllers, controller_spec
from fnn_torch.eval.evaluation import evaluate_scenario, finished_controllers, format_table, scenario_reference, verdict
from fnn_torch.run.cli import checked_config, run_cli, save_config_dir
from fnn_torch.run.config import RESUMABLE_KEYS, validate
from fnn_torch.run.experiment import build_experiment, build_scenario, eval_timing
from fnn_torch.run.rundir import RunDir
from fnn_torch.run.stages import Plan, hparams, log_samples, rollout_options, train_closed_loop, train_ffnn
from fnn_torch.schema import ConfigError
from fnn_torch.sim.rollout import worth_compiling


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def train(config: dict, run_dir: Path, save_config: bool = False) -> float:
    t_start = time.perf_counter()
    trainer, task, seed = config["trainer"], config["task"], config["seed"]
    seed_everything(seed)
    if config["num_threads"]:
        torch.set_num_threads(config["num_threads"])

    # -- build: true plant (payload, locked joints), the controllers' nominal model, the main controller
    exp = build_experiment(config)
    main_name = config["controller"]["name"]
    spec = controller_spec(main_name)
    tuned = {n: CONTROLLERS[n] for n in TUNED_BASELINES if n != main_name}  # the tuned baselines it is not itself
    plan = Plan(ffnn=trainer["ffnn"]["iterations"] if spec.uses_ffnn else 0,
                main=trainer[spec.trains]["epochs"] if spec.trains else 0,
                tuned={b.checkpoint: trainer[b.trains]["epochs"] for b in tuned.values()})
    steps = round(task["horizon"] / exp.control_dt) + 1  # control instants per stage-2 rollout
    longest = max(plan.main, *plan.tuned.values())  # epochs of the longest stage 2
    rollout = rollout_options(exp, worth_compiling(trainer["compile"], exp.device, steps * longest))
    scenario = build_scenario(config["scenario"])
    val_scenario = dataclasses.replace(scenario, horizon=min(scenario.horizon, trainer["val_horizon"]))
    val_ref = scenario_reference(val_scenario, exp.dof, exp.control_dt, exp.dtype, exp.device, robot=exp.nominal)
    data = None  # stage 1 from measured logs: read and checked here, before the run dir is touched
    if config["data"] is not None:
        if not spec.uses_ffnn:
            raise ConfigError(f"config key data is {config['data']!r}, but controller {main_name} has no FF-NN to fit "
                              "to it (stage 1); use a controller with one (fnn, ffnn_pid, ffnn) or data=null")
        data = log_samples(exp)

    # -- the run dir: locked, never clobbered, resumed only with its own config
    with RunDir(run_dir, config, exp.nominal.fingerprint()) as run:
        progress = run.open(config["resume"], config["overwrite"], RESUMABLE_KEYS, config["restart_at"])
        if progress["stage"] == "done":
            print(f"{run_dir} is finished; nothing to resume.\n" + (run_dir / "eval.md").read_text())
            return float("nan")
        if config["resume"]:
            print(f"resuming {run_dir} at stage {progress['stage']}, epoch {progress.get('epoch', 0)}")
        if save_config and (not config["resume"] or config["restart_at"] is not None):
            # here, after the run dir's checks, not by Hydra before them (hydra.output_subdir: null); a restart
            # records the config its restarted stages train with (the run's earlier checkpoints keep theirs)
            hydra_cfg = HydraConfig.get()
            save_config_dir(run_dir, config, list(hydra_cfg.overrides.task), OmegaConf.to_yaml({"hydra": hydra_cfg}))
        first = plan.first_step(progress["stage"]) + progress.get("epoch", 0)
        writer = SummaryWriter(str(run_dir / "tb"), purge_step=first if config["resume"] else None)
        try:
            # -- stage 1: FF-NN (eq. 10-14)
            ffnn = train_ffnn(exp, run, writer, progress, data) if spec.uses_ffnn else None
            if ffnn is not None:
                ffnn.requires_grad_(False)

            # -- stage 2: the main controller's feedback by BPTT (eq. 28)
            main, trainable = exp.build_controller(main_name, config["controller"], ffnn)
            if spec.trains and not train_closed_loop(exp, run, writer, progress, "main", spec.checkpoint, main,
                                                     trainable, trainer[spec.trains], plan, val_ref, rollout,
                                                     seed_offset=0):
                return float("nan")

            # -- the tuned baselines (PID, fuzzy gain-scheduled PID): the same optimizer, loss and budget
            baselines = {main_name: main} if spec.tuned else {}
            for name, b in tuned.items():
                baselines[name], part = exp.build_controller(name, config["baselines"][name])
                if not train_closed_loop(exp, run, writer, progress, b.checkpoint, b.checkpoint, baselines[name],
                                         part, trainer[b.trains], plan, val_ref, rollout,
                                         seed_offset=b.tuned.seed_offset,
                                         epochs_before=plan.first_step(b.checkpoint) - plan.ffnn):
                    return float("nan")

            # -- evaluation on the default scenario (the evaluator's code path)
            controllers = compared_controllers(config, exp.nominal, exp.plant, exp.timing, main, ffnn, baselines)
            eval_scenario = dataclasses.replace(scenario, horizon=trainer["eval_horizon"])
            result = evaluate_scenario(eval_scenario, exp.plant, controllers, timing=eval_timing(config),
                                       compile=trainer["compile"], convergence=config["timing"]["eval"]["check"])
            table = format_table(result) + "\n\n" + verdict(result)
            print(table)
            (run_dir / "eval.md").write_text(table + "\n")
            done = finished_controllers(result)  # without the controllers that diverged
            main_rmse = float(np.mean(done[main_name]["rmse"])) if main_name in done else float("nan")
            end = plan.first_step("eval")
            for name, values in done.items():
                for j, v in enumerate(values["rmse"]):
                    writer.add_scalar(f"eval/{name}_rmse_j{j}", v, end)
            held_out = run.load_metrics(spec.checkpoint).get("val_loss") if spec.checkpoint else None
            objective = main_rmse if held_out is None else held_out  # what a sweeper minimises (see main())
            writer.add_hparams(hparams(config), {"hparam/eval_rmse": main_rmse, "hparam/val_loss": objective},
                               run_name="hparams")
            run.save_progress({"stage": "done", "epoch": 0})
        finally:
            writer.close()
    print(f"run dir: {run_dir}  ({time.perf_counter() - t_start:.1f} s)")
    return objective


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float:
    """The objective of a sweep (Optuna minimises it): the main controller's held-out validation loss, never
    an evaluation RMSE (no tuning on the evaluation references); under task=paper_protocol, which has no
    held-out set, the evaluation RMSE of the scenario it trained on."""
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with checked_config(cfg, validate, run_dir, owner="train") as config:  # refused starts leave no empty run dir
        return train(config, run_dir, save_config=True)


if __name__ == "__main__":
    run_cli(main)
