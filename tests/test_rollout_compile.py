"""The rollout core: the pure ``control_step``, ``Timing``, compiled chunks and the memory budget.

* ``simulate`` is a loop over ``control_step``: a hand-written loop of it (noise, disturbance,
  backlash, ZOH substeps) reproduces ``simulate`` bit for bit, and for every chunk length.
* ``simulate(..., compile=True)`` equals eager in float64, forward and gradients, to 1e-12
  (one small case by default: two_link, chunk of 2; the built-ins, checkpointing and no
  recompilation across randomized plants are ``slow``: each cold compile costs 0.5-2 min here).
* A compiler failure falls back to eager with one warning and the same result.
* ``memory_budget`` picks a checkpoint segment that fits; the gradients do not change.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from fnn_torch import load_robot
from fnn_torch.control.controllers import ComputedTorque, TunablePID
from fnn_torch.control.ffnn import FFNN
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.proposed import FNNController
from fnn_torch.sim import rollout
from fnn_torch.sim.disturbance import Disturbance
from fnn_torch.sim.plant import Plant, PlantRandomization, make_plant, randomize_plant
from fnn_torch.sim.reference import random_smooth, sine, time_grid
from fnn_torch.sim.rollout import (
    LoopState,
    StepInputs,
    Timing,
    choose_checkpoint_every,
    control_step,
    estimate_step_memory,
    simulate,
    worth_compiling,
)

F64 = torch.float64


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


def _pid(grad=True):
    pid = TunablePID([40.0, 30.0], [5.0, 5.0], [4.0, 3.0], dt=2e-3)
    pid.requires_grad_(grad)
    return pid


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------
def test_timing_substeps_and_errors():
    assert Timing(1e-3, 2e-3).substeps == 2
    assert Timing(2e-3, 2e-3).substeps == 1
    assert Timing(1e-3, 1e-2).substeps == 10
    with pytest.raises(ValueError,
                       match=r"control period 0.0025 s is not a whole multiple of the integration step 0.001 s"):
        Timing(1e-3, 2.5e-3)
    with pytest.raises(ValueError, match="not a whole multiple"):
        Timing(3e-3, 2e-3)
    with pytest.raises(ValueError, match="integration step dt must be a positive number of seconds, got 0.0"):
        Timing(0.0, 2e-3)
    with pytest.raises(ValueError, match="control period control_dt must be a positive number of seconds, got nan"):
        Timing(1e-3, math.nan)


# ---------------------------------------------------------------------------------------------
# simulate is a loop over control_step
# ---------------------------------------------------------------------------------------------
def _noisy_plant(robot):
    return Plant(robot=robot, sensor_noise=1e-3, velocity_noise=1e-2, backlash=2e-3,
                 disturbance=Disturbance("sinusoid", {"amplitude": 0.5, "omega": 20.0}))


def test_simulate_equals_a_loop_of_control_step(two_link):
    """Noise drawn from the seed, disturbance held per integration step, backlash state carried."""
    plant = _noisy_plant(two_link)
    T, B, n, dt = 30, 3, 2, 1e-3
    ref = sine(time_grid((T - 1) * 2e-3, 2e-3), batch=B, dof=n, amplitude=0.1, omega=3.0)
    pid = _pid(grad=False)
    with torch.no_grad():
        traj = simulate(plant, pid, ref, dt=dt, integrator="rk4", seed=7)
        gen = torch.Generator().manual_seed(7)
        noise_q = torch.randn(T, B, n, generator=gen, dtype=F64) * plant.sensor_noise
        noise_qd = torch.randn(T, B, n, generator=gen, dtype=F64) * plant.velocity_noise
        t_fine = torch.arange(2 * T, dtype=F64) * dt
        dist = plant.disturbance.sample(t_fine, B, n).reshape(T, 2, B, n)
        state = LoopState(ref.q[0], ref.qd[0], pid.init_state((B,)), ref.q[0])
        timing = Timing(dt, 2e-3, "rk4")
        qs, us = [], []
        for k in range(T):
            inputs = StepInputs((ref.q[k], ref.qd[k], ref.qdd[k]), noise_q[k], noise_qd[k], dist[k])
            state, rec = control_step(plant, pid, state, inputs, timing)
            qs.append(rec.q)
            us.append(rec.u)
    assert torch.equal(traj.q, torch.stack(qs)) and torch.equal(traj.u, torch.stack(us))
    assert not torch.equal(traj.q_meas, traj.q)  # the noise and the play were in the loop


@pytest.mark.parametrize("chunk", [1, pytest.param(3, marks=pytest.mark.slow), pytest.param(7, marks=pytest.mark.slow)])
def test_chunked_eager_path_is_the_same_computation(two_link, chunk, monkeypatch):
    """The chunk runner with a pass-through 'compiler' equals the plain loop exactly, remainder included."""
    monkeypatch.setitem(rollout.COMPILE_OPTIONS, "backend", "eager")
    rollout._COMPILED.clear()
    plant = _noisy_plant(two_link)
    ref = sine(time_grid(0.04, 2e-3), batch=2, dof=2, amplitude=0.1, omega=3.0)
    with torch.no_grad():
        plain = simulate(plant, _pid(False), ref, integrator="semi_implicit", seed=3)
        chunked = simulate(plant, _pid(False), ref, integrator="semi_implicit", seed=3, compile=True, chunk=chunk)
    for name in ("q", "qd", "qdd", "u", "tau", "q_meas"):
        assert torch.equal(getattr(plain, name), getattr(chunked, name)), name
    rollout._COMPILED.clear()


def test_compile_argument_is_checked(two_link):
    ref = sine(time_grid(0.01, 2e-3), batch=1, dof=2)
    with pytest.raises(ValueError, match="compile must be true, false or 'auto', got 'yes'"):
        simulate(Plant(robot=two_link), _pid(False), ref, compile="yes")
    with pytest.raises(ValueError, match="chunk must be a positive integer"):
        simulate(Plant(robot=two_link), _pid(False), ref, compile=True, chunk=0)
    with pytest.raises(ValueError, match="memory_budget must be a positive number of bytes"):
        simulate(Plant(robot=two_link), _pid(False), ref, memory_budget=-1)


def test_worth_compiling_auto():
    assert worth_compiling(True, "cpu", 1) and not worth_compiling(False, "cuda", 10**9)
    assert worth_compiling("auto", "cuda", 1)
    limit = rollout.COMPILE_OPTIONS["auto_min_steps"]
    assert worth_compiling("auto", "cpu", limit) and not worth_compiling("auto", "cpu", limit - 1)


# ---------------------------------------------------------------------------------------------
# compiled == eager
# ---------------------------------------------------------------------------------------------
def _grads(plant, ctrl, ref, params, **kw):
    traj = simulate(plant, ctrl, ref, **kw)
    loss = traj.error.pow(2).mean() + 1e-3 * traj.u.pow(2).mean()
    grads = torch.autograd.grad(loss, params)
    return traj, loss.detach(), grads


def _assert_compiled_equals_eager(plant, ctrl, ref, params, chunk, **kw):
    rollout._COMPILE_FAILED.clear()
    eager, loss_e, g_e = _grads(plant, ctrl, ref, params, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would make this test vacuous
        comp, loss_c, g_c = _grads(plant, ctrl, ref, params, compile=True, chunk=chunk, **kw)
    for name in ("q", "qd", "u", "tau"):
        torch.testing.assert_close(getattr(comp, name), getattr(eager, name), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(loss_c, loss_e, rtol=1e-12, atol=0)
    for a, b in zip(g_c, g_e):
        assert float(b.abs().max()) > 0
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("segments", [{}, {"checkpoint_every": 6}, {"truncate_every": 8}],
                         ids=["plain", "checkpointed", "truncated"])
def test_compiled_equals_eager_two_link_pid(two_link, segments):
    """The default suite's compiled case: forward and gradients through 2-step compiled chunks, one graph for
    all three (checkpointing recomputes through the compiled chunks, with torch's early stop)."""
    plant = make_plant(two_link, "torque")
    pid = _pid()
    ref = sine(time_grid(0.04, 2e-3), batch=2, dof=2, amplitude=0.1, omega=3.0)
    _assert_compiled_equals_eager(plant, pid, ref, list(pid.parameters()), chunk=2, dt=2e-3, integrator="semi_implicit",
                                  **segments)


def _fnn(robot, mode, dof):
    ffnn = FFNN(dof, seed=0, bias=True)
    ffnn.requires_grad_(False)
    fngs = FNGS(dof, error_scale=0.01, rate_scale=0.1, kp=30.0, ki=5.0, kv=3.0, dt=2e-3)
    return FNNController(ffnn, fngs, nominal=robot if mode == "torque" else None, mode=mode), list(fngs.parameters())


@pytest.mark.slow
@pytest.mark.parametrize("name, mode, integrator",
                         [("one_link", "servo", "rk4"), ("two_link", "torque", "rk4"),
                          ("two_link", "servo", "rk4"), ("puma560", "torque", "semi_implicit")])
def test_compiled_equals_eager_builtins(name, mode, integrator):
    """RK4 with two substeps on the small arms; the 6-joint arm semi-implicit (an RK4 chunk of it
    compiles for >10 min)."""
    robot = load_robot(name)
    plant = make_plant(robot, mode)
    ctrl, params = _fnn(robot, mode, robot.dof)
    ref = sine(time_grid(0.03, 2e-3), batch=2, dof=robot.dof, amplitude=0.05, omega=2.0)
    _assert_compiled_equals_eager(plant, ctrl, ref, params, chunk=4, dt=1e-3, integrator=integrator)


@pytest.mark.slow
def test_compiled_ctc_puma_and_checkpointing():
    robot = load_robot("puma560")
    plant = make_plant(robot, "torque")
    kp = torch.full((6,), 100.0, dtype=F64, requires_grad=True)
    ctc = ComputedTorque(robot, kp=kp, ki=torch.full((6,), 10.0, dtype=F64), dt=2e-3)
    ref = sine(time_grid(0.05, 2e-3), batch=2, dof=6, amplitude=0.05, omega=2.0)
    _assert_compiled_equals_eager(plant, ctc, ref, [kp], chunk=4, dt=1e-3, integrator="semi_implicit",
                                  checkpoint_every=12)


@pytest.mark.slow
def test_compiled_does_not_recompile_for_new_randomized_plants(two_link):
    import torch._dynamo.utils as dynamo_utils

    plant = make_plant(two_link, "servo")
    ctrl, params = _fnn(two_link, "servo", 2)
    ref = random_smooth(time_grid(0.05, 2e-3), batch=4, dof=2, amplitude=0.05, seed=0)
    before = dynamo_utils.counters["stats"]["unique_graphs"]
    for epoch in range(3):
        p = randomize_plant(plant, 4, seed=epoch,
                            randomization=PlantRandomization(payload=(0.0, 0.5), friction_scale=(0.5, 2.0)))
        traj = simulate(p, ctrl, ref, dt=2e-3, integrator="semi_implicit", compile=True, chunk=4)
        traj.error.pow(2).mean().backward()
    assert dynamo_utils.counters["stats"]["unique_graphs"] - before <= 1


# ---------------------------------------------------------------------------------------------
# fallback
# ---------------------------------------------------------------------------------------------
def _broken_backend(gm, example_inputs):
    raise RuntimeError("no compiler here")


def test_compile_failure_falls_back_to_eager_with_one_warning(two_link, monkeypatch):
    monkeypatch.setitem(rollout.COMPILE_OPTIONS, "backend", _broken_backend)
    monkeypatch.setattr(rollout, "_COMPILE_FAILED", set())
    rollout._COMPILED.clear()
    plant = make_plant(two_link, "torque")
    ref = sine(time_grid(0.02, 2e-3), batch=1, dof=2, amplitude=0.1)
    eager = simulate(plant, _pid(False), ref)
    with pytest.warns(RuntimeWarning,
                      match=r"torch.compile failed for TunablePID on two_link .*running this rollout eagerly") as rec:
        traj = simulate(plant, _pid(False), ref, compile=True, chunk=2)
    assert len([w for w in rec if issubclass(w.category, RuntimeWarning)]) == 1
    assert torch.equal(traj.q, eager.q)
    with warnings.catch_warnings():  # the structure is remembered: no second try, no second warning
        warnings.simplefilter("error", RuntimeWarning)
        again = simulate(plant, _pid(False), ref, compile=True, chunk=2)
    assert torch.equal(again.q, eager.q)
    rollout._COMPILED.clear()


# ---------------------------------------------------------------------------------------------
# memory budget
# ---------------------------------------------------------------------------------------------
def test_choose_checkpoint_every_closed_form(monkeypatch):
    monkeypatch.setattr(rollout, "BACKWARD_FACTOR", 1.0)
    monkeypatch.setattr(rollout, "RECORD_FACTOR", 1.0)
    # no checkpointing when the whole graph fits
    assert choose_checkpoint_every(100, step_bytes=10, state_bytes=1, record_bytes=1, budget=1100) is None
    # otherwise the longest K with T*r + ceil(T/K)*s + K*m <= budget: 100 + ceil(100/K)*5 + 10K <= 400;
    # K = 28: 100 + 4*5 + 280 = 400 fits, K = 29: 100 + 4*5 + 290 = 410 does not
    assert choose_checkpoint_every(100, step_bytes=10, state_bytes=5, record_bytes=1, budget=400) == 28
    # the backward counts BACKWARD_FACTOR times the saved tensors: m = 20;
    # K = 13: 100 + 8*5 + 260 = 400 fits, K = 14: 420
    monkeypatch.setattr(rollout, "BACKWARD_FACTOR", 2.0)
    assert choose_checkpoint_every(100, step_bytes=10, state_bytes=5, record_bytes=1, budget=400) == 13
    with pytest.raises(ValueError, match=r"memory_budget = 0 MiB cannot hold this rollout's backward"):
        choose_checkpoint_every(100, step_bytes=10, state_bytes=5, record_bytes=1, budget=150)


def test_estimate_step_memory_scales_with_batch(two_link):
    plant = make_plant(two_link, "torque")
    pid = _pid()
    timing = Timing(1e-3, 2e-3, "rk4")

    def bytes_at(B):
        z = torch.zeros(B, 2, dtype=F64)
        state = LoopState(z, z, pid.init_state((B,)), None)
        return estimate_step_memory(plant, pid, state, StepInputs((z, z, z)), timing)

    small, large = bytes_at(8), bytes_at(128)  # both below the large-batch layouts' thresholds
    assert small > 0 and 10 < large / small < 17  # O(B): graph tensors, plus a few batch-free constants


def test_memory_budget_picks_checkpointing_and_keeps_gradients(two_link, monkeypatch):
    plant = make_plant(two_link, "torque")
    ref = sine(time_grid(0.2, 2e-3), batch=4, dof=2, amplitude=0.1, omega=3.0)
    pid = _pid()
    params = list(pid.parameters())
    _, loss_full, g_full = _grads(plant, pid, ref, params, integrator="semi_implicit")
    chosen = []
    original = rollout.choose_checkpoint_every
    monkeypatch.setattr(rollout, "choose_checkpoint_every", lambda *a: chosen.append(original(*a)) or chosen[-1])
    _, loss_b, g_b = _grads(plant, pid, ref, params, integrator="semi_implicit", memory_budget=2e5)
    assert chosen and chosen[0] is not None and 1 <= chosen[0] < 101
    assert torch.equal(loss_b, loss_full)
    for a, b in zip(g_b, g_full):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=0)
    chosen.clear()
    _grads(plant, pid, ref, params, integrator="semi_implicit", memory_budget=2**31)
    assert chosen == [None]  # a generous budget stores everything
