"""AgileX PiPER protocol v2 (classic CAN, 1 Mbit/s, standard ids, big-endian): pure codecs.

Layouts are those of firmware up to S-V1.8-7 (from S-V1.8-8 the MIT move-mode code, 0x151 and
0x2A1 change: read the firmware version first, see :func:`supports_classic_layouts`). Sources:
docs/can-protocols.md ('PiPER frames, host to arm', 'PiPER feedback layouts'), checked against
the vendor SDK ``piper_sdk`` 0.6.2 (its ``C_PiperParserV2`` parser; cross-checks in
tests/drivers/test_piper_codec.py). Every frame is 8 bytes; multi-byte fields are big-endian.

Host -> arm:

| id | payload |
|---|---|
| 0x150 | B0 e-stop (0 none, 1 stop, 2 resume), B1 trajectory ctrl, B2 drag-teach ctrl, 0... |
| 0x151 | B0 ctrl mode, B1 move mode, B2 speed % 0..100, B3 0x00 pos-vel / 0xAD MIT, B4 offline
  trajectory residence s, B5 installation position, 0 0 |
| 0x155/6/7 | J1,J2 / J3,J4 / J5,J6: int32 0.001 degree each |
| 0x159 | stroke int32 0.001 mm, effort uint16 0.001 N.m (0..5000), B6 status code, B7 0xAE =
  set zero |
| 0x471 | B0 motor (1..6 joints, 7, 0xFF all), B1 0x02 enable / 0x01 disable, 0... |
| 0x4AF | firmware query: 01 00 00 00 00 00 00 00 |

Arm -> host:

| id | payload |
|---|---|
| 0x2A1 | B0 ctrl mode, B1 arm status, B2 move mode fed back, B3 teach status, B4 motion status,
  B5 trajectory index, B6-7 error code (uint16 BE: B6 bits 0-5 J1..J6 angle over limit, B7
  bits 0-5 J1..J6 communication error) |
| 0x2A5/6/7 | joint angles as 0x155..0x157 |
| 0x2A8 | stroke int32 0.001 mm, effort int16 0.001 N.m, B6 status bits, B7 reserved |
| 0x251..0x256 | joint n: speed int16 0.001 rad/s, current int16 0.001 A, position int32 |
| 0x261..0x266 | joint n: voltage uint16 0.1 V, driver temp int16 C, motor temp int8 C, B5
  status bits, bus current uint16 0.001 A |
| 0x4AF | firmware text chunks (ASCII, containing ``S-Vx.y-z``) |

Units at this API are SI (rad, m, N.m, rad/s, A, V, C). Encoders round to the nearest wire
quantum (ties to even) and saturate to the wire type's range (or the documented value range)
instead of overflowing; NaN raises :class:`CodecError`. Decoders raise :class:`CodecError` on a
wrong length; the dispatchers :func:`parse_arm_frame` and :func:`parse_host_frame` never raise.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, TypeAlias

from vote_ctrl.drivers.can.frames import ByteData, CodecError, Frame, Garbage, require_len

FRAME_LEN = 8
"""Every PiPER frame is 8 bytes (firmware text chunks excepted)."""

# Host -> arm ids.
EMERGENCY_STOP = 0x150
MOTION_CTRL = 0x151
JOINT_CTRL_12 = 0x155
JOINT_CTRL_34 = 0x156
JOINT_CTRL_56 = 0x157
GRIPPER_CTRL = 0x159
MOTOR_ENABLE = 0x471
FIRMWARE_QUERY = 0x4AF
"""The firmware query and the arm's firmware text share this id."""

# Arm -> host ids.
ARM_STATUS = 0x2A1
JOINT_FB_12 = 0x2A5
JOINT_FB_34 = 0x2A6
JOINT_FB_56 = 0x2A7
GRIPPER_FB = 0x2A8
HIGH_SPEED_FB: tuple[int, ...] = tuple(range(0x251, 0x257))
"""Per-joint high-speed feedback, joint n on 0x250 + n."""
LOW_SPEED_FB: tuple[int, ...] = tuple(range(0x261, 0x267))
"""Per-joint low-speed feedback, joint n on 0x260 + n."""

FIRMWARE_LIMITS_DEG: tuple[tuple[float, float], ...] = (
    (-150.0, 150.0),
    (0.0, 180.0),
    (-170.0, 0.0),
    (-100.0, 100.0),
    (-70.0, 70.0),
    (-120.0, 120.0),
)
"""The arm firmware's joint limits J1..J6 (degrees, motor frame; docs/can-protocols.md, 'PiPER
joint limits'): a target outside is refused as "target over limit"."""
JOINT_CTRL_IDS = (JOINT_CTRL_12, JOINT_CTRL_34, JOINT_CTRL_56)
JOINT_FB_IDS = (JOINT_FB_12, JOINT_FB_34, JOINT_FB_56)
N_JOINTS = 6

