"""FF-NN feed-forward compensator (eq. 6-14, SPEC §5): the linear 3-4-1 network learns the servo's
inverse dynamics (eq. 10) — from synthetic eq. 9 data and from a simulated one_link servo —, the
all-joints input layout (block structure of eq. 7/8), the tanh option, serialization round trips,
and input validation."""

from __future__ import annotations

import dataclasses
import io
import math

import pytest
import torch

from fnn_torch import PID, dynamics, load_robot, make_plant, simulate
from fnn_torch.control.ffnn import FFNN
from fnn_torch.model.actuators import ServoLoop
from fnn_torch.run.serialization import controller_from_dict, controller_to_dict
from fnn_torch.sim.reference import random_smooth, time_grid

F64 = torch.float64
J_ONE_LINK = 0.149  # kg m², Table 2 / one_link.urdf


@pytest.fixture(scope="module")
def one_link():
    return load_robot("one_link")


def servo_gains(robot) -> tuple[float, float]:
    kp, kv = ServoLoop().equivalent_gains(robot.actuators.motor_constant)
    return float(kp[0]), float(kv[0])


def eq10_coefficients(robot) -> torch.Tensor:
    """[1, k_v/k_p, J/k_p] of eq. 10 for one_link (k_p = 9.6 N m/rad, k_v = 2.4 N m s/rad)."""
    kp, kv = servo_gains(robot)
    return torch.tensor([1.0, kv / kp, J_ONE_LINK / kp], dtype=F64)


