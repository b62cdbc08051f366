"""FN-GS: the fuzzy-neural gain-scheduling error compensator (eq. 18-30, Table 1, Fig. 4-5).

One fuzzy neural network per joint, four layers (Fig. 4):

* A — inputs: position error ``e_p = q_d - q`` and velocity error ``e_v = q̇_d - q̇``, divided by
  the scales ``s_p`` (rad) and ``s_v`` (rad/s) before the membership functions.
* B — three membership functions per input, negative big / small / positive big
  (``NB, S, PB``), Gaussian by default, ``A(x) = exp(-½ ((x - c)/σ)²)`` with learnable centres
  ``c`` and widths ``σ = w² + σ_min`` (kept positive by construction).
* C — nine rules ``R_i: IF e_p is A_i1 AND e_v is A_i2``; product firing
  ``μ_i = A_i1(e_p) A_i2(e_v)`` (eq. 18), normalised ``μ̄_i = μ_i / Σ_k μ_k`` (eq. 19).
* D — consequents ``f_i = k_iI ∫e_p dt + k_ip e_p + k_iv e_v`` (eq. 22, 24, 27; the paper's
  factor 2 on k_ip in eq. 27 is absorbed into the learnable gain), gains ``k = w²`` so they are
  never negative (eq. 29), terms masked per rule by Table 1: both errors small → PID, exactly one
  big → PD, both big → P. Output ``u_FN = Σ_i μ̄_i f_i`` (eq. 26).

The equivalent scheduled gains of eq. 30, ``K_p(t) = Σ μ̄_i k_ip``, ``K_i(t) = Σ μ̄_i k_iI``,
``K_v(t) = Σ μ̄_i k_iv``, are reported in ``info`` with the nine normalised strengths. The integral
term comes in two forms (``integral``):

* ``"positional"`` (eq. 22 as printed): ``u_FN = K_p e_p + K_i(t) ∫e_p + K_v e_v``; the state is ∫e_p.
* ``"incremental"``: ``u_FN = K_p e_p + z + K_v e_v`` with ``z = ∫ K_i(t) e_p dt``; the state is z.
  The two agree while the gains are constant. In the positional form a scheduled K_i multiplies the
  whole stored integral, so ``∂u/∂e_v`` holds ``∫e_p · ∂K_i/∂e_v``: a hidden derivative gain that a
  large integral (a step's start-up, a friction hold) makes larger than every rule's k_v. The
  incremental form keeps the scheduling's effect on the integral to one control period's worth,
  ``T_c e_p ∂K_i/∂e_v`` (the classical bumpless gain-scheduled integrator).

Each rule's derivative gain can be bounded, ``k_iv = k_v,max tanh(w² / k_v,max)`` (``kv_max``; ≈ w²
below the bound, eq. 29), so K_v stays inside the sampled loop's stability region for any weights
(:func:`fnn_torch.control.controllers.derivative_flip_limit`). The integral has anti-windup (clamp at
``integral_limit`` rad s, for z at ``integral_limit · max_i k_iI``, and, with ``output_limit``,
conditional integration).

Rule index ``i = 3 i1 + i2`` with ``i1`` the e_p set and ``i2`` the e_v set, each ordered
(NB, S, PB).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .controllers import _check_bound, bounded, bounded_inverse, integrate_error

__all__ = ["FNGS", "MEMBERSHIP_FUNCTIONS", "TABLE1_RULES", "INTEGRAL_FORMS", "rule_masks"]

SETS = ("NB", "S", "PB")


def gaussian(x, c, width):
    """log A(x) of exp(-½ ((x - c)/σ)²)."""
    return -0.5 * ((x - c) / width) ** 2


def generalized_bell(x, c, width, slope: float = 2.0):
    """log A(x) of 1 / (1 + |(x - c)/a|^(2b)), a = width, b = slope."""
    return -torch.log1p((((x - c) / width) ** 2) ** slope)


def triangular(x, c, width):
    """log A(x) of max(0, 1 - |x - c| / width) + 1e-6 (half-base = width; the floor keeps Σμ > 0 far out)."""
    return torch.log(torch.clamp(1.0 - (x - c).abs() / width, min=0.0) + 1e-6)


# Families return log-memberships: the normalised strengths are then a softmax, which never
# underflows (a product of two Gaussians is below the smallest double once the errors are a few
# dozen widths out, and 0/0 would follow).
MEMBERSHIP_FUNCTIONS = {"gaussian": gaussian, "bell": generalized_bell, "triangular": triangular}

# Table 1: rows e_p ∈ (NB, S, PB), columns e_v ∈ (NB, S, PB) -> which terms a rule has
TABLE1_RULES = (
    ("P", "PD", "P"),
    ("PD", "PID", "PD"),
    ("P", "PD", "P"),
)


INTEGRAL_FORMS = ("positional", "incremental")


def rule_masks(table=TABLE1_RULES) -> torch.Tensor:
    """(3, 9) float masks of the P, I and D terms per rule (rows: P, I, D)."""
    rules = [table[i1][i2] for i1 in range(3) for i2 in range(3)]
    return torch.tensor([[float(term in r) for r in rules] for term in "PID"], dtype=torch.float64)


class FNGS(nn.Module):
    """Per-joint fuzzy-neural gain scheduler; controller interface of SPEC §5 (state = integral).

    Parameters
    ----------
    dof: number of joints (one network each).
    error_scale, rate_scale: s_p (rad) and s_v (rad/s), per joint or scalar; the membership
        functions see e_p / s_p and e_v / s_v, so centres ±1 mean "big" at one scale.
    kp, ki, kv: initial gains k = w², scalar, per joint (n,) or per rule (n, 9).
    membership: "gaussian" (paper), "bell" or "triangular".
    use_table1: apply the Table 1 masks (False gives every rule a full PID).
    dt: control period (s), for the integral (required: the run's ``Timing.control_dt``).
    integral: "positional" (eq. 22, the default) or "incremental" (see the module docstring).
    kv_max: bound on every rule's k_v (units of u per rad/s), None for none (k = w², eq. 29).
    min_width: floor of the membership widths σ (scaled units): bounds how steeply a gain can change
        with the errors, hence the derivative gain the scheduling itself adds.
    """

    def __init__(self, dof: int, *, error_scale=0.01, rate_scale=0.1, kp=1.0, ki=0.0, kv=0.0, centers=(-1.0, 0.0, 1.0),
                 width: float = 0.5, membership: str = "gaussian", use_table1: bool = True, dt: float,
                 integral_limit: float = math.inf, output_limit: float | None = None, min_width: float = 1e-3,
                 integral: str = "positional", kv_max: float | None = None):
        super().__init__()
        if integral not in INTEGRAL_FORMS:
            raise ValueError(f'unknown integral form "{integral}"; choose one of {", ".join(INTEGRAL_FORMS)}')
        if not (isinstance(dof, int) and dof >= 1):
            raise ValueError(f"dof must be a positive integer, got {dof!r}")
        if membership not in MEMBERSHIP_FUNCTIONS:
            families = ", ".join(MEMBERSHIP_FUNCTIONS)
            raise ValueError(f'unknown membership function "{membership}"; choose one of {families}')
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"control period dt must be a positive number of seconds, got {dt!r}")
        if not min_width > 0:
            raise ValueError(f"min_width must be > 0, got {min_width}")
        if not width > min_width:
            raise ValueError(f"membership width must be > min_width = {min_width}, got {width}")
        if output_limit is not None and not output_limit > 0:
            raise ValueError(f"output_limit must be > 0 or None, got {output_limit}")
        if not integral_limit > 0:
            raise ValueError(f"integral_limit must be > 0, got {integral_limit}")
        self.dof, self.dt, self.membership, self.use_table1 = dof, float(dt), membership, bool(use_table1)
        self.integral_limit, self.output_limit, self.min_width = float(integral_limit), output_limit, float(min_width)
        self.integral, self.kv_max = integral, _check_bound(kv_max, "kv_max")
        c = torch.as_tensor(centers, dtype=torch.float64)
        if c.shape != (3,):
            raise ValueError(f"centers must be three values (NB, S, PB), got shape {tuple(c.shape)}")
        self.centers = nn.Parameter(c.expand(dof, 2, 3).clone())  # (n, input, set)
        self.width_weight = nn.Parameter(torch.full((dof, 2, 3), math.sqrt(width - min_width), dtype=torch.float64))
        gains = [self._gain(g, dof, name) for g, name in ((kp, "kp"), (ki, "ki"), (kv, "kv"))]
        if self.kv_max is not None:  # the weight whose bounded gain kv_max tanh(w²/kv_max) is the initial k_v
            gains[2] = bounded_inverse(gains[2], self.kv_max, "kv")
        self.gain_weight = nn.Parameter(torch.stack([g.sqrt() for g in gains], 1))  # (n, 3, 9): w, k = w²
        self.register_buffer("scales", torch.stack([self._positive(error_scale, dof, "error_scale"),
                                                    self._positive(rate_scale, dof, "rate_scale")], -1))  # (n, 2)
        self.register_buffer("masks", rule_masks() if use_table1 else torch.ones(3, 9, dtype=torch.float64))

    @staticmethod
    def _positive(value, dof, name) -> torch.Tensor:
        v = torch.as_tensor(value, dtype=torch.float64)
        v = v.expand(dof).clone() if v.dim() == 0 else v
        if v.shape != (dof,) or not bool(torch.all(v > 0)):
            raise ValueError(f"{name} must be > 0, a number or {dof} values, got {v.tolist()}")
        return v

    @staticmethod
    def _gain(value, dof, name) -> torch.Tensor:
        g = torch.as_tensor(value, dtype=torch.float64)
        if g.dim() == 0:
            g = g.expand(dof, 9)
        elif g.shape == (dof,):
            g = g[:, None].expand(dof, 9)
        elif g.shape != (dof, 9):
            raise ValueError(f"{name} must be a number, {dof} values or a ({dof}, 9) array of per-rule gains, "
                             f"got shape {tuple(g.shape)}")
        if not bool(torch.all(g >= 0)):
            raise ValueError(f"{name} must be >= 0, got {g.tolist()}")
        return g.clone()

    def model_args(self) -> dict:
        return {"dof": self.dof, "membership": self.membership, "use_table1": self.use_table1, "dt": self.dt,
                "integral_limit": self.integral_limit, "output_limit": self.output_limit, "min_width": self.min_width,
                "integral": self.integral, "kv_max": self.kv_max}

    # -- the network ---------------------------------------------------------------------------
    @property
    def widths(self) -> torch.Tensor:
        """σ = w² + σ_min (n, 2, 3), positive for any weights."""
        return self.width_weight * self.width_weight + self.min_width

    @property
    def rule_gains(self) -> torch.Tensor:
        """k = w² masked by Table 1, (n, 3, 9): rows k_p, k_I, k_v of every rule (eq. 29); with ``kv_max`` the
        k_v row is ``kv_max tanh(w² / kv_max)``."""
        k = self.gain_weight * self.gain_weight
        if self.kv_max is not None:
            k = torch.cat([k[:, :2], bounded(k[:, 2:], self.kv_max)], 1)
        return k * self.masks

    def log_memberships(self, e_p: torch.Tensor, e_v: torch.Tensor) -> torch.Tensor:
        """Layer B in log form: log A(x) for both inputs and the three sets, (..., n, 2, 3)."""
        dtype = e_p.dtype
        x = torch.stack([e_p, e_v], -1) / self.scales.to(dtype)  # (..., n, 2), scaled errors
        return MEMBERSHIP_FUNCTIONS[self.membership](x.unsqueeze(-1), self.centers.to(dtype), self.widths.to(dtype))

    def memberships(self, e_p: torch.Tensor, e_v: torch.Tensor) -> torch.Tensor:
        """Layer B: A(x) for both inputs and the three sets, (..., n, 2, 3)."""
        return self.log_memberships(e_p, e_v).exp()

    def strengths(self, e_p: torch.Tensor, e_v: torch.Tensor) -> torch.Tensor:
        """Layer C: normalised rule strengths μ̄ (..., n, 9), eq. 18-19.

        μ_i = A_i1(e_p) A_i2(e_v) (i = 3 i1 + i2) and μ̄_i = μ_i / Σ_k μ_k, evaluated as the product of
        each input's softmax of log A — the same numbers, without underflow for large errors.
        """
        logA = self.log_memberships(e_p, e_v)
        # The rules are the product grid of the two inputs' sets, so the normalisation factorises:
        # μ̄_(i1,i2) = Ā_i1(e_p) Ā_i2(e_v) with Ā = A / Σ_sets A per input (a softmax of log A each,
        # shifted by its own max: no underflow, and three-element sums instead of nine).
        A = torch.exp(logA - logA.detach().amax(-1, keepdim=True))
        A_p, A_v = (A / A.sum(-1, keepdim=True)).unbind(-2)  # (..., n, 3) each
        return (A_p.unsqueeze(-1) * A_v.unsqueeze(-2)).flatten(-2)

    def scheduled_gains(self, e_p: torch.Tensor,
                        e_v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(K_p, K_i, K_v, μ̄): eq. 30's equivalent gains, each (..., n), and the strengths (..., n, 9)."""
        mu_bar = self.strengths(e_p, e_v)
        K = (mu_bar.unsqueeze(-2) * self.rule_gains.to(e_p.dtype)).sum(-1)  # (..., n, 3)
        return K[..., 0], K[..., 1], K[..., 2], mu_bar

    # -- controller interface ---------------------------------------------------------------------
    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu") -> dict[str, torch.Tensor]:
        return {"integral": torch.zeros(*batch_shape, self.dof, dtype=dtype, device=device)}

    def compensate(self, state, e_p: torch.Tensor, e_v: torch.Tensor):
        """Layer D: u_FN (..., n), the new state and info, from the errors directly."""
        integral = state["integral"]
        Kp, Ki, Kv, mu_bar = self.scheduled_gains(e_p, e_v)
        if self.integral == "positional":
            u = torch.addcmul(torch.addcmul(Kp * e_p, Ki, integral), Kv, e_v)  # = Σ μ̄_i f_i, eq. 26
        else:  # z = ∫ K_i e_p dt already carries the integral gain
            u = torch.addcmul(Kp * e_p + integral, Kv, e_v)
        high = low = None
        if self.output_limit is not None:
            high, low = u >= self.output_limit, u <= -self.output_limit
            u = torch.clamp(u, -self.output_limit, self.output_limit)
        if self.integral == "positional":
            integral = integrate_error(integral, e_p, self.dt, self.integral_limit, high, low)
        else:
            integral = integrate_error(integral, Ki * e_p, self.dt, math.inf, high, low)
            if math.isfinite(self.integral_limit):  # |z| ≤ integral_limit · max_i k_iI: the positional clamp's reach
                bound = self.integral_limit * self.rule_gains[:, 1].amax(-1).to(integral.dtype)  # (n,)
                integral = torch.maximum(torch.minimum(integral, bound), -bound)
        return u, {"integral": integral}, {"Kp": Kp, "Ki": Ki, "Kv": Kv, "strengths": mu_bar.flatten(-2)}

    def forward(self, state, ref, meas):
        (q_d, qd_d, _), (q, qd) = ref, meas
        return self.compensate(state, q_d - q, qd_d - qd)
