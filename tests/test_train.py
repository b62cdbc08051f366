"""End-to-end tests of ``python train.py`` and its contracts (SPEC §1, §6, §7).

* every config file composes with Hydra and passes ``fnn_torch.run.config.validate``; every field of
  every YAML file carries a one-line comment;
* a smoke training run (one, shared by several tests) exits 0, prints the evaluation table and
  writes ``.hydra/``, ``eval.md``, ``checkpoints/{ffnn,fngs,pid,last}.pt`` (plain data, loadable
  with ``weights_only=True``, with the §7 keys) and TensorBoard scalars, histograms and images;
  a second one, on one fixed closed-loop problem, shows ``fngs/loss`` decreasing;
* an interrupted run resumed from ``last.pt`` ends with exactly the weights of an uninterrupted one,
  and its TensorBoard curve has no gap and no duplicate step;
* bad configs and bad checkpoints fail with a message naming the key / the file / the mismatch;
  checkpoints are written atomically and refuse pickled code;
* a 2-job joblib multirun writes one complete run dir per job.

Runs train.py as a subprocess (the user's command line, with ``sys.executable``, cwd = repo root);
about 2 minutes on 2 cores, most of it six smoke trainings (two of them in one joblib sweep).
"""

from __future__ import annotations

import copy
import os
import re
import shutil
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

import fnn_torch
from fnn_torch.run.checkpoint import FORMAT_VERSION, CheckpointError, load_checkpoint, save_checkpoint
from fnn_torch.run.config import ConfigError, validate, validate_evaluate
from fnn_torch.run.serialization import controller_from_dict

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
GROUPS = ("robot", "plant", "controller", "task", "trainer", "scenario", "experiment")
URDF = Path(fnn_torch.__file__).parent / "robots" / "two_link.urdf"  # any URDF path for robot=urdf

# The shared smoke run: what CI users type (random references and randomized plants every epoch).
SMOKE = ("trainer=smoke", "seed=0")
# A run for the learning check. With trainer=smoke the per-epoch loss follows that epoch's random
# references and plants more than training (seeds 0-5: epoch-to-epoch jumps of up to 5x, last/first
# 0.1-0.87); 16 references per epoch do not fix it (seed 0, 6 epochs: last/first 0.99 at lr 0.05,
# 1.2 at lr 0.01). One fixed problem every epoch (a sine reference, the nominal plant) makes the curve
# measure training alone: at lr 0.02 the loss falls nearly monotonically, about tenfold in 4 epochs
# (seeds 0-3: last/first 0.06-0.10 after 4 epochs, 0.015-0.06 after 6; lr 0.05 falls faster, then stalls).
LEARNING = ("trainer=smoke", "seed=0", "trainer.fngs.epochs=4", "trainer.fngs.lr=0.02",
            "~task.reference", "+task.reference={kind:sine,amplitude:0.05,omega:6.0}",
            "task.randomization.payload=[0.0,0.0]", "task.randomization.friction_scale=[1.0,1.0]",
            "task.randomization.inertia_scale=[1.0,1.0]")
CHECKPOINTS = ("ffnn", "fngs", "pid", "last")
SUBPROCESS_TIMEOUT = 600  # s: a hang fails the test instead of blocking CI

# hydra-joblib-launcher's config matches a ConfigStore schema of the same name (a Hydra 1.1 deprecation)
pytestmark = pytest.mark.filterwarnings("ignore:(?s).*validated against ConfigStore schema:UserWarning")


# -- helpers -----------------------------------------------------------------------------------
def train_py(*overrides: str, run_dir: Path | None = None, multirun: bool = False) -> subprocess.CompletedProcess:
    """``python train.py [-m] <overrides> [hydra.run.dir=<run_dir>]`` from the repo root."""
    args = [sys.executable, "train.py", *(["-m"] if multirun else []), *overrides]
    if run_dir is not None:
        args.append(f"hydra.run.dir={run_dir}")
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)


def report(proc: subprocess.CompletedProcess) -> str:
    """The tail of a run's output, for assertion messages."""
    return f"exit code {proc.returncode}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"


