"""Measured logs of the real arm: reading them, checking them, and differentiating them.

The paper trained its FF-NN on the real servo (N = 5000 input-motion pairs). A log is one run
of the arm under any controller, sampled at a fixed period:

* **CSV**: a header row, then one row per sample. Columns ``t`` (s), ``q_<j>`` (rad or m), the
  plant inputs ``u_<j>`` (torque command in N m, or position command in rad for a servo-mode
  arm) and, optionally, measured velocities ``qd_<j>``, where ``<j>`` is the joint's name (as in
  the URDF) or its index ``0 … n-1``. Other columns are ignored, but the prefixes ``q_``, ``qd_``
  and ``u_`` are the joints': a column for a joint the robot does not have is refused. Lines
  starting with ``#`` are comments; one of them before the header declares the mode,
  ``# mode: torque`` or ``# mode: servo``.
* **NPZ**: arrays ``t`` (N,), ``q`` (N, n), ``u`` (N, n), optionally ``qd`` (N, n), ``joints``
  (n,) of joint names (the columns are then put in the robot's joint order) and ``mode`` (a string,
  ``torque`` or ``servo``).
* **A directory**: every ``*.csv`` and ``*.npz`` in it, in name order, each its own run (nothing
  is differentiated across the boundary between two runs).

Every problem is one line naming the file and the row (the file's line for CSV, the sample index
for NPZ): a missing or duplicated column, a column for a joint the robot does not have, a value
that is not a number or not finite, time that does not increase, a sampling period that changes
(the differentiator needs a uniform grid), too few rows. ``data=`` must be a regular file or a
directory: a FIFO or a device is refused without being opened.

**A log is checked for what it claims** (issue 23), against what the script is told of the arm
(:func:`load_logs`' keywords; train.py and identify.py pass them all):

* its **period** (the median step of ``t``) equals the control period ``timing.train.control_dt``
  within :data:`PERIOD_TOLERANCE` (a ``t`` in ms, 2.0 where 0.002 is meant, is the classic slip); with
  ``logs.resample=true`` a run at another period is resampled linearly onto the control period (no
  anti-aliasing filter: resample from a finer grid, or log at the control period) and the script says
  so. The runs of one directory share one period, and the steps of a run deviate from its period by
  at most :data:`PERIOD_TOLERANCE` (jitter beyond is refused naming the row);
* its **mode** (``torque``: u in N m; ``servo``: u a position command in rad) is declared, in the
  file or by ``logs.mode`` for files that declare none, and equals the plant's ``plant.mode``;
* its **joints** are the robot's, no more (a 2-joint log is not identified as ``one_link``) and no
  less, and every position lies within the URDF limits, with a slack of :data:`LIMIT_SLACK` of the
  joint's range (encoder noise at a hard stop; a log in degrees is far outside).

Derivatives come from a Savitzky–Golay differentiator (Savitzky & Golay 1964): over a window of
``2m + 1`` samples a polynomial of degree ``order`` is fitted by least squares, and its value and
first two derivatives at the centre are linear in the samples,

    q̂(k) = Σ_i c0_i q(k+i),   q̇(k) = Σ_i c1_i q(k+i) / T,   q̈(k) = Σ_i c2_i q(k+i) · 2 / T²,

with ``c_d`` the rows of the basis' pseudo-inverse. The plant inputs go through the same
smoothing filter ``c0``: a linear relation between u and (q, q̇, q̈), such as the servo's inverse
of eq. 10, survives filtering both sides, while filtering the motion alone would bias the fit (the
part of u the filter removes from q still correlates with what it keeps). The first and last ``m``
samples of each run have no full window and are dropped. The window (samples, odd) and the degree are the config's
``logs.window`` and ``logs.order``.
"""

from __future__ import annotations

import csv
import math
import os
import re
import stat
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..model.actuators import ACTUATOR_MODES
from ..schema import at_least, boolean, one_of, rule

__all__ = ["LogError", "LogRun", "Motion", "LogSettings", "VELOCITY_SOURCES", "LOG_SUFFIXES", "LOG_MODES",
           "load_logs", "resample_run", "savgol_coefficients", "correlate", "held_out_cut", "smooth", "samples",
           "write_log", "record_log"]

LOG_SUFFIXES = (".csv", ".npz")
LOG_MODES = ACTUATOR_MODES  # what u is: torque (N m) or servo (a position command, rad)
VELOCITY_SOURCES = ("smoothed", "measured")
PERIOD_TOLERANCE = 0.01  # a step may differ from the run's period, a period from control_dt, by this fraction
LIMIT_SLACK = 0.01  # a position may pass a URDF limit by this fraction of the joint's range (noise at a stop)
JOINT_PREFIXES = ("q", "qd", "u")  # the column prefixes that belong to joints: q_<j>, qd_<j>, u_<j>
_MODE_LINE = re.compile(r"#\s*mode\s*:\s*(\S*)\s*$")  # "# mode: servo", before a CSV's header
_UNITS = {"torque": "u is a torque command, N m", "servo": "u is a position command, rad"}


