"""The DYNAMIXEL emulator (WidowX 250, nine servos on a pty) against ROBOTIS's own SDK.

Real libraries: dynamixel-sdk 4.1.0 (unmodified) on the emulator's pty, MuJoCo physics. The
first half checks the servo table's rules without a pty. Wall clock on a shared machine: the
assertions are about what happens (polled with generous deadlines), never how fast.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import dynamixel_sdk as sdk
import dynamixel_sdk.port_handler as sdk_port
import pytest

from vote_ctrl.drivers.dynamixel import protocol as p
from vote_ctrl.drivers.dynamixel import table as t
from vote_ctrl.drivers.dynamixel.protocol import ALERT, Inst, ResultError
from vote_ctrl.emulate.dynamixel.emulator import DxlEmulator
from vote_ctrl.emulate.dynamixel.instructions import ServoChain
from vote_ctrl.emulate.dynamixel.profile import Profile
from vote_ctrl.emulate.dynamixel.servo import Servo
from vote_ctrl.emulate.dynamixel.wire import PortLinkError
from vote_ctrl.emulate.faults import Fault, parse_fault
from vote_ctrl.emulate.process import EmulatorProcess, dxl_emulate_argv
from vote_ctrl.robot import load_robot
from vote_ctrl.robot.model import Robot
from vote_ctrl.robot.servos import ServosSpec

BAUD = 1_000_000
ARM_IDS = (1, 2, 4, 6, 7, 8)
ALL_IDS = tuple(range(1, 10))
REVERSED = (3, 5, 7)
SHADOWS = {3: 2, 5: 4}
DEADLINE_S = 30.0
SDK_LATENCY_MS = 100
"""The SDK's USB latency allowance (its LATENCY_TIMER, 16 ms): its reply timeout is twice
this plus the wire time. A loaded 2-core machine can hold the emulator's threads longer than
the default 34 ms; the tests are about what the bus does, not its deadlines."""
T = TypeVar("T")


# -- helpers ------------------------------------------------------------------------------------


def wait_for(what: str, fn: Callable[[], T], timeout_s: float = DEADLINE_S) -> T:
    """Poll ``fn`` until it returns something truthy (that value), or fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = fn()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.01)


def signed32(v: int) -> int:
    return v - (1 << 32) if v & 0x80000000 else v


class Bus:
    """The SDK on one emulator's port."""

    def __init__(self, emu: DxlEmulator) -> None:
        self.emu = emu
        self.port = sdk.PortHandler(emu.port)
        assert self.port.openPort()
        assert self.port.setBaudRate(BAUD)
        self.ph = sdk.PacketHandler(2.0)

    def close(self) -> None:
        self.port.closePort()

    def w1(self, dxl_id: int, address: int, value: int) -> tuple[int, int]:
        return self.ph.write1ByteTxRx(self.port, dxl_id, address, value)  # type: ignore[no-any-return]

    def w2(self, dxl_id: int, address: int, value: int) -> tuple[int, int]:
        return self.ph.write2ByteTxRx(self.port, dxl_id, address, value)  # type: ignore[no-any-return]

    def w4(self, dxl_id: int, address: int, value: int) -> tuple[int, int]:
        return self.ph.write4ByteTxRx(self.port, dxl_id, address, value)  # type: ignore[no-any-return]

    def ok1(self, dxl_id: int, name: str, value: int) -> None:
        comm, err = self.w1(dxl_id, t.addr(name), value)
        assert comm == sdk.COMM_SUCCESS and err & 0x7F == 0, (dxl_id, name, comm, err)

    def r1(self, dxl_id: int, name: str) -> int:
        v, comm, err = self.ph.read1ByteTxRx(self.port, dxl_id, t.addr(name))
        assert comm == sdk.COMM_SUCCESS and err & 0x7F == 0, (dxl_id, name, comm, err)
        return int(v)

    def r4(self, dxl_id: int, name: str) -> int:
        v, comm, err = self.ph.read4ByteTxRx(self.port, dxl_id, t.addr(name))
        assert comm == sdk.COMM_SUCCESS and err & 0x7F == 0, (dxl_id, name, comm, err)
        return signed32(int(v))

    def positions(self, ids: tuple[int, ...] = ALL_IDS, fast: bool = False) -> dict[int, int]:
        group = sdk.GroupSyncRead(self.port, self.ph, t.addr("present_position"), 4)
        for i in ids:
            assert group.addParam(i)
        comm = group.fastSyncRead() if fast else group.txRxPacket()
        assert comm == sdk.COMM_SUCCESS, self.ph.getTxRxResult(comm)
        return {i: signed32(group.getData(i, t.addr("present_position"), 4)) for i in ids}

    def sync_goals(self, goals: dict[int, int]) -> None:
        group = sdk.GroupSyncWrite(self.port, self.ph, t.addr("goal_position"), 4)
        for i, g in goals.items():
            assert group.addParam(i, list(int(g).to_bytes(4, "little", signed=True)))
        assert group.txPacket() == sdk.COMM_SUCCESS

    def bring_up(self) -> None:
        """What a host driver does: torque off, Return Delay 0, the reverse bits, the shadows'
        Secondary IDs, then torque on for the arm and its shadows."""
        for i in ALL_IDS:
            self.ok1(i, "torque_enable", 0)
            self.ok1(i, "return_delay_time", 0)
            self.ok1(i, "drive_mode", t.DRIVE_REVERSE if i in REVERSED else 0)
            self.ok1(i, "secondary_id", SHADOWS.get(i, 255))
        for i in (*ARM_IDS, *SHADOWS):
            self.ok1(i, "torque_enable", 1)


