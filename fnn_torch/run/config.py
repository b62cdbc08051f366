"""The config schema and its validation: plain config dict → validated config dict.

Only the scripts see a ``DictConfig``; they pass ``OmegaConf.to_container`` output here.
:func:`validate` checks the whole resolved config against the dataclasses below (types, ranges and
the relations between keys) before any work; :func:`~fnn_torch.run.experiment.build_experiment` then
turns it into library objects. Every error is a one-line :class:`ConfigError` naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import torch
from omegaconf import OmegaConf

from ..control.registry import (
    CTCSection,
    FGSPIDSection,
    MRGSSection,
    PIDSection,
    controller_spec,
)
from ..eval.task import HOMES
from ..learn.logs import LogSettings
from ..learn.training import LOSSES, LR_SCHEDULES
from ..model.friction import FRICTION_MODELS
from ..schema import (
    ConfigError,
    at_least,
    boolean,
    check_section,
    check_top_level,
    finite,
    non_negative,
    one_of,
    positive,
    rule,
    seed_range,
)
from ..sim.disturbance import DISTURBANCES
from ..sim.integrators import INTEGRATORS
from ..sim.reference import REFERENCES
from ..sim.rollout import COMPILE_MODES

__all__ = ["ConfigError", "validate", "validate_scenario", "dtype_of", "RESUMABLE_KEYS", "DTYPES",
           "validate_evaluate", "check_top_level", "upgrade_config", "MOVED_KEYS"]

DTYPES = {"float32": torch.float32, "float64": torch.float64}
# task.protocol: held_out trains on references drawn from the scenario families (never the evaluation's own);
# paper trains on the scenario's target trajectory itself, as the paper did (reported separately).
PROTOCOLS = ("held_out", "paper")
SELECTIONS = ("best_val", "last")  # trainer.select: the epoch kept, best on the validation set or the last one


def robot_dir_name(name: str) -> str:
    """A robot's name in a run dir: a URDF path gives its stem (never an absolute path in a directory name)."""
    return Path(name).stem if str(name).lower().endswith(".urdf") else str(name)


if not OmegaConf.has_resolver("robot_dir"):  # ${robot_dir:${robot.name}} in conf/train.yaml's hydra.run.dir
    OmegaConf.register_new_resolver("robot_dir", robot_dir_name)
# Keys a resumed run may change (anything else must equal the run's own config): more epochs,
# a later stop, and how the run shows progress or uses the machine.
RESUMABLE_KEYS = ("resume", "overwrite", "num_threads", "trainer.fngs.epochs", "trainer.pid.epochs",
                  "trainer.stop_after", "trainer.progress", "trainer.compile", "trainer.memory_budget_gb")


def _reference_kind(v) -> bool:
    return isinstance(v, dict) and v.get("kind") in REFERENCES


def _reference():
    return rule(_reference_kind, "a mapping with kind: " + ", ".join(REFERENCES) + " and its parameters")


def _range():
    return rule(lambda v: len(v) == 2 and all(math.isfinite(x) for x in v) and 0 <= v[0] <= v[1],
                "[low, high] with 0 <= low <= high < inf")


# -- sections -------------------------------------------------------------------------------------
@dataclass
class RobotSection:
    name: str = rule(lambda v: bool(v), "a built-in robot name or a URDF path (robot=urdf robot.name=/path/arm.urdf)")
    locked: Optional[dict[str, float]] = rule(lambda v: all(math.isfinite(x) for x in v.values()),
                                              "{joint: finite position}", optional=True)
    active: Optional[list[str]] = rule(lambda v: v is None or len(v) > 0, "a non-empty list of joint names or null")
    locked_at: float = finite()


@dataclass
class ServoSection:  # eq. 9, Table 2
    kp: float = positive()  # V/rad
    ka: float = positive()
    kv: float = non_negative()  # V s/rad
    voltage_limit: float = positive()  # V