class LogError(ValueError):
    """A log file that cannot be used: the message names the file and, where it is one, the row."""


@dataclass(frozen=True)
class LogRun:
    """One run as logged: time (N,), positions (N, n), plant inputs (N, n), velocities (N, n) or None."""

    path: Path
    t: torch.Tensor
    q: torch.Tensor
    u: torch.Tensor
    qd: torch.Tensor | None = None
    joints: tuple[str, ...] | None = None
    rows: tuple[int, ...] | None = field(default=None, repr=False)  # CSV: the file line of each sample, if known
    mode: str | None = None  # torque or servo, as the file declares it (or logs.mode); None: not declared
    resampled_from: float | None = None  # s: the period as logged, when resample_run put it on another grid

    @property
    def dof(self) -> int:
        return self.q.shape[-1]

    @property
    def period(self) -> float:
        """The sampling period T (s): the median step of the time column."""
        return float(torch.median(self.t.diff()))


@dataclass(frozen=True)
class Motion:
    """Smoothed motion and the inputs that produced it, each (N', n) (``t`` (N',)); edges trimmed."""

    t: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    u: torch.Tensor  # the inputs through the same smoothing filter as q
    q_raw: torch.Tensor = field(repr=False, default=None)  # the logged positions at the same samples
    u_raw: torch.Tensor = field(repr=False, default=None)  # the logged inputs at the same samples

    FIELDS = ("t", "q", "qd", "qdd", "u", "q_raw", "u_raw")

    def select(self, index) -> "Motion":
        """The samples at ``index`` (a slice or a boolean mask over time)."""
        return Motion(*(getattr(self, f)[index] for f in self.FIELDS))

    def to(self, dtype=None, device=None) -> "Motion":
        return Motion(*(getattr(self, f).to(dtype=dtype, device=device) for f in self.FIELDS))


