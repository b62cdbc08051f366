"""Identification of the nominal model from measured logs (issue 13 item 2).

The model is eq. 1 with the actuator in front of it,

    τ = M(q) q̈ + C(q, q̇) q̇ + G(q) + F_v q̇ + f_d(q̇) = Y(q, q̇, q̈) π,

which is *linear* in the standard dynamic parameters π (Atkeson, An & Hollerbach 1986; Khalil &
Dombre 2002, §12): per body b the mass m_b (kg), the first moment h_b = m_b c_b (kg m, body frame)
and the inertia about the body frame's origin I_o,b = I_c,b + m_b [c_b]×ᵀ[c_b]× (kg m²; six entries
ixx, ixy, ixz, iyy, iyz, izz); per joint the armature G² J_m (kg m²) and the friction coefficients
of the plant's law (:mod:`fnn_torch.model.friction`): viscous F_v (N m s/rad), Coulomb F_c (N m) and,
with Stribeck friction, static F_s (N m). The smooth-sign width ε and the Stribeck velocity v_s are
the plant's (known) constants, so the friction terms are linear too:
``F_c (1 - e) sgn + F_s e sgn`` with ``e = exp(-(q̇/v_s)²)``, ``sgn = tanh(q̇/ε)``.

The regressor Y is the RNEA itself (:func:`fnn_torch.model.dynamics.inverse_dynamics`): its column for
π_k is the forward-mode derivative ∂τ/∂π_k, exact because τ is linear in π (no hand-written
regressor to get wrong). The torque side: in torque mode τ = sat(u); in servo mode τ comes from
the position command u through the servo loop of eq. 9, ``τ = K_τ sat(K_a (K_p (u - q) - K_v q̇))``,
with the motor constant K_τ of the actuator YAML and the loop gains of the plant config taken as
known. They must be: scaling τ and every inertial and friction parameter by the same factor leaves
the motion unchanged, so from position logs alone a common scale of τ and π is not identifiable.
The command is held over each control period (ZOH), so τ jumps at the samples; the
differentiator's q̈ at sample k is the motion's smooth part, whose torque is the mean of the left
and right limits, τ̄_k = τ((u_{k-1} + u_k)/2, q_k, q̇_k). Samples where an actuator saturates (in
a differentiator window around them) are dropped for that joint.

Fit, in two steps:

1. **Weighted linear least squares with a prior**: minimise
   ``Σ_k Σ_j (r_kj / σ_j)² + Σ_i ((π_i - π⁰_i) / (p s_i))²``, with σ_j the residual level of joint j
   (from a first pass), π⁰ the URDF's values, s_i each parameter's scale (its URDF magnitude, or a
   floor from the arm's size and the data) and p the prior's relative width. The prior fixes the
   directions the data cannot see (a planar arm has no ixx/iyy information; a link's mass is only
   seen with its COM and the next links), and barely moves the others.
2. **Physical refinement** (:class:`~fnn_torch.model.robot.LearnableRobot`: m = (√m)², I_c = L Lᵀ;
   armature and friction squared, F_s = F_c + d²): the same objective by L-BFGS (optional Adam
   warm-up) from the least-squares solution projected onto physical values. Where the
   least-squares solution is already physical this returns it.

Identifiability: with A = W Y S (weighted, columns scaled by s) and its SVD A = U Σ Vᵀ, a parameter
with weight on a direction the data do not see (Σ_i ≈ 0) is unidentifiable; the others get the
standard deviation of their least-squares estimate from the data alone, the residuals' correlation
in time included (:func:`_relative_std`), relative to the parameter's URDF value (to its scale s
where that is 0). A parameter is *identifiable* when it is at most ``tolerance``; only those are
claimed. The σ covers the noise, not the differentiator's bias (fast motion against a wide window).
The held-out fit RMSE (N m, per joint) is the inverse-dynamics residual on the last
``logs.held_out`` fraction of each run, computed with the identified ``RobotModel`` through the
RNEA (:func:`model_torque`), not through Y.

Base parameters: single standard parameters are often seen only in combination (on a serial arm a
link's mass enters through the previous links' inertias and first moments). The combinations the
data determine are found by a pivoted Gram-Schmidt pass over the columns of A, body by body from the
base, inertias before first moments before the mass, then armature and friction: a column that is a
combination of the kept ones, ``a_d = Σ_b k_bd a_b``, is grouped into them, and the base parameter of
a kept column b is ``β_b = π_b + Σ_d (s_b k_bd / s_d) π_d`` (Gautier 1990; Khalil & Dombre §12.3).
With the axis-aligned planar two_link this gives ``i_o,1 + m_2 l_1² + a_1`` and ``h_y,1 + m_2 l_1``.
Their data-only σ comes from the same covariance, and the same ``tolerance`` decides which are claimed.

Known limit: the Stribeck static friction F_s acts only within a few v_s of a velocity reversal,
where the differentiator's window smooths the motion; its estimate comes out low (≈ 5-15 % in
the tests' servo case) and is reported, not claimed, unless its σ says so.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import yaml

from ..model import dynamics
from ..model.friction import FrictionParams, friction_torque
from ..model.robot import Actuators, LearnableRobot, RobotModel, _read_xml
from ..schema import at_least, boolean, check_section, positive
from ..sim.plant import Plant
from .logs import LogRun, correlate, held_out_cut, savgol_coefficients, smooth

__all__ = ["IdentifySettings", "TorqueSamples", "Design", "Identification", "torque_samples", "regressor", "design",
           "model_torque", "acceleration_kernel", "fit_rmse",
           "standard_parameters", "parameter_names", "identify", "write_identified", "check_settings",
           "inertial_names", "parameter_unit"]

INERTIAL = ("m", "hx", "hy", "hz", "ixx", "ixy", "ixz", "iyy", "iyz", "izz")  # per body, standard parameters
_UNITS = {"m": "kg", "hx": "kg m", "hy": "kg m", "hz": "kg m", "armature": "kg m²", "viscous": "N m s/rad",
          "coulomb": "N m", "static": "N m"}  # the rest (inertia entries): kg m²


def parameter_unit(name: str) -> str:
    """The unit of a parameter of :func:`parameter_names` (revolute joints; a prismatic joint's are per m)."""
    return _UNITS.get(name.rsplit(".", 1)[-1], "kg m²")


@dataclass
class IdentifySettings:
    """Config section ``identify``: the prior, what counts as identifiable, the refinement."""

    prior_std: float = positive()  # the prior's 1-sigma width, a fraction of each parameter's URDF value (scale)
    tolerance: float = positive()  # identifiable: the data alone fix the parameter to this fraction (1 sigma)
    armature: bool = boolean()  # identify the armature G^2 J_m (false: keep the URDF/YAML's)
    adam_iterations: int = at_least(0)  # Adam warm-up steps of the physical refinement (0: L-BFGS alone)
    lr: float = positive()  # Adam learning rate
    lbfgs_iterations: int = at_least(0)  # L-BFGS iterations of the physical refinement (0: least squares, projected)
    memory_budget_gb: float | None = positive(optional=True, default=None)  # GiB for the fit (null: the machine's)


def check_settings(section: dict, key: str = "identify") -> dict:
    """The ``identify`` section checked (one-line :class:`~fnn_torch.schema.ConfigError`), as plain data."""
    return check_section(section, IdentifySettings, key)


# ---------------------------------------------------------------------------------------------
# Torque samples from logs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TorqueSamples:
    """One run (or one split of one) after smoothing, each (N, n): the motion and the torque that drove it."""

    q: torch.Tensor  # rad, smoothed
    qd: torch.Tensor  # rad/s
    qdd: torch.Tensor  # rad/s²
    tau: torch.Tensor  # N m, actuator torque τ̄ (mean over the sample's ZOH edges)
    bad: torch.Tensor  # bool: the actuator saturated at this sample


def _dilate(mask: torch.Tensor, half: int) -> torch.Tensor:
    """True within ``half`` samples of a True (along time, (N, n))."""
    if half == 0 or not bool(mask.any()):
        return mask
    x = mask.to(torch.float64).T.unsqueeze(1)  # (n, 1, N)
    return torch.nn.functional.max_pool1d(x, 2 * half + 1, stride=1, padding=half)[:, 0].T > 0


def torque_samples(runs: list[LogRun], plant: Plant, window: int, order: int, velocity: str = "smoothed",
                   held_out: float = 0.0, exclude_saturated: bool = True,
                   input_delay: float = 0.5) -> tuple[list, list]:
    """(fit parts, held-out parts): the runs differentiated (:func:`fnn_torch.learn.logs.smooth`) with their torque.

    ``τ̄_k = plant.actuator_torque(ū(k - (d - ½)), q_k, q̇_k)`` with ``ū_j = (u_{j-1} + u_j)/2`` the mean
    over the ZOH edges (module docstring), linearly interpolated; ``d = input_delay`` (samples,
    ``logs.input_delay``): ½ is the zero-order hold alone, more adds the robot's latency. ``plant``
    supplies the mode, the servo loop, the motor constants and the limits. Each run is split in time, the
    last ``held_out`` fraction of its samples held out, as :func:`fnn_torch.learn.logs.samples` splits them;
    the parts are filtered separately (:func:`design`), so no sample is shared.
    """
    half = window // 2
    fit, val = [], []
    dtype = plant.robot.dtype
    for run in runs:
        m = smooth(run, window, order, velocity)
        N = run.t.shape[0]
        q, qd, qdd = (x.to(dtype) for x in (m.q, m.qd, m.qdd))
        raw = run.u.to(dtype)
        x = torch.arange(half, N - half, dtype=dtype) - (input_delay - 0.5)  # where ū is read, in samples
        i0 = torch.floor(x).long().clamp(1, N - 2)
        f = (x - i0).clamp(0, 1)[:, None]
        mean = lambda i: 0.5 * (raw[i - 1] + raw[i])  # noqa: E731  (ū_i)
        tau = plant.actuator_torque((1 - f) * mean(i0) + f * mean(i0 + 1), q, qd)
        bad = torch.stack([plant.saturated(raw[i0 + j], q, qd) for j in (-1, 0, 1)]).any(0)
        if not exclude_saturated:
            bad = torch.zeros_like(bad)
        s = TorqueSamples(q, qd, qdd, tau, bad)
        cut = held_out_cut(q.shape[0], held_out)
        fit.append(TorqueSamples(*(x[:cut] for x in dataclasses.astuple(s))))
        if cut < q.shape[0]:
            val.append(TorqueSamples(*(x[cut:] for x in dataclasses.astuple(s))))
    return fit, val


def acceleration_kernel(window: int, order: int) -> torch.Tensor:
    """K (window - 2,): the Savitzky–Golay q̈ as a weighted mean of second differences, q̈_SG = K * (Δ²q / T²).

    ``c2 = K ⊛ [1, -2, 1]`` (K is c2 summed twice; Σ K = 1). Δ²q / T² is the motion's q̈ averaged with a
    triangle over the two periods around the sample, so q̈_SG is q̈ averaged with K ⊛ triangle: the
    terms of eq. 1 that the differentiator does not smooth (torque, bias, friction) are averaged with
    the same K, and τ̄ (the ZOH mean) is the triangle's part (parallel filtering, Gautier 1997).
    """
    c2 = savgol_coefficients(window, order, 2)
    return torch.cumsum(torch.cumsum(c2, 0), 0)[:window - 2]


def _centre(x: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    h = K.shape[0] // 2
    return x[h:x.shape[0] - h]


# ---------------------------------------------------------------------------------------------
# Parameters and the regressor
# ---------------------------------------------------------------------------------------------
def _friction_columns(models: tuple[str, ...]) -> tuple[str, ...]:
    cols = []
    if "viscous" in models:
        cols.append("viscous")
    if "coulomb" in models or "stribeck" in models:
        cols.append("coulomb")
    if "stribeck" in models:
        cols.append("static")
    return tuple(cols)


def inertial_names(robot: RobotModel) -> list[str]:
    """``<joint>.<m|hx|…|izz>`` for every body (its joint's name), in the order of π."""
    return [f"{j}.{p}" for j in robot.body_joint_names for p in INERTIAL]


def parameter_names(robot: RobotModel, friction: tuple[str, ...]) -> list[str]:
    """Names of π: inertials per body, then ``<joint>.armature``, then ``<joint>.<viscous|coulomb|static>``."""
    return (inertial_names(robot) + [f"{j}.armature" for j in robot.joint_names]
            + [f"{j}.{c}" for c in _friction_columns(friction) for j in robot.joint_names])


def _sym(I6: torch.Tensor) -> torch.Tensor:
    """(…, 6) [ixx, ixy, ixz, iyy, iyz, izz] → (…, 3, 3)."""
    xx, xy, xz, yy, yz, zz = I6.unbind(-1)
    return torch.stack([torch.stack([xx, xy, xz], -1), torch.stack([xy, yy, yz], -1),
                        torch.stack([xz, yz, zz], -1)], -2)


def _shift(m: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """m ([c]×ᵀ[c]×) = m (|c|² 1 - c cᵀ), (…, 3, 3): the parallel-axis term."""
    eye = torch.eye(3, dtype=c.dtype, device=c.device)
    return m[..., None, None] * ((c * c).sum(-1)[..., None, None] * eye - c.unsqueeze(-1) * c.unsqueeze(-2))


def _inertial_vector(mass: torch.Tensor, com: torch.Tensor, inertia: torch.Tensor) -> torch.Tensor:
    """(n_bodies·10,) standard parameters [m, h, I_o] from mass, COM and inertia about the COM."""
    Io = inertia + _shift(mass, com)
    I6 = torch.stack([Io[..., 0, 0], Io[..., 0, 1], Io[..., 0, 2], Io[..., 1, 1], Io[..., 1, 2], Io[..., 2, 2]], -1)
    return torch.cat([mass[..., None], mass[..., None] * com, I6], -1).reshape(-1)


def _bodies_from_vector(pi: torch.Tensor, nb: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(mass, com, inertia about the COM) from standard parameters (…, P): c = h / m, I_c = I_o - m [c]×ᵀ[c]×."""
    p = pi[..., :10 * nb].reshape(*pi.shape[:-1], nb, 10)
    m, h = p[..., 0], p[..., 1:4]
    c = h / torch.where(m > 0, m, 1.0)[..., None]
    return m, c, _sym(p[..., 4:]) - _shift(m, c)


def standard_parameters(robot: RobotModel, friction: tuple[str, ...], coefficients: dict | None = None) -> torch.Tensor:
    """π (P,) of a robot: its inertials, armature and friction (``coefficients`` {viscous, coulomb, static}
    (n,) each; default the robot's actuator YAML values), in the order of :func:`parameter_names`."""
    a = robot.actuators
    coefficients = coefficients or {"viscous": a.viscous, "coulomb": a.coulomb, "static": a.static}
    arm = robot.armature if robot.mimic is None else robot.armature[:robot.dof]
    parts = [_inertial_vector(robot.mass, robot.com, robot.inertia), arm]
    parts += [coefficients[c] for c in _friction_columns(friction)]
    return torch.cat(parts)


def _friction_basis(qd: torch.Tensor, friction: tuple[str, ...], eps: float, v_s: float) -> list[torch.Tensor]:
    """Per friction column, (N, n): the torque per unit coefficient (friction.py's laws, linear in F)."""
    sgn = torch.tanh(qd / eps)
    e = torch.exp(-((qd / v_s) ** 2))
    basis = {"viscous": qd, "coulomb": sgn * (1 - e) if "stribeck" in friction else sgn, "static": sgn * e}
    return [basis[c] for c in _friction_columns(friction)]


REGRESSOR_ROWS = 8192  # samples per autograd pass of the regressor: its graph stays small, whatever the log's length


def regressor(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor | None, qdd: torch.Tensor,
              friction: tuple[str, ...], eps: float, stribeck_velocity: float) -> torch.Tensor:
    """Y (N, n, P) with τ = Y π (:func:`parameter_names` order) for states (N, n); ``qd=None``: the
    regressor of M(q) q̈ alone (at rest, no gravity: the friction columns are 0).

    Inertial columns from the RNEA itself: τ is linear in π, so its gradient with respect to π is Y,
    exactly, at any point π̄. Each sample gets its own copy of π̄ = (m = 1, h = 0, I_o = 1), so one
    reverse pass per joint j gives row j of Y for every sample at once (n backward passes of a
    batched RNEA, in blocks of :data:`REGRESSOR_ROWS` samples, instead of P + 1 RNEAs). Armature:
    q̈_j on joint j; friction: the law's basis.
    """
    N, n = q.shape
    nb = robot.n_bodies
    like = dict(dtype=q.dtype, device=q.device)
    P = 10 * nb
    point = torch.zeros(P, **like)
    point.view(nb, 10)[:, [0, 4, 7, 9]] = 1.0  # m = 1, I_o = 1: a physical body
    basis = [qdd] + _friction_basis(torch.zeros_like(q) if qd is None else qd, friction, eps, stribeck_velocity)
    Y = torch.zeros(N, n, P + n * len(basis), **like)  # (N, n, P_all), filled in place: no copy of a 1M-row Y
    for k, x in enumerate(basis):  # armature (q̈_j), then each friction column: on joint j only
        Y[:, range(n), P + k * n + torch.arange(n)] = x
    inertial = Y[..., :P]
    for a in range(0, N, REGRESSOR_ROWS):
        b = min(a + REGRESSOR_ROWS, N)
        with torch.enable_grad():
            pi = point.expand(b - a, P).clone().requires_grad_(True)  # (B, P): one π̄ per sample
            m, c, Ic = _bodies_from_vector(pi, nb)
            model = robot.replace(mass=m, com=c, inertia=Ic, armature=torch.zeros(b - a, nb, **like))
            if qd is None:
                tau = dynamics.mass_matrix_times(model, q[a:b], qdd[a:b], check=False)  # (B, n)
            else:
                tau = dynamics.inverse_dynamics(model, q[a:b], qd[a:b], qdd[a:b], check=False)  # (B, n)
            for j in range(n):  # ∂τ_j/∂π of each sample: row j of Y
                inertial[a:b, j] = torch.autograd.grad(tau[:, j].sum(), pi, retain_graph=j < n - 1)[0]
    return Y


REGRESSOR_COPIES = 8  # (N, n, P) float arrays the fit holds at its peak: Y, the weighted copies, the SVD's U, LAPACK's


def design_bytes(robot: RobotModel, friction: tuple[str, ...], rows: int, itemsize: int = 8) -> tuple[int, str]:
    """(bytes, how) the fit of ``rows`` samples holds at its peak: :data:`REGRESSOR_COPIES` regressors (rows, n, P)."""
    n, P = robot.dof, len(parameter_names(robot, friction))
    need = REGRESSOR_COPIES * rows * n * P * itemsize
    return need, f"{rows} samples x {n} joints x {P} parameters x {itemsize} bytes, {REGRESSOR_COPIES} copies"


@dataclass(frozen=True)
class Design:
    """The filtered identification problem of some parts: τ (N, n) = Y (N, n, P) π on the ``mask`` (N, n)."""

    Y: torch.Tensor
    tau: torch.Tensor
    mask: torch.Tensor  # bool
    qd: torch.Tensor  # (N, n) at the filtered samples, for the scales
    qdd: torch.Tensor

    @property
    def count(self) -> int:
        return int(self.mask.any(-1).sum())


def design(robot: RobotModel, parts: list[TorqueSamples], K: torch.Tensor, friction: tuple[str, ...], eps: float,
           stribeck_velocity: float, with_regressor: bool = True) -> Design | None:
    """Y and τ of the parts, parallel-filtered (:func:`acceleration_kernel`): ``Y = K * Y(q, q̇, 0) + Y_M(q) q̈_SG``,
    ``τ = K * τ̄``; a sample is used where no actuator saturated within the filter's reach. None without samples.
    ``with_regressor=False`` leaves Y empty (held-out data: only τ and the mask are needed)."""
    h = K.shape[0] // 2
    out = []
    for s in parts:
        if s.q.shape[0] < K.shape[0]:
            continue
        zero = torch.zeros_like(s.q)
        q, qdd = _centre(s.q, K), _centre(s.qdd, K)
        if with_regressor:
            Y = correlate(regressor(robot, s.q, s.qd, zero, friction, eps, stribeck_velocity), K)
            Y += regressor(robot, q, None, qdd, friction, eps, stribeck_velocity)  # the M(q) q̈ part
        else:
            Y = q.new_zeros(q.shape[0], q.shape[1], 0)
        mask = ~_centre(_dilate(s.bad, h), K)
        out.append((Y, correlate(s.tau, K), mask, _centre(s.qd, K), qdd))
    if not out:
        return None
    return Design(*(torch.cat(x) for x in zip(*out)))


def model_torque(robot: RobotModel, friction: tuple[str, ...], coefficients: dict, eps: float, v_s: float,
                 parts: list[TorqueSamples], K: torch.Tensor) -> torch.Tensor:
    """τ (N, n) of a model on the parts, filtered as :func:`design` does, through the RNEA and the friction law
    (not through Y): ``K * (C q̇ + G + F(q̇)) + M(q) q̈_SG``."""
    params = FrictionParams(coefficients["viscous"], coefficients["coulomb"], coefficients["static"], eps, v_s)
    out = []
    for s in parts:
        if s.q.shape[0] < K.shape[0]:
            continue
        h = _by_rows(lambda q, qd: dynamics.bias_torques(robot, q, qd), s.q, s.qd) + friction_torque(friction, s.qd,
                                                                                                     params)
        M = _by_rows(lambda q, qdd: dynamics.mass_matrix_times(robot, q, qdd), _centre(s.q, K), _centre(s.qdd, K))
        out.append(correlate(h, K) + M)
    return torch.cat(out)


def _by_rows(fn, *xs: torch.Tensor, rows: int = 32768) -> torch.Tensor:
    """``fn(*xs)`` of per-sample functions, in blocks of ``rows`` samples (large batches run out of cache)."""
    return torch.cat([fn(*(x[a:a + rows] for x in xs)) for a in range(0, xs[0].shape[0], rows)])


def _scales(robot: RobotModel, prior: torch.Tensor, friction: tuple[str, ...], fit: Design) -> torch.Tensor:
    """s (P,): each parameter's magnitude, |π⁰_i|, floored by the arm's size and the data's torque levels.

    Floors: mass 1 % of the heaviest body; first moment m_s · 0.1 L and inertia m_s (0.1 L)², with m_s
    the body's mass scale and L the arm's reach (sum of joint offsets); armature, viscous and
    Coulomb 1 % of the joint's RMS torque per RMS q̈, per RMS q̇ and as is.
    """
    nb = robot.n_bodies
    mass = prior[:10 * nb].reshape(nb, 10)[:, 0]
    m_s = torch.clamp(mass, min=0.01 * float(mass.max().clamp(min=1e-6)))
    L = max(float(robot.tree_pos.norm(dim=-1).sum()), 1e-3)
    floor = torch.stack([m_s, *(0.1 * L * m_s,) * 3, *((0.1 * L) ** 2 * m_s,) * 6], -1).reshape(-1)
    w = fit.mask.to(fit.tau.dtype)
    rms = lambda x: ((x * x * w).sum(0) / w.sum(0).clamp(min=1)).sqrt().clamp(min=1e-12)  # noqa: E731
    tau = rms(fit.tau)
    floors = [floor, 0.01 * tau / rms(fit.qdd)]
    per = {"viscous": 0.01 * tau / rms(fit.qd), "coulomb": 0.01 * tau, "static": 0.01 * tau}
    floors += [per[c] for c in _friction_columns(friction)]
    return torch.maximum(prior.abs(), torch.cat(floors))


# ---------------------------------------------------------------------------------------------
# The fit
# ---------------------------------------------------------------------------------------------
@dataclass
class BaseParameters:
    """The combinations of π the data determine: ``β = T π`` (module docstring, "Base parameters")."""

    names: list[str]  # "joint1.ixx + 0.0625 joint2.m + …"
    T: torch.Tensor  # (B, P)
    rel_std: torch.Tensor  # (B,) data-only σ / |β of the prior| (its scale where that is 0)
    identifiable: torch.Tensor  # (B,) bool


@dataclass
class Identification:
    """What :func:`identify` found; π vectors in :func:`parameter_names` order."""

    robot: RobotModel  # the identified arm (physical), its actuators' friction and armature included
    friction: tuple[str, ...]  # the friction law
    names: list[str]
    prior: torch.Tensor  # π⁰: the URDF/YAML's
    least_squares: torch.Tensor  # step 1 (may be unphysical)
    identified: torch.Tensor  # step 2: physical
    scale: torch.Tensor  # s
    rel_std: torch.Tensor  # data-only standard deviation of each parameter / its URDF value (its scale where 0)
    identifiable: torch.Tensor  # bool (P,)
    singular_values: torch.Tensor  # of the scaled, weighted regressor, descending
    rmse: dict = field(default_factory=dict)  # {"train"|"held_out": {"identified"|"prior": [N m per joint]}}
    samples: dict = field(default_factory=dict)  # {"train": N, "held_out": N}
    physical_ls: bool = False  # the least-squares solution was physical already
    kernel: torch.Tensor | None = None  # the parallel filter K (acceleration_kernel) the residuals use
    base: BaseParameters | None = None  # the identifiable combinations


def _residual_weights(Y, tau, mask, pi) -> torch.Tensor:
    r = (Y @ pi - tau) * mask
    return ((r * r).sum(0) / mask.sum(0).clamp(min=1)).sqrt().clamp(min=1e-9)  # (n,) RMS per joint, N m


def _lstsq(Y, tau, mask, sigma, prior, scale, prior_std) -> torch.Tensor:
    """argmin Σ (mask r / σ)² + Σ ((π - π⁰)/(p s))² by an augmented least squares in scaled coordinates."""
    w = mask / sigma  # (N, n)
    A = (Y * w[..., None]).reshape(-1, Y.shape[-1]) * scale  # (N n, P)
    b = (tau * w).reshape(-1)
    reg = torch.eye(len(scale), dtype=A.dtype, device=A.device) / prior_std
    x = torch.linalg.lstsq(torch.cat([A, reg]), torch.cat([b, prior / scale / prior_std]).unsqueeze(-1),
                           driver="gelsd").solution[:, 0]
    return x * scale


def _relative_std(A: torch.Tensor, R: torch.Tensor, r: torch.Tensor, n: int,
                  lags: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(relative standard deviation of each scaled parameter from the data alone, singular values of A,
    the data-only covariance of the scaled parameters); ``R`` is A's QR factor (A = Q R).

    A = U Σ Vᵀ, Σ and V from R = U_R Σ Vᵀ (a P × P SVD instead of one of the N n rows); directions
    with Σ_i ≤ 1e-10 Σ_0 carry no information, and a parameter with any weight on them
    (Σ_{i∉D} V_ki² > 1e-8) is unidentifiable (inf). In the informative directions the estimate is
    V_D Σ_D⁻¹ U_Dᵀ r = Σ_k h_k with h_k = V_D Σ_D⁻² V_Dᵀ A_kᵀ r_k the contribution of sample k (its n rows;
    U = A V Σ⁻¹), and its covariance is taken with the residuals' correlation in time (the differentiator
    and the filter correlate neighbours; Newey & West 1987, Bartlett weights over ``lags`` samples):
    ``cov = Σ_l w_l Σ_k h_k h_{k+l}ᵀ``.
    """
    _, S, Vh = torch.linalg.svd(R)
    D = S > 1e-10 * S[0]
    P = A.shape[1]
    Ar = torch.einsum("kjp,kj->kp", A.reshape(-1, n, P), r.reshape(-1, n))  # (N, P): A_kᵀ r_k per sample
    h = Ar @ ((Vh[D].T / S[D] ** 2) @ Vh[D])  # (N, P)
    # Σ_{|l| ≤ L} (1 - |l|/(L+1)) Σ_k h_k h_{k+l}ᵀ = Σ_m g_m g_mᵀ / (L+1), g_m = Σ_{k=m}^{m+L} h_k the moving sums of
    # L + 1 samples (h zero outside [0, N), m from -L): exact, and O(N P²) instead of O(N P² L)
    N, L = h.shape[0], lags
    c = torch.cat([h.new_zeros(1, h.shape[1]), torch.cumsum(h, 0)])  # (N + 1, P): c_k = Σ_{i<k} h_i
    m = torch.arange(-L, N, device=h.device)
    g = c[(m + L + 1).clamp(max=N)] - c[m.clamp(min=0)]  # (N + L, P)
    cov = g.T @ g / (L + 1)
    rel = cov.diagonal().clamp(min=0).sqrt()
    null = (Vh[~D] ** 2).sum(0) > 1e-8
    return torch.where(null, torch.inf, rel), S, cov


def _base_order(names: list[str]) -> list[int]:
    """Column order of the base-parameter pass: bodies from the base, inertias, first moments, mass; then the rest."""
    rank = {p: k for k, p in enumerate(("ixx", "ixy", "ixz", "iyy", "iyz", "izz", "hx", "hy", "hz", "m"))}
    inertial = [k for k, name in enumerate(names) if name.rsplit(".", 1)[1] in rank]  # π's first 10 per body
    inertial.sort(key=lambda k: (k // len(INERTIAL), rank[names[k].rsplit(".", 1)[1]]))
    return inertial + [k for k in range(len(names)) if k not in set(inertial)]


def base_combinations(A: torch.Tensor, names: list[str], tol: float = 1e-7) -> tuple[list[int], torch.Tensor]:
    """(kept columns, K (kept, P)): every column of A (scaled) as a combination of the kept ones, ``A = A_kept K``.

    A may be given by its QR factor R (A = Q R): the same inner products, so the same columns and K.

    A pivoted Gram-Schmidt pass in :func:`_base_order`: a column whose residual after projection on
    the kept ones is below ``tol`` of its norm (or whose norm is below ``tol`` of the largest) is
    dependent. K's row b then gives base parameter b in scaled coordinates, ``x_b + Σ_d K_bd x_d``.
    """
    norms = A.norm(dim=0)
    floor = tol * float(norms.max())
    kept, basis = [], []
    for k in _base_order(names):
        v = A[:, k].clone()
        for q in basis:  # twice, for orthogonality in floating point
            v = v - q * (q @ v)
        for q in basis:
            v = v - q * (q @ v)
        if float(norms[k]) > floor and float(v.norm()) > tol * float(norms[k]):
            kept.append(k)
            basis.append(v / v.norm())
    K = torch.linalg.lstsq(A[:, kept], A, driver="gelsd").solution  # (kept, P)
    K = torch.where(K.abs() < 1e-9, torch.zeros_like(K), K)
    K[range(len(kept)), kept] = 1.0
    return kept, K


def base_name(kept: int, row: torch.Tensor, names: list[str], scale: torch.Tensor) -> str:
    """``joint1.ixx + 0.0625 joint2.m + …``: base parameter ``kept`` in unscaled coefficients."""
    terms = [names[kept]]
    for d in torch.nonzero(row).flatten().tolist():
        if d != kept:
            c = float(row[d] * scale[kept] / scale[d])
            terms.append(f"{'-' if c < 0 else '+'} {abs(c):.4g} {names[d]}")
    return " ".join(terms)


def _physical_start(robot: RobotModel, pi: torch.Tensor, scale: torch.Tensor) -> tuple[RobotModel, torch.Tensor]:
    """The nearest physical model to π: m ≥ 1e-6 s_m, I_c's eigenvalues ≥ 1e-9 of its trace, armature ≥ 0."""
    nb, n = robot.n_bodies, robot.dof
    m, c, Ic = _bodies_from_vector(pi, nb)
    m_floor = 1e-6 * scale[:10 * nb].reshape(nb, 10)[:, 0]
    m = torch.maximum(m, m_floor)
    c = pi[:10 * nb].reshape(nb, 10)[:, 1:4] / m[:, None]
    Ic = _sym(pi[:10 * nb].reshape(nb, 10)[:, 4:]) - _shift(m, c)
    evals, evecs = torch.linalg.eigh(0.5 * (Ic + Ic.mT))
    floor = 1e-9 * evals.abs().sum(-1, keepdim=True).clamp(min=1e-12)
    Ic = evecs @ torch.diag_embed(torch.maximum(evals, floor)) @ evecs.mT
    arm = pi[10 * nb:10 * nb + n].clamp(min=0.0)
    if robot.mimic is None:
        armature = arm
    else:
        armature = torch.zeros_like(robot.armature)
        armature[:n] = arm
    return robot.replace(mass=m, com=c, inertia=Ic, armature=armature), pi[10 * nb + n:]


class _Friction(torch.nn.Module):
    """Non-negative friction coefficients by construction: F = (√F)², F_s = F_c + d²."""

    def __init__(self, columns: tuple[str, ...], values: torch.Tensor, n: int):
        super().__init__()
        self.columns = columns
        v = dict(zip(columns, values.reshape(len(columns), n))) if columns else {}
        tiny = 1e-12
        self.sqrt_viscous = torch.nn.Parameter(v["viscous"].clamp(min=tiny).sqrt()) if "viscous" in v else None
        self.sqrt_coulomb = torch.nn.Parameter(v["coulomb"].clamp(min=tiny).sqrt()) if "coulomb" in v else None
        if "static" in v:
            self.sqrt_excess = torch.nn.Parameter((v["static"] - v["coulomb"].clamp(min=0)).clamp(min=tiny).sqrt())

    def values(self) -> list[torch.Tensor]:
        out = {}
        if self.sqrt_viscous is not None:
            out["viscous"] = self.sqrt_viscous ** 2
        if self.sqrt_coulomb is not None:
            out["coulomb"] = self.sqrt_coulomb ** 2
        if "static" in self.columns:
            out["static"] = out["coulomb"] + self.sqrt_excess ** 2
        return [out[c] for c in self.columns]


def _normal_equations(Y: torch.Tensor, tau: torch.Tensor, w: torch.Tensor,
                      rows: int = 65536) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(G, g, c) with Σ_kj (w_kj (Y_kj π - τ_kj))² = πᵀ G π - 2 gᵀ π + c, summed in blocks of ``rows`` samples."""
    P = Y.shape[-1]
    G, g, c = Y.new_zeros(P, P), Y.new_zeros(P), Y.new_zeros(())
    for a in range(0, Y.shape[0], rows):
        A = (Y[a:a + rows] * w[a:a + rows, :, None]).reshape(-1, P)  # (B n, P)
        b = (tau[a:a + rows] * w[a:a + rows]).reshape(-1)
        G, g, c = G + A.T @ A, g + A.T @ b, c + b @ b
    return G, g, c


def _refine(start: RobotModel, start_friction, columns, Y, tau, mask, sigma, prior, scale, settings: dict,
            learn_armature: bool) -> tuple[RobotModel, torch.Tensor, torch.Tensor]:
    """Step 2: the objective of step 1 over physical parameters (LearnableRobot), Adam then L-BFGS."""
    n = start.dof
    learn = ("mass", "com", "inertia") + (("armature",) if learn_armature else ())
    if learn_armature:  # (√a)² has no gradient at a = 0: start just above it
        start = start.replace(armature=start.armature.clamp(min=1e-12 * float(scale[10 * start.n_bodies:][:n].min())))
    body = LearnableRobot(start, learn=learn)
    for p in body.parameters():  # the Cholesky factor comes column-major; L-BFGS flattens grads with view()
        p.data = p.data.contiguous()
    fric = _Friction(columns, start_friction, n)
    params = [p for p in [*body.parameters(), *fric.parameters()] if p is not None]
    G, g, c = _normal_equations(Y, tau, mask / sigma)
    count = float(mask.sum())

    def pi_of():
        model = body.model()
        arm = model.armature if model.mimic is None else model.armature[:n]
        return torch.cat([_inertial_vector(model.mass, model.com, model.inertia), arm, *fric.values()])

    def objective():  # Σ (w (Y π - τ))² through the normal equations: O(P²) per evaluation, not O(N n P)
        pi = pi_of()
        fit = pi @ (G @ pi) - 2 * (g @ pi) + c
        return (fit + (((pi - prior) / (scale * settings["prior_std"])) ** 2).sum()) / count

    if settings["adam_iterations"]:
        adam = torch.optim.Adam(params, lr=settings["lr"])
        for _ in range(settings["adam_iterations"]):
            adam.zero_grad()
            loss = objective()
            loss.backward()
            adam.step()
    if settings["lbfgs_iterations"]:
        lbfgs = torch.optim.LBFGS(params, lr=1.0, max_iter=settings["lbfgs_iterations"], history_size=50,
                                  tolerance_grad=1e-14, tolerance_change=1e-16, line_search_fn="strong_wolfe")

        def closure():
            lbfgs.zero_grad()
            loss = objective()
            loss.backward()
            return loss

        lbfgs.step(closure)
    with torch.no_grad():
        model = body.model()
        model = dataclasses.replace(model, **{k: getattr(model, k).detach().clone()
                                              for k in ("mass", "com", "inertia", "armature")})
        return model, pi_of().detach(), objective().detach()


def fit_rmse(robot: RobotModel, plant: Plant, parts: list[TorqueSamples], K: torch.Tensor,
             mask: torch.Tensor) -> list[float]:
    """Per-joint RMS (N m) of τ - τ_model (:func:`model_torque`: the model's own YAML friction, the plant's law)."""
    a = robot.actuators
    tau = model_torque(robot, plant.friction, {"viscous": a.viscous, "coulomb": a.coulomb, "static": a.static},
                       plant.friction_eps, plant.stribeck_velocity, parts, K)
    target = torch.cat([correlate(s.tau, K) for s in parts if s.q.shape[0] >= K.shape[0]])
    w = mask.to(tau.dtype)
    r = (tau - target) * w
    return ((r * r).sum(0) / w.sum(0).clamp(min=1)).sqrt().tolist()


def identify(prior: RobotModel, plant: Plant, fit: list[TorqueSamples], held_out: list[TorqueSamples],
             settings: dict, window: int, order: int, truth: RobotModel | None = None,
             progress: Callable[[str], None] | None = None) -> Identification:
    """Identify the arm of ``prior`` (the URDF model) from :func:`torque_samples`' parts.

    ``plant`` gives the friction law (its ε and v_s); ``settings`` is a checked ``identify`` section
    (:class:`IdentifySettings`); ``window`` and ``order`` are the differentiator's (the filter of
    :func:`design`, and the discount of the identifiability estimate, module docstring). ``truth``,
    when the logs are simulated from a known arm (its actuators' friction included), adds its RMSE.
    ``progress`` is told, in a line, each stage that is done (identify.py prints them with the time).
    """
    say = progress or (lambda line: None)
    if prior.mimic is not None:
        raise ValueError(f"robot {prior.name!r} has mimic joints; identification supports robots without them")
    K = acceleration_kernel(window, order).to(prior.dtype)
    friction = plant.friction
    eps, v_s = plant.friction_eps, plant.stribeck_velocity
    data = design(prior, fit, K, friction, eps, v_s)
    if data is None or data.count < 2:
        count = 0 if data is None else data.count
        raise ValueError(f"{count} usable samples to fit (runs longer than {window + len(K)} samples, actuators "
                         "not saturated); log more motion")
    val = design(prior, held_out, K, friction, eps, v_s, with_regressor=False) if held_out else None
    columns = _friction_columns(friction)
    nb, n = prior.n_bodies, prior.dof
    names = parameter_names(prior, friction)
    pi0 = standard_parameters(prior, friction)
    Y, tau, mask = data.Y, data.tau, data.mask.to(data.tau.dtype)
    scale = _scales(prior, pi0, friction, data)
    say(f"regressor of {data.count} samples x {n} joints x {len(names)} parameters built")
    free = torch.ones(len(names), dtype=torch.bool)
    if not settings["armature"]:  # the armature stays the URDF/YAML's: its columns move to the known side
        free[10 * nb:10 * nb + n] = False
    Yf, tau_f = (Y, tau) if bool(free.all()) else (Y[..., free], tau - Y[..., ~free] @ pi0[~free])

    # -- step 1: weighted least squares with the prior; σ_j from a first, unweighted pass
    sigma = torch.ones(n, dtype=tau.dtype)
    pi_ls = pi0.clone()
    for _ in range(2):
        pi_ls[free] = _lstsq(Yf, tau_f, mask, sigma, pi0[free], scale[free], settings["prior_std"])
        sigma = _residual_weights(Y, tau, mask, pi_ls)

    # -- identifiability: the data-only covariance of the scaled parameters (module docstring)
    rel = torch.full((len(names),), torch.inf, dtype=tau.dtype)
    A = (Yf * (mask / sigma)[..., None]).reshape(-1, int(free.sum())) * scale[free]  # (N n, P_free)
    r = ((Y @ pi_ls - tau) * mask / sigma).reshape(-1)  # weighted residual (N n,)
    say("least squares with the URDF prior solved")
    R = torch.linalg.qr(A, mode="r").R  # (P_free, P_free): A's inner products in P² numbers, A = Q R
    rel[free], S, cov = _relative_std(A, R, r, n, lags=window + K.shape[0])
    # relative to the parameter's own URDF value (to its scale where that is 0): a claim of "within x %"
    # is about the value, however small it is against the torques (a tiny friction is not identified)
    reference = torch.where(pi0 != 0, pi0.abs(), scale)
    rel = rel * scale / reference
    identifiable = rel <= settings["tolerance"]

    # -- base parameters: the combinations the data determine (module docstring)
    free_idx = torch.nonzero(free).flatten()
    kept, Kb = base_combinations(R, [names[k] for k in free_idx.tolist()])  # R: the same combinations as A
    T = torch.zeros(len(kept), len(names), dtype=tau.dtype)  # β = T π (unscaled)
    T[:, free_idx] = Kb * scale[free_idx][kept, None] / scale[free_idx]
    beta_std = (Kb @ cov @ Kb.T).diagonal().clamp(min=0).sqrt() * scale[free_idx][kept]

    del A, r
    say(f"identifiability: {int(identifiable.sum())} of {len(names)} parameters, {len(kept)} base parameters")

    # -- step 2: physical refinement
    start, start_friction = _physical_start(prior, pi_ls, scale)
    physical = bool(torch.allclose(standard_parameters(start, ()), pi_ls[:10 * nb + n], rtol=1e-9, atol=0))
    if not settings["armature"]:
        start = start.replace(armature=prior.armature)
    model, pi_id, _ = _refine(start, start_friction, columns, Y, tau, mask, sigma, pi0, scale, settings,
                              settings["armature"])
    coeffs = dict(zip(columns, pi_id[10 * nb + n:].reshape(len(columns), n)))
    a = prior.actuators
    viscous = coeffs.get("viscous", torch.zeros_like(a.viscous))
    coulomb = coeffs.get("coulomb", torch.zeros_like(a.coulomb))
    static = coeffs.get("static", torch.maximum(a.static, coulomb))
    gear = a.gear_ratio
    rotor = model.armature[:n] / gear ** 2
    model = dataclasses.replace(model, actuators=dataclasses.replace(a, viscous=viscous, coulomb=coulomb,
                                                                     static=static, rotor_inertia=rotor))
    beta0 = T @ pi0
    beta_ref = torch.where(beta0.abs() > 1e-12 * scale[free_idx][kept], beta0.abs(), scale[free_idx][kept])
    base = BaseParameters([base_name(k, Kb[b], [names[i] for i in free_idx.tolist()], scale[free_idx])
                           for b, k in enumerate(kept)], T, beta_std / beta_ref,
                          beta_std / beta_ref <= settings["tolerance"])
    say("physical refinement done")
    out = Identification(model, friction, names, pi0, pi_ls, pi_id, scale, rel, identifiable, S,
                         samples={"train": data.count, "held_out": 0 if val is None else val.count},
                         physical_ls=physical, kernel=K, base=base)
    for split, parts, d in (("train", fit, data), ("held_out", held_out, val)):
        if d is not None and d.count:
            out.rmse[split] = {"identified": fit_rmse(model, plant, parts, K, d.mask),
                               "prior": fit_rmse(prior, plant, parts, K, d.mask)}
            if truth is not None:
                out.rmse[split]["true"] = fit_rmse(truth, plant, parts, K, d.mask)
    say("fit RMSE computed")
    return out


# ---------------------------------------------------------------------------------------------
# Writing the identified model: URDF + actuator YAML that load_robot reads back to the same dynamics
# ---------------------------------------------------------------------------------------------
def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of R = Rz(y) Ry(p) Rx(r) (the inverse of robot._rpy_matrix)."""
    p = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if math.hypot(R[0, 0], R[1, 0]) < 1e-12:  # gimbal lock: put the whole rotation in roll
        return math.atan2(-R[1, 2], R[1, 1]), p, 0.0
    return math.atan2(R[2, 1], R[2, 2]), p, math.atan2(R[1, 0], R[0, 0])


def _fmt(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _vec(xs) -> str:
    return " ".join(_fmt(x) for x in xs)


def _prior_names(prior_urdf: Path | None, robot: RobotModel) -> tuple[str, list[str], str]:
    """(root link, child link of each body, tool link) from the prior URDF; generic names without one."""
    generic = ("base_link", [f"{j}_link" for j in robot.joint_names], "tool")
    if prior_urdf is None:
        return generic
    # the robot's own <joint> and <link> elements only: a <transmission> names joints too, without a <child>
    # (the UR5 of example-robot-data); read as the loader reads it (no entities, kinematic elements only)
    root = _read_xml(Path(prior_urdf).read_bytes(), str(prior_urdf))
    joints = [j for j in root.findall("joint") if j.find("child") is not None]
    child = {j.get("name"): j.find("child").get("link") for j in joints}
    parents = set(child.values())
    links = [lk.get("name") for lk in root.findall("link")]
    base = next((lk for lk in links if lk not in parents), generic[0])
    tool = "tool"
    yaml_path = Path(prior_urdf).with_suffix(".yaml")
    if yaml_path.exists():
        spec = yaml.safe_load(yaml_path.read_text()) or {}
        tool = spec.get("tool_link") or tool
    bodies = [child.get(j, f"{j}_link") for j in robot.joint_names]
    if tool in bodies or tool == base:
        tool = f"{tool}_frame"
    return base, bodies, tool


def urdf_text(robot: RobotModel, prior_urdf: Path | None = None, comment: str = "") -> str:
    """A URDF of ``robot``'s tree: one link per body (its identified inertial), the joints' poses, axes and
    limits, and the tool frame as a fixed joint. Fixed links of the prior are already merged into their
    bodies, so the file is the model, not the prior's link structure (visuals and meshes are not kept)."""
    base, bodies, tool = _prior_names(prior_urdf, robot)
    rb = robot.to(torch.float64)
    el = ET.Element("robot", name=robot.urdf_name or robot.name)
    ET.SubElement(el, "link", name=base)
    for i, jname in enumerate(robot.joint_names):
        parent = base if rb.parents[i] < 0 else bodies[rb.parents[i]]
        j = ET.SubElement(el, "joint", name=jname, type=robot.joint_types[i])
        ET.SubElement(j, "parent", link=parent)
        ET.SubElement(j, "child", link=bodies[i])
        R, p = rb.tree_rot[i].numpy(), rb.tree_pos[i].numpy()
        ET.SubElement(j, "origin", xyz=_vec(p), rpy=_vec(_rpy(R)))
        ET.SubElement(j, "axis", xyz=_vec(rb.axis[i].numpy()))
        lo, hi = float(rb.lower[i]), float(rb.upper[i])
        limit = {"effort": _fmt(float(rb.effort_limit[i])), "velocity": _fmt(float(rb.velocity_limit[i]))}
        if robot.joint_types[i] != "continuous":
            limit.update(lower=_fmt(lo) if math.isfinite(lo) else "0", upper=_fmt(hi) if math.isfinite(hi) else "0")
        ET.SubElement(j, "limit", **limit)
        link = ET.SubElement(el, "link", name=bodies[i])
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "origin", xyz=_vec(rb.com[i].numpy()), rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=_fmt(float(rb.mass[i])))
        Ic = rb.inertia[i].numpy()
        ET.SubElement(inertial, "inertia", ixx=_fmt(Ic[0, 0]), ixy=_fmt(Ic[0, 1]), ixz=_fmt(Ic[0, 2]),
                      iyy=_fmt(Ic[1, 1]), iyz=_fmt(Ic[1, 2]), izz=_fmt(Ic[2, 2]))
    if rb.tool_body >= 0:
        j = ET.SubElement(el, "joint", name=f"{tool}_joint", type="fixed")
        ET.SubElement(j, "parent", link=bodies[rb.tool_body])
        ET.SubElement(j, "child", link=tool)
        ET.SubElement(j, "origin", xyz=_vec(rb.tool_pos.numpy()), rpy=_vec(_rpy(rb.tool_rot.numpy())))
        ET.SubElement(el, "link", name=tool)
    ET.indent(el)
    head = '<?xml version="1.0"?>\n' + (f"<!-- {comment} -->\n" if comment else "")
    return head + ET.tostring(el, encoding="unicode") + "\n"


def actuator_text(robot: RobotModel, tool_link: str, comment: str = "") -> str:
    """The actuator YAML (schema of ``fnn_torch/robots/two_link.yaml``) of ``robot``'s actuators."""
    a = robot.actuators.to(torch.float64)
    keys = [f.name for f in dataclasses.fields(Actuators)]
    joints = {j: {k: float(getattr(a, k)[i]) for k in keys} for i, j in enumerate(robot.joint_names)}
    spec = {"description": comment, "tool_link": tool_link, "joints": joints} if comment else \
        {"tool_link": tool_link, "joints": joints}
    return yaml.safe_dump(spec, sort_keys=False)


def write_identified(robot: RobotModel, out_dir: Path, prior_urdf: Path | None = None, stem: str | None = None,
                     comment: str = "") -> Path:
    """``<out_dir>/<stem>.urdf`` + ``<stem>.yaml`` (what ``load_robot`` reads); returns the URDF's path.

    Refuses to replace existing files (a ValueError naming them).
    """
    stem = stem or robot.name
    out_dir = Path(out_dir)
    urdf, act = out_dir / f"{stem}.urdf", out_dir / f"{stem}.yaml"
    for p in (urdf, act):
        if p.exists():
            raise ValueError(f"{p} already exists; identification never overwrites a model")
    _, _, tool = _prior_names(prior_urdf, robot)
    urdf.write_text(urdf_text(robot, prior_urdf, comment))
    act.write_text(actuator_text(robot, tool, comment))
    return urdf
