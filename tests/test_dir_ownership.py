"""Every script owns its directory (issue 23, "Lost." and "Paths."), and a kill leaves no half an evaluation.

* Each output dir carries ``.fnn_torch.json`` naming the script that made it; a script refuses, in
  one line naming the owner, a non-empty dir another script made (a dir made before the marker: by
  its layout) or that no script made, and nothing of that dir changes (bytes and mtimes);
* the working directory, the source tree, and a config value that would rename or move a templated
  run dir (``experiment_name=../../..``) are refused; an explicit path outside outputs/ is allowed;
* ``evaluate.py`` killed (SIGKILL, ``FNN_TORCH_TEST_KILL_AT=<point>``) at every named point leaves a
  complete evaluation or none (no report.md), and the rerun ends as an uninterrupted evaluation.

The table of refusals runs in-process through ``claim_dir`` (what ``checked_config`` calls); a few
cases run the real scripts. Subprocesses take 4-5 s each (imports), a tiny training ~25 s and an
evaluation ~12 s on 2 cores: the default suite keeps four short subprocesses, the rest is ``slow``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

from fnn_torch.run.rundir import (
    MARKER,
    SCRIPTS,
    RunDirError,
    check_dir_names,
    check_owner,
    claim_dir,
    clear_outputs,
    legacy_owner,
    mark_dir,
    removed_if_left_empty,
)
from fnn_torch.schema import ConfigError

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "fnn_torch"
TIMEOUT = 600  # s per subprocess
TINY_TRAIN = ("trainer=smoke", "seed=0", "trainer.ffnn.iterations=6", "trainer.fngs.epochs=1", "trainer.pid.epochs=0")
SHORT_EVAL = ("horizon=0.05", "optimal=null", "check_convergence=false")


def run(script: str, *args: str, cwd: Path = REPO, kill_at: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("HYDRA_FULL_ERROR", "FNN_TORCH_TEST_KILL_AT")}
    if kill_at is not None:
        env["FNN_TORCH_TEST_KILL_AT"] = kill_at
    return subprocess.run([sys.executable, str(REPO / script), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=TIMEOUT)


def report(proc) -> str:
    return f"exit {proc.returncode}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"


def one_line_error(proc) -> str:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1 and lines[0].startswith("error: "), report(proc)
    return lines[0]


def snapshot(path: Path) -> dict:
    """Every file and dir under ``path``: (bytes, mtime) of files, None for dirs (``.lock`` left out)."""
    return {p.relative_to(path): (p.read_bytes(), p.stat().st_mtime_ns) if p.is_file() else None
            for p in sorted(path.rglob("*")) if p.name != ".lock"}


def tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


# What each script leaves in its dir (enough to be recognised by its layout without a marker).
LAYOUTS = {
    "train": {"checkpoints/ffnn.pt": b"weights", ".hydra/config.yaml": b"trainer: {}\nseed: 0\n", "eval.md": b"|"},
    "evaluate": {"report.md": b"# report\n", "metrics.json": b"{}", ".hydra/config.yaml": b"run_dir: x\n"},
    "identify": {"identification.json": b"{}", "report.md": b"# id\n", "arm.urdf": b"<robot/>"},
    "export": {"manifest.json": b"{}", "params.npz": b"npz", "controller.py": b"# step\n"},
}


def made_by(path: Path, script: str, marker: bool = True) -> Path:
    for name, data in LAYOUTS[script].items():
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_bytes(data)
    if marker:
        assert mark_dir(path, script)
    return path


# -- ownership, in-process ------------------------------------------------------------------------------
@pytest.mark.parametrize("marker", [True, False], ids=["marked", "made before markers"])
@pytest.mark.parametrize("owner", SCRIPTS)
def test_a_script_refuses_the_dir_of_another_and_changes_nothing(tmp_path, owner, marker):
    for script in SCRIPTS:
        path = made_by(tmp_path / f"{owner}-{script}", owner, marker)
        before = snapshot(path)
        if script == owner:
            claim_dir(path, script)  # its own: allowed (and a dir made before markers gets one)
            assert json.loads((path / MARKER).read_text())["script"] == owner
            continue
        with pytest.raises(RunDirError) as err:
            claim_dir(path, script)
        message = str(err.value)
        assert "\n" not in message and f"belongs to {owner}.py" in message and f"{script}.py writes only" in message
        assert (f"its {MARKER}" if marker else "it holds") in message, message
        assert snapshot(path) == before, f"{script} changed {owner}'s dir"


def test_layouts_made_before_markers_name_their_script(tmp_path):
    """An independent table of what each script writes; identify's report.md does not make it an evaluation."""
    cases = {("checkpoints/",): "train", ("eval.md",): "train", (".hydra/config.yaml:trainer",): "train",
             (".hydra/config.yaml:identify",): "identify", (".hydra/config.yaml:run_dir",): "evaluate",
             ("report.md", "identification.json"): "identify", ("report.md",): "evaluate",
             ("metrics.csv",): "evaluate", ("manifest.json", "params.npz"): "export",
             ("notes.txt",): None, (".hydra/config.yaml:other",): None}
    for i, (entries, expected) in enumerate(cases.items()):
        path = tmp_path / str(i)
        path.mkdir()
        for entry in entries:
            name, _, key = entry.partition(":")
            target = path / name.rstrip("/")
            if name.endswith("/"):
                target.mkdir(parents=True)
            else:
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(f"{key}: 1\n" if key else "x")
        found = legacy_owner(path)
        assert (found[0] if found else None) == expected, entries


