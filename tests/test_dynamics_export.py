"""The export's scalar RNEA (fnn_torch.run.export._rnea, copied verbatim into every controller.py) against
the library's RNEA, which tests/test_dynamics_pinocchio.py checks against Pinocchio.

The kernel is the same recursion (RBDA §5.3) written again in scalar loops for numba, so it is held to the
library by construction: on random chains and trees (revolute, continuous and prismatic joints, merged fixed
links, massless bodies, armature) at random states, both of its uses — τ = RNEA(q, q̇, q̈) with gravity and
M(q) q̈ at rest without — equal ``inverse_dynamics`` and ``mass_matrix_times`` to 1e-12 of τ's scale
(float64; the sums run in another order). It runs as the NumPy export runs it (plain Python on lists) and,
on two of the arms, compiled by numba as the numba export runs it.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import fnn_torch
from fnn_torch.model.dynamics import inverse_dynamics, mass_matrix_times
from fnn_torch.run import export
from urdf_gen import random_actuators, random_chain_urdf, write_urdf

TOL = 1e-12  # max |τ_export - τ_library| / max |τ_library|
ARMS = [(seed, tree) for tree in (False, True) for seed in range(4)]
TREE = ("parents", "prismatic", "R0", "R1", "R2", "P0", "P1", "axis", "mass", "h", "Io", "armature", "gravity")


def random_arm(seed: int, tree: bool, tmp_path):
    text = random_chain_urdf(seed, 7 if tree else 6, tree=tree)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fnn_torch.load_robot(str(write_urdf(tmp_path, text.encode(), random_actuators(text, seed))))


def kernel_rnea(kernel, arrays: dict, q, qd, qdd, gravity: bool, as_lists: bool) -> np.ndarray:
    """τ of the export's kernel for one state (nb,), the tree arrays as the exported step passes them."""
    nb = len(q)
    body = np.zeros((nb, export.BODY_COLUMNS))
    body[:, 30], body[:, 31], body[:, 32] = q, qd, qdd
    tree = [arrays[k].tolist() if as_lists else arrays[k] for k in TREE]
    body = body.tolist() if as_lists else body
    kernel(nb, int(gravity), *tree, body)
    return np.array([b[33] for b in body])


@pytest.mark.parametrize("seed, tree", ARMS, ids=[f"{'tree' if t else 'chain'}{s}" for s, t in ARMS])
def test_exported_rnea_equals_the_library(seed, tree, tmp_path):
    robot = random_arm(seed, tree, tmp_path).to(dtype=torch.float64)
    assert robot.mimic is None and any(robot.is_prismatic) and float(robot.armature.max()) > 0
    arrays = export._tree_arrays(robot)
    gen = torch.Generator().manual_seed(seed)
    q, qd, qdd = (2 * torch.randn(16, robot.dof, generator=gen, dtype=torch.float64) for _ in range(3))
    tau = inverse_dynamics(robot, q, qd, qdd).numpy()
    Mx = mass_matrix_times(robot, q, qdd).numpy()
    zero = np.zeros(robot.dof)
    for k in range(len(q)):
        x, xd, xdd = q[k].numpy(), qd[k].numpy(), qdd[k].numpy()
        ours = kernel_rnea(export._rnea, arrays, x, xd, xdd, True, as_lists=True)
        assert np.abs(ours - tau[k]).max() <= TOL * np.abs(tau[k]).max(), (k, ours, tau[k])
        ours = kernel_rnea(export._rnea, arrays, x, zero, xdd, False, as_lists=True)
        assert np.abs(ours - Mx[k]).max() <= TOL * np.abs(Mx[k]).max(), (k, ours, Mx[k])


@pytest.mark.parametrize("seed, tree", [(0, False), (1, True)], ids=["chain0", "tree1"])
def test_exported_rnea_compiled_by_numba_equals_the_library(seed, tree, tmp_path):
    numba = pytest.importorskip("numba")
    kernel = numba.njit(export._rnea)
    robot = random_arm(seed, tree, tmp_path).to(dtype=torch.float64)
    arrays = export._tree_arrays(robot)
    gen = torch.Generator().manual_seed(seed + 10)
    q, qd, qdd = (2 * torch.randn(8, robot.dof, generator=gen, dtype=torch.float64) for _ in range(3))
    tau = inverse_dynamics(robot, q, qd, qdd).numpy()
    for k in range(len(q)):
        ours = kernel_rnea(kernel, arrays, q[k].numpy(), qd[k].numpy(), qdd[k].numpy(), True, as_lists=False)
        assert np.abs(ours - tau[k]).max() <= TOL * np.abs(tau[k]).max(), (k, ours, tau[k])
