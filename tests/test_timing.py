"""The loop's timing is one typed object, from conf/timing/default.yaml to ``control_step`` (issue 21, item 3).

* :class:`~fnn_torch.sim.timing.Timing` refuses a bad step, period or integrator in one line, and has no
  default period;
* ``simulate`` takes it (or its parts, as before) and never invents a control period;
* the config's ``timing`` group builds it, and a config saved by 0.1 (its timing under ``trainer``) reads the
  same: validated, read from a run dir, resumed;
* no 2 ms literal is left in the library;
* bit for bit: the default config's controllers, rolled out with the training and the evaluation timing, and
  the evaluation table's numbers equal what 0.1 computed (``tests/data/timing_0_1_rollouts.pt``, written by
  the code before this change from ``tests/data/config_0_1.yaml``, the default config of 0.1).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import json
import math
import tokenize
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from fnn_torch.control.controllers import PID, ComputedTorque, ModelReferencedGS, TunablePID
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.fuzzy_pid import FuzzyGainPID
from fnn_torch.control.registry import build_ffnn, compared_controllers
from fnn_torch.eval.evaluation import evaluate_scenario, scenario_reference
from fnn_torch.model.robot import load_robot
from fnn_torch.run.config import MOVED_KEYS, ConfigError, upgrade_config, validate
from fnn_torch.run.experiment import build_experiment, build_scenario, eval_timing
from fnn_torch.run.rundir import RunDir, RunDirError, read_run_dir, run_experiment
from fnn_torch.sim.plant import Plant
from fnn_torch.sim.reference import Reference, sine, time_grid
from fnn_torch.sim.rollout import simulate
from fnn_torch.sim.timing import Timing

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data"
F64 = torch.float64


OLD_FUZZY_PID = ("baselines.fgs_pid.integral=positional", "baselines.fgs_pid.integral_limit=1.0")  # as 0.1 had it

def compose_train(*overrides) -> dict:
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("train", overrides=list(overrides)), resolve=True)
    cfg.pop("hydra", None)
    return cfg


def old_config() -> dict:
    """The default config of 0.1 as its train.py saved it in a run dir's .hydra/config.yaml."""
    return yaml.safe_load((DATA / "config_0_1.yaml").read_text())


# -- the object ---------------------------------------------------------------------------------------
def test_timing_has_no_default_period():
    params = inspect.signature(Timing).parameters
    assert params["dt"].default is inspect.Parameter.empty
    assert params["control_dt"].default is inspect.Parameter.empty
    with pytest.raises(TypeError):
        Timing(1e-3)  # noqa


def test_timing_fields_and_substeps():
    t = Timing(5e-4, 2e-3, "semi_implicit")
    assert (t.dt, t.control_dt, t.integrator, t.substeps) == (5e-4, 2e-3, "semi_implicit", 4)
    assert isinstance(Timing(1, 2).dt, float) and Timing(1, 2).substeps == 2
    assert t.replace(dt=1e-3) == Timing(1e-3, 2e-3, "semi_implicit")
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.dt = 1e-3


@pytest.mark.parametrize("args, message", [
    ((0.0, 2e-3), "integration step dt must be a positive number of seconds, got 0.0"),
    ((-1e-3, 2e-3), "integration step dt must be a positive number of seconds, got -0.001"),
    ((math.inf, 2e-3), "integration step dt must be a positive number of seconds, got inf"),
    ((True, 2e-3), "integration step dt must be a positive number of seconds, got True"),
    (("1ms", 2e-3), "integration step dt must be a positive number of seconds, got 1ms"),
    ((1e-3, math.nan), "control period control_dt must be a positive number of seconds, got nan"),
    ((1e-3, 2.5e-3), "control period 0.0025 s is not a whole multiple of the integration step 0.001 s"),
    ((3e-3, 2e-3), "control period 0.002 s is not a whole multiple of the integration step 0.003 s"),
    ((1e-3, 2e-3, "rk5"), 'unknown integrator "rk5"; choose one of euler, semi_implicit, rk4'),
    ((1e-3, 2e-3, None), 'unknown integrator "None"; choose one of euler, semi_implicit, rk4'),
])
def test_timing_refuses_in_one_line(args, message):
    with pytest.raises(ValueError) as info:
        Timing(*args)
    assert str(info.value) == message and "\n" not in message


def test_replace_validates_again():
    with pytest.raises(ValueError, match="is not a whole multiple"):
        Timing(1e-3, 2e-3).replace(dt=1.5e-3)


