"""Fuzzy gain scheduling of PID controllers (Zhao, Tomizuka & Isaka, IEEE Trans. SMC 23(5):1392-1398, 1993).

A rule-based baseline, independent per joint, whose free parameters are tuned by back-propagation
like :class:`~fnn_torch.control.controllers.TunablePID`. The PID law, in parallel form,

    u = u_ff + K_p e + K_i ∫e + K_d ė,

has its gains scheduled at every control instant from the error and its rate:

* ranges ``K_p ∈ [K_p,min, K_p,max]``, ``K_d ∈ [K_d,min, K_d,max]`` and the normalised gains
  ``K_p' = (K_p - K_p,min) / (K_p,max - K_p,min)``, ``K_d'`` likewise, both in [0, 1];
* the integral time tied to the derivative time, ``T_i = α T_d``, which with ``T_d = K_d/K_p``
  and ``K_i = K_p/T_i`` gives ``K_i = K_p² / (α K_d)``;
* 49 rules ``R_ij: if e is A_i and ė is B_j then K_p' is C_ij, K_d' is D_ij, α = α_ij``, with
  seven triangular sets NB NM NS ZO PS PM PB on each normalised input ``e/e_M`` and ``ė/ė_M``
  (clipped to [-1, 1]; centres -1, -2/3, ..., 1, each set's base two centres wide, so NB and PB
  saturate outside the range), ``C, D ∈ {Small, Big}`` and ``α ∈ {2, 3, 4, 5}`` from the tables
  :data:`KP_RULES`, :data:`KD_RULES`, :data:`ALPHA_RULES`;
* ``α = Σ μ_ij α_ij / Σ μ_ij`` and, for K_p' and K_d', one of two defuzzifications
  (:data:`DEFUZZIFICATIONS`):

  - ``"singleton"`` (default, the simplification): Small = 0, Big = 1, weighted average
    ``K_p' = Σ μ_ij C_ij / Σ μ_ij``; on a rule centre K_p' is exactly 0 or 1, in between it
    interpolates bilinearly;
  - ``"paper"``: logarithmic output sets ``μ_Small(x) = -¼ ln x``, ``μ_Big(x) = -¼ ln(1 - x)``;
    each rule contributes the x at which its output set has the rule's strength,
    ``x_ij = e^(-4 μ_ij)`` (Small) or ``1 - e^(-4 μ_ij)`` (Big), weighted by μ_ij. On a rule
    centre K_p' is then ``1 - e^-4 ≈ 0.982`` (Big) or ``e^-4 ≈ 0.018`` (Small).

Departures from the paper, for a differentiable manipulator baseline:

* the rate input is the continuous-time velocity error ``ė = q̇_d - q̇`` (rad/s) scaled by ``ė_M``,
  not the first difference ``Δe(k) = e(k) - e(k-1)``; the two agree up to the factor dt
  (``Δe ≈ ė dt``, so ``Δe_M = ė_M dt``), and ė needs no stored previous error;
* the firing strength is the product ``μ_ij = A_i(e) B_j(ė)`` where the paper's reasoning takes
  the minimum: the product has a gradient from both inputs everywhere, and with these
  triangular sets Σ μ_ij = 1 (each input's memberships are renormalised only against rounding);
* the integral in one of two forms (``integral``), as the FN-GS's (:mod:`fnn_torch.control.fuzzy`):
  ``"positional"`` (the paper's law above: the state is ∫e and the scheduled K_i multiplies all of it) or
  ``"incremental"`` (``u = u_ff + K_p e + z + K_d ė`` with ``z = ∫ K_i(t) e dt``, the bumpless
  gain-scheduled integrator; the state is z). The two agree while the gains are constant. In the
  positional form a K_i that the rules move by a factor of ten (``K_p²/(α K_d)``: 52 /s at a large
  error, 4.8 /s at rest with the default ranges) moves ``K_i ∫e`` by as much, a hidden proportional and
  derivative gain of ``∫e ∂K_i/∂e`` that a step's start-up makes larger than the PID gains themselves:
  the default ranges then lose a 0.5 rad step and the full-BPTT gradient of a training batch is 1e45 (the
  incremental form: 0.02). z is clamped at ``integral_limit · K_i,min`` (the positional clamp's reach at
  the weakest integral gain the rules can give, ``K_p,min² / (max α · K_d,max)``), per joint;
* ``K_p,min``, ``K_p,max - K_p,min``, ``K_d,min``, ``K_d,max - K_d,min``, ``e_M`` and ``ė_M`` are
  learnable, each ``w²`` (never negative; ``K_d,min``, ``e_M`` and ``ė_M`` get a floor of
  :data:`MIN_POSITIVE` so that ``K_i`` and ``e/e_M`` stay finite), per joint.

What was checked against what: the three rule tables agree entry by entry with two independent
public implementations that cite the paper (the C header ``FGS.h`` of a "ControlSystems" library,
same layout, Small/Big and α = 2..5; a Java ``FuzzyPIDController`` for an FTC robot, α stored as
0..3), and with the tables in this module's specification. The paper itself (a
scanned copy) was found, but only its first page could be read, so neither the tables, nor the
min firing, nor the logarithmic output sets are checked against its own figures; ``"paper"``
follows ``FGS.h``, which defuzzifies with ``e^(-4μ)`` / ``1 - e^(-4μ)`` and the product firing.

Rule index: ``(i, j)`` with i the e set and j the ė set, each ordered NB, NM, NS, ZO, PS, PM, PB.
Units: e in rad, ė in rad/s; K_p, K_i, K_d in units of u per rad, per rad s, per rad/s
(servo plant: u in rad; torque plant: u in N m).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..model import dynamics
from ..model.robot import RobotModel
from .controllers import PID, _check_bound, _check_dt, _pid_law, bounded, bounded_inverse
from .fuzzy import INTEGRAL_FORMS

__all__ = ["FuzzyGainPID", "build_fgs_pid", "KP_RULES", "KD_RULES", "ALPHA_RULES", "DEFUZZIFICATIONS", "SETS"]

SETS = ("NB", "NM", "NS", "ZO", "PS", "PM", "PB")

# Rows: e = NB..PB; columns: ė (the paper's Δe) = NB..PB. S = Small, B = Big.
KP_RULES = (
    "BBBBBBB",
    "SBBBBBS",
    "SSBBBSS",
    "SSSBSSS",
    "SSBBBSS",
    "SBBBBBS",
    "BBBBBBB",
)
KD_RULES = (
    "SSSSSSS",
    "BBSSSBB",
    "BBBSBBB",
    "BBBBBBB",
    "BBBSBBB",
    "BBSSSBB",
    "SSSSSSS",
)
ALPHA_RULES = (
    (2, 2, 2, 2, 2, 2, 2),
    (3, 3, 2, 2, 2, 3, 3),
    (4, 3, 3, 2, 3, 3, 4),
    (5, 4, 3, 3, 3, 4, 5),
    (4, 3, 3, 2, 3, 3, 4),
    (3, 3, 2, 2, 2, 3, 3),
    (2, 2, 2, 2, 2, 2, 2),
)

MIN_POSITIVE = 1e-9  # floor of K_d,min, e_M and ė_M (their own units): K_i = K_p²/(α K_d) and e/e_M stay finite


def _singleton(mu, big):
    """K' = Σ μ_ij [rule is Big] (Small = 0, Big = 1)."""
    return (mu * big).sum((-2, -1))


