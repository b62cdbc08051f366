"""python evaluate.py — reload a training run's checkpoints and compare every controller in closed loop.

    python evaluate.py run_dir=outputs/train/two_link-paper_simulation/<time>                  # case 1
    python evaluate.py run_dir=<run> scenario=case3_step
    python evaluate.py run_dir=<run> scenario=all                                              # every scenario
    python evaluate.py checkpoint=<run>/checkpoints/fngs.pt scenario=case2_decoupling
    python evaluate.py runs=outputs/train/multirun/<time>                                      # statistics over seeds
    python evaluate.py runs=[<run seed 0>,<run seed 1>,<run seed 2>] scenario=all jobs=2                # 2 processes
    python evaluate.py run_dir=<run> scenario=all dry_run=true                                 # size and estimate only

Runs the proposed controller, the tuned PID, computed torque, model-referenced GS and FF-NN + PID
on the same scenario and plant (the run's own plant config), and writes under its output dir:
``metrics.json``, ``metrics.csv``, ``report.md``, ``figures/*.png`` and ``tb/``. A run that has
not finished is evaluated with the checkpoints it has and marked "unfinished (stage, epoch)"; a
controller that diverges in a scenario is reported as diverged, and the others go on.

Before it starts it prints what it will run (per scenario: one side-by-side rollout of every controller, its
batch and steps, the optimal row cached or not) and an estimate measured by a short probe rollout, then
shows a progress bar; ``dry_run=true`` stops after the estimate. The optimal rows are kept under
``cache_dir`` by a fingerprint of the plant, the reference and the numerics (:mod:`fnn_torch.eval.cache`),
so a second run, seed or evaluation of the same scenario reuses them.

With ``runs=`` every run of one experiment (same config but for the seed) is evaluated the same
way, and the outputs hold, per scenario, controller, metric and joint, the mean over seeds with
its 95 % Student-t interval and the main controller's paired differences against each baseline
(:mod:`fnn_torch.eval.statistics`); figures and ``tb/`` are those of the first run.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter

from fnn_torch.eval import report
from fnn_torch.eval.cache import OptimalCache
from fnn_torch.eval.statistics import aggregate_runs
from fnn_torch.run.cli import checked_config, run_cli, save_config_dir
from fnn_torch.run.config import ConfigError, validate_evaluate
from fnn_torch.run.evaluate import CONFIDENCE, Progress, describe_plan, evaluate_run, evaluate_runs, plan, resolve_runs
from fnn_torch.run.rundir import RunDir, clear_outputs

CONF = Path(__file__).resolve().parent / "conf"


def check(cfg: dict) -> dict:
    """The config's keys (fnn_torch.run.config.validate_evaluate), and that it names the run(s) to evaluate."""
    cfg = validate_evaluate(cfg)
    if not (cfg["run_dir"] or cfg["checkpoint"] or cfg["runs"]):
        raise ConfigError("give run_dir=<train run dir>, checkpoint=<file> or runs=<sweep dir or [dirA,dirB,...]>")
    return cfg


def evaluate(cfg: dict, out_dir: Path) -> dict:
    if cfg["num_threads"]:
        torch.set_num_threads(cfg["num_threads"])
    runs = resolve_runs(cfg, CONF / "scenario")  # every run checked and rebuilt before the output dir exists
    first, scenarios = runs[0], [scenario for scenario, _ in runs[0].scenarios]
    cache = OptimalCache(cfg["cache_dir"])
    plans = [plan(run, cache, probe=i == 0) for i, run in enumerate(runs)]  # the runs of runs= cost the same
    for later in plans[1:]:
        for part, like in zip(later, plans[0]):
            part.seconds, part.check_seconds = like.seconds, like.check_seconds
    print("\n".join(describe_plan(runs, plans)), flush=True)
    if cfg["dry_run"]:
        return {"plan": [[dataclasses.asdict(p) for p in parts] for parts in plans]}

    with RunDir(out_dir, cfg, {}) as out:  # an evaluation's own dir: locked, never overwritten
        out.lock()
        if (out_dir / "report.md").exists() and not cfg["overwrite"]:
            raise ConfigError(f"{out_dir} already holds an evaluation; choose another hydra.run.dir or overwrite=true")
        clear_outputs(out_dir, "evaluate")  # report.md first: a kill from here on leaves no evaluation, never a mix
        save_config_dir(out_dir, cfg, list(HydraConfig.get().overrides.task),
                        OmegaConf.to_yaml({"hydra": HydraConfig.get()}))
        writer = SummaryWriter(str(out_dir / "tb"))
        progress = Progress(plans, cfg["progress"])
        if cfg["runs"] is None:  # one run: its metrics per scenario
            results = evaluate_run(first, out_dir / "figures", writer, cache, progress, 0, plans[0])
            progress.close()
            writer.close()
            metrics = results[0] if len(results) == 1 else {"scenarios": results}
            rows = report.run_rows(scenarios, results, first.exp.robot.name, first.exp.dof)
            lines = report.run_report(first.path, first.status, scenarios, results, first.skipped)
        else:  # statistics over seeds; figures and tb/ of the first run
            per_run = evaluate_runs(runs, out_dir / "figures", writer, cache, progress, plans, cfg["jobs"])
            progress.close()
            writer.close()
            aggregate = aggregate_runs(per_run, first.config["controller"]["name"], CONFIDENCE)
            metrics = {"runs": per_run, "aggregate": aggregate}
            rows = report.aggregate_rows(aggregate)
            lines = report.aggregate_report(aggregate, per_run, scenarios, first.skipped)
        return report.write_outputs(out_dir, metrics, rows, lines)


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
def main(cfg: DictConfig) -> dict:
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    owner = None if cfg.get("dry_run") else "evaluate"  # a dry run claims nothing and leaves no dir behind
    with checked_config(cfg, check, out_dir, owner=owner) as config:  # refused starts leave no empty dir
        out = evaluate(config, out_dir)
    if owner is None and out_dir.is_dir() and not any(out_dir.iterdir()):
        out_dir.rmdir()  # the dir Hydra made for a dry run
    return out


if __name__ == "__main__":
    run_cli(main)
