"""Closed-loop rollout (``fnn_torch.sim.rollout.simulate``) in float64.

* Passive arm (τ = 0, no friction): energy conservation of RK4 (relative drift < 1e-6), bounded
  energy error of semi-implicit Euler against the linear drift of explicit Euler.
* Free motion of ``two_link`` under gravity against Pinocchio's ABA integrated by the same scheme
  (RK4 and semi-implicit written in numpy here) and against MuJoCo's RK4 on an equivalent MJCF.
* Zero-order hold: the controller is called once per control instant, its output is held for
  every integration substep (torque mode vs an independent integration; servo mode vs the exact
  ZOH discretisation of eq. 9), disturbances are held per integration step.
* Gradients: ``torch.autograd.gradcheck`` through short rollouts w.r.t. PID gains and link masses
  (semi-implicit and RK4); ``truncate_every`` / ``checkpoint_every`` against plain BPTT.
* Batching: a batch equals a loop of single runs, for references and for randomized plants;
  locked-joint PUMA 560 against a one-joint model; sensor noise, quantization and backlash in the
  loop; non-finite states raise ``SimulationError``; every bad input raises ``ValueError``.

Energy drift is measured relative to the largest kinetic energy reached (the energy actually
exchanged), which, unlike |E(0)|, does not depend on the datum of the potential energy.

Cost: eager torch ops make a two_link RK4 step ~4-8 ms here, so horizons are short and the test
cases are batch elements rather than loops; the 10 s energy check is ``@pytest.mark.slow``.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest
import torch

from fnn_torch import dynamics as D
from fnn_torch import load_robot
from fnn_torch.control.controllers import PID, Controller
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.sim.disturbance import Disturbance
from fnn_torch.sim.plant import Plant, PlantRandomization, randomize_plant
from fnn_torch.sim.reference import Reference, concat_batch, sine, step, time_grid
from fnn_torch.sim.rollout import SimulationError, Trajectory, simulate

F64 = torch.float64
HANG = -math.pi / 2  # two_link hanging straight down (links along -z)

# numbers measured by the tests, printed with ``pytest -s`` (for reports)
MEASURED: dict[str, float] = {}


def _note(key, value):
    MEASURED[key] = float(value)
    print(f"[measured] {key} = {float(value):.3e}")


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
class Scripted(Controller):
    """Outputs ``fn(k, q_meas, qd_meas)`` at call k and records every call (inputs and outputs)."""

    def __init__(self, fn, dof, dt):
        self.fn, self.dof, self.dt = fn, dof, dt
        self.calls, self.meas, self.refs, self.outputs = 0, [], [], []

    def init_state(self, batch_shape=(), dtype=F64, device="cpu"):
        return {}

    def __call__(self, state, ref, meas):
        u = self.fn(self.calls, *meas)
        self.calls += 1
        self.meas.append(tuple(m.detach().clone() for m in meas))
        self.refs.append(tuple(r.detach().clone() for r in ref))
        self.outputs.append(u.detach().clone())
        return u, state, {}


class Recorder(Controller):
    """Wraps a controller and records the measurements it is given."""

    def __init__(self, inner):
        self.inner, self.dof, self.dt = inner, inner.dof, inner.dt
        self.meas = []

    def init_state(self, batch_shape=(), dtype=F64, device="cpu"):
        return self.inner.init_state(batch_shape, dtype, device)

    def __call__(self, state, ref, meas):
        self.meas.append(tuple(m.detach().clone() for m in meas))
        return self.inner(state, ref, meas)


def _zero_ref(horizon, control_dt, batch, dof):
    return step(time_grid(horizon, control_dt), batch=batch, dof=dof, amplitude=0.0)


def _passive(robot, q0, qd0, horizon, control_dt, integrator, dt=1e-3):
    plant = Plant(robot=robot, friction=())
    ref = _zero_ref(horizon, control_dt, q0.shape[0], robot.dof)
    with torch.no_grad():
        traj = simulate(plant, PID(kp=0.0, dof=robot.dof, dt=control_dt), ref, dt=dt, control_dt=control_dt,
                        integrator=integrator, q0=q0, qd0=qd0)
    assert torch.all(traj.u == 0) and torch.all(traj.tau == 0)
    return plant, traj


def _energy_error(plant, traj):
    """|E(t) - E(0)| / max_t T(t) per control instant and batch element, (T, B)."""
    E = plant.energy(traj.q, traj.qd)
    K = D.kinetic_energy(plant.robot, traj.q, traj.qd)
    return (E - E[0]).abs() / K.amax(0)


def _rk4_np(f, q, v, h):
    a1 = f(q, v)
    v1 = v
    a2 = f(q + 0.5 * h * v1, v + 0.5 * h * a1)
    v2 = v + 0.5 * h * a1
    a3 = f(q + 0.5 * h * v2, v + 0.5 * h * a2)
    v3 = v + 0.5 * h * a2
    a4 = f(q + h * v3, v + h * a3)
    v4 = v + h * a3
    return q + h / 6 * (v1 + 2 * v2 + 2 * v3 + v4), v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)


def _semi_implicit_np(f, q, v, h):
    v = v + h * f(q, v)
    return q + h * v, v


def _integrate_np(f_of_k, q0, v0, T, substeps, h, scheme):
    """States at the control instants, (T, n): f_of_k(k) -> f(q, v) for control interval k."""
    q, v, Q, V = np.array(q0, float), np.array(v0, float), [], []
    for k in range(T):
        Q.append(q.copy())
        V.append(v.copy())
        f = f_of_k(k)
        for _ in range(substeps):
            q, v = scheme(f, q, v, h)
    return np.array(Q), np.array(V)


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


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def pin_two_link(two_link):
    model = pin.buildModelFromUrdf(two_link.source)
    assert [model.names[i] for i in range(1, model.njoints)] == list(two_link.joint_names)
    assert model.nq == model.nv == 2
    np.testing.assert_allclose(model.gravity.linear, [0, 0, -9.81])
    return model, model.createData()


# Free motion of two_link: small swing about hanging, a large swing with initial velocity, and a
# fall from near horizontal (chaotic double pendulum, up to ~11 J of kinetic energy).
Q0 = torch.tensor([[HANG + 0.3, 0.2], [HANG + 1.0, -0.5], [0.3, -0.5]], dtype=F64)
QD0 = torch.tensor([[0.0, 0.0], [0.5, -1.0], [0.0, 0.0]], dtype=F64)
FREE_CONTROL_DT = 1e-2  # long control interval: fewer controller calls, the plant still steps 1 ms


@pytest.fixture(scope="module")
def free_rk4(two_link):
    """1 s of passive two_link motion, RK4, dt = 1 ms (one rollout shared by three tests)."""
    return _passive(two_link, Q0, QD0, 1.0, FREE_CONTROL_DT, "rk4")


# ---------------------------------------------------------------------------------------------
# energy
# ---------------------------------------------------------------------------------------------
def test_rk4_passive_energy_drift(free_rk4):
    plant, traj = free_rk4
    err = _energy_error(plant, traj)
    _note("rk4 two_link 1 s relative energy drift (max over 3 states)", err.max())
    assert float(err.max()) < 1e-6
    # the test is not vacuous: the arm really moves and exchanges energy
    assert float((traj.q[-1] - traj.q[0]).abs().max()) > 0.1
    assert float(D.kinetic_energy(plant.robot, traj.q, traj.qd).amax(0).min()) > 0.5


@pytest.mark.slow
def test_rk4_passive_energy_drift_10s(two_link):
    plant, traj = _passive(two_link, Q0, QD0, 10.0, FREE_CONTROL_DT, "rk4")
    err = _energy_error(plant, traj)
    for b in range(3):
        _note(f"rk4 two_link 10 s relative energy drift, state {b}", err[:, b].max())
    assert float(err.max()) < 1e-6


def _window_max(err, windows):
    T = err.shape[0]
    return torch.stack([err[i * (T - 1) // windows:(i + 1) * (T - 1) // windows + 1].amax(0) for i in range(windows)])


def test_semi_implicit_energy_bounded_euler_drifts():
    """Pendulum (one_link + 1 kg payload: constant M, so semi-implicit Euler is symplectic Euler):
    the semi-implicit energy error oscillates with a constant envelope over 3 periods, explicit
    Euler's grows linearly; both first order (h = 2 ms)."""
    robot = load_robot("one_link").with_payload(1.0)
    q0 = torch.tensor([[1.0], [2.5]], dtype=F64)  # moderate and large (nonlinear) swings
    env = {}
    for integ in ("semi_implicit", "euler"):
        plant, traj = _passive(robot, q0, torch.zeros_like(q0), 6.0, 1e-2, integ, dt=2e-3)
        env[integ] = _window_max(_energy_error(plant, traj), 4)  # (4 windows, B)
    semi, euler = env["semi_implicit"], env["euler"]
    _note("pendulum semi_implicit energy error, last/first window", (semi[-1] / semi[0]).max())
    _note("pendulum euler energy error, last/first window", (euler[-1] / euler[0]).min())
    assert torch.all((semi[-1] / semi[0] - 1).abs() < 0.02)  # bounded: same envelope in every window
    ratio = euler / euler[0]
    assert torch.all(ratio[-1] > 3.5)  # ~linear growth: window i holds ~(i + 1) x the first
    torch.testing.assert_close(ratio, torch.arange(1, 5, dtype=F64)[:, None].expand_as(ratio), rtol=0.15, atol=0)
    assert torch.all(euler[-1] > 10 * semi[-1])


