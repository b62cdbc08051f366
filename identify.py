"""python identify.py — identify the nominal model of an arm from its logs (issue 13 item 2).

    python identify.py data=logs/two_link robot=two_link                            # a built-in URDF as the prior
    python identify.py data=logs/arm.csv robot=urdf robot.name=/path/arm.urdf plant=servo
    python identify.py data=logs/sim robot=two_link truth=/path/true_arm.urdf       # simulated logs: vs the truth

Reads top to bottom: check the config, load the prior (the URDF and its actuator YAML) and the
logs, differentiate them (``logs:``, Savitzky–Golay), fit inertials, armature and friction by
least squares with the URDF as prior, refine them physically (:mod:`fnn_torch.learn.identification`),
then write under the run dir ``outputs/identify/<robot>/<time>/``: ``<robot>.urdf`` +
``<robot>.yaml`` (``python train.py robot=urdf robot.name=<run>/<robot>.urdf`` reads them),
``identification.json`` and ``report.md``. The actuator (``plant.mode``, the servo loop, the
motor constants of the YAML) and the friction law (``plant.friction``, ε, v_s) are taken as known.

The logs are checked for what they claim before any fit (:mod:`fnn_torch.learn.logs`): their period
is ``timing.train.control_dt`` (``logs.resample=true`` resamples instead), their declared mode is
``plant.mode``, their joints are the robot's and their positions within its URDF limits. The fit is
sized first: rows × joints × parameters of the regressor against ``identify.memory_budget_gb`` (null:
half the machine's available memory). Each stage prints a line with the seconds since the start.

The run dir is identify.py's alone: its lock is held for the whole run (a second identify.py into it
is refused in one line), and the outputs are written into a temp dir beside it and moved into place
at once, keeping the dir's own files (lock, owner marker): a kill leaves either no output or all of
it, and a rerun starts clean.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from fnn_torch.learn import identification as ident
from fnn_torch.learn.logs import held_out_cut, load_logs
from fnn_torch.model.robot import load_robot
from fnn_torch.run.cli import checked_config, run_cli, save_config_dir
from fnn_torch.run.config import robot_dir_name, validate
from fnn_torch.run.experiment import build_plant, locked_joints, trial
from fnn_torch.run.rundir import RunDir, RunDirError
from fnn_torch.schema import ConfigError, at_least, check_top_level, kill_point, rule
from fnn_torch.sim.rollout import format_bytes, memory_limit

TOP_LEVEL = {
    "data": rule(lambda v: isinstance(v, str) and v != "", "a log file (.csv, .npz) or a directory of them"),
    "truth": rule(lambda v: isinstance(v, str) and v != "", "a built-in robot name or a URDF path", optional=True),
    "num_threads": at_least(1, optional=True),
}
SECTIONS = ("robot", "plant", "logs", "timing", "identify")  # train.py's robot, plant, logs, timing; identify.py's own
OUTPUTS = ("identification.json", "report.md")


def check(cfg: dict) -> dict:
    """The whole config, checked before any work (one-line ConfigError naming the key)."""
    check_top_level(cfg, TOP_LEVEL, SECTIONS)
    cfg = validate(cfg, sections=["robot", "plant", "logs", "timing"])  # train.py's sections and their rules
    cfg["identify"] = ident.check_settings(cfg.get("identify"))
    if cfg["plant"]["payload"]:
        raise ConfigError(f"config key plant.payload is {cfg['plant']['payload']}; allowed: 0 (what the arm carried "
                          "while logging is part of the arm that is identified)")
    return cfg


def _table(res: ident.Identification, truth_pi: torch.Tensor | None, which: torch.Tensor) -> list[str]:
    head = "| parameter | unit | prior (URDF) | identified |" + (" true | error |" if truth_pi is not None else "") \
        + " data-only σ |"
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    for k in torch.nonzero(which).flatten().tolist():
        name = res.names[k]
        cells = [name, ident.parameter_unit(name), f"{float(res.prior[k]):.6g}", f"{float(res.identified[k]):.6g}"]
        if truth_pi is not None:
            cells += [f"{float(truth_pi[k]):.6g}", _error(res, truth_pi, k)]
        rel = float(res.rel_std[k])
        cells.append(f"{rel:.1%}" if math.isfinite(rel) and rel < 10 else "—")
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def _error(res, truth_pi, k) -> str:
    true, got = float(truth_pi[k]), float(res.identified[k])
    if abs(true) > 1e-9 * float(res.scale[k]):
        return f"{(got - true) / abs(true):+.2%}"
    return f"{(got - true) / float(res.scale[k]):+.2%} of scale"


def _base_table(res: ident.Identification, truth_pi: torch.Tensor | None) -> list[str]:
    """The base parameters (the combinations the data determine), claimed or not."""
    b = res.base
    head = "| base parameter | prior | identified |" + (" true | error |" if truth_pi is not None else "") \
        + " data-only σ | claimed |"
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    values = {"prior": b.T @ res.prior, "identified": b.T @ res.identified}
    if truth_pi is not None:
        values["true"] = b.T @ truth_pi
    for k, name in enumerate(b.names):
        cells = [name, f"{float(values['prior'][k]):.6g}", f"{float(values['identified'][k]):.6g}"]
        if truth_pi is not None:
            true, got = float(values["true"][k]), float(values["identified"][k])
            cells += [f"{true:.6g}", f"{(got - true) / abs(true):+.2%}" if abs(true) > 1e-12 else "—"]
        rel = float(b.rel_std[k])
        cells += [f"{rel:.1%}" if math.isfinite(rel) and rel < 10 else "—", "yes" if bool(b.identifiable[k]) else "no"]
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def report(res: ident.Identification, cfg: dict, truth_pi, files: list[str], seconds: float) -> str:
    rm = res.rmse
    lines = [f"# Identification of {cfg['robot']['name']} from {cfg['data']}", "",
             f"{len(files)} run(s), {res.samples['train']} samples fitted, {res.samples['held_out']} held out "
             f"(last {cfg['logs']['held_out']:.0%} of each run); Savitzky-Golay window {cfg['logs']['window']}, "
             f"order {cfg['logs']['order']}; plant mode {cfg['plant']['mode']}, friction "
             f"{' + '.join(cfg['plant']['friction']) or 'none'}; {seconds:.1f} s.", "",
             "## Fit RMSE (N m, per joint; inverse-dynamics residual through the RNEA)", "",
             "| model | " + " | ".join(f"train {j}" for j in res.robot.joint_names) + " | "
             + " | ".join(f"held-out {j}" for j in res.robot.joint_names) + " |",
             "|---|" + "---|" * (2 * res.robot.dof)]
    for model in ("identified", "prior", "true"):
        if model in rm.get("train", {}):
            vals = rm["train"][model] + rm.get("held_out", {}).get(model, [math.nan] * res.robot.dof)
            lines.append(f"| {model} | " + " | ".join(f"{v:.4g}" for v in vals) + " |")
    n_id = int(res.identifiable.sum())
    lines += ["", f"## Identifiable parameters ({n_id} of {len(res.names)}: data-only σ ≤ "
                  f"{cfg['identify']['tolerance']:.0%} of the URDF value, of the scale where that is 0)", "",
              "Inertials are the standard parameters the dynamics are linear in: mass m, first moment h = m c "
              "(body frame) and the inertia about the body frame's origin (the joint), i_o = i_c + m [c]×ᵀ[c]×.", "",
              *_table(res, truth_pi, res.identifiable), "",
              f"## Set by the prior ({len(res.names) - n_id}: the logs do not determine them alone)", "",
              "Their values keep the identified combinations exact (e.g. a link's mass and the inertia about its "
              "joint are seen only together with the next links'); do not read them as measured.", "",
              *_table(res, truth_pi, ~res.identifiable), "",
              f"## Base parameters ({int(res.base.identifiable.sum())} of {len(res.base.names)} claimed: the "
              "combinations of the parameters above that the data determine)", "",
              "A single inertial parameter is often seen only in such a combination: on a serial arm a link's mass "
              "enters through the previous links' inertias and first moments.", "",
              *_base_table(res, truth_pi), "",
              "Regressor singular values (weighted, scaled): "
              + ", ".join(f"{float(s):.3g}" for s in res.singular_values) + "."
              + f" Least-squares solution physical as it was: {'yes' if res.physical_ls else 'no (refined)'}."]
    return "\n".join(lines) + "\n"


def _progress(t_start: float):
    """A line per stage, with the seconds since the start: a long read or fit is never silent."""
    def say(line: str) -> None:
        print(f"[{time.perf_counter() - t_start:7.1f} s] {line}", flush=True)
    return say


# -- the run dir: locked, and written all at once -----------------------------------------------------
def _siblings(run_dir: Path) -> tuple[Path, Path]:
    """(the temp dir the outputs are written into, where the run dir goes while the temp dir takes its place)."""
    return (run_dir.parent / f".{run_dir.name}.identify.tmp", run_dir.parent / f".{run_dir.name}.identify.old")


def _open_run_dir(run_dir: Path) -> RunDir:
    """The run dir, locked (a second identify.py into it is refused in one line) and checked to hold no output.

    What a killed run left beside it (its temp dirs) is removed: it never reached the run dir."""
    held = RunDir(run_dir, {}, {})
    held.lock()
    for stale in _siblings(run_dir):
        if stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale)
    kill_point("identify:locked")
    taken = [p for p in OUTPUTS if (run_dir / p).exists()]
    if taken:
        held.close()
        raise RunDirError(f"{run_dir} already holds an identification ({', '.join(taken)}); identify.py never "
                          "overwrites one: choose another hydra.run.dir")
    other = sorted(p.name for p in run_dir.iterdir() if not (p.name.startswith(".") and p.is_file()))
    if other:
        held.close()
        raise RunDirError(f"{run_dir} holds {', '.join(other[:3])} but no identification.json (an identification "
                          "that never finished, or another program's files); choose another hydra.run.dir")
    return held


def _into_place(tmp: Path, run_dir: Path) -> None:
    """Put the complete output ``tmp`` where ``run_dir`` is, keeping its files (the held lock, the owner's marker).

    The run dir's files are hard-linked into ``tmp`` (the lock stays the same, still held), then the run dir
    moves aside and ``tmp`` takes its name: a kill before leaves the run dir as it was, a kill between the two
    renames leaves no run dir; neither leaves a partial output, and the next run removes the temp dirs."""
    for entry in run_dir.iterdir():
        try:
            os.link(entry, tmp / entry.name)
        except OSError:  # a file system without hard links
            shutil.copy2(entry, tmp / entry.name)
    old = _siblings(run_dir)[1]
    os.rename(run_dir, old)
    kill_point("identify:swapping")
    os.rename(tmp, run_dir)
    kill_point("identify:swapped")
    shutil.rmtree(old, ignore_errors=True)


def run(cfg: dict, run_dir: Path, overrides: list[str] | None = None, hydra_yaml: str = "") -> ident.Identification:
    t_start = time.perf_counter()
    say = _progress(t_start)
    if cfg["num_threads"]:
        torch.set_num_threads(cfg["num_threads"])
    held = _open_run_dir(run_dir)
    try:
        return _identify(cfg, run_dir, overrides, hydra_yaml, t_start, say)
    finally:
        held.close()


def _identify(cfg: dict, run_dir: Path, overrides, hydra_yaml: str, t_start: float, say) -> ident.Identification:
    # -- build: the prior (URDF + YAML), the known actuator and friction law, the logs
    robot = trial(f"robot {cfg['robot']['name']!r}", lambda: load_robot(cfg["robot"]["name"]))
    locked = locked_joints(cfg["robot"], robot)
    prior = robot.lock_joints(locked) if locked else robot
    if prior.mimic is not None:
        raise ConfigError(f"robot {prior.name!r} has mimic joints; identify.py supports robots without them")
    plant = trial("config section plant", lambda: build_plant(cfg["plant"], prior, {}))
    truth = None
    if cfg["truth"] is not None:
        truth = trial(f"config key truth {cfg['truth']!r}", lambda: load_robot(cfg["truth"]))
        truth = truth.lock_joints(locked) if locked else truth
        if truth.joint_names != prior.joint_names:
            raise ConfigError(f"config key truth: joints {list(truth.joint_names)} differ from the robot's "
                              f"{list(prior.joint_names)}")
    lg = cfg["logs"]
    control_dt = cfg["timing"]["train"]["control_dt"]
    runs = trial(f"config key data {cfg['data']!r}", lambda: load_logs(
        cfg["data"], joints=prior.joint_names, control_dt=control_dt, plant_mode=cfg["plant"]["mode"],
        mode=lg["mode"], resample=lg["resample"], limits=(prior.lower, prior.upper), locked=tuple(locked), say=say))
    rows = sum(r.t.shape[0] for r in runs)
    say(f"read {len(runs)} run(s) from {cfg['data']}: {rows} rows at {control_dt:g} s, {runs[0].mode} mode")
    fit_rows = sum(held_out_cut(max(r.t.shape[0] - lg["window"] + 1, 0), lg["held_out"]) for r in runs)
    _check_size(prior, plant.friction, fit_rows, cfg["identify"]["memory_budget_gb"])
    fit, val = trial("config section logs", lambda: ident.torque_samples(
        runs, plant, lg["window"], lg["order"], lg["velocity"], lg["held_out"], lg["exclude_saturated"],
        lg["input_delay"]))
    say(f"differentiated (Savitzky-Golay, {lg['window']} samples, order {lg['order']}): "
        f"{sum(p.q.shape[0] for p in fit)} samples to fit, {sum(p.q.shape[0] for p in val)} held out")

    # -- identify: least squares with the URDF prior, then the physical refinement
    res = trial("identification", lambda: ident.identify(prior, plant, fit, val, cfg["identify"], lg["window"],
                                                          lg["order"], truth=truth, progress=say))
    truth_pi = None if truth is None else ident.standard_parameters(truth, plant.friction)

    # -- write: URDF + YAML, identification.json, report.md, .hydra/ into a temp dir, then into place at once
    stem = robot_dir_name(cfg["robot"]["name"])
    prior_urdf = Path(prior.source) if prior.source and not locked else None
    comment = f"identified by identify.py from {cfg['data']} (prior {cfg['robot']['name']})"
    urdf = run_dir / f"{stem}.urdf"
    seconds = time.perf_counter() - t_start
    out = {"robot": cfg["robot"]["name"], "data": [str(r.path) for r in runs], "urdf": str(urdf),
           "mode": runs[0].mode, "period": control_dt,
           "resampled": {str(r.path): r.resampled_from for r in runs if r.resampled_from is not None},
           "samples": res.samples, "rmse": res.rmse, "physical_least_squares": res.physical_ls,
           "singular_values": res.singular_values.tolist(), "seconds": seconds,
           "parameters": [{"name": name, "unit": ident.parameter_unit(name), "prior": float(res.prior[k]),
                           "least_squares": float(res.least_squares[k]), "identified": float(res.identified[k]),
                           "scale": float(res.scale[k]),
                           "rel_std": float(res.rel_std[k]) if math.isfinite(res.rel_std[k]) else None,
                           "identifiable": bool(res.identifiable[k]),
                           **({"true": float(truth_pi[k])} if truth_pi is not None else {})}
                          for k, name in enumerate(res.names)],
           "base_parameters": [{"name": name, "coefficients": {res.names[i]: float(c) for i, c in
                                                               enumerate(res.base.T[k].tolist()) if c != 0},
                                "prior": float(res.base.T[k] @ res.prior),
                                "identified": float(res.base.T[k] @ res.identified),
                                "rel_std": float(res.base.rel_std[k]), "identifiable": bool(res.base.identifiable[k]),
                                **({"true": float(res.base.T[k] @ truth_pi)} if truth_pi is not None else {})}
                               for k, name in enumerate(res.base.names)]}
    text = report(res, cfg, truth_pi, out["data"], seconds)
    tmp = _siblings(run_dir)[0]
    tmp.mkdir()
    try:
        ident.write_identified(res.robot, tmp, prior_urdf, stem=stem, comment=comment)
        kill_point("identify:model")
        (tmp / "identification.json").write_text(json.dumps(out, indent=1) + "\n")
        (tmp / "report.md").write_text(text)
        if overrides is not None:
            save_config_dir(tmp, cfg, overrides, hydra_yaml)
        kill_point("identify:written")
        _into_place(tmp, run_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(text)
    print(f"identified model: {urdf}  (python train.py robot=urdf robot.name={urdf})")
    return res


def _check_size(prior, friction, rows: int, budget_gb: float | None) -> None:
    """Refuse in one line a fit whose regressor would not fit ``identify.memory_budget_gb`` (null: the machine)."""
    need, how = ident.design_bytes(prior, friction, rows)
    if budget_gb is not None:
        limit = (budget_gb * 2**30, f"identify.memory_budget_gb = {budget_gb:g}")
    else:
        limit = memory_limit("cpu")
    if limit is not None and need > limit[0]:
        raise ConfigError(f"identifying {prior.name} from {rows} samples needs about {format_bytes(need)} ({how}); "
                          f"the limit is {format_bytes(limit[0])} ({limit[1]}): use fewer or shorter runs (data=), "
                          "or raise identify.memory_budget_gb")


@hydra.main(version_base="1.3", config_path="conf", config_name="identify")
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with checked_config(cfg, check, run_dir, owner="identify") as config:  # refused starts leave no empty dir
        hydra_cfg = HydraConfig.get()
        run(config, run_dir, list(hydra_cfg.overrides.task), OmegaConf.to_yaml({"hydra": hydra_cfg}))


if __name__ == "__main__":
    run_cli(main)
