"""Sampled-loop numerics: the one-step Jacobian, the derivative flip limit, the FN-GS's stable design, chatter
and the evaluator's convergence check.

References that are not our own output: central finite differences (the Jacobian), the closed-form flip limit
against the simulated closed loop's eigenvalues at a fine RK4 step, exact spectra of sampled signals, and the
positional FN-GS (eq. 22) against the incremental one where the two must agree.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import fnn_torch
from fnn_torch.control.controllers import PID, derivative_flip_limit
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.eval.evaluation import Scenario, convergence_step, evaluate_scenario
from fnn_torch.eval.metrics import nyquist_energy
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.sim.plant import make_plant
from fnn_torch.sim.reference import make_reference, time_grid
from fnn_torch.sim.rollout import LoopState, StepInputs, Timing, control_step, spectral_radii, step_jacobian

T_C = 2e-3  # s, the paper's control period


@pytest.fixture(scope="module")
def two_link():
    return fnn_torch.load_robot("two_link")


@pytest.fixture(scope="module")
def servo_plant(two_link):
    return make_plant(two_link, mode="servo", friction=("viscous", "stribeck"))


def sine(dof: int, horizon: float, batch: int = 1, amplitude: float = 0.0174533):
    return make_reference("sine", time_grid(horizon, T_C), batch=batch, dof=dof, amplitude=amplitude, omega=1.0)


# -- the one-step Jacobian -----------------------------------------------------------------------------
def test_step_jacobian_matches_central_differences(servo_plant):
    """∂x_{k+1}/∂x_k of a servo PID loop (integral state included) against central differences, 1e-7."""
    ctrl = PID([2.0, 3.0], [10.0, 5.0], [0.1, 0.2], dt=T_C, feedforward="position")
    ref = sine(2, 0.01, batch=2)
    gen = torch.Generator().manual_seed(0)
    q, qd, z = (0.05 * torch.randn(2, 2, generator=gen, dtype=torch.float64) for _ in range(3))
    state = LoopState(q, qd, {"integral": z})
    inputs = StepInputs(tuple(r[3] for r in (ref.q, ref.qd, ref.qdd)))
    timing = Timing(1e-3, T_C, "rk4")
    J = step_jacobian(servo_plant, ctrl, state, inputs, timing)
    assert J.shape == (2, 6, 6)
    x = torch.cat([q, qd, z], -1)
    h = 1e-6
    for i in range(6):
        dx = torch.zeros(6, dtype=torch.float64)
        dx[i] = h
        out = []
        for sign in (1, -1):
            xs = x + sign * dx
            new, _ = control_step(servo_plant, ctrl, LoopState(xs[:, :2], xs[:, 2:4], {"integral": xs[:, 4:]}),
                                  inputs, timing)
            out.append(torch.cat([new.q, new.qd, new.controller["integral"]], -1))
        column = (out[0] - out[1]) / (2 * h)  # (B, 6)
        torch.testing.assert_close(J[:, :, i], column, rtol=1e-6, atol=1e-7)


# -- the derivative flip limit ---------------------------------------------------------------------------
def test_flip_limit_closed_form_against_the_simulated_loop(two_link, servo_plant):
    """Below the closed-form limit the sampled loop (RK4 at 0.25 ms, converged) has every real eigenvalue above -1;
    5 % above it, one below -1 (the Nyquist flip)."""
    limit = derivative_flip_limit(two_link, "servo", T_C, servo=ServoLoop())
    assert 0.3 < limit < 0.4  # Table 2 on two_link: K_v/K_p (1 + φ)/(1 - φ) with λ ≈ 900 1/s
    ref = sine(2, 0.2)
    flips = {}
    for factor in (0.95, 1.05):
        kd = factor * limit
        ctrl = PID([2.0, 2.0], [10.0, 10.0], [kd, kd], dt=T_C, feedforward="position")
        r = spectral_radii(servo_plant, ctrl, ref, dt=2.5e-4, integrator="rk4", every=25)
        flips[factor] = float(r["min_real"].min())
    assert flips[0.95] > -1.0 > flips[1.05], flips


def test_flip_limit_bounds_and_torque_mode(two_link):
    servo = ServoLoop()
    fast = derivative_flip_limit(two_link, "servo", 5e-2, servo=servo)  # φ = e^(-45) → 0: the limit → K_v / K_p
    assert fast == pytest.approx(servo.kv / servo.kp, rel=1e-12)
    assert derivative_flip_limit(two_link, "servo", 1e-3, servo=servo) > derivative_flip_limit(two_link, "servo", T_C,
                                                                                                servo=servo)
    assert derivative_flip_limit(two_link, "torque", T_C) == pytest.approx(2 / T_C)
    with pytest.raises(ValueError, match='unknown mode "velocity"'):
        derivative_flip_limit(two_link, "velocity", T_C)


# -- the FN-GS's stable design -------------------------------------------------------------------------------
def test_incremental_integral_equals_positional_with_constant_gains():
    """Every rule a full PID with the same gains: K_i is constant, so z = K_i ∫e and the outputs agree (1e-13)."""
    kw = dict(kp=2.0, ki=10.0, kv=0.1, use_table1=False, error_scale=0.01, rate_scale=0.1, dt=T_C)
    pos, inc = FNGS(2, integral="positional", **kw), FNGS(2, integral="incremental", **kw)
    sp, si = pos.init_state((3,)), inc.init_state((3,))
    gen = torch.Generator().manual_seed(1)
    for _ in range(20):
        e_p, e_v = (0.02 * torch.randn(3, 2, generator=gen, dtype=torch.float64) for _ in range(2))
        up, sp, _ = pos.compensate(sp, e_p, e_v)
        ui, si, info = inc.compensate(si, e_p, e_v)
        torch.testing.assert_close(ui, up, rtol=1e-13, atol=1e-16)
    torch.testing.assert_close(si["integral"], info["Ki"] * sp["integral"], rtol=1e-12, atol=1e-16)


def test_incremental_integral_has_no_hidden_derivative_gain():
    """∂u/∂e_v: the positional form holds ∫e · ∂K_i/∂e_v on top of the incremental form's, exactly."""
    ki = torch.tensor([[30.0 if (r % 3) == 1 else 1.0 for r in range(9)]], dtype=torch.float64)  # K_i varies with e_v
    kw = dict(kp=2.0, ki=ki, kv=0.1, use_table1=False, error_scale=0.01, rate_scale=0.1, dt=T_C, width=0.5)
    pos, inc = FNGS(1, integral="positional", **kw), FNGS(1, integral="incremental", **kw)
    integral = torch.tensor([[0.05]], dtype=torch.float64)
    e_p = torch.tensor([[0.004]], dtype=torch.float64)
    e_v = torch.tensor([[0.06]], dtype=torch.float64, requires_grad=True)  # near the S/PB crossover of e_v

    def du_dev(f):
        u, _, _ = f.compensate({"integral": integral}, e_p, e_v)
        return torch.autograd.grad(u.sum(), e_v)[0]

    _, Ki, _, _ = pos.scheduled_gains(e_p, e_v)
    dKi = torch.autograd.grad(Ki.sum(), e_v)[0]
    assert float(dKi.abs()) > 10.0  # the scheduling really moves K_i here
    torch.testing.assert_close(du_dev(pos) - du_dev(inc), integral * dKi, rtol=1e-12, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(w=st.lists(st.floats(-30.0, 30.0), min_size=18, max_size=18), kv_max=st.floats(1e-3, 10.0))
def test_bounded_kv_for_any_weights(w, kv_max):
    f = FNGS(2, kv=0.5 * kv_max, kv_max=kv_max, dt=2e-3)
    with torch.no_grad():
        f.gain_weight[:, 2] = torch.tensor(w, dtype=torch.float64).reshape(2, 9)
    k_v = f.rule_gains[:, 2]
    assert bool(torch.all(k_v <= kv_max * (1 + 1e-12))) and bool(torch.all(k_v >= 0))


def test_bounded_kv_starts_at_the_given_gain_and_refuses_one_above():
    f = FNGS(2, kp=2.0, ki=10.0, kv=0.1, kv_max=0.17, use_table1=False, dt=2e-3)
    torch.testing.assert_close(f.rule_gains[:, 2], torch.full((2, 9), 0.1, dtype=torch.float64), rtol=1e-13, atol=0)
    with pytest.raises(ValueError, match="initial kv must be < kv_max = 0.17, got 0.2"):
        FNGS(2, kv=0.2, kv_max=0.17, dt=2e-3)
    with pytest.raises(ValueError, match='unknown integral form "trapezoid"; choose one of positional, incremental'):
        FNGS(2, integral="trapezoid", dt=2e-3)


def test_incremental_integral_clamp():
    """|z| stops at integral_limit · max_i k_iI."""
    f = FNGS(1, kp=0.0, ki=4.0, kv=0.0, integral="incremental", integral_limit=0.01, use_table1=False, dt=T_C)
    state = f.init_state((1,))
    for _ in range(200):
        _, state, _ = f.compensate(state, torch.tensor([[0.05]], dtype=torch.float64),
                                   torch.zeros(1, 1, dtype=torch.float64))
    assert float(state["integral"].detach()) == pytest.approx(0.04, rel=1e-12)


# -- chatter ----------------------------------------------------------------------------------------------------
def test_nyquist_energy_of_known_spectra():
    k = torch.arange(1000, dtype=torch.float64)
    flip = (-1.0) ** k
    slow = torch.sin(2 * math.pi * k / 500)  # 2 cycles
    assert float(nyquist_energy(flip[:, None])) == pytest.approx(1.0, abs=1e-12)
    assert float(nyquist_energy(slow[:, None])) < 1e-20
    mix = (0.1 * flip + slow)[:, None]
    assert float(nyquist_energy(mix)) == pytest.approx(0.01 / (0.01 + 0.5), rel=1e-9)
    step = (k >= 300).to(torch.float64)[:, None]
    assert float(nyquist_energy(step)) < 2e-3  # a step's 1/f² spectrum: almost nothing near Nyquist
    assert float(nyquist_energy(torch.ones(50, 1, dtype=torch.float64))) == 0.0


# -- the evaluator's convergence check ----------------------------------------------------------------------------
def test_convergence_step():
    assert convergence_step(1e-3, 2e-3) == pytest.approx(2e-3)
    assert convergence_step(2e-3, 2e-3) == pytest.approx(1e-3)
    assert convergence_step(5e-4, 2e-3) == pytest.approx(1e-3)


def test_evaluation_flags_an_unconverged_integrator(servo_plant):
    """A PID with k_d = 0.3 s (inside the 2 ms loop's flip limit): semi-implicit Euler at 1 ms flips on the
    servo's fast mode and the check says so; RK4 at 1 ms moves by far less than 1 %."""
    ctrl = PID([2.0, 2.0], [10.0, 10.0], [0.3, 0.3], dt=T_C, feedforward="position")
    scenario = Scenario("case1_sine", reference={"kind": "sine", "amplitude": 0.0174533, "omega": 1.0}, horizon=1.0)
    checks = {}
    for integrator in ("semi_implicit", "rk4"):
        result = evaluate_scenario(scenario, servo_plant, {"pid": ctrl}, dt=1e-3, control_dt=T_C,
                                   integrator=integrator, convergence=True)
        checks[integrator] = (result["convergence"]["controllers"]["pid"], result["status"]["pid"])
        assert result["convergence"]["check_dt"] == pytest.approx(2e-3)
        assert result["controllers"]["pid"]["nyquist_energy"][0] is not None
    semi, rk4 = checks["semi_implicit"], checks["rk4"]
    assert not semi[0]["converged"] and semi[0]["change"] > 0.01 and "not converged" in semi[1]
    assert rk4[0]["converged"] and rk4[0]["change"] < 1e-3 and "not converged" not in rk4[1]


def test_capped_gains_survive_a_checkpoint_round_trip():
    """A capped controller rebuilt from its dict has the same effective gains (the cap is in its model_args)."""
    from fnn_torch.control.controllers import TunablePID
    from fnn_torch.control.fuzzy_pid import FuzzyGainPID
    from fnn_torch.run.serialization import controller_from_dict, controller_to_dict

    pid = TunablePID([5.0, 4.0], [15.0, 12.0], [0.17, 0.1], dt=T_C, kd_max=0.174)
    fgs = FuzzyGainPID((2.0, 3.0), (0.05, 0.15), dof=2, dt=T_C, kd_max=0.174)
    fngs = FNGS(2, kv=0.16, kv_max=0.174, integral="incremental", min_width=0.25, dt=2e-3)
    for module, gains in ((pid, lambda m: m.gains), (fgs, lambda m: m.ranges), (fngs, lambda m: m.rule_gains)):
        back = controller_from_dict(controller_to_dict(module))
        torch.testing.assert_close(gains(back), gains(module), rtol=0, atol=0)
    assert float(pid.gains[2, 0]) == pytest.approx(0.17, rel=1e-12)
