"""Measured logs of the real arm: reading them, checking them, and differentiating them.

The paper trained its FF-NN on the real servo (N = 5000 input-motion pairs). A log is one run
of the arm under any controller, sampled at a fixed period:

* **CSV**: a header row, then one row per sample. Columns ``t`` (s), ``q_<j>`` (rad or m), the
  plant inputs ``u_<j>`` (torque command in N m, or position command in rad for a servo-mode
  arm) and, optionally, measured velocities ``qd_<j>``, where ``<j>`` is the joint's name (as in
  the URDF) or its index ``0 … n-1``. Other columns are ignored; lines starting with ``#`` are
  comments.
* **NPZ**: arrays ``t`` (N,), ``q`` (N, n), ``u`` (N, n), optionally ``qd`` (N, n) and ``joints``
  (n,) of joint names (the columns are then put in the robot's joint order).
* **A directory**: every ``*.csv`` and ``*.npz`` in it, in name order, each its own run (nothing
  is differentiated across the boundary between two runs).

Every problem is one line naming the file and the row (the file's line for CSV, the sample index
for NPZ): a missing column, a value that is not a number or not finite, time that does not
increase, a sampling period that changes (the differentiator needs a uniform grid), too few rows.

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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..schema import at_least, boolean, one_of, rule

__all__ = ["LogError", "LogRun", "Motion", "LogSettings", "VELOCITY_SOURCES", "LOG_SUFFIXES", "load_logs",
           "savgol_coefficients", "correlate", "held_out_cut", "smooth", "samples", "write_log", "record_log"]

LOG_SUFFIXES = (".csv", ".npz")
VELOCITY_SOURCES = ("smoothed", "measured")
PERIOD_TOLERANCE = 0.01  # a sampling period may differ from the run's median by this fraction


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
    rows: tuple[int, ...] | None = field(default=None, repr=False)  # CSV: the file line of each sample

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
    """Config section ``logs``: how measured logs (``data=``) are differentiated and split."""

    window: int = rule(_odd_window, "an odd number of samples >= 5")  # Savitzky-Golay window
    order: int = at_least(2)  # polynomial degree (>= 2: the FF-NN needs q̈), below the window
    velocity: str = one_of(VELOCITY_SOURCES)  # smoothed: q̇ from the differentiator; measured: the log's qd columns
    held_out: float = rule(lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < 1,
                           "a fraction in [0, 1)")  # the last part of each run, kept out of fitting
    input_delay: float = rule(lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 5,
                              "a number of samples in [0, 5]")  # the input of row k acts on the motion this much later
    exclude_saturated: bool = boolean()  # drop samples where the actuator was at its limit (not the inverse model)


# -- reading ------------------------------------------------------------------------------------
def load_logs(path, joints=None, dof: int | None = None) -> list[LogRun]:
    """The runs in ``path`` (a CSV or NPZ file, or a directory of them), checked.

    ``joints`` (the robot's joint names) lets CSV columns be named by joint; ``dof`` (or
    ``len(joints)``) is the number of joints every run must have.
    """
    path = Path(path)
    if not path.exists():
        raise LogError(f"log {path}: no such file or directory")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in LOG_SUFFIXES and p.is_file())
        if not files:
            raise LogError(f"log directory {path}: no {' or '.join(LOG_SUFFIXES)} files in it")
    elif path.suffix.lower() in LOG_SUFFIXES:
        files = [path]
    else:
        raise LogError(f"log {path}: unknown format {path.suffix!r}; allowed: {', '.join(LOG_SUFFIXES)}")
    joints = None if joints is None else tuple(joints)
    n = len(joints) if joints is not None else dof
    runs = []
    for f in files:
        run = _read_csv(f, joints, n) if f.suffix.lower() == ".csv" else _in_joint_order(_read_npz(f, n), joints)
        if n is None:
            n = run.dof
        _check_time(run)
        runs.append(run)
    return runs


def _column_names(header: list[str], prefix: str, joints, n: int | None, where: str, required: bool):
    """Column indices of ``<prefix>_<j>`` for every joint (by name or by index), or None if absent and optional."""
    index = {name.strip(): i for i, name in enumerate(header)}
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
    if not required and not any(h.strip().startswith(prefix + "_") for h in header):
        return None
    by = f"{prefix}_<joint name> ({', '.join(joints)}) or " if joints else ""
    count = f" for {n} joints" if n is not None else ""
    have = ", ".join(h.strip() for h in header)
    raise LogError(f"log {where}: missing columns {by}{prefix}_0 … {prefix}_<n-1>{count}; the header has: {have}")


def _read_csv(path: Path, joints, n: int | None) -> LogRun:
    with open(path, newline="") as fh:
        lines = [(k, row) for k, row in enumerate(csv.reader(fh), start=1)
                 if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    if not lines:
        raise LogError(f"log {path}: empty file (a header row t, q_<j>, u_<j>[, qd_<j>] is needed)")
    header_line, header = lines[0]
    if "t" not in [h.strip() for h in header]:
        raise LogError(f"log {path}, row {header_line}: missing column t (s) in the header "
                       f"({', '.join(h.strip() for h in header)})")
    qi = _column_names(header, "q", joints, n, str(path), required=True)
    n = len(qi)
    ui = _column_names(header, "u", joints, n, str(path), required=True)
    vi = _column_names(header, "qd", joints, n, str(path), required=False)
    ti = [h.strip() for h in header].index("t")
    wanted = [ti] + qi + ui + (vi or [])
    names = [header[i].strip() for i in wanted]
    values = np.empty((len(lines) - 1, len(wanted)))
    for r, (line, row) in enumerate(lines[1:]):
        if len(row) < len(header):
            raise LogError(f"log {path}, row {line}: {len(row)} values, the header has {len(header)} columns")
        for c, i in enumerate(wanted):
            try:
                x = float(row[i])
            except ValueError:
                value = row[i].strip()
                raise LogError(f"log {path}, row {line}: column {names[c]} is {value!r}, not a number") from None
            if not math.isfinite(x):
                raise LogError(f"log {path}, row {line}: column {names[c]} is {x}; every value must be finite")
            values[r, c] = x
    data = torch.from_numpy(values)
    return LogRun(path, data[:, 0], data[:, 1:1 + n], data[:, 1 + n:1 + 2 * n], data[:, 1 + 2 * n:] if vi else None,
                  joints, tuple(line for line, _ in lines[1:]))


def _read_npz(path: Path, n: int | None) -> LogRun:
    try:
        archive = np.load(path, allow_pickle=False)
    except Exception as exc:  # a corrupt or foreign file
        raise LogError(f"log {path}: not a readable NPZ archive ({type(exc).__name__}: {exc})") from None
    with archive:
        for key in ("t", "q", "u"):
            if key not in archive.files:
                raise LogError(f"log {path}: missing array {key!r} (has: {', '.join(archive.files) or 'none'}); "
                               "needed: t (N,), q (N, n), u (N, n), optional qd (N, n)")
        arrays = {k: archive[k] for k in ("t", "q", "u", "qd", "joints") if k in archive.files}
    t = arrays["t"]
    if t.ndim != 1 or t.shape[0] < 2:
        raise LogError(f"log {path}: t must have shape (N,) with N >= 2, got {t.shape}")
    for key in ("q", "u", "qd"):
        if key not in arrays:
            continue
        a = arrays[key]
        if a.ndim == 1:
            a = arrays[key] = a[:, None]
        if a.ndim != 2 or a.shape[0] != t.shape[0] or (n is not None and a.shape[1] != n) \
                or a.shape[1] != arrays["q"].reshape(t.shape[0], -1).shape[1]:
            want = f"({t.shape[0]}, {n if n is not None else 'n'})"
            raise LogError(f"log {path}: {key} must have shape {want} (N samples, one column per joint), "
                           f"got {a.shape}")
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
    joints = tuple(str(j) for j in arrays["joints"]) if "joints" in arrays else None
    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    return LogRun(path, as_t(t), as_t(arrays["q"]), as_t(arrays["u"]),
                  as_t(arrays["qd"]) if "qd" in arrays else None, joints)


def _in_joint_order(run: LogRun, joints) -> LogRun:
    """An NPZ run whose ``joints`` array names its columns, in the robot's joint order (an error if they differ)."""
    if joints is None or run.joints is None or run.joints == joints:
        return run
    if sorted(run.joints) != sorted(joints):
        raise LogError(f"log {run.path}: its joints {list(run.joints)} are not the robot's {list(joints)}")
    order = [run.joints.index(j) for j in joints]
    return LogRun(run.path, run.t, run.q[:, order], run.u[:, order], None if run.qd is None else run.qd[:, order],
                  tuple(joints), run.rows)


