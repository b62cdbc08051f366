"""``fnn_torch.eval.metrics`` against closed forms (float64, pure tensors, fast).

* Step metrics on the analytic unit step response of an underdamped second-order system,
  y(t) = 1 − e^{−ζωt}(cos ω_d t + ζ/√(1−ζ²) sin ω_d t), sampled every 0.1 ms: overshoot against
  exp(−πζ/√(1−ζ²)) (16.30 % for ζ = 0.5, 4.60 % for ζ = 0.7), rise time 10–90 % and settling
  time (2 %) against crossings of the analytic function found by bisection, steady-state error
  ~0; a first-order lag (rise τ ln 9, settling τ ln 50, no overshoot). A step 0.3 → 0.8 at
  t = 0.5 s and a negative step 1 → 0 give the unit case's metrics (from the step's own initial
  and final values, not y_init = 0); a reference that never steps gives NaN; batched (T, B, n)
  with a different ζ and step instant per element.
* Tracking and effort metrics against integrals of sines and constants over whole periods;
  saturation fraction of a signal held at its limit a known fraction of the time; the coupling
  index formula; ``summarize`` (per-joint lists, batch mean, NaN-aware, private keys dropped).
* Reversal metrics on a 1 Hz sine reference: an error bump E0 cos²(π(t − t*)/2w) confined to the ±w windows
  around the analytic peaks t* = 1/4 + k/2 s gives reversal RMSE E0 √(3/8) and max E0 cos²(π dt/4w), the plain
  RMSE E0 √(3/8 · 8w/H), and an error in mid-stroke leaves them unchanged; the window set against one built from
  the analytic instants (a reversal between samples, on a sample, through a dwell; a pause without reversal is
  none); NaN for steps, ramps, constants; batch == loop.
* Phase lag against closed forms: r = A sin ωt and y = A sin ω(t − τ0) for τ0 on and off the sample grid, of
  both signs (float64 and float32); an attenuated, offset copy; the steady state of a first-order lag,
  atan(ωτ)/ω; a shifted non-periodic bump; a start-up transient does not move the answer by a period; NaN for a
  constant reference or response; ``max_lag`` bounds the answer; batch == loop.

Sampled step metrics resolve times to one sample: a first crossing is the first sample at or past
the level, the settling instant the first sample after the last one outside the band, so times are
compared with a tolerance of one sample period ``DT``.
"""

from __future__ import annotations

import math

import pytest
import torch

from fnn_torch.eval import metrics

DT = 1e-4  # s, sample period of the analytic responses
OMEGA = 3.0  # rad/s, natural frequency of the second-order system
TIME_TOL = 1.01 * DT  # s, sampled crossings are within one sample of the exact ones


# -- analytic second-order step response and its crossings ------------------------------------
def unit_step(t, zeta: float, omega: float = OMEGA):
    """y(t) of ÿ + 2ζω ẏ + ω² y = ω² for y(0) = ẏ(0) = 0, 0 < ζ < 1 (float or tensor t ≥ 0)."""
    wd = omega * math.sqrt(1 - zeta * zeta)
    k = zeta / math.sqrt(1 - zeta * zeta)
    if isinstance(t, torch.Tensor):
        return 1 - torch.exp(-zeta * omega * t) * (torch.cos(wd * t) + k * torch.sin(wd * t))
    return 1 - math.exp(-zeta * omega * t) * (math.cos(wd * t) + k * math.sin(wd * t))


def bisect(f, a: float, b: float, tol: float = 1e-13) -> float:
    fa = f(a)
    assert fa * f(b) <= 0, "no sign change in the bracket"
    while b - a > tol:
        m = 0.5 * (a + b)
        if fa * f(m) <= 0:
            b = m
        else:
            a, fa = m, f(m)
    return 0.5 * (a + b)


def peak_time(zeta: float, omega: float = OMEGA) -> float:
    return math.pi / (omega * math.sqrt(1 - zeta * zeta))


def exact_rise_time(zeta: float, omega: float = OMEGA) -> float:
    """10-90 % rise time: y is increasing on [0, t_peak], so each level is crossed once there."""
    tp = peak_time(zeta, omega)
    t10 = bisect(lambda s: unit_step(s, zeta, omega) - 0.1, 0.0, tp)
    t90 = bisect(lambda s: unit_step(s, zeta, omega) - 0.9, 0.0, tp)
    return t90 - t10


