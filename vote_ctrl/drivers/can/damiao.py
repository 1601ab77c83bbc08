"""Damiao DM-J motor protocol (MIT mode, classic CAN, standard ids): pure frame codecs.

Wire formats (see docs/can-protocols.md, 'Damiao MIT frames' and the Damiao sections after
it; cross-checked against the vendor library ``damiao_motor`` 1.0.6 in
tests/drivers/test_damiao_codec.py):

MIT command, host -> motor, id = motor id (ESC_ID), 8 bytes, big-endian bit fields::

    B0 p[15:8] | B1 p[7:0] | B2 v[11:4] | B3 v[3:0]<<4 | kp[11:8] | B4 kp[7:0] |
    B5 kd[11:4] | B6 kd[3:0]<<4 | t[11:8] | B7 t[7:0]

p over [-PMAX, PMAX] rad (16 bits), v over [-VMAX, VMAX] rad/s (12), kp over [0, KP_MAX]
N.m/rad (12), kd over [0, KD_MAX] N.m.s/rad (12), t_ff over [-TMAX, TMAX] N.m (12).

Feedback reply, motor -> host, id = the motor's master id (MST_ID), 8 bytes::

    B0 ERR<<4 | id[3:0] | B1 p[15:8] | B2 p[7:0] | B3 v[11:4] | B4 v[3:0]<<4 | t[11:8] |
    B5 t[7:0] | B6 MOS temperature (C, uint8) | B7 rotor temperature (C, uint8)

Special frames to the motor id: ``FF FF FF FF FF FF FF xx`` with xx = FC enable, FD disable,
FE set zero, FB clear error.

Registers, host -> motor on id 0x7FF, 8 bytes: ``[idL, idH, op, RID, value (4 bytes LE)]``
with op 0x33 read, 0x55 write, 0xAA save to flash, 0xCC refresh (request one feedback frame).
The motor answers a read or a write on its master id with the same layout
``[idL, idH, 0x33 | 0x55, RID, value LE]``. Values are uint32 for RIDs 7-10, 13-16, 35-36 and
float32 otherwise.

Other modes: position-velocity on 0x100 + id (two float32 LE: p rad, v rad/s), velocity on
0x200 + id (float32 LE v rad/s, then 4 zero bytes).

Quantization clamps to the range first, then truncates (like the vendor code), so a decoded
value is at most one LSB below the encoded one: size tolerances to 1 LSB.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, TypeAlias

from vote_ctrl.drivers.can.frames import (
    MAX_STANDARD_ID,
    ByteData,
    CodecError,
    Frame,
    Garbage,
    require_len,
)
from vote_ctrl.robot.motors import MitRange

FRAME_LEN = 8
"""Every Damiao frame this module writes is 8 bytes."""

P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12
"""Field widths of the MIT packing, bits."""

POS_VEL_BASE = 0x100
"""Position-velocity mode commands go to 0x100 + motor id."""

VEL_BASE = 0x200
"""Velocity mode commands go to 0x200 + motor id."""


# --------------------------------------------------------------------------------------------
# Quantization
# --------------------------------------------------------------------------------------------


def _check_span(lo: float, hi: float, bits: int) -> None:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise CodecError(f"invalid range [{lo}, {hi}]")
    if not 1 <= bits <= 32:
        raise CodecError(f"invalid bit width {bits}")


def quantize(x: float, lo: float, hi: float, bits: int) -> int:
    """Map ``x`` in [lo, hi] to an unsigned ``bits``-wide integer.

    Clamps x to [lo, hi] first (+-inf clamp to the ends), then
    ``int((x - lo) * (2**bits - 1) / (hi - lo))`` (truncation, as the vendor firmware and
    library do).

    Raises:
        CodecError: x is NaN, or the range / bit width is invalid.
    """
    _check_span(lo, hi, bits)
    if math.isnan(x):
        raise CodecError("cannot quantize NaN")
    clamped = min(max(float(x), lo), hi)
    return int((clamped - lo) * ((1 << bits) - 1) / (hi - lo))


def dequantize(u: int, lo: float, hi: float, bits: int) -> float:
    """Inverse of :func:`quantize`: ``u * (hi - lo) / (2**bits - 1) + lo``.

    Raises:
        CodecError: u is not in [0, 2**bits - 1], or the range / bit width is invalid.
    """
    _check_span(lo, hi, bits)
    if not 0 <= u <= (1 << bits) - 1:
        raise CodecError(f"{u} does not fit {bits} bits")
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def lsb(lo: float, hi: float, bits: int) -> float:
    """One quantum of a ``bits``-wide field over [lo, hi] (same unit as lo/hi)."""
    _check_span(lo, hi, bits)
    return (hi - lo) / ((1 << bits) - 1)


# --------------------------------------------------------------------------------------------
# MIT command
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MitCommand:
    """One MIT setpoint: tau = kp (p - q) + kd (v - qd) + t_ff, limited to TMAX by the motor.

    Attributes:
        p_rad: target position, rad.
        v_rad_s: target velocity, rad/s.
        kp: stiffness, N.m/rad (0..kp_max).
        kd: damping, N.m.s/rad (0..kd_max).
        t_ff_nm: feed-forward torque, N.m.
    """

    p_rad: float
    v_rad_s: float
    kp: float
    kd: float
    t_ff_nm: float


def encode_command(motor_id: int, cmd: MitCommand, rng: MitRange) -> Frame:
    """The 8-byte MIT command frame on id ``motor_id`` (layout in the module docstring).

    Out-of-range values clamp to the range ends.

    Raises:
        CodecError: a NaN field or an invalid id.
    """
    p = quantize(cmd.p_rad, -rng.p_max, rng.p_max, P_BITS)
    v = quantize(cmd.v_rad_s, -rng.v_max, rng.v_max, V_BITS)
    kp = quantize(cmd.kp, 0.0, rng.kp_max, KP_BITS)
    kd = quantize(cmd.kd, 0.0, rng.kd_max, KD_BITS)
    t = quantize(cmd.t_ff_nm, -rng.t_max, rng.t_max, T_BITS)
    data = bytes(
        (
            p >> 8,
            p & 0xFF,
            v >> 4,
            (v & 0xF) << 4 | kp >> 8,
            kp & 0xFF,
            kd >> 4,
            (kd & 0xF) << 4 | t >> 8,
            t & 0xFF,
        )
    )
    return Frame(motor_id, data)


def decode_command(data: ByteData, rng: MitRange) -> MitCommand:
    """Decode an 8-byte MIT command payload (what the motor firmware does).

    Note: a special frame (``FF``*7 + FB..FE) also has 8 bytes; check :func:`special_kind`
    first, as the firmware does.

    Raises:
        CodecError: the payload is not 8 bytes.
    """
    require_len(data, FRAME_LEN, "MIT command")
    p = data[0] << 8 | data[1]
    v = data[2] << 4 | data[3] >> 4
    kp = (data[3] & 0xF) << 8 | data[4]
    kd = data[5] << 4 | data[6] >> 4
    t = (data[6] & 0xF) << 8 | data[7]
    return MitCommand(
        p_rad=dequantize(p, -rng.p_max, rng.p_max, P_BITS),
        v_rad_s=dequantize(v, -rng.v_max, rng.v_max, V_BITS),
        kp=dequantize(kp, 0.0, rng.kp_max, KP_BITS),
        kd=dequantize(kd, 0.0, rng.kd_max, KD_BITS),
        t_ff_nm=dequantize(t, -rng.t_max, rng.t_max, T_BITS),
    )


# --------------------------------------------------------------------------------------------
# Feedback reply
# --------------------------------------------------------------------------------------------


class Status(IntEnum):
    """The ERR nibble (D0 bits 7..4) of a feedback reply."""

    DISABLED = 0x0
    ENABLED = 0x1
    OVER_VOLTAGE = 0x8
    UNDER_VOLTAGE = 0x9
    OVER_CURRENT = 0xA
    MOS_OVER_TEMP = 0xB
    ROTOR_OVER_TEMP = 0xC
    COMM_LOST = 0xD
    OVERLOAD = 0xE


def is_fault(code: int) -> bool:
    """True for any status code other than DISABLED (0) and ENABLED (1), unknown ones too."""
    return code not in (Status.DISABLED, Status.ENABLED)


def status_name(code: int) -> str:
    """A readable name for a status code; never raises (unknown codes give "unknown 0x.")."""
    try:
        return Status(code).name
    except (ValueError, TypeError):
        try:
            return f"unknown 0x{int(code):X}"
        except (ValueError, TypeError, OverflowError):
            return f"unknown {code!r}"


@dataclass(frozen=True)
class MitReply:
    """A decoded feedback reply.

    Attributes:
        motor_low_id: D0 bits 3..0, the low nibble of the replying motor's id.
        status: the raw ERR nibble (0..15; see :class:`Status`, not coerced).
        p_rad: position, rad.
        v_rad_s: velocity, rad/s.
        t_nm: torque, N.m.
        t_mos_c: MOS (driver) temperature, C.
        t_rotor_c: rotor temperature, C.
    """

    motor_low_id: int
    status: int
    p_rad: float
    v_rad_s: float
    t_nm: float
    t_mos_c: int
    t_rotor_c: int


def _temp_byte(temp_c: float) -> int:
    if math.isnan(temp_c):
        raise CodecError("temperature is NaN")
    return round(min(max(float(temp_c), 0.0), 255.0))


def encode_reply(
    master_id: int,
    motor_id: int,
    status: int,
    p: float,
    v: float,
    t: float,
    t_mos_c: float,
    t_rotor_c: float,
    rng: MitRange,
) -> Frame:
    """The 8-byte feedback reply on id ``master_id`` (what the motor, or an emulator, sends).

    Args:
        master_id: the motor's feedback id (MST_ID).
        motor_id: the motor's command id; only its low nibble goes on the wire (D0 bits 3..0).
        status: ERR nibble 0..15.
        p, v, t: position rad, velocity rad/s, torque N.m (clamped to the range).
        t_mos_c, t_rotor_c: temperatures, C (rounded, clamped to 0..255).
        rng: the motor's MIT range.

    Raises:
        CodecError: status outside 0..15, a NaN value, or an invalid id.
    """
    if not 0 <= status <= 0xF:
        raise CodecError(f"status {status} does not fit a nibble")
    pu = quantize(p, -rng.p_max, rng.p_max, P_BITS)
    vu = quantize(v, -rng.v_max, rng.v_max, V_BITS)
    tu = quantize(t, -rng.t_max, rng.t_max, T_BITS)
    data = bytes(
        (
            status << 4 | motor_id & 0xF,
            pu >> 8,
            pu & 0xFF,
            vu >> 4,
            (vu & 0xF) << 4 | tu >> 8,
            tu & 0xFF,
            _temp_byte(t_mos_c),
            _temp_byte(t_rotor_c),
        )
    )
    return Frame(master_id, data)


def decode_reply(data: ByteData, rng: MitRange) -> MitReply:
    """Decode an 8-byte feedback reply payload.

    Raises:
        CodecError: the payload is not 8 bytes.
    """
    require_len(data, FRAME_LEN, "MIT reply")
    p = data[1] << 8 | data[2]
    v = data[3] << 4 | data[4] >> 4
    t = (data[4] & 0xF) << 8 | data[5]
    return MitReply(
        motor_low_id=data[0] & 0xF,
        status=data[0] >> 4,
        p_rad=dequantize(p, -rng.p_max, rng.p_max, P_BITS),
        v_rad_s=dequantize(v, -rng.v_max, rng.v_max, V_BITS),
        t_nm=dequantize(t, -rng.t_max, rng.t_max, T_BITS),
        t_mos_c=data[6],
        t_rotor_c=data[7],
    )


# --------------------------------------------------------------------------------------------
# Special frames
# --------------------------------------------------------------------------------------------

SpecialKind: TypeAlias = Literal["enable", "disable", "set_zero", "clear_error"]

ENABLE = bytes([0xFF] * 7 + [0xFC])
"""Enable the motor (MIT mode)."""
DISABLE = bytes([0xFF] * 7 + [0xFD])
"""Disable the motor (it stays on the bus and keeps answering, status 0)."""
SET_ZERO = bytes([0xFF] * 7 + [0xFE])
"""Make the current position the zero."""
CLEAR_ERROR = bytes([0xFF] * 7 + [0xFB])
"""Clear a latched fault (e.g. over-temperature, communication lost)."""

_SPECIALS: dict[str, bytes] = {
    "enable": ENABLE,
    "disable": DISABLE,
    "set_zero": SET_ZERO,
    "clear_error": CLEAR_ERROR,
}
_SPECIAL_BY_BYTES: dict[bytes, SpecialKind] = {
    ENABLE: "enable",
    DISABLE: "disable",
    SET_ZERO: "set_zero",
    CLEAR_ERROR: "clear_error",
}


def encode_special(motor_id: int, kind: SpecialKind) -> Frame:
    """The special frame ``kind`` on id ``motor_id``.

    Raises:
        CodecError: unknown kind or invalid id.
    """
    try:
        return Frame(motor_id, _SPECIALS[kind])
    except KeyError:
        raise CodecError(f"unknown special frame {kind!r}") from None


def special_kind(data: ByteData) -> SpecialKind | None:
    """Which special frame ``data`` is, or None if it is not one.

    A MIT command could in principle carry the same bytes (p = 0xFFFF, v = kp = kd = 0xFFF,
    t = 0xFFC..0xFFE or 0xFFB: every field at its top end); the firmware treats these bytes as a
    special frame, and so does an emulator using this function.
    """
    return _SPECIAL_BY_BYTES.get(bytes(data))


# --------------------------------------------------------------------------------------------
# Registers
# --------------------------------------------------------------------------------------------

REGISTER_ID = 0x7FF
"""Register access (read / write / save / refresh) goes to this id."""


class RegisterOp(IntEnum):
    """D2 of a register frame."""

    READ = 0x33
    WRITE = 0x55
    SAVE = 0xAA
    REFRESH = 0xCC


_OPS: frozenset[int] = frozenset(int(op) for op in RegisterOp)

READ, WRITE, SAVE, REFRESH = (
    RegisterOp.READ,
    RegisterOp.WRITE,
    RegisterOp.SAVE,
    RegisterOp.REFRESH,
)


class Rid(IntEnum):
    """Register ids this stack uses (the vendor table has more, 0..81)."""

    MASTER_ID = 7
    MOTOR_ID = 8
    TIMEOUT = 9
    CONTROL_MODE = 10
    PMAX = 21
    VMAX = 22
    TMAX = 23
    CAN_BITRATE = 35


MASTER_ID = Rid.MASTER_ID
MOTOR_ID = Rid.MOTOR_ID
TIMEOUT = Rid.TIMEOUT
CONTROL_MODE = Rid.CONTROL_MODE
PMAX = Rid.PMAX
VMAX = Rid.VMAX
TMAX = Rid.TMAX
CAN_BITRATE = Rid.CAN_BITRATE

UINT32_RIDS: frozenset[int] = frozenset({7, 8, 9, 10, 13, 14, 15, 16, 35, 36})
"""Registers holding a uint32; all others hold a float32."""

KNOWN_RIDS: frozenset[int] = frozenset([*range(0, 37), *range(50, 57), *range(59, 66), 80, 81])
"""Register ids listed by the vendor library's register table (used to recognise replies)."""

