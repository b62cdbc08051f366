"""fnn_torch: fuzzy-neural gain-scheduling multivariable manipulator control in PyTorch.

The public surface: robots and their dynamics, the plant, references, controllers and the
closed-loop rollout. Everything else is importable but not promised.
"""

from . import dynamics, reference
from .controllers import PID, ComputedTorque, Controller
from .disturbance import Disturbance
from .plant import Plant, PlantRandomization, make_plant, randomize_plant
from .reference import Reference, make_reference, time_grid
from .robot import BUILTIN_ROBOTS, LearnableRobot, RobotModel, load_robot, robot_from_urdf
from .rollout import SimulationError, Trajectory, simulate

__version__ = "0.1.0"
__all__ = [
    "dynamics", "reference", "load_robot", "robot_from_urdf", "RobotModel", "LearnableRobot", "BUILTIN_ROBOTS",
    "Plant", "make_plant", "randomize_plant", "PlantRandomization", "Disturbance",
    "Reference", "make_reference", "time_grid",
    "Controller", "PID", "ComputedTorque",
    "simulate", "Trajectory", "SimulationError", "__version__",
]