@dataclass
class PlantSection:
    mode: str = one_of(("servo", "torque"))
    friction: list[str] = rule(lambda v: all(x in FRICTION_MODELS for x in v),
                               "a list of " + ", ".join(FRICTION_MODELS))
    friction_eps: float = positive()
    stribeck_velocity: float = positive()
    servo: ServoSection
    deadzone: float = non_negative()
    backlash: float = non_negative()
    sensor_noise: float = non_negative()
    velocity_noise: float = non_negative()
    quantization: float = non_negative()
    payload: float = non_negative()
    disturbance: Optional[dict[str, Any]] = rule(
        lambda v: v is None or v.get("kind") in DISTURBANCES,
        "null or {kind: " + " | ".join(DISTURBANCES) + ", params: {...}}")
    fd_method: str = one_of(("aba", "crba"))


@dataclass
class BaselinesSection:
    pid: PIDSection
    fgs_pid: FGSPIDSection
    ctc: CTCSection
    mrgs: MRGSSection


@dataclass
class RandomizationSection:  # uniform per batch element
    payload: list[float] = _range()
    friction_scale: list[float] = _range()
    inertia_scale: list[float] = _range()


@dataclass
class TaskSection:
    ffnn_samples: int = at_least(2)
    ffnn_reference: dict[str, Any] = _reference()
    horizon: float = positive()
    batch: int = at_least(1)
    reference: dict[str, Any] = _reference()
    randomization: RandomizationSection
    home: str = one_of(HOMES)
    protocol: str = one_of(PROTOCOLS)
    val_batch: int = at_least(1)


@dataclass
class FFNNFit:
    iterations: int = at_least(0)
    lr: float = positive()
    batch_size: int = at_least(1)


@dataclass
class ClosedLoopFit:
    epochs: int = at_least(0)
    lr: float = positive()


@dataclass
class TrainerSection:
    ffnn: FFNNFit
    fngs: ClosedLoopFit
    pid: ClosedLoopFit
    clip: float = non_negative()
    effort_weight: float = non_negative()
    truncate_every: Optional[int] = at_least(1, optional=True)
    checkpoint_every: Optional[int] = at_least(1, optional=True)
    save_every: int = at_least(1)
    val_every: int = at_least(1)
    histograms_every: int = at_least(1)
    figures_every: int = at_least(1)
    val_horizon: float = positive()
    eval_horizon: float = positive()
    stop_after: Optional[int] = at_least(1, optional=True)
    progress: bool = boolean()
    compile: Union[bool, str] = one_of(COMPILE_MODES)
    memory_budget_gb: Optional[float] = positive(optional=True)
    loss: str = one_of(LOSSES)
    lr_schedule: str = one_of(LR_SCHEDULES)
    lr_final: float = rule(lambda v: 0 < v <= 1, "a fraction in (0, 1] of the learning rate")
    select: str = one_of(SELECTIONS)


@dataclass
class LoopTiming:  # conf/timing/default.yaml: one sampled loop (fnn_torch.sim.timing.Timing)
    dt: float = positive()  # s, integration step
    control_dt: float = positive()  # s, control period (ZOH)
    integrator: str = one_of(INTEGRATORS)


@dataclass
class EvalTiming(LoopTiming):
    check: bool = boolean()  # rerun at the check step (evaluation.convergence_step) and flag a metric that moves


@dataclass
class TimingSection:
    train: LoopTiming  # the training rollouts (stage 2, the tuned baselines, validation)
    eval: EvalTiming  # the evaluation table (train.py's last stage, evaluate.py)


@dataclass
class GridSection:
    payload: list[float] = rule(lambda v: len(v) > 0 and all(x >= 0 for x in v), "a non-empty list of kg >= 0")
    friction_scale: list[float] = rule(lambda v: len(v) > 0 and all(x >= 0 for x in v), "a non-empty list >= 0")
    inertia_scale: list[float] = rule(lambda v: len(v) > 0 and all(x > 0 for x in v), "a non-empty list > 0")


@dataclass
class ScenarioSection:
    name: str
    robot: Optional[Any] = rule(lambda v: v is None or isinstance(v, (str, list)), "a robot name, a list or null")
    reference: dict[str, Any] = _reference()
    horizon: float = positive()
    payload: float = non_negative()
    step: bool = boolean()
    coupling: bool = boolean()
    home: str = one_of(HOMES)
    grid: Optional[GridSection] = rule(lambda v: True, "a grid or null", optional=True)


