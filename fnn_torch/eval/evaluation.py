"""Closed-loop evaluation: run several controllers on one scenario and plant, compute metrics.

One code path for the end-of-training table (``train.py``) and the evaluator (``evaluate.py``).
Results are plain data: ``{"scenario", "robot", "controllers": {name: {metric: [per joint]}}}``.
A controller whose rollout diverges (:class:`~fnn_torch.sim.rollout.SimulationError`) does not stop
the others: it is listed under ``result["diverged"] = {name: one-line reason}`` (a key present
only when one diverged), its metrics are ``None`` per joint and it has no trajectory.

``evaluate_scenario(..., optimal={...})`` adds the row ``"optimal"``: the best open-loop input on
the exact plant within the actuator limits (:mod:`fnn_torch.eval.optimal`, which says what it bounds),
warm-started from the controller with the lowest RMSE. It is a reference, not a controller:
:func:`finished_controllers` leaves it out, :func:`format_table` never marks it best and adds
``rmse/opt`` columns (each row's RMSE over the optimal row's), and :func:`verdict` never names it.
"""

from __future__ import annotations

import dataclasses
import math
import os

import torch

from ..control.bank import ControllerBank, batch_slice
from ..control.registry import role
from ..sim.plant import Plant, randomize_plant
from ..sim.reference import Reference
from ..sim.rollout import SimulationError, Trajectory, resolve_timing, simulate
from ..sim.timing import Timing
from . import metrics as M
from . import optimal as O
from .cache import OptimalCache, optimal_key
from .optimal import optimal_input
from .task import HOMES, Scenario, check_limits, home_pose, scenario_applies, scenario_plant, scenario_reference

__all__ = ["Scenario", "scenario_reference", "run_controllers", "run_side_by_side", "side_by_side",
           "trajectory_metrics", "evaluate_scenario",
           "robustness_grid", "grid_arms", "cell_arm", "FEASIBLE_FRACTION", "format_table", "finished_controllers",
           "divergence_reason", "DEFAULT_TABLE_METRICS",
           "GRID_AXES", "HOMES", "home_pose", "scenario_plant", "mean_rmse", "check_limits", "status", "verdict",
           "scenario_applies", "convergence_step", "CONVERGENCE_METRICS", "CONVERGENCE_TOLERANCE"]

DEFAULT_TABLE_METRICS = ("rmse", "max_abs_error", "iae", "effort", "saturation_fraction")
SATURATED = 0.5  # a joint at its actuator limit more than this fraction of the time is "saturated"
GRID_AXES = ("payload", "friction_scale", "inertia_scale")  # robustness grid: kg, x nominal friction, x inertia
OPTIMAL = "optimal"  # the name of the best-achievable row (fnn_torch.eval.optimal)
OPTIMAL_OPTIONS = ("max_iterations", "tolerance", "window", "rmse_floor", "method")  # what optimal= may set
# A grid cell is feasible when the optimal row (the best open-loop input on that exact arm) tracks it: on every
# joint its RMSE within this fraction of the RMSE of not moving at all (standstill_rmse, the bar for "lost").
FEASIBLE_FRACTION = 0.01


# A simulated number counts once halving the step moves it by less than CONVERGENCE_TOLERANCE (SPEC §10).
# Each headline metric's change is |a - b| / max(|a|, floor), a the reported value and b the check's: the floor,
# in the metric's unit, keeps a value
# near zero (a 0.01 % overshoot) from reading as a large relative move.
CONVERGENCE_TOLERANCE = 0.01
CONVERGENCE_METRICS = {"rmse": 0.0, "max_abs_error": 0.0, "overshoot": 1.0, "settling_time": 0.01,
                       "steady_state_error": 1e-6}  # floors: rad, rad, % points, s, rad


def convergence_step(dt: float, control_dt: float) -> float:
    """The step the check compares ``dt`` with: 2 dt when it still divides the control period (then ``dt`` is the
    finer of the pair, the reported one is the better converged), else dt / 2."""
    ratio = control_dt / (2 * dt)
    return 2 * dt if ratio >= 1 - 1e-9 and abs(ratio - round(ratio)) < 1e-6 else dt / 2


