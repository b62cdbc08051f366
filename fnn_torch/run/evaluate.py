"""The library half of ``evaluate.py``: train runs located, checked and rebuilt, then evaluated over scenarios.

:func:`resolve_runs` turns evaluate.py's checked config into :class:`Run` objects (one for ``run_dir=`` or
``checkpoint=``, several for ``runs=``, which must be one experiment that differs only in the seed), every one
checked before anything is written: a scenario that cannot run is a :class:`~fnn_torch.schema.ConfigError`
here. :func:`evaluate_run` evaluates one run over its scenarios (figures and TensorBoard where given);
:func:`evaluate_runs` every run of ``runs=``, the input of :func:`fnn_torch.eval.statistics.aggregate_runs`.
Rendering the results is :mod:`fnn_torch.eval.report`'s.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import OmegaConf

from ..control.registry import role
from ..eval import figures
from ..eval.evaluation import GRID_AXES, evaluate_scenario, robustness_grid
from ..eval.task import scenario_applies, scenario_reference
from ..schema import ConfigError
from ..sim.rollout import simulate
from .checkpoint import CheckpointError, load_checkpoint
from .config import validate, validate_scenario
from .experiment import Experiment, build_scenario, eval_timing
from .rundir import RUN_SECTIONS, config_diff, load_controllers, read_run_dir, run_experiment

__all__ = ["Run", "resolve_runs", "evaluate_run", "evaluate_runs", "CONFIDENCE", "SEED_FREE_KEYS"]

CONFIDENCE = 0.95  # of the intervals over seeds
# Training keys in which the runs of one experiment may differ: the seed, and how a run used the machine.
SEED_FREE_KEYS = ("seed", "num_threads", "device", "resume", "overwrite", "experiment_name", "trainer.progress",
                  "trainer.compile", "trainer.memory_budget_gb")


@dataclass
class Run:
    """One training run, checked and rebuilt: what :func:`evaluate_run` evaluates."""

    path: Path  # the train run dir
    ckpt_dir: Path
    config: dict  # its training config
    exp: Experiment
    status: str | None  # None, or "unfinished (stage, epoch)"
    controllers: dict
    rollout: dict
    scenarios: list  # (Scenario, grid or None), those that apply to this robot
    skipped: list[str]  # why the others were skipped (scenario=all)
    optimal: dict | None = None  # options of the optimal row (evaluation.OPTIMAL_OPTIONS), None: no row
    convergence: bool = False  # rerun every controller at the check step (evaluation.convergence_step)


# -- the runs of run_dir=, checkpoint= or runs= -----------------------------------------------------
def resolve_runs(cfg: dict, scenario_dir: Path) -> list[Run]:
    """The runs evaluate.py's config names, each checked and rebuilt (before the output dir exists).

    ``scenario_dir`` holds the scenario YAML files that ``scenario=all`` reads (conf/scenario).
    """
    if cfg["runs"] is None:
        return [prepare(cfg, *locate(cfg), scenario_dir)]
    paths = run_dirs(cfg["runs"])
    located = [read_run_dir(p, key="runs entry") for p in paths]
    check_same_experiment(paths, [train_cfg for _, train_cfg in located])
    return [prepare(cfg, ckpt_dir, train_cfg, scenario_dir) for ckpt_dir, train_cfg in located]


def locate(cfg: dict) -> tuple[Path, dict]:
    """(checkpoint dir, training config) from run_dir= or checkpoint=."""
    if cfg["checkpoint"]:
        path = Path(cfg["checkpoint"])
        data = load_checkpoint(path)
        if "config" not in data:
            raise CheckpointError(f"checkpoint {path} carries no training config")
        return path.parent, data["config"]
    return read_run_dir(Path(cfg["run_dir"]))


def _natural(path: Path) -> list:
    """Sort key: job 10 after job 9 (Hydra names sweep subdirs <num>-<robot>-seed<seed>)."""
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", path.name)]


def run_dirs(runs) -> list[Path]:
    """The train run dirs of ``runs=``: a sweep dir's subdirs that hold a run, or the list as given."""
    if isinstance(runs, list):
        return [Path(p) for p in runs]
    sweep = Path(runs)
    if not sweep.is_dir():
        raise ConfigError(f"config key runs is {runs!r}, not a directory; give a sweep dir of train.py -m "
                          "or a list [dirA,dirB,...]")
    if (sweep / ".hydra" / "config.yaml").is_file():
        raise ConfigError(f"runs={runs} is one train run dir, not a sweep dir; use run_dir= for one run, "
                          "or give a sweep dir or a list [dirA,dirB,...]")
    found = sorted((p for p in sweep.iterdir() if (p / ".hydra" / "config.yaml").is_file()), key=_natural)
    if len(found) < 2:
        raise ConfigError(f"runs={runs} holds {len(found)} train run dir(s) (subdirs with .hydra/config.yaml); "
                          "statistics over seeds need at least 2 (use run_dir= for one run)")
    return found