SECTIONS = {"robot": RobotSection, "plant": PlantSection, "baselines": BaselinesSection, "task": TaskSection,
            "trainer": TrainerSection, "timing": TimingSection, "scenario": ScenarioSection, "logs": LogSettings}
TOP_LEVEL = {
    "seed": seed_range(), "num_threads": at_least(1, optional=True),
    "device": rule(lambda v: isinstance(v, str) and v.split(":")[0] in ("cpu", "cuda", "mps"), "cpu, cuda or cuda:N"),
    "dtype": one_of(DTYPES), "resume": boolean(), "overwrite": boolean(),
    "experiment_name": rule(lambda v: isinstance(v, str) and v != "", "a non-empty string"),
    "data": rule(lambda v: isinstance(v, str) and v != "",
                 "a measured log (.csv, .npz) or a directory of them (fnn_torch/learn/logs.py)", optional=True),
}


def _multiple(fine: float, coarse: float) -> bool:
    ratio = coarse / fine
    return ratio >= 1 - 1e-9 and abs(ratio - round(ratio)) < 1e-6


# Where the timing keys of 0.1 (under trainer) live now: conf/timing/default.yaml.
MOVED_KEYS = {"trainer.dt": "timing.train.dt", "trainer.control_dt": "timing.train.control_dt",
              "trainer.integrator": "timing.train.integrator", "trainer.eval_dt": "timing.eval.dt",
              "trainer.eval_integrator": "timing.eval.integrator", "trainer.eval_check": "timing.eval.check"}


def upgrade_config(cfg: dict) -> dict:
    """A config saved by 0.1 (a run dir's ``.hydra/config.yaml``, a checkpoint's config) in today's layout.

    Its ``trainer.{dt, control_dt, integrator, eval_dt, eval_integrator, eval_check}`` become the
    ``timing`` section (:data:`MOVED_KEYS`; the evaluation's control period is the training one, and a run
    saved before ``eval_check`` existed had no check). Today's configs pass unchanged; one with both
    spellings is refused in one line.
    """
    trainer = cfg.get("trainer")
    old = [k for k in MOVED_KEYS if isinstance(trainer, dict) and k.split(".", 1)[1] in trainer]
    if not old:
        return cfg
    if "timing" in cfg:
        raise ConfigError(f"config key {old[0]} is now {MOVED_KEYS[old[0]]} (conf/timing/default.yaml); "
                          f"give {MOVED_KEYS[old[0]]} instead")
    trainer = dict(trainer)
    t = {k.split(".", 1)[1]: trainer.pop(k.split(".", 1)[1]) for k in old}
    train = {"dt": t.get("dt"), "control_dt": t.get("control_dt"), "integrator": t.get("integrator")}
    evaluation = {"dt": t.get("eval_dt"), "control_dt": t.get("control_dt"), "integrator": t.get("eval_integrator"),
                  "check": t.get("eval_check", False)}
    return {**cfg, "trainer": trainer, "timing": {"train": train, "eval": evaluation}}


def _check_timing(t: dict) -> None:
    """The relations between the timing keys: each period a whole multiple of its step, one control period."""
    for use in ("train", "eval"):
        if not _multiple(t[use]["dt"], t[use]["control_dt"]):
            raise ConfigError(f"config key timing.{use}.control_dt is {t[use]['control_dt']}; give a whole multiple "
                              f"of timing.{use}.dt = {t[use]['dt']}")
    if t["eval"]["control_dt"] != t["train"]["control_dt"]:
        raise ConfigError(f"config key timing.eval.control_dt is {t['eval']['control_dt']}; allowed: "
                          f"timing.train.control_dt = {t['train']['control_dt']} (the controllers run at one period)")