@pytest.fixture(scope="module", autouse=True)
def _sdk_latency() -> Iterator[None]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sdk_port, "LATENCY_TIMER", SDK_LATENCY_MS)
        yield


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture(scope="module")
def servos(robot: Robot) -> ServosSpec:
    spec = robot.description.servos
    assert spec is not None
    return spec


@pytest.fixture(scope="module")
def emu(robot: Robot) -> Iterator[DxlEmulator]:
    with DxlEmulator(robot) as e:
        yield e


@pytest.fixture(scope="module")
def bus(emu: DxlEmulator) -> Iterator[Bus]:
    b = Bus(emu)
    yield b
    b.close()


# -- the servo table without a pty ---------------------------------------------------------------


def make_servo(servos: ServosSpec, dxl_id: int) -> Servo:
    return Servo(servos.by_id(dxl_id), baud_code=t.BAUD_CODES[BAUD])


def test_power_up_table_holds_robot_toml_ids_and_the_models_defaults(servos: ServosSpec) -> None:
    s = make_servo(servos, 8)
    assert s.read("model_number") == 1060 and s.read("firmware_version") == 46
    assert s.read("id") == 8 and s.read("baud_rate") == t.BAUD_CODES[BAUD]
    assert s.read("return_delay_time") == 250 and s.return_delay_s == pytest.approx(500e-6)
    assert s.read("drive_mode") == 0 and s.read("secondary_id") == 255
    assert s.read("velocity_limit") == 265 and s.read("temperature_limit") == 72
    assert make_servo(servos, 1).read("model_number") == 1020


def test_access_rules(servos: ServosSpec) -> None:
    s = make_servo(servos, 1)
    assert s.read_bytes(t.TABLE_SIZE - 1, 2)[0] == ResultError.ACCESS
    assert s.read_bytes(0, 0)[0] == ResultError.DATA_LENGTH
    assert s.write_bytes(t.addr("model_number"), b"\x01\x00") == ResultError.ACCESS
    assert s.write_bytes(t.addr("goal_position"), b"\x00\x08") == ResultError.DATA_LENGTH
    assert s.write_bytes(t.addr("torque_enable"), b"\x02") == ResultError.DATA_RANGE
    beyond = p.u32(s.read("max_position_limit") + 1)
    assert s.write_bytes(t.addr("goal_position"), beyond) == ResultError.DATA_LIMIT
    assert s.write_bytes(t.addr("return_delay_time"), b"\x00") == ResultError.NONE
    assert s.write_bytes(t.addr("torque_enable"), b"\x01") == ResultError.NONE
    assert s.write_bytes(t.addr("return_delay_time"), b"\x05") == ResultError.ACCESS
    assert s.write_bytes(t.addr("indirect_address_1"), b"\x84\x00") == ResultError.ACCESS
    assert s.read("return_delay_time") == 0
    xl = make_servo(servos, 9)
    assert xl.write_bytes(t.addr("goal_current"), b"\x00\x00") == ResultError.ACCESS


