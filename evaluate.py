"""python evaluate.py — reload a training run's checkpoints and compare every controller in closed loop.

    python evaluate.py run_dir=outputs/train/two_link-paper_simulation/<time>                  # case 1
    python evaluate.py run_dir=<run> scenario=case3_step
    python evaluate.py run_dir=<run> scenario=all                                              # every scenario
    python evaluate.py checkpoint=<run>/checkpoints/fngs.pt scenario=case2_decoupling
    python evaluate.py runs=outputs/train/multirun/<time>                                      # statistics over seeds
    python evaluate.py runs=[<run seed 0>,<run seed 1>,<run seed 2>] scenario=all

Runs the proposed controller, the tuned PID, computed torque, model-referenced GS and FF-NN + PID
on the same scenario and plant (the run's own plant config), and writes under its output dir:
``metrics.json``, ``metrics.csv``, ``report.md``, ``figures/*.png`` and ``tb/``. A run that has
not finished is evaluated with the checkpoints it has and marked "unfinished (stage, epoch)"; a
controller that diverges in a scenario is reported as diverged, and the others go on.

With ``runs=`` every run of one experiment (same config but for the seed) is evaluated the same
way, and the outputs hold, per scenario, controller, metric and joint, the mean over seeds with
its 95 % Student-t interval and the main controller's paired differences against each baseline
(:mod:`fnn_torch.eval.statistics`); figures and ``tb/`` are those of the first run.
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter

from fnn_torch.eval import figures
from fnn_torch.eval import statistics as S
from fnn_torch.eval.evaluation import (
    GRID_AXES,
    evaluate_scenario,
    format_table,
    robustness_grid,
    scenario_applies,
    scenario_reference,
    verdict,
)
from fnn_torch.eval.metrics import METRIC_UNITS
from fnn_torch.run.checkpoint import CheckpointError, load_checkpoint
from fnn_torch.run.cli import run_cli, save_config_dir
from fnn_torch.run.config import (
    ConfigError,
    Experiment,
    build_scenario,
    validate,
    validate_evaluate,
    validate_scenario,
)
from fnn_torch.run.rundir import (
    RUN_SECTIONS,
    RunDir,
    config_diff,
    load_controllers,
    read_run_dir,
    removed_if_left_empty,
    run_experiment,
)
from fnn_torch.sim.rollout import simulate

CONF = Path(__file__).resolve().parent / "conf"
REPORT_METRICS = {False: ("rmse", "max_abs_error", "iae", "ise", "coupling_index", "reversal_rmse", "lag", "effort",
                          "saturation_fraction"),
                  True: ("overshoot", "rise_time", "settling_time", "steady_state_error", "rmse")}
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


def locate(cfg: dict) -> tuple[Path, dict]:
    """(checkpoint dir, training config) from run_dir= or checkpoint=."""
    if cfg["checkpoint"]:
        path = Path(cfg["checkpoint"])
        data = load_checkpoint(path)
        if "config" not in data:
            raise CheckpointError(f"checkpoint {path} carries no training config")
        return path.parent, data["config"]
    if not cfg["run_dir"]:
        raise ConfigError("give run_dir=<train run dir>, checkpoint=<file> or runs=<sweep dir or [dirA,dirB,...]>")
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


def scenario_configs(cfg: dict) -> list[dict]:
    if cfg["scenario"]["name"] != "all":
        return [cfg["scenario"]]
    files = sorted(p for p in (CONF / "scenario").glob("*.yaml") if p.stem != "all")
    return [validate_scenario(OmegaConf.to_container(OmegaConf.load(p), resolve=True), f"scenario ({p.name})")
            for p in files]


def evaluate(cfg: dict, out_dir: Path) -> dict:
    if cfg["num_threads"]:
        torch.set_num_threads(cfg["num_threads"])
    if cfg["runs"] is None:
        runs = [prepare(cfg, *locate(cfg))]
    else:  # every run checked and rebuilt before the output dir exists
        paths = run_dirs(cfg["runs"])
        located = [read_run_dir(p, key="runs entry") for p in paths]
        check_same_experiment(paths, [train_cfg for _, train_cfg in located])
        runs = [prepare(cfg, ckpt_dir, train_cfg) for ckpt_dir, train_cfg in located]

    with RunDir(out_dir, cfg, {}) as out:  # an evaluation's own dir: locked, never overwritten
        out.lock()
        if (out_dir / "report.md").exists() and not cfg["overwrite"]:
            raise ConfigError(f"{out_dir} already holds an evaluation; choose another hydra.run.dir or overwrite=true")
        save_config_dir(out_dir, cfg, list(HydraConfig.get().overrides.task),
                        OmegaConf.to_yaml({"hydra": HydraConfig.get()}))
        if cfg["runs"] is None:
            return write_outputs(out_dir, runs[0])
        return write_aggregate(out_dir, runs)


def prepare(cfg: dict, ckpt_dir: Path, train_cfg: dict) -> Run:
    """A run's experiment, controllers and scenarios, checked: a scenario that cannot run is an error here."""
    train_cfg = validate(train_cfg, sections=list(RUN_SECTIONS))
    exp = run_experiment(train_cfg, cfg["dtype"], cfg["device"])
    status = run_status(ckpt_dir, exp)
    controllers = load_controllers(ckpt_dir, exp)
    trainer = train_cfg["trainer"]
    rollout = {"dt": cfg["dt"] or trainer["eval_dt"], "control_dt": exp.control_dt,
               "integrator": cfg["integrator"] or trainer["eval_integrator"],
               "compile": trainer["compile"] if cfg["compile"] is None else cfg["compile"]}
    scenarios, skipped = [], []
    for sc_cfg in scenario_configs(cfg):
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
    convergence = trainer["eval_check"] if cfg["check_convergence"] is None else cfg["check_convergence"]
    return Run(ckpt_dir.parent, ckpt_dir, train_cfg, exp, status, controllers, rollout, scenarios, skipped,
               cfg["optimal"], convergence)


