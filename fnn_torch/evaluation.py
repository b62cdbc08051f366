"""Closed-loop evaluation: run several controllers on one scenario and plant, compute metrics.

One code path for the end-of-training table (``train.py``) and the evaluator (``evaluate.py``).
Results are plain data: ``{"scenario", "robot", "controllers": {name: {metric: [per joint]}}}``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch

from . import metrics as M
from .plant import Plant
from .reference import Reference, make_reference, time_grid
from .rollout import Trajectory, simulate

__all__ = ["Scenario", "scenario_reference", "run_controllers", "trajectory_metrics", "evaluate_scenario", "format_table",
           "DEFAULT_TABLE_METRICS"]

DEFAULT_TABLE_METRICS = ("rmse", "max_abs_error", "iae", "effort")


@dataclass(frozen=True)
class Scenario:
    """A paper scenario (SPEC §8): reference, horizon, payload and which metrics matter."""

    name: str
    robot: str | list | None = None  # robot(s) the scenario is defined for (None: any)
    reference: dict = field(default_factory=lambda: {"kind": "sine"})  # {"kind": ..., **params}, per-joint lists allowed
    horizon: float = 10.0  # s
    payload: float = 0.0  # kg at the tool, added to the true plant
    step: bool = False  # report step metrics
    coupling: bool = False  # report the coupling index (one extra rollout per joint)

    def __post_init__(self):
        if not (self.horizon > 0 and math.isfinite(self.horizon)):
            raise ValueError(f"scenario {self.name!r}: horizon must be > 0 s, got {self.horizon}")
        if "kind" not in self.reference:
            raise ValueError(f"scenario {self.name!r}: reference needs a 'kind'")


def scenario_reference(scenario: Scenario, dof: int, control_dt: float, dtype=torch.float64, device="cpu", batch: int = 1) -> Reference:
    params = dict(scenario.reference)
    kind = params.pop("kind")
    t = time_grid(scenario.horizon, control_dt, dtype=dtype, device=device)
    return make_reference(kind, t, batch=batch, dof=dof, **params)


def run_controllers(plant: Plant, controllers: dict, reference: Reference, **rollout) -> dict[str, Trajectory]:
    with torch.no_grad():
        return {name: simulate(plant, ctrl, reference, **rollout) for name, ctrl in controllers.items()}


def _actuator_limit(plant: Plant) -> torch.Tensor:
    lim = plant.torque_limit
    if plant.mode == "servo":
        lim = torch.minimum(lim, plant.robot.actuators.motor_constant * plant.servo.voltage_limit)
    return lim


def trajectory_metrics(traj: Trajectory, plant: Plant, step: bool = False) -> dict[str, torch.Tensor]:
    out = M.tracking_metrics(traj.t, traj.error)
    out.update(M.effort_metrics(traj.t, traj.u, traj.tau, _actuator_limit(plant)))
    if step:
        out.update(M.step_metrics(traj.t, traj.q, traj.q_ref))
    return out


def _held(reference: Reference, joint: int) -> Reference:
    """The reference with every joint but ``joint`` held at its initial position."""
    q, qd, qdd = reference.q.clone(), reference.qd.clone(), reference.qdd.clone()
    others = [j for j in range(q.shape[-1]) if j != joint]
    q[..., others] = reference.q[:1, :, others]
    qd[..., others] = 0
    qdd[..., others] = 0
    return Reference(reference.t, q, qd, qdd)


def evaluate_scenario(scenario: Scenario, plant: Plant, controllers: dict, **rollout) -> dict:
    """Metrics of every controller on ``scenario`` (plant payload applied here)."""
    if scenario.payload:
        plant = dataclasses.replace(plant, robot=plant.robot.with_payload(scenario.payload))
    r = plant.robot
    control_dt = rollout.pop("control_dt", 2e-3)
    ref = scenario_reference(scenario, r.dof, control_dt, r.dtype, r.device)
    trajs = run_controllers(plant, controllers, ref, **rollout)
    result = {"scenario": scenario.name, "robot": r.name, "controllers": {}}
    for name, traj in trajs.items():
        values = trajectory_metrics(traj, plant, scenario.step)
        if scenario.coupling and r.dof > 1:
            ci = []
            for j in range(r.dof):
                alone = run_controllers(plant, {name: controllers[name]}, _held(ref, j), **rollout)[name]
                others = [i for i in range(r.dof) if i != j]
                amp = (ref.q[..., others].amax(0) - ref.q[..., others].amin(0)).amax(-1) / 2  # (B,)
                ci.append(M.coupling_index(traj.error[..., j], alone.error[..., j], amp))
            values["coupling_index"] = torch.stack(ci, -1)
        result["controllers"][name] = M.summarize(values)
    result["trajectories"] = trajs
    return result


def format_table(result: dict, metrics=DEFAULT_TABLE_METRICS) -> str:
    """A Markdown table: one row per controller, one column per metric and joint; best marked *."""
    ctrls = result["controllers"]
    names = list(ctrls)
    dof = len(next(iter(ctrls.values()))["rmse"])
    cols = [(m, j) for m in metrics if m in next(iter(ctrls.values())) for j in range(dof)]
    header = "| controller | " + " | ".join(f"{m} j{j} [{M.METRIC_UNITS.get(m, '')}]" for m, j in cols) + " |"
    rule = "|---|" + "---:|" * len(cols)
    best = {}
    for m, j in cols:
        vals = [ctrls[n][m][j] for n in names]
        finite = [v for v in vals if v == v]
        best[(m, j)] = min(finite) if finite else None
    rows = []
    for n in names:
        cells = []
        for m, j in cols:
            v = ctrls[n][m][j]
            cell = f"{v:.4g}" if v == v else "nan"
            cells.append(f"**{cell}**" if best[(m, j)] is not None and v == best[(m, j)] and len(names) > 1 else cell)
        rows.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join([f"scenario {result['scenario']} on {result['robot']}", header, rule, *rows])