def compose_train(*overrides: str, return_hydra_config: bool = False):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=list(overrides), return_hydra_config=return_hydra_config)


def plain(cfg) -> dict:
    """The resolved config as train.py sees it (without the ``hydra`` node that compose adds on request)."""
    cfg = cfg.copy()
    with open_dict(cfg):
        cfg.pop("hydra", None)
    return OmegaConf.to_container(cfg, resolve=True)


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def accumulator(tb_dir: Path) -> EventAccumulator:
    acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0, "histograms": 0, "images": 0, "tensors": 0})
    acc.Reload()
    return acc


def scalar_curve(tb_dir: Path, tag: str) -> tuple[list[int], list[float]]:
    events = accumulator(tb_dir).Scalars(tag)
    return [e.step for e in events], [e.value for e in events]


def raw_steps(tb_dir: Path, tag: str) -> list[int]:
    """Steps of ``tag`` in the event files as written (no purging), all files in name order."""
    steps = []
    for path in sorted(tb_dir.glob("events.out.tfevents.*")):
        for event in EventFileLoader(str(path)).Load():
            if any(v.tag == tag for v in event.summary.value):
                steps.append(event.step)
    return steps


def load_plain(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def assert_plain(value, where: str) -> None:
    """A checkpoint holds plain types and tensors only (SPEC §7)."""
    if isinstance(value, (str, int, float, bool, type(None), torch.Tensor)):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            assert_plain(v, f"{where}[{i}]")
        return
    assert isinstance(value, dict), f"{where} is a {type(value).__name__}, not a plain type"
    for k, v in value.items():
        assert isinstance(k, (str, int)), f"{where} has a key {k!r} of type {type(k).__name__}"
        assert_plain(v, f"{where}.{k}")


def copy_checkpoints(src_run: Path, dst_run: Path) -> Path:
    shutil.copytree(src_run / "checkpoints", dst_run / "checkpoints")
    return dst_run / "checkpoints"


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> types.SimpleNamespace:
    """One smoke training (SMOKE overrides), shared by every test that only reads its outputs."""
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    proc = train_py(*SMOKE, run_dir=run_dir)
    return types.SimpleNamespace(dir=run_dir, proc=proc, ckpt=run_dir / "checkpoints", tb=run_dir / "tb")


@pytest.fixture(scope="module")
def learning_run(tmp_path_factory) -> types.SimpleNamespace:
    run_dir = tmp_path_factory.mktemp("learning") / "run"
    proc = train_py(*LEARNING, run_dir=run_dir)
    assert proc.returncode == 0, report(proc)
    return types.SimpleNamespace(dir=run_dir, proc=proc, tb=run_dir / "tb")


def epochs(run_dir: Path) -> tuple[int, int, int]:
    """(stage-1 iterations, stage-2 FN-GS epochs, PID epochs) the run was configured with."""
    t = OmegaConf.load(run_dir / ".hydra" / "config.yaml").trainer
    return t.ffnn.iterations, t.fngs.epochs, t.pid.epochs


@pytest.fixture
def finished_smoke_run(smoke_run) -> types.SimpleNamespace:
    if smoke_run.proc.returncode != 0:
        pytest.fail(f"the shared smoke run failed:\n{report(smoke_run.proc)}")
    return smoke_run


# -- config: composition, validation, comments ------------------------------------------------------
def _group_cases():
    cases = []
    for group in GROUPS:
        assert options(group), f"conf/{group} has no options"
        for option in options(group):
            cases.append(pytest.param(group, option, id=f"{group}={option}"))
    return cases


@pytest.mark.parametrize("group, option", _group_cases())
def test_every_group_option_composes_and_validates(group, option):
    needs_urdf = (group, option) in (("robot", "urdf"), ("experiment", "own_arm"))  # robot=urdf needs a path
    overrides = [f"{group}={option}"] + ([f"robot.name={URDF}"] if needs_urdf else [])
    cfg = compose_train(*overrides, return_hydra_config=True)
    run_dir = str(cfg.hydra.run.dir)
    config = plain(cfg)
    assert validate(config) == config  # the composed config is already typed as the schema says
    if group != "experiment":  # experiment files are @package _global_
        assert config[group], f"{group}={option} composed an empty section"
    if group == "robot" and option == "urdf":
        assert config["robot"]["name"] == str(URDF)
    if group == "experiment":
        assert config["experiment_name"] == option
    # SPEC §7: run dirs outputs/train/<robot>-<experiment>/<time>, a URDF path as its stem (never a path)
    robot = Path(config["robot"]["name"]).stem
    assert run_dir.startswith(f"outputs/train/{robot}-{config['experiment_name']}/"), run_dir
    if group == "experiment":
        assert run_dir.startswith(f"outputs/train/{robot}-{option}/"), run_dir


def test_robot_urdf_requires_a_path():
    cfg = compose_train("robot=urdf")
    with pytest.raises(Exception, match="robot.name"):
        OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)


