"""The experiment a validated config describes: the arm, the true plant, the controllers' nominal model, the timing.

:func:`~fnn_torch.run.config.validate` checks a config; :func:`build_experiment` then turns it into library
objects, the one setup the scripts share, and builds every part once (references, baselines, the scenario)
so that a bad value fails in one line before any file is written.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..control.registry import BASELINES, CONTROLLERS
from ..eval.task import Scenario, about_home, check_limits, scenario_applies, scenario_reference, section_reference
from ..model.actuators import ServoLoop
from ..model.robot import RobotModel, load_robot
from ..schema import ConfigError
from ..sim.disturbance import Disturbance
from ..sim.plant import Plant, PlantRandomization, make_plant
from ..sim.reference import time_grid
from ..sim.timing import Timing
from .config import dtype_of

__all__ = ["Experiment", "build_experiment", "build_plant", "build_randomization", "build_scenario", "reference",
           "locked_joints", "trial", "loop_timing", "eval_timing"]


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
    t = time_grid(horizon, dt, dtype=exp.dtype, device=exp.device)
    return about_home(section_reference(section, t, exp.dof, batch=batch, seed=seed), exp.nominal, home)
