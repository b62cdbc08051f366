"""python evaluate.py — reload a training run's checkpoints and compare every controller in closed loop.

    python evaluate.py run_dir=outputs/train/two_link-paper_simulation/<time>                  # case 1
    python evaluate.py run_dir=<run> scenario=case3_step
    python evaluate.py run_dir=<run> scenario=all                                              # every scenario
    python evaluate.py checkpoint=<run>/checkpoints/fngs.pt scenario=case2_decoupling

Runs the proposed controller, the tuned PID, computed torque, model-referenced GS and FF-NN + PID
on the same scenario and plant (the run's own plant config), and writes under its output dir:
``metrics.json``, ``metrics.csv``, ``report.md``, ``figures/*.png`` and ``tb/``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter

from fnn_torch import figures
from fnn_torch import metrics as M
from fnn_torch.checkpoint import CheckpointError, check_fingerprint, load_checkpoint
from fnn_torch.config import (ConfigError, build_baseline, build_fnn_controller, build_plant, build_robot, build_scenario,
                              dtype_of, pid_feedback, validate)
from fnn_torch.evaluation import evaluate_scenario, format_table, scenario_reference, trajectory_metrics
from fnn_torch.plant import randomize_plant
from fnn_torch.rollout import COMPILE_MODES, simulate
from fnn_torch.serialization import controller_from_dict

CONF = Path(__file__).resolve().parent / "conf"
REPORT_METRICS = {False: ("rmse", "max_abs_error", "iae", "ise", "coupling_index", "effort", "saturation_fraction"),
                  True: ("overshoot", "rise_time", "settling_time", "steady_state_error", "rmse")}


def locate(cfg: dict) -> tuple[Path, dict]:
    """(checkpoint dir, training config) from run_dir= or checkpoint=."""
    if cfg["checkpoint"]:
        path = Path(cfg["checkpoint"])
        data = load_checkpoint(path)
        if "config" not in data:
            raise CheckpointError(f"checkpoint {path} carries no training config")
        return path.parent, data["config"]
    if not cfg["run_dir"]:
        raise ConfigError("give run_dir=<train run dir> or checkpoint=<file>")
    run_dir = Path(cfg["run_dir"])
    config_file = run_dir / ".hydra" / "config.yaml"
    if not config_file.is_file():
        raise ConfigError(f"run_dir {run_dir} has no .hydra/config.yaml; is it a train.py run dir?")
    return run_dir / "checkpoints", OmegaConf.to_container(OmegaConf.load(config_file), resolve=True)


def load_controllers(ckpt_dir: Path, train_cfg: dict, nominal, plant, control_dt: float) -> dict:
    """Every controller of the comparison, rebuilt from the run's checkpoints and config."""
    fp, mode, n = nominal.fingerprint(), plant.mode, nominal.dof
    ctrl_cfg = train_cfg["controller"]

    def module(name):
        path, kind = ckpt_dir / f"{name}.pt", "pid" if name == "ffnn_pid" else name
        return controller_from_dict(load_checkpoint(path, kind=kind, robot=fp), kind, n) if path.is_file() else None

    ffnn, fngs, pid = module("ffnn"), module("fngs"), module("pid")
    controllers = {}
    if ctrl_cfg["name"] == "fnn":
        if ffnn is None or fngs is None:
            raise CheckpointError(f"{ckpt_dir} lacks ffnn.pt or fngs.pt of the proposed controller")
        controllers["fnn"] = build_fnn_controller(ffnn, fngs, nominal, mode, ctrl_cfg["decoupling"], ctrl_cfg["nominal_bias"])
    if pid is not None:
        controllers["pid"] = pid
    for name in ("ctc", "mrgs"):
        controllers[name] = build_baseline(name, train_cfg["baselines"][name], nominal, plant, control_dt)
    trained_ablation = module("ffnn_pid") if ctrl_cfg["name"] == "ffnn_pid" else None
    if ffnn is not None and trained_ablation is not None:  # the run's main controller: FF-NN + its own tuned PID
        controllers["ffnn_pid"] = build_fnn_controller(ffnn, trained_ablation, nominal, mode, ctrl_cfg["decoupling"])
    elif ffnn is not None and pid is not None:  # the ablation of the end-of-training table
        controllers["ffnn_pid"] = build_fnn_controller(ffnn, pid_feedback(pid, nominal, mode, control_dt), nominal, mode,
                                                       decoupling=False)
    return controllers


