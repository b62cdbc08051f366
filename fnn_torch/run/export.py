"""Export a controller as a self-contained step for a real-time loop: NumPy only, or compiled by numba.

    export_controller(controller, nominal, mode, out_dir, format="numpy")   # an in-memory controller
    export_run(run_dir, format="numba")                                     # a train.py run's controller

write a directory that needs neither torch nor fnn_torch:

* ``controller.py``: ``load(directory) -> Controller``; ``Controller.step(q, qd, q_ref, qd_ref, qdd_ref) -> u``
  (each a length-n float64 array; the integral of the error is held between calls), ``reset()``;
* ``params.npz``: weights, gains and the nominal model's kinematic tree and inertias (the decoupling);
* ``manifest.json``: controller, mode, dof, joint names, control period, units of u, robot fingerprint,
  the SHA-256 of ``params.npz`` and ``controller.py``, and ``unfinished`` where the run was not.

An export checks itself. ``load()`` refuses, in one line (``ExportIntegrityError``, a ``ValueError``
defined in ``controller.py``) naming the file, the field, the value found and the one expected: a
changed ``params.npz`` or ``controller.py`` (hash), a manifest that disagrees with the parameters (dof,
dt, limits, the flags the step branches on), an array of the wrong name, shape or dtype, a non-finite
parameter, an index out of range. ``step()`` never returns a non-finite u: it raises
``ExportRuntimeError`` (a ``ValueError``) for a non-finite input and for finite inputs whose u or ∫e
come out non-finite, and leaves the state alone; a loop then holds its last safe command (or brakes)
and calls ``reset()`` before it resumes.

The export dir is written beside ``out_dir`` (``.<name>.export-<pid>-<hex>``) and renamed into place;
"exists / overwrite" is decided by the rename itself (Linux ``renameat2``: ``RENAME_NOREPLACE``
without overwrite, so of two concurrent exports into one dir exactly one succeeds and the other
refuses; ``RENAME_EXCHANGE`` with it, so a reader sees the old export or the new one, never none, and
the old one is removed only after the swap). Only a directory that is an export (its manifest, no file
an export does not write) is ever replaced. A kill at any point leaves the old export or nothing at
``out_dir``; the temp dirs of dead writers are removed by the next export beside it. A run that did not
finish (no ``last.pt``, or a stage other than ``done``) is exported only with ``allow_unfinished=True``,
and its manifest then says where it stopped.

The step is written once, in scalar loops (:func:`_step` and the functions it calls, copied verbatim
into ``controller.py``): ``format="numba"`` compiles it with ``numba.njit`` (cached beside the file), while
``format="numpy"`` runs the same code as plain Python on lists. Both equal the torch controller to
rounding (float64): the same operations in the same order, except the RNEA, whose sums run in another order.

Exportable (SPEC §5): the proposed ``FNNController`` (FF-NN linear or tanh, per joint or all joints,
with or without bias; FN-GS with Gaussian, bell or triangular memberships, Table 1 or full PID rules,
integral and output limits; torque mode with the decoupling ``τ = FFNN + M̂(q) u_FN`` or with the nominal
bias ``τ = FFNN + RNEA(q, q̇, u_FN)``, servo mode ``u = u_FF + u_FN``), FF-NN + PID, the FF-NN alone, the
tuned PID and the fuzzy gain-scheduled PID (singleton or paper defuzzification). Not exported: computed
torque and model-referenced GS (``ctc``, ``mrgs``) and the ``TorqueToServo`` wrapper. The decoupling runs
the RNEA (RBDA §5.3) on the nominal model's full tree: revolute and prismatic joints, fixed links already
merged, locked joints already welded, mimic joints through ``q_full = J q + o`` and ``τ = Jᵀ τ_full``,
armature on the diagonal.
"""

from __future__ import annotations

import errno
import functools
import hashlib
import importlib.util
import inspect
import json
import math
import os
import re
import shutil
import textwrap
import time
import uuid
from pathlib import Path

import numpy as np
import torch

from ..control.controllers import TunablePID
from ..control.ffnn import FFNN
from ..control.fuzzy import FNGS
from ..control.fuzzy_pid import FuzzyGainPID
from ..control.proposed import FNNController, NoFeedback
from ..control.registry import CONTROLLERS, EXPORTABLE, PARTS, composed_of
from ..model.robot import RobotModel
from ..schema import kill_point
from .rundir import check_owner, mark_dir
from .serialization import kind_of

__all__ = ["FORMATS", "EXPORTABLE", "ExportError", "export_controller", "export_run", "load_exported",
           "controller_parameters"]

FORMATS = ("numpy", "numba")
FORMAT_VERSION = 2  # 2: sha256 of params.npz and controller.py in the manifest, load() checks the export

# flags[...] of the kernel (int64): what the step computes
FF_KINDS = {"none": 0, "linear": 1, "tanh": 2}  # flags[0]; flags[1] all_joints, flags[2] output bias
FB_KINDS = {"none": 0, **{kind: p.kernel for kind, p in PARTS.items() if p.kernel}}  # flags[3], by part kind
MEMBERSHIPS = {"gaussian": 0, "bell": 1, "triangular": 2}  # flags[4] of the FN-GS
DEFUZZIFICATIONS = {"singleton": 0, "paper": 1}  # flags[4] of the fuzzy gain-scheduled PID
COUPLINGS = {"none": 0, "mass_matrix": 1, "rnea": 2}  # flags[5]: u_fb, M̂(q) u_fb, RNEA(q, q̇, u_fb)
# flags[6]: add q_d (the PID's position feed-forward, servo mode); flags[7]: output limit on;
# flags[8]: the FN-GS's or the fuzzy PID's integral is incremental (z = ∫ K_i e_p dt) rather than positional (K_i ∫e_p)
INTEGER_ARRAYS = ("flags", "parents", "prismatic", "coordinate")  # int64 in params.npz; the others float64
# manifest "kind" of each "<FF-NN present>:<feedback>" the exporter writes (the registry's names, checked at load)
EXPORT_KINDS = {f"{int(ff)}:{part}": kind for ff in (True, False) for part in (*PARTS, "none")
                if (kind := composed_of(ff, None if part == "none" else part))}
KERNEL_ARRAYS = ("flags", "scalars", "w1", "w2", "b1", "b2", "input_scale", "output_scale", "centers", "widths",
                 "scales", "rule_gains", "pid_gains", "fgs_ranges", "fgs_scales", "fgs_tables", "parents", "prismatic",
                 "R0", "R1", "R2", "P0", "P1", "axis", "mass", "h", "Io", "armature", "gravity", "coordinate",
                 "multiplier", "offset")
BODY_COLUMNS = 34  # workspace per body (see _rnea)
SCRATCH_COLUMNS = 17  # workspace per joint (see _step)


class ExportError(ValueError):
    """A controller, option or output directory that cannot be exported (one line, says what is allowed)."""