_INT8 = (-(1 << 7), (1 << 7) - 1)
_INT16 = (-(1 << 15), (1 << 15) - 1)
_UINT16 = (0, (1 << 16) - 1)
_INT32 = (-(1 << 31), (1 << 31) - 1)


# --------------------------------------------------------------------------------------------
# Scalar helpers
# --------------------------------------------------------------------------------------------


def _sat(x: float, scale: float, bounds: tuple[int, int], what: str) -> int:
    """``round(x * scale)`` saturated to ``bounds``; NaN raises CodecError."""
    if math.isnan(x):
        raise CodecError(f"{what} is NaN")
    lo, hi = bounds
    scaled = float(x) * scale
    if scaled <= lo:
        return lo
    if scaled >= hi:
        return hi
    return round(scaled)


def _byte(value: int, what: str, allowed: Sequence[int] | range = range(256)) -> int:
    if value not in allowed:
        raise CodecError(f"{what} {value!r} not allowed")
    return value


def rad_to_mdeg(q_rad: float) -> int:
    """Joint angle rad -> wire int32 in 0.001 degree (nearest, saturated)."""
    return _sat(math.degrees(q_rad), 1000.0, _INT32, "joint angle")


def mdeg_to_rad(raw: int) -> float:
    """Wire 0.001 degree -> rad."""
    return math.radians(raw / 1000.0)


def _check_joint(joint: int) -> int:
    if not 1 <= joint <= N_JOINTS:
        raise CodecError(f"joint {joint} not in 1..{N_JOINTS}")
    return joint


# --------------------------------------------------------------------------------------------
# Host -> arm
# --------------------------------------------------------------------------------------------

EStopAction: TypeAlias = Literal["none", "stop", "resume"]
_ESTOP_CODES: dict[str, int] = {"none": 0x00, "stop": 0x01, "resume": 0x02}
_ESTOP_ACTIONS: dict[int, EStopAction] = {0x00: "none", 0x01: "stop", 0x02: "resume"}


@dataclass(frozen=True)
class EmergencyStop:
    """0x150: B0 quick stop (0x01, a damped stop) / resume (0x02, clears errors and drops
    power) / none (0x00, another use of 0x150); B1 trajectory control, B2 drag-teach control
    (raw)."""

    action: EStopAction
    track_ctrl: int = 0
    teach_ctrl: int = 0


def encode_emergency_stop(action: Literal["stop", "resume"]) -> Frame:
    """0x150 ``[01|02, 00 ...]``: "stop" is the quick (damped) stop, "resume" the reset."""
    if action not in ("stop", "resume"):
        raise CodecError(f"unknown e-stop action {action!r}")
    return Frame(EMERGENCY_STOP, bytes((_ESTOP_CODES[action], 0, 0, 0, 0, 0, 0, 0)))


def decode_emergency_stop(data: ByteData) -> EmergencyStop:
    """Decode a 0x150 payload. Raises CodecError on a wrong length or B0 not in 0..2."""
    require_len(data, FRAME_LEN, "0x150 emergency stop")
    action = _ESTOP_ACTIONS.get(data[0])
    if action is None:
        raise CodecError(f"0x150: unknown e-stop code 0x{data[0]:02X}")
    return EmergencyStop(action, data[1], data[2])


CTRL_MODE_STANDBY = 0x00
CTRL_MODE_CAN = 0x01
CTRL_MODE_TEACH = 0x02
CTRL_MODE_ETHERNET = 0x03
CTRL_MODE_WIFI = 0x04
CTRL_MODE_REMOTE = 0x05
CTRL_MODE_LINKAGE_TEACH = 0x06
CTRL_MODE_OFFLINE_TRAJECTORY = 0x07
COMMANDABLE_CTRL_MODES = (0x00, 0x01, 0x03, 0x04, 0x07)
"""Control modes a host may request in 0x151 (the vendor SDK's set); 2, 5, 6 are fed back."""

MOVE_P, MOVE_J, MOVE_L, MOVE_C = 0x00, 0x01, 0x02, 0x03
MOVE_M = 0x04
"""MIT move mode up to firmware S-V1.8-7 (0x06 from S-V1.8-8, not supported here)."""
MOVE_CPV = 0x05
MOVE_MODES = range(0x00, 0x06)

