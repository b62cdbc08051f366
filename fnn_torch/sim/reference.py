"""Reference trajectories ``(q_d, q̇_d, q̈_d)`` for the controllers (SPEC §2, §8).

Every generator is a pure function ``f(t, batch=1, dof=1, **params) -> Reference`` of a time
grid ``t`` of shape ``(T,)``; its first and second derivatives are written out analytically (no
finite differences), so the servo inverse of eq. 10, ``u = r + (k_v/k_p) ṙ + (J/k_p) r̈``, and
the inverse-dynamics targets of eq. 6 see exact ``ṙ`` and ``r̈``.

Conventions
-----------
* Time-first tensors, as torchdiffeq: ``q``, ``qd``, ``qdd`` have shape ``(T, B, n)``; ``t`` is
  ``(T,)``. ``ref.at(k)`` gives the three ``(B, n)`` slices at time index ``k``.
* Units: t in s, q in rad, q̇ in rad/s, q̈ in rad/s², ω in rad/s, bandwidths in Hz.
* Per-joint parameters are a float (the same for every joint) or a sequence of length ``dof``.
* dtype and device follow ``t``. Random draws (``random_smooth``) are made in float64 on the CPU
  from a ``torch.Generator`` seeded with ``seed`` and then cast, so a seed names one reference on
  every device and in every dtype.
* Deterministic generators give the same trajectory to every batch element.

Paper scenarios (SPEC §8): case 1 is ``sine(t, dof=2)`` (1° amplitude, 1 rad/s); case 2 is
``sine(t, dof=2, phase=(0.0, math.pi / 2))``; case 3 is ``step(t, dof=2, amplitude=0.5)``.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import numbers
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import torch

__all__ = [
    "Reference",
    "time_grid",
    "sine",
    "step",
    "multisine",
    "chirp",
    "min_jerk",
    "random_smooth",
    "scenario_mix",
    "MIX_FAMILIES",
    "REFERENCES",
    "make_reference",
    "reference_parameters",
    "concat_batch",
]


# ---------------------------------------------------------------------------------------------
# The trajectory container
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Reference:
    """A batch of desired joint trajectories sampled on a time grid.

    Fields: ``t`` (T,) s; ``q`` (T, B, n) rad; ``qd`` (T, B, n) rad/s; ``qdd`` (T, B, n) rad/s².
    """

    t: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor

    def __post_init__(self) -> None:
        for name in ("t", "q", "qd", "qdd"):
            value = getattr(self, name)
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"Reference.{name} must be a torch.Tensor, got {type(value).__name__}")
            if not value.is_floating_point():
                raise ValueError(f"Reference.{name} must be a floating-point tensor, got dtype {value.dtype}")
        if self.t.dim() != 1 or self.t.shape[0] == 0:
            raise ValueError(f"Reference.t has shape {tuple(self.t.shape)}; expected (T,) with T >= 1")
        T = self.t.shape[0]
        if self.q.dim() != 3 or self.q.shape[0] != T:
            raise ValueError(f"Reference.q has shape {tuple(self.q.shape)}; expected (T, B, n) with T = len(t) = {T}")
        for name in ("qd", "qdd"):
            shape = tuple(getattr(self, name).shape)
            if shape != tuple(self.q.shape):
                raise ValueError(f"Reference.{name} has shape {shape}; expected {tuple(self.q.shape)} (the shape of q)")
        for name in ("q", "qd", "qdd"):
            value = getattr(self, name)
            if value.dtype != self.t.dtype or value.device != self.t.device:
                raise ValueError(
                    f"Reference.{name} is {value.dtype} on {value.device} but t is {self.t.dtype} on {self.t.device}; "
                    "all fields must share dtype and device"
                )

    @cached_property
    def horizon(self) -> float:
        """Time from the first to the last sample, s."""
        return float(self.t[-1] - self.t[0])

    @cached_property
    def dt(self) -> float:
        """The uniform spacing of ``t``, s; ValueError if ``t`` has one sample or is not uniform."""
        T = self.t.shape[0]
        if T < 2:
            raise ValueError(f"Reference.dt needs at least 2 time samples, t has {T}")
        t = self.t.detach().to(dtype=torch.float64)
        dt = float(t[-1] - t[0]) / (T - 1)
        # Allow the rounding of k·dt in t's own dtype (float32 grids are uniform only to ~eps·|t|).
        tol = 1e-9 * abs(dt) + 8 * torch.finfo(self.t.dtype).eps * float(t.abs().max())
        spread = float((t.diff() - dt).abs().max())
        if dt <= 0 or spread > tol:
            raise ValueError(
                f"Reference.t is not uniformly spaced: mean step {dt:g} s, steps deviate by up to {spread:g} s")
        return dt

    @property
    def batch_size(self) -> int:
        return self.q.shape[1]

    @property
    def dof(self) -> int:
        return self.q.shape[2]

    def at(self, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(q_d, q̇_d, q̈_d)`` at time index ``k`` (negative counts from the end), each (B, n)."""
        T = self.t.shape[0]
        k = operator.index(k)
        if not -T <= k < T:
            raise IndexError(f"time index {k} out of range for a reference with {T} samples")
        return self.q[k], self.qd[k], self.qdd[k]

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> "Reference":
        """A copy with every tensor moved to ``dtype`` / ``device``."""
        fields = dataclasses.fields(self)
        return Reference(**{f.name: getattr(self, f.name).to(dtype=dtype, device=device) for f in fields})