def _metric_change(values: dict, check: dict) -> tuple[float, str]:
    """(largest relative change over CONVERGENCE_METRICS and joints, "metric jN" where it is)."""
    worst, where = 0.0, ""
    for metric, floor in CONVERGENCE_METRICS.items():
        for j, (a, b) in enumerate(zip(values.get(metric) or [], check.get(metric) or [])):
            if a is None and b is None:
                continue
            if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
                change = 0.0 if a == b else math.inf
            else:
                change = abs(a - b) / max(abs(a), floor) if max(abs(a), floor) > 0 else 0.0
            if not change <= worst:
                worst, where = change, f"{metric} j{j}"
    return worst, where


def mean_rmse(controllers: dict) -> dict[str, float]:
    """``{name: RMSE averaged over the joints}`` of ``{name: {"rmse": [per joint], ...}}``."""
    return {n: sum(v["rmse"]) / len(v["rmse"]) for n, v in controllers.items()}


def standstill_rmse(reference: Reference) -> torch.Tensor:
    """(n,) the RMSE of not moving at all (holding the reference's first pose): the bar for "lost"."""
    away = reference.q - reference.q[:1]  # (T, B, n)
    return away.pow(2).mean((0, 1)).sqrt()


def status(metrics: dict, standstill: list[float]) -> str:
    """``ok``, or what is wrong: ``lost j0`` (RMSE above that of not moving at all), ``saturated 87 % j1``
    (at the actuator limit more than half the time)."""
    notes = []
    for j, bar in enumerate(standstill):
        rmse = metrics["rmse"][j]
        if bar > 0 and rmse is not None and not rmse <= bar:
            notes.append(f"lost j{j}")
        sat = (metrics.get("saturation_fraction") or [None] * len(standstill))[j]
        if sat is not None and sat > SATURATED:
            notes.append(f"saturated {100 * sat:.0f} % j{j}")
    return "; ".join(notes) or "ok"


def run_controllers(plant: Plant, controllers: dict, reference: Reference, **rollout) -> dict[str, Trajectory]:
    with torch.no_grad():
        return {name: simulate(plant, ctrl, reference, **rollout) for name, ctrl in controllers.items()}


def side_by_side(plant: Plant, rollout: dict) -> bool:
    """Whether controllers may share one rollout on ``plant`` (:class:`~fnn_torch.control.bank.ControllerBank`):
    nothing is drawn per batch element (no sensor noise, no disturbance) and no initial state is given.
    ``FNN_TORCH_SOLO_ROLLOUTS=1`` in the environment runs every controller alone (benchmarks/evaluation.py)."""
    if os.environ.get("FNN_TORCH_SOLO_ROLLOUTS") == "1":
        return False
    return (plant.sensor_noise == 0 and plant.velocity_noise == 0 and plant.disturbance is None
            and rollout.get("q0") is None and rollout.get("qd0") is None)


def run_side_by_side(plant: Plant, controllers: dict, references: list[Reference], *, tiled_plant=None,
                     **rollout) -> dict[str, list[Trajectory] | tuple[SimulationError, int]]:
    """Every controller on every reference, as one batched rollout where :func:`side_by_side` allows.

    Returns ``{name: [trajectory per reference]}``, or for a controller that diverged ``{name: (error, i)}``
    with ``i`` the reference it diverged on. The references share shape (T, B, n). ``tiled_plant(k)``, for a
    batched plant of B arms, gives the plant of ``k`` copies of those arms side by side (default: ``plant``
    itself, which must then be one arm). A divergence is attributed by rerunning that controller alone, so
    its error is the one a solo rollout gives, and the others go on together. With noise or a disturbance
    every controller runs by itself on every reference (each then sees the same noise sequence).
    """
    out: dict = {}
    batched = side_by_side(plant, rollout) and (tiled_plant is not None or plant.batch_shape in ((), (1,)))
    pending = dict(controllers)
    while batched and len(pending) * len(references) > 1:
        names = list(pending)
        B = references[0].q.shape[1]
        bank = ControllerBank([pending[n] for n in names], [B * len(references)] * len(names))
        ref = Reference(references[0].t, *(torch.cat([getattr(r, f) for _ in names for r in references], 1)
                                           for f in ("q", "qd", "qdd")))
        shared = plant if tiled_plant is None else tiled_plant(len(names) * len(references))
        try:
            with torch.no_grad():
                traj = simulate(shared, bank, ref, **rollout)
        except SimulationError as exc:
            if exc.batch is None:
                raise
            name = names[bank.block(exc.batch)]
            out[name] = _alone(plant, pending.pop(name), references, rollout)
            continue
        for name, own in zip(names, bank.split(traj)):
            out[name] = [batch_slice(own, i * B, (i + 1) * B) for i in range(len(references))]  # reference i
        return {n: out[n] for n in controllers}
    for name, ctrl in pending.items():
        out[name] = _alone(plant, ctrl, references, rollout)
    return {n: out[n] for n in controllers}