def check_same_experiment(paths: list[Path], configs: list[dict]) -> None:
    """The runs differ only in the seed (and :data:`SEED_FREE_KEYS`), and no seed comes twice."""
    for path, config in zip(paths[1:], configs[1:]):
        diff = config_diff(configs[0], config, ignore=SEED_FREE_KEYS)
        if diff:
            more = f" (and {len(diff) - 1} more key(s))" if len(diff) > 1 else ""
            raise ConfigError(f"runs {paths[0]} and {path} differ in {diff[0]}{more}; "
                              "the runs of runs= may differ only in " + ", ".join(SEED_FREE_KEYS))
    seen = {}
    for path, config in zip(paths, configs):
        if config.get("seed") in seen:
            raise ConfigError(f"runs {seen[config.get('seed')]} and {path} both have seed {config.get('seed')}: "
                              "the same run twice; give runs with different seeds")
        seen[config.get("seed")] = path


def run_status(ckpt_dir: Path, exp: Experiment) -> str | None:
    """None for a finished run, else "unfinished (stage, epoch)"; the run must be for this robot."""
    last = ckpt_dir / "last.pt"
    if not last.is_file():
        return "unfinished (no last.pt)"
    state = load_checkpoint(last, kind="last", robot=exp.nominal.fingerprint())["train_state"]
    return None if state["stage"] == "done" else f"unfinished (stage {state['stage']}, epoch {state.get('epoch', 0)})"


def scenario_configs(cfg: dict, scenario_dir: Path) -> list[dict]:
    """The scenario sections to evaluate: the config's own, or every file of ``scenario_dir`` (scenario=all)."""
    if cfg["scenario"]["name"] != "all":
        return [cfg["scenario"]]
    files = sorted(p for p in scenario_dir.glob("*.yaml") if p.stem != "all")
    return [validate_scenario(OmegaConf.to_container(OmegaConf.load(p), resolve=True), f"scenario ({p.name})")
            for p in files]


def prepare(cfg: dict, ckpt_dir: Path, train_cfg: dict, scenario_dir: Path) -> Run:
    """A run's experiment, controllers and scenarios, checked: a scenario that cannot run is an error here."""
    train_cfg = validate(train_cfg, sections=list(RUN_SECTIONS))
    exp = run_experiment(train_cfg, cfg["dtype"], cfg["device"])
    status = run_status(ckpt_dir, exp)
    controllers = load_controllers(ckpt_dir, exp)
    trainer = train_cfg["trainer"]
    timing = eval_timing(train_cfg, cfg["dt"], cfg["integrator"])  # the run's timing.eval; dt=, integrator= win
    rollout = {"timing": timing, "compile": trainer["compile"] if cfg["compile"] is None else cfg["compile"]}
    scenarios, skipped = [], []
    for sc_cfg in scenario_configs(cfg, scenario_dir):
        scenario, msg = build_scenario({**sc_cfg, "horizon": cfg["horizon"] or sc_cfg["horizon"]}), None
        if not scenario_applies(scenario.robot, exp.robot.name):
            msg = (f"scenario {scenario.name} is defined for robot {scenario.robot}, but the run is for "
                   f"{exp.robot.name!r} (override scenario.robot=null to run it anyway)")
        else:
            try:  # inside the joint limits of this arm?
                scenario_reference(scenario, exp.dof, exp.control_dt, exp.dtype, exp.device, robot=exp.nominal)
            except ValueError as exc:
                msg = str(exc)
        if msg is None:
            scenarios.append((scenario, sc_cfg.get("grid")))
        elif cfg["scenario"]["name"] != "all":
            raise ConfigError(msg)
        else:
            skipped.append(msg)
    check = cfg["check_convergence"]
    convergence = train_cfg["timing"]["eval"]["check"] if check is None else check
    return Run(ckpt_dir.parent, ckpt_dir, train_cfg, exp, status, controllers, rollout, scenarios, skipped,
               cfg["optimal"], convergence)