# -- the controllers have no default period -----------------------------------------------------------
@pytest.mark.parametrize("cls, args", [
    (PID, (1.0,)), (TunablePID, (1.0,)), (FNGS, (1,)), (FuzzyGainPID, ()),
    (ComputedTorque, ("robot", 1.0)), (ModelReferencedGS, ("robot", 1.0)),
])
def test_controllers_need_the_period(cls, args):
    assert inspect.signature(cls).parameters["dt"].default is inspect.Parameter.empty
    kwargs = {"dof": 1} if cls in (FuzzyGainPID,) else {}
    robot = load_robot("one_link")
    with pytest.raises(TypeError, match="dt"):
        cls(*(robot if a == "robot" else a for a in args), **kwargs)


# -- simulate -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plant():
    return Plant(robot=load_robot("two_link"))


def test_simulate_timing_equals_its_parts(plant):
    ref = sine(time_grid(0.05, 2e-3), batch=2, dof=2)
    pid = PID([40.0, 30.0], [5.0, 5.0], [4.0, 3.0], dt=2e-3)
    with torch.no_grad():
        a = simulate(plant, pid, ref, timing=Timing(5e-4, 2e-3, "semi_implicit"))
        b = simulate(plant, pid, ref, dt=5e-4, control_dt=2e-3, integrator="semi_implicit")
        c = simulate(plant, pid, ref, dt=5e-4, integrator="semi_implicit")  # the period from the reference grid
    assert torch.equal(a.q, b.q) and torch.equal(a.q, c.q) and torch.equal(a.u, b.u)


def test_simulate_refuses_two_timings_and_a_missing_period(plant):
    ref = sine(time_grid(0.05, 2e-3), batch=1, dof=2)
    pid = PID(1.0, dof=2, dt=2e-3)
    with pytest.raises(ValueError, match=r"^simulate got timing= and dt=, integrator=; give the Timing alone"):
        simulate(plant, pid, ref, timing=Timing(1e-3, 2e-3), dt=1e-3, integrator="rk4")
    with pytest.raises(ValueError, match="^timing must be a fnn_torch.sim.timing.Timing, got dict"):
        simulate(plant, pid, ref, timing={"dt": 1e-3})
    one = Reference(ref.t[:1], ref.q[:1], ref.qd[:1], ref.qdd[:1])  # one sample: no grid

    class NoPeriod:  # a controller that keeps no period
        dof = 2

        def init_state(self, batch_shape=(), dtype=F64, device="cpu"):
            return {}

        def __call__(self, state, ref, meas):
            return torch.zeros_like(meas[0]), state, {}

    with pytest.raises(ValueError, match="^simulate has no control period: give control_dt= or timing="):
        simulate(plant, NoPeriod(), one)
    assert simulate(plant, pid, one).q.shape == (1, 1, 2)  # a controller's own period serves a one-sample reference
    with pytest.raises(ValueError, match="^evaluate_scenario needs the control period"):
        evaluate_scenario(build_scenario(compose_train()["scenario"]), plant, {"pid": pid}, dt=1e-3)


# -- the config ---------------------------------------------------------------------------------------
def test_the_config_builds_the_timing():
    config = validate(compose_train())
    exp = build_experiment(config)
    assert exp.timing == Timing(0.002, 0.002, "rk4") and exp.control_dt == 0.002
    assert eval_timing(config) == Timing(0.001, 0.002, "rk4") and config["timing"]["eval"]["check"] is True
    assert eval_timing(config, dt=5e-4, integrator="euler") == Timing(5e-4, 0.002, "euler")
    with pytest.raises(ConfigError, match=r"^config key dt: control period 0.002 s is not a whole multiple"):
        eval_timing(config, dt=1.5e-3)
    assert not set(MOVED_KEYS) & {f"trainer.{k}" for k in config["trainer"]}  # the trainer keys are gone
    pid, _ = exp.build_controller("pid", config["baselines"]["pid"])
    assert pid.dt == exp.timing.control_dt
    longer = build_experiment(validate(compose_train("timing.train.control_dt=0.004", "timing.train.dt=0.001")))
    assert longer.build_controller("ctc", longer.config["baselines"]["ctc"])[0].dt == 0.004
    assert longer.config["timing"]["eval"]["control_dt"] == 0.004  # the evaluation's period follows the training one


def test_a_config_of_0_1_reads_as_today():
    old = old_config()
    assert {f"trainer.{k}" for k in old["trainer"]} >= set(MOVED_KEYS)
    assert upgrade_config(old)["timing"] == compose_train()["timing"]
    # every key, the defaults of both releases being equal but the fuzzy PID's, whose integral form and clamp
    # changed since (an old run is read with the paper's positional form it had)
    assert validate(old) == validate(compose_train(*OLD_FUZZY_PID))
    assert validate(old)["baselines"]["fgs_pid"]["integral"] == "positional"
    assert upgrade_config(validate(old)) == validate(old)  # today's config passes unchanged
    older = {**old, "trainer": {k: v for k, v in old["trainer"].items() if k != "eval_check"}}
    assert validate(older)["timing"]["eval"]["check"] is False  # saved before the check existed: it had none


