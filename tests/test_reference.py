"""Reference generators: shapes, analytic derivatives against central finite differences (float64),
closed-form values and identities between generators, reproducibility, and input validation."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fnn_torch.sim.reference import (
    REFERENCES,
    Reference,
    chirp,
    concat_batch,
    make_reference,
    min_jerk,
    multisine,
    random_smooth,
    scenario_mix,
    sine,
    step,
    time_grid,
)

F64 = torch.float64
EPS = torch.finfo(F64).eps
H = 1e-6  # s, finite-difference step
RTOL = 1e-6  # of the derivative's peak
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
SETTINGS = settings(max_examples=40, deadline=None)


def assert_derivatives(make, t: torch.Tensor, jerk: float = 0.0, size: float = 0.0, h: float = H) -> Reference:
    """Central differences of q and q̇ (from the generator evaluated at t ± h) against q̇ and q̈.

    Tolerance = RTOL·peak + rounding of f over 2h (f's rounding scales with max|f| or with ``size``,
    the largest term summed into q, whichever is larger); ``jerk`` bounds a jump of d³q/dt³ (kinks
    of q̈, at the ends of quintic blends), where the central difference of q̇ errs by up to h·jump.
    """
    T = t.shape[0]
    tt = torch.stack([t - h, t, t + h], dim=1).reshape(-1)  # (3T,), one call: same scaling for all
    r = make(tt)
    two_h = (tt.reshape(T, 3)[:, 2] - tt.reshape(T, 3)[:, 0])[:, None, None]  # exact spacing, (T, 1, 1)
    for f, df, name in ((r.q, r.qd, "qd"), (r.qd, r.qdd, "qdd")):
        f = f.reshape(T, 3, *f.shape[1:])  # (T, 3, B, n)
        df = df.reshape(T, 3, *df.shape[1:])[:, 1]
        fd = (f[:, 2] - f[:, 0]) / two_h
        rounding = max(float(f.abs().max()), size if name == "qd" else 0.0)
        tol = RTOL * float(df.abs().max()) + 1e3 * EPS * rounding / h + 1e-12
        if name == "qdd":
            tol += h * jerk
        err = float((fd - df).abs().max())
        assert err <= tol, f"{name}: finite-difference error {err:.3g} > tolerance {tol:.3g}"
    return r


# ---------------------------------------------------------------------------------------------
# time grid and the Reference container
# ---------------------------------------------------------------------------------------------
def test_time_grid_samples():
    t = time_grid(10.0, 0.002)
    assert t.shape == (5001,) and t.dtype == F64
    assert t[0] == 0 and abs(float(t[-1]) - 10.0) < 1e-12
    assert torch.allclose(t.diff(), torch.full((5000,), 0.002, dtype=F64), rtol=0, atol=1e-14)
    t32 = time_grid(1.0, 0.001, dtype=torch.float32)
    assert t32.dtype == torch.float32 and t32.shape == (1001,)
    # float32 grid: one rounding of k·dt, so Reference.dt still sees a uniform grid
    assert abs(sine(t32).dt - 0.001) < 1e-9


def test_reference_properties_at_and_to():
    t = time_grid(2.0, 0.01)
    r = sine(t, batch=3, dof=2)
    assert (r.horizon, r.batch_size, r.dof) == (2.0, 3, 2)
    assert abs(r.dt - 0.01) < 1e-15
    for k in (0, 57, -1):
        q, qd, qdd = r.at(k)
        assert q.shape == qd.shape == qdd.shape == (3, 2)
        assert torch.equal(q, r.q[k]) and torch.equal(qd, r.qd[k]) and torch.equal(qdd, r.qdd[k])
    with pytest.raises(IndexError, match="time index 201 out of range"):
        r.at(201)
    r32 = r.to(dtype=torch.float32)
    assert all(x.dtype == torch.float32 for x in (r32.t, r32.q, r32.qd, r32.qdd))
    assert torch.allclose(r32.q.double(), r.q, atol=1e-7)
    assert not hasattr(Reference, "__getitem__")


@pytest.mark.parametrize("kind", list(REFERENCES))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("device", DEVICES)
def test_shapes_dtype_device(kind, dtype, device):
    t = time_grid(3.0, 0.01, dtype=dtype, device=device)
    r = make_reference(kind, t, batch=4, dof=3)
    assert isinstance(r, Reference)
    assert r.t is t
    for x in (r.q, r.qd, r.qdd):
        assert x.shape == (301, 4, 3) and x.dtype == dtype and x.device == t.device
        assert bool(torch.isfinite(x).all())
    assert (r.batch_size, r.dof) == (4, 3)


# ---------------------------------------------------------------------------------------------
# analytic derivatives == central finite differences (float64)
# ---------------------------------------------------------------------------------------------
DEFAULT_CASES = {
    "sine": dict(amplitude=(0.3, 0.02), omega=(2.0, 7.0), phase=(0.0, 1.0), offset=(0.1, -0.4)),
    "step": dict(amplitude=(0.5, -0.3), start=(0.5, 1.0), initial=(0.0, 0.2), smoothing=(0.4, 0.25)),
    "multisine": dict(amplitudes=[[0.1, 0.05, 0.02], [0.2, 0.0, 0.1]], omegas=(1.0, 4.0, 9.0), phases=(0.0, 0.5, 2.0)),
    "chirp": dict(amplitude=0.2, omega0=(0.5, 1.0), omega1=(10.0, 3.0)),
    "min_jerk": dict(start=(0.0, 0.3), goal=(0.5, -0.7), t0=(0.5, 1.0), duration=(1.0, 0.3)),
    "random_smooth": dict(amplitude=(0.5, 0.1), bandwidth=(1.0, 3.0), seed=3),
    # the smooth families (the ideal steps have no derivative, the blends' ends fall between samples)
    "scenario_mix": dict(families=["sine", "random_smooth"], seed=3),
}


def _jerk_bound(kind: str, params: dict) -> float:
    """Largest jump of d³q/dt³ (60|Δ|/D³ at the ends of a quintic blend of Δ over D)."""
    if kind == "step":
        return max(60 * abs(a) / d**3 for a, d in zip(params["amplitude"], params["smoothing"]))
    if kind == "min_jerk":
        return max(60 * abs(g - s) / d**3 for s, g, d in zip(params["start"], params["goal"], params["duration"]))
    return 0.0


@pytest.mark.parametrize("kind", list(REFERENCES))
def test_derivatives_match_finite_differences(kind):
    params = DEFAULT_CASES[kind]
    # the grid contains every blend end point exactly (the kinks of q̈)
    t = time_grid(3.0, 0.05)
    assert_derivatives(lambda tt: make_reference(kind, tt, batch=2, dof=2, **params), t,
                       jerk=_jerk_bound(kind, params), size=1.0)


def test_ideal_step_derivatives_away_from_the_step():
    t = torch.linspace(0.0, 3.0, 301, dtype=F64)
    t = t[(t - 1.234).abs() > 1e-3]
    r = assert_derivatives(lambda tt: step(tt, dof=2, amplitude=(0.5, -1.0), start=1.234), t)
    assert not r.qd.any() and not r.qdd.any()


finite = dict(allow_nan=False, allow_infinity=False, allow_subnormal=False)


def per_joint(lo: float, hi: float):
    """A float or a pair of floats (dof = 2)."""
    x = st.floats(lo, hi, **finite)
    return st.one_of(x, st.tuples(x, x))


def grid(lo: float = -2.0, hi: float = 5.0):
    return st.builds(
        lambda a, span: torch.linspace(a, a + span, 64, dtype=F64), st.floats(lo, hi, **finite),
        st.floats(0.5, 10.0, **finite),
    )


@SETTINGS
@given(t=grid(), amplitude=per_joint(-2, 2), omega=per_joint(-20, 20), phase=per_joint(-4, 4), offset=per_joint(-2, 2))
def test_sine_derivatives_hypothesis(t, amplitude, omega, phase, offset):
    p = dict(amplitude=amplitude, omega=omega, phase=phase, offset=offset)
    assert_derivatives(lambda tt: sine(tt, batch=2, dof=2, **p), t)


@SETTINGS
@given(
    t=grid(0.0, 5.0),
    amplitude=per_joint(-1, 1),
    omega0=per_joint(0, 20),
    omega1=per_joint(0, 20),
    duration=st.one_of(st.none(), per_joint(0.5, 20)),
)
def test_chirp_derivatives_hypothesis(t, amplitude, omega0, omega1, duration):
    p = dict(amplitude=amplitude, omega0=omega0, omega1=omega1, duration=duration)
    assert_derivatives(lambda tt: chirp(tt, batch=1, dof=2, **p), t)


@SETTINGS
@given(
    t=grid(-2.0, 2.0),
    start=st.floats(-2, 2, **finite),
    goal=st.floats(-2, 2, **finite),
    t0=per_joint(-1, 4),
    duration=st.floats(0.1, 5, **finite),
)
def test_min_jerk_derivatives_hypothesis(t, start, goal, t0, duration):
    p = dict(start=start, goal=goal, t0=t0, duration=duration)
    assert_derivatives(lambda tt: min_jerk(tt, dof=2, **p), t, jerk=60 * abs(goal - start) / duration**3,
                       size=max(abs(start), abs(goal)))


# ---------------------------------------------------------------------------------------------
# closed-form values and identities between generators
# ---------------------------------------------------------------------------------------------
def test_paper_cases_sine():
    t = time_grid(10.0, 0.002)
    A = math.radians(1.0)
    r1 = sine(t, dof=2)  # case 1: 1° amplitude, 1 rad/s
    assert abs(A - 0.017453) < 1e-6
    assert torch.allclose(r1.q[:, 0, 0], A * torch.sin(t), rtol=0, atol=1e-15)
    assert torch.allclose(r1.q[:, 0, 1], A * torch.sin(t), rtol=0, atol=1e-15)
    r2 = sine(t, dof=2, phase=(0.0, math.pi / 2))  # case 2: link 2 leads by 90°
    assert torch.allclose(r2.q[:, 0, 1], A * torch.cos(t), rtol=0, atol=1e-15)
    assert torch.allclose(r2.qd[:, 0, 1], -A * torch.sin(t), rtol=0, atol=1e-15)
    assert torch.equal(r2.q[:, 0, 0], r1.q[:, 0, 0])


def test_ideal_step():
    t = time_grid(2.0, 0.01)
    r = step(t, batch=2, dof=2, amplitude=0.5, start=(0.5, 0.0), initial=(0.0, -0.1))
    before, after = t < 0.5 - 1e-9, t >= 0.5 - 1e-9
    assert torch.equal(r.q[before][:, :, 0], torch.zeros(int(before.sum()), 2, dtype=F64))
    assert torch.allclose(r.q[after][:, :, 0], torch.full((int(after.sum()), 2), 0.5, dtype=F64))
    assert torch.allclose(r.q[:, :, 1], torch.full((201, 2), 0.4, dtype=F64))  # start = t[0]: already stepped
    assert not r.qd.any() and not r.qdd.any()


def test_smoothed_step_is_continuous_and_reaches_the_goal():
    A, t0, D, q0 = -0.8, 0.5, 0.3, 0.2
    t = time_grid(2.0, 1e-4)
    r = step(t, amplitude=A, start=t0, initial=q0, smoothing=D)
    q, qd, qdd = r.q[:, 0, 0], r.qd[:, 0, 0], r.qdd[:, 0, 0]
    hold0, hold1 = t <= t0, t >= t0 + D + 1e-9
    assert torch.equal(q[hold0], torch.full_like(q[hold0], q0))
    assert torch.allclose(q[hold1], torch.full_like(q[hold1], q0 + A), rtol=0, atol=1e-15)
    assert not qd[hold0 | hold1].any() and not qdd[hold0 | hold1].any()
    # continuity: sample-to-sample changes bounded by the next derivative's peak (no jumps)
    assert float(qd.diff().abs().max()) <= float(qdd.abs().max()) * 1e-4 * (1 + 1e-9)
    assert float(qdd.diff().abs().max()) <= 60 * abs(A) / D**3 * 1e-4 * (1 + 1e-9)
    # finite peaks of the minimum-jerk profile: 1.875 A/D and 10/√3 A/D²
    assert abs(float(qd.abs().max()) - 1.875 * abs(A) / D) < 1e-6
    assert abs(float(qdd.abs().max()) - 10 / math.sqrt(3) * abs(A) / D**2) < 1e-3


def test_step_with_smoothing_is_min_jerk():
    t = time_grid(3.0, 0.01)
    a = step(t, dof=2, amplitude=(0.5, -0.2), start=(0.4, 1.0), initial=(0.1, 0.0), smoothing=(0.7, 1.5))
    b = min_jerk(t, dof=2, start=(0.1, 0.0), goal=(0.6, -0.2), t0=(0.4, 1.0), duration=(0.7, 1.5))
    for x, y in ((a.q, b.q), (a.qd, b.qd), (a.qdd, b.qdd)):
        assert torch.allclose(x, y, rtol=1e-12, atol=1e-14)


def test_min_jerk_values():
    s, g, t0, D = 0.2, -0.6, 0.5, 2.0
    t = torch.tensor([0.0, t0, t0 + D / 2, t0 + D, 4.0], dtype=F64)
    r = min_jerk(t, start=s, goal=g, t0=t0, duration=D)
    q, qd, qdd = r.q[:, 0, 0], r.qd[:, 0, 0], r.qdd[:, 0, 0]
    assert torch.allclose(q, torch.tensor([s, s, (s + g) / 2, g, g], dtype=F64), rtol=0, atol=1e-15)
    assert torch.allclose(qd, torch.tensor([0, 0, 1.875 * (g - s) / D, 0, 0], dtype=F64), rtol=0, atol=1e-15)
    assert torch.allclose(qdd, torch.zeros(5, dtype=F64), rtol=0, atol=1e-15)


def test_multisine_is_a_sum_of_sines():
    t = time_grid(5.0, 0.01)
    A, w, phi = (0.1, 0.03, 0.2), (1.0, 4.5, 0.3), (0.0, 1.0, -2.0)
    r = multisine(t, batch=2, dof=1, amplitudes=A, omegas=w, phases=phi)
    parts = [sine(t, batch=2, amplitude=a, omega=o, phase=p) for a, o, p in zip(A, w, phi)]
    for name in ("q", "qd", "qdd"):
        assert torch.allclose(getattr(r, name), sum(getattr(p, name) for p in parts), rtol=1e-12, atol=1e-14)


def test_chirp_with_equal_frequencies_is_a_sine_and_defaults_to_t_end():
    t = time_grid(4.0, 0.01)
    c, s = chirp(t, amplitude=0.3, omega0=2.5, omega1=2.5), sine(t, amplitude=0.3, omega=2.5)
    for name in ("q", "qd", "qdd"):
        assert torch.allclose(getattr(c, name), getattr(s, name), rtol=0, atol=1e-14)
    a = chirp(t, amplitude=0.3, omega0=1.0, omega1=9.0)
    b = chirp(t, amplitude=0.3, omega0=1.0, omega1=9.0, duration=4.0)
    assert torch.equal(a.q, b.q) and torch.equal(a.qdd, b.qdd)
    # instantaneous frequency from q = A sin θ, q̇ = A θ̇ cos θ: θ̇ = |q̇| / √(A² − q²), linear from ω0 to ω1 at t = D
    q, qd = a.q[:, 0, 0], a.qd[:, 0, 0]
    ok = q.abs() < 0.9 * 0.3  # away from the peaks, where √(A² − q²) is well conditioned
    theta_dot = qd.abs() / torch.sqrt(0.3**2 - q**2)
    assert torch.allclose(theta_dot[ok], (1.0 + 8.0 * t / 4.0)[ok], rtol=1e-9)


PER_JOINT_CASES = {
    "sine": dict(amplitude=(0.1, 0.2, 0.3), omega=(1.0, 2.0, 3.0), phase=(0.0, 1.0, 2.0), offset=(0.0, -1.0, 1.0)),
    "step": dict(amplitude=(0.5, -0.2, 1.0), start=(0.1, 0.5, 0.9), initial=(0.0, 1.0, -1.0),
                 smoothing=(0.0, 0.2, 0.5)),
    "multisine": dict(
        amplitudes=[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]],
        omegas=[[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]],
        phases=[[0.0, 1.0], [1.0, 2.0], [2.0, 3.0]],
    ),
    "chirp": dict(amplitude=(0.1, 0.2, 0.3), omega0=(0.5, 1.0, 2.0), omega1=(5.0, 1.0, 0.0), duration=(1.0, 2.0, 3.0)),
    "min_jerk": dict(start=(0.0, 0.1, -0.2), goal=(0.5, -0.5, 0.0), t0=(0.0, 0.5, 1.0), duration=(1.0, 0.5, 0.25)),
}


@pytest.mark.parametrize("kind", list(PER_JOINT_CASES))
def test_per_joint_parameters_equal_joint_by_joint(kind):
    t = time_grid(2.0, 0.01)
    params = PER_JOINT_CASES[kind]
    r = make_reference(kind, t, batch=2, dof=3, **params)
    for j in range(3):
        rj = make_reference(kind, t, batch=2, dof=1, **{k: v[j] for k, v in params.items()})
        for name in ("q", "qd", "qdd"):
            close = torch.allclose(getattr(r, name)[:, :, j], getattr(rj, name)[:, :, 0], rtol=1e-13, atol=1e-15)
            assert close, (kind, j, name)
    # a scalar is used for every joint
    one = make_reference(kind, t, batch=1, dof=3, **{k: v[0] for k, v in params.items()})
    assert torch.equal(one.q[:, :, 0], one.q[:, :, 1]) and torch.equal(one.q[:, :, 0], one.q[:, :, 2])


def test_deterministic_generators_repeat_over_the_batch():
    r = chirp(time_grid(1.0, 0.01), batch=5, dof=2)
    assert torch.equal(r.q, r.q[:, :1].expand_as(r.q))


# ---------------------------------------------------------------------------------------------
# random_smooth
# ---------------------------------------------------------------------------------------------
def test_random_smooth_reproducible_and_seed_dependent():
    t = time_grid(10.0, 0.01)
    a, b = random_smooth(t, batch=4, dof=3, seed=7), random_smooth(t, batch=4, dof=3, seed=7)
    for name in ("q", "qd", "qdd"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    c = random_smooth(t, batch=4, dof=3, seed=8)
    assert float((a.q - c.q).abs().max()) > 0.1
    # different for every batch element and joint
    cols = a.q.reshape(a.q.shape[0], -1).T  # (B·n, T)
    dist = torch.cdist(cols, cols) + torch.eye(12, dtype=F64)
    assert float(dist.min()) > 1e-3
    # the same draws in float32
    a32 = random_smooth(t.float(), batch=4, dof=3, seed=7)
    assert a32.q.dtype == torch.float32
    assert torch.allclose(a32.q.double(), a.q, atol=1e-4)


def test_random_smooth_peak_is_the_amplitude():
    t = time_grid(10.0, 0.005)
    r = random_smooth(t, batch=6, dof=2, amplitude=(0.5, 0.1), bandwidth=(1.0, 2.0), seed=1)
    peak = r.q.abs().amax(dim=0)  # (B, n)
    assert torch.allclose(peak, torch.tensor([0.5, 0.1], dtype=F64).expand(6, 2), rtol=1e-12, atol=0)
    assert float(r.q.abs().mean()) > 0.02  # not a spike: a spread-out signal


def test_random_smooth_frequencies_are_in_the_band():
    """With one component q̈ = −ω² q exactly, so ω = √(−q̈/q); ω/2π must be uniform in (0, bandwidth]."""
    bw = 2.5
    t = time_grid(1.0, 0.01)
    r = random_smooth(t, batch=2000, dof=1, bandwidth=bw, n_components=1, seed=11)
    k = r.q.abs().argmax(dim=0, keepdim=True)  # where q is largest, (1, B, n)
    q, qdd = r.q.gather(0, k), r.qdd.gather(0, k)
    f = torch.sqrt(-qdd / q) / (2 * math.pi)  # Hz
    assert float(f.min()) > 0 and float(f.max()) <= bw * (1 + 1e-9)
    u = f / bw
    assert abs(float(u.mean()) - 0.5) < 0.03 and abs(float(u.var()) - 1 / 12) < 0.01


def test_random_smooth_bandwidth_scales_time():
    """A bandwidth b is the unit-bandwidth reference on the time axis b·t: q_b(t) = q_1(b t)."""
    b = 3.0
    t = time_grid(4.0, 0.01)
    rb = random_smooth(t, batch=3, dof=2, bandwidth=b, seed=5)
    r1 = random_smooth(b * t, batch=3, dof=2, bandwidth=1.0, seed=5)
    assert torch.allclose(rb.q, r1.q, atol=1e-12)
    assert torch.allclose(rb.qd, b * r1.qd, atol=1e-11)
    assert torch.allclose(rb.qdd, b**2 * r1.qdd, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# registry and concat_batch
# ---------------------------------------------------------------------------------------------
def test_make_reference_calls_the_generator():
    t = time_grid(1.0, 0.01)
    a, b = make_reference("chirp", t, batch=2, dof=2, omega1=4.0), chirp(t, 2, 2, omega1=4.0)
    assert torch.equal(a.q, b.q) and torch.equal(a.qdd, b.qdd)
    assert set(REFERENCES) == {"sine", "step", "multisine", "chirp", "min_jerk", "random_smooth", "scenario_mix"}


def test_concat_batch():
    t = time_grid(1.0, 0.01)
    a, b = sine(t, batch=2, dof=2), random_smooth(t, batch=3, dof=2)
    r = concat_batch([a, b])
    assert r.q.shape == (101, 5, 2) and r.t is t
    assert torch.equal(r.q[:, :2], a.q) and torch.equal(r.qd[:, 2:], b.qd) and torch.equal(r.qdd[:, 2:], b.qdd)


# ---------------------------------------------------------------------------------------------
# bad inputs: ValueError naming the bad value
# ---------------------------------------------------------------------------------------------
_t = time_grid(1.0, 0.1)
_r = sine(_t, batch=2, dof=2)
BAD = [
    (
        lambda: sine(_t, dof=2, amplitude=(1.0, 2.0, 3.0)),
        r"amplitude has length 3; expected a float or a sequence of length dof = 2",
    ),
    (lambda: sine(_t, dof=2, omega=[[1.0, 2.0]]), r"omega has shape \(1, 2\)"),
    (lambda: sine(_t, phase=float("nan")), r"phase must be finite, got nan"),
    (lambda: sine(_t, offset="big"), r"offset must be a number or a sequence of numbers, got 'big'"),
    (lambda: sine(_t, amplitude=True), r"amplitude must be a number .* got True"),
    (lambda: sine(_t, batch=0), r"batch must be an integer >= 1, got 0"),
    (lambda: sine(_t, dof=1.5), r"dof must be an integer >= 1, got 1.5"),
    (lambda: sine(_t.reshape(-1, 1)), r"t must have shape \(T,\) with T >= 1, got \(11, 1\)"),
    (lambda: sine(torch.empty(0, dtype=F64)), r"t must have shape \(T,\) with T >= 1, got \(0,\)"),
    (lambda: sine(torch.arange(5)), r"t must be a floating-point tensor, got dtype torch.int64"),
    (lambda: sine(_t.flip(0)), r"t must be strictly increasing"),
    (lambda: sine(torch.tensor([0.0, float("inf")])), r"t must be finite"),
    (lambda: sine([0.0, 1.0]), r"t must be a torch.Tensor of shape \(T,\), got list"),
    (lambda: step(_t, dof=2, smoothing=(0.1, -0.1)), r"smoothing must be >= 0 s, got \[0.1, -0.1\]"),
    (lambda: step(_t, dof=2, start=(0.1, 0.2, 0.3)), r"start has length 3"),
    (lambda: min_jerk(_t, duration=0.0), r"duration must be > 0 s, got \[0.0\]"),
    (lambda: min_jerk(_t, dof=3, goal=(1.0,)), r"goal has length 1; expected a float or a sequence of length dof = 3"),
    (lambda: chirp(_t, duration=-1.0), r"duration must be > 0 s, got \[-1.0\]"),
    (
        lambda: chirp(torch.tensor([-1.0, 0.0], dtype=F64)),
        r"duration must be > 0 s \(the default is t\[-1\]\), got \[0.0\]",
    ),
    (lambda: chirp(_t, dof=2, omega1=(1.0, 2.0, 3.0)), r"omega1 has length 3"),
    (
        lambda: multisine(_t, amplitudes=(1.0, 2.0), omegas=(1.0, 2.0, 3.0)),
        r"same number of components K, got 2, 3 and 2",
    ),
    (
        lambda: multisine(_t, dof=2, amplitudes=[[1.0, 2.0]] * 3, omegas=(1.0, 2.0)),
        r"amplitudes has shape \(3, 2\); expected \(K,\) for every joint or \(dof, K\) = \(2, K\)",
    ),
    (lambda: multisine(_t, omegas=()), r"omegas has shape \(0,\)"),
    (lambda: multisine(_t, phases=[[[0.0]]]), r"phases has shape \(1, 1, 1\)"),
    (lambda: random_smooth(_t, bandwidth=0.0), r"bandwidth must be > 0 Hz, got \[0.0\]"),
    (lambda: random_smooth(_t, dof=2, amplitude=(0.5, -1.0)), r"amplitude must be >= 0 rad, got \[0.5, -1.0\]"),
    (lambda: random_smooth(_t, n_components=0), r"n_components must be an integer >= 1, got 0"),
    (lambda: random_smooth(_t, seed=1.5), r"seed must be an integer, got 1.5"),
    (lambda: random_smooth(_t, dof=2, bandwidth=(1.0, 2.0, 3.0)), r"bandwidth has length 3"),
    (lambda: time_grid(1.0, 0.3), r"horizon 1.0 s is not a whole number of steps dt = 0.3 s"),
    (lambda: time_grid(0.0, 0.1), r"horizon must be a positive finite number of seconds, got 0.0"),
    (lambda: time_grid(float("inf"), 0.1), r"horizon must be a positive finite number of seconds, got inf"),
    (lambda: time_grid(1.0, -0.1), r"dt must be a positive finite number of seconds, got -0.1"),
    (lambda: time_grid(1.0, 0.1, dtype=torch.int64), r"dtype must be a floating-point torch.dtype, got torch.int64"),
    (
        lambda: make_reference("squre", _t),
        r'^unknown reference "squre"; choose one of sine, step, multisine, chirp, min_jerk, random_smooth, '
        r'scenario_mix$',
    ),
    (
        lambda: make_reference("sine", _t, amplitud=1.0),
        r'^unknown parameter "amplitud" for reference "sine"; allowed: amplitude, omega, phase, offset$',
    ),
    (
        lambda: make_reference("random_smooth", _t, omega=1.0),
        r'unknown parameter "omega" for reference "random_smooth"; allowed: amplitude, bandwidth, n_components, seed',
    ),
    (lambda: concat_batch([]), r"concat_batch needs at least one Reference, got an empty list"),
    (lambda: concat_batch([_r, "x"]), r"refs\[1\] must be a Reference, got str"),
    (lambda: concat_batch([_r, sine(_t, dof=3)]), r"refs\[1\] has dof 3; refs\[0\] has 2"),
    (
        lambda: concat_batch([_r, sine(time_grid(2.0, 0.1), dof=2)]),
        r"refs\[1\] has a different time grid t \(shape \(21,\)\)",
    ),
    (lambda: concat_batch([_r, _r.to(dtype=torch.float32)]), r"refs\[1\] is torch.float32 on cpu"),
    (
        lambda: Reference(_t, _r.q[:, 0], _r.qd, _r.qdd),
        r"Reference.q has shape \(11, 2\); expected \(T, B, n\) with T = len\(t\) = 11",
    ),
    (
        lambda: Reference(_t[:5], _r.q, _r.qd, _r.qdd),
        r"Reference.q has shape \(11, 2, 2\); expected \(T, B, n\) with T = len\(t\) = 5",
    ),
    (lambda: Reference(_t, _r.q, _r.qd[:, :1], _r.qdd), r"Reference.qd has shape \(11, 1, 2\); expected \(11, 2, 2\)"),
    (
        lambda: Reference(_t, _r.q, _r.qd, _r.qdd.float()),
        r"Reference.qdd is torch.float32 on cpu but t is torch.float64",
    ),
    (lambda: Reference(_t[0], _r.q, _r.qd, _r.qdd), r"Reference.t has shape \(\); expected \(T,\)"),
    (
        lambda: Reference(_t, _r.q.long(), _r.qd, _r.qdd),
        r"Reference.q must be a floating-point tensor, got dtype torch.int64",
    ),
    (
        lambda: sine(torch.tensor([0.0, 0.1, 0.3], dtype=F64)).dt,
        r"Reference.t is not uniformly spaced: mean step 0.15 s",
    ),
    (lambda: sine(torch.tensor([0.0], dtype=F64)).dt, r"Reference.dt needs at least 2 time samples, t has 1"),
]


@pytest.mark.parametrize("call, message", BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_bad_inputs_raise_value_error(call, message):
    with pytest.raises(ValueError, match=message):
        call()


# ---------------------------------------------------------------------------------------------
# scenario_mix: the training references of the scenario families
# ---------------------------------------------------------------------------------------------
MIX = dict(families=["sine", "step"], sine_amplitude=(math.radians(1.0), math.radians(30.0)), sine_frequency=(0.1, 1.0),
           step_amplitude=(0.02, 0.5), step_start=(0.05, 0.3), step_smoothing=(0.2, 0.6))


def _sine_parameters(r: Reference, k: int = 7):
    """(A, ω) of pure sines from one sample: ω² = −q̈/q, A² = q² + (q̇/ω)²."""
    q, qd, qdd = r.q[k], r.qd[k], r.qdd[k]
    w = (-qdd / q).sqrt()
    return (q**2 + (qd / w) ** 2).sqrt(), w


def test_mix_families_fill_the_batch_in_turn_and_stay_in_their_ranges():
    t = time_grid(10.0, 0.01)
    r = scenario_mix(t, batch=600, dof=2, seed=11, **MIX)
    sines, steps = slice(0, None, 2), slice(1, None, 2)
    A, w = _sine_parameters(Reference(t, r.q[:, sines], r.qd[:, sines], r.qdd[:, sines]))
    phi = torch.atan2(r.q[7, sines] * w, r.qd[7, sines]) - w * t[7]
    assert torch.allclose(r.q[:, sines], A * torch.sin(w * t[:, None, None] + phi), atol=1e-9)  # pure sines
    lo, hi = MIX["sine_amplitude"]
    assert float(A.min()) >= lo * (1 - 1e-9) and float(A.max()) <= hi * (1 + 1e-9)
    f = w / (2 * math.pi)
    assert float(f.min()) >= 0.1 * (1 - 1e-9) and float(f.max()) <= 1.0 * (1 + 1e-9)
    # log-uniform amplitudes: the median is the geometric mean of the range
    assert abs(float(A.log().median()) - 0.5 * (math.log(lo) + math.log(hi))) < 0.15
    # steps: start from 0, end at ±[0.02, 0.5], half of them ideal (q̇ = 0 everywhere)
    q_end = r.q[-1, steps]
    assert float(r.q[0, steps].abs().max()) == 0.0
    assert float(q_end.abs().min()) >= 0.02 and float(q_end.abs().max()) <= 0.5
    assert 0.4 < float((q_end > 0).double().mean()) < 0.6
    raw = (r.qd[:, steps] == 0).all(0)
    assert 0.4 < float(raw.double().mean()) < 0.6
    start = t[(r.q[:, steps] != 0).double().argmax(0)]
    assert float(start.min()) >= 0.05 - 0.01 and float(start.max()) <= 0.3 + 0.01
    # a blend of size A over D peaks at 1.875 |A| / D: D within the smoothing range
    D = 1.875 * q_end.abs() / r.qd[:, steps].abs().amax(0)
    assert float(D[~raw].min()) >= 0.2 * (1 - 1e-3) and float(D[~raw].max()) <= 0.6 * (1 + 1e-3)


def test_mix_smoothed_steps_have_exact_derivatives():
    params = dict(MIX, families=["step"], raw_step_fraction=0.0, seed=5)
    assert_derivatives(lambda tt: scenario_mix(tt, batch=4, dof=2, **params), time_grid(1.0, 0.01),
                       jerk=60 * 0.5 / 0.2**3, size=0.5)


def test_mix_is_reproducible_seed_dependent_and_dtype_independent():
    t = time_grid(2.0, 0.01)
    a, b, c = (scenario_mix(t, batch=6, dof=2, seed=s) for s in (4, 4, 5))
    assert torch.equal(a.q, b.q) and torch.equal(a.qdd, b.qdd)
    assert not torch.allclose(a.q, c.q)
    a32 = scenario_mix(t.float(), batch=6, dof=2, seed=4)
    assert a32.q.dtype == torch.float32 and torch.allclose(a32.q.double(), a.q, atol=1e-6)


def test_mix_never_draws_an_evaluation_reference():
    """The held-out protocol: no drawn reference is case 1's, case 3's or the experiment's own."""
    t = time_grid(3.0, 0.002)
    drawn = scenario_mix(t, batch=400, dof=1, seed=0, **MIX)
    evaluation = [sine(t), step(t, amplitude=0.5, start=0.1), sine(t, amplitude=0.5235988, omega=6.2831853)]
    for ref in evaluation:
        gap = (drawn.q - ref.q).pow(2).mean(0).sqrt()  # (B, 1)
        assert float(gap.min()) > 1e-4


@pytest.mark.parametrize("params, message", [
    (dict(families=[]), "families must be a non-empty list of sine, step, random_smooth"),
    (dict(families=["square"]), "families must be a non-empty list"),
    (dict(sine_amplitude=(0.5, 0.1)), r"sine_amplitude must be \[low, high\] with 0 <= low <= high"),
    (dict(step_start=(0.1,)), r"step_start must be a \[low, high\] pair"),
    (dict(sine_frequency=(0.0, 1.0)), "must have low > 0"),
    (dict(raw_step_fraction=1.5), r"raw_step_fraction must be in \[0, 1\], got 1.5"),
    (dict(seed=1.5), "seed must be an integer, got 1.5"),
])
def test_mix_bad_parameters(params, message):
    with pytest.raises(ValueError, match=message):
        scenario_mix(time_grid(1.0, 0.1), batch=2, **params)