MIT_MODE_POS_VEL = 0x00
MIT_MODE_MIT = 0xAD
MIT_MODE_INVALID = 0xFF
MIT_MODES = (MIT_MODE_POS_VEL, MIT_MODE_MIT, MIT_MODE_INVALID)


@dataclass(frozen=True, kw_only=True)
class MotionCtrl:
    """0x151 motion control (keyword-only: ``speed_pct`` has no default).

    Attributes:
        ctrl_mode: B0, 0x01 = CAN command mode (see COMMANDABLE_CTRL_MODES).
        move_mode: B1, 0x01 = joint (MOVE_J), 0x04 = MIT (MOVE_M), 0..5.
        speed_pct: B2, speed percentage 0..100.
        mit_mode: B3, 0x00 pos-vel, 0xAD MIT, 0xFF invalid.
        residence_time: B4, offline-trajectory point hold time, s (0..255).
        installation_pos: B5, 0 unchanged, 1 upright, 2 side-left, 3 side-right.
    """

    ctrl_mode: int = CTRL_MODE_CAN
    move_mode: int = MOVE_J
    speed_pct: int
    mit_mode: int = MIT_MODE_POS_VEL
    residence_time: int = 0
    installation_pos: int = 0


def encode_motion_ctrl(m: MotionCtrl) -> Frame:
    """0x151 frame; raises CodecError for a field outside its documented values."""
    data = bytes(
        (
            _byte(m.ctrl_mode, "ctrl mode", COMMANDABLE_CTRL_MODES),
            _byte(m.move_mode, "move mode", MOVE_MODES),
            _byte(m.speed_pct, "speed percent", range(101)),
            _byte(m.mit_mode, "MIT mode byte", MIT_MODES),
            _byte(m.residence_time, "residence time"),
            _byte(m.installation_pos, "installation position", range(4)),
            0,
            0,
        )
    )
    return Frame(MOTION_CTRL, data)


def decode_motion_ctrl(data: ByteData) -> MotionCtrl:
    """Decode a 0x151 payload (raw byte values, not validated). CodecError on wrong length."""
    require_len(data, FRAME_LEN, "0x151 motion control")
    return MotionCtrl(
        ctrl_mode=data[0],
        move_mode=data[1],
        speed_pct=data[2],
        mit_mode=data[3],
        residence_time=data[4],
        installation_pos=data[5],
    )


def _encode_pair(arbitration_id: int, q1_rad: float, q2_rad: float) -> Frame:
    return Frame(arbitration_id, struct.pack(">ii", rad_to_mdeg(q1_rad), rad_to_mdeg(q2_rad)))


def _encode_six(ids: Sequence[int], q_rad: Sequence[float]) -> tuple[Frame, Frame, Frame]:
    if len(q_rad) != N_JOINTS:
        raise CodecError(f"expected {N_JOINTS} joint angles, got {len(q_rad)}")
    q = [float(x) for x in q_rad]
    return (
        _encode_pair(ids[0], q[0], q[1]),
        _encode_pair(ids[1], q[2], q[3]),
        _encode_pair(ids[2], q[4], q[5]),
    )


def encode_joint_targets(q_rad: Sequence[float]) -> tuple[Frame, Frame, Frame]:
    """0x155, 0x156, 0x157: six joint targets in rad -> int32 0.001 degree (nearest,
    saturated to int32). Raises CodecError for a length other than 6 or a NaN."""
    return _encode_six(JOINT_CTRL_IDS, q_rad)


def encode_joint_feedback(q_rad: Sequence[float]) -> tuple[Frame, Frame, Frame]:
    """0x2A5, 0x2A6, 0x2A7: six measured joint angles (same layout as the targets)."""
    return _encode_six(JOINT_FB_IDS, q_rad)


def decode_joint_pair(data: ByteData) -> tuple[float, float]:
    """Two joint angles (rad) from a 0x155..0x157 or 0x2A5..0x2A7 payload."""
    require_len(data, FRAME_LEN, "joint pair")
    a, b = struct.unpack(">ii", data)
    return mdeg_to_rad(a), mdeg_to_rad(b)


@dataclass(frozen=True)
class JointTargets:
    """A decoded 0x155..0x157 frame: joints ``first_joint`` and ``first_joint + 1`` (rad)."""

    first_joint: int
    q_rad: tuple[float, float]


@dataclass(frozen=True)
class JointFeedback:
    """A decoded 0x2A5..0x2A7 frame: joints ``first_joint`` and ``first_joint + 1`` (rad)."""

    first_joint: int
    q_rad: tuple[float, float]