SAVE_RID = 0x01
"""D3 of a save-to-flash frame (the vendor library sends 0x01 there)."""

TIMEOUT_UNIT_S = 50e-6
"""One unit of register 9 (TIMEOUT), s: 50 us according to one vendor library (damiao_motor);
not independently confirmed."""


class ControlMode(IntEnum):
    """Register 10 (CONTROL_MODE) values."""

    MIT = 1
    POS_VEL = 2
    VEL = 3
    FORCE_POS = 4  # listed by the vendor library (damiao_motor); unused here


@dataclass(frozen=True)
class RegisterFrame:
    """A decoded register frame (request on 0x7FF, or the motor's reply on its master id).

    Attributes:
        motor_id: the addressed / answering motor's command id (idL | idH << 8).
        op: D2 (see :class:`RegisterOp`).
        rid: D3, the register id (SAVE_RID for a save, 0 for a refresh).
        value: the register value (int for uint32 registers, float for float32 ones), or None
            where the frame carries none (read request, save, refresh).
    """

    motor_id: int
    op: int
    rid: int
    value: int | float | None


def _check_motor_id(motor_id: int) -> None:
    if not 0 <= motor_id <= MAX_STANDARD_ID:
        raise CodecError(f"motor id 0x{motor_id:X} is not an 11-bit id")