def time_grid(horizon: float, dt: float, dtype: torch.dtype = torch.float64,
              device: torch.device | str = "cpu") -> torch.Tensor:
    """``round(horizon/dt) + 1`` uniform samples ``k·dt`` from 0 to ``horizon`` (both s), shape (T,).

    ValueError if ``horizon`` or ``dt`` is not a positive finite number, if ``horizon/dt`` is not
    an integer (to 1e-6 of a step), or if ``dtype`` is not a floating-point dtype.
    """
    for name, value in (("horizon", horizon), ("dt", dt)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be a positive finite number of seconds, got {value!r}")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")
    steps = horizon / dt
    n = round(steps)
    if abs(steps - n) > 1e-6 or n < 1:
        raise ValueError(f"horizon {horizon!r} s is not a whole number of steps dt = {dt!r} s (horizon/dt = {steps!r})")
    # Built in float64 and cast, so float32 grids carry one rounding, not an accumulated one.
    return (torch.arange(n + 1, dtype=torch.float64) * dt).to(dtype=dtype, device=device)


# ---------------------------------------------------------------------------------------------
# Input validation (public boundary only)
# ---------------------------------------------------------------------------------------------
def _check_t(t: torch.Tensor) -> None:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"t must be a torch.Tensor of shape (T,), got {type(t).__name__}")
    if t.dim() != 1 or t.shape[0] == 0:
        raise ValueError(f"t must have shape (T,) with T >= 1, got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise ValueError(f"t must be a floating-point tensor, got dtype {t.dtype}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError("t must be finite, got NaN or inf")
    if t.shape[0] > 1 and not bool((t.diff() > 0).all()):
        raise ValueError("t must be strictly increasing")


def _check_count(name: str, value, minimum: int = 1) -> int:
    try:
        if isinstance(value, bool):
            raise TypeError
        n = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}") from None
    if n < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {n}")
    return n


def _as_tensor(name: str, value, like: torch.Tensor) -> torch.Tensor:
    if isinstance(value, bool) or isinstance(value, str):
        raise ValueError(f"{name} must be a number or a sequence of numbers, got {value!r}")
    try:
        x = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name} must be a number or a sequence of numbers, got {value!r}") from None
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def _per_joint(name: str, value, dof: int, like: torch.Tensor) -> torch.Tensor:
    """A float or a length-``dof`` sequence → tensor (dof,) in ``like``'s dtype/device."""
    x = _as_tensor(name, value, like)
    if x.dim() == 0:
        return x.expand(dof)
    if x.dim() != 1 or x.shape[0] != dof:
        shape = f"length {x.shape[0]}" if x.dim() == 1 else f"shape {tuple(x.shape)}"
        raise ValueError(f"{name} has {shape}; expected a float or a sequence of length dof = {dof}")
    return x