GRIPPER_DISABLE = 0x00
GRIPPER_ENABLE = 0x01
GRIPPER_DISABLE_CLEAR_ERROR = 0x02
GRIPPER_ENABLE_CLEAR_ERROR = 0x03
GRIPPER_STATUS_CODES = (0x00, 0x01, 0x02, 0x03)
GRIPPER_SET_ZERO = 0xAE
"""B7 of 0x159: make the current gripper position the zero (0x00 = no action)."""
GRIPPER_EFFORT_MAX_NM = 5.0
"""Largest gripper effort command, N.m (wire 5000)."""


@dataclass(frozen=True)
class GripperCtrl:
    """0x159 gripper command.

    Attributes:
        stroke_m: target stroke (opening), m; wire int32 0.001 mm.
        effort_nm: gripping effort, N.m; wire uint16 0.001 N.m, saturated to 0..5 N.m.
        status_code: B6, GRIPPER_DISABLE / _ENABLE / _DISABLE_CLEAR_ERROR / _ENABLE_CLEAR_ERROR.
        set_zero: B7 = 0xAE (set the current position as zero) when True, else 0x00.
    """

    stroke_m: float
    effort_nm: float
    status_code: int
    set_zero: bool = False


def encode_gripper_ctrl(g: GripperCtrl) -> Frame:
    """0x159 frame (stroke and effort saturate; an unknown status code raises CodecError)."""
    stroke = _sat(g.stroke_m, 1e6, _INT32, "gripper stroke")
    effort = _sat(g.effort_nm, 1000.0, (0, 5000), "gripper effort")
    status = _byte(g.status_code, "gripper status code", GRIPPER_STATUS_CODES)
    zero = GRIPPER_SET_ZERO if g.set_zero else 0x00
    return Frame(GRIPPER_CTRL, struct.pack(">iHBB", stroke, effort, status, zero))


def decode_gripper_ctrl(data: ByteData) -> GripperCtrl:
    """Decode a 0x159 payload (status code raw; set_zero True only for B7 = 0xAE)."""
    require_len(data, FRAME_LEN, "0x159 gripper control")
    stroke, effort, status, zero = struct.unpack(">iHBB", data)
    return GripperCtrl(stroke * 1e-6, effort * 1e-3, status, zero == GRIPPER_SET_ZERO)


MOTOR_ALL = 0xFF
"""0x471 B0: all motors including the gripper (vendor SDK message docs)."""
MOTOR_NUMBERS = (1, 2, 3, 4, 5, 6, 7, MOTOR_ALL)
_ENABLE_FLAG, _DISABLE_FLAG = 0x02, 0x01


@dataclass(frozen=True)
class MotorEnable:
    """0x471 motor enable / disable.

    Attributes:
        motor: B0, 1..6 a joint, 7, or 0xFF. The sources disagree on 7: the vendor SDK's
            message docs say 7 = gripper and 0xFF = all, while its EnableArm/DisableArm default
            to 7 documented as "all motors" (the enable sequence in docs/can-protocols.md,
            'PiPER behaviour and rates', sends 7).
        enable: B1 0x02 when True, 0x01 (disable: motor power is cut at once) when False.
    """

    motor: int
    enable: bool


def encode_motor_enable(m: MotorEnable) -> Frame:
    """0x471 ``[motor, 02|01, 00 ...]``; CodecError for a motor number not in MOTOR_NUMBERS."""
    motor = _byte(m.motor, "motor number", MOTOR_NUMBERS)
    flag = _ENABLE_FLAG if m.enable else _DISABLE_FLAG
    return Frame(MOTOR_ENABLE, bytes((motor, flag, 0, 0, 0, 0, 0, 0)))


def decode_motor_enable(data: ByteData) -> MotorEnable:
    """Decode a 0x471 payload; CodecError on a wrong length or B1 not 0x01/0x02."""
    require_len(data, FRAME_LEN, "0x471 motor enable")
    if data[1] not in (_ENABLE_FLAG, _DISABLE_FLAG):
        raise CodecError(f"0x471: unknown enable flag 0x{data[1]:02X}")
    return MotorEnable(data[0], data[1] == _ENABLE_FLAG)


# --------------------------------------------------------------------------------------------
# Firmware version (0x4AF)
# --------------------------------------------------------------------------------------------

FIRMWARE_QUERY_CODE = 0x01
LAST_CLASSIC_FIRMWARE = (1, 8, 7)
"""Newest firmware (S-V1.8-7) whose layouts this module implements."""