@pytest.mark.parametrize("scenario", options("scenario"))
def test_evaluate_config_composes_and_validates(scenario):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("evaluate", overrides=[f"scenario={scenario}"], return_hydra_config=True)
    assert not cfg.hydra.job.chdir  # SPEC §7: no chdir
    config = plain(cfg)
    assert config["scenario"]["name"] == scenario
    assert {"run_dir", "checkpoint", "device", "dtype"} <= set(config)
    assert validate_evaluate(config)["scenario"]["name"] == scenario  # what evaluate.py checks


def test_joblib_launcher_composes():
    cfg = compose_train("hydra/launcher=joblib", return_hydra_config=True)
    assert cfg.hydra.launcher._target_.endswith("JoblibLauncher")
    assert not cfg.hydra.job.chdir
    assert "seed${seed}" in OmegaConf.to_container(cfg.hydra.sweep)["subdir"]  # one sweep dir per seed


_KEY_LINE = re.compile(r"^(?P<indent> *)(?P<key>[^\s#:'\"-][^:#]*?)\s*:(?:\s+(?P<value>.*?))?\s*$")


def uncommented_fields(path: Path) -> list[tuple[str, int, str]]:
    """(dotted key, line number, line) of every line that gives a key a value without a ``#`` comment.

    A value on the key's own line (scalar or flow mapping/list) makes the line a field; a key with
    its block below it is a section header and needs none. Skipped: the ``defaults`` list and the
    top-level ``hydra:`` block (Hydra's own settings, like conf/hydra/).
    """
    missing, stack, top = [], [], None
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        code, hash_, comment = line.partition(" #")
        m = _KEY_LINE.match(code.rstrip())
        if m is None:  # a block-list item or a continuation line
            continue
        indent, key, value = len(m["indent"]), m["key"], m["value"]
        if indent == 0:
            top = key
        if top in ("defaults", "hydra"):
            continue
        while stack and stack[-1][0] >= indent:
            stack.pop()
        dotted = ".".join([k for _, k in stack] + [key])
        stack.append((indent, key))
        if value and value not in ("|", ">") and not (hash_ and comment.strip()):
            missing.append((dotted, number, line))
    return missing


def _config_files():
    return [p for p in sorted(CONF.rglob("*.yaml")) if p.relative_to(CONF).parts[0] != "hydra"]


@pytest.mark.parametrize("path", _config_files(), ids=lambda p: str(p.relative_to(CONF)))
def test_every_config_field_has_a_comment(path):
    rel = str(path.relative_to(CONF))
    missing = [(k, n, line) for k, n, line in uncommented_fields(path)]
    assert not missing, "config fields without a one-line comment (what it is, its unit):\n" + "\n".join(
        f"conf/{rel}:{n}: {line.strip()}" for _, n, line in missing)


def test_comment_checker_sees_a_missing_comment(tmp_path):
    """The checker itself: scalar and flow values need a comment, section headers and the defaults list don't."""
    path = tmp_path / "x.yaml"
    path.write_text("# header\ndefaults:\n  - robot: two_link\na:\n  b: 1          # m\n  c: 2\n  d: {e: 1}\n"
                    "  f:\n    - 1\nurl: 'http://x'  # a string with a colon\n")
    assert [k for k, _, _ in uncommented_fields(path)] == ["a.c", "a.d"]


