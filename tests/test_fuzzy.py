"""FN-GS fuzzy-neural gain scheduler (eq. 18-30, Table 1, SPEC §5): normalisation and positivity
for any inputs/weights (hypothesis), reduction to a PID when the memberships coincide, the
Table 1 masks, an independent numpy implementation of eq. 18-30, serialization round trips,
figures and input validation."""

from __future__ import annotations

import copy
import io
import math

import matplotlib
import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fnn_torch.control.controllers import PID
from fnn_torch.control.fuzzy import FNGS, MEMBERSHIP_FUNCTIONS, TABLE1_RULES, rule_masks
from fnn_torch.eval.figures import plot_control_surface, plot_gain_maps, plot_membership_functions
from fnn_torch.run.serialization import controller_from_dict, controller_to_dict

F64 = torch.float64
FAMILIES = sorted(MEMBERSHIP_FUNCTIONS)
SETTINGS = settings(max_examples=40, deadline=None)

# Table 1 written out independently: rule i = 3 i1 + i2, i1 the e_p set, i2 the e_v set, (NB, S, PB)
P_RULES = (0, 2, 6, 8)  # both errors big: P
PD_RULES = (1, 3, 5, 7)  # exactly one big: PD
PID_RULES = (4,)  # both small: PID


def f64(x):
    """x as a float64 tensor."""
    return torch.as_tensor(x, dtype=F64)


def errors_strategy(dof: int, bound: float):
    return st.lists(st.floats(-bound, bound, allow_nan=False), min_size=2 * dof, max_size=2 * dof)


def signed_weights(size: int, bound: float = 5.0):
    return st.lists(st.floats(-bound, bound, allow_nan=False), min_size=size, max_size=size)


# -- normalisation and positivity (hypothesis) -----------------------------------------------------
@pytest.mark.parametrize("membership", FAMILIES)
@SETTINGS
@given(errs=errors_strategy(2, 5.0), centers=signed_weights(12, 2.0),
       width_weight=st.lists(st.floats(0.55, 1.4), min_size=12, max_size=12))
def test_strengths_sum_to_one_random_memberships(membership, errs, centers, width_weight):
    """Random centres and widths (0.3..2 scale units), errors within ±5 scale units."""
    f = FNGS(2, membership=membership, error_scale=[0.01, 0.02], rate_scale=[0.1, 0.3], dt=2e-3)
    with torch.no_grad():
        f.centers.copy_(f64(centers).reshape(2, 2, 3))
        f.width_weight.copy_(f64(width_weight).reshape(2, 2, 3))
    e = f64(errs).reshape(2, 2)
    e_p, e_v = e[0] * f.scales[:, 0], e[1] * f.scales[:, 1]
    mu_bar = f.strengths(e_p, e_v)
    assert mu_bar.shape == (2, 9)
    assert torch.all(mu_bar >= 0)
    torch.testing.assert_close(mu_bar.sum(-1), torch.ones(2, dtype=F64), rtol=0, atol=1e-12)


def _check_huge(membership, errs):
    f = FNGS(2, membership=membership, kp=2.0, ki=1.0, kv=0.5, dt=2e-3)
    e = f64(errs).reshape(2, 2)
    mu_bar = f.strengths(e[0], e[1])
    assert torch.isfinite(mu_bar).all() and torch.all(mu_bar >= 0)
    torch.testing.assert_close(mu_bar.sum(-1), torch.ones(2, dtype=F64), rtol=0, atol=1e-9)
    Kp, Ki, Kv, _ = f.scheduled_gains(e[0], e[1])
    # every rule has k_p = 2, so K_p = Σ μ̄_i k_p = 2 whatever the errors (eq. 30)
    torch.testing.assert_close(Kp, torch.full((2,), 2.0, dtype=F64), rtol=1e-9, atol=0)


@pytest.mark.parametrize("membership", [m for m in FAMILIES if m != "gaussian"])
@SETTINGS
@given(errs=errors_strategy(2, 1e9))
@example(errs=[1e9, -1e9, 3e5, -7.0])
def test_strengths_sum_to_one_for_huge_errors(membership, errs):
    """Errors up to 1e9 rad (1e11 scale units), far outside every membership function."""
    _check_huge(membership, errs)