def scenario_configs(cfg: dict) -> list[dict]:
    if cfg["scenario"]["name"] != "all":
        return [cfg["scenario"]]
    files = sorted(p for p in (CONF / "scenario").glob("*.yaml") if p.stem != "all")
    return [OmegaConf.to_container(OmegaConf.load(p), resolve=True) for p in files]


def robot_matches(scenario_robot, name: str) -> bool:
    if scenario_robot is None:
        return True
    allowed = scenario_robot if isinstance(scenario_robot, list) else [scenario_robot]
    return name in allowed


def evaluate(cfg: dict, out_dir: Path) -> dict:
    dtype, device = dtype_of(cfg["dtype"]), torch.device(cfg["device"])
    if cfg["num_threads"]:
        torch.set_num_threads(cfg["num_threads"])
    ckpt_dir, train_cfg = locate(cfg)
    validate(train_cfg, sections=["robot", "plant", "controller", "baselines", "trainer"])
    full, locked = build_robot(train_cfg["robot"], dtype, device)
    plant = build_plant(train_cfg["plant"], full, locked)
    nominal = full.lock_joints(locked) if locked else full
    last = ckpt_dir / "last.pt"
    if last.is_file():  # the run's robot must still be the robot it was trained for
        check_fingerprint(load_checkpoint(last).get("robot"), nominal.fingerprint(), str(last))
    T = train_cfg["trainer"]
    control_dt = T["control_dt"]
    controllers = load_controllers(ckpt_dir, train_cfg, nominal, plant, control_dt)
    rollout = {"dt": cfg["dt"] or T["eval_dt"], "control_dt": control_dt, "integrator": cfg["integrator"] or T["eval_integrator"],
               "compile": T["compile"] if cfg["compile"] is None else cfg["compile"]}
    writer = SummaryWriter(str(out_dir / "tb"))
    fig_dir = out_dir / "figures"
    results, report, rows, skipped = [], ["# Closed-loop evaluation", "", f"run: `{ckpt_dir.parent}`", ""], [], []
    for sc_cfg in scenario_configs(cfg):
        if not robot_matches(sc_cfg.get("robot"), full.name):
            msg = f"scenario {sc_cfg['name']} is defined for robot {sc_cfg['robot']}, but the checkpoint was trained for {full.name!r}"
            if cfg["scenario"]["name"] != "all":
                raise ConfigError(msg + " (override scenario.robot=null to run it anyway)")
            skipped.append(msg)
            continue
        sc_cfg = dict(sc_cfg, horizon=cfg["horizon"] or sc_cfg["horizon"])
        grid = sc_cfg.get("grid")
        scenario = build_scenario(sc_cfg)
        if grid:
            result = robustness(scenario, grid, plant, controllers, rollout, fig_dir)
        else:
            result = evaluate_scenario(scenario, plant, controllers, **rollout)
            scenario_figures(scenario, result, plant, controllers, rollout, fig_dir, writer)
        trajs = result.pop("trajectories", None)
        if trajs:
            for name, values in result["controllers"].items():
                for j, v in enumerate(values["rmse"]):
                    writer.add_scalar(f"eval/{scenario.name}/{name}_rmse_j{j}", v, 0)
        results.append(result)
        table = format_table(result, [m for m in REPORT_METRICS[scenario.step] if m in next(iter(result["controllers"].values()))])
        report += [f"## {scenario.name}", "", table.split("\n", 1)[1], "", verdict(result), ""]
        for name, values in result["controllers"].items():
            for metric, per_joint in values.items():
                rows.append([scenario.name, full.name, name, metric, *per_joint])
    if skipped:
        report += ["## skipped", "", *[f"- {s}" for s in skipped], ""]
    writer.close()
    out = results[0] if len(results) == 1 else {"scenarios": results}
    (out_dir / "metrics.json").write_text(json.dumps(_nan_to_null(out), indent=2, allow_nan=False))
    with open(out_dir / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "robot", "controller", "metric", *[f"j{j}" for j in range(nominal.dof)]])
        w.writerows(rows)
    (out_dir / "report.md").write_text("\n".join(report))
    print("\n".join(report))
    print(f"outputs: {out_dir}")
    return out


