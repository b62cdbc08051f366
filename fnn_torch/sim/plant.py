"""The plant: the true manipulator the controllers act on (eq. 1, eq. 9, Table 2).

    M(q) q̈ + C(q, q̇) q̇ + G(q) + F_v q̇ + f_d(q̇) + T_d = τ

``Plant`` = true :class:`RobotModel` (payload included; separate from any controller's nominal
model) + actuator (``torque`` or ``servo`` mode, :mod:`fnn_torch.model.actuators`) + friction
(:mod:`fnn_torch.model.friction`) + disturbance (:mod:`fnn_torch.sim.disturbance`) + sensor (noise,
encoder quantization, backlash between encoder and link). Controllers never see a ``Plant``;
only :mod:`fnn_torch.sim.rollout` joins the two.

Every quantity may be batched: a plant whose robot has dynamic parameters of shape (B, n) and
``friction_scale`` of shape (B, n) simulates B different arms in one rollout
(:func:`randomize_plant`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from ..model import dynamics
from ..model.actuators import ACTUATOR_MODES, ServoLoop, deadzone
from ..model.friction import FrictionParams, check_friction_models, friction_torque
from ..model.robot import RobotModel
from .disturbance import Disturbance

__all__ = ["Plant", "make_plant", "randomize_plant", "PlantRandomization"]


@dataclass(frozen=True)
class Plant:
    robot: RobotModel  # the true arm (payload and locked joints already applied)
    mode: str = "torque"  # "torque": u is a torque command; "servo": u is a position command (eq. 9)
    friction: tuple[str, ...] = ("viscous", "coulomb")  # names in friction.FRICTION_MODELS
    friction_scale: torch.Tensor | float = 1.0  # multiplies every friction coefficient, (..., n) or scalar
    friction_eps: float = 0.02  # rad/s, smooth-sign width
    stribeck_velocity: float = 0.05  # rad/s
    servo: ServoLoop = ServoLoop()  # inner loop for mode="servo" (Table 2)
    deadzone: float = 0.0  # servo: position-error dead zone (rad); torque: torque dead zone (N m)
    backlash: float = 0.0  # rad, play between the motor-side encoder and the link (0 = none)
    sensor_noise: float = 0.0  # rad, std of Gaussian position-measurement noise (Table 2 "Nois": 0.05)
    velocity_noise: float = 0.0  # rad/s, std of Gaussian velocity-measurement noise
    quantization: float = 0.0  # rad, encoder resolution (0 = ideal)
    disturbance: Disturbance | None = None  # T_d generator
    fd_method: str = "aba"  # forward dynamics: "aba" or "crba"

    def __post_init__(self):
        if self.mode not in ACTUATOR_MODES:
            raise ValueError(f'unknown plant mode "{self.mode}"; choose one of {", ".join(ACTUATOR_MODES)}')
        object.__setattr__(self, "friction", check_friction_models(self.friction))
        if self.fd_method not in dynamics.FORWARD_DYNAMICS_METHODS:
            methods = ", ".join(dynamics.FORWARD_DYNAMICS_METHODS)
            raise ValueError(f'unknown forward-dynamics method "{self.fd_method}"; choose one of {methods}')
        for name in ("friction_eps", "stribeck_velocity"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("deadzone", "backlash", "sensor_noise", "velocity_noise", "quantization"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        scale = torch.as_tensor(self.friction_scale, dtype=self.robot.dtype, device=self.robot.device)
        if torch.any(scale < 0):
            raise ValueError("friction_scale must be >= 0")
        object.__setattr__(self, "friction_scale", scale)

    # -- facts -------------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return self.robot.dof

    @property
    def batch_shape(self) -> torch.Size:
        """Batch shape of the plant's own parameters (``()`` for one arm)."""
        scale_shape = self.friction_scale.shape[:-1] if self.friction_scale.dim() else ()
        return torch.broadcast_shapes(self.robot.param_batch_shape, scale_shape)

    @property
    def torque_limit(self) -> torch.Tensor:
        return self.robot.actuators.torque_limit

    def friction_params(self) -> FrictionParams:
        a, s = self.robot.actuators, self.friction_scale
        return FrictionParams(a.viscous * s, a.coulomb * s, a.static * s, self.friction_eps, self.stribeck_velocity)

    def to(self, dtype=None, device=None) -> "Plant":
        return dataclasses.replace(self, robot=self.robot.to(dtype=dtype, device=device),
                                   friction_scale=self.friction_scale.to(dtype=dtype, device=device))

    # -- physics -----------------------------------------------------------------------------
    def actuator_torque(self, u: torch.Tensor, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """τ produced by the actuators for controller output u (torque or position command)."""
        if self.mode == "servo":
            # the lower of the YAML's and the servo loop's voltage limits
            v_max = torch.clamp(self.robot.actuators.voltage_limit, max=self.servo.voltage_limit)
            tau = self.robot.actuators.motor_constant * self.servo.voltage(u, q, qd, self.deadzone, v_max)
        else:
            tau = deadzone(u, self.deadzone) if self.deadzone > 0 else u
        lim = self.torque_limit
        return torch.clamp(tau, -lim, lim)

    def saturated(self, u: torch.Tensor, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Where the actuator is at a limit for output u (bool, (..., n)): there τ is no longer the inverse model's.

        Servo mode: the amplifier voltage at its limit (or the torque at the torque limit); torque
        mode: the command at or beyond the torque limit. Dead zones do not count.
        """
        lim = self.torque_limit
        if self.mode == "servo":
            v_max = torch.clamp(self.robot.actuators.voltage_limit, max=self.servo.voltage_limit)
            s = self.servo
            raw = s.ka * (s.kp * (deadzone(u - q, self.deadzone) if self.deadzone > 0 else u - q) - s.kv * qd)
            return (raw.abs() >= v_max) | ((self.robot.actuators.motor_constant * raw).abs() >= lim)
        return u.abs() >= lim

    def acceleration(self, q, qd, u, disturbance=None, friction: FrictionParams | None = None):
        """(q̈, τ): joint accelerations under the actuator torque τ, friction and T_d."""
        tau = self.actuator_torque(u, q, qd)
        net = tau - friction_torque(self.friction, qd, friction or self.friction_params())
        if disturbance is not None:
            net = net - disturbance
        return dynamics.forward_dynamics(self.robot, q, qd, net, method=self.fd_method, check=False), tau

    def measure(self, q, qd, noise_q=None, noise_qd=None, encoder=None):
        """Sensor model: (q_meas, qd_meas, encoder state).

        ``encoder`` is the motor-side position seen through the backlash play (state of the play
        operator); noise samples are drawn by the caller (reproducible rollouts).
        """
        if self.backlash > 0:
            half = 0.5 * self.backlash
            encoder = q if encoder is None else torch.minimum(torch.maximum(encoder, q - half), q + half)
            q_m = encoder
        else:
            q_m = q
        if noise_q is not None:
            q_m = q_m + noise_q
        if self.quantization > 0:  # straight-through: quantized value, identity gradient
            q_m = q_m + (torch.round(q_m / self.quantization) * self.quantization - q_m).detach()
        qd_m = qd if noise_qd is None else qd + noise_qd
        return q_m, qd_m, encoder

    def energy(self, q, qd) -> torch.Tensor:
        """Mechanical energy T + V (J) of the true arm (for passivity checks)."""
        kinetic = dynamics.kinetic_energy(self.robot, q, qd, check=False)
        return kinetic + dynamics.potential_energy(self.robot, q, check=False)


def make_plant(robot: RobotModel, mode: str = "torque", payload: float = 0.0, payload_offset=(0.0, 0.0, 0.0),
               locked: dict[str, float] | None = None, **options) -> Plant:
    """A :class:`Plant` from a robot: payload (kg) at the tool, ``locked`` joints welded, other options as fields."""
    if payload:
        robot = robot.with_payload(payload, payload_offset)
    if locked:
        robot = robot.lock_joints(locked)
    return Plant(robot=robot, mode=mode, **options)


@dataclass(frozen=True)
class PlantRandomization:
    """Ranges for per-batch-element plant randomization (robust training, robustness grid)."""

    payload: tuple[float, float] = (0.0, 0.0)  # kg, uniform, at the tool
    friction_scale: tuple[float, float] = (1.0, 1.0)  # multiplies all friction coefficients
    inertia_scale: tuple[float, float] = (1.0, 1.0)  # multiplies every link's mass and inertia

    def __post_init__(self):
        for name in ("payload", "friction_scale", "inertia_scale"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi and math.isfinite(hi)):
                raise ValueError(f"randomization range {name} must satisfy 0 <= low <= high < inf, got ({lo}, {hi})")

    def sample(self, batch: int, seed: int, dtype=torch.float64) -> dict[str, torch.Tensor]:
        gen = torch.Generator().manual_seed(int(seed))

        def uniform(lo_hi):
            lo, hi = lo_hi
            return lo + (hi - lo) * torch.rand(batch, generator=gen, dtype=torch.float64).to(dtype)

        return {"payload": uniform(self.payload), "friction_scale": uniform(self.friction_scale),
                "inertia_scale": uniform(self.inertia_scale)}


def randomize_plant(plant: Plant, batch: int, seed: int = 0, randomization: PlantRandomization | None = None,
                    values: dict[str, torch.Tensor] | None = None) -> Plant:
    """A batched plant of ``batch`` arms with parameters drawn from ``randomization`` (reproducible from ``seed``).

    Alternatively pass explicit per-element ``values`` ({"payload", "friction_scale",
    "inertia_scale"}, each (batch,)), e.g. a robustness grid.
    """
    if values is None:
        values = (randomization or PlantRandomization()).sample(batch, seed, plant.robot.dtype)
    unknown = set(values) - {"payload", "friction_scale", "inertia_scale"}
    if unknown:
        allowed = "payload, friction_scale, inertia_scale"
        raise ValueError(f"unknown randomization key(s) {sorted(unknown)}; allowed: {allowed}")
    robot = plant.robot
    dtype, device, n, bodies = robot.dtype, robot.device, robot.dof, robot.n_bodies  # bodies > n with mimic joints

    def get(key, default):
        return torch.as_tensor(values.get(key, torch.full((batch,), default)), dtype=dtype, device=device)

    inertia_scale, payload, fscale = get("inertia_scale", 1.0), get("payload", 0.0), get("friction_scale", 1.0)
    for key, v in (("inertia_scale", inertia_scale), ("payload", payload), ("friction_scale", fscale)):
        if v.shape != (batch,):
            raise ValueError(f"randomization value {key} must have shape ({batch},), got {tuple(v.shape)}")
    robot = robot.replace(
        mass=robot.mass * inertia_scale[:, None],
        com=robot.com.expand(batch, bodies, 3),
        inertia=robot.inertia * inertia_scale[:, None, None, None],
        armature=robot.armature.expand(batch, bodies),
    )
    if robot.tool_body >= 0:
        robot = robot.with_payload(payload)
    elif torch.any(payload > 0):
        raise ValueError(f"robot {robot.name!r} has no tool body; a payload cannot be randomized")
    scale = plant.friction_scale * fscale[:, None]
    return dataclasses.replace(plant, robot=robot, friction_scale=scale.expand(batch, n))
