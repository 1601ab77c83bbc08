"""``--video FILE.mp4``: an H.264 MP4 of every episode of the run, one after the other, seen
by the scene's ``video`` camera, with a text band below the image (step, time, committee size,
gripper; episode, seed and the result so far; instruction).

Frames are state snapshots taken on the control thread during an episode (a copy of
qpos/qvel, see :class:`~vote_ctrl.sim.session.FrameTap`); they are rendered here right after
that episode, on the calling thread, never on the control thread, and let go
(:class:`VideoRecorder`). The band says "success at step N" from step N on, never before.

Camera: ``video`` when the scene has one (sim/scenes/tabletop.xml: the whole workspace from
the side, at a distance), else ``third_person``.

Frame layout (:func:`frame_size`): the camera image of ``sim.video_width`` x
``sim.video_height`` px fills the top left, pixel for pixel as rendered; below it a dark band
of :data:`BAND_HEIGHT_PX` (40) px holds the text, so no text covers the scene. H.264 (yuv420p)
needs even dimensions: an odd width gains one band-coloured column on the right, an odd height
one more band row. The default 320 x 240 image gives 320 x 280 frames. Text that does not fit
a narrow frame is clipped at its right edge.

Paths: :func:`check_video_path` refuses a path that cannot be written (wrong extension, a
missing or read-only folder, a directory) before anything runs; it never creates a directory.
An existing file is replaced. :func:`write_video` turns every failure to render or encode into
a :class:`VideoError` naming the path, and removes what it wrote of an unfinished file.
"""

from __future__ import annotations

import contextlib
import math
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.paths import create_error
from vote_ctrl.sim.render import ImageArray, SnapshotRenderer
from vote_ctrl.sim.scene import THIRD_PERSON_CAMERA, SimScene
from vote_ctrl.sim.session import EpisodeResult
from vote_ctrl.sim.variation import SceneBase, SceneDraw, SceneVariation

VIDEO_CAMERA = "video"
"""The scene camera the video uses when the scene has it (else ``third_person``)."""
VIDEO_SUFFIX = ".mp4"
"""The only file name extension accepted (any case)."""
BAND_HEIGHT_PX = 40
"""Height of the text band below the camera image, px (3 lines of 12 px + 2 px margins)."""
BAND_RGB = (24, 24, 24)
"""Colour of the text band."""
TEXT_RGB = (255, 255, 255)
_LINE_PX = 12
_MARGIN_PX = 2
_TEXT_X_PX = 5


class VideoError(VoteCtrlError):
    """The video cannot be written (names the path and the problem)."""


# -- paths -------------------------------------------------------------------------------------


def check_video_path(path: str | Path) -> Path:
    """``path`` as the ``--video`` output, checked before anything runs; the absolute path
    (symbolic links resolved, ``~`` expanded).

    Refused (:class:`VideoError` naming the path and the problem): a name not ending in
    ``.mp4``; an existing directory or other non-file; a parent folder that does not exist
    (it is never created) or is not a folder; a folder where no file can be created (probed
    by creating and removing a temporary file: permission bits say nothing to root, and
    ``/proc`` or a read-only mount refuse whatever the bits say); an existing file that cannot
    be opened for writing. An existing regular file is allowed: :func:`write_video` replaces
    it. Nothing is left behind.
    """
    shown = f"--video {path}"
    p = Path(path).expanduser()
    if p.suffix.lower() != VIDEO_SUFFIX:
        got = f"{p.suffix!r}" if p.suffix else "none"
        if p.name.lower() == VIDEO_SUFFIX:  # ".mp4" alone is a hidden name without extension
            got = f"none, {p.name!r} is a name without one"
        raise VideoError(
            f"{shown}: expected a file name ending in {VIDEO_SUFFIX} (an H.264 MP4 is "
            f"written; extension given: {got})"
        )
    try:
        p = p.resolve()
    except (OSError, RuntimeError) as exc:  # a symbolic-link loop (RuntimeError in 3.11)
        raise VideoError(f"{shown}: cannot resolve the path ({exc})") from None
    if p.is_dir():
        raise VideoError(f"{shown}: is a directory (give a file name ending in .mp4)")
    if p.exists() and not p.is_file():
        raise VideoError(f"{shown}: exists and is not a regular file")
    parent = p.parent
    if not parent.is_dir():
        raise VideoError(f"{shown}: {_missing_parent(parent)}")
    _probe_create(parent, shown)
    if p.exists():
        try:
            with open(p, "ab"):  # appends nothing: the file is left as it is
                pass
        except OSError as exc:
            raise VideoError(
                f"{shown}: the existing file cannot be written ({exc.strerror or exc})"
            ) from None
    return p


