"""``train --data lerobot:DIR``: a LeRobotDataset v3.0 read as demonstrations, by feature name.

Required features (:mod:`vote_ctrl.datasets.lerobot`): ``observation.images.image`` (an image
feature, [H, W, 3]), ``observation.state`` ([P]) and ``action`` ([D], the gripper last);
optional ``observation.images.wrist_image`` and ``extra.<name>`` (auxiliary targets). A
missing one is a one-line error naming it. Each episode's first task is its instruction; the
fps is the control rate. What vote-ctrl's export kept (provenance, seeds, task names) comes
back; a foreign dataset's episodes get their index as seed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vote_ctrl.datasets.lerobot import (
    ACTION_KEY,
    EXTRA_PREFIX,
    IMAGE_KEY,
    INFO_PATH,
    STATE_KEY,
    WRIST_KEY,
    Feature,
    LeRobotData,
    LeRobotError,
    read_dataset,
)
from vote_ctrl.policy.vote.data import DatasetMeta, DemoDataset, Demonstration, EpisodeInfo

LEROBOT_PREFIX = "lerobot:"


def open_demos(spec: str | os.PathLike[str]) -> DemoDataset:
    """The dataset ``spec`` names: ``lerobot:DIR`` a LeRobot v3.0 folder, else a folder of
    ``vote-ctrl collect``."""
    text = str(spec)
    if text.startswith(LEROBOT_PREFIX):
        return LeRobotDemos(text[len(LEROBOT_PREFIX) :])
    return DemoDataset(spec)


def dataset_location(spec: str) -> str:
    """``spec`` with its folder made absolute (the prefix kept)."""
    if spec.startswith(LEROBOT_PREFIX):
        return LEROBOT_PREFIX + str(Path(spec[len(LEROBOT_PREFIX) :]).resolve())
    return str(Path(spec).resolve())


def _vector(data: LeRobotData, key: str, what: str) -> Feature:
    ft = data.require(key, what)
    if ft.is_image or len(ft.shape) != 1:
        raise LeRobotError(
            data.root / INFO_PATH, f"{key!r} must be a vector [D], got {ft.dtype} {list(ft.shape)}"
        )
    return ft


def _image(data: LeRobotData, key: str, what: str) -> Feature:
    ft = data.require(key, what)
    if ft.dtype != "image" or len(ft.shape) != 3 or ft.shape[2] != 3:
        raise LeRobotError(
            data.root / INFO_PATH,
            f"{key!r} must be an image feature [H, W, 3], got {ft.dtype} {list(ft.shape)}",
        )
    return ft


class LeRobotDemos(DemoDataset):
    """A LeRobot v3.0 dataset as a :class:`DemoDataset` (every frame read at construction)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        data = read_dataset(self.root)
        image = _image(data, IMAGE_KEY, "the camera image")
        wrist = _image(data, WRIST_KEY, "the wrist image") if WRIST_KEY in data.features else None
        state = _vector(data, STATE_KEY, "the joints and gripper")
        action = _vector(data, ACTION_KEY, "the action taken, gripper last")
        extras = [k for k in data.features if k.startswith(EXTRA_PREFIX)]
        keys = [IMAGE_KEY, STATE_KEY, ACTION_KEY, *extras] + ([WRIST_KEY] if wrist else [])
        frames = data.frames(keys)
        ours = data.info.get("vote_ctrl")
        ours = ours if isinstance(ours, dict) else {}
        info = dict(ours.get("info") or {"source": f"LeRobot dataset {self.root}"})
        self._episodes: list[Demonstration] = []
        rows: list[EpisodeInfo] = []
        for e in data.episodes:
            at = slice(e.start, e.start + e.length)
            instruction = e.tasks[0] if e.tasks else ""
            seed = int(e.columns.get("vote_ctrl/seed", e.index))
            task = str(e.columns.get("vote_ctrl/task", info.get("task", "")))
            success = bool(e.columns.get("vote_ctrl/success", True))
            self._episodes.append(
                Demonstration(
                    images=frames[IMAGE_KEY][at],
                    proprio=np.asarray(frames[STATE_KEY][at], dtype=np.float64),
                    actions=np.asarray(frames[ACTION_KEY][at], dtype=np.float64),
                    instruction=instruction,
                    task=task,
                    seed=seed,
                    success=success,
                    extras={
                        k[len(EXTRA_PREFIX) :]: np.asarray(frames[k][at], dtype=np.float64)
                        for k in extras
                    },
                    wrist_images=None if wrist is None else frames[WRIST_KEY][at],
                )
            )
            rows.append(
                EpisodeInfo(
                    file=f"episode {e.index}",
                    length=e.length,
                    task=task,
                    instruction=instruction,
                    seed=seed,
                    success=success,
                )
            )
        self.meta = DatasetMeta(
            image_size=(image.shape[0], image.shape[1]),
            proprio_dim=state.shape[0],
            control_hz=data.fps,
            episodes=tuple(rows),
            info=info,
            action_dim=action.shape[0],
            wrist_image_size=None if wrist is None else (wrist.shape[0], wrist.shape[1]),
        )

    def episode(self, i: int) -> Demonstration:
        """Episode ``i`` (read at construction)."""
        return self._episodes[i]