def test_both_spellings_are_refused_in_one_line():
    with pytest.raises(ConfigError) as info:
        validate(compose_train("+trainer.eval_dt=0.0005"))
    assert str(info.value) == ("config key trainer.eval_dt is now timing.eval.dt (conf/timing/default.yaml); "
                               "give timing.eval.dt instead")


def test_a_run_dir_of_0_1_evaluates_and_resumes(tmp_path):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(old_config(), sort_keys=False))
    _, train_cfg = read_run_dir(run)
    assert "timing" in train_cfg and "dt" not in train_cfg["trainer"]
    exp = run_experiment(validate(train_cfg, sections=["robot", "plant", "controller", "baselines", "trainer",
                                                       "timing"]), "float64", "cpu")
    assert exp.timing == Timing(0.002, 0.002, "rk4") and eval_timing(train_cfg) == Timing(0.001, 0.002, "rk4")
    fingerprint = exp.nominal.fingerprint()
    with RunDir(run, old_config(), fingerprint) as old_run:  # last.pt written by 0.1: its config as it was
        old_run.lock()
        old_run.save_progress({"stage": "eval", "epoch": 0})
    with RunDir(run, validate(compose_train()), fingerprint) as resumed:  # today's fuzzy PID is not the run's
        with pytest.raises(RunDirError, match=r"baselines\.fgs_pid\.integral: 'positional' -> 'incremental'; "
                                              r"baselines\.fgs_pid\.integral_limit: 1\.0 -> 0\.03 \(no key may"):
            resumed.open(resume=True, overwrite=False)
    with RunDir(run, validate(compose_train(*OLD_FUZZY_PID)), fingerprint) as resumed:  # resume=true, its own
        assert resumed.open(resume=True, overwrite=False) == {"stage": "eval", "epoch": 0}


# -- no 2 ms in the library ---------------------------------------------------------------------------
def test_no_two_millisecond_literal_in_the_library():
    """The paper's control period comes from the config: no number 0.002 in fnn_torch/ (comments and docstrings,
    which are not numbers, may name it)."""
    found = []
    for path in sorted((REPO / "fnn_torch").rglob("*.py")):
        for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
            if tok.type == tokenize.NUMBER:
                value = ast.literal_eval(tok.string)
                if isinstance(value, float) and math.isclose(value, 2e-3, rel_tol=1e-12):
                    found.append(f"{path.relative_to(REPO)}:{tok.start[0]}: {tok.string}")
    assert not found, found


# -- bit for bit ----------------------------------------------------------------------------------------
def test_rollouts_and_the_table_equal_those_of_0_1():
    """Every controller of the default comparison (the FF-NN at its seed-0 initial weights), 0.1 s of case 1 with
    the training and with the evaluation timing, and the evaluation table with its convergence check (the fuzzy
    PID in the positional form 0.1 had)."""
    config = validate(compose_train(*OLD_FUZZY_PID))
    exp = build_experiment(config)
    ffnn = build_ffnn(config["controller"]["ffnn"], exp.dof, seed=0)
    main, _ = exp.build_controller("fnn", config["controller"], ffnn)
    pid, _ = exp.build_controller("pid", config["baselines"]["pid"])
    fgs_pid, _ = exp.build_controller("fgs_pid", config["baselines"]["fgs_pid"])
    controllers = compared_controllers(config, exp.nominal, exp.plant, exp.timing, main, ffnn, pid, fgs_pid)
    scenario = dataclasses.replace(build_scenario(config["scenario"]), horizon=0.1)
    ref = scenario_reference(scenario, exp.dof, exp.control_dt, exp.dtype, exp.device, robot=exp.nominal)
    before = torch.load(DATA / "timing_0_1_rollouts.pt")
    assert set(controllers) == set(before["rollouts"])
    with torch.no_grad():
        for name, ctrl in controllers.items():
            train = simulate(exp.plant, ctrl, ref, timing=exp.timing)
            evaluation = simulate(exp.plant, ctrl, ref, timing=eval_timing(config))
            old = before["rollouts"][name]
            for key, now in (("train_q", train.q), ("train_u", train.u), ("eval_q", evaluation.q),
                             ("eval_u", evaluation.u)):
                assert torch.equal(now, old[key]), f"{name} {key}: {(now - old[key]).abs().max():.3g}"
    result = evaluate_scenario(scenario, exp.plant, controllers, timing=eval_timing(config),
                               convergence=config["timing"]["eval"]["check"])
    result.pop("trajectories")
    assert json.dumps(result, sort_keys=True) == json.dumps(before["evaluation"], sort_keys=True)  # NaN == NaN here
