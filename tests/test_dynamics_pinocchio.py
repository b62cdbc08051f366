"""fnn_torch.model.dynamics against Pinocchio, built from the very same URDF file, in float64.

Robots: the three built-ins and random URDFs from :mod:`urdf_gen` (serial chains and two-armed
trees with unaligned revolute / continuous / prismatic joints, fixed joints, massless links, full
inertias and random actuator files, so armature is included everywhere).

Conventions bridged here:

* Joint order: both libraries number joints depth-first, but sibling order may differ, so every
  vector/matrix is mapped by joint name (``pin_model.getJointId(name)`` → ``idx_v`` / ``idx_q``).
* Configuration: Pinocchio's continuous joints (``JointModelRevoluteUnbounded*``) have nq = 2,
  q = (cos θ, sin θ); ours hold θ.
* ``pin.crba`` fills only the upper triangle of M; it is symmetrised before comparing.
* Armature: ours is ``G² J_m`` from the actuator YAML; it is copied into ``pin_model.armature``,
  which Pinocchio's rnea, crba, aba and nonLinearEffects (no q̈ term) all honour.
* Gravity: ours defaults to (0, 0, -9.81) m/s²; so does ``pin_model.gravity.linear`` (asserted).
  Both potential energies are V = -Σ m_i gᵀ c_i (moving bodies only; links fixed to the base
  belong to the universe in Pinocchio and are dropped by us, a constant either way).

Tolerance: absolute error <= 1e-9 and normalised error max|err| / max(1, max|ref|) <= 1e-12.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fnn_torch
from fnn_torch import dynamics as D

sys.path.insert(0, str(Path(__file__).parent))
from urdf_gen import (  # noqa: E402
    ErrorLog,
    forced_layout,
    pin_configuration,
    pin_tangent,
    random_actuators,
    random_chain_urdf,
    write_urdf,
)

ABS_TOL = 1e-9
REL_TOL = 1e-12
N_STATES = 4

# worst errors per quantity, written to $FNN_PIN_REPORT if set (for the README)
_LOG = ErrorLog("FNN_PIN_REPORT", "max errors vs pinocchio", ABS_TOL, REL_TOL)
assert_close = _LOG.assert_close


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    _LOG.write()


# ---------------------------------------------------------------------------------------------
# A robot and its Pinocchio twin
# ---------------------------------------------------------------------------------------------
@dataclass
class Twin:
    robot: fnn_torch.RobotModel
    model: pin.Model
    data: pin.Data
    perm_v: np.ndarray  # our joint i ↔ pinocchio velocity index perm_v[i]
    q_slices: list  # (idx_q, nq) per our joint
    joint_ids: list  # pinocchio JointIndex per our joint

    @property
    def n(self) -> int:
        return self.robot.dof

    def pin_q(self, q: np.ndarray) -> np.ndarray:
        return pin_configuration(self.model.nq, self.q_slices, q)

    def pin_v(self, v: np.ndarray) -> np.ndarray:
        return pin_tangent(self.model.nv, self.perm_v, v)

    def ours_v(self, v_pin: np.ndarray) -> np.ndarray:
        return np.asarray(v_pin)[self.perm_v]

    def ours_m(self, m_pin: np.ndarray) -> np.ndarray:
        return np.asarray(m_pin)[np.ix_(self.perm_v, self.perm_v)]

    def random_state(self, rng: np.random.Generator, batch=()):
        shape = (*batch, self.n)
        q = rng.uniform(-math.pi, math.pi, shape)
        prism = np.array(self.robot.is_prismatic)
        q[..., prism] = rng.uniform(-0.6, 0.6, shape)[..., prism]
        qd = rng.uniform(-2.0, 2.0, shape)
        qdd = rng.uniform(-4.0, 4.0, shape)
        return q, qd, qdd


def make_twin(urdf_path, gravity=(0.0, 0.0, -9.81)) -> Twin:
    robot = fnn_torch.load_robot(urdf_path, dtype=torch.float64, gravity=gravity)
    model = pin.buildModelFromUrdf(str(robot.source))
    # Pinocchio's default gravity is ours: 9.81 m/s² down z
    np.testing.assert_array_equal(model.gravity.linear, [0.0, 0.0, -9.81])
    np.testing.assert_array_equal(model.gravity.angular, [0.0, 0.0, 0.0])
    model.gravity.linear = np.array(gravity, dtype=np.float64)
    np.testing.assert_array_equal(robot.gravity.numpy(), model.gravity.linear)
    assert model.nv == robot.dof
    assert sorted(model.names[1:]) == sorted(robot.joint_names)
    joint_ids = [model.getJointId(name) for name in robot.joint_names]
    perm_v = np.array([model.joints[k].idx_v for k in joint_ids])
    q_slices = [(model.joints[k].idx_q, model.joints[k].nq) for k in joint_ids]
    for k, t in zip(joint_ids, robot.joint_types):
        assert model.joints[k].nv == 1
        assert model.joints[k].nq == (2 if t == "continuous" else 1), (model.joints[k].shortname(), t)
    model.armature[:] = 0.0
    model.armature[perm_v] = robot.armature.numpy()
    # every body's parent agrees (the trees are the same up to sibling order)
    for i, lam in enumerate(robot.parents):
        want = 0 if lam < 0 else joint_ids[lam]
        assert model.parents[joint_ids[i]] == want, (robot.joint_names[i], lam)
    return Twin(robot, model, model.createData(), perm_v, q_slices, joint_ids)


BUILTINS = list(fnn_torch.BUILTIN_ROBOTS)
# (seed, n_moving, tree, with actuator file)
RANDOM = [
    (0, 7, False, True),
    (1, 8, False, True),
    (2, 9, False, False),
    (3, 7, True, True),
    (4, 9, True, True),
    (5, 10, True, False),
]
CASES = [f"builtin-{b}" for b in BUILTINS] + [
    f"{'tree' if tree else 'chain'}-s{seed}-n{n}{'-act' if act else ''}" for seed, n, tree, act in RANDOM
]


def _case_path(case: str, tmp_dir: Path) -> Path:
    if case.startswith("builtin-"):
        return Path(fnn_torch.load_robot(case.removeprefix("builtin-")).source)
    seed, n, tree, act = RANDOM[CASES.index(case) - len(BUILTINS)]
    text = random_chain_urdf(seed, n, tree=tree)
    return write_urdf(tmp_dir, text, random_actuators(text, seed) if act else None)


@pytest.fixture(scope="module", params=CASES)
def twin(request, tmp_path_factory) -> Twin:
    t = make_twin(_case_path(request.param, tmp_path_factory.mktemp(request.param)))
    if "-act" in request.param or request.param == "builtin-puma560":
        assert float(t.robot.armature.max()) > 0  # the armature path is really exercised
    return t


def _states(twin: Twin, salt: int):
    rng = np.random.default_rng([salt, twin.n, len(twin.robot.name)])
    for _ in range(N_STATES):
        yield twin.random_state(rng)


T = torch.tensor  # float64 from float64 numpy


@pytest.fixture(autouse=True, scope="module", params=["6d", "component_first"])
def layout(request):
    """Every test runs with both layouts of the RNEA and the ABA: 6D (small batches) and
    component-first (from ``D._COMPONENT_FIRST_FROM`` samples on, per device type); forcing the
    thresholds makes small tests take either."""
    with forced_layout(request.param):
        yield request.param


# ---------------------------------------------------------------------------------------------
# Model facts
# ---------------------------------------------------------------------------------------------
def test_random_urdf_features(tmp_path):
    """The generated robots of RANDOM really contain what the comparison is meant to exercise."""
    assert random_chain_urdf(0, 7) == random_chain_urdf(0, 7)  # deterministic in the seed
    assert random_chain_urdf(0, 7) != random_chain_urdf(1, 7)
    seen = {"massless_body": False, "shoulder": False, "fixed_mid": False, "leaf": False, "armature": False}
    for seed, n, tree, act in RANDOM:
        text = random_chain_urdf(seed, n, tree=tree)
        path = write_urdf(tmp_path / str(seed), text, random_actuators(text, seed) if act else None)
        robot = fnn_torch.load_robot(path)
        assert robot.dof == n >= 7
        assert set(robot.joint_types) == {"revolute", "continuous", "prismatic"}
        assert text.count("<inertial>") < text.count("<link ")  # some links without <inertial>
        assert np.abs(robot.axis.numpy()).min() > 0.05  # no axis-aligned joint
        assert np.abs(robot.tree_rot.numpy() - np.eye(3)).max(axis=(-1, -2)).min() > 1e-3  # rotated origins
        massive = robot.mass.numpy() > 0
        assert np.abs(robot.inertia.numpy()[massive][:, [0, 0, 1], [1, 2, 2]]).min() > 0  # full inertias
        if tree:
            assert any(robot.parents.count(p) > 1 for p in set(robot.parents) if p >= 0)  # branches
        else:
            assert robot.parents == tuple(range(-1, robot.dof - 1))
        seen["massless_body"] |= not massive.all()
        seen["shoulder"] |= '<link name="shoulder' in text
        seen["fixed_mid"] |= '<link name="mid' in text
        seen["leaf"] |= '<link name="leaf' in text
        seen["armature"] |= bool(float(robot.armature.max()) > 0)
    assert all(seen.values()), seen


def test_model_matches(twin):
    """Total mass of the moving bodies, joint topology and gravity agree."""
    m_pin = sum(twin.model.inertias[k].mass for k in twin.joint_ids)
    assert_close("total_mass", float(twin.robot.mass.sum()), m_pin)
    for i, k in enumerate(twin.joint_ids):
        assert_close("body_mass", float(twin.robot.mass[i]), twin.model.inertias[k].mass)
        assert_close("body_com", twin.robot.com[i].numpy(), twin.model.inertias[k].lever)
        assert_close("body_inertia", twin.robot.inertia[i].numpy(), twin.model.inertias[k].inertia)
    np.testing.assert_array_equal(twin.robot.gravity.numpy(), [0.0, 0.0, -9.81])
    np.testing.assert_array_equal(twin.model.gravity.linear, [0.0, 0.0, -9.81])


# ---------------------------------------------------------------------------------------------
# Dynamics at random states
# ---------------------------------------------------------------------------------------------
def test_inverse_dynamics(twin):
    for q, qd, qdd in _states(twin, 1):
        tau = D.inverse_dynamics(twin.robot, T(q), T(qd), T(qdd)).numpy()
        ref = pin.rnea(twin.model, twin.data, twin.pin_q(q), twin.pin_v(qd), twin.pin_v(qdd))
        assert_close("inverse_dynamics", tau, twin.ours_v(ref))


def _pin_mass_matrix(twin: Twin, q: np.ndarray) -> np.ndarray:
    M = pin.crba(twin.model, twin.data, twin.pin_q(q)).copy()
    M = np.triu(M) + np.triu(M, 1).T  # pin.crba fills the upper triangle only
    return twin.ours_m(M)


def test_mass_matrix(twin):
    for q, _, _ in _states(twin, 2):
        M = D.mass_matrix(twin.robot, T(q)).numpy()
        ref = _pin_mass_matrix(twin, q)
        assert_close("mass_matrix", M, ref)
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0


@pytest.mark.parametrize("batch", [(), (1,), (3,), (2, 5)], ids=str)
def test_mass_matrix_times(twin, batch):
    """M(q) x without forming M, against Pinocchio's CRBA times x and its RNEA at rest minus gravity."""
    rng = np.random.default_rng([11, twin.n, len(batch)])
    q, _, x = twin.random_state(rng, batch)
    Mx = D.mass_matrix_times(twin.robot, T(q), T(x))
    assert tuple(Mx.shape) == (*batch, twin.n)
    Mx = Mx.numpy()
    zero = np.zeros(twin.model.nv)
    for idx in np.ndindex(*batch):
        assert_close("mass_matrix_times(crba)", Mx[idx], _pin_mass_matrix(twin, q[idx]) @ x[idx])
        pq = twin.pin_q(q[idx])
        ref = pin.rnea(twin.model, twin.data, pq, zero, twin.pin_v(x[idx])) - pin.computeGeneralizedGravity(
            twin.model, twin.data, pq)
        assert_close("mass_matrix_times(rnea)", Mx[idx], twin.ours_v(ref))