_VERSION_RE = re.compile(rb"S-V[0-9A-Za-z.\-_]*")
_VERSION_NUM_RE = re.compile(r"S-V(\d+)\.(\d+)-(\d+)")


@dataclass(frozen=True)
class FirmwareQuery:
    """A decoded host query on 0x4AF (``code`` = B0, 0x01 asks for the version text)."""

    code: int


@dataclass(frozen=True)
class FirmwareChunk:
    """One arm -> host 0x4AF payload: part of the firmware text (see :func:`firmware_version`)."""

    data: bytes


def encode_firmware_query() -> Frame:
    """0x4AF ``[01 00 00 00 00 00 00 00]`` (what the vendor SDK sends)."""
    return Frame(FIRMWARE_QUERY, bytes((FIRMWARE_QUERY_CODE, 0, 0, 0, 0, 0, 0, 0)))


def decode_firmware_query(data: ByteData) -> FirmwareQuery:
    """Decode a host 0x4AF payload (1..8 bytes)."""
    if not 1 <= len(data) <= FRAME_LEN:
        raise CodecError(f"0x4AF query: {len(data)} bytes")
    return FirmwareQuery(data[0])


def encode_firmware_reply(text: str) -> tuple[Frame, ...]:
    """The arm's firmware answer as 0x4AF frames: ``text`` (ASCII) cut into 8-byte chunks.

    The vendor SDK concatenates every 0x4AF payload it receives after its query and searches
    the result for ``S-V``; how the real arm splits its text is not documented, so an emulator
    may send e.g. ``"S-V1.8-7"`` as one frame.
    """
    try:
        raw = text.encode("ascii")
    except UnicodeEncodeError:
        raise CodecError(f"firmware text {text!r} is not ASCII") from None
    if not raw:
        raise CodecError("empty firmware text")
    return tuple(Frame(FIRMWARE_QUERY, raw[i : i + 8]) for i in range(0, len(raw), 8))


def firmware_version(buffer: ByteData) -> str | None:
    """The ``S-V...`` version string in the concatenated 0x4AF payloads, or None.

    Takes the run of version characters (letters, digits, ``.-_``) after ``S-V``. (The vendor
    SDK takes a fixed 8 characters, which truncates e.g. ``S-V1.6-10``.)
    """
    match = _VERSION_RE.search(bytes(buffer))
    return match.group().decode("ascii") if match else None


def parse_firmware_version(text: str) -> tuple[int, int, int] | None:
    """``"S-V1.8-7"`` -> ``(1, 8, 7)``; None if the text has no ``S-Vx.y-z``."""
    match = _VERSION_NUM_RE.search(text)
    if match is None:
        return None
    return int(match.group(1)), int(match.group(2)), int(match.group(3))


def supports_classic_layouts(version: tuple[int, int, int]) -> bool:
    """Whether firmware ``version`` uses the layouts of this module (up to S-V1.8-7)."""
    return version <= LAST_CLASSIC_FIRMWARE


# --------------------------------------------------------------------------------------------
# Arm -> host: status
# --------------------------------------------------------------------------------------------


class ArmState(IntEnum):
    """0x2A1 B1, the arm status."""

    NORMAL = 0x00
    ESTOP = 0x01
    NO_IK = 0x02
    SINGULARITY = 0x03
    TARGET_OVER_LIMIT = 0x04
    JOINT_COMM_ERROR = 0x05
    BRAKE_NOT_RELEASED = 0x06
    COLLISION = 0x07
    TEACH_OVERSPEED = 0x08
    JOINT_STATUS_ERROR = 0x09
    OTHER_ERROR = 0x0A
    TEACH_RECORD = 0x0B
    TEACH_EXECUTION = 0x0C
    TEACH_PAUSE = 0x0D
    CONTROLLER_OVER_TEMP = 0x0E
    RESISTOR_OVER_TEMP = 0x0F


NORMAL = ArmState.NORMAL
ESTOP = ArmState.ESTOP
NO_IK = ArmState.NO_IK
SINGULARITY = ArmState.SINGULARITY
TARGET_OVER_LIMIT = ArmState.TARGET_OVER_LIMIT
JOINT_COMM_ERROR = ArmState.JOINT_COMM_ERROR
BRAKE_NOT_RELEASED = ArmState.BRAKE_NOT_RELEASED
COLLISION = ArmState.COLLISION
TEACH_OVERSPEED = ArmState.TEACH_OVERSPEED
JOINT_STATUS_ERROR = ArmState.JOINT_STATUS_ERROR


