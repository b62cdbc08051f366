"""Random URDF generator for cross-checking the dynamics against an independent implementation.

Not a test module: ``tests/test_dynamics_pinocchio.py`` imports it. Everything is drawn from a
``numpy.random.default_rng(seed)``, so a seed names one robot for good.

What a generated robot exercises:

* serial chains (or, with ``tree=True``, a trunk that branches into two arms, the second arm
  hanging from the trunk's last moving body either directly or through a fixed-joint link);
* random unit joint axes that are never axis-aligned (Pinocchio then builds its ``*Unaligned``
  joint models), random joint origins with random roll-pitch-yaw;
* a mix of ``revolute``, ``continuous`` and ``prismatic`` joints (at least one of each when
  ``n_moving >= 3``);
* fixed joints inserted between moving joints, with inertial links on them, and leaf links
  hanging from moving bodies by fixed joints (so the fixed-joint merging of inertias is used);
* massless links (no ``<inertial>`` at all) in the middle of a branch (never where they would
  leave a joint moving no mass, which would make M(q) singular);
* full inertia tensors (random principal moments that satisfy the triangle inequality, rotated
  by a random rotation), written about an inertial origin with its own translation and rpy;
* an inertial base link and an inertial link fixed to the base (both carry no joint dynamics).

:func:`shipped_arm_urdf` writes what published robot descriptions ship (``tests/test_urdf_as_shipped.py``,
``tests/test_mimic.py``): an XML declaration with ``encoding``, comments with non-ASCII text, a gripper
whose fingers are mimic joints (revolute and prismatic, multipliers != 1 and offsets != 0, one
prismatic finger following a revolute knuckle, a mimic written before its master, optionally a
mimic of a mimic), ``<mimic>`` on a fixed joint, transmissions with and without ``<type>``, gazebo
blocks, materials (one a ``<texture>`` without filename), sensors, ``package://`` meshes in visual
and collision, ``<dynamics>``/``<safety_controller>``/``<calibration>`` on joints, optionally a
floating base and any number of arm joints.
"""

from __future__ import annotations

import contextlib
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import yaml

__all__ = ["random_chain_urdf", "random_actuators", "write_urdf", "moving_joint_names", "shipped_arm_urdf",
           "mimic_joints", "resolve_mimic_chains", "floating_to_fixed", "independent_joint_names",
           "moving_joint_names_any", "PinTwin", "PinProjected", "pin_twin"]


def _f(x: float) -> str:
    return repr(float(x))  # round-trips float64 exactly


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


def _rpy(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(-math.pi, math.pi), rng.uniform(-0.5 * math.pi, 0.5 * math.pi),
                     rng.uniform(-math.pi, math.pi)])


def _rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.standard_normal((3, 3)))
    Q = Q @ np.diag(np.sign(np.diag(R)))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


def _unit_axis(rng: np.random.Generator) -> np.ndarray:
    """A random unit vector with every component at least 0.1 in magnitude (so not axis-aligned)."""
    while True:
        a = rng.standard_normal(3)
        a /= np.linalg.norm(a)
        if np.abs(a).min() > 0.1:
            return a


def _inertial_xml(rng: np.random.Generator, indent: str, mass_range=(0.2, 3.0)) -> str:
    m = rng.uniform(*mass_range)
    # second moments of the mass distribution about the COM along the principal axes, m²
    s = rng.uniform(0.02, 0.3, 3) ** 2
    principal = m * np.array([s[1] + s[2], s[0] + s[2], s[0] + s[1]])  # triangle inequality holds
    Rp = _rotation(rng)
    I = Rp @ np.diag(principal) @ Rp.T
    I = 0.5 * (I + I.T)
    xyz = rng.uniform(-0.2, 0.2, 3)
    return (
        f"{indent}<inertial>\n"
        f'{indent}  <origin xyz="{_vec(xyz)}" rpy="{_vec(_rpy(rng))}"/>\n'
        f'{indent}  <mass value="{_f(m)}"/>\n'
        f'{indent}  <inertia ixx="{_f(I[0, 0])}" ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" '
        f'iyy="{_f(I[1, 1])}" iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/>\n'
        f"{indent}</inertial>\n"
    )


