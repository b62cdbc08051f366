"""The task: what a scenario is (SPEC §8), the pose it moves about, its reference and its true plant.

Read by the config (to check a scenario before any work starts), the training stages and the evaluator;
it imports the simulation only, never the evaluator.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch

from ..sim.plant import Plant
from ..sim.reference import Reference, make_reference, reference_parameters, time_grid

__all__ = ["Scenario", "HOMES", "home_pose", "check_limits", "scenario_reference", "scenario_plant",
           "scenario_applies", "section_reference", "about_home"]

HOMES = ("zero", "mid_range")


@dataclass(frozen=True)
class Scenario:
    """A paper scenario (SPEC §8): reference, horizon, payload and which metrics matter."""

    name: str
    robot: str | list | None = None  # robot(s) the scenario is defined for (None: any)
    reference: dict = field(default_factory=lambda: {"kind": "sine"})  # {"kind": ..., **params}; per-joint lists
    horizon: float = 10.0  # s
    payload: float = 0.0  # kg at the tool, added to the true plant
    step: bool = False  # report step metrics
    coupling: bool = False  # report the coupling index (one extra rollout per joint)
    home: str = "zero"  # the pose the reference moves about: zero or mid_range (of each joint's URDF limits)

    def __post_init__(self):
        if self.home not in HOMES:
            raise ValueError(f"scenario {self.name!r}: home is {self.home!r}; choose one of {', '.join(HOMES)}")
        if not (self.horizon > 0 and math.isfinite(self.horizon)):
            raise ValueError(f"scenario {self.name!r}: horizon must be > 0 s, got {self.horizon}")
        if "kind" not in self.reference:
            raise ValueError(f"scenario {self.name!r}: reference needs a 'kind'")


def home_pose(robot, home: str = "zero") -> torch.Tensor:
    """(n,) the pose a reference moves about: zero, or the middle of each joint's limits (0 where unlimited)."""
    zero = torch.zeros(robot.dof, dtype=robot.dtype, device=robot.device)
    if home == "zero":
        return zero
    lower, upper = robot.lower.to(zero), robot.upper.to(zero)
    bounded = torch.isfinite(lower) & torch.isfinite(upper)
    return torch.where(bounded, (lower + upper) / 2, zero)


def check_limits(reference: Reference, robot, what: str) -> None:
    """The reference stays inside each joint's URDF position and velocity limits, or a one-line ValueError."""
    q, qd = reference.q.reshape(-1, robot.dof), reference.qd.reshape(-1, robot.dof)
    checks = ((q.amin(0), robot.lower, lambda v, lim: v < lim - 1e-9, "below its lower limit", ""),
              (q.amax(0), robot.upper, lambda v, lim: v > lim + 1e-9, "beyond its upper limit", ""),
              (qd.abs().amax(0), robot.velocity_limit, lambda v, lim: v > lim * (1 + 1e-9),
               "beyond its velocity limit", "/s"))
    for values, limits, bad, words, per_s in checks:
        for j, (v, lim) in enumerate(zip(values.tolist(), limits.tolist())):
            unit = (" m" if robot.is_prismatic[j] else " rad") + per_s
            if bad(v, lim):
                raise ValueError(f"{what}: the reference of joint {robot.joint_names[j]} reaches {v:.4g}{unit}, "
                                 f"{words} {lim:.4g}{unit} (URDF); use a smaller amplitude or home: mid_range")


def section_reference(section: dict, t: torch.Tensor, dof: int, batch: int = 1, seed: int | None = None) -> Reference:
    """The reference of a ``{"kind": ..., **params}`` section on the grid ``t``; a random generator gets ``seed``."""
    params = dict(section)
    kind = params.pop("kind")
    if seed is not None and "seed" in reference_parameters(kind):
        params["seed"] = seed
    return make_reference(kind, t, batch=batch, dof=dof, **params)


def about_home(ref: Reference, robot, home: str) -> Reference:
    """``ref`` moved to the ``home`` pose of ``robot`` (:func:`home_pose`; "zero" leaves it as it is)."""
    if home == "zero":
        return ref
    return Reference(ref.t, ref.q + home_pose(robot, home).to(ref.q), ref.qd, ref.qdd)


def scenario_reference(scenario: Scenario, dof: int, control_dt: float, dtype=torch.float64, device="cpu",
                       batch: int = 1, robot=None) -> Reference:
    """The scenario's reference on its time grid; with ``robot``, about its home pose and checked against its limits."""
    t = time_grid(scenario.horizon, control_dt, dtype=dtype, device=device)
    ref = section_reference(scenario.reference, t, dof, batch=batch)
    if robot is None:
        return ref
    ref = about_home(ref, robot, scenario.home)
    check_limits(ref, robot, f"scenario {scenario.name}")
    return ref


def scenario_plant(scenario: Scenario, plant: Plant) -> Plant:
    """The true plant of ``scenario``: ``plant`` with the scenario's payload at the tool (itself without one)."""
    if not scenario.payload:
        return plant
    return dataclasses.replace(plant, robot=plant.robot.with_payload(scenario.payload))


def scenario_applies(scenario_robot, robot_name: str) -> bool:
    """The one rule of both entry scripts: a scenario names its robot(s), or null for any arm."""
    allowed = scenario_robot if isinstance(scenario_robot, list) else [scenario_robot]
    return scenario_robot is None or robot_name in allowed
