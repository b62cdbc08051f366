"""The optimal row (``fnn_torch.eval.optimal``) and its place in the tables (``fnn_torch.eval.evaluation``).

* Flat warm start on the linear servo (one_link, no friction, no gravity): J q̈ + k_v q̇ + k_p q = k_p u
  (eq. 9); the held inverse of eq. 10 leaves only the zero-order-hold error, bounded in closed form
  from the impulse response g of k_p / (J s² + k_v s + k_p) (the held value is the interval mean, so
  the first-order term cancels): |e| ≤ U ω T_c² V_ġ / 12 + U ω² T_c² / 4 · ||g||₁. Holding the
  value at t_k instead breaks the bound (a half-period delay, A ω T_c / 2).
* Limits binding (a 2 Hz, 0.5 rad sine needs 11.8 N m of a 9.6 N m actuator): the input never
  leaves the limits (torque mode |u| ≤ τ_max; servo mode |V| ≤ V_c at every control instant), the
  RMSE is at most the warm start's and below that of the best PID of a gain grid.
* The returned trajectory is an independent ``simulate`` of the returned u, bit for bit (with and
  without sensor noise in the plant, which the optimiser assumes away).
* The refinement lowers the loss at every iteration and stops by its documented rule; without
  saturation it reaches the floor (perfect tracking at the control instants).
* The box-LQ step equals the dense least-squares solution of the same linear problem.
* ``evaluate_scenario(optimal=...)``: the row, its ratio column (1 for itself, ≥ 1 for the others),
  never bold, never named by the verdict, left out of ``finished_controllers``.

Horizons are 0.3-0.5 s (150-250 control steps) and the rollouts semi-implicit Euler at 1 ms (RK4 only for
the closed-form bound), so the file runs in about 20 s on 2 cores.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from fnn_torch import load_robot, make_plant, make_reference, simulate, time_grid
from fnn_torch.control.controllers import PID
from fnn_torch.eval.evaluation import (
    Scenario,
    evaluate_scenario,
    finished_controllers,
    format_table,
    verdict,
)
from fnn_torch.eval.optimal import OpenLoop, _box_lq, flat_input, input_box, optimal_input
from fnn_torch.learn.training import ffnn_targets
from fnn_torch.sim.timing import Timing

F64 = torch.float64
TC = 2e-3  # s, control period
ROLL = {"dt": 1e-3, "integrator": "semi_implicit"}  # the evaluation's timing
EXACT = {"dt": 1e-3, "integrator": "rk4"}  # integration error ~1e-13: only the hold's error is left


def linear_servo():
    return make_plant(load_robot("one_link"), mode="servo", friction=())


def rmse(traj) -> float:
    return float(traj.error.pow(2).mean().sqrt())


def too_fast(horizon=0.3):
    """0.5 rad at 2 Hz: J A ω² = 11.8 N m > τ_max = 9.6 N m (one_link)."""
    return make_reference("sine", time_grid(horizon, TC), amplitude=0.5, omega=4 * math.pi)


# ---------------------------------------------------------------------------------------------
# (a) flat warm start: the zero-order-hold error of the exact inverse, against a closed-form bound
# ---------------------------------------------------------------------------------------------
def zoh_bound(plant, amplitude, omega, horizon, tc):
    """Closed-form bound on |e(t_k)| of the linear servo driven by its held exact inverse (module docstring)."""
    a = plant.robot.actuators
    kp, kv = (float(x) for x in plant.servo.equivalent_gains(a.motor_constant))
    J = float(plant.robot.inertia[0, 0, 0])
    assert kv * kv > 4 * J * kp  # overdamped (zeta = 1.003): g >= 0, so ||g||_1 = G(0) = 1
    root = math.sqrt(kv * kv - 4 * J * kp)
    p1, p2 = (-kv + root) / (2 * J), (-kv - root) / (2 * J)  # the real poles

    def g_dot(t):  # g(t) = kp/J (e^{p1 t} - e^{p2 t}) / (p1 - p2)
        return kp / J * (p1 * torch.exp(p1 * t) - p2 * torch.exp(p2 * t)) / (p1 - p2)

    t = torch.linspace(0, horizon, round(horizon / tc) * 64 + 1, dtype=F64)
    v_gdot = float(g_dot(t).abs().reshape(-1)[:-1].reshape(-1, 64).amax(1).sum() * tc)  # Σ_i T_c max_{I_i} |ġ|
    u_amp = amplitude * math.hypot(1 - J * omega**2 / kp, kv * omega / kp)  # |u| of eq. 10 for A sin(ωt)
    return u_amp * omega * tc**2 / 12 * v_gdot + u_amp * omega**2 * tc**2 / 4


def test_flat_input_of_the_linear_servo_leaves_only_the_zoh_error():
    plant = linear_servo()
    amplitude, omega, horizon = 0.05, 2 * math.pi, 0.5
    ref = make_reference("sine", time_grid(horizon, TC), amplitude=amplitude, omega=omega)
    bound = zoh_bound(plant, amplitude, omega, horizon, TC)
    held = simulate(plant, OpenLoop(flat_input(plant, ref), TC), ref, **EXACT)
    worst = float(held.error.abs().max())
    assert worst <= bound, (worst, bound)
    assert worst > 0.05 * bound  # the bound is not vacuous: the error is second order, not zero
    at_start = ffnn_targets(plant, ref.q, ref.qd, ref.qdd)  # held at t_k: the half-period delay A ω T_c / 2
    late = simulate(plant, OpenLoop(at_start, TC), ref, **EXACT)
    assert float(late.error.abs().max()) > 20 * bound
    assert float(late.error.abs().max()) == pytest.approx(amplitude * omega * TC / 2, rel=0.1)
    # the optimiser starts there and ends at the floor: perfect tracking at the control instants
    found = optimal_input(plant, ref, control_dt=TC, max_iterations=8, **EXACT)
    assert found.warm_start == "flat" and found.converged
    assert found.loss_history[0] == pytest.approx(rmse(held) ** 2, rel=1e-9)
    assert rmse(found.trajectory) <= 1e-8 * 0.1 < rmse(held) * 1e-2  # floor: 1e-8 of the 0.1 rad range


# ---------------------------------------------------------------------------------------------
# (b) limits binding
# ---------------------------------------------------------------------------------------------
def best_pid(plant, ref, limit):
    """The lowest-RMSE PID of a grid of critically damped gains (bandwidth 10-160 rad/s, with/without I)."""
    J = float(plant.robot.inertia[0, 0, 0])
    best = None
    for w in (10.0, 20.0, 40.0, 80.0, 160.0):
        for ki in (0.0, J * w**3 / 4):
            pid = PID(J * w * w, ki, 2 * J * w, dof=1, dt=TC, output_limit=limit)
            traj = simulate(plant, pid, ref, **ROLL)
            best = traj if best is None or rmse(traj) < rmse(best) else best
    return best


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_torque_limit_binds_never_exceeded_and_beats_warm_start_and_tuned_pid():
    plant = make_plant(load_robot("one_link"), mode="torque")
    ref = too_fast()
    limit = float(plant.torque_limit)
    assert float(flat_input(plant, ref).abs().max()) > 1.15 * limit  # the exact inverse needs more than there is
    pid = best_pid(plant, ref, limit)
    found = optimal_input(plant, ref, control_dt=TC, **ROLL)
    assert float(found.u.abs().max()) <= limit  # the input itself, not just the plant's clamp
    assert float(found.trajectory.tau.abs().max()) <= limit
    assert float((found.u.abs() >= limit * (1 - 1e-9)).double().mean()) > 0.1  # ... and it uses the limit
    assert rmse(found.trajectory) ** 2 <= found.loss_history[0]
    assert rmse(found.trajectory) < 0.5 * rmse(pid), (rmse(found.trajectory), rmse(pid))
    projected = optimal_input(plant, ref, control_dt=TC, max_iterations=0, **ROLL)  # the warm start alone
    assert projected.iterations == 0 and float(projected.u.abs().max()) == pytest.approx(limit, rel=1e-12)
    # warm-started from the PID's input the optimiser does at least as well as from the flat input alone
    from_pid = optimal_input(plant, ref, control_dt=TC, warm_start=pid.u, **ROLL)
    assert from_pid.loss_history[0] <= rmse(pid) ** 2 * (1 + 1e-12)
    assert rmse(from_pid.trajectory) <= rmse(pid)


def test_servo_voltage_limit_binds_and_is_never_exceeded():
    plant = make_plant(load_robot("one_link"), mode="servo")
    ref = too_fast()
    found = optimal_input(plant, ref, control_dt=TC, **ROLL)
    s, traj = plant.servo, found.trajectory
    volts = s.ka * (s.kp * (traj.u - traj.q) - s.kv * traj.qd)  # at every control instant
    assert float(volts.abs().max()) <= s.voltage_limit * (1 + 1e-12)
    assert float((volts.abs() >= s.voltage_limit * (1 - 1e-9)).double().mean()) > 0.1
    assert float(traj.tau.abs().max()) <= float(plant.torque_limit)
    warm = optimal_input(plant, ref, control_dt=TC, max_iterations=0, **ROLL).trajectory  # the flat input, projected
    assert float((s.ka * (s.kp * (warm.u - warm.q) - s.kv * warm.qd)).abs().max()) == pytest.approx(s.voltage_limit)
    _, w = input_box(plant)
    assert float(w) == pytest.approx(s.voltage_limit / (s.ka * s.kp))
    assert rmse(traj) ** 2 < 0.5 * found.loss_history[0]


# ---------------------------------------------------------------------------------------------
# (c) the trajectory is the playback of u
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_trajectory_is_an_independent_simulate_of_u(noise):
    plant = make_plant(load_robot("two_link"), mode="servo", friction=("viscous", "stribeck"), sensor_noise=noise)
    ref = make_reference("sine", time_grid(0.3, TC), dof=2, amplitude=0.2, omega=6.0)
    found = optimal_input(plant, ref, control_dt=TC, max_iterations=3, seed=7, **ROLL)
    again = simulate(plant, OpenLoop(found.u.clone(), TC), ref, seed=7, **ROLL)
    for name in ("q", "qd", "qdd", "u", "tau", "q_meas"):
        assert torch.equal(getattr(found.trajectory, name), getattr(again, name)), name
    assert found.trajectory.info == {}


def test_open_loop_indexes_its_step_from_its_state():
    """Played twice or under gradient checkpointing, the same sequence gives the same gradient (no Python counter)."""
    plant = make_plant(load_robot("two_link"), mode="torque")
    ref = make_reference("sine", time_grid(0.05, TC), dof=2, amplitude=0.1, omega=5.0)
    u0 = flat_input(plant, ref)
    grads = []
    for options in ({}, {}, {"checkpoint_every": 7}):
        u = u0.clone().requires_grad_(True)
        traj = simulate(plant, OpenLoop(u, TC), ref, **ROLL, **options)
        traj.error.pow(2).sum().backward()
        grads.append(u.grad)
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=0)
    torch.testing.assert_close(grads[0], grads[2], rtol=1e-12, atol=1e-18)
    assert float(grads[0][:-1].abs().amin(-1).amax()) > 0  # every held input but the last moves the error
    assert float(grads[0][-1].abs().max()) == 0  # the last input acts after the last recorded instant
    with pytest.raises(ValueError, match="OpenLoop holds inputs for batch"):
        simulate(plant, OpenLoop(torch.cat([u0, u0], 1), TC), ref, **ROLL)


# ---------------------------------------------------------------------------------------------
# (d) the refinement lowers the loss and stops by its rule
# ---------------------------------------------------------------------------------------------
def test_refinement_lowers_the_loss_and_stops_by_the_tolerance():
    plant = make_plant(load_robot("one_link"), mode="torque")
    ref = too_fast()
    tol, window = 1e-2, 2
    found = optimal_input(plant, ref, control_dt=TC, tolerance=tol, window=window, max_iterations=50, **ROLL)
    h = found.loss_history
    assert found.converged and found.iterations == len(h) - 1 < 50
    assert all(b < a for a, b in zip(h, h[1:])), h  # every accepted iteration lowers the loss
    assert h[-1] < 0.5 * h[0]

    def stop(i):  # the documented rule after iteration i: mean relative improvement over the window < tol
        return i >= window and (h[i - window] - h[i]) / h[i - window] < tol * window

    assert stop(len(h) - 1) and not any(stop(i) for i in range(len(h) - 1))
    assert rmse(found.trajectory) ** 2 == pytest.approx(h[-1], rel=1e-12)
    short = optimal_input(plant, ref, control_dt=TC, tolerance=tol, window=window, max_iterations=2, **ROLL)
    assert short.iterations == 2 and not short.converged and short.loss_history == h[:3]


def test_the_linearisation_in_blocks_is_the_linearisation_at_once(monkeypatch):
    """A grid's instants × arms are linearised in blocks of LINEARIZE_ELEMENTS; every interval depends only on its
    own state and input, so the blocks give A and B of one call over all instants, to the last bit."""
    from fnn_torch.eval import optimal as O

    plant = make_plant(load_robot("two_link"), mode="torque")
    ref = make_reference("sine", time_grid(0.05, TC), batch=3, dof=2, amplitude=0.1, omega=2.0)
    gen = torch.Generator().manual_seed(0)
    q, qd, z = (0.1 * torch.randn(25, 3, 2, generator=gen, dtype=F64) for _ in range(3))
    opt = O._Optimiser(plant, ref, Timing(1e-3, TC, "rk4"), O.input_box(plant), None, None)
    whole = opt.linearize(q, qd, z)
    monkeypatch.setattr(O, "LINEARIZE_ELEMENTS", 7)  # 2 instants of 3 arms per block: 13 blocks
    blocks = opt.linearize(q, qd, z)
    assert torch.equal(whole[0], blocks[0]) and torch.equal(whole[1], blocks[1])
    assert float(whole[1].abs().max()) > 0


def test_box_lq_equals_dense_least_squares():
    """Linear dynamics, no active bounds: the LQ step (feedback + feed-forward, rolled on the linear model)
    equals argmin ½|e - G δz|² + ½ρ|δz|² with G the dense input-to-position map."""
    gen = torch.Generator().manual_seed(0)
    T, B, n = 7, 2, 2
    A = torch.eye(2 * n, dtype=F64) + 0.1 * torch.randn(T - 1, B, 2 * n, 2 * n, generator=gen, dtype=F64)
    Bu = torch.randn(T - 1, B, 2 * n, n, generator=gen, dtype=F64)
    e = torch.randn(T, B, n, generator=gen, dtype=F64)
    rho = 0.3
    K, d, predicted = _box_lq(A, Bu, e, rho, torch.zeros(T - 1, B, n, dtype=F64), torch.full((n,), math.inf))
    x = torch.zeros(B, 2 * n, dtype=F64)
    dz, dq = [], [x[:, :n]]
    for k in range(T - 1):
        step = (K[k] @ x[..., None])[..., 0] + d[k]
        x = (A[k] @ x[..., None])[..., 0] + (Bu[k] @ step[..., None])[..., 0]
        dz.append(step)
        dq.append(x[:, :n])
    dz, dq = torch.stack(dz), torch.stack(dq)  # (T-1, B, n), (T, B, n)
    for b in range(B):  # dense: position k = Σ_{j<k} C Φ(k, j+1) B_j δz_j
        G = torch.zeros(T * n, (T - 1) * n, dtype=F64)
        for j in range(T - 1):
            M = Bu[j, b]
            for k in range(j + 1, T):
                G[k * n:(k + 1) * n, j * n:(j + 1) * n] = M[:n]
                if k < T - 1:
                    M = A[k, b] @ M
        target = e[:, b].reshape(-1).clone()
        target[:n] = 0  # instant 0 is given
        solution = torch.linalg.solve(G.T @ G + rho * torch.eye((T - 1) * n, dtype=F64), G.T @ target)
        torch.testing.assert_close(dz[:, b].reshape(-1), solution, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(dq[:, b].reshape(-1), G @ solution, rtol=1e-10, atol=1e-12)
    reduction = 0.5 * (e[1:].pow(2).sum() - (e[1:] - dq[1:]).pow(2).sum()) - 0.5 * rho * dz.pow(2).sum()
    assert predicted == pytest.approx(float(reduction), rel=1e-9)


def test_bad_arguments_are_refused_in_one_line():
    plant = linear_servo()
    ref = make_reference("sine", time_grid(0.02, TC))
    with pytest.raises(ValueError, match=r"warm_start must be a tensor of shape \(11, 1, 1\)"):
        optimal_input(plant, ref, warm_start=torch.zeros(10, 1, 1, dtype=F64))
    with pytest.raises(ValueError, match='unknown method "adam"; choose one of gauss_newton'):
        optimal_input(plant, ref, method="adam")
    with pytest.raises(ValueError, match="tolerance must be a finite number >= 0"):
        optimal_input(plant, ref, tolerance=-1.0)
    with pytest.raises(ValueError, match="max_iterations must be an integer >= 0"):
        optimal_input(plant, ref, max_iterations=2.5)
    with pytest.raises(ValueError, match="but the plant is torch.float64"):
        optimal_input(plant, ref.to(dtype=torch.float32))


# ---------------------------------------------------------------------------------------------
# (e) the row in the tables
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def with_optimal():
    plant = make_plant(load_robot("two_link"), mode="servo", friction=("viscous", "stribeck"))
    controllers = {"pid": PID([2.0, 2.0], [10.0, 10.0], [0.1, 0.1], dt=TC, feedforward="position"),
                   "soft": PID([0.5, 0.5], 0.0, 0.0, dt=TC, feedforward="position")}
    scenario = Scenario("s", reference={"kind": "sine", "amplitude": 0.1, "omega": 5.0}, horizon=0.3)
    plain = evaluate_scenario(scenario, plant, controllers, dt=1e-3, control_dt=TC, integrator="semi_implicit")
    result = evaluate_scenario(scenario, plant, controllers, optimal={"max_iterations": 4}, dt=1e-3,
                               control_dt=TC, integrator="semi_implicit")
    return plain, result


def test_evaluate_scenario_adds_the_optimal_row(with_optimal):
    plain, result = with_optimal
    assert "optimal" not in plain and "optimal" not in plain["controllers"]  # default: no row
    row = result["controllers"]["optimal"]
    assert set(row) == set(result["controllers"]["pid"])
    assert set(result["optimal"]) == {"iterations", "converged", "tolerance", "method", "warm_start"}
    assert result["optimal"]["warm_start"] in ("flat", "pid")  # pid: the lowest RMSE of the two
    assert result["status"]["optimal"] == "ok" and "optimal" in result["trajectories"]
    assert max(row["rmse"]) < min(min(result["controllers"][n]["rmse"]) for n in ("pid", "soft"))
    # the controllers' rows are unchanged (compared as JSON: NaN, e.g. no velocity reversal, equals itself)
    assert json.dumps(result["controllers"]["pid"]) == json.dumps(plain["controllers"]["pid"])
    assert set(finished_controllers(result)) == {"pid", "soft"}


def test_table_ratio_column_and_verdict(with_optimal):
    _, result = with_optimal
    table = format_table(result)
    lines = table.splitlines()
    header = [c.strip() for c in lines[1].strip("|").split("|")]
    ratio_cols = [i for i, c in enumerate(header) if c.startswith("rmse/opt")]
    assert [header[i] for i in ratio_cols] == ["rmse/opt j0 [-]", "rmse/opt j1 [-]"]
    rows = {cells[0]: cells for cells in ([c.strip() for c in line.strip("|").split("|")] for line in lines[3:])}
    assert [float(rows["optimal"][i]) for i in ratio_cols] == [1.0, 1.0]
    opt = result["controllers"]["optimal"]["rmse"]
    for name in ("pid", "soft"):
        for i, j in zip(ratio_cols, range(2)):
            value = float(rows[name][i].strip("*"))
            assert value >= 1 and value == pytest.approx(result["controllers"][name]["rmse"][j] / opt[j], rel=1e-3)
    assert "**" not in "|".join(rows["optimal"])  # never the best, though it has the lowest RMSE
    rmse_cols = [i for i, c in enumerate(header) if c.startswith("rmse j")]
    assert all(rows["pid"][i].startswith("**") for i in rmse_cols + ratio_cols)  # best among the controllers
    text = verdict(result)
    assert text.startswith("Lowest mean RMSE: **pid**"), text
    mean = {n: sum(result["controllers"][n]["rmse"]) / 2 for n in ("pid", "optimal")}
    assert f"The best controller, pid, is {mean['pid'] / mean['optimal']:.3g}× the best achievable (optimal row)." \
        in text


def test_evaluate_scenario_refuses_bad_optimal_options():
    plant = linear_servo()
    scenario = Scenario("s", reference={"kind": "sine"}, horizon=0.02)
    pid = {"pid": PID(1.0, dof=1, dt=TC, feedforward="position")}
    with pytest.raises(ValueError, match=r"unknown optimal option\(s\) \['warm_start'\]"):
        evaluate_scenario(scenario, plant, pid, optimal={"warm_start": None})
    with pytest.raises(ValueError, match="a controller is named 'optimal'"):
        evaluate_scenario(scenario, plant, {"optimal": pid["pid"]}, optimal={})
    # a controller may be called so without it
    result = evaluate_scenario(scenario, plant, {"optimal": pid["pid"]}, control_dt=TC)
    assert list(finished_controllers(result)) == ["optimal"]


def test_the_optimal_row_never_wins_the_verdict_even_when_every_controller_lost():
    result = {"scenario": "s", "robot": "r", "optimal": {"iterations": 1},
              "status": {"pid": "lost j0", "optimal": "ok"},
              "controllers": {"pid": {"rmse": [0.4], "saturation_fraction": [0.0]},
                              "optimal": {"rmse": [0.1], "saturation_fraction": [0.0]}}}
    text = verdict(result)
    assert text.startswith("Every controller lost the reference") and "optimal row" in text and "4×" in text, text
    result["status"]["pid"] = "ok"
    assert verdict(result).startswith("Lowest mean RMSE: **pid**")


def test_a_diverged_optimal_row_is_reported_not_ranked(monkeypatch):
    """When the optimisation diverges, the row says so (like a diverged controller) and the verdict is silent on it."""
    import fnn_torch.eval.evaluation as evaluation
    from fnn_torch.sim.rollout import SimulationError

    def diverge(*args, **kwargs):
        raise SimulationError("plant state became non-finite during control step 3", step=3)

    monkeypatch.setattr(evaluation, "optimal_input", diverge)
    scenario = Scenario("s", reference={"kind": "sine"}, horizon=0.02)
    pid = {"pid": PID(1.0, dof=1, dt=TC, feedforward="position")}
    result = evaluate_scenario(scenario, linear_servo(), pid, optimal={}, dt=1e-3, control_dt=TC)
    assert result["status"]["optimal"] == "diverged" and "step 3" in result["diverged"]["optimal"]
    assert result["optimal"]["converged"] is False and result["optimal"]["tolerance"] == 1e-3
    assert result["controllers"]["optimal"]["rmse"] == [None]
    table = format_table(result)
    assert "| optimal | diverged |" in table and "controller 'optimal' diverged" in table
    assert "optimal row" not in verdict(result) and list(finished_controllers(result)) == ["pid"]