def _alone(plant, controller, references, rollout):
    """One controller, one rollout per reference: its trajectories, or (the first error, its reference)."""
    trajs = []
    for i, ref in enumerate(references):
        try:
            with torch.no_grad():
                trajs.append(simulate(plant, controller, ref, **rollout))
        except SimulationError as exc:
            return exc, i
    return trajs


def _actuator_limit(plant: Plant) -> torch.Tensor:
    lim = plant.torque_limit
    if plant.mode == "servo":
        lim = torch.minimum(lim, plant.robot.actuators.motor_constant * plant.servo.voltage_limit)
    return lim


LAG_TRANSIENT = 0.2  # the first fifth of the horizon is left out of the phase lag (the start-up transient biases it)


def trajectory_metrics(traj: Trajectory, plant: Plant, step: bool = False) -> dict[str, torch.Tensor]:
    """Tracking and effort metrics; step metrics for a step scenario, else the error at velocity reversals
    (:func:`fnn_torch.eval.metrics.reversal_error`) and the phase lag after the start-up transient."""
    out = M.tracking_metrics(traj.t, traj.error)
    out.update(M.effort_metrics(traj.t, traj.u, traj.tau, _actuator_limit(plant)))
    out["nyquist_energy"] = M.nyquist_energy(traj.u)
    if step:
        out.update(M.step_metrics(traj.t, traj.q, traj.q_ref))
    elif traj.t.shape[0] >= 10:
        out.update(M.reversal_error(traj.t, traj.error, traj.qd_ref))
        k0 = int(LAG_TRANSIENT * traj.t.shape[0])
        out.update(M.phase_lag(traj.t[k0:], traj.q[k0:], traj.q_ref[k0:]))
    return out


def _held(reference: Reference, joint: int) -> Reference:
    """The reference with every joint but ``joint`` held at its initial position."""
    q, qd, qdd = reference.q.clone(), reference.qd.clone(), reference.qdd.clone()
    others = [j for j in range(q.shape[-1]) if j != joint]
    q[..., others] = reference.q[:1, :, others]
    qd[..., others] = 0
    qdd[..., others] = 0
    return Reference(reference.t, q, qd, qdd)


def divergence_reason(controller: str, scenario: str, exc: SimulationError, context: str = "") -> str:
    """One line: which controller diverged on which scenario, and the rollout's step, time and batch element."""
    where = f" ({context})" if context else ""
    return f"controller {controller!r} diverged on scenario {scenario!r}{where}: {exc}"


def _metric_names(scenario: Scenario, plant: Plant, reference: Reference) -> list[str]:
    """The metrics evaluate_scenario reports for ``scenario``: those of a rollout that tracks perfectly."""
    zeros = torch.zeros_like(reference.q)
    ideal = Trajectory(reference.t, reference.q, reference.qd, reference.qdd, reference.q, reference.qd,
                       reference.qdd, zeros, zeros, reference.q)
    names = list(M.summarize(trajectory_metrics(ideal, plant, scenario.step)))
    if scenario.coupling and plant.dof > 1:
        names.append("coupling_index")
    return names


def _undefined(names, dof: int) -> dict[str, list[None]]:
    return {m: [None] * dof for m in names}


