"""Fuzzy gain-scheduled PID (``fnn_torch.control.fuzzy_pid``, Zhao, Tomizuka & Isaka 1993) in float64.

* The rule tables, transcribed here a second time in the paper's grid layout: on each of the 49
  rule centres the scheduled K_p', K_d' and α are the table entries (singleton defuzzification:
  exactly 0 or 1; the logarithmic output sets: 1 - e^-4 or e^-4); between centres the bilinear
  weights of two triangles per input, against a loop written here; e = ė = 0 is the (ZO, ZO) rule,
  K_p = K_p,max, K_d = K_d,max, K_i = K_p²/(3 K_d); the inputs saturate at ±e_M, ±ė_M.
* Identities: the tables are symmetric in e and in ė; every gain stays inside its range and
  α in [2, 5] (hypothesis over parameters and errors); u = u_ff + K_p e + K_i ∫e + K_d ė with the
  reported gains; conditional integration under ``output_limit``; batch == loop, float32 ≈ float64.
* Closed loop (``simulate``, two_link): with e_M, ė_M far beyond the errors the controller is the
  fixed PID (K_p,max, K_p,max²/(3 K_d,max), K_d,max), trajectory for trajectory; on the Table 2
  servo plant it tracks the 1° sine of case 1 far better than the servo alone; every parameter
  gets a finite, nonzero gradient through a short loop.
* A checkpoint round trip gives bitwise the same outputs; the YAML section builds the controller
  with the ranges it states (torque mode: × M̂_ii(0)); it traces into one graph under torch.compile.

Cost: eager rollouts of two_link, semi-implicit at 1 ms: about 0.5 ms a step here; the file runs in
a few seconds.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from fnn_torch import dynamics, load_robot
from fnn_torch.control.controllers import PID, TunablePID
from fnn_torch.control.fuzzy_pid import FuzzyGainPID, build_fgs_pid
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.run.serialization import controller_from_dict, controller_to_dict
from fnn_torch.sim.plant import make_plant
from fnn_torch.sim.reference import sine, step, time_grid
from fnn_torch.sim.rollout import simulate

F64 = torch.float64
CONF = Path(__file__).resolve().parents[1] / "conf"
E4 = math.exp(-4.0)  # the "paper" output sets at full strength: Big -> 1 - e^-4, Small -> e^-4

# The paper's rule tables, rows e = NB..PB, columns Δe (here ė) = NB..PB.
_KP = """
     NB NM NS ZO PS PM PB
NB   B  B  B  B  B  B  B
NM   S  B  B  B  B  B  S
NS   S  S  B  B  B  S  S
ZO   S  S  S  B  S  S  S
PS   S  S  B  B  B  S  S
PM   S  B  B  B  B  B  S
PB   B  B  B  B  B  B  B
"""
_KD = """
     NB NM NS ZO PS PM PB
NB   S  S  S  S  S  S  S
NM   B  B  S  S  S  B  B
NS   B  B  B  S  B  B  B
ZO   B  B  B  B  B  B  B
PS   B  B  B  S  B  B  B
PM   B  B  S  S  S  B  B
PB   S  S  S  S  S  S  S
"""
_ALPHA = """
     NB NM NS ZO PS PM PB
