"""Rigid-body dynamics of :mod:`fnn_torch.model.dynamics`: closed forms, identities, batching, dtypes,
batched parameters, gradients and input validation.

Robots: the built-in ``two_link`` (closed forms in its URDF header) and ``puma560``, plus a small
branching ``tree`` robot written inline below, which exercises what the built-ins do not:
prismatic and continuous joints, oblique axes, rotated joint origins, a body with two children,
a fixed joint inside the chain and full (off-diagonal) inertia tensors.
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import itertools
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fnn_torch import dynamics as D
from fnn_torch import load_robot, robot_from_urdf

sys.path.insert(0, str(Path(__file__).parent))
from urdf_gen import forced_layout  # noqa: E402

F64 = torch.float64

TREE_URDF = """<?xml version="1.0"?>
<robot name="tree">
  <link name="base"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="a"/>
    <origin xyz="0.05 -0.02 0.3" rpy="0.1 -0.2 0.3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="50" velocity="3"/>
  </joint>
  <link name="a">
    <inertial>
      <origin xyz="0.02 0.01 0.1" rpy="0.3 0.1 -0.2"/>
      <mass value="2.0"/>
      <inertia ixx="0.03" ixy="0.002" ixz="-0.001" iyy="0.025" iyz="0.003" izz="0.02"/>
    </inertial>
  </link>
  <joint name="j2" type="prismatic">
    <parent link="a"/><child link="b"/>
    <origin xyz="0.1 0 0.2" rpy="0 0.4 0"/>
    <axis xyz="1 1 0"/>
    <limit lower="-0.3" upper="0.3" effort="100" velocity="1"/>
  </joint>
  <link name="b">
    <inertial>
      <origin xyz="0.05 -0.03 0.02" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.01" ixy="-0.001" ixz="0.0005" iyy="0.012" iyz="0" izz="0.008"/>
    </inertial>
  </link>
  <joint name="j3" type="continuous">
    <parent link="a"/><child link="c"/>
    <origin xyz="-0.1 0.05 0.25" rpy="-0.5 0 0.2"/>
    <axis xyz="0 1 0"/>
  </joint>
  <link name="c">
    <inertial>
      <origin xyz="0 0.15 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.004"/>
    </inertial>
  </link>
  <joint name="c_to_d" type="fixed">
    <parent link="c"/><child link="d"/>
    <origin xyz="0 0.3 0" rpy="0 0.3 0"/>
  </joint>
  <link name="d">
    <inertial>
      <origin xyz="0.01 0 0.02" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <joint name="j4" type="revolute">
    <parent link="d"/><child link="e"/>
    <origin xyz="0 0.05 0" rpy="0 0 0"/>
    <axis xyz="0.6 0 0.8"/>
    <limit lower="-2" upper="2" effort="10" velocity="5"/>
  </joint>
  <link name="e">
    <inertial>
      <origin xyz="0 0.1 0.03" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.002" ixy="0.0002" ixz="0" iyy="0.0006" iyz="0" izz="0.002"/>
    </inertial>
  </link>