def test_gravity_torques(twin):
    for q, _, _ in _states(twin, 3):
        g = D.gravity_torques(twin.robot, T(q)).numpy()
        ref = pin.computeGeneralizedGravity(twin.model, twin.data, twin.pin_q(q))
        assert_close("gravity_torques", g, twin.ours_v(ref))


def test_bias_torques(twin):
    for q, qd, _ in _states(twin, 4):
        h = D.bias_torques(twin.robot, T(q), T(qd)).numpy()
        ref = pin.nonLinearEffects(twin.model, twin.data, twin.pin_q(q), twin.pin_v(qd))
        assert_close("bias_torques", h, twin.ours_v(ref))


@pytest.mark.parametrize("method", ["aba", "crba"])
def test_forward_dynamics(twin, method):
    rng = np.random.default_rng([5, twin.n])
    for q, qd, qdd in _states(twin, 5):
        tau = rng.uniform(-20.0, 20.0, twin.n)
        qdd_ours = D.forward_dynamics(twin.robot, T(q), T(qd), T(tau), method=method).numpy()
        ref = pin.aba(twin.model, twin.data, twin.pin_q(q), twin.pin_v(qd), twin.pin_v(tau))
        assert_close(f"forward_dynamics_{method}", qdd_ours, twin.ours_v(ref))
        # and the round trip through Pinocchio's inverse dynamics at a physically scaled q̈
        tau_id = pin.rnea(twin.model, twin.data, twin.pin_q(q), twin.pin_v(qd), twin.pin_v(qdd))
        back = D.forward_dynamics(twin.robot, T(q), T(qd), T(twin.ours_v(tau_id)), method=method).numpy()
        assert_close(f"forward_dynamics_{method}(rnea)", back, qdd, abs_tol=1e-9, rel_tol=1e-11)


