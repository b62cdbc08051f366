"""Bad inputs at the library level: damaged checkpoints, failing writes, diverging training and rollouts.

Every case is one row of a table and checks the same three things: the exception type (or, for
evaluation, the recorded reason), that the message is a single line, and that it names the
culprit (the file, the stage and epoch, the controller and scenario). Failing writes also leave
the previous checkpoint intact and no temp file behind; the disk-full, read-only and I/O-error
failures are real ``OSError`` s raised by monkeypatched ``os`` calls or by a file whose writes
fail part-way through ``torch.save``. A real kill mid-write (SIGKILL in a subprocess) leaves the
orphaned temp file that :func:`remove_orphans` deletes.
"""

from __future__ import annotations

import dataclasses
import errno
import io
import math
import os
import re
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fnn_torch import PID, Plant, load_robot
from fnn_torch.control.controllers import Controller, TunablePID
from fnn_torch.control.ffnn import FFNN
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.fuzzy_pid import FuzzyGainPID
from fnn_torch.eval.evaluation import Scenario, evaluate_scenario, finished_controllers, format_table, robustness_grid
from fnn_torch.learn.training import PARAMETER_LIMIT, ClosedLoopTrainer, TrainingDiverged, fit_ffnn
from fnn_torch.run.checkpoint import CheckpointError, load_checkpoint, load_controller, remove_orphans, save_checkpoint
from fnn_torch.run.serialization import CONTROLLER_KINDS, MODEL_ARGS, controller_from_dict, controller_to_dict
from fnn_torch.sim.reference import sine, time_grid
from fnn_torch.sim.rollout import SimulationError, simulate

F64 = torch.float64
REPO = Path(__file__).resolve().parents[1]


def one_line(msg: str) -> str:
    assert msg and "\n" not in msg and "\r" not in msg, f"message is not one line: {msg!r}"
    return msg


@pytest.fixture(scope="module")
def two_link():
    return load_robot("two_link")


@pytest.fixture(scope="module")
def fingerprint(two_link):
    return two_link.fingerprint()


def _module(kind: str):
    return {"ffnn": lambda: FFNN(2, hidden=3, seed=0), "fngs": lambda: FNGS(2, dt=2e-3),
            "pid": lambda: TunablePID([4.0, 9.0], 1.0, 0.5, dt=2e-3),
            "fgs_pid": lambda: FuzzyGainPID(dof=2, dt=2e-3)}[kind]()


def _write(path: Path, kind: str, fingerprint: dict, edit=None) -> Path:
    data = {**controller_to_dict(_module(kind)), "robot": fingerprint}
    if edit is not None:
        edit(data)
    save_checkpoint(path, data)
    return path


# ---------------------------------------------------------------------------------------------
# loading: (name, checkpoint kind, edit of the saved dict or raw bytes, load_controller kwargs, message)
# ---------------------------------------------------------------------------------------------
def _set(*keys, value):
    """An edit of the dict before it is saved: ``data[k0][k1]... = value``."""
    def edit(data):
        d = data
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return "data", edit


def _delete(*keys):
    def edit(data):
        d = data
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]
    return "data", edit


def _file(fn):
    """An edit of the written file."""
    return "file", fn


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


class _Code:  # unpickling this would call os.getpid: code, not data
    def __reduce__(self):
        return os.getpid, ()


