"""AgileX PiPER protocol v2 codecs: round trips, saturation, byte vectors, bit properties,
dispatchers, and cross-checks against the vendor SDK (piper_sdk; skipped when not installed)."""

from __future__ import annotations

import math
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.drivers.can import piper as pp
from vote_ctrl.drivers.can.frames import CodecError, Frame, Garbage

MDEG_RAD = math.radians(0.001)  # one wire quantum of a joint angle, rad
angles = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False)
six_angles = st.lists(angles, min_size=6, max_size=6)


# ---------------------------------------------------------------------------------------------
# Joints
# ---------------------------------------------------------------------------------------------


@given(q=six_angles)
def test_joint_targets_round_trip_within_half_quantum(q: list[float]) -> None:
    frames = pp.encode_joint_targets(q)
    assert [f.arbitration_id for f in frames] == [0x155, 0x156, 0x157]
    back = [x for f in frames for x in pp.decode_joint_pair(f.data)]
    for a, b in zip(q, back, strict=True):
        assert abs(a - b) <= 0.5 * MDEG_RAD * (1 + 1e-6)


@given(q=six_angles)
def test_joint_feedback_round_trip(q: list[float]) -> None:
    frames = pp.encode_joint_feedback(q)
    assert [f.arbitration_id for f in frames] == [0x2A5, 0x2A6, 0x2A7]
    for i, frame in enumerate(frames):
        out = pp.parse_arm_frame(frame.arbitration_id, frame.data)
        assert isinstance(out, pp.JointFeedback) and out.first_joint == 2 * i + 1
        for a, b in zip(q[2 * i : 2 * i + 2], out.q_rad, strict=True):
            assert abs(a - b) <= 0.5 * MDEG_RAD * (1 + 1e-6)


def test_joint_vector() -> None:
    # pi/2 = 90000 mdeg = 0x00015F90; -pi/2 = 0xFFFEA070; 1 degree = 1000 = 0x3E8.
    q = [0.0, math.pi / 2, -math.pi / 2, math.radians(1.0), math.radians(-0.0004), 1e-9]
    f12, f34, f56 = pp.encode_joint_targets(q)
    assert f12 == Frame(0x155, bytes.fromhex("0000000000015F90"))
    assert f34 == Frame(0x156, bytes.fromhex("FFFEA070000003E8"))
    assert f56.data == bytes(8)  # -0.0004 deg and 1e-9 rad round to 0
    assert pp.decode_joint_pair(bytes.fromhex("FFFFFFFF00000001")) == pytest.approx(
        (-MDEG_RAD, MDEG_RAD)
    )