def test_eeprom_is_not_written_through_the_secondary_id(servos: ServosSpec) -> None:
    s = make_servo(servos, 3)
    assert s.write_bytes(t.addr("drive_mode"), b"\x01", secondary=True) == ResultError.ACCESS
    assert s.write_bytes(t.addr("led"), b"\x01", secondary=True) == ResultError.NONE


def test_indirect_data_reads_and_writes_the_addresses_it_holds(servos: ServosSpec) -> None:
    s = make_servo(servos, 2)
    goal = t.addr("goal_position")
    for k in range(4):
        assert s.write_bytes(t.INDIRECT_ADDRESS + 2 * k, (goal + k).to_bytes(2, "little")) == 0
    assert s.write_bytes(t.INDIRECT_DATA, p.u32(2100)) == ResultError.NONE
    assert s.read("goal_position") == 2100
    code, data = s.read_bytes(t.INDIRECT_DATA, 4)
    assert code == 0 and p.signed(data) == 2100


def test_hardware_error_alerts_and_keeps_torque_off_until_reboot(servos: ServosSpec) -> None:
    s = make_servo(servos, 4)
    s.write_bytes(t.addr("torque_enable"), b"\x01")
    assert not s.trip(t.HW_INPUT_VOLTAGE)  # not in the default Shutdown (0x34)
    assert s.trip(t.HW_OVERLOAD)
    assert s.error_byte() == ALERT and not s.torque_on
    assert s.hardware_error == t.HW_OVERLOAD
    assert s.write_bytes(t.addr("torque_enable"), b"\x01") == ResultError.NONE
    assert not s.torque_on  # only a reboot restores torque
    s.reboot()
    assert s.error_byte() == 0 and s.hardware_error == 0
    s.write_bytes(t.addr("torque_enable"), b"\x01")
    assert s.torque_on


def test_bus_watchdog_trips_after_silence_and_clears_on_zero(servos: ServosSpec) -> None:
    s = make_servo(servos, 6)
    s.write_bytes(t.addr("torque_enable"), b"\x01")
    s.write_bytes(t.addr("bus_watchdog"), b"\x05")  # 100 ms
    s.heard(10.0)
    assert not s.watchdog_due(10.05)
    assert s.watchdog_due(10.15)
    s.trip_watchdog()
    assert s.read("bus_watchdog") == -1
    assert s.write_bytes(t.addr("goal_position"), p.u32(2048)) == ResultError.DATA_RANGE
    assert s.write_bytes(t.addr("bus_watchdog"), b"\x03") == ResultError.DATA_RANGE
    assert s.write_bytes(t.addr("bus_watchdog"), b"\x00") == ResultError.NONE
    assert s.read("bus_watchdog") == 0
    assert s.write_bytes(t.addr("goal_position"), p.u32(2048)) == ResultError.NONE


def test_reg_write_waits_for_action_and_mode_change_resets_profiles(servos: ServosSpec) -> None:
    s = make_servo(servos, 9)
    assert s.register(t.addr("led"), b"\x01") == ResultError.NONE
    assert s.read("registered_instruction") == 1 and s.read("led") == 0
    s.action()
    assert s.read("led") == 1 and s.read("registered_instruction") == 0
    s.write_bytes(t.addr("profile_velocity"), p.u32(100))
    s.write_bytes(t.addr("operating_mode"), bytes((t.MODE_PWM,)))
    assert s.read("profile_velocity") == 0 and s.read("goal_pwm") == s.read("pwm_limit")


def test_chain_secondary_id_status_level_and_unknown_instruction(servos: ServosSpec) -> None:
    chain = ServoChain([make_servo(servos, i) for i in ALL_IDS], t.BAUD_CODES[BAUD])
    shadow = chain.servos[2]
    shadow.write_bytes(t.addr("secondary_id"), b"\x02")

    def run(packet: bytes) -> list[p.Packet]:
        (pk,) = p.parse(packet, "instruction")
        return [q for r in chain.handle(pk, 0.0) for q in p.parse(r.data)]

    assert [q.dxl_id for q in run(p.write(2, t.addr("led"), b"\x01"))] == [2]
    assert shadow.read("led") == 1  # executed, no reply
    assert run(p.write(20, t.addr("led"), b"\x00")) == []
    (err,) = run(p.instruction(1, 0x7E))
    assert err.error == ResultError.INSTRUCTION
    chain.servos[0].write_bytes(t.addr("status_return_level"), b"\x01")
    assert run(p.write(1, t.addr("led"), b"\x01")) == []
    assert len(run(p.read(1, t.addr("led"), 1))) == 1
    replies = run(p.sync_read(t.addr("id"), 1, [4, 1, 7]))
    assert [q.dxl_id for q in replies] == [4, 1, 7]
    (fast,) = run(p.sync_read(t.addr("id"), 1, [4, 1, 7], fast=True))
    entries = p.parse_fast_sync(fast.params, fast.error, 1)
    assert [(i, d) for i, _, d in entries] == [(4, b"\x04"), (1, b"\x01"), (7, b"\x07")]