def evaluate_scenario(scenario: Scenario, plant: Plant, controllers: dict, *, timing: Timing | None = None,
                      optimal: dict | None = None, optimal_cache=None, convergence: bool = False,
                      progress=None, **rollout) -> dict:
    """Metrics of every controller on ``scenario`` (plant payload applied here).

    ``timing`` is the evaluation's :class:`~fnn_torch.sim.timing.Timing` (the config's ``timing.eval``), or
    its parts ``dt``, ``control_dt`` (required: the scenario reference is sampled at it) and ``integrator``
    in ``rollout``, with the rest of :func:`~fnn_torch.sim.rollout.simulate`'s options.

    Returns ``{"scenario", "robot", "controllers": {name: {metric: [per joint]}}, "trajectories"}``
    and, when a controller's rollout diverged, ``"diverged": {name: reason}`` (see the module
    docstring); the other controllers are evaluated as usual.

    ``optimal``: options of :func:`~fnn_torch.eval.optimal.optimal_input` (any of :data:`OPTIMAL_OPTIONS`,
    e.g. ``{"max_iterations": 200, "tolerance": 1e-4}``) to add the row ``controllers["optimal"]``
    (same metrics; the coupling index, which would need one optimisation per joint, is None),
    ``result["optimal"] = {"iterations", "converged", "tolerance", "method", "warm_start"}``
    (warm_start: "flat" or the name of the controller whose input started it), its status and its
    trajectory. None (default): no row. ``optimal_cache``: an :class:`~fnn_torch.eval.cache.OptimalCache`
    (or a plain dict) shared by evaluations: the row is computed once per :func:`~fnn_torch.eval.cache.optimal_key`
    (plant, reference, numerics, options) and reused, since it depends on nothing a controller learns.

    Every controller runs on the same arm, so they share one batched rollout (:func:`run_side_by_side`; the
    coupling rollouts are batch elements of it too). ``progress(part)``, where given, is called as each part
    finishes: ``"rollouts"``, ``"check"`` (the convergence rollouts), ``"optimal <k>"`` (Gauss-Newton iteration k).

    ``convergence=True`` runs every controller again at :func:`convergence_step` of ``timing.dt`` and adds
    ``result["convergence"] = {"dt", "check_dt", "tolerance", "controllers": {name: {"change", "where",
    "converged"}}}``: the largest relative move of a headline metric (:data:`CONVERGENCE_METRICS`); a
    controller that moves by more than :data:`CONVERGENCE_TOLERANCE` gets "not converged" in its status.
    """
    if optimal is not None:
        if not isinstance(optimal, dict):
            raise ValueError(f"optimal must be a dict of optimal_input options or None, got {type(optimal).__name__}")
        unknown = sorted(set(optimal) - set(OPTIMAL_OPTIONS))
        if unknown:
            raise ValueError(f"unknown optimal option(s) {unknown}; allowed: {', '.join(OPTIMAL_OPTIONS)}")
        if OPTIMAL in controllers:
            raise ValueError(f"a controller is named {OPTIMAL!r}, the name of the optimal row; rename it")
    timing = _timing(timing, rollout, "evaluate_scenario")
    plant = scenario_plant(scenario, plant)
    r = plant.robot
    ref = scenario_reference(scenario, r.dof, timing.control_dt, r.dtype, r.device, robot=r)
    result = {"scenario": scenario.name, "robot": r.name, "controllers": {}}
    trajs, diverged = {}, {}
    coupling = scenario.coupling and r.dof > 1
    references = [ref, *(_held(ref, j) for j in range(r.dof) if coupling)]  # the coupling rollouts: joint j alone
    runs = run_side_by_side(plant, controllers, references, timing=timing, **rollout)
    _report(progress, "rollouts")
    for name, run in runs.items():
        result["controllers"][name] = None  # keeps the order; a diverged controller's Nones come below
        if isinstance(run, tuple):
            exc, i = run
            context = f"coupling rollout, joint {i - 1} moving alone" if i else ""
            diverged[name] = divergence_reason(name, scenario.name, exc, context)
            continue
        traj = run[0]
        values = trajectory_metrics(traj, plant, scenario.step)
        if coupling:
            ci = []
            for j, alone in enumerate(run[1:]):
                others = [i for i in range(r.dof) if i != j]
                amp = (ref.q[..., others].amax(0) - ref.q[..., others].amin(0)).amax(-1) / 2  # (B,)
                ci.append(M.coupling_index(traj.error[..., j], alone.error[..., j], amp))
            values["coupling_index"] = torch.stack(ci, -1)
        result["controllers"][name] = M.summarize(values)
        trajs[name] = traj
    if convergence:
        _add_convergence(result, trajs, scenario, plant, ref, controllers, timing, rollout)
        _report(progress, "check")
    if optimal is not None:
        _add_optimal(result, trajs, diverged, scenario, plant, ref, dict(optimal), timing, rollout, optimal_cache,
                     None if progress is None else (lambda k, loss: progress(f"optimal {k}")))
    if diverged:
        names = _metric_names(scenario, plant, ref)
        for name in diverged:
            result["controllers"][name] = _undefined(names, r.dof)
        result["diverged"] = diverged
    _add_status(result, ref)
    result["trajectories"] = trajs
    return result


def _report(progress, part: str) -> None:
    if progress is not None:
        progress(part)