</robot>
"""

ROBOT_NAMES = ("two_link", "puma560", "tree")


@pytest.fixture(autouse=True, scope="module", params=["6d", "component_first"])
def layout(request):
    """Every test runs with both layouts of the RNEA and the ABA: 6D (small batches) and
    component-first (from ``D._COMPONENT_FIRST_FROM`` samples on, per device type); forcing the
    thresholds makes small tests take either."""
    with forced_layout(request.param):
        yield request.param


@functools.lru_cache(maxsize=None)
def robot64(name: str):
    if name == "tree":
        r = robot_from_urdf(TREE_URDF, name="tree")
        return r.replace(armature=torch.tensor([0.05, 0.0, 0.02, 0.01], dtype=F64))  # some rotor inertia too
    return load_robot(name)


def rand_state(robot, batch=(), seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    n = robot.dof
    q = (torch.rand(*batch, n, generator=g, dtype=F64) * 2 - 1) * math.pi
    qd = (torch.rand(*batch, n, generator=g, dtype=F64) * 2 - 1) * 3.0
    qdd = (torch.rand(*batch, n, generator=g, dtype=F64) * 2 - 1) * 10.0
    if robot.dof == 4:  # tree robot: keep the prismatic joint within +-0.3 m
        q[..., 1] *= 0.3 / math.pi
    return q.to(dtype), qd.to(dtype), qdd.to(dtype)


def close(a, b, rtol=1e-10, atol=1e-10, msg=""):
    """|a - b| <= atol + rtol * max|b| (scale-aware, so that large torques do not need a loose atol)."""
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    assert a.shape == b.shape, (msg, a.shape, b.shape)
    scale = float(b.abs().max()) if b.numel() else 0.0
    err = float((a - b).abs().max()) if b.numel() else 0.0
    assert err <= atol + rtol * scale, f"{msg}: max error {err:.3e} (scale {scale:.3e})\n{a}\nvs\n{b}"


# ---------------------------------------------------------------------------------------------
# Closed form of the two-link arm (URDF header of two_link.urdf)
# ---------------------------------------------------------------------------------------------
M1 = M2 = 1.0
L1 = L2 = 0.5
LC1, LC2 = L1 / 2, L2 / 2
I1, I2 = M1 * L1**2 / 12, M2 * L2**2 / 12
G0 = 9.81


def closed_form(q, qd):
    c1, c2, s2, c12 = torch.cos(q[..., 0]), torch.cos(q[..., 1]), torch.sin(q[..., 1]), torch.cos(q[..., 0] + q[..., 1])
    m11 = I1 + I2 + M1 * LC1**2 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2)
    m12 = I2 + M2 * (LC2**2 + L1 * LC2 * c2)
    m22 = (I2 + M2 * LC2**2) * torch.ones_like(c2)
    M = torch.stack([torch.stack([m11, m12], -1), torch.stack([m12, m22], -1)], -2)
    h = M2 * L1 * LC2 * s2
    qd1, qd2 = qd[..., 0], qd[..., 1]
    Cqd = torch.stack([-h * (2 * qd1 * qd2 + qd2**2), h * qd1**2], -1)
    # Christoffel-symbol Coriolis matrix, C_ij = sum_k Gamma_ijk qd_k
    C = torch.stack(
        [torch.stack([-h * qd2, -h * (qd1 + qd2)], -1), torch.stack([h * qd1, torch.zeros_like(h)], -1)], -2
    )
    G = torch.stack([(M1 * LC1 + M2 * L1) * G0 * c1 + M2 * LC2 * G0 * c12, M2 * LC2 * G0 * c12], -1)
    return M, Cqd, C, G


@pytest.mark.parametrize("seed", range(5))
def test_two_link_closed_form(seed):
    robot = robot64("two_link")
    q, qd, qdd = rand_state(robot, (16,), seed=seed)
    M, Cqd, C, G = closed_form(q, qd)
    tol = dict(rtol=0, atol=1e-12)
    close(D.mass_matrix(robot, q), M, msg="M", **tol)
    close(D.gravity_torques(robot, q), G, msg="G", **tol)
    close(D.bias_torques(robot, q, qd), Cqd + G, msg="C qd + G", **tol)
    close(D.bias_torques(robot, q, qd) - D.gravity_torques(robot, q), Cqd, msg="C qd", **tol)
    close(D.coriolis_matrix(robot, q, qd), C, msg="Christoffel C", **tol)
    tau = (M @ qdd.unsqueeze(-1)).squeeze(-1) + Cqd + G
    close(D.inverse_dynamics(robot, q, qd, qdd), tau, rtol=0, atol=1e-11, msg="tau")
    # energies: T = 1/2 qd' M qd, V = m g z of the two COMs (base at z = 0)
    T = 0.5 * (qd.unsqueeze(-2) @ M @ qd.unsqueeze(-1)).squeeze(-1).squeeze(-1)
    z1 = LC1 * torch.sin(q[..., 0])
    z2 = L1 * torch.sin(q[..., 0]) + LC2 * torch.sin(q[..., 0] + q[..., 1])
    V = G0 * (M1 * z1 + M2 * z2)
    close(D.kinetic_energy(robot, q, qd), T, rtol=0, atol=1e-12, msg="T")
    close(D.potential_energy(robot, q), V, rtol=0, atol=1e-12, msg="V")
    # forward kinematics: joint 2 frame at l1 (cos q1, sin q1) in the y-z plane
    _, pos = D.forward_kinematics(robot, q)
    p2 = torch.stack([torch.zeros_like(z1), L1 * torch.cos(q[..., 0]), L1 * torch.sin(q[..., 0])], -1)
    close(pos[..., 1, :], p2, rtol=0, atol=1e-12, msg="fk")
    close(pos[..., 0, :], torch.zeros_like(p2), rtol=0, atol=1e-12, msg="fk joint 1")


def test_two_link_closed_form_special_states():
    """q2 = 0 (stretched) and q = (pi/2, 0) (pointing up: no gravity torque)."""
    robot = robot64("two_link")
    q = torch.tensor([[0.0, 0.0], [math.pi / 2, 0.0], [0.3, math.pi]], dtype=F64)
    qd = torch.tensor([[1.0, -2.0], [0.5, 0.5], [0.0, 0.0]], dtype=F64)
    M, Cqd, C, G = closed_form(q, qd)
    close(D.mass_matrix(robot, q), M, rtol=0, atol=1e-12)
    close(D.bias_torques(robot, q, qd), Cqd + G, rtol=0, atol=1e-12)
    close(D.gravity_torques(robot, q)[1], torch.zeros(2, dtype=F64), rtol=0, atol=1e-12)
    close(D.coriolis_matrix(robot, q, qd), C, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Identities (hypothesis over bounded states)
# ---------------------------------------------------------------------------------------------
def _vec(n, bound):
    return st.lists(st.floats(-bound, bound, allow_nan=False, allow_infinity=False), min_size=n, max_size=n).map(
        lambda v: torch.tensor(v, dtype=F64)
    )


def draw_state(data, robot):
    n = robot.dof
    q = data.draw(_vec(n, math.pi), label="q")
    if robot.name == "tree":
        q = q.clone()
        q[1] *= 0.3 / math.pi
    qd = data.draw(_vec(n, 3.0), label="qd")
    qdd = data.draw(_vec(n, 10.0), label="qdd")
    return q, qd, qdd


HYP = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("name", ROBOT_NAMES)
@HYP
@given(data=st.data())
def test_identities(name, data):
    robot = robot64(name)
    n = robot.dof
    q, qd, qdd = draw_state(data, robot)
    zero = torch.zeros(n, dtype=F64)
    G = D.gravity_torques(robot, q)
    tau = D.inverse_dynamics(robot, q, qd, qdd)
    bias = D.bias_torques(robot, q, qd)
    M = D.mass_matrix(robot, q)
    scale = dict(rtol=1e-10, atol=1e-10)

    # RNEA at rest is the gravity torque
    close(D.inverse_dynamics(robot, q, zero, zero), G, msg="ID(q,0,0) = G", **scale)
    # M symmetric positive definite
    close(M, M.T, rtol=0, atol=1e-12, msg="M symmetric")
    assert float(torch.linalg.eigvalsh(M).min()) > 1e-6, torch.linalg.eigvalsh(M)
    # RNEA = CRBA + bias, and M q̈ without forming M
    close(M @ qdd + bias, tau, msg="M qdd + h = ID", **scale)
    close(D.mass_matrix_times(robot, q, qdd), M @ qdd, msg="mass_matrix_times = M qdd", **scale)
    # forward dynamics inverts inverse dynamics, both methods
    for method in D.FORWARD_DYNAMICS_METHODS:
        close(D.forward_dynamics(robot, q, qd, tau, method=method), qdd, rtol=1e-8, atol=1e-8, msg=method)
    # Christoffel C: C qd + G = h, Mdot - 2C skew-symmetric
    C = D.coriolis_matrix(robot, q, qd)
    close(C @ qd + G, bias, msg="C qd + G = h", **scale)
    _, Mdot = torch.func.jvp(lambda x: D.mass_matrix(robot, x), (q,), (qd,))
    N = Mdot - 2 * C
    close(N + N.T, torch.zeros_like(N), rtol=0, atol=1e-10 * (1 + float(Mdot.abs().max())), msg="Mdot - 2C skew")
    # Mdot by central finite differences agrees with the jvp (float64)
    eps = 1e-6
    Mdot_fd = (D.mass_matrix(robot, q + eps * qd) - D.mass_matrix(robot, q - eps * qd)) / (2 * eps)
    close(Mdot_fd, Mdot, rtol=1e-6, atol=1e-8, msg="Mdot fd")
    # energy: d/dt (T + V) = qd' tau along (q, qd) moving with (qd, qdd)
    energy = lambda x, xd: D.kinetic_energy(robot, x, xd) + D.potential_energy(robot, x)  # noqa: E731
    _, dE = torch.func.jvp(energy, (q, qd), (qd, qdd))
    close(dE, qd @ tau, rtol=1e-10, atol=1e-10 * (1 + float((qd.abs() * tau.abs()).sum())), msg="energy")
    # kinetic energy is 1/2 qd' M qd, potential energy gradient is G
    close(D.kinetic_energy(robot, q, qd), 0.5 * qd @ M @ qd, **scale)
    dV = torch.func.grad(lambda x: D.potential_energy(robot, x))(q)
    close(dV, G, msg="dV/dq = G", **scale)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_mass_matrix_columns_are_rnea_without_bias(name):
    """Column j of M is ID(q, 0, e_j) - G(q) (the unit-vector method), armature included."""
    robot = robot64(name)
    q, _, _ = rand_state(robot, (4,), seed=3)
    n = robot.dof
    M = D.mass_matrix(robot, q)
    G = D.gravity_torques(robot, q)
    for j in range(n):
        e = torch.zeros(4, n, dtype=F64)
        e[:, j] = 1.0
        close(D.inverse_dynamics(robot, q, torch.zeros_like(q), e) - G, M[..., :, j], msg=f"column {j}")


def test_puma_mass_matrix_contains_armature():
    robot = robot64("puma560")
    q, _, _ = rand_state(robot, (3,), seed=1)
    bare = robot.replace(armature=torch.zeros_like(robot.armature))
    diff = D.mass_matrix(robot, q) - D.mass_matrix(bare, q)
    close(diff, torch.diag_embed(robot.armature).expand(3, 6, 6), rtol=0, atol=1e-12)
    qd = torch.zeros_like(q)
    qdd = torch.randn(3, 6, dtype=F64, generator=torch.Generator().manual_seed(0))
    close(D.inverse_dynamics(robot, q, qd, qdd) - D.inverse_dynamics(bare, q, qd, qdd), robot.armature * qdd,
          rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ROBOT_NAMES)
@pytest.mark.parametrize("batch", [(), (1,), (3,), (2, 5)], ids=str)
def test_mass_matrix_times_is_mass_matrix_product(name, batch):
    """M(q) x by the RNEA at rest equals the CRBA's M(q) @ x to float64 rounding, armature included,
    for odd batch shapes, a broadcast state and batched parameters."""
    robot = robot64(name)
    q, _, x = rand_state(robot, batch, seed=12)
    Mx = D.mass_matrix_times(robot, q, x)
    assert Mx.shape == (*batch, robot.dof) and Mx.dtype == F64
    ref = (D.mass_matrix(robot, q) @ x.unsqueeze(-1)).squeeze(-1)
    close(Mx, ref, rtol=1e-13, atol=1e-13)
    # one configuration, many vectors: q (n,) against x (*batch, n)
    close(D.mass_matrix_times(robot, q.reshape(-1, robot.dof)[0], x),
          (D.mass_matrix(robot, q.reshape(-1, robot.dof)[0]) @ x.unsqueeze(-1)).squeeze(-1), rtol=1e-13, atol=1e-13)
    if batch in ((), (1,), (3,)):  # parameter batch (3,) against the state batch, broadcast
        rb = _scaled_params(robot)
        ref = (D.mass_matrix(rb, q) @ x.unsqueeze(-1)).squeeze(-1)
        close(D.mass_matrix_times(rb, q, x), ref, rtol=1e-13, atol=1e-13)


# ---------------------------------------------------------------------------------------------
# Model data: cached beside the model, never stale
# ---------------------------------------------------------------------------------------------
def _fresh(fn):
    """fn() computed with an empty model-data cache (everything rebuilt from the model)."""
    saved = dict(D._MODEL_DATA)
    D._MODEL_DATA.clear()
    try:
        return fn()
    finally:
        D._MODEL_DATA.clear()
        D._MODEL_DATA.update(saved)


def test_model_data_is_cached_and_not_written_onto_the_model():
    robot = load_robot("puma560")
    q, qd, qdd = rand_state(robot, (2,), seed=40)
    D.inverse_dynamics(robot, q, qd, qdd)
    D.forward_dynamics(robot, q, qd, qdd)
    data = D.model_data(robot)
    assert D.model_data(robot) is data  # built once
    assert set(vars(robot)) == {f.name for f in dataclasses.fields(robot)}  # nothing but the fields
    assert data.model() is robot
    key = id(robot)
    del robot, data
    gc.collect()
    assert key not in D._MODEL_DATA  # the entry goes with its model


def _derived_models(robot):
    """Models derived from ``robot`` by every public way of making a new one."""
    n = robot.dof
    yield "replace_mass", robot.replace(mass=robot.mass * 1.7)
    yield "replace_inertia", robot.replace(inertia=robot.inertia * 0.5)
    yield "replace_tree_pos", robot.replace(tree_pos=robot.tree_pos + 0.05)
    yield "replace_gravity", robot.replace(gravity=torch.tensor([1.0, 2.0, -5.0], dtype=F64))
    yield "with_payload", robot.with_payload(2.0, offset=(0.0, 0.05, 0.1))
    yield "lock_joints", robot.lock_joints({robot.joint_names[1]: 0.4})
    yield "to_float32", robot.to(torch.float32)
    yield "same_tensors", robot.replace()
    yield "batched", robot.replace(mass=robot.mass * torch.linspace(0.5, 1.5, 3, dtype=F64)[:, None])
    assert n == robot.dof


@pytest.mark.parametrize("name", ("puma560", "tree"))
def test_model_data_never_stale_for_derived_models(name):
    """Each derived model, with its parent's data cached, computes what it would from an empty cache."""
    robot = robot64(name)
    for label, derived in _derived_models(robot):
        q, qd, qdd = (x.to(derived.dtype) for x in rand_state(robot, (3,), seed=41))
        if label == "lock_joints":
            q, qd, qdd = (x[..., : derived.dof] for x in (q, qd, qdd))
        fns = {
            "rnea": lambda: D.inverse_dynamics(derived, q, qd, qdd),
            "crba": lambda: D.mass_matrix(derived, q),
            "aba": lambda: D.forward_dynamics(derived, q, qd, qdd),
            "fk": lambda: D.forward_kinematics(derived, q)[1],
        }
        D.inverse_dynamics(robot, *rand_state(robot, (3,), seed=41))  # the parent's data is cached
        for key, f in fns.items():
            close(f(), _fresh(f), rtol=0, atol=0, msg=f"{label} {key}")
        assert D.model_data(derived) is not D.model_data(robot), label


