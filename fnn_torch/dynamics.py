"""Rigid-body dynamics of a :class:`~fnn_torch.robot.RobotModel`, eq. 1 of the paper:

    M(q) q̈ + C(q, q̇) q̇ + G(q) = τ        (rigid bodies + armature; friction is the plant's)

Pure functions in Featherstone's names (RBDA = Featherstone, *Rigid Body Dynamics Algorithms*, 2008),
batched over any leading dimensions of the state and of the dynamic parameters, for float32 and
float64 on any device, differentiable (autograd) w.r.t. q, q̇, q̈, τ and every dynamic parameter.

Conventions
-----------
* Spatial vectors are angular-first, ``(ω, v)`` for motion and ``(n, f)`` for force, in the
  coordinates of the body they belong to; ``v`` is the velocity of the body-fixed point at the
  body frame's origin. The recursive algorithms keep the two 3-vector halves as separate tensors.
* ``R_i``, ``p_i``: orientation and origin of body i's frame in its parent's frame, so the
  motion transform parent → child is ``ω_i = R_iᵀ ω_λ``, ``v_i = R_iᵀ (v_λ + ω_λ × p_i)`` and the
  force transform child → parent is ``f_λ = R_i f_i``, ``n_λ = R_i n_i + p_i × R_i f_i``.
* Gravity enters as a fictitious base acceleration ``a_0 = (0, -g)`` (RBDA §5.3); ``g`` is
  ``robot.gravity`` (m/s², base frame, default (0, 0, -9.81)).
* Units: SI; q in rad (revolute) or m (prismatic), τ in N m or N.

Each public function validates its inputs (``check=True``); pass ``check=False`` in hot loops
whose inputs are already known good (rollouts, benchmarks, ``torch.compile``).
"""

from __future__ import annotations

import torch

from .robot import RobotModel

__all__ = [
    "inverse_dynamics",
    "mass_matrix",
    "gravity_torques",
    "bias_torques",
    "coriolis_matrix",
    "forward_dynamics",
    "kinetic_energy",
    "potential_energy",
    "forward_kinematics",
    "FORWARD_DYNAMICS_METHODS",
]


# ---------------------------------------------------------------------------------------------
# Input validation (public boundary only)
# ---------------------------------------------------------------------------------------------
def _check(robot: RobotModel, **arrays: torch.Tensor) -> None:
    if not isinstance(robot, RobotModel):
        raise ValueError(f"robot must be a RobotModel (see fnn_torch.load_robot), got {type(robot).__name__}")
    n = robot.dof
    shapes = [robot.param_batch_shape]
    for name, x in arrays.items():
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape (..., {n}), got {type(x).__name__}")
        if x.dim() == 0 or x.shape[-1] != n:
            raise ValueError(f"{name} must have shape (..., {n}) for robot {robot.name!r} with {n} joints, got {tuple(x.shape)}")
        if x.dtype != robot.dtype:
            raise ValueError(f"{name} has dtype {x.dtype} but robot {robot.name!r} is {robot.dtype}; use robot.to(dtype=...) or x.to({robot.dtype})")
        if x.device != robot.device:
            raise ValueError(f"{name} is on device {x.device} but robot {robot.name!r} is on {robot.device}; move one of them")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} contains non-finite values (nan or inf)")
        shapes.append(x.shape[:-1])
    try:
        torch.broadcast_shapes(*shapes)
    except RuntimeError:
        desc = ", ".join(f"{k}: {tuple(v.shape)}" for k, v in arrays.items())
        raise ValueError(f"batch shapes do not broadcast ({desc}; parameter batch {tuple(robot.param_batch_shape)})") from None


# ---------------------------------------------------------------------------------------------
# Small spatial helpers
# ---------------------------------------------------------------------------------------------
def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    if a.dim() != b.dim():  # linalg.cross broadcasts sizes but not the number of dimensions
        a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b)


