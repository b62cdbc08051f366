"""Bad input at the edge (issue 10): every case refused before any work, in one line naming the culprit.

Two tables:

* ``CONFIG_CASES``: Hydra overrides of ``train.py`` composed here, then ``validate`` and
  ``build_experiment`` (what ``train.py`` runs before it writes anything). Each must raise
  ``ConfigError`` with a one-line message that names the key and says what is allowed.
* ``CLI_CASES``: the user's command lines, as subprocesses. Each must exit 1 with a single
  ``error: ...`` line on stderr (no traceback, no Hydra echo), name the culprit, and leave the run
  dir without a file.

The library-level cases (URDF, actuator YAML, RobotModel API, checkpoints, divergence) are the
tables of ``test_bad_inputs_model.py`` and ``test_bad_inputs_library.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from fnn_torch.run.config import ConfigError, validate, validate_evaluate
from fnn_torch.run.experiment import build_experiment

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
TIMEOUT = 300  # s per subprocess

# (overrides, text the message must contain: the culprit, and for ranges what is allowed)
CONFIG_CASES = [
    (["timing.train.dt=0"], "timing.train.dt is 0.0; allowed: a finite number > 0"),
    (["timing.train.dt=-0.001"], "timing.train.dt"),
    (["timing.train.control_dt=0.003"], "timing.train.control_dt is 0.003; give a whole multiple of timing.train.dt"),
    (["timing.eval.dt=0.0015"], "timing.eval.dt = 0.0015"),
    (["timing.eval.control_dt=0.004"], "timing.eval.control_dt is 0.004; allowed: timing.train.control_dt = 0.002"),
    (["+trainer.dt=0.001"], "config key trainer.dt is now timing.train.dt"),  # the spelling of 0.1
    (["trainer.fngs.lr=inf"], "trainer.fngs.lr is inf"),
    (["trainer.fngs.lr=nan"], "trainer.fngs.lr is nan"),
    (["trainer.pid.lr=0"], "trainer.pid.lr"),
    (["trainer.ffnn.lr=-1"], "trainer.ffnn.lr"),
    (["trainer.clip=nan"], "trainer.clip is nan; allowed: a finite number >= 0"),
    (["trainer.effort_weight=-1"], "trainer.effort_weight"),
    (["task.horizon=0"], "task.horizon"),
    (["task.batch=0"], "task.batch is 0; allowed: an integer >= 1"),
    (["task.ffnn_samples=1"], "task.ffnn_samples"),
    (["trainer.ffnn.batch_size=0"], "trainer.ffnn.batch_size"),
    (["trainer.save_every=0"], "trainer.save_every is 0; allowed: an integer >= 1"),
    (["trainer.val_every=0"], "trainer.val_every"),
    (["trainer.histograms_every=0"], "trainer.histograms_every"),
    (["trainer.figures_every=0"], "trainer.figures_every"),
    (["trainer.truncate_every=0"], "trainer.truncate_every is 0; allowed: an integer >= 1 or null"),
    (["trainer.checkpoint_every=-2"], "trainer.checkpoint_every"),
    (["trainer.stop_after=0"], "trainer.stop_after"),
    (["trainer.fngs.epochs=-1"], "trainer.fngs.epochs is -1; allowed: an integer >= 0"),
    (["trainer.ffnn.iterations=-5"], "trainer.ffnn.iterations"),
    (["trainer.val_horizon=0"], "trainer.val_horizon"),
    (["trainer.eval_horizon=-1"], "trainer.eval_horizon"),
    (["trainer.memory_budget_gb=0"], "trainer.memory_budget_gb"),
    (["timing.train.integrator=rk5"], "timing.train.integrator is 'rk5'; allowed: one of euler, semi_implicit, rk4"),
    (["timing.eval.integrator=heun"], "timing.eval.integrator"),
    (["timing.eval.check=maybe"], "timing.eval.check"),
    (["trainer.compile=yes"], "trainer.compile is 'yes'; allowed: one of true, false, auto"),
    (["task.randomization.payload=[0.5,0.1]"], "task.randomization.payload is [0.5, 0.1]; allowed: [low, high]"),
    (["task.randomization.friction_scale=[-1.0,1.0]"], "task.randomization.friction_scale"),
    (["task.randomization.inertia_scale=[1.0]"], "task.randomization.inertia_scale"),
    (["task.reference.kind=zigzag"], "task.reference"),
    (["task.reference.sine_frequency=[-1.0,1.0]"], "task.reference"),
    (["controller.fngs.width=0"], "controller.fngs.width"),
    (["controller.fngs.error_scale=-0.1"], "controller.fngs.error_scale"),
    (["controller.fngs.centers=[1.0,0.0,-1.0]"], "controller.fngs.centers"),
    (["controller.fngs.membership=square"], "controller.fngs.membership is 'square'"),
    (["controller.fngs.gains.servo.kp=-1"], "controller.fngs.gains.servo.kp"),
    (["controller.ffnn.hidden=0"], "controller.ffnn.hidden"),
    (["controller.ffnn.activation=relu"], "controller.ffnn.activation"),
    (["controller=ctc", "controller.kp=-400"], "controller.kp"),
    (["baselines.ctc.kp=-400"], "baselines.ctc.kp"),
    (["baselines.pid.integral_limit=0"], "baselines.pid.integral_limit"),
    (["seed=-1"], "seed is -1; allowed: an integer in [0, 2^31)"),
    (["seed=1099511627776"], "seed"),
    (["dtype=float16"], "dtype is 'float16'; allowed: one of float32, float64"),
    (["device=tpu"], "device is 'tpu'"),
    (["num_threads=0"], "num_threads"),
    (["plant.mode=velocity"], "plant.mode is 'velocity'; allowed: one of servo, torque"),
    (["plant.friction=[viscous,nonsense]"], "plant.friction"),
    (["plant.payload=-1"], "plant.payload"),
    (["plant.servo.kp=0"], "plant.servo.kp"),
    (["plant.fd_method=lu"], "plant.fd_method"),
    (["plant.disturbance={kind:quake}"], "plant.disturbance"),
    (["scenario.horizon=0"], "scenario.horizon"),
    (["robot=urdf"], "robot.name is missing; give a built-in robot name or a URDF path"),
    (["robot.name=/nonexistent/arm.urdf"], "/nonexistent/arm.urdf"),
    (["robot.active=[nope]"], "robot.active names unknown joint(s) ['nope']"),
    (["+robot.locked.elbow_typo=0.1"], "robot.locked names unknown joint(s) ['elbow_typo']"),
    (["robot.active=[]"], "robot.active"),
    (["scenario=experiment_sine"],
     "scenario experiment_sine is defined for robot ['puma560', 'one_link'], not 'two_link'"),
    (["task.home=middle"], "task.home is 'middle'; allowed: one of zero, mid_range"),
    (["robot=puma560", "scenario=arm_sine", "~task.reference", "+task.reference={kind:sine,amplitude:2.0,omega:1.0}"],
     "task.reference (task.home: zero): the reference of joint joint3 reaches 1.683 rad, beyond its upper limit"),
]
if not __import__("torch").cuda.is_available():
    CONFIG_CASES.append((["device=cuda"], "device is 'cuda', but CUDA is not available here"))


def compose_train(overrides) -> dict:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


@pytest.mark.parametrize("overrides, expected", CONFIG_CASES, ids=[" ".join(o) for o, _ in CONFIG_CASES])
def test_bad_config_is_refused_in_one_line(overrides, expected):
    config = compose_train(overrides)
    with pytest.raises(ConfigError) as info:
        build_experiment(validate(config))
    message = str(info.value)
    assert "\n" not in message, message
    assert expected in message, message


def test_the_default_config_passes():
    """The refusals above are about the override: the same config without it builds."""
    exp = build_experiment(validate(compose_train([])))
    assert exp.dof == 2 and exp.control_dt == 0.002


@pytest.mark.parametrize("key, value, expected", [
    ("horizon", 0.0, "config key horizon is 0.0; allowed: a finite number > 0 or null"),
    ("dt", 0.0, "config key dt is 0.0"),
    ("dt", -1e-3, "config key dt"),
    ("integrator", "rk5", "config key integrator is 'rk5'"),
    ("compile", "yes", "config key compile is 'yes'"),
    ("num_threads", 0, "config key num_threads"),
    ("dtype", "float16", "config key dtype"),
    ("optimal", {"max_iterations": 0}, "config key optimal is {'max_iterations': 0}; allowed: null or"),
    ("optimal", {"tolerance": -1.0}, "config key optimal is {'tolerance': -1.0}"),
    ("optimal", {"iterations": 5}, "config key optimal is {'iterations': 5}"),
    ("optimal", True, "config key optimal is True"),
])
def test_bad_evaluate_config_is_refused(key, value, expected):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("evaluate"), resolve=True)
    validate_evaluate(cfg)
    with pytest.raises(ConfigError, match="^" + expected.replace("(", r"\(").replace(")", r"\)")):
        validate_evaluate({**cfg, key: value})


# -- the command line --------------------------------------------------------------------------------
def run(script: str, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, script, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=TIMEOUT)


CLI_CASES = [
    ("train.py", ["trainer=smoke", "trainer.save_every=0"], "trainer.save_every is 0"),
    ("train.py", ["trainer=smoke", "trainer.fngs.lr=inf"], "trainer.fngs.lr is inf"),
    ("train.py", ["trainer=smoke", "trainer.epocs=3"], "trainer.epocs"),  # Hydra's own composition error
    ("train.py", ["trainer=smoke", "seed=-1"], "seed is -1"),
    ("train.py", ["trainer=smoke", "robot=urdf"], "robot.name is missing"),
    ("train.py", ["trainer=smoke", "robot.active=[shoulder_typo]"], "shoulder_typo"),
    ("train.py", ["trainer=smoke", "plant=nosuchplant"], "nosuchplant"),
    ("train.py", ["trainer=smoke", "robot=one_link"], "scenario case1_sine is defined for robot two_link"),
    ("evaluate.py", ["run_dir=/nonexistent", "horizon=0"], "config key horizon is 0;"),
    ("evaluate.py", ["run_dir=/nonexistent", "dt=0"], "config key dt is 0;"),
    ("evaluate.py", ["run_dir=/nonexistent/run"], "/nonexistent/run"),
    ("evaluate.py", ["+bogus=1"], "config key bogus is unknown; keys: run_dir, checkpoint, runs,"),
    ("identify.py", ["data=/nonexistent/logs", "+bogus=1"],
     "config key bogus is unknown; keys: data, truth, num_threads, robot, plant, logs, timing, identify"),
]
if not __import__("torch").cuda.is_available():
    CLI_CASES.append(("train.py", ["trainer=smoke", "device=cuda"], "CUDA is not available"))


@pytest.mark.parametrize("script, args, expected", CLI_CASES, ids=[f"{s} {' '.join(a)}" for s, a, _ in CLI_CASES])
def test_cli_error_is_one_line_and_writes_nothing(tmp_path, script, args, expected):
    out = tmp_path / "run"
    proc = run(script, *args, f"hydra.run.dir={out}")
    assert proc.returncode == 1, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert expected in lines[0], lines[0]
    assert not out.exists(), f"a refused start left {out} behind: {sorted(map(str, out.rglob('*')))}"


def test_unwritable_run_dir_is_one_line(tmp_path):
    """A run dir below a regular file cannot be created: the disk's error in one line, not a traceback."""
    blocker = tmp_path / "file"
    blocker.write_text("not a directory\n")
    proc = run("train.py", "trainer=smoke", f"hydra.run.dir={blocker / 'run'}")
    assert proc.returncode == 1, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(blocker) in lines[0], proc.stderr