def _check_rid(rid: int) -> None:
    if not 0 <= rid <= 0xFF:
        raise CodecError(f"register id {rid} does not fit a byte")


def _pack_value(rid: int, value: int | float) -> bytes:
    if rid in UINT32_RIDS:
        if isinstance(value, float) and not value.is_integer():
            raise CodecError(f"register {rid} holds a uint32, got {value!r}")
        ivalue = int(value)
        if not 0 <= ivalue <= 0xFFFFFFFF:
            raise CodecError(f"register {rid} holds a uint32, {ivalue} out of range")
        return struct.pack("<I", ivalue)
    fvalue = float(value)
    if not math.isfinite(fvalue):
        raise CodecError(f"register {rid}: refusing to write {fvalue}")
    try:
        return struct.pack("<f", fvalue)
    except OverflowError:
        raise CodecError(f"register {rid}: {fvalue} does not fit a float32") from None


def _unpack_value(rid: int, raw: bytes) -> int | float:
    if rid in UINT32_RIDS:
        return int(struct.unpack("<I", raw)[0])
    return float(struct.unpack("<f", raw)[0])


def _register_frame(
    arbitration_id: int, motor_id: int, op: int, rid: int, value: bytes = bytes(4)
) -> Frame:
    _check_motor_id(motor_id)
    _check_rid(rid)
    return Frame(arbitration_id, bytes((motor_id & 0xFF, motor_id >> 8, op, rid)) + value)


