"""Actuators sized from the arm: a starting actuator YAML for a URDF that comes without one.

Without an actuator YAML the loader assumes gear ratio 1, no rotor inertia, no friction, no torque
limit and ``motor_constant`` 1 N m/V, so the Table 2 servo (V_c = 12 V) delivers at most 12 N m on
every joint: a 6-axis arm whose shoulder holds 60 N m of gravity falls under any controller.
:func:`size_actuators` sizes each joint from the arm's own rigid-body model (URDF masses,
COMs, inertias; no armature), and :func:`write_actuator_yaml` writes the result beside the URDF
with every value commented (unit and derivation). The command line is
``python -m fnn_torch.model.actuators arm.urdf [--out arm.yaml] [--margin 2] [--acceleration 10] [--force]``.

Worst cases over the configuration space
----------------------------------------
Joint ranges come from the URDF ``<limit>``; an unbounded side (continuous joints, or a joint
without bounds) is taken as ±π rad (revolute) or ±0.5 m (prismatic). Every joint's range is
sampled at once: a full grid (5 levels per joint for up to 6 joints, 2 up to 13 joints; at
most 15,625 points) plus ``samples`` scrambled-Sobol configurations; the 4 best configurations of
each joint are then refined by a batched compass search within the ranges (to ~1e-12 relative).
All of it is batched through :func:`fnn_torch.model.dynamics.gravity_torques` and
:func:`fnn_torch.model.dynamics.mass_matrix`, in float64:

* ``G_i = max_q |G_i(q)|`` (N m or N): the worst gravity torque on joint i;
* ``M_i = max_q M_ii(q)`` (kg m² or kg): the worst inertia seen by joint i, rigid bodies only.

The rules (each value below is what the YAML's comment says it is)
------------------------------------------------------------------
* ``rotor_inertia`` J_m = ρ M_i / G² with ρ = ``ARMATURE_FRACTION`` = 0.5: the reflected rotor
  inertia (armature, added to M_ii by the loader) is half the link inertia at its worst; geared
  industrial shoulders and elbows sit at 0.3–1 (PUMA 560: 0.78 kg m² on joint 1, 2.3 on joint 2).
* ``torque_limit`` τ_max = margin G_i + a_ref (1 + ρ) M_i: ``margin`` (default 2, at least 1)
  times the worst gravity torque, so the arm holds itself in any pose with (margin - 1) G_i left
  for payload, friction and disturbances, plus the torque that accelerates the worst inertia
  (armature included) at ``acceleration`` a_ref (default 10 rad/s², m/s² on prismatic joints,
  > 0): headroom for motion, and the whole limit of a joint that holds no gravity (a vertical
  base axis, a wrist roll whose load sits on its axis). Rounded up to 3 significant digits.
* ``voltage_limit`` V_c: the Table 2 servo's 12 V (``voltage_limit`` argument).
* ``motor_constant`` K_τ = τ_max / V_c, rounded up: the servo plant (eq. 9, ``τ = K_τ V``,
  ``|V| <= V_c``) delivers the torque limit at full voltage, so the servo saturates where the
  torque limit does, as in the PUMA 560 YAML. Its inner loop is then ``k_p = K_τ K_a K_p`` = 12 K_τ
  N m/rad, a holding error of ``G_i(q) / k_p`` <= 1/margin rad before an outer controller corrects it.
* ``gear_ratio`` G = ω_m / ω_max: a motor of rated speed ω_m = ``MOTOR_SPEED`` = 314 rad/s
  (3000 rpm) reaches the joint's URDF velocity limit ω_max (default π rad/s, or 0.5 m/s for a
  prismatic joint, where G is in rad/m: a 10 mm ball screw is 628 rad/m). Rounded to 3 digits.
  G enters the model only through the armature G² J_m; it is written so J_m is a motor-side value.
* ``coulomb`` F_c = ``FRICTION_FRACTION`` τ_max = 3 % of the torque limit; ``viscous``
  F_v = 3 % of the torque limit at the velocity limit, F_v = 0.03 τ_max / ω_max;
  ``static`` F_s = 1.5 F_c (Table 2: F_s / F_c = 3e-2 / 1.96e-2 = 1.53). Harmonic-drive and
  planetary joints lose a few percent of their rated torque to friction; 3 % keeps it visible in
  the plant without dominating it.

A payload (kg, point mass at the tool) can be included in the sizing (``payload``): size for the
heaviest load the arm is meant to carry. The URDF's own ``effort`` limit is not used for the
sizing; the YAML's comment names it and says when the sized limit exceeds it.
"""

