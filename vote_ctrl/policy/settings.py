"""``[policy]``: which policy a command runs, what it sees and what its actions mean;
collected into one Config by :mod:`vote_ctrl.config`."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from vote_ctrl.schema import section

ActionSpaceKind = Literal[
    "ee_delta", "ee_pose", "joint_position", "joint_relative", "joint_velocity"
]
"""What a policy's actions mean (see :mod:`vote_ctrl.control.action_space`)."""
RotationKind = Literal["rpy", "axis_angle", "quat", "rot6d"]
"""How an ``ee_pose`` action writes its rotation (see :mod:`vote_ctrl.control.rotations`)."""
GripperKind = Literal["open1", "closed1", "binary", "width_m"]
"""A policy's gripper number: 1 = open (Bridge), 1 = closed, open above a threshold, or the jaw
opening in metres."""


@section("policy")
class PolicySection:
    """Which policy a command runs and what it sees (``sim``, ``eval``, ``collect``, ``hw``,
    ``bench``); a checkpoint's own chunk size, camera and image size win (warned)."""

    name: Annotated[
        str,
        Field(
            description=(
                "default (the shipped checkpoint of the robot and task, else scripted) | scripted "
                "| a checkpoint directory | ws://HOST:PORT (openpi server) | http://HOST:PORT/act "
                "(OpenVLA server) | replay:FILE (hw); set by --policy"
            )
        ),
    ] = "default"
    chunk: Annotated[
        int,
        Field(
            ge=1,
            le=256,
            description=(
                "actions per chunk of the scripted expert and of a replay (a checkpoint says "
                "its own); set by --chunk"
            ),
        ),
    ] = 8
    camera: Annotated[
        str,
        Field(
            description=(
                "camera the policy sees (a camera of the scene: policy, third_person, wrist); a "
                "checkpoint trained on another camera wins"
            )
        ),
    ] = "policy"
    image_width: Annotated[
        int,
        Field(
            ge=8, le=640, description="policy camera image width when the policy does not say, px"
        ),
    ] = 64
    image_height: Annotated[
        int, Field(ge=8, le=480, description="policy camera image height, px")
    ] = 64
    action_space: Annotated[
        ActionSpaceKind,
        Field(
            description=(
                "what the actions mean: ee_delta (Bridge [dx dy dz droll dpitch dyaw g]) | "
                "ee_pose (absolute TCP pose [x y z, rotation, g], m, base frame) | "
                "joint_position (absolute, rad) | joint_relative (offsets from the joints at the "
                "observation) | joint_velocity (rad/s over each step); a checkpoint says its own"
            )
        ),
    ] = "ee_delta"
    rotation: Annotated[
        RotationKind,
        Field(
            description=(
                "ee_pose: the rotation's form: rpy (R = Rz(yaw) Ry(pitch) Rx(roll), rad) | "
                "axis_angle (rotation vector, rad) | quat (qx qy qz qw, unit) | rot6d (R's "
                "first two columns)"
            )
        ),
    ] = "rpy"
    gripper: Annotated[
        GripperKind,
        Field(
            description=(
                "the gripper number: open1 (1 open, 0 closed) | closed1 (1 closed) | binary "
                "(open above gripper_threshold) | width_m (jaw opening, m)"
            )
        ),
    ] = "open1"
    gripper_threshold: Annotated[
        float, Field(ge=-10.0, le=10.0, description="binary gripper: open above this value")
    ] = 0.5
