"""Mimic joints (URDF ``<mimic>``) modeled exactly, against Pinocchio's own mimic models.

Convention (``fnn_torch.model.robot``): a mimic joint follows its master, ``q_i = m q_master + o``; the
model's coordinates are the independent joints; the dynamics are the full tree's projected with
the constant Jacobian J of ``q_full = J q + o``: ``τ = Jᵀ τ_full``, ``M = Jᵀ M_full J``.

References:

* Pinocchio 4.1's mimic models, ``pin.buildModelFromUrdf(path, mimic=True)`` (``urdf_gen.PinTwin``):
  mimic joints are ``JointModelMimic`` with nq = nv = 0, so ``model.nv`` is our ``dof`` and
  ``pin.rnea``, ``pin.crba``, ``pin.computeGeneralizedGravity``, ``pin.nonLinearEffects`` give
  the reduced quantities directly. ``pin.aba`` refuses mimic models, so forward dynamics is
  compared with ``solve(pin.crba, τ - pin.nonLinearEffects)``. Pinocchio also refuses a mimic of a
  mimic ("Mimicking and mimicked configuration spaces have different sizes"): for the chain case
  its model is built from the same URDF with the chain resolved to the root master
  (``urdf_gen.resolve_mimic_chains``).
* Pinocchio's plain model of the same file (``mimic=False``: every joint independent), evaluated
  at ``J q + o`` and projected by hand: checks J and the projection without JointModelMimic.
* Identities: locking, C q̇ + G = bias, Ṁ - 2C skew, ∂V/∂q = G, gradcheck.

Robots: ``urdf_gen.shipped_arm_urdf`` arms (6-7 unaligned revolute / continuous / prismatic joints)
with a gripper whose fingers are revolute and prismatic mimic joints with multipliers != 1 and
offsets != 0 (one prismatic finger follows a revolute knuckle, one mimic is written before its
master), with and without actuator files, as shipped (encoding declaration, meshes, transmissions).

Tolerance: absolute error <= 1e-9 and normalised error max|err| / max(1, max|ref|) <= 1e-12.
"""

from __future__ import annotations

import math
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch

import fnn_torch
from fnn_torch import dynamics as D
from fnn_torch.model.robot import ActuatorFileWarning, load_robot, robot_from_urdf

sys.path.insert(0, str(Path(__file__).parent))
from urdf_gen import (  # noqa: E402
    ErrorLog,
    PinTwin,
    forced_layout,
    independent_joint_names,
    mimic_joints,
    moving_joint_names_any,
    random_actuators,
    resolve_mimic_chains,
    shipped_arm_urdf,
    write_urdf,
)

F64 = torch.float64
ABS_TOL, REL_TOL = 1e-9, 1e-12
# worst errors per quantity, written to $FNN_MIMIC_REPORT if set (for the README)
_LOG = ErrorLog("FNN_MIMIC_REPORT", "max errors vs pinocchio (mimic)", ABS_TOL, REL_TOL)
assert_close = _LOG.assert_close


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    _LOG.write()


def _load_quiet(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ActuatorFileWarning)
        return load_robot(path, **kw)


# ---------------------------------------------------------------------------------------------
# Robots and their Pinocchio twins
# ---------------------------------------------------------------------------------------------
CASES = {  # name: (seed, arm joints, mimic chain, actuator file)
    "arm6-act": (0, 6, False, True),
    "arm7": (1, 7, False, False),
    "arm7-chain-act": (2, 7, True, True),
}


@dataclass
class Twin:
    robot: fnn_torch.RobotModel
    pin: PinTwin
    path: Path
    text: str


def _actuators(text: str, seed: int) -> dict:
    """random_actuators for the independent joints (an entry for a mimic joint is ignored with a warning)."""
    spec = random_actuators(text, seed, p_missing=0.0)
    keep = set(independent_joint_names(text))
    return {"joints": {j: v for j, v in spec["joints"].items() if j in keep}}