def _nan_to_null(x):
    """NaN (e.g. a settling time past the horizon) as JSON null: strict JSON has no NaN."""
    if isinstance(x, dict):
        return {k: _nan_to_null(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_null(v) for v in x]
    return None if isinstance(x, float) and math.isnan(x) else x


def verdict(result: dict) -> str:
    """One sentence: who has the lowest mean RMSE, and how the proposed controller compares."""
    ctrls = result["controllers"]
    mean = {n: sum(v["rmse"]) / len(v["rmse"]) for n, v in ctrls.items()}
    best = min(mean, key=mean.get)
    sentence = f"Lowest mean RMSE: **{best}** ({mean[best]:.3g} rad)."
    if "fnn" in mean and "pid" in mean and mean["fnn"] > 0:
        ratio = mean["pid"] / mean["fnn"]
        sentence += (f" Tuned PID / proposed mean RMSE = {ratio:.2f}: the proposed controller is "
                     + ("better." if ratio > 1 else "worse here (the PID wins)."))
    return sentence


def scenario_figures(scenario, result, plant, controllers, rollout, fig_dir, writer):
    trajs = result["trajectories"]
    for name, traj in trajs.items():
        fig = figures.plot_trajectory(traj, path=fig_dir / f"{scenario.name}_{name}.png", title=f"{scenario.name}: {name}")
        writer.add_figure(f"{scenario.name}/{name}", fig, 0)
    figures.plot_comparison(trajs, path=fig_dir / f"{scenario.name}_comparison.png", title=scenario.name,
                            response=scenario.step)
    if "fnn" in trajs and "Kp" in trajs["fnn"].info:
        figures.plot_gains(trajs["fnn"], path=fig_dir / f"{scenario.name}_fnn_gains.png")
    if scenario.payload and "fnn" in controllers:  # FN output with and without the payload (Fig. 12)
        ref = scenario_reference(scenario, plant.dof, rollout["control_dt"], plant.robot.dtype, plant.robot.device)
        with torch.no_grad():
            free = simulate(plant, controllers["fnn"], ref, **rollout)
        figures.plot_fn_output({"without payload": free, f"{scenario.payload:g} kg payload": trajs["fnn"]},
                               path=fig_dir / f"{scenario.name}_fn_output.png")


def robustness(scenario, grid, plant, controllers, rollout, fig_dir) -> dict:
    """The grid payload × friction × inertia, every point one batch element of one rollout."""
    axes = {k: [float(x) for x in grid[k]] for k in ("payload", "friction_scale", "inertia_scale")}
    points = torch.cartesian_prod(*(torch.tensor(v, dtype=torch.float64) for v in axes.values()))  # (P, 3)
    batched = randomize_plant(plant, points.shape[0], values={k: points[:, i] for i, k in enumerate(axes)})
    ref = scenario_reference(scenario, plant.dof, rollout["control_dt"], plant.robot.dtype, plant.robot.device,
                             batch=points.shape[0])
    result = {"scenario": scenario.name, "robot": plant.robot.name, "controllers": {}, "grid": {
        "points": [dict(zip(axes, p)) for p in points.tolist()], "rmse": {}}}
    for name, ctrl in controllers.items():
        with torch.no_grad():
            traj = simulate(batched, ctrl, ref, **rollout)
        values = trajectory_metrics(traj, batched)
        result["controllers"][name] = M.summarize(values)
        result["grid"]["rmse"][name] = values["rmse"].mean(-1).tolist()  # per grid point, mean over joints
    figures.plot_robustness(result["grid"], axes, path=fig_dir / "robustness.png")
    return result


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
def main(cfg: DictConfig) -> dict:
    config = OmegaConf.to_container(cfg, resolve=True)
    try:
        validate(config, sections=["scenario"])
        if config["compile"] is not None and config["compile"] not in COMPILE_MODES:
            raise ConfigError(f"config key compile is {config['compile']!r}; "
                              "choose true, false, auto or null (the run's trainer.compile)")
        return evaluate(config, Path(HydraConfig.get().runtime.output_dir))
    except (CheckpointError, ConfigError) as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    main()