def _components(name: str, value, dof: int, like: torch.Tensor) -> torch.Tensor:
    """Multisine components: a float, (K,) for every joint, or (dof, K) → tensor (dof, K)."""
    x = _as_tensor(name, value, like)
    if x.dim() == 0:
        x = x.reshape(1)
    if x.dim() not in (1, 2) or x.shape[-1] == 0 or (x.dim() == 2 and x.shape[0] != dof):
        raise ValueError(
            f"{name} has shape {tuple(x.shape)}; expected (K,) for every joint or (dof, K) = ({dof}, K) with K >= 1")
    return x.expand(dof, x.shape[-1])


def _require(name: str, x: torch.Tensor, ok: torch.Tensor, what: str) -> None:
    if not bool(ok.all()):
        raise ValueError(f"{name} must be {what}, got {x.tolist()}")


def _reference(t: torch.Tensor, batch: int, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> Reference:
    """Joint trajectories (T, n) → a Reference with every batch element the same."""
    T, n = q.shape
    return Reference(t, *(x.unsqueeze(1).expand(T, batch, n).contiguous() for x in (q, qd, qdd)))  # (T, B, n)


def _quintic(s: torch.Tensor, duration: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Minimum-jerk blend p(s) = 10s³ − 15s⁴ + 6s⁵ of s ∈ [0, 1] and its time derivatives (s = (t − t0)/D)."""
    p = s**3 * (10 - 15 * s + 6 * s**2)
    dp = 30 * s**2 * (1 - s) ** 2 / duration  # 1/s
    ddp = 60 * s * (1 - s) * (1 - 2 * s) / duration**2  # 1/s²
    return p, dp, ddp


# ---------------------------------------------------------------------------------------------
# Generators
# ---------------------------------------------------------------------------------------------
def sine(
    t: torch.Tensor,
    batch: int = 1,
    dof: int = 1,
    amplitude: float | Sequence[float] = math.radians(1.0),
    omega: float | Sequence[float] = 1.0,
    phase: float | Sequence[float] = 0.0,
    offset: float | Sequence[float] = 0.0,
) -> Reference:
    """Sinusoid ``q = offset + A sin(ω t + φ)``, ``q̇ = A ω cos(ω t + φ)``, ``q̈ = −A ω² sin(ω t + φ)``.

    Args (each per joint: a float or a sequence of length ``dof``):
        amplitude: A, rad (default 1° = 0.017453 rad, paper case 1).
        omega: ω, rad/s (default 1 rad/s, paper case 1).
        phase: φ, rad (paper case 2: ``(0.0, math.pi / 2)``, link 2 leads by 90°).
        offset: rad.
    """
    _check_t(t)
    batch, dof = _check_count("batch", batch), _check_count("dof", dof)
    A, w = _per_joint("amplitude", amplitude, dof, t), _per_joint("omega", omega, dof, t)
    phi, c = _per_joint("phase", phase, dof, t), _per_joint("offset", offset, dof, t)
    arg = w * t[:, None] + phi  # (T, n)
    sin, cos = torch.sin(arg), torch.cos(arg)
    return _reference(t, batch, c + A * sin, A * w * cos, -A * w**2 * sin)


def step(
    t: torch.Tensor,
    batch: int = 1,
    dof: int = 1,
    amplitude: float | Sequence[float] = 0.5,
    start: float | Sequence[float] = 0.0,
    initial: float | Sequence[float] = 0.0,
    smoothing: float | Sequence[float] = 0.0,
) -> Reference:
    """Step from ``initial`` to ``initial + amplitude`` at ``start`` (paper case 3: 0.5 rad).

    With ``smoothing = 0`` the ideal step: ``q = initial + amplitude·[t >= start]``, ``q̇ = q̈ = 0``
    everywhere (the derivative's impulse is dropped). With ``smoothing = D > 0`` a minimum-jerk
    quintic blend from ``start`` to ``start + D`` (see :func:`min_jerk`), so q̇ and q̈ are finite,
    continuous and zero at both ends of the blend.

    Args (each per joint: a float or a sequence of length ``dof``):
        amplitude: size of the step, rad.
        start: time the step begins, s.
        initial: value before the step, rad.
        smoothing: blend duration D >= 0, s.
    """
    _check_t(t)
    batch, dof = _check_count("batch", batch), _check_count("dof", dof)
    A, t0 = _per_joint("amplitude", amplitude, dof, t), _per_joint("start", start, dof, t)
    q0, D = _per_joint("initial", initial, dof, t), _per_joint("smoothing", smoothing, dof, t)
    _require("smoothing", D, D >= 0, ">= 0 s")
    smooth = D > 0
    D_safe = torch.where(smooth, D, torch.ones_like(D))  # keeps 1/D finite for the ideal joints
    s = ((t[:, None] - t0) / D_safe).clamp(0, 1)  # (T, n)
    p, dp, ddp = _quintic(s, D_safe)
    ideal = (t[:, None] >= t0).to(t.dtype)
    zero = torch.zeros_like(p)
    p, dp, ddp = torch.where(smooth, p, ideal), torch.where(smooth, dp, zero), torch.where(smooth, ddp, zero)
    return _reference(t, batch, q0 + A * p, A * dp, A * ddp)


def multisine(
    t: torch.Tensor,
    batch: int = 1,
    dof: int = 1,
    amplitudes=(0.1, 0.05, 0.025),
    omegas=(1.0, 3.0, 7.0),
    phases=None,
) -> Reference:
    """Sum of sines ``q = Σ_k A_k sin(ω_k t + φ_k)`` with exact derivatives.

    Args (each a float, a sequence of K components used for every joint, or a (dof, K) array):
        amplitudes: A_k, rad (default 0.1, 0.05, 0.025 rad).
        omegas: ω_k, rad/s (default 1, 3, 7 rad/s).
        phases: φ_k, rad (default 0).
    """
    _check_t(t)
    batch, dof = _check_count("batch", batch), _check_count("dof", dof)
    A, w = _components("amplitudes", amplitudes, dof, t), _components("omegas", omegas, dof, t)
    phi = torch.zeros_like(A) if phases is None else _components("phases", phases, dof, t)
    if not A.shape[1] == w.shape[1] == phi.shape[1]:
        counts = f"{A.shape[1]}, {w.shape[1]} and {phi.shape[1]}"
        raise ValueError(f"amplitudes, omegas and phases must have the same number of components K, got {counts}")
    q = qd = qdd = 0
    for k in range(A.shape[1]):  # a loop over K keeps memory at (T, n) per component
        arg = w[:, k] * t[:, None] + phi[:, k]  # (T, n)
        sin, cos = torch.sin(arg), torch.cos(arg)
        q, qd, qdd = q + A[:, k] * sin, qd + A[:, k] * w[:, k] * cos, qdd - A[:, k] * w[:, k] ** 2 * sin
    return _reference(t, batch, q, qd, qdd)


def chirp(
    t: torch.Tensor,
    batch: int = 1,
    dof: int = 1,
    amplitude: float | Sequence[float] = 0.1,
    omega0: float | Sequence[float] = 0.5,
    omega1: float | Sequence[float] = 10.0,
    duration: float | Sequence[float] | None = None,
) -> Reference:
    """Linear chirp ``q = A sin θ``, ``θ = ω0 t + (ω1 − ω0) t² / (2D)``.

    The instantaneous frequency ``θ̇ = ω0 + (ω1 − ω0) t / D`` sweeps from ω0 at t = 0 to ω1 at
    t = D (and keeps rising past D); ``q̇ = A θ̇ cos θ``, ``q̈ = A (θ̈ cos θ − θ̇² sin θ)``.

    Args (each per joint: a float or a sequence of length ``dof``):
        amplitude: A, rad.
        omega0: start frequency ω0, rad/s.
        omega1: frequency ω1 reached at t = D, rad/s.
        duration: sweep time D > 0, s (default ``t[-1]``).
    """
    _check_t(t)
    batch, dof = _check_count("batch", batch), _check_count("dof", dof)
    A, w0, w1 = (_per_joint(name, v, dof, t)
                 for name, v in (("amplitude", amplitude), ("omega0", omega0), ("omega1", omega1)))
    D = _per_joint("duration", float(t[-1]) if duration is None else duration, dof, t)
    _require("duration", D, D > 0, "> 0 s" + (" (the default is t[-1])" if duration is None else ""))
    rate = (w1 - w0) / D  # θ̈, rad/s²
    tt = t[:, None]  # (T, 1)
    theta, dtheta = w0 * tt + 0.5 * rate * tt**2, w0 + rate * tt  # (T, n)
    sin, cos = torch.sin(theta), torch.cos(theta)
    return _reference(t, batch, A * sin, A * dtheta * cos, A * (rate * cos - dtheta**2 * sin))


def min_jerk(
    t: torch.Tensor,
    batch: int = 1,
    dof: int = 1,
    start: float | Sequence[float] = 0.0,
    goal: float | Sequence[float] = 0.5,
    t0: float | Sequence[float] = 0.0,
    duration: float | Sequence[float] = 1.0,
) -> Reference:
    """Point-to-point minimum-jerk move ``q = start + (goal − start)(10s³ − 15s⁴ + 6s⁵)``, ``s = (t − t0)/D``.

    Holds ``start`` before ``t0`` and ``goal`` after ``t0 + D``; q̇ and q̈ are zero at both ends and
    continuous everywhere (the jerk jumps at the ends). Peak speed ``1.875 |goal − start| / D``.

    Args (each per joint: a float or a sequence of length ``dof``):
        start: initial position, rad.
        goal: final position, rad.
        t0: time the move begins, s.
        duration: move time D > 0, s.
    """
    _check_t(t)
    batch, dof = _check_count("batch", batch), _check_count("dof", dof)
    q0, q1 = _per_joint("start", start, dof, t), _per_joint("goal", goal, dof, t)
    ts, D = _per_joint("t0", t0, dof, t), _per_joint("duration", duration, dof, t)
    _require("duration", D, D > 0, "> 0 s")
    p, dp, ddp = _quintic(((t[:, None] - ts) / D).clamp(0, 1), D)  # (T, n)
    delta = q1 - q0
    return _reference(t, batch, q0 + delta * p, delta * dp, delta * ddp)


def random_smooth(
    t: torch.Tensor,
    batch: int = 1,
    dof: int = 1,
    amplitude: float | Sequence[float] = 0.5,
    bandwidth: float | Sequence[float] = 1.0,
    n_components: int = 8,
    seed: int = 0,
) -> Reference:
    """Random band-limited reference for training: ``q = a Σ_k sin(2π f_k t + φ_k)``.

    For every batch element and joint, K = ``n_components`` frequencies ``f_k`` uniform in
    (0, bandwidth] Hz and phases ``φ_k`` uniform in [0, 2π). The scale ``a`` makes the peak of
    |q| over the samples of ``t`` equal ``amplitude`` (so it depends on the span of ``t``; the
    derivatives are exact for the scaled signal). Reproducible from ``seed``: the draws are made
    in float64 on the CPU by a ``torch.Generator`` and cast to ``t``'s dtype and device.

    Args:
        amplitude: peak |q| per joint, rad, >= 0 (float or sequence of length ``dof``).
        bandwidth: highest frequency per joint, Hz, > 0 (float or sequence of length ``dof``).
        n_components: K, number of sines per joint, >= 1.
        seed: integer seed of the generator.
    """
    _check_t(t)
    batch, dof = _check_count("batch", batch), _check_count("dof", dof)
    K = _check_count("n_components", n_components)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    amp, bw = _per_joint("amplitude", amplitude, dof, t), _per_joint("bandwidth", bandwidth, dof, t)
    _require("amplitude", amp, amp >= 0, ">= 0 rad")
    _require("bandwidth", bw, bw > 0, "> 0 Hz")
    gen = torch.Generator(device="cpu").manual_seed(seed)
    u = torch.rand(batch, dof, K, generator=gen, dtype=torch.float64)
    phi = 2 * math.pi * torch.rand(batch, dof, K, generator=gen, dtype=torch.float64)
    w = 2 * math.pi * bw[:, None] * (1 - u).to(dtype=t.dtype, device=t.device)  # (B, n, K), rad/s; 1 − u ∈ (0, 1]
    phi = phi.to(dtype=t.dtype, device=t.device)
    tt = t[:, None, None]  # (T, 1, 1)
    q = qd = qdd = 0
    for k in range(K):  # a loop over K keeps memory at (T, B, n) per component
        arg = w[..., k] * tt + phi[..., k]  # (T, B, n)
        sin, cos = torch.sin(arg), torch.cos(arg)
        q, qd, qdd = q + sin, qd + w[..., k] * cos, qdd - w[..., k] ** 2 * sin
    # The floor only guards against a near-zero peak on a very short span of t.
    scale = amp / q.abs().amax(dim=0).clamp_min(1e-3 * K)  # (B, n)
    return Reference(t, scale * q, scale * qd, scale * qdd)


MIX_FAMILIES = ("sine", "step", "random_smooth")


def _uniform(gen: torch.Generator, shape, low: float, high: float) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=gen, dtype=torch.float64)


def _pair(name: str, value) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"{name} must be a [low, high] pair, got {value!r}")
    low, high = (float(x) for x in value)
    if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
        raise ValueError(f"{name} must be [low, high] with 0 <= low <= high < inf, got {value!r}")
    return low, high


def scenario_mix(
    t: torch.Tensor,
    batch: int = 1,
    dof: int = 1,
    families: Sequence[str] = MIX_FAMILIES,
    sine_amplitude: Sequence[float] = (math.radians(1.0), math.radians(30.0)),
    sine_frequency: Sequence[float] = (0.1, 1.0),
    step_amplitude: Sequence[float] = (0.02, 0.5),
    step_start: Sequence[float] = (0.05, 0.3),
    step_smoothing: Sequence[float] = (0.05, 0.5),
    raw_step_fraction: float = 0.5,
    smooth_amplitude: float = 0.3,
    smooth_bandwidth: float = 1.0,
    n_components: int = 4,
    seed: int = 0,
) -> Reference:
    """Training references drawn from the families the evaluation scenarios use (SPEC §9).

    Batch element ``b`` belongs to family ``families[b % len(families)]``, so every family fills
    an equal share of the batch. Per element and joint, independently:

    * ``sine``: ``A sin(2π f t + φ)`` with A log-uniform in ``sine_amplitude`` (rad), f uniform in
      ``sine_frequency`` (Hz), φ uniform in [0, 2π) (the scenarios: 1° at 1 rad/s, 30° at 1 Hz);
    * ``step``: a step of size uniform in ``step_amplitude`` (rad), random sign, starting at a time
      uniform in ``step_start`` (s); a fraction ``raw_step_fraction`` are ideal steps (q̇ = q̈ = 0,
      as case 3), the others minimum-jerk blends of a duration uniform in ``step_smoothing`` (s);
    * ``random_smooth``: :func:`random_smooth` with ``smooth_amplitude``, ``smooth_bandwidth`` and
      ``n_components``.

    The draws are continuous, so no drawn reference equals an evaluation reference. Reproducible from
    ``seed`` (float64 on the CPU, then cast, as :func:`random_smooth`).
    """
    _check_t(t)
    batch, dof = _check_count("batch", batch), _check_count("dof", dof)
    families = [families] if isinstance(families, str) else list(families)
    unknown = [f for f in families if f not in MIX_FAMILIES]
    if not families or unknown:
        raise ValueError(f"families must be a non-empty list of {', '.join(MIX_FAMILIES)}, got {families!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    amp, freq = _pair("sine_amplitude", sine_amplitude), _pair("sine_frequency", sine_frequency)
    size, start, blend = (_pair(n, v) for n, v in (("step_amplitude", step_amplitude), ("step_start", step_start),
                                                     ("step_smoothing", step_smoothing)))
    if amp[0] <= 0 or freq[0] <= 0 or blend[0] <= 0:
        raise ValueError("sine_amplitude, sine_frequency and step_smoothing must have low > 0, got "
                         f"{list(amp)}, {list(freq)}, {list(blend)}")
    if not 0 <= raw_step_fraction <= 1:
        raise ValueError(f"raw_step_fraction must be in [0, 1], got {raw_step_fraction!r}")
    gen = torch.Generator(device="cpu").manual_seed(seed)
    T = t.shape[0]
    q, qd, qdd = (torch.zeros(T, batch, dof, dtype=t.dtype, device=t.device) for _ in range(3))
    tt = t[:, None, None].double().cpu()  # (T, 1, 1), the draws and formulas in float64 on the CPU
    for f, family in enumerate(families):
        idx = list(range(f, batch, len(families)))
        if not idx:
            continue
        shape = (len(idx), dof)
        if family == "sine":
            A = torch.exp(_uniform(gen, shape, math.log(amp[0]), math.log(amp[1])))
            w = 2 * math.pi * _uniform(gen, shape, *freq)
            phi = _uniform(gen, shape, 0.0, 2 * math.pi)
            arg = w * tt + phi
            parts = (A * torch.sin(arg), A * w * torch.cos(arg), -A * w**2 * torch.sin(arg))
        elif family == "step":
            sign = torch.where(torch.rand(shape, generator=gen, dtype=torch.float64) < 0.5, -1.0, 1.0)
            A = sign * _uniform(gen, shape, *size)
            t0 = _uniform(gen, shape, *start)
            raw = torch.rand(shape, generator=gen, dtype=torch.float64) < raw_step_fraction
            D = _uniform(gen, shape, *blend)
            p, dp, ddp = _quintic(((tt - t0) / D).clamp(0, 1), D)
            ideal = (tt >= t0).to(torch.float64)
            parts = (A * torch.where(raw, ideal, p), A * torch.where(raw, 0.0, dp), A * torch.where(raw, 0.0, ddp))
        else:
            sub_seed = int(torch.randint(0, 2**62, (1,), generator=gen))
            r = random_smooth(t.double().cpu(), batch=len(idx), dof=dof, amplitude=smooth_amplitude,
                              bandwidth=smooth_bandwidth, n_components=n_components, seed=sub_seed)
            parts = (r.q, r.qd, r.qdd)
        for out, part in zip((q, qd, qdd), parts):
            out[:, idx] = part.to(dtype=t.dtype, device=t.device)
    return Reference(t, q, qd, qdd)


# ---------------------------------------------------------------------------------------------
# Registry
# ---------------------------------------------------------------------------------------------
REFERENCES = {
    "sine": sine,
    "step": step,
    "multisine": multisine,
    "chirp": chirp,
    "min_jerk": min_jerk,
    "random_smooth": random_smooth,
    "scenario_mix": scenario_mix,
}


def _parameters(generator) -> list[str]:
    return [p for p in inspect.signature(generator).parameters if p not in ("t", "batch", "dof")]


def reference_parameters(kind: str) -> list[str]:
    """The config parameters of generator ``kind`` (``seed`` among them for the random ones)."""
    return _parameters(REFERENCES[kind])


def make_reference(kind: str, t: torch.Tensor, batch: int = 1, dof: int = 1, **params) -> Reference:
    """The generator ``REFERENCES[kind]`` called on ``t`` (how configs choose a reference by name)."""
    if kind not in REFERENCES:
        raise ValueError(f'unknown reference "{kind}"; choose one of {", ".join(REFERENCES)}')
    generator = REFERENCES[kind]
    allowed = _parameters(generator)
    unknown = [name for name in params if name not in allowed]
    if unknown:
        raise ValueError(f'unknown parameter "{unknown[0]}" for reference "{kind}"; allowed: {", ".join(allowed)}')
    return generator(t, batch, dof, **params)


def concat_batch(refs: Sequence[Reference]) -> Reference:
    """Stack references on the same time grid along the batch dimension: (T, B1 + B2 + …, n)."""
    refs = list(refs)
    if not refs:
        raise ValueError("concat_batch needs at least one Reference, got an empty list")
    for i, r in enumerate(refs):
        if not isinstance(r, Reference):
            raise ValueError(f"refs[{i}] must be a Reference, got {type(r).__name__}")
    first = refs[0]
    for i, r in enumerate(refs[1:], start=1):
        if r.dof != first.dof:
            raise ValueError(f"refs[{i}] has dof {r.dof}; refs[0] has {first.dof}")
        if r.t.dtype != first.t.dtype or r.t.device != first.t.device:
            raise ValueError(
                f"refs[{i}] is {r.t.dtype} on {r.t.device}; refs[0] is {first.t.dtype} on {first.t.device}")
        if r.t.shape != first.t.shape or not torch.equal(r.t, first.t):
            raise ValueError(f"refs[{i}] has a different time grid t (shape {tuple(r.t.shape)}) "
                             f"from refs[0] (shape {tuple(first.t.shape)})")
    return Reference(first.t, *(torch.cat([getattr(r, name) for r in refs], dim=1) for name in ("q", "qd", "qdd")))