def _paper(mu, big):
    """K' = Σ μ_ij x_ij, x_ij solving μ_ij = -¼ ln(1 - x) (Big) or μ_ij = -¼ ln x (Small)."""
    x = big + (1.0 - 2.0 * big) * torch.exp(-4.0 * mu)  # Big: 1 - e^(-4μ); Small: e^(-4μ)
    return (mu * x).sum((-2, -1))


DEFUZZIFICATIONS = {"singleton": _singleton, "paper": _paper}


def _table(rows) -> torch.Tensor:
    """(7, 7) float64: 1 where the rule says Big, 0 where Small."""
    return torch.tensor([[float(c == "B") for c in row] for row in rows], dtype=torch.float64)


def _per_joint(value, dof: int, name: str) -> torch.Tensor:
    v = torch.as_tensor(value, dtype=torch.float64)
    v = v.expand(dof).clone() if v.dim() == 0 else v.clone()
    if v.shape != (dof,) or not bool(torch.all(torch.isfinite(v))):
        raise ValueError(f"{name} must be a finite number or {dof} finite values (one per joint), got {v.tolist()}")
    return v


def _range(value, dof: int, name: str, floor: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(low, high), each (n,), from a pair (low, high) of numbers or of per-joint sequences."""
    if not isinstance(value, (list, tuple, torch.Tensor)) or len(value) != 2:
        raise ValueError(f"{name} must be a pair (min, max), got {value!r}")
    low, high = (_per_joint(v, dof, f"{name} {side}") for v, side in zip(value, ("min", "max")))
    if not bool(torch.all(low > floor if floor > 0 else low >= 0)):
        raise ValueError(f"{name} min must be {f'> {floor}' if floor > 0 else '>= 0'}, got {low.tolist()}")
    if not bool(torch.all(high >= low)):
        raise ValueError(f"{name} max must be >= its min, got min {low.tolist()}, max {high.tolist()}")
    return low, high


class FuzzyGainPID(nn.Module):
    """Zhao-Tomizuka-Isaka fuzzy gain-scheduled PID per joint; the controller interface of TunablePID.

    Parameters
    ----------
    kp, kd: initial ranges ``(min, max)`` of K_p and K_d, each a number or one value per joint (kd None: (0.1, 0.2) s,
        or a quarter to a half of ``kd_max``).
    error_scale, rate_scale: initial e_M (rad) and ė_M (rad/s), a number or one per joint: the errors
        at which e and ė are "big" (NB/PB); beyond them the memberships saturate.
    dof: number of joints. dt: control period (s), for the integral.
    feedforward: ``"position"`` adds u_ff = q_d (servo plant), ``"none"`` gives u_ff = 0.
    integral_limit: anti-windup clamp of ∫e (rad s); output_limit: clamp of u (with conditional
        integration while saturated), None for none.
    defuzzification: ``"singleton"`` or ``"paper"`` (see the module docstring).
    integral: ``"positional"`` (the paper's ``K_i ∫e``) or ``"incremental"`` (``z = ∫ K_i e dt``, clamped at
        ``integral_limit`` times :attr:`integral_gain_floor`; see the module docstring).

    State: ``{"integral": ∫e}`` (..., n), z in the incremental form. ``info``: the scheduled ``Kp``, ``Ki``, ``Kd``
    and ``alpha``, each (..., n).
    """

    def __init__(self, kp=(1.0, 2.0), kd=None, *, error_scale=0.1, rate_scale=1.0, dof: int, dt: float,
                 feedforward: str = "none", integral_limit: float = math.inf, output_limit: float | None = None,
                 defuzzification: str = "singleton", kd_max: float | None = None, integral: str = "positional"):
        super().__init__()
        if not (isinstance(dof, int) and not isinstance(dof, bool) and dof >= 1):
            raise ValueError(f"dof must be a positive integer, got {dof!r}")
        if feedforward not in PID.FEEDFORWARD:
            raise ValueError(f'unknown feedforward "{feedforward}"; choose one of {", ".join(PID.FEEDFORWARD)}')
        if defuzzification not in DEFUZZIFICATIONS:
            raise ValueError(f'unknown defuzzification "{defuzzification}"; '
                             f'choose one of {", ".join(DEFUZZIFICATIONS)}')
        if integral not in INTEGRAL_FORMS:
            raise ValueError(f'unknown integral "{integral}"; choose one of {", ".join(INTEGRAL_FORMS)}')
        if not integral_limit > 0:
            raise ValueError(f"integral_limit must be > 0, got {integral_limit}")
        if output_limit is not None and not output_limit > 0:
            raise ValueError(f"output_limit must be > 0 or None, got {output_limit}")
        self.dof, self.dt, self.feedforward, self.defuzzification = dof, _check_dt(dt), feedforward, defuzzification
        self.integral = integral
        self.integral_limit, self.output_limit = float(integral_limit), output_limit
        self.kd_max = _check_bound(kd_max, "kd_max")
        if kd is None:  # (0.1, 0.2) s, inside the cap (a checkpoint's weights replace it on loading)
            kd = (0.1, 0.2) if self.kd_max is None else (0.25 * self.kd_max, 0.5 * self.kd_max)
        kp_min, kp_max = _range(kp, dof, "kp", 0.0)
        kd_min, kd_max = _range(kd, dof, "kd", MIN_POSITIVE)
        if self.kd_max is not None:  # the unbounded range whose bounded image is the given one
            kd_min, kd_max = (bounded_inverse(k, self.kd_max, "kd") for k in (kd_min, kd_max))
        scales = []
        for value, name in ((error_scale, "error_scale"), (rate_scale, "rate_scale")):
            s = _per_joint(value, dof, name)
            if not bool(torch.all(s > MIN_POSITIVE)):
                raise ValueError(f"{name} must be > {MIN_POSITIVE}, got {s.tolist()}")
            scales.append(s)
        # rows √K_p,min, √(K_p,max - K_p,min), √(K_d,min - floor), √(K_d,max - K_d,min)
        gains = torch.stack([kp_min, kp_max - kp_min, kd_min - MIN_POSITIVE, kd_max - kd_min])  # (4, n)
        self.gain_weight = nn.Parameter(gains.sqrt())
        self.scale_weight = nn.Parameter((torch.stack(scales) - MIN_POSITIVE).sqrt())  # (2, n): √(e_M - floor), ...
        self.register_buffer("kp_big", _table(KP_RULES), persistent=False)
        self.register_buffer("kd_big", _table(KD_RULES), persistent=False)
        self.register_buffer("alpha_rules", torch.tensor(ALPHA_RULES, dtype=torch.float64), persistent=False)
        self.register_buffer("centers", torch.linspace(-3.0, 3.0, 7, dtype=torch.float64), persistent=False)

    def model_args(self) -> dict:
        return {"dof": self.dof, "dt": self.dt, "feedforward": self.feedforward, "integral_limit": self.integral_limit,
                "output_limit": self.output_limit, "defuzzification": self.defuzzification, "kd_max": self.kd_max,
                "integral": self.integral}

    # -- parameters --------------------------------------------------------------------------------
    @property
    def ranges(self) -> torch.Tensor:
        """(4, n): rows K_p,min, K_p,max, K_d,min, K_d,max (K_p,max ≥ K_p,min and K_d,max ≥ K_d,min by construction;
        with ``kd_max`` both K_d rows pass through the monotonic bound ``kd_max tanh(k / kd_max)``)."""
        w2 = self.gain_weight * self.gain_weight
        kp_min, kd_min = w2[0], w2[2] + MIN_POSITIVE
        kd = torch.stack([kd_min, kd_min + w2[3]])
        if self.kd_max is not None:
            kd = bounded(kd, self.kd_max)
        return torch.cat([torch.stack([kp_min, kp_min + w2[1]]), kd])

    @property
    def integral_gain_floor(self) -> torch.Tensor:
        """(n,): the smallest K_i the rules can give, ``K_p,min² / (max α · K_d,max)`` (units of u per rad s)."""
        kp_min, _, _, kd_max = self.ranges
        return kp_min * kp_min / (self.alpha_rules.max() * kd_max)

    @property
    def scales(self) -> torch.Tensor:
        """(2, n): rows e_M (rad) and ė_M (rad/s)."""
        return self.scale_weight * self.scale_weight + MIN_POSITIVE

    # -- the scheduler -----------------------------------------------------------------------------
    def memberships(self, e: torch.Tensor, ed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A_i(e), B_j(ė), each (..., n, 7): triangles on 3 clip(x/x_M, ±1) centred at -3..3, base 2."""
        dtype = e.dtype
        scales = self.scales.to(dtype)
        x = torch.stack([e / scales[0], ed / scales[1]], -1).clamp(-1.0, 1.0)  # (..., n, 2) normalised inputs
        A = torch.clamp(1.0 - (3.0 * x.unsqueeze(-1) - self.centers.to(dtype)).abs(), min=0.0)  # (..., n, 2, 7)
        A = A / A.sum(-1, keepdim=True)  # = 1 already inside [-1, 1]; guards the rounding at the ends
        return A[..., 0, :], A[..., 1, :]

    def strengths(self, e: torch.Tensor, ed: torch.Tensor) -> torch.Tensor:
        """μ_ij = A_i(e) B_j(ė) (..., n, 7, 7), Σ_ij μ_ij = 1 (product firing, normalised)."""
        A, B = self.memberships(e, ed)
        return A.unsqueeze(-1) * B.unsqueeze(-2)

    def scheduled_gains(self, e: torch.Tensor, ed: torch.Tensor):
        """(K_p, K_i, K_d, α), each (..., n), for errors e (rad) and ė (rad/s) of shape (..., n)."""
        dtype = e.dtype
        mu = self.strengths(e, ed)
        defuzzify = DEFUZZIFICATIONS[self.defuzzification]
        kp_n = defuzzify(mu, self.kp_big.to(dtype))  # K_p'
        kd_n = defuzzify(mu, self.kd_big.to(dtype))  # K_d'
        alpha = (mu * self.alpha_rules.to(dtype)).sum((-2, -1))  # α = Σ μ_ij α_ij
        kp_min, kp_max, kd_min, kd_max = self.ranges.to(dtype)
        kp = kp_min + (kp_max - kp_min) * kp_n  # K_p = K_p,min + (K_p,max - K_p,min) K_p'
        kd = kd_min + (kd_max - kd_min) * kd_n
        ki = kp * kp / (alpha * kd)  # K_i = K_p² / (α K_d), from T_i = α T_d
        return kp, ki, kd, alpha

    # -- controller interface ----------------------------------------------------------------------
    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu") -> dict[str, torch.Tensor]:
        return {"integral": torch.zeros(*batch_shape, self.dof, dtype=dtype, device=device)}

    def forward(self, state, ref, meas):
        return self._law(state, ref, meas, self.feedforward)

    def compensate(self, state, e, ed):
        """Feedback part only: K_p e + K_i ∫e + K_d ė with the scheduled gains (no feed-forward)."""
        zero = torch.zeros_like(e)
        return self._law(state, (e, ed, zero), (zero, zero), "none")

    def _law(self, state, ref, meas, feedforward: str):
        (q_d, qd_d, _), (q, qd) = ref, meas
        kp, ki, kd, alpha = self.scheduled_gains(q_d - q, qd_d - qd)
        incremental, bound = self.integral == "incremental", None
        if incremental and math.isfinite(self.integral_limit):  # |z| ≤ integral_limit · K_i,min: the positional
            bound = self.integral_limit * self.integral_gain_floor.to(q.dtype)  # clamp's reach at the weakest K_i
        u, state, info = _pid_law(self, kp, ki, kd, state, ref, meas, feedforward, incremental, bound)
        return u, state, dict(info, alpha=alpha)


def build_fgs_pid(section: dict, nominal: RobotModel, mode: str, dt: float,
                  feedback_only: bool = False, kd_max: float | None = None,
                  start_fraction: float | None = None) -> FuzzyGainPID:
    """The fuzzy gain-scheduled PID of a ``controller`` config section (conf/controller/fgs_pid.yaml).

    As :func:`fnn_torch.control.registry.build_pid`: torque-mode gain ranges are per unit inertia and
    multiplied by the nominal M̂_ii(0) (K_i = K_p²/(α K_d) then scales with it too), unless the
    output is itself multiplied by M̂(q) (``feedback_only``); servo mode adds the position
    feed-forward u_ff = q_d unless ``feedback_only``. ``kd_max`` caps K_d; with ``start_fraction`` an
    initial K_d range above the cap starts at (½, 1) × ``start_fraction`` × the cap.
    """
    g = section["gains"][mode]
    scale = torch.ones(nominal.dof, dtype=torch.float64)
    if mode == "torque" and not feedback_only:
        scale = dynamics.mass_matrix(nominal, torch.zeros(nominal.dof, dtype=nominal.dtype)).diagonal().detach()
    kp, kd = ((float(g[f"{k}_min"]) * scale.to(torch.float64), float(g[f"{k}_max"]) * scale.to(torch.float64))
              for k in ("kp", "kd"))
    if kd_max is not None and start_fraction is not None:  # a range above a derived cap starts just under it
        kd = (kd[0].clamp(max=0.5 * start_fraction * kd_max), kd[1].clamp(max=start_fraction * kd_max))
    return FuzzyGainPID(kp, kd, error_scale=section["error_scale"], rate_scale=section["rate_scale"], dof=nominal.dof,
                        dt=dt, feedforward="position" if mode == "servo" and not feedback_only else "none",
                        integral_limit=section["integral_limit"], defuzzification=section["defuzzification"],
                        kd_max=kd_max, integral=section["integral"])
