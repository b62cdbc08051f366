"""The controller registry: one entry per controller name, read by config, training, evaluation.

An entry says how the controller's config section looks (a :mod:`~fnn_torch.schema` dataclass),
how to build it, whether it uses the stage-1 FF-NN, which part stage 2 trains with which
optimizer settings (``trainer.<trains>``), and the checkpoint file and serialization kind of
that part. Adding a controller is one entry in :data:`CONTROLLERS`.

Torque-mode PID gains are given per unit inertia and scaled by the nominal M̂_ii(0), unless the
PID's output is itself multiplied by M̂(q) (decoupling, eq. 2). A build function takes the loop's
:class:`~fnn_torch.sim.timing.Timing` (the config's ``timing.train``): the controllers that integrate or
bound a gain by the sampled loop get its ``control_dt`` here, and from nowhere else.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any, Callable, Optional

import torch
from torch import nn

from ..model import dynamics
from ..model.robot import RobotModel
from ..schema import ConfigError, at_least, boolean, first_line, non_negative, one_of, positive, rule
from ..sim.plant import Plant
from ..sim.timing import Timing
from .controllers import ComputedTorque, ModelReferencedGS, TorqueToServo, TunablePID, derivative_flip_limit
from .ffnn import FFNN, FFNN_ACTIVATIONS, FFNN_TARGETS
from .fuzzy import FNGS, INTEGRAL_FORMS, MEMBERSHIP_FUNCTIONS
from .fuzzy_pid import DEFUZZIFICATIONS, FuzzyGainPID, build_fgs_pid
from .proposed import FNNController, NoFeedback

__all__ = ["ControllerSpec", "CONTROLLERS", "controller_spec", "build_ffnn", "build_pid", "pid_feedback",
           "compared_controllers", "Part", "PARTS", "Tuning", "TUNED_BASELINES", "EXPORTABLE", "role",
           "composed_of"]


# -- config sections --------------------------------------------------------------------------------
def _bound_rule(what: str):
    return rule(lambda v: v == "auto" or (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0),
                f"auto or a number > 0 ({what})", optional=True, default=None)


@dataclass
class FFNNSection:
    hidden: int = at_least(1)
    activation: str = one_of(FFNN_ACTIVATIONS)
    all_joints: bool = boolean()
    bias: bool = boolean()
    target: str = one_of(FFNN_TARGETS)


@dataclass
class RuleGains:  # FN-GS consequent gains k = w² (eq. 29)
    kp: float = non_negative()
    ki: float = non_negative()
    kv: float = non_negative()


@dataclass
class PIDGains:
    kp: float = non_negative()
    ki: float = non_negative()
    kd: float = non_negative()


@dataclass
class RuleGainsByMode:
    servo: RuleGains
    torque: RuleGains


@dataclass
class PIDGainsByMode:
    servo: PIDGains
    torque: PIDGains


@dataclass
class FNGSSection:
    error_scale: float = positive()
    rate_scale: float = positive()
    centers: list[float] = rule(lambda v: len(v) == 3 and v == sorted(v), "three increasing numbers (NB, S, PB)")
    width: float = positive()
    membership: str = one_of(MEMBERSHIP_FUNCTIONS)
    use_table1: bool = boolean()
    integral_limit: float = positive()
    gains: RuleGainsByMode
    # added after runs were saved without them: the defaults are what those runs had
    integral: str = one_of(INTEGRAL_FORMS, default="positional")
    min_width: float = positive(default=1e-3)
    kv_max: Optional[Any] = _bound_rule("the cap of every rule's k_v")


@dataclass
class FNNSection:
    name: str
    ffnn: FFNNSection
    fngs: FNGSSection
    decoupling: bool
    nominal_bias: bool


@dataclass
class PIDSection:
    name: str
    gains: PIDGainsByMode
    integral_limit: float = positive()
    kd_max: Optional[Any] = _bound_rule("the cap of k_d")  # added later: runs saved without it had none


@dataclass
class FFNNPIDSection:
    name: str
    ffnn: FFNNSection
    gains: PIDGainsByMode
    integral_limit: float = positive()
    decoupling: bool = boolean()
    kd_max: Optional[Any] = _bound_rule("the cap of k_d")  # added later: runs saved without it had none


@dataclass
class FGSGains:  # Zhao et al. 1993: K_p in [kp_min, kp_max], K_d in [kd_min, kd_max]
    kp_min: float = non_negative()
    kp_max: float = non_negative()
    kd_min: float = positive()
    kd_max: float = positive()


@dataclass
class FGSGainsByMode:
    servo: FGSGains
    torque: FGSGains


@dataclass
class FGSPIDSection:
    name: str
    gains: FGSGainsByMode
    error_scale: float = positive()
    rate_scale: float = positive()
    defuzzification: str = one_of(DEFUZZIFICATIONS)
    integral_limit: float = positive()
    kd_max: Optional[Any] = _bound_rule("the cap of K_d")  # added later: runs saved without it had none
    integral: str = one_of(INTEGRAL_FORMS, default="positional")  # added later: runs saved without it had this


@dataclass
class FFNNOnlySection:
    name: str
    ffnn: FFNNSection


@dataclass
class CTCSection:
    name: str
    kp: float = non_negative()
    ki: float = non_negative()
    kv: Optional[float] = non_negative(optional=True)


@dataclass
class MRGSSection(CTCSection):
    gravity_compensation: bool = boolean()


# -- builders ---------------------------------------------------------------------------------------
def build_ffnn(section: dict, dof: int, input_scale=None, output_scale=None, seed: int = 0) -> FFNN:
    return FFNN(dof, hidden=section["hidden"], activation=section["activation"], all_joints=section["all_joints"],
                input_scale=input_scale, output_scale=output_scale, seed=seed, bias=section["bias"])


def build_pid(section: dict, nominal: RobotModel, mode: str, dt: float, feedback_only: bool = False,
              servo=None) -> TunablePID:
    """Tunable PID; torque-mode gains per unit inertia (× M̂_ii(0)) unless it feeds M̂(q). ``servo``: the plant's
    servo loop, for ``kd_max: auto`` in servo mode (:func:`derivative_bound`)."""
    g = section["gains"][mode]
    gains = [torch.as_tensor(float(g[k]), dtype=torch.float64).expand(nominal.dof) for k in ("kp", "ki", "kd")]
    if mode == "torque" and not feedback_only:
        inertia = dynamics.mass_matrix(nominal, torch.zeros(nominal.dof, dtype=nominal.dtype)).diagonal().detach()
        gains = [k * inertia.to(torch.float64) for k in gains]
    kd_max = derivative_bound(section.get("kd_max"), nominal, mode, dt, servo, per_inertia=not feedback_only)
    if kd_max is not None and section.get("kd_max") == "auto":
        gains[2] = gains[2].clamp(max=START_FRACTION * kd_max)
    return TunablePID(*gains, dt=dt, feedforward="position" if mode == "servo" and not feedback_only else "none",
                      integral_limit=section["integral_limit"], kd_max=kd_max)


def pid_feedback(pid: TunablePID) -> TunablePID:
    """The tuned PID's own gains as a bare feedback compensator (no position feed-forward), for FF-NN + PID."""
    feedback = copy.deepcopy(pid)
    feedback.feedforward = "none"
    return feedback