def fit_linear_ffnn(X: torch.Tensor, u: torch.Tensor, steps: int = 300, lr: float = 0.05, seed: int = 0) -> FFNN:
    """Train a linear 3-4-1 FF-NN on E = ½ (Φ̂ - Φ)² (eq. 14) with Adam; inputs/output scaled by their std."""
    net = FFNN(1, input_scale=X.std(0), output_scale=u.std(), seed=seed)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        opt.zero_grad()
        pred = net(X[:, 0:1], X[:, 1:2], X[:, 2:3])[:, 0]
        loss = 0.5 * ((pred - u) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
    return net


def relative_errors(c: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (c / target - 1.0).abs()


# -- learning the inverse dynamics of the servo (eq. 9-14) ---------------------------------------
def test_eq10_coefficients_of_one_link(one_link):
    """The numbers the fits must reach: J of the model is 0.149 and k_p, k_v follow Table 2."""
    J = float(dynamics.mass_matrix(one_link, torch.zeros(1, dtype=F64))[0, 0])
    assert J == pytest.approx(J_ONE_LINK, rel=1e-12)
    kp, kv = servo_gains(one_link)
    assert kp == pytest.approx(0.8 * 1.2 * 10.0) and kv == pytest.approx(0.8 * 1.2 * 2.5)


def test_linear_ffnn_learns_eq10_from_synthetic_servo_data(one_link):
    target = eq10_coefficients(one_link)
    t = time_grid(4.0, 0.02)
    ref = random_smooth(t, batch=3, amplitude=0.5, bandwidth=1.0, seed=3)
    X = torch.stack([ref.q, ref.qd, ref.qdd], -1).reshape(-1, 3)  # I(k) = [r, ṙ, r̈], eq. 11
    u = X @ target  # eq. 10
    net = fit_linear_ffnn(X, u)
    c = net.effective_coefficients().detach()
    assert c.shape == (1, 3)
    err = relative_errors(c[0], target)
    print(f"synthetic eq. 9 data: c = {c[0].tolist()}, relative errors {err.tolist()}")
    assert torch.all(err < 1e-2), (c, target)


def test_linear_ffnn_learns_eq10_from_simulated_one_link_servo(one_link):
    """Drive the linear servo plant (no friction, no voltage/torque limit) open loop with a known
    position command u(t), measure (q, q̇, q̈), regress u on them: the net recovers eq. 10."""
    unlimited = dataclasses.replace(one_link.actuators, torque_limit=torch.full((1,), math.inf, dtype=F64))
    robot = one_link.replace(actuators=unlimited)
    plant = make_plant(robot, mode="servo", friction=(), servo=ServoLoop(voltage_limit=1e9))
    t = time_grid(1.2, 2e-3)
    command = random_smooth(t, batch=2, amplitude=0.5, bandwidth=2.0, seed=5)
    open_loop = PID(0.0, dof=1, dt=2e-3, feedforward="position")  # u = q_d: the command, no feedback
    with torch.no_grad():
        traj = simulate(plant, open_loop, command, dt=2e-3)
    torch.testing.assert_close(traj.u, command.q, rtol=0, atol=0)
    # the plant really moved, and lags the command (otherwise the regression would be degenerate)
    assert float((traj.q - command.q).abs().max()) > 1e-2
    X = torch.stack([traj.q, traj.qd, traj.qdd], -1)[::3].reshape(-1, 3)
    u = traj.u[::3].reshape(-1)
    net = fit_linear_ffnn(X, u)
    target = eq10_coefficients(one_link)
    c = net.effective_coefficients().detach()[0]
    err = relative_errors(c, target)
    print(f"simulated one_link servo: c = {c.tolist()}, target {target.tolist()}, relative errors {err.tolist()}")
    assert torch.all(err < 1e-2), (c, target)
    # and the net is a working inverse: its prediction reproduces the command
    with torch.no_grad():
        pred = net(traj.q, traj.qd, traj.qdd)
    assert float((pred - traj.u).abs().max()) < 1e-2 * float(traj.u.abs().max())


def test_effective_coefficients_is_the_linear_map_with_scales():
    net = FFNN(2, hidden=4, input_scale=[[0.5, 2.0, 4.0], [1.0, 3.0, 0.25]], output_scale=[2.0, 0.5], seed=1)
    g = torch.Generator().manual_seed(0)
    qd, qdd_, qddd = (torch.randn(5, 2, generator=g, dtype=F64) for _ in range(3))
    with torch.no_grad():
        out = net(qd, qdd_, qddd)
        c = net.effective_coefficients()
    expected = (c * torch.stack([qd, qdd_, qddd], -1)).sum(-1)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)


# -- layouts and options -------------------------------------------------------------------------
def test_all_joints_layout_is_block_structure_of_eq7():
    """x1 = [q_d1 q_d2 q̇_d1 q̇_d2 q̈_d1 q̈_d2] (eq. 8) feeds every joint's net; with weights only on a
    joint's own entries (the diagonal blocks of eq. 7) the all-joints net equals per-joint nets."""
    n = 2
    per_joint = FFNN(n, seed=3)
    full = FFNN(n, all_joints=True, seed=4)
    assert full.inputs == 3 * n and full.w1.shape == (n, 4, 3 * n)
    g = torch.Generator().manual_seed(1)
    q_d, qd_d, qdd_d = (torch.randn(7, n, generator=g, dtype=F64) for _ in range(3))
    x = full.features(q_d, qd_d, qdd_d)
    assert x.shape == (7, n, 3 * n)
    for j in range(n):
        torch.testing.assert_close(x[:, j], torch.cat([q_d, qd_d, qdd_d], -1), rtol=0, atol=0)
    assert per_joint.features(q_d, qd_d, qdd_d).shape == (7, n, 3)
    with torch.no_grad():
        full.w1.zero_()
        for j in range(n):
            own = [j, n + j, 2 * n + j]  # joint j's r, ṙ, r̈ inside x1
            full.w1[j][:, own] = per_joint.w1[j]
        full.w2.copy_(per_joint.w2)
        torch.testing.assert_close(full(q_d, qd_d, qdd_d), per_joint(q_d, qd_d, qdd_d), rtol=1e-13, atol=1e-13)
        c = full.effective_coefficients()
    assert c.shape == (n, 3 * n)
    for j in range(n):
        others = [k for k in range(3 * n) if k not in (j, n + j, 2 * n + j)]
        assert torch.all(c[j, others] == 0)
    # an off-diagonal block couples joint 2's reference into joint 1's command
    with torch.no_grad():
        full.w1[0, :, n + 1] = 1.0
        bumped = qd_d.clone()
        bumped[:, 1] += 1.0
        delta = full(q_d, bumped, qdd_d) - full(q_d, qd_d, qdd_d)
        own_delta = per_joint(q_d, bumped, qdd_d) - per_joint(q_d, qd_d, qdd_d)
    assert float(delta[:, 0].abs().min()) > 0.1  # before: joint 1 did not see q̇_d2 at all
    torch.testing.assert_close(delta[:, 0], own_delta[:, 0] + full.w2[0].detach().sum() * 1.0, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(delta[:, 1], own_delta[:, 1], rtol=1e-12, atol=1e-12)  # joint 2's block is untouched


def test_tanh_option_shapes_and_effective_coefficients_raises():
    net = FFNN(3, hidden=5, activation="tanh", seed=0)
    assert net.b1.shape == (3, 5) and net.b2.shape == (3,)
    x = torch.randn(4, 2, 3, dtype=F64)
    out = net(x, x, x)
    assert out.shape == (4, 2, 3) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="linear network"):
        net.effective_coefficients()
    # a saturating net: output bounded by Σ|w2| + |b2| (times output_scale)
    with torch.no_grad():
        big = net(1e6 * x, 1e6 * x, 1e6 * x)
    bound = net.w2.detach().abs().sum(-1) + net.b2.detach().abs()
    assert torch.all(big.abs() <= bound + 1e-12)
    linear = FFNN(3)
    assert not hasattr(linear, "b1") and not hasattr(linear, "b2")


def test_seed_reproducible_and_dtype_follows_input():
    a, b = FFNN(2, seed=7), FFNN(2, seed=7)
    torch.testing.assert_close(a.w1, b.w1, rtol=0, atol=0)
    x = torch.randn(3, 2, dtype=torch.float32)
    assert a(x, x, x).dtype == torch.float32


# -- serialization -------------------------------------------------------------------------------
def roundtrip(module):
    buf = io.BytesIO()
    torch.save(controller_to_dict(module), buf)
    buf.seek(0)
    return controller_from_dict(torch.load(buf, weights_only=True))


@pytest.mark.parametrize("options", [dict(), dict(activation="tanh", hidden=6), dict(all_joints=True),
                                     dict(all_joints=True, activation="tanh")],
                         ids=["linear", "tanh", "all_joints", "all_joints_tanh"])
def test_save_load_roundtrip_identical_outputs(options):
    input_scale = [0.5, 2.0, 3.0] * (2 if options.get("all_joints") else 1)
    net = FFNN(2, input_scale=input_scale, output_scale=[1.5, 0.7], seed=2, **options)
    if "b1" in dict(net.named_parameters()):
        with torch.no_grad():
            net.b1.normal_()
            net.b2.normal_()
    loaded = roundtrip(net)
    assert isinstance(loaded, FFNN) and loaded.model_args() == net.model_args()
    x = torch.randn(5, 2, dtype=F64)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, 2 * x, -x), net(x, 2 * x, -x), rtol=0, atol=0)
    torch.testing.assert_close(loaded.input_scale, net.input_scale, rtol=0, atol=0)