def test_new_empty_and_unknown_dirs(tmp_path):
    assert check_owner(tmp_path / "new", "train") is None and not (tmp_path / "new").exists()
    (tmp_path / "locked").mkdir()
    (tmp_path / "locked" / ".lock").write_text("123\n")  # a killed run's lock only: a new dir
    claim_dir(tmp_path / "locked", "evaluate")
    assert json.loads((tmp_path / "locked" / MARKER).read_text())["script"] == "evaluate"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("my notes\n")
    with pytest.raises(RunDirError, match=r"is not empty and no fnn_torch script made it \(it holds notes.txt\); "
                                          r"train.py writes only into"):
        claim_dir(mine, "train")
    assert tree(mine) == ["notes.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunDirError, match="is a file, not a directory"):
        claim_dir(tmp_path / "file", "identify")
    (tmp_path / "edited").mkdir()
    (tmp_path / "edited" / MARKER).write_text("[1, 2]")
    with pytest.raises(RunDirError, match="does not name its script"):
        claim_dir(tmp_path / "edited", "train")


@pytest.mark.parametrize("owner", SCRIPTS)
def test_a_forged_marker_that_contradicts_the_layout_is_refused(tmp_path, owner):
    """A train run (checkpoints/) with a marker naming evaluate, and the like for every script: a forged or copied
    marker never lets another script write there (evaluate.py overwrite=true would clear the run)."""
    for script in SCRIPTS:
        if script == owner:
            continue
        path = made_by(tmp_path / f"{owner}-as-{script}", owner, marker=False)
        (path / MARKER).write_text(json.dumps({"script": script}))
        before = snapshot(path)
        with pytest.raises(RunDirError) as err:
            claim_dir(path, script)
        message = str(err.value)
        assert "\n" not in message and f"has a {MARKER} naming {script}.py, but it holds" in message, message
        assert f"which {owner}.py writes (the marker was edited or copied)" in message, message
        assert snapshot(path) == before


def test_the_marker_is_written_once_and_atomically(tmp_path):
    assert mark_dir(tmp_path, "train") and not mark_dir(tmp_path, "evaluate")  # the second claim loses
    data = json.loads((tmp_path / MARKER).read_text())
    assert data["script"] == "train" and set(data) == {"script", "version", "created"}
    assert tree(tmp_path) == [MARKER], "temp file left behind"
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / MARKER).stat().st_mode & 0o777 == 0o666 & ~umask