# -- config: bad values -------------------------------------------------------------------------
def _set(cfg, dotted, value):
    *parents, last = dotted.split(".")
    for p in parents:
        cfg = cfg[p]
    cfg[last] = value


def _delete(cfg, dotted):
    *parents, last = dotted.split(".")
    for p in parents:
        cfg = cfg[p]
    del cfg[last]


@pytest.fixture(scope="module")
def default_config() -> dict:
    return validate(plain(compose_train()))


@pytest.mark.parametrize("edit, key", [
    pytest.param(lambda c: _set(c, "trainer.fngs.epocs", 3), "trainer.fngs.epocs", id="unknown-key"),
    pytest.param(lambda c: _set(c, "plant.servo.kpp", 10.0), "plant.servo.kpp", id="unknown-nested-key"),
    pytest.param(lambda c: _set(c, "controller.fngs.widht", 0.5), "controller.fngs.widht", id="unknown-controller-key"),
    pytest.param(lambda c: _delete(c, "trainer.fngs.lr"), "trainer.fngs.lr", id="missing-key"),
    pytest.param(lambda c: _delete(c, "plant.servo.kp"), "plant.servo.kp", id="missing-nested-key"),
    pytest.param(lambda c: _delete(c, "controller.fngs.width"), "controller.fngs.width", id="missing-controller-key"),
    pytest.param(lambda c: _set(c, "trainer.fngs.epochs", "abc"), "trainer.fngs.epochs", id="str-for-int"),
    pytest.param(lambda c: _set(c, "task.batch", 2.5), "task.batch", id="float-for-int"),
    pytest.param(lambda c: _set(c, "plant.payload", True), "plant.payload", id="bool-for-number"),
    pytest.param(lambda c: _set(c, "plant.servo", 3.0), "plant.servo", id="number-for-mapping"),
    pytest.param(lambda c: _set(c, "controller.fngs.width", "wide"), "controller.fngs.width",
                 id="controller-wrong-type"),
    pytest.param(lambda c: _set(c, "controller.name", "lqr"), "controller.name", id="unknown-controller"),
    pytest.param(lambda c: _set(c, "sed", 1), "sed", id="unknown-top-level-key"),
    pytest.param(lambda c: _delete(c, "seed"), "seed", id="missing-top-level-key"),
    pytest.param(lambda c: _set(c, "trainer.compile", "yes"), "trainer.compile", id="compile-not-a-mode"),
    pytest.param(lambda c: _set(c, "trainer.memory_budget_gb", -1.0), "trainer.memory_budget_gb",
                 id="negative-memory-budget"),
    pytest.param(lambda c: _set(c, "trainer.memory_budget_gb", float("inf")), "trainer.memory_budget_gb",
                 id="infinite-memory-budget"),
])
def test_validate_names_the_bad_key(default_config, edit, key):
    config = copy.deepcopy(default_config)
    edit(config)
    with pytest.raises(ConfigError, match=rf"\b{re.escape(key)}\b"):
        validate(config)


@pytest.mark.parametrize("group, edit, key", [
    ("trainer", lambda d: d["fngs"].update(epochs="fifty"), "trainer.fngs.epochs"),
    ("plant", lambda d: d.update(frction=["viscous"]), "plant.frction"),
    ("plant", lambda d: d.pop("fd_method"), "plant.fd_method"),
    ("robot", lambda d: d.update(locked_at="zero"), "robot.locked_at"),
], ids=["trainer-wrong-type", "plant-unknown-key", "plant-missing-key", "robot-wrong-type"])
def test_bad_value_in_a_group_file(tmp_path, group, edit, key):
    """A broken option file in a copy of conf/ composes (Hydra merges files freely) but fails validate."""
    conf = tmp_path / "conf"
    shutil.copytree(CONF, conf)
    data = yaml.safe_load((conf / group / f"{options(group)[0] if group != 'trainer' else 'default'}.yaml").read_text())
    edit(data)
    (conf / group / "broken.yaml").write_text(yaml.safe_dump(data))
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose("train", overrides=[f"{group}=broken"])
    with pytest.raises(ConfigError, match=rf"\b{re.escape(key)}\b"):
        validate(OmegaConf.to_container(cfg, resolve=True))