# ---------------------------------------------------------------------------------------------
# The runtime: copied verbatim into controller.py (math and NumPy only; numba compiles the kernels)
# ---------------------------------------------------------------------------------------------
# _rnea is the recursion of fnn_torch.model.dynamics._rnea_tree in scalar loops, for numba and plain
# Python (the library's layouts are torch). It is held to the library by construction:
# tests/test_dynamics_export.py runs it, plain and compiled, against inverse_dynamics and
# mass_matrix_times on random chains and trees (prismatic joints, armature) to 1e-12.
def _rnea(nb, use_gravity, parents, prismatic, R0, R1, R2, P0, P1, axis, mass, h, Io, armature, gravity, body):
    """τ = RNEA(q, q̇, q̈) of the full tree (RBDA §5.3, Table 5.1), body-frame, angular-first.

    In: ``body[i][30:33]`` = q_i, q̇_i, q̈_i. Out: ``body[i][33]`` = τ_i (armature included). Columns of
    body i: 0-8 R_i (row-major, body i's frame in its parent's), 9-11 p_i, 12-14 ω, 15-17 v, 18-20 ω̇,
    21-23 v̇, 24-26 n, 27-29 f. Joint model (RBDA Table 4.1): revolute R = R0 + sin q R1 + cos q R2
    (Rodrigues), p = P0; prismatic R = R0, p = P0 + q P1. ``use_gravity=0``, q̇ = 0: τ = M(q) q̈.
    """
    for i in range(nb):
        b = body[i]
        q, qd, qdd = b[30], b[31], b[32]
        if prismatic[i] == 1:
            for k in range(9):
                b[k] = R0[i][k]
            for k in range(3):
                b[9 + k] = P0[i][k] + q * P1[i][k]
        else:
            s, c = math.sin(q), math.cos(q)
            for k in range(9):
                b[k] = R0[i][k] + s * R1[i][k] + c * R2[i][k]
            for k in range(3):
                b[9 + k] = P0[i][k]
        lam = parents[i]
        if lam < 0:  # the base at rest, accelerating with a_0 = (0, -g): gravity as a base acceleration
            wx = wy = wz = ox = oy = oz = ax = ay = az = 0.0
            gx, gy, gz = (-gravity[0], -gravity[1], -gravity[2]) if use_gravity == 1 else (0.0, 0.0, 0.0)
        else:
            pb = body[lam]
            wx, wy, wz, ox, oy, oz = pb[12], pb[13], pb[14], pb[15], pb[16], pb[17]
            ax, ay, az, gx, gy, gz = pb[18], pb[19], pb[20], pb[21], pb[22], pb[23]
        px, py, pz = b[9], b[10], b[11]
        # v_λ + ω_λ × p and v̇_λ + ω̇_λ × p
        ux, uy, uz = ox + (wy * pz - wz * py), oy + (wz * px - wx * pz), oz + (wx * py - wy * px)
        sx, sy, sz = gx + (ay * pz - az * py), gy + (az * px - ax * pz), gz + (ax * py - ay * px)
        for r in range(3):  # ω = Rᵀ ω_λ, v = Rᵀ (v_λ + ω_λ × p), likewise for the accelerations
            b[12 + r] = b[r] * wx + b[3 + r] * wy + b[6 + r] * wz
            b[15 + r] = b[r] * ux + b[3 + r] * uy + b[6 + r] * uz
            b[18 + r] = b[r] * ax + b[3 + r] * ay + b[6 + r] * az
            b[21 + r] = b[r] * sx + b[3 + r] * sy + b[6 + r] * sz
        ex, ey, ez = axis[i][0], axis[i][1], axis[i][2]
        if prismatic[i] == 1:  # v += a q̇; v̇ += a q̈ + q̇ ω × a
            b[15], b[16], b[17] = b[15] + ex * qd, b[16] + ey * qd, b[17] + ez * qd
            w = (b[12], b[13], b[14])
            b[21] = b[21] + ex * qdd + qd * (w[1] * ez - w[2] * ey)
            b[22] = b[22] + ey * qdd + qd * (w[2] * ex - w[0] * ez)
            b[23] = b[23] + ez * qdd + qd * (w[0] * ey - w[1] * ex)
        else:  # ω += a q̇; ω̇ += a q̈ + q̇ ω × a; v̇ += q̇ v × a
            b[12], b[13], b[14] = b[12] + ex * qd, b[13] + ey * qd, b[14] + ez * qd
            w, v = (b[12], b[13], b[14]), (b[15], b[16], b[17])
            b[18] = b[18] + ex * qdd + qd * (w[1] * ez - w[2] * ey)
            b[19] = b[19] + ey * qdd + qd * (w[2] * ex - w[0] * ez)
            b[20] = b[20] + ez * qdd + qd * (w[0] * ey - w[1] * ex)
            b[21] = b[21] + qd * (v[1] * ez - v[2] * ey)
            b[22] = b[22] + qd * (v[2] * ex - v[0] * ez)
            b[23] = b[23] + qd * (v[0] * ey - v[1] * ex)
        # f_i = I_i a_i + v_i ×* I_i v_i with I (ω, v) = (I_o ω + h × v, m v - h × ω)
        m, hx, hy, hz, I = mass[i], h[i][0], h[i][1], h[i][2], Io[i]
        wx, wy, wz, vx, vy, vz = b[12], b[13], b[14], b[15], b[16], b[17]
        ax, ay, az, sx, sy, sz = b[18], b[19], b[20], b[21], b[22], b[23]
        hn0 = I[0] * wx + I[1] * wy + I[2] * wz + (hy * vz - hz * vy)
        hn1 = I[3] * wx + I[4] * wy + I[5] * wz + (hz * vx - hx * vz)
        hn2 = I[6] * wx + I[7] * wy + I[8] * wz + (hx * vy - hy * vx)
        hf0, hf1, hf2 = m * vx - (hy * wz - hz * wy), m * vy - (hz * wx - hx * wz), m * vz - (hx * wy - hy * wx)
        b[24] = I[0] * ax + I[1] * ay + I[2] * az + (hy * sz - hz * sy) + (wy * hn2 - wz * hn1) + (vy * hf2 - vz * hf1)
        b[25] = I[3] * ax + I[4] * ay + I[5] * az + (hz * sx - hx * sz) + (wz * hn0 - wx * hn2) + (vz * hf0 - vx * hf2)
        b[26] = I[6] * ax + I[7] * ay + I[8] * az + (hx * sy - hy * sx) + (wx * hn1 - wy * hn0) + (vx * hf1 - vy * hf0)
        b[27] = m * sx - (hy * az - hz * ay) + (wy * hf2 - wz * hf1)
        b[28] = m * sy - (hz * ax - hx * az) + (wz * hf0 - wx * hf2)
        b[29] = m * sz - (hx * ay - hy * ax) + (wx * hf1 - wy * hf0)
    for i in range(nb - 1, -1, -1):  # τ_i = S_iᵀ f_i; f_λ += X_iᵀ f_i (f_λ += R f, n_λ += R n + p × R f)
        b = body[i]
        off = 27 if prismatic[i] == 1 else 24
        b[33] = axis[i][0] * b[off] + axis[i][1] * b[off + 1] + axis[i][2] * b[off + 2] + armature[i] * b[32]
        lam = parents[i]
        if lam >= 0:
            pb = body[lam]
            f0 = b[0] * b[27] + b[1] * b[28] + b[2] * b[29]
            f1 = b[3] * b[27] + b[4] * b[28] + b[5] * b[29]
            f2 = b[6] * b[27] + b[7] * b[28] + b[8] * b[29]
            px, py, pz = b[9], b[10], b[11]
            pb[24] = pb[24] + (b[0] * b[24] + b[1] * b[25] + b[2] * b[26]) + (py * f2 - pz * f1)
            pb[25] = pb[25] + (b[3] * b[24] + b[4] * b[25] + b[5] * b[26]) + (pz * f0 - px * f2)
            pb[26] = pb[26] + (b[6] * b[24] + b[7] * b[25] + b[8] * b[26]) + (px * f1 - py * f0)
            pb[27], pb[28], pb[29] = pb[27] + f0, pb[28] + f1, pb[29] + f2
    return 0


def _ffnn(j, n, hidden, flags, w1, w2, b1, b2, input_scale, output_scale, q_ref, qd_ref, qdd_ref):
    """u_FF,j of joint j's network (eq. 11-13): ψ_i = f(Σ_k ω_ik I_k / s_k + b_i), Φ̂ = (Σ_i ω_i ψ_i + b) s_out.

    Inputs I = [r, ṙ, r̈] of joint j (eq. 11) or, with ``flags[1]``, x1 = [q_d, q̇_d, q̈_d] of all joints (eq. 8).
    """
    m = 3 * n if flags[1] == 1 else 3
    out = 0.0
    for i in range(hidden):
        s = 0.0
        for k in range(m):
            if flags[1] == 1:  # x1 = [q_d1..q_dn, q̇_d1.., q̈_d1..]
                x = q_ref[k] if k < n else (qd_ref[k - n] if k < 2 * n else qdd_ref[k - 2 * n])
            else:
                x = q_ref[j] if k == 0 else (qd_ref[j] if k == 1 else qdd_ref[j])
            s += w1[j][i][k] * (x / input_scale[j][k])
        if flags[0] == 2:
            s = math.tanh(s + b1[j][i])
        out += w2[j][i] * s
    if flags[2] == 1:
        out = out + b2[j]
    return out * output_scale[j]


def _log_membership(kind, x, c, width):
    """log A(x): Gaussian -½ ((x - c)/σ)², bell -log(1 + ((x - c)/a)⁴), triangular log(max(0, 1 - |x - c|/a) + 1e-6)."""
    if kind == 0:
        d = (x - c) / width
        return -0.5 * (d * d)
    if kind == 1:
        d = (x - c) / width
        d2 = d * d
        return -math.log1p(d2 * d2)
    return math.log(max(1.0 - abs(x - c) / width, 0.0) + 1e-6)


def _fngs(j, flags, centers, widths, scales, rule_gains, e_p, e_v, integral, scratch):
    """u_FN,j = K_p e_p + K_i ∫e_p + K_v e_v with eq. 30's scheduled gains K = Σ_i μ̄_i k_i (eq. 18-19, 26);
    with ``flags[8]`` (incremental integral) u_FN,j = K_p e_p + z + K_v e_v, z the state.

    μ̄_(3 i1 + i2) = Ā_i1(e_p / s_p) Ā_i2(e_v / s_v), each input's memberships normalised as a softmax of
    log A (``scratch[j][0:6]``), as the torch FN-GS does. K_i goes to ``scratch[j][16]``.
    """
    row = scratch[j]
    for inp in range(2):
        x = (e_p if inp == 0 else e_v) / scales[j][inp]
        top = -math.inf
        for s in range(3):
            la = _log_membership(flags[4], x, centers[j][inp][s], widths[j][inp][s])
            row[3 * inp + s] = la
            top = max(top, la)
        total = 0.0
        for s in range(3):
            a = math.exp(row[3 * inp + s] - top)
            row[3 * inp + s] = a
            total += a
        for s in range(3):
            row[3 * inp + s] = row[3 * inp + s] / total
    kp = ki = kv = 0.0
    for i1 in range(3):
        for i2 in range(3):
            mu = row[i1] * row[3 + i2]
            r = 3 * i1 + i2
            kp += mu * rule_gains[j][0][r]
            ki += mu * rule_gains[j][1][r]
            kv += mu * rule_gains[j][2][r]
    row[16] = ki
    if flags[8] == 1:
        return (kp * e_p + integral) + kv * e_v
    return (kp * e_p + ki * integral) + kv * e_v