def test_the_working_directory_and_the_source_tree_are_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    checkout = tmp_path / "checkout"  # another copy of the project
    checkout.mkdir()
    (checkout / "pyproject.toml").write_text('[project]\nname = "fnn_torch"\n')
    installed = tmp_path / "site"
    (installed / "fnn_torch").mkdir(parents=True)
    (installed / "fnn_torch" / "__init__.py").write_text("")
    refused = {tmp_path: "is the working directory", Path("."): "is the working directory",
               PACKAGE: "inside the fnn_torch package", PACKAGE / "run" / "new": "inside the fnn_torch package",
               REPO: "holds the fnn_torch source tree", REPO.parent: "holds the fnn_torch source tree",
               Path("/"): "holds the fnn_torch source tree", checkout: "holds the fnn_torch source tree",
               installed: "holds the fnn_torch source tree"}
    for path, why in refused.items():
        for script in SCRIPTS:
            with pytest.raises(RunDirError, match=why):
                claim_dir(path, script, key="out" if script == "export" else "hydra.run.dir")
    assert not (PACKAGE / "run" / "new").exists() and not list(tmp_path.glob(f"*/{MARKER}"))
    elsewhere = tmp_path / "runs" / "arm1"  # a path the user chose, outside outputs/: theirs
    claim_dir(elsewhere, "train")
    assert (elsewhere / MARKER).is_file()
    assert check_owner(REPO / "outputs" / "train" / f"new-{tmp_path.name}", "train") is None  # the repo's outputs/


def _templates() -> dict[str, str]:
    """hydra.run.dir and the sweep's subdir as the conf files write them (read as text, not through Hydra)."""
    out = {}
    for script in ("train", "evaluate", "identify"):
        hydra = yaml.safe_load((REPO / "conf" / f"{script}.yaml").read_text())["hydra"]
        out[script] = hydra["run"]["dir"]
        if "sweep" in hydra:
            out[f"{script} -m"] = hydra["sweep"]["dir"] + "/" + hydra["sweep"]["subdir"]
    return out


# a value for a name in a run dir -> whether it is a plain name (accepted)
NAMES = {"paper_simulation": True, "arm-1.v2": True, "UR5e_2": True, "../../..": False, "..": False, ".": False,
         "a/b": False, "a b": False, "": False, "x/../../..": False, "é": False, "a..b": False, "~": False,
         "-..-": False}


def _filled(template: str, cfg: dict) -> str:
    name = cfg["robot"]["name"]
    out = template.replace("${robot_dir:${robot.name}}", Path(name).stem if name.endswith(".urdf") else name)
    out = out.replace("${experiment_name}", cfg["experiment_name"]).replace("${seed}", "0")
    return re.sub(r"\$\{(now:[^}]*|hydra.job.num)\}", "T", out)


@pytest.mark.parametrize("value", list(NAMES))
def test_a_templated_run_dir_never_leaves_outputs(value):
    """A value that fills a template is accepted iff it is a plain name, else refused naming its key; an
    accepted one keeps the run dir, normalised by os.path, under outputs/ at the template's own depth."""
    cases = (("experiment_name", {"experiment_name": value, "robot": {"name": "two_link"}}, NAMES[value]),
             ("robot.name", {"experiment_name": "x", "robot": {"name": value}}, NAMES[value]),
             ("robot.name", {"experiment_name": "x", "robot": {"name": f"/arms/{value}.urdf"}}, None))
    for script, template in _templates().items():
        for key, cfg, plain in cases:
            if f"${{{key}}}" not in template:
                continue
            filled = _filled(template, cfg)
            try:
                check_dir_names({**cfg, "seed": 0}, template)
            except ConfigError as err:
                assert plain is not True, f"{script}: {key}={value!r} refused: {err}"
                assert str(err).startswith(f"config key {key} is ") and "allowed: letters, digits" in str(err)
                assert "\n" not in str(err)
                continue
            assert plain is not False, f"{script}: {key}={value!r} accepted"
            parts = os.path.normpath(filled).split(os.sep)
            assert parts[0] == "outputs" and len(parts) == filled.count("/") + 1, f"{script}: {key}={value!r}: {filled}"


