"""The DYNAMIXEL driver against the emulated WidowX bus on a pty (the emulator in this process,
the driver on its serial port as on a real /dev/ttyUSB0).

No test bounds a wall time: each waits for what the driver or the emulator reports, with a
generous deadline. Fault detection is counted in the driver's own servo ticks."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from vote_ctrl.drivers.base import DriverError
from vote_ctrl.drivers.dynamixel import protocol as p
from vote_ctrl.drivers.dynamixel import table as t
from vote_ctrl.drivers.dynamixel.buslog import read_bus_log
from vote_ctrl.drivers.dynamixel.driver import FAULT_NO_REPLY, FAULT_WATCHDOG, DynamixelDriver
from vote_ctrl.drivers.dynamixel.settings import DynamixelConfig
from vote_ctrl.emulate.dynamixel.emulator import DxlEmulator
from vote_ctrl.emulate.faults import parse_fault
from vote_ctrl.robot import load_robot
from vote_ctrl.timing.clock import WallClock

ROBOT = load_robot("widowx")
# Loaded CI machines: the emulator and the driver share two CPUs with the rest of the suite.
SLACK = {"read_margin_s": 0.05, "bus_watchdog_ms": 2000}
WRITES = {p.Inst.WRITE, p.Inst.REG_WRITE, p.Inst.SYNC_WRITE, p.Inst.BULK_WRITE, p.Inst.ACTION}


def wait_for(what: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if what():
            return True
        time.sleep(0.005)
    return what()


def driver(port: str, tmp: Path | None = None, **cfg: object) -> DynamixelDriver:
    config = DynamixelConfig(port=port, **{**SLACK, **cfg})  # type: ignore[arg-type]
    log = tmp / "bus.log" if tmp is not None else None
    return DynamixelDriver(ROBOT, config, 200.0, WallClock(), record_path=log)


@pytest.fixture
def emu() -> Iterator[DxlEmulator]:
    with DxlEmulator(ROBOT) as e:
        yield e


def _instructions(log: Path) -> list[p.Packet]:
    tx = b"".join(data for _, d, data in read_bus_log(log) if d == "tx")
    return p.parse(tx, "instruction")


def test_connect_reads_and_writes_nothing(emu: DxlEmulator, tmp_path: Path) -> None:
    drv = driver(emu.port, tmp_path)
    try:
        state = drv.connect()
        rows = drv.check_rows()
    finally:
        drv.close()
    q_true = emu.physics.joints()[0]  # an unpowered arm rests (and sags) near its sleep pose
    straight = [0, 1, 2, 3, 5]  # not reversed: joint-frame before any Drive Mode is written
    assert np.allclose(state.q[straight], q_true[straight], atol=0.02)
    assert [r["id"] for r in rows] == list(range(1, 10))
    assert {r["model"] for r in rows} == {"XM430-W350", "XL430-W250"}
    insts = {pk.inst for pk in _instructions(tmp_path / "bus.log")}
    assert insts and not insts & WRITES, insts
    assert not any(emu.servo(i).read("torque_enable") for i in range(1, 10))


def test_the_drive_modes_make_joint_frame_positions(emu: DxlEmulator) -> None:
    """The wrist angle servo is mounted reversed: until its Drive Mode says so it reports the
    mirrored angle (the driver mirrors it back at connect); after enable it reports the joint's
    angle itself, and every joint reads what the physics holds."""
    drv = driver(emu.port)
    try:
        before = drv.connect().q
        q_true = emu.physics.joints()[0]
        assert np.allclose(before, q_true, atol=0.02)
        raw = t.tick_to_rad(emu.servo(7).read("present_position"))
        assert abs(raw + q_true[4]) < 0.02  # the servo itself reads the mirror
        drv.enable()
        drv.hold()
        assert wait_for(lambda: np.allclose(drv.read().q, emu.physics.joints()[0], atol=0.02))
        assert abs(t.tick_to_rad(emu.servo(7).read("present_position")) - q_true[4]) < 0.05
        assert emu.servo(7).read("drive_mode") & t.DRIVE_REVERSE
        assert emu.servo(3).read("secondary_id") == 2 and emu.servo(5).read("secondary_id") == 4
        assert emu.servo(9).read("operating_mode") == t.MODE_PWM
    finally:
        drv.close()
    assert not any(emu.servo(i).read("torque_enable") for i in range(1, 10))


def test_commands_move_the_arm_and_the_gripper(emu: DxlEmulator) -> None:
    drv = driver(emu.port)
    try:
        drv.connect()
        drv.enable()
        q0 = drv.read().q
        target = q0.copy()
        target[0] += 0.3
        target[1] += 0.2
        zeros = np.zeros(6)
        drv.command(q0, zeros)  # the first command: the measured pose
        for k in range(1, 101):
            drv.command(q0 + (target - q0) * k / 100, zeros)
            time.sleep(0.005)
        assert wait_for(lambda: np.allclose(emu.physics.joints()[0][:2], target[:2], atol=0.03))
        assert wait_for(lambda: np.allclose(drv.read().q[:2], target[:2], atol=0.03))
        drv.set_gripper(0.0)
        assert wait_for(lambda: emu.physics.finger_m() < 0.018)
        assert wait_for(lambda: drv.read().gripper < 0.15)
        drv.set_gripper(1.0)
        assert wait_for(lambda: drv.read().gripper > 0.85)
        assert not drv.read().faults.any()
    finally:
        drv.close()


def test_the_first_command_must_be_the_measured_pose(emu: DxlEmulator) -> None:
    drv = driver(emu.port)
    try:
        q0 = drv.connect().q
        drv.enable()
        with pytest.raises(DriverError, match="first command differs"):
            drv.command(q0 + 0.3, np.zeros(6))
        assert drv.mode == "estopped"
    finally:
        drv.close()


def test_a_missing_servo_or_a_wrong_model_is_named(emu: DxlEmulator) -> None:
    emu.faults.add(parse_fault("silent:4"))
    drv = driver(emu.port)
    try:
        with pytest.raises(DriverError, match=r"no reply from servo 4 \(joint 'elbow'"):
            drv.connect()
    finally:
        drv.close()


def test_a_wrong_model_is_refused(emu: DxlEmulator) -> None:
    emu.servo(8).poke("model_number", 1020)
    drv = driver(emu.port)
    try:
        with pytest.raises(DriverError, match=r"servo 8 \(joint 'wrist_rotate'\) is a XM430-W350"):
            drv.connect()
    finally:
        drv.close()


def _enabled(emu: DxlEmulator) -> DynamixelDriver:
    drv = driver(emu.port)
    drv.connect()
    drv.enable()
    drv.hold()
    assert wait_for(lambda: drv.ticks > 3)
    return drv


@pytest.mark.parametrize(
    ("fault", "servo", "code"),
    [
        ("overload:2", 2, t.HW_OVERLOAD),
        ("overtemp:5", 5, t.HW_OVERHEATING),  # a shadow: its joint (elbow) faults
        ("voltage:9", 9, t.HW_INPUT_VOLTAGE),
        ("watchdog:6", 6, FAULT_WATCHDOG),
        ("silent:7", 7, FAULT_NO_REPLY),
    ],
)
def test_every_fault_is_seen_within_two_servo_ticks(
    emu: DxlEmulator, fault: str, servo: int, code: int
) -> None:
    """From the first tick whose reply shows the fault (or lacks the servo), the joint's
    fault code is set within two ticks (``missed_replies`` = 2 for a silent servo)."""
    drv = _enabled(emu)
    try:
        spec = ROBOT.description.servos
        assert spec is not None
        joint = spec.by_id(servo).joint_index
        emu.faults.add(dataclasses.replace(parse_fault(fault), at_s=0.0))
        fb = drv.feedback[servo]
        seen: list[int] = []

        def shown() -> bool:
            if (fb.missed or fb.hardware_error or fb.watchdog < 0) and not seen:
                seen.append(drv.ticks)
            return bool(drv.read().faults[joint])

        assert wait_for(shown)
        assert drv.read().faults[joint] == code
        assert drv.ticks - seen[0] <= 2
        assert drv.fault_messages()
    finally:
        drv.close()


def test_estop_holds_then_cuts_torque(emu: DxlEmulator) -> None:
    drv = _enabled(emu)
    try:
        drv.estop()
        assert wait_for(lambda: not any(emu.servo(i).read("torque_enable") for i in range(1, 10)))
        assert drv.mode == "estopped"
    finally:
        drv.close()


def test_hostile_bytes_never_stop_the_driver(emu: DxlEmulator) -> None:
    """Random bursts between replies: skipped and counted; the feedback stays fresh."""
    drv = _enabled(emu)
    try:
        emu.faults.add(parse_fault("garbage:500"))
        n0 = drv.ticks
        assert wait_for(lambda: drv.ticks > n0 + 200 and drv.port.stats.junk_bytes > 500)
        stamp, n1 = drv.read().t_s, drv.ticks
        assert wait_for(lambda: drv.ticks > n1 + 5 and drv.read().t_s > stamp)
        assert not drv.read().faults.any(), drv.fault_messages()
    finally:
        drv.close()


def test_a_rate_beyond_the_wire_is_refused_naming_the_ceiling(emu: DxlEmulator) -> None:
    cfg = DynamixelConfig(port=emu.port)
    with pytest.raises(DriverError, match=r"carries at most 2\d\d Hz"):
        DynamixelDriver(ROBOT, cfg, 1000.0, WallClock())


def test_a_baud_rate_no_servo_runs_at_is_refused(emu: DxlEmulator) -> None:
    with pytest.raises(DriverError, match=r"dynamixel.baud 250000: the servos run at one of"):
        driver(emu.port, baud=250_000)


def test_a_port_that_does_not_exist_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(DriverError, match="cannot open the DYNAMIXEL port"):
        driver(str(tmp_path / "ttyUSB9"))