def _row(run: LogRun, k: int) -> int:
    """The row to name for sample k: the CSV file's line, or the NPZ sample index."""
    return run.rows[k] if run.rows is not None else k


def _check_time(run: LogRun) -> None:
    steps = run.t.diff()
    bad = torch.nonzero(steps <= 0)
    if len(bad):
        k = int(bad[0]) + 1
        raise LogError(f"log {run.path}, row {_row(run, k)}: time {float(run.t[k])} s does not increase "
                       f"(previous {float(run.t[k - 1])} s); t must be strictly increasing")
    period = float(torch.median(steps))
    off = torch.nonzero((steps - period).abs() > PERIOD_TOLERANCE * period)
    if len(off):
        k = int(off[0]) + 1
        raise LogError(f"log {run.path}, row {_row(run, k)}: sampling step {float(steps[k - 1]):.6g} s differs from "
                       f"the run's period {period:.6g} s by more than {PERIOD_TOLERANCE:.0%}; the differentiator needs "
                       "uniform sampling (split the log at the gap or resample it)")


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


def correlate(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Σ_j w_j x(k + j) along time, valid part: (N, ...) → (N - len(w) + 1, ...)."""
    w = x.shape[0] - weights.shape[0] + 1
    out = weights[0] * x[:w]
    for j in range(1, weights.shape[0]):
        out = out + weights[j] * x[j:j + w]
    return out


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
def write_log(path, t, q, u, qd=None, joints=None) -> Path:
    """Write one run in the log format (CSV or NPZ by the suffix); ``t`` (N,), ``q``/``u``/``qd`` (N, n)."""
    path = Path(path)
    as_np = lambda a: None if a is None else np.asarray(torch.as_tensor(a, dtype=torch.float64).cpu())  # noqa: E731
    t, q, u, qd = as_np(t), as_np(q), as_np(u), as_np(qd)
    n = q.shape[1]
    if path.suffix.lower() == ".npz":
        arrays = {"t": t, "q": q, "u": u}
        if qd is not None:
            arrays["qd"] = qd
        if joints is not None:
            arrays["joints"] = np.array(list(joints))
        np.savez(path, **arrays)
    elif path.suffix.lower() == ".csv":
        names = list(joints) if joints is not None else [str(k) for k in range(n)]
        header = ["t"] + [f"q_{j}" for j in names] + [f"u_{j}" for j in names]
        columns = [t[:, None], q, u]
        if qd is not None:
            header += [f"qd_{j}" for j in names]
            columns.append(qd)
        np.savetxt(path, np.concatenate(columns, 1), delimiter=",", header=",".join(header), comments="",
                   fmt="%.17g")
    else:
        raise ValueError(f"log {path}: unknown format {path.suffix!r}; allowed: {', '.join(LOG_SUFFIXES)}")
    return path


def record_log(plant, controller, reference, *, dt: float, control_dt: float, seed: int = 0,
               velocity: bool = False) -> dict[str, torch.Tensor]:
    """A log from a simulated closed loop: what a real arm's logger would record, element 0 of the batch.

    Returns ``t`` (N,), ``q`` (N, n) as *measured* (the plant's sensor noise, quantization and
    backlash included), ``u`` (N, n) the commands, and ``qd`` (N, n) the true velocities when
    ``velocity`` (with the plant's velocity noise the controller saw is not recorded separately).
    """
    from ..sim.rollout import simulate

    with torch.no_grad():
        traj = simulate(plant, controller, reference, dt=dt, control_dt=control_dt, seed=seed)
    out = {"t": traj.t, "q": traj.q_meas[:, 0], "u": traj.u[:, 0]}
    if velocity:
        out["qd"] = traj.qd[:, 0]
    return out