from __future__ import annotations

import math
import numbers
import xml.etree.ElementTree as ET
from pathlib import Path

import torch
import yaml

from . import dynamics
from .robot import RobotModel, robot_from_urdf

__all__ = ["size_actuators", "write_actuator_yaml", "main", "MARGIN", "ACCELERATION", "VOLTAGE_LIMIT"]

MARGIN = 2.0  # torque limit / worst gravity torque
ACCELERATION = 10.0  # a_ref, rad/s² (m/s² for prismatic joints)
VOLTAGE_LIMIT = 12.0  # V_c, V (Table 2)
ARMATURE_FRACTION = 0.5  # ρ: G² J_m / max_q M_ii(q)
MOTOR_SPEED = 100 * math.pi  # ω_m, rad/s (3000 rpm): motor rated speed
FRICTION_FRACTION = 0.03  # Coulomb friction, and viscous friction at the velocity limit, / torque limit
STATIC_RATIO = 1.5  # F_s / F_c (Table 2: 3e-2 / 1.96e-2)
SAMPLES = 4096  # Sobol configurations on top of the grid
_UNBOUNDED = {"revolute": math.pi, "prismatic": 0.5}  # half range of an unbounded side, rad or m
_DEFAULT_VELOCITY = {"revolute": math.pi, "prismatic": 0.5}  # rad/s or m/s, when the URDF has none
_GRID_POINTS = 15625  # 5 levels on 6 joints
_REFINE_STARTS, _REFINE_ROUNDS = 4, 200  # per joint: best configurations refined; most compass-search rounds


# ---------------------------------------------------------------------------------------------
# Worst cases over the configuration space
# ---------------------------------------------------------------------------------------------
def _joint_ranges(robot: RobotModel) -> tuple[torch.Tensor, torch.Tensor]:
    """(lo, hi) (n,): URDF limits, an unbounded side replaced by ±π rad (revolute) or ±0.5 m (prismatic)."""
    half = torch.tensor([_UNBOUNDED["prismatic" if p else "revolute"] for p in robot.is_prismatic],
                        dtype=robot.dtype)
    lower, upper = robot.lower, robot.upper
    lo = torch.where(torch.isfinite(lower), lower, torch.minimum(-half, upper - 2 * half))
    hi = torch.where(torch.isfinite(upper), upper, torch.maximum(half, lower + 2 * half))
    return lo, hi


def _configurations(lo: torch.Tensor, hi: torch.Tensor, samples: int, seed: int) -> torch.Tensor:
    """A full grid over the joint ranges plus ``samples`` scrambled-Sobol configurations, (N, n)."""
    n = lo.shape[0]
    levels = min(5, int(math.floor(_GRID_POINTS ** (1.0 / n) + 1e-9)))  # 5 up to 6 joints, 2 up to 13, then none
    axes = [torch.linspace(float(a), float(b), levels, dtype=lo.dtype) for a, b in zip(lo, hi)]
    grid = torch.cartesian_prod(*axes).reshape(-1, n) if levels >= 2 else torch.empty(0, n, dtype=lo.dtype)
    sobol = torch.quasirandom.SobolEngine(n, scramble=True, seed=seed).draw(samples, dtype=lo.dtype)
    return torch.cat([grid, lo + (hi - lo) * sobol])  # (N, n)