def _make_twin(case: str, tmp_dir: Path) -> Twin:
    seed, n_arm, chain, act = CASES[case]
    text = shipped_arm_urdf(seed, n_arm, mimic_chain=chain)
    path = write_urdf(tmp_dir, text.encode("utf-8"), _actuators(text, seed) if act else None)
    robot = _load_quiet(path)
    pin_path = path
    if chain:  # Pinocchio refuses a mimic of a mimic: its model is the resolved URDF's
        pin_path = tmp_dir / "resolved" / path.name
        pin_path.parent.mkdir()
        pin_path.write_text(resolve_mimic_chains(text), encoding="utf-8")
    return Twin(robot, PinTwin(robot, pin_path), path, text)


@pytest.fixture(scope="module", params=tuple(CASES))
def twin(request, tmp_path_factory) -> Twin:
    t = _make_twin(request.param, tmp_path_factory.mktemp(request.param))
    if request.param.endswith("-act"):
        assert float(t.robot.armature.max()) > 0  # the armature path is exercised
    return t


@pytest.fixture(params=["6d", "component_first"])
def layout(request):
    """Both layouts of the full tree's RNEA (forced by the batch-size thresholds)."""
    with forced_layout(request.param):
        yield request.param


def _states(twin: Twin, salt: int, count: int = 4):
    rng = np.random.default_rng([salt, twin.robot.dof])
    for _ in range(count):
        yield twin.pin.random_state(rng)


T = torch.tensor  # float64 from float64 numpy


# ---------------------------------------------------------------------------------------------
# Model facts
# ---------------------------------------------------------------------------------------------
def test_model_has_independent_coordinates_and_the_full_tree(twin):
    robot, text = twin.robot, twin.text
    mimics = mimic_joints(text)
    assert robot.joint_names == tuple(independent_joint_names(text))  # the arm, then finger_joint, left_knuckle
    assert robot.dof == len(moving_joint_names_any(text)) - len(mimics)
    assert sorted(robot.body_joint_names) == sorted(moving_joint_names_any(text))
    assert robot.n_bodies == len(robot.body_joint_names) == len(robot.parents) == robot.mass.shape[-1]
    assert robot.armature.shape == (robot.n_bodies,) and robot.actuators.gear_ratio.shape == (robot.dof,)
    assert robot.lower.shape == robot.upper.shape == (robot.dof,)
    mim = robot.mimic
    J = mim.jacobian(robot.dof)
    assert J.shape == (robot.n_bodies, robot.dof) and (np.count_nonzero(J, axis=1) == 1).all()
    for b, jname in enumerate(mim.joints):
        master = robot.joint_names[mim.coordinate[b]]
        if jname in mimics and mimics[jname][0] == master:  # direct mimic: as written
            assert (mim.multiplier[b], mim.offset[b]) == mimics[jname][1:]
        elif jname not in mimics:
            assert master == jname and (mim.multiplier[b], mim.offset[b]) == (1.0, 0.0)
    # a mimic written before its master keeps the depth-first body order: the finger precedes its master
    assert mim.joints.index("right_finger_joint") < mim.joints.index("finger_joint")
    # Pinocchio agrees on the dimensions (PinTwin asserts masters, multipliers and offsets)
    assert twin.pin.model.nv == robot.dof and twin.pin.has_mimic
    assert "mimic=[" in repr(robot) and "right_finger_joint = -1.3 finger_joint + 0.01" in repr(robot)
    assert D.model_data(robot).mimic is not None


def test_mimic_free_robots_keep_the_plain_path():
    """No mimic: no Mimic, no projection in the model data, fingerprints as before mimic support."""
    before = {"one_link": "19bc692c45053919", "two_link": "fc27eee5b9687e27", "puma560": "5cf6c61863b426c7"}
    for name, params_hash in before.items():
        robot = load_robot(name)
        assert robot.mimic is None and D.model_data(robot).mimic is None
        assert robot.n_bodies == robot.dof and robot.body_joint_names == robot.joint_names
        assert robot.fingerprint()["params_hash"] == params_hash, name