# edit of a model tensor -> the functions whose result it changes
IN_PLACE_EDITS = {
    "mass.mul_": (lambda r: r.mass.mul_(1.3), {"rnea", "aba", "crba"}),
    "inertia.mul_": (lambda r: r.inertia.mul_(0.7), {"rnea", "aba", "crba"}),
    "tree_pos.add_": (lambda r: r.tree_pos.add_(0.02), {"rnea", "aba", "crba", "fk"}),
    "gravity.mul_": (lambda r: r.gravity.mul_(0.5), {"rnea", "aba"}),
    "mass.data =": (lambda r: setattr(r.mass, "data", r.mass.detach() * 2), {"rnea", "aba", "crba"}),
}


@pytest.mark.parametrize("edit", tuple(IN_PLACE_EDITS))
def test_model_data_never_stale_after_in_place_edits(edit):
    """In-place edits of a model's tensors (version counters) and a swapped ``.data`` (pointer) rebuild the data."""
    base = load_robot("puma560")
    robot = base.replace(**{k: getattr(base, k).clone() for k in ("mass", "inertia", "tree_pos", "gravity")})
    q, qd, qdd = rand_state(robot, (2,), seed=42)
    fns = {
        "rnea": lambda: D.inverse_dynamics(robot, q, qd, qdd),
        "aba": lambda: D.forward_dynamics(robot, q, qd, qdd),
        "crba": lambda: D.mass_matrix(robot, q),
        "fk": lambda: D.forward_kinematics(robot, q)[1],
    }
    before = {k: f() for k, f in fns.items()}
    apply, changed = IN_PLACE_EDITS[edit]
    apply(robot)
    for key, f in fns.items():
        after = f()
        close(after, _fresh(f), rtol=0, atol=0, msg=f"{edit} {key}")
        assert torch.equal(after, before[key]) != (key in changed), (edit, key)


