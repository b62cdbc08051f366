"""What the arm is: URDF -> ``RobotModel``, its rigid-body dynamics, actuators, friction, sizing.

Imports nothing above ``fnn_torch.schema``.
"""