@SETTINGS
@given(errs=errors_strategy(2, 1e9))
@example(errs=[0.3, 0.0, 0.0, 0.0])
def test_gaussian_strengths_sum_to_one_for_huge_errors(errs):
    _check_huge("gaussian", errs)


def test_gaussian_step_sized_error_gets_feedback():
    """Paper case 3 is a 0.5 rad step: with the default scales the FN-GS must still push back."""
    f = FNGS(1, kp=100.0, kv=10.0, dt=2e-3)
    with torch.no_grad():
        u, _, info = f.compensate(f.init_state(), f64([0.3]), f64([0.0]))
    assert float(info["strengths"].sum()) == pytest.approx(1.0)
    assert float(u[0]) == pytest.approx(30.0, rel=1e-6)  # every rule has k_p = 100


@pytest.mark.parametrize("membership", FAMILIES)
@pytest.mark.parametrize("use_table1", [True, False])
@settings(max_examples=15, deadline=None)
@given(gains=signed_weights(2 * 3 * 9, 10.0), errs=errors_strategy(2, 0.05))
def test_scheduled_gains_nonnegative_for_any_weights(membership, use_table1, gains, errs):
    f = FNGS(2, membership=membership, use_table1=use_table1, dt=2e-3)
    with torch.no_grad():
        f.gain_weight.copy_(f64(gains).reshape(2, 3, 9))
    assert torch.all(f.rule_gains >= 0)
    e = f64(errs).reshape(2, 2)
    Kp, Ki, Kv, _ = f.scheduled_gains(e[0], e[1])
    for K, row in zip((Kp, Ki, Kv), range(3)):
        assert torch.all(K >= 0)
        assert torch.all(K <= f.rule_gains[:, row].max(-1).values * (1 + 1e-12))  # a convex combination


@SETTINGS
@given(width_weight=signed_weights(2 * 2 * 3, 10.0), min_width=st.floats(1e-6, 1.0))
def test_widths_positive_for_any_width_weight(width_weight, min_width):
    f = FNGS(2, min_width=min_width, width=2.0, dt=2e-3)
    with torch.no_grad():
        f.width_weight.copy_(f64(width_weight).reshape(2, 2, 3))
    assert torch.all(f.widths >= min_width) and torch.all(f.widths > 0)


def test_initial_width_and_gains_are_as_requested():
    f = FNGS(2, width=0.5, kp=[4.0, 9.0], ki=1.0, kv=[[float(i) for i in range(9)]] * 2, use_table1=False, dt=2e-3)
    torch.testing.assert_close(f.widths, torch.full((2, 2, 3), 0.5, dtype=F64), rtol=1e-12, atol=0)
    torch.testing.assert_close(f.rule_gains[:, 0], f64([[4.0] * 9, [9.0] * 9]), rtol=1e-12, atol=0)
    torch.testing.assert_close(f.rule_gains[:, 2], f64([list(range(9))] * 2), rtol=1e-12, atol=1e-15)


def test_width_below_min_width_is_refused():
    with pytest.raises(ValueError, match=r"membership width must be > min_width = 0.001, got 0.0001"):
        FNGS(1, width=1e-4, dt=2e-3)


# -- reduction to PID when all memberships coincide --------------------------------------------------
def identical_memberships(f: FNGS, c_p: float = 0.4, c_v: float = -0.2) -> None:
    """Same centre (per input) and same width for NB, S, PB: every A_i1(e_p) is the same number, every
    A_i2(e_v) too, so all nine μ_i are equal and μ̄_i = 1/9 whatever the errors."""
    with torch.no_grad():
        f.centers[:, 0, :] = c_p
        f.centers[:, 1, :] = c_v
        f.width_weight.fill_(0.8)