def test_learnable_parameters_are_not_cached():
    """Parameters that require grad are rebuilt every call: two backward passes through two calls work."""
    robot = load_robot("two_link")
    mass = robot.mass.clone().requires_grad_(True)
    r = robot.replace(mass=mass)
    q, qd, qdd = rand_state(robot, (2,), seed=43)
    for _ in range(2):
        (g,) = torch.autograd.grad(D.inverse_dynamics(r, q, qd, qdd).sum(), mass)
        assert torch.isfinite(g).all() and g.abs().sum() > 0


# ---------------------------------------------------------------------------------------------
# Batch == loop for every public function
# ---------------------------------------------------------------------------------------------
# name -> function of (robot, q, qd, qdd) returning a tuple of tensors; forward dynamics uses tau = 3 qdd
PUBLIC = {
    "inverse_dynamics": lambda r, q, qd, qdd: (D.inverse_dynamics(r, q, qd, qdd),),
    "mass_matrix": lambda r, q, qd, qdd: (D.mass_matrix(r, q),),
    "mass_matrix_times": lambda r, q, qd, qdd: (D.mass_matrix_times(r, q, qdd),),
    "gravity_torques": lambda r, q, qd, qdd: (D.gravity_torques(r, q),),
    "bias_torques": lambda r, q, qd, qdd: (D.bias_torques(r, q, qd),),
    "coriolis_matrix": lambda r, q, qd, qdd: (D.coriolis_matrix(r, q, qd),),
    "forward_dynamics_aba": lambda r, q, qd, qdd: (D.forward_dynamics(r, q, qd, 3.0 * qdd, method="aba"),),
    "forward_dynamics_crba": lambda r, q, qd, qdd: (D.forward_dynamics(r, q, qd, 3.0 * qdd, method="crba"),),
    "kinetic_energy": lambda r, q, qd, qdd: (D.kinetic_energy(r, q, qd),),
    "potential_energy": lambda r, q, qd, qdd: (D.potential_energy(r, q),),
    "forward_kinematics": lambda r, q, qd, qdd: tuple(D.forward_kinematics(r, q)),
}
BATCHES = ((), (1,), (3,), (2, 5))
# output shape after the batch dims, per function (n = dof)
OUT_TAIL = {
    "inverse_dynamics": lambda n: [(n,)],
    "mass_matrix": lambda n: [(n, n)],
    "mass_matrix_times": lambda n: [(n,)],
    "gravity_torques": lambda n: [(n,)],
    "bias_torques": lambda n: [(n,)],
    "coriolis_matrix": lambda n: [(n, n)],
    "forward_dynamics_aba": lambda n: [(n,)],
    "forward_dynamics_crba": lambda n: [(n,)],
    "kinetic_energy": lambda n: [()],
    "potential_energy": lambda n: [()],
    "forward_kinematics": lambda n: [(n, 3, 3), (n, 3)],
}


