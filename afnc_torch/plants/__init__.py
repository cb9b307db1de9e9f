"""Plants: companion-form systems of eq. (1) and the arms' common base (``base``), the two-link manipulator of
eq. (25) (``two_link``, its fast RK4 paths in ``two_link_kernels``) and any serial arm from its URDF
(``serial``: rigid-body dynamics in ``rbd``, generated code in ``rbd_codegen``, single-arm float paths in
``serial_float``)."""

from .base import INTEGRATORS, ArmSystem, CompanionSystem, rk4, rk4_step, semi_implicit_euler_step
from .mujoco_arm import MujocoArm
from .serial import ROBOTS, SerialArm, robot_path
from .two_link import DEFAULT_URDF, ArmParameters, TwoLinkArm, arm_coefficients, read_two_link_urdf

__all__ = [
    "INTEGRATORS",
    "CompanionSystem",
    "ArmSystem",
    "rk4",
    "rk4_step",
    "semi_implicit_euler_step",
    "DEFAULT_URDF",
    "ArmParameters",
    "TwoLinkArm",
    "arm_coefficients",
    "read_two_link_urdf",
    "SerialArm",
    "MujocoArm",
    "ROBOTS",
    "robot_path",
]