def _odd_window(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 5 and v % 2 == 1


@dataclass
class LogSettings:
    """Config section ``logs``: how measured logs (``data=``) are checked, differentiated and split."""

    window: int = rule(_odd_window, "an odd number of samples >= 5")  # Savitzky-Golay window
    order: int = at_least(2)  # polynomial degree (>= 2: the FF-NN needs q̈), below the window
    velocity: str = one_of(VELOCITY_SOURCES)  # smoothed: q̇ from the differentiator; measured: the log's qd columns
    held_out: float = rule(lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1,
                           "a fraction in [0, 1)")  # the last part of each run, kept out of fitting
    input_delay: float = rule(lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 5,
                              "a number of samples in [0, 5]")  # the input of row k acts on the motion this much later
    exclude_saturated: bool = boolean()  # drop samples where the actuator was at its limit (not the inverse model)
    resample: bool = boolean(default=False)  # put a run logged at another period onto control_dt (linear)
    mode: str | None = one_of(LOG_MODES, optional=True, default=None)  # what u is, for logs that do not declare it


# -- reading ------------------------------------------------------------------------------------
def load_logs(path, joints=None, dof: int | None = None, *, control_dt: float | None = None,
              plant_mode: str | None = None, mode: str | None = None, resample: bool = False,
              limits=None, locked=(), say: Callable[[str], None] | None = None) -> list[LogRun]:
    """The runs in ``path`` (a CSV or NPZ file, or a directory of them), checked (module docstring).

    ``joints`` (the robot's joint names) lets CSV columns be named by joint; ``dof`` (or
    ``len(joints)``) is the number of joints every run must have: a column for another joint is
    refused. The rest checks what the logs claim, each where given: ``control_dt`` (s) the period
    every run must have (``resample``: put it there instead, telling ``say``), ``plant_mode`` the
    plant's mode every run must declare (``mode``: the mode of runs that declare none, the config's
    ``logs.mode``), ``limits`` = (lower, upper) (n,) the URDF's position limits. ``locked``: joints of the
    URDF that the model holds fixed (``robot.locked``); their CSV columns, by name, are allowed and
    ignored. The runs of one directory share one period and one mode.
    """
    path = Path(path)
    files = _log_files(path)
    joints = None if joints is None else tuple(joints)
    n = len(joints) if joints is not None else dof
    runs = []
    for f in files:
        if f.suffix.lower() == ".csv":
            run = _read_csv(f, joints, n, tuple(locked))
        else:
            run = _in_joint_order(_read_npz(f, joints, n), joints, tuple(locked))
        if n is None:
            n = run.dof
        run = _declared(run, mode, plant_mode)
        _check_time(run)
        if limits is not None:
            _check_limits(run, limits, joints)
        runs.append(run)
    _check_shared(path, runs)
    if control_dt is not None:
        runs = [_on_period(run, control_dt, resample, say) for run in runs]
    return runs


def _log_files(path: Path) -> list[Path]:
    """The log files ``path`` names, each a regular file (stat only: a FIFO or a device is never opened)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise LogError(f"log {path}: no such file or directory") from None
    except OSError as exc:
        raise LogError(f"log {path}: cannot be read ({exc.strerror})") from None
    if stat.S_ISDIR(mode):
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in LOG_SUFFIXES)
        if not files:
            raise LogError(f"log directory {path}: no {' or '.join(LOG_SUFFIXES)} files in it")
        for f in files:
            _regular(f, os.stat(f).st_mode)
        return files
    _regular(path, mode)
    if path.suffix.lower() not in LOG_SUFFIXES:
        raise LogError(f"log {path}: unknown format {path.suffix!r}; allowed: {', '.join(LOG_SUFFIXES)}")
    return [path]


def _regular(path: Path, mode: int) -> None:
    if not stat.S_ISREG(mode):
        kind = ("a FIFO" if stat.S_ISFIFO(mode) else "a character device" if stat.S_ISCHR(mode) else
                "a block device" if stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else
                "a directory" if stat.S_ISDIR(mode) else "not a regular file")
        raise LogError(f"log {path}: is {kind}; a log is a regular .csv or .npz file (or a directory of them)")


def _check_mode(value, where: str) -> str:
    if value not in LOG_MODES:
        raise LogError(f"log {where}: mode is {value!r}; allowed: {', '.join(LOG_MODES)}")
    return value


def _declared(run: LogRun, mode: str | None, plant_mode: str | None) -> LogRun:
    """The run with its mode: the file's declaration, else ``mode`` (logs.mode); checked against ``plant_mode``."""
    if run.mode is not None and mode is not None and run.mode != mode:
        raise LogError(f"log {run.path}: declares mode {run.mode}, but logs.mode is {mode}; logs.mode is for logs "
                       "that declare none (leave it null, or correct the file)")
    if run.mode is None and mode is not None:
        run = replace(run, mode=mode)
    if plant_mode is None:
        return run
    if run.mode is None:
        how = "a line '# mode: torque' or '# mode: servo' before the header" if run.path.suffix.lower() == ".csv" \
            else "an array mode = 'torque' or 'servo'"
        raise LogError(f"log {run.path}: declares no mode (torque: u in N m, servo: u a position command in rad); "
                       f"add {how}, or set logs.mode=torque or logs.mode=servo")
    if run.mode != plant_mode:
        raise LogError(f"log {run.path}: mode {run.mode} ({_UNITS[run.mode]}), but plant.mode is {plant_mode} "
                       f"({_UNITS[plant_mode]}); use plant={run.mode} or logs taken in {plant_mode} mode")
    return run


def _joint_columns(header: list[str], joints, n: int | None, where: str, locked=()) -> None:
    """Refuse a duplicated column and a ``q_/qd_/u_`` column for a joint the robot does not have (or two for one);
    the columns of ``locked`` joints are the URDF's, held fixed by the model: ignored."""
    seen: dict[str, int] = {}
    for name in header:
        seen[name] = seen.get(name, 0) + 1
    twice = [name for name, count in seen.items() if count > 1]
    if twice:
        raise LogError(f"log {where}: column {twice[0]} appears {seen[twice[0]]} times in the header; each column "
                       "must be named once (which copy is meant?)")
    if n is None:
        return
    names = joints or tuple(str(k) for k in range(n))
    for prefix in JOINT_PREFIXES:
        by_name = {f"{prefix}_{j}": j for j in names}
        by_index = {f"{prefix}_{k}": names[k] for k in range(n)}
        for col in header:
            if not col.startswith(prefix + "_") or (prefix == "q" and col.startswith("qd_")):
                continue
            if col not in by_name and col not in by_index and col[len(prefix) + 1:] not in locked:
                raise LogError(f"log {where}: column {col} is for a joint the robot does not have; its {n} joint(s): "
                               f"{', '.join(names)} (columns {prefix}_<name> or {prefix}_0 … {prefix}_{n - 1})")
            if col in by_index and col not in by_name and f"{prefix}_{by_index[col]}" in header:
                raise LogError(f"log {where}: columns {prefix}_{by_index[col]} and {col} both name joint "
                               f"{by_index[col]}; keep one")


def _column_names(header: list[str], prefix: str, joints, n: int | None, where: str, required: bool):
    """Column indices of ``<prefix>_<j>`` for every joint (by name or by index), or None if absent and optional."""
    index = {name: i for i, name in enumerate(header)}
    for key in (joints, None):  # by joint name first, then by index
        if key is None and n is None:
            count = 0
            while f"{prefix}_{count}" in index:
                count += 1
            names = [f"{prefix}_{k}" for k in range(count)] if count else None
        elif key is None:
            names = [f"{prefix}_{k}" for k in range(n)]
        else:
            names = [f"{prefix}_{j}" for j in key]
        if names and all(c in index for c in names):
            return [index[c] for c in names]
    if not required and not any(h.startswith(prefix + "_") for h in header):
        return None
    by = f"{prefix}_<joint name> ({', '.join(joints)}) or " if joints else ""
    count = f" for {n} joints" if n is not None else ""
    raise LogError(f"log {where}: missing columns {by}{prefix}_0 … {prefix}_<n-1>{count}; the header has: "
                   f"{', '.join(header)}")


def _csv_head(path: Path) -> tuple[int, list[str], str | None]:
    """(the header's line, its column names, the declared mode or None): the comment lines before it are read."""
    declared = None
    with open(path, newline="") as fh:
        for line_no, line in enumerate(fh, start=1):
            text = line.strip()
            if text.startswith("#"):
                m = _MODE_LINE.fullmatch(text)
                if m:
                    value = _check_mode(m.group(1), f"{path}, row {line_no}")
                    if declared is not None and value != declared:
                        raise LogError(f"log {path}, row {line_no}: declares mode {value} after mode {declared}; "
                                       "declare one")
                    declared = value
                continue
            try:
                row = next(csv.reader([line]), [])
            except csv.Error as exc:
                raise LogError(f"log {path}, row {line_no}: not a CSV header ({exc})") from None
            if any(c.strip() for c in row):
                return line_no, [h.strip() for h in row], declared
    raise LogError(f"log {path}: empty file (a header row t, q_<j>, u_<j>[, qd_<j>] is needed)")


def _is_data(row: list[str]) -> bool:
    """A CSV row that holds values: not blank, not a comment."""
    return bool(row) and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")


def _csv_data_lines(path: Path) -> list[int]:
    """The file line of each data row (after the header; blank and comment lines skipped), for messages."""
    with open(path, newline="") as fh:
        lines = [k for k, row in enumerate(csv.reader(fh), start=1) if _is_data(row)]
    return lines[1:]


def _read_csv(path: Path, joints, n: int | None, locked=()) -> LogRun:
    header_line, header, declared = _csv_head(path)
    if "t" not in header:
        raise LogError(f"log {path}, row {header_line}: missing column t (s) in the header ({', '.join(header)})")
    _joint_columns(header, joints, n, str(path), locked)
    qi = _column_names(header, "q", joints, n, str(path), required=True)
    n = len(qi)
    ui = _column_names(header, "u", joints, n, str(path), required=True)
    vi = _column_names(header, "qd", joints, n, str(path), required=False)
    wanted = [header.index("t")] + qi + ui + (vi or [])
    names = [header[i] for i in wanted]
    values, rows = _csv_values(path, header_line, header, wanted)
    if values.shape[0] < 2:
        raise LogError(f"log {path}: {values.shape[0]} data rows; a log needs at least 2 (and more than the "
                       "differentiator's window)")
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = (int(x[0]) for x in np.nonzero(bad))
        line = rows[r] if rows is not None else _csv_data_lines(path)[r]
        raise LogError(f"log {path}, row {line}: column {names[c]} is {values[r, c]}; every value must be finite")
    data = torch.from_numpy(values)
    return LogRun(path, data[:, 0], data[:, 1:1 + n], data[:, 1 + n:1 + 2 * n], data[:, 1 + 2 * n:] if vi else None,
                  joints, rows, declared)


def _csv_values(path: Path, header_line: int, header: list[str], wanted: list[int]) -> tuple[np.ndarray, tuple | None]:
    """(values (N, len(wanted)), the file line of each row or None): numpy's reader (in C: a 1M-row log in
    seconds, not a minute), and where it objects, a row-by-row pass that names the row (a short row, text where a
    number belongs, a comment between the rows)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": the row-by-row pass says it in words
            values = np.loadtxt(path, delimiter=",", skiprows=header_line, usecols=wanted, comments=None, ndmin=2,
                                dtype=np.float64, encoding="utf-8")
        if values.shape[0] > 0:
            return values, None
    except (ValueError, IndexError, UnicodeDecodeError):
        pass
    width = len(header)
    with open(path, newline="") as fh:
        lines = [(k, row) for k, row in enumerate(csv.reader(fh), start=1) if k > header_line and _is_data(row)]
    values = np.empty((len(lines), len(wanted)))
    for r, (line, row) in enumerate(lines):
        if len(row) < width:
            raise LogError(f"log {path}, row {line}: {len(row)} values, the header has {width} columns")
        for c, i in enumerate(wanted):
            try:
                values[r, c] = float(row[i])
            except ValueError:
                raise LogError(f"log {path}, row {line}: column {header[i]} is {row[i].strip()!r}, "
                               "not a number") from None
    return values, tuple(line for line, _ in lines)


def _read_npz(path: Path, joints, n: int | None) -> LogRun:
    try:
        archive = np.load(path, allow_pickle=False)
    except Exception as exc:  # a corrupt or foreign file
        raise LogError(f"log {path}: not a readable NPZ archive ({type(exc).__name__}: {exc})") from None
    with archive:
        files = list(archive.files)
        twice = sorted({k for k in files if files.count(k) > 1})
        if twice:
            raise LogError(f"log {path}: array {twice[0]!r} appears {files.count(twice[0])} times in the archive; "
                           "each array must be named once (which copy is meant?)")
        for key in ("t", "q", "u"):
            if key not in files:
                raise LogError(f"log {path}: missing array {key!r} (has: {', '.join(files) or 'none'}); "
                               "needed: t (N,), q (N, n), u (N, n), optional qd (N, n), joints (n,), mode")
        try:
            arrays = {k: archive[k] for k in ("t", "q", "u", "qd", "joints", "mode") if k in files}
        except ValueError as exc:  # an object array: refused, never unpickled
            raise LogError(f"log {path}: an array cannot be read without pickle ({exc}); store numbers and "
                           "strings only") from None
    t = arrays["t"]
    if t.ndim != 1 or t.shape[0] < 2:
        raise LogError(f"log {path}: t must have shape (N,) with N >= 2, got {t.shape}")
    named = "joints" in arrays
    if named:
        names = arrays["joints"]
        if names.ndim != 1 or names.dtype.kind not in "US":
            raise LogError(f"log {path}: joints must be a 1-d array of joint names (strings), got {names.dtype} "
                           f"{names.shape}")
        names = [str(j) for j in names]
        twice = sorted({j for j in names if names.count(j) > 1})
        if twice:
            raise LogError(f"log {path}: joint {twice[0]!r} appears {names.count(twice[0])} times in joints; each "
                           "joint must be named once")
    for key in ("q", "u", "qd"):  # q first: the others must match it
        if key not in arrays:
            continue
        a = arrays[key]
        if a.ndim == 1:
            a = arrays[key] = a[:, None]
        if a.ndim != 2 or a.shape[0] != t.shape[0] or a.shape[1] != arrays["q"].shape[1]:
            want = f"({t.shape[0]}, {n if n is not None else 'n'})"
            raise LogError(f"log {path}: {key} must have shape {want} (N samples, one column per joint), "
                           f"got {a.shape}")
        if n is not None and a.shape[1] != n and not (named and joints is not None):
            robot = f": {', '.join(joints)}" if joints else ""
            more = "a column for a joint the robot does not have" if a.shape[1] > n else "too few joints"
            raise LogError(f"log {path}: {key} has {a.shape[1]} columns, the robot {n} joint(s){robot} ({more}); "
                           f"{key} must have shape ({t.shape[0]}, {n})")
    for key in ("t", "q", "u", "qd"):
        if key not in arrays:
            continue
        a = np.asarray(arrays[key])
        if not np.issubdtype(a.dtype, np.number):
            raise LogError(f"log {path}: {key} has dtype {a.dtype}, not numbers")
        bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(-1)
        if bad.any():
            row = int(np.argmax(bad))
            raise LogError(f"log {path}, row {row}: {key} is {a[row].tolist()}; every value must be finite")
    if named and len(names) != arrays["q"].shape[1]:
        raise LogError(f"log {path}: joints names {len(names)} joint(s), q has {arrays['q'].shape[1]} columns")
    declared = None
    if "mode" in arrays:
        m = arrays["mode"]
        if m.dtype.kind not in "US" or m.size != 1:
            raise LogError(f"log {path}: mode must be one string, torque or servo; got {m.dtype} {m.shape}")
        value = m.reshape(()).item()
        declared = _check_mode(value.decode("utf-8", "replace") if isinstance(value, bytes) else value, str(path))
    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    return LogRun(path, as_t(t), as_t(arrays["q"]), as_t(arrays["u"]),
                  as_t(arrays["qd"]) if "qd" in arrays else None, tuple(names) if named else None, mode=declared)


def _in_joint_order(run: LogRun, joints, locked=()) -> LogRun:
    """An NPZ run whose ``joints`` array names its columns, in the robot's joint order (an error if they differ;
    the columns of ``locked`` joints are dropped)."""
    if joints is None or run.joints is None or run.joints == joints:
        return run
    extra = [j for j in run.joints if j not in joints and j not in locked]
    missing = [j for j in joints if j not in run.joints]
    if extra or missing:
        what = (f"joint {extra[0]!r} is not the robot's" if extra else f"joint {missing[0]!r} of the robot is missing")
        raise LogError(f"log {run.path}: its joints {list(run.joints)} are not the robot's {list(joints)} ({what})")
    order = [run.joints.index(j) for j in joints]
    return replace(run, q=run.q[:, order], u=run.u[:, order], qd=None if run.qd is None else run.qd[:, order],
                   joints=tuple(joints))


def _row(run: LogRun, k: int) -> str:
    """Where sample k is, in words: the CSV file's line, the NPZ sample index, the resampled run's sample."""
    if run.resampled_from is not None:
        return f"sample {k} (resampled)"
    if run.rows is not None:
        return f"row {run.rows[k]}"
    if run.path.suffix.lower() == ".csv":
        return f"row {_csv_data_lines(run.path)[k]}"
    return f"row {k}"


def _check_time(run: LogRun) -> None:
    steps = run.t.diff()
    bad = torch.nonzero(steps <= 0)
    if len(bad):
        k = int(bad[0]) + 1
        raise LogError(f"log {run.path}, {_row(run, k)}: time {float(run.t[k])} s does not increase "
                       f"(previous {float(run.t[k - 1])} s); t must be strictly increasing")
    period = float(torch.median(steps))
    off = torch.nonzero((steps - period).abs() > PERIOD_TOLERANCE * period)
    if len(off):
        k = int(off[0]) + 1
        raise LogError(f"log {run.path}, {_row(run, k)}: sampling step {float(steps[k - 1]):.6g} s differs from "
                       f"the run's period {period:.6g} s by more than {PERIOD_TOLERANCE:.0%}; the differentiator needs "
                       "uniform sampling (split the log at the gap or resample it)")


def _check_limits(run: LogRun, limits, joints) -> None:
    """Every position within the URDF's [lower, upper], give or take :data:`LIMIT_SLACK` of the range."""
    lower, upper = (torch.as_tensor(x, dtype=run.q.dtype).reshape(-1) for x in limits)
    span = torch.where(torch.isfinite(upper - lower), upper - lower, torch.zeros_like(lower))
    lo, hi = lower - LIMIT_SLACK * span, upper + LIMIT_SLACK * span
    out = (run.q < lo) | (run.q > hi)
    if bool(out.any()):
        k, j = (int(x[0]) for x in torch.nonzero(out).T)
        name = joints[j] if joints else str(j)
        value = float(run.q[k, j])
        hint = "; is it in degrees?" if abs(value) <= 360 and abs(math.radians(value)) <= max(
            abs(float(lower[j])), abs(float(upper[j]))) * (1 + LIMIT_SLACK) else ""
        raise LogError(f"log {run.path}, {_row(run, k)}: q_{name} is {value:.6g}, outside joint {name}'s URDF limits "
                       f"[{float(lower[j]):.6g}, {float(upper[j]):.6g}]{hint}")