def test_profiles_by_time_and_by_velocity() -> None:
    move = Profile.by_time(0.0, 1.0, 0.0, 2.0, 0.3)
    assert move.at(2.0) == (1.0, 0.0) and move.running(1.9) and not move.running(2.01)
    assert move.at(1.0)[0] == pytest.approx(0.5)
    short = Profile.by_velocity(0.0, -0.01, 0.0, 10.0, 1.0)  # triangular
    assert short.t_total == pytest.approx(2 * math.sqrt(0.01))
    assert short.at(short.t_total / 2)[0] == pytest.approx(-0.005)
    assert Profile.from_registers(0.0, 1.0, 0.0, 0, 0, False).at(0.0)[0] == 1.0


def test_new_fault_kinds_parse() -> None:
    assert parse_fault("overload:8@1.5") == Fault("overload", motor=8, at_s=1.5)
    assert parse_fault("voltage:0x4") == Fault("voltage", motor=4)
    assert parse_fault("watchdog:6@2") == Fault("watchdog", motor=6, at_s=2.0)
    assert parse_fault("garbage:50").value == 50.0


# -- the SDK on the pty ----------------------------------------------------------------------


def test_sdk_pings_every_servo_with_its_model_number(bus: Bus, servos: ServosSpec) -> None:
    for s in servos.servos:
        model, comm, err = bus.ph.ping(bus.port, s.dxl_id)
        assert comm == sdk.COMM_SUCCESS and err == 0
        assert model == s.model.number


def test_sdk_reads_the_control_table(bus: Bus, emu: DxlEmulator) -> None:
    assert bus.r1(8, "firmware_version") == 46
    assert bus.r1(5, "id") == 5 and bus.r1(5, "baud_rate") == t.BAUD_CODES[BAUD]
    v, comm, _ = bus.ph.read2ByteTxRx(bus.port, 1, t.addr("model_number"))
    assert comm == sdk.COMM_SUCCESS and v == 1020
    assert bus.r4(1, "velocity_limit") == 200
    assert 0 < bus.r1(4, "present_temperature") < bus.r1(4, "temperature_limit")
    waist = emu.physics.joints()[0][0]
    assert abs(t.tick_to_rad(bus.r4(1, "present_position")) - waist) < 0.05
    _, _, err = bus.ph.read1ByteTxRx(bus.port, 1, t.TABLE_SIZE + 10)
    assert err & 0x7F == ResultError.ACCESS


def test_sdk_eeprom_write_refused_with_torque_on(bus: Bus) -> None:
    bus.ok1(9, "torque_enable", 1)
    comm, err = bus.w1(9, t.addr("return_delay_time"), 10)
    assert comm == sdk.COMM_SUCCESS and err & 0x7F == ResultError.ACCESS
    comm, err = bus.w2(9, t.addr("model_number"), 7)
    assert err & 0x7F == ResultError.ACCESS
    comm, err = bus.w1(9, t.addr("status_return_level"), 3)
    assert err & 0x7F == ResultError.DATA_RANGE
    bus.ok1(9, "torque_enable", 0)
    bus.ok1(9, "return_delay_time", 10)
    assert bus.r1(9, "return_delay_time") == 10


def test_positions_read_in_the_joint_frame_only_with_the_right_drive_mode(
    bus: Bus, emu: DxlEmulator
) -> None:
    """Wrist angle (ID 7) is mounted reversed: without its Drive Mode reverse bit it reads
    the negated joint angle, with it the joint angle."""
    bus.ok1(7, "torque_enable", 0)
    bus.ok1(7, "drive_mode", 0)
    bus.ok1(1, "torque_enable", 0)

    def wrist() -> float:
        return float(emu.physics.joints()[0][4])

    raw = bus.r4(7, "present_position")
    assert abs(t.tick_to_rad(raw) + wrist()) < 0.05, (raw, wrist())
    bus.ok1(7, "drive_mode", t.DRIVE_REVERSE)
    fixed = bus.r4(7, "present_position")
    assert abs(t.tick_to_rad(fixed) - wrist()) < 0.05, (fixed, wrist())
    assert abs(wrist()) > 0.3  # the sleep pose: the two readings differ
    bus.w4(1, t.addr("homing_offset"), 100)
    waist = t.rad_to_tick(float(emu.physics.joints()[0][0]))
    assert abs(bus.r4(1, "present_position") - 100 - waist) < 30
    bus.w4(1, t.addr("homing_offset"), 0)