# -- evaluating them --------------------------------------------------------------------------------
def evaluate_run(run: Run, fig_dir: Path | None = None, writer=None, optimal_cache: dict | None = None) -> list[dict]:
    """Every scenario of ``run``: one result per scenario (evaluation.evaluate_scenario's layout).

    Figures go to ``fig_dir`` and RMSE scalars and figures to ``writer`` (a TensorBoard SummaryWriter), where
    given. ``optimal_cache`` shares the optimal rows between the seeds of one experiment (one optimisation per
    scenario).
    """
    if run.status:
        print(f"note: {run.path} is {run.status}; evaluating the checkpoints it has")
    results = []
    for scenario, grid in run.scenarios:
        if grid:
            result = _robustness(scenario, grid, run.exp.plant, run.controllers, run.rollout, fig_dir)
        else:
            result = evaluate_scenario(scenario, run.exp.plant, run.controllers, optimal=run.optimal,
                                       optimal_cache=optimal_cache, convergence=run.convergence, **run.rollout)
            if fig_dir is not None:
                _scenario_figures(scenario, result, run.exp.plant, run.controllers, run.rollout, fig_dir, writer)
        trajectories = result.pop("trajectories", None) or {}
        for name in trajectories if writer is not None else ():
            for j, v in enumerate(result["controllers"][name]["rmse"]):
                writer.add_scalar(f"eval/{scenario.name}/{name}_rmse_j{j}", v, 0)
        if run.status:
            result["run"] = run.status  # "unfinished (stage, epoch)"
        results.append(result)
    return results


def evaluate_runs(runs: list[Run], fig_dir: Path | None = None, writer=None) -> list[dict]:
    """Every run evaluated as by itself (figures and ``writer`` for the first only): aggregate_runs' input,
    ``[{"run_dir", "seed", "status", "scenarios": [result]}]``."""
    per_run, cache = [], {}  # one optimal row per scenario: it depends on the plant and reference, not the seed
    for i, run in enumerate(runs):
        print(f"evaluating run {i + 1}/{len(runs)} (seed {run.config['seed']}): {run.path}")
        results = evaluate_run(run, fig_dir if i == 0 else None, writer if i == 0 else None, cache)
        per_run.append({"run_dir": str(run.path), "seed": run.config["seed"], "status": run.status,
                        "scenarios": results})
    return per_run


def _scenario_figures(scenario, result, plant, controllers, rollout, fig_dir, writer):
    trajs = result["trajectories"]
    for name, traj in trajs.items():
        path = fig_dir / f"{scenario.name}_{name}.png"
        fig = figures.plot_trajectory(traj, path=path, title=f"{scenario.name}: {name}")
        writer.add_figure(f"{scenario.name}/{name}", fig, 0)
    figures.plot_comparison(trajs, path=fig_dir / f"{scenario.name}_comparison.png", title=scenario.name,
                            response=scenario.step)
    proposed = role("proposed")
    if proposed in trajs and "Kp" in trajs[proposed].info:
        figures.plot_gains(trajs[proposed], path=fig_dir / f"{scenario.name}_{proposed}_gains.png")
    if scenario.payload and proposed in trajs:  # FN output with and without the payload (Fig. 12)
        ref = scenario_reference(scenario, plant.dof, rollout["timing"].control_dt, plant.robot.dtype,
                                 plant.robot.device, robot=plant.robot)
        with torch.no_grad():
            free = simulate(plant, controllers[proposed], ref, **rollout)
        figures.plot_fn_output({"without payload": free, f"{scenario.payload:g} kg payload": trajs[proposed]},
                               path=fig_dir / f"{scenario.name}_fn_output.png")


def _robustness(scenario, grid, plant, controllers, rollout, fig_dir) -> dict:
    """The grid payload × friction × inertia, every point one batch element of one rollout."""
    result = robustness_grid(scenario, plant, controllers, grid, **rollout)
    axes = {k: [float(x) for x in grid[k]] for k in GRID_AXES}
    if fig_dir is not None and result["grid"]["rmse"]:  # some controller finished the grid
        figures.plot_robustness(result["grid"], axes, path=fig_dir / "robustness.png")
    return result
