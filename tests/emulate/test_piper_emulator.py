"""The PiPER firmware emulator against the PiPER driver on python-can's virtual bus.

Each test puts an :class:`Emulator` of robots/piper and a :class:`PiperDriver` on a channel of
its own (in-process), with the wall clock. Timing asserts are loose on purpose (a loaded
2-core machine): waits poll with generous deadlines, and bounds are a few times what an idle
machine measures.
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from vote_ctrl.drivers.can import piper as pp
from vote_ctrl.drivers.can.base import FAULT_DISABLED, DriverError
from vote_ctrl.drivers.can.piper_driver import (
    FAULT_ARM_STATUS,
    FAULT_DRIVER_BITS,
    FAULT_FROZEN,
    FIRMWARE_LIMITS_DEG,
    PiperDriver,
)
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate import piper as piper_fw
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.emulate.faults import parse_fault
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.timing.clock import WallClock

SERVO_HZ = 200.0
MOTION_IDS = {0x150, 0x151, 0x155, 0x156, 0x157, 0x159, 0x471}
"""Ids that move, enable or change a mode: never sent by connect()."""


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("piper")


def _cfg(timeout_s: float = 0.5) -> CanConfig:
    return CanConfig(
        interface="virtual", channel=f"piper-{uuid.uuid4().hex}", reply_timeout_s=timeout_s
    )


@dataclass
class Rig:
    emulator: Emulator
    driver: PiperDriver
    log_path: Path

    @property
    def fw(self) -> piper_fw.PiperArm:
        assert isinstance(self.emulator.firmware, piper_fw.PiperArm)
        return self.emulator.firmware


@pytest.fixture
def rig(robot: Robot, tmp_path: Path) -> Iterator[Rig]:
    cfg = _cfg()
    emulator = Emulator(robot, cfg)
    log_path = tmp_path / "bus.log"
    driver = PiperDriver(
        robot, cfg, SERVO_HZ, WallClock(spin_s=0.0), record_path=log_path, log=lambda _m: None
    )
    try:
        yield Rig(emulator, driver, log_path)
    finally:
        driver.close()
        emulator.close()


def _until(cond: Callable[[], bool], timeout_s: float = 30.0, period_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period_s)
    return cond()


def _run(driver: PiperDriver, q_of_t: Callable[[float], np.ndarray], duration_s: float) -> float:
    """Command ``q_of_t`` at the servo rate for ``duration_s``; the largest |measured -
    commanded| seen over the joints (rad), read just before each command."""
    worst = 0.0
    t0 = time.monotonic()
    for k in range(round(duration_s * SERVO_HZ) + 1):
        q = q_of_t(k / SERVO_HZ)
        if k:
            worst = max(worst, float(np.abs(driver.read().q - q).max()))
        driver.command(q, np.zeros(6))
        delay = t0 + (k + 1) / SERVO_HZ - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return worst


def _smooth(
    q0: np.ndarray, joint: int, amplitude: float, duration_s: float
) -> Callable[[float], np.ndarray]:
    """A cosine ramp of ``joint`` from q0 to q0 + amplitude in ``duration_s`` (then held)."""

    def q_of_t(t: float) -> np.ndarray:
        q = q0.copy()
        s = min(t / duration_s, 1.0)
        q[joint] += amplitude * 0.5 * (1.0 - math.cos(math.pi * s))
        return q

    return q_of_t


def _sent_ids(log_path: Path) -> list[tuple[int, bytes]]:
    """(id, data) of every frame the driver sent (candump 'T' lines), in order."""
    return [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log_path)) if not m.is_rx]


def _connect_enable(rig: Rig) -> np.ndarray:
    rig.driver.connect()
    rig.driver.enable()
    return rig.driver.read().q.copy()


# -- bring-up -----------------------------------------------------------------------------------


def test_a_second_connect_is_an_error(rig: Rig) -> None:
    """One owner of the life cycle: connecting a connected driver is a mistake, said."""
    rig.driver.connect()
    with pytest.raises(DriverError, match=r"connect\(\) in state 'connected'"):
        rig.driver.connect()


def test_firmware_limits_match_robot_toml(robot: Robot) -> None:
    lo = np.radians([a for a, _ in FIRMWARE_LIMITS_DEG])
    hi = np.radians([b for _, b in FIRMWARE_LIMITS_DEG])
    assert np.allclose(lo, robot.lower_rad, atol=2e-3)
    assert np.allclose(hi, robot.upper_rad, atol=2e-3)
    assert piper_fw.JOINT_LIMITS_DEG == FIRMWARE_LIMITS_DEG


def test_connect_reads_the_sleep_pose_and_sends_no_motion_frame(rig: Rig, robot: Robot) -> None:
    state = rig.driver.connect()
    assert rig.driver.firmware == "S-V1.6-3"
    q_emu, _, _ = rig.emulator.physics.joints()
    # The unpowered arm settles from the sleep pose under gravity (the wrist nods): the driver
    # reads what the emulator's arm does, near the sleep pose.
    assert np.abs(state.q - q_emu).max() < 0.02
    assert np.abs(state.q - robot.sleep_q).max() < 0.3
    assert np.all(state.faults == 0)
    assert np.isfinite(state.t_s)
    assert rig.fw.ctrl_mode == pp.CTRL_MODE_STANDBY and not any(j.powered for j in rig.fw.joints)
    rig.driver.close()  # connected: close() sends nothing either
    sent = _sent_ids(rig.log_path)
    assert [i for i, _ in sent] == [pp.FIRMWARE_QUERY]
    assert not MOTION_IDS & {i for i, _ in sent}


def test_missing_arm_names_the_motor(robot: Robot) -> None:
    driver = PiperDriver(robot, _cfg(0.1), SERVO_HZ, WallClock(spin_s=0.0))
    try:
        with pytest.raises(DriverError, match=r"no reply from motor 0x01 .* within 100 ms"):
            driver.connect()
    finally:
        driver.close()


def test_newer_firmware_is_refused(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(piper_fw, "FIRMWARE_TEXT", "S-V1.8-8")
    with pytest.raises(DriverError, match=r"S-V1.8-8 .* newer than S-V1.8-7"):
        rig.driver.connect()


# -- enable, motion, close ---------------------------------------------------------------------


def test_enable_then_track_a_smooth_joint_motion(rig: Rig) -> None:
    q0 = _connect_enable(rig)
    fbs = [rig.driver.feedback[m] for m in range(1, 7)]
    assert all(fb.status & 0x40 for fb in fbs)
    assert all(j.powered for j in rig.fw.joints)
    assert _until(lambda: rig.fw.ctrl_mode == pp.CTRL_MODE_CAN and rig.fw.move_mode == pp.MOVE_J)
    # J1 (no gravity load) +0.3 rad in 1 s, cosine ramp: peak 0.47 rad/s. Idle measurement:
    # max lag error 0.03 rad (the arm's kp-200 servo and ~7 ms feedback age), 0.0005 rad
    # after settling; bounds are ~3x / 20x that for a loaded machine.
    worst = _run(rig.driver, _smooth(q0, 0, 0.3, 1.0), 1.0)
    assert worst < 0.1
    target = q0.copy()
    target[0] += 0.3
    assert _until(lambda: abs(rig.driver.read().q[0] - target[0]) < 0.01)
    state = rig.driver.read()
    assert np.abs(state.q - target).max() < 0.02
    assert np.all(state.faults == 0), rig.driver.fault_messages()
    rig.driver.close()
    sent = _sent_ids(rig.log_path)
    enables = [k for k, (i, d) in enumerate(sent) if i == pp.MOTOR_ENABLE and d[:2] == b"\x07\x02"]
    first_target = next(k for k, (i, _) in enumerate(sent) if i == pp.JOINT_CTRL_12)
    assert enables and enables[-1] < first_target  # targets only after the arm confirmed
    # close(): quick stop first, the disable last (never a bare disable of a holding arm)
    stop = max(k for k, (i, d) in enumerate(sent) if i == pp.EMERGENCY_STOP and d[0] == 1)
    assert sent[-1] == (pp.MOTOR_ENABLE, bytes((7, 1, 0, 0, 0, 0, 0, 0)))
    assert stop < len(sent) - 1


def test_first_target_is_the_measured_pose(rig: Rig) -> None:
    q0 = _connect_enable(rig)
    with pytest.raises(DriverError, match="first command differs"):
        rig.driver.command(q0 + 0.2, np.zeros(6))
    assert rig.driver.mode == "estopped"
    rig.driver.close()  # flushes the record
    sent = _sent_ids(rig.log_path)
    targets = [pp.decode_joint_pair(d) for i, d in sent if i in pp.JOINT_CTRL_IDS]
    assert len(targets) == 3  # enable's targets only: the refused command sent none
    first = np.array([x for pair in targets for x in pair])
    # The pose it measured, not the one asked 0.2 rad away. The bound is the feedback's own
    # spread: the disabled arm's angle frames spread over about 0.015 rad from one to the next
    # here (encoder wobble and sag), and the driver's reading and the read after enable are
    # such frames.
    assert np.abs(first - q0).max() < 0.03
    assert np.abs(first - (q0 + 0.2)).min() > 0.15


def test_hold_resends_the_measured_pose_until_commanded(rig: Rig) -> None:
    q0 = _connect_enable(rig)
    _run(rig.driver, _smooth(q0, 0, 0.1, 0.2), 0.25)
    rig.driver.hold()
    held = rig.driver.read().q.copy()
    sent = rig.driver.bus.frames_sent
    time.sleep(0.3)
    # the keeper sends 0x151 + 0x155-0x157 + 0x159 each servo period (idle: ~60 ticks)
    assert rig.driver.bus.frames_sent - sent >= 5 * 20
    assert np.abs(rig.driver.read().q - held).max() < 0.01
    assert all(abs(j.target - held[j.index]) < 0.01 for j in rig.fw.joints)
    rig.driver.command(held, np.zeros(6))  # commanding stops the keeper
    time.sleep(0.05)
    sent = rig.driver.bus.frames_sent
    time.sleep(0.1)
    assert rig.driver.bus.frames_sent == sent


# -- the arm's own safety ------------------------------------------------------------------------


def test_target_over_limit_is_reported_and_faults_that_joint(rig: Rig) -> None:
    q0 = _connect_enable(rig)
    # the resting arm may sit a hair past its J2/J3 range ends: keep the other joints inside
    q = np.clip(q0, rig.driver.robot.lower_rad + 1e-4, rig.driver.robot.upper_rad - 1e-4)
    q[3] = math.radians(120.0)  # J4 limit is +-100 degrees
    rig.driver.bus.send_all(pp.encode_joint_targets(q.tolist()))
    assert _until(lambda: rig.driver.read().faults[3] != 0)
    status = rig.driver.arm_status
    assert status is not None and status.arm_status == pp.TARGET_OVER_LIMIT
    assert status.angle_over_limit == (False, False, False, True, False, False)
    faults = rig.driver.read().faults
    assert faults[3] == FAULT_ARM_STATUS | pp.TARGET_OVER_LIMIT
    assert np.all(np.delete(faults, 3) == 0)
    assert "TARGET_OVER_LIMIT" in " ".join(rig.driver.fault_messages())
    assert abs(rig.emulator.physics.joints()[0][3] - q0[3]) < 0.01  # not applied


def test_estop_is_a_damped_descent(rig: Rig) -> None:
    q0 = _connect_enable(rig)
    # lift the upper arm 0.4 rad: gravity pulls J2 back toward 0
    _run(rig.driver, _smooth(q0, 1, 0.4, 0.5), 0.6)
    q_before = rig.driver.read().q.copy()
    rig.driver.estop()
    assert _until(
        lambda: (
            rig.fw.estopped
            and rig.driver.arm_status is not None
            and rig.driver.arm_status.arm_status == pp.ESTOP
        )
    )
    fastest = 0.0
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:
        fastest = max(fastest, float(np.abs(rig.driver.read().qd).max()))
        time.sleep(0.005)
    q_after = rig.driver.read().q
    assert q_after[1] < q_before[1] - 0.005  # it sinks ...
    assert fastest < 1.0  # ... slowly (idle: ~0.4 rad/s); unpowered it falls at ~3 rad/s
    assert np.all(rig.driver.read().faults == 0)  # an e-stop we asked for is no fault
    # targets are ignored while e-stopped
    before = [j.target for j in rig.fw.joints]
    rig.driver.bus.send_all(pp.encode_joint_targets(q0.tolist()))
    time.sleep(0.05)
    assert [j.target for j in rig.fw.joints] == before


# -- injected faults -----------------------------------------------------------------------------


def test_overtemp_faults_the_joint(rig: Rig) -> None:
    _connect_enable(rig)
    rig.emulator.faults.add(parse_fault("overtemp:2"))
    assert _until(lambda: rig.driver.read().faults[1] != 0)
    fb = rig.driver.feedback[2]
    assert fb.fault == FAULT_DRIVER_BITS | 0x02
    assert "motor over-temperature" in rig.driver.describe_fault(fb)
    assert fb.temp_c[1] >= 90
    assert _until(
        lambda: (
            rig.driver.arm_status is not None
            and rig.driver.arm_status.arm_status == pp.JOINT_STATUS_ERROR
        )
    )
    assert not rig.fw.joints[1].powered


def test_silent_joint_is_a_comm_error(rig: Rig) -> None:
    _connect_enable(rig)
    replies = rig.driver.feedback[3].replies
    rig.emulator.faults.add(parse_fault("silent:3"))
    assert _until(lambda: rig.driver.read().faults[2] != 0)
    assert rig.driver.feedback[3].fault == FAULT_ARM_STATUS | pp.JOINT_COMM_ERROR
    status = rig.driver.arm_status
    assert status is not None and status.comm_error[2] and status.arm_status == pp.JOINT_COMM_ERROR
    assert rig.driver.feedback[3].replies > replies  # its angle still comes in 0x2A6


def test_frozen_joint_is_detected_while_it_should_move(rig: Rig) -> None:
    q0 = _connect_enable(rig)
    rig.emulator.faults.add(parse_fault("freeze:2"))
    assert _until(lambda: rig.fw.joints[1].frozen is not None)
    _run(rig.driver, _smooth(q0, 1, 0.15, 0.4), 0.5)
    assert _until(lambda: rig.driver.read().faults[1] != 0)
    faults = rig.driver.read().faults
    assert faults[1] == FAULT_FROZEN
    assert np.all(np.delete(faults, 1) == 0)


def test_garbage_is_counted_not_a_fault(rig: Rig) -> None:
    _connect_enable(rig)
    rig.emulator.faults.add(parse_fault("garbage:200"))
    assert _until(lambda: rig.driver.garbage + rig.driver.unknown_frames >= 20)
    assert rig.driver.garbage > 0  # known ids with a bad length
    assert np.all(rig.driver.read().faults == 0)


# -- reset -----------------------------------------------------------------------------------------


def test_reset_unpowers_until_enabled_again(rig: Rig) -> None:
    q0 = _connect_enable(rig)
    rig.driver.bus.send(pp.encode_emergency_stop("resume"))
    assert _until(lambda: bool(np.all(rig.driver.read().faults == FAULT_DISABLED)))
    assert rig.fw.ctrl_mode == pp.CTRL_MODE_STANDBY
    rig.driver.command(q0, np.zeros(6))  # back in CAN mode, but nothing is powered
    time.sleep(0.1)
    assert not any(j.powered for j in rig.fw.joints)
    assert all(not fb.status & 0x40 for fb in (rig.driver.feedback[m] for m in range(1, 7)))
    rig.driver.reset()
    rig.driver.enable()
    assert all(j.powered for j in rig.fw.joints)
    assert np.all(rig.driver.read().faults == 0)