def test_coriolis_matrix(twin):
    """Ours is the Christoffel-symbol C; Pinocchio's computeCoriolisMatrix gives the same matrix."""
    for q, qd, _ in _states(twin, 6):
        C = D.coriolis_matrix(twin.robot, T(q), T(qd)).numpy()
        ref = twin.ours_m(pin.computeCoriolisMatrix(twin.model, twin.data, twin.pin_q(q), twin.pin_v(qd)))
        assert_close("coriolis_matrix", C, ref)
        # C q̇ + G = h (Pinocchio's nonLinearEffects)
        h = twin.ours_v(pin.nonLinearEffects(twin.model, twin.data, twin.pin_q(q), twin.pin_v(qd)))
        g = twin.ours_v(pin.computeGeneralizedGravity(twin.model, twin.data, twin.pin_q(q)))
        assert_close("coriolis_matrix@qd", C @ qd, h - g)


def _pin_kinetic_energy(twin: Twin, q: np.ndarray, qd: np.ndarray) -> float:
    """Pinocchio's rigid-body kinetic energy plus the rotors' ½ Σ a_i q̇_i².

    Pinocchio 4.1's computeKineticEnergy means to add ½ Σ armature · joint_v², but
    JointModelRevoluteUnaligned::calc never sets ``joint_v`` (it stays 0), so the armature of
    unaligned revolute joints is silently dropped. We therefore take Pinocchio's energy with zero
    armature (pure rigid bodies, Σ ½ vᵢᵀ Iᵢ vᵢ) and add the rotor term ourselves; ours includes
    the armature (T = ½ q̇ᵀ M q̇ with M armature-augmented, checked separately below).
    """
    arm = twin.model.armature.copy()
    try:
        twin.model.armature[:] = 0.0
        data = twin.model.createData()
        rigid = pin.computeKineticEnergy(twin.model, data, twin.pin_q(q), twin.pin_v(qd))
    finally:
        twin.model.armature[:] = arm
    return rigid + 0.5 * float(twin.robot.armature.numpy() @ (qd * qd))


