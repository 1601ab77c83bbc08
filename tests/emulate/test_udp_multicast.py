"""Across processes: ``vote-ctrl emulate`` on udp_multicast in its own process, the driver here.

udp_multicast delivers a bus's own frames back to its sender (python-can's behaviour): the
driver must ignore its echoes (counted), and the emulator its own replies.
"""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest
from emulated_bus import emulator

from vote_ctrl.drivers.can.base import DriverError
from vote_ctrl.drivers.can.damiao_driver import DamiaoDriver
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.robot import load_robot
from vote_ctrl.timing.clock import WallClock

pytest.importorskip("msgpack")  # python-can's udp_multicast needs it

ROBOT = "openarm"


@pytest.mark.slow
def test_driver_and_emulator_in_two_processes() -> None:
    channel = f"vote-ctrl-test-{uuid.uuid4().hex[:8]}"
    robot = load_robot(ROBOT)
    # the motors' command timeout at tests/emulated_bus.py's slack: this checks the echoes
    cfg = CanConfig(
        interface="udp_multicast",
        channel=channel,
        fd=True,
        reply_timeout_s=0.2,
        motor_timeout_s=1.0,
    )
    drv = None
    with emulator(ROBOT, channel, duration_s=30, json=True) as emu:
        try:
            deadline = time.monotonic() + 20.0
            while True:  # ready: its banner is out; a first request may still go unanswered
                drv = DamiaoDriver(robot, cfg, 500.0, WallClock(), log=lambda m: None)
                try:
                    state = drv.connect()
                    break
                except DriverError:
                    drv.close()
                    assert emu.running, emu.stderr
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
            # hold the goal until the arm reports it there (a loaded machine lags; never a sleep
            # standing in for "settled"), then check nothing faulted on the way
            goal = q0.copy()
            goal[3] += step
            settle_by = time.monotonic() + 20.0
            while True:
                drv.command(goal, np.zeros_like(goal))
                final = drv.read()
                if abs(final.q[3] - goal[3]) < 0.03 or time.monotonic() > settle_by:
                    break
                time.sleep(period)
            assert not final.faults.any()
            assert abs(final.q[3] - goal[3]) < 0.03
            stats = drv.stats()
            # its own frames came back and were ignored, every motor answered (the counts
            # themselves depend on the machine's load: the bench reports them)
            assert int(stats["echoes_ignored"]) > 0  # type: ignore[call-overload]
            replies = stats["replies"]
            assert replies and all(n > 0 for n in replies.values())  # type: ignore[union-attr]
        finally:
            if drv is not None:
                drv.close()
    assert emu.returncode == 0, emu.stderr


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


def test_an_emulator_that_dies_before_it_is_ready_is_named() -> None:
    """The bench and these tests wait for the emulator's banner: a child that exits first
    (widowx has no motors to emulate) is an error quoting what it said, not a silent bus."""
    from vote_ctrl.emulate.process import EmulatorProcess, EmulatorStartError, emulate_argv

    emu = EmulatorProcess(emulate_argv("widowx", "virtual", f"dead-{uuid.uuid4().hex[:6]}"))
    with pytest.raises(EmulatorStartError, match=r"exited with code 2 before it was ready.*motors"):
        emu.start()
    assert not emu.running and emu.returncode == 2
