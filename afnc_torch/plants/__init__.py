"""Plants: companion-form systems of eq. (1), the two-link manipulator of eq. (25) and any serial arm from
its URDF (``SerialArm``)."""

from .base import INTEGRATORS, CompanionSystem, rk4_step, semi_implicit_euler_step
from .serial import ROBOTS, SerialArm, robot_path
from .two_link import DEFAULT_URDF, ArmParameters, TwoLinkArm, arm_coefficients, read_two_link_urdf

__all__ = [
    "INTEGRATORS",
    "CompanionSystem",
    "rk4_step",
    "semi_implicit_euler_step",
    "DEFAULT_URDF",
    "ArmParameters",
    "TwoLinkArm",
    "arm_coefficients",
    "read_two_link_urdf",
    "SerialArm",
    "ROBOTS",
    "robot_path",
]
