"""``vote-ctrl export --format lerobot SRC --out DIR``: a collected dataset (``vote-ctrl
collect``) as a LeRobotDataset v3.0 (:mod:`vote_ctrl.datasets.lerobot`).

Every step becomes a frame: the camera image (``observation.images.image``, and the wrist's
as ``observation.images.wrist_image``) as a PNG image feature, the proprio as
``observation.state`` (the joint names, then ``gripper``), the recorded action as ``action``
with the names of its space's dims, the privileged extras as ``extra.<name>``. Numbers are
float32 (LeRobot's convention). The instruction is the frame's task; fps is the dataset's
control rate. The source's provenance travels in ``info.json`` under ``vote_ctrl``, and each
episode's seed, success and task name as ``vote_ctrl/...`` columns of the episodes table.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.datasets.lerobot import (
    ACTION_KEY,
    EXTRA_PREFIX,
    IMAGE_KEY,
    STATE_KEY,
    WRIST_KEY,
    Episode,
    Feature,
    write_dataset,
)
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.paths import check_output_dir
from vote_ctrl.policy.vote.data import DatasetMeta, DemoDataset, Demonstration

FORMATS = ("lerobot",)

BRIDGE_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
"""``ee_delta``: m and rad, base frame; the gripper 1 = open."""
POSE_NAMES = ["x", "y", "z", *(f"r6_{i}" for i in range(6)), "gripper"]
"""``ee_pose`` as recorded: TCP position (m, base frame), 6D rotation, gripper open fraction."""


def _joint_names(robot: str) -> list[str] | None:
    """The joint names of the robot ``robot`` (None when it does not load here)."""
    from vote_ctrl.robot import load_robot

    try:
        return list(load_robot(robot).joint_names)
    except (VoteCtrlError, OSError):
        return None


def state_names(dim: int, joints: list[str] | None) -> list[str]:
    """Names of the proprio's ``dim`` numbers: the joints, then the gripper."""
    if joints is not None and len(joints) + 1 == dim:
        return [*joints, "gripper"]
    return [*(f"state_{i}" for i in range(dim - 1)), "gripper"]


def action_names(space: str, dim: int, joints: list[str] | None) -> list[str]:
    """Names of the action's ``dim`` numbers in the recorded ``space``, the gripper last."""
    if space == "ee_delta" and dim == len(BRIDGE_NAMES):
        return list(BRIDGE_NAMES)
    if space == "ee_pose" and dim == len(POSE_NAMES):
        return list(POSE_NAMES)
    if space == "joint_position" and joints is not None and len(joints) + 1 == dim:
        return [*joints, "gripper"]
    return [*(f"action_{i}" for i in range(dim - 1)), "gripper"]


def lerobot_features(meta: DatasetMeta, extras: dict[str, int]) -> dict[str, Feature]:
    """The features of ``meta``'s export; ``extras``: name -> width of each extra array."""
    joints = _joint_names(str(meta.info.get("robot", "")))
    space = str(meta.info.get("action_space", "ee_delta"))
    h, w = meta.image_size
    pixels = ["height", "width", "channels"]
    features = {IMAGE_KEY: Feature("image", (h, w, 3), pixels)}
    if meta.wrist_image_size is not None:
        wh, ww = meta.wrist_image_size
        features[WRIST_KEY] = Feature("image", (wh, ww, 3), pixels)
    features[STATE_KEY] = Feature(
        "float32", (meta.proprio_dim,), state_names(meta.proprio_dim, joints)
    )
    features[ACTION_KEY] = Feature(
        "float32", (meta.action_dim,), action_names(space, meta.action_dim, joints)
    )
    for name, width in extras.items():
        features[EXTRA_PREFIX + name] = Feature("float32", (width,), None)
    return features


def _frames(ep: Demonstration, features: dict[str, Feature]) -> dict[str, np.ndarray]:
    t = ep.length
    out = {IMAGE_KEY: ep.images, STATE_KEY: ep.proprio, ACTION_KEY: ep.actions}
    if WRIST_KEY in features:
        assert ep.wrist_images is not None  # DemoDataset checked it against meta.json
        out[WRIST_KEY] = ep.wrist_images
    for key in features:
        if key.startswith(EXTRA_PREFIX):
            out[key] = np.asarray(ep.extras[key[len(EXTRA_PREFIX) :]]).reshape(t, -1)
    return out


def _extras(demos: DemoDataset) -> dict[str, int]:
    """The extra arrays every episode has, with their widths (those of the first episode)."""
    if not len(demos):
        return {}
    first = demos.episode(0)
    return {
        k: int(np.asarray(v).reshape(first.length, -1).shape[1]) for k, v in first.extras.items()
    }


def export_lerobot(src: Path, out: Path) -> dict[str, Any]:
    """Write the collected dataset ``src`` as a LeRobot v3.0 dataset into ``out`` (new or
    empty); returns its ``info.json``."""
    demos = DemoDataset(src)
    meta = demos.meta
    if not len(demos):
        raise VoteCtrlError(f"{src}: the dataset has no episodes to export")
    extras = _extras(demos)
    features = lerobot_features(meta, extras)

    def episodes() -> Iterator[Episode]:
        for i in range(len(demos)):
            ep = demos.episode(i)
            missing = sorted(set(extras) - set(ep.extras))
            if missing:
                raise VoteCtrlError(
                    f"{src / meta.episodes[i].file}: no extra_{missing[0]} array, which the "
                    "first episode has"
                )
            yield Episode(
                task=ep.instruction,
                frames=_frames(ep, features),
                columns={
                    "vote_ctrl/seed": ep.seed,
                    "vote_ctrl/success": ep.success,
                    "vote_ctrl/task": ep.task,
                },
            )

    return write_dataset(
        out,
        fps=float(meta.control_hz or 5.0),
        features=features,
        episodes=episodes(),
        robot_type=meta.info.get("robot"),
        info_extra={
            "vote_ctrl": {
                "source": "vote-ctrl collect",
                "action_space": meta.info.get("action_space", "ee_delta"),
                "info": meta.info,
            }
        },
    )


def export_command(src: Path, out: Path, *, fmt: str = "lerobot", overwrite: bool = False) -> int:
    """``vote-ctrl export``: prints one line saying what was written."""
    if fmt not in FORMATS:
        raise VoteCtrlError(f"export --format {fmt}: not a format ({', '.join(FORMATS)})")
    if not (src / "meta.json").is_file():
        raise VoteCtrlError(f"export {src}: not a dataset of `vote-ctrl collect` (no meta.json)")
    check_output_dir(out, "export --out", may_exist=overwrite, hint="add --overwrite to replace it")
    if overwrite and out.is_dir():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    info = export_lerobot(src, out)
    cams = [k for k, v in info["features"].items() if v["dtype"] in ("image", "video")]
    print(
        f"exported {info['total_episodes']} episodes ({info['total_frames']} frames, "
        f"{info['fps']} fps, cameras {', '.join(cams)}) as LeRobot {info['codebase_version']} "
        f"in {time.perf_counter() - t0:.1f} s -> {out}"
    )
    return 0
