"""Controllers against analytic closed loops (SPEC §4 eq. 9-10, §5 eq. 2-5), float64.

* 1-DOF servo (``one_link``, ``mode="servo"``, no friction, no saturation): a constant command
  gives the closed-form step response of eq. 9 ``J ÿ = -k_v ẏ - k_p y + k_p u``; a sampled sine
  command gives exactly the ZOH-discretised response and, up to the ZOH's half-period delay,
  the continuous response (transient + steady state of amplitude |G(jω)| and phase arg G(jω));
  the eq. 10 inverse ``u = r + (k_v/k_p) ṙ + (J/k_p) r̈`` makes the servo track r.
* Computed torque (eq. 2-5) with the exact nominal model: on ``one_link`` (constant inertia, no
  gravity) the sampled error follows the ZOH discretisation of ``ë + k_v ė + k_p e = 0`` exactly;
  on ``two_link`` each joint follows the critically damped eq. 5 (k_v = 2√k_p) up to the O(T_c)
  effect of holding τ over a control period, and moving joint 2 leaves joint 1 at rest (< 1e-6 rad).
* PID and computed-torque formulas, anti-windup, and their input validation.

About the zero-order hold: u is held for T_c = 2 ms, so against a continuous-time closed loop
the sampled system differs by O(ω T_c). Where a tight tolerance is wanted the reference is the
exact ZOH discretisation; where the continuous formula is used the tolerance is derived from
ω T_c and stated.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from fnn_torch import dynamics as D
from fnn_torch import load_robot
from fnn_torch.control.controllers import PID, ComputedTorque, Controller, integrate_error
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.sim.plant import Plant
from fnn_torch.sim.reference import Reference, concat_batch, sine, step, time_grid
from fnn_torch.sim.rollout import simulate

F64 = torch.float64
CDT = 2e-3  # control period (ZOH), s
MEASURED: dict[str, float] = {}


def _note(key, value):
    MEASURED[key] = float(value)
    print(f"[measured] {key} = {float(value):.3e}")


def _expm(A):
    """Matrix exponential by scaling and squaring of a Taylor series (small matrices, float64)."""
    A = np.asarray(A, dtype=np.float64)
    s = max(0, int(math.ceil(math.log2(max(np.abs(A).sum(1).max(), 1e-300) / 0.25))))
    X, E, term = A / 2**s, np.eye(len(A)), np.eye(len(A))
    for k in range(1, 30):
        term = term @ X / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def _unlimited(robot):
    inf = torch.full((robot.dof,), math.inf, dtype=F64)
    return robot.replace(actuators=dataclasses.replace(robot.actuators, torque_limit=inf))


class Commands(Controller):
    """Outputs ``fn(k)`` (B, n) at control instant k, whatever it measures."""

    def __init__(self, fn, dof=1, dt=CDT):
        self.fn, self.dof, self.dt, self.k = fn, dof, dt, 0

    def init_state(self, batch_shape=(), dtype=F64, device="cpu"):
        return {}

    def __call__(self, state, ref, meas):
        u = self.fn(self.k)
        self.k += 1
        return u, state, {}


class Eq10(Controller):
    """Servo feed-forward inverse of eq. 10: u = r + (k_v/k_p) ṙ + (J/k_p) r̈."""

    def __init__(self, kp, kv, J, dof=1, dt=CDT):
        self.kp, self.kv, self.J, self.dof, self.dt = kp, kv, J, dof, dt

    def init_state(self, batch_shape=(), dtype=F64, device="cpu"):
        return {}

    def __call__(self, state, ref, meas):
        r, rd, rdd = ref
        return r + (self.kv / self.kp) * rd + (self.J / self.kp) * rdd, state, {}


@pytest.fixture(scope="module")
def servo_one_link():
    """Linear servo: one_link (balanced: no gravity), no friction, V_c = 1e6 V, no torque limit."""
    robot = _unlimited(load_robot("one_link"))
    servo = ServoLoop(voltage_limit=1e6)
    plant = Plant(robot=robot, mode="servo", friction=(), servo=servo)
    kp, kv = (float(g) for g in servo.equivalent_gains(robot.actuators.motor_constant))
    J = float(robot.inertia[0, 0, 0] + robot.armature[0])
    assert (kp, kv, J) == pytest.approx((9.6, 2.4, 0.149), rel=1e-14)
    return plant, kp, kv, J


# ---------------------------------------------------------------------------------------------
# servo (eq. 9-10)
# ---------------------------------------------------------------------------------------------
STEP_C = (0.3, -1.0)  # command steps (the second would saturate the real 12 V amplifier)
STEP_X0 = ((0.0, 0.0), (0.1, -0.5))  # initial (y, ẏ)
SINE_A, SINE_W = 0.2, 5.0  # sine command, rad and rad/s
SERVO_STEPS = 751  # samples: 1.5 s at 2 ms


@pytest.fixture(scope="module")
def servo_run(servo_one_link):
    """One rollout, batch 3: two constant commands (steps) and one sampled sine command."""
    plant, *_ = servo_one_link

    def command(k):
        return torch.tensor([[STEP_C[0]], [STEP_C[1]], [SINE_A * math.sin(SINE_W * k * CDT)]], dtype=F64)

    ref = step(time_grid((SERVO_STEPS - 1) * CDT, CDT), batch=3, dof=1, amplitude=0.0)  # unused by the commands
    q0 = torch.tensor([[STEP_X0[0][0]], [STEP_X0[1][0]], [0.0]], dtype=F64)
    qd0 = torch.tensor([[STEP_X0[0][1]], [STEP_X0[1][1]], [0.0]], dtype=F64)
    with torch.no_grad():
        traj = simulate(plant, Commands(command), ref, integrator="rk4", q0=q0, qd0=qd0)
    return traj


def test_servo_step_response_matches_eq9(servo_one_link, servo_run):
    _, kp, kv, J = servo_one_link
    t = servo_run.t.numpy()
    # closed form: two real poles (ζ = 1.0034, just over-damped), y = c + a e^{λ1 t} + b e^{λ2 t}
    disc = kv**2 - 4 * J * kp
    assert disc > 0
    lam1, lam2 = (-kv + math.sqrt(disc)) / (2 * J), (-kv - math.sqrt(disc)) / (2 * J)
    worst = 0.0
    for b, (c, (y0, v0)) in enumerate(zip(STEP_C, STEP_X0)):
        z0 = y0 - c
        a = (v0 - lam2 * z0) / (lam1 - lam2)
        y = c + a * np.exp(lam1 * t) + (z0 - a) * np.exp(lam2 * t)
        yd = a * lam1 * np.exp(lam1 * t) + (z0 - a) * lam2 * np.exp(lam2 * t)
        err = np.abs(servo_run.q[:, b, 0].numpy() - y).max()
        worst = max(worst, err / abs(c))
        np.testing.assert_allclose(servo_run.q[:, b, 0].numpy(), y, rtol=0, atol=1e-9 * abs(c))
        np.testing.assert_allclose(servo_run.qd[:, b, 0].numpy(), yd, rtol=0, atol=1e-8 * abs(c))
        torch.testing.assert_close(servo_run.u[:, b, 0], torch.full_like(servo_run.u[:, b, 0], c), rtol=0, atol=0)
    _note("servo step vs closed form eq. 9, max |dy| / |step|", worst)
    # from rest: unit DC gain, and (over-damped) no overshoot
    y = servo_run.q[:, 0, 0]
    assert float(y.max()) <= STEP_C[0] * (1 + 1e-9) and float(y[-1]) == pytest.approx(STEP_C[0], rel=1e-4)


def test_servo_sine_matches_exact_zoh_response(servo_one_link, servo_run):
    _, kp, kv, J = servo_one_link
    A = np.array([[0.0, 1.0], [-kp / J, -kv / J]])
    aug = np.zeros((3, 3))  # [[A, b], [0, 0]]: exp(aug T_c) holds the ZOH discretisation of (A, b)
    aug[:2, :2], aug[:2, 2] = A, [0.0, kp / J]
    Phi = _expm(aug * CDT)
    x, X = np.zeros(2), []
    for k in range(SERVO_STEPS):
        X.append(x.copy())
        x = Phi[:2, :2] @ x + Phi[:2, 2] * SINE_A * math.sin(SINE_W * k * CDT)
    X = np.array(X)
    err = np.abs(servo_run.q[:, 2, 0].numpy() - X[:, 0]).max()
    _note("servo sine vs exact ZOH discretisation, max |dy| (rad)", err)
    np.testing.assert_allclose(servo_run.q[:, 2, 0].numpy(), X[:, 0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(servo_run.qd[:, 2, 0].numpy(), X[:, 1], rtol=0, atol=1e-9)


def _sine_response(A, b, amp, w, delay, t):
    """Continuous response of ẋ = A x + b u, x(0) = 0, to u = amp sin(w (t - delay)) for t >= 0:
    steady state Im(amp (jwI - A)^-1 b e^{jw(t - delay)}) plus the transient e^{At}(x0 - x_ss(0))."""
    G = np.linalg.solve(1j * w * np.eye(2) - A, b)
    ss = lambda s: amp * np.imag(G * np.exp(1j * w * (s - delay)))  # noqa: E731
    x_ss0 = ss(0.0)
    trans = np.array([_expm(A * s) @ (-x_ss0) for s in t])
    return np.array([ss(s) for s in t]), trans


def test_servo_sine_amplitude_phase_and_transient(servo_one_link, servo_run):
    """The ZOH of a sampled sine is, to O((ωT)²) and a heavily filtered sawtooth, the sine delayed by
    T/2: the response equals the analytic continuous response to that delayed sine (transient and
    steady state) within 1e-5 A; without the delay it would be off by ~A |G| ω T/2 = 7e-4 rad."""
    _, kp, kv, J = servo_one_link
    A, b = np.array([[0.0, 1.0], [-kp / J, -kv / J]]), np.array([0.0, kp / J])
    t = servo_run.t.numpy()
    y = servo_run.q[:, 2, 0].numpy()
    ss, trans = _sine_response(A, b, SINE_A, SINE_W, CDT / 2, t)
    err = np.abs(y - (ss + trans)[:, 0]).max()
    ss0, trans0 = _sine_response(A, b, SINE_A, SINE_W, 0.0, t)
    err0 = np.abs(y - (ss0 + trans0)[:, 0]).max()
    _note("servo sine vs continuous analytic (T/2 delay), max |dy| / A", err / SINE_A)
    _note("servo sine vs continuous analytic (no delay), max |dy| / A", err0 / SINE_A)
    assert err < 1e-5 * SINE_A
    assert err0 > 2e-3 * SINE_A  # the test sees the ZOH
    # steady-state amplitude and phase of eq. 9: G(jω) = k_p / (k_p - J ω² + j k_v ω)
    G = kp / (kp - J * SINE_W**2 + 1j * kv * SINE_W)
    resid = y - trans[:, 0]  # remove the analytic transient, fit a sin(ωt) + c cos(ωt)
    basis = np.stack([np.sin(SINE_W * t), np.cos(SINE_W * t)], -1)
    (a, c), *_ = np.linalg.lstsq(basis, resid, rcond=None)
    amplitude, phase = math.hypot(a, c), math.atan2(c, a)
    _note("servo sine steady-state amplitude, relative error", abs(amplitude / (SINE_A * abs(G)) - 1))
    _note("servo sine steady-state phase error (rad)", abs(phase - (np.angle(G) - SINE_W * CDT / 2)))
    assert amplitude == pytest.approx(SINE_A * abs(G), rel=1e-5)
    assert phase == pytest.approx(np.angle(G) - SINE_W * CDT / 2, abs=1e-5)
    assert abs(G) == pytest.approx(0.7185, abs=1e-4)  # the servo alone lags and attenuates at 5 rad/s


def test_servo_eq10_inverse_tracks_reference(servo_one_link):
    """Eq. 10 feed-forward makes the linear servo follow r; the residual is the ZOH's T/2 delay
    (|e| ≤ A ω T/2 ≈ 1e-3 rad), against ≈ A |1 - G| ≈ 0.19 rad for the plain position command."""
    plant, kp, kv, J = servo_one_link
    ref = sine(time_grid(0.6, CDT), dof=1, amplitude=SINE_A, omega=SINE_W)
    e10 = simulate(plant, Eq10(kp, kv, J), ref, integrator="rk4")
    plain = simulate(plant, PID(0.0, dof=1, feedforward="position", dt=2e-3), ref, integrator="rk4")
    torch.testing.assert_close(plain.u, ref.q, rtol=0, atol=0)
    e_ff = float(e10.error.abs().max())
    _note("servo eq. 10 inverse, max |e| (rad)", e_ff)
    assert e_ff < 1.3 * SINE_A * SINE_W * CDT / 2
    assert float(plain.error.abs().max()) > 100 * e_ff


# ---------------------------------------------------------------------------------------------
# computed torque (eq. 2-5)
# ---------------------------------------------------------------------------------------------
def _ct_discrete(e0, ed0, kp, kv, T, steps, ref=None):
    """Sampled error of a double integrator under computed torque with ZOH: over each period the
    acceleration is the held f_k = q̈_d(t_k) + k_v ė_k + k_p e_k (exact for constant inertia).
    ``ref`` = (r, ṙ, r̈) at the samples for a moving reference (None: constant)."""
    e, ed, out = np.array(e0, float), np.array(ed0, float), []
    for k in range(steps):
        out.append(e.copy())
        if ref is None:
            a = kp * e + kv * ed
            e, ed = e + T * ed - 0.5 * T * T * a, ed - T * a
        else:
            r, rd, rdd = ref
            q, qd = r[k] - e, rd[k] - ed
            f = rdd[k] + kv * ed + kp * e
            q1, qd1 = q + T * qd + 0.5 * T * T * f, qd + T * f
            e, ed = r[k + 1] - q1, rd[k + 1] - qd1
    return np.array(out)


def test_computed_torque_one_link_error_dynamics():
    robot = _unlimited(load_robot("one_link"))
    plant = Plant(robot=robot, friction=())  # torque mode
    kp = 400.0
    ctrl = ComputedTorque(robot, kp=kp, dt=2e-3)
    kv = 2 * math.sqrt(kp)
    torch.testing.assert_close(ctrl.kv, torch.tensor([kv], dtype=F64), rtol=1e-15, atol=0)  # eq. 5
    steps = 301
    t = time_grid((steps - 1) * CDT, CDT)
    const = sine(t, dof=1, amplitude=0.0, offset=0.3)
    moving = sine(t, dof=1, amplitude=0.4, omega=3.0, offset=0.1)
    ref = concat_batch([const, const, moving])
    e0 = np.array([0.2, -0.1, 0.05])
    ed0 = np.array([0.0, 1.0, 0.0])
    q0 = ref.q[0] - torch.tensor(e0, dtype=F64)[:, None]
    qd0 = ref.qd[0] - torch.tensor(ed0, dtype=F64)[:, None]
    traj = simulate(plant, ctrl, ref, q0=q0, qd0=qd0)
    e = traj.error[:, :, 0].numpy()
    # τ = J f' (constant inertia, no gravity, no bias)
    f = ref.qdd + kv * (ref.qd - traj.qd) + kp * traj.error
    torch.testing.assert_close(traj.tau, float(robot.inertia[0, 0, 0]) * f)
    E = _ct_discrete(e0[:2], ed0[:2], kp, kv, CDT, steps)
    err = np.abs(e[:, :2] - E).max()
    # moving reference: the analytic r(t) on a grid one sample longer
    w, Ar, off = 3.0, 0.4, 0.1
    tk = np.arange(steps + 1) * CDT
    rr = (off + Ar * np.sin(w * tk), Ar * w * np.cos(w * tk), -Ar * w * w * np.sin(w * tk))
    Em = _ct_discrete(e0[2:], ed0[2:], kp, kv, CDT, steps, ref=tuple(x[:, None] for x in rr))
    err_m = np.abs(e[:, 2:] - Em).max()
    _note("CT one_link vs exact ZOH error dynamics, max |de| (rad)", max(err, err_m))
    np.testing.assert_allclose(e[:, :2], E, rtol=0, atol=1e-12)
    np.testing.assert_allclose(e[:, 2:], Em, rtol=0, atol=1e-12)
    # against the continuous eq. 5, e(t) = (e0 + (ω e0 + ė0) t) e^{-ωt}, ω = √k_p: the sampled loop
    # differs by O(ω T) = 0.04 of the initial error
    w0, tt = math.sqrt(kp), t.numpy()[:, None]
    Ec = (e0[:2] + (w0 * e0[:2] + ed0[:2]) * tt) * np.exp(-w0 * tt)
    scale = np.abs(e0[:2]) + np.abs(ed0[:2]) / w0
    cont = (np.abs(e[:, :2] - Ec) / scale).max()
    _note("CT one_link vs continuous eq. 5, max |de| / (|e0| + |ė0|/ω)", cont)
    assert cont < w0 * CDT


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


CT_KP = 400.0  # ω = 20 rad/s
CT_E0 = np.array([0.01, -0.01])


@pytest.fixture(scope="module")
def ct_two_link_run(two_link):
    """Batch 2, 0.6 s: (0) constant reference, initial error CT_E0; (1) joint 1 constant, joint 2
    a 0.05 rad sine at 2 rad/s (0.047 rad of travel), starting on the reference."""
    plant = Plant(robot=two_link, friction=())
    t = time_grid(0.6, CDT)
    ref = concat_batch([sine(t, dof=2, amplitude=0.0, offset=(0.2, -0.3)),
                        sine(t, dof=2, amplitude=(0.0, 0.05), omega=2.0, offset=(0.2, -0.3))])
    q0 = ref.q[0].clone()
    q0[0] -= torch.tensor(CT_E0, dtype=F64)
    with torch.no_grad():
        traj = simulate(plant, ComputedTorque(two_link, kp=CT_KP, dt=2e-3), ref, q0=q0, qd0=ref.qd[0])
    return plant, ref, q0, traj


def test_computed_torque_two_link_each_joint_follows_eq5(ct_two_link_run):
    """Exact nominal model: every joint obeys ë + 2√k_p ė + k_p e = 0 independently. Holding τ over
    T_c while gravity and M(q) change makes the sampled loop deviate by O(T_c ∂G/∂q / M) ≈ 2.5e-4 of
    the initial error from the ZOH discretisation (tolerance 1e-3), and by O(ω T_c) (measured 8e-3,
    tolerance ω T_c / 2 = 0.02) from the continuous solution."""
    _, ref, _, traj = ct_two_link_run
    e = traj.error[:, 0].numpy()
    kv = 2 * math.sqrt(CT_KP)
    E = _ct_discrete(CT_E0, np.zeros(2), CT_KP, kv, CDT, e.shape[0])
    disc = np.abs(e - E).max() / np.abs(CT_E0).max()
    w, t = math.sqrt(CT_KP), traj.t.numpy()[:, None]
    Ec = (CT_E0 + w * CT_E0 * t) * np.exp(-w * t)
    cont = np.abs(e - Ec).max() / np.abs(CT_E0).max()
    _note("CT two_link vs ZOH eq. 5, max |de| / |e0|", disc)
    _note("CT two_link vs continuous eq. 5, max |de| / |e0|", cont)
    assert disc < 1e-3 and cont < w * CDT / 2
    # critically damped: each joint's error decays without changing sign (no overshoot)
    assert np.all(e * CT_E0 >= -1e-6 * np.abs(CT_E0).max())
    assert np.abs(e[-1]).max() < 1e-3 * np.abs(CT_E0).max()  # (1 + ωt) e^{-ωt} = 8e-5 at t = 0.6 s
    # a wrongly damped loop (k_v = √k_p) would be far off: the test discriminates
    E_bad = _ct_discrete(CT_E0, np.zeros(2), CT_KP, math.sqrt(CT_KP), CDT, e.shape[0])
    assert np.abs(e - E_bad).max() / np.abs(CT_E0).max() > 0.1


def test_computed_torque_two_link_decouples_joints(ct_two_link_run, two_link):
    plant, ref, q0, traj = ct_two_link_run
    e1 = float(traj.error[:, 1, 0].abs().max())
    e2 = float(traj.error[:, 1, 1].abs().max())
    _note("CT two_link decoupling: joint-1 max |e| while joint 2 moves (rad)", e1)
    assert e1 < 1e-6
    assert e2 < 1e-4 and float((ref.q[:, 1, 1] - ref.q[0, 1, 1]).abs().max()) > 0.04  # joint 2 moves, and tracks
    # an independent-joint PD with the same per-joint bandwidth (k = M_ii k_p) does not decouple
    M = D.mass_matrix(two_link, ref.q[0, 1])
    pd = PID(torch.diagonal(M) * CT_KP, 0.0, torch.diagonal(M) * 2 * math.sqrt(CT_KP), dt=2e-3)
    ref1 = Reference(ref.t, ref.q[:, 1:], ref.qd[:, 1:], ref.qdd[:, 1:])
    # gravity compensated at the start so only the coupling moves joint 1
    g0 = D.gravity_torques(two_link, ref.q[0, 1:])

    class PDG(Controller):
        dof, dt = 2, CDT

        def __call__(self, state, ref_k, meas):
            u, s, info = pd(state, ref_k, meas)
            return u + g0, s, info

    with torch.no_grad():
        base = simulate(plant, PDG(), ref1, q0=q0[1:], qd0=ref.qd[0, 1:])
    e1_pd = float(base.error[:, 0, 0].abs().max())
    _note("PD + constant gravity comp: joint-1 max |e| while joint 2 moves (rad)", e1_pd)
    assert e1_pd > 100 * e1


def test_computed_torque_formula(two_link):
    batched = two_link.replace(mass=torch.tensor([[1.0, 1.0], [1.2, 0.8]], dtype=F64))
    ctrl = ComputedTorque(batched, kp=[100.0, 50.0], ki=[10.0, 5.0], kv=[15.0, 12.0], dt=2e-3)
    gen = torch.Generator().manual_seed(0)
    r = [torch.randn(2, 2, generator=gen, dtype=F64) for _ in range(3)]
    q, qd = torch.randn(2, 2, generator=gen, dtype=F64), torch.randn(2, 2, generator=gen, dtype=F64)
    assert ctrl.init_state((2,))["integral"].shape == (2, 2)
    state = {"integral": torch.tensor([[0.1, -0.2], [0.0, 0.3]], dtype=F64)}
    tau, new, info = ctrl(state, tuple(r), (q, qd))
    kp, ki, kv = (torch.tensor(v, dtype=F64) for v in ([100.0, 50.0], [10.0, 5.0], [15.0, 12.0]))
    e, ed = r[0] - q, r[1] - qd
    f = r[2] + kv * ed + kp * e + ki * state["integral"]
    expected = (D.mass_matrix(batched, q) @ f.unsqueeze(-1)).squeeze(-1) + D.bias_torques(batched, q, qd)
    torch.testing.assert_close(tau, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(new["integral"], state["integral"] + e * CDT, rtol=0, atol=0)
    assert set(info) == {"Kp", "Ki", "Kv"} and info["Kv"].shape == (2, 2)


# ---------------------------------------------------------------------------------------------
# PID
# ---------------------------------------------------------------------------------------------
def test_pid_formula_integral_and_feedforward():
    kp, ki, kd = [3.0, 1.0], [2.0, 0.5], [0.5, 0.1]
    pid = PID(kp, ki, kd, dt=0.01)
    pos = PID(kp, ki, kd, dt=0.01, feedforward="position")
    gen = torch.Generator().manual_seed(1)
    state = pid.init_state((4,))
    assert state["integral"].shape == (4, 2) and torch.all(state["integral"] == 0)
    s_pos, integral = pos.init_state((4,)), np.zeros((4, 2))
    for _ in range(5):
        r = [torch.randn(4, 2, generator=gen, dtype=F64) for _ in range(3)]
        q, qd = torch.randn(4, 2, generator=gen, dtype=F64), torch.randn(4, 2, generator=gen, dtype=F64)
        u, state, info = pid(state, tuple(r), (q, qd))
        u_pos, s_pos, _ = pos(s_pos, tuple(r), (q, qd))
        e, ed = (r[0] - q).numpy(), (r[1] - qd).numpy()
        expected = np.array(kp) * e + np.array(ki) * integral + np.array(kd) * ed  # integral before the update
        np.testing.assert_allclose(u.numpy(), expected, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(u_pos.numpy(), expected + r[0].numpy(), rtol=1e-14, atol=1e-15)
        integral = integral + e * 0.01
        np.testing.assert_allclose(state["integral"].numpy(), integral, rtol=1e-14, atol=1e-16)
    assert info["Kp"].shape == (4, 2) and torch.equal(info["Kp"][0], torch.tensor(kp, dtype=F64))


def test_pid_output_limit_and_anti_windup():
    pid = PID(10.0, 1.0, 0.0, dof=1, dt=0.1, output_limit=2.0, integral_limit=0.05)
    z = torch.zeros(3, 1, dtype=F64)
    q = torch.tensor([[-1.0], [1.0], [-0.01]], dtype=F64)  # e = +1 (saturates high), -1 (low), +0.01 (inside)
    ref = (z, z, z)
    u, state, _ = pid(pid.init_state((3,)), ref, (q, z))
    torch.testing.assert_close(u, torch.tensor([[2.0], [-2.0], [0.1]], dtype=F64))
    # the saturated elements do not integrate in the saturating direction; the third does
    torch.testing.assert_close(state["integral"], torch.tensor([[0.0], [0.0], [0.001]], dtype=F64))
    # an error of the other sign unwinds at once
    integ = integrate_error(torch.tensor([[0.5]], dtype=F64), torch.tensor([[-1.0]], dtype=F64), 0.1, math.inf,
                            torch.tensor([[True]]), torch.tensor([[False]]))
    torch.testing.assert_close(integ, torch.tensor([[0.4]], dtype=F64))
    # integral clamp
    free = PID(0.0, 1.0, dof=1, dt=0.1, integral_limit=0.05)
    s = free.init_state((1,))
    for _ in range(3):
        _, s, _ = free(s, (z[:1], z[:1], z[:1]), (torch.tensor([[-1.0]], dtype=F64), z[:1]))
    torch.testing.assert_close(s["integral"], torch.tensor([[0.05]], dtype=F64))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(kp=-1.0, dof=2), r"kp must be >= 0, got \[-1.0, -1.0\]"),
        (dict(kp=[1.0, -2.0]), r"kp must be >= 0"),
        (dict(kp=[1.0, 2.0], ki=[0.1, -0.1]), "ki must be >= 0"),
        (dict(kp=[1.0, 2.0], kd=-0.5), "kd must be >= 0"),
        (dict(kp=1.0), "kp is a scalar; give dof= or one gain per joint"),
        (dict(kp=[1.0, 2.0, 3.0], dof=2),
         r"kp must be a number or a sequence of 2 gains \(one per joint\), got shape \(3,\)"),
        (dict(kp=[1.0, 2.0], ki=[1.0, 2.0, 3.0]), r"ki must be a number or a sequence of 2 gains"),
        (dict(kp=[[1.0, 2.0]]), r"got shape \(1, 2\)"),
        (dict(kp=[1.0, 2.0], feedforward="velocity"), 'unknown feedforward "velocity"; choose one of none, position'),
        (dict(kp=[1.0, 2.0], dt=0.0), "control period dt must be a positive number of seconds, got 0.0"),
        (dict(kp=[1.0, 2.0], dt=-1e-3), "control period dt must be a positive number"),
        (dict(kp=[1.0, 2.0], dt=math.nan), "control period dt must be a positive number"),
        (dict(kp=[1.0, 2.0], dt="2ms"), "control period dt must be a positive number"),
        (dict(kp=[1.0, 2.0], integral_limit=0.0), "integral_limit must be > 0, got 0.0"),
        (dict(kp=[1.0, 2.0], output_limit=-1.0), "output_limit must be > 0 or None, got -1.0"),
    ],
)
def test_pid_rejects_bad_gains(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PID(**{"dt": 2e-3, **kwargs})  # the period where the case gives none


def test_pid_gains_may_require_grad():
    kp = torch.tensor([1.0, 2.0], dtype=F64, requires_grad=True)
    pid = PID(kp, dt=2e-3)
    z = torch.zeros(1, 2, dtype=F64)
    u, _, _ = pid(pid.init_state((1,)), (z + 1, z, z), (z, z))
    (g,) = torch.autograd.grad(u.sum(), kp)
    torch.testing.assert_close(g, torch.ones(2, dtype=F64))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(robot="two_link", kp=1.0), "robot must be the nominal RobotModel, got str"),
        (dict(kp=-1.0), "kp must be >= 0"),
        (dict(kp=[1.0, 2.0, 3.0]), r"kp must be a number or a sequence of 2 gains"),
        (dict(kp=1.0, kv=[1.0]), r"kv must be a number or a sequence of 2 gains"),
        (dict(kp=1.0, ki=-0.1), "ki must be >= 0"),
        (dict(kp=1.0, dt=0), "control period dt must be a positive number"),
        (dict(kp=1.0, integral_limit=-1.0), "integral_limit must be > 0"),
    ],
)
def test_computed_torque_rejects_bad_input(two_link, kwargs, match):
    kwargs = {"robot": two_link, "dt": 2e-3, **kwargs}
    with pytest.raises(ValueError, match=match):
        ComputedTorque(**kwargs)
