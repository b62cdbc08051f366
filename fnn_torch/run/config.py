"""The config schema and its validation: plain config dict → validated config dict.

Only the scripts see a ``DictConfig``; they pass ``OmegaConf.to_container`` output here.
:func:`validate` checks the whole resolved config against the dataclasses below (types, ranges and
the relations between keys) before any work; :func:`~fnn_torch.run.experiment.build_experiment` then
turns it into library objects. Every error is a one-line :class:`ConfigError` naming the key.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import torch
from omegaconf import OmegaConf

from ..control.registry import (
    CONTROLLERS,
    TUNED_BASELINES,
    CTCSection,
    FGSPIDSection,
    MRGSSection,
    PIDSection,
    controller_spec,
)
from ..eval.evaluation import convergence_step
from ..eval.optimal import LINEARIZE_ELEMENTS
from ..eval.task import HOMES
from ..learn.logs import LogSettings
from ..learn.training import LOSSES, LR_SCHEDULES
from ..model.friction import FRICTION_MODELS
from ..model.robot import load_robot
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
from ..sim.rollout import (
    BACKWARD_FACTOR,
    COMPILE_MODES,
    STEP_LIMIT,
    STEP_WORDS,
    format_bytes,
    memory_limit,
    rollout_bytes,
)

__all__ = ["ConfigError", "validate", "validate_scenario", "dtype_of", "RESUMABLE_KEYS", "DTYPES",
           "validate_evaluate", "check_top_level", "upgrade_config", "MOVED_KEYS", "check_training_size",
           "check_scenario_size", "nominal_dof"]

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
RESUMABLE_KEYS = ("resume", "overwrite", "restart_at", "num_threads", "trainer.fngs.epochs", "trainer.pid.epochs",
                  "trainer.stop_after", "trainer.progress", "trainer.compile", "trainer.memory_budget_gb")


# restart_at (with resume=true): the stages a finished or stopped run may run again, each tuned baseline (its
# checkpoint name) and the final table; the stages before it keep their checkpoints (the FF-NN and the main
# controller are what the later stages build on, so they are not restartable: train a new run for those).
RESTARTABLE = (*(CONTROLLERS[name].checkpoint for name in TUNED_BASELINES), "eval")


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
    "restart_at": one_of(RESTARTABLE, optional=True, default=None),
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
    spellings is refused in one line. Keys added since (:data:`ADDED_KEYS`) are filled in with the value that
    does what their absence did.
    """
    cfg = _with_added_keys(cfg)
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


# Keys added since 0.1, with the value that does what a config without them did: a saved config that lacks one
# is read with it (so such a run resumes, and is one experiment with a run made today).
ADDED_KEYS = {"logs.resample": False, "logs.mode": None, "restart_at": None,
              "baselines.fgs_pid.integral": "positional"}  # a run saved before the incremental form had the paper's


def _with_added_keys(cfg: dict) -> dict:
    def added(node: dict, path: list[str], value):
        head, rest = path[0], path[1:]
        if not rest:
            return node if head in node else {**node, head: value}
        if not isinstance(node.get(head), dict):
            return node  # the section itself is absent: nothing to fill in
        return {**node, head: added(node[head], rest, value)}

    out = cfg
    for key, value in ADDED_KEYS.items():
        out = added(out, key.split("."), value)
    return out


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
    moved = [k for k in MOVED_KEYS if isinstance(cfg.get("trainer"), dict) and k.split(".", 1)[1] in cfg["trainer"]]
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
    if sections is None:  # a training run: sized before anything is built
        try:
            check_training_size(cfg, nominal_dof(cfg["robot"]))
        except ConfigError as exc:
            named = [k for k in moved if MOVED_KEYS[k] in str(exc)]  # a 0.1 config names the keys as it spells them
            raise ConfigError(str(exc) + "".join(f" ({MOVED_KEYS[k]} is 0.1's {k})" for k in named)) from None
    return cfg


# -- sized before it starts ----------------------------------------------------------------------------
def nominal_dof(section: dict) -> int | None:
    """The joints the controllers drive (the arm less ``robot.locked`` / ``robot.active``), from the URDF alone;
    None where it does not load (build_experiment then says why, in its own words)."""
    try:
        with warnings.catch_warnings():  # build_experiment warns once, when it loads the arm for the run
            warnings.simplefilter("ignore")
            names = load_robot(section["name"]).joint_names
    except (ValueError, OSError):
        return None
    if section["active"] is not None:
        return sum(j in section["active"] for j in names) or None
    return len(names) - sum(j in names for j in (section["locked"] or {}))