def exact_settling_time(zeta: float, omega: float = OMEGA, band: float = 0.02) -> float:
    """The last time |y − 1| = band: bracketed on a 1 ms grid beyond which the envelope stays inside."""
    t_env = -math.log(band * math.sqrt(1 - zeta * zeta)) / (zeta * omega)  # envelope e^{-ζωt}/√(1-ζ²) = band
    f = lambda s: abs(unit_step(s, zeta, omega) - 1) - band  # noqa: E731
    grid = [k * 1e-3 for k in range(int(t_env / 1e-3) + 2)]
    last = max(i for i in range(len(grid) - 1) if f(grid[i]) > 0 >= f(grid[i + 1]))
    return bisect(f, grid[last], grid[last + 1])


def overshoot_pct(zeta: float) -> float:
    return 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta * zeta))


def step_signals(zeta, horizon: float, t_step: float = 0.01, y0: float = 0.0, y1: float = 1.0):
    """(t, y, r) of a step y0 → y1 at ``t_step``: reference and response at y0 before, shifted unit response after."""
    n = round(horizon / DT) + 1
    k0 = round(t_step / DT)
    t = torch.arange(n, dtype=torch.float64) * DT
    ts = (t - t[k0]).clamp_min(0)
    after = torch.arange(n) >= k0
    y = torch.where(after, y0 + (y1 - y0) * unit_step(ts, zeta), torch.full_like(t, y0))
    r = torch.where(after, torch.full_like(t, y1), torch.full_like(t, y0))
    return t, y, r


def metrics_of(t, y, r):
    """Step metrics of one (T,) signal, as floats."""
    return {k: float(v) for k, v in metrics.step_metrics(t, y[:, None], r[:, None]).items()}  # (T, 1) -> (1,)


# -- step metrics ------------------------------------------------------------------------------
@pytest.mark.parametrize("zeta, expected", [(0.5, 16.30), (0.7, 4.60)])
def test_overshoot_of_underdamped_second_order(zeta, expected):
    t, y, r = step_signals(zeta, horizon=8.0)
    m = metrics_of(t, y, r)
    assert overshoot_pct(zeta) == pytest.approx(expected, abs=5e-3)
    assert m["overshoot"] == pytest.approx(overshoot_pct(zeta), abs=1e-4)  # sampled peak within O(dt²)


@pytest.mark.parametrize("zeta", [0.5, 0.7])
def test_rise_settling_and_steady_state_of_second_order(zeta):
    t, y, r = step_signals(zeta, horizon=8.0)
    m = metrics_of(t, y, r)
    assert m["rise_time"] == pytest.approx(exact_rise_time(zeta), abs=TIME_TOL)
    ts = exact_settling_time(zeta)
    assert 0.5 < ts < 4.0
    assert m["settling_time"] == pytest.approx(ts, abs=TIME_TOL)
    assert m["steady_state_error"] < 1e-5


def test_first_order_lag_has_closed_form_times_and_no_overshoot():
    tau = 0.4  # s
    n = 40_001
    t = torch.arange(n, dtype=torch.float64) * DT
    k0 = 100
    ts = (t - t[k0]).clamp_min(0)
    y = torch.where(torch.arange(n) >= k0, 1 - torch.exp(-ts / tau), torch.zeros_like(t))
    r = (torch.arange(n) >= k0).to(torch.float64)
    m = metrics_of(t, y, r)
    assert m["overshoot"] == 0.0
    assert m["rise_time"] == pytest.approx(tau * math.log(9), abs=TIME_TOL)
    assert m["settling_time"] == pytest.approx(tau * math.log(50), abs=TIME_TOL)
    assert m["steady_state_error"] == pytest.approx(math.exp(-(t[-1] - t[k0]).item() / tau), rel=1e-9)