def test_kinetic_energy(twin):
    for q, qd, _ in _states(twin, 7):
        T_ours = float(D.kinetic_energy(twin.robot, T(q), T(qd)))
        assert_close("kinetic_energy", T_ours, _pin_kinetic_energy(twin, q, qd))
        assert_close("kinetic_energy(qMq)", T_ours, 0.5 * qd @ _pin_mass_matrix(twin, q) @ qd)


def test_potential_energy(twin):
    for q, _, _ in _states(twin, 8):
        V = float(D.potential_energy(twin.robot, T(q)))
        ref = pin.computePotentialEnergy(twin.model, twin.data, twin.pin_q(q))  # -Σ m gᵀ c, like ours
        assert_close("potential_energy", V, ref)


def test_forward_kinematics(twin):
    """Body frame i is joint i's frame (= its child link frame at q = 0), Pinocchio's oMi."""
    for q, _, _ in _states(twin, 9):
        Rw, pw = (x.numpy() for x in D.forward_kinematics(twin.robot, T(q)))
        pin.forwardKinematics(twin.model, twin.data, twin.pin_q(q))
        for i, k in enumerate(twin.joint_ids):
            assert_close("fk_position", pw[i], twin.data.oMi[k].translation)
            assert_close("fk_rotation", Rw[i], twin.data.oMi[k].rotation)