def status_name(code: int) -> str:
    """A readable name for an arm status (0x2A1 B1); never raises."""
    try:
        return ArmState(code).name
    except (ValueError, TypeError):
        try:
            return f"unknown 0x{int(code):X}"
        except (ValueError, TypeError, OverflowError):
            return f"unknown {code!r}"


def _bits(value: int, first: int, count: int = N_JOINTS) -> tuple[bool, ...]:
    return tuple(bool(value >> (first + i) & 1) for i in range(count))


@dataclass(frozen=True)
class ArmStatus:
    """0x2A1 arm status (raw byte values).

    ``err_code`` is B6..B7 read as a big-endian uint16 (as the vendor parser does), so B6 is
    the high byte: bits 8..13 = J1..J6 angle over limit (B6 bits 0-5), bits 0..5 = J1..J6
    communication error (B7 bits 0-5), matching docs/can-protocols.md, 'PiPER feedback layouts'.
    """

    ctrl_mode: int
    arm_status: int
    mode_feed: int
    teach_status: int
    motion_status: int
    trajectory_num: int
    err_code: int

    @property
    def angle_over_limit(self) -> tuple[bool, ...]:
        """J1..J6 angle over limit (B6 bits 0-5)."""
        return _bits(self.err_code, 8)

    @property
    def comm_error(self) -> tuple[bool, ...]:
        """J1..J6 communication error (B7 bits 0-5)."""
        return _bits(self.err_code, 0)


def err_code_from_flags(angle_over_limit: Sequence[bool], comm_error: Sequence[bool]) -> int:
    """The 0x2A1 error code for per-joint flags (six each, J1 first)."""
    if len(angle_over_limit) != N_JOINTS or len(comm_error) != N_JOINTS:
        raise CodecError("expected six flags for each error kind")
    high = sum(1 << i for i, flag in enumerate(angle_over_limit) if flag)
    low = sum(1 << i for i, flag in enumerate(comm_error) if flag)
    return high << 8 | low


def encode_arm_status(s: ArmStatus) -> Frame:
    """0x2A1 frame; CodecError if a byte field is outside 0..255 or err_code outside 16 bits."""
    fields = (s.ctrl_mode, s.arm_status, s.mode_feed, s.teach_status, s.motion_status)
    for value in (*fields, s.trajectory_num):
        _byte(value, "status byte")
    if not 0 <= s.err_code <= 0xFFFF:
        raise CodecError(f"err_code {s.err_code} does not fit 16 bits")
    return Frame(ARM_STATUS, struct.pack(">6BH", *fields, s.trajectory_num, s.err_code))


def decode_arm_status(data: ByteData) -> ArmStatus:
    """Decode a 0x2A1 payload."""
    require_len(data, FRAME_LEN, "0x2A1 arm status")
    return ArmStatus(*struct.unpack(">6BH", data))


# --------------------------------------------------------------------------------------------
# Arm -> host: gripper and per-joint driver feedback
# --------------------------------------------------------------------------------------------


class _DriverBits:
    """Status-byte bits shared by the gripper (0x2A8 B6) and joint drivers (0x261.. B5)."""

    status_bits: int

    def _bit(self, n: int) -> bool:
        return bool(self.status_bits >> n & 1)

    @property
    def low_voltage(self) -> bool:
        """Bit 0: supply voltage too low."""
        return self._bit(0)

    @property
    def motor_over_temp(self) -> bool:
        """Bit 1: motor over-temperature."""
        return self._bit(1)

    @property
    def over_current(self) -> bool:
        """Bit 2: driver over-current."""
        return self._bit(2)

    @property
    def driver_over_temp(self) -> bool:
        """Bit 3: driver over-temperature."""
        return self._bit(3)

    @property
    def driver_error(self) -> bool:
        """Bit 5: driver error."""
        return self._bit(5)

    @property
    def enabled(self) -> bool:
        """Bit 6: driver enabled."""
        return self._bit(6)


@dataclass(frozen=True)
class GripperFeedback(_DriverBits):
    """0x2A8 gripper feedback.

    Attributes:
        stroke_m: stroke (opening), m; wire int32 0.001 mm.
        effort_nm: effort, N.m; wire int16 0.001 N.m.
        status_bits: B6 (bit 4 sensor fault, bit 7 zeroed; the rest as :class:`_DriverBits`).
    """

    stroke_m: float
    effort_nm: float
    status_bits: int

    @property
    def sensor_fault(self) -> bool:
        """Bit 4: sensor fault."""
        return self._bit(4)

    @property
    def zeroed(self) -> bool:
        """Bit 7: zeroed (now or before)."""
        return self._bit(7)