def evaluate_run(run: Run, fig_dir: Path | None = None, writer: SummaryWriter | None = None,
                 optimal_cache: dict | None = None) -> list[dict]:
    """Every scenario of ``run``: one result per scenario (evaluation.evaluate_scenario's layout).

    Figures go to ``fig_dir`` and RMSE scalars and figures to ``writer``, where given. ``optimal_cache``
    shares the optimal rows between the seeds of one experiment (one optimisation per scenario).
    """
    if run.status:
        print(f"note: {run.path} is {run.status}; evaluating the checkpoints it has")
    results = []
    for scenario, grid in run.scenarios:
        if grid:
            result = robustness(scenario, grid, run.exp.plant, run.controllers, run.rollout, fig_dir)
        else:
            result = evaluate_scenario(scenario, run.exp.plant, run.controllers, optimal=run.optimal,
                                       optimal_cache=optimal_cache, convergence=run.convergence, **run.rollout)
            if fig_dir is not None:
                scenario_figures(scenario, result, run.exp.plant, run.controllers, run.rollout, fig_dir, writer)
        trajectories = result.pop("trajectories", None) or {}
        for name in trajectories if writer is not None else ():
            for j, v in enumerate(result["controllers"][name]["rmse"]):
                writer.add_scalar(f"eval/{scenario.name}/{name}_rmse_j{j}", v, 0)
        if run.status:
            result["run"] = run.status  # "unfinished (stage, epoch)"
        results.append(result)
    return results


def report_metrics(scenario, result: dict) -> list[str]:
    """The metrics a report table shows for ``scenario``: those of REPORT_METRICS the result has."""
    first = next(iter(result["controllers"].values()))
    return [m for m in REPORT_METRICS[scenario.step] if m in first]


def write_outputs(out_dir: Path, run: Run) -> dict:
    """One run's evaluation: metrics.json, metrics.csv, report.md, figures/ and tb/."""
    writer = SummaryWriter(str(out_dir / "tb"))
    header = f"run: `{run.path}`" + (f" — **{run.status}**" if run.status else "")
    report, rows = ["# Closed-loop evaluation", "", header, ""], []
    results = evaluate_run(run, out_dir / "figures", writer)
    writer.close()
    for (scenario, _), result in zip(run.scenarios, results):
        table = format_table(result, report_metrics(scenario, result))
        report += [f"## {scenario.name}", "", table.split("\n", 1)[1], "", verdict(result), ""]
        for name, values in result["controllers"].items():
            for metric, per_joint in values.items():
                rows.append([scenario.name, run.exp.robot.name, name, metric, *per_joint])
    if run.skipped:
        report += ["## skipped", "", *[f"- {s}" for s in run.skipped], ""]
    out = results[0] if len(results) == 1 else {"scenarios": results}
    header = ["scenario", "robot", "controller", "metric", *[f"j{j}" for j in range(run.exp.dof)]]
    return _write(out_dir, out, [header, *rows], report)


