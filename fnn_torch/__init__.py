"""fnn_torch: fuzzy-neural gain-scheduling multivariable manipulator control in PyTorch.

The public surface: robots and their dynamics, the plant, references, controllers and the
closed-loop rollout. Everything else is importable but not promised.

The package is laid out along the data flow, each subpackage importing only those before it::

    schema -> model -> sim -> control -> learn -> eval -> run

- ``model``: what the arm is (URDF -> ``RobotModel``, dynamics, actuators, friction, sizing);
- ``sim``: the plant, references, disturbances, integrators and the closed-loop rollout;
- ``control``: the controllers (FF-NN, FN-GS, baselines) and the registry that builds them;
- ``learn``: training through the simulation, logs, identification;
- ``eval``: scenarios, metrics, the optimal input, statistics, claims, figures, reports;
- ``run``: what the scripts share (config, run directory, checkpoints, export, the training stages).

``fnn_torch.dynamics`` and ``fnn_torch.reference`` are the public names of ``fnn_torch.model.dynamics``
and ``fnn_torch.sim.reference``. The other flat paths of 0.1 (``fnn_torch.rollout`` ...) still import,
with a ``DeprecationWarning`` naming the new home, for one release.
"""

import sys as _sys

from .control.controllers import PID, ComputedTorque, Controller
from .model import dynamics
from .model.robot import BUILTIN_ROBOTS, LearnableRobot, RobotModel, load_robot, robot_from_urdf
from .sim import reference
from .sim.disturbance import Disturbance
from .sim.plant import Plant, PlantRandomization, make_plant, randomize_plant
from .sim.reference import Reference, make_reference, time_grid
from .sim.rollout import SimulationError, Trajectory, simulate

_sys.modules[__name__ + ".dynamics"] = dynamics  # the names of the spec, without a warning
_sys.modules[__name__ + ".reference"] = reference

__version__ = "0.1.0"
__all__ = [
    "dynamics", "reference", "load_robot", "robot_from_urdf", "RobotModel", "LearnableRobot", "BUILTIN_ROBOTS",
    "Plant", "make_plant", "randomize_plant", "PlantRandomization", "Disturbance",
    "Reference", "make_reference", "time_grid",
    "Controller", "PID", "ComputedTorque",
    "simulate", "Trajectory", "SimulationError", "__version__",
]
