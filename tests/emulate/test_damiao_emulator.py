"""The Damiao driver against the emulated OpenArm on python-can's virtual bus (one process).

Real libraries throughout: python-can's virtual bus, MuJoCo physics, Pinocchio gravity. Wall
clock; timing tolerances are generous (shared 2-core machines): the assertions are about
what happens, not how fast.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from vote_ctrl.drivers.can import damiao as dm
from vote_ctrl.drivers.can.base import FAULT_BUS_OFF, DriverError
from vote_ctrl.drivers.can.bus import BusError, CanBus
from vote_ctrl.drivers.can.damiao_driver import DamiaoDriver
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate.damiao import QUIET_S
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.emulate.faults import parse_fault
from vote_ctrl.robot import load_robot
from vote_ctrl.robot.model import Robot
from vote_ctrl.timing.clock import WallClock

ROBOT = "openarm"
SERVO_HZ = 500.0
MOTION_IDS = set(range(0x01, 0x09))  # MIT command frames go to the motor ids


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot(ROBOT)


@pytest.fixture
def bus_cfg() -> CanConfig:
    return CanConfig(interface="virtual", channel=f"test-{uuid.uuid4().hex}", fd=True)


@pytest.fixture
def emulator(robot: Robot, bus_cfg: CanConfig) -> Iterator[Emulator]:
    with Emulator(robot, bus_cfg) as emu:
        yield emu


def make_driver(robot: Robot, cfg: CanConfig, record: Path | None = None) -> DamiaoDriver:
    return DamiaoDriver(robot, cfg, SERVO_HZ, WallClock(), record_path=record, log=lambda m: None)


def run_ticks(drv: DamiaoDriver, q_of_t, seconds: float) -> list[np.ndarray]:
    """Command ``q_of_t(t)`` at the servo rate for ``seconds``; the states read each tick."""
    period = 1.0 / SERVO_HZ
    t0 = time.monotonic()
    states = []
    for k in range(int(seconds * SERVO_HZ)):
        q = q_of_t(k * period)
        drv.command(q, np.zeros_like(q))
        states.append(drv.read())
        delay = t0 + (k + 1) * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return states


def frames_of(path: Path) -> list[can.Message]:
    return list(can.LogReader(str(path)))


def test_bring_up_reads_then_enables_and_first_command_is_the_measured_pose(
    robot: Robot, bus_cfg: CanConfig, emulator: Emulator, tmp_path: Path
) -> None:
    record = tmp_path / "bus.log"
    drv = make_driver(robot, bus_cfg, record)
    try:
        state = drv.connect()
        # A disabled arm has no brake: it sags under gravity from the sleep pose while the
        # test starts, by how much depends on the machine's load. The driver must read what
        # the motors measure, which is what the physics has.
        q_true, _, _ = emulator.physics.joints()
        np.testing.assert_allclose(state.q, q_true, atol=0.02)
        np.testing.assert_allclose(q_true, robot.description.pose("sleep"), atol=0.15)
        assert not state.faults.any()
        time.sleep(0.05)
        enabled_before = [m.enabled for m in emulator.firmware.motors.values()]  # type: ignore[attr-defined]
        assert not any(enabled_before)  # connect enabled nothing
        drv.enable()
        motors = emulator.firmware.motors  # type: ignore[attr-defined]
        assert all(m.status == dm.Status.ENABLED for m in motors.values())
        # Register 9 was set from [can] motor_timeout_s.
        assert all(
            m.timeout_units == dm.timeout_units(bus_cfg.motor_timeout_s) for m in motors.values()
        )
    finally:
        drv.close()
    log = frames_of(record)
    sent = [m for m in log if not m.is_rx]
    first_enable = next(i for i, m in enumerate(sent) if bytes(m.data) == dm.ENABLE)
    motion = [
        i
        for i, m in enumerate(sent)
        if m.arbitration_id in MOTION_IDS and dm.special_kind(bytes(m.data)) is None
    ]
    assert motion and min(motion) > first_enable  # no motion frame before enable
    # The first MIT command of each joint motor is the position it last reported (a disabled
    # OpenArm has no brakes: the pose at enable, not the one at connect).
    for spec in robot.description.motors.joints:  # type: ignore[union-attr]
        rng = drv.ranges[spec.motor_id]
        i_cmd = next(
            i
            for i, m in enumerate(log)
            if not m.is_rx
            and m.arbitration_id == spec.motor_id
            and dm.special_kind(bytes(m.data)) is None
        )
        reply = next(
            m for m in reversed(log[:i_cmd]) if m.is_rx and m.arbitration_id == spec.reply_id
        )
        measured = dm.decode_reply(bytes(reply.data), rng).p_rad
        cmd = dm.decode_command(bytes(log[i_cmd].data), rng)
        assert abs(cmd.p_rad - measured) <= 2 * dm.lsb(-rng.p_max, rng.p_max, 16)


def test_a_missing_motor_at_connect_is_a_clear_error_and_nothing_is_enabled(
    robot: Robot, bus_cfg: CanConfig, emulator: Emulator
) -> None:
    emulator.faults.add(parse_fault("silent:3"))
    drv = make_driver(robot, bus_cfg)
    with pytest.raises(DriverError, match=r"no reply from motor 0x03 .* within 100 ms"):
        drv.connect()
    drv.close()
    assert not any(m.enabled for m in emulator.firmware.motors.values())  # type: ignore[attr-defined]


def test_a_second_connect_is_an_error(robot: Robot, bus_cfg: CanConfig, emulator: Emulator) -> None:
    """One owner of the life cycle: connecting a connected driver is a mistake, said."""
    drv = make_driver(robot, bus_cfg)
    try:
        drv.connect()
        with pytest.raises(DriverError, match=r"connect\(\) in state 'connected'"):
            drv.connect()
    finally:
        drv.close()


def test_no_arm_on_the_bus_is_a_clear_error(robot: Robot, bus_cfg: CanConfig) -> None:
    drv = make_driver(robot, bus_cfg)
    with pytest.raises(DriverError, match="no reply from motor 0x01"):
        drv.connect()
    drv.close()


def test_a_bad_interface_is_a_clear_error() -> None:
    with pytest.raises(BusError, match="cannot open CAN interface 'socketcan' channel 'nocan9'"):
        CanBus(CanConfig(interface="socketcan", channel="nocan9"), lambda *a: None)


def test_a_trajectory_is_tracked_through_the_emulator(
    robot: Robot, bus_cfg: CanConfig, emulator: Emulator
) -> None:
    drv = make_driver(robot, bus_cfg)
    try:
        drv.connect()
        drv.enable()
        q0 = drv.read().q.copy()
        lo, hi = robot.joints.lower_rad[3], robot.joints.upper_rad[3]
        # 0.3 rad on the elbow (joint4), toward the middle of its range, a cosine blend over 1 s
        amp = 0.3 if q0[3] < 0.5 * (lo + hi) else -0.3

        def q_of_t(t: float) -> np.ndarray:
            q = q0.copy()
            q[3] += amp * 0.5 * (1 - np.cos(np.pi * min(t, 1.0)))
            return q

        states = run_ticks(drv, q_of_t, 1.5)
        err = np.array([np.abs(s.q - q_of_t(i / SERVO_HZ)).max() for i, s in enumerate(states)])
        assert not any(s.faults.any() for s in states)
        # Measured: max ~0.02 rad while moving, < 0.005 rad settled (kp 80 N.m/rad + gravity
        # feed-forward). The moving bound leaves room for a loaded machine (0.12 rad seen with a
        # training beside the suite: the emulator's physics thread starved) and still fails a
        # wrong sign (the joint then runs away from the 0.3 rad move); settling is strict.
        assert err.max() < 0.2
        assert abs(states[-1].q[3] - (q0[3] + amp)) < 0.02
        # the elbow answered (how many replies beat the tick is the bench's figure)
        assert drv.stats()["replies"]["0x04"] > 0  # type: ignore[index]
    finally:
        drv.close()


@pytest.mark.parametrize(
    ("fault", "what"),
    [
        ("overtemp:5", "mos_over_temp"),
        ("overcurrent:2", "over_current"),
        ("busoff", "bus-off"),
    ],
)
def test_injected_motor_faults_reach_the_driver(
    robot: Robot, bus_cfg: CanConfig, emulator: Emulator, fault: str, what: str
) -> None:
    drv = make_driver(robot, bus_cfg)
    try:
        drv.connect()
        drv.enable()
        q0 = drv.read().q.copy()
        run_ticks(drv, lambda t: q0, 0.05)
        emulator.faults.add(parse_fault(f"{fault}@{emulator.time_s:.3f}"))
        t_fault = time.monotonic()
        seen = None
        while time.monotonic() - t_fault < 1.0:
            run_ticks(drv, lambda t: q0, 1.0 / SERVO_HZ)
            st = drv.read()
            if st.faults.any():
                seen = st
                break
        assert seen is not None, f"{fault} never reached the driver"
        if fault == "busoff":
            assert (seen.faults == FAULT_BUS_OFF).all()
        messages = " ".join(drv.fault_messages()).lower()
        assert what.lower() in messages
        drv.estop()
        # Damped (kd 5 N.m.s/rad): a joint sinks at most at its gravity torque / kd (about
        # 2 rad/s on the shoulder); the faulted motor itself no longer drives at all.
        healthy = seen.faults == 0 if fault != "busoff" else np.zeros(robot.n_joints, bool)
        peak = 0.0
        for _ in range(30):
            time.sleep(0.01)
            peak = max(peak, float(np.abs(drv.read().qd[healthy]).max(initial=0.0)))
        assert peak < 3.0
    finally:
        drv.close()


def test_the_motor_command_timeout_fires_when_the_driver_stops(
    robot: Robot, bus_cfg: CanConfig, emulator: Emulator
) -> None:
    drv = make_driver(robot, bus_cfg)
    drv.connect()
    drv.enable()
    q0 = drv.read().q.copy()
    run_ticks(drv, lambda t: q0, 0.05)
    # The driver goes quiet (no close, no hold): after QUIET_S of silence the motors measure
    # their timeout on the wall clock.
    time.sleep(QUIET_S + bus_cfg.motor_timeout_s * 2)
    motors = emulator.firmware.motors  # type: ignore[attr-defined]
    assert all(m.status == dm.Status.COMM_LOST for m in motors.values())
    assert emulator.firmware.timeouts >= len(motors)  # type: ignore[attr-defined]
    drv.mode = "connected"  # the motors already stopped; close without re-disabling
    drv.close()


def test_hold_keeps_the_motors_alive(robot: Robot, bus_cfg: CanConfig, emulator: Emulator) -> None:
    drv = make_driver(robot, bus_cfg)
    try:
        drv.connect()
        drv.enable()
        drv.hold()
        time.sleep(bus_cfg.motor_timeout_s * 4)
        motors = emulator.firmware.motors  # type: ignore[attr-defined]
        assert all(m.status == dm.Status.ENABLED for m in motors.values())
    finally:
        drv.close()
    assert all(m.status == dm.Status.DISABLED for m in motors.values())  # close() disables


def test_garbage_frames_are_ignored_and_counted(
    robot: Robot, bus_cfg: CanConfig, emulator: Emulator
) -> None:
    emulator.faults.add(parse_fault("garbage:500"))
    drv = make_driver(robot, bus_cfg)
    try:
        drv.connect()
        drv.enable()
        q0 = drv.read().q.copy()
        states = run_ticks(drv, lambda t: q0, 0.4)
        assert not any(s.faults.any() for s in states)
        stats = drv.stats()
        assert int(stats["garbage_frames"]) + int(stats["unknown_frames"]) > 20  # type: ignore[call-overload]
        assert np.abs(states[-1].q - q0).max() < 0.02
    finally:
        drv.close()


def test_the_first_command_far_from_the_measured_pose_is_refused(
    robot: Robot, bus_cfg: CanConfig, emulator: Emulator
) -> None:
    drv = make_driver(robot, bus_cfg)
    try:
        drv.connect()
        drv.enable()
        q = drv.read().q + 0.3
        with pytest.raises(DriverError, match="first command differs"):
            drv.command(q, np.zeros_like(q))
    finally:
        drv.close()


def test_a_servo_rate_the_bus_cannot_carry_is_refused(robot: Robot) -> None:
    classic = CanConfig(interface="virtual", channel=f"x-{uuid.uuid4().hex}", fd=False)
    with pytest.raises(DriverError, match=r"servo rate 1000 Hz needs .* classic CAN 1 Mbit/s"):
        DamiaoDriver(robot, classic, 1000.0, WallClock())