def error_sequence(steps: int, dof: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q_d = 0.01 * torch.randn(steps, dof, generator=g, dtype=F64)
    qd_d = 0.1 * torch.randn(steps, dof, generator=g, dtype=F64)
    q = 0.01 * torch.randn(steps, dof, generator=g, dtype=F64)
    qd = 0.1 * torch.randn(steps, dof, generator=g, dtype=F64)
    return q_d, qd_d, q, qd


def run_pair(a, b, steps: int = 8, dof: int = 2):
    q_d, qd_d, q, qd = error_sequence(steps, dof)
    sa, sb = a.init_state(), b.init_state()
    for k in range(steps):
        ref, meas = (q_d[k], qd_d[k], torch.zeros(dof, dtype=F64)), (q[k], qd[k])
        ua, sa, info_a = a(sa, ref, meas)
        ub, sb, _ = b(sb, ref, meas)
        torch.testing.assert_close(ua, ub, rtol=1e-13, atol=1e-15)
        torch.testing.assert_close(sa["integral"], sb["integral"], rtol=1e-13, atol=1e-15)
    assert float(sa["integral"].abs().min()) > 0  # the integral really took part
    return info_a


@pytest.mark.parametrize("membership", FAMILIES)
def test_identical_memberships_without_table1_is_a_pid(membership):
    kp, ki, kv = [3.0, 5.0], [2.0, 40.0], [0.5, 1.5]
    f = FNGS(2, kp=kp, ki=ki, kv=kv, use_table1=False, membership=membership, dt=0.01)
    identical_memberships(f)
    info = run_pair(f, PID(kp, ki, kv, dt=0.01))
    torch.testing.assert_close(info["strengths"], torch.full((18,), 1 / 9, dtype=F64), rtol=1e-13, atol=0)


@pytest.mark.parametrize("membership", FAMILIES)
def test_identical_memberships_with_table1_is_a_pid_with_masked_gains(membership):
    """With μ̄_i = 1/9 the scheduled gains of eq. 30 are K = (1/9) Σ_i mask_i k: every rule has the P
    term (9/9 k_p), only the S-S rule has the I term (1/9 k_i), and the four PD rules plus the PID
    rule have the D term (5/9 k_v). So FN-GS = PID(k_p, k_i/9, 5 k_v/9)."""
    kp, ki, kv = [3.0, 5.0], [2.0, 40.0], [0.5, 1.5]
    f = FNGS(2, kp=kp, ki=ki, kv=kv, use_table1=True, membership=membership, dt=0.01)
    identical_memberships(f)
    pid = PID(kp, [k / 9 for k in ki], [5 * k / 9 for k in kv], dt=0.01)
    info = run_pair(f, pid)
    torch.testing.assert_close(info["Ki"], f64(ki) / 9, rtol=1e-13, atol=0)
    torch.testing.assert_close(info["Kv"], 5 * f64(kv) / 9, rtol=1e-13, atol=0)


# -- Table 1 -----------------------------------------------------------------------------------------
def test_rule_masks_are_table1():
    assert TABLE1_RULES == (("P", "PD", "P"), ("PD", "PID", "PD"), ("P", "PD", "P"))
    masks = rule_masks()
    assert masks.shape == (3, 9)
    expected = np.zeros((3, 9))
    expected[0, :] = 1  # every rule has P
    expected[1, list(PID_RULES)] = 1
    expected[2, list(PD_RULES + PID_RULES)] = 1
    np.testing.assert_array_equal(masks.numpy(), expected)
    f = FNGS(1, kp=1.0, ki=1.0, kv=1.0, dt=2e-3)
    for i in P_RULES:  # a P rule never produces I or D action
        assert float(f.rule_gains[0, 1, i].detach()) == 0 and float(f.rule_gains[0, 2, i].detach()) == 0
    torch.testing.assert_close(FNGS(1, use_table1=False, dt=2e-3).masks, torch.ones(3, 9, dtype=F64))


@pytest.mark.parametrize("membership", FAMILIES)
def test_huge_i_d_gains_on_p_rules_change_nothing(membership):
    base = FNGS(1, kp=4.0, ki=2.0, kv=1.0, membership=membership, dt=0.01)
    huge_gains = torch.tensor([[4.0] * 9, [2.0] * 9, [1.0] * 9], dtype=F64)
    huge_gains[1:, list(P_RULES)] = 1e9
    huge = FNGS(1, kp=huge_gains[0:1], ki=huge_gains[1:2], kv=huge_gains[2:3], membership=membership, dt=0.01)
    unmasked = FNGS(1, kp=huge_gains[0:1], ki=huge_gains[1:2], kv=huge_gains[2:3], membership=membership, dt=0.01,
                    use_table1=False)
    # the four corners (both errors big, only P rules fire), then points anywhere
    corners = [(s * 4 * 0.01, r * 4 * 0.1) for s in (-1, 1) for r in (-1, 1)]
    points = corners + [(0.003, -0.05), (0.0, 0.0), (-0.02, 0.02)]
    sb, sh = base.init_state(), huge.init_state()
    for _ in range(2):  # twice, so the integral is nonzero the second time
        for ep, ev in points:
            ub, sb, ib = base.compensate(sb, f64([ep]), f64([ev]))
            uh, sh, ih = huge.compensate(sh, f64([ep]), f64([ev]))
            assert torch.equal(ub, uh) and torch.equal(ib["Ki"], ih["Ki"]) and torch.equal(ib["Kv"], ih["Kv"])
    # without the masks the same gains do act in a corner (the comparison above is not vacuous)
    u_unmasked, _, _ = unmasked.compensate(sh, f64([0.04]), f64([0.4]))
    u_masked, _, _ = huge.compensate(sh, f64([0.04]), f64([0.4]))
    assert abs(float((u_unmasked - u_masked).detach())) > 1.0


@pytest.mark.parametrize("membership, x, width", [("gaussian", 4.0, 0.5), ("bell", 1.0, 0.1), ("triangular", 1.0, 0.5)])
@torch.no_grad()
def test_corner_rules_give_pure_p(membership, x, width):
    """Both errors big (x scale units out, where the S set has died off): the corner rule dominates and
    the scheduled law is a pure P, K_i ≈ K_v ≈ 0 although every rule has k_i = k_v = 1."""
    f = FNGS(1, kp=3.0, ki=1.0, kv=1.0, membership=membership, width=width, dt=2e-3)
    integral = f64([0.7])
    for s in (-1, 1):
        for r in (-1, 1):
            ep, ev = s * x * 0.01, r * x * 0.1
            u, _, info = f.compensate({"integral": integral}, f64([ep]), f64([ev]))
            corner = 3 * (0 if s < 0 else 2) + (0 if r < 0 else 2)
            assert corner in P_RULES and float(info["strengths"][corner]) > 0.99
            Kp, Ki, Kv = (float(info[k][0]) for k in ("Kp", "Ki", "Kv"))
            assert Ki < 1e-4 and Kv < 1e-3, (Ki, Kv)
            assert Kp == pytest.approx(3.0, rel=1e-12)
            assert float(u[0]) == pytest.approx(Kp * ep + Ki * 0.7 + Kv * ev, rel=1e-12)
            assert abs(float(u[0]) - 3.0 * ep) < 1e-3 * 0.7 + 1e-3 * abs(ev)
    if membership == "gaussian":  # A_S(4)/A_PB(4) = exp(-32)/exp(-18) = exp(-14) ~ 8e-7: essentially exact
        _, _, info = f.compensate({"integral": integral}, f64([0.04]), f64([0.4]))
        assert float(info["Ki"][0]) < 1e-11 and float(info["Kv"][0]) < 5e-6


# -- an independent implementation of eq. 18-30 ------------------------------------------------------
def hand_fngs(e_p, e_v, integral, centers, width_weight, gain_weight, scales, min_width, membership="gaussian"):
    """Plain numpy, one joint at a time, loops over rules. Returns u, K_p, K_i, K_v, μ̄ (9,)."""
    table = {i: "P" for i in P_RULES} | {i: "PD" for i in PD_RULES} | {i: "PID" for i in PID_RULES}
    x = (e_p / scales[0], e_v / scales[1])  # layer A
    A = np.zeros((2, 3))
    for inp in range(2):  # layer B
        for s in range(3):
            c, sigma = centers[inp, s], width_weight[inp, s] ** 2 + min_width
            z = (x[inp] - c) / sigma
            if membership == "gaussian":
                A[inp, s] = math.exp(-0.5 * z * z)
            elif membership == "bell":
                A[inp, s] = 1.0 / (1.0 + z ** 4)
            else:
                A[inp, s] = max(0.0, 1.0 - abs(z)) + 1e-6
    mu = np.array([A[0, i1] * A[1, i2] for i1 in range(3) for i2 in range(3)])  # eq. 18
    mu_bar = mu / mu.sum()  # eq. 19
    u = Kp = Ki = Kv = 0.0
    for i in range(9):  # layer D, eq. 22/24/27 with Table 1, k = w² (eq. 29)
        kp = gain_weight[0, i] ** 2
        ki = gain_weight[1, i] ** 2 if "I" in table[i] else 0.0
        kv = gain_weight[2, i] ** 2 if "D" in table[i] else 0.0
        f_i = ki * integral + kp * e_p + kv * e_v
        u += mu_bar[i] * f_i  # eq. 26
        Kp, Ki, Kv = Kp + mu_bar[i] * kp, Ki + mu_bar[i] * ki, Kv + mu_bar[i] * kv  # eq. 30
    return u, Kp, Ki, Kv, mu_bar


@pytest.mark.parametrize("membership", FAMILIES)
def test_matches_hand_computation_of_eq18_30(membership):
    dof, dt, min_width = 2, 0.005, 1e-3
    f = FNGS(dof, membership=membership, error_scale=[0.01, 0.03], rate_scale=[0.1, 0.2], dt=dt, min_width=min_width)
    rng = np.random.default_rng(4)
    centers = np.sort(rng.uniform(-1.5, 1.5, (dof, 2, 3)), -1)
    width_weight = rng.uniform(0.6, 1.2, (dof, 2, 3)) * rng.choice([-1, 1], (dof, 2, 3))
    gain_weight = rng.normal(0, 2, (dof, 3, 9))
    with torch.no_grad():
        f.centers.copy_(f64(centers))
        f.width_weight.copy_(f64(width_weight))
        f.gain_weight.copy_(f64(gain_weight))
    scales = f.scales.numpy()
    errors = [((0.004, -0.02), (0.05, 0.1)), ((-0.012, 0.03), (-0.2, 0.0)), ((0.0, 0.0), (0.0, 0.0)),
              ((0.02, -0.05), (-0.03, 0.35)), ((-0.001, 0.01), (0.15, -0.1))]
    state, integral = f.init_state(), np.zeros(dof)
    for ep, ev in errors:
        with torch.no_grad():
            u, state, info = f.compensate(state, f64(ep), f64(ev))
        for j in range(dof):
            hu, hKp, hKi, hKv, hmu = hand_fngs(ep[j], ev[j], integral[j], centers[j], width_weight[j], gain_weight[j],
                                              scales[j], min_width, membership)
            assert float(u[j]) == pytest.approx(hu, rel=1e-12, abs=1e-14)
            assert float(info["Kp"][j]) == pytest.approx(hKp, rel=1e-12)
            assert float(info["Ki"][j]) == pytest.approx(hKi, rel=1e-12)
            assert float(info["Kv"][j]) == pytest.approx(hKv, rel=1e-12)
            np.testing.assert_allclose(info["strengths"][9 * j:9 * j + 9].numpy(), hmu, rtol=1e-12, atol=1e-15)
            # u_FN = K_p e_p + K_i ∫e_p + K_v e_v exactly (eq. 30)
            assert hu == pytest.approx(hKp * ep[j] + hKi * integral[j] + hKv * ev[j], rel=1e-12, abs=1e-15)
        integral = integral + np.array(ep) * dt  # the state after the step: ∫e_p += e_p T_c
        np.testing.assert_allclose(state["integral"].numpy(), integral, rtol=1e-14, atol=1e-18)
    assert np.abs(integral).max() > 0


def test_batched_shapes_and_controller_interface():
    f = FNGS(2, kp=1.0, ki=0.5, kv=0.2, dt=2e-3)
    state = f.init_state((4, 3))
    assert state["integral"].shape == (4, 3, 2)
    z = torch.zeros(4, 3, 2, dtype=F64)
    ref, meas = (z + 0.01, z, z), (z, z + 0.02)
    u, state, info = f(state, ref, meas)
    assert u.shape == (4, 3, 2) and info["strengths"].shape == (4, 3, 18)
    assert info["Kp"].shape == info["Ki"].shape == info["Kv"].shape == (4, 3, 2)
    u2, _, _ = f.compensate(f.init_state((4, 3)), z + 0.01, z - 0.02)
    torch.testing.assert_close(u, u2)


@torch.no_grad()
def test_integral_anti_windup_clamp_and_conditional_integration():
    f = FNGS(1, kp=1.0, ki=1.0, dt=0.1, integral_limit=0.05)
    state = f.init_state()
    for _ in range(20):
        _, state, _ = f.compensate(state, f64([0.01]), f64([0.0]))
    assert float(state["integral"][0]) == pytest.approx(0.02)  # 20 × 0.01 × 0.1, under the limit
    for _ in range(50):
        _, state, _ = f.compensate(state, f64([0.01]), f64([0.0]))
    assert float(state["integral"][0]) == pytest.approx(0.05)
    g = FNGS(1, kp=100.0, ki=1.0, dt=0.1, output_limit=0.5)
    s = g.init_state()
    u, s, _ = g.compensate(s, f64([0.01]), f64([0.0]))  # u = 1 > 0.5: saturated high, e > 0 -> frozen
    assert float(u[0]) == 0.5 and float(s["integral"][0]) == 0.0
    _, s, _ = g.compensate(s, f64([-0.001]), f64([0.0]))  # unsaturated: integrates
    assert float(s["integral"][0]) == pytest.approx(-1e-4)


# -- serialization ------------------------------------------------------------------------------------
def roundtrip(module, tmp_path=None):
    data = controller_to_dict(module)
    if tmp_path is None:
        buf = io.BytesIO()
        torch.save(data, buf)
        buf.seek(0)
        return controller_from_dict(torch.load(buf, weights_only=True))
    path = tmp_path / "fngs.pt"
    torch.save(data, path)
    return controller_from_dict(torch.load(path, weights_only=True), kind="fngs", dof=module.dof)


@pytest.mark.parametrize("membership", FAMILIES)
@pytest.mark.parametrize("use_table1", [True, False])
def test_save_load_roundtrip_identical_outputs(membership, use_table1, tmp_path):
    f = FNGS(2, membership=membership, use_table1=use_table1, error_scale=[0.02, 0.05], rate_scale=0.3, dt=0.004,
             integral_limit=2.0, output_limit=5.0, min_width=1e-2)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in f.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=F64))
    loaded = roundtrip(f, tmp_path if use_table1 else None)
    assert isinstance(loaded, FNGS) and loaded.model_args() == f.model_args()
    q_d, qd_d, q, qd = error_sequence(5, 2, seed=2)
    sa, sb = f.init_state(), loaded.init_state()
    with torch.no_grad():
        for k in range(5):
            ref, meas = (q_d[k], qd_d[k], torch.zeros(2, dtype=F64)), (q[k], qd[k])
            ua, sa, ia = f(sa, ref, meas)
            ub, sb, ib = loaded(sb, ref, meas)
            assert torch.equal(ua, ub) and torch.equal(sa["integral"], sb["integral"])
            assert torch.equal(ia["strengths"], ib["strengths"])