def _missing_parent(parent: Path) -> str:
    """Why ``parent`` (not a directory) cannot hold the file."""
    if parent.exists():
        return f"its parent {parent} is not a directory"
    for above in parent.parents:
        if above.exists():
            if not above.is_dir():
                return f"its parent {parent} does not exist ({above} is not a directory)"
            break
    return f"its parent {parent} does not exist (create it first; --video creates no folders)"


def _probe_create(directory: Path, shown: str) -> None:
    """VideoError unless a file can be created (and is removed again) in ``directory``."""
    exc = create_error(directory)
    if exc is not None:
        raise VideoError(f"{shown}: cannot create a file in {directory} ({exc.strerror or exc})")


# -- frames ------------------------------------------------------------------------------------


def video_camera(scene: SimScene) -> str:
    """The camera the video uses: ``video`` when the scene has it, else ``third_person``."""
    found = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_CAMERA, VIDEO_CAMERA)
    return VIDEO_CAMERA if found >= 0 else THIRD_PERSON_CAMERA


def frame_size(width: int, height: int) -> tuple[int, int]:
    """(width, height) in px of the video frames for a ``width`` x ``height`` camera image:
    the image plus the text band below it, each rounded up to even (H.264)."""
    return width + width % 2, height + BAND_HEIGHT_PX + height % 2


