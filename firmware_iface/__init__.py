"""Interfaces between rockstep and the robot: driver and camera contracts, message types, errors.

Runtime code sees only these types; serial, CAN and simulated backends implement the transports.
"""
from firmware_iface.errors import (
    ArmRefused,
    CameraError,
    CameraTimeout,
    CommandRejected,
    DriverClosed,
    DriverDisconnected,
    DriverError,
    DriverOpenError,
    DriverTimeout,
)
from firmware_iface.messages import (
    JOINT_NAMES,
    JOINTS_PER_LEG,
    LEG_NAMES,
    N_JOINTS,
    N_LEGS,
    Fault,
    JointCommand,
    JointLimits,
    RobotState,
)
from firmware_iface.driver import DriverHealth, RobotDriver
from firmware_iface.camera import CameraIntrinsics, StereoCamera, StereoFrame

__all__ = [
    "ArmRefused", "CameraError", "CameraTimeout", "CommandRejected", "DriverClosed", "DriverDisconnected",
    "DriverError", "DriverOpenError", "DriverTimeout", "JOINT_NAMES", "JOINTS_PER_LEG",
    "LEG_NAMES", "N_JOINTS", "N_LEGS", "Fault", "JointCommand", "JointLimits", "RobotState",
    "DriverHealth", "RobotDriver", "CameraIntrinsics", "StereoCamera", "StereoFrame",
]