def test_a_real_bug_keeps_its_traceback(tmp_path):
    """Only user errors are shortened: an exception of another kind still prints its traceback."""
    script = tmp_path / "bug.py"
    script.write_text("from fnn_torch.run.cli import run_cli\n\n"
                      "def main():\n    raise KeyError('a bug')\n\nrun_cli(main)\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=TIMEOUT)
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "KeyError: 'a bug'" in proc.stderr, proc.stderr


# export.py writes into out= (its hydra.run.dir is the working directory): no run dir to leave behind
EXPORT_CASES = [
    ([], "give run_dir=<train run dir>"),
    (["run_dir=/nonexistent", "format=onnx"], "config key format is 'onnx'; allowed: one of numpy, numba"),
    (["run_dir=/nonexistent", "overwrite=maybe"], "config key overwrite is 'maybe'; allowed: true or false"),
    (["run_dir=/nonexistent", "controller=ctc"],
     "controller=ctc cannot be exported; choose one of fnn, ffnn_pid, pid, fgs_pid, ffnn"),
]


@pytest.mark.parametrize("args, expected", EXPORT_CASES, ids=[" ".join(a) or "no run_dir" for a, _ in EXPORT_CASES])
def test_export_cli_error_is_one_line(args, expected):
    proc = run("export.py", *args)
    assert proc.returncode == 1, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {expected}"), proc.stderr


def test_check_top_level_names_the_key_and_what_is_allowed():
    from fnn_torch.schema import check_top_level, one_of, positive

    rules = {"dt": positive(optional=True), "format": one_of(("numpy", "numba"))}
    check_top_level({"dt": None, "format": "numba", "section": {}, "hydra": {}}, rules, ("section",))
    for cfg, expected in [
        ({"dt": 0, "format": "numpy"}, "config key dt is 0; allowed: a finite number > 0 or null"),
        ({"dt": 1.0, "format": "onnx"}, "config key format is 'onnx'; allowed: one of numpy, numba"),
        ({"dt": 1.0}, "config key format is missing"),
        ({"dt": 1.0, "format": "numpy", "fromat": "x"}, "config key fromat is unknown; keys: dt, format, section"),
    ]:
        with pytest.raises(ConfigError) as info:
            check_top_level(cfg, rules, ("section",))
        assert str(info.value) == expected


@pytest.mark.parametrize("script", ["train.py", "evaluate.py", "identify.py", "export.py"])
def test_every_script_checks_its_config_through_checked_config(script):
    """One validation path (issue 21): each script's Hydra main reads its config only through
    fnn_torch.run.cli.checked_config and the script's check (fnn_torch.schema), before any work."""
    import ast

    tree = ast.parse((REPO / script).read_text())
    main = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main")
    calls = [n.func.id for n in ast.walk(main) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)]
    assert "checked_config" in calls, f"{script}: main() does not read its config through checked_config"
    assert not any(isinstance(n, ast.Attribute) and n.attr == "to_container" for n in ast.walk(main)), script