def _fgs_pid(j, flags, fgs_ranges, fgs_scales, fgs_tables, e, ed, integral, scratch):
    """K_p e + K_i ∫e + K_d ė with the gains of the fuzzy gain-scheduled PID (Zhao et al. 1993,
    fnn_torch.control.fuzzy_pid).

    Triangles on 3 clip(x / x_M, ±1) centred at -3..3 (``scratch[j][0:14]``), product firing μ_ij = A_i B_j;
    K' = Σ μ_ij [Big] (``flags[4] = 0``, singleton) or Σ μ_ij x_ij (1, the paper's log sets); α = Σ μ_ij α_ij;
    K_p = K_p,min + (K_p,max - K_p,min) K_p', K_d likewise, K_i = K_p² / (α K_d). Tables: Big of K_p, of K_d, α.
    """
    row = scratch[j]
    for inp in range(2):
        x = (e if inp == 0 else ed) / fgs_scales[inp][j]
        x = min(max(x, -1.0), 1.0)
        total = 0.0
        for i in range(7):
            a = max(1.0 - abs(3.0 * x - (i - 3.0)), 0.0)
            row[7 * inp + i] = a
            total += a
        for i in range(7):
            row[7 * inp + i] = row[7 * inp + i] / total
    kp_n = kd_n = alpha = 0.0
    for i in range(7):
        for k in range(7):
            mu = row[i] * row[7 + k]
            big_p, big_d = fgs_tables[0][i][k], fgs_tables[1][i][k]
            if flags[4] == 1:  # x = 1 - e^(-4μ) (Big) or e^(-4μ) (Small)
                big_p = big_p + (1.0 - 2.0 * big_p) * math.exp(-4.0 * mu)
                big_d = big_d + (1.0 - 2.0 * big_d) * math.exp(-4.0 * mu)
            kp_n += mu * big_p
            kd_n += mu * big_d
            alpha += mu * fgs_tables[2][i][k]
    kp_min, kp_max, kd_min, kd_max = fgs_ranges[0][j], fgs_ranges[1][j], fgs_ranges[2][j], fgs_ranges[3][j]
    kp = kp_min + (kp_max - kp_min) * kp_n
    kd = kd_min + (kd_max - kd_min) * kd_n
    ki = kp * kp / (alpha * kd)
    row[16] = ki
    if flags[8] == 1:  # incremental: the state z = ∫ K_i e dt carries the integral gain
        return (kp * e + integral) + kd * ed
    return (kp * e + ki * integral) + kd * ed


def _integrate(integral, e, dt, limit, u, output_limit, limited):
    """Anti-windup ∫e ← clamp(∫e + e dt, ±limit), frozen while u is saturated in the direction e pushes it."""
    if limited == 1 and ((u >= output_limit and e > 0) or (u <= -output_limit and e < 0)):
        e = 0.0
    new = integral + dt * e
    if math.isfinite(limit):
        new = min(max(new, -limit), limit)
    return new


def _step(q, qd, q_ref, qd_ref, qdd_ref, integral, u, flags, scalars, w1, w2, b1, b2, input_scale, output_scale,
          centers, widths, scales, rule_gains, pid_gains, fgs_ranges, fgs_scales, fgs_tables, parents, prismatic,
          R0, R1, R2, P0, P1, axis, mass, h, Io, armature, gravity, coordinate, multiplier, offset, body, scratch):
    """One control step: writes u (n) and the new ∫e (n); returns -1, or the index 0-4 of the first input
    (q, q̇, q_ref, q̇_ref, q̈_ref) that is not finite (then nothing is written), or 5 where a u_j, 6 where a
    new ∫e_j came out non-finite from finite inputs (then ∫e is not written; u is, but is not to be used).

    u = u_FF + C(u_fb), u_fb the FN-GS (``flags[3] = 1``), PID (2) or fuzzy gain-scheduled PID (3) feedback on
    e = q_ref - q, ė = q̇_ref - q̇, C = identity, M̂(q) · or RNEA(q, q̇, ·) by ``flags[5]``; a PID alone adds
    q_ref with ``flags[6]`` (servo mode).
    ``scratch[j]``: 0-13 memberships, 14 the new ∫e_j (written to ``integral`` once all is finite), 15 u_fb
    (then C(u_fb)), 16 the scheduled K_i (FN-GS, fuzzy PID).
    """
    n = len(q)
    for k in range(n):
        if not math.isfinite(q[k]):
            return 0
        if not math.isfinite(qd[k]):
            return 1
        if not math.isfinite(q_ref[k]):
            return 2
        if not math.isfinite(qd_ref[k]):
            return 3
        if not math.isfinite(qdd_ref[k]):
            return 4
    dt, limit, output_limit = scalars[0], scalars[1], scalars[2]
    limited = flags[7]
    for j in range(n):
        e_p, e_v = q_ref[j] - q[j], qd_ref[j] - qd[j]
        if flags[3] == 1:
            v = _fngs(j, flags, centers, widths, scales, rule_gains, e_p, e_v, integral[j], scratch)
        elif flags[3] == 2:
            v = (pid_gains[0][j] * e_p + pid_gains[1][j] * integral[j]) + pid_gains[2][j] * e_v
        elif flags[3] == 3:
            v = _fgs_pid(j, flags, fgs_ranges, fgs_scales, fgs_tables, e_p, e_v, integral[j], scratch)
        else:
            v = 0.0
        if flags[6] == 1:
            v = v + q_ref[j]
        if limited == 1:
            v = min(max(v, -output_limit), output_limit)
        scratch[j][15] = v
        if flags[3] == 1 and flags[8] == 1:  # z += K_i e_p dt, |z| <= limit · max_i k_iI
            top = 0.0
            for r in range(9):
                top = max(top, rule_gains[j][1][r])
            bound = limit * top if math.isfinite(limit) else math.inf
            scratch[j][14] = _integrate(integral[j], scratch[j][16] * e_p, dt, bound, v, output_limit, limited)
        elif flags[3] == 3 and flags[8] == 1:  # z += K_i e dt, |z| <= limit · K_p,min² / (max α · K_d,max)
            top = 0.0
            for i in range(7):
                for k in range(7):
                    top = max(top, fgs_tables[2][i][k])
            floor = fgs_ranges[0][j] * fgs_ranges[0][j] / (top * fgs_ranges[3][j])
            bound = limit * floor if math.isfinite(limit) else math.inf
            scratch[j][14] = _integrate(integral[j], scratch[j][16] * e_p, dt, bound, v, output_limit, limited)
        elif flags[3] != 0:
            scratch[j][14] = _integrate(integral[j], e_p, dt, limit, v, output_limit, limited)
        else:
            scratch[j][14] = integral[j]
    if flags[5] != 0:  # M̂(q) u_fb (at rest, no gravity) or RNEA(q, q̇, u_fb), through q_full = J q + o
        nb = len(parents)
        for b in range(nb):
            c = coordinate[b]
            body[b][30] = multiplier[b] * q[c] + offset[b]
            body[b][31] = multiplier[b] * qd[c] if flags[5] == 2 else 0.0
            body[b][32] = multiplier[b] * scratch[c][15]
        _rnea(nb, 1 if flags[5] == 2 else 0, parents, prismatic, R0, R1, R2, P0, P1, axis, mass, h, Io, armature,
              gravity, body)
        for j in range(n):
            scratch[j][15] = 0.0
        for b in range(nb):  # τ = Jᵀ τ_full
            c = coordinate[b]
            scratch[c][15] = scratch[c][15] + multiplier[b] * body[b][33]
    hidden = len(w2[0]) if len(w2) > 0 else 0
    for j in range(n):
        if flags[0] != 0:
            u[j] = _ffnn(j, n, hidden, flags, w1, w2, b1, b2, input_scale, output_scale, q_ref, qd_ref,
                         qdd_ref) + scratch[j][15]
        else:
            u[j] = scratch[j][15]
    for j in range(n):  # finite inputs can still overflow (q = 1e300): such a u is never returned
        if not math.isfinite(u[j]):
            return 5
        if not math.isfinite(scratch[j][14]):
            return 6
    for j in range(n):
        integral[j] = scratch[j][14]
    return -1


KERNELS = ("_rnea", "_ffnn", "_log_membership", "_fngs", "_fgs_pid", "_integrate", "_step")  # njit'ed in this order
_COMPILED = [False]


def _compile_kernels():
    """Replace the kernels of this module by their ``numba.njit`` versions (cached beside the file).

    numba's cache records the name of the module a kernel was compiled in and imports it again when it
    loads the cache, so the kernels always count as module ``controller`` (see :func:`_as_controller`),
    whatever name this file was imported under.
    """
    if _COMPILED[0]:
        return
    try:
        import numba
    except ImportError:
        raise ImportError("this controller was exported with format numba, which needs numba "
                          "(pip install numba); or export it again with format numpy") from None
    g = globals()
    for name in KERNELS:
        g[name].__module__ = "controller"
        g[name] = numba.njit(cache=True)(g[name])
    _COMPILED[0] = True