LOAD_CASES = [
    ("extra state key", "fngs", _set("state_dict", "bogus", value=torch.zeros(2)), {}, r"unexpected \['bogus'\]"),
    ("missing state key", "fngs", _delete("state_dict", "gain_weight"), {}, r"missing \['gain_weight'\]"),
    ("missing ffnn buffer", "ffnn", _delete("state_dict", "input_scale"), {}, r"missing \['input_scale'\]"),
    ("wrong shape", "ffnn", _set("state_dict", "w1", value=torch.zeros(2, 5, 3, dtype=F64)), {},
     r"'w1' has shape \(2, 5, 3\).*needs \(2, 3, 3\)"),
    ("pid wrong gain shape", "pid", _set("state_dict", "gain_weight", value=torch.ones(3, 3, dtype=F64)), {},
     r"'gain_weight' must have shape \(3, 2\), got \(3, 3\)"),
    ("list in state_dict", "fngs", _set("state_dict", "centers", value=[[0.0, 1.0]]), {},
     r"'centers' is a list, not a tensor"),
    ("int in state_dict", "pid", _set("state_dict", "gain_weight", value=3), {},
     r"'gain_weight' is a int, not a tensor"),
    ("None in state_dict", "ffnn", _set("state_dict", "w2", value=None), {}, r"'w2' is a NoneType, not a tensor"),
    ("state_dict not a dict", "fngs", _set("state_dict", value=[torch.zeros(2)]), {}, r"state_dict is a list"),
    ("nan in state_dict", "fngs", _set("state_dict", "centers", value=torch.full((2, 2, 3), math.nan, dtype=F64)),
     {}, r"'centers' has non-finite values"),
    ("dof as string", "fngs", _set("model_args", "dof", value="2"), {}, r"dof = '2' is a str, expected integer"),
    ("dof as float", "ffnn", _set("model_args", "dof", value=2.0), {}, r"dof = 2\.0 is a float, expected integer"),
    ("dof as bool", "pid", _set("model_args", "dof", value=True), {}, r"dof = True is a bool, expected integer"),
    ("missing dof", "fngs", _delete("model_args", "dof"), {}, r"model_args lacks dof"),
    ("negative dof", "ffnn", _set("model_args", "dof", value=-2), {}, r"dof = -2; the number of joints must be >= 1"),
    ("pid missing dt", "pid", _delete("model_args", "dt"), {}, r"pid model_args lacks dt"),
    ("unknown model_args key", "ffnn", _set("model_args", "depth", value=3), {}, r"unknown keys \['depth'\]"),
    ("hidden as bool", "ffnn", _set("model_args", "hidden", value=True), {}, r"hidden = True is a bool"),
    ("output_limit as string", "pid", _set("model_args", "output_limit", value="big"), {},
     r"output_limit = 'big' is a str, expected number or None"),
    ("bad membership value", "fngs", _set("model_args", "membership", value="trapezoid"), {},
     r"model_args .* are invalid: unknown membership function \"trapezoid\""),
    ("negative dt", "fngs", _set("model_args", "dt", value=-0.002), {}, r"are invalid: control period dt"),
    ("model_args not a dict", "fngs", _set("model_args", value="dof=2"), {}, r"model_args is a str, not a dict"),
    ("no state_dict", "fngs", _delete("state_dict"), {}, r"must be a dict with keys kind, model_args, state_dict"),
    ("wrong kind", "fngs", None, {"kind": "ffnn"}, r"holds a 'fngs' checkpoint, expected 'ffnn'"),
    ("unknown kind", "fngs", _set("kind", value="mlp"), {}, r"unknown controller kind 'mlp'"),
    ("other dof", "fngs", None, {"dof": 3}, r"fngs controller is for 2 joints, but the robot has 3"),
    ("other robot", "fngs", None, {"robot": "one_link"}, r"made for robot 'two_link'.*robot here is 'one_link'"),
    ("no fingerprint", "pid", _delete("robot"), {"robot": "two_link"}, r"has no robot fingerprint"),
    ("format version", "fngs", _set("format_version", value=99), {}, r"format_version 99, this library reads 1"),
    ("truncated file", "fngs", _file(_truncate), {}, r"truncated or corrupt"),
    ("empty file", "fngs", _file(lambda p: p.write_bytes(b"")), {}, r"empty or truncated"),
    ("text file", "fngs", _file(lambda p: p.write_text("not a checkpoint\n")), {}, r"cannot be loaded safely"),
    ("pickled code", "fngs", _set("extra", value=_Code()), {}, r"GLOBAL .*pickled code or objects"),
    ("not a checkpoint", "fngs", _file(lambda p: torch.save({"state_dict": {}}, p)), {},
     r"not an fnn_torch checkpoint"),
    ("missing file", "fngs", _file(lambda p: p.unlink()), {}, r"does not exist"),
]


@pytest.mark.parametrize("name, kind, edit, kwargs, message", LOAD_CASES, ids=[c[0] for c in LOAD_CASES])
def test_bad_checkpoint(tmp_path, fingerprint, name, kind, edit, kwargs, message):
    path = tmp_path / "ckpts" / f"{kind}.pt"
    target, fn = edit or (None, None)
    _write(path, kind, fingerprint, fn if target == "data" else None)
    if target == "file":
        fn(path)
    kwargs = dict(kwargs)
    if "robot" in kwargs:
        kwargs["robot"] = load_robot(kwargs["robot"]).fingerprint()
    with pytest.raises(CheckpointError) as info:
        load_controller(path, **kwargs)
    msg = one_line(str(info.value))
    assert msg.startswith(f"checkpoint {path}"), msg  # names the file first
    assert re.search(message, msg), msg