def test_semi_implicit_energy_bounded_two_link(two_link):
    """Double pendulum, small/moderate swings about hanging: semi-implicit Euler's energy error
    stays within a slowly varying envelope (M(q) is not constant, so the scheme is only nearly
    symplectic), explicit Euler's grows linearly and is >10x larger after 4 s."""
    q0 = torch.tensor([[HANG + 0.3, 0.2], [HANG + 0.6, -0.4]], dtype=F64)
    env = {}
    for integ in ("semi_implicit", "euler"):
        plant, traj = _passive(two_link, q0, torch.zeros_like(q0), 4.0, 1e-2, integ, dt=2e-3)
        env[integ] = _window_max(_energy_error(plant, traj), 4)
    semi, euler = env["semi_implicit"], env["euler"]
    _note("two_link semi_implicit energy error, last/first window", (semi[-1] / semi[0]).max())
    _note("two_link euler energy error, last/first window", (euler[-1] / euler[0]).min())
    assert torch.all(semi[-1] / semi[0] < 2.0)
    assert torch.all(euler[-1] / euler[0] > 3.5)
    assert torch.all(euler[-1] > 10 * semi[-1])


# ---------------------------------------------------------------------------------------------
# free motion vs Pinocchio and MuJoCo
# ---------------------------------------------------------------------------------------------
def _pin_free(pin_model, q0, qd0, T, substeps, h, scheme):
    model, data = pin_model
    tau = np.zeros(model.nv)
    f = lambda q, v: pin.aba(model, data, q, v, tau).copy()  # noqa: E731
    return _integrate_np(lambda k: f, q0, qd0, T, substeps, h, scheme)


