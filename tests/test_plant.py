"""Plant components in isolation (SPEC §4): friction registry against its formulas, actuators
(torque / servo, eq. 9), disturbance generators, sensor model (noise, quantization, backlash),
per-element randomization, payload and locked joints (``RobotModel.lock_joints`` against the
full model's dynamics), and the input validation of each of them. Everything in float64.

Closed-loop behaviour (rollouts) lives in ``test_rollout.py`` and
``test_controllers_reference.py``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from fnn_torch import dynamics as D
from fnn_torch import load_robot
from fnn_torch.model.actuators import ServoLoop, deadzone
from fnn_torch.model.friction import FRICTION_MODELS, FrictionParams, check_friction_models, friction_torque
from fnn_torch.sim.disturbance import DISTURBANCES, Disturbance, band_limited_noise, sinusoid, step
from fnn_torch.sim.plant import Plant, PlantRandomization, make_plant, randomize_plant

F64 = torch.float64


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def one_link():
    return load_robot("one_link")


@pytest.fixture(scope="module")
def puma():
    return load_robot("puma560")


def _randn(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=F64)


# ---------------------------------------------------------------------------------------------
# Friction
# ---------------------------------------------------------------------------------------------
FP = FrictionParams(viscous=torch.tensor([1.5e-3, 0.2], dtype=F64), coulomb=torch.tensor([1.96e-2, 0.5], dtype=F64),
                    static=torch.tensor([3e-2, 0.8], dtype=F64), eps=0.02, stribeck_velocity=0.05)


def _formula(name, qd, p):
    qd = qd.numpy()
    fv, fc, fs = p.viscous.numpy(), p.coulomb.numpy(), p.static.numpy()
    sign = np.tanh(qd / p.eps)
    return {
        "viscous": fv * qd,
        "coulomb": fc * sign,
        "stribeck": (fc + (fs - fc) * np.exp(-(qd / p.stribeck_velocity) ** 2)) * sign,
    }[name]


@pytest.mark.parametrize("name", sorted(FRICTION_MODELS))
def test_friction_model_matches_formula(name):
    qd = torch.cat([_randn(50, 2) * 0.1, _randn(50, 2, seed=1) * 5.0, torch.zeros(1, 2, dtype=F64)])
    out = FRICTION_MODELS[name](qd, FP)
    np.testing.assert_allclose(out.numpy(), _formula(name, qd, FP), rtol=1e-14, atol=1e-16)
    # friction opposes the motion (dissipative), is odd and vanishes at rest
    assert torch.all(out * qd >= 0)
    torch.testing.assert_close(FRICTION_MODELS[name](-qd, FP), -out, rtol=0, atol=1e-16)
    assert torch.all(out[-1] == 0)


def test_coulomb_smooth_sign_limits_and_differentiable():
    qd = torch.tensor([[-10.0, 10.0]], dtype=F64, requires_grad=True)
    out = FRICTION_MODELS["coulomb"](qd, FP)
    torch.testing.assert_close(out.detach(), torch.stack([-FP.coulomb[0], FP.coulomb[1]])[None], rtol=1e-12, atol=0)
    # slope at zero is F_c / eps (finite: the smooth sign keeps BPTT defined)
    z = torch.zeros(1, 2, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(FRICTION_MODELS["coulomb"](z, FP).sum(), z)
    torch.testing.assert_close(g[0], FP.coulomb / FP.eps, rtol=1e-12, atol=0)


def test_stribeck_breakaway_decays_to_coulomb():
    small = torch.tensor([[1e-3, 1e-3]], dtype=F64)
    large = torch.tensor([[5.0, 5.0]], dtype=F64)
    # near zero velocity (past the smooth sign) the level is F_s, far from it F_c
    lvl_small = FRICTION_MODELS["stribeck"](small, FP) / torch.tanh(small / FP.eps)
    lvl_large = FRICTION_MODELS["stribeck"](large, FP)
    expected_small = FP.coulomb + (FP.static - FP.coulomb) * math.exp(-((1e-3 / 0.05) ** 2))  # ≈ F_s
    torch.testing.assert_close(lvl_small[0], expected_small, rtol=1e-12, atol=0)
    assert torch.all(lvl_small[0] > 0.99 * FP.static)
    torch.testing.assert_close(lvl_large[0], FP.coulomb, rtol=1e-12, atol=0)


def test_friction_torque_sums_models_and_empty_is_zero():
    qd = _randn(7, 2)
    total = friction_torque(("viscous", "stribeck"), qd, FP)
    expected = FRICTION_MODELS["viscous"](qd, FP) + FRICTION_MODELS["stribeck"](qd, FP)
    torch.testing.assert_close(total, expected, rtol=0, atol=0)
    assert torch.equal(friction_torque((), qd, FP), torch.zeros_like(qd))


@pytest.mark.parametrize(
    "models, match",
    [
        (("bogus",), "unknown friction model 'bogus'"),
        (("viscous", "viscous"), "listed twice"),
        (("coulomb", "stribeck"), "both include Coulomb"),
    ],
)
def test_friction_model_errors(models, match, two_link):
    with pytest.raises(ValueError, match=match):
        check_friction_models(models)
    with pytest.raises(ValueError, match=match):
        Plant(robot=two_link, friction=models)


def test_plant_friction_params_and_acceleration(two_link):
    scale = torch.tensor([0.5, 2.0], dtype=F64)
    plant = Plant(robot=two_link, friction=("viscous", "stribeck"), friction_scale=scale, friction_eps=0.01,
                  stribeck_velocity=0.1)
    p = plant.friction_params()
    a = two_link.actuators
    torch.testing.assert_close(p.viscous, a.viscous * scale, rtol=0, atol=0)
    torch.testing.assert_close(p.coulomb, a.coulomb * scale, rtol=0, atol=0)
    torch.testing.assert_close(p.static, a.static * scale, rtol=0, atol=0)
    assert (p.eps, p.stribeck_velocity) == (0.01, 0.1)
    q, qd, u, d = _randn(4, 2), _randn(4, 2, seed=1), _randn(4, 2, seed=2), _randn(4, 2, seed=3)
    qdd, tau = plant.acceleration(q, qd, u, d)
    torch.testing.assert_close(tau, u, rtol=0, atol=0)  # |u| < 30 N m: inside the torque limit
    net = u - friction_torque(plant.friction, qd, p) - d
    torch.testing.assert_close(qdd, D.forward_dynamics(two_link, q, qd, net), rtol=1e-13, atol=1e-13)
    # crba forward dynamics gives the same accelerations
    qdd_crba, _ = dataclasses.replace(plant, fd_method="crba").acceleration(q, qd, u, d)
    torch.testing.assert_close(qdd_crba, qdd, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Plant validation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"mode": "velocity"}, 'unknown plant mode "velocity"'),
        ({"friction": ("dry",)}, "unknown friction model"),
        ({"fd_method": "newton"}, 'unknown forward-dynamics method "newton"'),
        ({"friction_eps": 0.0}, "friction_eps must be > 0"),
        ({"stribeck_velocity": -1.0}, "stribeck_velocity must be > 0"),
        ({"sensor_noise": -0.01}, "sensor_noise must be a finite number >= 0"),
        ({"velocity_noise": math.nan}, "velocity_noise must be a finite number >= 0"),
        ({"quantization": math.inf}, "quantization must be a finite number >= 0"),
        ({"backlash": -1e-3}, "backlash must be a finite number >= 0"),
        ({"deadzone": -0.1}, "deadzone must be a finite number >= 0"),
        ({"friction_scale": [1.0, -0.5]}, "friction_scale must be >= 0"),
    ],
)
def test_plant_rejects_bad_options(kwargs, match, two_link):
    with pytest.raises(ValueError, match=match):
        Plant(robot=two_link, **kwargs)


def test_plant_facts(two_link):
    plant = Plant(robot=two_link)
    assert plant.dof == 2 and plant.batch_shape == torch.Size([])
    assert plant.friction == ("viscous", "coulomb")
    torch.testing.assert_close(plant.torque_limit, torch.tensor([30.0, 30.0], dtype=F64))
    p32 = plant.to(dtype=torch.float32)
    assert p32.robot.dtype == torch.float32 and p32.friction_scale.dtype == torch.float32


# ---------------------------------------------------------------------------------------------
# Actuators
# ---------------------------------------------------------------------------------------------
def test_servo_equivalent_gains_table2(one_link):
    kp, kv = ServoLoop().equivalent_gains(one_link.actuators.motor_constant)
    torch.testing.assert_close(kp, torch.tensor([9.6], dtype=F64), rtol=1e-15, atol=0)
    torch.testing.assert_close(kv, torch.tensor([2.4], dtype=F64), rtol=1e-15, atol=0)
    J = float(one_link.inertia[0, 0, 0])
    zeta = float(kv) / (2 * math.sqrt(J * float(kp)))
    assert 1.0 < zeta < 1.01  # near critical damping, as the paper states


def test_servo_actuator_torque_formula_and_saturation(two_link):
    servo = ServoLoop(kp=10.0, ka=1.2, kv=2.5, voltage_limit=12.0)
    plant = Plant(robot=two_link, mode="servo", servo=servo)
    u, q, qd = _randn(200, 2) * 0.5, _randn(200, 2, seed=1) * 0.5, _randn(200, 2, seed=2)
    tau = plant.actuator_torque(u, q, qd)
    V = np.clip(1.2 * (10.0 * (u - q).numpy() - 2.5 * qd.numpy()), -12.0, 12.0)
    expected = np.clip(5.0 * V, -30.0, 30.0)  # K_tau = 5 N m/V, torque limit 30 N m
    np.testing.assert_allclose(tau.numpy(), expected, rtol=1e-14, atol=1e-14)
    assert np.any(np.abs(V) == 12.0) and np.any(np.abs(expected) == 30.0) and np.any(np.abs(expected) < 30.0)
    # servo dead zone acts on the position error
    dz = Plant(robot=two_link, mode="servo", servo=servo, deadzone=0.2)
    err = (u - q).numpy()
    err_dz = np.sign(err) * np.maximum(np.abs(err) - 0.1, 0.0)
    V_dz = np.clip(1.2 * (10.0 * err_dz - 2.5 * qd.numpy()), -12.0, 12.0)
    np.testing.assert_allclose(dz.actuator_torque(u, q, qd).numpy(), np.clip(5.0 * V_dz, -30, 30),
                               rtol=1e-14, atol=1e-14)


def test_torque_mode_saturates_and_deadzone(two_link):
    plant = Plant(robot=two_link)
    u = torch.tensor([[-100.0, 10.0], [29.0, 31.0], [math.nan, 0.0]], dtype=F64)
    z = torch.zeros_like(u)
    tau = plant.actuator_torque(u, z, z)
    torch.testing.assert_close(tau[:2], torch.tensor([[-30.0, 10.0], [29.0, 30.0]], dtype=F64))
    assert math.isnan(tau[2, 0])  # NaN is not hidden by the clamp (the rollout reports it)
    x = torch.linspace(-1, 1, 21, dtype=F64)
    expected = np.sign(x.numpy()) * np.maximum(np.abs(x.numpy()) - 0.2, 0)
    np.testing.assert_allclose(deadzone(x, 0.4).numpy(), expected, atol=1e-16)
    tz = Plant(robot=two_link, deadzone=2.0).actuator_torque(torch.tensor([[0.5, -3.0]], dtype=F64), z[:1], z[:1])
    torch.testing.assert_close(tz, torch.tensor([[0.0, -2.0]], dtype=F64))


@pytest.mark.parametrize("field", ["kp", "ka", "kv", "voltage_limit"])
def test_servo_loop_rejects_nonpositive(field):
    with pytest.raises(ValueError, match=f"servo {field} must be > 0"):
        ServoLoop(**{field: 0.0})


# ---------------------------------------------------------------------------------------------
# Disturbances
# ---------------------------------------------------------------------------------------------
T_GRID = torch.arange(1000, dtype=F64) * 1e-3


def test_step_disturbance():
    out = Disturbance("step", {"magnitude": [0.5, -2.0], "start": 0.25}).sample(T_GRID, 3, 2)
    assert out.shape == (1000, 3, 2)
    on = (T_GRID >= 0.25).to(F64)
    expected = on[:, None, None] * torch.tensor([0.5, -2.0], dtype=F64)
    torch.testing.assert_close(out, expected.expand(1000, 3, 2), rtol=0, atol=0)
    assert out[249].abs().max() == 0 and out[250, 0, 1] == -2.0


def test_sinusoid_disturbance():
    params = {"amplitude": [1.0, 0.3], "omega": [2.0, 7.0], "phase": [0.1, -1.0]}
    out = Disturbance("sinusoid", params).sample(T_GRID, 2, 2)
    assert out.shape == (1000, 2, 2)
    t = T_GRID.numpy()[:, None]
    expected = np.array([1.0, 0.3]) * np.sin(np.array([2.0, 7.0]) * t + np.array([0.1, -1.0]))
    for b in range(2):
        np.testing.assert_allclose(out[:, b].numpy(), expected, rtol=0, atol=1e-15)
    # scalar parameters apply to every joint
    torch.testing.assert_close(sinusoid(T_GRID, 1, 3, amplitude=2.0, omega=1.0)[:, 0, 2], 2.0 * torch.sin(T_GRID))


def test_band_limited_noise_std_correlation_and_seed():
    t = torch.arange(20000, dtype=F64) * 1e-3
    std = torch.tensor([0.5, 2.0], dtype=F64)
    x = band_limited_noise(t, 4, 2, std=std, cutoff=5.0, seed=3)
    assert x.shape == (20000, 4, 2) and x.dtype == F64
    measured = x.reshape(-1, 2).std(0)
    torch.testing.assert_close(measured, std, rtol=0.08, atol=0)  # ~1300 effective samples per joint
    # first-order low-pass: lag-1 autocorrelation 1 - alpha, alpha = 1 - exp(-2 pi f_c dt)
    alpha = 1 - math.exp(-2 * math.pi * 5.0 * 1e-3)
    xn = (x / std).reshape(20000, -1)
    rho = float((xn[1:] * xn[:-1]).mean() / (xn * xn).mean())
    assert abs(rho - (1 - alpha)) < 0.01  # (white noise would give ~0)
    torch.testing.assert_close(band_limited_noise(t[:500], 4, 2, std=std, cutoff=5.0, seed=3), x[:500], rtol=0, atol=0)
    other = band_limited_noise(t[:500], 4, 2, std=std, cutoff=5.0, seed=4)
    assert (other - x[:500]).abs().max() > 0.1
    # batch elements and joints get independent noise
    assert (x[:, 0] / std - x[:, 1] / std).abs().max() > 0.1
    params = {"std": [0.5, 2.0], "cutoff": 5.0, "seed": 3}
    via_registry = Disturbance("band_limited_noise", params).sample(t[:500], 4, 2)
    torch.testing.assert_close(via_registry, x[:500], rtol=0, atol=0)


def test_band_limited_noise_stationary_from_first_sample():
    t = torch.arange(40, dtype=F64) * 1e-3
    x = band_limited_noise(t, 20000, 1, std=1.0, cutoff=5.0, seed=0)[:, :, 0]
    std = x.std(1)  # over 20000 independent batch elements: ±0.5 %
    torch.testing.assert_close(std[:10], torch.ones(10, dtype=F64), rtol=0.03, atol=0)


@pytest.mark.parametrize(
    "kind, params, match",
    [
        ("impulse", {}, 'unknown disturbance "impulse"'),
        ("step", {"amplitude": 1.0}, r"disturbance 'step' has no parameter\(s\) \['amplitude'\]"),
        ("sinusoid", {"seed": 1}, "has no parameter"),
    ],
)
def test_disturbance_errors(kind, params, match):
    with pytest.raises(ValueError, match=match):
        Disturbance(kind, params)


@pytest.mark.parametrize("kind, params", [("step", {"magnitude": [1.0, 2.0, 3.0]}), ("sinusoid", {"omega": [1.0]}),
                                          ("band_limited_noise", {"std": [[1.0, 1.0]]})])
def test_disturbance_per_joint_length_error(kind, params):
    with pytest.raises(ValueError, match="must be a number or a list of 2 values"):
        Disturbance(kind, params).sample(T_GRID[:10], 1, 2)


def test_disturbance_registry():
    assert set(DISTURBANCES) == {"step", "sinusoid", "band_limited_noise"}
    assert step(T_GRID[:3], 2, 1).shape == (3, 2, 1)


# ---------------------------------------------------------------------------------------------
# Sensor
# ---------------------------------------------------------------------------------------------
def test_measure_ideal_and_noise(two_link):
    plant = Plant(robot=two_link)
    q, qd = _randn(5, 2), _randn(5, 2, seed=1)
    q_m, qd_m, enc = plant.measure(q, qd)
    assert torch.equal(q_m, q) and torch.equal(qd_m, qd) and enc is None
    nq, nqd = _randn(5, 2, seed=2), _randn(5, 2, seed=3)
    q_m, qd_m, _ = plant.measure(q, qd, nq, nqd)
    torch.testing.assert_close(q_m, q + nq, rtol=0, atol=0)
    torch.testing.assert_close(qd_m, qd + nqd, rtol=0, atol=0)


def test_quantization_multiples_and_straight_through(two_link):
    res = 2 * math.pi / 4096
    plant = Plant(robot=two_link, quantization=res)
    q = (_randn(300, 2) * 2).requires_grad_(True)
    q_m, _, _ = plant.measure(q, torch.zeros(300, 2, dtype=F64))
    k = q_m.detach() / res
    torch.testing.assert_close(k, torch.round(k), rtol=0, atol=1e-9)
    assert float((q_m.detach() - q.detach()).abs().max()) <= res / 2 + 1e-15
    assert float((q_m.detach() - q.detach()).abs().max()) > res / 4  # it really quantizes
    (g,) = torch.autograd.grad(q_m.sum(), q)
    assert torch.equal(g, torch.ones_like(g))  # straight-through gradient


def _play_operator(q, width, y0):
    half, y, out = width / 2, y0.copy(), []
    for qk in q:
        y = np.minimum(np.maximum(y, qk - half), qk + half)
        out.append(y.copy())
    return np.array(out)


def test_backlash_play_operator(two_link):
    width = 0.1
    plant = Plant(robot=two_link, backlash=width)
    t = np.linspace(0, 4 * math.pi, 400)
    q = np.stack([0.3 * np.sin(t), 0.04 * np.sin(2 * t) + 0.01 * t], -1)  # joint 2 stays inside the play at times
    enc, out = None, []
    for qk in q:
        q_m, _, enc = plant.measure(torch.tensor(qk[None], dtype=F64), torch.zeros(1, 2, dtype=F64), encoder=enc)
        out.append(q_m[0].numpy())
    out = np.array(out)
    np.testing.assert_allclose(out, _play_operator(q, width, q[0]), rtol=0, atol=1e-15)
    assert np.all(np.abs(out - q) <= width / 2 + 1e-15)
    # the encoder sticks while the link reverses inside the play: after the first peak of joint 1
    k_peak = int(np.argmax(q[:100, 0]))
    assert out[k_peak + 1, 0] == out[k_peak, 0]
    assert np.abs(out - q).max() == pytest.approx(width / 2, abs=1e-12)


# ---------------------------------------------------------------------------------------------
# Payload, randomization
# ---------------------------------------------------------------------------------------------
def test_make_plant_payload_and_locked(two_link, puma):
    plant = make_plant(two_link, payload=1.0, friction=())
    torch.testing.assert_close(plant.robot.mass, torch.tensor([1.0, 2.0], dtype=F64))
    torch.testing.assert_close(plant.robot.com[1], torch.tensor([0.0, (0.25 + 0.5) / 2, 0.0], dtype=F64))
    assert plant.friction == ()
    locked = make_plant(puma, locked={f"joint{i}": 0.1 * i for i in range(2, 7)}, mode="torque")
    assert locked.robot.joint_names == ("joint1",) and locked.dof == 1


@pytest.mark.parametrize(
    "field, value",
    [("payload", (1.0, 0.5)), ("friction_scale", (-0.1, 1.0)), ("inertia_scale", (0.5, math.inf)),
     ("payload", (math.nan, 1.0))],
)
def test_randomization_bad_range(field, value):
    with pytest.raises(ValueError, match=f"randomization range {field} must satisfy 0 <= low <= high < inf"):
        PlantRandomization(**{field: value})


RAND = PlantRandomization(payload=(0.0, 2.0), friction_scale=(0.5, 1.5), inertia_scale=(0.8, 1.2))


def test_randomize_plant_reproducible_and_seed_dependent(two_link):
    plant = Plant(robot=two_link)
    a, b, c = (randomize_plant(plant, 5, seed=s, randomization=RAND) for s in (7, 7, 8))
    for field in ("mass", "com", "inertia", "armature"):
        assert torch.equal(getattr(a.robot, field), getattr(b.robot, field))
    assert torch.equal(a.friction_scale, b.friction_scale)
    assert (a.robot.mass - c.robot.mass).abs().max() > 1e-3
    assert (a.friction_scale - c.friction_scale).abs().max() > 1e-3
    s1, s2 = RAND.sample(5, 7), RAND.sample(5, 7)
    for key in s1:
        assert torch.equal(s1[key], s2[key])
        lo, hi = getattr(RAND, key)
        assert torch.all((s1[key] >= lo) & (s1[key] <= hi)) and s1[key].std() > 0
    assert not torch.equal(RAND.sample(5, 7)["payload"], RAND.sample(5, 8)["payload"])


def test_randomized_values_land_in_batched_robot(two_link):
    base = Plant(robot=two_link, friction_scale=torch.tensor([1.0, 0.5], dtype=F64))
    plant = randomize_plant(base, 4, seed=11, randomization=RAND)
    v = RAND.sample(4, 11)
    s, p, f = v["inertia_scale"], v["payload"], v["friction_scale"]
    assert plant.batch_shape == (4,) and plant.robot.param_batch_shape == (4,)
    r = plant.robot
    # link masses scaled, payload added to the tool body (link 2)
    torch.testing.assert_close(r.mass[:, 0], s, rtol=1e-15, atol=0)
    torch.testing.assert_close(r.mass[:, 1], s + p, rtol=1e-15, atol=0)
    # COM of link 2 moves towards the tool (0, 0.5, 0); the inertia about it gains the point mass
    c_new = (s * 0.25 + p * 0.5) / (s + p)
    torch.testing.assert_close(r.com[:, 1, 1], c_new, rtol=1e-14, atol=0)
    torch.testing.assert_close(r.com[:, 0], two_link.com[0].expand(4, 3), rtol=0, atol=0)
    I0 = two_link.inertia[1]
    Ixx = s * I0[0, 0] + s * (c_new - 0.25) ** 2 + p * (0.5 - c_new) ** 2
    torch.testing.assert_close(r.inertia[:, 1, 0, 0], Ixx, rtol=1e-13, atol=0)
    torch.testing.assert_close(r.inertia[:, 0], s[:, None, None] * two_link.inertia[0], rtol=1e-15, atol=0)
    # friction scale multiplies the plant's own
    expected = f[:, None] * torch.tensor([1.0, 0.5], dtype=F64)
    torch.testing.assert_close(plant.friction_scale, expected, rtol=1e-15, atol=0)
    fp = plant.friction_params()
    torch.testing.assert_close(fp.viscous, two_link.actuators.viscous * plant.friction_scale, rtol=1e-15, atol=0)
    # the dynamics of element b equal those of the individually built arm
    q, qd = _randn(4, 2), _randn(4, 2, seed=1)
    M = D.mass_matrix(r, q)
    for b in range(4):
        rb = two_link.replace(mass=two_link.mass * s[b], inertia=two_link.inertia * s[b]).with_payload(float(p[b]))
        torch.testing.assert_close(M[b], D.mass_matrix(rb, q[b]), rtol=1e-13, atol=1e-14)
        torch.testing.assert_close(D.bias_torques(r, q, qd)[b], D.bias_torques(rb, q[b], qd[b]), rtol=1e-13, atol=1e-13)


def test_randomize_plant_explicit_values_and_errors(two_link):
    plant = Plant(robot=two_link)
    vals = {"payload": torch.tensor([0.0, 1.0, 2.0], dtype=F64)}
    out = randomize_plant(plant, 3, values=vals)
    torch.testing.assert_close(out.robot.mass[:, 1], torch.tensor([1.0, 2.0, 3.0], dtype=F64))
    torch.testing.assert_close(out.friction_scale, torch.ones(3, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"unknown randomization key\(s\) \['mass'\]"):
        randomize_plant(plant, 3, values={"mass": torch.ones(3)})
    with pytest.raises(ValueError, match=r"randomization value payload must have shape \(3,\), got \(2,\)"):
        randomize_plant(plant, 3, values={"payload": torch.ones(2)})
    no_tool = Plant(robot=two_link.replace(tool_body=-1))
    with pytest.raises(ValueError, match="has no tool body; a payload cannot be randomized"):
        randomize_plant(no_tool, 2, randomization=PlantRandomization(payload=(0.5, 1.0)))
    randomize_plant(no_tool, 2, randomization=PlantRandomization(inertia_scale=(0.5, 1.0)))  # no payload: fine


def test_with_payload_errors(two_link):
    with pytest.raises(ValueError, match="payload mass must be >= 0 kg"):
        two_link.with_payload(-1.0)
    with pytest.raises(ValueError, match="has no tool body"):
        two_link.replace(tool_body=-1).with_payload(1.0)


# ---------------------------------------------------------------------------------------------
# Locked joints
# ---------------------------------------------------------------------------------------------
LOCK_SETS = [
    # the paper's experiment: joint 1 only
    {"joint2": 0.4, "joint3": -0.7, "joint4": 0.3, "joint5": 1.1, "joint6": -0.5},
    {"joint4": 0.3, "joint5": 1.1, "joint6": -0.5},  # wrist locked
    {"joint3": -0.7},  # a middle joint: its children re-attach to joint 2's body
    {"joint1": 0.9, "joint6": 2.0},  # the root and the tool joint
]


@pytest.mark.parametrize("locked", LOCK_SETS, ids=["j2-6", "wrist", "j3", "j1+j6"])
def test_lock_joints_matches_full_model(puma, locked):
    small = puma.lock_joints(locked)
    free = [i for i, name in enumerate(puma.joint_names) if name not in locked]
    assert small.joint_names == tuple(puma.joint_names[i] for i in free)
    B = 6
    q_free, qd_free, qdd_free = _randn(B, len(free)), _randn(B, len(free), seed=1), _randn(B, len(free), seed=2)
    q = torch.zeros(B, 6, dtype=F64)
    qd = torch.zeros(B, 6, dtype=F64)
    qdd = torch.zeros(B, 6, dtype=F64)
    for name, value in locked.items():
        q[:, puma.joint_names.index(name)] = value
    q[:, free], qd[:, free], qdd[:, free] = q_free, qd_free, qdd_free
    idx = torch.tensor(free)
    M_full = D.mass_matrix(puma, q)[:, idx][:, :, idx]
    torch.testing.assert_close(D.mass_matrix(small, q_free), M_full, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(D.bias_torques(small, q_free, qd_free), D.bias_torques(puma, q, qd)[:, idx],
                               rtol=1e-12, atol=1e-11)
    torch.testing.assert_close(D.gravity_torques(small, q_free), D.gravity_torques(puma, q)[:, idx],
                               rtol=1e-12, atol=1e-11)
    torch.testing.assert_close(D.inverse_dynamics(small, q_free, qd_free, qdd_free),
                               D.inverse_dynamics(puma, q, qd, qdd)[:, idx], rtol=1e-12, atol=1e-11)
    # energies agree up to the constant potential of the bodies welded to the base
    torch.testing.assert_close(D.kinetic_energy(small, q_free, qd_free), D.kinetic_energy(puma, q, qd),
                               rtol=1e-12, atol=1e-12)
    dV_small = D.potential_energy(small, q_free) - D.potential_energy(small, q_free[:1])
    dV_full = D.potential_energy(puma, q) - D.potential_energy(puma, q[:1])
    torch.testing.assert_close(dV_small, dV_full, rtol=1e-12, atol=1e-12)
    # actuator data follows the kept joints
    torch.testing.assert_close(small.actuators.coulomb, puma.actuators.coulomb[idx], rtol=0, atol=0)
    torch.testing.assert_close(small.armature, puma.armature[idx], rtol=0, atol=0)


@pytest.mark.parametrize("locked", [LOCK_SETS[0], LOCK_SETS[3]], ids=["j2-6", "j1+j6"])
def test_payload_commutes_with_lock(puma, locked):
    a = puma.with_payload(1.5, (0.0, 0.0, 0.05)).lock_joints(locked)
    b = puma.lock_joints(locked).with_payload(1.5, (0.0, 0.0, 0.05))
    q = _randn(4, a.dof)
    torch.testing.assert_close(D.mass_matrix(a, q), D.mass_matrix(b, q), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(D.gravity_torques(a, q), D.gravity_torques(b, q), rtol=1e-12, atol=1e-11)


def test_lock_joints_batched_parameters(puma):
    batched = randomize_plant(Plant(robot=puma), 3, seed=0, randomization=RAND).robot
    locked = LOCK_SETS[1]
    small = batched.lock_joints(locked)
    assert small.param_batch_shape == (3,)
    q_free = _randn(3, 3)
    q = torch.zeros(3, 6, dtype=F64)
    q[:, :3] = q_free
    for name, value in locked.items():
        q[:, puma.joint_names.index(name)] = value
    torch.testing.assert_close(D.mass_matrix(small, q_free), D.mass_matrix(batched, q)[:, :3, :3],
                               rtol=1e-12, atol=1e-12)


def test_lock_joints_errors(puma):
    with pytest.raises(ValueError, match=r"cannot lock unknown joint\(s\) \['elbow'\]"):
        puma.lock_joints({"elbow": 0.0})
    with pytest.raises(ValueError, match="would leave robot 'puma560' with no moving joint"):
        puma.lock_joints({f"joint{i}": 0.0 for i in range(1, 7)})
