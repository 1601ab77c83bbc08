"""The simulator's configuration sections: ``[sim]`` (episodes, video, the scripted expert) and
``[scene]`` (per-episode scene variation); collected into one Config by :mod:`vote_ctrl.config`."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

from pydantic import Field

from vote_ctrl.schema import section


@section("sim")
class SimSection:
    """`vote-ctrl sim` / `eval` / `collect`: episodes, video, the scripted expert's noise and
    motion (the policy and what it sees: ``[policy]``)."""

    episodes: Annotated[int, Field(ge=1, le=100000, description="episodes per run")] = 1
    video_width: Annotated[int, Field(ge=16, le=640, description="--video frame width, px")] = 320
    video_height: Annotated[int, Field(ge=16, le=480, description="--video frame height, px")] = 240
    video_fps: Annotated[
        float, Field(gt=0.0, le=100.0, description="--video frames per second of simulated time")
    ] = 20.0
    noise_translation_m: Annotated[
        float,
        Field(ge=0.0, le=0.05, description="expert noise: gaussian sigma on translation deltas, m"),
    ] = 0.0
    noise_rotation_rad: Annotated[
        float,
        Field(ge=0.0, le=0.25, description="expert noise: gaussian sigma on rotation deltas, rad"),
    ] = 0.0
    wrong_mode_prob: Annotated[
        float,
        Field(
            ge=0.0,
            le=1.0,
            description="expert noise: probability of a wrong-mode chunk (wrong cube or gripper)",
        ),
    ] = 0.0
    expert_square_up: Annotated[
        bool,
        Field(
            description=(
                "scripted expert: turn the fingers square to the cube before descending (false: "
                "keep the yaw)"
            )
        ),
    ] = True


Range = Annotated[
    list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)
]
TableTexture = Literal["plain", "checker", "grain"]
DistractorShape = Literal["box", "cylinder", "sphere"]
RGB = Annotated[list[Annotated[float, Field(ge=0.0, le=1.0)]], Field(min_length=3, max_length=3)]
DISTRACTOR_PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.93, 0.80, 0.12),  # yellow
    (0.55, 0.25, 0.70),  # purple
    (0.95, 0.50, 0.10),  # orange
    (0.92, 0.92, 0.92),  # white
    (0.15, 0.15, 0.15),  # black
    (0.10, 0.70, 0.75),  # cyan
    (0.95, 0.55, 0.70),  # pink
    (0.45, 0.30, 0.18),  # brown
)
"""The default distractor colours: none of them near pick_cube's red, green and blue."""


@section("scene")
class SceneVariationConfig:
    """How each episode's scene differs from the scene file, drawn from the episode's seed
    (the same draw wherever the episode runs). Each key is a range ``[lo, hi]``: a value is
    drawn uniformly in it per episode; ``[v, v]`` fixes it (``vote-ctrl eval --shift
    KEY=V``). The defaults change nothing (the scene as written). Magnitudes are drawn, their
    directions (camera shift and rotation axis, light tilt axis, tint) from the same stream.
    """

    light_scale: Annotated[
        Range, Field(description="factor on every light's diffuse and on the headlight")
    ] = dataclasses.field(default_factory=lambda: [1.0, 1.0])
    light_tilt_deg: Annotated[
        Range, Field(description="directional lights tilted by this angle, deg (random axis)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    light_tint: Annotated[
        Range, Field(description="light colour: each channel scaled by 1 +- this (random signs)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    camera_shift_m: Annotated[
        Range, Field(description="policy camera moved by this distance, m (random direction)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    camera_rotate_deg: Annotated[
        Range, Field(description="policy camera turned by this angle, deg (random axis)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    camera_fovy_deg: Annotated[
        Range, Field(description="added to the policy camera's field of view, deg")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    table_tint: Annotated[
        Range, Field(description="table colour: each channel scaled by 1 +- this (random signs)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    placement_scale: Annotated[
        Range,
        Field(description="the task's placement rectangle scaled about its centre (fixed: lo)"),
    ] = dataclasses.field(default_factory=lambda: [1.0, 1.0])
    object_tint: Annotated[
        Range,
        Field(description="cube and bowl colours: each channel scaled by 1 +- this (random signs)"),
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    table_textures: Annotated[
        list[TableTexture],
        Field(min_length=1, description="the table top's look, one drawn per episode"),
    ] = dataclasses.field(default_factory=lambda: ["plain"])
    distractors: Annotated[
        Range,
        Field(description="extra objects on the table (a whole number drawn in [lo, hi])"),
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    distractor_shapes: Annotated[
        list[DistractorShape],
        Field(min_length=1, description="each distractor's shape, drawn from these"),
    ] = dataclasses.field(default_factory=lambda: ["box", "cylinder", "sphere"])
    distractor_colors: Annotated[
        list[RGB],
        Field(
            min_length=1,
            description="each distractor rgb, drawn from these (skipped: near a task colour)",
        ),
    ] = dataclasses.field(default_factory=lambda: [list(c) for c in DISTRACTOR_PALETTE])
    distractor_size_m: Annotated[
        Range, Field(description="a distractor's half size (box, cylinder radius, sphere), m")
    ] = dataclasses.field(default_factory=lambda: [0.012, 0.022])