@pytest.mark.parametrize("kind", list(CONTROLLER_KINDS))
def test_good_checkpoint_loads(tmp_path, fingerprint, kind):
    path = _write(tmp_path / f"{kind}.pt", kind, fingerprint)
    module = load_controller(path, kind=kind, robot=fingerprint)
    reference = _module(kind)
    assert type(module) is type(reference) and module.model_args() == reference.model_args()
    assert all(torch.equal(module.state_dict()[k], v) for k, v in reference.state_dict().items())
    # the schema of model_args is the modules' own: every key they write, and nothing else
    assert set(reference.model_args()) == set(MODEL_ARGS[kind])


def test_controller_from_dict_where_is_optional():
    data = controller_to_dict(FNGS(2, dt=2e-3))
    data["model_args"]["dof"] = "2"
    with pytest.raises(ValueError, match=r"^fngs model_args dof"):
        controller_from_dict(data)
    with pytest.raises(ValueError, match=r"^somewhere: fngs model_args dof"):
        controller_from_dict(data, where="somewhere")


# ---------------------------------------------------------------------------------------------
# writing: a failed save raises one line, keeps the previous file, leaves no temp file
# ---------------------------------------------------------------------------------------------
class _FillsUp(io.RawIOBase):
    """A file that takes ``room`` bytes and then fails like a full disk."""

    def __init__(self, f, room: int):
        self.f, self.room = f, room

    def writable(self):
        return True

    def write(self, b):
        if len(b) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(b)
        return self.f.write(b)

    def flush(self):
        self.f.flush()


def _disk_full_mid_write(m):
    real = torch.save
    m.setattr(torch, "save", lambda obj, f, *a, **k: real(obj, _FillsUp(f, 1024), *a, **k))


def _raise_on_temp_fsync(err):
    def patch(m):
        real = os.fsync
        m.setattr(os, "fsync", lambda fd: _raise(err) if stat.S_ISREG(os.fstat(fd).st_mode) else real(fd))
    return patch


def _raise_on_dir_fsync(err):
    def patch(m):
        real = os.fsync
        m.setattr(os, "fsync", lambda fd: _raise(err) if stat.S_ISDIR(os.fstat(fd).st_mode) else real(fd))
    return patch


def _raise_on_replace(err):
    return lambda m: m.setattr(os, "replace", lambda *a, **k: _raise(err))


def _raise_on_temp_create(err):
    real = os.open

    def fake(path, flags, mode=0o777, *args, **kwargs):
        if Path(path).name.endswith(".tmp"):
            _raise(err)
        return real(path, flags, mode, *args, **kwargs)
    return lambda m: m.setattr(os, "open", fake)


def _raise(err):
    raise OSError(err, os.strerror(err))


# (name, patch, message, the new data is in place afterwards)
SAVE_CASES = [
    ("disk full mid-write", _disk_full_mid_write,
     r"writing the temporary file failed \(no space left on device\); free disk space", False),
    ("disk full at fsync", _raise_on_temp_fsync(errno.ENOSPC),
     r"syncing the temporary file failed \(no space left on device\)", False),
    ("quota exceeded", _raise_on_temp_fsync(errno.EDQUOT), r"\(disk quota exceeded\); free space within", False),
    ("read-only file system at rename", _raise_on_replace(errno.EROFS),
     r"renaming the temporary file over it failed \(read-only file system\); write the run to a writable", False),
    ("read-only directory", _raise_on_temp_create(errno.EACCES),
     r"creating a temporary file failed \(permission denied\); make the directory writable", False),
    ("I/O error syncing the directory", _raise_on_dir_fsync(errno.EIO),
     r"was written but syncing its directory failed \(input/output error\)", True),
]


@pytest.mark.parametrize("name, patch, message, replaced", SAVE_CASES, ids=[c[0] for c in SAVE_CASES])
def test_failed_save(tmp_path, monkeypatch, name, patch, message, replaced):
    path = tmp_path / "ckpt" / "last.pt"
    save_checkpoint(path, {"kind": "last", "w": torch.arange(3.0)})
    with monkeypatch.context() as m:
        patch(m)
        with pytest.raises(CheckpointError) as info:
            save_checkpoint(path, {"kind": "last", "w": torch.zeros(50_000)})
    msg = one_line(str(info.value))
    assert str(path) in msg and re.search(message, msg), msg
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"], "temp file left behind"
    expected = torch.zeros(50_000) if replaced else torch.arange(3.0)
    assert torch.equal(load_checkpoint(path, kind="last")["w"], expected), "previous checkpoint damaged"