def _proposed(feedforward, feedback, nominal: RobotModel, plant: Plant, decoupling: bool, nominal_bias: bool = False):
    torque = plant.mode == "torque"
    return FNNController(feedforward, feedback, nominal=nominal if torque and decoupling else None, mode=plant.mode,
                         nominal_bias=nominal_bias and torque)


DERIVATIVE_MARGIN = 0.5  # kv_max / kd_max: auto = this fraction (a 6 dB gain margin) of the sampled loop's flip limit
START_FRACTION = 0.9  # under an auto cap, an initial derivative gain above this fraction of the cap starts here


def derivative_bound(value, nominal: RobotModel, mode: str, control_dt: float, servo=None,
                     per_inertia: bool = False) -> float | None:
    """A ``kv_max`` / ``kd_max`` config value resolved: a number as given, None, or for "auto"
    :data:`DERIVATIVE_MARGIN` times :func:`~fnn_torch.control.controllers.derivative_flip_limit` of the nominal
    model and the servo loop (what the controller's designer knows, never the randomized true plant).
    ``per_inertia``: a torque-mode gain in N m s/rad (not multiplied by M̂(q)): the limit times the
    smallest joint inertia 1/(M̂⁻¹(0))_ii."""
    if value != "auto":
        return None if value is None else float(value)
    limit = derivative_flip_limit(nominal, mode, control_dt, servo=servo)
    if mode == "torque" and per_inertia:
        M = dynamics.mass_matrix(nominal, torch.zeros(nominal.dof, dtype=nominal.dtype)).detach()
        limit *= float((1.0 / torch.linalg.inv(M).diagonal()).min())
    return DERIVATIVE_MARGIN * limit