def test_step_from_nonzero_initial_value_uses_the_steps_own_values():
    zeta = 0.5
    unit = metrics_of(*step_signals(zeta, horizon=8.0, t_step=0.5))
    t, y, r = step_signals(zeta, horizon=8.0, t_step=0.5, y0=0.3, y1=0.8)
    before = t < t[round(0.5 / DT)]
    y = torch.where(before, 0.3 * (1 - torch.exp(-t / 0.02)), y)  # the arm starts at 0 and reaches 0.3 before the step
    assert float(y[0]) == 0.0
    shifted = metrics_of(t, y, r)
    assert shifted["overshoot"] == pytest.approx(overshoot_pct(zeta), abs=1e-4)
    assert shifted["overshoot"] == pytest.approx(unit["overshoot"], abs=1e-9)
    # times are measured from the step instant t = 0.5 s, not from t = 0
    assert shifted["rise_time"] == pytest.approx(exact_rise_time(zeta), abs=TIME_TOL)
    assert shifted["settling_time"] == pytest.approx(exact_settling_time(zeta), abs=TIME_TOL)
    assert shifted["rise_time"] == pytest.approx(unit["rise_time"], abs=TIME_TOL)
    assert shifted["settling_time"] == pytest.approx(unit["settling_time"], abs=TIME_TOL)
    assert shifted["steady_state_error"] == pytest.approx(0.5 * unit["steady_state_error"], rel=1e-6, abs=1e-15)
    # with y_init = 0 (python-control's step_info) the 0.3 → 0.8 step would read as 0 → 0.8:
    # overshoot (0.8 + 0.5 · 0.163 − 0.8) / 0.8 = 10.2 %, not 16.3 %
    assert abs(shifted["overshoot"] - 100 * 0.5 * overshoot_pct(zeta) / 100 / 0.8) > 5


def test_negative_step_gives_the_same_overshoot_and_times():
    zeta = 0.5
    t, y, r = step_signals(zeta, horizon=8.0, t_step=0.2, y0=1.0, y1=0.0)
    assert float(y.min()) < -0.15  # the response undershoots 0 by 16 %
    m = metrics_of(t, y, r)
    assert m["overshoot"] == pytest.approx(overshoot_pct(zeta), abs=1e-4)
    assert m["rise_time"] == pytest.approx(exact_rise_time(zeta), abs=TIME_TOL)
    assert m["settling_time"] == pytest.approx(exact_settling_time(zeta), abs=TIME_TOL)
    assert m["steady_state_error"] < 1e-5


def test_reference_that_never_steps_gives_nan():
    t = torch.arange(1000, dtype=torch.float64) * 1e-3
    y = unit_step(t, 0.5)[:, None, None].expand(-1, 2, 1)  # (T, 2, 1) a response that does move
    r = torch.stack([torch.zeros_like(t), torch.ones_like(t)], -1)[..., None]  # constant at 0, constant at 1
    m = metrics.step_metrics(t, y, r)
    for name in ("overshoot", "rise_time", "settling_time", "steady_state_error"):
        assert m[name].shape == (2, 1)
        assert torch.isnan(m[name]).all(), name


def test_response_outside_the_band_at_the_end_has_no_settling_time():
    zeta = 0.5
    t, y, r = step_signals(zeta, horizon=8.0)
    y = y.clone()
    y[-50:] = 0.9  # 10 % short at the end
    m = metrics_of(t, y, r)
    assert math.isnan(m["settling_time"])
    assert m["steady_state_error"] == pytest.approx(0.1, rel=1e-12)


def test_batched_step_metrics_per_element():
    zetas = [[0.3, 0.5, 0.7], [0.4, 0.6, 0.8]]  # (B, n)
    steps = [[0.0, 0.1, 0.25], [0.05, 0.5, 0.3]]  # s, step instant per element
    amps = [[1.0, -0.5, 2.0], [0.2, 1.5, -1.0]]  # rad, step size per element
    horizon = 11.0
    ys, rs = [], []
    for b in range(2):
        for j in range(3):
            t, y, r = step_signals(zetas[b][j], horizon, t_step=steps[b][j] + DT, y0=0.1 * j, y1=0.1 * j + amps[b][j])
            ys.append(y)
            rs.append(r)
    y = torch.stack(ys, -1).reshape(-1, 2, 3)  # (T, B, n)
    r = torch.stack(rs, -1).reshape(-1, 2, 3)
    m = metrics.step_metrics(t, y, r)
    for name in ("overshoot", "rise_time", "settling_time", "steady_state_error"):
        assert m[name].shape == (2, 3)
    for b in range(2):
        for j in range(3):
            z = zetas[b][j]
            assert float(m["overshoot"][b, j]) == pytest.approx(overshoot_pct(z), abs=1e-4), (b, j)
            assert float(m["rise_time"][b, j]) == pytest.approx(exact_rise_time(z), abs=TIME_TOL), (b, j)
            assert float(m["settling_time"][b, j]) == pytest.approx(exact_settling_time(z), abs=TIME_TOL), (b, j)
            assert float(m["steady_state_error"][b, j]) < 2e-4 * abs(amps[b][j])
    # a batch equals a loop of single signals
    for b in range(2):
        for j in range(3):
            single = metrics.step_metrics(t, y[:, b, j:j + 1], r[:, b, j:j + 1])
            for name, v in single.items():
                torch.testing.assert_close(v[0], m[name][b, j], rtol=0, atol=0)