def encode_register_read(motor_id: int, rid: int) -> Frame:
    """Request register ``rid`` of ``motor_id``: 0x7FF ``[idL, idH, 0x33, rid, 00 00 00 00]``."""
    return _register_frame(REGISTER_ID, motor_id, READ, rid)


def encode_register_write(motor_id: int, rid: int, value: int | float) -> Frame:
    """Write register ``rid``: 0x7FF ``[idL, idH, 0x55, rid, value LE]`` (RAM only; see save).

    Raises:
        CodecError: value does not fit the register's type (uint32 or finite float32).
    """
    return _register_frame(REGISTER_ID, motor_id, WRITE, rid, _pack_value(rid, value))


def encode_save(motor_id: int) -> Frame:
    """Save all registers to flash: 0x7FF ``[idL, idH, 0xAA, 0x01, 00 00 00 00]``.

    Disable the motor first; flash wears, so do not save routinely.
    """
    return _register_frame(REGISTER_ID, motor_id, SAVE, SAVE_RID)


def encode_refresh(motor_id: int) -> Frame:
    """Ask for one feedback frame without commanding: 0x7FF ``[idL, idH, 0xCC, 00, 00 ...]``."""
    return _register_frame(REGISTER_ID, motor_id, REFRESH, 0)


def encode_register_reply(
    master_id: int, motor_id: int, op: int, rid: int, value: int | float
) -> Frame:
    """The motor's answer to a register read (op 0x33) or write (op 0x55), on ``master_id``:
    ``[idL, idH, op, rid, value LE]``.

    This is the layout the vendor library (damiao_motor) parses: it recognises a register
    reply on the feedback path by D1 <= 0x0F, D2 == 0x33 and D3 a known RID, and decodes
    D4..D7 by the register's type. (It recognises only 0x33; an echoed write, 0x55, would be
    taken for a feedback frame by that library.)

    Raises:
        CodecError: op is not READ/WRITE, or value does not fit the register's type.
    """
    if op not in (READ, WRITE):
        raise CodecError(f"register replies answer a read or a write, not op 0x{op:X}")
    return _register_frame(master_id, motor_id, op, rid, _pack_value(rid, value))