def _as_controller():
    """Context: ``sys.modules["controller"]`` names this module's namespace (unless a module of that name is
    already imported), for numba to find while it compiles the kernels or loads their cache."""
    import contextlib
    import sys
    import types

    @contextlib.contextmanager
    def registered():
        if "controller" in sys.modules:
            yield
            return
        alias = types.ModuleType("controller")
        vars(alias).update(globals())
        sys.modules["controller"] = alias
        try:
            yield
        finally:
            sys.modules.pop("controller", None)
    return registered()


class ExportIntegrityError(ValueError):
    """An export dir that is not as export.py wrote it (one line: the file, the field, found and expected)."""


class ExportRuntimeError(ValueError):
    """A step refused (a non-finite or misshapen input, or a non-finite u or ∫e from finite inputs); the state
    is left as it was. A real-time loop holds its last safe command (or brakes) and calls ``reset()``."""


def _sha256(path) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _refuse(path, what, found, expected):
    raise ExportIntegrityError(f"{path}: {what} is {found}, expected {expected}; refused: the export was edited or "
                               "damaged after export.py wrote it (export it again)")


def _code(manifest_path, table, field, value):
    """The flag value of the manifest's ``field`` (a name of ``table``)."""
    if value not in table:
        _refuse(manifest_path, field, repr(value), f"one of {', '.join(map(repr, table))}")
    return table[value]


def _manifest_flags(manifest_path, m) -> list:
    """flags[0..8] as the manifest describes the controller (its ffnn, feedback, coupling and options)."""
    ff, feedback = m.get("ffnn"), _code(manifest_path, FB_KINDS, "feedback", m.get("feedback"))
    if ff is not None and not isinstance(ff, dict):
        _refuse(manifest_path, "ffnn", repr(ff), "null or the FF-NN's options")
    mode_flag = 0
    if feedback == 1:
        mode_flag = _code(manifest_path, MEMBERSHIPS, "membership", m.get("membership"))
    elif feedback == 3:
        mode_flag = _code(manifest_path, DEFUZZIFICATIONS, "defuzzification", m.get("defuzzification"))
    return [_code(manifest_path, FF_KINDS, "ffnn.activation", ff.get("activation")) if ff else 0,
            int(bool(ff and ff.get("all_joints"))), int(bool(ff and ff.get("bias"))), feedback, mode_flag,
            _code(manifest_path, COUPLINGS, "coupling", m.get("coupling")), int(bool(m.get("position_feedforward"))),
            int(m.get("output_limit") is not None), int(feedback in (1, 3) and m.get("integral") == "incremental")]


def _array_shapes(n, nb, flags, hidden) -> dict:
    """Every params.npz array's shape for n joints, nb bodies and an FF-NN (flags[0], [1]) of ``hidden`` units."""
    m = 1 if flags[0] == 0 else (3 * n if flags[1] == 1 else 3)  # the FF-NN's inputs (a 1-wide dummy without one)
    joint = {"w1": (n, hidden, m), "w2": (n, hidden), "b1": (n, hidden), "b2": (n,), "input_scale": (n, m),
             "output_scale": (n,), "centers": (n, 2, 3), "widths": (n, 2, 3), "scales": (n, 2), "rule_gains": (n, 3, 9),
             "pid_gains": (3, n), "fgs_ranges": (4, n), "fgs_scales": (2, n), "fgs_tables": (3, 7, 7)}
    body = {name: (nb, 9) for name in ("R0", "R1", "R2", "Io")}
    body.update({name: (nb, 3) for name in ("P0", "P1", "axis", "h")})
    body.update({name: (nb,) for name in ("parents", "prismatic", "mass", "armature", "coordinate", "multiplier",
                                          "offset")})
    return {"flags": (9,), "scalars": (3,), "gravity": (3,), **joint, **body}


def _checked_export(directory):
    """(manifest, arrays) of the export dir, every check of the module docstring passed (else ExportIntegrityError).

    The manifest's hashes hold params.npz and controller.py (this file too, where it is another copy);
    the manifest's own fields must agree with the parameters they describe.
    """
    directory = Path(directory)
    manifest_path, params_path = directory / "manifest.json", directory / "params.npz"
    try:
        m = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as exc:
        raise ExportIntegrityError(f"{manifest_path} cannot be read as JSON ({type(exc).__name__}: "
                                   f"{str(exc).splitlines()[0] if str(exc) else ''}); export it again") from None
    if not isinstance(m, dict) or m.get("format_version") != FORMAT_VERSION:
        found = m.get("format_version") if isinstance(m, dict) else type(m).__name__
        _refuse(manifest_path, "format_version", repr(found), f"{FORMAT_VERSION} (this controller.py's)")
    if m.get("format") not in ("numpy", "numba"):
        _refuse(manifest_path, "format", repr(m.get("format")), "'numpy' or 'numba'")
    hashes = m.get("sha256") if isinstance(m.get("sha256"), dict) else {}
    files = [(params_path, "params.npz"), (directory / "controller.py", "controller.py")]
    here = globals().get("__file__")  # the code that runs: load(directory) of another copy must be the same code
    if here and Path(here).resolve() != files[1][0].resolve():
        files.append((Path(here), "controller.py"))
    for path, key in files:
        if not path.is_file():
            raise ExportIntegrityError(f"{path} is missing; an export dir holds controller.py, params.npz and "
                                       "manifest.json (export it again)")
        digest = _sha256(path)
        if digest != hashes.get(key):
            _refuse(path, "sha256", digest[:16] + "...", f"{str(hashes.get(key))[:16]}... ({manifest_path}: {key})")
    try:
        with np.load(params_path, allow_pickle=False) as data:
            names = sorted(data.files)
            arrays = {name: data[name] for name in names}
    except Exception as exc:  # a damaged zip, an object array (pickle is never loaded)
        raise ExportIntegrityError(f"{params_path} cannot be read as plain arrays ({type(exc).__name__}: {exc}); "
                                   "export it again") from None
    if names != sorted(KERNEL_ARRAYS):
        _refuse(params_path, "the set of arrays", ", ".join(names), ", ".join(sorted(KERNEL_ARRAYS)))
    for name in KERNEL_ARRAYS:
        want = "int64" if name in INTEGER_ARRAYS else "float64"
        if arrays[name].dtype != np.dtype(want):
            _refuse(params_path, f"the dtype of {name}", arrays[name].dtype, want)
    flags, n = arrays["flags"], m.get("dof")
    if flags.shape != (9,):
        _refuse(params_path, "the shape of flags", flags.shape, (9,))
    expected = _manifest_flags(manifest_path, m)
    for k in range(9):
        if int(flags[k]) != expected[k]:
            described = f"feedback {m.get('feedback')!r}, coupling {m.get('coupling')!r}, ffnn {m.get('ffnn')}"
            _refuse(params_path, f"flags[{k}]", int(flags[k]), f"{expected[k]}, as manifest.json describes the "
                    f"controller ({described})")
    held = arrays["output_scale"].shape[0] if arrays["output_scale"].ndim == 1 else None  # (n,): the joints stepped
    if isinstance(n, bool) or not isinstance(n, int) or n != held:
        _refuse(manifest_path, "dof", repr(n), f"{held}, the joints params.npz holds (output_scale has shape "
                f"{arrays['output_scale'].shape})")
    for field in ("joint_names", "joint_types", "u_units"):
        if not isinstance(m.get(field), list) or len(m[field]) != n:
            _refuse(manifest_path, f"the length of {field}", len(m.get(field) or ()), f"dof = {n}")
    nb = arrays["parents"].shape[0] if arrays["parents"].ndim == 1 else -1
    hidden = arrays["w2"].shape[1] if arrays["w2"].ndim == 2 and flags[0] != 0 else 1
    for name, shape in _array_shapes(n, nb, flags, hidden).items():
        if arrays[name].shape != shape:
            _refuse(params_path, f"the shape of {name}", arrays[name].shape,
                    f"{shape} for dof = {n} ({manifest_path}) and {nb} bodies")
    for name in KERNEL_ARRAYS:  # scalars: below (the integral limit may be inf)
        a = arrays[name]
        if name not in (*INTEGER_ARRAYS, "scalars") and not np.isfinite(a).all():
            k = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
            _refuse(params_path, f"{name}[{', '.join(map(str, k))}]", a[k], "a finite number")
    dt, limit, output_limit = (float(x) for x in arrays["scalars"])
    if not (0 < dt < math.inf and limit > 0 and 0 <= output_limit < math.inf):
        _refuse(params_path, "scalars (dt, integral limit, output limit)", (dt, limit, output_limit),
                "0 < dt < inf, integral limit > 0 (inf: none), 0 <= output limit < inf")
    for field, found, want in (("dt", m.get("dt"), dt), ("integral_limit", m.get("integral_limit", math.inf), limit),
                               ("output_limit", m.get("output_limit") or 0.0, output_limit)):
        if not isinstance(found, (int, float)) or float(found) != want:
            _refuse(manifest_path, field, repr(found), f"{want!r}, the value params.npz steps with")
    parents, body = arrays["parents"], np.arange(nb)
    for name, ok, allowed in (("parents", (parents >= -1) & (parents < body), "-1 <= parents[i] < i"),
                              ("prismatic", (arrays["prismatic"] == 0) | (arrays["prismatic"] == 1), "0 or 1"),
                              ("coordinate", (arrays["coordinate"] >= 0) & (arrays["coordinate"] < n),
                               f"a joint index 0..{n - 1}")):
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            _refuse(params_path, f"{name}[{i}]", int(arrays[name][i]), allowed)
    _check_values(manifest_path, params_path, m, arrays, flags, n)
    return m, arrays


