"""The config schema and the experiment it describes: plain config dict → validated → library objects.

Only ``train.py`` and ``evaluate.py`` see a ``DictConfig``; they pass ``OmegaConf.to_container``
output here. :func:`validate` checks the whole resolved config against the dataclasses below
(types, ranges and the relations between keys) before any work; :func:`build_experiment` then
turns it into the arm, the true plant, the controllers' nominal model and the scenario, the one
setup both entry scripts share. Every error is a one-line :class:`ConfigError` naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import torch
from omegaconf import OmegaConf

from ..control.registry import (
    BASELINES,
    CONTROLLERS,
    CTCSection,
    FGSPIDSection,
    MRGSSection,
    PIDSection,
    controller_spec,
)
from ..eval.task import HOMES, Scenario, check_limits, home_pose, scenario_applies, scenario_reference
from ..learn.logs import LogSettings
from ..learn.training import LOSSES, LR_SCHEDULES
from ..model.actuators import ServoLoop
from ..model.friction import FRICTION_MODELS
from ..model.robot import RobotModel, load_robot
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
from ..sim.disturbance import DISTURBANCES, Disturbance
from ..sim.integrators import INTEGRATORS
from ..sim.plant import Plant, PlantRandomization, make_plant
from ..sim.reference import REFERENCES, Reference, make_reference, reference_parameters, time_grid
from ..sim.rollout import COMPILE_MODES
from ..sim.timing import Timing

__all__ = ["ConfigError", "validate", "validate_scenario", "dtype_of", "build_experiment", "Experiment",
           "build_scenario", "RESUMABLE_KEYS", "DTYPES", "validate_evaluate", "locked_joints", "trial",
           "check_top_level", "upgrade_config", "MOVED_KEYS", "loop_timing", "eval_timing"]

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


# -- the experiment -------------------------------------------------------------------------------
@dataclass
class Experiment:
    """What a config describes: the true plant, the controllers' nominal model, the timing.

    ``timing`` is the training loop's (``timing.train``; None for a config without the section, e.g.
    identify.py's); its ``control_dt`` is the period every controller is built with. The evaluation's is
    :func:`eval_timing`.
    """

    config: dict
    dtype: torch.dtype
    device: torch.device
    robot: RobotModel  # the full arm as loaded
    locked: dict[str, float]  # joints welded at a position
    plant: Plant  # the true plant (payload, locked joints)
    nominal: RobotModel  # what the controllers know: the locked arm, no payload
    timing: Timing | None  # the training loop's timing (timing.train)

    @property
    def dof(self) -> int:
        return self.nominal.dof

    @property
    def control_dt(self) -> float | None:
        """s, the control period of every controller and reference (``timing.control_dt``)."""
        return None if self.timing is None else self.timing.control_dt

    def build_controller(self, name: str, section: dict, ffnn=None):
        """(controller, its trained part or None) of registry entry ``name``, at the period of ``timing``."""
        return CONTROLLERS[name].build(section, self.nominal, self.plant, self.timing, ffnn)


def loop_timing(section: dict) -> Timing:
    """The :class:`~fnn_torch.sim.timing.Timing` of a validated ``timing.train`` or ``timing.eval`` section."""
    return Timing(section["dt"], section["control_dt"], section["integrator"])


def eval_timing(config: dict, dt: float | None = None, integrator: str | None = None) -> Timing:
    """The evaluation's Timing (``timing.eval``), with evaluate.py's ``dt=`` / ``integrator=`` where given."""
    timing = loop_timing(config["timing"]["eval"])
    changes = {k: v for k, v in (("dt", dt), ("integrator", integrator)) if v is not None}
    return trial("config key dt", lambda: timing.replace(**changes)) if changes else timing


def locked_joints(section: dict, robot: RobotModel) -> dict[str, float]:
    names = list(robot.joint_names)
    for key in ("locked", "active"):
        unknown = [j for j in (section[key] or []) if j not in names]
        if unknown:
            raise ConfigError(f"config key robot.{key} names unknown joint(s) {unknown}; joints of "
                              f"{robot.name}: {names}")
    locked = {str(k): float(v) for k, v in (section["locked"] or {}).items()}
    if section["active"] is not None:
        for j in names:
            if j not in section["active"]:
                locked.setdefault(j, float(section["locked_at"]))
    if len(locked) >= len(names):
        raise ConfigError(f"config keys robot.locked/robot.active lock every joint of {robot.name}; leave one free")
    return locked


def build_plant(section: dict, robot: RobotModel, locked: dict[str, float]) -> Plant:
    s = dict(section)
    dist = s.pop("disturbance")
    disturbance = Disturbance(dist["kind"], dict(dist.get("params") or {})) if dist else None
    return make_plant(robot, payload=s.pop("payload"), locked=locked, servo=ServoLoop(**s.pop("servo")),
                      disturbance=disturbance, friction=tuple(s.pop("friction")), **s)


def build_randomization(section: dict) -> PlantRandomization:
    return PlantRandomization(**{k: tuple(float(x) for x in v) for k, v in section.items()})


def build_scenario(section: dict) -> Scenario:
    return Scenario(**{k: v for k, v in section.items() if k != "grid"})


def trial(what: str, fn):
    """Run ``fn`` now, so a bad value fails here in one line instead of after minutes of training."""
    try:
        return fn()
    except ConfigError:
        raise
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigError(f"{what}: {exc}") from None


def build_experiment(config: dict) -> Experiment:
    """The arm, the true plant and the nominal model from a validated config; tries every part once.

    Reference generators and controllers are built once here with the config's parameters, so
    that a bad parameter fails before any file is written.
    """
    dtype, device = dtype_of(config["dtype"]), torch.device(config["device"])
    robot = trial(f"robot {config['robot']['name']!r}",
                   lambda: load_robot(config["robot"]["name"], dtype=dtype, device=device))
    locked = locked_joints(config["robot"], robot)
    plant = trial("config section plant", lambda: build_plant(config["plant"], robot, locked))
    nominal = robot.lock_joints(locked) if locked else robot
    timing = loop_timing(config["timing"]["train"]) if "timing" in config else None
    control_dt = None if timing is None else timing.control_dt
    exp = Experiment(config, dtype, device, robot, locked, plant, nominal, timing)
    for name in BASELINES:
        trial(f"config section baselines.{name}", lambda: exp.build_controller(name, config["baselines"][name]))
    if "task" in config:
        task = config["task"]
        for key, horizon, batch in (("reference", task["horizon"], task["batch"]), ("ffnn_reference", 1.0, 1)):
            ref = trial(f"config key task.{key}", lambda: reference(task[key], horizon, control_dt, exp, batch=batch,
                                                                      seed=config.get("seed"), home=task["home"]))
            try:
                check_limits(ref, exp.nominal, f"config key task.{key} (task.home: {task['home']})")
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        trial("config section task.randomization", lambda: build_randomization(task["randomization"]))
    if "scenario" in config:
        scenario = trial("config section scenario", lambda: build_scenario(config["scenario"]))
        if not scenario_applies(scenario.robot, robot.name):
            raise ConfigError(f"scenario {scenario.name} is defined for robot {scenario.robot}, not {robot.name!r}; "
                              "choose a scenario for any arm (e.g. scenario=arm_sine) or override scenario.robot=null")
        trial(f"config key scenario.reference ({scenario.name})",
               lambda: scenario_reference(scenario, exp.dof, control_dt, dtype, device, robot=exp.nominal))
    return exp


def reference(section: dict, horizon: float, dt: float, exp: Experiment, batch: int, seed: int | None = None,
              home: str = "zero"):
    """A reference from a ``{kind, **params}`` section on the time grid ``0:dt:horizon``, about the ``home`` pose."""
    params = dict(section)
    kind = params.pop("kind")
    if seed is not None and "seed" in reference_parameters(kind):  # a random generator
        params["seed"] = seed
    t = time_grid(horizon, dt, dtype=exp.dtype, device=exp.device)
    ref = make_reference(kind, t, batch=batch, dof=exp.dof, **params)
    if home == "zero":
        return ref
    return Reference(ref.t, ref.q + home_pose(exp.nominal, home).to(ref.q), ref.qd, ref.qdd)