def decode_register(data: ByteData, *, reply: bool = False) -> RegisterFrame:
    """Decode a register frame: a request on 0x7FF (``reply=False``) or the motor's answer on
    its master id (``reply=True``); both use ``[idL, idH, op, rid, value LE]``.

    A read request's value bytes are don't-care (value None); a save or refresh carries no
    value (None). Requests may be 4..8 bytes except writes (8); replies are 8 bytes.

    Raises:
        CodecError: wrong length, unknown op, or a reply whose op is not READ/WRITE.
    """
    if len(data) < 4:
        raise CodecError(f"register frame: expected at least 4 bytes, got {len(data)}")
    if len(data) > FRAME_LEN:
        raise CodecError(f"register frame: {len(data)} bytes")
    motor_id = data[0] | data[1] << 8
    op, rid = data[2], data[3]
    if op not in _OPS:
        raise CodecError(f"register frame: unknown op 0x{op:02X}")
    if reply and op not in (READ, WRITE):
        raise CodecError(f"register reply: op 0x{op:02X} is not read/write")
    carries_value = op == WRITE or (reply and op == READ)
    if not carries_value:
        return RegisterFrame(motor_id, op, rid, None)
    require_len(data, FRAME_LEN, "register frame with a value")
    return RegisterFrame(motor_id, op, rid, _unpack_value(rid, bytes(data[4:8])))