def _timing(timing: Timing | None, rollout: dict, where: str) -> Timing:
    """The evaluation's Timing: ``timing``, or its parts popped from ``rollout`` (``control_dt`` required)."""
    parts = {k: rollout.pop(k) for k in ("dt", "control_dt", "integrator") if k in rollout}
    if timing is None and parts.get("control_dt") is None:
        raise ValueError(f"{where} needs the control period the scenario reference is sampled at: "
                         "give timing=Timing(dt, control_dt, integrator) or control_dt=")
    return resolve_timing(timing, **parts, where=where)


def _add_convergence(result, trajs, scenario, plant, ref, controllers, timing: Timing, rollout) -> None:
    """Every finished controller again at the check step; its largest headline-metric move (see evaluate_scenario)."""
    dt = timing.dt
    check = timing.replace(dt=convergence_step(dt, timing.control_dt))
    check_dt = check.dt
    out = {}
    runs = run_side_by_side(plant, {n: controllers[n] for n in trajs if n in controllers}, [ref], timing=check,
                            **rollout)
    for name, run in runs.items():
        if isinstance(run, tuple):
            change, where = math.inf, f"diverged at dt = {check_dt:g} s"
        else:
            change, where = _metric_change(result["controllers"][name],
                                           M.summarize(trajectory_metrics(run[0], plant, scenario.step)))
        out[name] = {"change": change, "where": where, "converged": change <= CONVERGENCE_TOLERANCE}
    result["convergence"] = {"dt": dt, "check_dt": check_dt, "tolerance": CONVERGENCE_TOLERANCE, "controllers": out}


def _add_optimal(result, trajs, diverged, scenario, plant, ref, options, timing: Timing, rollout, cache=None,
                 progress=None) -> None:
    """The optimal row, warm-started from the input of the controller with the lowest mean RMSE."""
    rmse = mean_rmse({n: v for n, v in result["controllers"].items() if n in trajs})
    start = min(rmse, key=rmse.get) if rmse else None
    initial = {k: rollout[k] for k in ("q0", "qd0", "seed") if k in rollout}
    result["controllers"][OPTIMAL] = None
    key = optimal_key(plant, ref, timing, options, initial)
    hit = (cache.get(key, ref.q.dtype, ref.q.device) if isinstance(cache, OptimalCache)
           else None if cache is None else cache.get(key))
    try:
        if hit is not None:
            found, start = hit
        else:
            found = optimal_input(plant, ref, dt=timing.dt, control_dt=timing.control_dt, integrator=timing.integrator,
                                  warm_start=None if start is None else trajs[start].u, progress=progress, **initial,
                                  **options)
            if isinstance(cache, OptimalCache):
                cache.put(key, found, start)
            elif cache is not None:
                cache[key] = (found, start)
    except SimulationError as exc:
        diverged[OPTIMAL] = divergence_reason(OPTIMAL, scenario.name, exc)
        defaults = O.optimal_input.__kwdefaults__
        result[OPTIMAL] = {"iterations": None, "converged": False, "method": options.get("method", defaults["method"]),
                           "tolerance": options.get("tolerance", defaults["tolerance"]), "warm_start": None}
        return
    values = M.summarize(trajectory_metrics(found.trajectory, plant, scenario.step))
    if scenario.coupling and plant.dof > 1:
        values["coupling_index"] = [None] * plant.dof
    result["controllers"][OPTIMAL] = values
    result[OPTIMAL] = {"iterations": found.iterations, "converged": found.converged, "tolerance": found.tolerance,
                       "method": found.method, "warm_start": start if found.warm_start == "controller" else "flat"}
    trajs[OPTIMAL] = found.trajectory