def _check_shared(path: Path, runs: list[LogRun]) -> None:
    """The runs of one directory: one period and one declared mode."""
    first = runs[0]
    for run in runs[1:]:
        if abs(run.period - first.period) > PERIOD_TOLERANCE * first.period:
            raise LogError(f"log directory {path}: {run.path.name} is sampled every {run.period:.6g} s, "
                           f"{first.path.name} every {first.period:.6g} s; the runs of one directory share one period")
        if run.mode != first.mode:
            said = {m: f"mode {m}" if m else "no mode" for m in (run.mode, first.mode)}
            raise LogError(f"log directory {path}: {run.path.name} declares {said[run.mode]}, {first.path.name} "
                           f"{said[first.mode]}; the runs of one directory share one mode")


def _on_period(run: LogRun, control_dt: float, resample: bool, say) -> LogRun:
    """The run at the control period: as it is, resampled (``resample``), or refused naming both periods."""
    period = run.period
    if abs(period - control_dt) <= PERIOD_TOLERANCE * control_dt:
        return run
    if not resample:
        ratio = period / control_dt
        hint = " (is t in ms? t is in s)" if 900 <= ratio <= 1100 else ""
        raise LogError(f"log {run.path}: sampling period {period:.6g} s, but the control period timing.train."
                       f"control_dt is {control_dt:.6g} s{hint}; log at the control period, or set logs.resample=true "
                       "to resample it linearly")
    out = resample_run(run, control_dt)
    if say is not None:
        say(f"log {run.path}: resampled from period {period:.6g} s to the control period {control_dt:.6g} s "
            f"({run.t.shape[0]} -> {out.t.shape[0]} rows, linear; logs.resample=true)")
    return out