@pytest.mark.parametrize("name", ROBOT_NAMES)
@pytest.mark.parametrize("batch", BATCHES, ids=str)
def test_batch_equals_loop(name, batch):
    robot = robot64(name)
    q, qd, qdd = rand_state(robot, batch, seed=7)
    for fname, fn in PUBLIC.items():
        out = fn(robot, q, qd, qdd)
        tails = OUT_TAIL[fname](robot.dof)
        assert [tuple(o.shape) for o in out] == [tuple(batch) + t for t in tails], (fname, [o.shape for o in out])
        assert all(o.dtype == F64 for o in out), fname
        if batch == ():  # unbatched == the single element of a batch of one
            ref = fn(robot, q[None], qd[None], qdd[None])
            for o, r in zip(out, ref):
                close(o, r[0], rtol=1e-12, atol=1e-12, msg=f"{fname} () vs (1,)")
            continue
        for idx in itertools.product(*(range(b) for b in batch)):
            ref = fn(robot, q[idx], qd[idx], qdd[idx])
            for o, r in zip(out, ref):
                close(o[idx], r, rtol=1e-12, atol=1e-12, msg=f"{fname} {batch} {idx}")


@pytest.mark.parametrize("name", ("two_link", "puma560"))
def test_state_batch_broadcasting(name):
    """q (2, 1, n) against qd (3, n): the result has batch (2, 3), each element as if unbatched."""
    robot = robot64(name)
    q, _, _ = rand_state(robot, (2, 1), seed=2)
    _, qd, qdd = rand_state(robot, (3,), seed=5)
    tau = D.inverse_dynamics(robot, q, qd, qdd)
    h = D.bias_torques(robot, q, qd)
    T = D.kinetic_energy(robot, q, qd)
    assert tau.shape == h.shape == (2, 3, robot.dof) and T.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            close(tau[i, j], D.inverse_dynamics(robot, q[i, 0], qd[j], qdd[j]), rtol=1e-12, atol=1e-12)
            close(h[i, j], D.bias_torques(robot, q[i, 0], qd[j]), rtol=1e-12, atol=1e-12)
            close(T[i, j], D.kinetic_energy(robot, q[i, 0], qd[j]), rtol=1e-12, atol=1e-12)
    for method in ("aba", "crba"):
        qdd_back = D.forward_dynamics(robot, q, qd, tau, method=method)
        close(qdd_back, qdd.expand(2, 3, robot.dof), rtol=1e-8, atol=1e-8)
    # coriolis_matrix with qd's batch broadcasting against a larger q batch (the converse is tested below)
    q_full = q.expand(2, 3, robot.dof).clone()
    C = D.coriolis_matrix(robot, q_full, qd)
    assert C.shape == (2, 3, robot.dof, robot.dof)
    for i in range(2):
        for j in range(3):
            close(C[i, j], D.coriolis_matrix(robot, q[i, 0], qd[j]), rtol=1e-12, atol=1e-12)
    close(D.coriolis_matrix(robot, q_full, qd[0]), D.coriolis_matrix(robot, q_full, qd[0].expand(2, 3, robot.dof)))


