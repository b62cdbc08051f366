"""Rigid-body dynamics of a :class:`~fnn_torch.model.robot.RobotModel`, eq. 1 of the paper:

    M(q) q̈ + C(q, q̇) q̇ + G(q) = τ        (rigid bodies + armature; friction is the plant's)

Pure functions in Featherstone's names (RBDA = Featherstone, *Rigid Body Dynamics Algorithms*, 2008),
batched over any leading dimensions of the state and of the dynamic parameters, for float32 and
float64 on any device, differentiable (autograd) w.r.t. q, q̇, q̈, τ and every dynamic parameter.

Conventions
-----------
* Spatial vectors are angular-first, ``(ω, v)`` for motion and ``(n, f)`` for force, in the
  coordinates of the body they belong to; ``v`` is the velocity of the body-fixed point at the
  body frame's origin. The RNEA and the ABA are written once and run in either of two layouts
  (below): 6-vectors and 6x6 transforms for small batches, the two 3-vector halves as separate
  tensors (component-first) for large ones; the other algorithms use the 6D layout.
* ``R_i``, ``p_i``: orientation and origin of body i's frame in its parent's frame, so the
  motion transform parent → child is ``ω_i = R_iᵀ ω_λ``, ``v_i = R_iᵀ (v_λ + ω_λ × p_i)`` and the
  force transform child → parent is ``f_λ = R_i f_i``, ``n_λ = R_i n_i + p_i × R_i f_i``.
* Gravity enters as a fictitious base acceleration ``a_0 = (0, -g)`` (RBDA §5.3); ``g`` is
  ``robot.gravity`` (m/s², base frame, default (0, 0, -9.81)).
* Units: SI; q in rad (revolute) or m (prismatic), τ in N m or N.
* Mimic joints (convention in :mod:`fnn_torch.model.robot`): the state is the independent joints'
  (..., dof); the recursions run over the full tree (``n_bodies``) at ``q_full = J q + o``,
  ``q̇_full = J q̇``, ``q̈_full = J q̈``, and every result is projected back (virtual work):
  ``τ = Jᵀ τ_full``, ``M = Jᵀ M_full J``. The tree's ABA does not apply to coupled joints, so
  ``forward_dynamics`` of such a robot solves ``M q̈ = τ - h`` by Cholesky whichever ``method``
  is asked for. Which case applies is settled once, when :class:`ModelData` is built: a robot
  without mimic joints runs exactly the operations it ran before mimic support.

Model and data (as in Pinocchio): the :class:`~fnn_torch.model.robot.RobotModel` says what the robot is
and is never written to; :func:`model_data` derives the constants the algorithms need (joint
models, spatial inertias) once per model and caches them, and every internal algorithm takes
``(robot, data, ...)``.

Each public function validates its inputs (``check=True``); pass ``check=False`` in hot loops
whose inputs are already known good (rollouts, benchmarks, ``torch.compile``): those paths make
no host synchronisation.
"""

from __future__ import annotations

import weakref
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

if TYPE_CHECKING:  # annotations only: the model module imports this one, and registers its class (register_model)
    from .robot import RobotModel


__all__ = [
    "inverse_dynamics",
    "mass_matrix",
    "mass_matrix_times",
    "gravity_torques",
    "bias_torques",
    "coriolis_matrix",
    "forward_dynamics",
    "kinetic_energy",
    "potential_energy",
    "forward_kinematics",
    "FORWARD_DYNAMICS_METHODS",
    "model_data",
    "ModelData",
]


# ---------------------------------------------------------------------------------------------
# Input validation (public boundary only)
# ---------------------------------------------------------------------------------------------
_MODEL_TYPES: tuple[type, ...] = ()  # RobotModel, registered by fnn_torch.model.robot (which imports this module)


def register_model(cls: type) -> type:
    """Accept ``cls`` (:class:`~fnn_torch.model.robot.RobotModel`) as a robot: the model module registers its class,
    so the loader can use the dynamics (its mass-matrix check) without the two importing each other."""
    global _MODEL_TYPES
    _MODEL_TYPES = (*_MODEL_TYPES, cls)
    return cls


def _check(robot: RobotModel, **arrays: torch.Tensor) -> None:
    if not isinstance(robot, _MODEL_TYPES):
        raise ValueError(f"robot must be a RobotModel (see fnn_torch.load_robot), got {type(robot).__name__}")
    n = robot.dof
    shapes = [robot.param_batch_shape]
    for name, x in arrays.items():
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape (..., {n}), got {type(x).__name__}")
        if x.dim() == 0 or x.shape[-1] != n:
            raise ValueError(f"{name} must have shape (..., {n}) for robot {robot.name!r} with {n} joints, "
                             f"got {tuple(x.shape)}")
        if x.dtype != robot.dtype:
            raise ValueError(f"{name} has dtype {x.dtype} but robot {robot.name!r} is {robot.dtype}; "
                             f"use robot.to(dtype=...) or x.to({robot.dtype})")
        if x.device != robot.device:
            raise ValueError(f"{name} is on device {x.device} but robot {robot.name!r} is on {robot.device}; "
                             "move one of them")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} contains non-finite values (nan or inf)")
        shapes.append(x.shape[:-1])
    try:
        torch.broadcast_shapes(*shapes)
    except RuntimeError:
        desc = ", ".join(f"{k}: {tuple(v.shape)}" for k, v in arrays.items())
        raise ValueError(
            f"batch shapes do not broadcast ({desc}; parameter batch {tuple(robot.param_batch_shape)})") from None


# ---------------------------------------------------------------------------------------------
# Small spatial helpers
# ---------------------------------------------------------------------------------------------
def _skew(x: torch.Tensor) -> torch.Tensor:
    """[x]× (..., 3, 3) with [x]× y = x × y."""
    z = torch.zeros_like(x[..., 0])
    x0, x1, x2 = x.unbind(-1)
    return torch.stack([z, -x2, x1, x2, z, -x0, -x1, x0, z], -1).unflatten(-1, (3, 3))


def _blocks(a, b, c, d):
    """[[a, b], [c, d]] from 3x3 blocks (..., 6, 6)."""
    return torch.cat([torch.cat([a, b], -1), torch.cat([c, d], -1)], -2)


def _flatten(x: torch.Tensor, batch: torch.Size, tail: tuple[int, ...]) -> torch.Tensor:
    """x (..., *tail) broadcast to the batch and flattened to (B, *tail)."""
    if x.shape[: x.dim() - len(tail)] != batch:
        x = x.expand(*batch, *tail)
    shape = (batch.numel(), *tail)
    return x if x.shape == shape else x.reshape(shape)


def _batch_shape(robot: RobotModel, *xs: torch.Tensor) -> torch.Size:
    """Broadcast batch shape of states xs (..., n) and the robot's dynamic parameters (the common
    cases without torch.broadcast_shapes, whose cost is that of several tensor operations)."""
    shapes = [s for s in (*(x.shape[:-1] for x in xs), robot.mass.shape[:-1], robot.com.shape[:-2],
                          robot.inertia.shape[:-3], robot.armature.shape[:-1]) if len(s)]
    if not shapes:
        return torch.Size()
    if all(s == shapes[0] for s in shapes[1:]):
        return shapes[0]
    return torch.broadcast_shapes(*shapes)