# ---------------------------------------------------------------------------------------------
# Against Pinocchio's mimic models
# ---------------------------------------------------------------------------------------------
def test_rnea_crba_gravity_bias_vs_pinocchio(twin, layout):
    robot, p = twin.robot, twin.pin
    for q, qd, qdd in _states(twin, 1):
        assert_close("rnea", D.inverse_dynamics(robot, T(q), T(qd), T(qdd)), p.rnea(q, qd, qdd))
        M = p.crba(q)
        assert_close("crba", D.mass_matrix(robot, T(q)), M)
        assert_close("gravity", D.gravity_torques(robot, T(q)), p.gravity(q))
        assert_close("bias", D.bias_torques(robot, T(q), T(qd)), p.nle(q, qd))
        assert_close("mass_matrix_times", D.mass_matrix_times(robot, T(q), T(qdd)), M @ qdd)
        assert_close("kinetic_energy", D.kinetic_energy(robot, T(q), T(qd)), 0.5 * qd @ M @ qd)


@pytest.mark.parametrize("method", ["aba", "crba"])
def test_forward_dynamics_vs_pinocchio(twin, layout, method):
    """For a mimic robot both methods are the CRBA + Cholesky path (the tree's ABA does not apply)."""
    robot, p = twin.robot, twin.pin
    for q, qd, qdd in _states(twin, 2):
        tau = p.rnea(q, qd, qdd)
        ref = p.fd(q, qd, tau)
        assert_close("forward_dynamics", D.forward_dynamics(robot, T(q), T(qd), T(tau), method=method), ref)
        assert_close("forward_dynamics_inverts_rnea", ref, qdd, abs_tol=1e-8, rel_tol=1e-10)  # Pinocchio's own


def test_batched_states_vs_pinocchio(twin):
    robot, p = twin.robot, twin.pin
    rng = np.random.default_rng(3)
    q, qd, qdd = p.random_state(rng, batch=(3, 2))
    out = {"rnea": D.inverse_dynamics(robot, T(q), T(qd), T(qdd)), "crba": D.mass_matrix(robot, T(q)),
           "gravity": D.gravity_torques(robot, T(q)), "fd": D.forward_dynamics(robot, T(q), T(qd), T(qdd))}
    assert out["crba"].shape == (3, 2, robot.dof, robot.dof)
    for idx in np.ndindex(3, 2):
        assert_close("batched_rnea", out["rnea"][idx], p.rnea(q[idx], qd[idx], qdd[idx]))
        assert_close("batched_crba", out["crba"][idx], p.crba(q[idx]))
        assert_close("batched_gravity", out["gravity"][idx], p.gravity(q[idx]))
        assert_close("batched_forward_dynamics", out["fd"][idx], p.fd(q[idx], qd[idx], qdd[idx]))


def test_projection_of_pinocchios_plain_model(twin):
    """Pinocchio's model with every joint independent (mimic=False), at q_full = J q + o, projected
    by hand: τ = Jᵀ τ_full, M = Jᵀ M_full J (checks J and o without JointModelMimic)."""
    robot = twin.robot
    full = pin.buildModelFromUrdf(str(twin.path))  # mimic=False (and a chain needs no resolving)
    full.gravity.linear = robot.gravity.numpy()
    data = full.createData()
    mim = robot.mimic
    ids = [full.getJointId(j) for j in mim.joints]
    iv = np.array([full.joints[k].idx_v for k in ids])
    own = [mim.joints.index(j) for j in robot.joint_names]
    full.armature[:] = 0.0
    full.armature[iv] = robot.armature.numpy()
    J, o = mim.jacobian(robot.dof), np.array(mim.offset)
    for q, qd, qdd in _states(twin, 4, count=3):
        qf = np.zeros(full.nq)
        for b, k in enumerate(ids):
            iq, nq = full.joints[k].idx_q, full.joints[k].nq
            x = J[b] @ q + o[b]
            if nq == 1:
                qf[iq] = x
            else:
                qf[iq], qf[iq + 1] = math.cos(x), math.sin(x)
        vf, af = np.zeros(full.nv), np.zeros(full.nv)
        vf[iv], af[iv] = J @ qd, J @ qdd
        tau_full = pin.rnea(full, data, qf, vf, af)[iv]
        Mf = pin.crba(full, data, qf)
        Mf = (np.triu(Mf) + np.triu(Mf, 1).T)[np.ix_(iv, iv)]
        assert_close("projected_rnea", D.inverse_dynamics(robot, T(q), T(qd), T(qdd)), J.T @ tau_full)
        assert_close("projected_crba", D.mass_matrix(robot, T(q)), J.T @ Mf @ J)
        # each coordinate's own body carries multiplier 1 and offset 0
        assert (J[own] == np.eye(robot.dof)).all() and (o[own] == 0).all()