def encode_gripper_feedback(g: GripperFeedback) -> Frame:
    """0x2A8 frame (stroke and effort saturate to int32 / int16)."""
    stroke = _sat(g.stroke_m, 1e6, _INT32, "gripper stroke")
    effort = _sat(g.effort_nm, 1000.0, _INT16, "gripper effort")
    bits = _byte(g.status_bits, "gripper status bits")
    return Frame(GRIPPER_FB, struct.pack(">ihBB", stroke, effort, bits, 0))


def decode_gripper_feedback(data: ByteData) -> GripperFeedback:
    """Decode a 0x2A8 payload."""
    require_len(data, FRAME_LEN, "0x2A8 gripper feedback")
    stroke, effort, bits, _reserved = struct.unpack(">ihBB", data)
    return GripperFeedback(stroke * 1e-6, effort * 1e-3, bits)


EFFORT_PER_AMP_J1_J3 = 1.18125
"""Vendor SDK's current -> torque factor for J1..J3, N.m/A (used by :attr:`effort_nm`)."""
EFFORT_PER_AMP_J4_J6 = 0.95844
"""Vendor SDK's current -> torque factor for J4..J6, N.m/A."""


@dataclass(frozen=True)
class HighSpeedFeedback:
    """0x251..0x256 per-joint fast feedback.

    Attributes:
        joint: 1..6 (id 0x250 + joint).
        speed_rad_s: motor speed, rad/s; wire int16 0.001 rad/s.
        current_a: motor current, A; wire int16 0.001 A. (The vendor SDK's docstring says
            uint16 but its parser reads a signed int16: we follow the parser.)
        position: B4..B7 raw int32. Unit undocumented: the vendor SDK calls it "rad" for an
            integer field; kept raw (use 0x2A5..0x2A7 for joint angles).
    """

    joint: int
    speed_rad_s: float
    current_a: float
    position: int

    @property
    def effort_nm(self) -> float:
        """Estimated joint torque, N.m: current times the vendor SDK's fixed factor."""
        factor = EFFORT_PER_AMP_J1_J3 if self.joint <= 3 else EFFORT_PER_AMP_J4_J6
        return self.current_a * factor


def encode_high_speed(h: HighSpeedFeedback) -> Frame:
    """0x250 + joint frame (speed and current saturate to int16, position to int32)."""
    joint = _check_joint(h.joint)
    speed = _sat(h.speed_rad_s, 1000.0, _INT16, "speed")
    current = _sat(h.current_a, 1000.0, _INT16, "current")
    position = _sat(h.position, 1.0, _INT32, "position")
    return Frame(HIGH_SPEED_FB[joint - 1], struct.pack(">hhi", speed, current, position))


def decode_high_speed(arbitration_id: int, data: ByteData) -> HighSpeedFeedback:
    """Decode a 0x251..0x256 frame; CodecError on another id or a wrong length."""
    if arbitration_id not in HIGH_SPEED_FB:
        raise CodecError(f"0x{arbitration_id:X} is not a high-speed feedback id")
    require_len(data, FRAME_LEN, "high-speed feedback")
    speed, current, position = struct.unpack(">hhi", data)
    return HighSpeedFeedback(arbitration_id - 0x250, speed * 1e-3, current * 1e-3, position)


@dataclass(frozen=True)
class LowSpeedFeedback(_DriverBits):
    """0x261..0x266 per-joint slow feedback.

    Attributes:
        joint: 1..6 (id 0x260 + joint).
        voltage_v: bus voltage, V; wire uint16 0.1 V.
        driver_temp_c: driver temperature, C; wire int16.
        motor_temp_c: motor temperature, C; wire int8.
        status_bits: B5 (bit 4 collision protection, bit 7 stall protection; the rest as
            :class:`_DriverBits`, bit 6 = enabled).
        bus_current_a: bus current, A; wire uint16 0.001 A (0 on joints without sensing).
    """

    joint: int
    voltage_v: float
    driver_temp_c: int
    motor_temp_c: int
    status_bits: int
    bus_current_a: float

    @property
    def collision_protection(self) -> bool:
        """Bit 4: collision protection triggered."""
        return self._bit(4)

    @property
    def stall(self) -> bool:
        """Bit 7: stall protection triggered."""
        return self._bit(7)