def test_cli_unknown_key_fails_naming_it(tmp_path):
    proc = train_py("trainer=smoke", "trainer.epocs=3", run_dir=tmp_path / "run")
    assert proc.returncode != 0, report(proc)
    assert "trainer.epocs" in proc.stderr and "not in struct" in proc.stderr, report(proc)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_cli_wrong_type_fails_naming_the_key(tmp_path):
    proc = train_py("trainer=smoke", "trainer.fngs.epochs=abc", run_dir=tmp_path / "run")
    assert proc.returncode != 0, report(proc)
    # the message itself, not Hydra's echo of the overrides
    assert re.search(r"^error: config key trainer\.fngs\.epochs: Value 'abc' .* Integer", proc.stderr, re.M), \
        report(proc)
    assert not (tmp_path / "run" / "checkpoints").exists()


# -- the smoke run --------------------------------------------------------------------------------
def test_smoke_run_outputs(finished_smoke_run):
    run, out = finished_smoke_run, finished_smoke_run.proc.stdout
    table = [line for line in out.splitlines() if line.startswith("|")]
    assert table and table[0].startswith("| controller |"), report(run.proc)
    rows = {line.split("|")[1].strip() for line in table[2:]}
    assert {"fnn", "pid", "ctc", "mrgs", "ffnn_pid"} <= rows, table
    eval_md = (run.dir / "eval.md").read_text()
    assert "\n".join(table) in eval_md
    for name in CHECKPOINTS:
        assert (run.ckpt / f"{name}.pt").is_file(), name
    assert not [p.name for p in run.ckpt.iterdir() if p.suffix != ".pt"], "temp files left in checkpoints/"
    saved = OmegaConf.load(run.dir / ".hydra" / "config.yaml")
    assert saved.seed == 0 and saved.robot.name == "two_link" and saved.trainer.stop_after is None
    assert list(run.tb.glob("events.out.tfevents.*")), "no TensorBoard event file under tb/"


@pytest.mark.parametrize("name", CHECKPOINTS)
def test_smoke_checkpoint_contents(finished_smoke_run, name):
    run = finished_smoke_run
    data = load_plain(run.ckpt / f"{name}.pt")
    assert_plain(data, name)
    keys = {"format_version", "kind", "config", "robot", "train_state", "metrics", "versions"}
    if name != "last":
        keys |= {"state_dict", "model_args"}
    assert keys <= set(data), f"{name}.pt lacks {sorted(keys - set(data))}"
    assert data["format_version"] == FORMAT_VERSION and data["kind"] == name
    resolved = OmegaConf.to_container(OmegaConf.load(run.dir / ".hydra" / "config.yaml"), resolve=True)
    assert data["config"] == resolved, "the checkpoint's config is not the run's resolved config"
    assert data["robot"] == fnn_torch.load_robot("two_link").fingerprint()
    assert data["versions"]["torch"] == torch.__version__ and data["versions"]["fnn_torch"] == fnn_torch.__version__
    assert isinstance(data["train_state"], dict) and isinstance(data["metrics"], dict)
    if name == "last":
        assert data["train_state"]["stage"] == "done"
    else:
        assert data["state_dict"] and all(isinstance(v, torch.Tensor) for v in data["state_dict"].values())
        assert data["model_args"]["dof"] == 2
        module = controller_from_dict(data, name, 2)  # rebuilds from plain data
        assert all(torch.equal(module.state_dict()[k], v) for k, v in data["state_dict"].items())
        # the same data for another architecture is refused, naming the mismatch
        with pytest.raises(ValueError, match="joints"):
            controller_from_dict(data, name, 1)
    if name in ("fngs", "pid"):
        _, n_fngs, n_pid = epochs(run.dir)
        assert data["train_state"]["epoch"] == {"fngs": n_fngs, "pid": n_pid}[name]
        assert "loss" in data["metrics"]