@pytest.mark.skipif(os.name != "posix", reason="POSIX directory permissions")
def test_save_into_read_only_directory(tmp_path):
    path = tmp_path / "ro" / "fngs.pt"
    save_checkpoint(path, {"kind": "fngs", "w": torch.ones(2)})
    path.parent.chmod(0o555)
    try:
        try:  # root (with CAP_DAC_OVERRIDE) writes anyway: then there is nothing to test
            (path.parent / "probe").touch()
        except PermissionError:
            pass
        else:
            (path.parent / "probe").unlink()
            pytest.skip(f"chmod 555 does not stop this user (euid {os.geteuid()}) from writing")
        with pytest.raises(CheckpointError) as info:
            save_checkpoint(path, {"kind": "fngs", "w": torch.zeros(2)})
    finally:
        path.parent.chmod(0o755)
    msg = one_line(str(info.value))
    assert str(path) in msg and "creating a temporary file failed (permission denied)" in msg, msg
    assert [p.name for p in path.parent.iterdir()] == ["fngs.pt"]
    assert torch.equal(load_checkpoint(path)["w"], torch.ones(2))


def test_unpicklable_data_is_not_wrapped(tmp_path):
    """Not the file system's fault: the pickling error propagates as it is, with the same cleanup."""
    path = tmp_path / "a.pt"
    save_checkpoint(path, {"kind": "x", "w": torch.ones(1)})
    with pytest.raises(Exception) as info:
        save_checkpoint(path, {"kind": "x", "f": lambda: 0})
    assert not isinstance(info.value, CheckpointError)
    assert [p.name for p in tmp_path.iterdir()] == ["a.pt"]


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_checkpoint_permissions_match_open(tmp_path, umask):
    old = os.umask(umask)
    try:
        save_checkpoint(tmp_path / "c.pt", {"kind": "x"})
        with open(tmp_path / "plain.txt", "w") as f:
            f.write("x")
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "c.pt").stat().st_mode)
    assert mode == stat.S_IMODE((tmp_path / "plain.txt").stat().st_mode) == 0o666 & ~umask, oct(mode)


def test_save_fsyncs_the_directory(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(stat.S_ISDIR(os.fstat(fd).st_mode)), real(fd))[1])
    save_checkpoint(tmp_path / "c.pt", {"kind": "x"})
    assert synced == [False, True]  # the temp file, then (after the rename) its directory


_KILLED_MID_WRITE = """
import os, signal, sys, torch
from fnn_torch.run.checkpoint import save_checkpoint
def dies(obj, f, *args, **kwargs):
    f.write(b"PK partial")
    f.flush()
    os.kill(os.getpid(), signal.SIGKILL)
torch.save = dies
save_checkpoint(sys.argv[1], {"kind": "last", "w": torch.zeros(10)})
"""


def test_remove_orphans_after_a_kill_mid_write(tmp_path):
    ckpt = tmp_path / "checkpoints"
    save_checkpoint(ckpt / "last.pt", {"kind": "last", "w": torch.arange(2.0)})
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", _KILLED_MID_WRITE, str(ckpt / "last.pt")], env=env,
                          capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    orphans = [p for p in ckpt.iterdir() if p.name != "last.pt"]
    assert len(orphans) == 1 and re.fullmatch(r"\.last\.pt\.[a-z0-9_]{8}\.tmp", orphans[0].name), orphans
    keep = [".last.pt.tmp", ".last.pt.ABCDEFGH.tmp", "last.pt.abcdefgh.tmp", ".fngs.pt.abcdefgh.tmp.bak", "notes.txt"]
    for name in keep:
        (ckpt / name).write_text("x")
    (ckpt / ".pid.pt.abcdefgh.tmp").mkdir()  # a directory of the same shape is not a temp file
    (ckpt / ".ffnn.pt.abcd_123.tmp").symlink_to(ckpt / "notes.txt")  # nor is a link
    assert remove_orphans(ckpt, min_age=3600) == []  # too fresh: perhaps a save in progress
    assert remove_orphans(ckpt) == orphans
    assert sorted(p.name for p in ckpt.iterdir()) == sorted(
        [*keep, "last.pt", ".pid.pt.abcdefgh.tmp", ".ffnn.pt.abcd_123.tmp"])
    assert torch.equal(load_checkpoint(ckpt / "last.pt")["w"], torch.arange(2.0))
    assert remove_orphans(tmp_path / "nothing here") == []


