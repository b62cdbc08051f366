"""An export checks itself (issue 23): load() refuses an edited or damaged export dir, step() never returns a
non-finite u, an unfinished run is exported only when asked, and the export dir is placed atomically.

Every failure of issue 23's "Export trusts its own directory" has a case here that reproduces it and now
gets a one-line refusal: q = 1e300 (finite input, non-finite output; the torch controller gives NaN
too), NaN gains in params.npz, the manifest's dt edited 0.002 → 0.001, dof edited to 1, flags stored as
floats, an unfinished run, two concurrent exports into one dir. The concurrent exports and the kill -9
table run in real processes (forked from this one, so no interpreter start-up): a barrier holds both
exporters at the rename, a SIGKILL (``FNN_TORCH_TEST_KILL_AT``) stops one at a named point.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import multiprocessing
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_export import ROOT, fake_run, fnn, perturbed, pid, robot, save_last, save_modules

from fnn_torch.control.ffnn import FFNN
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.fuzzy_pid import FuzzyGainPID
from fnn_torch.run import export as ex
from fnn_torch.run.export import ExportError, controller_parameters, export_controller, export_run, load_exported

FORK = multiprocessing.get_context("fork")
KILL = "FNN_TORCH_TEST_KILL_AT"


def one_line(message: str) -> str:
    assert "\n" not in message.strip(), message
    return message


def export_pid(out: Path, seed: int = 0, **kw) -> Path:
    return export_controller(pid("two_link", "servo", seed=seed), robot("two_link"), "servo", out, **kw)


def snapshot(directory: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def edit_params(out: Path, rehash: bool = True, **changes) -> None:
    """Rewrite params.npz with ``changes`` (None removes an array); ``rehash``: update the manifest's sha256,
    as an editor who knows the format would (so that the check behind the hash is the one tested)."""
    with np.load(out / "params.npz") as data:
        arrays = {k: data[k] for k in data.files}
    for name, value in changes.items():
        if value is None:
            arrays.pop(name)
        else:
            arrays[name] = value(arrays[name]) if callable(value) else value
    np.savez(out / "params.npz", **arrays)
    if rehash:
        manifest = json.loads((out / "manifest.json").read_text())
        manifest["sha256"]["params.npz"] = hashlib.sha256((out / "params.npz").read_bytes()).hexdigest()
        (out / "manifest.json").write_text(json.dumps(manifest))


def edit_manifest(out: Path, **changes) -> None:
    manifest = json.loads((out / "manifest.json").read_text())
    manifest.update(changes)
    (out / "manifest.json").write_text(json.dumps(manifest))


def with_nan(a):
    a = a.copy()
    a[0, 1] = np.nan
    return a


def with_value(index, value):
    def edit(a):
        a = a.copy()
        a[index] = value
        return a
    return edit


def objects(_):
    return np.array([{"payload": 1}], dtype=object)  # needs pickle to load: must never be loaded


# (edit of a fresh PID export, text the one-line refusal must contain: the file, the field, found, expected)
TAMPERED = {
    "nan_gain_stale_hash": (lambda o: edit_params(o, rehash=False, pid_gains=with_nan),
                            r"params\.npz: sha256 is [0-9a-f]{16}\.\.\., expected [0-9a-f]{16}\.\.\. "
                            r"\(.*manifest\.json: params\.npz\)"),
    "nan_gain": (lambda o: edit_params(o, pid_gains=with_nan), r"params\.npz: pid_gains\[0, 1\] is nan, expected a "
                 "finite number"),
    "dt_edited": (lambda o: edit_manifest(o, dt=0.001), r"manifest\.json: dt is 0\.001, expected 0\.002, the value "
                  "params.npz steps with"),
    "dof_edited": (lambda o: edit_manifest(o, dof=1), r"manifest\.json: dof is 1, expected 2, the joints params\.npz "
                   r"holds"),
    "flags_as_floats": (lambda o: edit_params(o, flags=lambda a: a.astype(np.float64)),
                        r"params\.npz: the dtype of flags is float64, expected int64"),
    "unknown_flag": (lambda o: edit_params(o, flags=with_value(3, 7)), r"params\.npz: flags\[3\] is 7, expected 2, as "
                     "manifest.json describes the controller"),
    "feedback_off": (lambda o: edit_params(o, flags=with_value(3, 0)), r"params\.npz: flags\[3\] is 0, expected 2"),
    "position_feedforward_off": (lambda o: edit_params(o, flags=with_value(6, 0)), r"params\.npz: flags\[6\] is 0, "
                                 "expected 1"),
    "unknown_feedback": (lambda o: edit_manifest(o, feedback="lqr"), r"manifest\.json: feedback is 'lqr', expected "
                         r"one of 'none', 'fngs', 'pid', 'fgs_pid'"),
    "integral_limit_edited": (lambda o: edit_manifest(o, integral_limit=1.0), r"manifest\.json: integral_limit is "
                              r"1\.0, expected 0\.002"),
    "controller_py_edited": (lambda o: (o / "controller.py").write_text((o / "controller.py").read_text() + "#\n"),
                             r"controller\.py: sha256 is"),
    "wrong_shape": (lambda o: edit_params(o, pid_gains=np.zeros((3, 3))), r"params\.npz: the shape of pid_gains is "
                    r"\(3, 3\), expected \(3, 2\) for dof = 2"),
    "extra_array": (lambda o: edit_params(o, evil=np.zeros(1)), r"params\.npz: the set of arrays is .*evil"),
    "missing_array": (lambda o: edit_params(o, gravity=None), r"params\.npz: the set of arrays is"),
    "object_array": (lambda o: edit_params(o, mass=objects), r"params\.npz cannot be read as plain arrays"),
    "parent_out_of_range": (lambda o: edit_params(o, parents=with_value(1, 5)), r"params\.npz: parents\[1\] is 5, "
                            r"expected -1 <= parents\[i\] < i"),
    "coordinate_out_of_range": (lambda o: edit_params(o, coordinate=with_value(0, 2)), r"params\.npz: coordinate\[0\] "
                                r"is 2, expected a joint index 0\.\.1"),
    "zero_dt": (lambda o: edit_params(o, scalars=with_value(0, 0.0)), r"params\.npz: scalars \(dt, integral limit, "
                r"output limit\) is \(0\.0, 0\.002, 0\.0\), expected 0 < dt < inf"),
    "manifest_not_json": (lambda o: (o / "manifest.json").write_text("{"), r"manifest\.json cannot be read as JSON"),
    "old_format_version": (lambda o: edit_manifest(o, format_version=1), r"manifest\.json: format_version is 1, "
                           r"expected 2"),
    "params_missing": (lambda o: (o / "params.npz").unlink(), r"params\.npz is missing"),
    # re-hashed edits of what the manifest says or of values the math needs (the probe's silent-wrong cases)
    "negative_gain": (lambda o: edit_params(o, pid_gains=with_value((2, 0), -0.1)), r"params\.npz: pid_gains\[2, 0\] "
                      r"is -0\.1, expected a gain >= 0"),
    "negative_mass": (lambda o: edit_params(o, mass=with_value(0, -1.0)), r"params\.npz: mass\[0\] is -1\.0, "
                      r"expected a mass >= 0"),
    "kind_swapped": (lambda o: edit_manifest(o, kind="fnn"), r"manifest\.json: kind is 'fnn', expected 'pid', the "
                     r"controller params\.npz holds"),
    "controller_swapped": (lambda o: edit_manifest(o, controller="fgs_pid"), r"manifest\.json: controller is "
                           r"'fgs_pid', expected 'pid' \(its kind\)"),
    "mode_edited": (lambda o: edit_manifest(o, mode="torque"), r"manifest\.json: u_units is \['rad \(position "
                    r"command\)', 'rad \(position command\)'\], expected \['N m', 'N m'\] for mode 'torque'"),
    "joint_names_repeated": (lambda o: edit_manifest(o, joint_names=["joint1", "joint1"]), r"manifest\.json: "
                             r"joint_names is \['joint1', 'joint1'\], expected distinct non-empty names"),
}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    out = export_pid(tmp_path_factory.mktemp("pristine") / "pid")
    return out, snapshot(out)


@pytest.fixture
def fresh(pristine, tmp_path):
    """A copy of one PID export (servo two_link, integral limit 2e-3) to edit."""
    out = tmp_path / "pid"
    out.mkdir()
    for name, data in pristine[1].items():
        (out / name).write_bytes(data)
    return out


def test_manifest_holds_the_hashes_and_load_passes(fresh):
    manifest = json.loads((fresh / "manifest.json").read_text())
    assert manifest["format_version"] == 2
    assert manifest["sha256"] == {f: hashlib.sha256((fresh / f).read_bytes()).hexdigest()
                                  for f in ("params.npz", "controller.py")}
    ctrl = load_exported(fresh)
    with np.load(fresh / "params.npz") as data:
        assert ctrl.dt == data["scalars"][0] == manifest["dt"] == 0.002


@pytest.mark.parametrize("case", list(TAMPERED))
def test_tampered_export_is_refused_at_load(case, fresh):
    edit, expected = TAMPERED[case]
    edit(fresh)
    with pytest.raises(ExportError) as info:
        load_exported(fresh)
    message = one_line(str(info.value))
    assert re.search(expected, message), message
    assert message.startswith(str(fresh)), message  # names the file
    if "sha256" not in expected and "cannot be read" not in expected and "missing" not in expected:
        assert "the export was edited or damaged after export.py wrote it (export it again)" in message


def test_robot_side_load_raises_its_own_error(fresh):
    """controller.load() on the robot (no fnn_torch): the runtime's ExportIntegrityError, a ValueError."""
    edit_manifest(fresh, dt=0.001)
    code = (f"import sys; sys.path.insert(0, {str(fresh)!r}); import controller\n"
            "try:\n    controller.load()\nexcept controller.ExportIntegrityError as exc:\n"
            "    assert isinstance(exc, ValueError); print(exc); sys.exit(3)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=fresh, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    assert "manifest.json: dt is 0.001, expected 0.002" in one_line(proc.stdout)


def test_the_integral_advances_by_the_checked_dt(fresh):
    """One source of truth: ctrl.dt is what ∫e advances by (e dt per call, the PID's clamp at 2e-3 not reached)."""
    ctrl = load_exported(fresh)
    q, q_ref = np.array([0.1, -0.2]), np.array([0.15, -0.1])
    ctrl.step(q, np.zeros(2), q_ref, np.zeros(2), np.zeros(2))
    ctrl.step(q, np.zeros(2), q_ref, np.zeros(2), np.zeros(2))
    assert np.allclose(ctrl.integral, 2 * (q_ref - q) * 0.002, rtol=0, atol=1e-15)


# the same for the FN-GS's and the fuzzy PID's values (an export of each, edited and re-hashed)
TAMPERED_PARTS = {
    "fngs_negative_width": ("fnn", lambda o: edit_params(o, widths=with_value((1, 0, 2), -0.3)),
                            r"params\.npz: widths\[1, 0, 2\] is -0\.3, expected a width > 0"),
    "fngs_zero_scale": ("fnn", lambda o: edit_params(o, scales=with_value((0, 1), 0.0)),
                        r"params\.npz: scales\[0, 1\] is 0\.0, expected a scale > 0"),
    "fngs_kv_above_cap": ("fnn", lambda o: edit_params(o, rule_gains=with_value((0, 2, 4), 1e3)),
                          r"params\.npz: rule_gains\[0, 2, 4\] is 1000\.0, expected k_v <= kv_max = "),
    "ffnn_hidden_edited": ("fnn", lambda o: edit_manifest(o, ffnn={**json.loads((o / "manifest.json").read_text())
                                                                   ["ffnn"], "hidden": 3}),
                           r"manifest\.json: ffnn\.hidden is 3, expected 4, the hidden units params\.npz holds"),
    "fgs_kd_min_zero": ("fgs_pid", lambda o: edit_params(o, fgs_ranges=with_value((2, 1), 0.0)),
                        r"params\.npz: fgs_ranges\[2, 1\] is 0\.0, expected K_p,min >= 0, K_p,max >= K_p,min, "
                        r"K_d,min > 0"),
    "fgs_table_edited": ("fgs_pid", lambda o: edit_params(o, fgs_tables=with_value((2, 3, 3), 9.0)),
                         r"params\.npz: fgs_tables\[2, 3, 3\] is 9\.0, expected 0 or 1 in the K_p and K_d rule "
                         r"tables, 2\.\.5 in the alpha table"),
}


@pytest.fixture(scope="module")
def part_exports(tmp_path_factory):
    root = tmp_path_factory.mktemp("parts")
    fgs = FuzzyGainPID((2.0, 3.0), (0.1, 0.2), dof=2, dt=0.002, feedforward="position", integral="incremental")
    out = {"fnn": export_controller(fnn("two_link", "servo", fngs=dict(integral="incremental", kv_max=0.17)),
                                    robot("two_link"), "servo", root / "fnn"),
           "fgs_pid": export_controller(fgs, robot("two_link"), "servo", root / "fgs_pid")}
    return {name: snapshot(path) for name, path in out.items()}


@pytest.mark.parametrize("case", list(TAMPERED_PARTS))
def test_tampered_values_of_each_part_are_refused_at_load(case, part_exports, tmp_path):
    which, edit, expected = TAMPERED_PARTS[case]
    out = tmp_path / which
    out.mkdir()
    for name, data in part_exports[which].items():
        (out / name).write_bytes(data)
    load_exported(out)  # as exported: loads
    edit(out)
    with pytest.raises(ExportError) as info:
        load_exported(out)
    message = one_line(str(info.value))
    assert re.search(expected, message) and message.startswith(str(out)), message


@pytest.fixture(scope="module")
def fnn_export(tmp_path_factory):
    controller = fnn("two_link", "servo")
    return controller, export_controller(controller, robot("two_link"), "servo",
                                         tmp_path_factory.mktemp("fnn") / "fnn", "numpy")


@pytest.mark.parametrize("fmt", ["numpy", pytest.param("numba", marks=pytest.mark.slow)])
def test_finite_inputs_with_a_non_finite_u_are_refused(fmt, fnn_export, tmp_path):
    """q = 1e300 is finite, but the FN-GS's memberships overflow: the torch controller gives NaN, the export
    refuses in one line naming the joint and the inputs, and keeps its state."""
    controller, out = fnn_export
    if fmt == "numba":
        out = export_controller(controller, robot("two_link"), "servo", tmp_path / "numba", "numba")
    ctrl = load_exported(out)
    good = [np.full(2, 0.1)] * 5
    ctrl.step(*good)
    before = ctrl.integral
    q = np.array([1e300, 0.1])
    with torch.no_grad():  # the reference: the torch controller the export equals
        t = [torch.from_numpy(x).unsqueeze(0) for x in (q, *good[1:])]
        u_torch, _, _ = controller(controller.init_state((1,)), tuple(t[2:]), tuple(t[:2]))
    assert not torch.isfinite(u_torch[0, 0])
    with pytest.raises(ctrl.ExportRuntimeError) as info:
        ctrl.step(q, *good[1:])
    message = one_line(str(info.value))
    assert isinstance(info.value, ValueError)
    assert message.startswith("u[0] (joint joint1) came out nan from finite inputs (q = [1e+300, 0.1]; qd = [0.1, 0.1]")
    assert "integral = [" in message and "hold the last safe command (or brake) and reset()" in message
    assert np.array_equal(ctrl.integral, before)  # nothing of the refused step was kept
    ctrl.reset()
    assert np.isfinite(ctrl.step(*good)).all()


def test_nan_gains_are_refused_at_load_not_at_step(fnn_export, tmp_path):
    _, out = fnn_export
    copy = tmp_path / "copy"
    copy.mkdir()
    for name, data in snapshot(out).items():
        (copy / name).write_bytes(data)
    edit_params(copy, rule_gains=with_value((1, 0, 4), np.nan))
    with pytest.raises(ExportError, match=r"params\.npz: rule_gains\[1, 0, 4\] is nan, expected a finite number"):
        load_exported(copy)


# -- the realtime-loop example on a refused step ------------------------------------------------------------
class Glitch:
    """The exported controller, with the measured q of the calls in ``at`` replaced by a finite 1e300."""

    def __init__(self, ctrl, at):
        self.ctrl, self.at, self.calls = ctrl, set(at), 0

    def __getattr__(self, name):
        return getattr(self.ctrl, name)

    def step(self, q, *rest):
        self.calls += 1
        return self.ctrl.step(np.full_like(q, 1e300) if self.calls - 1 in self.at else q, *rest)


def realtime_loop(export_dir: Path, at, monkeypatch, capsys) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of examples/realtime_loop.py for 0.2 s, the q of the steps ``at`` glitched."""
    spec = importlib.util.spec_from_file_location("realtime_loop", ROOT / "examples" / "realtime_loop.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    monkeypatch.setattr(example, "load_exported", lambda d: Glitch(load_exported(d), at))
    threads = torch.get_num_threads()
    try:
        code = example.main(["--export", str(export_dir), "--duration", "0.2", "--max-refused", "5"])
    finally:
        torch.set_num_threads(threads)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def rmse_of(out: str) -> float:
    return float(re.search(r"tracking RMSE = (\S+) rad", out).group(1))


@pytest.mark.parametrize("at, code", [(range(40, 41), 0), (range(40, 100), 1)], ids=["one_glitch", "sensor_dead"])
def test_realtime_loop_holds_the_last_safe_command(at, code, fnn_export, monkeypatch, capsys):
    found, out, err = realtime_loop(fnn_export[1], at, monkeypatch, capsys)
    assert found == code, err
    assert "note: step 40 refused, holding the last safe command: u[0] (joint joint1) came out nan" in err
    if code == 0:  # one held period: the loop goes on, tracking as without the glitch (the plant is simulated)
        assert "refused steps: 1 of 100" in out, out
        clean, out_clean, _ = realtime_loop(fnn_export[1], (), monkeypatch, capsys)
        assert clean == 0 and "refused steps: 0 of 100" in out_clean
        assert rmse_of(out) == pytest.approx(rmse_of(out_clean), rel=0.05)
    else:
        assert re.search(r"^error: step 44 \(t = 0\.088 s\) refused 5 time\(s\) in a row, stopping \(a robot would "
                         r"brake here\)", err, re.M), err


# -- unfinished runs ------------------------------------------------------------------------------------------
@pytest.fixture
def train_run(tmp_path):
    """A train run dir of the servo two_link's fnn (its FF-NN and FN-GS checkpoints), without last.pt."""
    run, config = fake_run(tmp_path, "robot=two_link", "plant.mode=servo")
    s = config["controller"]
    ff = perturbed(FFNN(2, hidden=s["ffnn"]["hidden"], bias=s["ffnn"]["bias"], seed=5), 5)
    fb = perturbed(FNGS(2, dt=config["timing"]["train"]["control_dt"], integral_limit=s["fngs"]["integral_limit"]), 6)
    save_modules(run, config, robot("two_link"), ffnn=ff, fngs=fb)
    return run, config


def export_script():
    spec = importlib.util.spec_from_file_location("export_script", ROOT / "export.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("stage, epoch, status", [(None, None, "no last.pt"), ("main", 3, "stage main, epoch 3")])
def test_an_unfinished_run_is_exported_only_when_asked(stage, epoch, status, train_run, tmp_path):
    run, config = train_run
    if stage:
        save_last(run, config, robot("two_link"), stage, epoch)
    with pytest.raises(ExportError) as info:
        export_run(run, out_dir=tmp_path / "out")
    assert one_line(str(info.value)) == (f"run {run} is unfinished ({status}): its controller is not the trained "
                                         "one; finish it (train.py ... resume=true) or pass allow_unfinished=true "
                                         "to export it as it is")
    assert not (tmp_path / "out").exists()
    out = export_run(run, out_dir=tmp_path / "out", allow_unfinished=True)
    assert json.loads((out / "manifest.json").read_text())["unfinished"] == status
    lines = export_script().summary(out)
    assert lines[1] == f"  UNFINISHED run ({status}): exported as asked (allow_unfinished=true); the manifest says so"


def test_a_finished_run_is_not_marked(train_run, tmp_path):
    run, config = train_run
    save_last(run, config, robot("two_link"))
    out = export_run(run, out_dir=tmp_path / "out")
    assert "unfinished" not in json.loads((out / "manifest.json").read_text())
    assert not any("UNFINISHED" in line for line in export_script().summary(out))


@pytest.mark.slow
def test_export_script_refuses_then_marks_an_unfinished_run(train_run, tmp_path):
    run, config = train_run
    save_last(run, config, robot("two_link"), "main", 3)
    cmd = [sys.executable, "export.py", f"run_dir={run}", f"out={tmp_path / 'cli'}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and one_line(proc.stderr).startswith(f"error: run {run} is unfinished (stage main, "
                                                                     "epoch 3)"), proc.stderr
    proc = subprocess.run(cmd + ["allow_unfinished=true"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "UNFINISHED run (stage main, epoch 3)" in proc.stdout
    proc = subprocess.run(cmd + ["allow_unfinished=maybe"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and "config key allow_unfinished is 'maybe'" in one_line(proc.stderr)


# -- the export dir: exists / overwrite decided at the rename, and only an export is replaced -------------------
def race(barrier, queue, controller, out, overwrite):
    """A forked exporter that waits at the rename until the other one is there too."""
    place = ex._place

    def held(tmp, out_dir, ow):
        barrier.wait(timeout=60)  # both compiled and past the early exists-check: the rename decides
        place(tmp, out_dir, ow)
    ex._place = held
    try:
        export_controller(controller, robot("two_link"), "servo", out, overwrite=overwrite)
        queue.put("exported")
    except ExportError as exc:
        queue.put(f"refused: {exc}")


def run_race(out: Path, overwrite: bool, seeds=(1, 2)) -> list[str]:
    barrier, queue = FORK.Barrier(2), FORK.Queue()
    controllers = [pid("two_link", "servo", seed=s) for s in seeds]
    procs = [FORK.Process(target=race, args=(barrier, queue, c, out, overwrite)) for c in controllers]
    for p in procs:
        p.start()
    results = [queue.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    return sorted(results), controllers


def pid_gains(out: Path) -> np.ndarray:
    with np.load(out / "params.npz") as data:
        return data["pid_gains"]


def gains_of(controller) -> np.ndarray:
    """The PID gains an export of ``controller`` holds (the exporter's own conversion, no file involved)."""
    return controller_parameters(controller, robot("two_link"), "servo")[0]["pid_gains"]


def test_two_concurrent_exports_one_lands_one_refuses(tmp_path):
    out = tmp_path / "x"
    results, controllers = run_race(out, overwrite=False)
    assert results[0] == "exported", results
    assert re.fullmatch(rf"refused: export dir {re.escape(str(out))} already exists \(another export wrote it while "
                        r"this one ran\); choose another out= or pass overwrite=true", one_line(results[1])), results
    load_exported(out)
    assert any(np.array_equal(pid_gains(out), gains_of(c)) for c in controllers)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]  # the loser's temp dir is gone


def test_two_concurrent_overwrites_each_swap_atomically(tmp_path):
    out = export_pid(tmp_path / "x", seed=0)
    old = pid_gains(out)
    results, controllers = run_race(out, overwrite=True)
    assert results == ["exported", "exported"]
    load_exported(out)
    assert not np.array_equal(pid_gains(out), old)
    assert any(np.array_equal(pid_gains(out), gains_of(c)) for c in controllers)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]  # both old exports removed after their swap


def test_overwrite_replaces_only_an_export(tmp_path):
    out = export_pid(tmp_path / "x")
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match=r"exists and is not an export dir \(it also holds notes\.txt, which an "
                                          r"export does not write\); overwrite=true replaces only a previous export"):
        export_pid(out, overwrite=True)
    (out / "notes.txt").unlink()
    (out / ".fnn_torch.json").write_text(json.dumps({"script": "train"}))
    with pytest.raises(ExportError, match=r"it is marked as train\.py's by its \.fnn_torch\.json"):
        export_pid(out, overwrite=True)
    (out / ".fnn_torch.json").write_text(json.dumps({"script": "export"}))
    export_pid(out, seed=3, overwrite=True)  # its own marker: replaced (the marker is the export's, not kept)
    (tmp_path / "link").symlink_to(out)
    with pytest.raises(ExportError, match="it is a symbolic link"):
        export_pid(tmp_path / "link", overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "x"]


def test_a_dir_replaced_before_the_swap_is_swapped_back(tmp_path, monkeypatch):
    """The swap itself decides: what it swapped out must be an export, else it goes back untouched."""
    out = export_pid(tmp_path / "x")
    real = ex._not_an_export
    calls = []

    def racing(path):  # the check before the swap passes; then someone puts their own dir there
        calls.append(path)
        if len(calls) == 2:
            os.rename(out, tmp_path / "gone")
            out.mkdir()
            (out / "data.csv").write_text("someone else's")
            return None
        return real(path)
    monkeypatch.setattr(ex, "_not_an_export", racing)
    with pytest.raises(ExportError, match="changed while exporting and is no longer an export dir"):
        export_pid(out, seed=4, overwrite=True)
    assert (out / "data.csv").read_text() == "someone else's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gone", "x"]


# -- kill -9 at each point of an export: the old export or nothing at out, and a rerun is clean ----------------
def killed(controller, out, point, overwrite):
    os.environ[KILL] = point
    export_controller(controller, robot("two_link"), "servo", out, overwrite=overwrite)


KILL_POINTS = ["export:start", "export:params", "export:before_rename", "export:after_rename"]
DEFAULT_KILLS = {("export:before_rename", True), ("export:after_rename", True)}


@pytest.mark.parametrize("point, overwrite", [
    (p, o) if (p, o) in DEFAULT_KILLS else pytest.param(p, o, marks=pytest.mark.slow)
    for p in KILL_POINTS for o in (False, True) if (p, o) != ("export:after_rename", False)])
def test_kill_9_leaves_the_old_export_or_nothing(point, overwrite, tmp_path):
    out = tmp_path / "x"
    before = snapshot(export_pid(out)) if overwrite else None
    new = pid("two_link", "servo", seed=7)
    proc = FORK.Process(target=killed, args=(new, out, point, overwrite))
    proc.start()
    proc.join(timeout=120)
    assert proc.exitcode == -signal.SIGKILL
    if point == "export:after_rename":  # swapped: the new export is whole; the old one awaits removal
        load_exported(out)
        assert np.array_equal(pid_gains(out), gains_of(new))
        assert len(leftovers(tmp_path)) == 1
    elif overwrite:
        assert snapshot(out) == before  # the old export, byte for byte
        load_exported(out)
    else:
        assert not out.exists()
    export_pid(out, seed=8, overwrite=True)  # the rerun: clean, and the dead writer's temp dir is removed
    assert leftovers(tmp_path) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["x"]
    load_exported(out)


@pytest.mark.slow
def test_kill_9_of_export_script_then_rerun(train_run, tmp_path):
    run, config = train_run
    save_last(run, config, robot("two_link"))
    cmd = [sys.executable, "export.py", f"run_dir={run}", f"out={tmp_path / 'cli'}"]
    env = {**os.environ, KILL: "export:before_rename"}
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert not (tmp_path / "cli").exists() and len(leftovers(tmp_path)) == 1
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "exported fnn" in proc.stdout and leftovers(tmp_path) == []
    load_exported(tmp_path / "cli")


# -- found by an independent probe ------------------------------------------------------------------
def test_an_edited_controller_py_never_runs_in_load_exported(fresh, tmp_path):
    """load_exported checks controller.py's hash before importing it: an appended payload does not execute."""
    marker = tmp_path / "ran"
    with open(fresh / "controller.py", "a") as fh:
        fh.write(f"\nimport pathlib as _p; _p.Path({str(marker)!r}).touch()\n")
    with pytest.raises(ExportError, match=r"controller\.py: sha256 is .* it was not run"):
        load_exported(fresh)
    assert not marker.exists()


@pytest.mark.parametrize("bad", [["a", "b"], [0.1 + 1j, 0.0], {0: 0.1, 1: -0.05}, "0.1,0.2"],
                         ids=["strings", "complex", "dict", "str"])
def test_step_refuses_inputs_that_are_not_real_numbers_with_its_own_error(fresh, bad):
    """The real-time loop catches ExportRuntimeError: every bad input raises it, never a numpy TypeError."""
    ctrl = load_exported(fresh)
    before = ctrl.integral.copy()
    with pytest.raises(ctrl.ExportRuntimeError, match=r"^q must be 2 real numbers"):
        ctrl.step(bad, np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))
    assert np.array_equal(ctrl.integral, before)
