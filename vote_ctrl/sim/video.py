"""``--video``: an MP4 of the third-person camera with an overlay of step, committee size and
gripper state.

Frames are state snapshots taken on the control thread during the episode (a copy of
qpos/qvel, see :class:`~vote_ctrl.sim.session.FrameTap`); they are rendered here, after the
episode, on the calling thread, never on the control thread.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.sim.render import SnapshotRenderer
from vote_ctrl.sim.session import EpisodeResult

if TYPE_CHECKING:
    from vote_ctrl.sim.app import SimSetup


class VideoError(VoteCtrlError):
    """The video cannot be written."""


def overlay(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    """Draw text lines in a dark box at the top left of an RGB uint8 frame."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    h = 12 * len(lines) + 6
    w = max(6 * len(s) for s in lines) + 10
    draw.rectangle((0, 0, w, h), fill=(0, 0, 0))
    for i, text in enumerate(lines):
        draw.text((5, 3 + 12 * i), text, fill=(255, 255, 255))
    return np.asarray(img)


def frame_lines(ep: EpisodeResult, t_s: float, action_hz: float) -> list[str]:
    """Overlay text for clock time ``t_s``: step, committee size, gripper, success so far."""
    loop = ep.run.loop
    k = math.floor((t_s - loop.t0_s) * action_hz + 1e-9)
    steps = loop.action["step"]
    i = int(np.searchsorted(steps, k, side="right")) - 1
    committee = int(loop.action["committee"][i]) if i >= 0 else 0
    held = bool(loop.action["held"][i]) if i >= 0 else True
    arm = ep.action_stage
    j = int(np.searchsorted(arm["step"], k, side="right")) - 1
    grip = float(arm["gripper_open"][j]) if j >= 0 else float("nan")
    gtext = "open" if grip >= 0.5 else ("closed" if grip == grip else "-")
    return [
        f"step {max(k, 0)}  t {t_s - loop.t0_s:5.2f} s",
        f"committee {committee}{'  HOLD' if held else ''}",
        f"gripper {gtext}",
        ep.episode.instruction,
    ]


def write_video(path: Path, s: SimSetup, ep: EpisodeResult, config: Config) -> Path:
    """Render ``ep``'s frames to an MP4 at ``config.sim.video_fps``."""
    import imageio.v2 as imageio

    if not ep.frames:
        raise VideoError(f"{path}: the episode recorded no frames")
    if path.suffix.lower() != ".mp4":
        raise VideoError(f"{path}: --video expects a .mp4 file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    w, h = config.sim.video_width, config.sim.video_height
    renderer = SnapshotRenderer(s.scene, w, h)
    try:
        writer = imageio.get_writer(
            str(path), fps=config.sim.video_fps, codec="libx264", quality=7, macro_block_size=8
        )
    except Exception as exc:
        raise VideoError(f"{path}: cannot open the video writer: {exc}") from None
    try:
        for snap in ep.frames:
            frame = renderer.render(snap)
            writer.append_data(overlay(frame, frame_lines(ep, snap.t_s, config.control.action_hz)))
    finally:
        writer.close()
        renderer.close()
    return path