# -- a refused start leaves nothing ------------------------------------------------------------------
def test_a_refused_claim_leaves_no_marker_and_no_dirs(tmp_path):
    made = tmp_path / "outputs" / "train" / "two_link-.." / ".." / ".." / "T"  # as Hydra made it
    made.mkdir(parents=True)
    with pytest.raises(RunDirError), removed_if_left_empty(made, top=tmp_path):
        claim_dir(made, "train")
        raise RunDirError("refused after the claim")
    assert tree(tmp_path) == [], tree(tmp_path)
    held = tmp_path / "held"  # another process holds its lock: our marker goes, its lock stays
    held.mkdir()
    (held / ".lock").write_text("1\n")
    with pytest.raises(RunDirError), removed_if_left_empty(held, top=tmp_path):
        claim_dir(held, "train")
        raise RunDirError("in use")
    assert tree(held) == [".lock"]


# -- the real scripts ------------------------------------------------------------------------------
def test_evaluate_into_a_train_run_dir_is_refused_and_the_run_is_unchanged(tmp_path):
    """"Lost." evaluate.py hydra.run.dir=<train run> overwrote the run's .hydra/config.yaml."""
    run_dir = made_by(tmp_path / "run", "train")
    before = snapshot(run_dir)
    line = one_line_error(run("evaluate.py", f"run_dir={run_dir}", f"hydra.run.dir={run_dir}"))
    assert f"hydra.run.dir {run_dir} belongs to train.py" in line and "evaluate.py writes only" in line, line
    assert snapshot(run_dir) == before


def test_an_empty_run_dir_setting_is_refused_and_the_working_directory_untouched(tmp_path):
    """"Paths." hydra.run.dir= wrote a whole run into the working directory."""
    (tmp_path / "mine.txt").write_text("x")
    line = one_line_error(run("train.py", "trainer=smoke", "hydra.run.dir=", cwd=tmp_path))
    assert f"hydra.run.dir {tmp_path} is the working directory" in line, line
    assert tree(tmp_path) == ["mine.txt"]


def test_a_config_value_cannot_move_the_run_out_of_outputs(tmp_path):
    """"Paths." experiment_name=../../.. escaped outputs/ (and Hydra's dirs for it are removed again)."""
    line = one_line_error(run("train.py", "trainer=smoke", "experiment_name=../../..", cwd=tmp_path))
    assert line.startswith("error: config key experiment_name is '../../..', which names an output directory; "
                           "allowed: letters, digits, '.', '_' and '-', not '..'"), line
    assert tree(tmp_path) == [], tree(tmp_path)


WRITE_OUTPUTS = textwrap.dedent("""
    import sys
    from pathlib import Path
    from fnn_torch.eval.report import write_outputs
    write_outputs(Path(sys.argv[1]), {"rmse": [1.0, float("nan")]}, [["metric", "j0"], ["rmse", 1.0]], ["# report"])
""")


def test_a_kill_while_writing_the_outputs_leaves_no_evaluation_and_a_clean_rerun(tmp_path):
    """The short kill case: SIGKILL with report.md's temp file written, then the rerun's clean-up and write."""
    out = made_by(tmp_path / "eval", "evaluate", marker=True)
    (out / "figures").mkdir()
    (out / "figures" / "stale.png").write_bytes(b"png")
    (out / "report.md").unlink()  # an evaluation killed earlier: figures and metrics, no report
    env = {**os.environ, "FNN_TORCH_TEST_KILL_AT": "evaluate:report.md"}
    proc = subprocess.run([sys.executable, "-c", WRITE_OUTPUTS, str(out)], env=env, capture_output=True, text=True,
                          timeout=TIMEOUT)
    assert proc.returncode == -signal.SIGKILL, report(proc)
    assert not (out / "report.md").exists(), "a killed evaluation looks complete"
    assert json.loads((out / "metrics.json").read_text()) == {"rmse": [1.0, None]}  # renamed whole, never half
    assert [p.name for p in out.glob(".report.md.*.tmp")], "the kill point is not where the temp file is written"
    clear_outputs(out, "evaluate")
    assert tree(out) == [MARKER], tree(out)
    from fnn_torch.eval.report import write_outputs

    write_outputs(out, {"rmse": [1.0]}, [["rmse", 1.0]], ["# report"])
    assert tree(out) == sorted([MARKER, "metrics.csv", "metrics.json", "report.md"])
    assert (out / "metrics.csv").read_bytes() == b"rmse,1.0\r\n" and (out / "report.md").read_text() == "# report"