# ---------------------------------------------------------------------------------------------
# training: a blown-up step or rollout stops at once, naming the stage and the epoch
# ---------------------------------------------------------------------------------------------
def _trainer(kind: str, lr: float, gains=None, rollout=None):
    robot = load_robot("one_link" if kind == "pid" else "two_link")
    n = robot.dof
    plant = Plant(robot=robot)
    ref = sine(time_grid(0.04, 2e-3), batch=1, dof=n)
    ctrl = TunablePID(torch.full((n,), 50.0), 0.0, 1.0, dt=2e-3) if kind == "pid" else FNGS(n, kp=50.0, kv=1.0, dt=2e-3)
    if gains is not None:
        with torch.no_grad():
            ctrl.gain_weight.fill_(gains)
    return ClosedLoopTrainer(ctrl, list(ctrl.parameters()), lambda e: plant, lambda e: ref, lr=lr,
                             rollout={"integrator": "semi_implicit", **(rollout or {})}, stage=kind)


def _ffnn_fit(lr: float, target_value: float = 1.0, iterations: int = 3):
    g = torch.Generator().manual_seed(0)
    q, qd, qdd = (torch.randn(64, 2, generator=g, dtype=F64) for _ in range(3))
    target = torch.full((64, 2), target_value, dtype=F64)
    return fit_ffnn(FFNN(2, seed=0), (q, qd, qdd), target, iterations, lr=lr, batch_size=16)


TRAIN_CASES = [
    ("pid huge lr", lambda: _trainer("pid", 1e150).epoch(0), TrainingDiverged,
     r"^pid training diverged at epoch 0: after the optimizer step gain_weight reached max \|w\| = .*e\+14\d "
     r"\(lr = 1e\+150\); lower the learning rate$"),
    ("fngs huge lr", lambda: _trainer("fngs", 1e150).epoch(0), TrainingDiverged,
     r"^fngs training diverged at epoch 0: after the optimizer step \w+ reached .*lower the learning rate$"),
    ("rollout blows up", lambda: _trainer("pid", 0.01, gains=math.nan).epoch(0), TrainingDiverged,
     r"^pid training diverged at epoch 0 \(lr = 0\.01\): the rollout blew up: plant state became non-finite "
     r"during control step 0 .*batch element 0.*lower the learning rate or the initial gains$"),
    ("non-finite loss", lambda: _trainer("pid", 0.01, gains=math.nan, rollout={"check_finite": False}).epoch(0),
     TrainingDiverged, r"^pid: non-finite loss or gradient at epoch 0 \(loss = nan, lr = 0\.01\); lower the learning"),
    ("ffnn huge lr", lambda: _ffnn_fit(1e150), TrainingDiverged,
     r"^ffnn training diverged at iteration 0: after the optimizer step w\d reached .*lower the learning rate$"),
    ("ffnn non-finite loss", lambda: _ffnn_fit(0.01, target_value=math.inf), TrainingDiverged,
     r"^ffnn training diverged at iteration 0: non-finite loss inf \(lr = 0\.01\); lower the learning rate"),
    ("nan lr", lambda: _trainer("pid", math.nan), ValueError, r"^pid: learning rate must be a positive finite number"),
    ("zero lr", lambda: _ffnn_fit(0.0), ValueError, r"^ffnn: learning rate must be a positive finite number, got 0\.0"),
]


@pytest.mark.parametrize("name, run, exc_type, message", TRAIN_CASES, ids=[c[0] for c in TRAIN_CASES])
def test_training_diverges_loudly(name, run, exc_type, message):
    with pytest.raises(exc_type) as info:
        run()
    msg = one_line(str(info.value))
    assert re.search(message, msg), msg
    if exc_type is TrainingDiverged:
        assert isinstance(info.value, FloatingPointError)