def _fnn(section, nominal, plant, timing: Timing, ffnn):
    s, g = section["fngs"], section["fngs"]["gains"][plant.mode]
    kv_max = derivative_bound(s["kv_max"], nominal, plant.mode, timing.control_dt, plant.servo)
    kv = g["kv"]
    if kv_max is not None and s["kv_max"] == "auto":
        kv = min(kv, START_FRACTION * kv_max)
    elif kv_max is not None and kv >= kv_max:
        raise ConfigError(f"config key controller.fngs.gains.{plant.mode}.kv is {kv}; allowed: below "
                          f"fngs.kv_max = {kv_max:.4g}")
    fngs = FNGS(nominal.dof, error_scale=s["error_scale"], rate_scale=s["rate_scale"], kp=g["kp"], ki=g["ki"],
                kv=kv, centers=s["centers"], width=s["width"], membership=s["membership"],
                use_table1=s["use_table1"], dt=timing.control_dt, integral_limit=s["integral_limit"],
                integral=s["integral"], kv_max=kv_max, min_width=s["min_width"])
    return _proposed(ffnn, fngs, nominal, plant, section["decoupling"], section["nominal_bias"]), fngs


def _ffnn_pid(section, nominal, plant, timing: Timing, ffnn):
    pid = build_pid(section, nominal, plant.mode, timing.control_dt, feedback_only=section["decoupling"],
                    servo=plant.servo)
    return _proposed(ffnn, pid, nominal, plant, section["decoupling"]), pid


def _pid(section, nominal, plant, timing: Timing, ffnn):
    pid = build_pid(section, nominal, plant.mode, timing.control_dt, servo=plant.servo)
    return pid, pid


def _fgs_pid(section, nominal, plant, timing: Timing, ffnn):
    for mode, g in section["gains"].items():
        if g["kp_max"] < g["kp_min"] or g["kd_max"] < g["kd_min"]:
            raise ConfigError(f"config section {section['name']}.gains.{mode}: kp_max must be >= kp_min and kd_max "
                              f">= kd_min, got {g}")
    kd_max = derivative_bound(section["kd_max"], nominal, plant.mode, timing.control_dt, plant.servo, per_inertia=True)
    ctrl = build_fgs_pid(section, nominal, plant.mode, timing.control_dt, kd_max=kd_max,
                         start_fraction=START_FRACTION if section["kd_max"] == "auto" else None)
    return ctrl, ctrl


def _ffnn_only(section, nominal, plant, timing: Timing, ffnn):
    return FNNController(ffnn, NoFeedback(nominal.dof, timing.control_dt), mode=plant.mode), None


def _through_servo(ctrl, nominal: RobotModel, plant: Plant):
    """A torque law on a servo plant: through the nominal servo inverse."""
    return TorqueToServo(ctrl, plant.servo, nominal.actuators.motor_constant) if plant.mode == "servo" else ctrl


def _ctc(section, nominal, plant, timing: Timing, ffnn):
    ctrl = ComputedTorque(nominal, kp=section["kp"], ki=section["ki"], kv=section["kv"], dt=timing.control_dt)
    return _through_servo(ctrl, nominal, plant), None


def _mrgs(section, nominal, plant, timing: Timing, ffnn):
    ctrl = ModelReferencedGS(nominal, kp=section["kp"], ki=section["ki"], kv=section["kv"], dt=timing.control_dt,
                             gravity_compensation=section["gravity_compensation"])
    return _through_servo(ctrl, nominal, plant), None


