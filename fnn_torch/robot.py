"""Robot description: a frozen model of tensors built from URDF (+ actuator YAML).

Conventions (used by every algorithm in :mod:`fnn_torch.dynamics`):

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
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import yaml

__all__ = ["RobotModel", "Actuators", "load_robot", "robot_from_urdf", "BUILTIN_ROBOTS", "LearnableRobot"]

BUILTIN_ROBOTS = ("one_link", "two_link", "puma560")
_SUPPORTED_JOINTS = ("revolute", "continuous", "prismatic", "fixed")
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
        return Actuators(**{f.name: getattr(self, f.name).to(dtype=dtype, device=device) for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class RobotModel:
    """What the robot is (Pinocchio's ``Model``); the algorithms live in :mod:`fnn_torch.dynamics`."""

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
    source: str = field(default="", compare=False)

    # -- basic facts -------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return len(self.joint_names)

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
        return f"RobotModel(name={self.name!r}, dof={self.dof}, joints=[{joints}], dtype={self.dtype}, device={self.device})"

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
        """A copy with some fields replaced, e.g. learnable ``mass`` or batched ``inertia``."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"unknown RobotModel field(s) {sorted(unknown)}; fields are {[f.name for f in dataclasses.fields(self)]}")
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
        return {"name": self.name, "dof": self.dof, "joint_names": list(self.joint_names), "params_hash": digest.hexdigest()[:16]}

    # -- locked joints ----------------------------------------------------------------------
    def lock_joints(self, locked: dict[str, float]) -> "RobotModel":
        """The model with some joints welded at fixed positions: ``{joint name: position}``.

        A locked joint becomes a fixed joint at that position; its body is merged into its
        parent (inertia composed exactly), so the remaining joints see the true dynamics of
        the arm held in that configuration. This is how the paper's experiment drives only
        joint 1 of a 6-axis arm. Dynamic parameters may be batched.
        """
        unknown = [name for name in locked if name not in self.joint_names]
        if unknown:
            raise ValueError(f"cannot lock unknown joint(s) {unknown}; joints of {self.name!r} are {list(self.joint_names)}")
        if len(locked) >= self.dof:
            raise ValueError(f"locking {sorted(locked)} would leave robot {self.name!r} with no moving joint")
        parents = list(self.parents)
        tree_rot, tree_pos = list(self.tree_rot.unbind(0)), list(self.tree_pos.unbind(0))
        batch = self.param_batch_shape
        mass = list(self.mass.expand(*batch, self.dof).unbind(-1))
        com = list(self.com.expand(*batch, self.dof, 3).unbind(-2))
        inertia = list(self.inertia.expand(*batch, self.dof, 3, 3).unbind(-3))
        tool_body, tool_rot, tool_pos = self.tool_body, self.tool_rot, self.tool_pos
        for i, name in enumerate(self.joint_names):  # parents first, so chains of locked joints collapse
            if name not in locked:
                continue
            qi = torch.as_tensor(float(locked[name]), dtype=self.dtype, device=self.device)
            R, p = _joint_pose(tree_rot[i], tree_pos[i], self.axis[i], self.joint_types[i], qi)  # body i in its parent
            lam = parents[i]
            for c in range(self.dof):
                if parents[c] == i:
                    parents[c] = lam
                    tree_rot[c], tree_pos[c] = R @ tree_rot[c], p + R @ tree_pos[c]
            if tool_body == i:
                tool_body, tool_rot, tool_pos = lam, R @ tool_rot, p + R @ tool_pos
            if lam >= 0:
                m_sum = mass[lam] + mass[i]
                c_i = p + (R @ com[i].unsqueeze(-1)).squeeze(-1)
                c_new = (mass[lam].unsqueeze(-1) * com[lam] + mass[i].unsqueeze(-1) * c_i) / torch.where(m_sum > 0, m_sum, 1.0).unsqueeze(-1)
                inertia[lam] = (inertia[lam] + _shift(mass[lam], com[lam] - c_new)
                                + R @ inertia[i] @ R.transpose(-1, -2) + _shift(mass[i], c_i - c_new))
                mass[lam], com[lam] = m_sum, c_new
        keep = [i for i, name in enumerate(self.joint_names) if name not in locked]
        new_index = {old: new for new, old in enumerate(keep)}
        new_index[-1] = -1
        idx = torch.tensor(keep, device=self.device)
        act = Actuators(**{f.name: getattr(self.actuators, f.name)[idx] for f in dataclasses.fields(Actuators)})
        return dataclasses.replace(
            self,
            joint_names=tuple(self.joint_names[i] for i in keep),
            joint_types=tuple(self.joint_types[i] for i in keep),
            parents=tuple(new_index[parents[i]] for i in keep),
            tree_rot=torch.stack([tree_rot[i] for i in keep]),
            tree_pos=torch.stack([tree_pos[i] for i in keep]),
            axis=self.axis[idx],
            mass=torch.stack([mass[i] for i in keep], -1),
            com=torch.stack([com[i] for i in keep], -2),
            inertia=torch.stack([inertia[i] for i in keep], -3),
            armature=self.armature[..., idx],
            lower=self.lower[idx], upper=self.upper[idx],
            velocity_limit=self.velocity_limit[idx], effort_limit=self.effort_limit[idx],
            actuators=act,
            tool_body=new_index[tool_body], tool_rot=tool_rot, tool_pos=tool_pos,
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
        if torch.any(m_p < 0):
            raise ValueError(f"payload mass must be >= 0 kg, got {mass}")
        p = self.tool_pos + self.tool_rot @ torch.as_tensor(offset, dtype=self.dtype, device=self.device)
        b = self.tool_body
        batch = torch.broadcast_shapes(self.param_batch_shape, m_p.shape)
        mass = self.mass.expand(*batch, self.dof).clone()
        com = self.com.expand(*batch, self.dof, 3).clone()
        inertia = self.inertia.expand(*batch, self.dof, 3, 3).clone()
        m_b, c_b = mass[..., b].clone(), com[..., b, :].clone()  # copies: the slots are overwritten below
        m_new = m_b + m_p
        c_new = (m_b[..., None] * c_b + m_p[..., None] * p) / torch.where(m_new > 0, m_new, 1.0)[..., None]
        # parallel-axis theorem about the new COM; the payload is a point (no own inertia)
        inertia[..., b, :, :] = inertia[..., b, :, :] + _shift(m_b, c_b - c_new) + _shift(m_p, p - c_new)
        mass[..., b] = m_new
        com[..., b, :] = c_new
        return self.replace(mass=mass, com=com, inertia=inertia)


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
# URDF parsing
# ---------------------------------------------------------------------------------------------
def _check_urdf_joints(urdf) -> None:
    """Joint types, mimic joints and tree topology, with errors that name the joint or link."""
    link_names = {link.name for link in urdf.links}
    parent_of: dict[str, str] = {}
    for j in urdf.joints:
        if j.type not in _SUPPORTED_JOINTS:
            raise ValueError(f"joint {j.name!r} has unsupported type {j.type!r}; supported types are {', '.join(_SUPPORTED_JOINTS)}")
        if getattr(j, "mimic", None) is not None:
            raise ValueError(f"joint {j.name!r} is a mimic joint; mimic joints are not supported")
        for role, link in (("parent", j.parent), ("child", j.child)):
            if link not in link_names:
                raise ValueError(f"joint {j.name!r} names {role} link {link!r}, which is not in the URDF")
        if j.child in parent_of:
            raise ValueError(
                f"joint {j.name!r} is not part of a serial/tree chain: link {j.child!r} already has parent joint {parent_of[j.child]!r}"
            )
        parent_of[j.child] = j.name
    roots = [name for name in link_names if name not in parent_of]
    if len(roots) != 1:
        raise ValueError(f"URDF must form one tree with a single root link; root links found: {sorted(roots)}")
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
            raise ValueError(f"joint {j.name!r} is not part of a serial/tree chain rooted at link {roots[0]!r} (cycle)")


def _link_inertial(link) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, COM and inertia about the COM in the link frame; validated."""
    inertial = link.inertial
    if inertial is None:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    m = float(inertial.mass or 0.0)
    if not math.isfinite(m) or m < 0:
        raise ValueError(f"link {link.name!r} has mass {m}; mass must be finite and >= 0 kg")
    R, c = _pose(inertial.origin)
    I = np.array(inertial.inertia.to_matrix(), dtype=np.float64) if inertial.inertia is not None else np.zeros((3, 3))
    eig = np.linalg.eigvalsh(I)
    if not np.all(np.isfinite(I)) or eig.min() < -1e-12 * max(1.0, abs(eig).max()):
        raise ValueError(
            f"link {link.name!r} has an inertia that is not positive (semi-)definite (eigenvalues {eig.tolist()}); "
            "a link's rotational inertia must be symmetric positive definite, or zero for a massless link"
        )
    return m, c, R @ I @ R.T


def _read_actuators(path: Path | None, joint_names: tuple[str, ...]) -> tuple[dict[str, np.ndarray], str]:
    spec = {}
    if path is not None and path.exists():
        spec = yaml.safe_load(path.read_text()) or {}
    if not isinstance(spec, dict):
        raise ValueError(f"actuator file {path} must hold a mapping, got {type(spec).__name__}")
    unknown_top = set(spec) - {"joints", "tool_link", "description"}
    if unknown_top:
        raise ValueError(f"actuator file {path}: unknown key(s) {sorted(unknown_top)}; allowed: joints, tool_link, description")
    per_joint = spec.get("joints") or {}
    for jname in per_joint:
        if jname not in joint_names:
            raise ValueError(f"actuator file {path}: joint {jname!r} is not a moving joint of the URDF; moving joints: {list(joint_names)}")
    values = {k: np.full(len(joint_names), d, dtype=np.float64) for k, d in _ACTUATOR_KEYS.items()}
    for i, jname in enumerate(joint_names):
        entry = per_joint.get(jname) or {}
        for key, val in entry.items():
            if key not in _ACTUATOR_KEYS:
                raise ValueError(f"actuator file {path}: joint {jname!r} has unknown key {key!r}; allowed: {', '.join(_ACTUATOR_KEYS)}")
            val = float(val)
            if math.isnan(val) or (val < 0 and key != "gear_ratio"):
                raise ValueError(f"actuator file {path}: joint {jname!r} {key} = {val}; must be >= 0")
            values[key][i] = val
    values["static"] = np.maximum(values["static"], values["coulomb"])
    return values, spec.get("tool_link", "")


def robot_from_urdf(
    urdf_text: str,
    actuator_path: str | os.PathLike | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
    gravity=(0.0, 0.0, -9.81),
    name: str | None = None,
    source: str = "",
) -> RobotModel:
    """Build a :class:`RobotModel` from URDF text (topology and limits via pytorch-kinematics)."""
    import pytorch_kinematics as pk
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    urdf = URDF.from_xml_string(urdf_text)
    _check_urdf_joints(urdf)
    chain = pk.build_chain_from_urdf(urdf_text)  # topology, types, limits

    # Depth-first walk of pytorch-kinematics' frame tree: a parent precedes its children.
    joint_names, joint_types, parents, tree, axes = [], [], [], [], []
    link_body: dict[str, tuple[int, tuple[np.ndarray, np.ndarray]]] = {}
    root = chain._root
    link_body[root.link.name] = (-1, (np.eye(3), np.zeros(3)))

    def walk(frame) -> None:
        for child in frame.children:
            j = urdf.joint_map[child.joint.name]
            parent_body, parent_pose = link_body[j.parent]
            pose = _compose(parent_pose, _pose(j.origin))
            if j.type == "fixed":
                link_body[j.child] = (parent_body, pose)
            else:
                axis = np.array(j.axis if j.axis is not None else [1.0, 0.0, 0.0], dtype=np.float64)
                if not np.linalg.norm(axis) > 0:
                    raise ValueError(f"joint {j.name!r} has a zero axis")
                joint_names.append(j.name)
                joint_types.append(j.type)
                parents.append(parent_body)
                tree.append(pose)
                axes.append(axis / np.linalg.norm(axis))
                link_body[j.child] = (len(joint_names) - 1, (np.eye(3), np.zeros(3)))
            walk(child)

    walk(root)
    n = len(joint_names)
    if n == 0:
        raise ValueError("URDF has no moving joint (revolute, continuous or prismatic)")
    pk_names = chain.get_joint_parameter_names()
    assert list(pk_names) == joint_names, (pk_names, joint_names)

    # Compose inertia of every link into its body (fixed joints merged).
    mass, com, inertia = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3))
    for link in urdf.links:
        m, c, I = _link_inertial(link)
        body, (R, p) = link_body[link.name]
        if body < 0 or m == 0 and not I.any():
            continue
        mass[body], com[body], inertia[body] = _combine_inertia(mass[body], com[body], inertia[body], m, R @ c + p, R @ I @ R.T)

    lower, upper = (np.array(v, dtype=np.float64) for v in chain.get_joint_limits())
    _, vel = chain.get_joint_velocity_limits()
    _, eff = chain.get_joint_effort_limits()
    for i, t in enumerate(joint_types):
        if t == "continuous":
            lower[i], upper[i] = -math.inf, math.inf
        if t != "continuous" and lower[i] == 0 and upper[i] == 0:  # URDF default when <limit> lacks bounds
            lower[i], upper[i] = -math.inf, math.inf

    act_path = Path(actuator_path) if actuator_path is not None else None
    act, tool_link = _read_actuators(act_path, tuple(joint_names))
    armature = act["gear_ratio"] ** 2 * act["rotor_inertia"]
    if not tool_link:  # default tool: the last link of the depth-first walk
        tool_link = max(link_body, key=lambda k: (link_body[k][0], k == urdf.links[-1].name))
    if tool_link not in link_body:
        raise ValueError(f"actuator file {act_path}: tool_link {tool_link!r} is not a link of the URDF")
    tool_body, (tool_R, tool_p) = link_body[tool_link]

    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=device)  # noqa: E731
    return RobotModel(
        name=name or urdf.name or "robot",
        joint_names=tuple(joint_names),
        joint_types=tuple(joint_types),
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
        velocity_limit=t(np.abs(np.array(vel, dtype=np.float64))),
        effort_limit=t(np.abs(np.array(eff, dtype=np.float64))),
        actuators=Actuators(**{k: t(v) for k, v in act.items()}),
        tool_body=tool_body,
        tool_rot=t(tool_R),
        tool_pos=t(tool_p),
        source=source,
    )


def load_robot(name_or_path: str | os.PathLike, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu",
               gravity=(0.0, 0.0, -9.81)) -> RobotModel:
    """A built-in robot (``one_link``, ``two_link``, ``puma560``) or a URDF file.

    The actuator YAML is the file beside the URDF with the same stem (``arm.urdf`` → ``arm.yaml``);
    without one, gear ratio 1, no rotor inertia, no friction and no limits are assumed.
    """
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch.dtype such as torch.float64, got {dtype!r}")
    key = str(name_or_path)
    if key in BUILTIN_ROBOTS:
        path = Path(str(resources.files("fnn_torch") / "robots" / f"{key}.urdf"))
    else:
        path = Path(key).expanduser()
        if path.suffix.lower() != ".urdf" or not path.is_file():
            raise ValueError(f"unknown robot {key!r}: give a built-in name ({', '.join(BUILTIN_ROBOTS)}) or the path of an existing .urdf file")
    return robot_from_urdf(path.read_text(), actuator_path=path.with_suffix(".yaml"), dtype=dtype, device=device,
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
            self.inertia_chol = torch.nn.Parameter(torch.linalg.cholesky(robot.inertia + 1e-12 * eye))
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