def test_chain_resolves_to_root_master(tmp_path):
    """A mimic of a mimic follows the root master, q_a = m_a (m_b q_c + o_b) + o_a: the same model
    as the URDF with the chain resolved by hand (which the Pinocchio comparisons above use)."""
    twin = _make_twin("arm7-chain-act", tmp_path / "chain")
    robot = twin.robot
    mim = robot.mimic
    b = mim.joints.index("right_inner_joint")
    assert robot.joint_names[mim.coordinate[b]] == "left_knuckle_joint"
    assert mim.multiplier[b] == 0.5 * -0.8 and mim.offset[b] == 0.5 * 0.05 + -0.02
    path = write_urdf(tmp_path, resolve_mimic_chains(twin.text), name=twin.path.stem)
    if twin.path.with_suffix(".yaml").exists():  # the same actuators
        path.with_suffix(".yaml").write_bytes(twin.path.with_suffix(".yaml").read_bytes())
    resolved = _load_quiet(path)
    assert resolved.mimic == mim and resolved.fingerprint() == robot.fingerprint()


# ---------------------------------------------------------------------------------------------
# What the URDF says, and errors
# ---------------------------------------------------------------------------------------------
def test_mimic_on_a_fixed_joint_is_ignored(tmp_path):
    with_mimic, without = (shipped_arm_urdf(5, 6, fixed_mimic=flag) for flag in (True, False))
    assert "<mimic" in with_mimic.split('name="fixed')[1].split("</joint>")[0]  # the flange's fixed joint
    a = _load_quiet(write_urdf(tmp_path / "a", with_mimic.encode()))
    b = _load_quiet(write_urdf(tmp_path / "b", without.encode()))
    assert a.fingerprint() == b.fingerprint() and a.mimic == b.mimic


def _mimic_urdf(*mimics: str) -> str:
    """Base → j1 (revolute) → a; a → m1, m2 (revolute) with the given <mimic> elements."""
    link = lambda n: (f'<link name="{n}"><inertial><origin xyz="0 0 0.1"/><mass value="1"/>'  # noqa: E731
                      '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>')
    joint = lambda n, p, c, extra="", t="revolute": (  # noqa: E731
        f'<joint name="{n}" type="{t}"><parent link="{p}"/><child link="{c}"/><origin xyz="0 0 0.2"/>'
        f'<axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>{extra}</joint>')
    extras = list(mimics) + [""] * (2 - len(mimics))
    return ('<?xml version="1.0" encoding="utf-8"?><robot name="mim"><link name="base"/>' + link("a") + link("b")
            + link("c") + link("d") + joint("j1", "base", "a") + joint("m1", "a", "b", extras[0])
            + joint("m2", "a", "c", extras[1]) + joint("jf", "a", "d", t="fixed") + "</robot>")


BAD_MIMIC = {
    "missing_master": (_mimic_urdf('<mimic joint="ghost" multiplier="2"/>'),
                       r"joint 'm1' mimics joint 'ghost', which is not in the URDF"),
    "fixed_master": (_mimic_urdf('<mimic joint="jf"/>'), r"joint 'm1' mimics joint 'jf', which is fixed"),
    "self": (_mimic_urdf('<mimic joint="m1"/>'), r"mimic joints form a cycle: m1 -> m1"),
    "cycle": (_mimic_urdf('<mimic joint="m2"/>', '<mimic joint="m1"/>'),
              r"mimic joints form a cycle: m1 -> m2 -> m1"),
    "nan_multiplier": (_mimic_urdf('<mimic joint="j1" multiplier="nan"/>'),
                       r"joint 'm1' mimic multiplier = nan; must be finite"),
    "inf_offset": (_mimic_urdf('<mimic joint="j1" offset="inf"/>'), r"joint 'm1' mimic offset = inf; must be finite"),
    "no_master_name": (_mimic_urdf('<mimic multiplier="2"/>'), r"joint\[@name='m1'\]/mimic.*joint"),
    "two_mimics": (_mimic_urdf('<mimic joint="j1"/><mimic joint="m2"/>'), r"joint 'm1' has more than one <mimic>"),
}


