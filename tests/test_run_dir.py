"""Run directories are never clobbered, and a killed run resumes to the uninterrupted result (issue 10).

* a second writer is refused while the first holds the lock; a fresh run into a finished run dir
  is refused unless ``overwrite=true``; ``resume=true`` with another config is refused with the
  difference (``trainer.fngs.epochs`` may grow); resuming a finished run does nothing;
* kill-and-resume: training in a subprocess killed at chosen moments — inside stage 1, inside
  stage 2, and halfway through writing a checkpoint file — then resumed until done, ends with
  bitwise the weights of an uninterrupted run and TensorBoard curves without gap or duplicate;
* ``trainer.fngs.epochs=0`` trains nothing and still writes the (untrained) FN-GS checkpoint;
* evaluating an unfinished run marks it "unfinished (stage, epoch)".

A kill is made deterministic by a ``sitecustomize`` on the subprocess's path that ends the
process (``os._exit``, no clean-up: as ``kill -9``) at the N-th checkpoint write, after the
temp file got half its bytes or right after a complete write.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 600  # s per subprocess
SMOKE = ("trainer=smoke", "seed=0", "trainer.save_every=1")
KILLER = textwrap.dedent("""
    # Ends the process at the N-th checkpoint write: FNN_KILL_AT=N, FNN_KILL_HOW=midwrite|after.
    import os
    import fnn_torch.run.checkpoint as ckpt

    _n, _at, _how = [0], int(os.environ["FNN_KILL_AT"]), os.environ["FNN_KILL_HOW"]
    _save = ckpt.torch.save

    def _dying_save(obj, f, *args, **kwargs):
        _n[0] += 1
        if _n[0] == _at and _how == "midwrite":
            import io
            buf = io.BytesIO()
            _save(obj, buf, *args, **kwargs)
            f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
            f.flush()
            os._exit(137)
        _save(obj, f, *args, **kwargs)
        if _n[0] == _at:
            f.flush()
            os._exit(137)

    ckpt.torch.save = _dying_save
""")


def train(run_dir: Path, *overrides: str, kill: tuple[int, str] | None = None, tmp: Path | None = None):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    if kill is not None:
        site = tmp / "killer"
        site.mkdir(exist_ok=True)
        (site / "sitecustomize.py").write_text(KILLER)
        env["PYTHONPATH"] = os.pathsep.join([str(site), *filter(None, [env.get("PYTHONPATH")])])
        env["FNN_KILL_AT"], env["FNN_KILL_HOW"] = str(kill[0]), kill[1]
    args = [sys.executable, "train.py", *SMOKE, *overrides, f"hydra.run.dir={run_dir}"]
    return subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT)


def report(proc) -> str:
    return f"exit {proc.returncode}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"


def weights(run_dir: Path) -> dict:
    return {name: torch.load(run_dir / "checkpoints" / f"{name}.pt", weights_only=True)["state_dict"]
            for name in ("ffnn", "fngs", "pid")}


def curve(run_dir: Path, tag: str):
    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    events = acc.Scalars(tag)
    return [e.step for e in events], [e.value for e in events]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> Path:
    """One uninterrupted smoke run: what every killed-and-resumed run must end as."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    proc = train(run_dir)
    assert proc.returncode == 0, report(proc)
    return run_dir


# -- kill and resume ------------------------------------------------------------------------------
# Checkpoint writes of a smoke run with save_every=1: stage 1 saves last.pt 9 times (60 iterations,
# every 6), then ffnn.pt and last.pt; each of the 4 FN-GS epochs writes fngs.pt and last.pt; then PID.
KILLS = {
    "stage 1, after a save": [(4, "after")],
    "stage 1 mid-write, then stage 2 mid-write": [(3, "midwrite"), (10, "midwrite")],
    "stage 2 after a save, then the PID mid-write": [(14, "after"), (8, "midwrite")],
}


@pytest.mark.parametrize("kills", [k if i == 0 else pytest.param(k, marks=pytest.mark.slow)  # one in the default suite
                                   for i, k in enumerate(KILLS.values())], ids=list(KILLS))