@pytest.mark.parametrize("q_batch, qd_batch", [((), (3,)), ((3, 1), (4,)), ((1,), (3,))], ids=str)
def test_coriolis_matrix_broadcasts_q_against_larger_qd_batch(q_batch, qd_batch):
    robot = robot64("two_link")
    q = rand_state(robot, q_batch, seed=1)[0]
    qd = rand_state(robot, qd_batch, seed=2)[1]
    C = D.coriolis_matrix(robot, q, qd)
    batch = torch.broadcast_shapes(q_batch, qd_batch)
    assert C.shape == (*batch, 2, 2)
    qb, qdb = torch.broadcast_tensors(q, qd)
    for idx in itertools.product(*(range(b) for b in batch)):
        close(C[idx], D.coriolis_matrix(robot, qb[idx].clone(), qdb[idx].clone()), rtol=1e-12, atol=1e-12)


def test_coriolis_matrix_accepts_expanded_q_view():
    robot = robot64("two_link")
    q = rand_state(robot, (), seed=1)[0]
    qd = rand_state(robot, (3,), seed=2)[1]
    C = D.coriolis_matrix(robot, q.expand(3, 2), qd)
    close(C, D.coriolis_matrix(robot, q.expand(3, 2).clone(), qd), rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------
# float32 vs float64
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_float32_matches_float64(name):
    robot = robot64(name)
    r32 = robot.to(torch.float32)
    assert r32.dtype == torch.float32
    assert all(t.dtype == torch.float32 for t in (r32.mass, r32.com, r32.inertia, r32.armature, r32.gravity, r32.axis))
    q, qd, qdd = rand_state(robot, (8,), seed=11)
    for fname, fn in PUBLIC.items():
        out64 = fn(robot, q, qd, qdd)
        out32 = fn(r32, q.float(), qd.float(), qdd.float())
        for a, b in zip(out32, out64):
            assert a.dtype == torch.float32, fname
            # relative to the largest magnitude of the quantity in the batch
            close(a.double(), b, rtol=1e-4, atol=1e-6, msg=f"{fname} float32")


# ---------------------------------------------------------------------------------------------
# Batched dynamic parameters
# ---------------------------------------------------------------------------------------------
def _element(robot, rb, b):
    return robot.replace(mass=rb.mass[b], com=rb.com[b], inertia=rb.inertia[b], armature=rb.armature[b])


def _scaled_params(robot, B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = robot.dof
    s = 0.5 + torch.rand(B, n, generator=g, dtype=F64)
    return robot.replace(
        mass=robot.mass * s,
        com=robot.com + 0.02 * torch.randn(B, n, 3, generator=g, dtype=F64),
        inertia=robot.inertia * s[..., None, None],
        armature=robot.armature + 0.1 * torch.rand(B, n, generator=g, dtype=F64),
    )


@pytest.mark.parametrize("name", ROBOT_NAMES)
@pytest.mark.parametrize("kind", ("payload", "replace"))
def test_batched_parameters_match_per_element(name, kind):
    robot = robot64(name)
    if kind == "payload":
        if robot.tool_body < 0:
            robot = robot.replace(tool_body=robot.dof - 1, tool_rot=torch.eye(3, dtype=F64),
                                  tool_pos=torch.zeros(3, dtype=F64))
        payload = torch.tensor([0.0, 0.7, 2.5])
        rb = robot.with_payload(payload, offset=(0.01, 0.02, 0.05))
        singles = [robot.with_payload(float(m), offset=(0.01, 0.02, 0.05)) for m in payload]
    else:
        rb = _scaled_params(robot)
        singles = [_element(robot, rb, b) for b in range(3)]
    assert rb.param_batch_shape == (3,) and rb.mass.shape == (3, robot.dof)
    for s, b in zip(singles, range(3)):  # the per-element robot equals the indexed parameters
        close(rb.mass[b], s.mass, rtol=0, atol=1e-14)
        close(rb.inertia[b], s.inertia, rtol=0, atol=1e-14)
    q, qd, qdd = rand_state(robot, (3,), seed=4)
    for fname, fn in PUBLIC.items():
        batched = fn(rb, q, qd, qdd)  # state batch (3,) pairs with parameter batch (3,)
        shared = fn(rb, q[0], qd[0], qdd[0])  # one state for all three plants: broadcasts to (3,)
        for b in range(3):
            ref = fn(singles[b], q[b], qd[b], qdd[b])
            ref0 = fn(singles[b], q[0], qd[0], qdd[0])
            for o, o0, r, r0 in zip(batched, shared, ref, ref0):
                close(o[b], r, rtol=1e-12, atol=1e-12, msg=f"{fname} element {b}")
                if fname == "forward_kinematics":  # kinematics does not depend on the dynamic parameters
                    close(o0, r0, rtol=1e-12, atol=1e-12, msg=f"{fname} shared state")
                else:
                    close(o0[b], r0, rtol=1e-12, atol=1e-12, msg=f"{fname} shared state, element {b}")
    # parameter batch (3,) against a state batch (2, 1): result batch (2, 3)
    q2, qd2, qdd2 = rand_state(robot, (2, 1), seed=9)
    tau = D.inverse_dynamics(rb, q2, qd2, qdd2)
    M = D.mass_matrix(rb, q2)
    assert tau.shape == (2, 3, robot.dof) and M.shape == (2, 3, robot.dof, robot.dof)
    for i in range(2):
        for b in range(3):
            close(tau[i, b], D.inverse_dynamics(singles[b], q2[i, 0], qd2[i, 0], qdd2[i, 0]), rtol=1e-12, atol=1e-12)
            close(M[i, b], D.mass_matrix(singles[b], q2[i, 0]), rtol=1e-12, atol=1e-12)


def test_partially_batched_parameters():
    """Only ``mass`` batched (inertia, com, armature shared): still one plant per element."""
    robot = robot64("puma560")
    masses = robot.mass * torch.tensor([[1.0], [1.5]], dtype=F64)
    rb = robot.replace(mass=masses)
    assert rb.param_batch_shape == (2,)
    q, qd, qdd = rand_state(robot, (2,), seed=8)
    tau = D.inverse_dynamics(rb, q, qd, qdd)
    qdd_aba = D.forward_dynamics(rb, q, qd, tau, method="aba")
    qdd_crba = D.forward_dynamics(rb, q, qd, tau, method="crba")
    for b in range(2):
        single = robot.replace(mass=masses[b])
        close(tau[b], D.inverse_dynamics(single, q[b], qd[b], qdd[b]), rtol=1e-12, atol=1e-12)
    close(qdd_aba, qdd, rtol=1e-8, atol=1e-8)
    close(qdd_crba, qdd, rtol=1e-8, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# Gradients (torch.autograd.gradcheck, float64)
# ---------------------------------------------------------------------------------------------
def _leaf_params(robot):
    return tuple(getattr(robot, k).detach().clone().requires_grad_(True)
                 for k in ("mass", "inertia", "com", "armature"))


def _with(robot, mass, inertia, com, armature, symmetric=False):
    if symmetric:  # a Cholesky factorisation reads one triangle only: perturb inertia symmetrically
        inertia = 0.5 * (inertia + inertia.transpose(-1, -2))
    return robot.replace(mass=mass, inertia=inertia, com=com, armature=armature)


GRAD_ROBOTS = ("two_link", "puma560", "tree")


@pytest.mark.parametrize("name", GRAD_ROBOTS)
def test_gradcheck_inverse_dynamics(name):
    robot = robot64(name)
    q, qd, qdd = (x.requires_grad_(True) for x in rand_state(robot, (2,), seed=21))
    params = _leaf_params(robot)

    def f(q, qd, qdd, *p):
        return D.inverse_dynamics(_with(robot, *p), q, qd, qdd)

    assert torch.autograd.gradcheck(f, (q, qd, qdd, *params), eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("name", GRAD_ROBOTS)
@pytest.mark.parametrize("method", ("aba", "crba"))
def test_gradcheck_forward_dynamics(name, method):
    robot = robot64(name)
    q, qd, qdd = rand_state(robot, (2,) if robot.dof <= 2 else (1,), seed=22)
    tau = D.inverse_dynamics(robot, q, qd, qdd).detach()
    q, qd, tau = (x.requires_grad_(True) for x in (q, qd, tau))
    params = _leaf_params(robot)

    def f(q, qd, tau, *p):
        return D.forward_dynamics(_with(robot, *p, symmetric=True), q, qd, tau, method=method)

    assert torch.autograd.gradcheck(f, (q, qd, tau, *params), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("name", GRAD_ROBOTS)
def test_gradcheck_mass_matrix_times(name):
    robot = robot64(name)
    q, _, x = (t.requires_grad_(True) for t in rand_state(robot, (2,), seed=26))
    params = _leaf_params(robot)

    def f(q, x, *p):
        return D.mass_matrix_times(_with(robot, *p), q, x)

    assert torch.autograd.gradcheck(f, (q, x, *params), eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("name", GRAD_ROBOTS)
def test_gradcheck_mass_matrix(name):
    robot = robot64(name)
    q = rand_state(robot, (2,), seed=23)[0].requires_grad_(True)
    params = _leaf_params(robot)

    def f(q, *p):
        return D.mass_matrix(_with(robot, *p), q)

    assert torch.autograd.gradcheck(f, (q, *params), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_coriolis_and_energies_two_link():
    robot = robot64("two_link")
    q, qd, _ = (x.requires_grad_(True) for x in rand_state(robot, (2,), seed=24))
    params = _leaf_params(robot)
    fns = (
        lambda q, qd, *p: D.coriolis_matrix(_with(robot, *p), q, qd),
        lambda q, qd, *p: D.kinetic_energy(_with(robot, *p), q, qd),
        lambda q, qd, *p: D.potential_energy(_with(robot, *p), q) + 0 * qd.sum(),
    )
    for f in fns:
        assert torch.autograd.gradcheck(f, (q, qd, *params), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradients_through_batched_payload():
    """d tau / d payload mass by autograd equals the finite difference, per batch element."""
    robot = robot64("puma560")
    m = torch.tensor([0.5, 2.0], dtype=F64, requires_grad=True)
    q, qd, qdd = rand_state(robot, (2,), seed=25)
    tau = D.inverse_dynamics(robot.with_payload(m, offset=(0.0, 0.0, 0.1)), q, qd, qdd)
    (grad,) = torch.autograd.grad(tau.sum(), m)
    eps = 1e-6
    tp = D.inverse_dynamics(robot.with_payload(m.detach() + eps, offset=(0.0, 0.0, 0.1)), q, qd, qdd)
    tm = D.inverse_dynamics(robot.with_payload(m.detach() - eps, offset=(0.0, 0.0, 0.1)), q, qd, qdd)
    close(grad, ((tp - tm).sum(-1)) / (2 * eps), rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------------------------
STATE_ARGS = {
    "inverse_dynamics": ("q", "qd", "qdd"),
    "mass_matrix": ("q",),
    "mass_matrix_times": ("q", "x"),
    "gravity_torques": ("q",),
    "bias_torques": ("q", "qd"),
    "coriolis_matrix": ("q", "qd"),
    "forward_dynamics": ("q", "qd", "tau"),
    "kinetic_energy": ("q", "qd"),
    "potential_energy": ("q",),
    "forward_kinematics": ("q",),
}


def test_state_args_cover_public_api():
    public = set(D.__all__) - {"FORWARD_DYNAMICS_METHODS", "model_data", "ModelData"}
    assert public == set(STATE_ARGS)


def _good_args(robot, names, batch=()):
    return {k: torch.full((*batch, robot.dof), 0.1, dtype=robot.dtype) for k in names}


def _bad_values(robot):
    n = robot.dof
    nan = torch.zeros(n, dtype=F64)
    nan[0] = math.nan
    inf = torch.zeros(n, dtype=F64)
    inf[-1] = -math.inf
    shape_msg = rf"must have shape \(\.\.\., {n}\)"
    return [
        ("list", [0.0] * n, "must be a torch.Tensor"),
        ("numpy", np.zeros(n), "must be a torch.Tensor"),
        ("float", 0.5, "must be a torch.Tensor"),
        ("last_dim_short", torch.zeros(n - 1, dtype=F64), shape_msg),
        ("last_dim_long", torch.zeros(3, n + 1, dtype=F64), shape_msg),
        ("transposed", torch.zeros(n, 4, dtype=F64), shape_msg),
        ("scalar", torch.tensor(0.0, dtype=F64), shape_msg),
        ("float32", torch.zeros(n, dtype=torch.float32), r"dtype torch\.float32 .*torch\.float64"),
        ("int64", torch.zeros(n, dtype=torch.int64), r"dtype torch\.int64"),
        ("complex", torch.zeros(n, dtype=torch.complex128), r"dtype torch\.complex128"),
        ("meta_device", torch.zeros(n, dtype=F64, device="meta"), "device meta"),
        ("nan", nan, "non-finite"),
        ("inf", inf, "non-finite"),
    ]


def _call(fname, robot, args, **kw):
    fn = getattr(D, fname)
    return fn(robot, *args.values(), **kw)


@pytest.mark.parametrize("fname", tuple(STATE_ARGS))
def test_bad_inputs_raise_value_error(fname):
    robot = robot64("two_link")
    names = STATE_ARGS[fname]
    _call(fname, robot, _good_args(robot, names))  # the good call works
    for arg in names:
        for label, bad, msg in _bad_values(robot):
            args = _good_args(robot, names)
            args[arg] = bad
            with pytest.raises(ValueError, match=rf"^{arg} .*{msg}") as info:
                _call(fname, robot, args)
            named = robot.name in str(info.value) or label in ("list", "numpy", "float", "nan", "inf")
            assert named, (label, info.value)


@pytest.mark.parametrize("fname", tuple(STATE_ARGS))
def test_non_broadcasting_batches_raise(fname):
    robot = robot64("two_link")
    names = STATE_ARGS[fname]
    if len(names) > 1:  # two state arguments with batches (3,) and (4,)
        for arg in names[1:]:
            args = _good_args(robot, names, batch=(3,))
            args[arg] = torch.zeros(4, robot.dof, dtype=F64)
            with pytest.raises(ValueError, match=r"batch shapes do not broadcast.*\(4, 2\)"):
                _call(fname, robot, args)
    # parameter batch (3,) against a state batch (4,)
    rb = robot.with_payload(torch.tensor([0.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match=r"batch shapes do not broadcast.*parameter batch \(3,\)"):
        _call(fname, rb, _good_args(robot, names, batch=(4,)))
    _call(fname, rb, _good_args(robot, names, batch=(2, 3)))  # (2, 3) does broadcast with (3,)


@pytest.mark.parametrize("fname", tuple(STATE_ARGS))
def test_non_robot_raises(fname):
    robot = robot64("two_link")
    args = _good_args(robot, STATE_ARGS[fname])
    for not_a_robot in (None, "two_link", {"mass": robot.mass}):
        with pytest.raises(ValueError, match="robot must be a RobotModel"):
            _call(fname, not_a_robot, args)


@pytest.mark.parametrize("method", ("rnea", "ABA", "", "CRBA ", None))
def test_unknown_forward_dynamics_method(method):
    robot = robot64("two_link")
    args = _good_args(robot, STATE_ARGS["forward_dynamics"])
    with pytest.raises(ValueError, match=r"unknown forward-dynamics method .*aba, crba"):
        D.forward_dynamics(robot, *args.values(), method=method)


def test_float32_robot_rejects_float64_state():
    r32 = robot64("puma560").to(torch.float32)
    q = torch.zeros(6, dtype=F64)
    with pytest.raises(ValueError, match=r"q has dtype torch\.float64 but robot 'puma560' is torch\.float32"):
        D.mass_matrix(r32, q)
    D.mass_matrix(r32, q.float())


def test_check_false_skips_validation_but_computes_the_same():
    robot = robot64("puma560")
    q, qd, qdd = rand_state(robot, (3,), seed=30)
    close(D.inverse_dynamics(robot, q, qd, qdd, check=False), D.inverse_dynamics(robot, q, qd, qdd), rtol=0, atol=0)
    close(D.forward_dynamics(robot, q, qd, qdd, check=False), D.forward_dynamics(robot, q, qd, qdd), rtol=0, atol=0)