def test_shadow_executes_packets_to_its_secondary_id_without_replying(bus: Bus) -> None:
    bus.ok1(3, "torque_enable", 0)
    bus.ok1(3, "secondary_id", 20)
    comm, _ = bus.w1(20, t.addr("led"), 1)  # nobody has ID 20: no reply
    assert comm == sdk.COMM_RX_TIMEOUT
    assert bus.r1(3, "led") == 1
    bus.ok1(3, "secondary_id", 2)
    bus.ok1(3, "drive_mode", t.DRIVE_REVERSE)
    bus.ok1(2, "led", 0)  # the master replies, its shadow follows
    assert bus.r1(3, "led") == 0
    pos = bus.positions((2, 3))
    assert abs(pos[2] - pos[3]) < 30, pos  # the same joint, read in the same frame


def test_sync_write_goals_then_sync_read_until_the_arm_gets_there(
    bus: Bus, emu: DxlEmulator
) -> None:
    bus.bring_up()
    start = bus.positions()
    delta = {1: 300, 2: 200, 4: -200, 6: 250, 7: -150, 8: 300}
    goals = {i: start[i] + d for i, d in delta.items()}
    bus.sync_goals(goals)

    def arrived() -> dict[int, int] | None:
        now = bus.positions()
        return now if all(abs(now[i] - g) < 25 for i, g in goals.items()) else None

    now = wait_for("the arm at its goals", arrived)
    assert abs(now[3] - now[2]) < 30 and abs(now[5] - now[4]) < 30  # shadows followed
    wait_for("shoulder in position", lambda: bus.r1(2, "moving_status") & 0x01)
    assert bus.r4(1, "goal_position") == goals[1]


def test_fast_sync_read_agrees_with_sync_read(bus: Bus) -> None:
    bus.bring_up()
    slow = bus.positions()
    fast = bus.positions(fast=True)
    assert all(abs(slow[i] - fast[i]) < 30 for i in ALL_IDS), (slow, fast)


def test_time_profile_moves_in_the_time_it_was_given(bus: Bus, emu: DxlEmulator) -> None:
    bus.bring_up()
    bus.ok1(6, "torque_enable", 0)
    bus.ok1(6, "drive_mode", t.DRIVE_TIME_PROFILE)
    bus.ok1(6, "torque_enable", 1)
    assert bus.w4(6, t.addr("profile_velocity"), 400)[0] == sdk.COMM_SUCCESS
    bus.w4(6, t.addr("profile_acceleration"), 100)
    goal = bus.r4(6, "present_position") + 400
    bus.w4(6, t.addr("goal_position"), goal)
    wait_for("the profile running", lambda: bus.r1(6, "moving_status") & 0x02)
    wait_for("the profile's end", lambda: bus.r4(6, "position_trajectory") == goal)
    wait_for("forearm roll there", lambda: abs(bus.r4(6, "present_position") - goal) < 25)
    bus.w4(6, t.addr("profile_velocity"), 0)


def test_bus_watchdog_stops_a_servo_the_host_forgot(bus: Bus, emu: DxlEmulator) -> None:
    bus.bring_up()
    bus.ok1(1, "bus_watchdog", 5)  # 100 ms; then nothing more to ID 1
    wait_for("the watchdog to trip", lambda: emu.servo(1).read("bus_watchdog") == -1)
    assert bus.r1(1, "bus_watchdog") == 0xFF
    comm, err = bus.w4(1, t.addr("goal_position"), bus.r4(1, "present_position"))
    assert comm == sdk.COMM_SUCCESS and err & 0x7F == ResultError.DATA_RANGE
    bus.ok1(1, "bus_watchdog", 0)
    comm, err = bus.w4(1, t.addr("goal_position"), bus.r4(1, "present_position"))
    assert err == 0
    emu.faults.add(Fault("watchdog", motor=6, at_s=emu.time_s))
    wait_for("the injected watchdog trip", lambda: bus.r1(6, "bus_watchdog") == 0xFF)
    bus.ok1(6, "bus_watchdog", 0)


