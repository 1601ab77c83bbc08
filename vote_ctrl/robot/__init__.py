"""Robot description (robot.toml + MJCF) -> limits, poses, MuJoCo and Pinocchio models."""

from vote_ctrl.robot.description import (
    ActionSpec,
    Box,
    GripperSpec,
    JointSpec,
    RobotDescription,
    Workspace,
    load_description,
)
from vote_ctrl.robot.errors import RobotDescriptionError
from vote_ctrl.robot.model import Robot, RobotKinematics, load_robot

__all__ = [
    "ActionSpec",
    "Box",
    "GripperSpec",
    "JointSpec",
    "Robot",
    "RobotDescription",
    "RobotDescriptionError",
    "RobotKinematics",
    "Workspace",
    "load_description",
    "load_robot",
]