def write_aggregate(out_dir: Path, runs: list[Run]) -> dict:
    """Statistics over the seeds of ``runs``: each run evaluated as by itself, then aggregated."""
    writer = SummaryWriter(str(out_dir / "tb"))
    per_run, cache = [], {}  # one optimal row per scenario: it depends on the plant and reference, not the seed
    for i, run in enumerate(runs):  # figures and tb/ of the first run only
        print(f"evaluating run {i + 1}/{len(runs)} (seed {run.config['seed']}): {run.path}")
        results = evaluate_run(run, out_dir / "figures" if i == 0 else None, writer if i == 0 else None, cache)
        per_run.append({"run_dir": str(run.path), "seed": run.config["seed"], "status": run.status,
                        "scenarios": results})
    writer.close()
    main = runs[0].config["controller"]["name"]
    aggregate = S.aggregate_runs(per_run, main, CONFIDENCE)
    metrics = {sc.name: report_metrics(sc, result)
               for (sc, _), result in zip(runs[0].scenarios, per_run[0]["scenarios"])}
    report = aggregate_report(aggregate, per_run, metrics)
    if runs[0].skipped:
        report += ["## skipped", "", *[f"- {s}" for s in runs[0].skipped], ""]
    out = {"runs": per_run, "aggregate": aggregate}
    return _write(out_dir, out, aggregate_rows(aggregate), report)


def _write(out_dir: Path, out: dict, rows: list[list], report: list[str]) -> dict:
    (out_dir / "metrics.json").write_text(json.dumps(_nan_to_null(out), indent=2, allow_nan=False))
    with open(out_dir / "metrics.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    (out_dir / "report.md").write_text("\n".join(report))
    print("\n".join(report))
    print(f"outputs: {out_dir}")
    return out


# -- statistics over seeds: report and CSV --------------------------------------------------------
def _num(v) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.3g}"


def _mean_pm(s: dict) -> str:
    """"mean ± half-width (n)"; the mean alone where n < 2."""
    if s["n"] < 2:
        return f"{_num(s['mean'])} ({s['n']})"
    return f"{_num(s['mean'])} ± {_num(s['half_width'])} ({s['n']})"


def _mean_interval(s: dict) -> str:
    """"mean [low, high] (n)"."""
    if s["n"] < 2:
        return f"{_num(s['mean'])} ({s['n']})"
    return f"{_num(s['mean'])} [{_num(s['low'])}, {_num(s['high'])}] ({s['n']})"


def _status_counts(states: list) -> str:
    """"ok (2/3), lost j1 (1/3)": each status and in how many runs."""
    counts = {}
    for s in states:
        counts[s or "n/a"] = counts.get(s or "n/a", 0) + 1
    return ", ".join(f"{s} ({k}/{len(states)})" for s, k in counts.items())


def aggregate_report(agg: dict, per_run: list[dict], metrics: dict[str, list[str]]) -> list[str]:
    """report.md over seeds: per scenario, mean ± half-width (n) per controller, then the paired RMSE table."""
    pct, main = f"{100 * agg['confidence']:g} %", agg["main"]
    lines = ["# Closed-loop evaluation over seeds", "",
             f"{len(per_run)} runs of one experiment (seeds {', '.join(map(str, agg['seeds']))}); cells are the "
             f"mean over seeds ± the half-width of its {pct} Student-t interval (n: runs where the metric is defined).",
             "", *[f"- seed {r['seed']}: `{r['run_dir']}`" + (f" — **{r['status']}**" if r["status"] else "")
                   for r in per_run], ""]
    for sc in agg["scenarios"]:
        names = list(sc["controllers"])
        dof = len(sc["controllers"][names[0]]["rmse"])
        cols = [(m, j) for m in metrics[sc["scenario"]] for j in range(dof)]
        lines += [f"## {sc['scenario']}", "",
                  "| controller | " + " | ".join(f"{m} j{j} [{METRIC_UNITS.get(m, '')}]" for m, j in cols)
                  + " | status |", "|---|" + "---:|" * len(cols) + "---|"]
        for n in names:
            cells = [_mean_pm(sc["controllers"][n][m][j]) if m in sc["controllers"][n] else "n/a" for m, j in cols]
            lines.append(f"| {n} | " + " | ".join(cells) + f" | {_status_counts(sc['status'][n])} |")
        diverged = sc.get("diverged", {})
        if diverged:
            lines += ["", *[f"- {n} diverged in {k} of {len(per_run)} runs (left out of its n)"
                            for n, k in diverged.items()]]
        if sc["paired"]:
            lines += ["", f"Paired over seeds, RMSE: Δ = {main} − baseline (mean [{pct} interval] (n)), "
                          f"ratio = {main} / baseline; verdict: does Δ's interval exclude 0?", "",
                      "| baseline | " + " | ".join(f"Δ rmse j{j} [rad] | {main}/baseline j{j} | verdict j{j}"
                                                   for j in range(dof)) + " |",
                      "|---|" + "---:|---:|---|" * dof]
            for b, per_metric in sc["paired"].items():
                cells = [f"{_mean_interval(p['difference'])} | {_mean_interval(p['ratio'])} | {p['verdict']}"
                         for p in per_metric["rmse"]]
                lines.append(f"| {b} | " + " | ".join(cells) + " |")
        if "optimal" in sc:
            lines += ["", f"{main} RMSE × optimal: "
                      + ", ".join(f"j{j} {_mean_interval(r)}" for j, r in enumerate(sc["optimal"]["rmse"]))]
        lines.append("")
    return lines