# -- tracking, effort, coupling ------------------------------------------------------------------
def whole_periods(periods: int = 5, omega: float = 2.0, n_per_period: int = 4000):
    """(t, horizon): samples over whole periods of sin(ωt), endpoint excluded (rectangle rule is exact-ish)."""
    period = 2 * math.pi / omega
    n = periods * n_per_period
    dt = period / n_per_period
    return torch.arange(n, dtype=torch.float64) * dt, periods * period


def test_tracking_metrics_of_a_sine_error():
    A, omega = 0.03, 2.0
    t, horizon = whole_periods(omega=omega)
    # (T, 1, 2): amplitudes A and 2A
    e = A * torch.sin(omega * t)[:, None, None] * torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    m = metrics.tracking_metrics(t, e)
    amp = torch.tensor([[A, 2 * A]], dtype=torch.float64)  # (1, 2)
    for name in ("rmse", "max_abs_error", "iae", "ise", "itae"):
        assert m[name].shape == (1, 2)
    torch.testing.assert_close(m["rmse"], amp / math.sqrt(2), rtol=1e-12, atol=0)
    torch.testing.assert_close(m["max_abs_error"], amp, rtol=1e-6, atol=0)
    torch.testing.assert_close(m["iae"], 2 * amp / math.pi * horizon, rtol=1e-6, atol=0)  # 2A/π per unit time
    torch.testing.assert_close(m["ise"], amp ** 2 / 2 * horizon, rtol=1e-12, atol=0)


def test_itae_of_a_constant_error():
    c, n, dt = -0.2, 20_000, 5e-4
    t = torch.arange(n, dtype=torch.float64) * dt
    horizon = n * dt
    e = torch.full((n, 3, 1), c, dtype=torch.float64)  # (T, B, n)
    m = metrics.tracking_metrics(t, e)
    torch.testing.assert_close(m["itae"], torch.full((3, 1), abs(c) * horizon ** 2 / 2, dtype=torch.float64),
                               rtol=2 * dt / horizon, atol=0)
    torch.testing.assert_close(m["iae"], torch.full((3, 1), abs(c) * horizon, dtype=torch.float64), rtol=1e-12, atol=0)
    torch.testing.assert_close(m["ise"], torch.full((3, 1), c * c * horizon, dtype=torch.float64), rtol=1e-12, atol=0)
    torch.testing.assert_close(m["rmse"], torch.full((3, 1), abs(c), dtype=torch.float64), rtol=1e-12, atol=0)


def test_effort_and_peak_of_known_signals():
    A, omega = 1.5, 2.0
    t, horizon = whole_periods(omega=omega)
    u = torch.stack([A * torch.sin(omega * t), torch.full_like(t, -0.7)], -1)[:, None]  # (T, 1, 2)
    m = metrics.effort_metrics(t, u)
    assert "saturation_fraction" not in m  # no τ and limit given
    effort = torch.tensor([[A * A / 2 * horizon, 0.49 * horizon]], dtype=torch.float64)
    torch.testing.assert_close(m["effort"], effort, rtol=1e-12, atol=0)
    torch.testing.assert_close(m["peak_u"], torch.tensor([[A, 0.7]], dtype=torch.float64), rtol=1e-6, atol=0)


