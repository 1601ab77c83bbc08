"""Across processes: ``vote-ctrl emulate`` on udp_multicast in its own process, the driver here.

udp_multicast delivers a bus's own frames back to it (can-arms.md section 3): the driver must
ignore its echoes (counted), and the emulator its own replies.
"""

from __future__ import annotations

import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

from vote_ctrl.config import CanConfig
from vote_ctrl.drivers.can.base import DriverError
from vote_ctrl.drivers.can.damiao_driver import DamiaoDriver
from vote_ctrl.robot import load_robot
from vote_ctrl.timing.clock import WallClock

pytest.importorskip("msgpack")  # python-can's udp_multicast needs it

ROBOT = "openarm"


@pytest.mark.slow
def test_driver_and_emulator_in_two_processes() -> None:
    channel = f"vote-ctrl-test-{uuid.uuid4().hex[:8]}"
    cmd = [sys.executable, "-m", "vote_ctrl.cli", "emulate", "--robot", ROBOT]
    cmd += ["--interface", "udp_multicast", "--channel", channel, "--duration", "30", "--json"]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    robot = load_robot(ROBOT)
    cfg = CanConfig(interface="udp_multicast", channel=channel, fd=True, reply_timeout_s=0.2)
    drv = None
    try:
        deadline = time.monotonic() + 20.0
        while True:  # the emulator process needs a few seconds to start (imports, MuJoCo)
            drv = DamiaoDriver(robot, cfg, 500.0, WallClock(), log=lambda m: None)
            try:
                state = drv.connect()
                break
            except DriverError:
                drv.close()
                assert emu.poll() is None, emu.stderr.read() if emu.stderr else ""
                assert time.monotonic() < deadline, "the emulator never answered"
                time.sleep(0.3)
        drv.enable()
        q0 = state.q.copy()
        lo, hi = robot.joints.lower_rad[3], robot.joints.upper_rad[3]
        step = 0.2 if q0[3] < 0.5 * (lo + hi) else -0.2  # toward the middle of the range
        period = 1.0 / 500.0
        t0 = time.monotonic()
        for k in range(500):
            q = q0.copy()
            q[3] += step * 0.5 * (1 - np.cos(np.pi * min(k * period, 0.8) / 0.8))
            drv.command(q, np.zeros_like(q))
            time.sleep(max(0.0, t0 + (k + 1) * period - time.monotonic()))
        final = drv.read()
        assert not final.faults.any()
        assert abs(final.q[3] - (q0[3] + step)) < 0.03
        stats = drv.stats()
        assert int(stats["echoes_ignored"]) >= int(stats["frames_sent"]) * 0.9  # type: ignore[call-overload]
        replies = stats["replies"]
        assert all(n >= 400 for n in replies.values())  # type: ignore[union-attr]
    finally:
        if drv is not None:
            drv.close()
        emu.terminate()
        _, err = emu.communicate(timeout=20)
    assert emu.returncode == 0, err


@pytest.mark.slow
def test_bench_can_plumbing() -> None:
    """The bench's plumbing (figures are the bench's job, never asserted): one slow rate and
    one the classic bus cannot carry."""
    from vote_ctrl.bench.can import run_can_bench
    from vote_ctrl.config import Config

    res = run_can_bench(ROBOT, [100.0, 2000.0], 0.5, Config())
    for name, c in res["configs"].items():
        slow, fast = c["rates"]
        assert "refused" not in slow, (name, slow)
        assert slow["servo_hz"] == 100.0 and slow["ticks"] == 50, name
        assert slow["replies"] > 0 and slow["frames_sent_per_s"] > 0
        assert "refused" in fast and "2000 Hz" in fast["refused"]
        assert c["wire_ceiling_hz"] < 2000
