"""``--video``: the output path checked before the run, the ``video`` camera showing the task,
the text band beside (not over) the image, and write errors as one-line VideoErrors.

One short scripted episode (WidowX, pick_cube, seed 0, 10 frames per second) is shared by the
tests that need frames; the video is written from it once.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import mujoco
import numpy as np
import pytest

from vote_ctrl.app.policy import policy_inference
from vote_ctrl.app.sim import SimSetup, setup
from vote_ctrl.config import Config, load_config
from vote_ctrl.robot import load_robot
from vote_ctrl.sim.render import SnapshotRenderer
from vote_ctrl.sim.scene import (
    THIRD_PERSON_CAMERA,
    SimScene,
    SimSnapshot,
    build_scene,
    scene_file,
    task_for_robot,
)
from vote_ctrl.sim.session import EpisodeResult, run_episode
from vote_ctrl.sim.tasks import load_task
from vote_ctrl.sim.video import (
    BAND_HEIGHT_PX,
    BAND_RGB,
    VIDEO_CAMERA,
    VideoError,
    add_text_band,
    check_video_path,
    frame_lines,
    frame_size,
    video_camera,
    write_video,
)

# -- check_video_path --------------------------------------------------------------------------


def refused(path: str | Path, *words: str) -> str:
    """The one-line message of the VideoError for ``path``; it names the path and ``words``."""
    with pytest.raises(VideoError) as info:
        check_video_path(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg, msg
    for word in words:
        assert word in msg, msg
    return msg


@pytest.mark.parametrize("name", ["x.avi", "x", "x.mp4.part", ".mp4"])
def test_refuses_other_extensions_and_says_what_is_accepted(tmp_path: Path, name: str) -> None:
    refused(tmp_path / name, ".mp4")
    assert list(tmp_path.iterdir()) == []


def test_a_missing_parent_is_refused_and_never_created(tmp_path: Path) -> None:
    refused(tmp_path / "missing" / "deeper" / "x.mp4", "does not exist")
    assert list(tmp_path.iterdir()) == []
    root_dir = Path("/nonexistent_dir")
    if root_dir.exists():
        pytest.skip("/nonexistent_dir exists on this machine")
    refused(root_dir / "x.mp4", "/nonexistent_dir does not exist")
    assert not root_dir.exists()


def test_a_parent_that_is_a_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("a file")
    refused(tmp_path / "notes.txt" / "x.mp4", "is not a directory")
    refused(tmp_path / "notes.txt" / "a" / "x.mp4", "is not a directory")
    refused("/etc/passwd/x.mp4", "/etc/passwd is not a directory")


def test_a_folder_that_refuses_new_files_is_refused() -> None:
    # /proc refuses file creation whatever the permission bits say, even to root.
    refused("/proc/x.mp4", "cannot create a file in /proc")


def test_a_read_only_folder_is_refused(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        try:  # root ignores the bits: the check probes, so must the test
            fd, probe = tempfile.mkstemp(dir=ro)
        except OSError:
            pass
        else:
            os.close(fd)
            os.unlink(probe)
            pytest.skip("this user can create files in a 0o555 folder (root)")
        refused(ro / "x.mp4", "cannot create a file in", "Permission denied")
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_an_existing_directory_is_refused(tmp_path: Path) -> None:
    (tmp_path / "clip.mp4").mkdir()
    refused(tmp_path / "clip.mp4", "is a directory")


def test_a_writable_folder_is_accepted_and_left_as_it_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert check_video_path(tmp_path / "x.MP4") == (tmp_path / "x.MP4").resolve()
    assert list(tmp_path.iterdir()) == []  # the probe file is gone, nothing created
    monkeypatch.chdir(tmp_path)
    assert check_video_path("out.mp4") == tmp_path.resolve() / "out.mp4"
    old = tmp_path / "old.mp4"
    old.write_bytes(b"an older video")
    assert check_video_path(str(old)) == old.resolve()  # replaced later, untouched now
    assert old.read_bytes() == b"an older video"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mp4"]


# -- the episode -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Recorded:
    s: SimSetup
    ep: EpisodeResult
    path: Path
    """The video written from ``ep``."""
    frames: np.ndarray
    """Its frames read back, [n, height, width, 3]."""

    @property
    def config(self) -> Config:
        return self.s.config


@pytest.fixture(scope="module")
def rec(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    overrides = ["policy.name=scripted", "planner.mode=thread", "sim.video_fps=10"]
    s = setup(load_config(robot="widowx", overrides=overrides))
    with policy_inference(s.config, s.host) as inference:
        ep = run_episode(
            s.config, s.robot, s.scene, s.task, inference, 0, video_fps=s.config.sim.video_fps
        )
    assert ep.success and ep.frames
    path = tmp_path_factory.mktemp("video") / "ep.mp4"
    assert write_video(path, s.scene, s.camera, ep, s.config) == path.resolve()
    return Recorded(s, ep, path, np.asarray(iio.imread(path)))


@pytest.fixture
def renderer(rec: Recorded) -> Iterator[SnapshotRenderer]:
    sim = rec.config.sim
    r = SnapshotRenderer(rec.s.scene, sim.video_width, sim.video_height, camera=VIDEO_CAMERA)
    yield r
    r.close()


def cube_moved_away(scene: SimScene, snap: SimSnapshot, name: str) -> SimSnapshot:
    """``snap`` with the cube ``name`` 10 m below the floor (out of every view)."""
    qpos = np.array(snap.qpos)
    qpos[scene.object(name).qpos_adr + 2] = -10.0
    return dataclasses.replace(snap, qpos=qpos)


def project(scene: SimScene, camera: str, point: np.ndarray, width: int, height: int) -> Any:
    """Pixel (column, row) of the world ``point`` (m) in a ``width`` x ``height`` image of the
    fixed ``camera`` (MuJoCo's pinhole: vertical field of view ``fovy``)."""
    data = scene.new_data()
    mujoco.mj_kinematics(scene.model, data)
    mujoco.mj_camlight(scene.model, data)
    cid = scene.camera_id(camera)
    rot = data.cam_xmat[cid].reshape(3, 3)  # columns: right, up, backward
    c = rot.T @ (np.asarray(point, dtype=float) - data.cam_xpos[cid])
    assert c[2] < 0, "behind the camera"
    focal = 0.5 * height / math.tan(math.radians(scene.model.cam_fovy[cid]) / 2)  # px
    return np.array([width / 2 + focal * c[0] / -c[2], height / 2 - focal * c[1] / -c[2]])


@pytest.mark.slow
def test_the_scene_has_the_video_camera_and_the_video_uses_it(rec: Recorded) -> None:
    assert video_camera(rec.s.scene) == VIDEO_CAMERA


@pytest.mark.filterwarnings("ignore:Attach conflict")
def test_a_scene_without_the_video_camera_falls_back_to_third_person(tmp_path: Path) -> None:
    xml = scene_file().read_text()
    start = xml.index('<camera name="video"')
    bare = xml[:start] + xml[xml.index("/>", start) + 2 :]
    (tmp_path / "bare.xml").write_text(bare)
    scene = build_scene(load_robot("widowx"), scene=tmp_path / "bare.xml")
    assert video_camera(scene) == THIRD_PERSON_CAMERA


def test_every_robots_workspace_and_the_lift_are_in_the_video_view() -> None:
    """The placement rectangle of each robot sharing the tabletop scene, from the table to
    0.15 m above it (the lift), and the base lie inside the image, off its edges."""
    task = load_task("pick_cube")
    widowx = load_robot("widowx")
    scene = build_scene(widowx)
    w, h = 320, 240
    for name in ("widowx", "piper", "openarm"):
        place = task_for_robot(task, load_robot(name)).placement
        for x in place.x_m:
            for y in place.y_m:
                for z in (0.0, 0.15):
                    u, v = project(scene, VIDEO_CAMERA, np.array([x, y, z]), w, h)
                    assert 0.05 * w < u < 0.95 * w and 0.05 * h < v < 0.95 * h, (name, x, y, z)
    u, v = project(scene, VIDEO_CAMERA, np.zeros(3), w, h)
    assert 0.05 * w < u < 0.95 * w and 0.05 * h < v < 0.95 * h


@pytest.mark.slow
def test_the_whole_arm_stays_in_the_video_view(rec: Recorded) -> None:
    """Every robot body (its frame origin) in every frame of the episode projects inside
    the image, off its edges: the arm is seen whole, base included, as it moves."""
    scene, sim = rec.s.scene, rec.config.sim
    w, h = sim.video_width, sim.video_height
    data = scene.new_data()
    bodies = np.flatnonzero(scene.robot_body)
    assert bodies.size >= 5
    for snap in rec.ep.frames[::4]:
        scene.load_snapshot(data, snap)
        for b in bodies:
            u, v = project(scene, VIDEO_CAMERA, data.xpos[b], w, h)
            assert 0.03 * w < u < 0.97 * w and 0.03 * h < v < 0.97 * h, (b, u, v)


@pytest.mark.slow
def test_the_video_camera_sees_the_target_cube_on_the_table_and_lifted(
    rec: Recorded, renderer: SnapshotRenderer
) -> None:
    """Removing the target cube from the first and the last frame changes the pixels where
    the camera's projection puts it: the camera shows the cube, and the lift moves it up."""
    scene, ep = rec.s.scene, rec.ep
    target = ep.episode.target_name
    w, h = renderer.width, renderer.height
    seen = []
    for snap in (ep.frames[0], ep.frames[-1]):
        data = scene.new_data()
        scene.load_snapshot(data, snap)
        where = project(scene, VIDEO_CAMERA, scene.object_position(data, target), w, h)
        with_cube = renderer.render(snap).astype(int)
        without = renderer.render(cube_moved_away(scene, snap, target)).astype(int)
        rows, cols = np.nonzero(np.abs(with_cube - without).max(axis=2) > 40)
        assert rows.size >= 30, f"the cube covers {rows.size} px"
        np.testing.assert_allclose([cols.mean(), rows.mean()], where, atol=5.0)
        seen.append(where)
    assert seen[1][1] < seen[0][1] - 10  # lifted: higher in the image by > 10 px (~2.5 cm)


@pytest.mark.slow
def test_the_video_has_the_documented_frames(rec: Recorded) -> None:
    sim = rec.config.sim
    n, height, width, channels = rec.frames.shape
    assert (width, height) == frame_size(sim.video_width, sim.video_height) == (320, 280)
    assert channels == 3 and n == len(rec.ep.frames)


@pytest.mark.slow
def test_the_band_is_below_the_image_and_the_image_is_the_render(
    rec: Recorded, renderer: SnapshotRenderer
) -> None:
    h = renderer.height
    for i in (0, len(rec.ep.frames) - 1):
        image = renderer.render(rec.ep.frames[i]).astype(float)
        got = rec.frames[i].astype(float)
        # The image part is the camera image (up to H.264 loss), its top left corner (where
        # an overlay box would be) included.
        assert np.abs(got[:h] - image).mean() < 4.0
        assert np.abs(got[:50, :160] - image[:50, :160]).mean() < 6.0
        band = got[h:]
        assert band.shape[0] == BAND_HEIGHT_PX
        assert np.abs(np.median(band.reshape(-1, 3), axis=0) - BAND_RGB).max() < 10
        bright = (band.mean(axis=2) > 128).mean()
        assert 0.01 < bright < 0.4, bright  # text, in the band
    assert np.abs(rec.frames[0][h:].astype(int) - rec.frames[-1][h:]).max() > 100  # new text


@pytest.mark.slow
def test_add_text_band_leaves_the_image_alone(rec: Recorded, renderer: SnapshotRenderer) -> None:
    snap = rec.ep.frames[len(rec.ep.frames) // 2]
    image = renderer.render(snap)
    lines = frame_lines(rec.ep, snap.t_s, rec.config.control.action_hz)
    frame = add_text_band(image, lines)
    h, w = image.shape[:2]
    assert frame.shape == (h + BAND_HEIGHT_PX, w, 3)
    np.testing.assert_array_equal(frame[:h], image)
    assert (frame[h:] != BAND_RGB).any()  # the text is drawn
    odd = add_text_band(image[:-1, :-1], lines)  # 319 x 239: padded to even with band
    assert odd.shape == (frame_size(w - 1, h - 1)[1], frame_size(w - 1, h - 1)[0], 3)
    assert odd.shape[:2] == (h - 1 + BAND_HEIGHT_PX + 1, w)
    np.testing.assert_array_equal(odd[: h - 1, : w - 1], image[:-1, :-1])
    assert (odd[: h - 1, w - 1] == BAND_RGB).all()


@pytest.mark.slow
def test_frame_lines_tell_step_committee_gripper_seed_and_result(rec: Recorded) -> None:
    ep, hz = rec.ep, rec.config.control.action_hz
    first = frame_lines(ep, ep.frames[0].t_s, hz)
    last = frame_lines(ep, ep.frames[-1].t_s, hz)
    assert first[0].startswith("step 0 ") and "committee" in first[0]
    assert "gripper open" in first[0] and "gripper closed" in last[0]  # grasped at the end
    # the outcome is told when it happens, never from the first frame
    assert first[1] == "seed 0   result: running"
    assert last[1] == f"seed 0   result: success at step {ep.steps_to_success}"
    assert ep.steps_to_success is not None
    at = ep.steps_to_success / hz + ep.run.loop.t0_s
    before = [f for f in ep.frames if f.t_s < at - 1.0 / hz]
    assert before and all("running" in frame_lines(ep, f.t_s, hz)[1] for f in before)
    assert first[2] == ep.episode.instruction
    assert last[0].startswith(f"step {ep.steps - 1} ")


# -- write errors ------------------------------------------------------------------------------


def failing_writer(fail_at: int | None, finish: bytes) -> Any:
    """A stand-in for ``imageio_ffmpeg.write_frames``: writes some bytes to the file, raises
    an OSError like imageio-ffmpeg's (several lines) at frame ``fail_at``, else writes
    ``finish`` on close."""

    def write_frames(path: str, size: tuple[int, int], **_: Any) -> Iterator[None]:
        target = Path(path.removeprefix("file:"))
        target.write_bytes(b"\x00\x00\x00\x20ftypisom partial")
        n = 0
        try:
            while True:
                frame = yield
                if frame is None:
                    continue
                assert frame.shape == (size[1], size[0], 3)
                n += 1
                if n == fail_at:
                    raise OSError(
                        "[Errno 28] No space left on device\n\nFFMPEG COMMAND:\nffmpeg -y ..."
                    )
        except GeneratorExit:
            target.write_bytes(finish)

    return write_frames


@pytest.mark.slow
@pytest.mark.parametrize(
    ("fail_at", "finish", "words"),
    [(3, b"", "No space left on device"), (None, b"\x00\x00\x00\x08free", "did not finish")],
)
def test_write_errors_become_one_line_video_errors_and_leave_no_file(
    rec: Recorded,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    fail_at: int | None,
    finish: bytes,
    words: str,
) -> None:
    import imageio_ffmpeg  # type: ignore[import-untyped]

    monkeypatch.setattr(imageio_ffmpeg, "write_frames", failing_writer(fail_at, finish))
    path = tmp_path / "x.mp4"
    short = dataclasses.replace(rec.ep, frames=rec.ep.frames[:4])
    with pytest.raises(VideoError) as info:
        write_video(path, rec.s.scene, rec.s.camera, short, rec.config)
    msg = str(info.value)
    assert str(path) in msg and words in msg and "\n" not in msg, msg
    assert not path.exists()


@pytest.mark.slow
def test_write_video_rechecks_the_path_and_needs_frames(rec: Recorded, tmp_path: Path) -> None:
    gone = tmp_path / "gone"
    gone.mkdir()
    shutil.rmtree(gone)  # removed while the episodes ran
    with pytest.raises(VideoError, match="does not exist"):
        write_video(gone / "x.mp4", rec.s.scene, rec.s.camera, rec.ep, rec.config)
    assert not gone.exists()
    with pytest.raises(VideoError, match="no frames"):
        write_video(
            tmp_path / "x.mp4",
            rec.s.scene,
            rec.s.camera,
            dataclasses.replace(rec.ep, frames=[]),
            rec.config,
        )
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_the_video_shows_the_episodes_varied_scene_and_restores_the_model(
    rec: Recorded, tmp_path: Path
) -> None:
    """Under ``[scene]`` the video shows what the policy saw (dimmer lights, two distractors)
    and the control scene's model is as the scene file has it afterwards."""
    overrides = ["policy.name=scripted", "sim.video_fps=10"]
    overrides += ["scene.light_scale=[0.6, 0.6]", "scene.distractors=[2, 2]"]
    s = setup(load_config(robot="widowx", overrides=overrides))
    model = s.scene.model
    before = (np.array(model.light_diffuse), np.array(model.geom_rgba), np.array(model.body_pos))
    path = write_video(tmp_path / "varied.mp4", s.scene, s.camera, rec.ep, s.config)
    varied = np.asarray(iio.imread(path))
    assert varied.shape == rec.frames.shape
    h = s.config.sim.video_height
    assert varied[0, :h].astype(float).mean() < 0.85 * rec.frames[0, :h].astype(float).mean()
    for was, now in zip(
        before, (model.light_diffuse, model.geom_rgba, model.body_pos), strict=True
    ):
        np.testing.assert_array_equal(was, now)