def validate(cfg: dict, sections=None) -> dict:
    """The whole training config checked; returns it as plain typed data (ints where ints belong).

    With ``sections`` only those are checked (the evaluator reads a run's robot, plant,
    controller, baselines, trainer and timing). A config of 0.1 is read through :func:`upgrade_config`.
    """
    cfg = dict(upgrade_config(cfg))
    if sections is None:
        check_top_level(cfg, TOP_LEVEL, ["controller", *SECTIONS])
        _check_device(cfg["device"])
    names = [s for s in (sections or [*SECTIONS, "controller"])]
    for name in names:
        if name not in cfg:
            raise ConfigError(f"config key {name} is missing")
        if name == "controller":
            if not isinstance(cfg[name], dict):
                raise ConfigError(f"config key controller must be a mapping, got {cfg[name]!r}")
            cfg[name] = check_section(cfg[name], controller_spec(cfg[name].get("name")).schema, "controller")
        else:
            cfg[name] = check_section(cfg[name], SECTIONS[name], name)
    if "logs" in names and cfg["logs"]["order"] >= cfg["logs"]["window"]:
        raise ConfigError(f"config key logs.order is {cfg['logs']['order']}; allowed: an integer in [2, logs.window) "
                          f"= [2, {cfg['logs']['window']})")
    if "timing" in names:
        _check_timing(cfg["timing"])
    return cfg


def validate_scenario(section: dict, key: str = "scenario") -> dict:
    return check_section(section, ScenarioSection, key)


def _optimal_options(v) -> bool:
    if v is None:
        return True
    if not isinstance(v, dict) or set(v) - {"max_iterations", "tolerance"}:
        return False
    n, tol = v.get("max_iterations", 1), v.get("tolerance", 1.0)
    return (isinstance(n, int) and not isinstance(n, bool) and n >= 1 and isinstance(tol, (int, float))
            and not isinstance(tol, bool) and 0 < tol and math.isfinite(tol))


EVALUATE_TOP_LEVEL = {
    "run_dir": rule(lambda v: v is None or isinstance(v, str), "a train run dir", optional=True),
    "checkpoint": rule(lambda v: v is None or isinstance(v, str), "a checkpoint file", optional=True),
    "runs": rule(lambda v: (isinstance(v, str) and v != "")
                 or (isinstance(v, list) and len(v) >= 2 and all(isinstance(x, str) and x for x in v)),
                 "a sweep dir (train.py -m) or a list of at least 2 train run dirs", optional=True),
    "num_threads": TOP_LEVEL["num_threads"], "device": TOP_LEVEL["device"], "dtype": TOP_LEVEL["dtype"],
    "horizon": positive(optional=True), "dt": positive(optional=True),
    "integrator": one_of(INTEGRATORS, optional=True), "compile": one_of(COMPILE_MODES, optional=True),
    "overwrite": boolean(),
    "check_convergence": rule(lambda v: isinstance(v, bool), "true or false (the run's timing.eval.check)",
                              optional=True),
    "optimal": rule(_optimal_options, "null or {max_iterations: int >= 1, tolerance: > 0} (the optimal row's options)",
                    optional=True),
}


def validate_evaluate(cfg: dict) -> dict:
    """``evaluate.py``'s own keys (null: the run's value) and its scenario.

    One of ``run_dir``, ``checkpoint`` or ``runs`` (several runs of one experiment, differing in seed).
    """
    cfg = dict(cfg)
    check_top_level(cfg, EVALUATE_TOP_LEVEL, ["scenario"])
    given = [k for k in ("run_dir", "checkpoint", "runs") if cfg[k] is not None]
    if len(given) > 1:
        raise ConfigError(f"config keys {' and '.join(f'{k}={cfg[k]!r}' for k in given)} are given together; "
                          "give one of run_dir (one run), checkpoint (one file) or runs (statistics over seeds)")
    _check_device(cfg["device"])
    cfg["scenario"] = validate_scenario(cfg.get("scenario"))
    return cfg


def _check_device(name: str) -> None:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"config key device is {name!r}, but CUDA is not available here; use device=cpu")
    if name.startswith("mps") and not torch.backends.mps.is_available():
        raise ConfigError(f"config key device is {name!r}, but MPS is not available here; use device=cpu")


def dtype_of(name: str) -> torch.dtype:
    if name not in DTYPES:
        raise ConfigError(f"config key dtype is {name!r}; choose float32 or float64")
    return DTYPES[name]
