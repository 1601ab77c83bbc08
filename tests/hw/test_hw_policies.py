"""``vote-ctrl hw`` policy sources without an emulator scene: ``replay:FILE`` and OpenCV cameras.

In-process CLI on the virtual bus with the emulated OpenArm in this process; the policy runs in
its worker process as in every run. The camera is an MP4 read through OpenCV (the same code
path as ``/dev/video0``).
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from cli_runner import run_cli
from emulated_bus import TIMING_SLACK

from vote_ctrl.app.sources import parse_source
from vote_ctrl.drivers.camera import CameraError
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.replay import ReplayFileError, ReplayPolicy, load_actions
from vote_ctrl.resources import robot_dir
from vote_ctrl.robot import load_robot

ROBOT = "openarm"


@pytest.fixture
def emulator() -> Iterator[tuple[Emulator, str]]:
    channel = f"hwpol-{uuid.uuid4().hex}"
    with Emulator(load_robot(ROBOT), CanConfig(interface="virtual", channel=channel)) as emu:
        yield emu, channel


def hw(channel: str, cwd: Path, *extra: str) -> tuple[int, dict | None, str]:  # type: ignore[type-arg]
    res = run_cli(
        "hw",
        "--robot",
        ROBOT,
        "--interface",
        "virtual",
        "--can",
        channel,
        "--yes",
        "--json",
        *TIMING_SLACK,
        *extra,
        cwd=cwd,
    )
    lines = res.stdout.strip().splitlines()
    summary = json.loads(lines[-1]) if lines else None
    return res.returncode, summary, res.stderr


def test_replay_files_are_checked_before_anything_moves(tmp_path: Path) -> None:
    np.save(tmp_path / "short.npy", np.zeros((5, 6)))
    with pytest.raises(ReplayFileError, match=r"expected \[T, 7\] actions, got shape \[5, 6\]"):
        load_actions(tmp_path / "short.npy")
    bad = np.zeros((4, 7))
    bad[2, 1] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(ReplayFileError, match="row 2 is not finite"):
        load_actions(tmp_path / "nan.npy")
    (tmp_path / "a.csv").write_text("dx,dy,dz,r,p,y,g\n0,0,0,0,0,0,1\n0,0,0.01,0,0,0\n")
    with pytest.raises(ReplayFileError, match="row 3 has 6 values"):
        load_actions(tmp_path / "a.csv")
    (tmp_path / "ok.csv").write_text("dx,dy,dz,r,p,y,g\n0,0,0,0,0,0,1\n0,0,0.01,0,0,0,0\n")
    np.testing.assert_array_equal(load_actions(tmp_path / "ok.csv")[:, 2], [0.0, 0.01])


def test_a_replay_chunk_pads_with_rest() -> None:
    from vote_ctrl.policy.base import Observation

    acts = np.tile([0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0], (3, 1))
    pol = ReplayPolicy(acts, chunk_size=4)
    chunk = pol.predict(Observation(step=1, t_obs_s=0.0, instruction="", proprio=np.zeros(8)))
    np.testing.assert_array_equal(chunk[:2], acts[1:])
    np.testing.assert_array_equal(chunk[2:], np.zeros((2, 7)))  # rest: no motion, gripper kept


def test_a_bad_replay_file_is_exit_2_and_nothing_enabled(
    emulator: tuple[Emulator, str], tmp_path: Path
) -> None:
    emu, channel = emulator
    np.save(tmp_path / "bad.npy", np.zeros((3, 5)))
    code, _, err = hw(channel, tmp_path, "--policy", f"replay:{tmp_path / 'bad.npy'}")
    assert code == 2 and "expected [T, 7] actions" in err
    assert not any(m.enabled for m in emu.firmware.motors.values())  # type: ignore[attr-defined]


def test_a_policy_that_sees_a_camera_needs_one_configured(
    emulator: tuple[Emulator, str], tmp_path: Path
) -> None:
    """The emulator's scene is a source chosen by name, never a silent default: without
    --camera a checkpoint is refused in one line, before anything is enabled."""
    emu, channel = emulator
    ckpt = robot_dir("widowx") / "policies" / "pick_cube"
    code, _, err = hw(channel, tmp_path, "--policy", str(ckpt))
    assert code == 2 and "Traceback" not in err
    assert "the policy sees a camera and none is configured" in err and "--camera" in err
    assert not any(m.enabled for m in emu.firmware.motors.values())  # type: ignore[attr-defined]


def test_a_source_of_another_command_is_refused_naming_what_hw_takes(
    emulator: tuple[Emulator, str], tmp_path: Path
) -> None:
    """``--camera sim`` (the simulated render, a source of sim/eval/collect) on hw: one line
    naming the sources hw takes, exit 2, nothing enabled."""
    emu, channel = emulator
    ckpt = robot_dir("widowx") / "policies" / "pick_cube"
    code, _, err = hw(channel, tmp_path, "--policy", str(ckpt), "--camera", "sim")
    assert code == 2 and "Traceback" not in err and err.count("\n") == 1
    assert "hw.policy_camera = 'sim'" in err and "hw takes emulator, opencv:DEVICE, none" in err
    assert not any(m.enabled for m in emu.firmware.motors.values())  # type: ignore[attr-defined]


@pytest.mark.slow
def test_a_replay_moves_the_arm_down_through_the_can_path(
    emulator: tuple[Emulator, str], tmp_path: Path
) -> None:
    emu, channel = emulator
    robot = emu.robot
    steps = 10
    actions = np.zeros((steps, 7))
    actions[:, 2] = -0.004  # 4 mm down per step, 40 mm in all; gripper closed (0)
    np.save(tmp_path / "down.npy", actions)
    z_home = robot.tcp_pose(robot.home_q)[2, 3]
    code, summary, err = hw(channel, tmp_path, "--policy", f"replay:{tmp_path / 'down.npy'}")
    assert code == 0, err
    assert summary is not None and summary["success"] is None and not summary["faults"]
    assert summary["action_ticks"] == steps and summary["homed"]
    dz = robot.tcp_pose(summary["final_q"])[2, 3] - z_home  # before close() let the arm go
    assert dz == pytest.approx(-steps * 0.004, abs=0.012)


def _clip(path: Path, frames: int = 20, size: int = 96) -> Path:
    import imageio.v3 as iio

    video = np.zeros((frames, size, size, 3), dtype=np.uint8)
    for i in range(frames):
        video[i, :, :, 0] = 10 * i  # red ramps up
        video[i, size // 4 : size // 2, size // 4 : size // 2] = (0, 200, 0)
    iio.imwrite(path, video, fps=20, codec="libx264")
    return path


def test_an_opencv_camera_reads_a_clip(tmp_path: Path) -> None:
    pytest.importorskip("cv2")
    clip = _clip(tmp_path / "clip.mp4")
    cam = parse_source(f"opencv:{clip}", "hw.policy_camera", "hw").open((64, 48), "main")
    try:
        image, age = cam.latest()
        assert image.shape == (64, 48, 3) and image.dtype == np.uint8
        assert image[24, 18, 1] > 150  # the green square, resized and RGB (not BGR)
        assert age >= 0.0
    finally:
        cam.close()
    with pytest.raises(CameraError, match=r"cannot open opencv:/nonexistent\.mp4"):
        parse_source("opencv:/nonexistent.mp4", "k", "hw").open((64, 64), "main")
    with pytest.raises(VoteCtrlError, match="expected one of emulator, opencv:DEVICE, none"):
        parse_source("usb:0", "hw.policy_camera", "hw")


@pytest.mark.slow
def test_a_checkpoint_runs_on_opencv_cameras(tmp_path: Path) -> None:
    """The shipped WidowX checkpoint (two 64x64 views, 6 joints + gripper) on the emulated
    PiPER (also 6 + 1): the point is the input path, not the task."""
    pytest.importorskip("cv2")
    channel = f"hwcam-{uuid.uuid4().hex}"
    clip = _clip(tmp_path / "cam.mp4")
    ckpt = robot_dir("widowx") / "policies" / "pick_cube"
    cams = [
        "--set",
        f'hw.policy_camera="opencv:{clip}"',
        "--set",
        f'hw.wrist_camera="opencv:{clip}"',
    ]
    with Emulator(load_robot("piper"), CanConfig(interface="virtual", channel=channel)):
        res = run_cli(
            "hw",
            "--robot",
            "piper",
            "--interface",
            "virtual",
            "--can",
            channel,
            "--yes",
            "--json",
            "--policy",
            str(ckpt),
            *cams,
            "--set",
            "hw.max_steps=8",
            cwd=tmp_path,
        )
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["action_ticks"] == 8 and not summary["faults"]
    assert "opencv:" in summary["inputs"]