def test_load_refuses_mismatches():
    data = controller_to_dict(FNGS(2, dt=2e-3))
    with pytest.raises(ValueError, match="fngs controller is for 2 joints, but the robot has 3"):
        controller_from_dict(data, dof=3)
    with pytest.raises(ValueError, match="expected a 'pid' controller, got 'fngs'"):
        controller_from_dict(data, kind="pid")
    bad = controller_to_dict(FNGS(2, dt=2e-3))
    bad["model_args"]["dof"] = 3  # dof-2 tensors into dof-3 args
    with pytest.raises(ValueError, match=r"'centers' has shape \(2, 2, 3\).*needs \(3, 2, 3\)"):
        controller_from_dict(bad)
    missing = controller_to_dict(FNGS(1, dt=2e-3))
    del missing["state_dict"]["gain_weight"]
    with pytest.raises(ValueError, match=r"missing \['gain_weight'\]"):
        controller_from_dict(missing)


# -- figures ------------------------------------------------------------------------------------------
def test_figures_write_pngs(tmp_path):
    import matplotlib.pyplot as plt

    before = FNGS(2, kp=[1.0, 2.0], ki=0.5, kv=0.3, dt=2e-3)
    after = copy.deepcopy(before)
    with torch.no_grad():
        after.centers.mul_(1.3)
        after.gain_weight.mul_(1.2)
    calls = [(plot_membership_functions, dict(fngs=after, joint=1, before=before), "mf.png"),
             (plot_membership_functions, dict(fngs=after, joint=0), "mf0.png"),
             (plot_control_surface, dict(fngs=after, joint=0, points=15), "surface.png"),
             (plot_gain_maps, dict(fngs=after, joint=1, points=21), "gains.png")]
    for fn, kwargs, name in calls:
        path = tmp_path / "figs" / name
        fig = fn(**kwargs, path=path)
        assert isinstance(fig, matplotlib.figure.Figure)
        assert path.is_file() and path.stat().st_size > 1000
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        plt.close(fig)
    # "before" adds the dashed curves: twice as many lines per axis
    fig = plot_membership_functions(after, before=before)
    assert all(len(ax.lines) == 6 for ax in fig.axes[:2])
    plt.close(fig)
    # the control surface leaves the module's own state alone
    torch.testing.assert_close(after.centers, before.centers * 1.3)