def resample_run(run: LogRun, period: float) -> LogRun:
    """The run linearly interpolated onto ``t_0 + k · period`` over its span (no anti-aliasing filter)."""
    t = run.t
    count = int(math.floor(float(t[-1] - t[0]) / period * (1 + 1e-12))) + 1
    grid = t[0] + torch.arange(count, dtype=t.dtype) * period
    i = torch.searchsorted(t, grid, right=True).clamp(1, t.shape[0] - 1)
    w = ((grid - t[i - 1]) / (t[i] - t[i - 1]))[:, None]  # (count, 1)

    def at(x):
        return None if x is None else (1 - w) * x[i - 1] + w * x[i]

    return replace(run, t=grid, q=at(run.q), u=at(run.u), qd=at(run.qd), rows=None, resampled_from=run.period)


# -- differentiating ----------------------------------------------------------------------------
def savgol_coefficients(window: int, order: int, deriv: int, at: float = 0.0) -> torch.Tensor:
    """Weights (window,) of the Savitzky–Golay estimate of the ``deriv``-th derivative, per sample^deriv.

    ``at`` is where in the window (samples from its centre) the fitted polynomial is evaluated:
    0 is the classical filter; 0.5 estimates the motion half a sample later (see ``input_delay``).
    """
    if not _odd_window(window) and window != 3:
        raise ValueError(f"Savitzky-Golay window must be an odd number of samples >= 3, got {window!r}")
    if not (isinstance(order, int) and 0 <= order < window):
        raise ValueError(f"Savitzky-Golay order must be an integer in [0, window) = [0, {window}), got {order!r}")
    if not (isinstance(deriv, int) and 0 <= deriv <= order):
        raise ValueError(f"derivative {deriv!r} needs 0 <= deriv <= order = {order}")
    m = window // 2
    if not (math.isfinite(at) and abs(at) <= m):
        raise ValueError(f"Savitzky-Golay evaluation point must lie in the window, |at| <= {m}, got {at!r}")
    scale = max(m, 1)
    x = torch.arange(-m, m + 1, dtype=torch.float64) / scale  # offsets scaled to [-1, 1]: a well-conditioned basis
    basis = x[:, None] ** torch.arange(order + 1, dtype=torch.float64)  # (window, order+1)
    pinv = torch.linalg.pinv(basis)  # row p: the weights of the polynomial's coefficient of x^p
    x0 = at / scale
    # d^deriv/dk^deriv of Σ_p a_p (k/m)^p at k = at: Σ_{p >= deriv} a_p p!/(p-deriv)! x0^(p-deriv) / m^deriv
    rows = [pinv[p] * (math.factorial(p) // math.factorial(p - deriv)) * x0 ** (p - deriv)
            for p in range(deriv, order + 1)]
    return torch.stack(rows).sum(0) / scale**deriv


_FFT_ABOVE = 2**22  # samples × taps beyond which correlate goes through the FFT (a 1M-row log: 100x faster)
_FFT_BLOCK = 2**25  # complex values per FFT block (512 MiB): the trailing dimensions are taken in blocks


def correlate(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Σ_j w_j x(k + j) along time, valid part: (N, ...) → (N - len(w) + 1, ...).

    Long signals go through the FFT (the same sum, rounding at 1e-15 of the largest value), short
    ones tap by tap.
    """
    N, W = x.shape[0], weights.shape[0]
    w = N - W + 1
    if N * W <= _FFT_ABOVE or W < 8:
        out = weights[0] * x[:w]
        for j in range(1, W):
            out = out + weights[j] * x[j:j + w]
        return out
    flat = x.reshape(N, -1)  # (N, C)
    size = 1 << (N + W - 2).bit_length()  # ≥ N + W - 1: no wrap-around into the valid part
    kernel = torch.fft.rfft(weights.flip(0).to(x.dtype), n=size)[:, None]  # correlation = convolution with w flipped
    step = max(1, _FFT_BLOCK // size)
    out = flat.new_empty(w, flat.shape[1])  # (w, C)
    for c in range(0, flat.shape[1], step):
        out[:, c:c + step] = torch.fft.irfft(torch.fft.rfft(flat[:, c:c + step], n=size, dim=0) * kernel, n=size,
                                             dim=0)[W - 1:N]
    return out.reshape(w, *x.shape[1:])


def held_out_cut(length: int, held_out: float) -> int:
    """Where a run of ``length`` samples splits: the first ``cut`` fitted, the last ``held_out`` fraction held out."""
    return length - int(round(held_out * length))


def smooth(run: LogRun, window: int, order: int, velocity: str = "smoothed", input_delay: float = 0.0) -> Motion:
    """(q̂, q̇, q̈) of one run by Savitzky–Golay, the half-window edges dropped; u and t at the same samples.

    ``input_delay`` (samples): the input logged in row k acts on the motion that much later, and
    the motion paired with it is the fitted polynomial's value there. A command held over the
    period (zero-order hold) acts on average half a sample after it is logged (0.5); add the
    robot's own compute and transport latency. Left uncorrected, half a sample at 2 ms biases
    the servo's J/k_p of eq. 10 by 1.6 % (0.25 · T/2 against 0.0155).
    """
    if velocity not in VELOCITY_SOURCES:
        raise ValueError(f'unknown velocity source "{velocity}"; choose one of {", ".join(VELOCITY_SOURCES)}')
    if order < 2 or order >= window:
        raise LogError(f"logs.order must be in [2, logs.window) = [2, {window}), got {order}")
    if run.t.shape[0] < window:
        raise LogError(f"log {run.path}: {run.t.shape[0]} rows, fewer than the differentiator's window of {window}")
    if velocity == "measured" and run.qd is None:
        raise LogError(f"log {run.path}: logs.velocity is measured but the log has no qd_<j> columns; "
                       "add them or set logs.velocity=smoothed")
    T, m = run.period, window // 2
    u = correlate(run.u, savgol_coefficients(window, order, 0))
    q, qd, qdd = (correlate(run.q, savgol_coefficients(window, order, d, at=input_delay)) / T**d for d in range(3))
    inner = slice(m, run.t.shape[0] - m)
    if velocity == "measured":
        qd = run.qd[inner]
    return Motion(run.t[inner], q, qd, qdd, u, run.q[inner], run.u[inner])


def samples(runs: list[LogRun], window: int, order: int, velocity: str = "smoothed", held_out: float = 0.0,
            input_delay: float = 0.0) -> tuple[Motion, Motion | None]:
    """The runs' smoothed motions stacked, split in time: (fit part, held-out part or None).

    The held-out part is the last ``held_out`` fraction of each run (after smoothing), so it
    shares no sample, and no differentiator window centre, with the fit part.
    """
    fit, val = [], []
    for run in runs:
        m = smooth(run, window, order, velocity, input_delay)
        cut = held_out_cut(m.t.shape[0], held_out)
        if cut < 1:
            raise LogError(f"log {run.path}: nothing left to fit after holding out {held_out:.0%} of its samples")
        fit.append(m.select(slice(0, cut)))
        if cut < m.t.shape[0]:
            val.append(m.select(slice(cut, None)))
    return _cat(fit), (_cat(val) if val else None)


def _cat(parts: list[Motion]) -> Motion:
    return Motion(*(torch.cat([getattr(p, f) for p in parts]) for f in Motion.FIELDS))


# -- writing ------------------------------------------------------------------------------------
def write_log(path, t, q, u, qd=None, joints=None, mode: str | None = None) -> Path:
    """Write one run in the log format (CSV or NPZ by the suffix); ``t`` (N,), ``q``/``u``/``qd`` (N, n).

    ``mode`` (torque or servo: what u is) is declared in the file: ``# mode: <mode>`` before the CSV
    header, an array ``mode`` in the NPZ. A logger should always declare it (train.py and identify.py
    refuse a log that does not, unless ``logs.mode`` says it).
    """
    path = Path(path)
    if mode is not None and mode not in LOG_MODES:
        raise ValueError(f'unknown log mode "{mode}"; choose one of {", ".join(LOG_MODES)}')
    as_np = lambda a: None if a is None else np.asarray(torch.as_tensor(a, dtype=torch.float64).cpu())  # noqa: E731
    t, q, u, qd = as_np(t), as_np(q), as_np(u), as_np(qd)
    n = q.shape[1]
    if path.suffix.lower() == ".npz":
        arrays = {"t": t, "q": q, "u": u}
        if qd is not None:
            arrays["qd"] = qd
        if joints is not None:
            arrays["joints"] = np.array(list(joints))
        if mode is not None:
            arrays["mode"] = np.array(mode)
        np.savez(path, **arrays)
    elif path.suffix.lower() == ".csv":
        names = list(joints) if joints is not None else [str(k) for k in range(n)]
        header = ["t"] + [f"q_{j}" for j in names] + [f"u_{j}" for j in names]
        columns = [t[:, None], q, u]
        if qd is not None:
            header += [f"qd_{j}" for j in names]
            columns.append(qd)
        head = (f"# mode: {mode}\n" if mode is not None else "") + ",".join(header)
        np.savetxt(path, np.concatenate(columns, 1), delimiter=",", header=head, comments="", fmt="%.17g")
    else:
        raise ValueError(f"log {path}: unknown format {path.suffix!r}; allowed: {', '.join(LOG_SUFFIXES)}")
    return path


def record_log(plant, controller, reference, *, dt: float, control_dt: float, seed: int = 0,
               velocity: bool = False) -> dict:
    """A log from a simulated closed loop: what a real arm's logger would record, element 0 of the batch.

    Returns ``t`` (N,), ``q`` (N, n) as *measured* (the plant's sensor noise, quantization and
    backlash included), ``u`` (N, n) the commands, and ``qd`` (N, n) the true velocities when
    ``velocity`` (with the plant's velocity noise the controller saw is not recorded separately);
    ``mode`` is the plant's (what u is), for :func:`write_log`.
    """
    from ..sim.rollout import simulate

    with torch.no_grad():
        traj = simulate(plant, controller, reference, dt=dt, control_dt=control_dt, seed=seed)
    out = {"t": traj.t, "q": traj.q_meas[:, 0], "u": traj.u[:, 0], "mode": plant.mode}
    if velocity:
        out["qd"] = traj.qd[:, 0]
    return out