# -- what a checkpoint holds -------------------------------------------------------------------------
@dataclass(frozen=True)
class Part:
    """A learnable module that checkpoints hold, by its serialization kind (``{kind, model_args, state_dict}``).

    ``args``: what its ``model_args()`` may hold, key -> accepted types ("integer", "number", "bool", "string",
    "None"; a number is an int or a float, never a bool); ``required``: the keys a file must have;
    ``rebuild``: ``(model_args, state_dict) -> module`` when the constructor needs more than the arguments
    (one-line ``ValueError`` otherwise); None: ``cls(**model_args)``.
    """

    cls: type
    args: dict
    required: tuple = ("dof",)
    rebuild: Optional[Callable] = None
    kernel: int | None = None  # the exported step's feedback kernel (export flags[3], a file-format code); None: none


def _rebuild_pid(args: dict, state: dict) -> TunablePID:
    """A TunablePID from its model_args: its dof and gain shape from the state dict (which then sets the gains)."""
    gains, dof = state.get("gain_weight"), args["dof"]
    if gains is None or tuple(gains.shape) != (3, dof):
        got = None if gains is None else tuple(gains.shape)
        raise ValueError(f"pid state_dict entry 'gain_weight' must have shape (3, {dof}), got {got}")
    try:
        return TunablePID(torch.ones(dof), dof=dof, dt=args["dt"], feedforward=args["feedforward"],
                          integral_limit=args.get("integral_limit", math.inf), output_limit=args.get("output_limit"),
                          kd_max=args.get("kd_max"))
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"pid model_args {args} are invalid: {first_line(exc)}") from exc


_LIMITS = {"integral_limit": ("number",), "output_limit": ("number", "None")}
PARTS: dict[str, Part] = {
    "ffnn": Part(FFNN, {"dof": ("integer",), "hidden": ("integer",), "activation": ("string",),
                        "all_joints": ("bool",), "bias": ("bool",)}),
    "fngs": Part(FNGS, {"dof": ("integer",), "membership": ("string",), "use_table1": ("bool",), "dt": ("number",),
                        **_LIMITS, "min_width": ("number",), "integral": ("string",), "kv_max": ("number", "None")},
                kernel=1),
    "pid": Part(TunablePID, {"dof": ("integer",), "dt": ("number",), "feedforward": ("string",), **_LIMITS,
                             "kd_max": ("number", "None")}, required=("dof", "dt", "feedforward"),
                rebuild=_rebuild_pid, kernel=2),
    "fgs_pid": Part(FuzzyGainPID, {"dof": ("integer",), "dt": ("number",), "feedforward": ("string",), **_LIMITS,
                                   "defuzzification": ("string",), "kd_max": ("number", "None"),
                                   "integral": ("string",)},
                    required=("dof", "dt", "feedforward"), kernel=3),
}


# -- the registry -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tuning:
    """A baseline that train.py tunes (unless it is the run's main controller) with the main controller's
    optimizer and loss, after it, on its own draw of references and plants: the master seed + ``seed_offset``."""

    seed_offset: int


@dataclass(frozen=True)
class ControllerSpec:
    """How one controller is configured, built, trained, saved, tuned, exported and named in the claims."""

    schema: type  # its config section
    build: Callable  # (section, nominal, plant, timing, ffnn) -> (controller, trained part or None)
    uses_ffnn: bool = False  # needs the stage-1 FF-NN
    trains: str | None = None  # trainer.<trains> holds its stage-2 epochs and lr; None: nothing to train
    checkpoint: str | None = None  # checkpoints/<checkpoint>.pt holds the trained part (and names its stage)
    kind: str | None = None  # serialization kind of that part (a key of PARTS)
    tuned: Tuning | None = None  # a tuned baseline: every run tunes it (stage <checkpoint>), config baselines.<name>
    export: str | None = None  # None: exportable (export.py); else why it is not, in words
    role: str | None = None  # what the paper's claims call it (fnn_torch.eval.claims)

    @property
    def is_pid_baseline(self) -> bool:
        """Its trained part is the tuned PID baseline itself (pid.pt), as in 0.1; train.py now asks ``tuned``."""
        return self.checkpoint == "pid"

    @property
    def exportable(self) -> bool:
        return self.export is None


