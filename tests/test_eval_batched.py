"""The evaluation's speed-ups change no number: every controller side by side in one rollout (ControllerBank),
the coupling rollouts and the robustness grid's arms as batch elements of it, and the optimal row computed once
per fingerprint and read back from disk.

The reference for each is the plain path, one rollout per controller per reference (``side_by_side`` forced
off), which is what evaluate.py ran before; agreement is to 1e-10 relative (a batched matrix product may sum
in another order than a batch of one).
"""

from __future__ import annotations

import math

import pytest
import torch

from fnn_torch import load_robot, make_plant, simulate
from fnn_torch.control.bank import ControllerBank
from fnn_torch.control.controllers import PID, ComputedTorque, Controller, ModelReferencedGS
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.proposed import FNNController
from fnn_torch.eval import evaluation as E
from fnn_torch.eval.cache import OptimalCache, optimal_key
from fnn_torch.eval.task import Scenario, scenario_reference
from fnn_torch.sim.timing import Timing

F64 = torch.float64
TIMING = Timing(1e-3, 2e-3, "rk4")
GRID = {"payload": [0.0, 1.0], "friction_scale": [0.5, 2.0], "inertia_scale": [1.0]}


@pytest.fixture(scope="module")
def arm():
    robot = load_robot("two_link")
    kp = torch.full((2,), 400.0, dtype=F64)
    controllers = {
        "pid": PID(kp, 50.0, kp / 20, dt=2e-3),
        "ctc": ComputedTorque(robot, kp=kp, dt=2e-3),
        "mrgs": ModelReferencedGS(robot, kp=100.0, ki=25.0, kv=20.0, dt=2e-3),
        "fngs": FNNController(None, FNGS(2, kp=100.0, ki=25.0, kv=20.0, dt=2e-3), nominal=robot, nominal_bias=True),
    }
    return make_plant(robot), controllers


def _solo(monkeypatch):
    monkeypatch.setattr(E, "side_by_side", lambda plant, rollout: False)