class _Builder:
    def __init__(self, rng: np.random.Generator, name: str):
        self.rng = rng
        self.name = name
        self.links: list[str] = []
        self.joints: list[str] = []
        self.n_links = 0
        self.n_fixed = 0

    def link(self, massive: bool, prefix: str = "link") -> str:
        name = f"{prefix}{self.n_links}"
        self.n_links += 1
        if massive:
            self.links.append(f'  <link name="{name}">\n{_inertial_xml(self.rng, "    ")}  </link>\n')
        else:
            self.links.append(f'  <link name="{name}"/>\n')
        return name

    def origin(self) -> str:
        xyz = self.rng.uniform(-0.4, 0.4, 3)
        return f'    <origin xyz="{_vec(xyz)}" rpy="{_vec(_rpy(self.rng))}"/>\n'

    def fixed(self, parent: str, child: str) -> None:
        name = f"fixed{self.n_fixed}"
        self.n_fixed += 1
        self.joints.append(
            f'  <joint name="{name}" type="fixed">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
            f"{self.origin()}  </joint>\n"
        )

    def moving(self, name: str, jtype: str, parent: str, child: str) -> None:
        rng = self.rng
        body = f'  <joint name="{name}" type="{jtype}">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
        body += self.origin()
        body += f'    <axis xyz="{_vec(_unit_axis(rng))}"/>\n'
        effort, vel = _f(rng.uniform(10, 200)), _f(rng.uniform(1, 10))
        if jtype == "revolute":
            lo, hi = rng.uniform(-3.0, -0.5), rng.uniform(0.5, 3.0)
            body += f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" effort="{effort}" velocity="{vel}"/>\n'
        elif jtype == "prismatic":
            lo, hi = rng.uniform(-1.0, -0.1), rng.uniform(0.1, 1.0)
            body += f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" effort="{effort}" velocity="{vel}"/>\n'
        else:  # continuous: effort/velocity limits only
            body += f'    <limit effort="{effort}" velocity="{vel}"/>\n'
        self.joints.append(body + "  </joint>\n")

    def text(self) -> str:
        head = f'<?xml version="1.0"?>\n<robot name="{self.name}">\n'
        return head + "".join(self.links) + "".join(self.joints) + "</robot>\n"


def _joint_types(rng: np.random.Generator, n: int) -> list[str]:
    kinds = ["revolute", "continuous", "prismatic"]
    types = [kinds[k] for k in rng.choice(3, size=n, p=[0.45, 0.3, 0.25])]
    if n >= 3:  # make sure every kind is present
        slots = rng.choice(n, size=3, replace=False)
        for s, k in zip(slots, kinds):
            types[s] = k
    return types