# ---------------------------------------------------------------------------------------------
# Model data: the constants the algorithms derive from a model (Pinocchio's Model / Data split)
# ---------------------------------------------------------------------------------------------
class ModelData:
    """What the algorithms precompute from a :class:`RobotModel`; built by :func:`model_data`.

    The model says what the robot is and is never written to; this object holds what every call
    would otherwise recompute from it (Pinocchio's ``Data``, less the workspace: each call
    allocates its own tensors, so one data object serves any batch, dtype-matched to its model).

    Joint models (RBDA §4.4, Table 4.1). Revolute joint: R_i(q) = R_tree (I + sin q K + (1 - cos q) K²)
    (Rodrigues, K = [a]×), p_i = p_tree. Prismatic joint: R_i = R_tree, p_i(q) = p_tree + R_tree a q.
    Both are R0 + f R1 + cos q R2 and P0 + q P1 with constant coefficients and f = sin q (revolute)
    or q (prismatic), and so is the 6x6 motion transform X_i(q) = [Rᵀ 0; -Rᵀ[p]× Rᵀ] = C0 + f C1 + cos q C2.

    Inertias (RBDA §2.13): built on first use by :meth:`inertia` and kept while the dynamic
    parameters are constants; parameters that require grad are rebuilt on every call so that
    the graph reaches them.
    """

    def __init__(self, robot: RobotModel):
        self.model, self.stamp = None, None  # set by model_data when cached
        self._inertia: dict = {}
        self.n = n = robot.n_bodies  # the full tree's bodies (robot.dof without mimic joints)
        self.parents = robot.parents
        self.prismatic = tuple(t == "prismatic" for t in robot.body_joint_types)
        self.mimic = None if robot.mimic is None else _MimicMap(robot)
        self.has_children = tuple(i in robot.parents for i in range(n))
        Rt, axis = robot.tree_rot, robot.axis
        pr = torch.tensor(self.prismatic, device=Rt.device).reshape(n, 1, 1)
        K = _skew(axis)  # (n, 3, 3)
        A0, A1, A2 = Rt, Rt @ K, Rt @ K @ K
        Rta = Rt @ axis.unsqueeze(-1)  # R_tree a (n, 3, 1)
        self.R0 = torch.where(pr, A0, A0 + A2)  # (n, 3, 3)
        self.R1, self.R2 = torch.where(pr, 0.0, A1), torch.where(pr, 0.0, -A2)
        self.P0, self.P1 = robot.tree_pos.unsqueeze(-1), torch.where(pr, Rta, 0.0)  # (n, 3, 1)
        self.a0 = torch.cat([torch.zeros_like(robot.gravity), -robot.gravity]).unsqueeze(-1)  # a_0 = (0, -g), (6, 1)

        # 6D layout, body-first (n, 1, ...) to broadcast over the batch
        E0, E1, E2 = self.R0.mT, self.R1.mT, self.R2.mT  # Rᵀ = E0 + f E1 + cos q E2
        P0, P1 = _skew(self.P0[..., 0]), _skew(self.P1[..., 0])  # [p]× = P0 + q P1
        z33 = torch.zeros_like(Rt)
        C = (_blocks(E0, z33, -E0 @ P0, E0), _blocks(E1, z33, -E1 @ P0 - E0 @ P1, E1), _blocks(E2, z33, -E2 @ P0, E2))
        self.C0, self.C1, self.C2 = (x.unsqueeze(1) for x in C)  # (n, 1, 6, 6)
        self.prismatic_mask = pr.unsqueeze(1) if any(self.prismatic) else None  # (n, 1, 1, 1)
        z3 = torch.zeros_like(axis)
        S = torch.where(pr[:, 0], torch.cat([z3, axis], -1), torch.cat([axis, z3], -1))  # S_i (n, 6)
        self.S, self.St, self.Sn = S.reshape(n, 1, 6, 1), S.reshape(n, 1, 1, 6), S.unsqueeze(-1)  # Sn for (B, n, 6, 1)
        self.Si = self.S.unbind(0)  # (1, 6, 1) each
        self.eSt = (torch.eye(n, dtype=S.dtype, device=S.device).unsqueeze(-1) * S).unbind(0)  # e_i S_iᵀ (n, 6) each
        Sw, Su = _skew(S[:, :3]), _skew(S[:, 3:])
        self.nSxT = -_blocks(Sw, z33, Su, Sw).mT.contiguous()  # (-(S_i ×))ᵀ (n, 6, 6)

        # component-first layout, per joint: R0, R1, R2 (3, 3, 1); p_tree, R_tree a (3, 1); [p_tree]× (3, 3, 1);
        # a (3, 1)
        self.R3 = list(zip(*(x.unsqueeze(-1).unbind(0) for x in (self.R0, self.R1, self.R2))))
        self.p3 = list(zip(self.P0.unbind(0), Rta.unbind(0)))
        self.Px3, self.a3 = [x.unsqueeze(-1) for x in P0.unbind(0)], [x.unsqueeze(-1) for x in axis.unbind(0)]

    def poses(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(R_i, p_i) of every body in its parent, (..., n, 3, 3) and (..., n, 3, 1), for q (..., n)."""
        q = q.reshape(*q.shape, 1, 1)
        R = torch.addcmul(torch.addcmul(self.R0, torch.sin(q), self.R1), torch.cos(q), self.R2)
        return R, torch.addcmul(self.P0, q, self.P1)

    def motion_transforms(self, q: torch.Tensor) -> torch.Tensor:
        """Motion transforms parent → body X_i(q_i) of all joints (n, B, 6, 6), for q (n, B, 1, 1)."""
        s, c = torch.sin(q), torch.cos(q)
        if self.prismatic_mask is not None:
            s = torch.where(self.prismatic_mask, q, s)
        return torch.addcmul(torch.addcmul(self.C0, s, self.C1), c, self.C2)

    def inertia(self, robot: RobotModel, key: str, build):
        """``build(robot)`` of the model's dynamic parameters, kept while they are constants."""
        if torch.compiler.is_compiling() or robot.mass.requires_grad or robot.com.requires_grad \
                or robot.inertia.requires_grad:
            return build(robot)
        hit = self._inertia.get(key)
        if hit is None:
            hit = self._inertia[key] = build(robot)
        return hit


class _MimicMap:
    """q_full = J q + o, q̇_full = J q̇ and the projections τ = Jᵀ τ_full, M = Jᵀ M_full J of a robot
    with mimic joints (J (n_bodies, dof) constant, one nonzero per row: the multipliers)."""

    def __init__(self, robot: RobotModel):
        like = dict(dtype=robot.dtype, device=robot.device)
        self.J = torch.as_tensor(robot.mimic.jacobian(robot.dof), **like)  # (n_bodies, dof)
        self.Jt = self.J.T.contiguous()  # (dof, n_bodies)
        self.o = torch.tensor(robot.mimic.offset, **like)  # (n_bodies,)

    def position(self, q: torch.Tensor) -> torch.Tensor:
        return F.linear(q, self.J, self.o)  # q_full = J q + o (..., n_bodies)

    def motion(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.J)  # q̇_full = J q̇, q̈_full = J q̈

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        return F.linear(tau, self.Jt)  # τ = Jᵀ τ_full (..., dof)

    def project_matrix(self, H: torch.Tensor) -> torch.Tensor:
        M = self.Jt @ H @ self.J  # Jᵀ H J (..., dof, dof)
        return 0.5 * (M + M.mT)  # symmetric to the last bit, as H is


def _stamp(robot: RobotModel) -> tuple:
    """Versions of every tensor :class:`ModelData` reads (an in-place edit bumps one) and the data
    pointers of the dynamic parameters (a swapped ``.data`` moves one; the parameters are what
    system identification edits). About 1 µs: a pointer costs twice a version."""
    m, c, inertia = robot.mass, robot.com, robot.inertia
    return (robot.tree_rot._version, robot.tree_pos._version, robot.axis._version, robot.gravity._version,
            m._version, c._version, inertia._version, m.data_ptr(), c.data_ptr(), inertia.data_ptr())


# One ModelData per live model, keyed by id(model), not by the model: RobotModel is a frozen
# dataclass of tensors, so hashing it (as a WeakKeyDictionary would) hashes every field on every
# call, and its __eq__ compares tensors. The entry's weak reference tells the model from a new one
# that reuses a dead model's id, and its callback drops the entry when the model goes.
_MODEL_DATA: dict[int, ModelData] = {}


def model_data(robot: RobotModel) -> ModelData:
    """The :class:`ModelData` of ``robot``, built on first use and cached until the model dies.

    Models are frozen: ``replace``, ``with_payload``, ``lock_joints`` and ``to`` return new
    models, which get their own data; in-place edits of the model's tensors are caught by their
    version counters (outside ``torch.compile``, which cannot read them and guards the tensors itself).
    """
    key = id(robot)
    hit = _MODEL_DATA.get(key)
    if hit is not None and hit.model() is robot and (torch.compiler.is_compiling() or hit.stamp == _stamp(robot)):
        return hit
    data = ModelData(robot)
    if not torch.compiler.is_compiling():  # an object built while tracing does not outlive the trace
        data.model = weakref.ref(robot, lambda _, key=key: _MODEL_DATA.pop(key, None))
        data.stamp = _stamp(robot)
        _MODEL_DATA[key] = data
    return data


def _body_inertia_stacked(robot: RobotModel):
    """(m, h, I_o) of all bodies: (…, n), (…, n, 3), (…, n, 3, 3); I_o = I_c + m ([c]×)ᵀ[c]× (parallel axes)."""
    m, c, Ic = robot.mass, robot.com, robot.inertia
    h = m.unsqueeze(-1) * c
    eye = torch.eye(3, dtype=c.dtype, device=c.device)
    Io = Ic + m[..., None, None] * ((c * c).sum(-1)[..., None, None] * eye - c.unsqueeze(-1) * c.unsqueeze(-2))
    return m, h, Io


def _spatial_inertia(robot: RobotModel, data: ModelData, batch: torch.Size) -> tuple[torch.Tensor, torch.Tensor]:
    """Spatial inertias I_i = [I_o [h]×; [h]×ᵀ m 1] of all bodies and their transposes (RBDA eq. 2.63):
    (n, 6, 6) for unbatched parameters, else body-first over the flattened batch, (n, B, 6, 6)."""
    I, It = data.inertia(robot, "spatial_inertia", _build_spatial_inertia)
    if I.dim() == 3:
        return I, It
    I = _flatten(I, batch, I.shape[-3:]).transpose(0, 1)
    return I, I.mT


def _build_spatial_inertia(robot: RobotModel) -> tuple[torch.Tensor, torch.Tensor]:
    m, h, Io = _body_inertia_stacked(robot)
    Hx = _skew(h)
    eye = torch.eye(3, dtype=h.dtype, device=h.device)
    I = _blocks(*torch.broadcast_tensors(Io, Hx, Hx.mT, m[..., None, None] * eye))  # (…, n, 6, 6)
    return I, I.mT.contiguous()


# ---------------------------------------------------------------------------------------------
# Two layouts of the same recursions
#
# The RNEA and the ABA are written once (:func:`_rnea_tree`, :func:`_aba_tree`) over a layout: an
# object that holds the joint transforms X_i(q) of one call and supplies the few spatial primitives
# the recursions are made of (X_i x, X_iᵀ f, S_i s, Sᵀ f, v × S_i s, v ×* f, I x, Xᵀ I X). Values
# are opaque to the recursions: a layout may hold all bodies stacked (then a step that does not
# recurse is one operation for all of them), and a zero half of a spatial vector may be None.
#
# 6D layout (small batches, fewest operations): the batch is flattened to B. Per body, spatial
# vectors are columns (B, 6, 1) and X_i is (B, 6, 6), so each step of a recursion is one fused
# product (baddbmm). Stacked over bodies, body-first, vectors are rows (n, B, 6), so a product with
# a per-body constant (I_i, S_i ×) is one bmm for all bodies and the whole batch. Everything that
# does not recurse is done that way.
#
# Component-first layout (large batches, struct of arrays): the batch is the last dimension and
# every spatial quantity is split into 3-vector halves (3, B) and 3x3 blocks (3, 3, B), so a step
# is a few large elementwise kernels instead of tiny 6x6 batched matmuls, at 2-6x the operations
# (RNEA two_link 113 vs 48, puma560 377 vs 60; ABA 194 vs 69, 758 vs 133).
#
# The batch size from which the component-first layout is faster, per device type and algorithm.
# The CPU values are measured (2-core CPU, one thread, two_link and puma560: RNEA ~1100-1500,
# ABA ~400-500; the RNEA's was measured before its component-first steps took the ABA's primitives,
# at 3.7x fewer operations, so it may now be lower). CUDA is a guess, not measured (no GPU here):
# every kernel launch costs about the same until a kernel fills the device, so the layout with far
# fewer operations (6D) should win until the batch is in the tens of thousands. Other device types
# use the CPU values.
# ---------------------------------------------------------------------------------------------
_COMPONENT_FIRST_FROM = {
    "cpu": {"rnea": 1100, "aba": 512},
    "cuda": {"rnea": 32768, "aba": 32768},
}


def _component_first(algorithm: str, device: torch.device, B: int) -> bool:
    """Whether ``algorithm`` ("rnea" or "aba") runs a batch of B in the component-first layout."""
    return B >= _COMPONENT_FIRST_FROM.get(device.type, _COMPONENT_FIRST_FROM["cpu"])[algorithm]


def _layout(algorithm: str, robot: RobotModel, data: ModelData, q: torch.Tensor, batch: torch.Size):
    """The layout ``algorithm`` runs a batch of shape ``batch`` in, with the joint transforms at q."""
    cls = _ComponentFirst if _component_first(algorithm, q.device, batch.numel()) else _Spatial6D
    return cls(algorithm, robot, data, q, batch)


def _forward(L, b, base=None):
    """x_i = X_i x_λ + b_i from the base outwards, with x_λ = base at a root (0 when None)."""
    b, x = L.bodies(b), [None] * L.n
    for i, lam in enumerate(L.parents):
        x_lam = base if lam < 0 else x[lam]
        x[i] = b[i] if x_lam is None else L.to_child(i, x_lam, b[i])
    return L.stack(x)


def _backward(L, f) -> list:
    """f_λ += X_iᵀ f_i from the leaves inwards (each body's f then holds its subtree's), per body."""
    f = list(L.bodies(f))
    for i in reversed(range(L.n)):
        lam = L.parents[i]
        if lam >= 0:
            f[lam] = L.to_parent(i, f[i], f[lam])
    return f


def _body_first(x: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """Joint values (..., n) → (n, B, 1, 1)."""
    n = x.shape[-1]
    return _flatten(x, batch, (n,)).mT.reshape(n, batch.numel(), 1, 1)


def _per_body(I: torch.Tensor, B: int) -> list[torch.Tensor]:
    """Per-body (B, 6, 6) views of (n, 6, 6) or (n, B, 6, 6)."""
    return list(I.expand(B, *I.shape).unbind(1) if I.dim() == 3 else I.unbind(0))


def _rows_times(x: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """x_iᵀ M_i for every body i: rows x (n, B, 6) or (n, B, k, 6) times M_i, a per-body constant
    (n, 6, 6) (one bmm for the whole batch) or per batch element, (n, B, 6, 6)."""
    if M.dim() == 3:
        return torch.bmm(x, M) if x.dim() == 3 else torch.bmm(x.flatten(1, 2), M).view(x.shape)
    if x.dim() == 3:
        return (x.unsqueeze(-1) * M).sum(-2)
    return (x.unsqueeze(-1) * M.unsqueeze(2)).sum(-2)


def _crf(v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Force cross product v ×* f = (ω × n + u × f, ω × f) of 6-vectors as rows (..., 6)."""
    w, u, fn, ff = v[..., :3], v[..., 3:], f[..., :3], f[..., 3:]
    cross = torch.linalg.cross
    return torch.cat([cross(w, fn) + cross(u, ff), cross(w, ff)], -1)


class _Spatial6D:
    """The 6D layout. Joint values are (n, B, 1, 1); the spatial vectors of all bodies are stacked as
    rows (n, B, 6) or columns (n, B, 6, 1), one body's is a column (B, 6, 1); I^A_i is (B, 6, 6);
    D⁻¹ U_i is kept as a column and a row."""

    def __init__(self, algorithm: str, robot: RobotModel, data: ModelData, q: torch.Tensor, batch: torch.Size):
        self.robot, self.data, self.batch = robot, data, batch
        n, B = self.n, self.B = data.n, batch.numel()
        self.parents = data.parents
        self.I, self.It = _spatial_inertia(robot, data, batch)  # I_i and I_iᵀ
        X = data.motion_transforms(_body_first(q, batch))  # (n, B, 6, 6)
        self.X, self.Xt = X.unbind(0), X.mT.unbind(0)
        if algorithm == "aba":  # S_i (B, 6, 1) and S_iᵀ (B, 1, 6) for bmm
            self.S, self.St = data.S.expand(n, B, 6, 1).unbind(0), data.St.expand(n, B, 1, 6).unbind(0)

    def joints(self, x):
        return _body_first(x, self.batch)  # (n, B, 1, 1)

    def armature(self):
        a = self.robot.armature
        return a.reshape(self.n, 1, 1, 1) if a.dim() == 1 else _body_first(a, self.batch)

    def bodies(self, x):  # (n, B, 6, 1) or rows (n, B, 6) -> (B, 6, 1) each
        return (x if x.dim() == 4 else x.view(self.n, self.B, 6, 1)).unbind(0)

    def stack(self, xs):
        return torch.stack(xs).view(self.n, self.B, 6)  # rows (n, B, 6)

    def base_acceleration(self):
        return self.data.a0.expand(self.B, 6, 1)  # a_0 = (0, -g)

    # all bodies at once
    def joint_motion(self, s, add=None):  # S_i s_i (+ add)
        return self.data.S * s if add is None else torch.addcmul(add, self.data.S, s)

    def cross_joint(self, v, s):  # v_i × S_i s_i = -s_i (S_i ×) v_i
        return _rows_times(v, self.data.nSxT).view(self.n, self.B, 6, 1) * s

    def inertia_times(self, x):  # I_i x_i, rows
        return _rows_times(x, self.It)

    def cross_force(self, v, f):  # v_i ×* f_i, rows
        return _crf(v, f)

    def add(self, x, y):
        return x + y

    def joint_forces(self, f):  # τ_i = S_iᵀ f_i (..., n)
        return (self.data.Sn * torch.stack(f, 1)).sum((-2, -1)).reshape(*self.batch, self.n)

    def body_inertias(self):  # I_i (B, 6, 6) each
        return _per_body(self.I, self.B)

    def joint_values(self, xs):  # (B, 1, 1) each -> (..., n)
        return torch.cat(xs, -1).reshape(*self.batch, self.n)

    # one body
    def to_child(self, i, x, b=None):  # X_i x (+ b)
        return torch.bmm(self.X[i], x) if b is None else torch.baddbmm(b, self.X[i], x)

    def to_parent(self, i, f, f_lam):  # f_λ + X_iᵀ f
        return torch.baddbmm(f_lam, self.Xt[i], f)

    def inertia_to_parent(self, i, Ia, IA_lam):  # I^A_λ + X_iᵀ I^a X_i
        return torch.baddbmm(IA_lam, self.Xt[i], torch.bmm(Ia, self.X[i]))

    def inertia_S(self, i, IA):  # I^A S_i
        return torch.bmm(IA, self.S[i])

    def S_dot(self, i, x, base, alpha=1):  # base + α S_iᵀ x
        return torch.baddbmm(base, self.St[i], x, alpha=alpha)

    def divide(self, U, D):  # D⁻¹ U as a column and a row
        Uf = U / D
        return Uf, Uf.mT

    def rank_one_down(self, IA, U, UD):  # I^A - U (D⁻¹ U)ᵀ
        return torch.addcmul(IA, U, UD[1], value=-1)

    def inertia_times_add(self, I, x, add):  # add + I x
        return torch.baddbmm(add, I, x)

    def axpy(self, x, UD, s):  # x + D⁻¹ U s
        return torch.addcmul(x, UD[0], s)

    def dot_down(self, UD, x, base):  # base - (D⁻¹ U)ᵀ x
        return torch.baddbmm(base, UD[1], x, alpha=-1)

    def joint_motion_at(self, i, x, s):  # x + S_i s
        return torch.addcmul(x, self.data.Si[i], s)


def _mv(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """M x in the component-first layout, M (3, 3, B'), x (3, B) -> (3, B) (one product and one
    sum: the many small steps are bound by the number of operations up to batch ~1000)."""
    return (M * x).sum(1)


def _mtv(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Mᵀ x in the component-first layout."""
    return (M * x[:, None]).sum(0)


def _cross3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a × b in the component-first layout, (3, B)."""
    return torch.linalg.cross(a, b, dim=0)


def _mm3(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """X Y of 3x3 blocks in the component-first layout, (3, 3, B) or constants (3, 3, 1)."""
    return (X.unsqueeze(2) * Y.unsqueeze(0)).sum(1)


def _mm3_t(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """X Yᵀ of 3x3 blocks in the component-first layout."""
    return (X.unsqueeze(1) * Y.unsqueeze(0)).sum(2)


def _skew3(p: torch.Tensor) -> torch.Tensor:
    """[p]× (3, 3, B) of p (3, B)."""
    z = torch.zeros_like(p[0])
    return torch.stack([z, -p[2], p[1], p[2], z, -p[0], -p[1], p[0], z]).unflatten(0, (3, 3))


def _plus(x, y):
    """x + y of two halves, either of which may be None (zero)."""
    return y if x is None else x if y is None else x + y


def _inertia3(robot: RobotModel, data: ModelData, batch: torch.Size):
    """Per body, in the component-first layout: mass (B',), [h]× and I_o as (3, 3, B'), with B' = 1
    for unbatched parameters (cached), else the flattened batch B."""
    if robot.param_batch_shape == ():
        return data.inertia(robot, "inertia3", _build_inertia3)
    m, h, Io = (x.unbind(-1 - k) for k, x in enumerate(data.inertia(robot, "body_inertia", _body_inertia_stacked)))
    flat = lambda x, tail: x.expand(*batch, *tail).reshape(-1, *tail)  # noqa: E731
    return ([flat(x, ()) for x in m], [flat(_skew(x), (3, 3)).permute(1, 2, 0) for x in h],
            [flat(x, (3, 3)).permute(1, 2, 0) for x in Io])


def _build_inertia3(robot: RobotModel):
    m, h, Io = (x.unbind(-1 - k) for k, x in enumerate(_body_inertia_stacked(robot)))
    return [x.reshape(1) for x in m], [_skew(x).unsqueeze(-1) for x in h], [x.unsqueeze(-1) for x in Io]


class _ComponentFirst:
    """The component-first layout. Joint values are (B,) per joint; a spatial vector is a pair of
    (3, B) halves (ω, v) or (n, f), None for a zero half, and the bodies' vectors are a list of pairs;
    I^A = [A B; Bᵀ C] is three (3, 3, B) blocks; X_i is (R_i, [p_i]×, p_i): a revolute joint's
    constant p as the matrix [p]× (p None), a prismatic joint's p(q) = p_tree + R_tree a q (crossed
    explicitly; [p]× only where an inertia moves to the parent)."""

    def __init__(self, algorithm: str, robot: RobotModel, data: ModelData, q: torch.Tensor, batch: torch.Size):
        self.robot, self.data, self.batch = robot, data, batch
        n = self.n = data.n
        self.parents, self.prismatic = data.parents, data.prismatic
        self.axis = data.a3  # a (3, 1)
        self.m, self.Hx, self.Io = _inertia3(robot, data, batch)
        qf = self._flat(q)
        qs, sin_q, cos_q = qf.unbind(0), torch.sin(qf).unbind(0), torch.cos(qf).unbind(0)  # all joints at once
        self.X = []
        for i in range(n):
            R0, R1, R2 = data.R3[i]
            if self.prismatic[i]:  # p(q) = p_tree + R_tree a q
                self.X.append((R0, None, torch.addcmul(data.p3[i][0], data.p3[i][1], qs[i])))
            else:  # R = A0 + sin q A1 + (1 - cos q) A2 (Rodrigues) = R0 + sin q R1 + cos q R2
                self.X.append((torch.addcmul(torch.addcmul(R0, sin_q[i], R1), cos_q[i], R2), data.Px3[i], None))

    def _flat(self, x):
        return x.expand(*self.batch, self.n).reshape(-1, self.n).T  # (n, B)

    def joints(self, x):
        return self._flat(x).unbind(0)

    def armature(self):
        a = self.robot.armature
        return a.unbind(-1) if a.dim() == 1 else self._flat(a).unbind(0)

    def bodies(self, x):
        return x

    def stack(self, xs):
        return xs

    def base_acceleration(self):
        return None, -self.robot.gravity.unsqueeze(-1)  # a_0 = (0, -g), (3, 1)

    # all bodies, one at a time
    def _along_axis(self, i, s):  # S_i s as (ω, v) halves
        sa = self.axis[i] * s
        return (None, sa) if self.prismatic[i] else (sa, None)

    def joint_motion(self, s, add=None):  # S_i s_i (+ add)
        if add is None:
            return [self._along_axis(i, s[i]) for i in range(self.n)]
        return [self._add(add[i], self._along_axis(i, s[i])) for i in range(self.n)]

    def cross_joint(self, v, s):  # v_i × S_i s_i; zero at a root (v ∥ S)
        c = []
        for i, lam in enumerate(self.parents):
            w, u = v[i]
            if lam < 0 or w is None:
                c.append(None)
                continue
            sa = self.axis[i] * s[i]
            c.append((None, _cross3(w, sa)) if self.prismatic[i] else (_cross3(w, sa), _cross3(u, sa)))
        return c

    def inertia_times(self, x):  # I (ω, v) = (I_o ω + h × v, m v - h × ω)
        out = []
        for i, (w, v) in enumerate(x):
            m, Hx, Io = self.m[i], self.Hx[i], self.Io[i]
            if w is None:
                out.append((_mv(Hx, v), m * v))
            elif v is None:
                out.append((_mv(Io, w), -_mv(Hx, w)))
            else:
                out.append((_mv(Io, w) + _mv(Hx, v), m * v - _mv(Hx, w)))
        return out

    def cross_force(self, v, f):  # (ω, u) ×* (n, f) = (ω × n + u × f, ω × f)
        out = []
        for (w, u), (fn, ff) in zip(v, f):
            out.append((_plus(None if w is None else _cross3(w, fn), None if u is None else _cross3(u, ff)),
                        None if w is None else _cross3(w, ff)))
        return out

    def add(self, x, y):
        return [self._add(a, b) for a, b in zip(x, y)]

    @staticmethod
    def _add(x, y):
        if x is None or y is None:
            return y if x is None else x
        return _plus(x[0], y[0]), _plus(x[1], y[1])

    def _half(self, i, x):  # the half of x that S_i picks
        return x[1] if self.prismatic[i] else x[0]

    def joint_forces(self, f):  # τ_i = S_iᵀ f_i (..., n)
        tau = [(self.axis[i] * self._half(i, f[i])).sum(0) for i in range(self.n)]
        return torch.stack(tau, -1).reshape(*self.batch, self.n)

    def body_inertias(self):  # [I_o, [h]×, m 1]
        eye = torch.eye(3, dtype=self.Io[0].dtype, device=self.Io[0].device).unsqueeze(-1)  # (3, 3, 1)
        return [[self.Io[i], self.Hx[i], self.m[i] * eye] for i in range(self.n)]

    def joint_values(self, xs):  # (B,) each -> (..., n)
        return torch.stack(xs, -1).reshape(*self.batch, self.n)

    # one body
    def to_child(self, i, x, b=None):  # (ω, v) = (Rᵀ ω_λ, Rᵀ (v_λ + ω_λ × p)) (+ b), ω_λ × p = -[p]× ω_λ
        R, Px, p = self.X[i]
        w0, v0 = x
        if w0 is None:
            y = None, _mtv(R, v0)
        else:
            u = -_mv(Px, w0) if p is None else _cross3(w0, p)
            y = _mtv(R, w0), _mtv(R, _plus(v0, u))
        return y if b is None else self._add(y, b)

    def to_parent(self, i, f, f_lam):  # f_λ + X_iᵀ f = f_λ + (R n + p × R f, R f)
        R, Px, p = self.X[i]
        fn, ff = f
        Rf = _mv(R, ff)
        n = _mv(R, fn) + (_mv(Px, Rf) if p is None else _cross3(p, Rf))
        return _plus(f_lam[0], n), _plus(f_lam[1], Rf)

    def inertia_to_parent(self, i, Ia, IA_lam):  # I^A_λ + X_iᵀ I^a X_i
        R, Px, p = self.X[i]
        return [a + b for a, b in zip(IA_lam, _inertia_to_parent(R, _skew3(p) if Px is None else Px, *Ia))]

    def inertia_S(self, i, IA):  # U = I^A S_i: (B a, C a) or (A a, Bᵀ a)
        A, Bm, C = IA
        a = self.axis[i]
        return (_mv(Bm, a), _mv(C, a)) if self.prismatic[i] else (_mv(A, a), _mtv(Bm, a))

    def S_dot(self, i, x, base, alpha=1):  # base + α S_iᵀ x
        h = self._half(i, x)
        if h is None:
            return base
        d = (self.axis[i] * h).sum(0)
        return base + d if alpha == 1 else base - d

    def divide(self, U, D):  # D⁻¹ U
        return U[0] / D, U[1] / D

    def rank_one_down(self, IA, U, UD):  # I^A - U (D⁻¹ U)ᵀ
        (A, Bm, C), (Ut, Ub), (Dt, Db) = IA, U, UD
        return [torch.addcmul(A, Ut[:, None], Dt[None], value=-1), torch.addcmul(Bm, Ut[:, None], Db[None], value=-1),
                torch.addcmul(C, Ub[:, None], Db[None], value=-1)]

    def inertia_times_add(self, I, x, add):  # add + I x = add + (A ω + B v, Bᵀ ω + C v)
        if x is None:
            return add
        (A, Bm, C), (w, v) = I, x
        n, f = _plus(add[0], _mv(Bm, v)), _plus(add[1], _mv(C, v))
        if w is not None:
            n, f = n + _mv(A, w), f + _mtv(Bm, w)
        return n, f

    def axpy(self, x, UD, s):  # x + D⁻¹ U s
        return tuple(h * s if y is None else torch.addcmul(y, h, s) for y, h in zip(x, UD))

    def dot_down(self, UD, x, base):  # base - (D⁻¹ U)ᵀ x
        for h, y in zip(UD, x):
            if y is not None:
                base = base - (h * y).sum(0)
        return base

    def joint_motion_at(self, i, x, s):  # x + S_i s
        w, v = x
        a = self.axis[i]
        if self.prismatic[i]:
            return w, a * s if v is None else torch.addcmul(v, a, s)
        return a * s if w is None else torch.addcmul(w, a, s), v


def _inertia_to_parent(R, Px, A, Bm, C):
    """Xᵀ I X for I = [A Bm; Bmᵀ C] and X = [Rᵀ 0; -Rᵀ[p]× Rᵀ], as the blocks (A'', B'', C'').

    With A' = R A Rᵀ etc. (rotation to the parent's axes) and P = [p]× (shift to its origin):
    A'' = A' + P B'ᵀ + (P B'ᵀ)ᵀ - P C' P, B'' = B' + P C', C'' = C'."""
    A1, B1, C1 = (_mm3_t(_mm3(R, x), R) for x in (A, Bm, C))
    Q = _mm3(Px, C1)
    PBt = _mm3_t(Px, B1)
    return (PBt + PBt.transpose(0, 1) - _mm3(Q, Px)) + A1, B1 + Q, C1


# ---------------------------------------------------------------------------------------------
# RNEA (RBDA §5.3)
# ---------------------------------------------------------------------------------------------
def _rnea(robot: RobotModel, data: ModelData, q, qd, qdd, gravity: bool = True, armature: bool = True) -> torch.Tensor:
    """RNEA (RBDA §5.3, Table 5.1) in the layout chosen by batch size and device.

    ``qd=None``: the arm at rest (v = 0, no velocity product terms), so with ``gravity=False`` the
    result is M(q) q̈ alone (RBDA §6.1, ``mass_matrix_times``). With mimic joints: the full tree's
    τ projected, Jᵀ τ_full(J q + o, J q̇, J q̈) (Pinocchio's rnea on JointModelMimic models)."""
    mim = data.mimic
    if mim is not None:
        qd = None if qd is None else mim.motion(qd)
        return mim.project(_rnea_tree(robot, data, mim.position(q), qd, mim.motion(qdd), gravity, armature))
    return _rnea_tree(robot, data, q, qd, qdd, gravity, armature)


def _rnea_tree(robot: RobotModel, data: ModelData, q, qd, qdd, gravity: bool, armature: bool) -> torch.Tensor:
    """The RNEA over every body, for the full tree's state (..., n_bodies): two recursions outwards
    (velocities, accelerations; one at rest), one inwards (forces), in either layout."""
    batch = _batch_shape(robot, q, qd, qdd) if qd is not None else _batch_shape(robot, q, qdd)
    L = _layout("rnea", robot, data, q, batch)
    base = L.base_acceleration() if gravity else None  # gravity as a base acceleration
    if qd is None:  # at rest: a_i = X_i a_λ + S_i q̈_i, f_i = I_i a_i
        f = L.inertia_times(_forward(L, L.joint_motion(L.joints(qdd)), base))
    else:
        qd_ = L.joints(qd)
        v = _forward(L, L.joint_motion(qd_))  # v_i = X_i v_λ + S_i q̇_i
        c = L.cross_joint(v, qd_)  # c_i = v_i × S_i q̇_i
        a = _forward(L, L.joint_motion(L.joints(qdd), add=c), base)  # a_i = X_i a_λ + S_i q̈_i + c_i
        f = L.add(L.inertia_times(a), L.cross_force(v, L.inertia_times(v)))  # f_i = I_i a_i + v_i ×* I_i v_i
    tau = L.joint_forces(_backward(L, f))  # f_λ += X_iᵀ f_i; τ_i = S_iᵀ f_i
    return torch.addcmul(tau, robot.armature, qdd) if armature else tau


def inverse_dynamics(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, *,
                     check: bool = True) -> torch.Tensor:
    """τ = M(q) q̈ + C(q, q̇) q̇ + G(q) by the recursive Newton-Euler algorithm (RBDA §5.3, Table 5.1).

    q, qd, qdd: (..., n). Returns τ (..., n) including the armature term ``G² J_m q̈``.
    """
    if check:
        _check(robot, q=q, qd=qd, qdd=qdd)
    return _rnea(robot, model_data(robot), q, qd, qdd)


def gravity_torques(robot: RobotModel, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """G(q) (..., n): the torque that holds the arm still against gravity (RNEA at rest, q̈ = 0)."""
    if check:
        _check(robot, q=q)
    return _rnea(robot, model_data(robot), q, None, torch.zeros_like(q))


def bias_torques(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """h(q, q̇) = C(q, q̇) q̇ + G(q) (..., n): τ when q̈ = 0."""
    if check:
        _check(robot, q=q, qd=qd)
    return _rnea(robot, model_data(robot), q, qd, torch.zeros_like(q + qd))


def mass_matrix_times(robot: RobotModel, q: torch.Tensor, x: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """M(q) x (..., n), armature included, without forming M: the RNEA at rest and without gravity,
    τ = RNEA(q, 0, x) - G(q) = M(q) x (RBDA §5.3 with v = 0 and a_0 = 0; RBDA §6.1 builds H from
    the same calls with x = e_j). O(n) per product; q and x broadcast like the state of any other call.
    """
    if check:
        _check(robot, q=q, x=x)
    return _rnea(robot, model_data(robot), q, None, x, gravity=False)


# ---------------------------------------------------------------------------------------------
# Joint-space inertia (RBDA §6.1)
# ---------------------------------------------------------------------------------------------
def _joint_space_inertia(robot: RobotModel, data: ModelData, q: torch.Tensor) -> torch.Tensor:
    """H(q) (..., dof, dof); with mimic joints Jᵀ H_full(J q + o) J (Pinocchio's crba on JointModelMimic models)."""
    mim = data.mimic
    if mim is not None:
        return mim.project_matrix(_joint_space_inertia_tree(robot, data, mim.position(q)))
    return _joint_space_inertia_tree(robot, data, q)


def _joint_space_inertia_tree(robot: RobotModel, data: ModelData, q: torch.Tensor) -> torch.Tensor:
    """H(q) = Σ_i J_iᵀ I_i J_i (+ armature) (..., n, n), RBDA §6.1, in the 6D layout.

    J_i (6, n) is body i's Jacobian in its own coordinates, v_i = J_i q̇: J_i = X_i J_λ + S_i e_iᵀ.
    The CRBA (RBDA §6.2) groups the same sum by composite inertias; this order needs no 6x6 by
    6x6 products, only one (n x 6) by (6 x 6) product per body, and the sum is a single bmm.
    """
    J = data
    n = J.n
    batch = _batch_shape(robot, q)
    B = batch.numel()
    I, _ = _spatial_inertia(robot, data, batch)
    Xt = J.motion_transforms(_body_first(q, batch)).mT.unbind(0)  # X_iᵀ (B, 6, 6)
    # J_iᵀ = J_λᵀ X_iᵀ + e_i S_iᵀ, as rows (B, n, 6)
    Jt = [None] * n
    for i, lam in enumerate(J.parents):
        Jt[i] = J.eSt[i].expand(B, n, 6) if lam < 0 else torch.baddbmm(J.eSt[i], Jt[lam], Xt[i])
    JtI = _rows_times(torch.stack(Jt), I)  # J_iᵀ I_i (n, B, n, 6)
    # Σ_i (J_iᵀ I_i) J_i, contracting over bodies and the 6 components at once
    H = torch.bmm(JtI.permute(1, 2, 0, 3).reshape(B, n, 6 * n), torch.stack(Jt, 2).view(B, n, 6 * n).mT)
    H = (H + H.mT).reshape(*batch, n, n)  # 2 H, symmetric to the last bit
    return torch.add(torch.diag_embed(robot.armature), H, alpha=0.5)


def mass_matrix(robot: RobotModel, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """Joint-space inertia M(q) = Σ_i J_iᵀ I_i J_i (..., n, n) (RBDA §6.1), armature included."""
    if check:
        _check(robot, q=q)
    return _joint_space_inertia(robot, model_data(robot), q)


# ---------------------------------------------------------------------------------------------
# ABA (RBDA §7.3)
# ---------------------------------------------------------------------------------------------
def _aba(robot: RobotModel, data: ModelData, q, qd, tau, check: bool = False) -> torch.Tensor:
    """Articulated-body algorithm (RBDA §7.3, Table 7.1) in the layout chosen by batch size and
    device. ``check``: raise if a pivot D_i is not positive (see :func:`_check_pivots`).
    With mimic joints (coupled, so no articulated-body recursion): the CRBA and a Cholesky solve."""
    if data.mimic is not None:
        return _fd_crba(robot, data, q, qd, tau, check, method="aba")
    batch = _batch_shape(robot, q, qd, tau)
    qdd, D = _aba_tree(robot, data, q, qd, tau, batch, check)
    if check:
        _check_pivots(robot, D, batch)
    return qdd


def _aba_tree(robot: RobotModel, data: ModelData, q, qd, tau, batch: torch.Size, check: bool):
    """The ABA's three passes over the tree, in either layout. Returns q̈ (..., n) and, with
    ``check``, the pivots D_i, else None."""
    L = _layout("aba", robot, data, q, batch)
    n, parents = L.n, L.parents
    qd_ = L.joints(qd)
    # pass 1: v_i = X_i v_λ + S_i q̇_i, c_i = v_i × S_i q̇_i, p^A_i = v_i ×* I_i v_i, I^A_i = I_i
    v = _forward(L, L.joint_motion(qd_))
    c = L.bodies(L.cross_joint(v, qd_))
    pA = list(L.bodies(L.cross_force(v, L.inertia_times(v))))
    IA = L.body_inertias()
    taus, arms = L.bodies(L.joints(tau)), L.bodies(L.armature())
    UD, uD = [None] * n, [None] * n  # D⁻¹ U_i and D⁻¹ u_i
    pivots = [None] * n if check else None
    # pass 2, leaves inwards
    for i in reversed(range(n)):
        U = L.inertia_S(i, IA[i])  # U = I^A S
        D = L.S_dot(i, U, arms[i])  # D = Sᵀ U (+ armature)
        u = L.S_dot(i, pA[i], taus[i], alpha=-1)  # u = τ - Sᵀ p^A
        UD[i], uD[i] = L.divide(U, D), u / D
        if check:
            pivots[i] = D
        lam = parents[i]
        if lam >= 0:
            Ia = L.rank_one_down(IA[i], U, UD[i])  # I^a = I^A - U D⁻¹ Uᵀ
            pa = L.axpy(L.inertia_times_add(Ia, c[i], pA[i]), UD[i], u)  # p^a = p^A + I^a c + U D⁻¹ u
            IA[lam] = L.inertia_to_parent(i, Ia, IA[lam])  # I^A_λ += Xᵀ I^a X
            pA[lam] = L.to_parent(i, pa, pA[lam])  # p^A_λ += Xᵀ p^a
    # pass 3, base outwards, from a_0 = (0, -g) (gravity as a base acceleration)
    a0, a, qdd = L.base_acceleration(), [None] * n, [None] * n
    for i, lam in enumerate(parents):
        ai = L.to_child(i, a0 if lam < 0 else a[lam], c[i])  # a' = X a_λ + c
        qdd[i] = L.dot_down(UD[i], ai, uD[i])  # q̈ = D⁻¹ (u - Uᵀ a')
        if data.has_children[i]:
            a[i] = L.joint_motion_at(i, ai, qdd[i])  # a = a' + S q̈
    return L.joint_values(qdd), pivots


def _check_pivots(robot: RobotModel, D: list[torch.Tensor], batch: torch.Size) -> None:
    """Raise unless every ABA pivot D_i = S_iᵀ I^A_i S_i + armature (one per joint) is finite and > 0.

    The D_i are the pivots of a factorization of M(q) (RBDA §7.3, §6.5): M is positive definite
    exactly when all are, as the Cholesky pivots of the CRBA path. One host sync, for all joints."""
    D = torch.stack([d.reshape(-1).expand(batch.numel()) for d in D])  # (n, B)
    bad = ~((D > 0) & torch.isfinite(D))
    if not bool(bad.any()):
        return
    i = max(j for j in range(len(D)) if bool(bad[j].any()))  # the first one the leaves-inward pass met
    b = int(bad[i].nonzero()[0])
    raise _not_positive_definite(robot, "aba", f"pivot D = Sᵀ I^A S + armature = {float(D[i, b]):.3g} "
                                               f"at joint {robot.joint_names[i]!r}{_at_index(b, batch)}")


def _at_index(flat: int, batch: torch.Size) -> str:
    """" at batch index (i, j)" of the flat index into ``batch`` ("" without a batch)."""
    index = []
    for size in reversed(batch):
        flat, i = divmod(flat, size)
        index.append(i)
    return f" at batch index {tuple(reversed(index))}" if index else ""


def _not_positive_definite(robot: RobotModel, method: str, detail: str) -> torch.linalg.LinAlgError:
    return torch.linalg.LinAlgError(
        f"forward_dynamics (method={method!r}): the mass matrix of robot {robot.name!r} is not positive definite: "
        f"{detail}; every joint must move some mass, inertia or rotor inertia (armature) in every configuration")


def _fd_crba(robot: RobotModel, data: ModelData, q, qd, tau, check: bool = False, method: str = "crba") -> torch.Tensor:
    """q̈ = H⁻¹ (τ - C) (spatial_v2's ``FDcrb``). ``check``: a failed Cholesky factorization
    raises the same error as the ABA's pivot check; without it, torch's own. ``method``: the name
    the error gives (``"aba"`` for a robot with mimic joints, whose ABA is this)."""
    H = _joint_space_inertia(robot, data, q)
    C = _rnea(robot, data, q, qd, torch.zeros_like(q + qd))
    if check:
        L, info = torch.linalg.cholesky_ex(H)
        if bool((info > 0).any()):  # info = k: the leading k x k minor is not positive definite
            batch = info.shape
            b = int((info > 0).flatten().nonzero()[0])
            k = int(info.flatten()[b])
            raise _not_positive_definite(robot, method, f"Cholesky pivot of joint {robot.joint_names[k - 1]!r} "
                                                        f"(leading minor of order {k}) is not > 0{_at_index(b, batch)}")
    else:
        L = torch.linalg.cholesky(H)
    return torch.cholesky_solve((tau - C).unsqueeze(-1), L).squeeze(-1)  # q̈ = H⁻¹ (τ - C)


FORWARD_DYNAMICS_METHODS = {"aba": _aba, "crba": _fd_crba}


def forward_dynamics(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, *, method: str = "aba",
                     check: bool = True) -> torch.Tensor:
    """q̈ = M(q)⁻¹ (τ - C(q, q̇) q̇ - G(q)) (..., n).

    ``method="aba"``: articulated-body algorithm, O(n) (RBDA §7.3). ``method="crba"``: mass
    matrix and a Cholesky solve (spatial_v2's ``FDcrb``), often faster for small n. A robot with
    mimic joints takes the Cholesky path for either method (its joints are coupled; module docstring).
    With ``check``, a mass matrix that is not positive definite (a joint that moves no mass,
    inertia or armature) raises ``torch.linalg.LinAlgError`` naming the joint, for either method;
    without it the ABA returns non-finite q̈ and adds no host synchronisation.
    """
    if method not in FORWARD_DYNAMICS_METHODS:
        raise ValueError(
            f"unknown forward-dynamics method {method!r}; choose one of {', '.join(FORWARD_DYNAMICS_METHODS)}")
    if check:
        _check(robot, q=q, qd=qd, tau=tau)
    return FORWARD_DYNAMICS_METHODS[method](robot, model_data(robot), q, qd, tau, check)


# ---------------------------------------------------------------------------------------------
# Coriolis matrix, energies, kinematics
# ---------------------------------------------------------------------------------------------
def coriolis_matrix(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """C(q, q̇) (..., n, n) from the Christoffel symbols of M, so that Ṁ - 2C is skew-symmetric.

    C_ij = Σ_k Γ_ijk q̇_k with Γ_ijk = ½ (∂M_ij/∂q_k + ∂M_ik/∂q_j - ∂M_jk/∂q_i); equivalently
    C = ½ Ṁ + ½ (A - Aᵀ) with A_ij = Σ_k ∂M_ik/∂q_j q̇_k. The partial derivatives ∂M/∂q_k are
    exact (forward-mode automatic differentiation of the mass matrix), so C q̇ equals the RNEA's
    velocity product terms to rounding.
    """
    if check:
        _check(robot, q=q, qd=qd)
    n = robot.dof
    q, qd = (x.contiguous() for x in torch.broadcast_tensors(q, qd))  # jvp needs q without stride-0 views
    eye = torch.eye(n, dtype=q.dtype, device=q.device)
    data = model_data(robot)
    dM = [torch.func.jvp(lambda x: _joint_space_inertia(robot, data, x), (q,), (eye[k].expand_as(q),))[1]
          for k in range(n)]  # ∂M/∂q_k
    dM = torch.stack(dM, -1)  # (..., n, n, n): [i, j, k] = ∂M_ij/∂q_k
    Mdot = (dM * qd[..., None, None, :]).sum(-1)
    A = (dM.transpose(-1, -2) * qd[..., None, None, :]).sum(-1)  # A_ij = Σ_k ∂M_ik/∂q_j q̇_k
    return 0.5 * Mdot + 0.5 * (A - A.transpose(-1, -2))


def forward_kinematics(robot: RobotModel, q: torch.Tensor, *, check: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose of every body frame in the base frame: rotations (..., n_bodies, 3, 3) and origins
    (..., n_bodies, 3), bodies in the order of ``robot.body_joint_names`` (mimic joints' bodies included)."""
    if check:
        _check(robot, q=q)
    J = model_data(robot)
    if J.mimic is not None:
        q = J.mimic.position(q)  # q_full = J q + o
    R, p = (x.unbind(-3) for x in J.poses(q))
    Rw, pw = [None] * J.n, [None] * J.n
    for i, lam in enumerate(J.parents):
        if lam < 0:
            Rw[i], pw[i] = R[i], p[i]
        else:  # R_0i = R_0λ R_i, p_0i = p_0λ + R_0λ p_i
            Rw[i], pw[i] = Rw[lam] @ R[i], pw[lam] + Rw[lam] @ p[i]
    return torch.stack(Rw, -3), torch.stack(pw, -3).squeeze(-1)


def kinetic_energy(robot: RobotModel, q: torch.Tensor, qd: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """T = ½ q̇ᵀ M(q) q̇ (...,), J; the rotors' energy ½ G² J_m q̇² included."""
    if check:
        _check(robot, q=q, qd=qd)
    M = _joint_space_inertia(robot, model_data(robot), q)
    return 0.5 * (qd.unsqueeze(-2) @ M @ qd.unsqueeze(-1)).squeeze(-1).squeeze(-1)


def potential_energy(robot: RobotModel, q: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """V = -Σ_i m_i gᵀ c_i(q) (...,), J, with c_i the world position of body i's COM."""
    if check:
        _check(robot, q=q)
    Rw, pw = forward_kinematics(robot, q, check=False)
    com_w = pw + (Rw @ robot.com.unsqueeze(-1)).squeeze(-1)  # (..., n, 3)
    return -(robot.mass * (com_w @ robot.gravity)).sum(-1)