def timeout_units(seconds: float) -> int:
    """Register 9 (TIMEOUT) value for a command timeout of ``seconds`` (rounded to nearest).

    1 unit = 50 us according to one vendor library (damiao_motor), so 1 s = 20000; this is not
    independently confirmed. 0 means "never time out" (dangerous: warn about it).

    Raises:
        CodecError: negative, NaN, or too large for a uint32.
    """
    if math.isnan(seconds) or seconds < 0:
        raise CodecError(f"invalid timeout {seconds} s")
    if seconds / TIMEOUT_UNIT_S > 0xFFFFFFFF:
        raise CodecError(f"timeout {seconds} s does not fit register 9")
    return round(seconds / TIMEOUT_UNIT_S)


def timeout_seconds(units: int) -> float:
    """Seconds for a register 9 (TIMEOUT) value (1 unit = 50 us, vendor library, unconfirmed)."""
    return units * TIMEOUT_UNIT_S


# --------------------------------------------------------------------------------------------
# Other control modes
# --------------------------------------------------------------------------------------------


def _finite(x: float, what: str) -> float:
    if not math.isfinite(x):
        raise CodecError(f"{what} must be finite, got {x}")
    return float(x)


def encode_pos_vel(motor_id: int, p_rad: float, v_rad_s: float) -> Frame:
    """Position-velocity mode command: id 0x100 + motor_id, ``float32 p, float32 v`` LE."""
    data = struct.pack("<ff", _finite(p_rad, "position"), _finite(v_rad_s, "velocity"))
    return Frame(POS_VEL_BASE + motor_id, data)


def encode_vel(motor_id: int, v_rad_s: float) -> Frame:
    """Velocity mode command: id 0x200 + motor_id, ``float32 v`` LE then 4 zero bytes."""
    return Frame(VEL_BASE + motor_id, struct.pack("<f", _finite(v_rad_s, "velocity")) + bytes(4))


# --------------------------------------------------------------------------------------------
# Dispatchers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MitCommandFrame:
    """A MIT command received on a motor id."""

    motor_id: int
    cmd: MitCommand


@dataclass(frozen=True)
class SpecialCommand:
    """A special frame (enable / disable / set_zero / clear_error) received on a motor id."""

    motor_id: int
    kind: SpecialKind


@dataclass(frozen=True)
class PosVelCommand:
    """A position-velocity mode command (p rad, v rad/s)."""

    motor_id: int
    p_rad: float
    v_rad_s: float


@dataclass(frozen=True)
class VelCommand:
    """A velocity mode command (v rad/s)."""

    motor_id: int
    v_rad_s: float


