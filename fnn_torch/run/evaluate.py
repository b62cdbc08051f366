"""The library half of ``evaluate.py``: train runs located, checked and rebuilt, then evaluated over scenarios.

:func:`resolve_runs` turns evaluate.py's checked config into :class:`Run` objects (one for ``run_dir=`` or
``checkpoint=``, several for ``runs=``, which must be one experiment that differs only in the seed), every one
checked before anything is written: a scenario that cannot run is a :class:`~fnn_torch.schema.ConfigError`
here. :func:`evaluate_run` evaluates one run over its scenarios (figures and TensorBoard where given);
:func:`evaluate_runs` every run of ``runs=``, the input of :func:`fnn_torch.eval.statistics.aggregate_runs`.
Rendering the results is :mod:`fnn_torch.eval.report`'s.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import OmegaConf

from ..control.bank import ControllerBank
from ..control.registry import role
from ..eval import figures
from ..eval.cache import OptimalCache, optimal_key
from ..eval.evaluation import GRID_AXES, cell_arm, convergence_step, evaluate_scenario, grid_arms, robustness_grid
from ..eval.task import scenario_applies, scenario_plant, scenario_reference
from ..schema import ConfigError
from ..sim.plant import randomize_plant
from ..sim.reference import Reference
from ..sim.rollout import simulate
from .checkpoint import CheckpointError, load_checkpoint
from .config import check_scenario_size, validate, validate_scenario
from .experiment import Experiment, build_scenario, eval_timing
from .rundir import RUN_SECTIONS, config_diff, load_controllers, read_run_dir, run_experiment

__all__ = ["Run", "resolve_runs", "evaluate_run", "evaluate_runs", "CONFIDENCE", "SEED_FREE_KEYS", "Part", "plan",
           "describe_plan", "Progress", "PROBE_STEPS"]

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
    source: tuple = ()  # prepare()'s arguments: another process rebuilds the run from them (evaluate.py jobs=)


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
        check_scenario_size(scenario, sc_cfg.get("grid"), exp, timing, cfg, len(controllers))  # before any rollout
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
               cfg["optimal"], convergence, (cfg, ckpt_dir, train_cfg, scenario_dir))


# -- what it will cost --------------------------------------------------------------------------------
PROBE_STEPS = 20  # control steps of the probe rollout that measures a scenario's cost per control step


@dataclass
class Part:
    """One scenario of one run as evaluate.py will run it: its rollouts, and their estimated cost."""

    scenario: str
    steps: int  # control steps of the scenario's reference
    batch: int  # batch elements of its one side-by-side rollout (controllers x references x arms)
    check_steps: int  # control steps of the convergence rollouts (0: no check)
    optimal: str | None  # "cached", "to compute" or None (no optimal row)
    seconds: float  # estimated for the rollouts, from the probe
    check_seconds: float  # estimated for the convergence rollouts (the optimal row is not estimated)
    optimal_rows: tuple[int, int] = (0, 0)  # optimal rows (one per grid cell, else one): to compute, cached

    @property
    def total(self) -> float:
        return self.seconds + self.check_seconds


def plan(run: Run, cache: OptimalCache | None = None, probe: bool = True) -> list[Part]:
    """What evaluating ``run`` costs, scenario by scenario, before any of it runs.

    The cost per control step is measured by a :data:`PROBE_STEPS`-step rollout of the scenario's own batch
    (every controller side by side; well under a second each); ``probe=False`` leaves the estimate at 0.
    """
    parts = []
    plant, timing = run.exp.plant, run.rollout["timing"]
    r = plant.robot
    for scenario, grid in run.scenarios:
        arms = 1
        if grid:
            arms = math.prod(len(grid[k]) for k in GRID_AXES)
        ref = scenario_reference(scenario, r.dof, timing.control_dt, r.dtype, r.device, robot=r)
        T = ref.q.shape[0]
        refs = 1 + (r.dof if scenario.coupling and r.dof > 1 and not grid else 0)
        batch = len(run.controllers) * refs * arms
        check = 0 if grid or not run.convergence else T
        optimal, rows = None, (0, 0)
        if run.optimal is not None:
            keys = _optimal_keys(run, scenario, ref, grid)
            cached = sum(cache is not None and key in cache for key in keys)
            optimal, rows = "cached" if cached == len(keys) else "to compute", (len(keys) - cached, cached)
        per_step = _probe(run, scenario, grid, ref, refs, arms) if probe else 0.0
        check_dt = convergence_step(timing.dt, timing.control_dt)  # the check integrates at check_dt
        parts.append(Part(scenario.name, T, batch, check, optimal, per_step * T,
                          per_step * check * timing.dt / check_dt, rows))
    return parts


def _optimal_keys(run: Run, scenario, ref, grid=None) -> list[str]:
    """The optimal row's cache key, or a grid's one per cell (robustness_grid optimises each cell's arm alone)."""
    initial = {k: run.rollout[k] for k in ("q0", "qd0", "seed") if k in run.rollout}
    timing, options = run.rollout["timing"], dict(run.optimal)
    if grid:
        points, _, _ = grid_arms(scenario, run.exp.plant, grid, timing.control_dt)
        return [optimal_key(cell_arm(run.exp.plant, p), ref, timing, options, initial) for p in points]
    return [optimal_key(scenario_plant(scenario, run.exp.plant), ref, timing, options, initial)]


def _probe(run: Run, scenario, grid, ref, refs: int, arms: int) -> float:
    """Seconds per control step of the scenario's side-by-side rollout, from a short one (eager)."""
    k = min(PROBE_STEPS, ref.q.shape[0])
    width = len(run.controllers) * refs * arms
    short = Reference(ref.t[:k], *(x[:k].repeat(1, width, 1) for x in (ref.q, ref.qd, ref.qdd)))
    plant = scenario_plant(scenario, run.exp.plant)
    if grid:
        plant = randomize_plant(plant, short.q.shape[1], values={ax: torch.full((short.q.shape[1],), float(grid[ax][0]))
                                                                 for ax in GRID_AXES})
    bank = ControllerBank(list(run.controllers.values()), [refs * arms] * len(run.controllers))
    rollout = {**run.rollout, "compile": False}
    with torch.no_grad():
        simulate(plant, bank, Reference(short.t[:2], short.q[:2], short.qd[:2], short.qdd[:2]), **rollout)  # warm-up
        start = time.perf_counter()
        simulate(plant, bank, short, **rollout)
    return (time.perf_counter() - start) / k


def describe_plan(runs: list[Run], plans: list[list[Part]]) -> list[str]:
    """The size report printed before an evaluation starts (and all that ``dry_run=true`` prints)."""
    lines = []
    total = 0.0
    for run, parts in zip(runs, plans):
        lines.append(f"run {run.path} ({len(run.controllers)} controllers: {', '.join(run.controllers)})")
        for p in parts:
            check = f" + {p.check_steps} at the check step" if p.check_steps else ""
            opt = f"; optimal row {p.optimal}" if p.optimal else ""
            if p.optimal and sum(p.optimal_rows) > 1:
                opt = f"; optimal rows of {sum(p.optimal_rows)} grid cells ({p.optimal_rows[1]} cached)"
            lines.append(f"  {p.scenario}: one rollout of batch {p.batch}, {p.steps} control steps{check}{opt}; "
                         f"about {p.total:.0f} s")
            total += p.total
    todo = sum(p.optimal_rows[0] for parts in plans[:1] for p in parts)  # the first run fills the cache
    cached = sum(p.optimal_rows[1] for parts in plans for p in parts)
    opt = (f"; plus {todo} optimal row(s) to compute (up to {runs[0].optimal['max_iterations']} Gauss-Newton "
           f"iterations each), {cached} cached" if runs[0].optimal is not None and (todo or cached) else "")
    lines.append(f"estimate: about {_duration(total)} for {sum(len(p) for p in plans)} scenario evaluation(s){opt} "
                 "(measured by a short probe rollout of each; compile time not included)")
    return lines


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


class Progress:
    """A tqdm bar over the estimated seconds of every scenario part; the optimal row's iterations as its postfix."""

    def __init__(self, plans: list[list[Part]], enabled: bool = True):
        from tqdm import tqdm
        total = sum(p.total for parts in plans for p in parts) or None
        self.bar = tqdm(total=total, unit="s", desc="evaluate", disable=not enabled,
                        bar_format="{desc}{percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s est. "
                                   "[{elapsed}<{remaining}{postfix}]")
        self.part: Part | None = None

    def start(self, run_index: int, part: Part) -> None:
        self.part = part
        self.bar.set_description(f"evaluate run {run_index + 1} {part.scenario}")
        self.bar.set_postfix_str("")

    def __call__(self, what: str) -> None:
        p = self.part
        if what == "rollouts":
            self.bar.update(p.seconds)
        elif what == "check":
            self.bar.update(p.check_seconds)
        elif what.startswith("optimal"):  # "optimal <k>", or a grid's "optimal cell <i>/<P> <k>"
            cell = f" of cell {what.split()[2]}" if what.startswith("optimal cell") else ""
            self.bar.set_postfix_str(f"optimal row{cell}, iteration {what.split()[-1]}")

    def close(self) -> None:
        self.bar.close()


# -- evaluating them --------------------------------------------------------------------------------
def evaluate_run(run: Run, fig_dir: Path | None = None, writer=None, optimal_cache=None,
                 progress: Progress | None = None, run_index: int = 0, parts: list[Part] | None = None) -> list[dict]:
    """Every scenario of ``run``: one result per scenario (evaluation.evaluate_scenario's layout).

    Figures go to ``fig_dir`` and RMSE scalars and figures to ``writer`` (a TensorBoard SummaryWriter), where
    given. ``optimal_cache`` (an :class:`~fnn_torch.eval.cache.OptimalCache`) shares the optimal rows between
    runs, seeds and processes. ``progress`` (with the run's ``parts`` from :func:`plan`) shows how far it is.
    """
    if run.status:
        print(f"note: {run.path} is {run.status}; evaluating the checkpoints it has")
    results = []
    for i, (scenario, grid) in enumerate(run.scenarios):
        if progress is not None:
            progress.start(run_index, parts[i])
        if grid:
            result = _robustness(scenario, grid, run.exp.plant, run.controllers, run.rollout, fig_dir, progress,
                                 optimal=run.optimal, optimal_cache=optimal_cache)
        else:
            result = evaluate_scenario(scenario, run.exp.plant, run.controllers, optimal=run.optimal,
                                       optimal_cache=optimal_cache, convergence=run.convergence, progress=progress,
                                       **run.rollout)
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


def evaluate_runs(runs: list[Run], fig_dir: Path | None = None, writer=None, optimal_cache=None,
                  progress: Progress | None = None, plans: list[list[Part]] | None = None, jobs: int = 1) -> list[dict]:
    """Every run evaluated as by itself (figures and ``writer`` for the first only): aggregate_runs' input,
    ``[{"run_dir", "seed", "status", "scenarios": [result]}]``. The optimal rows are computed once (they do not
    depend on the seed) and shared through ``optimal_cache`` (a fresh in-memory one by default).

    ``jobs > 1``: the first run here (it fills the cache and draws the figures), then the others in ``jobs``
    processes at once, one torch thread each; each process reads the optimal rows from the cache's directory
    (without one it computes them again). The results are those of a serial evaluation.
    """
    cache = OptimalCache() if optimal_cache is None else optimal_cache
    per_run = []
    parallel = jobs > 1 and len(runs) > 2
    for i, run in enumerate(runs[:1] if parallel else runs):
        if progress is None:
            print(f"evaluating run {i + 1}/{len(runs)} (seed {run.config['seed']}): {run.path}")
        results = evaluate_run(run, fig_dir if i == 0 else None, writer if i == 0 else None, cache, progress, i,
                               None if plans is None else plans[i])
        per_run.append(_run_entry(run, results))
    if parallel:
        per_run += _in_processes(runs[1:], cache.directory, jobs, progress, None if plans is None else plans[1:])
    return per_run


def _in_processes(runs: list[Run], cache_dir, jobs: int, progress, plans) -> list[dict]:
    """``runs`` evaluated in a pool of ``jobs`` spawned processes; the entries in the order of ``runs``."""
    import concurrent.futures as futures
    import multiprocessing

    pool = futures.ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
    with pool:
        pending = {pool.submit(_evaluate_source, run.source, cache_dir): i for i, run in enumerate(runs)}
        done: dict[int, list] = {}
        for future in futures.as_completed(pending):
            i = pending[future]
            done[i] = future.result()
            if progress is not None and plans is not None:
                progress.bar.update(sum(p.total for p in plans[i]))
    return [_run_entry(run, done[i]) for i, run in enumerate(runs)]


def _evaluate_source(source: tuple, cache_dir) -> list[dict]:
    """A worker: rebuild the run from what :func:`prepare` was given, then evaluate it (one torch thread)."""
    torch.set_num_threads(1)
    run = prepare(*source)
    return evaluate_run(run, optimal_cache=OptimalCache(cache_dir))


def _run_entry(run: Run, results: list[dict]) -> dict:
    return {"run_dir": str(run.path), "seed": run.config["seed"], "status": run.status, "scenarios": results}


def _scenario_figures(scenario, result, plant, controllers, rollout, fig_dir, writer):
    trajs = result["trajectories"]
    for name, traj in trajs.items():
        path = fig_dir / f"{scenario.name}_{name}.png"
        fig = figures.plot_trajectory(traj, path=path, title=f"{scenario.name}: {name}")
        writer.add_image(f"{scenario.name}/{name}", figures.rendered(fig), 0, dataformats="HWC")  # drawn once
        figures.plt.close(fig)
    close = figures.plt.close
    close(figures.plot_comparison(trajs, path=fig_dir / f"{scenario.name}_comparison.png", title=scenario.name,
                                  response=scenario.step))
    proposed = role("proposed")
    if proposed in trajs and "Kp" in trajs[proposed].info:
        close(figures.plot_gains(trajs[proposed], path=fig_dir / f"{scenario.name}_{proposed}_gains.png"))
    if scenario.payload and proposed in trajs:  # FN output with and without the payload (Fig. 12)
        ref = scenario_reference(scenario, plant.dof, rollout["timing"].control_dt, plant.robot.dtype,
                                 plant.robot.device, robot=plant.robot)
        with torch.no_grad():
            free = simulate(plant, controllers[proposed], ref, **rollout)
        close(figures.plot_fn_output({"without payload": free, f"{scenario.payload:g} kg payload": trajs[proposed]},
                                     path=fig_dir / f"{scenario.name}_fn_output.png"))


def _robustness(scenario, grid, plant, controllers, rollout, fig_dir, progress=None, optimal=None,
                optimal_cache=None) -> dict:
    """The grid payload × friction × inertia, every point one batch element of one rollout (and of the optimal
    row's optimisation)."""
    result = robustness_grid(scenario, plant, controllers, grid, progress=progress, optimal=optimal,
                             optimal_cache=optimal_cache, **rollout)
    axes = {k: [float(x) for x in grid[k]] for k in GRID_AXES}
    if fig_dir is not None and result["grid"]["rmse"]:  # some controller finished the grid
        figures.plot_robustness(result["grid"], axes, path=fig_dir / "robustness.png")
    return result
