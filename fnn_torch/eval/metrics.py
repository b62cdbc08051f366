"""Closed-loop performance metrics, per batch element and joint, from time-first signals.

All functions take tensors of shape (T, ..., n) sampled at times ``t`` (T,) and return (..., n).
Integrals use the rectangle rule on the control grid (the signals are zero-order held).

Step metrics (overshoot, rise time, settling time, steady-state error) are computed from the
step's own initial and final values — the response at the step instant and the reference's
final value — not from y_init = 0 / y_final = y[-1] as python-control's ``step_info`` assumes.

Reversal metrics (``reversal_error``) restrict the tracking error to fixed time windows ±w around
the reference's velocity reversals, where Coulomb/Stribeck friction holds the joint (the paper's
"stationary friction error near the peaks"). The phase lag (``phase_lag``) is the time shift τ
that best aligns the response with the reference, y(t) ≈ r(t − τ), positive when y lags.
"""

from __future__ import annotations

import math

import torch

__all__ = ["tracking_metrics", "step_metrics", "effort_metrics", "coupling_index", "reversal_error", "phase_lag",
           "nyquist_energy", "METRIC_UNITS", "summarize", "NYQUIST_BAND"]

METRIC_UNITS = {
    "rmse": "rad", "max_abs_error": "rad", "iae": "rad s", "ise": "rad² s", "itae": "rad s²",
    "overshoot": "%", "rise_time": "s", "settling_time": "s", "steady_state_error": "rad",
    "effort": "u² s", "peak_u": "u", "saturation_fraction": "-", "coupling_index": "-",
    "reversal_rmse": "rad", "reversal_max_error": "rad", "lag": "s", "nyquist_energy": "-",
}
NYQUIST_BAND = 0.75  # nyquist_energy: the band above this fraction of the Nyquist frequency


def _dt(t: torch.Tensor) -> float:
    return float(t[1] - t[0]) if t.shape[0] > 1 else 0.0


def tracking_metrics(t: torch.Tensor, error: torch.Tensor) -> dict[str, torch.Tensor]:
    """RMSE, max |e|, IAE = ∫|e|, ISE = ∫e², ITAE = ∫ t |e| for error (T, ..., n)."""
    dt = _dt(t)
    ae = error.abs()
    tt = (t - t[0]).reshape(-1, *([1] * (error.dim() - 1))).to(error.dtype)
    return {
        "rmse": error.pow(2).mean(0).sqrt(),
        "max_abs_error": ae.amax(0),
        "iae": ae.sum(0) * dt,
        "ise": error.pow(2).sum(0) * dt,
        "itae": (tt * ae).sum(0) * dt,
    }


def effort_metrics(t: torch.Tensor, u: torch.Tensor, tau: torch.Tensor | None = None,
                   limit: torch.Tensor | float | None = None) -> dict[str, torch.Tensor]:
    """Control effort ∫u² dt, peak |u|, and the fraction of time |τ| sits at ``limit``."""
    out = {"effort": u.pow(2).sum(0) * _dt(t), "peak_u": u.abs().amax(0)}
    if tau is not None and limit is not None:
        lim = torch.as_tensor(limit, dtype=tau.dtype, device=tau.device)
        out["saturation_fraction"] = (tau.abs() >= lim * (1 - 1e-6)).to(tau.dtype).mean(0)
    return out