HostFrame: TypeAlias = (
    MitCommandFrame | SpecialCommand | PosVelCommand | VelCommand | RegisterFrame | Garbage
)
"""What :func:`classify_host_frame` returns for a frame meant for one of the motors."""

MotorFrame: TypeAlias = MitReply | RegisterFrame | Garbage
"""What :func:`classify_reply_frame` returns."""


def _classify_mode_frame(arbitration_id: int, data: ByteData, motor_id: int) -> HostFrame:
    if arbitration_id == POS_VEL_BASE + motor_id:
        require_len(data, FRAME_LEN, "position-velocity command")
        p, v = struct.unpack("<ff", data)
        return PosVelCommand(motor_id, p, v)
    if len(data) < 4:
        raise CodecError(f"velocity command: expected 4..8 bytes, got {len(data)}")
    return VelCommand(motor_id, struct.unpack("<f", data[:4])[0])


def _classify(
    arbitration_id: int, data: ByteData, ranges: Mapping[int, MitRange]
) -> HostFrame | None:
    if arbitration_id == REGISTER_ID:
        if len(data) >= 2 and (data[0] | data[1] << 8) not in ranges:
            return None
        return decode_register(data)
    if arbitration_id in ranges:
        kind = special_kind(data)
        if kind is not None:
            return SpecialCommand(arbitration_id, kind)
        return MitCommandFrame(arbitration_id, decode_command(data, ranges[arbitration_id]))
    for base in (POS_VEL_BASE, VEL_BASE):
        if arbitration_id - base in ranges:
            return _classify_mode_frame(arbitration_id, data, arbitration_id - base)
    return None


def classify_host_frame(
    arbitration_id: int, data: ByteData, ranges: Mapping[int, MitRange]
) -> HostFrame | None:
    """Classify a host -> motor frame (what a motor emulator receives). Never raises.

    Args:
        arbitration_id: the frame's id.
        data: its payload.
        ranges: MIT range per motor command id (the motors on this bus).

    Returns:
        None if the frame is for none of these motors (another id, or a register frame for
        another motor); a :class:`SpecialCommand` for a special frame (checked before the MIT
        decode, as the firmware does); a :class:`MitCommandFrame`, :class:`PosVelCommand`,
        :class:`VelCommand` or :class:`RegisterFrame`; or :class:`Garbage` when the payload
        under one of these ids does not decode.
    """
    data = bytes(data)
    try:
        return _classify(arbitration_id, data, ranges)
    except (CodecError, struct.error) as exc:
        return Garbage(arbitration_id, data, str(exc))


def is_register_reply(data: ByteData, motor_id: int) -> bool:
    """Whether a frame on a master id looks like ``motor_id``'s register reply rather than a
    feedback frame: 8 bytes, D0..D1 = the motor id, D2 = 0x33 or 0x55, D3 a known RID.

    The two layouts share the master id, so this is a heuristic (the vendor library uses a
    similar one); a feedback frame can match it only when its first four bytes happen to equal
    those values.
    """
    return (
        len(data) == FRAME_LEN
        and data[0] == motor_id & 0xFF
        and data[1] == motor_id >> 8
        and data[2] in (READ, WRITE)
        and data[3] in KNOWN_RIDS
    )


def classify_reply_frame(
    arbitration_id: int, data: ByteData, motor_id: int, rng: MitRange
) -> MotorFrame:
    """Decode a frame received on ``motor_id``'s master id (driver side). Never raises.

    The caller routes frames to motors (by arbitration id, or by D0's low nibble as the vendor
    library does); ``arbitration_id`` is only recorded in a :class:`Garbage` result.

    Returns:
        a :class:`RegisterFrame` (see :func:`is_register_reply`), a :class:`MitReply`, or
        :class:`Garbage` (the payload is not 8 bytes).
    """
    data = bytes(data)
    try:
        if is_register_reply(data, motor_id):
            return decode_register(data, reply=True)
        return decode_reply(data, rng)
    except CodecError as exc:
        return Garbage(arbitration_id, data, str(exc))