def _control_steps(horizon: float, control_dt: float) -> int:
    return round(horizon / control_dt) + 1  # the control instants of 0 : control_dt : horizon (time_grid)


def _substeps(section: dict) -> int:
    return round(section["control_dt"] / section["dt"])


class _Sizes:
    """What one run will hold and run, part by part, compared with the limits; one ConfigError naming the keys."""

    def __init__(self, what: str, limit: tuple[float, str] | None):
        self.what, self.limit = what, limit
        self.memory: list[tuple[float, str]] = []  # (need / limit, message) of each part over its limit
        self.steps: list[tuple[int, str, str]] = []  # (integration steps, how, keys) of each part

    def hold(self, part: str, need: tuple[int, str], keys: str, limit: tuple[float, str] | None = None) -> None:
        """``part`` holds ``need`` = (bytes, how) at once, against ``limit`` (default: the machine's); ``keys``."""
        limit = limit or self.limit
        if limit is not None and need[0] > limit[0]:
            self.memory.append((need[0] / limit[0], f"{part} needs {format_bytes(need[0])} ({need[1]}); the limit is "
                                                    f"{format_bytes(limit[0])} ({limit[1]}): {keys}"))

    def run(self, steps: int, how: str, keys: str) -> None:
        """Integration steps one after another (``how``); ``keys`` lower them."""
        self.steps.append((steps, how, keys))

    def check(self) -> None:
        problems = [max(self.memory)[1]] if self.memory else []
        total = sum(s for s, _, _ in self.steps)
        if total > STEP_LIMIT:
            steps, how, keys = max(self.steps)
            problems.append(f"{self.what} runs {total:.3g} integration steps one after another, {steps:.3g} of them "
                            f"in {how} (the limit is {STEP_LIMIT:.0e}, days of machine time): {keys}")
        if problems:
            raise ConfigError("; and ".join(problems))


