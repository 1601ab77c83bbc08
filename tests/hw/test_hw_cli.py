"""``vote-ctrl hw`` and ``vote-ctrl emulate`` through the CLI.

In-process (``tests/cli_runner.py``) on the virtual bus with the emulator in this process;
across processes on udp_multicast where signals are the point.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import can
import pytest
from cli_runner import run_cli
from emulated_bus import TIMING_SLACK, emulator
from watch import LineWatcher

from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.robot import load_robot


def test_check_reads_the_joints_and_enables_nothing(tmp_path: Path) -> None:
    channel = f"hwcli-{uuid.uuid4().hex}"
    with Emulator(load_robot("openarm"), CanConfig(interface="virtual", channel=channel)) as emu:
        res = run_cli(
            "hw",
            "--robot",
            "openarm",
            "--interface",
            "virtual",
            "--can",
            channel,
            "--check",
            "--json",
            cwd=tmp_path,
        )
        assert res.returncode == 0, res.stderr
        out = json.loads(res.stdout.strip().splitlines()[-1])
        names = [*load_robot("openarm").joint_names, "gripper"]
        assert [j["joint"] for j in out["joints"]] == names  # the gripper has its row
        assert all(j["error"] is None and len(j["temperature_c"]) == 2 for j in out["joints"])
        assert 0.0 <= out["joints"][-1]["opening"] <= 1.0
        assert not any(m.enabled for m in emu.firmware.motors.values())  # type: ignore[attr-defined]
        text = run_cli(
            "hw",
            "--robot",
            "openarm",
            "--interface",
            "virtual",
            "--can",
            channel,
            "--check",
            cwd=tmp_path,
        )
        assert "nothing enabled" in text.stdout and "joint1" in text.stdout
        assert "7 joints and the gripper answered" in text.stdout
        assert any(ln.startswith("gripper ") and " open " in ln for ln in text.stdout.splitlines())


def test_a_missing_arm_is_one_line_and_exit_2(tmp_path: Path) -> None:
    res = run_cli(
        "hw",
        "--robot",
        "openarm",
        "--interface",
        "virtual",
        "--can",
        "empty-bus",
        "--check",
        cwd=tmp_path,
    )
    assert res.returncode == 2
    assert "no reply from motor 0x01" in res.stderr
    assert "Traceback" not in res.stderr


def test_a_bad_interface_or_channel_is_exit_2(tmp_path: Path) -> None:
    res = run_cli("hw", "--robot", "openarm", "--can", "nocan9", "--check", cwd=tmp_path)
    assert res.returncode == 2
    assert "cannot open CAN interface 'socketcan' channel 'nocan9'" in res.stderr
    res = run_cli("hw", "--robot", "widowx", "--check", cwd=tmp_path)  # a DYNAMIXEL arm
    assert res.returncode == 2 and "no DYNAMIXEL port: give --port" in res.stderr


def test_emulate_refuses_a_bad_fault(tmp_path: Path) -> None:
    res = run_cli(
        "emulate",
        "--robot",
        "openarm",
        "--interface",
        "virtual",
        "--can",
        "x",
        "--fault",
        "melt:3",
        "--seconds",
        "0.1",
        cwd=tmp_path,
    )
    assert res.returncode == 2 and "unknown kind 'melt'" in res.stderr


def _hw(robot: str, channel: str, cwd: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    """``vote-ctrl hw`` in its own process on udp_multicast ``channel`` (a run: --yes --json
    and the timing slack; ``--check`` runs take neither)."""
    run = "--check" not in extra
    cmd = [sys.executable, "-m", "vote_ctrl.cli", "hw", "--robot", robot]
    cmd += ["--interface", "udp_multicast", "--can", channel, *extra]
    cmd += ["--yes", "--json", *TIMING_SLACK] if run else []
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env, timeout=90)


@pytest.mark.slow
def test_sigint_during_a_hw_run_rests_disables_and_records(tmp_path: Path) -> None:
    channel = f"sig-{uuid.uuid4().hex[:8]}"
    base = [sys.executable, "-m", "vote_ctrl.cli"]
    bus = ["--interface", "udp_multicast"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    port = str(47400 + os.getpid() % 500)
    with emulator("openarm", channel, tmp_path, task="pick_cube", scene_port=port):
        hw = subprocess.Popen(
            [
                *base,
                "hw",
                "--robot",
                "openarm",
                *bus,
                "--can",
                channel,
                "--policy",
                "scripted",
                "--scene-port",
                port,
                "--yes",
                "--json",
                "--set",
                "control.servo_hz=250",
                *TIMING_SLACK,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
            env=env,
        )
        # Wait until it says the policy runs (homed, primed), then interrupt.
        assert hw.stderr is not None and hw.stdout is not None
        err_lines = LineWatcher(hw, hw.stderr)
        err_lines.wait_for("policy ready: running")
        hw.send_signal(signal.SIGINT)
        out = hw.stdout.read()
        assert hw.wait(timeout=60) == 130, err_lines.close()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["interrupted"] and summary["stopped_by"] == "SIGINT", summary
    run_dir = Path(summary["run_dir"])
    if not run_dir.is_absolute():
        run_dir = tmp_path / run_dir
    assert (run_dir / "summary.json").is_file()
    frames = list(can.LogReader(str(run_dir / "bus.log")))
    sent = [m for m in frames if not m.is_rx]
    disables = [m for m in sent if bytes(m.data) == bytes([0xFF] * 7 + [0xFD])]
    assert len(disables) >= 8  # every motor disabled at the end
    assert sent[-1].arbitration_id in range(0x01, 0x09)


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["openarm", "piper"])
def test_the_scripted_expert_picks_the_cube_through_the_can_path(
    robot: str, tmp_path: Path
) -> None:
    """The issue's done criterion: ``vote-ctrl emulate ... --task pick_cube &`` then
    ``vote-ctrl hw ... --policy scripted --yes``, each its own process on udp_multicast."""
    channel = f"pick-{robot}-{uuid.uuid4().hex[:6]}"
    port = str(47900 + os.getpid() % 97 + (0 if robot == "openarm" else 1))
    with emulator(robot, channel, tmp_path, task="pick_cube", scene_port=port):
        hw = _hw(robot, channel, tmp_path, "--policy", "scripted", "--scene-port", port)
    summary = json.loads(hw.stdout.strip().splitlines()[-1])
    assert hw.returncode == 0, hw.stderr
    assert summary["success"] and summary["homed"] and not summary["faults"], summary
    assert summary["stopped_by"] == "until"
    run_dir = Path(summary["run_dir"])
    run_dir = run_dir if run_dir.is_absolute() else tmp_path / run_dir
    assert (run_dir / "bus.log").stat().st_size > 100_000  # the whole run's traffic


@pytest.mark.slow
def test_the_learned_joint_policy_picks_the_cube_through_the_can_path(tmp_path: Path) -> None:
    """The issue's done criterion: ``vote-ctrl hw --robot piper --policy default --yes`` (the
    shipped joint-space policy, its cameras the emulator's scene) against ``vote-ctrl emulate
    --robot piper --task pick_cube``, each its own process on udp_multicast."""
    channel = f"learned-piper-{uuid.uuid4().hex[:6]}"
    port = str(47800 + os.getpid() % 97)
    with emulator("piper", channel, tmp_path, task="pick_cube", scene_port=port):
        hw = _hw(
            "piper",
            channel,
            tmp_path,
            "--policy",
            "default",
            "--camera",
            "emulator",
            "--scene-port",
            port,
        )
    assert hw.returncode == 0, hw.stderr
    summary = json.loads(hw.stdout.strip().splitlines()[-1])
    assert summary["policy"].endswith("policies/pick_cube"), summary["policy"]
    assert summary["success"] and summary["homed"] and not summary["faults"], summary


@pytest.mark.slow
def test_faults_by_flag_reach_a_hw_run(tmp_path: Path) -> None:
    """``emulate --fault``: a silent motor fails the bring-up check with the motor named;
    garbage on the bus is ignored and counted while the scripted pick still succeeds."""
    channel = f"silent-{uuid.uuid4().hex[:6]}"
    with emulator("openarm", channel, tmp_path, faults=("silent:3",)):
        check = _hw("openarm", channel, tmp_path, "--check")
    assert check.returncode == 2
    assert "no reply from motor 0x03" in check.stderr and "Traceback" not in check.stderr
    channel = f"garbage-{uuid.uuid4().hex[:6]}"
    with emulator(
        "openarm", channel, tmp_path, task="pick_cube", scene_port=47991, faults=("garbage:300",)
    ):
        run = _hw("openarm", channel, tmp_path, "--policy", "scripted", "--scene-port", "47991")
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert run.returncode == 0, run.stderr
    assert summary["success"] and not summary["faults"]
    counted = summary["can"]["garbage_frames"] + summary["can"]["unknown_frames"]
    assert counted > 100  # ~300 frames/s for the whole run, none taken for feedback