def test_load_checkpoint_checks_kind_and_robot(finished_smoke_run):
    path = finished_smoke_run.ckpt / "fngs.pt"
    assert load_checkpoint(path, kind="fngs", robot=fnn_torch.load_robot("two_link").fingerprint())["kind"] == "fngs"
    with pytest.raises(CheckpointError, match=r"'fngs'.*expected 'pid'"):
        load_checkpoint(path, kind="pid")
    with pytest.raises(CheckpointError, match=rf"{re.escape(str(path))}.*'two_link'.*'one_link'"):
        load_checkpoint(path, robot=fnn_torch.load_robot("one_link").fingerprint())
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(path.with_name("nope.pt"))


def test_smoke_tensorboard(finished_smoke_run):
    tb = finished_smoke_run.tb
    tags = accumulator(tb).Tags()
    scalars = set(tags["scalars"])
    assert {"ffnn/loss", "fngs/loss", "pid/loss", "fngs/grad_norm"} <= scalars, sorted(scalars)
    for prefix in ("val/", "gains/", "eval/"):
        assert any(t.startswith(prefix) for t in scalars), f"no {prefix}* scalar in {sorted(scalars)}"
    assert {"gains/fngs_Kp_j0", "gains/fngs_Kp_j1", "val/fngs_rmse_j0", "val/pid_rmse_j1"} <= scalars
    assert (any(t.startswith("fngs/") for t in tags["histograms"])
            and any(t.startswith("pid/") for t in tags["histograms"]))
    assert {"fngs/trajectory", "fngs/membership_functions", "pid/trajectory"} <= set(tags["images"]), tags["images"]

    n_ffnn, n_fngs, n_pid = epochs(finished_smoke_run.dir)
    assert scalar_curve(tb, "fngs/loss")[0] == list(range(n_ffnn, n_ffnn + n_fngs))  # stage 2 follows stage 1
    assert scalar_curve(tb, "pid/loss")[0] == list(range(n_ffnn + n_fngs, n_ffnn + n_fngs + n_pid))
    ffnn_steps, ffnn_loss = scalar_curve(tb, "ffnn/loss")
    assert ffnn_steps[0] == 0 and ffnn_steps[-1] == n_ffnn - 1 and ffnn_loss[-1] < ffnn_loss[0], ffnn_loss


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_fngs_loss_decreases(learning_run):
    """Stage 2 learns: on one fixed closed-loop problem (LEARNING) the logged fngs/loss falls."""
    n_ffnn, n_fngs, _ = epochs(learning_run.dir)
    steps, loss = scalar_curve(learning_run.tb, "fngs/loss")
    assert steps == list(range(n_ffnn, n_ffnn + n_fngs))
    assert loss[-1] < loss[0], f"fngs/loss did not decrease: {loss}"


# -- resume ---------------------------------------------------------------------------------------
def test_resume_reproduces_the_uninterrupted_run(finished_smoke_run, tmp_path_factory):
    """Run A = the shared smoke run; B stops mid-stage-2, then ``resume=true`` completes it.

    B saves last.pt every 2 epochs and stops after 3, so it has logged fngs/loss at step n_ffnn + 2
    once before the stop and resumes from epoch 2: the step is written twice, and the resumed writer's
    purge_step must drop the first copy (with stop_after=2, save_every=1 no step would repeat).
    """
    a, b = finished_smoke_run, tmp_path_factory.mktemp("resume") / "run"
    first = train_py(*SMOKE, "trainer.save_every=2", "trainer.stop_after=3", run_dir=b)
    assert first.returncode == 0, report(first)
    assert "stopping after 3" in first.stdout, report(first)
    assert not (b / "checkpoints" / "pid.pt").exists() and not (b / "eval.md").exists()
    last = load_plain(b / "checkpoints" / "last.pt")
    assert last["train_state"]["stage"] == "main" and last["train_state"]["epoch"] == 2
    assert {"module", "optimizer", "rng"} <= set(last["train_state"])

    second = train_py(*SMOKE, "trainer.save_every=2", "resume=true", run_dir=b)
    assert second.returncode == 0, report(second)
    assert "resuming" in second.stdout and "epoch 2" in second.stdout, report(second)
    assert (b / "eval.md").is_file()
    for name in ("ffnn", "fngs", "pid"):
        sa, sb = (load_plain(a.ckpt / f"{name}.pt")["state_dict"],
                  load_plain(b / "checkpoints" / f"{name}.pt")["state_dict"])
        assert sa.keys() == sb.keys()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), f"{name}.pt {k} differs after resume:\n{sa[k]}\n{sb[k]}"

    n_ffnn, n_fngs, _ = epochs(b)
    assert n_fngs > 3, "stop_after=3 must stop inside stage 2"
    assert sorted(raw_steps(b / "tb", "fngs/loss")).count(n_ffnn + 2) == 2  # the repeated epoch is in the files
    steps_a, loss_a = scalar_curve(a.tb, "fngs/loss")
    steps_b, loss_b = scalar_curve(b / "tb", "fngs/loss")
    assert steps_b == list(range(n_ffnn, n_ffnn + n_fngs)), f"gap or duplicate steps: {steps_b}"
    assert steps_b == steps_a and loss_b == pytest.approx(loss_a, rel=1e-12, abs=0)
    assert scalar_curve(b / "tb", "pid/loss")[0] == scalar_curve(a.tb, "pid/loss")[0]


