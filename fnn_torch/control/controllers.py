"""Controller interface and the reference controllers (fixed-gain PID, computed torque).

The interface (SPEC §5) is functional, so rollouts are batched and differentiable::

    state = ctrl.init_state(batch_shape, dtype=..., device=...)   # dict of tensors
    u, state, info = ctrl(state, ref, meas)

``ref = (q_d, qd_d, qdd_d)`` and ``meas = (q, qd)`` (measured), each (..., n); ``u`` (..., n) is a
torque command (torque-mode plant) or a position command (servo-mode plant); ``info`` is a dict
of diagnostics (gains, rule strengths), each (..., k). ``ctrl.dt`` is the control period (s) the
controller integrates with, required (no default): the registry passes ``Timing.control_dt``
(:class:`~fnn_torch.sim.timing.Timing`) when it builds one, and the rollout checks it against its own.
Controllers see measurements and references, never the plant.

Errors are ``e = q_d - q`` (rad) and ``ė = qd_d - qd`` (rad/s).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..model import dynamics
from ..model.robot import RobotModel

__all__ = ["Controller", "PID", "TunablePID", "ComputedTorque", "ModelReferencedGS", "TorqueToServo", "integrate_error",
           "derivative_flip_limit", "bounded", "bounded_inverse"]


def _as_gain(value, dof: int | None, name: str) -> torch.Tensor:
    g = torch.as_tensor(value, dtype=torch.float64) if not isinstance(value, torch.Tensor) else value
    if g.dim() == 0:
        if dof is None:
            raise ValueError(f"{name} is a scalar; give dof= or one gain per joint")
        g = g.expand(dof)
    if g.dim() != 1 or (dof is not None and g.shape[0] != dof):
        shape = tuple(g.shape)
        raise ValueError(f"{name} must be a number or a sequence of {dof} gains (one per joint), got shape {shape}")
    if not bool(torch.all(g.detach() >= 0)):
        raise ValueError(f"{name} must be >= 0, got {g.tolist()}")
    return g


def integrate_error(integral, e, dt: float, limit: float, saturated_high=None, saturated_low=None):
    """Anti-windup integral: ``∫e ← clamp(∫e + e dt, ±limit)``, frozen while the output is saturated
    in the direction the error would push it (conditional integration)."""
    if saturated_high is not None:
        frozen = (saturated_high & (e > 0)) | (saturated_low & (e < 0))
        e = torch.where(frozen, torch.zeros_like(e), e)
    new = torch.add(integral, e, alpha=dt)  # ∫e + e dt
    return torch.clamp(new, -limit, limit) if math.isfinite(limit) else new


def derivative_flip_limit(nominal: RobotModel, mode: str, control_dt: float, servo=None, poses: int = 64,
                          seed: int = 0) -> float:
    """The derivative gain at which a zero-order-hold loop of period T = ``control_dt`` flips (s or 1/s).

    A controller that feeds back ``u_k = -k_d q̇(t_k)`` and holds it for T destabilises the arm's fastest
    velocity mode once one period's closed-loop factor passes -1 (chatter at the Nyquist frequency).

    * servo (eq. 9): inside a period, ``M q̈ = -D q̇ + B u`` with D = K_τ K_a K_v and B = K_τ K_a K_p
      (so B = (K_p/K_v) D); each eigen-mode λ of M̂⁻¹ D decays by φ = e^(-λT) and the held command adds
      -(1 - φ)(K_p/K_v) k_d: the flip is at ``k_d = (K_v/K_p)(1 + φ)/(1 - φ)``, smallest for the fastest
      mode, never below K_v/K_p. λ is maximised over the zero pose and ``poses`` poses drawn in the
      joint limits (``seed``).
    * torque, decoupled by M̂(q) (u in rad/s²): ``q̇_{k+1} = (1 - T k_d) q̇_k``, the flip at ``k_d = 2/T``.

    The position and integral terms and the plant's friction move the true limit a little; take a margin.
    """
    if not (control_dt > 0 and math.isfinite(control_dt)):
        raise ValueError(f"control_dt must be a positive number of seconds, got {control_dt!r}")
    if mode == "torque":
        return 2.0 / control_dt
    if mode != "servo":
        raise ValueError(f'unknown mode "{mode}"; choose one of torque, servo')
    if servo is None:
        raise ValueError("mode servo needs the servo loop (fnn_torch.model.actuators.ServoLoop)")
    dtype = nominal.dtype
    lo, hi = (torch.nan_to_num(x.to(dtype), nan=0.0, posinf=math.pi, neginf=-math.pi).clamp(-math.pi, math.pi)
              for x in (nominal.lower, nominal.upper))
    gen = torch.Generator().manual_seed(seed)
    u01 = torch.rand(poses, nominal.dof, generator=gen, dtype=torch.float64).to(dtype=dtype, device=lo.device)
    q = torch.cat([torch.zeros(1, nominal.dof, dtype=dtype, device=lo.device), lo + (hi - lo) * u01])  # (P, n)
    _, damping = servo.equivalent_gains(nominal.actuators.motor_constant.to(dtype))  # (n,) N m s/rad
    with torch.no_grad():
        M = dynamics.mass_matrix(nominal, q, check=False)  # (P, n, n)
        s = damping.sqrt()
        lam = torch.linalg.eigvalsh(s[:, None] * torch.linalg.inv(M) * s[None, :]).amax()  # eig(M⁻¹D), symmetrised
    phi = math.exp(-float(lam) * control_dt)
    return servo.kv / servo.kp * (1.0 + phi) / (1.0 - phi)


def _check_bound(value, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0 and math.isfinite(value)):
        raise ValueError(f"{name} must be a positive number or None, got {value!r}")
    return float(value)


def bounded(k: torch.Tensor, bound: float) -> torch.Tensor:
    """``bound · tanh(k / bound)``: ≈ k well below the bound, never above it, smooth (a learnable gain's cap)."""
    return bound * torch.tanh(k / bound)


def bounded_inverse(k: torch.Tensor, bound: float, name: str) -> torch.Tensor:
    """The k' with ``bounded(k', bound) = k`` (an initial gain below the bound)."""
    if not bool(torch.all(k < bound)):
        raise ValueError(f"initial {name} must be < {name}_max = {bound:g}, got {float(k.max()):g}")
    return bound * torch.atanh(k / bound)


class Controller:
    """Base class; subclasses set ``dof`` and ``dt`` and implement ``init_state`` and ``__call__``."""

    dof: int
    dt: float

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu") -> dict[str, torch.Tensor]:
        return {"integral": torch.zeros(*batch_shape, self.dof, dtype=dtype, device=device)}

    def __call__(self, state, ref, meas):  # pragma: no cover - interface
        raise NotImplementedError


def _check_dt(dt: float) -> float:
    if not (isinstance(dt, (int, float)) and dt > 0 and math.isfinite(dt)):
        raise ValueError(f"control period dt must be a positive number of seconds, got {dt!r}")
    return float(dt)


class PID(Controller):
    """Fixed-gain independent-joint PID with anti-windup.

    ``u = u_ff + K_p e + K_i ∫e + K_d ė``, per joint; ``feedforward="position"`` adds
    ``u_ff = q_d`` (a servo-mode plant takes a position command), ``"none"`` gives ``u_ff = 0``.
    Gains are tensors of shape (n,) and may require grad (gain tuning, gradcheck).
    """

    FEEDFORWARD = ("none", "position")

    def __init__(self, kp, ki=0.0, kd=0.0, *, dof: int | None = None, dt: float, feedforward: str = "none",
                 integral_limit: float = math.inf, output_limit: float | None = None):
        self.kp = _as_gain(kp, dof, "kp")
        self.dof = self.kp.shape[0]
        self.ki = _as_gain(ki, self.dof, "ki")
        self.kd = _as_gain(kd, self.dof, "kd")
        self.dt = _check_dt(dt)
        if feedforward not in self.FEEDFORWARD:
            raise ValueError(f'unknown feedforward "{feedforward}"; choose one of {", ".join(self.FEEDFORWARD)}')
        if not integral_limit > 0:
            raise ValueError(f"integral_limit must be > 0, got {integral_limit}")
        if output_limit is not None and not output_limit > 0:
            raise ValueError(f"output_limit must be > 0 or None, got {output_limit}")
        self.feedforward, self.integral_limit, self.output_limit = feedforward, float(integral_limit), output_limit

    def __call__(self, state, ref, meas):
        return _pid_law(self, self.kp, self.ki, self.kd, state, ref, meas, self.feedforward)


def _pid_law(ctrl, kp, ki, kd, state, ref, meas, feedforward: str, incremental: bool = False, z_bound=None):
    """u = u_ff + K_p e + K_i ∫e + K_d ė with anti-windup, shared by PID, TunablePID and the fuzzy PID.

    ``incremental``: the state is z = ∫ K_i e dt instead of ∫e (u = u_ff + K_p e + z + K_d ė, bumpless under
    scheduled gains), clamped at ±``z_bound`` where given, instead of ∫e at ``ctrl.integral_limit``."""
    (q_d, qd_d, _), (q, qd) = ref, meas
    e, ed = q_d - q, qd_d - qd
    kp, ki, kd = (g.to(dtype=q.dtype, device=q.device) for g in (kp, ki, kd))
    integral = state["integral"]
    if incremental:
        u = torch.addcmul(kp * e + integral, kd, ed)
    else:
        u = torch.addcmul(torch.addcmul(kp * e, ki, integral), kd, ed)
    if feedforward == "position":
        u = u + q_d
    high = low = None
    if ctrl.output_limit is not None:
        high, low = u >= ctrl.output_limit, u <= -ctrl.output_limit
        u = torch.clamp(u, -ctrl.output_limit, ctrl.output_limit)
    if incremental:
        integral = integrate_error(integral, ki * e, ctrl.dt, math.inf, high, low)
        if z_bound is not None:
            integral = torch.maximum(torch.minimum(integral, z_bound), -z_bound)
    else:
        integral = integrate_error(integral, e, ctrl.dt, ctrl.integral_limit, high, low)
    return u, {"integral": integral}, {"Kp": kp.expand_as(e), "Ki": ki.expand_as(e), "Kd": kd.expand_as(e)}


class TunablePID(nn.Module):
    """Fixed-gain independent-joint PID whose gains are learnable, ``k = w²`` (never negative).

    The fair baseline of SPEC §5: tuned by the same optimizer, loss and budget as the FN-GS.
    Same law and options as :class:`PID`; ``compensate(state, e, ė)`` gives the bare compensator
    (no feed-forward) for use inside :class:`~fnn_torch.control.proposed.FNNController`.
    """

    def __init__(self, kp, ki=0.0, kd=0.0, *, dof: int | None = None, dt: float, feedforward: str = "none",
                 integral_limit: float = math.inf, output_limit: float | None = None, kd_max: float | None = None):
        super().__init__()
        ref = PID(kp, ki, kd, dof=dof, dt=dt, feedforward=feedforward, integral_limit=integral_limit,
                  output_limit=output_limit)
        self.dof, self.dt, self.feedforward = ref.dof, ref.dt, ref.feedforward
        self.integral_limit, self.output_limit = ref.integral_limit, ref.output_limit
        self.kd_max = _check_bound(kd_max, "kd_max")
        gains = torch.stack([ref.kp, ref.ki, ref.kd]).to(torch.float64)  # (3, n)
        if self.kd_max is not None:
            gains[2] = bounded_inverse(gains[2], self.kd_max, "kd")
        self.gain_weight = nn.Parameter(gains.sqrt().clone())

    def model_args(self) -> dict:
        return {"dof": self.dof, "dt": self.dt, "feedforward": self.feedforward, "integral_limit": self.integral_limit,
                "output_limit": self.output_limit, "kd_max": self.kd_max}

    @property
    def gains(self) -> torch.Tensor:
        """(3, n): rows k_p, k_i, k_d = w²; with ``kd_max`` k_d = kd_max tanh(w² / kd_max) (the sampled-loop cap)."""
        k = self.gain_weight * self.gain_weight
        if self.kd_max is not None:
            k = torch.cat([k[:2], bounded(k[2:], self.kd_max)])
        return k

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu") -> dict[str, torch.Tensor]:
        return {"integral": torch.zeros(*batch_shape, self.dof, dtype=dtype, device=device)}

    def forward(self, state, ref, meas):
        kp, ki, kd = self.gains
        return _pid_law(self, kp, ki, kd, state, ref, meas, self.feedforward)

    def compensate(self, state, e, ed):
        """Feedback part only: K_p e + K_i ∫e + K_d ė (no feed-forward), as FN-GS's ``compensate``."""
        zero = torch.zeros_like(e)
        kp, ki, kd = self.gains
        return _pid_law(self, kp, ki, kd, state, (e, ed, zero), (zero, zero), "none")


class ComputedTorque(Controller):
    """Computed-torque control on a nominal model (eq. 2-5): τ = M̂(q) f' + ĥ(q, q̇).

    ``f' = q̈_d + k_v ė + k_p e + k_i ∫e`` (eq. 3); with an exact model each joint obeys the linear
    closed loop of eq. 4-5, decoupled from the others. ``kv=None`` gives critical damping
    ``k_v = 2 √k_p`` (eq. 5). Computed as one RNEA: ``τ = RNEA(q, q̇, f')``.
    """

    def __init__(self, robot: RobotModel, kp, ki=0.0, kv=None, *, dt: float, integral_limit: float = math.inf):
        if not isinstance(robot, RobotModel):
            raise ValueError(f"robot must be the nominal RobotModel, got {type(robot).__name__}")
        self.robot = robot
        self.dof = robot.dof
        self.kp = _as_gain(kp, self.dof, "kp")
        self.ki = _as_gain(ki, self.dof, "ki")
        self._kv = None if kv is None else _as_gain(kv, self.dof, "kv")
        self.dt = _check_dt(dt)
        if not integral_limit > 0:
            raise ValueError(f"integral_limit must be > 0, got {integral_limit}")
        self.integral_limit = float(integral_limit)

    @property
    def kv(self) -> torch.Tensor:
        """k_v, by default 2 √k_p (critical damping, eq. 5), derived at each call so it follows k_p."""
        return 2.0 * self.kp.sqrt() if self._kv is None else self._kv

    def __call__(self, state, ref, meas):
        (q_d, qd_d, qdd_d), (q, qd) = ref, meas
        e, ed = q_d - q, qd_d - qd
        kp, ki, kv = (g.to(dtype=q.dtype, device=q.device) for g in (self.kp, self.ki, self.kv))
        integral = state["integral"]
        f = qdd_d + kv * ed + kp * e + ki * integral  # eq. 3
        tau = dynamics.inverse_dynamics(self.robot, q, qd, f, check=False)  # M̂ f' + ĥ
        state = {"integral": integrate_error(integral, e, self.dt, self.integral_limit)}
        return tau, state, {"Kp": kp.expand_as(e), "Ki": ki.expand_as(e), "Kv": kv.expand_as(e)}


class ModelReferencedGS(Controller):
    """Model-referenced gain scheduling: independent-joint PID whose gains follow M̂_ii(q).

    Torque mode: ``τ_i = M̂_ii(q) (k_p e_i + k_v ė_i + k_i ∫e_i) + ĝ_i(q)`` with ``k_v = 2 √k_p``,
    so each joint, seen as an inertia M̂_ii(q), keeps the critically damped poles of eq. 5 as the
    arm moves (the paper's "model-referenced gains scheduling"); coupling through the
    off-diagonal M̂_ij is *not* compensated — that is what the decoupling of eq. 2 adds.
    Servo mode: ``u_i = q_d,i + (M̂_ii(q) / M̂_ii(q_0)) (k_p e_i + k_v ė_i + k_i ∫e_i)``, the outer
    gains scaled by the inertia relative to the configuration q_0 (default zeros).
    """

    MODES = ("torque", "servo")

    def __init__(self, robot: RobotModel, kp, ki=0.0, kv=None, *, mode: str = "torque", dt: float,
                 gravity_compensation: bool = True, q_ref=None, integral_limit: float = math.inf):
        if not isinstance(robot, RobotModel):
            raise ValueError(f"robot must be the nominal RobotModel, got {type(robot).__name__}")
        if mode not in self.MODES:
            raise ValueError(f'unknown mode "{mode}"; choose one of {", ".join(self.MODES)}')
        self.robot, self.mode, self.dof = robot, mode, robot.dof
        self.kp = _as_gain(kp, self.dof, "kp")
        self.ki = _as_gain(ki, self.dof, "ki")
        self.kv = 2.0 * self.kp.sqrt() if kv is None else _as_gain(kv, self.dof, "kv")
        self.dt = _check_dt(dt)
        self.gravity_compensation = gravity_compensation
        self.integral_limit = float(integral_limit)
        q0 = torch.as_tensor(torch.zeros(self.dof) if q_ref is None else q_ref, dtype=robot.dtype, device=robot.device)
        self.m_ref = dynamics.mass_matrix(robot, q0).diagonal(dim1=-2, dim2=-1)

    def __call__(self, state, ref, meas):
        (q_d, qd_d, _), (q, qd) = ref, meas
        e, ed = q_d - q, qd_d - qd
        kp, ki, kv = (g.to(dtype=q.dtype, device=q.device) for g in (self.kp, self.ki, self.kv))
        integral = state["integral"]
        m_ii = dynamics.mass_matrix(self.robot, q, check=False).diagonal(dim1=-2, dim2=-1)  # M̂_ii(q)
        pid = kp * e + kv * ed + ki * integral
        if self.mode == "torque":
            scale = m_ii
            u = scale * pid
            if self.gravity_compensation:
                u = u + dynamics.gravity_torques(self.robot, q, check=False)
        else:
            scale = m_ii / self.m_ref.to(q.dtype)
            u = q_d + scale * pid
        state = {"integral": integrate_error(integral, e, self.dt, self.integral_limit)}
        return u, state, {"Kp": scale * kp, "Ki": scale * ki, "Kv": scale * kv}


class TorqueToServo:
    """Drive a servo-mode plant with a torque-level law through the nominal servo inverse.

    The servo loop gives ``τ = K_τ K_a (K_p (u - q) - K_v q̇)`` (eq. 9, unsaturated), so the position
    command that asks for torque τ* is ``u = q + (τ*/(K_τ K_a) + K_v q̇) / K_p``. This lets computed
    torque and model-referenced GS run on the paper's servo plant with the controller's own
    (nominal) servo constants.
    """

    def __init__(self, torque_controller, servo, motor_constant):
        self.inner = torque_controller
        self.servo = servo
        self.motor_constant = torch.as_tensor(motor_constant)
        self.dof, self.dt = torque_controller.dof, torque_controller.dt

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu"):
        return self.inner.init_state(batch_shape, dtype=dtype, device=device)

    def __call__(self, state, ref, meas):
        tau, state, info = self.inner(state, ref, meas)
        q, qd = meas
        k_tau = self.motor_constant.to(dtype=q.dtype, device=q.device)
        u = q + (tau / (k_tau * self.servo.ka) + self.servo.kv * qd) / self.servo.kp
        return u, state, dict(info, tau_cmd=tau)