def test_killed_runs_resume_to_the_uninterrupted_result(reference_run, tmp_path, kills):
    run_dir = tmp_path / "run"
    for i, kill in enumerate(kills):
        proc = train(run_dir, *(["resume=true"] if i else []), kill=kill, tmp=tmp_path)
        assert proc.returncode == 137, report(proc)
    final = train(run_dir, "resume=true")
    assert final.returncode == 0, report(final)
    assert "resuming" in final.stdout, report(final)
    assert not [p.name for p in (run_dir / "checkpoints").iterdir() if p.suffix != ".pt"], "orphaned temp files"
    expected, got = weights(reference_run), weights(run_dir)
    for name in expected:
        for key in expected[name]:
            assert torch.equal(expected[name][key], got[name][key]), f"{name}.pt {key} differs after the kills"
    for tag in ("ffnn/loss", "fngs/loss", "pid/loss"):
        steps, values = curve(run_dir, tag)
        ref_steps, ref_values = curve(reference_run, tag)
        assert steps == ref_steps, f"{tag}: gap or duplicate steps {steps} vs {ref_steps}"
        assert values == ref_values, tag
    assert (run_dir / "eval.md").read_text() == (reference_run / "eval.md").read_text()


# -- never clobbered --------------------------------------------------------------------------------
def test_a_second_writer_is_refused(reference_run, tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with open(run_dir / ".lock", "w") as f:  # another process holds the run dir
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        proc = train(run_dir)
    assert proc.returncode == 1, report(proc)
    assert proc.stderr.strip().startswith("error: run dir") and "in use by another process" in proc.stderr
    assert sorted(p.name for p in run_dir.iterdir()) == [".lock"], "the refused run wrote into the run dir"


def test_a_fresh_run_into_a_finished_run_dir_is_refused(reference_run, tmp_path):
    before = {p: p.stat().st_mtime_ns for p in reference_run.rglob("*") if p.is_file() and p.name != ".lock"}
    proc = train(reference_run)
    assert proc.returncode == 1, report(proc)
    assert "already holds a run" in proc.stderr and "overwrite=true" in proc.stderr, report(proc)
    after = {p: p.stat().st_mtime_ns for p in reference_run.rglob("*") if p.is_file() and p.name != ".lock"}
    assert after == before, "the refused run touched the existing run"


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_overwrite_replaces_a_run_only_when_asked(tmp_path):
    run_dir = tmp_path / "run"
    assert train(run_dir, "trainer.fngs.epochs=1", "trainer.pid.epochs=1").returncode == 0
    proc = train(run_dir, "trainer.fngs.epochs=2", "trainer.pid.epochs=1", "overwrite=true")
    assert proc.returncode == 0, report(proc)
    assert torch.load(run_dir / "checkpoints" / "fngs.pt", weights_only=True)["train_state"]["epoch"] == 2
    assert curve(run_dir, "fngs/loss")[0] == [60, 61], "the old run's events were not removed"


def test_resume_refuses_another_config_and_shows_the_difference(reference_run, tmp_path):
    proc = train(reference_run, "resume=true", "trainer.fngs.lr=0.01", "task.batch=3")
    assert proc.returncode == 1, report(proc)
    line = proc.stderr.strip()
    assert "\n" not in line and "differs from the run's in 2 key(s)" in line, line
    assert "task.batch: 2 -> 3" in line and "trainer.fngs.lr: 0.05 -> 0.01" in line, line


def test_resuming_a_finished_run_does_nothing(reference_run):
    tb_files = sorted(p.name for p in (reference_run / "tb").rglob("*") if p.is_file())
    proc = train(reference_run, "resume=true")
    assert proc.returncode == 0, report(proc)
    assert "is finished; nothing to resume" in proc.stdout, report(proc)
    assert sorted(p.name for p in (reference_run / "tb").rglob("*") if p.is_file()) == tb_files, \
        "resuming a finished run wrote TensorBoard events (a second hparams entry)"


@pytest.mark.slow  # two smoke trainings (~45 s on 2 busy cores); the refusals below stay in the default suite
def test_restart_at_trains_one_baseline_again_as_a_fresh_run_would(reference_run, tmp_path):
    """resume=true restart_at=fgs_pid with a changed baselines.fgs_pid: the FF-NN, FN-GS and PID checkpoints are
    kept byte for byte, the fuzzy PID is trained again to bitwise what a fresh run with that config trains, the
    table is redone and the run's .hydra/config.yaml says what the restarted stage trained with."""
    import shutil

    import yaml

    run_dir, change = tmp_path / "run", "baselines.fgs_pid.integral=positional"
    shutil.copytree(reference_run, run_dir)
    (run_dir / ".lock").unlink(missing_ok=True)
    kept = {n: (run_dir / "checkpoints" / f"{n}.pt").read_bytes() for n in ("ffnn", "fngs", "pid")}
    before = torch.load(run_dir / "checkpoints" / "fgs_pid.pt", weights_only=True)
    assert before["model_args"]["integral"] == "incremental"  # conf/controller/fgs_pid.yaml's form

    refused = train(run_dir, "resume=true", change)  # without restart_at the section may not change
    assert refused.returncode == 1 and "baselines.fgs_pid.integral: 'incremental' -> 'positional'" in refused.stderr

    proc = train(run_dir, "resume=true", "restart_at=fgs_pid", change)
    assert proc.returncode == 0, report(proc)
    assert "resuming" in proc.stdout and "at stage fgs_pid, epoch 0" in proc.stdout, report(proc)
    assert {n: (run_dir / "checkpoints" / f"{n}.pt").read_bytes() for n in kept} == kept
    after = torch.load(run_dir / "checkpoints" / "fgs_pid.pt", weights_only=True)
    assert after["model_args"]["integral"] == "positional"
    saved = yaml.safe_load((run_dir / ".hydra" / "config.yaml").read_text())
    assert saved["baselines"]["fgs_pid"]["integral"] == "positional" and saved["restart_at"] == "fgs_pid"

    fresh = tmp_path / "fresh"
    assert train(fresh, change).returncode == 0
    expected = torch.load(fresh / "checkpoints" / "fgs_pid.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(after["state_dict"][k], v) for k, v in expected.items())
    assert (run_dir / "eval.md").read_text() == (fresh / "eval.md").read_text()
    assert curve(run_dir, "fgs_pid/loss") == curve(fresh, "fgs_pid/loss")  # the first curve's events are gone


def test_restart_at_needs_resume_and_a_restartable_stage(reference_run, tmp_path):
    proc = train(tmp_path / "new", "restart_at=fgs_pid")
    assert proc.returncode == 1 and "give resume=true" in proc.stderr, report(proc)
    proc = train(reference_run, "resume=true", "restart_at=main")
    line = proc.stderr.strip()
    assert proc.returncode == 1 and "\n" not in line and "restart_at" in line and "fgs_pid" in line, line


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_a_stopped_run_may_resume_with_more_epochs(tmp_path):
    run_dir = tmp_path / "run"
    assert train(run_dir, "trainer.stop_after=2").returncode == 0
    proc = train(run_dir, "resume=true", "trainer.fngs.epochs=6")
    assert proc.returncode == 0, report(proc)
    assert torch.load(run_dir / "checkpoints" / "fngs.pt", weights_only=True)["train_state"]["epoch"] == 6
    assert curve(run_dir, "fngs/loss")[0] == list(range(60, 66))


# -- zero epochs, unfinished evaluation -----------------------------------------------------------------
def test_zero_fngs_epochs_writes_the_untrained_fngs(tmp_path):
    run_dir = tmp_path / "run"
    proc = train(run_dir, "trainer.fngs.epochs=0")
    assert proc.returncode == 0, report(proc)
    data = torch.load(run_dir / "checkpoints" / "fngs.pt", weights_only=True)
    assert data["train_state"]["epoch"] == 0 and data["metrics"] == {}
    from fnn_torch.control.registry import CONTROLLERS
    from fnn_torch.run.config import validate
    from fnn_torch.run.experiment import build_experiment

    exp = build_experiment(validate(data["config"]))
    _, untrained = CONTROLLERS["fnn"].build(data["config"]["controller"], exp.nominal, exp.plant, exp.timing, None)
    assert all(torch.equal(untrained.state_dict()[k], v) for k, v in data["state_dict"].items())
    assert "| fnn |" in (run_dir / "eval.md").read_text()


def test_evaluating_an_unfinished_run_says_so(tmp_path):
    run_dir, out = tmp_path / "run", tmp_path / "eval"
    assert train(run_dir, "trainer.stop_after=2").returncode == 0
    proc = subprocess.run([sys.executable, "evaluate.py", f"run_dir={run_dir}", "horizon=0.2", "dt=0.002",
                           f"hydra.run.dir={out}"], cwd=REPO, capture_output=True, text=True, timeout=TIMEOUT)
    assert proc.returncode == 0, report(proc)
    assert "unfinished (stage main, epoch 2)" in proc.stdout, report(proc)
    assert "unfinished (stage main, epoch 2)" in (out / "report.md").read_text()
    assert "| pid |" not in (out / "report.md").read_text(), "the PID baseline was never trained"
