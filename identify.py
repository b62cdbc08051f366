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
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from fnn_torch.learn import identification as ident
from fnn_torch.learn.logs import load_logs
from fnn_torch.model.robot import load_robot
from fnn_torch.run.cli import checked_config, run_cli, save_config_dir
from fnn_torch.run.config import robot_dir_name, validate
from fnn_torch.run.experiment import build_plant, locked_joints, trial
from fnn_torch.run.rundir import RunDirError
from fnn_torch.schema import ConfigError, at_least, check_top_level, rule

TOP_LEVEL = {
    "data": rule(lambda v: isinstance(v, str) and v != "", "a log file (.csv, .npz) or a directory of them"),
    "truth": rule(lambda v: isinstance(v, str) and v != "", "a built-in robot name or a URDF path", optional=True),
    "num_threads": at_least(1, optional=True),
}
SECTIONS = ("robot", "plant", "logs", "identify")  # train.py's robot, plant and logs; identify: ident.IdentifySettings
OUTPUTS = ("identification.json", "report.md")


def check(cfg: dict) -> dict:
    """The whole config, checked before any work (one-line ConfigError naming the key)."""
    check_top_level(cfg, TOP_LEVEL, SECTIONS)
    cfg = validate(cfg, sections=["robot", "plant", "logs"])  # logs: train.py's section and its order < window rule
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


def run(cfg: dict, run_dir: Path, overrides: list[str] | None = None, hydra_yaml: str = "") -> ident.Identification:
    t_start = time.perf_counter()
    if cfg["num_threads"]:
        torch.set_num_threads(cfg["num_threads"])
    taken = [p for p in OUTPUTS if (run_dir / p).exists()]
    if taken:
        raise RunDirError(f"{run_dir} already holds an identification ({', '.join(taken)}); identify.py never "
                          "overwrites one: choose another hydra.run.dir")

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
    runs = trial(f"config key data {cfg['data']!r}", lambda: load_logs(cfg["data"], joints=prior.joint_names))
    lg = cfg["logs"]
    fit, val = trial("config section logs", lambda: ident.torque_samples(
        runs, plant, lg["window"], lg["order"], lg["velocity"], lg["held_out"], lg["exclude_saturated"],
        lg["input_delay"]))

    # -- identify: least squares with the URDF prior, then the physical refinement
    res = trial("identification", lambda: ident.identify(prior, plant, fit, val, cfg["identify"], lg["window"],
                                                          lg["order"], truth=truth))
    truth_pi = None if truth is None else ident.standard_parameters(truth, plant.friction)

    # -- write: URDF + YAML, identification.json, report.md, .hydra/
    run_dir.mkdir(parents=True, exist_ok=True)
    stem = robot_dir_name(cfg["robot"]["name"])
    prior_urdf = Path(prior.source) if prior.source and not locked else None
    comment = f"identified by identify.py from {cfg['data']} (prior {cfg['robot']['name']})"
    urdf = ident.write_identified(res.robot, run_dir, prior_urdf, stem=stem, comment=comment)
    seconds = time.perf_counter() - t_start
    out = {"robot": cfg["robot"]["name"], "data": [str(r.path) for r in runs], "urdf": str(urdf),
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
    (run_dir / "identification.json").write_text(json.dumps(out, indent=1) + "\n")
    text = report(res, cfg, truth_pi, out["data"], seconds)
    (run_dir / "report.md").write_text(text)
    if overrides is not None:
        save_config_dir(run_dir, cfg, overrides, hydra_yaml)
    print(text)
    print(f"identified model: {urdf}  (python train.py robot=urdf robot.name={urdf})")
    return res


@hydra.main(version_base="1.3", config_path="conf", config_name="identify")
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with checked_config(cfg, check, run_dir) as config:  # a refused start leaves no empty run dir behind
        hydra_cfg = HydraConfig.get()
        run(config, run_dir, list(hydra_cfg.overrides.task), OmegaConf.to_yaml({"hydra": hydra_cfg}))


if __name__ == "__main__":
    run_cli(main)
