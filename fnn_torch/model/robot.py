"""Robot description: a frozen model of tensors built from URDF (+ actuator YAML).

Conventions (used by every algorithm in :mod:`fnn_torch.model.dynamics`):

* Bodies are the moving joints' child links, numbered 0..n-1 in depth-first order (a parent
  always precedes its children). Body ``-1`` is the fixed base. Links attached by fixed joints
  are merged into the body they hang from, their inertia composed (parallel-axis theorem).
* ``tree_rot[i]``, ``tree_pos[i]``: pose of joint ``i``'s frame in its parent body's frame
  (rotation whose columns are the joint-frame axes, and origin position, m). The joint
  frame equals the child link frame at ``q_i = 0``, as in URDF.
* ``axis[i]``: unit joint axis in the joint frame. Revolute joints rotate about it (rad),
  prismatic joints translate along it (m).
* ``mass[i]`` (kg), ``com[i]`` (m, body frame), ``inertia[i]`` (kg m², about the COM, body
  frame axes): the rigid body of body ``i``. ``armature[i] = G_i² J_m,i`` (kg m² or kg) is the
  reflected rotor inertia added to the diagonal of M(q).
* ``gravity``: acceleration of gravity in the base frame, m/s², default (0, 0, -9.81).

Dynamic parameters may carry leading batch dimensions (``mass`` of shape ``(..., n)`` and so on),
which broadcast against the state's batch dimensions: one rollout can then simulate a batch of
plants with different payloads or inertias.

Mimic joints (URDF ``<mimic joint="master" multiplier="m" offset="o"/>``, defaults m = 1, o = 0):

* A mimic joint follows its master, ``q_i = m_i q_master + o_i``; a mimic of a mimic is resolved
  to the root master (``m = m_a m_b``, ``o = m_a o_b + o_a``). ``<mimic>`` on a fixed joint is ignored.
* The model's coordinates (``robot.dof``, ``joint_names``, ``joint_types``, limits, actuators) are
  the independent joints only, in depth-first order of their bodies. The bodies are those of the
  full tree (``n_bodies`` of them, ``body_joint_names``), so the per-body fields above (``parents``,
  ``tree_*``, ``axis``, ``mass``, ``com``, ``inertia``, ``armature``) have ``n_bodies`` rows.
* ``robot.mimic`` (:class:`Mimic`, ``None`` for a robot without mimic joints) holds the constant
  Jacobian J (``n_bodies x dof``, one nonzero per row) and offset o of ``q_full = J q + o``,
  ``q̇_full = J q̇``, ``q̈_full = J q̈``. The dynamics are the full tree's projected on the coordinates
  (the principle of virtual work; Pinocchio's ``JointModelMimic`` does the same): ``τ = Jᵀ τ_full``,
  ``M = Jᵀ M_full J``, bias and gravity ``Jᵀ (·)_full``; armature is per body, ``Jᵀ diag(a) J``.
* The actuator YAML describes the independent joints; an entry for a mimic joint is ignored with
  a warning (the master's drive moves the coupled joints), so mimic bodies carry no armature.
* ``lock_joints`` takes independent joints: locking a master fixes its mimic joints with it;
  naming a mimic joint is an error that names its master.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import yaml

from .dynamics import mass_matrix, register_model

__all__ = ["RobotModel", "Actuators", "Mimic", "load_robot", "robot_from_urdf", "BUILTIN_ROBOTS", "LearnableRobot",
           "ActuatorFileWarning", "InertiaWarning"]

BUILTIN_ROBOTS = ("one_link", "two_link", "puma560")
_SUPPORTED_JOINTS = ("revolute", "continuous", "prismatic", "fixed")


class ActuatorFileWarning(UserWarning):
    """A URDF was loaded without an actuator YAML beside it (ideal actuators assumed)."""


class InertiaWarning(UserWarning):
    """A link's inertia was accepted although not positive semi-definite: a negative eigenvalue
    within round-off of the inertia's own scale (kept as shipped), or an invalid inertia on a link
    welded to the fixed base, which does not enter the dynamics (ignored). One line: file, link,
    eigenvalue, tolerance."""


# Tensor fields that describe the rigid-body dynamics (hashed by the fingerprint).
DYNAMIC_FIELDS = ("mass", "com", "inertia", "armature")
_ACTUATOR_KEYS = {
    "gear_ratio": 1.0,  # G, motor revolutions per joint revolution
    "rotor_inertia": 0.0,  # J_m, kg m², on the motor side; armature = G² J_m
    "motor_constant": 1.0,  # K_τ, joint torque per amplifier volt, N m / V
    "viscous": 0.0,  # F_v, joint-side viscous friction, N m s / rad
    "coulomb": 0.0,  # F_c, joint-side Coulomb friction, N m
    "static": 0.0,  # F_s, joint-side static (breakaway) friction, N m; 0 = same as coulomb
    "torque_limit": math.inf,  # |τ| bound, N m
    "voltage_limit": math.inf,  # |V| bound of the amplifier, V
}


@dataclass(frozen=True)
class Actuators:
    """Per-joint actuator and friction data that URDF cannot hold (one tensor of shape (n,) each)."""

    gear_ratio: torch.Tensor
    rotor_inertia: torch.Tensor
    motor_constant: torch.Tensor
    viscous: torch.Tensor
    coulomb: torch.Tensor
    static: torch.Tensor
    torque_limit: torch.Tensor
    voltage_limit: torch.Tensor

    def to(self, dtype=None, device=None) -> "Actuators":
        return Actuators(**{f.name: getattr(self, f.name).to(dtype=dtype, device=device)
                            for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class Mimic:
    """The full tree of a robot with mimic joints: for every body b, its URDF joint and the
    coordinate it follows, ``q_b = multiplier[b] q[coordinate[b]] + offset[b]`` (a coordinate's own
    body has multiplier 1 and offset 0). Plain Python values: the map is a constant of the model."""

    joints: tuple[str, ...]  # URDF joint of each body
    types: tuple[str, ...]  # its type: "revolute" | "continuous" | "prismatic"
    coordinate: tuple[int, ...]  # index into RobotModel.joint_names of the joint it follows
    multiplier: tuple[float, ...]  # m (rad/rad, m/m, m/rad or rad/m)
    offset: tuple[float, ...]  # o (rad or m)

    def jacobian(self, n: int) -> np.ndarray:
        """J (n_bodies, n) of q_full = J q + o."""
        J = np.zeros((len(self.joints), n))
        J[np.arange(len(self.joints)), list(self.coordinate)] = self.multiplier
        return J

    def describe(self, joint_names) -> list[str]:
        """``"gm = -1.5 g + 0.1"`` for every mimic body."""
        return [f"{j} = {m:g} {joint_names[k]} {'-' if o < 0 else '+'} {abs(o):g}"
                for j, k, m, o in zip(self.joints, self.coordinate, self.multiplier, self.offset)
                if j != joint_names[k]]


@dataclass(frozen=True)
class RobotModel:
    """What the robot is (Pinocchio's ``Model``); the algorithms live in :mod:`fnn_torch.model.dynamics`."""

    name: str
    joint_names: tuple[str, ...]
    joint_types: tuple[str, ...]  # "revolute" | "continuous" | "prismatic"
    parents: tuple[int, ...]  # parent body of each body, -1 = base
    tree_rot: torch.Tensor  # (n, 3, 3)
    tree_pos: torch.Tensor  # (n, 3), m
    axis: torch.Tensor  # (n, 3), unit
    mass: torch.Tensor  # (..., n), kg
    com: torch.Tensor  # (..., n, 3), m
    inertia: torch.Tensor  # (..., n, 3, 3), kg m² about the COM
    armature: torch.Tensor  # (..., n)
    gravity: torch.Tensor  # (3,), m/s²
    lower: torch.Tensor  # (n,) position limits (rad or m), -inf when none
    upper: torch.Tensor  # (n,)
    velocity_limit: torch.Tensor  # (n,), inf when none
    effort_limit: torch.Tensor  # (n,), inf when none
    actuators: Actuators
    tool_body: int = -1  # body the tool frame hangs from (payloads attach there)
    tool_rot: torch.Tensor | None = None  # (3, 3) tool frame in the tool body
    tool_pos: torch.Tensor | None = None  # (3,)
    mimic: Mimic | None = None  # the full tree when some joints mimic others (module docstring), else None
    source: str = field(default="", compare=False)
    urdf_name: str = field(default="", compare=False)  # the URDF's <robot name=...>

    # -- basic facts -------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        """Number of independent joints (coordinates)."""
        return len(self.joint_names)

    @property
    def n_bodies(self) -> int:
        """Number of moving bodies: ``dof`` plus the mimic joints' bodies."""
        return len(self.parents)

    @property
    def body_joint_names(self) -> tuple[str, ...]:
        """The URDF joint of each body (``joint_names`` for a robot without mimic joints)."""
        return self.joint_names if self.mimic is None else self.mimic.joints

    @property
    def body_joint_types(self) -> tuple[str, ...]:
        return self.joint_types if self.mimic is None else self.mimic.types

    @property
    def dtype(self) -> torch.dtype:
        return self.tree_pos.dtype

    @property
    def device(self) -> torch.device:
        return self.tree_pos.device

    @property
    def is_prismatic(self) -> tuple[bool, ...]:
        return tuple(t == "prismatic" for t in self.joint_types)

    @property
    def param_batch_shape(self) -> torch.Size:
        """Leading batch shape of the dynamic parameters (``()`` for a single robot)."""
        return torch.broadcast_shapes(
            self.mass.shape[:-1], self.com.shape[:-2], self.inertia.shape[:-3], self.armature.shape[:-1]
        )

    def __repr__(self) -> str:
        joints = ", ".join(f"{n}:{t}" for n, t in zip(self.joint_names, self.joint_types))
        mimic = "" if self.mimic is None else f", mimic={self.mimic.describe(self.joint_names)}"
        return (f"RobotModel(name={self.name!r}, dof={self.dof}, joints=[{joints}]{mimic}, dtype={self.dtype}, "
                f"device={self.device})")

    # -- conversion -------------------------------------------------------------------------
    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> "RobotModel":
        """A copy with every tensor moved to ``dtype`` / ``device`` (Pinocchio's ``model.cast``)."""
        changes = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                changes[f.name] = value.to(dtype=dtype, device=device)
        changes["actuators"] = self.actuators.to(dtype=dtype, device=device)
        return dataclasses.replace(self, **changes)

    def replace(self, **changes) -> "RobotModel":
        """A copy with some fields replaced, e.g. learnable ``mass`` or batched ``inertia``.

        New dynamic parameters are validated here, once (:func:`_check_dynamic_parameter`): a
        tensor of the field's shape, dtype and device with physical values. Values that require
        grad are checked for shape only: they are being learned (``LearnableRobot`` keeps them
        physical by construction) or finite-differenced (gradcheck steps across mass 0), and a
        value check would be a host synchronisation per training step.
        """
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            fields = [f.name for f in dataclasses.fields(self)]
            raise ValueError(f"unknown RobotModel field(s) {sorted(unknown)}; fields are {fields}")
        for name in DYNAMIC_FIELDS:
            if name in changes:
                _check_dynamic_parameter(self, name, changes[name])
        return dataclasses.replace(self, **changes)

    def dynamic_parameters(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in DYNAMIC_FIELDS}

    def fingerprint(self) -> dict:
        """Stable identity: name, dof, joint names and a hash of the dynamic parameters.

        Two models with the same fingerprint produce the same dynamics; checkpoints store it so
        that a controller trained for one robot is not silently run on another.
        """
        digest = hashlib.sha256()
        for key in ("tree_rot", "tree_pos", "axis", *DYNAMIC_FIELDS, "gravity"):
            arr = getattr(self, key).detach().to("cpu", torch.float64).numpy()
            digest.update(key.encode())
            digest.update(np.round(arr, 9).tobytes())
        digest.update(repr(self.parents).encode() + repr(self.joint_types).encode())
        if self.mimic is not None:  # (mimic-free fingerprints are those of before mimic support)
            digest.update(repr(dataclasses.astuple(self.mimic)).encode())
        return {"name": self.name, "dof": self.dof, "joint_names": list(self.joint_names),
                "params_hash": digest.hexdigest()[:16]}

    # -- locked joints ----------------------------------------------------------------------
    def lock_joints(self, locked: dict[str, float]) -> "RobotModel":
        """The model with some joints welded at fixed positions: ``{joint name: position}``.

        A locked joint becomes a fixed joint at that position; its body is merged into its
        parent (inertia composed exactly), so the remaining joints see the true dynamics of
        the arm held in that configuration. This is how the paper's experiment drives only
        joint 1 of a 6-axis arm. Dynamic parameters may be batched. Locking the master of mimic
        joints welds them too, at ``m q + o``; a mimic joint cannot be locked by itself.
        """
        mimic = self.mimic
        if mimic is not None:
            follows = {j: self.joint_names[k] for j, k in zip(mimic.joints, mimic.coordinate)
                       if j != self.joint_names[k]}
            named = [name for name in locked if name in follows]
            if named:
                masters = ", ".join(f"{j!r} follows {follows[j]!r}" for j in named)
                raise ValueError(f"cannot lock mimic joint(s) {named} of robot {self.name!r} ({masters}); "
                                 "lock the master instead, which fixes its mimic joints with it")
        unknown = [name for name in locked if name not in self.joint_names]
        if unknown:
            raise ValueError(f"cannot lock unknown joint(s) {unknown}; joints of {self.name!r} are "
                             f"{list(self.joint_names)}")
        if len(locked) >= self.dof:
            raise ValueError(f"locking {sorted(locked)} would leave robot {self.name!r} with no moving joint")
        nb = self.n_bodies
        if mimic is None:  # body i is joint i
            body_q = {i: (name, locked[name]) for i, name in enumerate(self.joint_names) if name in locked}
        else:  # a mimic body follows its master: q_b = m q + o
            body_q = {}
            for b, (k, m, o) in enumerate(zip(mimic.coordinate, mimic.multiplier, mimic.offset)):
                name = self.joint_names[k]
                if name in locked:
                    body_q[b] = (mimic.joints[b], m * _lock_position(name, locked[name]) + o)
        parents = list(self.parents)
        tree_rot, tree_pos = list(self.tree_rot.unbind(0)), list(self.tree_pos.unbind(0))
        batch = self.param_batch_shape
        mass = list(self.mass.expand(*batch, nb).unbind(-1))
        com = list(self.com.expand(*batch, nb, 3).unbind(-2))
        inertia = list(self.inertia.expand(*batch, nb, 3, 3).unbind(-3))
        tool_body, tool_rot, tool_pos = self.tool_body, self.tool_rot, self.tool_pos
        for i in range(nb):  # parents first, so chains of locked joints collapse
            if i not in body_q:
                continue
            qi = torch.as_tensor(_lock_position(*body_q[i]), dtype=self.dtype, device=self.device)
            R, p = _joint_pose(tree_rot[i], tree_pos[i], self.axis[i], self.body_joint_types[i], qi)  # body i in λ
            lam = parents[i]
            for c in range(nb):
                if parents[c] == i:
                    parents[c] = lam
                    tree_rot[c], tree_pos[c] = R @ tree_rot[c], p + R @ tree_pos[c]
            if tool_body == i:
                tool_body, tool_rot, tool_pos = lam, R @ tool_rot, p + R @ tool_pos
            if lam >= 0:
                m_sum = mass[lam] + mass[i]
                c_i = p + (R @ com[i].unsqueeze(-1)).squeeze(-1)
                m_div = torch.where(m_sum > 0, m_sum, 1.0).unsqueeze(-1)  # a massless pair keeps c = 0
                c_new = (mass[lam].unsqueeze(-1) * com[lam] + mass[i].unsqueeze(-1) * c_i) / m_div
                inertia[lam] = (inertia[lam] + _shift(mass[lam], com[lam] - c_new)
                                + R @ inertia[i] @ R.transpose(-1, -2) + _shift(mass[i], c_i - c_new))
                mass[lam], com[lam] = m_sum, c_new
        keep = [i for i in range(nb) if i not in body_q]  # bodies
        new_index = {old: new for new, old in enumerate(keep)}
        new_index[-1] = -1
        idx = torch.tensor(keep, device=self.device)
        coords = [k for k, name in enumerate(self.joint_names) if name not in locked]
        cidx = idx if mimic is None else torch.tensor(coords, device=self.device)
        if mimic is not None:
            new_k = {old: new for new, old in enumerate(coords)}
            mimic = None if len(keep) == len(coords) else Mimic(  # no mimic body left: a plain model
                joints=tuple(mimic.joints[b] for b in keep), types=tuple(mimic.types[b] for b in keep),
                coordinate=tuple(new_k[mimic.coordinate[b]] for b in keep),
                multiplier=tuple(mimic.multiplier[b] for b in keep), offset=tuple(mimic.offset[b] for b in keep))
        act = Actuators(**{f.name: getattr(self.actuators, f.name)[cidx] for f in dataclasses.fields(Actuators)})
        return dataclasses.replace(
            self,
            joint_names=tuple(self.joint_names[i] for i in coords),
            joint_types=tuple(self.joint_types[i] for i in coords),
            parents=tuple(new_index[parents[i]] for i in keep),
            tree_rot=torch.stack([tree_rot[i] for i in keep]),
            tree_pos=torch.stack([tree_pos[i] for i in keep]),
            axis=self.axis[idx],
            mass=torch.stack([mass[i] for i in keep], -1),
            com=torch.stack([com[i] for i in keep], -2),
            inertia=torch.stack([inertia[i] for i in keep], -3),
            armature=self.armature[..., idx],
            lower=self.lower[cidx], upper=self.upper[cidx],
            velocity_limit=self.velocity_limit[cidx], effort_limit=self.effort_limit[cidx],
            actuators=act,
            tool_body=new_index[tool_body], tool_rot=tool_rot, tool_pos=tool_pos,
            mimic=mimic,
        )

    # -- payload -----------------------------------------------------------------------------
    def with_payload(self, mass: float | torch.Tensor, offset=(0.0, 0.0, 0.0)) -> "RobotModel":
        """The model with a point mass (kg) at ``offset`` (m, tool frame) added to the tool body.

        ``mass`` may be a tensor of shape ``(B,)``: the result then has batched parameters, one
        plant per batch element.
        """
        if self.tool_body < 0:
            raise ValueError(f"robot {self.name!r} has no tool body to attach a payload to")
        m_p = torch.as_tensor(mass, dtype=self.dtype, device=self.device)
        bad = ~((m_p >= 0) & torch.isfinite(m_p)).detach()
        if bool(bad.any()):
            raise ValueError(f"with_payload: payload mass must be >= 0 kg and finite, got {_first_bad(m_p, bad)}")
        offset = torch.as_tensor(offset, dtype=self.dtype, device=self.device)
        if offset.shape != (3,) or not bool(torch.isfinite(offset).all()):
            raise ValueError(f"with_payload: payload offset must be 3 finite numbers (m, tool frame), "
                             f"got {offset.tolist()}")
        p = self.tool_pos + self.tool_rot @ offset
        b = self.tool_body
        batch = torch.broadcast_shapes(self.param_batch_shape, m_p.shape)
        nb = self.n_bodies
        mass = self.mass.expand(*batch, nb).clone()
        com = self.com.expand(*batch, nb, 3).clone()
        inertia = self.inertia.expand(*batch, nb, 3, 3).clone()
        m_b, c_b = mass[..., b].clone(), com[..., b, :].clone()  # copies: the slots are overwritten below
        m_new = m_b + m_p
        c_new = (m_b[..., None] * c_b + m_p[..., None] * p) / torch.where(m_new > 0, m_new, 1.0)[..., None]
        # parallel-axis theorem about the new COM; the payload is a point (no own inertia)
        inertia[..., b, :, :] = inertia[..., b, :, :] + _shift(m_b, c_b - c_new) + _shift(m_p, p - c_new)
        mass[..., b] = m_new
        com[..., b, :] = c_new
        return dataclasses.replace(self, mass=mass, com=com, inertia=inertia)  # physical by construction


register_model(RobotModel)  # fnn_torch.model.dynamics accepts it (the dynamics do not import this module)


# ---------------------------------------------------------------------------------------------
# Rigid-body helpers in float64 numpy (model building only; the algorithms use torch)
# ---------------------------------------------------------------------------------------------
def _rpy_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _pose(origin) -> tuple[np.ndarray, np.ndarray]:
    if origin is None:
        return np.eye(3), np.zeros(3)
    xyz = origin.xyz if origin.xyz is not None else [0.0, 0.0, 0.0]
    rpy = origin.rpy if origin.rpy is not None else [0.0, 0.0, 0.0]
    return _rpy_matrix([float(v) for v in rpy]), np.array([float(v) for v in xyz])


def _compose(a, b):
    """Pose a ∘ b, each pose a (R, p) pair."""
    return a[0] @ b[0], a[0] @ b[1] + a[1]


def _combine_inertia(m1, c1, i1, m2, c2, i2):
    """Sum of two rigid bodies given by mass, COM and inertia about their COM (same frame, numpy)."""
    m = m1 + m2
    c = (m1 * c1 + m2 * c2) / m if m > 0 else np.zeros(3)

    def shift(mass, d):  # parallel axis: m (|d|² 1 - d dᵀ)
        return mass * (d @ d * np.eye(3) - np.outer(d, d))

    return m, c, i1 + shift(m1, c1 - c) + i2 + shift(m2, c2 - c)


def _joint_pose(tree_rot, tree_pos, axis, joint_type, q):
    """Pose (R, p) of a joint's child frame in its parent body for position q (scalar tensor)."""
    if joint_type == "prismatic":
        return tree_rot, tree_pos + tree_rot @ (axis * q)
    K = torch.stack([torch.stack([0 * axis[0], -axis[2], axis[1]]), torch.stack([axis[2], 0 * axis[0], -axis[0]]),
                     torch.stack([-axis[1], axis[0], 0 * axis[0]])])
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return tree_rot @ (eye + torch.sin(q) * K + (1 - torch.cos(q)) * K @ K), tree_pos  # Rodrigues


def _shift(mass: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Parallel-axis term m (|d|² 1 - d dᵀ), batched: mass (...,), d (..., 3) -> (..., 3, 3)."""
    eye = torch.eye(3, dtype=d.dtype, device=d.device)
    dd = (d * d).sum(-1)[..., None, None] * eye - d[..., :, None] * d[..., None, :]
    return mass[..., None, None] * dd


# ---------------------------------------------------------------------------------------------
# Validation of new dynamic parameters (RobotModel.replace, with_payload, lock_joints)
# ---------------------------------------------------------------------------------------------
_PARAM_UNITS = {"mass": "kg", "com": "m", "inertia": "kg m²", "armature": "kg m² or kg"}


def _first_bad(x: torch.Tensor, bad: torch.Tensor) -> str:
    """The first offending value of x, with its index when x has more than one element."""
    if x.dim() == 0:
        return f"{float(x):g}"
    idx = tuple(int(i) for i in bad.nonzero()[0])
    return f"{float(x[idx]):g} at index {list(idx)}"


def _check_dynamic_parameter(robot: RobotModel, name: str, value) -> None:
    """ValueError unless ``value`` can be ``robot.<name>``: a tensor (..., n[, 3[, 3]]) of the model's
    dtype and device; unless it requires grad, also finite, with mass and armature >= 0 and an
    inertia about the COM that is symmetric positive semi-definite (as ``_link_inertial`` asks of URDF)."""
    n = robot.n_bodies
    tail = {"mass": (n,), "com": (n, 3), "inertia": (n, 3, 3), "armature": (n,)}[name]
    shape = "(..., " + ", ".join(map(str, tail)) + ")"
    where = f"RobotModel.replace: {name} ({_PARAM_UNITS[name]})"
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{where} must be a torch.Tensor of shape {shape}, got {type(value).__name__} {value!r:.80}")
    if value.dim() < len(tail) or tuple(value.shape[value.dim() - len(tail):]) != tail:
        raise ValueError(f"{where} must have shape {shape} for robot {robot.name!r}, got {tuple(value.shape)}")
    if value.dtype != robot.dtype or value.device != robot.device:
        raise ValueError(f"{where} is {value.dtype} on {value.device} but robot {robot.name!r} is {robot.dtype} "
                         f"on {robot.device}")
    if value.requires_grad:
        return
    x = value.detach()
    body = lambda idx: f" (body of joint {robot.body_joint_names[idx[-1]]!r})"  # noqa: E731
    if name in ("mass", "armature", "com"):
        bad = ~torch.isfinite(x) if name == "com" else ~((x >= 0) & torch.isfinite(x))
        if bool(bad.any()):
            idx = tuple(int(i) for i in bad.nonzero()[0])
            rule = "finite" if name == "com" else "finite and >= 0"
            joint = body(idx[: x.dim() - (name == "com")])
            raise ValueError(f"{where} must be {rule}, got {float(x[idx]):g} at index {list(idx)}{joint}")
        return
    finite = torch.isfinite(x).flatten(-2).all(-1)  # (..., n)
    scale = x.abs().flatten(-2).amax(-1).clamp(min=1.0)
    tol = 1e3 * torch.finfo(x.dtype).eps * scale
    symmetric = ((x - x.mT).abs().flatten(-2).amax(-1) <= tol)
    eig = torch.linalg.eigvalsh(torch.where(finite[..., None, None], x, 0.0))  # reads the lower triangle
    # at least the URDF loader's round-off tolerance (_link_inertial), so a loaded model always passes
    tol = torch.clamp(torch.maximum(tol, INERTIA_ROUNDOFF * eig.abs().amax(-1)), min=INERTIA_ZERO)
    bad = ~(finite & symmetric & (eig[..., 0] >= -tol))
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        why = ("finite" if not finite[idx] else "symmetric" if not symmetric[idx]
               else f"positive semi-definite (eigenvalues {eig[idx].tolist()})")
        raise ValueError(f"{where} must be {why}, got {x[idx].tolist()} at index {list(idx)}{body(idx)}")


def _lock_position(joint: str, value) -> float:
    try:
        q = float(value)
    except (TypeError, ValueError):
        q = math.nan
    if not math.isfinite(q):
        raise ValueError(f"lock_joints: position of joint {joint!r} must be a finite number (rad or m), got {value!r}")
    return q


# ---------------------------------------------------------------------------------------------
# URDF parsing
# ---------------------------------------------------------------------------------------------
# What the loader reads of a URDF, element -> the child elements it keeps. Everything else (visual and
# collision geometry with their package:// meshes, materials, transmissions, gazebo, sensors, xacro
# leftovers, comments) is dropped from the XML tree before the parser sees it: the parser bundled
# with pytorch-kinematics prints an "Unknown tag" line for every element it does not model and
# aborts on some (a <transmission> without <type>, a <texture> without filename).
_KINEMATIC_TAGS = {
    "robot": ("link", "joint"),
    "link": ("inertial",),
    "inertial": ("origin", "mass", "inertia"),
    "joint": ("origin", "parent", "child", "axis", "limit", "mimic"),
}
# Attributes of the elements the parser reads as plain values: it reports their absence (and a mass
# that is no number) without saying where, so they are checked here, where the element is known.
_REQUIRED = {"mass": "value", "parent": "link", "child": "link", "axis": "xyz"}


def _read_xml(data: str | bytes, where: str):
    """The URDF's XML tree (lxml) reduced to ``_KINEMATIC_TAGS``, or a one-line ValueError.

    Bytes are decoded as their XML declaration says (``encoding="utf-8"`` and others); a str is
    taken as already decoded, whatever its declaration says."""
    from lxml import etree

    if not isinstance(data, (str, bytes)):
        raise ValueError(f"{where}: URDF text must be str or bytes, got {type(data).__name__}")
    parser = etree.XMLParser(remove_comments=True, remove_pis=True, resolve_entities=False, no_network=True,
                             encoding="utf-8" if isinstance(data, str) else None)
    try:
        root = etree.fromstring(data.encode("utf-8") if isinstance(data, str) else data, parser)
    except etree.XMLSyntaxError as exc:
        raise ValueError(f"{where}: not well-formed XML: {' '.join(str(exc).split())}") from None
    if root.tag != "robot":
        raise ValueError(f"{where}: the root element is <{root.tag}>; a URDF's root element is <robot>")
    _keep_kinematic(root, "robot", where)
    return root


def _keep_kinematic(element, what: str, where: str) -> None:
    """Drop every child of ``element`` that ``_KINEMATIC_TAGS`` does not keep, recursively; a kept
    element that URDF allows once (all but the robot's links and joints) must appear once."""
    keep, seen = _KINEMATIC_TAGS.get(element.tag, ()), set()
    for child in list(element):
        if child.tag not in keep:
            element.remove(child)
            continue
        name = child.get("name")
        if element.tag == "robot":
            inner = f"{child.tag} {name!r}" if name is not None else f"a <{child.tag}> without a name"
        else:
            if child.tag in seen:
                raise ValueError(f"{where}: {what} has more than one <{child.tag}>; URDF allows one")
            seen.add(child.tag)
            inner = f"{what} <{child.tag}>"
            attr = _REQUIRED.get(child.tag)
            if attr is not None and child.get(attr) is None:
                raise ValueError(f"{where}: {inner} has no {attr}= attribute")
            if child.tag == "mass":
                try:
                    float(child.get(attr))
                except ValueError:
                    raise ValueError(f"{where}: {inner} value = {child.get(attr)!r}; must be a number") from None
        _keep_kinematic(child, inner, where)


class _QuietParser:
    """Silence the bundled parser's error hook (it writes to stderr) while it parses the reduced
    tree, in which all it could still report is an attribute URDF does not define: ignored."""

    def __enter__(self):
        from pytorch_kinematics.urdf_parser_py import xml_reflection as xmlr

        self.xmlr, self.saved = xmlr, (xmlr.on_error, xmlr.core.on_error)
        xmlr.on_error = xmlr.core.on_error = lambda message: None  # urdf.py calls the first, core the second
        return self

    def __exit__(self, *exc) -> None:
        self.xmlr.on_error, self.xmlr.core.on_error = self.saved


def _parse_urdf(root, where: str):
    """pytorch-kinematics' URDF object of the reduced tree; its parse errors in one line naming the element."""
    from lxml import etree
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    try:
        with _QuietParser():
            return URDF.from_xml_string(etree.tostring(root))
    except Exception as exc:  # the parser raises ParseError (with the element's path), AssertionError, ...
        path, inner = getattr(exc, "path", None), getattr(exc, "e", exc)
        at = f"{path}: " if path is not None else ""
        message = " ".join(str(inner).split()) or type(inner).__name__
        raise ValueError(f"{where}: {at}{message}") from None


def _check_urdf(urdf, where: str) -> list:
    """Names, numbers, joint types and tree topology, with errors that name the file (``where``) and
    the joint or link: what the parser accepts but would make a silently wrong model. Returns the
    floating joints from the root link (a floating base)."""
    for kind, items in (("link", urdf.links), ("joint", urdf.joints)):
        seen: set[str] = set()
        for item in items:
            if item.name in seen:  # the parser keeps both; links would merge, joints clash by name
                raise ValueError(f"{where}: duplicate {kind} name {item.name!r}; {kind} names must be unique")
            seen.add(item.name)
    for j in urdf.joints:
        if j.origin is not None:
            _check_finite(where, f"joint {j.name!r} origin xyz", j.origin.xyz)
            _check_finite(where, f"joint {j.name!r} origin rpy", j.origin.rpy)
        _check_finite(where, f"joint {j.name!r} axis", j.axis)
        if j.limit is not None:  # ±inf are "no limit"; nan is no number
            for key in ("lower", "upper", "effort", "velocity"):
                value = getattr(j.limit, key, None)
                if value is not None and math.isnan(float(value)):
                    raise ValueError(f"{where}: joint {j.name!r} limit {key} = nan; must be a number")
            lo, hi = getattr(j.limit, "lower", None), getattr(j.limit, "upper", None)
            if j.type in ("revolute", "prismatic") and lo is not None and hi is not None and float(lo) > float(hi):
                raise ValueError(f"{where}: joint {j.name!r} limit lower = {float(lo):g} is above upper = "
                                 f"{float(hi):g}; give lower <= upper")
    for link in urdf.links:
        inertial = link.inertial
        if inertial is None:
            continue
        if inertial.origin is not None:
            _check_finite(where, f"link {link.name!r} inertial origin xyz", inertial.origin.xyz)
            _check_finite(where, f"link {link.name!r} inertial origin rpy", inertial.origin.rpy)
        if inertial.inertia is not None:
            for key in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"):
                _check_finite(where, f"link {link.name!r} inertia {key}", [getattr(inertial.inertia, key)])
    return _check_urdf_tree(urdf, where)


def _check_finite(where: str, what: str, values) -> None:
    """ValueError naming ``what`` (e.g. "joint 'j1' origin xyz") unless every value is finite."""
    if values is None:
        return
    values = [float(v) for v in values]
    if not all(math.isfinite(v) for v in values):
        shown = values[0] if len(values) == 1 else values
        raise ValueError(f"{where}: {what} = {shown}; must be finite")


def _check_urdf_tree(urdf, where: str) -> list:
    """Tree topology and joint types; returns the floating joints from the root link."""
    if not urdf.links:
        raise ValueError(f"{where}: URDF has no <link>")
    link_names = {link.name for link in urdf.links}
    parent_of: dict[str, str] = {}
    for j in urdf.joints:
        for role, link in (("parent", j.parent), ("child", j.child)):
            if link not in link_names:
                raise ValueError(f"{where}: joint {j.name!r} names {role} link {link!r}, which is not in the URDF")
        if j.child in parent_of:
            raise ValueError(f"{where}: joint {j.name!r} is not part of a serial/tree chain: link {j.child!r} "
                             f"already has parent joint {parent_of[j.child]!r}")
        parent_of[j.child] = j.name
    roots = [name for name in link_names if name not in parent_of]
    if len(roots) != 1:
        raise ValueError(f"{where}: URDF must form one tree with a single root link; root links found: {sorted(roots)}")
    floating = []
    for j in urdf.joints:
        if j.type == "floating" and j.parent == roots[0]:
            floating.append(j)
        elif j.type not in _SUPPORTED_JOINTS:
            base = (f"; a floating joint is accepted only from the root link {roots[0]!r} (a floating base, "
                    "loaded fixed)") if j.type == "floating" else ""
            raise ValueError(f"{where}: joint {j.name!r} has unsupported type {j.type!r}; "
                             f"supported types are {', '.join(_SUPPORTED_JOINTS)}{base}")
    # every joint reachable from the root (a cycle would leave some unreachable)
    children: dict[str, list] = {}
    for j in urdf.joints:
        children.setdefault(j.parent, []).append(j)
    seen, stack = set(), [roots[0]]
    while stack:
        link = stack.pop()
        for j in children.get(link, []):
            seen.add(j.name)
            stack.append(j.child)
    for j in urdf.joints:
        if j.name not in seen:
            raise ValueError(f"{where}: joint {j.name!r} is not part of a serial/tree chain rooted at link "
                             f"{roots[0]!r} (cycle)")
    return floating


def _resolve_mimic(urdf, where: str) -> dict[str, tuple[str, float, float]]:
    """``{mimic joint: (master, m, o)}`` with q = m q_master + o and the master independent.

    A chain a → b → c (a mimics b, b mimics c) resolves to c: q_a = m_a (m_b q_c + o_b) + o_a.
    ``<mimic>`` on a fixed joint is ignored; a master that is missing, fixed or part of a cycle is
    an error."""
    joints = {j.name: j for j in urdf.joints}
    direct = {}
    for j in urdf.joints:
        mim = j.mimic
        if mim is None or j.type == "fixed":
            continue
        m = 1.0 if mim.multiplier is None else float(mim.multiplier)
        o = 0.0 if mim.offset is None else float(mim.offset)
        _check_finite(where, f"joint {j.name!r} mimic multiplier", [m])
        _check_finite(where, f"joint {j.name!r} mimic offset", [o])
        master = joints.get(mim.joint)
        if master is None:
            alike = [k for k in joints if k.endswith(mim.joint)]  # a prefix added to the joints, not the mimics
            hint = f" (did you mean one of {_names(alike)}?)" if alike else ""
            raise ValueError(f"{where}: joint {j.name!r} mimics joint {mim.joint!r}, which is not in the URDF{hint}")
        if master.type == "fixed":
            raise ValueError(f"{where}: joint {j.name!r} mimics joint {mim.joint!r}, which is fixed; "
                             "a mimic joint must follow a moving joint")
        direct[j.name] = (mim.joint, m, o)
    resolved = {}
    for name in direct:
        chain, m, o = [name], 1.0, 0.0
        while chain[-1] in direct:
            master, m_c, o_c = direct[chain[-1]]
            if master in chain:
                raise ValueError(f"{where}: mimic joints form a cycle: {' -> '.join(chain + [master])}; "
                                 "a chain of mimic joints must end at an independent joint")
            m, o = m * m_c, m * o_c + o  # q_name = m q_cur + o with q_cur = m_c q_master + o_c
            chain.append(master)
        resolved[name] = (chain[-1], m, o)
    return resolved


# A link inertia's negative eigenvalue λ_min is (λ_max: its largest eigenvalue, kg m²)
#   >= -INERTIA_ZERO          zero written with round-off (ixx="1e-20" and the like): accepted silently;
#   >= -INERTIA_ROUNDOFF λ_max round-off of the inertia's own scale (printed digits): accepted, InertiaWarning;
#   below both               not an inertia: refused, unless the link is welded to the fixed base.
INERTIA_ROUNDOFF = 1e-6
INERTIA_ZERO = 1e-12  # kg m², the inertia of 1 kg at 1 µm: below anything a link of a real robot has


def _link_inertial(link, where: str, on_base: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, COM and inertia about the COM in the link frame; validated (finiteness by _check_urdf).

    The inertia must be positive semi-definite within round-off (``INERTIA_ZERO``, ``INERTIA_ROUNDOFF``
    above). Within round-off it is kept as shipped, not projected onto the PSD cone: Pinocchio uses the
    value as shipped, and the change would be below the file's own printed digits anyway; an
    :class:`InertiaWarning` names the link, the eigenvalue and the tolerance. Beyond it the file is
    refused in one line, except on a link welded to the fixed base (``on_base``), whose inertia does
    not enter the joint-space dynamics: it is ignored with an InertiaWarning (tiago's antennas).
    The triangle inequality (λ_1 + λ_2 >= λ_3, realisable by some mass distribution) is not checked:
    a PSD inertia gives well-posed dynamics, and published models break it (the puma560 of Armstrong
    et al. and Corke, where link 1 has only I_yy; pr2, allegro, romeo of example-robot-data)."""
    inertial = link.inertial
    if inertial is None:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    m = float(inertial.mass or 0.0)
    if not math.isfinite(m) or m < 0:
        raise ValueError(f"{where}: link {link.name!r} has mass {m}; mass must be finite and >= 0 kg")
    R, c = _pose(inertial.origin)
    I = np.array(inertial.inertia.to_matrix(), dtype=np.float64) if inertial.inertia is not None else np.zeros((3, 3))
    eig = np.linalg.eigvalsh(I)
    scale = float(abs(eig).max())
    tol = max(INERTIA_ROUNDOFF * scale, INERTIA_ZERO)
    lam = float(eig.min())
    shown = f"eigenvalues [{', '.join(f'{e:.6g}' for e in eig)}] kg m²"
    if lam >= -INERTIA_ZERO:
        pass
    elif lam >= -tol:
        warnings.warn(f"{where}: link {link.name!r} inertia has eigenvalue {lam:.3g} kg m², within round-off "
                      f"of its scale (tolerance -{INERTIA_ROUNDOFF:g} x {scale:.3g} = {-tol:.3g} kg m²): loaded as "
                      "shipped", InertiaWarning, stacklevel=3)
    elif on_base:
        warnings.warn(f"{where}: link {link.name!r} has an inertia that is not positive semi-definite ({shown}, "
                      f"tolerance {-tol:.3g}); ignored: the link is welded to the fixed base, so its inertia does "
                      "not enter the dynamics", InertiaWarning, stacklevel=3)
        return 0.0, np.zeros(3), np.zeros((3, 3))
    else:
        raise ValueError(
            f"{where}: link {link.name!r} has an inertia that is not positive (semi-)definite ({shown}; round-off "
            f"tolerance {-tol:.3g} = -{INERTIA_ROUNDOFF:g} x the largest); a link's rotational inertia must be "
            "symmetric positive definite, or zero for a massless link")
    # Mass 0 with a rotational inertia is kept silently: published models write it where the mass cannot act (the
    # puma560's link 1 turns about its own vertical axis: Armstrong et al. give only I_yy; bolt's feet).
    return m, c, R @ I @ R.T


# What each actuator value must be: (test, rule as written in the error). ±inf only for the limits.
_ACTUATOR_RULES = {
    "gear_ratio": (lambda v: math.isfinite(v) and v != 0, "finite and nonzero (negative reverses the motor)"),
    "rotor_inertia": (lambda v: math.isfinite(v) and v >= 0, ">= 0 and finite"),
    "motor_constant": (lambda v: math.isfinite(v) and v > 0, "> 0 and finite"),
    "viscous": (lambda v: math.isfinite(v) and v >= 0, ">= 0 and finite"),
    "coulomb": (lambda v: math.isfinite(v) and v >= 0, ">= 0 and finite"),
    "static": (lambda v: math.isfinite(v) and v >= 0, ">= 0 and finite"),
    "torque_limit": (lambda v: v > 0, "> 0 (.inf for none)"),
    "voltage_limit": (lambda v: v > 0, "> 0 (.inf for none)"),
}


def _actuator_value(path, jname: str, key: str, val) -> float:
    """The number ``val`` of ``key`` for joint ``jname``, or a ValueError naming file, joint, key and value.

    Strings that read as numbers are numbers: YAML 1.1 (PyYAML) reads ``3.3e-05`` as a string."""
    number = None
    if isinstance(val, (int, float)) and not isinstance(val, bool):
        number = float(val)
    elif isinstance(val, str):
        try:
            number = float(val)
        except ValueError:
            pass
    if number is None:
        raise ValueError(f"actuator file {path}: joint {jname!r} {key} = {val!r} ({type(val).__name__}); "
                         "must be a number")
    test, rule = _ACTUATOR_RULES[key]
    if not test(number):
        raise ValueError(f"actuator file {path}: joint {jname!r} {key} = {number}; must be {rule}")
    return number


def _no_actuator_file(path: Path, urdf: str) -> str:
    """The warning for a URDF loaded without its actuator YAML: what is assumed and how to fix it."""
    d = _ACTUATOR_KEYS
    return (f"no actuator file {path} beside the URDF: assuming for every joint gear ratio {d['gear_ratio']:g}, "
            f"no rotor inertia (armature 0), motor constant {d['motor_constant']:g} N m/V, no friction "
            "(viscous, Coulomb and static 0) and no torque or voltage limits; generate one with "
            f"`python -m fnn_torch.model.actuators {urdf or '<arm.urdf>'}`")


def _read_actuators(path: Path | None, joint_names: tuple[str, ...], mimic_of: dict[str, str] | None = None,
                    urdf: str = "") -> tuple[dict[str, np.ndarray], str]:
    """Per-joint actuator values (defaults ``_ACTUATOR_KEYS``) and the tool link of an actuator YAML.

    ``path`` None: ideal actuators, silently; a ``path`` that does not exist: the same, with one
    :class:`ActuatorFileWarning`. Entries for the mimic joints ``mimic_of`` ({mimic: master}) are
    ignored with a warning: a mimic joint has no drive of its own."""
    spec = {}
    if path is not None and not path.exists():
        warnings.warn(_no_actuator_file(path, urdf), ActuatorFileWarning, stacklevel=3)
    elif path is not None:
        try:
            spec = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            problem = getattr(exc, "problem", None) or " ".join(str(exc).split())
            raise ValueError(f"actuator file {path}: not valid YAML: {problem}{at}") from None
    if not isinstance(spec, dict):
        raise ValueError(f"actuator file {path} must hold a mapping, got {type(spec).__name__}")
    unknown_top = set(spec) - {"joints", "tool_link", "description"}
    if unknown_top:
        raise ValueError(f"actuator file {path}: unknown key(s) {sorted(unknown_top)}; "
                         "allowed: joints, tool_link, description")
    per_joint = spec.get("joints") or {}
    if not isinstance(per_joint, dict):
        raise ValueError(f"actuator file {path}: joints must map joint names to their values, "
                         f"got {type(per_joint).__name__}")
    mimic_of = mimic_of or {}
    ignored = [jname for jname in per_joint if jname in mimic_of]
    for jname in per_joint:
        if jname not in joint_names and jname not in mimic_of:
            raise ValueError(f"actuator file {path}: joint {jname!r} is not a moving joint of the URDF; "
                             f"moving joints: {list(joint_names)}")
    if ignored:
        follows = ", ".join(f"{j!r} follows {mimic_of[j]!r}" for j in ignored)
        warnings.warn(f"actuator file {path}: entries of mimic joint(s) {ignored} ignored ({follows}): a mimic "
                      "joint has no drive of its own; its master's actuator moves it", UserWarning, stacklevel=3)
    tool_link = spec.get("tool_link", "")
    if not isinstance(tool_link, str):
        raise ValueError(f"actuator file {path}: tool_link = {tool_link!r}; must be a link name")
    values = {k: np.full(len(joint_names), d, dtype=np.float64) for k, d in _ACTUATOR_KEYS.items()}
    for i, jname in enumerate(joint_names):
        entry = per_joint.get(jname) or {}
        if not isinstance(entry, dict):
            raise ValueError(f"actuator file {path}: joint {jname!r} must map keys to values, got {entry!r}")
        for key, val in entry.items():
            if key not in _ACTUATOR_KEYS:
                raise ValueError(f"actuator file {path}: joint {jname!r} has unknown key {key!r}; "
                                 f"allowed: {', '.join(_ACTUATOR_KEYS)}")
            values[key][i] = _actuator_value(path, jname, key, val)
    values["static"] = np.maximum(values["static"], values["coulomb"])
    return values, tool_link


def robot_from_urdf(
    urdf_text: str | bytes,
    actuator_path: str | os.PathLike | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
    gravity=(0.0, 0.0, -9.81),
    name: str | None = None,
    source: str = "",
) -> RobotModel:
    """Build a :class:`RobotModel` from URDF text (parsed by the URDF parser bundled with pytorch-kinematics).

    ``urdf_text``: the file's bytes (decoded as its XML declaration says) or a decoded str.
    ``source`` is the URDF's path (``load_robot`` passes it); errors in the URDF name it, in one
    line. Only links, joints and inertials are read: visual, collision, material, transmission,
    gazebo and sensor elements are ignored quietly. A floating joint from the root link (a floating
    base) is loaded as fixed, with a warning. Mimic joints: see the module docstring.

    Inertias are checked as :func:`_link_inertial` says (round-off accepted with an
    :class:`InertiaWarning`); a model in which some joint moves no mass (no ``<inertial>`` at all,
    or a massless subtree without rotor inertia) is refused, see :func:`_check_moves_mass`.
    Massless intermediate links (frames between the joints of a wrist) are fine.
    """
    where = f"URDF {source}" if source else "URDF (text)"
    xml = _read_xml(urdf_text, where)
    urdf = _parse_urdf(xml, where)
    floating = _check_urdf(urdf, where)
    if floating:
        names = [j.name for j in floating]
        warnings.warn(f"{where}: floating joint(s) {names} from the root link {floating[0].parent!r} (a floating "
                      "base) loaded as fixed to the world at their <origin>: the base does not move", UserWarning,
                      stacklevel=2)
        for j in floating:
            j.type = "fixed"
    mimic_of = _resolve_mimic(urdf, where)
    if not any(j.type != "fixed" for j in urdf.joints):
        raise ValueError(f"{where}: URDF has no moving joint (revolute, continuous or prismatic)")
    # Depth-first walk from the root link, a link's child joints in file order (the order of
    # pytorch-kinematics' chain, which earlier versions built): a parent precedes its children.
    children: dict[str, list] = {}
    for j in urdf.joints:
        children.setdefault(j.parent, []).append(j)
    root = next(link.name for link in urdf.links if link.name not in {j.child for j in urdf.joints})
    body_joints, body_types, parents, tree, axes = [], [], [], [], []
    link_body: dict[str, tuple[int, tuple[np.ndarray, np.ndarray]]] = {root: (-1, (np.eye(3), np.zeros(3)))}

    def walk(link: str) -> None:
        for j in children.get(link, ()):
            parent_body, parent_pose = link_body[j.parent]
            pose = _compose(parent_pose, _pose(j.origin))
            if j.type == "fixed":
                link_body[j.child] = (parent_body, pose)
            else:
                axis = np.array(j.axis if j.axis is not None else [1.0, 0.0, 0.0], dtype=np.float64)
                if not np.linalg.norm(axis) > 0:
                    raise ValueError(f"{where}: joint {j.name!r} has a zero axis")
                body_joints.append(j.name)
                body_types.append(j.type)
                parents.append(parent_body)
                tree.append(pose)
                axes.append(axis / np.linalg.norm(axis))
                link_body[j.child] = (len(body_joints) - 1, (np.eye(3), np.zeros(3)))
            walk(j.child)

    walk(root)
    nb = len(body_joints)

    # Independent joints (coordinates) and the map of every body to the one it follows.
    coords = [b for b, jname in enumerate(body_joints) if jname not in mimic_of]
    joint_names = tuple(body_joints[b] for b in coords)
    mimic = None
    if len(coords) < nb:
        k_of = {jname: k for k, jname in enumerate(joint_names)}
        follow = [mimic_of.get(jname, (jname, 1.0, 0.0)) for jname in body_joints]
        mimic = Mimic(joints=tuple(body_joints), types=tuple(body_types),
                      coordinate=tuple(k_of[master] for master, _, _ in follow),
                      multiplier=tuple(m for _, m, _ in follow), offset=tuple(o for _, _, o in follow))

    # Compose inertia of every link into its body (fixed joints merged).
    mass, com, inertia = np.zeros(nb), np.zeros((nb, 3)), np.zeros((nb, 3, 3))
    for link in urdf.links:
        body, (R, p) = link_body[link.name]
        m, c, I = _link_inertial(link, where, on_base=body < 0)
        if body < 0 or m == 0 and not I.any():
            continue
        mass[body], com[body], inertia[body] = _combine_inertia(mass[body], com[body], inertia[body],
                                                                m, R @ c + p, R @ I @ R.T)

    # Limits: none without <limit>, on a continuous joint, or when <limit> has neither bound (both default to 0)
    lower, upper, vel, eff = (np.full(nb, sign * math.inf) for sign in (-1, 1, 1, 1))
    for i, (jname, t) in enumerate(zip(body_joints, body_types)):
        lim = urdf.joint_map[jname].limit
        if lim is None:
            continue
        if t != "continuous" and not (lim.lower == 0 and lim.upper == 0):
            lower[i], upper[i] = float(lim.lower), float(lim.upper)
        vel[i], eff[i] = (abs(float(x)) if x is not None else math.inf for x in (lim.velocity, lim.effort))
    if mimic is not None:  # a coordinate's limits are its own joint's
        lower, upper, vel, eff = (x[coords] for x in (lower, upper, vel, eff))

    act_path = Path(actuator_path) if actuator_path is not None else None
    act, tool_link = _read_actuators(act_path, joint_names, {j: master for j, (master, _, _) in mimic_of.items()},
                                     urdf=source)
    armature = np.zeros(nb)  # per body: a mimic joint has no drive of its own
    armature[coords] = act["gear_ratio"] ** 2 * act["rotor_inertia"]
    if not tool_link:  # default tool: the last link of the depth-first walk
        tool_link = max(link_body, key=lambda k: (link_body[k][0], k == urdf.links[-1].name))
    if tool_link not in link_body:
        raise ValueError(f"actuator file {act_path}: tool_link {tool_link!r} is not a link of the URDF")
    tool_body, (tool_R, tool_p) = link_body[tool_link]

    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=device)  # noqa: E731
    robot = RobotModel(
        name=name or urdf.name or "robot",
        joint_names=joint_names,
        joint_types=tuple(body_types[b] for b in coords),
        parents=tuple(parents),
        tree_rot=t(np.stack([p[0] for p in tree])),
        tree_pos=t(np.stack([p[1] for p in tree])),
        axis=t(np.stack(axes)),
        mass=t(mass),
        com=t(com),
        inertia=t(inertia),
        armature=t(armature),
        gravity=t(gravity),
        lower=t(lower),
        upper=t(upper),
        velocity_limit=t(vel),
        effort_limit=t(eff),
        actuators=Actuators(**{k: t(v) for k, v in act.items()}),
        tool_body=tool_body,
        tool_rot=t(tool_R),
        tool_pos=t(tool_p),
        mimic=mimic,
        source=source,
        urdf_name=urdf.name or "",
    )
    moving_links = [link for link in urdf.links if link_body[link.name][0] >= 0]
    _check_moves_mass(robot, moving_links, where, act_path)
    return robot


def _names(names, most: int = 8) -> str:
    """``['a', 'b', 'c']``, or the first ``most`` of them and how many more."""
    names = list(names)
    shown = ", ".join(repr(n) for n in names[:most])
    return f"[{shown}]" if len(names) <= most else f"[{shown}, ... and {len(names) - most} more]"


def _sample_configuration(robot: RobotModel) -> np.ndarray:
    """A fixed generic configuration inside the limits, uniform in [lower, upper] clipped to ±π rad
    (revolute) and ±0.5 m (prismatic), seed 0: a random draw misses the measure-zero set of singular
    configurations (the aligned axes of a wrist at q = 0)."""
    reach = np.where(np.array(robot.is_prismatic), 0.5, math.pi)
    lo = np.maximum(robot.lower.detach().cpu().double().numpy(), -reach)
    hi = np.minimum(robot.upper.detach().cpu().double().numpy(), reach)
    return np.random.default_rng(0).uniform(np.minimum(lo, hi), np.maximum(lo, hi))


def _check_moves_mass(robot: RobotModel, moving_links, where: str, act_path: Path | None) -> None:
    """ValueError, one line, unless every joint moves some inertia: M(q) (armature included) must be
    positive definite, else forward dynamics q̈ = M⁻¹(τ - h) is undefined and training fails far from here.

    Three checks, from the most to the least telling message: (1) some moving link has mass or inertia
    (a URDF without <inertial> is a kinematics-only file); (2) every joint has a massive link beyond it
    or armature (a joint whose subtree is massless has a zero column of M at every q; massless
    intermediate frames are fine as long as something massive hangs beyond them); (3) M at a generic
    configuration (:func:`_sample_configuration`) is positive definite, naming the joint whose diagonal
    is zero (a link whose mass sits on the joint axis and has no inertia about it) or the joints of the
    weakest direction."""
    r = robot.to(torch.float64, "cpu")
    mass, inertia, armature = r.mass.numpy(), r.inertia.numpy(), r.armature.numpy()
    carries = (mass > 0) | (np.abs(inertia).reshape(len(mass), 9).max(-1) > 0)
    if not carries.any():
        bare = [link.name for link in moving_links if link.inertial is None]
        zeroed = [link.name for link in moving_links if link.inertial is not None]
        why = "; ".join(([f"no <inertial> on links {_names(bare)}"] if bare else [])
                        + ([f"mass 0 and inertia 0 on links {_names(zeroed)}"] if zeroed else []))
        raise ValueError(f"{where}: no moving link has mass ({why}); the dynamics would be zero (M(q) = 0, no "
                         "gravity torque): add <inertial> with <mass> and <inertia> to the moving links (a URDF "
                         "written for kinematics or display only cannot be simulated)")
    beyond = carries.copy()  # beyond[b]: body b or one of its descendants carries inertia
    for b in reversed(range(r.n_bodies)):  # children after parents
        if beyond[b] and r.parents[b] >= 0:
            beyond[r.parents[b]] = True
    coordinate = range(r.dof) if r.mimic is None else r.mimic.coordinate
    moves = armature[[r.body_joint_names.index(j) for j in r.joint_names]] > 0
    for b, k in enumerate(coordinate):
        moves[k] |= beyond[b]
    empty = [j for j, m in zip(r.joint_names, moves) if not m]
    yaml_name = act_path if act_path is not None else "<arm>.yaml"
    if empty:
        which = f"joint {empty[0]!r}" if len(empty) == 1 else f"joints {_names(empty)[1:-1]}"
        raise ValueError(f"{where}: {which} of robot {r.name!r} move{'s' * (len(empty) == 1)} no mass: every link "
                         "beyond is massless (no <inertial> or mass 0), so M(q) has a zero row and column and the "
                         "acceleration is undefined; add an <inertial> to a link beyond, make the joint fixed, "
                         f"or give it rotor inertia (rotor_inertia in the actuator file {yaml_name})")
    q = _sample_configuration(r)
    M = mass_matrix(r, torch.as_tensor(q)).numpy()
    d = np.diag(M)
    scale = float(abs(d).max())
    at = f"at the sample configuration q = [{', '.join(f'{x:.3g}' for x in q)}]"
    thin = [j for j, x in zip(r.joint_names, d) if not x > 1e-12 * scale]
    if thin:
        raise ValueError(f"{where}: the mass matrix is singular {at}: M_jj = 0 for joint(s) {_names(thin)}; the "
                         "links they carry have no inertia about their axis (a point mass on the axis, or no "
                         "mass along a prismatic axis): add inertia to those links or rotor_inertia in the "
                         f"actuator file {yaml_name}")
    w, V = np.linalg.eigh(M)
    if not w[0] > 1e-12 * scale:
        weakest = [r.joint_names[k] for k in np.argsort(-abs(V[:, 0])) if abs(V[k, 0]) > 0.1 * abs(V[:, 0]).max()]
        raise ValueError(f"{where}: the mass matrix is not positive definite {at} (smallest eigenvalue {w[0]:.3g}, "
                         f"largest {w[-1]:.3g}): joints {_names(weakest)} can move together without moving any "
                         "mass (massless links between joints with the same axis)")


def load_robot(name_or_path: str | os.PathLike, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu",
               gravity=(0.0, 0.0, -9.81)) -> RobotModel:
    """A built-in robot (``one_link``, ``two_link``, ``puma560``) or a URDF file, read as shipped (bytes).

    ``robot.name`` is the file's stem, ``robot.urdf_name`` the URDF's ``<robot name=...>``.
    The actuator YAML is the file beside the URDF with the same stem (``arm.urdf`` → ``arm.yaml``);
    without one, gear ratio 1, no rotor inertia, motor constant 1, no friction and no limits are
    assumed, with one :class:`ActuatorFileWarning` that says so.
    """
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch.dtype such as torch.float64, got {dtype!r}")
    key = str(name_or_path)
    if key in BUILTIN_ROBOTS:
        path = Path(str(resources.files("fnn_torch") / "robots" / f"{key}.urdf"))
    else:
        path = Path(key).expanduser()
        if path.suffix.lower() != ".urdf" or not path.is_file():
            raise ValueError(f"unknown robot {key!r}: give a built-in name ({', '.join(BUILTIN_ROBOTS)}) "
                             "or the path of an existing .urdf file")
    return robot_from_urdf(path.read_bytes(), actuator_path=path.with_suffix(".yaml"), dtype=dtype, device=device,
                           gravity=gravity, name=path.stem, source=str(path))


# ---------------------------------------------------------------------------------------------
# Learnable dynamic parameters
# ---------------------------------------------------------------------------------------------
class LearnableRobot(torch.nn.Module):
    """Dynamic parameters of a :class:`RobotModel` as ``nn.Parameter``s, kept physical by construction.

    ``mass = softplus-free square (√m)²``, ``inertia = L Lᵀ`` with ``L`` lower-triangular,
    ``armature = (√a)²``; COMs are free. ``model()`` returns a ``RobotModel`` whose dynamic
    tensors are differentiable functions of these parameters, for system identification or
    for learning the nominal model end to end.
    """

    def __init__(self, robot: RobotModel, learn=DYNAMIC_FIELDS):
        super().__init__()
        unknown = set(learn) - set(DYNAMIC_FIELDS)
        if unknown:
            raise ValueError(f"cannot learn {sorted(unknown)}; learnable fields are {DYNAMIC_FIELDS}")
        self.robot = robot
        self.learn = tuple(learn)
        if "mass" in learn:
            self.sqrt_mass = torch.nn.Parameter(robot.mass.sqrt())
        if "com" in learn:
            self.com = torch.nn.Parameter(robot.com.clone())
        if "inertia" in learn:
            eye = torch.eye(3, dtype=robot.dtype, device=robot.device)
            # jitter keeps the Cholesky factor defined for zero (massless) inertias
            L, info = torch.linalg.cholesky_ex(robot.inertia + 1e-12 * eye)
            if bool((info > 0).any()):  # a round-off negative eigenvalue the loader accepts: start from 0 there
                w, V = torch.linalg.eigh(robot.inertia)
                L = torch.linalg.cholesky((V * w.clamp(min=0).unsqueeze(-2)) @ V.mT + 1e-12 * eye)
            self.inertia_chol = torch.nn.Parameter(L)
        if "armature" in learn:
            self.sqrt_armature = torch.nn.Parameter(robot.armature.sqrt())

    def model(self) -> RobotModel:
        changes = {}
        if "mass" in self.learn:
            changes["mass"] = self.sqrt_mass * self.sqrt_mass
        if "com" in self.learn:
            changes["com"] = self.com
        if "inertia" in self.learn:
            L = self.inertia_chol.tril()
            changes["inertia"] = L @ L.transpose(-1, -2)
        if "armature" in self.learn:
            changes["armature"] = self.sqrt_armature * self.sqrt_armature
        return self.robot.replace(**changes)