def random_chain_urdf(
    seed: int,
    n_moving: int = 7,
    *,
    tree: bool = False,
    p_fixed: float = 0.4,
    p_massless: float = 0.3,
    p_leaf: float = 0.3,
    name: str | None = None,
) -> str:
    """URDF text of a random serial chain (``tree=False``) or two-armed tree (``tree=True``).

    ``n_moving`` moving joints named ``j0 .. j{n-1}`` (in the order they are written); for a tree the
    trunk takes about a third of them and the two arms share the rest (each arm gets at least 2).
    ``p_fixed``: probability of a fixed joint (to an intermediate link, massive or not) before each
    moving joint; ``p_massless``: probability that a moving joint's child link has no ``<inertial>``
    (only where some massive link still hangs below); ``p_leaf``: probability of an extra inertial
    leaf link fixed to each moving body.
    """
    if n_moving < (5 if tree else 1):
        raise ValueError(f"n_moving must be >= {5 if tree else 1}, got {n_moving}")
    rng = np.random.default_rng(seed)
    b = _Builder(rng, name or f"random_{'tree' if tree else 'chain'}_{seed}")
    types = _joint_types(rng, n_moving)

    base = b.link(True, prefix="base")
    # an inertial link fixed to the base: belongs to the fixed base in both implementations
    b.fixed(base, b.link(True, prefix="pedestal"))

    if tree:
        n_trunk = max(1, n_moving // 3)
        n_a = (n_moving - n_trunk) // 2
        branches = [n_trunk, n_a, n_moving - n_trunk - n_a]
    else:
        branches = [n_moving]

    counter = iter(range(n_moving))

    def chain(parent: str, count: int, last_has_mass: bool) -> list[str]:
        """``count`` moving joints from ``parent``; returns the moving child links in order."""
        bodies = []
        for k in range(count):
            if rng.random() < p_fixed:  # fixed joint between moving ones, to an intermediate link
                mid = b.link(rng.random() < 0.6, prefix="mid")
                b.fixed(parent, mid)
                parent = mid
            is_last = k == count - 1
            massless = (not is_last or not last_has_mass) and rng.random() < p_massless
            child = b.link(not massless)
            i = next(counter)
            b.moving(f"j{i}", types[i], parent, child)
            if rng.random() < p_leaf or (massless and is_last):
                b.fixed(child, b.link(True, prefix="leaf"))
            bodies.append(child)
            parent = child
        return bodies

    if not tree:
        bodies = chain(base, n_moving, True)
        b.fixed(bodies[-1], b.link(False, prefix="tool"))
    else:
        trunk = chain(base, branches[0], False)
        arm_a = chain(trunk[-1], branches[1], True)
        b.fixed(arm_a[-1], b.link(False, prefix="tool"))
        root_b = trunk[-1]
        if rng.random() < 0.5:  # second arm hangs from a fixed-joint link of the trunk's tip body
            shoulder = b.link(rng.random() < 0.5, prefix="shoulder")
            b.fixed(root_b, shoulder)
            root_b = shoulder
        arm_b = chain(root_b, branches[2], True)
        b.fixed(arm_b[-1], b.link(True, prefix="tip"))
    return b.text()


def moving_joint_names(urdf_text: str) -> list[str]:
    """Names of the revolute, continuous and prismatic joints, in document order."""
    root = ET.fromstring(urdf_text)
    return [j.get("name") for j in root.iter("joint") if j.get("type") in ("revolute", "continuous", "prismatic")]


def random_actuators(urdf_text: str, seed: int, p_missing: float = 0.2) -> dict:
    """An actuator spec ``{"joints": {name: {gear_ratio, rotor_inertia}}}`` for the moving joints.

    Gear ratios of either sign (armature is G² J_m); some joints are left out (no armature).
    """
    rng = np.random.default_rng([seed, 0xA7])
    joints = {}
    for jname in moving_joint_names(urdf_text):
        if rng.random() < p_missing:
            continue
        g = float(rng.uniform(5.0, 120.0) * rng.choice([-1.0, 1.0]))
        joints[jname] = {"gear_ratio": g, "rotor_inertia": float(rng.uniform(1e-5, 3e-4))}
    return {"joints": joints}


def write_urdf(tmp_path, text: str | bytes, actuators: dict | None = None, name: str | None = None,
               encoding: str | None = None) -> Path:
    """Write ``<name>.urdf`` (name: the robot's name attribute by default) into ``tmp_path``.

    With ``actuators`` (the actuator-file schema,
    ``{"joints": {joint: {"gear_ratio": .., "rotor_inertia": ..}}}``, or just the inner
    ``{joint: {...}}`` mapping), also write ``<name>.yaml`` beside it, which
    ``fnn_torch.load_robot`` reads. ``text`` as bytes is written as is; a str in ``encoding``
    (default: the locale's, as ``Path.write_text``). Returns the URDF path.
    """
    tmp_path = Path(tmp_path)
    tmp_path.mkdir(parents=True, exist_ok=True)
    name = name or _root(text).get("name") or "robot"
    path = tmp_path / f"{name}.urdf"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding=encoding)
    if actuators is not None:
        spec = actuators if "joints" in actuators else {"joints": actuators}
        path.with_suffix(".yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


# ---------------------------------------------------------------------------------------------
# URDFs as published descriptions ship them
# ---------------------------------------------------------------------------------------------
_TEXTURE_MATERIAL = '<material name="textured"><texture/></material>'  # no filename: the bundled parser aborts


def _dressed_link(link_xml: str, robot: str, k: int) -> str:
    """A builder link with visual and collision meshes (package:// URIs) and a material."""
    name = link_xml.split('"')[1]
    material = (_TEXTURE_MATERIAL if k % 3 == 0 else
                f'<material name="grey{k}"><color rgba="0.5 0.5 0.5 1.0"/></material>')
    dress = (f'    <visual>\n      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
             f'      <geometry><mesh filename="package://{robot}_description/meshes/visual/{name}.dae"/></geometry>\n'
             f'      {material}\n    </visual>\n'
             f'    <collision>\n      <geometry><mesh filename="package://{robot}_description/meshes/collision/'
             f'{name}.stl" scale="0.001 0.001 0.001"/></geometry>\n    </collision>\n')
    if link_xml.endswith("/>\n"):
        return link_xml[:-3] + ">\n" + dress + "  </link>\n"
    return link_xml.replace("  </link>\n", dress + "  </link>\n")


def _with_joint_extras(joint_xml: str, k: int) -> str:
    """A moving joint with the ROS elements that carry no rigid-body data."""
    extra = '    <dynamics damping="0.1" friction="0.05"/>\n'
    if k % 2 == 0:
        extra += '    <safety_controller k_velocity="10" k_position="15" soft_lower_limit="-1" soft_upper_limit="1"/>\n'
    if k % 3 == 0:
        extra += '    <calibration rising="0.0"/>\n'
    return joint_xml.replace("  </joint>\n", extra + "  </joint>\n")


def _mimic(joint_xml: str, master: str, multiplier: float, offset: float) -> str:
    return joint_xml.replace("  </joint>\n", f'    <mimic joint="{master}" multiplier="{_f(multiplier)}" '
                                             f'offset="{_f(offset)}"/>\n  </joint>\n')


def _transmissions(joints: list[str]) -> str:
    out = []
    for k, jname in enumerate(joints):
        if k % 2 == 0:  # ros_control style
            out.append(f'  <transmission name="{jname}_trans">\n'
                       '    <type>transmission_interface/SimpleTransmission</type>\n'
                       f'    <joint name="{jname}"><hardwareInterface>hardware_interface/EffortJointInterface'
                       f'</hardwareInterface></joint>\n    <actuator name="{jname}_motor"><mechanicalReduction>'
                       f'{50 + k}</mechanicalReduction></actuator>\n  </transmission>\n')
        else:  # no <type> (the bundled parser aborts on this one)
            out.append(f'  <transmission name="{jname}_trans_legacy">\n    <joint name="{jname}">'
                       f'<hardwareInterface>EffortJointInterface</hardwareInterface></joint>\n'
                       f'    <actuator name="{jname}_motor_legacy"/>\n  </transmission>\n')
    return "".join(out)


def shipped_arm_urdf(
    seed: int,
    n_arm: int = 6,
    *,
    gripper: bool = True,
    mimic_chain: bool = False,
    fixed_mimic: bool = True,
    noise: bool = True,
    floating_base: bool = False,
    encoding: str | None = "utf-8",
    name: str | None = None,
) -> str:
    """URDF text of an arm with ``n_arm`` moving joints ``joint1..`` as a published description ships it.

    ``gripper``: a palm fixed to the flange with fingers: ``finger_joint`` (prismatic, independent)
    and ``right_finger_joint`` (prismatic, mimics it with multiplier -1.3 and offset 0.01, written
    before its master); ``left_knuckle_joint`` (revolute, independent) with ``right_knuckle_joint``
    (revolute, -0.8, 0.05), ``left_inner_joint`` (revolute, child of the knuckle link, 1.7, -0.1)
    and ``slide_joint`` (prismatic following the revolute knuckle, 0.02 m/rad, 0.003 m).
    ``mimic_chain``: ``right_inner_joint`` mimics ``right_knuckle_joint`` (a mimic of a mimic;
    Pinocchio refuses it, see :func:`resolve_mimic_chains`). ``fixed_mimic``: ``<mimic>`` on the
    flange's fixed joint. ``noise``: meshes, materials, transmissions, gazebo, sensors, comments and
    joint extras. ``floating_base``: a ``world`` link and a floating joint to the base.
    ``encoding``: the XML declaration's (None: a declaration without one).
    """
    if n_arm < 1:
        raise ValueError(f"n_arm must be >= 1, got {n_arm}")
    rng = np.random.default_rng([seed, 0x5417])
    robot = name or f"shipped_arm_{seed}"
    b = _Builder(rng, robot)
    joints_before = 0

    def add_moving(jname, jtype, parent, child, mimic=None):
        nonlocal joints_before
        b.moving(jname, jtype, parent, child)
        if noise:
            b.joints[-1] = _with_joint_extras(b.joints[-1], len(b.joints))
        if mimic is not None:
            b.joints[-1] = _mimic(b.joints[-1], *mimic)
        joints_before += 1

    if floating_base:
        b.links.append('  <link name="world"/>\n')
    base = b.link(True, prefix="base")
    if floating_base:
        b.joints.append(f'  <joint name="world_to_base" type="floating">\n    <parent link="world"/>\n'
                        f'    <child link="{base}"/>\n{b.origin()}  </joint>\n')
    types = ["revolute" if t == "prismatic" and n_arm < 3 else t for t in _joint_types(rng, n_arm)]
    parent, arm = base, []
    for i in range(n_arm):
        child = b.link(True)
        add_moving(f"joint{i + 1}", types[i], parent, child)
        arm.append(f"joint{i + 1}")
        parent = child
    flange = b.link(False, prefix="flange")
    b.fixed(parent, flange)
    if fixed_mimic:  # ignored: a fixed joint has nothing to follow with
        b.joints[-1] = _mimic(b.joints[-1], "joint1", 2.0, 0.3)
    tool = flange
    if gripper:
        palm = b.link(True, prefix="palm")
        b.fixed(flange, palm)
        tool = palm
        right, left = b.link(True, prefix="right_finger"), b.link(True, prefix="left_finger")
        add_moving("right_finger_joint", "prismatic", palm, right, ("finger_joint", -1.3, 0.01))  # before its master
        add_moving("finger_joint", "prismatic", palm, left)
        lk, rk = b.link(True, prefix="left_knuckle"), b.link(True, prefix="right_knuckle")
        add_moving("left_knuckle_joint", "revolute", palm, lk)
        add_moving("right_knuckle_joint", "revolute", palm, rk, ("left_knuckle_joint", -0.8, 0.05))
        li = b.link(True, prefix="left_inner")
        add_moving("left_inner_joint", "revolute", lk, li, ("left_knuckle_joint", 1.7, -0.1))
        add_moving("slide_joint", "prismatic", palm, b.link(True, prefix="slide"), ("left_knuckle_joint", 0.02, 0.003))
        if mimic_chain:
            add_moving("right_inner_joint", "prismatic", rk, b.link(True, prefix="right_inner"),
                       ("right_knuckle_joint", 0.5, -0.02))
    if noise:
        b.links = [_dressed_link(link, robot, k) for k, link in enumerate(b.links)]
    text = b.text()
    declaration = f'<?xml version="1.0" encoding="{encoding}"?>' if encoding else '<?xml version="1.0"?>'
    text = text.replace('<?xml version="1.0"?>', declaration, 1)
    if noise:
        head, rest = text.split("\n", 1)
        extras = ("  <!-- generated for tests: \u00a9 Universit\u00e4t, \u00e9quipe rob\u00f3tica -->\n"
                  '  <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>\n'
                  f"  {_TEXTURE_MATERIAL}\n")
        tail = (_transmissions(arm + (["finger_joint", "left_knuckle_joint"] if gripper else []))
                + f'  <gazebo reference="{base}"><material>Gazebo/Grey</material><mu1>0.2</mu1></gazebo>\n'
                + '  <gazebo>\n    <plugin name="gazebo_ros_control" filename="libgazebo_ros_control.so">'
                  '<robotNamespace>/</robotNamespace></plugin>\n  </gazebo>\n'
                + f'  <gazebo reference="{tool}">\n    <sensor type="camera" name="wrist_camera">'
                  '<update_rate>30</update_rate><camera><horizontal_fov>1.3</horizontal_fov></camera></sensor>\n'
                  '  </gazebo>\n'
                + f'  <sensor name="ft_sensor" update_rate="100">\n    <parent link="{tool}"/>\n'
                  '    <origin xyz="0 0 0" rpy="0 0 0"/>\n    <force_torque/>\n  </sensor>\n')
        robot_line, rest = rest.split("\n", 1)
        text = f"{head}\n{robot_line}\n{extras}{rest.replace('</robot>', tail + '</robot>')}"
    return text


def _root(text: str) -> ET.Element:
    return ET.fromstring(text.encode("utf-8") if isinstance(text, str) else text)


def mimic_joints(text: str | bytes) -> dict[str, tuple[str, float, float]]:
    """``{joint: (master, multiplier, offset)}`` of the moving joints with a ``<mimic>`` (as written)."""
    out = {}
    for j in _root(text).iter("joint"):
        mim = j.find("mimic")
        if mim is not None and j.get("type") != "fixed":
            out[j.get("name")] = (mim.get("joint"), float(mim.get("multiplier", 1.0)), float(mim.get("offset", 0.0)))
    return out


def independent_joint_names(text: str | bytes) -> list[str]:
    """The moving joints that mimic no other, in document order."""
    mimics = mimic_joints(text)
    return [jname for jname in moving_joint_names_any(text) if jname not in mimics]


def moving_joint_names_any(text: str | bytes) -> list[str]:
    """:func:`moving_joint_names` for text with an encoding declaration or bytes."""
    moving = ("revolute", "continuous", "prismatic")
    return [j.get("name") for j in _root(text).iter("joint") if j.get("type") in moving]


def resolve_mimic_chains(text: str | bytes) -> str:
    """The same URDF with every mimic of a mimic rewritten to follow the root master,
    q_a = m_a (m_b q_c + o_b) + o_a (Pinocchio's mimic models refuse chains). Without the XML declaration."""
    root = _root(text)
    direct = mimic_joints(text)
    for j in root.iter("joint"):
        mim = j.find("mimic")
        if mim is None or j.get("name") not in direct:
            continue
        master, m, o = direct[j.get("name")]
        while master in direct:
            up, m_up, o_up = direct[master]
            master, m, o = up, m * m_up, m * o_up + o
        mim.set("joint", master)
        mim.set("multiplier", _f(m))
        mim.set("offset", _f(o))
    return ET.tostring(root, encoding="unicode")


def floating_to_fixed(text: str | bytes) -> str:
    """The same URDF with floating joints made fixed (what the loader does with a floating base). Without the XML
    declaration."""
    root = _root(text)
    for j in root.iter("joint"):
        if j.get("type") == "floating":
            j.set("type", "fixed")
    return ET.tostring(root, encoding="unicode")


# ---------------------------------------------------------------------------------------------
# A Pinocchio twin of a loaded robot, mimic joints included
# ---------------------------------------------------------------------------------------------
class PinTwin:
    """Pinocchio's model of the same URDF file, built with ``pin.buildModelFromUrdf(path, mimic=True)``.

    Pinocchio 4.1 represents a mimic joint as ``JointModelMimic`` (nq = nv = 0, ``scaling`` and
    ``offset``, the master in ``model.mimicked_joints``), so ``model.nv`` counts the independent
    joints only and ``pin.rnea``, ``pin.crba``, ``pin.computeGeneralizedGravity`` and
    ``pin.nonLinearEffects`` return the projected (reduced) quantities directly. ``pin.aba`` refuses
    mimic models ("does not support Joint Mimic type"): the reference q̈ is then
    ``solve(crba, τ - nonLinearEffects)`` of Pinocchio's own reduced quantities. Joints are mapped
    by name; continuous joints have q = (cos θ, sin θ) in Pinocchio; ``pin.crba`` is symmetrised;
    the armature of each independent joint (its own body's) is copied into ``model.armature``.
    """

    def __init__(self, robot, urdf_path):
        import pinocchio as pin

        self.pin, self.robot = pin, robot
        model = pin.buildModelFromUrdf(str(urdf_path), mimic=True)
        model.gravity.linear = robot.gravity.detach().cpu().numpy().astype(np.float64)
        assert model.nv == robot.dof, (model.nv, robot.dof)
        ids = [model.getJointId(name) for name in robot.joint_names]
        assert all(k < model.njoints for k in ids), (robot.joint_names, list(model.names))
        self.perm_v = np.array([model.joints[k].idx_v for k in ids])
        self.q_slices = [(model.joints[k].idx_q, model.joints[k].nq) for k in ids]
        for (_, nq), t in zip(self.q_slices, robot.joint_types):
            assert nq == (2 if t == "continuous" else 1), t
        # Pinocchio's mimic joints: same masters, multipliers and offsets as ours
        ours = {}
        if robot.mimic is not None:
            mim = robot.mimic
            ours = {j: (robot.joint_names[k], m, o) for j, k, m, o in
                    zip(mim.joints, mim.coordinate, mim.multiplier, mim.offset) if j != robot.joint_names[k]}
        theirs = {}
        for k_mimic, k_master in zip(model.mimicking_joints, model.mimicked_joints):
            e = model.joints[k_mimic].extract()
            theirs[model.names[k_mimic]] = (model.names[k_master], float(e.scaling), float(e.offset))
        assert theirs.keys() == ours.keys(), (sorted(theirs), sorted(ours))
        for j in ours:
            assert theirs[j][0] == ours[j][0] and abs(theirs[j][1] - ours[j][1]) <= 1e-15 \
                and abs(theirs[j][2] - ours[j][2]) <= 1e-15, (j, theirs[j], ours[j])
        self.has_mimic = bool(ours)
        own = [robot.body_joint_names.index(name) for name in robot.joint_names]  # each coordinate's own body
        arm = robot.armature.detach().cpu().numpy()
        assert not np.delete(arm, own).any(), "armature on a mimic body: Pinocchio has no slot for it"
        model.armature[:] = 0.0
        model.armature[self.perm_v] = arm[own]
        self.model, self.data = model, model.createData()

    def q(self, q: np.ndarray) -> np.ndarray:
        return pin_configuration(self.model.nq, self.q_slices, q)

    def v(self, v: np.ndarray) -> np.ndarray:
        return pin_tangent(self.model.nv, self.perm_v, v)

    def ours(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        return x[np.ix_(self.perm_v, self.perm_v)] if x.ndim == 2 else x[self.perm_v]

    def rnea(self, q, qd, qdd):
        return self.ours(self.pin.rnea(self.model, self.data, self.q(q), self.v(qd), self.v(qdd)))

    def crba(self, q):
        M = self.pin.crba(self.model, self.data, self.q(q))
        return self.ours(np.triu(M) + np.triu(M, 1).T)

    def gravity(self, q):
        return self.ours(self.pin.computeGeneralizedGravity(self.model, self.data, self.q(q)))

    def nle(self, q, qd):
        return self.ours(self.pin.nonLinearEffects(self.model, self.data, self.q(q), self.v(qd)))

    def fd(self, q, qd, tau):
        """q̈: ``pin.aba`` without mimic joints, else solve(crba, τ - nonLinearEffects)."""
        if not self.has_mimic:
            return self.ours(self.pin.aba(self.model, self.data, self.q(q), self.v(qd), self.v(tau)))
        return np.linalg.solve(self.crba(q), tau - self.nle(q, qd))

    def random_state(self, rng: np.random.Generator, batch=()):
        shape = (*batch, self.robot.dof)
        q = rng.uniform(-math.pi, math.pi, shape)
        prism = np.array(self.robot.is_prismatic)
        q[..., prism] = rng.uniform(-0.3, 0.3, shape)[..., prism]
        return q, rng.uniform(-2.0, 2.0, shape), rng.uniform(-4.0, 4.0, shape)


class PinProjected(PinTwin):
    """Pinocchio's plain model of the same file (``mimic=False``: every joint independent), evaluated
    at ``q_full = J q + o`` and projected by hand, ``τ = Jᵀ τ_full``, ``M = Jᵀ M_full J``, for the files
    whose mimic joints ``buildModelFromUrdf(mimic=True)`` refuses ("The parent joint of the mimic joint
    is not in the kinematic tree": Pinocchio 4.1 wants each master before its mimics in its own
    depth-first order, which talos' grippers do not keep). q̈ = solve(M, τ - h)."""

    def __init__(self, robot, urdf_path):
        import pinocchio as pin

        self.pin, self.robot, self.has_mimic = pin, robot, True
        model = pin.buildModelFromUrdf(str(urdf_path))
        model.gravity.linear = robot.gravity.detach().cpu().numpy().astype(np.float64)
        mim = robot.mimic
        ids = [model.getJointId(name) for name in mim.joints]
        assert model.nv == robot.n_bodies and all(k < model.njoints for k in ids), (model.nv, robot.n_bodies)
        self.perm_v = np.array([model.joints[k].idx_v for k in ids])
        self.q_slices = [(model.joints[k].idx_q, model.joints[k].nq) for k in ids]
        self.J, self.o = mim.jacobian(robot.dof), np.array(mim.offset)
        model.armature[:] = 0.0
        model.armature[self.perm_v] = robot.armature.detach().cpu().numpy()
        self.model, self.data = model, model.createData()

    def q(self, q):
        return pin_configuration(self.model.nq, self.q_slices, self.J @ q + self.o)

    def v(self, v):
        return pin_tangent(self.model.nv, self.perm_v, self.J @ v)

    def ours(self, x):
        x = super().ours(x)
        return self.J.T @ x @ self.J if x.ndim == 2 else self.J.T @ x

    def fd(self, q, qd, tau):
        return np.linalg.solve(self.crba(q), tau - self.nle(q, qd))


def pin_twin(robot, urdf_path) -> PinTwin:
    """:class:`PinTwin`, or :class:`PinProjected` where Pinocchio's mimic model refuses the file."""
    try:
        return PinTwin(robot, urdf_path)
    except ValueError as exc:
        if "mimic joint is not in the kinematic tree" not in str(exc):
            raise
        return PinProjected(robot, urdf_path)


# ---------------------------------------------------------------------------------------------
# Shared by the tests that compare with Pinocchio
# ---------------------------------------------------------------------------------------------
def pin_configuration(nq: int, q_slices, q: np.ndarray) -> np.ndarray:
    """Pinocchio's q (size ``nq``) from ours: one entry per joint, (cos θ, sin θ) for a continuous one."""
    out = np.zeros(nq)
    for qi, (iq, n) in zip(q, q_slices):
        if n == 1:
            out[iq] = qi
        else:  # unbounded revolute: (cos, sin)
            out[iq], out[iq + 1] = math.cos(qi), math.sin(qi)
    return out


def pin_tangent(nv: int, perm_v: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pinocchio's velocity-like vector (size ``nv``) from ours: our joint i is its index ``perm_v[i]``."""
    out = np.zeros(nv)
    out[perm_v] = v
    return out


class ErrorLog:
    """``assert_close`` with named tolerances that also keeps each quantity's worst error; ``write()``
    puts them into the file named by the environment variable ``env`` (if set), for the README."""

    def __init__(self, env: str, title: str, abs_tol: float = 1e-9, rel_tol: float = 1e-12):
        self.env, self.title, self.abs_tol, self.rel_tol = env, title, abs_tol, rel_tol
        self.worst: dict[str, list[float]] = {}

    def assert_close(self, name: str, ours, ref, abs_tol: float | None = None, rel_tol: float | None = None):
        abs_tol = self.abs_tol if abs_tol is None else abs_tol
        rel_tol = self.rel_tol if rel_tol is None else rel_tol
        ours, ref = (np.asarray(x.detach().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
                     for x in (ours, ref))
        assert ours.shape == ref.shape, (name, ours.shape, ref.shape)
        assert np.all(np.isfinite(ours)), f"{name}: non-finite values {ours}"
        err = float(np.abs(ours - ref).max()) if ours.size else 0.0
        scale = max(1.0, float(np.abs(ref).max()) if ref.size else 0.0)
        worst = self.worst.setdefault(name, [0.0, 0.0])
        worst[0], worst[1] = max(worst[0], err), max(worst[1], err / scale)
        assert err <= abs_tol, f"{name}: max abs error {err:.3e} > {abs_tol:.0e}\nours={ours}\nref={ref}"
        assert err / scale <= rel_tol, f"{name}: normalised error {err / scale:.3e} > {rel_tol:.0e} (scale {scale:.3e})"

    def write(self) -> None:
        report = os.environ.get(self.env)
        if report:
            lines = [f"{k:34s} abs {v[0]:.2e}  normalised {v[1]:.2e}" for k, v in sorted(self.worst.items())]
            Path(report).write_text(f"{self.title}:\n" + "\n".join(lines) + "\n")


@contextlib.contextmanager
def forced_layout(layout: str):
    """Run the dynamics in one layout at every batch size: ``6d`` or ``component_first`` (both thresholds
    of ``dynamics._COMPONENT_FIRST_FROM`` moved to 1 or out of reach, for every device type)."""
    from fnn_torch import dynamics

    start = 1 if layout == "component_first" else 10**12
    table = {device: dict.fromkeys(algorithms, start) for device, algorithms in dynamics._COMPONENT_FIRST_FROM.items()}
    saved, dynamics._COMPONENT_FIRST_FROM = dynamics._COMPONENT_FIRST_FROM, table
    try:
        yield layout
    finally:
        dynamics._COMPONENT_FIRST_FROM = saved