def aggregate_rows(agg: dict) -> list[list]:
    """metrics.csv over seeds: one row per scenario, controller, versus, quantity, metric, joint and statistic.

    ``quantity`` is ``value`` (the controller's metric; ``versus`` empty), ``difference`` or ``ratio``
    (the main controller against ``versus``); undefined numbers are empty cells.
    """
    rows = [["scenario", "robot", "controller", "versus", "quantity", "metric", "joint", "statistic", "value"]]

    def add(sc, name, versus, quantity, metric, per_joint, verdicts=None):
        for j, s in enumerate(per_joint):
            for stat in ("n", "mean", "low", "high"):
                v = s[stat]
                rows.append([sc["scenario"], sc["robot"], name, versus, quantity, metric, f"j{j}", stat,
                             "" if v is None or (isinstance(v, float) and math.isnan(v)) else v])
            if verdicts:
                rows.append([sc["scenario"], sc["robot"], name, versus, quantity, metric, f"j{j}", "verdict",
                             verdicts[j]])

    for sc in agg["scenarios"]:
        for name, per_metric in sc["controllers"].items():
            for metric, per_joint in per_metric.items():
                add(sc, name, "", "value", metric, per_joint)
        for b, per_metric in sc["paired"].items():
            for metric, per_joint in per_metric.items():
                verdicts = [p["verdict"] for p in per_joint] if "verdict" in per_joint[0] else None
                add(sc, agg["main"], b, "difference", metric, [p["difference"] for p in per_joint], verdicts)
                add(sc, agg["main"], b, "ratio", metric, [p["ratio"] for p in per_joint])
        for metric, per_joint in sc.get("optimal", {}).items():
            add(sc, agg["main"], "optimal", "ratio", metric, per_joint)
    return rows


def _nan_to_null(x):
    """NaN (e.g. a settling time past the horizon) and ±inf (a convergence check whose rollout diverged) as JSON
    null: strict JSON has neither."""
    if isinstance(x, dict):
        return {k: _nan_to_null(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_null(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def scenario_figures(scenario, result, plant, controllers, rollout, fig_dir, writer):
    trajs = result["trajectories"]
    for name, traj in trajs.items():
        path = fig_dir / f"{scenario.name}_{name}.png"
        fig = figures.plot_trajectory(traj, path=path, title=f"{scenario.name}: {name}")
        writer.add_figure(f"{scenario.name}/{name}", fig, 0)
    figures.plot_comparison(trajs, path=fig_dir / f"{scenario.name}_comparison.png", title=scenario.name,
                            response=scenario.step)
    if "fnn" in trajs and "Kp" in trajs["fnn"].info:
        figures.plot_gains(trajs["fnn"], path=fig_dir / f"{scenario.name}_fnn_gains.png")
    if scenario.payload and "fnn" in trajs:  # FN output with and without the payload (Fig. 12)
        ref = scenario_reference(scenario, plant.dof, rollout["control_dt"], plant.robot.dtype, plant.robot.device,
                                 robot=plant.robot)
        with torch.no_grad():
            free = simulate(plant, controllers["fnn"], ref, **rollout)
        figures.plot_fn_output({"without payload": free, f"{scenario.payload:g} kg payload": trajs["fnn"]},
                               path=fig_dir / f"{scenario.name}_fn_output.png")


def robustness(scenario, grid, plant, controllers, rollout, fig_dir) -> dict:
    """The grid payload × friction × inertia, every point one batch element of one rollout."""
    result = robustness_grid(scenario, plant, controllers, grid, **rollout)
    axes = {k: [float(x) for x in grid[k]] for k in GRID_AXES}
    if fig_dir is not None and result["grid"]["rmse"]:  # some controller finished the grid
        figures.plot_robustness(result["grid"], axes, path=fig_dir / "robustness.png")
    return result


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
def main(cfg: DictConfig) -> dict:
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    with removed_if_left_empty(out_dir):  # a refused start leaves no empty output dir behind
        config = validate_evaluate(OmegaConf.to_container(cfg, resolve=True))
        return evaluate(config, out_dir)


if __name__ == "__main__":
    run_cli(main)
