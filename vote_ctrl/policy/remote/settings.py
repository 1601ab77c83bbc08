"""``[remote]``: a policy on another machine (what is sent, how long to wait, how its actions
map onto the robot's); collected into one Config by :mod:`vote_ctrl.config`."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

from pydantic import Field

from vote_ctrl.schema import section

RemoteVariant = Literal["openvla", "oft"]
GripperConvention = Literal["bridge", "inverted", "signed"]
DeltaFrame = Literal["base", "tool"]


@section("remote")
class RemoteConfig:
    """A policy on another machine (``--policy ws://HOST:PORT`` for openpi, ``--policy
    http://HOST:PORT/act`` for OpenVLA): what is sent, how long to wait, and how the server's
    actions map onto the robot's (Bridge: ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``, m and
    rad, gripper 1 = open). Defaults: openpi's LIBERO observation names, the Bridge convention.
    """

    variant: Annotated[
        RemoteVariant,
        Field(description="http:// servers: openvla = one (7,) action per POST; oft = a chunk"),
    ] = "openvla"
    image_key: Annotated[
        str, Field(min_length=1, description="openpi: observation key of the main image")
    ] = "observation/image"
    wrist_image_key: Annotated[
        str, Field(description="openpi: key of the wrist image (empty: none is sent)")
    ] = "observation/wrist_image"
    state_key: Annotated[
        str, Field(description="openpi: key of the state (joints, rad, and gripper; empty: none)")
    ] = "observation/state"
    prompt_key: Annotated[
        str, Field(min_length=1, description="openpi: key of the instruction")
    ] = "prompt"
    image_width: Annotated[
        int,
        Field(
            ge=8,
            le=1024,
            description="images are resized with padding to this width, px (server metadata wins)",
        ),
    ] = 224
    image_height: Annotated[
        int, Field(ge=8, le=1024, description="... and this height, px (server metadata wins)")
    ] = 224
    unnorm_key: Annotated[
        str, Field(description="openvla: the dataset statistics to unnormalize with (empty: none)")
    ] = ""
    chunk_size: Annotated[
        int,
        Field(
            ge=0,
            le=256,
            description=(
                "actions used per answer (0: the server's metadata, 1 for openvla, else refused)"
            ),
        ),
    ] = 0
    action_skip: Annotated[
        int,
        Field(
            ge=0,
            le=255,
            description="leading actions of each answer dropped (a chunk that starts earlier)",
        ),
    ] = 0
    action_dims: Annotated[
        list[Annotated[int, Field(ge=0, le=63)]],
        Field(
            min_length=2,
            max_length=64,
            description=(
                "which server dim gives each number of an action in policy.action_space, the "
                "gripper last (ee_delta: dx, dy, dz, droll, dpitch, dyaw, gripper; a joint "
                "space: q_1 .. q_n, gripper)"
            ),
        ),
    ] = dataclasses.field(default_factory=lambda: [0, 1, 2, 3, 4, 5, 6])
    action_scale: Annotated[
        list[Annotated[float, Field(allow_inf_nan=False)]],
        Field(
            max_length=63,
            description=(
                "factor on each number but the gripper (server units -> m, rad, rad/s; one per "
                "action_dims entry but the last; empty: 1)"
            ),
        ),
    ] = dataclasses.field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    gripper_state_key: Annotated[
        str,
        Field(
            description=(
                "openpi: send the gripper under this key, in the server's gripper convention, "
                "and the joints alone under state_key (DROID's observation/gripper_position; "
                "empty: the gripper opening ends the state vector)"
            )
        ),
    ] = ""
    gripper: Annotated[
        GripperConvention,
        Field(
            description=(
                "server gripper: bridge = 1 open, 0 closed; inverted = 1 closed, 0 open; "
                "signed = -1 open, +1 closed (LIBERO)"
            )
        ),
    ] = "bridge"
    frame: Annotated[
        DeltaFrame,
        Field(description="frame of the server's deltas: base, or tool (rotated into base)"),
    ] = "base"
    connect_timeout_s: Annotated[
        float, Field(gt=0.0, le=120.0, description="connecting (and the metadata), s")
    ] = 5.0
    request_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=120.0,
            description="one request, sent to answered, s (then the connection is renewed)",
        ),
    ] = 2.0
    backoff_s: Annotated[
        float, Field(gt=0.0, le=60.0, description="first wait before reconnecting, s (doubles)")
    ] = 0.25
    max_backoff_s: Annotated[
        float, Field(gt=0.0, le=600.0, description="longest wait between reconnects, s")
    ] = 5.0
    max_response_bytes: Annotated[
        int,
        Field(ge=1024, le=1 << 30, description="a larger answer is refused unread, bytes"),
    ] = 8 << 20
    token_env: Annotated[
        str,
        Field(
            description=(
                "environment variable holding the server's bearer token (empty or unset: none; "
                "the token itself is never written to a run record)"
            )
        ),
    ] = "VOTE_CTRL_TOKEN"