@pytest.mark.parametrize("case", tuple(BAD_MIMIC))
def test_bad_mimic_raises_one_line_naming_file_and_joint(case, tmp_path):
    text, msg = BAD_MIMIC[case]
    path = tmp_path / f"{case}.urdf"
    path.write_bytes(text.encode("utf-8"))
    with pytest.raises(ValueError, match=msg) as info:
        _load_quiet(path)
    assert str(info.value).startswith(f"URDF {path}: ") and "\n" not in str(info.value)
    with pytest.raises(ValueError, match=msg) as info:
        robot_from_urdf(text)
    assert str(info.value).startswith("URDF (text): ")


def test_mimic_defaults_and_multiplier_zero():
    """multiplier 1 and offset 0 by default; multiplier 0 welds the follower at its offset."""
    r = robot_from_urdf(_mimic_urdf('<mimic joint="j1"/>', '<mimic joint="j1" multiplier="0" offset="0.3"/>'))
    assert r.joint_names == ("j1",) and r.mimic.multiplier == (1.0, 1.0, 0.0) and r.mimic.offset == (0.0, 0.0, 0.3)
    poses = [D.forward_kinematics(r, torch.tensor([x], dtype=F64)) for x in (-0.5, 0.4)]
    relative = [R[0].mT @ R[2] for R, _ in poses]  # body m2 in body j1: welded at q = 0.3
    torch.testing.assert_close(relative[0], relative[1], rtol=0, atol=1e-15)
    for R, _ in poses:  # body m1 turns in body j1 as j1 turns in the base (same axis, no rpy): one for one
        torch.testing.assert_close(R[0].mT @ R[1], R[0], rtol=0, atol=1e-15)


def test_fingerprint_changes_with_mimic_structure():
    base = _mimic_urdf('<mimic joint="j1" multiplier="2" offset="0.1"/>')
    hashes = {robot_from_urdf(t).fingerprint()["params_hash"] for t in (
        base, base.replace('multiplier="2"', 'multiplier="2.5"'), base.replace('offset="0.1"', 'offset="0.2"'))}
    assert len(hashes) == 3
    m1_free = robot_from_urdf(_mimic_urdf())
    assert m1_free.dof == 3 and m1_free.mimic is None