def check_training_size(cfg: dict, dof: int | None, available: int | None = None) -> None:
    """Refuse in one line a training config that would not fit the memory or would run for days, before any work.

    From the config's numbers alone (:func:`~fnn_torch.sim.rollout.rollout_bytes`; ``dof``: the arm's driven
    joints, None: unknown, then only the steps are checked). Held at once: a stage-2 epoch (its references,
    records and backward; the backward also against ``trainer.memory_budget_gb`` where that bounds it), a
    validation rollout, stage 1's samples, the scenario reference and curves, the final evaluation table, each
    against :data:`~fnn_torch.sim.rollout.MEMORY_FRACTION` of ``available`` bytes (default: the device's,
    :func:`~fnn_torch.sim.rollout.available_memory`). Run: the integration steps of every rollout of the run,
    against :data:`~fnn_torch.sim.rollout.STEP_LIMIT`.
    """
    task, trainer, train, ev = cfg["task"], cfg["trainer"], cfg["timing"]["train"], cfg["timing"]["eval"]
    control_dt, sub, ev_sub = train["control_dt"], _substeps(train), _substeps(ev)
    main = cfg["controller"]["name"]
    stages = [controller_spec(main).trains] + [CONTROLLERS[b].trains for b in TUNED_BASELINES if b != main]
    epochs = [trainer[s]["epochs"] for s in stages if s is not None]
    validations = sum(math.ceil(e / trainer["val_every"]) + 1 for e in epochs if e > 0)  # and the curves as often
    paper = task["protocol"] == "paper"
    if paper:  # stage 2 on the scenario's target trajectory, one reference
        horizon, batch, keys = cfg["scenario"]["horizon"], 1, "lower scenario.horizon (task.protocol: paper)"
        where = f"scenario.horizon = {horizon:g} s"
    else:
        horizon, batch, keys = task["horizon"], task["batch"], "lower task.horizon or task.batch"
        where = f"task.horizon = {horizon:g} s at task.batch = {batch}"
    T, T_val = _control_steps(horizon, control_dt), _control_steps(min(cfg["scenario"]["horizon"],
                                                                       trainer["val_horizon"]), control_dt)
    T_scenario, T_eval = (_control_steps(cfg[k0][k1], control_dt) for k0, k1 in (("scenario", "horizon"),
                                                                                 ("trainer", "eval_horizon")))
    sizes = _Sizes("training", memory_limit(cfg["device"], available))
    if dof is not None:
        plant = cfg["plant"]
        held = dict(word=DTYPES[cfg["dtype"]].itemsize, disturbance=plant["disturbance"] is not None)
        inputs = 3 + (plant["sensor_noise"] > 0) + (plant["velocity_noise"] > 0)  # q, q̇, q̈ and the noise
        if sum(epochs):
            _stage_2_epoch(sizes, trainer, T, batch, dof, sub, inputs, held, where, keys)
            if not paper:
                sizes.hold(f"a validation rollout of task.horizon = {horizon:g} s at task.val_batch = "
                           f"{task['val_batch']}", rollout_bytes(T, task["val_batch"], dof, substeps=sub,
                                                                  inputs=inputs, **held),
                           "lower task.horizon or task.val_batch")
        sizes.hold(f"stage 1 on task.ffnn_samples = {task['ffnn_samples']:.3g} samples",
                   rollout_bytes(task["ffnn_samples"], 1, dof, word=held["word"], inputs=4, trajectories=0),
                   "lower task.ffnn_samples")  # the reference and its targets
        sizes.hold(f"the scenario reference of scenario.horizon = {cfg['scenario']['horizon']:g} s",
                   rollout_bytes(T_scenario, 1, dof, inputs=3, trajectories=0, word=held["word"]),
                   "lower scenario.horizon")
        sizes.hold(f"a scenario curve of trainer.val_horizon = {trainer['val_horizon']:g} s",
                   rollout_bytes(T_val, 1, dof, substeps=sub, inputs=inputs, **held), "lower trainer.val_horizon")
        sizes.hold(f"the evaluation table of trainer.eval_horizon = {trainer['eval_horizon']:g} s",
                   rollout_bytes(T_eval, 1, dof, substeps=ev_sub, inputs=inputs, trajectories=len(CONTROLLERS) + 1,
                                 **held), "lower trainer.eval_horizon")
    rollouts = sum(epochs) + (0 if paper else validations)
    sizes.run(rollouts * T * sub, f"{rollouts} training and validation rollouts of {T:.3g} control steps x {sub:.3g} "
              f"substeps of timing.train.dt = {train['dt']:g} s",
              f"lower {'scenario.horizon' if paper else 'task.horizon'} or the epochs (trainer.fngs.epochs, "
              "trainer.pid.epochs), or raise timing.train.dt")
    sizes.run(validations * T_val * sub, f"{validations} scenario curves of {T_val:.3g} control steps x {sub:.3g} "
              f"substeps of timing.train.dt = {train['dt']:g} s",
              "lower trainer.val_horizon or raise timing.train.dt")
    check = convergence_step(ev["dt"], ev["control_dt"]) if ev["check"] else None
    runs = len(CONTROLLERS) * (1 + (0 if check is None else ev["dt"] / check))  # the check step: half or twice
    sizes.run(math.ceil(runs * T_eval * ev_sub), f"the evaluation table ({runs:.3g} rollouts of {T_eval:.3g} control "
              f"steps x {ev_sub:.3g} substeps of timing.eval.dt = {ev['dt']:g} s)",
              "lower trainer.eval_horizon or raise timing.eval.dt")
    sizes.check()


def _stage_2_epoch(sizes: _Sizes, trainer: dict, T: int, batch: int, dof: int, sub: int, inputs: int, held: dict,
                   where: str, keys: str) -> None:
    """A stage-2 epoch's references, records and backward against the machine; the backward alone against
    ``trainer.memory_budget_gb``, which bounds it (simulate's memory_budget) when no checkpoint_every is given."""
    bounded = trainer["memory_budget_gb"] is not None or trainer["checkpoint_every"] is not None
    epoch = dict(substeps=sub, grad=True, bounded=bounded, **held)
    fix = keys if bounded else keys + ", or set trainer.memory_budget_gb (gradient checkpointing)"
    if bounded and sub > 1:  # a checkpoint segment holds at least one control period's integration steps
        fix += ", or raise timing.train.dt"
    sizes.hold(f"a stage-2 epoch of {where}", rollout_bytes(T, batch, dof, inputs=inputs, **epoch), fix)
    budget = trainer["memory_budget_gb"]
    if budget is not None and trainer["checkpoint_every"] is None:
        backward = rollout_bytes(T, batch, dof, inputs=0, **epoch)
        if sizes.limit is not None and backward[0] <= sizes.limit[0]:  # the machine would hold it
            fix += f", or raise trainer.memory_budget_gb above {math.ceil(backward[0] / 2**30 * 10) / 10:g}"
        sizes.hold(f"the backward of a stage-2 epoch of {where}", backward, fix,
                   (budget * 2**30, f"trainer.memory_budget_gb = {budget:g}"))