NB   2  2  2  2  2  2  2
NM   3  3  2  2  2  3  3
NS   4  3  3  2  3  3  4
ZO   5  4  3  3  3  4  5
PS   4  3  3  2  3  3  4
PM   3  3  2  2  2  3  3
PB   2  2  2  2  2  2  2
"""


def _grid(text: str) -> np.ndarray:
    rows = [line.split()[1:] for line in text.strip().splitlines()[1:]]
    return np.array([[1.0 if v == "B" else 0.0 if v == "S" else float(v) for v in row] for row in rows])


KP_TABLE, KD_TABLE, ALPHA_TABLE = _grid(_KP), _grid(_KD), _grid(_ALPHA)


def _controller(defuzzification="singleton", feedforward="none", **kw) -> FuzzyGainPID:
    args = dict(kp=([1.0, 1.5], [2.0, 4.0]), kd=([0.05, 0.1], [0.2, 0.3]), error_scale=[0.02, 0.05],
                rate_scale=[0.2, 0.4], dof=2, dt=2e-3, feedforward=feedforward, integral_limit=1.0,
                defuzzification=defuzzification)
    return FuzzyGainPID(**{**args, **kw})


def _normalised(ctrl, kp, kd):
    kp_min, kp_max, kd_min, kd_max = ctrl.ranges.detach()
    return (kp - kp_min) / (kp_max - kp_min), (kd - kd_min) / (kd_max - kd_min)


def _gains(ctrl, e, ed):
    with torch.no_grad():
        return ctrl.scheduled_gains(e, ed)


# ---------------------------------------------------------------------------------------------
# The rules
# ---------------------------------------------------------------------------------------------
def test_zero_error_fires_the_zo_zo_rule():
    ctrl = _controller()
    zero = torch.zeros(3, 2, dtype=F64)
    kp, ki, kd, alpha = _gains(ctrl, zero, zero)
    kp_min, kp_max, kd_min, kd_max = ctrl.ranges.detach()
    torch.testing.assert_close(kp, kp_max.expand(3, 2), rtol=1e-15, atol=0)  # K_p' = Big = 1
    torch.testing.assert_close(kd, kd_max.expand(3, 2), rtol=1e-15, atol=0)  # K_d' = Big = 1
    assert torch.equal(alpha, torch.full((3, 2), 3.0, dtype=F64))  # α(ZO, ZO) = 3
    torch.testing.assert_close(ki, kp_max**2 / (3 * kd_max) * torch.ones(3, 2, dtype=F64), rtol=1e-14, atol=0)


@pytest.mark.parametrize("defuzzification", ["singleton", "paper"])
def test_every_rule_centre_gives_its_table_entry(defuzzification):
    ctrl = _controller(defuzzification)
    e_M, ed_M = ctrl.scales.detach()
    c = torch.linspace(-1.0, 1.0, 7, dtype=F64)  # NB..PB centres, normalised
    ci, cj = torch.meshgrid(c, c, indexing="ij")  # (7, 7): row = e set, column = ė set
    e, ed = ci.reshape(49, 1) * e_M, cj.reshape(49, 1) * ed_M  # (49, n)
    kp, ki, kd, alpha = _gains(ctrl, e, ed)
    kp_n, kd_n = _normalised(ctrl, kp, kd)
    big_to = (lambda t: t) if defuzzification == "singleton" else (lambda t: t * (1 - E4) + (1 - t) * E4)
    for got, table in ((kp_n, big_to(KP_TABLE)), (kd_n, big_to(KD_TABLE)), (alpha, ALPHA_TABLE)):
        expected = torch.as_tensor(table, dtype=F64).reshape(49, 1).expand(49, 2)
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(ki, kp**2 / (alpha * kd), rtol=1e-15, atol=0)


def _reference_singleton(z_e: float, z_ed: float) -> tuple[float, float, float]:
    """K_p', K_d', α by hand: two neighbouring sets per input with weights (1 - f, f), product firing."""
    def neighbours(z):
        s = (min(max(z, -1.0), 1.0) + 1.0) * 3.0  # 0..6 on the set axis
        i = min(int(math.floor(s)), 5)
        return ((i, 1.0 - (s - i)), (i + 1, s - i))
    out = [0.0, 0.0, 0.0]
    for i, wi in neighbours(z_e):
        for j, wj in neighbours(z_ed):
            for k, table in enumerate((KP_TABLE, KD_TABLE, ALPHA_TABLE)):
                out[k] += wi * wj * table[i, j]
    return tuple(out)


def test_between_centres_the_weights_are_bilinear():
    ctrl = _controller()
    e_M, ed_M = (float(s[0]) for s in ctrl.scales.detach())
    # worked by hand: e halfway ZO/PS, ė halfway NS/ZO -> four rules at 1/4 each
    # K_p' = (S + B + B + B)/4, K_d' = (B + B + B + S)/4, α = (3 + 3 + 3 + 2)/4
    e = torch.tensor([[e_M / 6, 0.0]], dtype=F64)
    ed = torch.tensor([[-ed_M / 6, 0.0]], dtype=F64)
    kp, _, kd, alpha = _gains(ctrl, e, ed)
    kp_n, kd_n = _normalised(ctrl, kp, kd)
    torch.testing.assert_close(kp_n[0, 0], torch.tensor(0.75, dtype=F64), rtol=0, atol=1e-14)
    torch.testing.assert_close(kd_n[0, 0], torch.tensor(0.75, dtype=F64), rtol=0, atol=1e-14)
    torch.testing.assert_close(alpha[0, 0], torch.tensor(2.75, dtype=F64), rtol=0, atol=1e-14)
    # and at random points (some beyond the range) against the loop above
    g = torch.Generator().manual_seed(0)
    z = torch.rand(200, 2, generator=g, dtype=F64) * 2.6 - 1.3
    kp, _, kd, alpha = _gains(ctrl, z[:, :1] * e_M, z[:, 1:] * ed_M)
    kp_n, kd_n = _normalised(ctrl, kp, kd)
    expected = torch.tensor([_reference_singleton(float(a), float(b)) for a, b in z], dtype=F64)
    got = torch.stack([kp_n[:, 0], kd_n[:, 0], alpha[:, 0]], -1)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("defuzzification", ["singleton", "paper"])
def test_inputs_saturate_beyond_their_ranges(defuzzification):
    ctrl = _controller(defuzzification)
    e_M, ed_M = ctrl.scales.detach()
    edge = _gains(ctrl, torch.stack([e_M, -e_M]), torch.stack([0.3 * ed_M, -ed_M]))
    beyond = _gains(ctrl, torch.stack([5 * e_M, -40 * e_M]), torch.stack([0.3 * ed_M, -1e3 * ed_M]))
    for a, b in zip(edge, beyond):
        assert torch.equal(a, b)


@pytest.mark.parametrize("defuzzification", ["singleton", "paper"])
def test_the_tables_are_symmetric_in_e_and_in_edot(defuzzification):
    ctrl = _controller(defuzzification)
    g = torch.Generator().manual_seed(1)
    e = torch.randn(300, 2, generator=g, dtype=F64) * 0.03
    ed = torch.randn(300, 2, generator=g, dtype=F64) * 0.3
    ref = _gains(ctrl, e, ed)
    for sign_e, sign_ed in ((-1, -1), (-1, 1), (1, -1)):
        for a, b in zip(ref, _gains(ctrl, sign_e * e, sign_ed * ed)):
            torch.testing.assert_close(a, b, rtol=1e-14, atol=0)


_positive = st.floats(1e-3, 1e3, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(kp_min=st.floats(0.0, 1e3), kp_width=st.floats(0.0, 1e3), kd_min=_positive, kd_width=st.floats(0.0, 1e3),
       error_scale=_positive, rate_scale=_positive, paper=st.booleans(), seed=st.integers(0, 2**16))
def test_gains_stay_inside_their_ranges(kp_min, kp_width, kd_min, kd_width, error_scale, rate_scale, paper, seed):
    ctrl = FuzzyGainPID((kp_min, kp_min + kp_width), (kd_min, kd_min + kd_width), error_scale=error_scale,
                        rate_scale=rate_scale, dof=1, defuzzification="paper" if paper else "singleton", dt=2e-3)
    g = torch.Generator().manual_seed(seed)
    e = torch.randn(64, 1, generator=g, dtype=F64) * 2 * error_scale
    ed = torch.randn(64, 1, generator=g, dtype=F64) * 2 * rate_scale
    kp, ki, kd, alpha = _gains(ctrl, e, ed)
    lo_p, hi_p, lo_d, hi_d = (float(r) for r in ctrl.ranges.detach()[:, 0])
    tol = 1e-12 * (1 + hi_p + hi_d)
    assert bool(torch.all((kp >= lo_p - tol) & (kp <= hi_p + tol))), (kp.min(), kp.max(), lo_p, hi_p)
    assert bool(torch.all((kd >= lo_d - tol) & (kd <= hi_d + tol))), (kd.min(), kd.max(), lo_d, hi_d)
    assert bool(torch.all((alpha >= 2 - 1e-12) & (alpha <= 5 + 1e-12))), (alpha.min(), alpha.max())
    assert bool(torch.all(torch.isfinite(ki))) and bool(torch.all(ki >= 0))
    torch.testing.assert_close(ki, kp**2 / (alpha * kd), rtol=1e-14, atol=0)


# ---------------------------------------------------------------------------------------------
# The law
# ---------------------------------------------------------------------------------------------
def _random_step(B=5, seed=2):
    g = torch.Generator().manual_seed(seed)
    r = lambda s: torch.randn(B, 2, generator=g, dtype=F64) * s  # noqa: E731
    ref, meas = (r(0.3), r(0.5), r(1.0)), (r(0.3), r(0.5))
    return ref, meas, {"integral": r(0.05)}


def test_output_is_the_pid_law_with_the_reported_gains():
    ctrl = _controller(feedforward="position")
    ref, meas, state = _random_step()
    with torch.no_grad():
        u, new, info = ctrl(state, ref, meas)
        u_fb, new_fb, info_fb = ctrl.compensate(state, ref[0] - meas[0], ref[1] - meas[1])
    e, ed = ref[0] - meas[0], ref[1] - meas[1]
    kp, ki, kd, alpha = _gains(ctrl, e, ed)
    for key, value in (("Kp", kp), ("Ki", ki), ("Kd", kd), ("alpha", alpha)):
        assert torch.equal(info[key], value) and torch.equal(info_fb[key], value) and value.shape == (5, 2)
    torch.testing.assert_close(u, ref[0] + kp * e + ki * state["integral"] + kd * ed, rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(u_fb, u - ref[0], rtol=1e-13, atol=1e-15)  # compensate: no feed-forward
    torch.testing.assert_close(new["integral"], state["integral"] + e * 2e-3, rtol=1e-15, atol=0)
    assert torch.equal(new_fb["integral"], new["integral"])


def test_output_limit_clamps_and_freezes_the_integral():
    ctrl = _controller(output_limit=0.05)
    ref, meas, state = _random_step(B=40)
    with torch.no_grad():
        u, new, _ = ctrl(state, ref, meas)
    e = ref[0] - meas[0]
    high, low = u >= 0.05, u <= -0.05
    assert bool(torch.all(u.abs() <= 0.05)) and bool(high.any()) and bool(low.any())
    frozen = (high & (e > 0)) | (low & (e < 0))
    assert bool(frozen.any()) and bool((~frozen).any())
    expected = torch.where(frozen, state["integral"], state["integral"] + e * 2e-3)
    torch.testing.assert_close(new["integral"], expected, rtol=1e-15, atol=0)


@pytest.mark.parametrize("batch_shape", [(), (1,), (3,), (2, 3)])
def test_batch_shapes_equal_a_loop(batch_shape):
    ctrl = _controller(feedforward="position")
    ref, meas, state = _random_step(B=int(np.prod(batch_shape)) if batch_shape else 1)
    shape = (*batch_shape, 2)
    ref_b, meas_b = tuple(r.reshape(shape) for r in ref), tuple(m.reshape(shape) for m in meas)
    with torch.no_grad():
        u, new, info = ctrl({"integral": state["integral"].reshape(shape)}, ref_b, meas_b)
        for b in range(ref[0].shape[0]):
            u_1, new_1, info_1 = ctrl({"integral": state["integral"][b]}, tuple(r[b] for r in ref),
                                      tuple(m[b] for m in meas))
            assert torch.equal(u.reshape(-1, 2)[b], u_1) and torch.equal(new["integral"].reshape(-1, 2)[b],
                                                                         new_1["integral"])
            assert all(torch.equal(info[k].reshape(-1, 2)[b], info_1[k]) for k in info_1)
    assert u.shape == shape and all(v.shape == shape for v in info.values())
    assert ctrl.init_state(batch_shape)["integral"].shape == shape


def test_float32_follows_float64():
    ctrl = _controller("paper", feedforward="position")
    ref, meas, state = _random_step()
    f32 = lambda xs: tuple(x.float() for x in xs)  # noqa: E731
    with torch.no_grad():
        u64, _, info64 = ctrl(state, ref, meas)
        u32, new32, info32 = ctrl({"integral": state["integral"].float()}, f32(ref), f32(meas))
    assert u32.dtype == new32["integral"].dtype == info32["Kp"].dtype == torch.float32
    torch.testing.assert_close(u32, u64.float(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(info32["Ki"], info64["Ki"].float(), rtol=1e-5, atol=1e-6)


def test_traces_into_one_graph_under_torch_compile():
    """No Python-side branching on data: dynamo traces a step without a graph break (fullgraph=True)."""
    ctrl = _controller("paper", feedforward="position", output_limit=0.5)
    ref, meas, state = _random_step()
    torch._dynamo.reset()
    compiled = torch.compile(ctrl, backend="eager", fullgraph=True)
    with torch.no_grad():
        u, new, info = compiled(state, ref, meas)
        u_ref, new_ref, info_ref = ctrl(state, ref, meas)
    torch.testing.assert_close(u, u_ref, rtol=1e-15, atol=0)
    torch.testing.assert_close(info["Ki"], info_ref["Ki"], rtol=1e-15, atol=0)


# ---------------------------------------------------------------------------------------------
# The incremental integral (z = ∫ K_i e dt)
# ---------------------------------------------------------------------------------------------
def test_incremental_state_is_the_sum_of_ki_e_dt_and_u_carries_it_unscaled():
    """Along random errors: z_{k+1} = z_k + K_i(e_k, ė_k) e_k T (summed here), u_k = q_d + K_p e + z_k + K_d ė."""
    ctrl = _controller(feedforward="position", integral="incremental", integral_limit=math.inf)
    gen = torch.Generator().manual_seed(3)
    state, z = ctrl.init_state((4,)), torch.zeros(4, 2, dtype=F64)
    for _ in range(30):
        q_d, qd_d = torch.randn(4, 2, generator=gen, dtype=F64), torch.randn(4, 2, generator=gen, dtype=F64)
        q = q_d - 0.05 * torch.randn(4, 2, generator=gen, dtype=F64)
        qd = qd_d - 0.5 * torch.randn(4, 2, generator=gen, dtype=F64)
        with torch.no_grad():
            u, state, info = ctrl(state, (q_d, qd_d, torch.zeros_like(q)), (q, qd))
        e, ed = q_d - q, qd_d - qd
        kp, ki, kd, _ = _gains(ctrl, e, ed)
        torch.testing.assert_close(u, q_d + kp * e + z + kd * ed, rtol=1e-13, atol=1e-14)
        assert torch.equal(info["Ki"], ki)
        z = z + ki * e * 2e-3
        torch.testing.assert_close(state["integral"], z, rtol=1e-13, atol=1e-16)


def test_incremental_and_positional_agree_while_the_gains_hold_and_differ_by_the_hidden_term_when_they_move():
    """In one saturated corner only (PB, PB) fires: both forms give K_i ∫e. Moving the error to the ZO row changes
    K_i; the positional u then jumps by ΔK_i ∫e (the hidden gain), the incremental one does not (bumpless)."""
    inc = _controller(integral="incremental", integral_limit=math.inf)
    pos = _controller(integral="positional", integral_limit=math.inf)
    corner_e, corner_ed = torch.tensor([[0.2, 0.3]], dtype=F64), torch.tensor([[2.0, 3.0]], dtype=F64)  # > e_M, ė_M
    si, sp = inc.init_state((1,)), pos.init_state((1,))
    with torch.no_grad():
        for _ in range(20):
            ui, si, _ = inc.compensate(si, corner_e, corner_ed)
            up, sp, _ = pos.compensate(sp, corner_e, corner_ed)
        torch.testing.assert_close(ui, up, rtol=1e-13, atol=0)
        _, ki_corner, _, _ = inc.scheduled_gains(corner_e, corner_ed)
        torch.testing.assert_close(si["integral"], ki_corner * sp["integral"], rtol=1e-13, atol=0)
        small = torch.full((1, 2), 1e-12, dtype=F64)  # the ZO row: the rules' K_i changes here
        _, ki_zero, _, _ = inc.scheduled_gains(small, small)
        ui, _, _ = inc.compensate(si, small, small)
        up, _, _ = pos.compensate(sp, small, small)
    assert bool(torch.all((ki_zero - ki_corner).abs() > 1.0))  # the scheduling moved K_i
    torch.testing.assert_close(ui, si["integral"], rtol=1e-9, atol=1e-12)  # the integral part did not jump
    torch.testing.assert_close(up - ui, (ki_zero - ki_corner) * sp["integral"], rtol=1e-9, atol=1e-12)


def test_incremental_state_is_clamped_at_the_weakest_integral_gains_reach():
    ctrl = _controller(integral="incremental", integral_limit=0.01)
    kp_min, _, _, kd_max = ctrl.ranges.detach()
    bound = 0.01 * kp_min**2 / (5.0 * kd_max)  # max α = 5
    torch.testing.assert_close(ctrl.integral_gain_floor.detach(), kp_min**2 / (5.0 * kd_max), rtol=1e-15, atol=0)
    state, e = ctrl.init_state((2,)), torch.tensor([[0.3, 0.3], [-0.3, -0.3]], dtype=F64)
    with torch.no_grad():
        for _ in range(200):
            _, state, _ = ctrl.compensate(state, e, torch.zeros_like(e))
    torch.testing.assert_close(state["integral"], torch.stack([bound, -bound]), rtol=1e-15, atol=0)


def test_the_configured_form_has_a_bounded_training_gradient_where_the_papers_overflows(table2_servo, two_link):
    """The conf/controller/fgs_pid.yaml ranges, full BPTT through 1 s of 0.5 rad steps on the Table 2 servo
    (training's RK4 at 2 ms): the positional law's gradient overflows (1e43-1e57 on stage 2's batches), the
    incremental one's is bounded (0.002-0.26 there)."""
    section = yaml.safe_load((CONF / "controller" / "fgs_pid.yaml").read_text())
    assert section["integral"] == "incremental"
    t = time_grid(1.0, 2e-3)
    ref = step(t, batch=1, dof=2, amplitude=[0.5, -0.4], start=0.1)
    norms = {}
    for form in ("incremental", "positional"):
        ctrl = build_fgs_pid({**section, "integral": form}, two_link, "servo", 2e-3, kd_max=0.174)
        run = simulate(table2_servo, ctrl, ref, dt=2e-3, control_dt=2e-3, integrator="rk4", check_finite=False)
        grads = torch.autograd.grad(run.error.pow(2).mean(), list(ctrl.parameters()))
        norms[form] = float(torch.cat([g.flatten() for g in grads]).norm())
    print(f"[measured] full-BPTT gradient norm: {norms}")
    assert norms["incremental"] < 10.0
    assert not norms["positional"] < 1e6  # inf or NaN count as overflowed


# ---------------------------------------------------------------------------------------------
# Closed loop
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def table2_servo(two_link):
    """The paper's Table 2 servo plant (conf/plant/paper_table2.yaml) on two_link."""
    return make_plant(two_link, mode="servo", friction=("viscous", "stribeck"), friction_eps=0.02,
                      stribeck_velocity=0.05, servo=ServoLoop(kp=10.0, ka=1.2, kv=2.5, voltage_limit=12.0))


def _sine(seconds, amplitude=math.radians(1.0)):
    return sine(time_grid(seconds, 2e-3), batch=1, dof=2, amplitude=amplitude, omega=1.0)  # paper case 1


def _run(plant, ctrl, ref, **kw):
    return simulate(plant, ctrl, ref, dt=1e-3, control_dt=2e-3, integrator="semi_implicit", **kw)


def test_far_ranges_are_the_fixed_pid_in_closed_loop(table2_servo):
    """e_M, ė_M ≫ the errors: only (ZO, ZO) fires, so the loop is PID(K_p,max, K_p,max²/(3 K_d,max), K_d,max)."""
    fgs = FuzzyGainPID((2.0, 3.0), (0.1, 0.2), error_scale=1e9, rate_scale=1e9, dof=2, feedforward="position",
                       integral_limit=1.0, dt=2e-3)
    kp, kd = (float(fgs.ranges.detach()[i, 0]) for i in (1, 3))
    pid = TunablePID(kp, kp**2 / (3 * kd), kd, dof=2, feedforward="position", integral_limit=1.0, dt=2e-3)
    ref = _sine(0.4)
    with torch.no_grad():
        a, b = _run(table2_servo, fgs, ref), _run(table2_servo, pid, ref)
    assert float(a.error.abs().max()) > 1e-3  # the loop has something to correct
    torch.testing.assert_close(a.q, b.q, rtol=0, atol=1e-9)  # the other rules fire at ~1e-10
    torch.testing.assert_close(a.u, b.u, rtol=0, atol=1e-9)


def test_tracks_the_case1_sine_on_the_table2_servo(table2_servo, two_link):
    section = yaml.safe_load((CONF / "controller" / "fgs_pid.yaml").read_text())
    ctrl = build_fgs_pid(section, two_link, "servo", 2e-3)
    ref = _sine(2.0)
    with torch.no_grad():
        run = _run(table2_servo, ctrl, ref)
        open_loop = PID(0.0, dof=2, dt=2e-3, feedforward="position")  # u = q_d: the servo alone
        servo_alone = _run(table2_servo, open_loop, _sine(0.5))  # it sags under gravity within 0.2 s and stays
    late = slice(len(ref.t) // 2, None)  # the second second, after the sag under gravity is taken up
    err, alone = run.error.abs(), servo_alone.error[len(servo_alone.t) // 2:].abs()
    print(f"[measured] max |e| {err.amax((0, 1)).tolist()}, second second {err[late].amax((0, 1)).tolist()}, "
          f"servo alone {alone.amax((0, 1)).tolist()} rad")
    assert float(err.max()) < 0.05  # the start: the servo sags 0.03 rad under gravity before the integral acts
    assert float(err[late].max()) < 0.01  # < 0.6 of the 1° amplitude; measured 2.2e-3 and 3.5e-3
    assert bool(torch.all(err[late].amax((0, 1)) < 0.2 * alone.amax((0, 1))))
    assert bool(torch.all(run.info["Kp"] >= 2.0 - 1e-12)) and bool(torch.all(run.info["Kp"] <= 3.0 + 1e-12))


@pytest.mark.parametrize("defuzzification", ["singleton", "paper"])
def test_every_parameter_gets_a_gradient_through_a_closed_loop(table2_servo, defuzzification):
    ctrl = FuzzyGainPID((1.5, 3.0), (0.05, 0.2), error_scale=0.02, rate_scale=0.2, dof=2, feedforward="position",
                        integral_limit=1.0, defuzzification=defuzzification, dt=2e-3)
    ref = _sine(0.1, amplitude=0.05)
    q0 = ref.q[0] + torch.tensor([[0.015, -0.01]], dtype=F64)  # start off the reference: errors across the sets
    run = _run(table2_servo, ctrl, ref, q0=q0)
    loss = run.error.pow(2).mean()
    loss.backward()
    for name, p in ctrl.named_parameters():
        assert p.grad is not None and bool(torch.all(torch.isfinite(p.grad))), (name, p.grad)
        assert bool(torch.all(p.grad != 0)), (name, p.grad)


# ---------------------------------------------------------------------------------------------
# Saving, building, refusing
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("defuzzification", ["singleton", "paper"])
def test_checkpoint_round_trip_gives_bitwise_the_same_outputs(defuzzification):
    ctrl = _controller(defuzzification, feedforward="position", output_limit=0.3)
    with torch.no_grad():  # trained-looking weights, not the constructor's
        g = torch.Generator().manual_seed(3)
        for p in ctrl.parameters():
            p.mul_(1 + 0.3 * torch.rand(p.shape, generator=g, dtype=F64))
    buffer = io.BytesIO()
    torch.save(controller_to_dict(ctrl), buffer)
    buffer.seek(0)
    data = torch.load(buffer, weights_only=True)
    assert data["kind"] == "fgs_pid" and set(data["state_dict"]) == {"gain_weight", "scale_weight"}
    back = controller_from_dict(data, kind="fgs_pid", dof=2)
    assert type(back) is FuzzyGainPID and back.model_args() == ctrl.model_args()
    state_a, state_b = ctrl.init_state((5,)), back.init_state((5,))
    with torch.no_grad():
        for k in range(10):
            ref, meas, _ = _random_step(seed=10 + k)
            (u_a, state_a, info_a), (u_b, state_b, info_b) = ctrl(state_a, ref, meas), back(state_b, ref, meas)
            assert torch.equal(u_a, u_b) and torch.equal(state_a["integral"], state_b["integral"])
            assert all(torch.equal(info_a[key], info_b[key]) for key in info_a)
    with pytest.raises(ValueError, match="fgs_pid controller is for 2 joints, but the robot has 3"):
        controller_from_dict(data, kind="fgs_pid", dof=3)
    data["model_args"]["defuzzification"] = "centroid"
    with pytest.raises(ValueError, match='unknown defuzzification "centroid"'):
        controller_from_dict(data)


def test_yaml_section_builds_the_ranges_it_states(two_link):
    section = yaml.safe_load((CONF / "controller" / "fgs_pid.yaml").read_text())
    assert section["name"] == "fgs_pid"
    inertia = dynamics.mass_matrix(two_link, torch.zeros(2, dtype=F64)).diagonal()
    for mode, feedback_only, scale, feedforward in (("servo", False, 1.0, "position"), ("servo", True, 1.0, "none"),
                                                    ("torque", False, inertia, "none"),
                                                    ("torque", True, 1.0, "none")):
        ctrl = build_fgs_pid(section, two_link, mode, 2e-3, feedback_only=feedback_only)
        g = section["gains"][mode]
        stated = torch.tensor([g["kp_min"], g["kp_max"], g["kd_min"], g["kd_max"]], dtype=F64)[:, None] * scale
        torch.testing.assert_close(ctrl.ranges.detach(), stated.expand(4, 2), rtol=1e-14, atol=1e-15)
        torch.testing.assert_close(ctrl.scales.detach(), torch.tensor(
            [[section["error_scale"]] * 2, [section["rate_scale"]] * 2], dtype=F64), rtol=1e-14, atol=0)
        assert (ctrl.feedforward, ctrl.dt, ctrl.integral_limit) == (feedforward, 2e-3, section["integral_limit"])
        assert ctrl.defuzzification == section["defuzzification"]


@pytest.mark.parametrize("kwargs, message", [
    ({"kp": (2.0, 1.0)}, r"kp max must be >= its min"),
    ({"kp": (-1.0, 1.0)}, r"kp min must be >= 0"),
    ({"kd": (0.0, 1.0)}, r"kd min must be > 1e-09"),
    ({"kd": (0.1,)}, r"kd must be a pair \(min, max\)"),
    ({"kp": ([1.0, 2.0, 3.0], 4.0)}, r"kp min must be a finite number or 2 finite values"),
    ({"error_scale": 0.0}, r"error_scale must be > 1e-09"),
    ({"rate_scale": math.nan}, r"rate_scale must be a finite number"),
    ({"dof": 0}, r"dof must be a positive integer"),
    ({"dt": -1.0}, r"control period dt must be a positive number"),
    ({"feedforward": "velocity"}, r'unknown feedforward "velocity"; choose one of none, position'),
    ({"defuzzification": "centroid"}, r'unknown defuzzification "centroid"; choose one of singleton, paper'),
    ({"integral_limit": 0.0}, r"integral_limit must be > 0"),
    ({"output_limit": -1.0}, r"output_limit must be > 0 or None"),
    ({"integral": "velocity"}, r'unknown integral "velocity"; choose one of positional, incremental'),
])
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        _controller(**kwargs)