_FIXED_LAW = "a fixed law on the nominal model"
CONTROLLERS: dict[str, ControllerSpec] = {
    "fnn": ControllerSpec(FNNSection, _fnn, uses_ffnn=True, trains="fngs", checkpoint="fngs", kind="fngs",
                          role="proposed"),
    "ffnn_pid": ControllerSpec(FFNNPIDSection, _ffnn_pid, uses_ffnn=True, trains="pid", checkpoint="ffnn_pid",
                               kind="pid", role="FF-NN + PID"),
    "pid": ControllerSpec(PIDSection, _pid, trains="pid", checkpoint="pid", kind="pid", tuned=Tuning(50_000),
                          role="tuned PID"),
    "fgs_pid": ControllerSpec(FGSPIDSection, _fgs_pid, trains="pid", checkpoint="fgs_pid", kind="fgs_pid",
                              tuned=Tuning(70_000), role="fuzzy PID"),
    "ffnn": ControllerSpec(FFNNOnlySection, _ffnn_only, uses_ffnn=True, role="FF-NN"),
    "ctc": ControllerSpec(CTCSection, _ctc, export=_FIXED_LAW, role="CTC"),
    "mrgs": ControllerSpec(MRGSSection, _mrgs, export=_FIXED_LAW, role="MRGS"),
}
BASELINES = ("pid", "fgs_pid", "ctc", "mrgs")  # config keys baselines.<name>: the comparison every run reports
TUNED_BASELINES = tuple(name for name, spec in CONTROLLERS.items() if spec.tuned)  # in the order they are tuned
EXPORTABLE = tuple(name for name, spec in CONTROLLERS.items() if spec.exportable)


def composed_of(uses_ffnn: bool, kind: str | None) -> str | None:
    """The registry name of the exportable controller made of the FF-NN (or not) and a part of ``kind`` (None: no
    trained part), or None when no entry is."""
    return next((name for name, spec in CONTROLLERS.items()
                 if spec.exportable and spec.uses_ffnn == uses_ffnn and spec.kind == kind), None)


def role(name: str) -> str:
    """The registry name of the controller with claims role ``name`` ("proposed", "tuned PID", "MRGS", ...)."""
    found = [key for key, spec in CONTROLLERS.items() if spec.role == name]
    if len(found) != 1:
        raise KeyError(f"no single controller has role {name!r}; roles: "
                       f"{', '.join(s.role for s in CONTROLLERS.values() if s.role)}")
    return found[0]


def controller_spec(name: str) -> ControllerSpec:
    if name not in CONTROLLERS:
        raise ConfigError(f"config key controller.name is {name!r}; choose one of {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]


def compared_controllers(config: dict, nominal: RobotModel, plant: Plant, timing: Timing, main: nn.Module | None,
                         ffnn: FFNN | None, tuned: dict | TunablePID | None = None,
                         fgs_pid: FuzzyGainPID | None = None) -> dict:
    """Every controller of a comparison table: the main one, the tuned baselines (PID, fuzzy gain-scheduled PID),
    CTC, MRGS, FF-NN + PID and the FF-NN alone.

    ``main`` is the run's controller (None when its checkpoint is absent); ``tuned`` ``{name: module}`` of the
    tuned baselines (:data:`TUNED_BASELINES`; a missing or None entry was not trained; 0.1's two arguments, the
    tuned PID and the fuzzy PID, are still taken); ``timing`` the training loop's (its control period builds CTC,
    MRGS, the FF-NN alone). Shared by the end-of-training table and ``evaluate.py``.
    """
    if not isinstance(tuned, dict):
        tuned = {"pid": tuned, "fgs_pid": fgs_pid}
    name = config["controller"]["name"]
    out = {} if main is None else {name: main}
    for baseline in TUNED_BASELINES:
        if tuned.get(baseline) is not None:
            out.setdefault(baseline, tuned[baseline])
    pid = tuned.get("pid")
    for baseline in ("ctc", "mrgs"):
        if baseline not in out:
            out[baseline] = CONTROLLERS[baseline].build(config["baselines"][baseline], nominal, plant, timing,
                                                        None)[0]
    if ffnn is not None and pid is not None and "ffnn_pid" not in out:  # the ablation: FF-NN + the tuned PID
        out["ffnn_pid"] = _proposed(ffnn, pid_feedback(pid), nominal, plant, decoupling=False)
    if ffnn is not None and "ffnn" not in out:  # the FF-NN alone (Fig. 10)
        out["ffnn"] = _ffnn_only(None, nominal, plant, timing, ffnn)[0]
    return out