def check_scenario_size(scenario, grid: dict | None, exp, timing, cfg: dict, controllers: int,
                        available: int | None = None) -> None:
    """Refuse in one line an evaluation of ``scenario`` that would not fit the memory or would run for days.

    ``exp`` is the run's Experiment, ``timing`` the evaluation's, ``cfg`` evaluate.py's checked config (``horizon``,
    ``dt``, ``optimal``, ``check_convergence``) and ``controllers`` how many are compared. Upper bounds of both
    ways the controllers run (side by side in one batched rollout, or one after another): held at once, every
    controller's trajectory on the reference and, for the coupling index, on each joint's held reference (with a
    copy of its reference each), those of the check step's rerun, and the optimal row's linearisation of every
    control instant at once; a ``grid`` makes each of them one batch element per grid point. Run one after
    another: each of those rollouts and the optimal row's (two warm starts and about two per Gauss-Newton
    iteration). Against :data:`~fnn_torch.sim.rollout.MEMORY_FRACTION` of ``available`` bytes (default: the
    device's) and :data:`~fnn_torch.sim.rollout.STEP_LIMIT`.
    """
    n, word, plant = exp.dof, exp.dtype.itemsize, exp.plant
    sub, T = timing.substeps, _control_steps(scenario.horizon, timing.control_dt)
    batch = math.prod(len(grid[k]) for k in ("payload", "friction_scale", "inertia_scale")) if grid else 1
    keys = f"lower {'horizon=' if cfg['horizon'] else f'scenario.horizon of {scenario.name}'}"
    keys += " or the grid's points (scenario.grid)" if grid else ""
    check = cfg["check_convergence"]
    check = exp.config["timing"]["eval"]["check"] and not grid if check is None else check and not grid
    optimal = cfg["optimal"]  # a grid's: one optimisation over every grid point (a batch element each)
    references = 1 + (n if scenario.coupling and n > 1 and not grid else 0)  # the coupling index: joint j alone
    held = controllers * (references + check)  # trajectories held at once, each with its copy of the reference
    inputs = 3 + (plant.sensor_noise > 0) + (plant.velocity_noise > 0)  # q, q̇, q̈ and the noise
    # the optimal row: its linearisation's graph of up to LINEARIZE_ELEMENTS control instants x batch elements at
    # once (spread over every step here), A, B and K (8 n numbers per joint) and three trial trajectories (7 each)
    graph = STEP_WORDS * BACKWARD_FACTOR * sub * min(1.0, LINEARIZE_ELEMENTS / (T * batch))
    row = 0 if optimal is None else graph + 8 * n + 3 * 7
    where = f"scenario {scenario.name} ({scenario.horizon:g} s" + (f", {batch} grid points)" if grid else ")")
    sizes = _Sizes(f"evaluating {where}", memory_limit(exp.device, available))
    sizes.hold(f"evaluating {where}", rollout_bytes(T, batch, n, substeps=sub, word=word, inputs=inputs * (1 + held),
                                                    disturbance=plant.disturbance is not None, extra=row,
                                                    trajectories=held),
               keys + (", or optimal=null" if optimal is not None else ""))
    runs = controllers * references
    if check:  # the rerun at the check step: half or twice the integration steps
        runs += controllers * timing.dt / convergence_step(timing.dt, timing.control_dt)
    if optimal is not None:
        runs += 2 + 2 * optimal.get("max_iterations", 30)
    sizes.run(math.ceil(runs * T * sub), f"{runs:.3g} rollouts of {T:.3g} control steps x {sub:.3g} substeps of "
              f"dt = {timing.dt:g} s", f"{keys} or raise dt=" + (", or optimal=null" if optimal else ""))
    sizes.check()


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
    "cache_dir": rule(lambda v: isinstance(v, str) and v != "", "a directory for the optimal rows (null: none)",
                      optional=True),
    "jobs": at_least(1),
    "dry_run": boolean(),
    "progress": boolean(),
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
