"""fnn_torch: fuzzy-neural gain-scheduling multivariable manipulator control in PyTorch."""

from . import dynamics
from .robot import BUILTIN_ROBOTS, LearnableRobot, RobotModel, load_robot, robot_from_urdf

__version__ = "0.1.0"
__all__ = ["dynamics", "load_robot", "robot_from_urdf", "RobotModel", "LearnableRobot", "BUILTIN_ROBOTS", "__version__"]