@pytest.mark.parametrize(
    ("kind", "dxl_id", "bit"),
    [
        ("overload", 8, t.HW_OVERLOAD),
        ("overcurrent", 1, t.HW_OVERLOAD),
        ("overtemp", 6, t.HW_OVERHEATING),
        ("voltage", 4, t.HW_INPUT_VOLTAGE),
    ],
)
def test_hardware_fault_alerts_and_drops_torque_until_reboot(
    bus: Bus, emu: DxlEmulator, kind: str, dxl_id: int, bit: int
) -> None:
    bus.bring_up()
    if kind == "voltage":  # input voltage is not in the default Shutdown (0x34)
        bus.ok1(dxl_id, "torque_enable", 0)
        bus.ok1(dxl_id, "shutdown", 0x35)
        bus.ok1(dxl_id, "torque_enable", 1)
    emu.faults.add(Fault(kind, motor=dxl_id, at_s=emu.time_s))  # type: ignore[arg-type]

    def alert() -> bool:
        _, comm, err = bus.ph.ping(bus.port, dxl_id)
        return comm == sdk.COMM_SUCCESS and bool(err & ALERT)

    wait_for(f"the {kind} alert", alert)
    assert bus.r1(dxl_id, "hardware_error_status") & bit
    assert bus.r1(dxl_id, "torque_enable") == 0
    comm, err = bus.w1(dxl_id, t.addr("torque_enable"), 1)
    assert comm == sdk.COMM_SUCCESS and err & ALERT
    assert bus.r1(dxl_id, "torque_enable") == 0
    if kind == "overtemp":
        assert bus.r1(dxl_id, "present_temperature") > bus.r1(dxl_id, "temperature_limit")
    if kind == "voltage":
        _, _, _ = bus.ph.read2ByteTxRx(bus.port, dxl_id, t.addr("present_input_voltage"))
        assert emu.servo(dxl_id).read("present_input_voltage") < 95
    comm, err = bus.ph.reboot(bus.port, dxl_id)
    assert comm == sdk.COMM_SUCCESS
    _, comm, err = bus.ph.ping(bus.port, dxl_id)
    assert comm == sdk.COMM_SUCCESS and err == 0
    bus.ok1(dxl_id, "torque_enable", 1)
    assert bus.r1(dxl_id, "torque_enable") == 1


def test_stuck_joint_stays_while_its_trajectory_runs(bus: Bus, emu: DxlEmulator) -> None:
    bus.bring_up()
    bus.ok1(8, "torque_enable", 0)
    bus.ok1(8, "drive_mode", t.DRIVE_TIME_PROFILE)
    bus.ok1(8, "torque_enable", 1)
    bus.w4(8, t.addr("profile_velocity"), 200)
    emu.faults.add(Fault("stuck", motor=8, at_s=emu.time_s))
    wait_for("the joint locked", lambda: 5 in emu.physics._locked)
    start = bus.r4(8, "present_position")
    goal = start + 500
    bus.w4(8, t.addr("goal_position"), goal)
    wait_for("the trajectory's end", lambda: bus.r4(8, "position_trajectory") == goal)
    assert abs(bus.r4(8, "present_position") - start) < 5


def test_gripper_pwm_closes_and_opens_the_jaw(bus: Bus, emu: DxlEmulator) -> None:
    bus.ok1(9, "torque_enable", 0)
    bus.ok1(9, "operating_mode", t.MODE_PWM)
    bus.w2(9, t.addr("goal_pwm"), -300 & 0xFFFF)
    start = bus.r4(9, "present_position")
    finger = emu.physics.finger_m()
    bus.ok1(9, "torque_enable", 1)
    wait_for("the jaw closing", lambda: bus.r4(9, "present_position") < start - 300)
    assert emu.physics.finger_m() < finger - 0.003  # 300 ticks from open: ~5 mm
    bus.w2(9, t.addr("goal_pwm"), 300)
    wait_for("the jaw opening", lambda: bus.r4(9, "present_position") > start - 100)
    bus.ok1(9, "torque_enable", 0)