def _refine(objective, q0: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched compass search: maximise ``objective`` (K, n) -> (K,) from each row of q0 (K, n), within [lo, hi].

    Each round evaluates the 2n neighbours q ± h e_j of every point in one call, moves to the best
    one that improves, and halves h where none does (steps from 1/8 of each range to 1e-7 of that):
    it climbs to the maximum the grid and Sobol samples landed near, to ~1e-12 relative.
    """
    K, n = q0.shape
    dirs = torch.cat([torch.eye(n, dtype=q0.dtype), -torch.eye(n, dtype=q0.dtype)]) * (hi - lo) / 8  # (2n, n)
    q, best = q0.clone(), objective(q0)
    h = torch.ones(K, dtype=q0.dtype)
    for _ in range(_REFINE_ROUNDS):
        cand = torch.minimum(torch.maximum(q[:, None, :] + h[:, None, None] * dirs, lo), hi)  # (K, 2n, n)
        value = objective(cand.reshape(K * 2 * n, n), repeat=2 * n).reshape(K, 2 * n)
        top, which = value.max(dim=1)
        better = top > best + 1e-12 * (1.0 + best.abs())  # a real gain, not rounding noise on a flat objective
        q = torch.where(better[:, None], cand[torch.arange(K), which], q)
        best = torch.where(better, top, best)
        h = torch.where(better, h, 0.5 * h)
        if bool((h < 1e-7).all()):
            break
    return best, q


@torch.no_grad()
def _worst(per_config, q: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """max_q of each column of ``per_config(q)`` (N, n) over the samples, then refined: (n,) values, (n, n) at."""
    n = q.shape[-1]
    values = per_config(q)  # (N, n)
    k = min(_REFINE_STARTS, q.shape[0])
    starts = values.topk(k, dim=0).indices.T.reshape(-1)  # (n k,): joint i's best k configurations
    joint = torch.arange(n).repeat_interleave(k)  # (n k,)

    def objective(x, repeat=1):  # column joint[r] of row r (each start's neighbours share its joint)
        return per_config(x)[torch.arange(x.shape[0]), joint.repeat_interleave(repeat)]

    best, at = _refine(objective, q[starts], lo, hi)
    best, slot = best.reshape(n, k).max(dim=1)
    return best, at.reshape(n, k, n)[torch.arange(n), slot]  # (n,), (n, n)


# ---------------------------------------------------------------------------------------------
# Rules
# ---------------------------------------------------------------------------------------------
def _round(x: float, digits: int, up: bool = False) -> float:
    """x to ``digits`` significant digits (up: never below x), as the float its shortest repr reads back as."""
    if x == 0:
        return 0.0
    step = 10.0 ** (math.floor(math.log10(abs(x))) - digits + 1)
    scaled = x / step
    value = (math.ceil(scaled - 1e-9) if up else round(scaled)) * step
    value = float(f"{value:.{digits}g}")
    return value if not up or value >= x else float(f"{value + step:.{digits}g}")


def _check_number(name: str, value, low: float, unit: str, allow_equal: bool = True) -> float:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value >= low if allow_equal else value > low)
    if not ok:
        rule = f"{'>=' if allow_equal else '>'} {low:g}"
        raise ValueError(f"{name} must be a finite number {rule}{' ' + unit if unit else ''}, got {value!r}")
    return float(value)


def size_actuators(robot: RobotModel, margin: float = MARGIN, acceleration: float = ACCELERATION,
                   voltage_limit: float = VOLTAGE_LIMIT, *, payload: float = 0.0, samples: int = SAMPLES,
                   seed: int = 0) -> dict:
    """Actuator values for every joint of ``robot``, sized from its rigid-body model (rules: module docstring).

    ``margin`` (>= 1): torque limit over the worst gravity torque; ``acceleration`` (rad/s², m/s²
    for prismatic joints, > 0): reference acceleration of the worst joint inertia;
    ``voltage_limit`` (V, > 0, finite): the servo's V_c, from which the motor constant follows;
    ``payload`` (kg): point mass at the tool during the sizing; ``samples``: Sobol configurations
    on top of the grid; ``seed``: their scrambling. The robot's own armature is ignored.

    Returns ``{"joints": {joint: {key: value}}, "basis": {joint: {...}}, "rules": {...}}``:
    ``joints`` is the ``joints`` mapping of an actuator YAML (the keys ``load_robot`` reads);
    ``basis`` holds what each joint was sized from: ``gravity`` (worst |G_i|, N m or N) and the
    configuration ``gravity_at`` (rad or m), ``inertia`` (worst M_ii, kg m² or kg) and
    ``inertia_at``, ``range`` (lo, hi) sampled, ``velocity`` used for G and F_v, ``effort`` (URDF,
    inf when none) and ``type``; ``rules`` the arguments and constants used.
    """
    if not isinstance(robot, RobotModel):
        raise ValueError(f"robot must be a RobotModel (see fnn_torch.load_robot), got {type(robot).__name__}")
    if robot.param_batch_shape != ():
        raise ValueError(f"size_actuators sizes one arm; robot {robot.name!r} has batched dynamic parameters "
                         f"of shape {tuple(robot.param_batch_shape)}")
    margin = _check_number("margin", margin, 1.0, "")
    acceleration = _check_number("acceleration", acceleration, 0.0, "rad/s²", allow_equal=False)
    voltage_limit = _check_number("voltage_limit", voltage_limit, 0.0, "V", allow_equal=False)
    payload = _check_number("payload", payload, 0.0, "kg")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be an integer >= 1, got {samples!r}")

    robot = robot.to(dtype=torch.float64, device="cpu")
    robot = robot.replace(armature=torch.zeros_like(robot.armature))  # rigid bodies only; ρ adds the armature
    if payload > 0:
        robot = robot.with_payload(payload)
    n = robot.dof
    lo, hi = _joint_ranges(robot)
    q = _configurations(lo, hi, samples, seed)
    gravity, gravity_at = _worst(lambda x: dynamics.gravity_torques(robot, x, check=False).abs(), q, lo, hi)
    inertia, inertia_at = _worst(
        lambda x: dynamics.mass_matrix(robot, x, check=False).diagonal(dim1=-2, dim2=-1), q, lo, hi)

    joints, basis = {}, {}
    for i, name in enumerate(robot.joint_names):
        kind = "prismatic" if robot.is_prismatic[i] else "revolute"
        g_i, m_i = float(gravity[i]), float(inertia[i])
        g_i = 0.0 if g_i <= 1e-9 * float(gravity.max()) else g_i  # rounding noise of an axis that holds no gravity
        if not m_i > 0:
            raise ValueError(f"joint {name!r} of robot {robot.name!r} moves no mass over its range: nothing to size "
                             "its actuator from (give its child link an <inertial>)")
        torque = margin * g_i + acceleration * (1.0 + ARMATURE_FRACTION) * m_i
        v_urdf = float(robot.velocity_limit[i])
        velocity = v_urdf if 0 < v_urdf < math.inf else _DEFAULT_VELOCITY[kind]
        torque_limit = _round(torque, 3, up=True)
        gear = _round(MOTOR_SPEED / velocity, 3)
        coulomb = _round(FRICTION_FRACTION * torque_limit, 3)
        joints[name] = {
            "torque_limit": torque_limit,
            "voltage_limit": float(voltage_limit),
            "motor_constant": _round(torque_limit / voltage_limit, 4, up=True),
            "gear_ratio": gear,
            "rotor_inertia": _round(ARMATURE_FRACTION * m_i / gear**2, 3),
            "viscous": _round(FRICTION_FRACTION * torque_limit / velocity, 3),
            "coulomb": coulomb,
            "static": _round(STATIC_RATIO * coulomb, 3),
        }
        basis[name] = {
            "type": robot.joint_types[i],
            "gravity": g_i,
            "gravity_at": gravity_at[i].tolist(),
            "inertia": m_i,
            "inertia_at": inertia_at[i].tolist(),
            "range": (float(lo[i]), float(hi[i])),
            "range_from_urdf": (bool(torch.isfinite(robot.lower[i])), bool(torch.isfinite(robot.upper[i]))),
            "velocity": velocity,
            "velocity_from_urdf": velocity == v_urdf,
            "effort": float(robot.effort_limit[i]) if float(robot.effort_limit[i]) > 0 else math.inf,
        }
    rules = {"margin": margin, "acceleration": acceleration, "voltage_limit": float(voltage_limit), "payload": payload,
             "armature_fraction": ARMATURE_FRACTION, "motor_speed": MOTOR_SPEED,
             "friction_fraction": FRICTION_FRACTION, "static_ratio": STATIC_RATIO,
             "configurations": int(q.shape[0]), "refined": n * min(_REFINE_STARTS, q.shape[0])}
    return {"joints": joints, "basis": basis, "rules": rules}


# ---------------------------------------------------------------------------------------------
# The YAML
# ---------------------------------------------------------------------------------------------
def _default_tool_link(urdf_text: str, joint_names: tuple[str, ...]) -> str:
    """The link ``load_robot`` takes as the tool when the YAML names none: the URDF's last link if it
    belongs to the last moving body of the depth-first walk, else that body's own link."""
    root = ET.fromstring(urdf_text)
    parent_joint = {j.find("child").get("link"): j for j in root.findall("joint") if j.find("child") is not None}
    last = [link.get("name") for link in root.findall("link")][-1]
    link = last
    while link in parent_joint and parent_joint[link].get("type") == "fixed":
        link = parent_joint[link].find("parent").get("link")
    if link in parent_joint and parent_joint[link].get("name") == joint_names[-1]:
        return last
    return next(child for child, j in parent_joint.items() if j.get("name") == joint_names[-1])


def _key(name: str) -> str:
    """A joint or link name as a YAML scalar that reads back as that string."""
    try:
        if yaml.safe_load(f"{name}: 0") == {name: 0}:
            return name
    except yaml.YAMLError:
        pass
    return '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _num(x: float) -> str:
    """The shortest text that reads back as x, as YAML 1.1 reads a float (a dot in the mantissa: 1.0e-06, not 1e-06)."""
    text = repr(float(x))
    mantissa, _, exponent = text.partition("e")
    if "." not in mantissa and mantissa.lstrip("-").isdigit():
        mantissa += ".0"
    return mantissa + ("e" + exponent if exponent else "")


def _q(values) -> str:
    return "(" + ", ".join(f"{v:.3g}" if abs(v) > 5e-4 else "0" for v in values) + ")"


def _joint_lines(name: str, values: dict, basis: dict, rules: dict) -> list[str]:
    prism = basis["type"] == "prismatic"
    tau, inertia, vel = ("N", "kg", "m/s") if prism else ("N m", "kg m^2", "rad/s")
    lo, hi = basis["range"]
    from_urdf = basis["range_from_urdf"]
    unbounded = "+-0.5 m" if prism else "+-pi"
    source = "URDF" if all(from_urdf) else f"unbounded: {unbounded}" if not any(from_urdf) else \
        f"URDF, the unbounded side {unbounded}"
    speed = f"{basis['velocity']:.4g} {vel} ({'URDF' if basis['velocity_from_urdf'] else 'default'} velocity limit)"
    effort = f", URDF effort {basis['effort']:.4g} {tau}" if math.isfinite(basis["effort"]) else ""
    a, rho, m_i, g_i = rules["acceleration"], rules["armature_fraction"], basis["inertia"], basis["gravity"]
    holds = f"worst |G| {g_i:.4g} {tau} at q = {_q(basis['gravity_at'])}" if g_i > 0 else "holds no gravity"
    G = values["gear_ratio"]
    pct = f"{100 * rules['friction_fraction']:.4g} %"
    rows = [
        ("torque_limit", f"{tau}: {rules['margin']:.4g} x {g_i:.4g} {tau} + {a:.4g} {vel}^2 x "
                         f"{(1 + rho) * m_i:.4g} {inertia} (max M_ii + armature), rounded up"),
        ("voltage_limit", "V: the servo's V_c (Table 2)"),
        ("motor_constant", f"K_tau, {tau} / V: torque_limit / voltage_limit, rounded up "
                           "(full torque at full voltage)"),
        ("gear_ratio", f"G, motor rad / joint {'m' if prism else 'rad'}: {rules['motor_speed']:.4g} rad/s "
                       f"(3000 rpm) / {speed}"),
        ("rotor_inertia", f"J_m, kg m^2 (motor side): armature G^2 J_m = {G**2 * values['rotor_inertia']:.4g} "
                          f"{inertia} = {rho:.4g} x max M_ii"),
        ("viscous", f"F_v, {'N s / m' if prism else 'N m s / rad'}: {pct} of torque_limit at "
                    f"{basis['velocity']:.4g} {vel}"),
        ("coulomb", f"F_c, {tau}: {pct} of torque_limit"),
        ("static", f"F_s, {tau}: {rules['static_ratio']:.4g} x coulomb (Table 2: F_s / F_c = 1.53)"),
    ]
    lines = [f"  # {name}: range [{lo:.4g}, {hi:.4g}] {'m' if prism else 'rad'} ({source}){effort}",
             f"  #   {holds}", f"  #   max M_ii {m_i:.4g} {inertia} at q = {_q(basis['inertia_at'])}"]
    if values["torque_limit"] > basis["effort"]:
        lines.append(f"  #   NOTE: torque_limit is above the URDF effort limit {basis['effort']:.4g} {tau}: "
                     "check the arm's rating")
    lines.append(f"  {_key(name)}:  # {basis['type']} joint")
    lines += [f"    {f'{key}: {_num(values[key])}':<23}  # {comment}" for key, comment in rows]
    return lines


def actuator_yaml(sized: dict, urdf_name: str, tool_link: str | None = None) -> str:
    """The text of an actuator YAML for the result of :func:`size_actuators` (every value commented)."""
    r = sized["rules"]
    lines = [
        f"# Actuators for {urdf_name}, sized from the arm's own model by python -m fnn_torch.model.actuators",
        f"# (rules: fnn_torch.model.sizing): margin {r['margin']:.4g}, reference acceleration {r['acceleration']:.4g} "
        f"rad/s^2, servo V_c {r['voltage_limit']:.4g} V,",
        f"# payload {r['payload']:.4g} kg at the tool; worst cases over {r['configurations']:,} configurations "
        f"of the joint ranges", f"# (grid + Sobol), the best {r['refined']} refined.",
        "# A starting point: replace any value with your motor and gearbox data where you have them.",
        "#   torque_limit   = margin x max_q |G_i(q)| + a_ref x (1 + rho) x max_q M_ii(q)   (rigid bodies + armature)",
        "#   motor_constant = torque_limit / voltage_limit: the servo plant (eq. 9) saturates at the torque limit",
        f"#   gear_ratio     = {r['motor_speed']:.4g} rad/s rated motor speed (3000 rpm) / joint velocity limit",
        f"#   rotor_inertia  = rho x max_q M_ii(q) / G^2, rho = {r['armature_fraction']:.4g} "
        "(armature G^2 J_m, added to M_ii)",
        f"#   coulomb = {r['friction_fraction']:.4g} x torque_limit, viscous = that at the velocity limit, "
        f"static = {r['static_ratio']:.4g} x coulomb",
    ]
    if tool_link:
        lines.append(f"tool_link: {_key(tool_link)}  # link where payloads attach (the loader's default, written out "
                     "to be changed)")
    lines.append("joints:  # joint-side values (N, m, kg on prismatic joints)")
    for name, values in sized["joints"].items():
        lines += _joint_lines(name, values, sized["basis"][name], r)
    return "\n".join(lines) + "\n"


def _is_xml_error(exc: BaseException) -> bool:
    return type(exc).__module__.split(".")[0] in ("lxml", "xml")


def write_actuator_yaml(urdf_path, out=None, *, margin: float = MARGIN, acceleration: float = ACCELERATION,
                        voltage_limit: float = VOLTAGE_LIMIT, payload: float = 0.0, samples: int = SAMPLES,
                        force: bool = False) -> Path:
    """Size the actuators of the arm in ``urdf_path`` and write them to ``out`` (default: the ``.yaml``
    beside the URDF, which ``load_robot`` reads); returns the path written.

    The URDF is read without any actuator YAML beside it (an old one may be what is being replaced).
    ``out`` must end in ``.yaml``; an existing file is refused unless ``force``. ValueError (one line)
    for a missing or unreadable URDF, a bad ``out`` or an existing file; other arguments as in
    :func:`size_actuators`.
    """
    urdf_path = Path(urdf_path).expanduser()
    if urdf_path.suffix.lower() != ".urdf" or not urdf_path.is_file():
        what = "is not a file" if urdf_path.exists() else "does not exist"
        raise ValueError(f"URDF {urdf_path} {what}" if urdf_path.suffix.lower() == ".urdf" else
                         f"{urdf_path}: give the path of an existing .urdf file")
    out = urdf_path.with_suffix(".yaml") if out is None else Path(out).expanduser()
    if out.suffix != ".yaml":
        raise ValueError(f"output {out} must end in .yaml (load_robot reads <urdf stem>.yaml beside the URDF)")
    if out.is_dir():
        raise ValueError(f"output {out} is a directory; give the path of the .yaml to write")
    if not out.parent.is_dir():
        raise ValueError(f"output {out}: directory {out.parent} does not exist")
    if out.exists() and not force:
        raise ValueError(f"output {out} already exists; pass --force (force=True) to overwrite it")
    try:
        text = urdf_path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"URDF {urdf_path}: cannot read it ({exc})") from None
    try:
        robot = robot_from_urdf(text, actuator_path=None, name=urdf_path.stem, source=str(urdf_path))
        tool_link = _default_tool_link(text, robot.joint_names)
    except Exception as exc:
        if not _is_xml_error(exc):
            raise
        raise ValueError(f"URDF {urdf_path}: not valid XML: {' '.join(str(exc).split())}") from None
    sized = size_actuators(robot, margin, acceleration, voltage_limit, payload=payload, samples=samples)
    out.write_text(actuator_yaml(sized, urdf_path.name, tool_link))
    return out


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    """``python -m fnn_torch.model.actuators arm.urdf [--out arm.yaml] [--margin M] [--acceleration A] [--force]``."""
    import argparse
    import sys

    class Parser(argparse.ArgumentParser):
        def error(self, message):  # one line, as every fnn_torch command
            self.exit(1, f"error: {message} (see --help)\n")

    parser = Parser(prog="python -m fnn_torch.model.actuators",
                    description="Write a starting actuator YAML for a URDF, sized from the arm's own model "
                                "(rules: fnn_torch.model.sizing).")
    parser.add_argument("urdf", help="the arm's .urdf file")
    parser.add_argument("--out", help="YAML to write (default: beside the URDF, same stem, which load_robot reads)")
    parser.add_argument("--margin", type=float, default=MARGIN, help=f"torque limit / worst gravity torque "
                        f"(default {MARGIN:g})")
    parser.add_argument("--acceleration", type=float, default=ACCELERATION, help="reference acceleration of the "
                        f"worst joint inertia, rad/s^2 (default {ACCELERATION:g})")
    parser.add_argument("--voltage-limit", type=float, default=VOLTAGE_LIMIT, help="servo V_c, V; motor constant "
                        f"= torque limit / V_c (default {VOLTAGE_LIMIT:g}, Table 2)")
    parser.add_argument("--payload", type=float, default=0.0, help="kg at the tool during the sizing (default 0)")
    parser.add_argument("--samples", type=int, default=SAMPLES, help=f"Sobol configurations on top of the grid "
                        f"(default {SAMPLES})")
    parser.add_argument("--force", action="store_true", help="overwrite an existing YAML")
    args = parser.parse_args(argv)
    try:
        path = write_actuator_yaml(args.urdf, args.out, margin=args.margin, acceleration=args.acceleration,
                                   voltage_limit=args.voltage_limit, payload=args.payload, samples=args.samples,
                                   force=args.force)
    except ValueError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"error: cannot write {exc.filename or args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(path.read_text(), end="", flush=True)
    print(f"wrote {path}", file=sys.stderr)
    return 0