# -- slow: a real training run, a real identification, evaluate.py killed at every point ---------------
@pytest.fixture(scope="module")
def train_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("train") / "run"
    proc = run("train.py", *TINY_TRAIN, f"hydra.run.dir={run_dir}")
    assert proc.returncode == 0, report(proc)
    assert json.loads((run_dir / MARKER).read_text())["script"] == "train"
    return run_dir


@pytest.mark.slow
@pytest.mark.parametrize("script", ["evaluate.py", "identify.py"])
def test_evaluate_and_identify_into_a_real_train_run_are_refused(train_run, tmp_path, script):
    before = snapshot(train_run)
    args = [f"run_dir={train_run}"] if script == "evaluate.py" else ["data=/no/such/logs", "robot=two_link"]
    line = one_line_error(run(script, *args, f"hydra.run.dir={train_run}"))
    assert f"belongs to train.py (its {MARKER})" in line and f"{script} writes only" in line, line
    assert snapshot(train_run) == before
    if script == "evaluate.py":  # the run can still be evaluated
        proc = run("evaluate.py", f"run_dir={train_run}", *SHORT_EVAL, f"hydra.run.dir={tmp_path / 'eval'}")
        assert proc.returncode == 0 and (tmp_path / "eval" / "report.md").is_file(), report(proc)
        assert json.loads((tmp_path / "eval" / MARKER).read_text())["script"] == "evaluate"


@pytest.mark.slow
def test_train_into_a_real_identify_run_is_refused(tmp_path):
    logs = tmp_path / "logs"
    proc = subprocess.run([sys.executable, "examples/make_logs.py", "--robot", "one_link", "--plant", "torque",
                           "--runs", "1", "--seconds", "4", "--out", str(logs)], cwd=REPO, capture_output=True,
                          text=True, timeout=TIMEOUT)
    assert proc.returncode == 0, report(proc)
    out = tmp_path / "identify"
    proc = run("identify.py", f"data={logs}", "robot=one_link", "plant=torque", f"hydra.run.dir={out}")
    assert proc.returncode == 0, report(proc)
    before = snapshot(out)
    line = one_line_error(run("train.py", *TINY_TRAIN, f"hydra.run.dir={out}"))
    assert f"belongs to identify.py (its {MARKER})" in line and "train.py writes only" in line, line
    assert snapshot(out) == before


@pytest.mark.slow
def test_a_run_made_before_markers_resumes_and_evaluates_but_is_not_evaluated_into(train_run, tmp_path):
    import shutil

    legacy = tmp_path / "legacy"
    shutil.copytree(train_run, legacy)
    (legacy / MARKER).unlink()
    before = snapshot(legacy)
    line = one_line_error(run("evaluate.py", f"run_dir={legacy}", f"hydra.run.dir={legacy}"))
    assert "belongs to train.py (it holds checkpoints/)" in line, line
    assert snapshot(legacy) == before
    proc = run("train.py", *TINY_TRAIN, "resume=true", f"hydra.run.dir={legacy}")
    assert proc.returncode == 0 and "nothing to resume" in proc.stdout, report(proc)
    assert json.loads((legacy / MARKER).read_text())["script"] == "train"  # adopted