# ---------------------------------------------------------------------------------------------
# Batched call, element-wise against Pinocchio
# ---------------------------------------------------------------------------------------------
def test_batched(twin):
    rng = np.random.default_rng([10, twin.n])
    batch = (4, 3)
    q, qd, qdd = twin.random_state(rng, batch)
    tau_in = rng.uniform(-20.0, 20.0, (*batch, twin.n))
    r, tq, tqd, tqdd, ttau = twin.robot, T(q), T(qd), T(qdd), T(tau_in)
    out = {
        "tau": D.inverse_dynamics(r, tq, tqd, tqdd),
        "M": D.mass_matrix(r, tq),
        "Mx": D.mass_matrix_times(r, tq, tqdd),
        "g": D.gravity_torques(r, tq),
        "h": D.bias_torques(r, tq, tqd),
        "aba": D.forward_dynamics(r, tq, tqd, ttau, method="aba"),
        "crba": D.forward_dynamics(r, tq, tqd, ttau, method="crba"),
        "C": D.coriolis_matrix(r, tq, tqd),
        "T": D.kinetic_energy(r, tq, tqd),
        "V": D.potential_energy(r, tq),
    }
    Rw, pw = D.forward_kinematics(r, tq)
    n = twin.n
    expected_shapes = {"M": (*batch, n, n), "C": (*batch, n, n), "T": batch, "V": batch}
    for key, val in out.items():
        assert tuple(val.shape) == expected_shapes.get(key, (*batch, n)), key
    assert tuple(Rw.shape) == (*batch, n, 3, 3) and tuple(pw.shape) == (*batch, n, 3)
    out = {k: v.numpy() for k, v in out.items()}
    model, data = twin.model, twin.data
    for idx in np.ndindex(*batch):
        pq, pv, pa, pt = twin.pin_q(q[idx]), twin.pin_v(qd[idx]), twin.pin_v(qdd[idx]), twin.pin_v(tau_in[idx])
        assert_close("batched_inverse_dynamics", out["tau"][idx], twin.ours_v(pin.rnea(model, data, pq, pv, pa)))
        assert_close("batched_mass_matrix", out["M"][idx], _pin_mass_matrix(twin, q[idx]))
        assert_close("batched_mass_matrix_times", out["Mx"][idx], _pin_mass_matrix(twin, q[idx]) @ qdd[idx])
        assert_close("batched_gravity", out["g"][idx], twin.ours_v(pin.computeGeneralizedGravity(model, data, pq)))
        assert_close("batched_bias", out["h"][idx], twin.ours_v(pin.nonLinearEffects(model, data, pq, pv)))
        ref_qdd = twin.ours_v(pin.aba(model, data, pq, pv, pt))
        assert_close("batched_forward_dynamics_aba", out["aba"][idx], ref_qdd)
        assert_close("batched_forward_dynamics_crba", out["crba"][idx], ref_qdd)
        assert_close("batched_coriolis", out["C"][idx], twin.ours_m(pin.computeCoriolisMatrix(model, data, pq, pv)))
        assert_close("batched_kinetic_energy", out["T"][idx], _pin_kinetic_energy(twin, q[idx], qd[idx]))
        assert_close("batched_potential_energy", out["V"][idx], pin.computePotentialEnergy(model, data, pq))
        pin.forwardKinematics(model, data, pq)
        for i, k in enumerate(twin.joint_ids):
            assert_close("batched_fk_position", pw[idx][i].numpy(), data.oMi[k].translation)
            assert_close("batched_fk_rotation", Rw[idx][i].numpy(), data.oMi[k].rotation)