def nyquist_energy(u: torch.Tensor, band: float = NYQUIST_BAND) -> torch.Tensor:
    """The fraction of the variance of ``u`` (T, ..., n) at frequencies above ``band`` × Nyquist, (..., n).

    Sampled-loop chatter (a closed-loop eigenvalue near or below -1: the command flips sign every
    control period) puts its energy at the Nyquist frequency; a smooth or stepped command has almost
    none there (a step's spectrum falls as 1/f²). 0 for a constant u.
    """
    x = u - u.mean(0, keepdim=True)
    power = torch.fft.rfft(x, dim=0).abs().pow(2)  # (F, ..., n), one-sided
    T, F = u.shape[0], power.shape[0]
    twice = torch.full((F,), 2.0, dtype=u.dtype, device=u.device)  # a one-sided bin holds its mirror's power too,
    twice[0] = 1.0                                                  # except DC and (even T) the Nyquist bin itself
    if T % 2 == 0:
        twice[-1] = 1.0
    power = power * twice.reshape(-1, *([1] * (u.dim() - 1)))
    freq = torch.arange(F, device=u.device) / max(T, 1)  # cycles per sample, Nyquist 0.5
    high = (freq >= 0.5 * band).reshape(-1, *([1] * (u.dim() - 1)))
    total = power[1:].sum(0)
    return torch.where(total > 0, (power * high).sum(0) / total.clamp_min(torch.finfo(u.dtype).tiny),
                       torch.zeros_like(total))


def step_metrics(t: torch.Tensor, y: torch.Tensor, reference: torch.Tensor, settle_band: float = 0.02,
                 rise: tuple[float, float] = (0.1, 0.9)) -> dict[str, torch.Tensor]:
    """Overshoot (%), rise time 10-90 % (s), settling time to ±2 % (s), steady-state error (rad).

    The step instant is where ``reference`` (T, ..., n) first leaves its initial value; the
    step's initial value is the response y at that instant and its final value the reference's
    last value. Times are measured from the step instant. Elements whose reference never steps
    get NaN.
    """
    T = y.shape[0]
    r0, rf = reference[0], reference[-1]
    moved = (reference - r0).abs() > 1e-12 * (1 + r0.abs())
    k0 = torch.where(moved.any(0), moved.to(torch.int64).argmax(0), torch.full_like(r0, T, dtype=torch.int64))
    idx = torch.arange(T, device=y.device).reshape(-1, *([1] * (y.dim() - 1)))
    y0 = torch.gather(y, 0, k0.clamp(max=T - 1).unsqueeze(0)).squeeze(0)
    delta = rf - y0
    after = idx >= k0
    # normalised response: 0 at the step's start, 1 at its final value
    nonzero = delta.abs() > 0
    z = torch.where(nonzero, (y - y0) / torch.where(nonzero, delta, torch.ones_like(delta)), torch.zeros_like(y))
    z = torch.where(after, z, torch.zeros_like(z))
    overshoot = (z.amax(0) - 1).clamp_min(0) * 100

    def first_cross(level):
        hit = after & (z >= level)
        k = hit.to(torch.int64).argmax(0)
        return torch.where(hit.any(0), t[k], torch.full_like(delta, math.nan))

    rise_time = first_cross(rise[1]) - first_cross(rise[0])
    outside = after & ((z - 1).abs() > settle_band)
    last_out = torch.where(outside, idx.expand_as(z), torch.full_like(z, -1, dtype=torch.int64)).amax(0)
    t_step = t[k0.clamp(max=T - 1)]
    settled_at = t[(last_out + 1).clamp(max=T - 1)]
    settling = torch.where(last_out + 1 >= T, torch.full_like(delta, math.nan), settled_at - t_step)
    settling = torch.where(last_out < 0, torch.zeros_like(settling), settling)
    out = {"overshoot": overshoot, "rise_time": rise_time, "settling_time": settling,
           "steady_state_error": (rf - y[-1]).abs()}
    never = k0 >= T
    return {k: torch.where(never, torch.full_like(v, math.nan), v) for k, v in out.items()}


def coupling_index(error_coupled: torch.Tensor, error_alone: torch.Tensor,
                   amplitude: torch.Tensor | float) -> torch.Tensor:
    """Peak error of each joint caused by the other joints' motion, relative to that motion's amplitude.

    ``error_coupled``: errors with every joint moving; ``error_alone``: the same joint's errors with
    the other joints held still; ``amplitude`` (rad): amplitude of the other joints' motion.
    """
    return (error_coupled - error_alone).abs().amax(0) / amplitude


_REST = 1e-9  # |q̇_ref| at or below this fraction of its peak is rest: round-off in a hold makes no reversals
_REPEAT = 0.9  # r repeats itself at a shift where its correlation with itself is back to >= 0.9