PATHS = {  # (script, overrides, cwd is tmp, the error's start)
    "experiment_name beyond outputs/": ("train.py", ["trainer=smoke", "experiment_name=../../../.."],
                                        "error: config key experiment_name is '../../../..'"),
    "hydra.run.dir=.": ("train.py", ["trainer=smoke", "hydra.run.dir=."], "is the working directory"),
    "identify, empty hydra.run.dir": ("identify.py", ["data=/no/logs", "hydra.run.dir="], "is the working directory"),
    "evaluate, empty hydra.run.dir": ("evaluate.py", ["run_dir=/no/run", "hydra.run.dir="],
                                      "is the working directory"),
    "a URDF whose name is not plain": ("identify.py", ["data=/no/logs", "robot=urdf", "robot.name=/arms/a b.urdf"],
                                       "error: config key robot.name is '/arms/a b.urdf' (the directory's name: "
                                       "'a b')"),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(PATHS))
def test_paths_are_refused_and_leave_nothing(tmp_path, case):
    script, overrides, expected = PATHS[case]
    line = one_line_error(run(script, *overrides, cwd=tmp_path))
    assert expected in line, line
    assert tree(tmp_path) == [], tree(tmp_path)


@pytest.mark.slow
def test_the_source_tree_is_refused_by_the_scripts(tmp_path):
    line = one_line_error(run("evaluate.py", "run_dir=/no/run", f"hydra.run.dir={REPO}", cwd=tmp_path))
    assert "holds the fnn_torch source tree" in line, line
    assert not (REPO / MARKER).exists() and not (REPO / ".hydra").exists() and not (REPO / "tb").exists()


# Where evaluate.py can be killed (FNN_TORCH_TEST_KILL_AT): after the claim, after the earlier outputs were
# removed, with figures and tb/ written, with each output's temp file written but not renamed.
KILL_POINTS = ["evaluate:claimed", "evaluate:cleared", "evaluate:outputs", "evaluate:metrics.json",
               "evaluate:metrics.csv", "evaluate:report.md"]


@pytest.fixture(scope="module")
def reference_eval(train_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "eval"
    proc = run("evaluate.py", f"run_dir={train_run}", *SHORT_EVAL, f"hydra.run.dir={out}")
    assert proc.returncode == 0, report(proc)
    return out


def assert_same_evaluation(out: Path, reference: Path) -> None:
    for name in ("metrics.json", "metrics.csv", "report.md"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    figures = [sorted(p.name for p in (d / "figures").iterdir()) for d in (out, reference)]
    assert figures[0] == figures[1], figures
    assert len(list((out / "tb").glob("events.out.tfevents.*"))) == 1, "the killed run's events are still there"
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")], "orphaned temp files"


@pytest.mark.slow
@pytest.mark.parametrize("point", KILL_POINTS)
def test_evaluate_killed_at_any_point_leaves_no_evaluation_and_reruns_clean(train_run, reference_eval, tmp_path,
                                                                            point):
    out = tmp_path / "eval"
    args = (f"run_dir={train_run}", *SHORT_EVAL, f"hydra.run.dir={out}")
    killed = run("evaluate.py", *args, kill_at=point)
    assert killed.returncode == -signal.SIGKILL, report(killed)
    assert not (out / "report.md").exists(), f"killed at {point}, the evaluation looks complete"
    for name in ("metrics.json", ".hydra/config.yaml"):  # what is there is whole
        if (out / name).exists():
            (json.loads if name.endswith(".json") else yaml.safe_load)((out / name).read_text())
    again = run("evaluate.py", *args)
    assert again.returncode == 0, report(again)
    assert_same_evaluation(out, reference_eval)


@pytest.mark.slow
def test_an_overwrite_killed_midway_leaves_no_evaluation(train_run, reference_eval, tmp_path):
    out = tmp_path / "eval"
    args = (f"run_dir={train_run}", *SHORT_EVAL, f"hydra.run.dir={out}")
    assert run("evaluate.py", *args).returncode == 0
    (out / "figures" / "from_another_scenario.png").write_bytes(b"png")
    killed = run("evaluate.py", *args, "overwrite=true", kill_at="evaluate:metrics.csv")
    assert killed.returncode == -signal.SIGKILL, report(killed)
    assert not (out / "report.md").exists(), "the old report.md stands beside the new metrics"
    again = run("evaluate.py", *args)  # no evaluation there any more: no overwrite=true needed
    assert again.returncode == 0, report(again)
    assert_same_evaluation(out, reference_eval)