def test_saturation_fraction():
    n = 10_000
    t = torch.arange(n, dtype=torch.float64) * 1e-3
    limit = torch.tensor([2.0, 5.0], dtype=torch.float64)  # per joint
    tau = torch.empty(n, 1, 2, dtype=torch.float64)
    k = torch.arange(n)
    tau[:, 0, 0] = torch.where(k < 3000, 2.0, torch.where(k < 4000, -2.0, 1.999))  # at ±limit 40 % of the time
    tau[:, 0, 1] = torch.where(k % 4 == 0, -5.0, 4.0)  # at −limit 25 % of the time
    m = metrics.effort_metrics(t, tau, tau, limit)
    torch.testing.assert_close(m["saturation_fraction"], torch.tensor([[0.4, 0.25]], dtype=torch.float64),
                               rtol=1e-12, atol=0)
    unlimited = metrics.effort_metrics(t, tau, tau, math.inf)
    assert float(unlimited["saturation_fraction"].max()) == 0.0  # no limit: never saturated
    # a clipped sine 2 sin: |2 sin ωt| ≥ 1 for 2/3 of the time
    omega = 2.0
    t, _ = whole_periods(omega=omega, n_per_period=6000)
    tau = (2 * torch.sin(omega * t)).clamp(-1, 1)[:, None, None]  # (T, 1, 1)
    frac = float(metrics.effort_metrics(t, tau, tau, 1.0)["saturation_fraction"])
    assert frac == pytest.approx(2 / 3, abs=2e-3)


def test_coupling_index_formula():
    t = torch.arange(2000, dtype=torch.float64) * 1e-3
    alone = 0.01 * torch.sin(3 * t)[:, None].expand(-1, 2)  # (T, B)
    coupled = alone + torch.tensor([0.002, 0.006], dtype=torch.float64) * torch.cos(5 * t)[:, None]
    amp = torch.tensor([0.5, 0.2], dtype=torch.float64)  # (B,) rad, the other joints' motion
    ci = metrics.coupling_index(coupled, alone, amp)
    assert ci.shape == (2,)
    torch.testing.assert_close(ci, torch.tensor([0.002 / 0.5, 0.006 / 0.2], dtype=torch.float64), rtol=1e-12, atol=0)
    assert float(metrics.coupling_index(alone, alone, 0.3).abs().max()) == 0.0  # no coupling


def test_summarize_gives_per_joint_batch_means():
    values = {
        "rmse": torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype=torch.float64),  # (B, n)
        "overshoot": torch.tensor([[1.0, math.nan], [math.nan, math.nan], [3.0, math.nan]], dtype=torch.float64),
        "effort": torch.tensor([0.5, 1.5], dtype=torch.float32),  # (n,) unbatched
        "itae": torch.arange(12, dtype=torch.float64).reshape(2, 3, 2),  # (B1, B2, n)
        "_private": torch.ones(3, 2),
    }
    out = metrics.summarize(values)
    assert set(out) == {"rmse", "overshoot", "effort", "itae"}
    assert out["rmse"] == [3.0, 4.0]
    assert out["overshoot"][0] == 2.0 and math.isnan(out["overshoot"][1])  # NaN-aware mean, all-NaN stays NaN
    assert out["effort"] == [0.5, 1.5]
    assert out["itae"] == [5.0, 6.0]
    for v in out.values():
        assert isinstance(v, list) and all(isinstance(x, float) for x in v)