def _grid_optimal(result, trajs, diverged, scenario, plant, points, options, timing: Timing, rollout, cache,
                  progress, standstill) -> None:
    """The optimal row of every grid cell, each its own optimisation (its own stopping: one joint optimisation's
    mean loss is ruled by the cells nobody can track, and stops the others early), warm-started from the input of
    the controller with the lowest RMSE on that cell; cached per cell."""
    grid = result["grid"]
    finished = list(grid["rmse"])
    ref = scenario_reference(scenario, plant.dof, timing.control_dt, plant.robot.dtype, plant.robot.device,
                             robot=plant.robot)  # every cell's (the grid's is this one tiled)
    per_cell, meta = [], []
    for k in range(points.shape[0]):
        arm = cell_arm(plant, grid["points"][k])
        cell = {"controllers": {n: {"rmse": [grid["rmse"][n][k]]} for n in finished}}
        cell_trajs = {n: batch_slice(trajs[n], k, k + 1) for n in finished}
        cell_diverged = {}
        report = None if progress is None else (
            lambda it, loss, k=k: progress(f"optimal cell {k + 1}/{len(points)} {it}"))
        _add_optimal(cell, cell_trajs, cell_diverged, scenario, arm, ref, dict(options), timing, rollout, cache,
                     report)
        if OPTIMAL in cell_diverged:
            diverged[OPTIMAL] = f"{cell_diverged[OPTIMAL]} (grid point {grid['points'][k]})"
            result[OPTIMAL] = cell[OPTIMAL]
            return
        per_cell.append(trajectory_metrics(cell_trajs[OPTIMAL], arm))
        meta.append(cell[OPTIMAL])
    values = {key: torch.cat([v[key] for v in per_cell], 0) for key in per_cell[0]}
    result["controllers"][OPTIMAL] = M.summarize(values)
    grid["rmse"][OPTIMAL] = values["rmse"].mean(-1).tolist()
    grid["lost"][OPTIMAL] = (~(values["rmse"] <= standstill)).any(-1).tolist()
    grid["feasible"] = (values["rmse"] <= FEASIBLE_FRACTION * standstill).all(-1).tolist()
    result[OPTIMAL] = {"iterations": [m["iterations"] for m in meta], "converged": [m["converged"] for m in meta],
                       "tolerance": meta[0]["tolerance"], "method": meta[0]["method"],
                       "warm_start": [m["warm_start"] for m in meta]}


def _add_status(result: dict, ref: Reference) -> None:
    bar = standstill_rmse(ref).tolist()
    gone = result.get("diverged", {})
    result["status"] = {n: "diverged" if n in gone else status(v, bar) for n, v in result["controllers"].items()}
    for name, check in result.get("convergence", {}).get("controllers", {}).items():
        if not check["converged"]:
            note = (f"not converged ({check['where']} moves {100 * check['change']:.3g} % between dt = "
                    f"{result['convergence']['dt']:g} and {result['convergence']['check_dt']:g} s)")
            result["status"][name] = note if result["status"][name] == "ok" else f"{result['status'][name]}; {note}"


def grid_arms(scenario: Scenario, plant: Plant, grid: dict, control_dt: float):
    """(points, the batched plant, the reference) of a robustness grid: ``points`` the P cells as
    ``{axis: value}`` (the Cartesian product of ``grid``'s axes, :data:`GRID_AXES`), the plant with one batch
    element per cell, the scenario reference tiled to P elements."""
    missing = [k for k in GRID_AXES if k not in grid]
    if missing:
        raise ValueError(f"scenario {scenario.name!r}: grid lacks {', '.join(missing)}; "
                         f"it needs {', '.join(GRID_AXES)}")
    axes = {k: [float(x) for x in grid[k]] for k in GRID_AXES}
    points = torch.cartesian_prod(*(torch.tensor(v, dtype=torch.float64) for v in axes.values()))  # (P, 3)
    batched = randomize_plant(plant, points.shape[0], values={k: points[:, i] for i, k in enumerate(axes)})
    ref = scenario_reference(scenario, plant.dof, control_dt, plant.robot.dtype, plant.robot.device,
                             batch=points.shape[0], robot=plant.robot)
    return [dict(zip(axes, p)) for p in points.tolist()], batched, ref


def cell_arm(plant: Plant, point: dict) -> Plant:
    """The one arm of grid cell ``point`` (``{axis: value}``): a batch of one, as the grid's batch element."""
    dtype = plant.robot.dtype
    return randomize_plant(plant, 1, values={a: torch.tensor([float(v)], dtype=dtype) for a, v in point.items()})


