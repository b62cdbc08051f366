"""From a plain config dict (Hydra's, resolved) to library objects; validated, with errors naming the key.

Only ``train.py`` and ``evaluate.py`` see a ``DictConfig``; they pass ``OmegaConf.to_container``
output here. ``validate`` checks every section against a schema (unknown keys, wrong types);
the builders then turn sections into robots, plants, references and controllers.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from . import dynamics
from .actuators import ServoLoop
from .controllers import ComputedTorque, ModelReferencedGS, TorqueToServo, TunablePID
from .disturbance import Disturbance
from .evaluation import Scenario
from .ffnn import FFNN
from .fuzzy import FNGS
from .plant import Plant, PlantRandomization, make_plant
from .proposed import FNNController
from .robot import RobotModel, load_robot
from .rollout import COMPILE_MODES

__all__ = ["ConfigError", "validate", "build_robot", "build_plant", "build_scenario", "build_randomization",
           "build_ffnn", "build_fngs", "build_pid", "build_baseline", "build_fnn_controller", "pid_feedback", "dtype_of",
           "CONTROLLER_NAMES"]

CONTROLLER_NAMES = ("fnn", "pid", "ctc", "mrgs", "ffnn_pid")


class ConfigError(ValueError):
    """A config key is unknown, missing or of the wrong type."""


NUM = (int, float)
OPT_NUM = (int, float, type(None))
_GAINS = {"servo": dict, "torque": dict}
_FFNN = {"hidden": int, "activation": str, "all_joints": bool, "bias": bool, "target": str}
_REF = {"kind": str, "*": object}  # generator parameters are checked by the generator itself
SCHEMA: dict[str, Any] = {
    "seed": int, "num_threads": (int, type(None)), "device": str, "dtype": str, "resume": bool, "experiment_name": str,
    "robot": {"name": str, "locked": dict, "active": (list, type(None)), "locked_at": NUM},
    "plant": {"mode": str, "friction": list, "friction_eps": NUM, "stribeck_velocity": NUM,
              "servo": {"kp": NUM, "ka": NUM, "kv": NUM, "voltage_limit": NUM}, "deadzone": NUM, "backlash": NUM,
              "sensor_noise": NUM, "velocity_noise": NUM, "quantization": NUM, "payload": NUM,
              "disturbance": (dict, type(None)), "fd_method": str},
    "controller": {"name": str, "*": object},
    "baselines": {"pid": {"name": str, "gains": _GAINS, "integral_limit": NUM},
                  "ctc": {"name": str, "kp": NUM, "ki": NUM, "kv": OPT_NUM},
                  "mrgs": {"name": str, "kp": NUM, "ki": NUM, "kv": OPT_NUM, "gravity_compensation": bool}},
    "task": {"ffnn_samples": int, "ffnn_reference": _REF, "horizon": NUM, "batch": int, "reference": _REF,
             "randomization": {"payload": list, "friction_scale": list, "inertia_scale": list}},
    "trainer": {"ffnn": {"iterations": int, "lr": NUM, "batch_size": int}, "fngs": {"epochs": int, "lr": NUM},
                "pid": {"epochs": int, "lr": NUM}, "clip": NUM, "effort_weight": NUM, "dt": NUM, "control_dt": NUM,
                "integrator": str, "truncate_every": (int, type(None)), "checkpoint_every": (int, type(None)),
                "save_every": int, "val_every": int, "histograms_every": int, "figures_every": int,
                "val_horizon": NUM, "eval_horizon": NUM, "eval_dt": NUM, "eval_integrator": str, "stop_after": (int, type(None)),
                "progress": bool, "compile": (bool, str), "memory_budget_gb": OPT_NUM},
    "scenario": {"name": str, "robot": (str, list, type(None)), "reference": _REF, "horizon": NUM, "payload": NUM, "step": bool, "coupling": bool,
                 "grid": (dict, type(None))},
}
CONTROLLER_SCHEMA = {
    "fnn": {"name": str, "ffnn": _FFNN,
            "fngs": {"error_scale": NUM, "rate_scale": NUM, "centers": list, "width": NUM, "membership": str,
                     "use_table1": bool, "integral_limit": NUM, "gains": _GAINS},
            "decoupling": bool, "nominal_bias": bool},
    "pid": SCHEMA["baselines"]["pid"],
    "ctc": SCHEMA["baselines"]["ctc"],
    "mrgs": SCHEMA["baselines"]["mrgs"],
    "ffnn_pid": {"name": str, "ffnn": _FFNN, "gains": _GAINS, "integral_limit": NUM, "decoupling": bool},
}


def _type_name(t) -> str:
    if isinstance(t, tuple):
        return " or ".join(_type_name(x) for x in t)
    return "null" if t is type(None) else "number" if t is NUM else t.__name__


def _check(value, schema, key: str) -> None:
    if isinstance(schema, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"config key {key} must be a mapping, got {value!r}")
        free = "*" in schema
        for k, v in value.items():
            if k not in schema:
                if free:
                    continue
                raise ConfigError(f"config key {key}.{k} is unknown; allowed keys of {key}: {', '.join(x for x in schema if x != '*')}")
            _check(v, schema[k], f"{key}.{k}")
        for k in schema:
            optional = schema[k] is object or (isinstance(schema[k], tuple) and type(None) in schema[k])
            if k != "*" and k not in value and not optional:
                raise ConfigError(f"config key {key}.{k} is missing")
        return
    if schema is object:
        return
    types = schema if isinstance(schema, tuple) else (schema,)
    if bool in types and isinstance(value, bool):
        return
    if isinstance(value, bool) and bool not in types:  # True is an int in Python; not a number here
        raise ConfigError(f"config key {key} must be {_type_name(schema)}, got {value!r} (bool)")
    if not isinstance(value, types):
        raise ConfigError(f"config key {key} must be {_type_name(schema)}, got {value!r} ({type(value).__name__})")


def validate(cfg: dict, sections=None) -> dict:
    """Check ``cfg`` (a plain dict) against the schema; returns it unchanged.

    Without ``sections`` the whole training config is checked, top-level keys included;
    with ``sections`` only those (the evaluator checks the training config's sections it uses).
    """
    if sections is None:
        unknown = sorted(set(cfg) - set(SCHEMA) - {"hydra"})
        if unknown:
            raise ConfigError(f"config key {unknown[0]} is unknown; allowed top-level keys: {', '.join(SCHEMA)}")
    for name in sections or list(SCHEMA):
        if name not in cfg:
            raise ConfigError(f"config key {name} is missing")
        _check(cfg[name], SCHEMA[name], name)
    trainer = cfg.get("trainer") if (sections is None or "trainer" in sections) else None
    if trainer is not None:
        if trainer.get("compile", False) not in COMPILE_MODES:
            raise ConfigError(f"config key trainer.compile is {trainer['compile']!r}; choose true, false or auto")
        budget = trainer.get("memory_budget_gb")
        if budget is not None and not (budget > 0 and math.isfinite(budget)):
            raise ConfigError(f"config key trainer.memory_budget_gb is {budget!r}; give a positive number of GiB or null")
    if "controller" in cfg:
        name = cfg["controller"].get("name")
        if name not in CONTROLLER_SCHEMA:
            raise ConfigError(f"config key controller.name is {name!r}; choose one of {', '.join(CONTROLLER_SCHEMA)}")
        _check(cfg["controller"], CONTROLLER_SCHEMA[name], "controller")
    return cfg


def dtype_of(name: str) -> torch.dtype:
    table = {"float32": torch.float32, "float64": torch.float64}
    if name not in table:
        raise ConfigError(f"config key dtype is {name!r}; choose float32 or float64")
    return table[name]


# -- robot and plant ---------------------------------------------------------------------------
def build_robot(section: dict, dtype=torch.float64, device="cpu") -> tuple[RobotModel, dict[str, float]]:
    """The full model and the joints to lock ({name: position}) from ``robot`` config."""
    robot = load_robot(section["name"], dtype=dtype, device=device)
    locked = {str(k): float(v) for k, v in section["locked"].items()}
    if section["active"] is not None:
        unknown = [j for j in section["active"] if j not in robot.joint_names]
        if unknown:
            raise ConfigError(f"config key robot.active names unknown joint(s) {unknown}; joints: {list(robot.joint_names)}")
        for j in robot.joint_names:
            if j not in section["active"]:
                locked.setdefault(j, float(section["locked_at"]))
    return robot, locked


def build_plant(section: dict, robot: RobotModel, locked: dict[str, float]) -> Plant:
    s = dict(section)
    servo = ServoLoop(**s.pop("servo"))
    dist = s.pop("disturbance")
    disturbance = Disturbance(dist["kind"], dict(dist.get("params") or {})) if dist else None
    payload = s.pop("payload")
    return make_plant(robot, payload=payload, locked=locked, servo=servo, disturbance=disturbance,
                      friction=tuple(s.pop("friction")), **s)


def build_randomization(section: dict) -> PlantRandomization:
    return PlantRandomization(**{k: tuple(float(x) for x in v) for k, v in section.items()})


def build_scenario(section: dict) -> Scenario:
    s = {k: v for k, v in section.items() if k != "grid"}
    return Scenario(**s)


# -- controllers --------------------------------------------------------------------------------
def _gains(section: dict, mode: str) -> dict:
    if mode not in section:
        raise ConfigError(f"controller gains have no entry for plant mode {mode!r}")
    return section[mode]


def build_ffnn(section: dict, dof: int, input_scale=None, output_scale=None, seed: int = 0) -> FFNN:
    return FFNN(dof, hidden=section["hidden"], activation=section["activation"], all_joints=section["all_joints"],
                input_scale=input_scale, output_scale=output_scale, seed=seed, bias=section["bias"])


def _inertia_scale(nominal: RobotModel) -> torch.Tensor:
    """M̂_ii(0): torque-mode gains are given per unit inertia."""
    return dynamics.mass_matrix(nominal, torch.zeros(nominal.dof, dtype=nominal.dtype)).diagonal().detach()


def build_fngs(section: dict, dof: int, mode: str, dt: float) -> FNGS:
    g = _gains(section["gains"], mode)
    return FNGS(dof, error_scale=section["error_scale"], rate_scale=section["rate_scale"], kp=g["kp"], ki=g["ki"],
                kv=g["kv"], centers=section["centers"], width=section["width"], membership=section["membership"],
                use_table1=section["use_table1"], dt=dt, integral_limit=section["integral_limit"])


def build_pid(section: dict, nominal: RobotModel, mode: str, dt: float, feedback_only: bool = False) -> TunablePID:
    """Tunable PID; torque-mode gains are per unit inertia (scaled by M̂_ii(0)) unless it feeds M̂(q)."""
    g = _gains(section["gains"], mode)
    gains = [torch.as_tensor(float(g[k]), dtype=torch.float64).expand(nominal.dof) for k in ("kp", "ki", "kd")]
    if mode == "torque" and not feedback_only:
        scale = _inertia_scale(nominal).to(torch.float64)
        gains = [x * scale for x in gains]
    return TunablePID(*gains, dt=dt, feedforward="position" if mode == "servo" and not feedback_only else "none",
                      integral_limit=section["integral_limit"])


def build_baseline(name: str, section: dict, nominal: RobotModel, plant: Plant, dt: float):
    """Computed torque or model-referenced GS, through the nominal servo inverse on a servo plant."""
    if name == "ctc":
        ctrl = ComputedTorque(nominal, kp=section["kp"], ki=section["ki"], kv=section["kv"], dt=dt)
    elif name == "mrgs":
        ctrl = ModelReferencedGS(nominal, kp=section["kp"], ki=section["ki"], kv=section["kv"], dt=dt,
                                 gravity_compensation=section["gravity_compensation"])
    else:
        raise ConfigError(f"unknown baseline {name!r}; choose ctc or mrgs")
    if plant.mode == "servo":
        ctrl = TorqueToServo(ctrl, plant.servo, nominal.actuators.motor_constant)
    return ctrl


def build_fnn_controller(feedforward, feedback, nominal: RobotModel, mode: str, decoupling: bool, nominal_bias: bool = False):
    return FNNController(feedforward, feedback, nominal=nominal if (mode == "torque" and decoupling) else None,
                         mode=mode, nominal_bias=nominal_bias and mode == "torque")



def pid_feedback(pid: TunablePID, nominal: RobotModel, mode: str, control_dt: float) -> TunablePID:
    """The tuned PID's gains as a bare feedback compensator (no position feed-forward), for FF-NN + PID."""
    fb = build_pid({"gains": {mode: {"kp": 1.0, "ki": 1.0, "kd": 1.0}}, "integral_limit": pid.integral_limit}, nominal, mode,
                   control_dt, feedback_only=True)
    fb.load_state_dict(pid.state_dict())
    return fb