def test_huge_lr_is_caught_before_anything_logs_the_weights():
    """The first step puts the weights out of TensorBoard's histogram range: the epoch raises, returns nothing."""
    trainer = _trainer("fngs", 1e150)
    with pytest.raises(TrainingDiverged):
        trainer.epoch(0)
    worst = max(float(p.detach().abs().max()) for p in trainer.parameters)
    assert worst > PARAMETER_LIMIT  # what add_histogram would have refused ("the histogram is empty")
    assert _trainer("fngs", 0.05).epoch(0)["loss"] > 0  # a sane learning rate trains


# ---------------------------------------------------------------------------------------------
# evaluation: a diverging controller is recorded, the others go on
# ---------------------------------------------------------------------------------------------
class _NanWhenJoint1Held(Controller):
    """A PD law that outputs NaN where joint 1's reference velocity is exactly zero (the coupling rollouts).

    Per batch element, as every controller acts: the evaluation runs the coupling rollouts as batch elements of
    the main one (fnn_torch.eval.evaluation.run_side_by_side)."""

    dof, dt = 2, 2e-3

    def init_state(self, batch_shape=(), dtype=F64, device="cpu"):
        return {}

    def __call__(self, state, ref, meas):
        u = 100.0 * (ref[0] - meas[0]) + 10.0 * (ref[1] - meas[1])
        held = ref[1][..., 1:] == 0
        return torch.where(held, torch.full_like(u, math.nan), u), state, {}


@pytest.fixture(scope="module")
def unlimited(two_link):
    """two_link without a torque limit: absurd gains make the state overflow instead of saturating."""
    actuators = dataclasses.replace(two_link.actuators, torque_limit=torch.full((2,), math.inf, dtype=F64))
    return Plant(robot=two_link.replace(actuators=actuators))


def _controllers(*names):
    made = {"pid": lambda: PID(kp=100.0, kd=10.0, dof=2, dt=2e-3), "wild": lambda: PID(kp=1e12, kd=1e9, dof=2, dt=2e-3),
            "wild2": lambda: PID(kp=1e13, dof=2, dt=2e-3), "held_nan": _NanWhenJoint1Held}
    return {n: made[n]() for n in names}


ROLLOUT = {"dt": 1e-3, "control_dt": 2e-3, "integrator": "semi_implicit"}
EVAL_CASES = [
    ("diverging pid", lambda p: evaluate_scenario(Scenario("case1_sine", horizon=0.1), p, _controllers("pid", "wild"),
                                                  **ROLLOUT),
     {"wild": r"^controller 'wild' diverged on scenario 'case1_sine': plant state became non-finite during control "
              r"step \d+ \(t = [\d.]+ s\), batch element 0"}),
    ("step scenario", lambda p: evaluate_scenario(Scenario("case3_step", reference={"kind": "step"}, horizon=0.1,
                                                           step=True), p, _controllers("wild", "pid"), **ROLLOUT),
     {"wild": r"^controller 'wild' diverged on scenario 'case3_step': .*control step"}),
    ("coupling rollout only", lambda p: evaluate_scenario(Scenario("case2_decoupling", horizon=0.1, coupling=True), p,
                                                          _controllers("pid", "held_nan"), **ROLLOUT),
     {"held_nan": r"^controller 'held_nan' diverged on scenario 'case2_decoupling' \(coupling rollout, joint 0 moving "
                  r"alone\): .*control step 0 \(t = 0\.0000 s\), batch element 0"}),
    ("all diverge", lambda p: evaluate_scenario(Scenario("case1_sine", horizon=0.1), p, _controllers("wild", "wild2"),
                                                **ROLLOUT),
     {"wild": r"'wild' diverged on scenario 'case1_sine'", "wild2": r"'wild2' diverged on scenario 'case1_sine'"}),
    ("robustness grid", lambda p: robustness_grid(Scenario("robustness", horizon=0.1), p, _controllers("wild", "pid"),
                                                  {"payload": [0.0, 1.0], "friction_scale": [1.0, 2.0],
                                                   "inertia_scale": [1.0]}, **ROLLOUT),
     {"wild": r"^controller 'wild' diverged on scenario 'robustness' \(grid point \{'payload': 0\.0, "
              r"'friction_scale': 1\.0, 'inertia_scale': 1\.0\}\): .*batch element 0"}),
]