def _close(a, b, path=""):
    """Every number of two results agrees to 1e-10 relative (None and strings exactly)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float) and math.isnan(b):
        assert math.isnan(a), (path, a, b)
    elif isinstance(a, float) and isinstance(b, float) and math.isfinite(b):
        assert abs(a - b) <= 1e-10 * max(abs(b), 1e-300), (path, a, b)
    else:
        assert a == b, (path, a, b)


def test_a_bank_gives_each_controller_its_own_rollout(arm):
    plant, controllers = arm
    scenario = Scenario("s", reference={"kind": "sine", "amplitude": 0.1, "omega": 3.0}, horizon=0.1)
    ref = scenario_reference(scenario, 2, 2e-3, F64)
    bank = ControllerBank(list(controllers.values()), [1] * len(controllers))
    wide = type(ref)(ref.t, *(x.repeat(1, len(controllers), 1) for x in (ref.q, ref.qd, ref.qdd)))
    with torch.no_grad():
        together = bank.split(simulate(plant, bank, wide, timing=TIMING))
        for (name, ctrl), traj in zip(controllers.items(), together):
            alone = simulate(plant, ctrl, ref, timing=TIMING)
            torch.testing.assert_close(traj.q, alone.q, rtol=1e-12, atol=1e-14, msg=name)
            torch.testing.assert_close(traj.u, alone.u, rtol=1e-12, atol=1e-12, msg=name)
            assert traj.info.keys() == alone.info.keys(), name
            for k in alone.info:
                torch.testing.assert_close(traj.info[k], alone.info[k], rtol=1e-12, atol=1e-12)


def test_a_bank_refuses_controllers_that_do_not_share_the_loop(arm):
    plant, controllers = arm
    with pytest.raises(ValueError, match="share dof and dt"):
        ControllerBank([controllers["pid"], PID(1.0, 0.0, 0.0, dof=2, dt=1e-3)], [1, 1])
    with pytest.raises(ValueError, match="positive integers"):
        ControllerBank([controllers["pid"]], [0])


@pytest.mark.parametrize("coupling", [False, True])
def test_side_by_side_scenarios_equal_one_rollout_per_controller(arm, monkeypatch, coupling):
    plant, controllers = arm
    scenario = Scenario("c2", reference={"kind": "sine", "amplitude": 0.05, "omega": 2.0, "phase": [0.0, 1.57]},
                        horizon=0.1, coupling=coupling)
    batched = E.evaluate_scenario(scenario, plant, controllers, timing=TIMING, convergence=True)
    _solo(monkeypatch)
    alone = E.evaluate_scenario(scenario, plant, controllers, timing=TIMING, convergence=True)
    for r in (batched, alone):
        r.pop("trajectories")
    _close(batched, alone)
    assert ("coupling_index" in batched["controllers"]["pid"]) == coupling


class Blows(Controller):
    """Zero torque, then NaN from control step ``at`` on (a controller that breaks mid-run)."""

    dof, dt = 2, 2e-3

    def __init__(self, at: int):
        self.at = at

    def init_state(self, batch_shape=(), dtype=F64, device="cpu"):
        return {"k": torch.zeros(*batch_shape, 1, dtype=dtype, device=device)}

    def __call__(self, state, ref, meas):
        k = state["k"] + 1
        return torch.where(k > self.at, math.nan, 0.0).expand_as(meas[0]), {"k": k}, {}


def test_a_diverging_controller_is_named_and_the_others_match(arm, monkeypatch):
    plant, controllers = arm
    wild = dict(controllers, wild=Blows(at=30))
    scenario = Scenario("s", reference={"kind": "sine", "amplitude": 0.05, "omega": 2.0}, horizon=0.1, coupling=True)
    batched = E.evaluate_scenario(scenario, plant, wild, timing=TIMING)
    _solo(monkeypatch)
    alone = E.evaluate_scenario(scenario, plant, wild, timing=TIMING)
    assert list(batched["diverged"]) == ["wild"]
    assert batched["diverged"] == alone["diverged"]  # the same reason, step and batch element as alone
    for r in (batched, alone):
        r.pop("trajectories")
    _close(batched, alone)


def test_the_robustness_grid_is_one_rollout_and_equals_the_plain_grid(arm, monkeypatch):
    plant, controllers = arm
    scenario = Scenario("grid", reference={"kind": "sine", "amplitude": 0.05, "omega": 1.0}, horizon=0.1)
    batched = E.robustness_grid(scenario, plant, controllers, GRID, timing=TIMING)
    _solo(monkeypatch)
    alone = E.robustness_grid(scenario, plant, controllers, GRID, timing=TIMING)
    _close(batched, alone)
    assert len(batched["grid"]["points"]) == 4 and set(batched["grid"]["rmse"]) == set(controllers)


def test_a_noisy_plant_runs_each_controller_alone(arm):
    """Noise is drawn per batch element: side by side, each controller would see another sequence than alone."""
    plant, _ = arm
    noisy = make_plant(plant.robot, sensor_noise=1e-4)
    assert E.side_by_side(plant, {}) and not E.side_by_side(noisy, {})
    assert not E.side_by_side(plant, {"q0": torch.zeros(1, 2, dtype=F64)})


# -- the optimal row: one per fingerprint -------------------------------------------------------------
def _key(plant, scenario, timing=TIMING, options=None):
    ref = scenario_reference(scenario, 2, timing.control_dt, F64)
    return optimal_key(plant, ref, timing, options or {"max_iterations": 2}, {})


def test_the_optimal_key_changes_with_what_the_row_depends_on(arm):
    plant, _ = arm
    scenario = Scenario("s", reference={"kind": "sine", "amplitude": 0.05, "omega": 1.0}, horizon=0.2)
    base = _key(plant, scenario)
    assert base == _key(make_plant(load_robot("two_link")), scenario)  # the same arm built again: the same key
    heavier = make_plant(plant.robot.with_payload(0.5))
    others = [_key(heavier, scenario), _key(plant, Scenario("s", reference={"kind": "sine", "amplitude": 0.06,
                                                                            "omega": 1.0}, horizon=0.2)),
              _key(plant, scenario, Timing(5e-4, 2e-3, "rk4")), _key(plant, scenario, options={"max_iterations": 3}),
              _key(make_plant(plant.robot, friction_scale=1.5), scenario)]
    assert len({base, *others}) == 1 + len(others)


def test_the_optimal_row_is_computed_once_and_read_back_from_disk(arm, monkeypatch, tmp_path):
    plant, controllers = arm
    scenario = Scenario("s", reference={"kind": "sine", "amplitude": 0.05, "omega": 2.0}, horizon=0.2)
    calls = []
    real = E.optimal_input
    monkeypatch.setattr(E, "optimal_input", lambda *a, **k: calls.append(1) or real(*a, **k))
    options = {"max_iterations": 3}
    first = E.evaluate_scenario(scenario, plant, controllers, timing=TIMING, optimal=options,
                                optimal_cache=OptimalCache(tmp_path))
    again = E.evaluate_scenario(scenario, plant, controllers, timing=TIMING, optimal=options,
                                optimal_cache=OptimalCache(tmp_path))  # a new process would start like this
    assert len(calls) == 1 and len(list(tmp_path.glob("*.pt"))) == 1
    _close(first["controllers"]["optimal"], again["controllers"]["optimal"])
    assert first["optimal"] == again["optimal"]
    torch.testing.assert_close(first["trajectories"]["optimal"].u, again["trajectories"]["optimal"].u, rtol=0, atol=0)


def test_a_damaged_cache_file_is_recomputed_not_trusted(arm, monkeypatch, tmp_path):
    plant, controllers = arm
    scenario = Scenario("s", reference={"kind": "sine", "amplitude": 0.05, "omega": 2.0}, horizon=0.2)
    options = {"max_iterations": 2}
    E.evaluate_scenario(scenario, plant, controllers, timing=TIMING, optimal=options,
                        optimal_cache=OptimalCache(tmp_path))
    (entry,) = tmp_path.glob("*.pt")
    entry.write_bytes(entry.read_bytes()[:100])  # a kill during a copy, a full disk
    calls = []
    real = E.optimal_input
    monkeypatch.setattr(E, "optimal_input", lambda *a, **k: calls.append(1) or real(*a, **k))
    result = E.evaluate_scenario(scenario, plant, controllers, timing=TIMING, optimal=options,
                                 optimal_cache=OptimalCache(tmp_path))
    assert calls == [1] and result["optimal"]["iterations"] is not None
    torch.load(entry, weights_only=True)  # replaced by a whole entry again


# -- the robustness grid's optimal row: one optimisation per cell ----------------------------------------
def test_the_grid_optimal_row_is_each_cells_own_and_tells_the_cells_the_actuators_cannot_track():
    """Table 2 servo, a slow 0.05 rad sine for 0.3 s; payload 0 or 30 kg (gravity alone then needs more than
    the 12 V amplifier gives). Each cell's optimal row is the optimal_input of that arm alone, warm-started
    from the best controller on that cell (bitwise); the light cells sit at the optimal row's floor and are
    feasible, the heavy ones are not; 'lost' is the RMSE above standstill, per cell."""
    from fnn_torch.eval.optimal import optimal_input
    from fnn_torch.model.actuators import ServoLoop
    from fnn_torch.sim.plant import randomize_plant

    robot = load_robot("two_link")
    plant = make_plant(robot, mode="servo", friction=("viscous", "stribeck"), friction_eps=0.02,
                       stribeck_velocity=0.05, servo=ServoLoop(kp=10.0, ka=1.2, kv=2.5, voltage_limit=12.0))
    controllers = {"pid": PID(2.0, 10.0, 0.1, dof=2, dt=2e-3, feedforward="position"),
                   "p": PID(1.0, dof=2, dt=2e-3, feedforward="position")}
    scenario = Scenario("grid", reference={"kind": "sine", "amplitude": 0.05, "omega": 1.0}, horizon=0.3)
    grid = {"payload": [0.0, 30.0], "friction_scale": [1.0], "inertia_scale": [0.8]}
    options = {"max_iterations": 15}
    result = E.robustness_grid(scenario, plant, controllers, grid, timing=TIMING, optimal=options)
    g = result["grid"]
    assert g["feasible"] == [True, False]
    assert all(r < 1e-8 for r, f in zip(g["rmse"]["optimal"], g["feasible"]) if f)  # the floor: nothing saturates
    assert g["rmse"]["optimal"][1] > 0.1 * g["standstill"][0]
    assert len(result["optimal"]["iterations"]) == 2
    ref = scenario_reference(scenario, 2, TIMING.control_dt, F64, robot=plant.robot)
    standstill = E.standstill_rmse(ref)
    for k, point in enumerate(g["points"]):
        arm = randomize_plant(plant, 1, values={a: torch.tensor([v], dtype=F64) for a, v in point.items()})
        runs = {n: E.run_controllers(arm, {n: c}, ref, timing=TIMING)[n] for n, c in controllers.items()}
        best = min(runs, key=lambda n: float(runs[n].error.pow(2).mean((0, 1)).sqrt().mean()))
        alone = optimal_input(arm, ref, dt=TIMING.dt, control_dt=TIMING.control_dt, integrator=TIMING.integrator,
                              warm_start=runs[best].u, **options)
        per_joint = alone.trajectory.error.pow(2).mean((0, 1)).sqrt()
        assert g["rmse"]["optimal"][k] == pytest.approx(float(per_joint.mean()), rel=1e-9, abs=1e-15)
        for name in controllers:
            rmse = runs[name].error.pow(2).mean((0, 1)).sqrt()
            assert g["lost"][name][k] == bool((rmse > standstill).any())