def _rot_t(R: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Rᵀ x for R (..., 3, 3), x (..., 3)."""
    return (x.unsqueeze(-2) @ R).squeeze(-2)


def _rot(R: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """R x for R (..., 3, 3), x (..., 3)."""
    return (R @ x.unsqueeze(-1)).squeeze(-1)


def _skew(x: torch.Tensor) -> torch.Tensor:
    """[x]× (..., 3, 3) with [x]× y = x × y."""
    z = torch.zeros_like(x[..., 0])
    x0, x1, x2 = x.unbind(-1)
    return torch.stack([z, -x2, x1, x2, z, -x0, -x1, x0, z], -1).unflatten(-1, (3, 3))


class _Joints:
    """Constants of the joint models (built once per robot and cached on it).

    Revolute joint: R_i(q) = R_tree (I + sin q K + (1 - cos q) K²) (Rodrigues, K = [a]×), so both
    R_i and the 6x6 motion transform X_i(q) = [Rᵀ 0; -Rᵀ[p]× Rᵀ] are A0 + sin q A1 + (1 - cos q) A2
    with constant coefficients. Prismatic joint: R_i = R_tree, p_i(q) = p_tree + R_tree a q, so X_i
    is affine in q.
    """

    def __init__(self, robot: RobotModel):
        self.n = robot.dof
        self.parents = robot.parents
        self.prismatic = robot.is_prismatic
        K = _skew(robot.axis)  # (n, 3, 3)
        Rt = robot.tree_rot
        A = torch.stack([Rt, Rt @ K, Rt @ K @ K])  # (3, n, 3, 3)
        self.A0, self.A1, self.A2 = (x.unbind(0) for x in A.unbind(0))
        self.p = robot.tree_pos.unbind(0)
        Rta = (Rt @ robot.axis.unsqueeze(-1)).squeeze(-1)  # (n, 3)
        self.Rta = Rta.unbind(0)
        self.a = robot.axis.unbind(0)
        z3 = torch.zeros(3, dtype=Rt.dtype, device=Rt.device)
        self.S = [torch.cat([z3, a]) if pr else torch.cat([a, z3]) for a, pr in zip(self.a, self.prismatic)]  # S_i (6,)
        # 6x6 coefficients: X = X0 + s X1 + (1 - c) X2 (revolute) or X = X0 + q X1 (prismatic)
        Et = A.transpose(-1, -2)  # (3, n, 3, 3)
        P = _skew(robot.tree_pos)
        lower = -Et @ P
        X = _blocks(Et, torch.zeros_like(Et), lower, Et)  # (3, n, 6, 6)
        Xp1 = _blocks(torch.zeros_like(Rt), torch.zeros_like(Rt), -Rt.transpose(-1, -2) @ _skew(Rta), torch.zeros_like(Rt))
        self.X0, self.X1, self.X2 = (x.unbind(0) for x in X.unbind(0))
        self.Xp1 = Xp1.unbind(0)
        # component-first constants of the RNEA: [a]× (3, 3, 1), [p_tree]× (3, 3, 1), a (3, 1)
        self.K3 = [(Ka.unsqueeze(-1), Pa.unsqueeze(-1), a.unsqueeze(-1)) for Ka, Pa, a in zip(K.unbind(0), P.unbind(0), self.a)]

    def pose(self, i: int, qi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(R_i, p_i) of body i in its parent for joint positions qi (...,)."""
        if self.prismatic[i]:
            return self.A0[i].expand(*qi.shape, 3, 3), self.p[i] + self.Rta[i] * qi.unsqueeze(-1)
        s, c = torch.sin(qi)[..., None, None], torch.cos(qi)[..., None, None]
        return self.A0[i] + s * self.A1[i] + (1 - c) * self.A2[i], self.p[i].expand(*qi.shape, 3)

    def motion_x(self, i: int, qi: torch.Tensor) -> torch.Tensor:
        """6x6 motion transform parent → body i, (..., 6, 6)."""
        if self.prismatic[i]:
            return self.X0[i] + qi[..., None, None] * self.Xp1[i]
        s, c = torch.sin(qi)[..., None, None], torch.cos(qi)[..., None, None]
        return self.X0[i] + s * self.X1[i] + (1 - c) * self.X2[i]


def _blocks(a, b, c, d):
    """[[a, b], [c, d]] from 3x3 blocks (..., 6, 6)."""
    return torch.cat([torch.cat([a, b], -1), torch.cat([c, d], -1)], -2)


def _joints(robot: RobotModel) -> _Joints:
    """The robot's cached :class:`_Joints` (the kinematic tree is not learnable)."""
    cache = robot.__dict__.setdefault("_cache", {})
    if "joints" not in cache:
        cache["joints"] = _Joints(robot)
    return cache["joints"]


def _cached(robot: RobotModel, key: str, build):
    """``build(robot)`` cached on the robot while its dynamic parameters are constants.

    Parameters that require grad (learning, gradcheck) are recomputed every call so the graph
    reaches them; in-place edits are caught by the tensors' version counters.
    """
    params = (robot.mass, robot.com, robot.inertia)
    if torch.compiler.is_compiling() or any(p.requires_grad for p in params):
        return build(robot)
    stamp = tuple((p.data_ptr(), p._version) for p in params)
    cache = robot.__dict__.setdefault("_cache", {})
    hit = cache.get(key)
    if hit is None or hit[0] != stamp:
        hit = cache[key] = (stamp, build(robot))
    return hit[1]


def _body_inertia(robot: RobotModel):
    """Spatial inertia of each body at its frame origin: mass m, first moment h = m c, I_o (…, n, 3, 3)."""
    return _cached(robot, "body_inertia", _build_body_inertia)


def _build_body_inertia(robot: RobotModel):
    m, c, Ic = robot.mass, robot.com, robot.inertia
    h = m.unsqueeze(-1) * c
    eye = torch.eye(3, dtype=c.dtype, device=c.device)
    Io = Ic + m[..., None, None] * ((c * c).sum(-1)[..., None, None] * eye - c.unsqueeze(-1) * c.unsqueeze(-2))
    return m.unbind(-1), h.unbind(-2), Io.unbind(-3)


def _base_acc(robot: RobotModel, like: torch.Tensor, gravity: bool):
    zero = torch.zeros(3, dtype=like.dtype, device=like.device)
    return zero, (-robot.gravity if gravity else zero)


# ---------------------------------------------------------------------------------------------
# RNEA (RBDA §5.3)
# ---------------------------------------------------------------------------------------------
def _rot3(R: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """R x in the component-first layout: R (3, 3, B'), x (3, B) -> (3, B)."""
    return torch.addcmul(torch.addcmul(R[:, 0] * x[0], R[:, 1], x[1]), R[:, 2], x[2])


def _rot3_t(R: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Rᵀ x in the component-first layout."""
    return torch.addcmul(torch.addcmul(R[0] * x[0], R[1], x[1]), R[2], x[2])


def _cross3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a × b in the component-first layout, (3, B)."""
    return torch.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rnea_inertia3(robot: RobotModel, batch: torch.Size):
    """Per body: mass (B',), [h]× and I_o as (3, 3, B'), with B' = 1 for unbatched parameters."""
    m, h, Io = _body_inertia(robot)
    if robot.param_batch_shape == ():
        return [x.reshape(1) for x in m], [_skew(x).unsqueeze(-1) for x in h], [x.unsqueeze(-1) for x in Io]
    flat = lambda x, tail: x.expand(*batch, *tail).reshape(-1, *tail)  # noqa: E731
    return ([flat(x, ()) for x in m], [flat(_skew(x), (3, 3)).permute(1, 2, 0) for x in h],
            [flat(x, (3, 3)).permute(1, 2, 0) for x in Io])


_WIDE_BATCH = 256  # batch size from which the component-first RNEA is faster (measured on CPU)


def _rnea(robot: RobotModel, q, qd, qdd, gravity: bool = True, armature: bool = True) -> torch.Tensor:
    """RNEA (RBDA §5.3, Table 5.1); two layouts of the same recursion, chosen by batch size."""
    batch = torch.broadcast_shapes(q.shape[:-1], qd.shape[:-1], qdd.shape[:-1], robot.param_batch_shape)
    if batch.numel() >= _WIDE_BATCH:
        return _rnea_wide(robot, q, qd, qdd, gravity, armature)
    return _rnea_narrow(robot, q, qd, qdd, gravity, armature)


def _rnea_narrow(robot: RobotModel, q, qd, qdd, gravity: bool = True, armature: bool = True) -> torch.Tensor:
    """RNEA in the batch-first layout: few operations, for small batches (per-op overhead bound)."""
    J = _joints(robot)
    m, h, Io = _body_inertia(robot)
    qs, qds, qdds = q.unbind(-1), qd.unbind(-1), qdd.unbind(-1)
    zero, g0 = _base_acc(robot, q, gravity)
    w, v, dw, dv, R, p, n_, f_ = ([None] * J.n for _ in range(8))
    for i in range(J.n):
        Ri, pi = J.pose(i, qs[i])
        lam = J.parents[i]
        if lam < 0:  # base: at rest, accelerating with -g
            wi = zero.expand_as(pi)
            vi = wi
            dwi = wi
            dvi = _rot_t(Ri, g0)
        else:
            # ω_i = Rᵀ ω_λ, v_i = Rᵀ (v_λ + ω_λ × p), likewise for accelerations
            wi = _rot_t(Ri, w[lam])
            vi = _rot_t(Ri, v[lam] + _cross(w[lam], pi))
            dwi = _rot_t(Ri, dw[lam])
            dvi = _rot_t(Ri, dv[lam] + _cross(dw[lam], pi))
        s_qd = J.a[i] * qds[i].unsqueeze(-1)  # joint velocity along the axis
        if J.prismatic[i]:
            vi = vi + s_qd
            # a_i = X a_λ + S q̈ + v_i × S q̇
            dvi = dvi + J.a[i] * qdds[i].unsqueeze(-1) + _cross(wi, s_qd)
        else:
            wi = wi + s_qd
            dwi = dwi + J.a[i] * qdds[i].unsqueeze(-1) + _cross(wi, s_qd)
            dvi = dvi + _cross(vi, s_qd)
        # f_i = I_i a_i + v_i ×* I_i v_i, with I (ω, v) = (I_o ω + h × v, m v - h × ω)
        hn = _rot(Io[i], wi) + _cross(h[i], vi)
        hf = m[i].unsqueeze(-1) * vi - _cross(h[i], wi)
        n_[i] = _rot(Io[i], dwi) + _cross(h[i], dvi) + _cross(wi, hn) + _cross(vi, hf)
        f_[i] = m[i].unsqueeze(-1) * dvi - _cross(h[i], dwi) + _cross(wi, hf)
        w[i], v[i], dw[i], dv[i], R[i], p[i] = wi, vi, dwi, dvi, Ri, pi
    tau = [None] * J.n
    for i in reversed(range(J.n)):
        tau[i] = (J.a[i] * (f_[i] if J.prismatic[i] else n_[i])).sum(-1)  # τ_i = S_iᵀ f_i
        lam = J.parents[i]
        if lam >= 0:  # f_λ += X_iᵀ f_i
            Rf = _rot(R[i], f_[i])
            n_[lam] = n_[lam] + _rot(R[i], n_[i]) + _cross(p[i], Rf)
            f_[lam] = f_[lam] + Rf
    tau = torch.stack(torch.broadcast_tensors(*tau), -1)
    if armature:
        tau = tau + robot.armature * qdd
    return tau


def _rnea_wide(robot: RobotModel, q, qd, qdd, gravity: bool = True, armature: bool = True) -> torch.Tensor:
    """RNEA with every spatial quantity in a component-first layout, (3, B) vectors and (3, 3, B)
    rotations: a handful of large elementwise kernels per step instead of many tiny batched
    matmuls (2x faster at batch 4096, 2x slower at batch 1). Cross products with a constant
    vector c are applied as the matrix [c]×.""" 
    J = _joints(robot)
    n = J.n
    batch = torch.broadcast_shapes(q.shape[:-1], qd.shape[:-1], qdd.shape[:-1], robot.param_batch_shape)
    flat = lambda x: x.expand(*batch, n).reshape(-1, n).T  # (n, B)  # noqa: E731
    qs, qds, qdds = flat(q).unbind(0), flat(qd).unbind(0), flat(qdd).unbind(0)
    m, Hx, Io = _rnea_inertia3(robot, batch)
    K3 = J.K3  # per joint: [a]× (3, 3, 1), [p]× (3, 3, 1), a (3, 1)
    g0 = (-robot.gravity if gravity else torch.zeros_like(robot.gravity)).unsqueeze(-1)  # (3, 1), base acceleration
    st, RP, force = [None] * n, [None] * n, [None] * n
    for i in range(n):
        Ax, Px, a = K3[i]
        p = None  # a prismatic joint's origin moves: p(q) = p_tree + R_tree a q, crossed explicitly
        if J.prismatic[i]:
            R = J.A0[i].unsqueeze(-1)
            p = J.p[i].unsqueeze(-1) + J.Rta[i].unsqueeze(-1) * qs[i]
        else:  # R = A0 + sin q A1 + (1 - cos q) A2 (Rodrigues)
            s, c = torch.sin(qs[i]), torch.cos(qs[i])
            R = J.A0[i].unsqueeze(-1) + s * J.A1[i].unsqueeze(-1) + (1 - c) * J.A2[i].unsqueeze(-1)
        lam = J.parents[i]
        if lam < 0:  # base at rest, accelerating with -g
            w = v = dw = None
            dv = _rot3_t(R, g0)
        else:
            w0, v0, dw0, dv0 = st[lam]
            # ω = Rᵀ ω_λ, v = Rᵀ (v_λ + ω_λ × p) with ω_λ × p = -[p]× ω_λ; likewise for accelerations
            w = _rot3_t(R, w0)
            v = _rot3_t(R, v0 - _rot3(Px, w0) if p is None else v0 + _cross3(w0, p))
            dw = _rot3_t(R, dw0)
            dv = _rot3_t(R, dv0 - _rot3(Px, dw0) if p is None else dv0 + _cross3(dw0, p))
        sq = a * qds[i]  # S q̇ along the axis, (3, B)
        acc = a * qdds[i]
        if J.prismatic[i]:
            v = sq if v is None else v + sq
            if w is None:
                w = torch.zeros_like(sq)
                dw = torch.zeros_like(sq)
            dv = dv + acc - qds[i] * _rot3(Ax, w)  # + ω × S q̇ = -q̇ [a]× ω
        else:
            w = sq if w is None else w + sq
            dw = acc if dw is None else dw + acc - qds[i] * _rot3(Ax, w)  # + ω × S q̇ (zero at the base: ω ∥ a)
            v = torch.zeros_like(sq) if v is None else v
            dv = dv - qds[i] * _rot3(Ax, v)  # + v × S q̇
        # f = I a + v ×* I v with I (ω, v) = (I_o ω + h × v, m v - h × ω)
        hn = _rot3(Io[i], w) + _rot3(Hx[i], v)
        hf = m[i] * v - _rot3(Hx[i], w)
        nf = _rot3(Io[i], dw) + _rot3(Hx[i], dv) + _cross3(w, hn) + _cross3(v, hf)
        ff = m[i] * dv - _rot3(Hx[i], dw) + _cross3(w, hf)
        st[i], RP[i], force[i] = (w, v, dw, dv), (R, Px, p), [nf, ff]
    tau = [None] * n
    for i in reversed(range(n)):
        nf, ff = force[i]
        a = K3[i][2]
        tau[i] = (a * (ff if J.prismatic[i] else nf)).sum(0)  # τ_i = S_iᵀ f_i
        lam = J.parents[i]
        if lam >= 0:  # f_λ += X_iᵀ f_i
            R, Px, p = RP[i]
            Rf = _rot3(R, ff)
            force[lam][0] = force[lam][0] + _rot3(R, nf) + (_rot3(Px, Rf) if p is None else _cross3(p, Rf))
            force[lam][1] = force[lam][1] + Rf
    tau = torch.stack(tau, -1).reshape(*batch, n)
    if armature:
        tau = tau + robot.armature * qdd
    return tau


def inverse_dynamics(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """τ = M(q) q̈ + C(q, q̇) q̇ + G(q) by the recursive Newton-Euler algorithm (RBDA §5.3, Table 5.1).

    q, qd, qdd: (..., n). Returns τ (..., n) including the armature term ``G² J_m q̈``.
    """
    if check:
        _check(robot, q=q, qd=qd, qdd=qdd)
    return _rnea(robot, q, qd, qdd)


def gravity_torques(robot: RobotModel, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """G(q) (..., n): the torque that holds the arm still against gravity."""
    if check:
        _check(robot, q=q)
    z = torch.zeros_like(q)
    return _rnea(robot, q, z, z)


def bias_torques(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """h(q, q̇) = C(q, q̇) q̇ + G(q) (..., n): τ when q̈ = 0."""
    if check:
        _check(robot, q=q, qd=qd)
    return _rnea(robot, q, qd, torch.zeros_like(q + qd))


# ---------------------------------------------------------------------------------------------
# CRBA (RBDA §6.2)
# ---------------------------------------------------------------------------------------------
def _crba(robot: RobotModel, q: torch.Tensor) -> torch.Tensor:
    J = _joints(robot)
    m, h, Io = _body_inertia(robot)
    qs = q.unbind(-1)
    poses = [J.pose(i, qs[i]) for i in range(J.n)]
    # composite inertia (m, h, I_o) of the subtree of each body, in that body's frame
    mc, hc, Ic = list(m), list(h), list(Io)
    for i in reversed(range(J.n)):
        lam = J.parents[i]
        if lam >= 0:
            R, p = poses[i]
            Rh = _rot(R, hc[i])
            P, H = _skew(p), _skew(Rh)
            # I_c,λ += X_iᵀ I_c,i X_i, in (m, h, I_o) form (parallel-axis theorem for a shifted, rotated body)
            mc[lam] = mc[lam] + mc[i]
            hc[lam] = hc[lam] + Rh + mc[i].unsqueeze(-1) * p
            Ic[lam] = Ic[lam] + R @ Ic[i] @ R.transpose(-1, -2) - mc[i][..., None, None] * (P @ P) - H @ P - P @ H
    H_ = [[None] * J.n for _ in range(J.n)]
    for i in range(J.n):
        a = J.a[i]
        # F = I_c,i S_i
        if J.prismatic[i]:
            nF, fF = _cross(hc[i], a), mc[i].unsqueeze(-1) * a
            H_[i][i] = (a * fF).sum(-1)
        else:
            nF, fF = _rot(Ic[i], a), _cross(a, hc[i])
            H_[i][i] = (a * nF).sum(-1)
        H_[i][i] = H_[i][i] + robot.armature[..., i]
        j = i
        while J.parents[j] >= 0:
            R, p = poses[j]
            fF = _rot(R, fF)  # F = X_jᵀ F
            nF = _rot(R, nF) + _cross(p, fF)
            j = J.parents[j]
            H_[i][j] = H_[j][i] = (J.a[j] * (fF if J.prismatic[j] else nF)).sum(-1)
    zero = torch.zeros((), dtype=q.dtype, device=q.device)
    rows = [torch.stack(torch.broadcast_tensors(*[x if x is not None else zero for x in row]), -1) for row in H_]
    return torch.stack(torch.broadcast_tensors(*rows), -2)


def mass_matrix(robot: RobotModel, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """Joint-space inertia M(q) (..., n, n) by the composite-rigid-body algorithm (RBDA §6.2), armature included."""
    if check:
        _check(robot, q=q)
    H = _crba(robot, q)
    batch = torch.broadcast_shapes(q.shape[:-1], robot.param_batch_shape)
    return H.expand(*batch, robot.dof, robot.dof)


# ---------------------------------------------------------------------------------------------
# ABA (RBDA §7.3)
# ---------------------------------------------------------------------------------------------
def _spatial_inertia(m, h, Io) -> torch.Tensor:
    """6x6 spatial inertia [I_o [h]×; [h]×ᵀ m 1] (..., 6, 6)."""
    Hx = _skew(h)
    eye = torch.eye(3, dtype=h.dtype, device=h.device)
    top = torch.cat(torch.broadcast_tensors(Io, Hx), -1)
    bottom = torch.cat(torch.broadcast_tensors(Hx.transpose(-1, -2), m[..., None, None] * eye), -1)
    return torch.cat([top, bottom], -2)


def _crm(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Motion cross product v × x for 6-vectors (angular first)."""
    w, u = v[..., :3], v[..., 3:]
    xw, xu = x[..., :3], x[..., 3:]
    return torch.cat([_cross(w, xw), _cross(w, xu) + _cross(u, xw)], -1)


def _crf(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Force cross product v ×* x for 6-vectors (angular first)."""
    w, u = v[..., :3], v[..., 3:]
    xn, xf = x[..., :3], x[..., 3:]
    return torch.cat([_cross(w, xn) + _cross(u, xf), _cross(w, xf)], -1)


def _aba(robot: RobotModel, q, qd, tau) -> torch.Tensor:
    J = _joints(robot)
    I6 = _cached(robot, "spatial_inertia", lambda r: [_spatial_inertia(*x) for x in zip(*_build_body_inertia(r))])
    qs, qds, taus = q.unbind(-1), qd.unbind(-1), tau.unbind(-1)
    S = J.S
    X, v, c, IA, pA = ([None] * J.n for _ in range(5))
    for i in range(J.n):
        X[i] = J.motion_x(i, qs[i])
        vJ = S[i] * qds[i].unsqueeze(-1)
        lam = J.parents[i]
        v[i] = vJ if lam < 0 else (X[i] @ v[lam].unsqueeze(-1)).squeeze(-1) + vJ
        c[i] = _crm(v[i], vJ)  # c_i = v_i × S_i q̇_i
        IA[i] = I6[i]
        pA[i] = _crf(v[i], (IA[i] @ v[i].unsqueeze(-1)).squeeze(-1))  # p_i = v_i ×* I_i v_i
    U, D, u = ([None] * J.n for _ in range(3))
    for i in reversed(range(J.n)):
        U[i] = IA[i] @ S[i]  # U = I^A S
        D[i] = (S[i] * U[i]).sum(-1) + robot.armature[..., i]  # D = Sᵀ U (+ armature)
        u[i] = taus[i] - (S[i] * pA[i]).sum(-1)  # u = τ - Sᵀ p^A
        lam = J.parents[i]
        if lam >= 0:
            Uf = U[i] / D[i].unsqueeze(-1)
            Ia = IA[i] - U[i].unsqueeze(-1) * Uf.unsqueeze(-2)  # I^a = I^A - U D⁻¹ Uᵀ
            pa = pA[i] + (Ia @ c[i].unsqueeze(-1)).squeeze(-1) + Uf * u[i].unsqueeze(-1)  # p^a = p^A + I^a c + U D⁻¹ u
            Xt = X[i].transpose(-1, -2)
            IA[lam] = IA[lam] + Xt @ Ia @ X[i]
            pA[lam] = pA[lam] + (Xt @ pa.unsqueeze(-1)).squeeze(-1)
    a0 = torch.cat([torch.zeros_like(robot.gravity), -robot.gravity])
    a, qdd = [None] * J.n, [None] * J.n
    for i in range(J.n):
        lam = J.parents[i]
        a_par = a0 if lam < 0 else a[lam]
        ai = (X[i] @ a_par.unsqueeze(-1)).squeeze(-1) + c[i]  # a' = X a_λ + c
        qdd[i] = (u[i] - (U[i] * ai).sum(-1)) / D[i]  # q̈ = D⁻¹ (u - Uᵀ a')
        a[i] = ai + S[i] * qdd[i].unsqueeze(-1)
    return torch.stack(torch.broadcast_tensors(*qdd), -1)


def _fd_crba(robot: RobotModel, q, qd, tau) -> torch.Tensor:
    H = _crba(robot, q)
    C = _rnea(robot, q, qd, torch.zeros_like(q + qd))
    L = torch.linalg.cholesky(H)
    return torch.cholesky_solve((tau - C).unsqueeze(-1), L).squeeze(-1)  # q̈ = H⁻¹ (τ - C)


FORWARD_DYNAMICS_METHODS = {"aba": _aba, "crba": _fd_crba}


def forward_dynamics(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, *, method: str = "aba",
                     check: bool = True) -> torch.Tensor:
    """q̈ = M(q)⁻¹ (τ - C(q, q̇) q̇ - G(q)) (..., n).

    ``method="aba"``: articulated-body algorithm, O(n) (RBDA §7.3). ``method="crba"``: mass
    matrix by CRBA and a Cholesky solve (spatial_v2's ``FDcrb``), often faster for small n.
    """
    if method not in FORWARD_DYNAMICS_METHODS:
        raise ValueError(f"unknown forward-dynamics method {method!r}; choose one of {', '.join(FORWARD_DYNAMICS_METHODS)}")
    if check:
        _check(robot, q=q, qd=qd, tau=tau)
    return FORWARD_DYNAMICS_METHODS[method](robot, q, qd, tau)


# ---------------------------------------------------------------------------------------------
# Coriolis matrix, energies, kinematics
# ---------------------------------------------------------------------------------------------
def coriolis_matrix(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """C(q, q̇) (..., n, n) from the Christoffel symbols of M, so that Ṁ - 2C is skew-symmetric.

    C_ij = Σ_k Γ_ijk q̇_k with Γ_ijk = ½ (∂M_ij/∂q_k + ∂M_ik/∂q_j - ∂M_jk/∂q_i); equivalently
    C = ½ Ṁ + ½ (A - Aᵀ) with A_ij = Σ_k ∂M_ik/∂q_j q̇_k. The partial derivatives ∂M/∂q_k are
    exact (forward-mode automatic differentiation of the CRBA), so C q̇ equals the RNEA's
    velocity product terms to rounding.
    """
    if check:
        _check(robot, q=q, qd=qd)
    n = robot.dof
    q, qd = (x.contiguous() for x in torch.broadcast_tensors(q, qd))  # jvp needs q without stride-0 views
    eye = torch.eye(n, dtype=q.dtype, device=q.device)
    dM = [torch.func.jvp(lambda x: _crba(robot, x), (q,), (eye[k].expand_as(q),))[1] for k in range(n)]  # ∂M/∂q_k
    dM = torch.stack(dM, -1)  # (..., n, n, n): [i, j, k] = ∂M_ij/∂q_k
    Mdot = (dM * qd[..., None, None, :]).sum(-1)
    A = (dM.transpose(-1, -2) * qd[..., None, None, :]).sum(-1)  # A_ij = Σ_k ∂M_ik/∂q_j q̇_k
    return 0.5 * Mdot + 0.5 * (A - A.transpose(-1, -2))


def forward_kinematics(robot: RobotModel, q: torch.Tensor, *, check: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose of every body frame in the base frame: rotations (..., n, 3, 3) and origins (..., n, 3)."""
    if check:
        _check(robot, q=q)
    J = _joints(robot)
    qs = q.unbind(-1)
    Rw, pw = [None] * J.n, [None] * J.n
    for i in range(J.n):
        R, p = J.pose(i, qs[i])
        lam = J.parents[i]
        if lam < 0:
            Rw[i], pw[i] = R, p
        else:
            Rw[i], pw[i] = Rw[lam] @ R, pw[lam] + _rot(Rw[lam], p)
    return torch.stack(Rw, -3), torch.stack(pw, -2)


def kinetic_energy(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """T = ½ q̇ᵀ M(q) q̇ (...,), J; the rotors' energy ½ G² J_m q̇² included."""
    if check:
        _check(robot, q=q, qd=qd)
    M = _crba(robot, q)
    return 0.5 * (qd.unsqueeze(-2) @ M @ qd.unsqueeze(-1)).squeeze(-1).squeeze(-1)


def potential_energy(robot: RobotModel, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """V = -Σ_i m_i gᵀ c_i(q) (...,), J, with c_i the world position of body i's COM."""
    if check:
        _check(robot, q=q)
    Rw, pw = forward_kinematics(robot, q, check=False)
    com_w = pw + (Rw @ robot.com.unsqueeze(-1)).squeeze(-1)  # (..., n, 3)
    return -(robot.mass * (com_w @ robot.gravity)).sum(-1)