# ---------------------------------------------------------------------------------------------
# Non-default gravity, and more random robots by hypothesis
# ---------------------------------------------------------------------------------------------
def test_custom_gravity(tmp_path):
    """A tilted gravity vector passed to load_robot matches Pinocchio's model.gravity set alike."""
    text = random_chain_urdf(11, 8, tree=True)
    path = write_urdf(tmp_path, text, random_actuators(text, 11))
    gravity = (1.3, -2.1, -8.7)
    twin = make_twin(path, gravity=gravity)
    np.testing.assert_array_equal(twin.robot.gravity.numpy(), gravity)
    for q, qd, qdd in _states(twin, 12):
        pq, pv = twin.pin_q(q), twin.pin_v(qd)
        assert_close("gravity_custom_rnea", D.inverse_dynamics(twin.robot, T(q), T(qd), T(qdd)).numpy(),
                     twin.ours_v(pin.rnea(twin.model, twin.data, pq, pv, twin.pin_v(qdd))))
        assert_close("gravity_custom_G", D.gravity_torques(twin.robot, T(q)).numpy(),
                     twin.ours_v(pin.computeGeneralizedGravity(twin.model, twin.data, pq)))
        assert_close("gravity_custom_aba", D.forward_dynamics(twin.robot, T(q), T(qd), T(qdd)).numpy(),
                     twin.ours_v(pin.aba(twin.model, twin.data, pq, pv, twin.pin_v(qdd))))
        assert_close("gravity_custom_V", float(D.potential_energy(twin.robot, T(q))),
                     pin.computePotentialEnergy(twin.model, twin.data, pq))


@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(100, 10**6), n=st.integers(7, 10), tree=st.booleans(), act=st.booleans())
def test_random_robots_hypothesis(tmp_path, seed, n, tree, act):
    text = random_chain_urdf(seed, n, tree=tree)
    twin = make_twin(write_urdf(tmp_path / f"h{seed}_{n}_{int(tree)}_{int(act)}", text,
                                random_actuators(text, seed) if act else None))
    q, qd, qdd = twin.random_state(np.random.default_rng(seed))
    pq, pv, pa = twin.pin_q(q), twin.pin_v(qd), twin.pin_v(qdd)
    tau = D.inverse_dynamics(twin.robot, T(q), T(qd), T(qdd)).numpy()
    assert_close("hyp_inverse_dynamics", tau, twin.ours_v(pin.rnea(twin.model, twin.data, pq, pv, pa)))
    assert_close("hyp_mass_matrix", D.mass_matrix(twin.robot, T(q)).numpy(), _pin_mass_matrix(twin, q))
    ref = twin.ours_v(pin.aba(twin.model, twin.data, pq, pv, twin.pin_v(tau)))
    assert_close("hyp_forward_dynamics_aba", D.forward_dynamics(twin.robot, T(q), T(qd), T(tau)).numpy(), ref)
    assert_close("hyp_forward_dynamics_crba",
                 D.forward_dynamics(twin.robot, T(q), T(qd), T(tau), method="crba").numpy(), ref)
    assert_close("hyp_coriolis_matrix", D.coriolis_matrix(twin.robot, T(q), T(qd)).numpy(),
                 twin.ours_m(pin.computeCoriolisMatrix(twin.model, twin.data, pq, pv)))