def test_a_host_at_another_baud_rate_is_not_heard(bus: Bus) -> None:
    assert bus.port.setBaudRate(57600)
    _, comm, _ = bus.ph.ping(bus.port, 1)
    assert comm != sdk.COMM_SUCCESS
    assert bus.port.setBaudRate(BAUD)
    _, comm, _ = bus.ph.ping(bus.port, 1)
    assert comm == sdk.COMM_SUCCESS
    assert bus.emu.stats.baud_mismatch_bytes > 0


def test_a_packet_with_a_bad_crc_is_dropped_and_counted(bus: Bus) -> None:
    bad = bytearray(p.write(1, t.addr("led"), b"\x01"))
    bad[-1] ^= 0xFF
    before = bus.emu.stats.bad_crc
    bus.port.clearPort()
    bus.port.writePort(bytes(bad))
    wait_for("the bad CRC counted", lambda: bus.emu.stats.bad_crc > before)
    assert bus.r1(1, "led") == 0
    _, comm, _ = bus.ph.ping(bus.port, 1)
    assert comm == sdk.COMM_SUCCESS


# -- faults on their own emulators -----------------------------------------------------------


def test_garbage_on_the_wire_does_not_stop_the_sdk(robot: Robot) -> None:
    with DxlEmulator(robot, faults=(Fault("garbage", value=400.0),)) as emu:
        b = Bus(emu)
        try:
            wait_for("noise on the wire", lambda: emu.stats.garbage_sent > 5)
            for _ in range(60):
                assert set(b.positions()) == set(ALL_IDS)
                b.sync_goals({1: 2048})
                _, comm, _ = b.ph.ping(b.port, 9)
                assert comm == sdk.COMM_SUCCESS
        finally:
            b.close()
        assert emu.stats.garbage_sent > 5


def test_a_silent_servo_times_out_while_the_others_answer(robot: Robot) -> None:
    with DxlEmulator(robot, faults=(parse_fault("silent:5"),)) as emu:
        b = Bus(emu)
        try:
            _, comm, _ = b.ph.ping(b.port, 5)
            assert comm == sdk.COMM_RX_TIMEOUT
            for i in (1, 2, 3, 4, 6, 7, 8, 9):
                _, comm, _ = b.ph.ping(b.port, i)
                assert comm == sdk.COMM_SUCCESS, i
            assert set(b.positions((1, 2, 3, 4))) == {1, 2, 3, 4}
            group = sdk.GroupSyncRead(b.port, b.ph, t.addr("present_position"), 4)
            for i in ALL_IDS:
                group.addParam(i)
            assert group.txRxPacket() != sdk.COMM_SUCCESS
        finally:
            b.close()
        assert emu.stats.ignored_silent > 0


def test_a_link_never_replaces_a_real_file(robot: Robot, tmp_path: Path) -> None:
    path = tmp_path / "ttyUSB0"
    path.write_text("not a tty")
    with pytest.raises(PortLinkError, match="not a symlink"):
        DxlEmulator(robot, link=path)
    assert path.read_text() == "not a tty"


def test_emulate_cli_runs_the_bus_in_a_child_and_names_its_port(tmp_path: Path) -> None:
    link = tmp_path / "ttyDXL"
    cmd = dxl_emulate_argv("widowx", link, duration_s=120.0, json=True)
    with EmulatorProcess(cmd) as child:
        assert child.port == str(link) and child.pty is not None
        assert child.pty.startswith("/dev/")
        port = sdk.PortHandler(child.port)
        assert port.openPort() and port.setBaudRate(BAUD)
        ph = sdk.PacketHandler(2.0)
        try:
            model, comm, _ = ph.ping(port, 9)
            assert comm == sdk.COMM_SUCCESS and model == 1060
        finally:
            port.closePort()
        assert child.stop() == 0
    assert not link.exists() and not link.is_symlink()
    stats: dict[str, Any] = __import__("json").loads(child.stdout.strip().splitlines()[-1])
    assert stats["packets"] >= 1 and stats["replies"] >= 1


def test_instruction_codes_cover_the_reads(bus: Bus) -> None:
    """Bulk Read through the SDK (one servo's Goal Position, another's ID)."""
    group = sdk.GroupBulkRead(bus.port, bus.ph)
    assert group.addParam(2, t.addr("id"), 1)
    assert group.addParam(9, t.addr("model_number"), 2)
    assert group.txRxPacket() == sdk.COMM_SUCCESS
    assert group.getData(2, t.addr("id"), 1) == 2
    assert group.getData(9, t.addr("model_number"), 2) == 1060
    assert Inst.BULK_READ == 0x92