def test_actuator_entries_for_mimic_joints_are_ignored(tmp_path):
    text = _mimic_urdf('<mimic joint="j1" multiplier="-1.5" offset="0.2"/>')
    path = write_urdf(tmp_path, text.encode(), {"j1": {"gear_ratio": 10.0, "rotor_inertia": 1e-3},
                                                "m1": {"gear_ratio": 50.0, "rotor_inertia": 1.0}})
    with pytest.warns(UserWarning, match=r"entries of mimic joint\(s\) \['m1'\] ignored \('m1' follows 'j1'\)"):
        robot = load_robot(path)
    assert robot.joint_names == ("j1", "m2")
    body = dict(zip(robot.body_joint_names, robot.armature.tolist()))
    assert body == {"j1": pytest.approx(0.1, rel=1e-15), "m1": 0.0, "m2": 0.0}
    assert robot.actuators.gear_ratio.tolist() == [10.0, 1.0]
    # armature of the master enters M once: M = Jᵀ (M_tree + diag(a)) J
    q = torch.tensor([0.3, -0.2], dtype=F64)
    bare = robot.replace(armature=torch.zeros_like(robot.armature))
    diff = D.mass_matrix(robot, q) - D.mass_matrix(bare, q)
    torch.testing.assert_close(diff, torch.tensor([[0.1, 0.0], [0.0, 0.0]], dtype=F64), rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# Locking
# ---------------------------------------------------------------------------------------------
def _check_locked(robot, locked_model, locked: dict, rng) -> None:
    """Welding joints is constraining them: the free joints' τ, M and G are the original model's at
    the locked positions with zero velocity and acceleration there."""
    free = [k for k, j in enumerate(robot.joint_names) if j not in locked]
    assert locked_model.joint_names == tuple(robot.joint_names[k] for k in free)
    for _ in range(3):
        qr = rng.uniform(-0.3, 0.3, len(free))
        qdr, qddr = rng.uniform(-1, 1, len(free)), rng.uniform(-1, 1, len(free))
        q, qd, qdd = (np.zeros(robot.dof) for _ in range(3))
        q[[robot.joint_names.index(j) for j in locked]] = list(locked.values())
        q[free], qd[free], qdd[free] = qr, qdr, qddr
        tau = D.inverse_dynamics(robot, T(q), T(qd), T(qdd))[free]
        assert_close("locked_rnea", D.inverse_dynamics(locked_model, T(qr), T(qdr), T(qddr)), tau)
        assert_close("locked_crba", D.mass_matrix(locked_model, T(qr)), D.mass_matrix(robot, T(q))[free][:, free])
        assert_close("locked_gravity", D.gravity_torques(locked_model, T(qr)), D.gravity_torques(robot, T(q))[free])


def test_lock_master_welds_its_mimic_joints(twin):
    robot, rng = twin.robot, np.random.default_rng(7)
    one = robot.lock_joints({"finger_joint": 0.012})  # its right finger is welded at -1.3 * 0.012 + 0.01
    assert "right_finger_joint" not in one.body_joint_names and one.mimic is not None
    _check_locked(robot, one, {"finger_joint": 0.012}, rng)
    both = robot.lock_joints({"finger_joint": 0.012, "left_knuckle_joint": -0.2, "joint1": 0.5})
    assert both.mimic is None and D.model_data(both).mimic is None  # no mimic body left: the plain path
    assert both.n_bodies == both.dof == robot.dof - 3
    _check_locked(robot, both, {"finger_joint": 0.012, "left_knuckle_joint": -0.2, "joint1": 0.5}, rng)
    # the plain model agrees with Pinocchio's ABA too (ours: the tree's ABA again)
    q, qd, tau = (T(x) for x in np.random.default_rng(8).uniform(-0.3, 0.3, (3, both.dof)))
    torch.testing.assert_close(D.forward_dynamics(both, q, qd, tau, method="aba"),
                               D.forward_dynamics(both, q, qd, tau, method="crba"), rtol=1e-10, atol=1e-10)


def test_locking_a_mimic_joint_names_its_master(twin):
    with pytest.raises(ValueError, match=r"cannot lock mimic joint\(s\) \['right_knuckle_joint'\] of robot "
                                         r".*'right_knuckle_joint' follows 'left_knuckle_joint'.*lock the master"):
        twin.robot.lock_joints({"right_knuckle_joint": 0.1})


# ---------------------------------------------------------------------------------------------
# Identities, gradients, dtypes, simulation
# ---------------------------------------------------------------------------------------------
def test_identities(twin):
    robot = twin.robot
    q, qd, _ = twin.pin.random_state(np.random.default_rng(9))
    q, qd = T(q), T(qd)
    C = D.coriolis_matrix(robot, q, qd)
    assert_close("coriolis_bias", C @ qd + D.gravity_torques(robot, q), D.bias_torques(robot, q, qd))
    Mdot = torch.func.jvp(lambda x: D.mass_matrix(robot, x), (q,), (qd,))[1]
    S = Mdot - 2 * C
    assert_close("mdot_minus_2c_skew", S + S.mT, torch.zeros_like(S))
    qg = q.clone().requires_grad_(True)
    (dV,) = torch.autograd.grad(D.potential_energy(robot, qg), qg)  # ∂V/∂q = G(q)
    assert_close("potential_gradient_gravity", dV, D.gravity_torques(robot, q))
    Rw, pw = D.forward_kinematics(robot, q)
    assert Rw.shape == (robot.n_bodies, 3, 3) and pw.shape == (robot.n_bodies, 3)


def test_gradcheck_and_float32():
    robot = robot_from_urdf(_mimic_urdf('<mimic joint="j1" multiplier="-1.5" offset="0.2"/>'))
    robot = robot.replace(armature=torch.tensor([0.01, 0.0, 0.02], dtype=F64))
    rng = np.random.default_rng(10)
    q, qd, qdd = (T(x).requires_grad_(True) for x in rng.uniform(-1, 1, (3, robot.dof)))
    mass = robot.mass.clone().requires_grad_(True)
    inv = lambda q, qd, qdd, m: D.inverse_dynamics(robot.replace(mass=m), q, qd, qdd)  # noqa: E731
    assert torch.autograd.gradcheck(inv, (q, qd, qdd, mass), eps=1e-6, atol=1e-6, rtol=1e-5)
    fwd = lambda q, qd, tau, m: D.forward_dynamics(robot.replace(mass=m), q, qd, tau)  # noqa: E731
    assert torch.autograd.gradcheck(fwd, (q, qd, qdd, mass), eps=1e-6, atol=1e-5, rtol=1e-4)
    r32 = robot.to(dtype=torch.float32)
    out32 = D.forward_dynamics(r32, *(x.detach().float() for x in (q, qd, qdd)))
    out64 = D.forward_dynamics(robot, q.detach(), qd.detach(), qdd.detach())
    torch.testing.assert_close(out32.double(), out64, rtol=1e-4, atol=1e-4)


def test_singular_mimic_mass_matrix_is_reported_for_either_method():
    robot = robot_from_urdf(_mimic_urdf('<mimic joint="j1"/>'))
    massless = robot.replace(mass=torch.zeros_like(robot.mass), inertia=torch.zeros_like(robot.inertia))
    z = torch.zeros(robot.dof, dtype=F64)
    for method in ("aba", "crba"):
        with pytest.raises(torch.linalg.LinAlgError, match=rf"method='{method}'.*not positive definite"):
            D.forward_dynamics(massless, z, z, z, method=method)


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_simulate_a_mimic_robot(twin):
    """The rollout sees the independent joints only (plant and controller need nothing else)."""
    robot = twin.robot
    plant = fnn_torch.Plant(robot=robot)
    ctrl = fnn_torch.ComputedTorque(robot, kp=100.0, ki=10.0, dt=0.002)
    t = torch.arange(20, dtype=F64) * 0.002
    ref = fnn_torch.sim.reference.sine(t, batch=2, dof=robot.dof, amplitude=0.01, omega=1.0)
    traj = fnn_torch.simulate(plant, ctrl, ref, dt=0.001, control_dt=0.002)
    assert traj.q.shape == (20, 2, robot.dof) and bool(torch.isfinite(traj.q).all())
    assert float((traj.q - ref.q).abs().max()) < 1e-4  # computed torque on the exact model tracks


def test_randomized_plants_of_a_mimic_robot_equal_each_arm_alone(tmp_path):
    """randomize_plant batches the full tree's bodies (more than the independent joints): each element's
    dynamics equal the same arm built alone with its scaled inertia and payload."""
    path = tmp_path / "gripper_arm.urdf"
    path.write_text(shipped_arm_urdf(5, 4))
    robot = _load_quiet(path)
    assert robot.n_bodies > robot.dof
    plant = fnn_torch.make_plant(robot, mode="torque")
    scales, payloads = torch.tensor([0.8, 1.0, 1.3], dtype=torch.float64), torch.tensor([0.0, 0.5, 1.0],
                                                                                        dtype=torch.float64)
    batched = fnn_torch.randomize_plant(plant, 3, values={"inertia_scale": scales, "payload": payloads})
    q = torch.linspace(-0.4, 0.5, robot.dof, dtype=torch.float64)
    qd, qdd = 0.3 * q.flip(0), 0.7 * q
    tau = D.inverse_dynamics(batched.robot, q.expand(3, -1), qd.expand(3, -1), qdd.expand(3, -1))
    for b in range(3):
        alone = robot.replace(mass=robot.mass * scales[b], inertia=robot.inertia * scales[b])
        alone = alone.with_payload(float(payloads[b]))
        torch.testing.assert_close(tau[b], D.inverse_dynamics(alone, q, qd, qdd), rtol=1e-13, atol=1e-13)
