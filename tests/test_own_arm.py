"""Bring your own arm, end to end (issue 9 item 7): a 6-axis arm shipped as URDF only.

``examples/heavy6/heavy6.urdf`` carries what published descriptions carry (encoding declaration,
materials, ``package://`` meshes, transmissions, gazebo tags) and no actuator YAML; its shoulder
holds about 66 N·m of gravity stretched out. Checked here:

* it loads as shipped and its dynamics equal Pinocchio's (built from the same file) to 1e-12;
* trained without an actuator YAML, the loader warns naming the fix, and the table marks every
  controller lost and saturated (12 N·m of servo torque cannot hold the shoulder), with no winner;
* after ``python -m fnn_torch.model.actuators`` sizes a YAML from the arm, the same smoke run tracks:
  no joint of the proposed controller, computed torque or MRGS is lost or saturated.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch

from fnn_torch import dynamics, load_robot

REPO = Path(__file__).resolve().parents[1]
ARM = REPO / "examples" / "heavy6" / "heavy6.urdf"
TIMEOUT = 600  # s per subprocess
SMOKE = ("experiment=own_arm", "trainer=smoke", "trainer.eval_horizon=2.0")


def run(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT)


def statuses(stdout: str) -> dict[str, str]:
    rows = [line for line in stdout.splitlines() if line.startswith("| ") and not line.startswith("| controller")]
    return {cells[1].strip(): cells[-2].strip() for cells in (row.split("|") for row in rows)}


@pytest.fixture(scope="module")
def arm_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("own_arm")
    shutil.copy(ARM, d / ARM.name)  # as shipped: the URDF alone
    return d


def test_the_example_arm_matches_pinocchio(tmp_path):
    shutil.copy(ARM, tmp_path / ARM.name)  # alone (a user may have written heavy6.yaml beside the example)
    with pytest.warns(UserWarning, match="python -m fnn_torch.model.actuators"):
        robot = load_robot(tmp_path / ARM.name)
    model = pin.buildModelFromUrdf(str(ARM))
    data = model.createData()
    assert model.nq == robot.dof == 6
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, qd, qdd = (rng.uniform(-1.5, 1.5, 6) for _ in range(3))
        t = [torch.tensor(x, dtype=torch.float64) for x in (q, qd, qdd)]
        tau = pin.rnea(model, data, q, qd, qdd)
        np.testing.assert_allclose(dynamics.inverse_dynamics(robot, *t).numpy(), tau, rtol=1e-12,
                                   atol=1e-12 * np.abs(tau).max())
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(dynamics.mass_matrix(robot, t[0]).numpy(), M, rtol=1e-12, atol=1e-13)
        g = pin.computeGeneralizedGravity(model, data, q)
        np.testing.assert_allclose(dynamics.gravity_torques(robot, t[0]).numpy(), g, rtol=1e-12, atol=1e-12)
    stretched = pin.computeGeneralizedGravity(model, data, np.zeros(6))
    assert 60 < abs(stretched[1]) < 70  # the shoulder's load that 12 N·m of default servo torque cannot hold


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_without_actuator_yaml_every_controller_loses_and_the_table_says_so(arm_dir):
    proc = run("train.py", *SMOKE, f"robot.name={arm_dir / 'heavy6.urdf'}", f"hydra.run.dir={arm_dir / 'no_yaml'}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "python -m fnn_torch.model.actuators" in proc.stderr, "no warning about the missing actuator YAML"
    states = statuses(proc.stdout)
    assert set(states) == {"fnn", "pid", "fgs_pid", "ctc", "mrgs", "ffnn_pid", "ffnn"}, proc.stdout[-3000:]
    assert all("lost j1" in s and "saturated" in s for s in states.values()), states
    assert "Every controller lost the reference" in proc.stdout and "better" not in proc.stdout.split(
        "Every controller lost")[1].replace("none is better", "")


@pytest.mark.slow  # long: run with -m slow (the default suite stays under 10 minutes on 2 cores)
def test_with_the_sized_yaml_no_joint_is_lost(arm_dir):
    sized = run("-m", "fnn_torch.model.actuators", str(arm_dir / "heavy6.urdf"))
    assert sized.returncode == 0 and (arm_dir / "heavy6.yaml").is_file(), sized.stderr
    proc = run("train.py", *SMOKE, f"robot.name={arm_dir / 'heavy6.urdf'}", f"hydra.run.dir={arm_dir / 'sized'}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "fnn_torch.model.actuators" not in proc.stderr  # the YAML is found now
    states = statuses(proc.stdout)
    for name in ("fnn", "ctc", "mrgs"):  # the PID after 3 smoke epochs may still lose a joint; these must not
        assert states[name] == "ok", states