def encode_low_speed(s: LowSpeedFeedback) -> Frame:
    """0x260 + joint frame (every field saturates to its wire type)."""
    joint = _check_joint(s.joint)
    data = struct.pack(
        ">HhbBH",
        _sat(s.voltage_v, 10.0, _UINT16, "voltage"),
        _sat(s.driver_temp_c, 1.0, _INT16, "driver temperature"),
        _sat(s.motor_temp_c, 1.0, _INT8, "motor temperature"),
        _byte(s.status_bits, "driver status bits"),
        _sat(s.bus_current_a, 1000.0, _UINT16, "bus current"),
    )
    return Frame(LOW_SPEED_FB[joint - 1], data)


def decode_low_speed(arbitration_id: int, data: ByteData) -> LowSpeedFeedback:
    """Decode a 0x261..0x266 frame; CodecError on another id or a wrong length."""
    if arbitration_id not in LOW_SPEED_FB:
        raise CodecError(f"0x{arbitration_id:X} is not a low-speed feedback id")
    require_len(data, FRAME_LEN, "low-speed feedback")
    volt, t_drv, t_mot, bits, amps = struct.unpack(">HhbBH", data)
    return LowSpeedFeedback(arbitration_id - 0x260, volt * 0.1, t_drv, t_mot, bits, amps * 1e-3)


# --------------------------------------------------------------------------------------------
# Dispatchers
# --------------------------------------------------------------------------------------------

ArmFrame: TypeAlias = (
    ArmStatus
    | JointFeedback
    | GripperFeedback
    | HighSpeedFeedback
    | LowSpeedFeedback
    | FirmwareChunk
    | Garbage
)
"""What :func:`parse_arm_frame` returns for an arm -> host id."""

HostFrame: TypeAlias = (
    EmergencyStop | MotionCtrl | JointTargets | GripperCtrl | MotorEnable | FirmwareQuery | Garbage
)
"""What :func:`parse_host_frame` returns for a host -> arm id."""

_ArmDecoder = Callable[[int, bytes], ArmFrame]
_HostDecoder = Callable[[int, bytes], HostFrame]


def _joint_fb(arbitration_id: int, data: ByteData) -> JointFeedback:
    return JointFeedback(2 * JOINT_FB_IDS.index(arbitration_id) + 1, decode_joint_pair(data))


def _joint_target(arbitration_id: int, data: ByteData) -> JointTargets:
    return JointTargets(2 * JOINT_CTRL_IDS.index(arbitration_id) + 1, decode_joint_pair(data))


def _firmware_chunk(_id: int, data: ByteData) -> FirmwareChunk:
    return FirmwareChunk(bytes(data))


_ARM_DECODERS: dict[int, _ArmDecoder] = {
    ARM_STATUS: lambda _id, d: decode_arm_status(d),
    GRIPPER_FB: lambda _id, d: decode_gripper_feedback(d),
    FIRMWARE_QUERY: _firmware_chunk,
    **dict.fromkeys(JOINT_FB_IDS, _joint_fb),
    **dict.fromkeys(HIGH_SPEED_FB, decode_high_speed),
    **dict.fromkeys(LOW_SPEED_FB, decode_low_speed),
}

_HOST_DECODERS: dict[int, _HostDecoder] = {
    EMERGENCY_STOP: lambda _id, d: decode_emergency_stop(d),
    MOTION_CTRL: lambda _id, d: decode_motion_ctrl(d),
    GRIPPER_CTRL: lambda _id, d: decode_gripper_ctrl(d),
    MOTOR_ENABLE: lambda _id, d: decode_motor_enable(d),
    FIRMWARE_QUERY: lambda _id, d: decode_firmware_query(d),
    **dict.fromkeys(JOINT_CTRL_IDS, _joint_target),
}


def parse_arm_frame(arbitration_id: int, data: ByteData) -> ArmFrame | None:
    """Decode an arm -> host frame (driver side). Never raises.

    Returns None for an id that is not PiPER feedback, :class:`Garbage` for a malformed payload
    under a feedback id, else the decoded value.
    """
    decoder = _ARM_DECODERS.get(arbitration_id)
    if decoder is None:
        return None
    raw = bytes(data)
    try:
        return decoder(arbitration_id, raw)
    except (CodecError, struct.error) as exc:
        return Garbage(arbitration_id, raw, str(exc))


def parse_host_frame(arbitration_id: int, data: ByteData) -> HostFrame | None:
    """Decode a host -> arm frame (emulator side). Never raises.

    Returns None for an id this module does not implement, :class:`Garbage` for a malformed
    payload under a known id, else the decoded value.
    """
    decoder = _HOST_DECODERS.get(arbitration_id)
    if decoder is None:
        return None
    raw = bytes(data)
    try:
        return decoder(arbitration_id, raw)
    except (CodecError, struct.error) as exc:
        return Garbage(arbitration_id, raw, str(exc))