def _check_values(manifest_path, params_path, m, arrays, flags, n):
    """What the manifest says against what params.npz holds, and the values the controller's math needs (a width,
    a scale or a range the exporter can never write): each refused in one line."""
    feedback, has_ffnn = m.get("feedback"), int(flags[0] != 0)
    kind = EXPORT_KINDS.get(f"{has_ffnn}:{feedback}")
    if kind is not None and m.get("kind") != kind:
        _refuse(manifest_path, "kind", repr(m.get("kind")), f"{kind!r}, the controller params.npz holds")
    if m.get("controller") in EXPORT_KINDS.values() and m.get("controller") != m.get("kind"):
        _refuse(manifest_path, "controller", repr(m.get("controller")), f"{m.get('kind')!r} (its kind)")
    if has_ffnn and (m.get("ffnn") or {}).get("hidden") != arrays["w2"].shape[1]:
        _refuse(manifest_path, "ffnn.hidden", repr((m.get("ffnn") or {}).get("hidden")),
                f"{arrays['w2'].shape[1]}, the hidden units params.npz holds")
    mode, prismatic = m.get("mode"), [t == "prismatic" for t in m.get("joint_types") or ()]
    if mode not in ("servo", "torque"):
        _refuse(manifest_path, "mode", repr(mode), "'servo' or 'torque'")
    units = [("N" if p else "N m") if mode == "torque" else ("m (position command)" if p else "rad (position command)")
             for p in prismatic]
    if m.get("u_units") != units:
        _refuse(manifest_path, "u_units", m.get("u_units"), f"{units} for mode {mode!r}")
    names = m.get("joint_names")
    if not all(isinstance(x, str) and x for x in names) or len(set(names)) != len(names):
        _refuse(manifest_path, "joint_names", names, "distinct non-empty names, one per joint")
    checks = [("mass", arrays["mass"] >= 0, "a mass >= 0"), ("armature", arrays["armature"] >= 0, "an armature >= 0")]
    if flags[3] == 1:  # the FN-GS: widths and scales divide, k = w² and the k_v cap
        checks += [("widths", arrays["widths"] > 0, "a width > 0"), ("scales", arrays["scales"] > 0, "a scale > 0"),
                   ("rule_gains", arrays["rule_gains"] >= 0, "a gain k = w² >= 0")]
        kv_max = m.get("kv_max")
        if kv_max is not None:
            checks.append(("rule_gains", np.concatenate([np.ones_like(arrays["rule_gains"][:, :2]) > 0,
                                                          arrays["rule_gains"][:, 2:] <= kv_max], 1),
                           f"k_v <= kv_max = {kv_max}"))
    elif flags[3] == 2:
        checks.append(("pid_gains", arrays["pid_gains"] >= 0, "a gain >= 0"))
    elif flags[3] == 3:  # the fuzzy PID: K_p,min >= 0, K_d,min > 0 (K_i divides by it), ranges ordered
        r = arrays["fgs_ranges"]
        order = np.stack([r[0] >= 0, r[1] >= r[0], r[2] > 0, r[3] >= r[2]])
        checks += [("fgs_ranges", order, "K_p,min >= 0, K_p,max >= K_p,min, K_d,min > 0, K_d,max >= K_d,min"),
                   ("fgs_scales", arrays["fgs_scales"] > 0, "a scale > 0"),
                   ("fgs_tables", np.stack([(arrays["fgs_tables"][0] == 0) | (arrays["fgs_tables"][0] == 1),
                                            (arrays["fgs_tables"][1] == 0) | (arrays["fgs_tables"][1] == 1),
                                            (arrays["fgs_tables"][2] >= 2) & (arrays["fgs_tables"][2] <= 5)]),
                    "0 or 1 in the K_p and K_d rule tables, 2..5 in the alpha table")]
    for name, ok, allowed in checks:
        if not ok.all():
            k = tuple(int(i) for i in np.argwhere(~ok)[0])
            _refuse(params_path, f"{name}[{', '.join(map(str, k))}]", arrays[name][k], allowed)


ARGUMENTS = ("q", "qd", "q_ref", "qd_ref", "qdd_ref")