@pytest.mark.parametrize("name, run, reasons", EVAL_CASES, ids=[c[0] for c in EVAL_CASES])
def test_diverging_controller_is_recorded(unlimited, name, run, reasons):
    result = run(unlimited)
    assert set(result["diverged"]) == set(reasons)
    for ctrl, pattern in reasons.items():
        assert re.search(pattern, one_line(result["diverged"][ctrl])), result["diverged"][ctrl]
    keys = {tuple(v) for v in result["controllers"].values()}
    assert len(keys) == 1, keys  # every controller reports the same metrics
    for ctrl, values in result["controllers"].items():
        assert all(len(v) == 2 for v in values.values())
        if ctrl in reasons:
            assert all(v == [None, None] for v in values.values()), values
            assert ctrl not in result.get("trajectories", {}) and ctrl not in result.get("grid", {}).get("rmse", {})
        else:
            assert all(isinstance(x, float) and math.isfinite(x) for x in values["rmse"])
            assert ctrl in result.get("trajectories", result.get("grid", {}).get("rmse"))
    assert set(finished_controllers(result)) == set(result["controllers"]) - set(reasons)
    first = next(iter(result["controllers"].values()))
    table = format_table(result, [m for m in ("rmse", "overshoot", "coupling_index") if m in first])
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if line.startswith("| ")}
    for ctrl in result["controllers"]:
        diverged_cells = rows[ctrl].count("diverged")
        assert diverged_cells == (len(rows[ctrl].split("|")) - 3 if ctrl in reasons else 0), rows[ctrl]
    for reason in result["diverged"].values():
        assert f"- {reason}" in table.splitlines()


def test_simulation_error_carries_step_time_and_batch(unlimited):
    ref = sine(time_grid(0.1, 2e-3), batch=3, dof=2)
    kp = torch.tensor([1e12, 0.0], dtype=F64)
    with pytest.raises(SimulationError) as info:
        simulate(unlimited, PID(kp=kp, dof=2, dt=2e-3), ref, integrator="semi_implicit")
    err = info.value
    assert isinstance(err.step, int) and isinstance(err.batch, int) and isinstance(err.time, float)
    assert f"control step {err.step} (t = {err.time:.4f} s), batch element {err.batch}:" in one_line(str(err))
    assert err.time == pytest.approx(float(ref.t[err.step]))


def test_no_divergence_no_diverged_key(two_link):
    result = evaluate_scenario(Scenario("case1_sine", horizon=0.05), Plant(robot=two_link), _controllers("pid"),
                               **ROLLOUT)
    assert "diverged" not in result and list(result["trajectories"]) == ["pid"]


def test_format_table_undefined_metric():
    result = {"scenario": "s", "robot": "r", "controllers": {
        "a": {"rmse": [0.1, None], "settling_time": [None, math.nan]},
        "b": {"rmse": [0.2, 0.3], "settling_time": [1.0, 2.0]}}}
    table = format_table(result, ["rmse", "settling_time"])
    rows = table.splitlines()[3:]
    assert rows[0] == "| a | **0.1** | n/a | n/a | nan |" and rows[1] == "| b | 0.2 | **0.3** | **1** | **2** |", table


# -- found by an independent probe ------------------------------------------------------------------
@pytest.mark.parametrize("text, expected", [
    ("evil: !!python/object/apply:os.system ['touch {marker}']\n", "is not a config this package wrote"),
    ("{{{: [\n", "is not a config this package wrote"),
    ("- a list\n", "holds list, not a config mapping"),
])
def test_a_damaged_run_config_is_one_line_and_runs_nothing(tmp_path, text, expected):
    from fnn_torch.run.rundir import read_run_dir
    from fnn_torch.schema import ConfigError

    marker = tmp_path / "ran"
    (tmp_path / "run" / ".hydra").mkdir(parents=True)
    (tmp_path / "run" / ".hydra" / "config.yaml").write_text(text.replace("{marker}", str(marker)))
    with pytest.raises(ConfigError, match=expected) as info:
        read_run_dir(tmp_path / "run")
    assert "\n" not in str(info.value) and not marker.exists()


def test_a_csv_header_beyond_the_csv_field_limit_is_one_line(tmp_path):
    from fnn_torch.learn.logs import LogError, load_logs

    path = tmp_path / "long.csv"
    path.write_text("# mode: torque\n" + "t," + "q" * 200_000 + "\n0,0\n")
    with pytest.raises(LogError, match=r"row 2: not a CSV header") as info:
        load_logs(path, joints=("j0",), dof=1)
    assert "\n" not in str(info.value)