def test_joint_angles_saturate_and_reject_nan() -> None:
    frames = pp.encode_joint_targets([1e12, -1e12, math.inf, -math.inf, 0.0, 0.0])
    assert frames[0].data == bytes.fromhex("7FFFFFFF80000000")
    assert frames[1].data == bytes.fromhex("7FFFFFFF80000000")
    with pytest.raises(CodecError):
        pp.encode_joint_targets([0.0, math.nan, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(CodecError):
        pp.encode_joint_targets([0.0] * 5)
    with pytest.raises(CodecError):
        pp.decode_joint_pair(bytes(7))


# ---------------------------------------------------------------------------------------------
# Host -> arm commands
# ---------------------------------------------------------------------------------------------


def test_emergency_stop() -> None:
    assert pp.encode_emergency_stop("stop") == Frame(0x150, bytes.fromhex("0100000000000000"))
    assert pp.encode_emergency_stop("resume").data == bytes.fromhex("0200000000000000")
    assert pp.decode_emergency_stop(bytes.fromhex("0100000000000000")).action == "stop"
    assert pp.decode_emergency_stop(bytes.fromhex("0002030000000000")) == pp.EmergencyStop(
        "none", 2, 3
    )
    with pytest.raises(CodecError):
        pp.decode_emergency_stop(bytes.fromhex("0300000000000000"))
    with pytest.raises(CodecError):
        pp.encode_emergency_stop("halt")  # type: ignore[arg-type]


def test_motion_ctrl_vectors_and_validation() -> None:
    assert pp.encode_motion_ctrl(pp.MotionCtrl(speed_pct=50)) == Frame(
        0x151, bytes.fromhex("0101320000000000")
    )
    mit = pp.MotionCtrl(move_mode=pp.MOVE_M, speed_pct=100, mit_mode=pp.MIT_MODE_MIT)
    assert pp.encode_motion_ctrl(mit).data == bytes.fromhex("010464AD00000000")
    assert pp.decode_motion_ctrl(bytes.fromhex("010464AD00000000")) == mit
    for bad in (
        pp.MotionCtrl(speed_pct=101),
        pp.MotionCtrl(speed_pct=-1),
        pp.MotionCtrl(speed_pct=10, mit_mode=0x12),
        pp.MotionCtrl(speed_pct=10, ctrl_mode=pp.CTRL_MODE_TEACH),
        pp.MotionCtrl(speed_pct=10, move_mode=6),
        pp.MotionCtrl(speed_pct=10, installation_pos=4),
    ):
        with pytest.raises(CodecError):
            pp.encode_motion_ctrl(bad)


@given(
    ctrl=st.sampled_from(pp.COMMANDABLE_CTRL_MODES),
    move=st.sampled_from(list(pp.MOVE_MODES)),
    speed=st.integers(0, 100),
    mit=st.sampled_from(pp.MIT_MODES),
    residence=st.integers(0, 255),
    install=st.integers(0, 3),
)
def test_motion_ctrl_round_trip(
    ctrl: int, move: int, speed: int, mit: int, residence: int, install: int
) -> None:
    m = pp.MotionCtrl(
        ctrl_mode=ctrl,
        move_mode=move,
        speed_pct=speed,
        mit_mode=mit,
        residence_time=residence,
        installation_pos=install,
    )
    frame = pp.encode_motion_ctrl(m)
    assert pp.parse_host_frame(frame.arbitration_id, frame.data) == m


def test_gripper_ctrl_vector() -> None:
    # 0.035 m = 35000 um = 0x000088B8; 1 N.m = 1000 = 0x03E8; enable 0x01; no zeroing.
    g = pp.GripperCtrl(0.035, 1.0, pp.GRIPPER_ENABLE)
    assert pp.encode_gripper_ctrl(g) == Frame(0x159, bytes.fromhex("000088B803E80100"))
    zero = pp.GripperCtrl(0.0, 0.0, pp.GRIPPER_DISABLE_CLEAR_ERROR, set_zero=True)
    assert pp.encode_gripper_ctrl(zero).data == bytes.fromhex("00000000000002AE")
    back = pp.decode_gripper_ctrl(bytes.fromhex("000088B803E80100"))
    assert back.stroke_m == pytest.approx(0.035) and back.effort_nm == pytest.approx(1.0)
    assert back.status_code == 1 and not back.set_zero


@given(
    stroke=st.floats(-2.0, 2.0),
    effort=st.floats(0.0, 5.0),
    status=st.sampled_from(pp.GRIPPER_STATUS_CODES),
    zero=st.booleans(),
)
def test_gripper_ctrl_round_trip(stroke: float, effort: float, status: int, zero: bool) -> None:
    frame = pp.encode_gripper_ctrl(pp.GripperCtrl(stroke, effort, status, zero))
    out = pp.parse_host_frame(frame.arbitration_id, frame.data)
    assert isinstance(out, pp.GripperCtrl)
    assert out.stroke_m == pytest.approx(stroke, abs=0.5e-6 + 1e-12)
    assert out.effort_nm == pytest.approx(effort, abs=0.5e-3 + 1e-12)
    assert (out.status_code, out.set_zero) == (status, zero)


def test_gripper_ctrl_saturates_and_validates() -> None:
    high = pp.decode_gripper_ctrl(pp.encode_gripper_ctrl(pp.GripperCtrl(1e9, 10.0, 1)).data)
    assert high.effort_nm == pytest.approx(pp.GRIPPER_EFFORT_MAX_NM)
    assert high.stroke_m == pytest.approx((2**31 - 1) * 1e-6)
    low = pp.decode_gripper_ctrl(pp.encode_gripper_ctrl(pp.GripperCtrl(-1e9, -1.0, 1)).data)
    assert low.effort_nm == 0.0 and low.stroke_m == pytest.approx(-(2**31) * 1e-6)
    with pytest.raises(CodecError):
        pp.encode_gripper_ctrl(pp.GripperCtrl(0.0, 0.0, 4))
    with pytest.raises(CodecError):
        pp.encode_gripper_ctrl(pp.GripperCtrl(math.nan, 0.0, 1))


def test_motor_enable() -> None:
    assert pp.encode_motor_enable(pp.MotorEnable(7, True)) == Frame(
        0x471, bytes.fromhex("0702000000000000")
    )
    assert pp.encode_motor_enable(pp.MotorEnable(pp.MOTOR_ALL, False)).data == bytes.fromhex(
        "FF01000000000000"
    )
    for motor in pp.MOTOR_NUMBERS:
        for enable in (True, False):
            frame = pp.encode_motor_enable(pp.MotorEnable(motor, enable))
            assert pp.decode_motor_enable(frame.data) == pp.MotorEnable(motor, enable)
    for bad in (0, 8, 0xFE):
        with pytest.raises(CodecError):
            pp.encode_motor_enable(pp.MotorEnable(bad, True))
    with pytest.raises(CodecError):
        pp.decode_motor_enable(bytes.fromhex("0703000000000000"))


def test_firmware_query_and_version() -> None:
    assert pp.encode_firmware_query() == Frame(0x4AF, bytes.fromhex("0100000000000000"))
    assert pp.parse_host_frame(0x4AF, bytes.fromhex("0100000000000000")) == pp.FirmwareQuery(1)
    frames = pp.encode_firmware_reply("xx S-V1.8-7 built")
    assert all(f.arbitration_id == 0x4AF and len(f.data) <= 8 for f in frames)
    chunks = [pp.parse_arm_frame(f.arbitration_id, f.data) for f in frames]
    assert all(isinstance(c, pp.FirmwareChunk) for c in chunks)
    buffer = b"".join(c.data for c in chunks if isinstance(c, pp.FirmwareChunk))
    text = pp.firmware_version(buffer)
    assert text == "S-V1.8-7"
    assert pp.parse_firmware_version(text) == (1, 8, 7)
    assert pp.firmware_version(b"S-V1.6-10\x00") == "S-V1.6-10"
    assert pp.firmware_version(b"no version") is None
    assert pp.parse_firmware_version("S-V2") is None
    assert pp.supports_classic_layouts((1, 8, 7))
    assert pp.supports_classic_layouts((1, 6, 10))
    assert not pp.supports_classic_layouts((1, 8, 8))
    with pytest.raises(CodecError):
        pp.encode_firmware_reply("")


# ---------------------------------------------------------------------------------------------
# Arm -> host feedback
# ---------------------------------------------------------------------------------------------


def test_arm_status_vector_and_error_bits() -> None:
    # B6 = 0x01: J1 angle over limit; B7 = 0x22: J2 and J6 communication error.
    status = pp.decode_arm_status(bytes.fromhex("0107010001050122"))
    assert status == pp.ArmStatus(1, 7, 1, 0, 1, 5, 0x0122)
    assert status.arm_status == pp.COLLISION
    assert status.angle_over_limit == (True, False, False, False, False, False)
    assert status.comm_error == (False, True, False, False, False, True)
    assert pp.encode_arm_status(status).data == bytes.fromhex("0107010001050122")
    code = pp.err_code_from_flags([False] * 5 + [True], [True] + [False] * 5)
    assert code == 0x2001


@given(
    fields=st.tuples(*[st.integers(0, 255)] * 6),
    err=st.integers(0, 0xFFFF),
)
def test_arm_status_round_trip(fields: tuple[int, ...], err: int) -> None:
    ctrl, arm, mode, teach, motion, traj = fields
    status = pp.ArmStatus(ctrl, arm, mode, teach, motion, traj, err)
    frame = pp.encode_arm_status(status)
    assert frame.arbitration_id == 0x2A1
    out = pp.parse_arm_frame(0x2A1, frame.data)
    assert out == status
    assert isinstance(out, pp.ArmStatus)
    assert out.angle_over_limit == tuple(bool(frame.data[6] >> i & 1) for i in range(6))
    assert out.comm_error == tuple(bool(frame.data[7] >> i & 1) for i in range(6))


def test_arm_status_names() -> None:
    assert (pp.NORMAL, pp.ESTOP, pp.NO_IK, pp.SINGULARITY, pp.TARGET_OVER_LIMIT) == (0, 1, 2, 3, 4)
    assert (pp.JOINT_COMM_ERROR, pp.BRAKE_NOT_RELEASED, pp.COLLISION) == (5, 6, 7)
    assert (pp.TEACH_OVERSPEED, pp.JOINT_STATUS_ERROR) == (8, 9)
    assert pp.status_name(1) == "ESTOP"
    assert pp.status_name(0x0E) == "CONTROLLER_OVER_TEMP"
    assert pp.status_name(0x42) == "unknown 0x42"
    with pytest.raises(CodecError):
        pp.encode_arm_status(pp.ArmStatus(0, 0, 0, 0, 0, 0, 0x10000))
    with pytest.raises(CodecError):
        pp.encode_arm_status(pp.ArmStatus(256, 0, 0, 0, 0, 0, 0))


@given(st.one_of(st.integers(), st.none(), st.floats(), st.text(max_size=3)))
def test_status_name_never_raises(code: Any) -> None:
    assert isinstance(pp.status_name(code), str)


def test_gripper_feedback_vector_and_bits() -> None:
    # 35000 um, effort 0xFF38 = -200 mN.m, status 0x40 (enabled).
    fb = pp.decode_gripper_feedback(bytes.fromhex("000088B8FF384000"))
    assert fb.stroke_m == pytest.approx(0.035) and fb.effort_nm == pytest.approx(-0.2)
    assert fb.enabled and not fb.zeroed and not fb.driver_error
    assert pp.encode_gripper_feedback(fb) == Frame(0x2A8, bytes.fromhex("000088B8FF384000"))
    sat = pp.encode_gripper_feedback(pp.GripperFeedback(0.0, 100.0, 0))
    assert pp.decode_gripper_feedback(sat.data).effort_nm == pytest.approx(32.767)


GRIPPER_BITS = [
    "low_voltage",
    "motor_over_temp",
    "over_current",
    "driver_over_temp",
    "sensor_fault",
    "driver_error",
    "enabled",
    "zeroed",
]
LOW_SPEED_BITS = [
    "low_voltage",
    "motor_over_temp",
    "over_current",
    "driver_over_temp",
    "collision_protection",
    "driver_error",
    "enabled",
    "stall",
]


@pytest.mark.parametrize("bit", range(8))
def test_status_bit_properties(bit: int) -> None:
    gripper = pp.GripperFeedback(0.0, 0.0, 1 << bit)
    assert [getattr(gripper, name) for name in GRIPPER_BITS] == [i == bit for i in range(8)]
    low = pp.LowSpeedFeedback(1, 24.0, 30, 30, 1 << bit, 0.0)
    assert [getattr(low, name) for name in LOW_SPEED_BITS] == [i == bit for i in range(8)]


@given(
    stroke=st.floats(-1.0, 1.0),
    effort=st.floats(-30.0, 30.0),
    bits=st.integers(0, 255),
)
def test_gripper_feedback_round_trip(stroke: float, effort: float, bits: int) -> None:
    frame = pp.encode_gripper_feedback(pp.GripperFeedback(stroke, effort, bits))
    out = pp.parse_arm_frame(frame.arbitration_id, frame.data)
    assert isinstance(out, pp.GripperFeedback)
    assert out.stroke_m == pytest.approx(stroke, abs=0.5e-6 + 1e-12)
    assert out.effort_nm == pytest.approx(effort, abs=0.5e-3 + 1e-12)
    assert out.status_bits == bits


def test_high_speed_vector() -> None:
    fb = pp.decode_high_speed(0x251, bytes.fromhex("03E8FF9C00000100"))
    assert (fb.joint, fb.position) == (1, 256)
    assert (fb.speed_rad_s, fb.current_a) == pytest.approx((1.0, -0.1))
    assert fb.effort_nm == pytest.approx(-0.1 * pp.EFFORT_PER_AMP_J1_J3)
    assert pp.HighSpeedFeedback(4, 0.0, 1.0, 0).effort_nm == pytest.approx(0.95844)
    frame = pp.encode_high_speed(pp.HighSpeedFeedback(6, 1e6, -1e6, 2**40))
    assert frame == Frame(0x256, bytes.fromhex("7FFF80007FFFFFFF"))
    with pytest.raises(CodecError):
        pp.encode_high_speed(pp.HighSpeedFeedback(7, 0.0, 0.0, 0))
    with pytest.raises(CodecError):
        pp.decode_high_speed(0x261, bytes(8))


@given(
    joint=st.integers(1, 6),
    speed=st.floats(-30.0, 30.0),
    current=st.floats(-30.0, 30.0),
    pos=st.integers(-(2**31), 2**31 - 1),
)
def test_high_speed_round_trip(joint: int, speed: float, current: float, pos: int) -> None:
    frame = pp.encode_high_speed(pp.HighSpeedFeedback(joint, speed, current, pos))
    assert frame.arbitration_id == 0x250 + joint
    out = pp.parse_arm_frame(frame.arbitration_id, frame.data)
    assert isinstance(out, pp.HighSpeedFeedback)
    assert out.joint == joint and out.position == pos
    assert out.speed_rad_s == pytest.approx(speed, abs=0.5e-3 + 1e-12)
    assert out.current_a == pytest.approx(current, abs=0.5e-3 + 1e-12)


def test_low_speed_vector_and_saturation() -> None:
    # 24.0 V = 240 = 0x00F0; 30 C; motor -30 C = 0xE2; bits 0xC0 (enabled + stall); 1.5 A.
    fb = pp.decode_low_speed(0x262, bytes.fromhex("00F0001EE2C005DC"))
    assert (fb.joint, fb.driver_temp_c, fb.motor_temp_c, fb.status_bits) == (2, 30, -30, 0xC0)
    assert fb.voltage_v == pytest.approx(24.0) and fb.bus_current_a == pytest.approx(1.5)
    assert fb.enabled and fb.stall and not fb.collision_protection
    assert pp.encode_low_speed(fb) == Frame(0x262, bytes.fromhex("00F0001EE2C005DC"))
    sat = pp.encode_low_speed(pp.LowSpeedFeedback(3, 1e9, 10**9, -(10**9), 0, -5.0))
    assert sat.data == bytes.fromhex("FFFF7FFF80000000")
    with pytest.raises(CodecError):
        pp.encode_low_speed(pp.LowSpeedFeedback(3, math.nan, 0, 0, 0, 0.0))


@given(
    joint=st.integers(1, 6),
    volt=st.floats(0.0, 6000.0),
    t_drv=st.integers(-32768, 32767),
    t_mot=st.integers(-128, 127),
    bits=st.integers(0, 255),
    amps=st.floats(0.0, 65.0),
)
def test_low_speed_round_trip(
    joint: int, volt: float, t_drv: int, t_mot: int, bits: int, amps: float
) -> None:
    frame = pp.encode_low_speed(pp.LowSpeedFeedback(joint, volt, t_drv, t_mot, bits, amps))
    out = pp.parse_arm_frame(frame.arbitration_id, frame.data)
    assert isinstance(out, pp.LowSpeedFeedback)
    assert (out.joint, out.driver_temp_c, out.motor_temp_c, out.status_bits) == (
        joint,
        t_drv,
        t_mot,
        bits,
    )
    assert out.voltage_v == pytest.approx(volt, abs=0.05 + 1e-9)
    assert out.bus_current_a == pytest.approx(amps, abs=0.5e-3 + 1e-12)


# ---------------------------------------------------------------------------------------------
# Dispatchers
# ---------------------------------------------------------------------------------------------

ARM_IDS = {0x2A1, 0x2A5, 0x2A6, 0x2A7, 0x2A8, 0x4AF, *range(0x251, 0x257), *range(0x261, 0x267)}
HOST_IDS = {0x150, 0x151, 0x155, 0x156, 0x157, 0x159, 0x471, 0x4AF}
ids = st.one_of(st.sampled_from(sorted(ARM_IDS | HOST_IDS | {0x2A2, 0x158})), st.integers(0, 0x7FF))
ARM_TYPES = (
    pp.ArmStatus,
    pp.JointFeedback,
    pp.GripperFeedback,
    pp.HighSpeedFeedback,
    pp.LowSpeedFeedback,
    pp.FirmwareChunk,
    Garbage,
)
HOST_TYPES = (
    pp.EmergencyStop,
    pp.MotionCtrl,
    pp.JointTargets,
    pp.GripperCtrl,
    pp.MotorEnable,
    pp.FirmwareQuery,
    Garbage,
)


@settings(max_examples=500)
@given(arbitration_id=ids, data=st.binary(max_size=8))
def test_parse_arm_frame_never_raises(arbitration_id: int, data: bytes) -> None:
    out = pp.parse_arm_frame(arbitration_id, data)
    assert (out is None) == (arbitration_id not in ARM_IDS)
    if out is not None:
        assert isinstance(out, ARM_TYPES)
    if arbitration_id in ARM_IDS - {0x4AF}:
        assert isinstance(out, Garbage) == (len(data) != 8)
    if isinstance(out, Garbage):
        assert (out.arbitration_id, out.data) == (arbitration_id, data) and out.reason


@settings(max_examples=500)
@given(arbitration_id=ids, data=st.binary(max_size=8))
def test_parse_host_frame_never_raises(arbitration_id: int, data: bytes) -> None:
    out = pp.parse_host_frame(arbitration_id, data)
    assert (out is None) == (arbitration_id not in HOST_IDS)
    if out is not None:
        assert isinstance(out, HOST_TYPES)
    if arbitration_id in HOST_IDS and len(data) != 8 and arbitration_id != 0x4AF:
        assert isinstance(out, Garbage)
    if isinstance(out, Garbage):
        assert (out.arbitration_id, out.data) == (arbitration_id, data) and out.reason


def test_dispatchers_accept_bytearray_and_tag_joint_pairs() -> None:
    frames = pp.encode_joint_targets([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    out = pp.parse_host_frame(0x157, bytearray(frames[2].data))
    assert isinstance(out, pp.JointTargets) and out.first_joint == 5
    assert out.q_rad == pytest.approx((0.5, 0.6), abs=MDEG_RAD)
    assert pp.parse_host_frame(0x2A5, bytes(8)) is None  # feedback id is not a host frame
    assert pp.parse_arm_frame(0x155, bytes(8)) is None
    garbage = pp.parse_host_frame(0x471, bytes.fromhex("0709000000000000"))
    assert isinstance(garbage, Garbage) and "enable flag" in garbage.reason


# ---------------------------------------------------------------------------------------------
# Cross-checks with the vendor SDK (piper_sdk protocol v2 parser)
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sdk() -> Any:
    pytest.importorskip("piper_sdk")
    from piper_sdk.piper_msgs import msg_v2
    from piper_sdk.protocol.protocol_v2.piper_protocol_v2 import C_PiperParserV2

    class Sdk:
        parser = C_PiperParserV2()
        msgs = msg_v2

        def decode(self, frame: Frame) -> Any:
            msg = self.msgs.PiperMessage()
            rx = can.Message(
                arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False
            )
            assert self.parser.DecodeMessage(rx, msg), f"vendor does not parse {frame}"
            return msg

        def encode(self, type_name: str, attr: str, payload: Any) -> Frame:
            msg = self.msgs.PiperMessage()
            msg.type_ = getattr(self.msgs.ArmMsgType, type_name)
            setattr(msg, attr, payload)
            tx = can.Message(is_extended_id=False)
            assert self.parser.EncodeMessage(msg, tx)
            return Frame(tx.arbitration_id, bytes(tx.data))

    return Sdk()


@settings(max_examples=100, deadline=None)
@given(
    fields=st.tuples(*[st.integers(0, 0x0F)] * 5),
    traj=st.integers(0, 255),
    err=st.integers(0, 0xFFFF),
)
def test_vendor_parses_our_arm_status(
    sdk: Any, fields: tuple[int, ...], traj: int, err: int
) -> None:
    ctrl, arm, mode, teach, motion = fields
    status = pp.ArmStatus(ctrl, arm, mode, teach, motion, traj, err)
    s = sdk.decode(pp.encode_arm_status(status)).arm_status_msgs
    assert s.err_code == err and s.trajectory_num == traj
    if fields[1] in {int(a) for a in pp.ArmState}:
        assert int(s.arm_status) == fields[1]
    e = s.err_status
    angle = [getattr(e, f"joint_{i}_angle_limit") for i in range(1, 7)]
    comm = [getattr(e, f"communication_status_joint_{i}") for i in range(1, 7)]
    assert tuple(angle) == status.angle_over_limit
    assert tuple(comm) == status.comm_error


@given(q=six_angles)
def test_vendor_parses_our_joint_frames(sdk: Any, q: list[float]) -> None:
    raw = [pp.rad_to_mdeg(x) for x in q]
    for frames, attr in (
        (pp.encode_joint_feedback(q), "arm_joint_feedback"),
        (pp.encode_joint_targets(q), "arm_joint_ctrl"),
    ):
        got = []
        for frame in frames:
            msg = sdk.decode(frame)
            got.append(getattr(msg, attr))
        values = [getattr(got[(i - 1) // 2], f"joint_{i}") for i in range(1, 7)]
        assert values == raw


@given(stroke=st.floats(-0.1, 0.1), effort=st.floats(-5.0, 5.0), bits=st.integers(0, 255))
def test_vendor_parses_our_gripper_feedback(
    sdk: Any, stroke: float, effort: float, bits: int
) -> None:
    fb = pp.GripperFeedback(stroke, effort, bits)
    g = sdk.decode(pp.encode_gripper_feedback(fb)).gripper_feedback
    assert g.grippers_angle * 1e-6 == pytest.approx(stroke, abs=0.5e-6 + 1e-12)
    assert g.grippers_effort * 1e-3 == pytest.approx(effort, abs=0.5e-3 + 1e-12)
    foc = g.foc_status
    assert g.status_code == bits
    assert (foc.driver_enable_status, foc.homing_status) == (fb.enabled, fb.zeroed)
    assert (foc.voltage_too_low, foc.sensor_status) == (fb.low_voltage, fb.sensor_fault)


@given(
    joint=st.integers(1, 6),
    speed=st.floats(-30.0, 30.0),
    current=st.floats(-30.0, 30.0),
    pos=st.integers(-(2**31), 2**31 - 1),
)
def test_vendor_parses_our_high_speed(
    sdk: Any, joint: int, speed: float, current: float, pos: int
) -> None:
    ours = pp.HighSpeedFeedback(joint, speed, current, pos)
    frame = pp.encode_high_speed(ours)
    h = getattr(sdk.decode(frame), f"arm_high_spd_feedback_{joint}")
    back = pp.decode_high_speed(frame.arbitration_id, frame.data)
    assert h.can_id == frame.arbitration_id
    assert h.motor_speed * 1e-3 == pytest.approx(back.speed_rad_s)
    assert h.current * 1e-3 == pytest.approx(back.current_a)  # vendor reads it signed, like us
    assert h.pos == pos
    assert h.cal_effort() * 1e-3 == pytest.approx(back.effort_nm)


@given(
    joint=st.integers(1, 6),
    volt=st.floats(0.0, 60.0),
    t_drv=st.integers(-40, 120),
    t_mot=st.integers(-40, 120),
    bits=st.integers(0, 255),
    amps=st.floats(0.0, 10.0),
)
def test_vendor_parses_our_low_speed(
    sdk: Any, joint: int, volt: float, t_drv: int, t_mot: int, bits: int, amps: float
) -> None:
    ours = pp.LowSpeedFeedback(joint, volt, t_drv, t_mot, bits, amps)
    low = getattr(sdk.decode(pp.encode_low_speed(ours)), f"arm_low_spd_feedback_{joint}")
    assert low.vol * 0.1 == pytest.approx(volt, abs=0.05 + 1e-9)
    assert (low.foc_temp, low.motor_temp) == (t_drv, t_mot)
    assert low.foc_status_code == bits
    foc = low.foc_status
    assert (foc.collision_status, foc.stall_status) == (ours.collision_protection, ours.stall)
    assert (foc.driver_enable_status, foc.driver_error_status) == (ours.enabled, ours.driver_error)
    assert low.bus_current * 1e-3 == pytest.approx(amps, abs=0.5e-3 + 1e-12)


def test_vendor_collects_our_firmware_text(sdk: Any) -> None:
    buffer = bytearray()
    for frame in pp.encode_firmware_reply("S-V1.8-7"):
        buffer += sdk.decode(frame).firmware_data
    start = buffer.find(b"S-V")  # how the vendor interface extracts the version
    assert bytes(buffer[start : start + 8]).decode() == "S-V1.8-7" == pp.firmware_version(buffer)


@given(
    speed=st.integers(0, 100),
    move=st.sampled_from(list(pp.MOVE_MODES)),
    mit=st.sampled_from(pp.MIT_MODES),
    residence=st.integers(0, 255),
    install=st.integers(0, 3),
)
def test_motion_ctrl_matches_vendor(
    sdk: Any, speed: int, move: int, mit: int, residence: int, install: int
) -> None:
    ours = pp.MotionCtrl(
        move_mode=move,
        speed_pct=speed,
        mit_mode=mit,
        residence_time=residence,
        installation_pos=install,
    )
    payload = sdk.msgs.ArmMsgMotionCtrl_2(0x01, move, speed, mit, residence, install)
    theirs = sdk.encode("PiperMsgMotionCtrl_2", "arm_motion_ctrl_2", payload)
    assert theirs == pp.encode_motion_ctrl(ours)
    assert pp.parse_host_frame(theirs.arbitration_id, theirs.data) == ours
    m = sdk.decode(pp.encode_motion_ctrl(ours)).arm_motion_ctrl_2
    assert (m.ctrl_mode, m.move_mode, m.move_spd_rate_ctrl, m.mit_mode) == (1, move, speed, mit)
    assert m.residence_time == residence


@given(raw=st.lists(st.integers(-(2**31), 2**31 - 1), min_size=6, max_size=6))
def test_vendor_joint_ctrl_frames_decode_with_ours(sdk: Any, raw: list[int]) -> None:
    payload = sdk.msgs.ArmMsgJointCtrl(*raw)
    theirs = [
        sdk.encode(f"PiperMsgJointCtrl_{pair}", "arm_joint_ctrl", payload)
        for pair in ("12", "34", "56")
    ]
    ours = pp.encode_joint_targets([pp.mdeg_to_rad(r) for r in raw])
    assert tuple(theirs) == ours
    decoded = [pp.parse_host_frame(f.arbitration_id, f.data) for f in theirs]
    q = [x for d in decoded if isinstance(d, pp.JointTargets) for x in d.q_rad]
    assert [pp.rad_to_mdeg(x) for x in q] == raw


@given(
    stroke=st.integers(-(2**31), 2**31 - 1),
    effort=st.integers(0, 5000),
    status=st.sampled_from(pp.GRIPPER_STATUS_CODES),
    zero=st.sampled_from([0x00, 0xAE]),
)
def test_gripper_ctrl_matches_vendor(
    sdk: Any, stroke: int, effort: int, status: int, zero: int
) -> None:
    payload = sdk.msgs.ArmMsgGripperCtrl(stroke, effort, status, zero)
    theirs = sdk.encode("PiperMsgGripperCtrl", "arm_gripper_ctrl", payload)
    ours = pp.GripperCtrl(stroke * 1e-6, effort * 1e-3, status, zero == 0xAE)
    assert theirs == pp.encode_gripper_ctrl(ours)
    out = pp.parse_host_frame(theirs.arbitration_id, theirs.data)
    assert isinstance(out, pp.GripperCtrl)
    assert round(out.stroke_m * 1e6) == stroke and round(out.effort_nm * 1e3) == effort
    g = sdk.decode(pp.encode_gripper_ctrl(ours)).arm_gripper_ctrl
    assert (g.grippers_angle, g.grippers_effort, g.status_code, g.set_zero) == (
        stroke,
        effort,
        status,
        zero,
    )


@pytest.mark.parametrize("action,code", [("stop", 0x01), ("resume", 0x02)])
def test_emergency_stop_matches_vendor(sdk: Any, action: str, code: int) -> None:
    payload = sdk.msgs.ArmMsgMotionCtrl_1(code, 0x00, 0x00)
    theirs = sdk.encode("PiperMsgMotionCtrl_1", "arm_motion_ctrl_1", payload)
    assert theirs == pp.encode_emergency_stop(action)  # type: ignore[arg-type]
    out = pp.parse_host_frame(theirs.arbitration_id, theirs.data)
    assert isinstance(out, pp.EmergencyStop) and out.action == action


@pytest.mark.parametrize("motor", [1, 2, 3, 4, 5, 6, 7, 0xFF])
@pytest.mark.parametrize("enable", [True, False])
def test_motor_enable_matches_vendor(sdk: Any, motor: int, enable: bool) -> None:
    payload = sdk.msgs.ArmMsgMotorEnableDisableConfig(motor, 0x02 if enable else 0x01)
    theirs = sdk.encode("PiperMsgMotorEnableDisableConfig", "arm_motor_enable", payload)
    assert theirs == pp.encode_motor_enable(pp.MotorEnable(motor, enable))
    assert pp.parse_host_frame(theirs.arbitration_id, theirs.data) == pp.MotorEnable(motor, enable)