# -- bad checkpoints ------------------------------------------------------------------------------
@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_resume_from_a_corrupt_last_pt_fails_naming_the_file(finished_smoke_run, tmp_path_factory, damage):
    run = tmp_path_factory.mktemp(f"corrupt_{damage}") / "run"
    last = copy_checkpoints(finished_smoke_run.dir, run) / "last.pt"
    good = last.read_bytes()
    last.write_bytes({"garbage": b"not a checkpoint\n" * 64, "truncated": good[: len(good) // 2]}[damage])
    proc = train_py(*SMOKE, "resume=true", run_dir=run)
    assert proc.returncode != 0, report(proc)
    assert f"checkpoint {last}" in proc.stderr, report(proc)
    assert "Traceback" not in proc.stderr, "a bad checkpoint should be a one-line error, not a traceback"


def test_resume_for_another_robot_fails_naming_the_mismatch(finished_smoke_run, tmp_path_factory):
    run = tmp_path_factory.mktemp("other_robot") / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy2(finished_smoke_run.ckpt / "last.pt", run / "checkpoints" / "last.pt")
    proc = train_py(*SMOKE, "robot=one_link", "scenario=arm_sine", "resume=true", run_dir=run)
    assert proc.returncode != 0, report(proc)
    assert re.search(r"last\.pt was made for robot 'two_link'.*the robot here is 'one_link'.*name differs",
                     proc.stderr), report(proc)


class _NotPlainData:  # pickled by reference to this test module: code, not data
    def __init__(self):
        self.value = 1


class _RunsCodeOnLoad:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


@pytest.mark.parametrize("payload", ["class-instance", "function", "reduce"])
def test_load_checkpoint_refuses_pickled_code(tmp_path, payload):
    marker = tmp_path / "code_ran"
    obj = {"class-instance": _NotPlainData(), "function": os.system, "reduce": _RunsCodeOnLoad(marker)}[payload]
    path = tmp_path / "evil.pt"
    torch.save({"format_version": FORMAT_VERSION, "kind": "fngs", "state_dict": {"w": torch.ones(2)}, "extra": obj},
               path)
    if payload == "class-instance":  # the file itself is sound: only the safe loader refuses it
        assert isinstance(torch.load(path, weights_only=False)["extra"], _NotPlainData)
    with pytest.raises(CheckpointError, match=re.escape(str(path))):
        load_checkpoint(path)
    assert not marker.exists(), "loading the checkpoint executed pickled code"


def test_save_checkpoint_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "ckpt" / "fngs.pt"
    fsyncs = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (fsyncs.append(fd), real_fsync(fd))[1])
    assert save_checkpoint(path, {"kind": "fngs", "state_dict": {"w": torch.arange(3.0)}}) == path
    assert fsyncs, "save_checkpoint did not fsync the temp file"
    assert [p.name for p in path.parent.iterdir()] == ["fngs.pt"]
    data = load_checkpoint(path, kind="fngs")
    assert data["format_version"] == FORMAT_VERSION and "versions" in data
    assert torch.equal(data["state_dict"]["w"], torch.arange(3.0))

    def crashes_midway(obj, f, *args, **kwargs):  # a crash after part of the file is written
        f.write(b"partial")
        raise OSError("disk full")

    failures = [
        ("unpicklable", {"kind": "fngs", "state_dict": {"w": torch.zeros(3)}, "bad": lambda: 0}, None),
        ("crash mid-write", {"kind": "fngs", "state_dict": {"w": torch.zeros(3)}}, crashes_midway),
    ]
    for what, bad, fake_save in failures:
        with monkeypatch.context() as m:
            if fake_save is not None:
                m.setattr(torch, "save", fake_save)
            with pytest.raises(Exception):
                save_checkpoint(path, bad)
        assert [p.name for p in path.parent.iterdir()] == ["fngs.pt"], f"{what}: temp file left behind"
        assert torch.equal(load_checkpoint(path)["state_dict"]["w"], torch.arange(3.0)), \
            f"{what}: previous file damaged"


# -- sweeps ---------------------------------------------------------------------------------------
def test_joblib_multirun_two_seeds(tmp_path_factory):
    sweep = tmp_path_factory.mktemp("multi") / "multi"
    proc = train_py("hydra/launcher=joblib", "seed=0,1", "trainer=smoke", f"hydra.sweep.dir={sweep}", multirun=True)
    assert proc.returncode == 0, report(proc)
    jobs = sorted(p.parent.parent for p in sweep.glob("*/.hydra/config.yaml"))
    assert len(jobs) == 2, f"expected 2 job dirs under {sweep}: {sorted(p.name for p in sweep.iterdir())}"
    seeds = sorted(OmegaConf.load(job / ".hydra" / "config.yaml").seed for job in jobs)
    assert seeds == [0, 1]
    for job in jobs:
        for name in CHECKPOINTS:
            assert (job / "checkpoints" / f"{name}.pt").is_file(), f"{job.name}: no {name}.pt"
        assert list((job / "tb").glob("events.out.tfevents.*")), f"{job.name}: no TensorBoard events"
        assert (job / "eval.md").is_file()
    a, b = (load_plain(job / "checkpoints" / "fngs.pt") for job in jobs)
    assert a["config"]["seed"] != b["config"]["seed"]
    assert any(not torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"]), \
        "two seeds trained identical FN-GS weights"


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_ffnn_pid_main_controller_keeps_its_own_checkpoint(tmp_path):
    """controller=ffnn_pid trains FF-NN + its PID into ffnn_pid.pt; the PID baseline keeps pid.pt, and the
    evaluator rebuilds the trained ablation from ffnn_pid.pt (same numbers as the end-of-training table)."""
    run = tmp_path / "ffnn_pid"
    proc = train_py("trainer=smoke", "controller=ffnn_pid", "trainer.fngs.epochs=1", "trainer.pid.epochs=2",
                    run_dir=run)
    assert proc.returncode == 0, report(proc)
    ckpt = run / "checkpoints"
    assert sorted(p.stem for p in ckpt.glob("*.pt")) == ["ffnn", "ffnn_pid", "fgs_pid", "last", "pid"]
    main = load_checkpoint(ckpt / "ffnn_pid.pt", kind="pid")
    baseline = load_checkpoint(ckpt / "pid.pt", kind="pid")
    assert not torch.equal(main["state_dict"]["gain_weight"], baseline["state_dict"]["gain_weight"])
    table_row = next(line for line in (run / "eval.md").read_text().splitlines() if line.startswith("| ffnn_pid "))
    out = tmp_path / "eval"
    ev = subprocess.run([sys.executable, "evaluate.py", f"run_dir={run}", "horizon=0.2", "integrator=rk4",
                         "dt=0.002", f"hydra.run.dir={out}"],
                        cwd=REPO, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
    assert ev.returncode == 0, ev.stderr[-3000:]
    first_rmse = table_row.split("|")[2].strip().strip("*")
    ev_row = next(line for line in (out / "report.md").read_text().splitlines() if line.startswith("| ffnn_pid "))
    assert ev_row.split("|")[2].strip().strip("*") == first_rmse