# -- validation ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, message", [
    (dict(dof=1, membership="trapezoid"), 'unknown membership function "trapezoid"'),
    (dict(dof=0), "dof must be a positive integer"),
    (dict(dof=2.0), "dof must be a positive integer"),
    (dict(dof=1, kp=-1.0), "kp must be >= 0"),
    (dict(dof=2, ki=[1.0, -0.1]), "ki must be >= 0"),
    (dict(dof=1, kv=[[-1.0] * 9]), "kv must be >= 0"),
    (dict(dof=2, kp=[1.0, 2.0, 3.0]), r"kp must be a number, 2 values or a \(2, 9\) array"),
    (dict(dof=1, kv=[[1.0] * 8]), r"kv must be a number, 1 values or a \(1, 9\) array"),
    (dict(dof=1, error_scale=0.0), "error_scale must be > 0"),
    (dict(dof=2, rate_scale=[0.1, -0.1]), "rate_scale must be > 0"),
    (dict(dof=2, error_scale=[0.1, 0.1, 0.1]), "error_scale must be > 0, a number or 2 values"),
    (dict(dof=1, width=0.0), "membership width must be > min_width"),
    (dict(dof=1, width=-0.5), "membership width must be > min_width"),
    (dict(dof=1, min_width=0.0), "min_width must be > 0"),
    (dict(dof=1, dt=0.0), "control period dt must be a positive number"),
    (dict(dof=1, dt=-1e-3), "control period dt must be a positive number"),
    (dict(dof=1, dt=math.inf), "control period dt must be a positive number"),
    (dict(dof=1, integral_limit=0.0), "integral_limit must be > 0"),
    (dict(dof=1, centers=(0.0, 1.0)), r"centers must be three values"),
])
def test_bad_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FNGS(**{"dt": 2e-3, **kwargs})  # the period where the case gives none


def test_nonpositive_output_limit_raises():
    with pytest.raises(ValueError, match="output_limit"):
        FNGS(1, output_limit=-1.0, dt=2e-3)