def test_load_refuses_other_architecture():
    data = controller_to_dict(FFNN(1, hidden=5))
    data["model_args"]["hidden"] = 4  # hidden=5 tensors into hidden=4 args
    with pytest.raises(ValueError, match=r"'w1'.*\(1, 5, 3\).*\(1, 4, 3\)"):
        controller_from_dict(data)
    tanh = controller_to_dict(FFNN(1, activation="tanh"))
    tanh["model_args"].update(activation="linear", bias=False)  # b1, b2 are not part of a bias-free linear net
    with pytest.raises(ValueError, match=r"unexpected \['b1', 'b2'\]"):
        controller_from_dict(tanh)
    tanh["model_args"]["bias"] = True  # a linear net with an output bias has b2 but no hidden biases
    with pytest.raises(ValueError, match=r"unexpected \['b1'\]"):
        controller_from_dict(tanh)
    with pytest.raises(ValueError, match="for 1 joints, but the robot has 2"):
        controller_from_dict(controller_to_dict(FFNN(1)), dof=2)
    with pytest.raises(ValueError, match="expected a 'fngs' controller, got 'ffnn'"):
        controller_from_dict(controller_to_dict(FFNN(1)), kind="fngs")


# -- validation ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, message", [
    (dict(dof=1, activation="relu"), 'unknown FF-NN activation "relu"'),
    (dict(dof=0), "dof must be a positive integer"),
    (dict(dof=1.5), "dof must be a positive integer"),
    (dict(dof=1, hidden=0), "hidden must be a positive integer"),
    (dict(dof=1, hidden=2.0), "hidden must be a positive integer"),
    (dict(dof=1, input_scale=0.0), "input_scale must be > 0"),
    (dict(dof=1, input_scale=[1.0, -1.0, 1.0]), "input_scale must be > 0"),
    (dict(dof=1, input_scale=[1.0, 1.0]), r"input_scale must broadcast to shape \(1, 3\)"),
    (dict(dof=2, output_scale=[1.0, 1.0, 1.0]), r"output_scale must broadcast to shape \(2,\)"),
    (dict(dof=1, output_scale=-2.0), "output_scale must be > 0"),
])
def test_bad_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FFNN(**kwargs)


def test_output_bias_recovers_a_constant_offset():
    """bias=True: u = c·[r, ṙ, r̈] + b is fitted exactly (the offset carries gravity at a working point)."""
    from fnn_torch.learn.training import fit_ffnn

    torch.manual_seed(0)
    r, rd, rdd = (torch.randn(2048, 1, dtype=torch.float64) for _ in range(3))
    coeffs, offset = torch.tensor([1.0, 0.25, 0.0155], dtype=torch.float64), 0.16
    u = coeffs[0] * r + coeffs[1] * rd + coeffs[2] * rdd + offset
    net = FFNN(1, bias=True, seed=0, output_scale=u.std(0))
    fit_ffnn(net, (r, rd, rdd), u, iterations=1500, lr=0.02, batch_size=256)
    torch.testing.assert_close(net.effective_coefficients()[0].detach(), coeffs, rtol=0.01, atol=1e-4)
    assert float(net.effective_offset()[0].detach()) == pytest.approx(offset, rel=0.01)
    zero = torch.zeros(1, 1, dtype=torch.float64)
    assert float(net(zero, zero, zero).detach()) == pytest.approx(float(net.effective_offset()[0].detach()), rel=1e-12)
    assert FFNN(1).effective_offset().tolist() == [0.0]  # the paper's bias-free network
    with pytest.raises(ValueError, match="linear network"):
        FFNN(1, activation="tanh").effective_offset()