def test_free_motion_rk4_matches_pinocchio(free_rk4, pin_two_link):
    _, traj = free_rk4
    T = traj.q.shape[0]
    worst = 0.0
    for b in range(Q0.shape[0]):
        Q, V = _pin_free(pin_two_link, Q0[b].numpy(), QD0[b].numpy(), T, 10, 1e-3, _rk4_np)
        worst = max(worst, np.abs(traj.q[:, b].numpy() - Q).max(), np.abs(traj.qd[:, b].numpy() - V).max() / 10)
        np.testing.assert_allclose(traj.q[:, b].numpy(), Q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(traj.qd[:, b].numpy(), V, rtol=0, atol=1e-8)
    _note("free motion rk4 1 s vs pinocchio, max |dq| (rad)", worst)


def test_free_motion_semi_implicit_matches_pinocchio(two_link, pin_two_link):
    _, traj = _passive(two_link, Q0, QD0, 0.5, FREE_CONTROL_DT, "semi_implicit")
    T = traj.q.shape[0]
    worst = 0.0
    for b in range(Q0.shape[0]):
        Q, V = _pin_free(pin_two_link, Q0[b].numpy(), QD0[b].numpy(), T, 10, 1e-3, _semi_implicit_np)
        worst = max(worst, np.abs(traj.q[:, b].numpy() - Q).max())
        np.testing.assert_allclose(traj.q[:, b].numpy(), Q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(traj.qd[:, b].numpy(), V, rtol=0, atol=1e-8)
    _note("free motion semi_implicit 0.5 s vs pinocchio, max |dq| (rad)", worst)


def _mjcf_two_link(robot) -> str:
    """The two_link URDF as MJCF: hinges about x, links along y, URDF masses/COMs/inertias."""
    assert robot.parents == (-1, 0)
    g = lambda x: " ".join(f"{float(v):.17g}" for v in x)  # noqa: E731

    def inertial(i):
        I = robot.inertia[i].numpy()
        full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
        return f'<inertial pos="{g(robot.com[i])}" mass="{float(robot.mass[i]):.17g}" fullinertia="{g(full)}"/>'

    def joint(i):
        return (f'<joint name="{robot.joint_names[i]}" type="hinge" axis="{g(robot.axis[i])}" pos="0 0 0" '
                'damping="0" armature="0" frictionloss="0" stiffness="0" limited="false"/>')

    assert torch.equal(robot.tree_rot, torch.eye(3, dtype=F64).expand(2, 3, 3))
    return f"""<mujoco model="two_link">
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <worldbody>
    <body name="link1" pos="{g(robot.tree_pos[0])}">
      {joint(0)}
      {inertial(0)}
      <body name="link2" pos="{g(robot.tree_pos[1])}">
        {joint(1)}
        {inertial(1)}
      </body>
    </body>
  </worldbody>
</mujoco>"""


def test_free_motion_rk4_matches_mujoco(free_rk4, two_link):
    """MuJoCo's RK4 (same four stages on the same ODE): agreement to rounding, ~1e-14 rad seen."""
    mj = mujoco.MjModel.from_xml_string(_mjcf_two_link(two_link))
    data = mujoco.MjData(mj)
    np.testing.assert_allclose(mj.body_mass[1:], two_link.mass.numpy(), rtol=1e-15)
    assert mj.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and mj.nv == 2
    _, traj = free_rk4
    T = traj.q.shape[0]
    worst = 0.0
    for b in range(Q0.shape[0]):
        mujoco.mj_resetData(mj, data)
        data.qpos[:], data.qvel[:] = Q0[b].numpy(), QD0[b].numpy()
        Q, V = [], []
        for _ in range(T):
            Q.append(data.qpos.copy())
            V.append(data.qvel.copy())
            for _ in range(10):
                mujoco.mj_step(mj, data)
        Q, V = np.array(Q), np.array(V)
        worst = max(worst, np.abs(traj.q[:, b].numpy() - Q).max())
        np.testing.assert_allclose(traj.q[:, b].numpy(), Q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(traj.qd[:, b].numpy(), V, rtol=0, atol=1e-8)
    _note("free motion rk4 1 s vs mujoco, max |dq| (rad)", worst)


# ---------------------------------------------------------------------------------------------
# zero-order hold
# ---------------------------------------------------------------------------------------------
def _piecewise_torque(k, q, qd):
    """A different torque every control interval (depends on k only), per batch element."""
    b = torch.arange(q.shape[0], dtype=F64)[:, None]
    j = torch.arange(q.shape[1], dtype=F64)[None]
    return 4.0 * torch.sin(0.7 * k + 1.3 * j + 0.5 * b) + 2.0 * (j == 0)


def test_zoh_torque_mode_matches_independent_integration(two_link, pin_two_link):
    control_dt, T, B = 4e-3, 25, 2
    plant = Plant(robot=two_link, friction=())
    ref = _zero_ref((T - 1) * control_dt, control_dt, B, 2)
    ctrl = Scripted(_piecewise_torque, 2, control_dt)
    q0 = torch.tensor([[0.1, -0.2], [HANG, 0.3]], dtype=F64)
    traj = simulate(plant, ctrl, ref, dt=1e-3, control_dt=control_dt, integrator="rk4", q0=q0, qd0=torch.zeros_like(q0))
    # called exactly once per control instant, with the state at that instant; u is what it output
    assert ctrl.calls == T and traj.u.shape == (T, B, 2)
    torch.testing.assert_close(traj.u, torch.stack(ctrl.outputs), rtol=0, atol=0)
    torch.testing.assert_close(torch.stack([m[0] for m in ctrl.meas]), traj.q, rtol=0, atol=0)
    torch.testing.assert_close(torch.stack([m[1] for m in ctrl.meas]), traj.qd, rtol=0, atol=0)
    torch.testing.assert_close(traj.tau, traj.u, rtol=0, atol=0)  # inside the torque limit
    torch.testing.assert_close(traj.t, ref.t, rtol=0, atol=0)
    # the plant sees u_k constant over the 4 substeps: an independent RK4 with u held agrees
    model, data = pin_two_link
    u = traj.u.detach().numpy()
    for b in range(B):
        f_of_k = lambda k: (lambda q, v: pin.aba(model, data, q, v, u[k, b]).copy())  # noqa: E731
        Q, V = _integrate_np(f_of_k, q0[b].numpy(), np.zeros(2), T, 4, 1e-3, _rk4_np)
        np.testing.assert_allclose(traj.q[:, b].detach().numpy(), Q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(traj.qd[:, b].detach().numpy(), V, rtol=0, atol=1e-11)
        # recorded acceleration: at the start of each interval
        qdd0 = np.array([pin.aba(model, data, Q[k], V[k], u[k, b]) for k in range(T)])
        np.testing.assert_allclose(traj.qdd[:, b].detach().numpy(), qdd0, rtol=0, atol=1e-10)


def test_zoh_servo_mode_exact_discretisation():
    """one_link servo (linear: no friction, no saturation, no gravity): the position command u_k is
    held for the 4 substeps of a 4 ms control interval, the torque changes only through q, q̇, so
    the samples follow x_{k+1} = e^{AT} x_k + ∫_0^T e^{As} ds b u_k exactly (up to RK4's O(h^4))."""
    robot = load_robot("one_link")
    robot = robot.replace(actuators=dataclasses.replace(robot.actuators,
                                                        torque_limit=torch.full((1,), math.inf, dtype=F64)))
    servo = ServoLoop(voltage_limit=1e6)
    plant = Plant(robot=robot, mode="servo", friction=(), servo=servo)
    kp, kv = (float(g) for g in servo.equivalent_gains(robot.actuators.motor_constant))
    J = float(robot.inertia[0, 0, 0] + robot.armature[0])
    control_dt, T = 4e-3, 60
    gen = torch.Generator().manual_seed(5)
    commands = 0.3 * torch.randn(T, 2, 1, generator=gen, dtype=F64)
    ctrl = Scripted(lambda k, q, qd: commands[k], 1, control_dt)
    ref = _zero_ref((T - 1) * control_dt, control_dt, 2, 1)
    q0 = torch.tensor([[0.0], [0.2]], dtype=F64)
    traj = simulate(plant, ctrl, ref, dt=1e-3, control_dt=control_dt, q0=q0, qd0=torch.zeros_like(q0))
    assert ctrl.calls == T
    torch.testing.assert_close(traj.u, commands, rtol=0, atol=0)
    # the torque at each control instant is the servo law evaluated there
    torch.testing.assert_close(traj.tau, kp * (traj.u - traj.q) - kv * traj.qd, rtol=1e-13, atol=1e-13)
    A = np.array([[0.0, 1.0], [-kp / J, -kv / J]])
    Mx = np.zeros((3, 3))
    Mx[:2, :2], Mx[:2, 2] = A, [0.0, kp / J]
    Phi = _expm(Mx * control_dt)
    for b in range(2):
        x, X = np.array([float(q0[b, 0]), 0.0]), []
        for k in range(T):
            X.append(x.copy())
            x = Phi[:2, :2] @ x + Phi[:2, 2] * float(commands[k, b, 0])
        X = np.array(X)
        np.testing.assert_allclose(traj.q[:, b, 0].numpy(), X[:, 0], rtol=0, atol=1e-10)
        np.testing.assert_allclose(traj.qd[:, b, 0].numpy(), X[:, 1], rtol=0, atol=1e-9)


def test_disturbance_held_per_integration_step():
    """T_d is sampled on the 1 ms grid and held over each integration step, entering as τ - T_d."""
    robot = load_robot("one_link")  # balanced link: no gravity torque
    dist = Disturbance("sinusoid", {"amplitude": 0.5, "omega": 40.0, "phase": 0.3})
    plant = Plant(robot=robot, friction=(), disturbance=dist)
    control_dt, T = 2e-3, 100
    ref = _zero_ref((T - 1) * control_dt, control_dt, 1, 1)
    traj = simulate(plant, PID(0.0, dof=1, dt=2e-3), ref, q0=torch.zeros(1, 1, dtype=F64),
                    qd0=torch.zeros(1, 1, dtype=F64))
    J, h = float(robot.inertia[0, 0, 0]), 1e-3
    q = v = 0.0
    Q = []
    for i in range(2 * T):
        if i % 2 == 0:
            Q.append(q)
        a = -0.5 * math.sin(40.0 * i * h + 0.3) / J  # RK4 of a constant acceleration is exact
        q, v = q + h * v + 0.5 * h * h * a, v + h * a
    np.testing.assert_allclose(traj.q[:, 0, 0].numpy(), np.array(Q), rtol=0, atol=1e-13)
    assert abs(Q[-1]) > 1e-4


# ---------------------------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------------------------
GC_DT = 2e-3


@pytest.fixture(scope="module")
def gc_setup(two_link):
    ref = sine(time_grid(9 * GC_DT, GC_DT), batch=2, dof=2, amplitude=(0.3, 0.2), omega=(5.0, 7.0), offset=(0.1, -0.2))
    q0 = ref.q[0] + torch.tensor([[0.05, -0.03], [-0.02, 0.04]], dtype=F64)
    return two_link, ref, q0  # 10 control steps, batch 2


GAINS = ([50.0, 30.0], [5.0, 3.0], [4.0, 2.0])


@pytest.mark.parametrize("integrator", ["semi_implicit", "rk4"])
def test_gradcheck_pid_gains(gc_setup, integrator):
    robot, ref, q0 = gc_setup
    plant = Plant(robot=robot)  # viscous + smooth Coulomb friction in the loop

    def f(kp, ki, kd):
        traj = simulate(plant, PID(kp, ki, kd, dt=GC_DT), ref, integrator=integrator, q0=q0)
        return traj.q[-1], traj.qd[-1], traj.u[-1]

    gains = tuple(torch.tensor(g, dtype=F64, requires_grad=True) for g in GAINS)
    assert torch.autograd.gradcheck(f, gains)


@pytest.mark.parametrize("integrator", ["semi_implicit", "rk4"])
def test_gradcheck_plant_mass(gc_setup, integrator):
    robot, ref, q0 = gc_setup
    ctrl = PID(*GAINS, dt=GC_DT)

    def f(mass):
        traj = simulate(Plant(robot=robot.replace(mass=mass)), ctrl, ref, integrator=integrator, q0=q0)
        return traj.q[-1], traj.qd[-1]

    mass = robot.mass.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (mass,))


def _loss_and_grads(robot, ref, q0, integrator="semi_implicit", loss_on=slice(None), **kwargs):
    gains = [torch.tensor(g, dtype=F64, requires_grad=True) for g in GAINS]
    mass = robot.mass.clone().requires_grad_(True)
    q0 = q0.clone().requires_grad_(True)
    traj = simulate(Plant(robot=robot.replace(mass=mass)), PID(*gains, dt=GC_DT), ref, integrator=integrator, q0=q0,
                    **kwargs)
    loss = (traj.error[loss_on] ** 2).sum() + 0.1 * (traj.u[loss_on] ** 2).sum() * 1e-3
    grads = torch.autograd.grad(loss, [*gains, mass, q0], allow_unused=True)
    return traj, loss, [torch.zeros_like(x) if g is None else g for g, x in zip(grads, [*gains, mass, q0])]


@pytest.fixture(scope="module")
def long_ref(two_link):
    ref = sine(time_grid(11 * GC_DT, GC_DT), batch=2, dof=2, amplitude=(0.3, 0.2), omega=(5.0, 7.0), offset=(0.1, -0.2))
    q0 = ref.q[0] + torch.tensor([[0.05, -0.03], [-0.02, 0.04]], dtype=F64)
    return two_link, ref, q0  # 12 control steps


@pytest.mark.parametrize(
    "kwargs",
    [{"truncate_every": 12}, {"truncate_every": 100}, {"checkpoint_every": 5}, {"checkpoint_every": 1},
     {"checkpoint_every": 4, "truncate_every": 12}],
    ids=["trunc=T", "trunc>T", "ckpt5", "ckpt1", "ckpt4+trunc=T"],
)
def test_truncation_off_and_checkpointing_equal_plain_gradients(long_ref, kwargs):
    robot, ref, q0 = long_ref
    traj0, loss0, g0 = _loss_and_grads(robot, ref, q0)
    traj1, loss1, g1 = _loss_and_grads(robot, ref, q0, **kwargs)
    torch.testing.assert_close(loss1, loss0, rtol=0, atol=0)
    for name in ("q", "qd", "qdd", "u", "tau", "q_meas"):
        torch.testing.assert_close(getattr(traj1, name), getattr(traj0, name), rtol=0, atol=0)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)
    assert all(float(g.abs().max()) > 0 for g in g0)


def test_checkpointing_rk4_equals_plain(long_ref):
    robot, ref, q0 = long_ref
    _, _, g0 = _loss_and_grads(robot, ref, q0, integrator="rk4")
    _, _, g1 = _loss_and_grads(robot, ref, q0, integrator="rk4", checkpoint_every=5)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_truncated_bptt_cuts_gradient_at_segment_boundaries(long_ref):
    robot, ref, q0 = long_ref
    _, _, g_plain = _loss_and_grads(robot, ref, q0)
    _, _, g_trunc = _loss_and_grads(robot, ref, q0, truncate_every=4)
    assert any(float((a - b).abs().max()) > 1e-8 for a, b in zip(g_trunc, g_plain))  # it does truncate
    # a loss on the first segment only is unaffected by truncation
    _, _, a = _loss_and_grads(robot, ref, q0, loss_on=slice(0, 4))
    _, _, b = _loss_and_grads(robot, ref, q0, loss_on=slice(0, 4), truncate_every=4)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-14)
    # a loss on later segments only: no gradient reaches the initial state through the cut
    _, _, c = _loss_and_grads(robot, ref, q0, loss_on=slice(4, None), truncate_every=4)
    _, _, d = _loss_and_grads(robot, ref, q0, loss_on=slice(4, None))
    assert torch.all(c[-1] == 0) and float(d[-1].abs().max()) > 0
    # ... but still to the parameters (each segment depends on them)
    assert all(float(g.abs().max()) > 0 for g in c[:-1])


# ---------------------------------------------------------------------------------------------
# batching and randomization
# ---------------------------------------------------------------------------------------------
def test_batch_equals_loop(two_link):
    t = time_grid(0.1, 2e-3)
    refs = [sine(t, dof=2, amplitude=(0.2, 0.1), omega=(3.0, 5.0)),
            sine(t, dof=2, amplitude=(-0.1, 0.3), omega=(7.0, 2.0), offset=(0.5, 0.0)),
            step(t, dof=2, amplitude=(0.3, -0.2), smoothing=0.05)]
    ref = concat_batch(refs)
    plant = Plant(robot=two_link)
    ctrl = PID([80.0, 40.0], [10.0, 5.0], [6.0, 3.0], dt=2e-3)
    batched = simulate(plant, ctrl, ref)
    for b, r in enumerate(refs):
        single = simulate(plant, ctrl, r)
        for name in ("q", "qd", "qdd", "u", "tau", "q_meas", "q_ref"):
            torch.testing.assert_close(getattr(batched, name)[:, b:b + 1], getattr(single, name),
                                       rtol=1e-13, atol=1e-13)
        for key in single.info:
            torch.testing.assert_close(batched.info[key][:, b:b + 1], single.info[key], rtol=0, atol=0)
    assert float((batched.q[:, 0] - batched.q[:, 1]).abs().max()) > 0.1


def test_randomized_plant_batch_equals_individual_plants(two_link):
    B = 3
    rand = PlantRandomization(payload=(0.0, 2.0), friction_scale=(0.5, 3.0), inertia_scale=(0.7, 1.3))
    base = Plant(robot=two_link)
    plant = randomize_plant(base, B, seed=4, randomization=rand)
    v = rand.sample(B, 4)
    ref = sine(time_grid(0.1, 2e-3), batch=B, dof=2, amplitude=(0.3, 0.2), omega=(6.0, 9.0))
    ctrl = PID([60.0, 30.0], 0.0, [5.0, 2.0], dt=2e-3)
    batched = simulate(plant, ctrl, ref, integrator="semi_implicit")
    outs = []
    for b in range(B):
        s = float(v["inertia_scale"][b])
        robot_b = two_link.replace(mass=two_link.mass * s,
                                   inertia=two_link.inertia * s).with_payload(float(v["payload"][b]))
        plant_b = dataclasses.replace(base, robot=robot_b,
                                      friction_scale=torch.full((2,), float(v["friction_scale"][b]), dtype=F64))
        ref_b = Reference(ref.t, ref.q[:, b:b + 1], ref.qd[:, b:b + 1], ref.qdd[:, b:b + 1])
        single = simulate(plant_b, ctrl, ref_b, integrator="semi_implicit")
        torch.testing.assert_close(batched.q[:, b:b + 1], single.q, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(batched.tau[:, b:b + 1], single.tau, rtol=1e-12, atol=1e-11)
        outs.append(single.q)
    assert float((outs[0] - outs[1]).abs().max()) > 1e-4  # the plants really differ


def test_locked_puma_matches_one_joint_model():
    """PUMA 560 with joints 2-6 welded: joint 1 (vertical axis) is a rotor of constant inertia
    M_11(q_locked) (armature included), no gravity, viscous + smooth-Coulomb friction of joint 1."""
    puma = load_robot("puma560")
    locked = {"joint2": 0.4, "joint3": -0.7, "joint4": 0.3, "joint5": 1.1, "joint6": -0.5}
    plant = Plant(robot=puma.lock_joints(locked))
    assert plant.dof == 1
    q_full = torch.tensor([[0.0, 0.4, -0.7, 0.3, 1.1, -0.5]], dtype=F64)
    J = float(D.mass_matrix(puma, q_full)[0, 0, 0])
    assert float(D.gravity_torques(puma, q_full)[0, 0]) == pytest.approx(0.0, abs=1e-12)
    control_dt, T = 2e-3, 150
    ref = step(time_grid((T - 1) * control_dt, control_dt), batch=2, dof=1, amplitude=[0.2])
    ref = Reference(ref.t, ref.q * torch.tensor([1.0, -2.0], dtype=F64)[:, None], ref.qd, ref.qdd)
    ctrl = PID(300.0, 0.0, 30.0, dof=1, dt=2e-3)
    q0 = torch.zeros(2, 1, dtype=F64)
    traj = simulate(plant, ctrl, ref, q0=q0, qd0=q0)
    a = puma.actuators
    fv, fc, lim = float(a.viscous[0]), float(a.coulomb[0]), float(a.torque_limit[0])
    for b in range(2):
        q_target = float(ref.q[0, b, 0])
        Q, V = [], []
        q, v = np.zeros(1), np.zeros(1)
        for k in range(T):
            Q.append(q.copy())
            V.append(v.copy())
            u = np.clip(300.0 * (q_target - q) + 30.0 * (0.0 - v), -lim, lim)
            f = lambda q_, v_, u=u: (u - fv * v_ - fc * np.tanh(v_ / plant.friction_eps)) / J  # noqa: E731
            for _ in range(2):
                q, v = _rk4_np(f, q, v, 1e-3)
        np.testing.assert_allclose(traj.q[:, b].numpy(), np.array(Q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(traj.qd[:, b].numpy(), np.array(V), rtol=0, atol=1e-11)
    assert float(traj.tau.abs().max()) == pytest.approx(lim)  # the 0.4 rad step saturates joint 1
    assert float(traj.q[-1, 0, 0]) > 0.1


# ---------------------------------------------------------------------------------------------
# sensor in the loop
# ---------------------------------------------------------------------------------------------
def _noisy_run(two_link, seed, **plant_kwargs):
    plant = Plant(robot=two_link, **plant_kwargs)
    ref = sine(time_grid(0.1, 2e-3), batch=4, dof=2, amplitude=(0.2, 0.1), omega=(5.0, 8.0))
    ctrl = Recorder(PID([50.0, 30.0], 0.0, [5.0, 3.0], dt=2e-3))
    traj = simulate(plant, ctrl, ref, integrator="semi_implicit", seed=seed)
    return traj, ctrl


def test_sensor_noise_reproducible_from_seed(two_link):
    a, ca = _noisy_run(two_link, 1, sensor_noise=1e-3, velocity_noise=1e-2)
    b, _ = _noisy_run(two_link, 1, sensor_noise=1e-3, velocity_noise=1e-2)
    c, _ = _noisy_run(two_link, 2, sensor_noise=1e-3, velocity_noise=1e-2)
    for name in ("q", "q_meas", "u"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0)
    assert float((a.q_meas - c.q_meas).abs().max()) > 1e-4 and float((a.q - c.q).abs().max()) > 0
    noise_q = a.q_meas - a.q
    noise_qd = torch.stack([m[1] for m in ca.meas]) - a.qd
    assert float(noise_q.std()) == pytest.approx(1e-3, rel=0.2)  # 408 samples
    assert float(noise_qd.std()) == pytest.approx(1e-2, rel=0.2)
    assert abs(float(noise_q.mean())) < 3e-4
    # what the controller saw
    torch.testing.assert_close(torch.stack([m[0] for m in ca.meas]), a.q_meas, rtol=0, atol=0)


def test_quantization_in_the_loop(two_link):
    res = 1e-3
    traj, _ = _noisy_run(two_link, 0, quantization=res)
    k = traj.q_meas / res
    torch.testing.assert_close(k, torch.round(k), rtol=0, atol=1e-9)
    assert float((traj.q_meas - traj.q).abs().max()) <= res / 2 + 1e-12
    assert float((traj.q_meas - traj.q).abs().max()) > res / 4


def test_backlash_in_the_loop(two_link):
    width = 0.02
    traj, _ = _noisy_run(two_link, 0, backlash=width)
    q = traj.q.numpy()
    y, expected = q[0].copy(), []
    for qk in q:  # play operator, encoder starting at q0
        y = np.minimum(np.maximum(y, qk - width / 2), qk + width / 2)
        expected.append(y.copy())
    np.testing.assert_allclose(traj.q_meas.numpy(), np.array(expected), rtol=0, atol=1e-15)
    assert np.abs(traj.q_meas.numpy() - q).max() == pytest.approx(width / 2, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# non-finite states
# ---------------------------------------------------------------------------------------------
def test_nonfinite_state_raises_simulation_error(two_link):
    plant = Plant(robot=two_link)
    ref = _zero_ref(0.02, 2e-3, 3, 2)

    def bad(k, q, qd):
        u = torch.zeros_like(q)
        if k == 3:
            u[1, 0] = math.nan
        return u

    with pytest.raises(SimulationError, match=r"control step 3 \(t = 0\.0060 s\), batch element 1") as info:
        simulate(plant, Scripted(bad, 2, 2e-3), ref, integrator="semi_implicit")
    assert isinstance(info.value, FloatingPointError)
    assert "the controller output or the integration step is likely too large" in str(info.value)
    traj = simulate(plant, Scripted(bad, 2, 2e-3), ref, integrator="semi_implicit", check_finite=False)
    assert not torch.isfinite(traj.q[4, 1]).all() and torch.isfinite(traj.q[:, [0, 2]]).all()


def test_infinite_torque_without_limit_raises(two_link):
    robot = two_link.replace(actuators=dataclasses.replace(two_link.actuators,
                                                           torque_limit=torch.full((2,), math.inf, dtype=F64)))
    ref = _zero_ref(0.02, 2e-3, 2, 2)

    def huge(k, q, qd):
        u = torch.zeros_like(q)
        if k >= 5:
            u[1] = math.inf
        return u

    with pytest.raises(SimulationError, match=r"control step 5 \(t = 0\.0100 s\), batch element 1"):
        simulate(Plant(robot=robot), Scripted(huge, 2, 2e-3), ref)
    # with the plant's torque limit the same command saturates and the state stays finite
    traj = simulate(Plant(robot=two_link), Scripted(huge, 2, 2e-3), ref)
    assert torch.isfinite(traj.q).all() and float(traj.tau[-1, 1].min()) == 30.0


# ---------------------------------------------------------------------------------------------
# input validation
# ---------------------------------------------------------------------------------------------
def _bad_cases(robot):
    """{name: (simulate arguments overriding the good defaults, expected message)} and the defaults."""
    t2 = time_grid(0.02, 2e-3)
    ref = sine(t2, batch=2, dof=2)
    plant = Plant(robot=robot)
    pid = PID(1.0, dof=2, dt=2e-3)
    z = torch.zeros(2, 2, dtype=F64)
    cases = [
        ("unknown integrator", dict(integrator="rk45"),
         'unknown integrator "rk45"; choose one of euler, semi_implicit, rk4'),
        ("control period not multiple",
         dict(reference=sine(time_grid(0.025, 2.5e-3), batch=2, dof=2), controller=PID(1.0, dof=2, dt=2.5e-3)),
         r"control period 0.0025 s is not a whole multiple of the integration step 0.001 s"),
        ("control period below step", dict(dt=3e-3), "is not a whole multiple of the integration step"),
        ("control_dt vs reference", dict(control_dt=4e-3),
         r"control_dt = 0.004 s but the reference is sampled every 0.002"),
        ("controller dt", dict(controller=PID(1.0, dof=2, dt=4e-3)),
         r"controller integrates with dt = 0.004 s but the control period is 0.002"),
        ("reference dof", dict(reference=sine(t2, batch=2, dof=3)),
         "reference has 3 joints but the plant 'two_link' has 2"),
        ("controller dof", dict(controller=PID(1.0, dof=3, dt=2e-3)),
         "controller has 3 joints but the plant 'two_link' has 2"),
        ("q0 shape", dict(q0=torch.zeros(2, dtype=F64)), r"q0 must have shape \(2, 2\), got \(2,\)"),
        ("q0 batch", dict(q0=torch.zeros(3, 2, dtype=F64)), r"q0 must have shape \(2, 2\), got \(3, 2\)"),
        ("qd0 shape", dict(qd0=torch.zeros(2, 1, dtype=F64)), r"qd0 must have shape \(2, 2\), got \(2, 1\)"),
        ("truncate zero", dict(truncate_every=0),
         "truncate_every must be a positive integer number of control steps or None, got 0"),
        ("truncate negative", dict(truncate_every=-3), "truncate_every must be a positive integer"),
        ("truncate float", dict(truncate_every=2.5), "truncate_every must be a positive integer"),
        ("checkpoint zero", dict(checkpoint_every=0), "checkpoint_every must be a positive integer"),
        ("dt zero", dict(dt=0.0), "integration step dt must be a positive number of seconds, got 0.0"),
        ("dt nan", dict(dt=math.nan), "integration step dt must be a positive number"),
        ("not a reference", dict(reference=(ref.q, ref.qd, ref.qdd)),
         "reference must be a fnn_torch.sim.reference.Reference, got tuple"),
        ("reference dtype", dict(reference=ref.to(dtype=torch.float32)),
         "reference is torch.float32 on cpu but the plant is torch.float64"),
        ("plant batch", dict(plant=randomize_plant(plant, 3, randomization=PlantRandomization(payload=(0.0, 1.0)))),
         r"plant batch shape \(3,\) does not match the reference batch \(2,\)"),
    ]
    return ({name: (override, match) for name, override, match in cases},
            dict(plant=plant, controller=pid, reference=ref, q0=z, qd0=z))


BAD_INPUTS = ["unknown integrator", "control period not multiple", "control period below step",
              "control_dt vs reference", "controller dt", "reference dof", "controller dof", "q0 shape", "q0 batch",
              "qd0 shape", "truncate zero", "truncate negative", "truncate float", "checkpoint zero", "dt zero",
              "dt nan", "not a reference", "reference dtype", "plant batch"]


def test_simulate_good_defaults_run(two_link):
    _, defaults = _bad_cases(two_link)
    kwargs = dict(defaults)
    traj = simulate(kwargs.pop("plant"), kwargs.pop("controller"), kwargs.pop("reference"), **kwargs)
    assert traj.q.shape == (11, 2, 2)


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_simulate_rejects_bad_input(two_link, case):
    cases, defaults = _bad_cases(two_link)
    assert sorted(cases) == sorted(BAD_INPUTS)
    override, match = cases[case]
    kwargs = {**defaults, **override}
    plant, controller, reference = kwargs.pop("plant"), kwargs.pop("controller"), kwargs.pop("reference")
    with pytest.raises(ValueError, match=match):
        simulate(plant, controller, reference, **kwargs)


def test_trajectory_helpers(two_link):
    ref = sine(time_grid(0.01, 2e-3), batch=1, dof=2)
    traj = simulate(Plant(robot=two_link), PID([10.0, 10.0], 0.0, 1.0, dt=2e-3), ref, q0=torch.zeros(1, 2, dtype=F64))
    assert isinstance(traj, Trajectory)
    torch.testing.assert_close(traj.error, traj.q_ref - traj.q, rtol=0, atol=0)
    assert set(traj.info) == {"Kp", "Ki", "Kd"} and traj.info["Kp"].shape == (6, 1, 2)
    det = traj.detach()
    assert not det.q.requires_grad and torch.equal(det.q, traj.q)