def _check_time(name: str, t: torch.Tensor, *signals: torch.Tensor) -> None:
    T = t.shape[0]
    for x in signals:
        if x.dim() < 1 or x.shape[0] != T:
            raise ValueError(f"{name}: signals must be time-first (T, ..., n) with T = len(t) = {T}, "
                             f"got shape {tuple(x.shape)}")


def _time_index(T: int, like: torch.Tensor) -> torch.Tensor:
    return torch.arange(T, device=like.device).reshape(-1, *([1] * (like.dim() - 1)))  # (T, 1, ..., 1)


def _reversal_windows(t: torch.Tensor, qd_ref: torch.Tensor, window: float) -> torch.Tensor:
    """Mask (T, ..., n) of the samples within ``window`` s of a velocity reversal of ``qd_ref`` (T, ..., n).

    A reversal is a pair of consecutive moving samples i < j of opposite sign (any samples between them at
    rest). It spans the zero set of the piecewise-linear q̇_ref between them: the interpolated zero crossing
    t_i + (t_j − t_i) q̇_i / (q̇_i − q̇_j) when j = i + 1, else the resting samples [t_{i+1}, t_{j−1}] (a dwell).
    """
    T = qd_ref.shape[0]
    k = _time_index(T, qd_ref).expand_as(qd_ref)
    tt = t.to(qd_ref.dtype)  # (T,)
    moving = qd_ref.abs() > _REST * qd_ref.abs().amax(0)
    last = torch.where(moving, k, -1).cummax(0).values  # last moving sample at or before k
    i = torch.cat([torch.full_like(last[:1], -1), last[:-1]])  # last moving sample before k
    qi = qd_ref.gather(0, i.clamp_min(0))
    event = moving & (i >= 0) & (torch.sign(qi) * torch.sign(qd_ref) < 0)  # k is the j of a reversal (i, j)
    ti, tj = tt[i.clamp_min(0)], tt[k]
    crossing = ti + (tj - ti) * qi / torch.where(event, qi - qd_ref, torch.ones_like(qd_ref))
    adjacent = i == k - 1
    start = torch.where(adjacent, crossing, tt[(i + 1).clamp(max=T - 1)])
    end = torch.where(adjacent, crossing, tt[(k - 1).clamp_min(0)])
    # reversals are ordered in time: the nearest to sample k is the last with j <= k or the first with j >= k
    before = torch.where(event, k, -1).cummax(0).values
    after = torch.where(event, k, T).flip(0).cummin(0).values.flip(0)

    def distance(j: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        j = j.clamp(0, T - 1)
        d = torch.maximum(start.gather(0, j) - tj, tj - end.gather(0, j)).clamp_min(0)
        return torch.where(valid, d, torch.full_like(d, math.inf))

    return torch.minimum(distance(before, before >= 0), distance(after, after < T)) <= window


def reversal_error(t: torch.Tensor, error: torch.Tensor, qd_ref: torch.Tensor,
                   window: float = 0.05) -> dict[str, torch.Tensor]:
    """RMSE and max |e| (rad) of ``error`` (T, ..., n) on the samples within ±``window`` s of a velocity reversal.

    The reversals are the instants where ``qd_ref`` (T, ..., n), broadcastable to ``error``, changes sign — the
    peaks of a sine, where Coulomb/Stribeck friction holds the joint. An instant between two samples is found by
    linear interpolation of q̇_ref; a dwell at rest between opposite motions counts as one reversal spanning the
    dwell. ``window`` is a fixed half-width in seconds (default 0.05 s = ±18° of a 1 Hz sine) rather than
    "|q̇_ref| below 10 % of its peak": a stick phase lasts as long as friction and the loop make it, not a
    fraction of the reference's period, and a speed threshold would also select the rest phases of a step or a
    point-to-point move, which are not reversals. Windows are clipped to the horizon. NaN for an element whose
    reference never reverses (a step, a constant, a one-way ramp).
    """
    _check_time("reversal_error", t, error, qd_ref)
    if not window > 0:
        raise ValueError(f"reversal_error: window is the half-width in s and must be > 0, got {window!r}")
    near, e = torch.broadcast_tensors(_reversal_windows(t, qd_ref, window), error)
    count = near.sum(0)
    nan = torch.full_like(e[0], math.nan)
    ms = torch.where(near, e.pow(2), 0.0).sum(0) / count.clamp_min(1)
    return {
        "reversal_rmse": torch.where(count > 0, ms.sqrt(), nan),
        "reversal_max_error": torch.where(count > 0, torch.where(near, e.abs(), 0.0).amax(0), nan),
    }


def _prefix(x: torch.Tensor) -> torch.Tensor:
    """P (T + 1, ...) with P[m] = Σ_{k<m} x_k."""
    return torch.cat([torch.zeros_like(x[:1]), x.cumsum(0)])


def _misfit_all(y: torch.Tensor, r: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
    """1 − ρ(s), ρ the correlation coefficient of y_k and r_{k−s} over their overlap, for every s in ``shifts``
    (M,): (M, ..., n), from one FFT cross-correlation and prefix sums."""
    T = y.shape[0]
    N = 1 << (2 * T - 1).bit_length()  # zero padding >= 2T - 1: no circular wrap
    corr = torch.fft.irfft(torch.fft.rfft(y, N, 0) * torch.fft.rfft(r, N, 0).conj(), N, 0)  # Σ_k y_k r_{k−m}, m mod N
    pos, neg = shifts.clamp_min(0), shifts.clamp_max(0)
    ya, yb, ra, rb = pos, T + neg, -neg, T - pos  # y over [ya, yb), r over [ra, rb), both T − |s| long
    y1, y2, r1, r2 = _prefix(y), _prefix(y * y), _prefix(r), _prefix(r * r)
    L = (T - shifts.abs()).to(y.dtype).reshape(-1, *([1] * (y.dim() - 1)))  # (M, 1, ..., 1)
    sy, sr = y1[yb] - y1[ya], r1[rb] - r1[ra]
    cov = corr[shifts % N] - sy * sr / L
    var = (y2[yb] - y2[ya] - sy * sy / L) * (r2[rb] - r2[ra] - sr * sr / L)
    return 1 - torch.where(var > 0, cov / var.clamp_min(torch.finfo(y.dtype).tiny).sqrt(), 0.0)


def _misfit_at(y: torch.Tensor, r: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """1 − ρ at one shift per element, s (..., n), as ½ Σ (ŷ/‖ŷ‖ − r̂/‖r̂‖)² of the centred overlap: a sum of
    small differences, accurate to the dtype's rounding where 1 − ρ itself would cancel."""
    T = y.shape[0]
    src = _time_index(T, y) - s  # (T, ..., n)
    valid = (src >= 0) & (src < T)
    L = valid.sum(0)

    def unit(x: torch.Tensor) -> torch.Tensor:
        x = torch.where(valid, x, 0.0)
        x = torch.where(valid, x - x.sum(0) / L, 0.0)
        return x / x.pow(2).sum(0).sqrt().clamp_min(torch.finfo(x.dtype).tiny)

    return 0.5 * (unit(y) - unit(r.gather(0, src.clamp(0, T - 1)))).pow(2).sum(0)


def phase_lag(t: torch.Tensor, y: torch.Tensor, reference: torch.Tensor,
              max_lag: float | None = None) -> dict[str, torch.Tensor]:
    """Lag τ (s) that best aligns the response y with the reference, y(t) ≈ a + g r(t − τ): positive when y lags.

    τ maximises the normalised cross-correlation ρ(τ) of y(t) and r(t − τ) over the samples where both are
    defined — the least-squares fit of y by a + g r(t − τ) — so neither a steady offset (steady-state error,
    gravity sag) nor an attenuation g shifts it. 1 − ρ is evaluated at every integer shift from one FFT
    cross-correlation and prefix sums, then refined to sub-sample accuracy by the vertex of the parabola through
    its direct sums at the best shift and its two neighbours (twice, re-centred, so a float32 coarse minimum a
    sample off is still refined exactly).

    The search spans |τ| ≤ ``max_lag`` (default a quarter of the horizon) and, for a reference that repeats
    itself with period P — the first shift at which its own ρ has a local maximum >= 0.9 after having fallen
    below 0.5 — |τ| < P/2: a lag is only defined modulo the period and the one nearest 0 is reported (a start-up
    transient, which the larger shifts leave out of the overlap, would otherwise favour τ + P). A transient
    still weighs in ρ: cut it off when it is large against the steady-state misalignment.
    ``y``, ``reference`` (T, ..., n) broadcastable -> (..., n). NaN for an element whose reference or response
    does not move (no correlation to maximise).
    """
    _check_time("phase_lag", t, y, reference)
    T = t.shape[0]
    if T < 8:
        raise ValueError(f"phase_lag needs at least 8 samples, got T = {T}")
    dt = _dt(t)
    max_lag = float(t[-1] - t[0]) / 4 if max_lag is None else max_lag
    if not max_lag > 0:
        raise ValueError(f"phase_lag: max_lag must be > 0 s, got {max_lag!r}")
    y, r = torch.broadcast_tensors(y, reference)
    moved = (r - r[0]).abs().amax(0) > 1e-12 * (1 + r[0].abs())
    moved &= (y - y[0]).abs().amax(0) > 1e-12 * (1 + y[0].abs())
    y, r = y - y.mean(0), r - r.mean(0)  # centred: smaller sums, less float32 cancellation in the FFT path
    S = max(1, min(int(max_lag / dt + 1e-9), T - 4))  # shifts searched; |s| + 1 <= T − 3 keeps 3 samples overlapping
    # period P (samples) of r: the first local maximum of its own ρ that is >= 0.9, after ρ fell below 0.5
    own = _misfit_all(r, r, torch.arange(min(2 * S + 2, T - 3), device=r.device))  # (M, ..., n) 1 − ρ_rr
    s = _time_index(own.shape[0], own)
    dip = (own[1:-1] <= own[:-2]) & (own[1:-1] <= own[2:])  # local minima of 1 − ρ at s = 1 .. M − 2
    decorrelated = (own > 0.5).cumsum(0)[1:-1] > 0
    repeats = dip & decorrelated & (own[1:-1] <= 1 - _REPEAT)
    P = torch.where(repeats, s[1:-1], own.shape[0] + 2 * S).amin(0)  # none: beyond every searched shift
    # coarse: the best integer shift with |s| <= S and |s| < P / 2
    shifts = torch.arange(-S, S + 1, device=y.device)
    D = _misfit_all(y, r, shifts)  # (2S + 1, ..., n)
    D = torch.where(2 * shifts.reshape(-1, *([1] * (D.dim() - 1))).abs() < P, D, math.inf)
    c = shifts[D.argmin(0)]
    for _ in range(2):
        dm, d0, dp = (_misfit_at(y, r, c + o) for o in (-1, 0, 1))
        curv = dm - 2 * d0 + dp
        # vertex of the parabola through (−1, dm), (0, d0), (1, dp)
        offset = torch.where(curv > 0, 0.5 * (dm - dp) / torch.where(curv > 0, curv, 1.0), 0.0).clamp(-1, 1)
        v = c.to(y.dtype) + offset
        c = v.round().to(torch.int64).clamp(-(T - 4), T - 4)
    limit = torch.clamp(P.to(y.dtype) * dt / 2, max=max_lag)
    lag = torch.minimum(torch.maximum(v * dt, -limit), limit)
    return {"lag": torch.where(moved, lag, math.nan)}


def summarize(values: dict[str, torch.Tensor]) -> dict[str, list[float]]:
    """Batch-mean of each metric as a per-joint list of floats (NaN-aware), dropping private keys."""
    out = {}
    for k, v in values.items():
        if k.startswith("_"):
            continue
        v = v.detach().double().reshape(-1, v.shape[-1])
        out[k] = torch.nanmean(v, 0).tolist()
    return out