def robustness_grid(scenario: Scenario, plant: Plant, controllers: dict, grid: dict, *, timing: Timing | None = None,
                    optimal: dict | None = None, optimal_cache=None, progress=None, **rollout) -> dict:
    """The grid payload × friction scale × inertia scale, every point one batch element of one rollout.

    ``grid``: ``{axis: [values]}`` for each of :data:`GRID_AXES`. Returns the evaluate_scenario
    layout (no trajectories) plus ``"grid": {"points": [{axis: value}], "rmse": {name: [per
    point, mean over joints]}, "lost": {name: [per point: lost on some joint]}, "standstill": [per joint]}``;
    every controller at every point is one batch element of one rollout (:func:`run_side_by_side`). A controller
    that diverges at any grid point is listed under ``"diverged"`` (the reason names the point), has ``None``
    metrics and no ``grid["rmse"]`` entry, so ``grid["rmse"]`` holds only the controllers that finished (possibly
    none). ``timing`` (or its parts in ``rollout``) as in :func:`evaluate_scenario`.

    ``optimal`` (options of :func:`~fnn_torch.eval.optimal.optimal_input`, as in :func:`evaluate_scenario`) adds
    the optimal row over every cell at once (each cell is its own batch element of one optimisation; cached by
    ``optimal_cache`` like a scenario's) and ``grid["feasible"]``: per cell, whether the optimal row tracks it,
    its RMSE within :data:`FEASIBLE_FRACTION` of the standstill RMSE on every joint. A cell where even the
    optimal row does not track is beyond what the actuators allow, not a controller's failure.
    """
    timing = _timing(timing, rollout, "robustness_grid")
    point_dicts, batched, ref = grid_arms(scenario, plant, grid, timing.control_dt)
    P = len(point_dicts)
    points = torch.tensor([list(p.values()) for p in point_dicts], dtype=torch.float64)
    axes = list(point_dicts[0])
    standstill = standstill_rmse(ref)
    result = {"scenario": scenario.name, "robot": plant.robot.name, "controllers": {},
              "grid": {"points": point_dicts, "rmse": {}, "lost": {}, "standstill": standstill.tolist()}}
    diverged = {}
    tiled = lambda k: randomize_plant(plant, P * k, values={ax: points[:, i].repeat(k)  # noqa: E731
                                                            for i, ax in enumerate(axes)})
    runs = run_side_by_side(batched, controllers, [ref], tiled_plant=tiled, timing=timing, **rollout)
    _report(progress, "rollouts")
    trajs = {}

    def add(name, traj):
        values = trajectory_metrics(traj, batched)
        result["controllers"][name] = M.summarize(values)
        result["grid"]["rmse"][name] = values["rmse"].mean(-1).tolist()  # per grid point, mean over joints
        result["grid"]["lost"][name] = (~(values["rmse"] <= standstill)).any(-1).tolist()  # NaN counts as lost
        return values

    for name, run in runs.items():
        result["controllers"][name] = None
        if isinstance(run, tuple):
            exc = run[0]
            point = f"grid point {point_dicts[exc.batch]}" if exc.batch is not None else ""
            diverged[name] = divergence_reason(name, scenario.name, exc, point)
            continue
        trajs[name] = run[0]
        add(name, run[0])
    if optimal is not None:
        _grid_optimal(result, trajs, diverged, scenario, plant, points, optimal, timing, rollout, optimal_cache,
                      progress, standstill)
    if diverged:
        names = _metric_names(dataclasses.replace(scenario, step=False, coupling=False), batched, ref)
        for name in diverged:
            result["controllers"][name] = _undefined(names, plant.dof)
        result["diverged"] = diverged
    _add_status(result, ref)
    return result


def finished_controllers(result: dict) -> dict[str, dict]:
    """``result["controllers"]`` without the controllers that diverged (their metrics are None) and
    without the optimal row (a reference, not a controller)."""
    gone = result.get("diverged", {})
    return {n: v for n, v in result["controllers"].items() if n not in gone and not _is_optimal(result, n)}


def _is_optimal(result: dict, name: str) -> bool:
    """``name`` is the optimal row of ``result`` (a controller may be called "optimal" in a result without one)."""
    return name == OPTIMAL and OPTIMAL in result


def _ratio(value, reference) -> float | None:
    """value / reference, inf for a positive value over 0, None when either is undefined."""
    if value is None or reference is None or value != value or reference != reference:
        return None
    if reference == 0:
        return 1.0 if value == 0 else math.inf
    return value / reference