def test_metrics_summarize_from_a_batched_trajectory():
    """The shapes evaluate.py feeds in: (T, B, n) signals → (B, n) metrics → n-element lists."""
    t = torch.arange(500, dtype=torch.float64) * 2e-3
    e = torch.randn(500, 4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    values = metrics.tracking_metrics(t, e)
    values.update(metrics.effort_metrics(t, e, e, 1.0))
    assert all(v.shape == (4, 3) for v in values.values())
    out = metrics.summarize(values)
    assert set(out) == {"rmse", "max_abs_error", "iae", "ise", "itae", "effort", "peak_u", "saturation_fraction"}
    assert set(metrics.METRIC_UNITS) >= set(out)
    for name, v in out.items():
        assert len(v) == 3
        assert v == pytest.approx(values[name].mean(0).tolist(), rel=1e-12)


# -- reversal error --------------------------------------------------------------------------------
HZ = 2 * math.pi  # rad/s, the 1 Hz sine of the paper's experiment
W = 0.05  # s, the default reversal half-window


def window_mask(t, spans, w):
    """Samples with t within w of one of the analytic reversal spans [a, b] (a = b for an instant)."""
    near = torch.zeros_like(t, dtype=torch.bool)
    for a, b in spans:
        near |= (t >= a - w) & (t <= b + w)
    return near


def test_reversal_error_of_an_error_confined_to_the_reversal_windows():
    E0, dt, horizon = 0.01, 1e-3, 2.0
    t = (torch.arange(round(horizon / dt), dtype=torch.float64) + 0.5) * dt  # peaks fall between samples
    qd_ref = 0.5 * HZ * torch.cos(HZ * t)  # q_ref = 0.5 sin(2π t): peaks at t* = 0.25, 0.75, 1.25, 1.75 s
    peaks = [0.25 + 0.5 * k for k in range(4)]
    bump = torch.zeros_like(t)
    for tp in peaks:
        u = t - tp
        bump += torch.where(u.abs() <= W, E0 * torch.cos(math.pi * u / (2 * W)) ** 2, torch.zeros_like(t))
    stroke = 0.2 * torch.cos(4 * math.pi * t).clamp_min(0) ** 8  # mid-stroke error, 0 within ±0.125 s of a peak
    e = torch.stack([bump, bump + stroke], -1)[:, None]  # (T, 1, 2)
    m = metrics.reversal_error(t, e, qd_ref[:, None, None])
    assert set(m) == {"reversal_rmse", "reversal_max_error"} and m["reversal_rmse"].shape == (1, 2)
    # the mean of cos⁴ over a half-period is 3/8; 2W/dt = 100 samples per peak, on a midpoint grid
    rmse = E0 * math.sqrt(3 / 8)
    torch.testing.assert_close(m["reversal_rmse"], torch.full((1, 2), rmse, dtype=torch.float64), rtol=1e-12, atol=0)
    peak = E0 * math.cos(math.pi * dt / (4 * W)) ** 2  # the samples nearest a peak are dt/2 from it
    torch.testing.assert_close(m["reversal_max_error"], torch.full((1, 2), peak, dtype=torch.float64),
                               rtol=1e-12, atol=0)
    plain = metrics.tracking_metrics(t, e)["rmse"]
    assert float(plain[0, 0]) == pytest.approx(E0 * math.sqrt(3 / 8 * 4 * 2 * W / horizon), rel=1e-12)
    assert float(plain[0, 0]) < 0.5 * rmse  # the error outside the windows is zero: plain RMSE dilutes it
    assert float(plain[0, 1]) > 4 * rmse  # the mid-stroke error dominates the plain RMSE, not the reversal one
    assert metrics.METRIC_UNITS["reversal_rmse"] == metrics.METRIC_UNITS["reversal_max_error"] == "rad"


def test_reversal_windows_between_samples_on_a_sample_and_through_a_dwell():
    gen = torch.Generator().manual_seed(1)
    dt, w = 1e-3, 0.0505  # w is not a multiple of dt: no sample sits on a window's edge
    k = torch.arange(2001)
    t = k.to(torch.float64) * dt
    e = torch.randn(2001, generator=gen, dtype=torch.float64)
    # a sine whose peaks fall on samples (q̇_ref ~ 1e-16 there), and its half-sample shift
    on = torch.cos(HZ * t)
    off = torch.cos(HZ * (t + 0.3 * dt))
    # +1, a pause (no reversal), +1, a dwell at rest, −1: one reversal spanning the dwell [1.0, 1.499] s
    dwell = torch.where(k < 500, 1.0, torch.where(k < 800, 0.0, torch.where(k < 1000, 1.0,
                        torch.where(k < 1500, 0.0, -1.0)))).to(torch.float64)
    cases = {
        "on": (on, [(0.25 + 0.5 * j,) * 2 for j in range(4)]),
        "off": (off, [(0.25 + 0.5 * j - 0.3 * dt,) * 2 for j in range(4)]),
        "dwell": (dwell, [(float(t[1000]), float(t[1499]))]),
    }
    for name, (qd, spans) in cases.items():
        near = window_mask(t, spans, w)
        m = metrics.reversal_error(t, e[:, None], qd[:, None], window=w)
        assert float(m["reversal_rmse"][0]) == pytest.approx(float(e[near].pow(2).mean().sqrt()), rel=1e-12), name
        assert float(m["reversal_max_error"][0]) == float(e[near].abs().max()), name
    assert int(window_mask(t, cases["on"][1], w).sum()) == 4 * 101
    assert int(window_mask(t, cases["dwell"][1], w).sum()) == 500 + 2 * 50


def test_reversal_metrics_are_nan_without_a_reversal():
    n, dt = 3000, 1e-3
    t = torch.arange(n, dtype=torch.float64) * dt
    s = ((t - 1.0) / 0.5).clamp(0, 1)
    qd = torch.stack([
        torch.zeros_like(t),  # ideal step (its impulse dropped) or a constant
        0.5 * 30 * s**2 * (1 - s) ** 2 / 0.5,  # min-jerk smoothed step: q̇ >= 0
        torch.full_like(t, -0.3),  # a ramp
        torch.cos(HZ * t),  # a sine: reverses
    ], -1)[:, None]  # (T, 1, 4)
    e = torch.full((n, 2, 4), 0.1, dtype=torch.float64)  # (T, B, n), q̇_ref broadcast over the batch
    m = metrics.reversal_error(t, e, qd)
    for name, v in m.items():
        assert v.shape == (2, 4)
        assert torch.isnan(v[:, :3]).all(), name
        torch.testing.assert_close(v[:, 3], torch.full((2,), 0.1, dtype=torch.float64), rtol=1e-12, atol=0)


def test_reversal_error_batch_equals_loop():
    gen = torch.Generator().manual_seed(2)
    t = torch.arange(1500, dtype=torch.float64) * 2e-3
    omega = torch.tensor([[3.0, 6.3, 9.0], [1.0, 12.0, 4.5]], dtype=torch.float64)  # (B, n) rad/s
    phase = torch.rand(2, 3, generator=gen, dtype=torch.float64) * 2 * math.pi
    qd = omega * torch.cos(omega * t[:, None, None] + phase)  # (T, B, n)
    e = torch.randn(1500, 2, 3, generator=gen, dtype=torch.float64)
    m = metrics.reversal_error(t, e, qd, window=0.03)
    for b in range(2):
        for j in range(3):
            single = metrics.reversal_error(t, e[:, b, j:j + 1], qd[:, b, j:j + 1], window=0.03)
            for name, v in single.items():
                assert v.shape == (1,)
                torch.testing.assert_close(v[0], m[name][b, j], rtol=1e-13, atol=0)  # summation order only
    assert torch.isfinite(m["reversal_rmse"]).all()


# -- phase lag ---------------------------------------------------------------------------------------
LAG_TOL = 1e-6  # s; the parabolic refinement of 1 − ρ ≈ ω²δ²/2 is biased by its quartic term, ~1e-7 s here


def sine_grid(horizon: float = 5.0, dt: float = 1e-3):
    return torch.arange(round(horizon / dt) + 1, dtype=torch.float64) * dt


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_phase_lag_of_a_shifted_sine(dtype):
    A, dt = 0.5, 1e-3
    t = sine_grid(dt=dt)
    lags = [0.0123, -0.0377, 0.0004567, -0.0015, 0.25, -0.4, 0.0]  # on and off the 1 ms grid, both signs
    y = torch.stack([A * torch.sin(HZ * (t - tau)) for tau in lags], -1)  # (T, n)
    r = A * torch.sin(HZ * t)[:, None]  # (T, 1) broadcast over the joints
    lag = metrics.phase_lag(t.to(dtype), y.to(dtype), r.to(dtype))["lag"]
    assert lag.shape == (len(lags),) and lag.dtype == dtype
    torch.testing.assert_close(lag.double(), torch.tensor(lags, dtype=torch.float64), rtol=0, atol=LAG_TOL)
    assert metrics.METRIC_UNITS["lag"] == "s"


def test_phase_lag_ignores_gain_and_offset():
    t = sine_grid()
    r = 0.5 * torch.sin(HZ * t)
    y = 0.3 * torch.sin(HZ * (t - 0.0123)) + 0.05  # attenuated to 60 %, a steady offset of 0.05 rad
    assert float(metrics.phase_lag(t, y[:, None], r[:, None])["lag"]) == pytest.approx(0.0123, abs=LAG_TOL)


def test_phase_lag_of_a_first_order_lag_is_atan_omega_tau_over_omega():
    t = sine_grid(horizon=6.0)
    taus = torch.tensor([0.02, 0.05, 0.1], dtype=torch.float64)  # s, time constants of 1/(τs + 1)
    wt = HZ * taus
    # response of ẏ = (r − y)/τ to r = sin ωt from y(0) = 0
    s, c = torch.sin(HZ * t)[:, None], torch.cos(HZ * t)[:, None]
    y = (s - wt * c + wt * torch.exp(-t[:, None] / taus)) / (1 + wt**2)
    steady = t >= 1.0  # at least 10 τ: the transient is below 5e-5 of the amplitude
    lag = metrics.phase_lag(t[steady], y[steady], torch.sin(HZ * t[steady])[:, None])["lag"]
    torch.testing.assert_close(lag, torch.atan(wt) / HZ, rtol=0, atol=LAG_TOL)


def test_phase_lag_of_a_shifted_bump():
    t = sine_grid(horizon=4.0)
    bump = lambda s: torch.exp(-(((s - 2.0) / 0.3) ** 2))  # noqa: E731, not periodic
    for tau in (0.0573, -0.1234):
        lag = float(metrics.phase_lag(t, bump(t - tau)[:, None], bump(t)[:, None])["lag"])
        assert lag == pytest.approx(tau, abs=LAG_TOL)


def test_phase_lag_is_the_one_nearest_zero_for_a_periodic_reference():
    """The default search (a quarter of 5 s) spans more than a period; a response that is still at rest for the
    first 0.5 s matches the reference best at τ0 + 1 s (that shift leaves the start out), but τ0 is reported."""
    t = sine_grid()
    r = 0.5 * torch.sin(HZ * t)
    y = torch.where(t < 0.5, torch.zeros_like(t), 0.5 * torch.sin(HZ * (t - 0.03)))
    lag = float(metrics.phase_lag(t, y[:, None], r[:, None])["lag"])
    assert lag == pytest.approx(0.03, abs=1e-3)  # the missing half period biases it by ~3.5e-4 s


def test_phase_lag_is_nan_without_motion_and_bounded_by_max_lag():
    t = sine_grid(horizon=4.0)
    moving = 0.5 * torch.sin(HZ * t)
    still = torch.full_like(t, 0.2)
    lag = metrics.phase_lag(t, torch.stack([moving, moving, still], -1),
                            torch.stack([still, moving, moving], -1))["lag"]
    assert lag.shape == (3,)
    assert math.isnan(lag[0]) and math.isnan(lag[2])  # the reference, resp. the response, does not move
    assert abs(float(lag[1])) < 1e-15
    bump = lambda s: torch.exp(-(((s - 2.0) / 0.3) ** 2))  # noqa: E731
    bounded = metrics.phase_lag(t, bump(t - 0.3)[:, None], bump(t)[:, None], max_lag=0.1)["lag"]
    assert float(bounded) == pytest.approx(0.1, abs=1e-12)


def test_phase_lag_batch_equals_loop():
    t = sine_grid(horizon=3.0, dt=2e-3)
    tau = torch.tensor([[0.011, -0.02, 0.0037], [0.1, -0.0005, 0.05]], dtype=torch.float64)  # (B, n) s
    omega = torch.tensor([[6.3, 3.0, 10.0], [2.0, 6.3, 4.0]], dtype=torch.float64)  # (B, n) rad/s
    r = torch.sin(omega * t[:, None, None])  # (T, B, n)
    y = 0.8 * torch.sin(omega * (t[:, None, None] - tau))
    lag = metrics.phase_lag(t, y, r)["lag"]
    assert lag.shape == (2, 3)
    torch.testing.assert_close(lag, tau, rtol=0, atol=1e-5)  # 2 ms samples, up to 10 rad/s: bias ~ dt³ω²
    for b in range(2):
        for j in range(3):
            single = metrics.phase_lag(t, y[:, b, j:j + 1], r[:, b, j:j + 1])["lag"]
            torch.testing.assert_close(single[0], lag[b, j], rtol=0, atol=1e-12)


def test_reversal_and_lag_reject_bad_arguments():
    t = sine_grid(horizon=1.0)
    x = torch.sin(HZ * t)[:, None]
    with pytest.raises(ValueError, match="window"):
        metrics.reversal_error(t, x, x, window=0.0)
    with pytest.raises(ValueError, match="max_lag"):
        metrics.phase_lag(t, x, x, max_lag=-1.0)
    with pytest.raises(ValueError, match="time-first"):
        metrics.phase_lag(t, x[:-1], x)
