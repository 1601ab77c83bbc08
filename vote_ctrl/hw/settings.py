"""``[hw]``: what `vote-ctrl hw` runs with (cameras, instruction, homing speed, length);
collected into one Config by :mod:`vote_ctrl.config`."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from vote_ctrl.schema import section


@section("hw")
class HwSection:
    """`vote-ctrl hw`: the camera sources, the instruction, homing, the run's length."""

    policy_camera: Annotated[
        str,
        Field(
            min_length=1,
            description=(
                "the policy's main camera, an observation source (vote-ctrl list sources): "
                "opencv:/dev/video0 | opencv:INDEX | opencv:FILE.mp4 | emulator (an emulated "
                "arm's scene, vote-ctrl emulate --task) | none (not set: a policy that sees a "
                "camera is refused); set by --camera"
            ),
        ),
    ] = "none"
    wrist_camera: Annotated[
        str,
        Field(min_length=1, description="the wrist camera (same forms; none: no wrist view)"),
    ] = "none"
    instruction: Annotated[
        str, Field(description="instruction given to the policy without an emulator scene")
    ] = "pick up the red cube"
    home_speed_rad_s: Annotated[
        float, Field(gt=0.0, le=2.0, description="peak joint speed of the move to home, rad/s")
    ] = 0.3
    max_steps: Annotated[
        int,
        Field(
            ge=0,
            le=1_000_000,
            description="action steps (0: the task's limit, or a replay's length)",
        ),
    ] = 0