def format_table(result: dict, metrics=DEFAULT_TABLE_METRICS) -> str:
    """A Markdown table: one row per controller, one column per metric and joint; best marked *.

    A controller that diverged shows "diverged" in every cell, and a line after the table gives
    the reason; a metric that is undefined (None) or NaN shows "n/a" / "nan". With the optimal row,
    one more column per joint, ``rmse/opt``: the row's RMSE over the optimal row's (1 for itself, inf
    where the optimum is exactly 0); best is always among the controllers, never the optimal row.
    """
    ctrls = result["controllers"]
    diverged = result.get("diverged", {})
    names = list(ctrls)
    first = next(iter(ctrls.values()))
    dof = len(first["rmse"])
    values = {n: {(m, j): (None if n in diverged else ctrls[n][m][j]) for m in metrics if m in first
                  for j in range(dof)} for n in names}
    cols = [(m, j) for m in metrics if m in first for j in range(dof)]
    units = {m: M.METRIC_UNITS.get(m, "") for m in metrics}
    if OPTIMAL in result and OPTIMAL in ctrls:
        opt = None if OPTIMAL in diverged else ctrls[OPTIMAL]["rmse"]
        for n in names:
            for j in range(dof):
                own = None if n in diverged else ctrls[n]["rmse"][j]
                values[n][("rmse/opt", j)] = 1.0 if n == OPTIMAL and own is not None else (
                    _ratio(own, opt[j]) if opt is not None else None)
        cols += [("rmse/opt", j) for j in range(dof)]
        units["rmse/opt"] = "-"
    states = result.get("status")
    header = "| controller | " + " | ".join(f"{m} j{j} [{units[m]}]" for m, j in cols) + " |"
    rule = "|---|" + "---:|" * len(cols)
    if states:
        header, rule = header + " status |", rule + "---|"
    rows_ranked = [n for n in names if not _is_optimal(result, n)]  # controllers: the optimal row is never best
    ranked = [n for n in rows_ranked if n not in diverged]
    best = {}
    for col in cols:
        finite = [v for n in ranked if (v := values[n][col]) is not None and v == v]
        best[col] = min(finite) if finite else None
    rows = []
    for n in names:
        cells = []
        for col in cols:
            v = values[n][col]
            if n in diverged:
                cell = "diverged"
            elif v is None:
                cell = "n/a"
            else:
                cell = f"{v:.4g}" if v == v else "nan"
            mark = (n in ranked and v is not None and best[col] is not None and v == best[col]
                    and len(rows_ranked) > 1)
            cells.append(f"**{cell}**" if mark else cell)
        rows.append(f"| {n} | " + " | ".join(cells) + " |" + (f" {states[n]} |" if states else ""))
    notes = ["", *(f"- {reason}" for reason in diverged.values())] if diverged else []
    return "\n".join([f"scenario {result['scenario']} on {result['robot']}", header, rule, *rows, *notes])


def verdict(result: dict) -> str:
    """One sentence on who tracks best, honest about failures.

    Controllers that diverged or lost the reference are never called better; when every
    controller fails it says so, and when every one sits at the actuator limit it says the limit,
    not the controller, decides.
    """
    states = result.get("status", {})
    finished = finished_controllers(result)
    if not finished:
        return "Every controller diverged."
    tracking = {n: v for n, v in finished.items() if "lost" not in states.get(n, "ok")}
    saturated = [n for n in finished if "saturated" in states.get(n, "ok")]
    limit = (" The actuator limit decides here: every controller is at its limit most of the time."
             if len(saturated) == len(finished) else "")
    if not tracking:
        return ("Every controller lost the reference (RMSE above that of not moving): none is better here." + limit
                + _versus_optimal(result, finished))
    mean = mean_rmse(tracking)
    best = min(mean, key=mean.get)
    sentence = f"Lowest mean RMSE: **{best}** ({mean[best]:.3g} rad)."
    proposed, pid = role("proposed"), role("tuned PID")
    if proposed in mean and pid in mean and mean[proposed] > 0:
        ratio = mean[pid] / mean[proposed]
        sentence += (f" Tuned PID / proposed mean RMSE = {ratio:.2f}: the proposed controller is "
                     + ("better." if ratio > 1 else "worse here (the PID wins)."))
    elif proposed in finished and proposed not in tracking:
        sentence += " The proposed controller lost the reference."
    return sentence + limit + _versus_optimal(result, tracking)


def _versus_optimal(result: dict, candidates: dict) -> str:
    """" The best controller is X× the best achievable (optimal row)." when the row exists and finished."""
    if not (OPTIMAL in result and OPTIMAL in result["controllers"]) or OPTIMAL in result.get("diverged", {}):
        return ""
    mean = mean_rmse(candidates)
    if not mean:
        return ""
    best = min(mean, key=mean.get)
    opt = result["controllers"][OPTIMAL]["rmse"]
    ratio = _ratio(mean[best], sum(opt) / len(opt))
    if ratio == math.inf:
        return f" The best controller, {best}, has a mean RMSE above 0; the optimal row tracks exactly."
    return f" The best controller, {best}, is {ratio:.3g}× the best achievable (optimal row)."