class Controller:
    """The exported controller: ``u = step(q, qd, q_ref, qd_ref, qdd_ref)``, holding ∫e between calls.

    Units: q, q_ref in rad (m for prismatic joints), q̇ in rad/s, q̈_ref in rad/s²; u as
    ``manifest["u_units"]`` (N m or N in torque mode, a position command in rad or m in servo mode).
    Call ``step`` once per control period ``dt`` (s): the integral advances by e dt each call.

    Loading checks the export (``ExportIntegrityError``, see the module docstring). ``step`` raises
    ``ExportRuntimeError`` (also ``Controller.ExportRuntimeError``) instead of returning a non-finite u:
    hold the last safe command (or brake), and ``reset()`` before resuming; the state is unchanged.
    """

    ExportIntegrityError, ExportRuntimeError = ExportIntegrityError, ExportRuntimeError

    def __init__(self, directory):
        directory = Path(directory)
        self.manifest, arrays = _checked_export(directory)
        self.format = self.manifest["format"]
        self.dof = int(self.manifest["dof"])
        self.dt = float(arrays["scalars"][0])  # the period the integral advances by (= manifest["dt"], checked)
        self.joint_names = list(self.manifest["joint_names"])
        nb = len(arrays["parents"])
        body, scratch = np.zeros((nb, BODY_COLUMNS)), np.zeros((self.dof, SCRATCH_COLUMNS))
        self.compile_s = 0.0
        if self.format == "numba":
            _compile_kernels()
            self._args = tuple(np.ascontiguousarray(arrays[name]) for name in KERNEL_ARRAYS) + (body, scratch)
            self._integral, self._u = np.zeros(self.dof), np.zeros(self.dof)
            t0 = time.perf_counter()  # the first call compiles (or loads the cache)
            z = np.zeros(self.dof)
            with _as_controller():
                _step(z, z, z, z, z, np.zeros(self.dof), np.zeros(self.dof), *self._args)
            self.compile_s = time.perf_counter() - t0
        else:  # plain Python on lists: several times faster than element access to NumPy arrays
            self._args = tuple(arrays[name].tolist() for name in KERNEL_ARRAYS) + (body.tolist(), scratch.tolist())
            self._integral, self._u = [0.0] * self.dof, [0.0] * self.dof

    @classmethod
    def from_dir(cls, directory) -> "Controller":
        return cls(directory)

    def reset(self) -> None:
        """Zero the integral of the position error (a new trajectory)."""
        for j in range(self.dof):
            self._integral[j] = 0.0

    @property
    def integral(self) -> np.ndarray:
        """∫e (n,), rad s."""
        return np.array(self._integral, dtype=np.float64)

    def step(self, q, qd, q_ref, qd_ref, qdd_ref) -> np.ndarray:
        """u (n,) for the measured q, q̇ and the reference q_ref, q̇_ref, q̈_ref, each (n,) float64.

        Never a non-finite u: a misshapen or non-finite input, or finite inputs whose u or ∫e overflow
        (q = 1e300), raise ``ExportRuntimeError`` (one line: the joint, the inputs and ∫e) and leave ∫e as
        it was. A real-time loop then holds its last safe command (or brakes), and calls ``reset()``
        before it resumes tracking.
        """
        values = (q, qd, q_ref, qd_ref, qdd_ref)
        xs = []
        for name, x in zip(ARGUMENTS, values):
            if isinstance(x, (dict, str, bytes)) or np.iscomplexobj(x):
                raise ExportRuntimeError(f"{name} must be {self.dof} real numbers (one per joint {self.joint_names}), "
                                         f"got {type(x).__name__}")
            try:
                a = np.asarray(x, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ExportRuntimeError(f"{name} must be {self.dof} real numbers (one per joint "
                                         f"{self.joint_names}): {exc}") from None
            if a.shape != (self.dof,):
                raise ExportRuntimeError(f"{name} must have shape ({self.dof},), one value per joint "
                                         f"{self.joint_names}, got shape {a.shape}")
            xs.append(a if self.format == "numba" else a.tolist())
        bad = _step(xs[0], xs[1], xs[2], xs[3], xs[4], self._integral, self._u, *self._args)
        if 0 <= bad < 5:
            a = np.asarray(values[bad], dtype=np.float64)
            k = int(np.flatnonzero(~np.isfinite(a))[0])
            raise ExportRuntimeError(f"{ARGUMENTS[bad]}[{k}] is {a[k]}; every input must be finite")
        if bad >= 5:
            self._refuse_output(bad, values)
        return np.array(self._u, dtype=np.float64)

    def _refuse_output(self, bad, values):
        u = np.array(self._u, dtype=np.float64)
        new = np.array([row[14] for row in self._args[-1]], dtype=np.float64)  # the ∫e the step did not keep
        what, x = ("u", u) if bad == 5 else ("the new integral", new)
        j = int(np.flatnonzero(~np.isfinite(x))[0])
        state = "; ".join(f"{name} = [{', '.join(f'{v:.6g}' for v in np.asarray(a, dtype=np.float64))}]"
                          for name, a in zip((*ARGUMENTS, "integral"), (*values, self.integral)))
        raise ExportRuntimeError(f"{what}[{j}] (joint {self.joint_names[j]}) came out {x[j]} from finite inputs "
                                 f"({state}); step refused, state kept: hold the last safe command (or brake) "
                                 "and reset() before resuming")


# ---------------------------------------------------------------------------------------------
# The exporter (torch side)
# ---------------------------------------------------------------------------------------------
def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy().copy()


def _ffnn_arrays(ffnn: FFNN | None, n: int) -> tuple[dict, dict, list[int]]:
    """(arrays, manifest options, flags 0-2) of the feed-forward network; empty arrays without one."""
    if ffnn is None:
        empty = {"w1": np.zeros((n, 1, 1)), "w2": np.zeros((n, 1)), "b1": np.zeros((n, 1)), "b2": np.zeros(n),
                 "input_scale": np.ones((n, 1)), "output_scale": np.ones(n)}
        return empty, {}, [FF_KINDS["none"], 0, 0]
    if not isinstance(ffnn, FFNN):
        raise ExportError(f"feed-forward part {type(ffnn).__name__} cannot be exported; it must be an FFNN")
    if ffnn.activation not in ("linear", "tanh"):
        raise ExportError(f'FF-NN activation "{ffnn.activation}" cannot be exported; exportable: linear, tanh')
    hidden = ffnn.hidden
    arrays = {"w1": _np(ffnn.w1), "w2": _np(ffnn.w2),
              "b1": _np(ffnn.b1) if ffnn.activation != "linear" else np.zeros((n, hidden)),
              "b2": _np(ffnn.b2) if ffnn.bias else np.zeros(n),
              "input_scale": _np(ffnn.input_scale), "output_scale": _np(ffnn.output_scale)}
    options = {"hidden": hidden, "activation": ffnn.activation, "all_joints": ffnn.all_joints, "bias": ffnn.bias}
    return arrays, options, [FF_KINDS[ffnn.activation], int(ffnn.all_joints), int(ffnn.bias)]


def _feedback_arrays(fb, n: int) -> tuple[dict, dict, list[int], list[float]]:
    """(arrays, options, flags 3, 4 and 7, scalars dt, integral limit, output limit) of the feedback part."""
    arrays = {"centers": np.zeros((n, 2, 3)), "widths": np.ones((n, 2, 3)), "scales": np.ones((n, 2)),
              "rule_gains": np.zeros((n, 3, 9)), "pid_gains": np.zeros((3, n)), "fgs_ranges": np.ones((4, n)),
              "fgs_scales": np.ones((2, n)), "fgs_tables": np.zeros((3, 7, 7))}
    if isinstance(fb, NoFeedback):
        return arrays, {"feedback": "none"}, [FB_KINDS["none"], 0, 0, 0], [fb.dt, math.inf, 0.0]
    part = kind_of(fb)
    limit = getattr(fb, "output_limit", None)
    scalars = [fb.dt, fb.integral_limit, 0.0 if limit is None else float(limit)]
    if isinstance(fb, FNGS):
        if fb.membership not in MEMBERSHIPS:
            raise ExportError(f'FN-GS membership "{fb.membership}" cannot be exported; exportable: '
                              f'{", ".join(MEMBERSHIPS)}')
        arrays.update(centers=_np(fb.centers), widths=_np(fb.widths), scales=_np(fb.scales),
                      rule_gains=_np(fb.rule_gains))
        options = {"feedback": part, "membership": fb.membership, "use_table1": fb.use_table1,
                   "min_width": fb.min_width, "integral": fb.integral, "kv_max": fb.kv_max}
    elif isinstance(fb, TunablePID):
        arrays["pid_gains"] = _np(fb.gains)
        options = {"feedback": part}
    elif isinstance(fb, FuzzyGainPID):
        if fb.defuzzification not in DEFUZZIFICATIONS:
            raise ExportError(f'defuzzification "{fb.defuzzification}" cannot be exported; exportable: '
                              f'{", ".join(DEFUZZIFICATIONS)}')
        arrays.update(fgs_ranges=_np(fb.ranges), fgs_scales=_np(fb.scales),
                      fgs_tables=np.stack([_np(fb.kp_big), _np(fb.kd_big), _np(fb.alpha_rules)]))
        options = {"feedback": part, "defuzzification": fb.defuzzification, "integral": fb.integral}
    else:
        raise ExportError(f"feedback part {type(fb).__name__} cannot be exported; exportable: FNGS, TunablePID, "
                          "FuzzyGainPID, NoFeedback")
    options.update(integral_limit=fb.integral_limit, output_limit=limit)
    kind = FB_KINDS[part]
    mode_flag = MEMBERSHIPS[fb.membership] if kind == 1 else (DEFUZZIFICATIONS[fb.defuzzification] if kind == 3 else 0)
    incremental = int(kind in (1, 3) and fb.integral == "incremental")
    return arrays, options, [kind, mode_flag, int(limit is not None), incremental], scalars


def _tree_arrays(nominal: RobotModel) -> dict:
    """The nominal model's full tree (bodies in depth-first order) for the RNEA of :func:`_rnea`."""
    from ..model.dynamics import model_data

    if nominal.param_batch_shape != ():
        raise ExportError(f"the nominal model has batched dynamic parameters {tuple(nominal.param_batch_shape)}; "
                          "export one arm (unbatched parameters)")
    data = model_data(nominal)  # joint models R(q) = R0 + sin q R1 + cos q R2, p(q) = P0 + q P1, as torch has them
    nb = nominal.n_bodies
    m, c, Ic = _np(nominal.mass), _np(nominal.com), _np(nominal.inertia)
    Io = Ic + m[:, None, None] * ((c * c).sum(-1)[:, None, None] * np.eye(3) - c[:, :, None] * c[:, None, :])
    if nominal.mimic is None:
        coordinate, multiplier, offset = np.arange(nb), np.ones(nb), np.zeros(nb)
    else:
        mim = nominal.mimic
        coordinate, multiplier, offset = np.array(mim.coordinate), np.array(mim.multiplier), np.array(mim.offset)
    return {"parents": np.array(nominal.parents, dtype=np.int64),
            "prismatic": np.array([t == "prismatic" for t in nominal.body_joint_types], dtype=np.int64),
            "R0": _np(data.R0).reshape(nb, 9), "R1": _np(data.R1).reshape(nb, 9), "R2": _np(data.R2).reshape(nb, 9),
            "P0": _np(data.P0).reshape(nb, 3), "P1": _np(data.P1).reshape(nb, 3), "axis": _np(nominal.axis),
            "mass": m, "h": m[:, None] * c, "Io": Io.reshape(nb, 9), "armature": _np(nominal.armature),
            "gravity": _np(nominal.gravity), "coordinate": coordinate.astype(np.int64),
            "multiplier": multiplier.astype(np.float64), "offset": offset.astype(np.float64)}


def controller_parameters(controller, nominal: RobotModel, mode: str) -> tuple[dict, dict]:
    """(kernel arrays, manifest description) of an exportable controller (module docstring).

    ``controller``: an :class:`~fnn_torch.control.proposed.FNNController` (fnn, ffnn_pid, ffnn), a
    :class:`~fnn_torch.control.controllers.TunablePID` (pid) or a
    :class:`~fnn_torch.control.fuzzy_pid.FuzzyGainPID` (fgs_pid);
    ``nominal``: the controller's nominal model (joint names, fingerprint; the decoupling's tree is the
    controller's own ``nominal``, which must have the same fingerprint); ``mode``: the plant's, "torque" or
    "servo". Anything else is an :class:`ExportError`. Parameters are stored in float64.
    """
    if mode not in FNNController.MODES:
        raise ExportError(f'unknown mode "{mode}"; choose one of {", ".join(FNNController.MODES)}')
    if not isinstance(nominal, RobotModel):
        raise ExportError(f"nominal must be the controller's nominal RobotModel, got {type(nominal).__name__}")
    n = nominal.dof
    if getattr(controller, "dof", None) != n:
        raise ExportError(f"controller has {getattr(controller, 'dof', None)} joints but the nominal model "
                          f"{nominal.name!r} has {n}")
    position_ff, coupling, tree = 0, "none", nominal
    if isinstance(controller, FNNController):
        if controller.mode != mode:
            raise ExportError(f'controller is built for mode "{controller.mode}", but mode "{mode}" was given')
        ff, fb = controller.feedforward, controller.feedback
        if mode == "torque" and controller.nominal is not None:
            coupling, tree = ("rnea" if controller.nominal_bias else "mass_matrix"), controller.nominal
            if controller.nominal.fingerprint() != nominal.fingerprint():
                raise ExportError("the controller's decoupling model is not the nominal model given "
                                  f"({controller.nominal.fingerprint()} vs {nominal.fingerprint()})")
        part = None if isinstance(fb, NoFeedback) else kind_of(fb)
        kind = composed_of(True, part) or f"ffnn_{part or type(fb).__name__}"  # FF-NN + a feedback of no entry
    elif isinstance(controller, (TunablePID, FuzzyGainPID)):
        ff, fb, kind = None, controller, composed_of(False, kind_of(controller))
        position_ff = int(controller.feedforward == "position")
    else:
        raise ExportError(f"controller {type(controller).__name__} cannot be exported; exportable: FNNController "
                          "(FF-NN + FN-GS, FF-NN + PID, FF-NN alone), TunablePID and FuzzyGainPID "
                          f"({', '.join(EXPORTABLE)})")
    ff_arrays, ff_options, ff_flags = _ffnn_arrays(ff, n)
    fb_arrays, fb_options, fb_flags, scalars = _feedback_arrays(fb, n)
    if ff is not None and ff.dof != n:
        raise ExportError(f"FF-NN has {ff.dof} joints but the nominal model has {n}")
    flags = ff_flags + [fb_flags[0], fb_flags[1], COUPLINGS[coupling], position_ff, fb_flags[2], fb_flags[3]]
    arrays = {"flags": np.array(flags, dtype=np.int64), "scalars": np.array(scalars, dtype=np.float64),
              **ff_arrays, **fb_arrays, **_tree_arrays(tree)}
    description = {"kind": kind, "coupling": coupling, "position_feedforward": bool(position_ff),
                   "ffnn": ff_options or None, **fb_options}
    return {k: arrays[k] for k in KERNEL_ARRAYS}, description


def _u_units(nominal: RobotModel, mode: str) -> list[str]:
    prismatic = nominal.is_prismatic
    if mode == "torque":
        return ["N" if p else "N m" for p in prismatic]
    return ["m (position command)" if p else "rad (position command)" for p in prismatic]


def _runtime_source(manifest: dict) -> str:
    """controller.py: a header, the runtime of this module (verbatim) and ``load``."""
    from .. import __version__

    needs = ("NumPy and numba (the step compiles with numba.njit, cached in __pycache__/)"
             if manifest["format"] == "numba" else "NumPy only (the step runs as plain Python)")
    doc = (f'"""Exported {manifest["controller"]} controller ({manifest["mode"]} mode, {manifest["dof"]} joints, '
           f'format {manifest["format"]}), written by fnn_torch {__version__} export.\n\n'
           f"Needs {needs}; no torch, no fnn_torch::\n\n"
           "    import controller                         # with this directory on sys.path\n"
           "    ctrl = controller.load()                  # params.npz and manifest.json beside this file\n"
           "    u = ctrl.step(q, qd, q_ref, qd_ref, qdd_ref)   # once per control period dt (manifest.json)\n"
           "    ctrl.reset()                              # zero the integral state\n\n"
           f"Joints: {', '.join(manifest['joint_names'])}; dt = {manifest['dt']} s; "
           f"u in {', '.join(sorted(set(manifest['u_units'])))}.\n\n"
           "load() checks the export and raises ExportIntegrityError (one line: the file, the field, the value\n"
           "found and the one expected) for a params.npz or controller.py whose SHA-256 is not the manifest's, a\n"
           "manifest that disagrees with the parameters (dof, dt, limits, flags), an array of the wrong name,\n"
           "shape or dtype, a non-finite parameter or an index out of range.\n\n"
           "step() never returns a non-finite u: for a non-finite input, or finite inputs whose u or integral\n"
           "overflow, it raises ExportRuntimeError (a ValueError) and keeps the integral as it was. The loop\n"
           "then holds its last safe command (or brakes), and calls reset() before it resumes tracking.\n"
           '"""\n')
    return doc + _runtime_body()


@functools.lru_cache(maxsize=1)
def _runtime_body() -> str:
    """The imports, constants and code of controller.py, the same for every export (inspect parses this
    module once per object: done once per process)."""
    constants = "\n".join(textwrap.fill(f"{name} = {globals()[name]!r}", 120, subsequent_indent="    ")
                          for name in ("FORMAT_VERSION", "INTEGER_ARRAYS", "EXPORT_KINDS", "KERNEL_ARRAYS",
                                       "BODY_COLUMNS", "SCRATCH_COLUMNS", "FF_KINDS", "FB_KINDS", "MEMBERSHIPS",
                                       "DEFUZZIFICATIONS", "COUPLINGS", "ARGUMENTS", "KERNELS"))
    parts = ["\nimport hashlib\nimport json\nimport math\nimport time\nfrom pathlib import Path\n\n"
             "import numpy as np\n\n" + constants + "\n_COMPILED = [False]"]
    for fn in (_rnea, _ffnn, _log_membership, _fngs, _fgs_pid, _integrate, _step, _compile_kernels, _as_controller,
               ExportIntegrityError, ExportRuntimeError, _sha256, _refuse, _code, _manifest_flags, _array_shapes,
               _checked_export, _check_values, Controller):
        parts.append(inspect.getsource(fn).rstrip())
    parts.append(textwrap.dedent('''\
        def load(directory=None) -> Controller:
            """The controller exported to ``directory`` (default: this file's directory); checks it first."""
            return Controller(Path(__file__).resolve().parent if directory is None else directory)'''))
    return "\n\n\n".join(parts) + "\n"


# -- writing the export dir: a temp dir beside it, renamed into place ------------------------------------
EXPORT_FILES = ("controller.py", "params.npz", "manifest.json", "__pycache__")  # what an export dir holds
AT_FDCWD, RENAME_NOREPLACE, RENAME_EXCHANGE = -100, 1, 2  # renameat2(2), Linux 3.15+


def _not_an_export(path: Path) -> str | None:
    """Why ``path`` is not an export dir that overwrite=true may replace (None: it is one)."""
    from .rundir import MARKER

    if path.is_symlink() or not path.is_dir():
        return "is a symbolic link" if path.is_symlink() else "is not a directory"
    try:
        owner = json.loads((path / MARKER).read_text()).get("script", "?") if (path / MARKER).exists() else "export"
    except (OSError, ValueError, AttributeError):
        owner = "?"
    if owner != "export":
        return f"is marked as {owner}.py's by its {MARKER}"
    try:
        manifest = json.loads((path / "manifest.json").read_text())
    except (OSError, ValueError):
        return "holds no readable manifest.json"
    if not isinstance(manifest, dict) or not {"format_version", "format", "controller"} <= manifest.keys():
        return "has a manifest.json that export.py did not write"
    other = sorted(p.name for p in path.iterdir() if p.name not in EXPORT_FILES and not p.name.startswith("."))
    if other:
        return f"also holds {', '.join(other[:3])}{' ...' if len(other) > 3 else ''}, which an export does not write"
    return None


def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
    """The early check (before any work); the rename decides again (:func:`_place`)."""
    if os.path.lexists(out_dir):
        if not overwrite:
            raise ExportError(f"export dir {out_dir} already exists; choose another out= or pass overwrite=true")
        why = _not_an_export(out_dir)
        if why:
            raise ExportError(f"{out_dir} exists and is not an export dir (it {why}); overwrite=true replaces only "
                              "a previous export")


def _temp_dir(out_dir: Path) -> Path:
    """A fresh ``.<name>.export-<pid>-<hex>`` beside ``out_dir``, once those of dead writers are removed (a pid
    not running on this machine: a kill -9 left it; a live writer's, or one whose pid was reused, is left)."""
    ours = re.compile(rf"\.{re.escape(out_dir.name)}\.export-(\d+)-[0-9a-f]{{8}}")
    for stale in out_dir.parent.iterdir():
        match = ours.fullmatch(stale.name)
        if match is None:
            continue
        try:
            os.kill(int(match.group(1)), 0)
        except ProcessLookupError:  # its writer is gone (killed): nothing will finish it
            shutil.rmtree(stale, ignore_errors=True)
        except PermissionError:  # alive, another user's
            pass
    tmp = out_dir.with_name(f".{out_dir.name}.export-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    return tmp


def _renameat2(src: Path, dst: Path, flag: int) -> bool:
    """renameat2(src, dst, flag): True when done, False where libc, kernel or file system lack it (OSError else)."""
    import ctypes

    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # not Linux, or glibc < 2.28
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(AT_FDCWD, os.fsencode(src), AT_FDCWD, os.fsencode(dst), flag) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(src), None, str(dst))


def _place(tmp: Path, out_dir: Path, overwrite: bool) -> None:
    """Rename the finished export ``tmp`` to ``out_dir``; "exists / overwrite" is decided by the rename itself.

    Without overwrite: ``RENAME_NOREPLACE`` (fallback ``os.rename``, which fails onto a non-empty dir), so
    of two exports racing for one dir exactly one lands. With overwrite: ``RENAME_EXCHANGE`` swaps old and
    new in one step (fallback: two renames, with an instant without either); what was swapped out is then
    checked to be an export (else swapped back and refused) and only then removed.
    """
    kill_point("export:before_rename")
    if not (overwrite and os.path.lexists(out_dir)):
        try:
            if not _renameat2(tmp, out_dir, RENAME_NOREPLACE):
                if os.path.lexists(out_dir):
                    raise FileExistsError(errno.EEXIST, "exists", str(out_dir))
                os.rename(tmp, out_dir)
            return
        except OSError as exc:
            if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR):
                raise
            if not overwrite:
                raise ExportError(f"export dir {out_dir} already exists (another export wrote it while this one "
                                  "ran); choose another out= or pass overwrite=true") from None
    why = _not_an_export(out_dir)  # overwrite: it exists (or appeared meanwhile)
    if why:
        raise ExportError(f"{out_dir} exists and is not an export dir (it {why}); overwrite=true replaces only a "
                          "previous export")
    if _renameat2(tmp, out_dir, RENAME_EXCHANGE):  # tmp now holds what out_dir held
        why = _not_an_export(tmp)
        if why:  # replaced by something else between the check and the swap: put it back
            _renameat2(tmp, out_dir, RENAME_EXCHANGE)
            raise ExportError(f"{out_dir} changed while exporting and is no longer an export dir (it {why}); "
                              "left as it is")
        old = tmp
    else:
        old = out_dir.with_name(f".{out_dir.name}.export-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        os.rename(out_dir, old)
        os.rename(tmp, out_dir)
    kill_point("export:after_rename")
    shutil.rmtree(old, ignore_errors=True)


def _write_manifest(directory: Path, manifest: dict) -> None:
    (directory / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")


def export_controller(controller, nominal: RobotModel, mode: str, out_dir, format: str = "numpy", *,
                      name: str | None = None, overwrite: bool = False, source: str = "in-memory",
                      unfinished: str | None = None) -> Path:
    """Write ``controller`` as a self-contained export dir (module docstring) and return its path.

    ``name``: the registry name recorded in the manifest (default: the detected kind); ``unfinished``: where
    the run it comes from stopped (recorded as the manifest's ``unfinished``). The directory is written beside
    ``out_dir``, loaded back through its own ``load()`` (every check of the runtime) and renamed into place;
    an existing ``out_dir`` is refused unless ``overwrite`` (then only a previous export is replaced), decided
    at the rename (:func:`_place`). ``format="numba"`` compiles the step once into the directory's numba
    cache; ``manifest["compile_s"]`` is how long that took.
    """
    if format not in FORMATS:
        raise ExportError(f'unknown export format "{format}"; choose one of {", ".join(FORMATS)}')
    if format == "numba" and importlib.util.find_spec("numba") is None:
        raise ExportError("format numba needs numba (pip install 'fnn_torch[deploy]'); or use format numpy")
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)
    with torch.no_grad():
        arrays, description = controller_parameters(controller, nominal, mode)
    from .. import __version__

    manifest = {"format_version": FORMAT_VERSION, "format": format, "controller": name or description["kind"],
                **description, "mode": mode, "dof": nominal.dof, "joint_names": list(nominal.joint_names),
                "joint_types": list(nominal.joint_types), "dt": float(arrays["scalars"][0]),
                "u_units": _u_units(nominal, mode), "robot": nominal.fingerprint(), "fnn_torch_version": __version__,
                "source": str(source), "numpy_version": np.__version__}
    if unfinished:
        manifest["unfinished"] = str(unfinished)
    if format == "numba":
        import numba

        manifest["numba_version"] = numba.__version__
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    kill_point("export:start")
    tmp = _temp_dir(out_dir)
    try:
        np.savez(tmp / "params.npz", **arrays)
        kill_point("export:params")
        (tmp / "controller.py").write_text(_runtime_source(manifest))
        manifest["sha256"] = {f: hashlib.sha256((tmp / f).read_bytes()).hexdigest()
                              for f in ("params.npz", "controller.py")}
        _write_manifest(tmp, manifest)
        ctrl = load_exported(tmp)  # the export checks itself as the robot will; numba: compiles into tmp/__pycache__
        if format == "numba":
            manifest["compile_s"] = round(ctrl.compile_s, 3)
            _write_manifest(tmp, manifest)
        mark_dir(tmp, "export")  # which script made the dir (fnn_torch.run.rundir): the others refuse it
        _place(tmp, out_dir, overwrite)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out_dir


def _check_source_hash(directory: Path, path: Path) -> None:
    """controller.py's SHA-256 against the manifest's, before importing it (load() checks it again, but only
    once the file has run: a check inside the file cannot protect against the file)."""
    try:
        manifest = json.loads((directory / "manifest.json").read_text())
    except (OSError, ValueError) as exc:
        raise ExportError(f"{directory / 'manifest.json'} cannot be read as JSON ({exc})") from None
    expected = (manifest.get("sha256") or {}).get("controller.py") if isinstance(manifest, dict) else None
    if expected is None:
        version = manifest.get("format_version", 1) if isinstance(manifest, dict) else None
        if isinstance(version, int) and not isinstance(version, bool) and version < 2:
            return  # an export of format 1 carries no hashes
        raise ExportError(f"{directory / 'manifest.json'}: no sha256 of controller.py; re-export the run")
    found = hashlib.sha256(path.read_bytes()).hexdigest()
    if found != expected:
        raise ExportError(f"{path}: sha256 is {found[:16]}..., expected {expected[:16]}... (manifest.json): the file "
                          "was edited or damaged; it was not run; re-export the run")


def load_exported(directory):
    """The ``Controller`` of an export dir, by importing its own controller.py (as a robot would).

    The module is imported under the name ``controller``, as ``import controller`` on the robot does:
    numba's cache records the module name its kernels were compiled in. A module of that name
    already in ``sys.modules`` is put back afterwards. The runtime's ``ExportIntegrityError`` (load()'s
    checks) is raised as an :class:`ExportError` with the same one-line message.
    """
    import sys

    directory = Path(directory)
    path = directory / "controller.py"
    if not path.is_file():
        raise ExportError(f"{directory} is not an export dir (no controller.py)")
    _check_source_hash(directory, path)  # before the file runs: an edited controller.py never executes here
    spec = importlib.util.spec_from_file_location("controller", path)
    module = importlib.util.module_from_spec(spec)
    previous = sys.modules.get("controller")
    sys.modules["controller"] = module
    try:
        spec.loader.exec_module(module)
        integrity = getattr(module, "ExportIntegrityError", ())  # an export of format 1 has none
        try:
            return module.load(directory)
        except integrity as exc:
            raise ExportError(str(exc)) from None
    finally:
        if previous is None:
            sys.modules.pop("controller", None)
        else:
            sys.modules["controller"] = previous


def export_run(run_dir, format: str = "numpy", controller: str | None = None, out_dir=None, *,
               overwrite: bool = False, allow_unfinished: bool = False) -> Path:
    """Export a controller of a train.py run: its main one by default, or ``controller`` (fnn, ffnn_pid, pid,
    ffnn), rebuilt from ``<run_dir>/.hydra/config.yaml`` and ``checkpoints/`` as evaluate.py rebuilds it.

    Default ``out_dir``: ``outputs/export/<run dir name>-<controller>-<format>``. A run that did not finish
    (no ``last.pt``, or its stage is not ``done``: evaluate.py's ``run_status``) is refused unless
    ``allow_unfinished``; then the manifest's ``unfinished`` says where it stopped.
    """
    from .checkpoint import CheckpointError
    from .config import validate
    from .evaluate import run_status
    from .rundir import RUN_SECTIONS, load_controllers, read_run_dir, run_experiment

    if format not in FORMATS:
        raise ExportError(f'unknown export format "{format}"; choose one of {", ".join(FORMATS)}')
    run_dir = Path(run_dir)
    ckpt_dir, train_cfg = read_run_dir(run_dir)
    train_cfg = validate(train_cfg, sections=list(RUN_SECTIONS))
    main_name = train_cfg["controller"]["name"]
    name = controller or main_name
    if name not in EXPORTABLE:
        why = f"({CONTROLLERS[name].export}) is not exported yet" if name in CONTROLLERS else "is unknown"
        raise ExportError(f"controller {name!r} {why}; exportable: {', '.join(EXPORTABLE)}")
    out_dir = Path(out_dir) if out_dir else Path("outputs") / "export" / f"{run_dir.name}-{name}-{format}"
    check_owner(out_dir, "export", key="out")  # not the working dir, the source tree nor another script's dir
    _check_out_dir(out_dir, overwrite)
    exp = run_experiment(train_cfg, "float64", "cpu")
    status = run_status(ckpt_dir, exp)  # "unfinished (stage main, epoch 3)", or None
    unfinished = status[len("unfinished ("):-1] if status else None
    if unfinished and not allow_unfinished:
        raise ExportError(f"run {run_dir} is unfinished ({unfinished}): its controller is not the trained one; "
                          "finish it (train.py ... resume=true) or pass allow_unfinished=true to export it as it is")
    found = load_controllers(ckpt_dir, exp, require_main=False)
    if name not in found:
        raise CheckpointError(f"{ckpt_dir} lacks the checkpoints of controller {name!r} (did the run stop before "
                              f"saving them?); this run has {', '.join(k for k in found if k in EXPORTABLE)}")
    return export_controller(found[name], exp.nominal, exp.plant.mode, out_dir, format, name=name,
                             overwrite=overwrite, source=str(run_dir.resolve()), unfinished=unfinished)