def add_text_band(image: ImageArray, lines: list[str]) -> ImageArray:
    """A new frame: ``image`` (RGB uint8 [h, w, 3]) unchanged at the top left, the text band
    with up to three ``lines`` below it; size :func:`frame_size` (w, h). No pixel of the image
    is drawn on."""
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    out_w, out_h = frame_size(w, h)
    frame = np.empty((out_h, out_w, 3), dtype=np.uint8)
    frame[:] = BAND_RGB
    frame[:h, :w] = image
    band = Image.new("RGB", (out_w, out_h - h), BAND_RGB)
    draw = ImageDraw.Draw(band)
    for i, text in enumerate(lines[: BAND_HEIGHT_PX // _LINE_PX]):
        draw.text((_TEXT_X_PX, _MARGIN_PX + _LINE_PX * i), text, fill=TEXT_RGB)
    frame[h:] = np.asarray(band)
    return frame


def result_text(ep: EpisodeResult, step: int | None = None) -> str:
    """The episode's seed and outcome as known at action step ``step`` (None: at its end):
    a success shows from the step it happened, the final outcome from the last step."""
    loop = ep.run.loop
    last = step is None or step >= ep.steps - 1
    # steps_to_success counts the steps run: the success came during step steps_to_success - 1
    sts = ep.steps_to_success
    if ep.success and (step is None or sts is None or step >= sts - 1):
        at = f" at step {sts}" if sts is not None else ""
        outcome = f"success{at}"
    elif not last:
        outcome = "running"
    elif loop.interrupted:
        outcome = f"interrupted ({loop.stopped_by}) at step {ep.steps}"
    else:
        outcome = f"no success in {ep.steps} steps"
    return f"seed {ep.seed}   result: {outcome}"


def frame_lines(ep: EpisodeResult, t_s: float, action_hz: float, episode: str = "") -> list[str]:
    """Band text for clock time ``t_s`` (s): step, time since the loop start (s), committee
    size (HOLD when the arm held its pose), commanded gripper; the episode (``episode``, e.g.
    ``"episode 2/5   "``), seed and result so far; the instruction."""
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
        f"step {max(k, 0)}   t {t_s - loop.t0_s:5.2f} s   committee {committee}"
        f"{'  HOLD' if held else ''}   gripper {gtext}",
        episode + result_text(ep, max(k, 0)),
        ep.episode.instruction,
    ]


# -- writing -----------------------------------------------------------------------------------


def _has_movie_box(path: Path) -> bool:
    """True when the MP4 at ``path`` has its top-level ``moov`` box (written last, when the
    encoder finishes: without it no player opens the file)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            pos = 0
            while pos + 8 <= size:
                f.seek(pos)
                n, kind = struct.unpack(">I4s", f.read(8))
                if kind == b"moov":
                    return True
                if n == 1:  # 64-bit size follows
                    n = struct.unpack(">Q", f.read(8))[0]
                if n < 8:  # 0: "to the end of the file"; < 8: not an MP4 box
                    return False
                pos += n
    except OSError:
        return False
    return False


def _first_line(exc: BaseException) -> str:
    """``exc`` in one line (imageio-ffmpeg appends the ffmpeg command on further lines)."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


class VideoRecorder:
    """One MP4 for a series of episodes: :meth:`add` renders an episode's frames right after
    it ends (in its scene draw) and appends them; :meth:`close` finishes the file.

    Failures are :class:`VideoError` naming the path (never a traceback); after one, what was
    written is removed and the recorder refuses further episodes (``error`` keeps why), so the
    run goes on and is recorded while the video is reported lost.
    """

    def __init__(self, path: str | Path, scene: SimScene, camera: str, config: Config) -> None:
        self.target = check_video_path(path)
        self.shown = f"--video {path}"
        self.scene = scene
        self.policy_camera = camera
        self.config = config
        self.fps = config.sim.video_fps
        self.error: str | None = None
        self.episodes = 0
        self.total: int | None = None
        """Episodes the run asked for (the band says "episode i/total")."""
        self._renderer: SnapshotRenderer | None = None
        self._writer: Any = None

    def _open(self) -> None:
        import imageio_ffmpeg  # type: ignore[import-untyped]  # no stubs, no py.typed

        w, h = self.config.sim.video_width, self.config.sim.video_height
        try:
            self._renderer = SnapshotRenderer(self.scene, w, h, camera=video_camera(self.scene))
        except ValueError as exc:
            raise VideoError(f"{self.shown}: {exc}") from None
        out_w, out_h = frame_size(w, h)
        self._writer = imageio_ffmpeg.write_frames(
            f"file:{self.target}",  # "file:": no ffmpeg protocol is read from "a:b.mp4"
            (out_w, out_h),
            fps=self.fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            quality=7,
            macro_block_size=1,  # the size is already even; never let ffmpeg rescale
            ffmpeg_log_level="error",
        )
        self._writer.send(None)  # starts ffmpeg

    def add(self, ep: EpisodeResult) -> None:
        """Render and append ``ep``'s frames (nothing after an error)."""
        if self.error is not None:
            return
        try:
            if self._writer is None:
                self._open()
            assert self._renderer is not None
            self.episodes += 1
            of = f"/{self.total}" if self.total else ""
            label = f"episode {self.episodes}{of}   "
            with _episode_scene(self.scene, self.policy_camera, ep, self.config):
                for snap in ep.frames:
                    image = self._renderer.render(snap)
                    lines = frame_lines(ep, snap.t_s, self.config.control.action_hz, label)
                    self._writer.send(np.ascontiguousarray(add_text_band(image, lines)))
        except VideoError as exc:
            self._fail(str(exc))
        except (OSError, RuntimeError, ValueError) as exc:
            self._fail(self._why(exc))

    def close(self) -> Path | None:
        """Finish the file: its path, or None (no episode recorded a frame, or an error)."""
        if self._writer is None:
            if self.error is None and not self.episodes:
                return None
            if self.error is None:
                self._fail(f"{self.shown}: the episodes recorded no frames")
            return None
        try:
            self._writer.close()  # waits for ffmpeg to write the file's end
            self._writer = None
            if not _has_movie_box(self.target):
                self._fail(
                    f"{self.shown}: the encoder did not finish the file (see ffmpeg's messages "
                    "above)"
                )
        except (OSError, RuntimeError, ValueError) as exc:
            self._writer = None
            self._fail(self._why(exc))
        finally:
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None
        return self.target if self.error is None else None

    def _why(self, exc: BaseException) -> str:
        why = _first_line(exc)
        if "Broken pipe" in why:  # ffmpeg quit (it printed why, above)
            why += "; the encoder quit, see its messages above"
        return f"{self.shown}: cannot write the video ({why})"

    def _fail(self, message: str) -> None:
        self.error = message
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
            self._writer = None
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        with contextlib.suppress(OSError):
            self.target.unlink()


def write_video(
    path: str | Path, scene: SimScene, camera: str, ep: EpisodeResult, config: Config
) -> Path:
    """Render one episode ``ep`` to an H.264 MP4 at ``config.sim.video_fps`` and return its
    absolute path (:class:`VideoRecorder` for one episode).

    Raises:
        VideoError: the path is refused, the episode recorded no frames, or rendering or
            encoding failed; what was written of the file is removed.
    """
    rec = VideoRecorder(path, scene, camera, config)
    if not ep.frames:
        raise VideoError(f"{rec.shown}: the episode recorded no frames")
    rec.add(ep)
    out = rec.close()
    if out is None:
        raise VideoError(rec.error or f"{rec.shown}: no video written")
    return out


@contextlib.contextmanager
def _episode_scene(
    scene: SimScene, camera_name: str, ep: EpisodeResult, config: Config
) -> Iterator[None]:
    """``scene``'s model as the policy saw episode ``ep`` (``[scene]``: lights, colours,
    textures, distractors; the policy camera moved, not the video's) for the block, then as
    the scene file has it."""
    variation = SceneVariation(config.scene)
    if variation.is_identity:
        yield
        return
    model, camera = scene.model, scene.camera_id(camera_name)
    base = SceneBase.of_scene(scene)
    try:
        variation.draw(ep.seed, ep.episode).apply(model, base, camera)
        yield
    finally:
        SceneDraw().apply(model, base, camera)
