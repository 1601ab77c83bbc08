"""Damiao DM-J MIT codec: quantization, fixed byte vectors, registers, dispatchers, and
cross-checks against the vendor library (damiao_motor; skipped when it is not installed)."""

from __future__ import annotations

import math
import struct
import uuid
from collections.abc import Iterator
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.drivers.can import damiao as dm
from vote_ctrl.drivers.can.frames import CodecError, Frame, Garbage
from vote_ctrl.robot.motors import DAMIAO_MODELS, MitRange, mit_range

MODELS = sorted(DAMIAO_MODELS)
DM4310 = mit_range("DM4310")

# (field name, bits, range getter) of the command frame.
FIELDS: list[tuple[str, int, Any]] = [
    ("p_rad", 16, lambda r: (-r.p_max, r.p_max)),
    ("v_rad_s", 12, lambda r: (-r.v_max, r.v_max)),
    ("kp", 12, lambda r: (0.0, r.kp_max)),
    ("kd", 12, lambda r: (0.0, r.kd_max)),
    ("t_ff_nm", 12, lambda r: (-r.t_max, r.t_max)),
]


def _within(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(min_value=lo, max_value=hi, allow_nan=False)


def _command_in_range(rng: MitRange) -> st.SearchStrategy[dm.MitCommand]:
    return st.builds(
        dm.MitCommand,
        p_rad=_within(-rng.p_max, rng.p_max),
        v_rad_s=_within(-rng.v_max, rng.v_max),
        kp=_within(0.0, rng.kp_max),
        kd=_within(0.0, rng.kd_max),
        t_ff_nm=_within(-rng.t_max, rng.t_max),
    )


def _assert_one_lsb(decoded: float, x: float, lo: float, hi: float, bits: int) -> None:
    q = dm.lsb(lo, hi, bits)
    # Truncation: the decoded value is at most one quantum below, never above (plus rounding).
    assert x - q * (1 + 1e-9) <= decoded <= x + 1e-9 * max(1.0, abs(hi))


# ---------------------------------------------------------------------------------------------
# Quantization
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", MODELS)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_command_round_trip_within_one_lsb_every_model(model: str, data: st.DataObject) -> None:
    rng = mit_range(model)
    cmd = data.draw(_command_in_range(rng))
    frame = dm.encode_command(3, cmd, rng)
    assert frame.arbitration_id == 3 and len(frame.data) == 8
    back = dm.decode_command(frame.data, rng)
    for name, bits, bounds in FIELDS:
        lo, hi = bounds(rng)
        _assert_one_lsb(getattr(back, name), getattr(cmd, name), lo, hi, bits)


@pytest.mark.parametrize("model", MODELS)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_reply_round_trip_within_one_lsb_every_model(model: str, data: st.DataObject) -> None:
    rng = mit_range(model)
    p = data.draw(_within(-rng.p_max, rng.p_max))
    v = data.draw(_within(-rng.v_max, rng.v_max))
    t = data.draw(_within(-rng.t_max, rng.t_max))
    status = data.draw(st.integers(0, 15))
    motor_id = data.draw(st.integers(1, 0x7F))
    t_mos = data.draw(st.integers(0, 255))
    t_rotor = data.draw(st.integers(0, 255))
    frame = dm.encode_reply(0x10 + motor_id, motor_id, status, p, v, t, t_mos, t_rotor, rng)
    assert frame.arbitration_id == 0x10 + motor_id
    reply = dm.decode_reply(frame.data, rng)
    assert reply.motor_low_id == motor_id & 0xF
    assert reply.status == status
    assert (reply.t_mos_c, reply.t_rotor_c) == (t_mos, t_rotor)
    _assert_one_lsb(reply.p_rad, p, -rng.p_max, rng.p_max, 16)
    _assert_one_lsb(reply.v_rad_s, v, -rng.v_max, rng.v_max, 12)
    _assert_one_lsb(reply.t_nm, t, -rng.t_max, rng.t_max, 12)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("name,bits,bounds", FIELDS, ids=[f[0] for f in FIELDS])
def test_out_of_range_clamps_to_range_ends(model: str, name: str, bits: int, bounds: Any) -> None:
    rng = mit_range(model)
    lo, hi = bounds(rng)
    zero = {f: 0.0 for f, _, _ in FIELDS}
    for beyond, end in ((hi + 1.0, hi), (hi * 10 + 100, hi), (math.inf, hi), (lo - 1.0, lo)):
        cmd = dm.MitCommand(**{**zero, name: beyond})
        back = dm.decode_command(dm.encode_command(1, cmd, rng).data, rng)
        assert getattr(back, name) == pytest.approx(end, abs=1e-9)
    assert dm.quantize(hi + 5, lo, hi, bits) == (1 << bits) - 1
    assert dm.quantize(-math.inf, lo, hi, bits) == 0


@pytest.mark.parametrize("model", MODELS)
def test_reply_clamps_and_temperatures_saturate(model: str) -> None:
    rng = mit_range(model)
    frame = dm.encode_reply(0x11, 1, 1, 1e6, -1e6, math.inf, -40.0, 300.6, rng)
    reply = dm.decode_reply(frame.data, rng)
    assert reply.p_rad == pytest.approx(rng.p_max)
    assert reply.v_rad_s == pytest.approx(-rng.v_max)
    assert reply.t_nm == pytest.approx(rng.t_max)
    assert (reply.t_mos_c, reply.t_rotor_c) == (0, 255)


@pytest.mark.parametrize("name", [f[0] for f in FIELDS])
def test_nan_command_field_rejected(name: str) -> None:
    cmd = dm.MitCommand(**{**{f: 0.0 for f, _, _ in FIELDS}, name: math.nan})
    with pytest.raises(CodecError):
        dm.encode_command(1, cmd, DM4310)


@pytest.mark.parametrize("index", range(5))
def test_nan_reply_value_rejected(index: int) -> None:
    values = [0.0, 0.0, 0.0, 25.0, 25.0]
    values[index] = math.nan
    p, v, t, t_mos, t_rotor = values
    with pytest.raises(CodecError):
        dm.encode_reply(0x11, 1, 1, p, v, t, t_mos, t_rotor, DM4310)


def test_quantize_rejects_nan_and_bad_ranges() -> None:
    with pytest.raises(CodecError):
        dm.quantize(math.nan, -1.0, 1.0, 12)
    with pytest.raises(CodecError):
        dm.quantize(0.0, 1.0, 1.0, 12)
    with pytest.raises(CodecError):
        dm.quantize(0.0, -1.0, 1.0, 0)
    with pytest.raises(CodecError):
        dm.dequantize(1 << 12, -1.0, 1.0, 12)
    with pytest.raises(CodecError):
        dm.dequantize(-1, -1.0, 1.0, 12)


def test_quantize_truncates_like_the_vendor() -> None:
    # 0 over [-12.5, 12.5] in 16 bits: 12.5 * 65535 / 25 = 32767.5 -> 32767 (truncated).
    assert dm.quantize(0.0, -12.5, 12.5, 16) == 32767
    assert dm.quantize(12.5, -12.5, 12.5, 16) == 0xFFFF
    assert dm.quantize(-12.5, -12.5, 12.5, 16) == 0
    assert dm.dequantize(0xFFFF, -12.5, 12.5, 16) == 12.5
    assert dm.dequantize(0, -12.5, 12.5, 16) == -12.5
    # The asymmetry: zero decodes half an LSB below zero.
    assert dm.dequantize(32767, -12.5, 12.5, 16) == pytest.approx(-0.5 * dm.lsb(-12.5, 12.5, 16))


# ---------------------------------------------------------------------------------------------
# Fixed byte vectors (hand-computed)
# ---------------------------------------------------------------------------------------------


def test_command_vector_all_zero_dm4310() -> None:
    # p 0x7FFF, v 0x7FF (30*4095/60 = 2047.5), kp 0, kd 0, t 0x7FF (10*4095/20 = 2047.5).
    frame = dm.encode_command(0x01, dm.MitCommand(0.0, 0.0, 0.0, 0.0, 0.0), DM4310)
    assert frame == Frame(0x01, bytes.fromhex("7FFF7FF0000007FF"))


def test_command_vector_range_ends_dm4310() -> None:
    # p max 0xFFFF, v min 0, kp max 0xFFF, kd max 0xFFF, t min 0.
    cmd = dm.MitCommand(12.5, -30.0, 500.0, 5.0, -10.0)
    assert dm.encode_command(0x02, cmd, DM4310).data == bytes.fromhex("FFFF000FFFFFF000")


def test_command_vector_mixed_dm4310() -> None:
    # p 1.0: 13.5*65535/25 = 35388.9 -> 0x8A3C; v 1.0: 31*4095/60 = 2115.75 -> 0x843;
    # kp 250 -> 0x7FF; kd 2.5 -> 0x7FF; t 1.0: 11*4095/20 = 2252.25 -> 0x8CC.
    cmd = dm.MitCommand(1.0, 1.0, 250.0, 2.5, 1.0)
    assert dm.encode_command(0x03, cmd, DM4310).data == bytes.fromhex("8A3C8437FF7FF8CC")
    back = dm.decode_command(bytes.fromhex("8A3C8437FF7FF8CC"), DM4310)
    assert back.p_rad == pytest.approx(35388 * 25 / 65535 - 12.5)
    assert back.kp == pytest.approx(2047 * 500 / 4095)


def test_reply_vector_dm4310() -> None:
    # D0 = status 1 << 4 | id 1; p 0x7FFF; v 0x7FF; t 0x7FF; 30 C; 40 C.
    frame = dm.encode_reply(0x11, 0x01, 1, 0.0, 0.0, 0.0, 30, 40, DM4310)
    assert frame == Frame(0x11, bytes.fromhex("117FFF7FF7FF1E28"))
    reply = dm.decode_reply(bytes.fromhex("B5FFFF0000001E28"), DM4310)
    assert (reply.motor_low_id, reply.status) == (5, 0xB)
    assert (reply.p_rad, reply.v_rad_s, reply.t_nm) == (12.5, -30.0, -10.0)
    assert (reply.t_mos_c, reply.t_rotor_c) == (30, 40)


def test_reply_uses_only_low_nibble_of_motor_id() -> None:
    assert dm.encode_reply(0x2A, 0x1A, 0, 0, 0, 0, 0, 0, DM4310).data[0] == 0x0A


def test_special_frames() -> None:
    constants = (dm.ENABLE, dm.DISABLE, dm.SET_ZERO, dm.CLEAR_ERROR)
    assert [c.hex().upper() for c in constants] == [
        "FFFFFFFFFFFFFFFC",
        "FFFFFFFFFFFFFFFD",
        "FFFFFFFFFFFFFFFE",
        "FFFFFFFFFFFFFFFB",
    ]
    for kind, raw in (
        ("enable", dm.ENABLE),
        ("disable", dm.DISABLE),
        ("set_zero", dm.SET_ZERO),
        ("clear_error", dm.CLEAR_ERROR),
    ):
        frame = dm.encode_special(4, kind)  # type: ignore[arg-type]
        assert frame == Frame(4, raw)
        assert dm.special_kind(frame.data) == kind
    assert dm.special_kind(bytes.fromhex("FFFFFFFFFFFFFFFF")) is None
    assert dm.special_kind(dm.ENABLE[:7]) is None
    assert dm.special_kind(bytes(8)) is None
    with pytest.raises(CodecError):
        dm.encode_special(4, "reboot")  # type: ignore[arg-type]


def test_register_vectors() -> None:
    assert dm.encode_register_write(1, dm.TIMEOUT, 20000) == Frame(
        0x7FF, bytes.fromhex("010055 09 204E0000".replace(" ", ""))
    )
    # 12.5 as float32 is 0x41480000, little-endian 00 00 48 41.
    assert dm.encode_register_write(1, dm.PMAX, 12.5).data == bytes.fromhex("0100551500004841")
    assert dm.encode_register_read(1, dm.CONTROL_MODE).data == bytes.fromhex("0100330A00000000")
    assert dm.encode_save(0x102).data == bytes.fromhex("0201AA0100000000")
    assert dm.encode_refresh(1).data == bytes.fromhex("0100CC0000000000")
    assert dm.encode_register_reply(0x11, 1, dm.READ, dm.CONTROL_MODE, 1) == Frame(
        0x11, bytes.fromhex("0100330A01000000")
    )
    assert dm.REGISTER_ID == 0x7FF
    assert (dm.READ, dm.WRITE, dm.SAVE, dm.REFRESH) == (0x33, 0x55, 0xAA, 0xCC)
    assert (dm.MASTER_ID, dm.MOTOR_ID, dm.VMAX, dm.TMAX, dm.CAN_BITRATE) == (7, 8, 22, 23, 35)
    assert (dm.ControlMode.MIT, dm.ControlMode.POS_VEL, dm.ControlMode.VEL) == (1, 2, 3)


def test_other_mode_vectors() -> None:
    frame = dm.encode_pos_vel(2, 1.5, -2.0)
    assert frame == Frame(0x102, struct.pack("<ff", 1.5, -2.0))
    assert dm.encode_vel(2, 3.0) == Frame(0x202, struct.pack("<f", 3.0) + bytes(4))
    with pytest.raises(CodecError):
        dm.encode_vel(2, math.nan)


# ---------------------------------------------------------------------------------------------
# Status, registers, timeout
# ---------------------------------------------------------------------------------------------


def test_status_helpers() -> None:
    assert not dm.is_fault(dm.Status.DISABLED) and not dm.is_fault(dm.Status.ENABLED)
    for code in (0x8, 0x9, 0xA, 0xB, 0xC, 0xD, 0xE, 0x2, 0xF):
        assert dm.is_fault(code)
    assert dm.status_name(0xD) == "COMM_LOST"
    assert dm.status_name(0xE) == "OVERLOAD"
    assert dm.status_name(0x7) == "unknown 0x7"


@given(st.one_of(st.integers(), st.none(), st.floats(), st.text(max_size=3)))
def test_status_name_never_raises(code: Any) -> None:
    assert isinstance(dm.status_name(code), str)


@given(rid=st.sampled_from(sorted(dm.UINT32_RIDS)), value=st.integers(0, 0xFFFFFFFF))
def test_uint32_register_round_trip(rid: int, value: int) -> None:
    decoded = dm.decode_register(dm.encode_register_write(0x105, rid, value).data)
    assert decoded == dm.RegisterFrame(0x105, dm.WRITE, rid, value)
    reply = dm.encode_register_reply(0x15, 0x105, dm.READ, rid, value)
    assert dm.decode_register(reply.data, reply=True) == dm.RegisterFrame(0x105, 0x33, rid, value)


@given(
    rid=st.integers(0, 255).filter(lambda r: r not in dm.UINT32_RIDS),
    value=st.floats(width=32, allow_nan=False, allow_infinity=False),
)
def test_float_register_round_trip(rid: int, value: float) -> None:
    decoded = dm.decode_register(dm.encode_register_write(3, rid, value).data)
    assert decoded.value == value and isinstance(decoded.value, float)
    assert (decoded.motor_id, decoded.op, decoded.rid) == (3, dm.WRITE, rid)


def test_register_requests_without_value_decode_to_none() -> None:
    assert dm.decode_register(dm.encode_register_read(7, 21).data) == dm.RegisterFrame(
        7, 0x33, 21, None
    )
    assert dm.decode_register(dm.encode_save(7).data).value is None
    assert dm.decode_register(dm.encode_refresh(7).data).op == dm.REFRESH
    assert dm.decode_register(bytes.fromhex("0700330A")).value is None  # 4-byte read request


def test_register_encode_rejects_bad_values() -> None:
    with pytest.raises(CodecError):
        dm.encode_register_write(1, dm.TIMEOUT, -1)
    with pytest.raises(CodecError):
        dm.encode_register_write(1, dm.TIMEOUT, 1 << 32)
    with pytest.raises(CodecError):
        dm.encode_register_write(1, dm.TIMEOUT, 1.5)
    with pytest.raises(CodecError):
        dm.encode_register_write(1, dm.PMAX, math.nan)
    with pytest.raises(CodecError):
        dm.encode_register_write(1, dm.PMAX, 1e39)  # beyond float32
    with pytest.raises(CodecError):
        dm.encode_register_write(0x800, dm.PMAX, 1.0)
    with pytest.raises(CodecError):
        dm.encode_register_reply(0x11, 1, dm.SAVE, 1, 0)


def test_register_decode_rejects_malformed() -> None:
    for bad in (b"", bytes(3), bytes.fromhex("0100770A00000000"), bytes.fromhex("01005509")):
        with pytest.raises(CodecError):
            dm.decode_register(bad)
    with pytest.raises(CodecError):
        dm.decode_register(dm.encode_refresh(1).data, reply=True)


def test_timeout_units() -> None:
    assert dm.timeout_units(1.0) == 20000
    assert dm.timeout_units(0.1) == 2000
    assert dm.timeout_units(0.0) == 0
    assert dm.timeout_seconds(20000) == pytest.approx(1.0)
    for bad in (-0.001, math.nan, math.inf, 1e6):
        with pytest.raises(CodecError):
            dm.timeout_units(bad)


# ---------------------------------------------------------------------------------------------
# Frames and dispatchers
# ---------------------------------------------------------------------------------------------


def test_frame_validation() -> None:
    coerced = Frame(0x7FF, bytearray(b"\x01"))  # type: ignore[arg-type]  # copied to bytes
    assert coerced.data == b"\x01" and type(coerced.data) is bytes
    for bad_id in (-1, 0x800):
        with pytest.raises(CodecError):
            Frame(bad_id, b"")
    with pytest.raises(CodecError):
        Frame(1, bytes(9))
    with pytest.raises(CodecError):
        dm.encode_command(0x800, dm.MitCommand(0, 0, 0, 0, 0), DM4310)


RANGES = {1: DM4310, 2: mit_range("DM8009"), 0x10A: mit_range("DM4340")}
DISPATCH_IDS = st.one_of(
    st.sampled_from([1, 2, 3, 0x10A, 0x7FF, 0x101, 0x102, 0x201, 0x20A, 0x11]),
    st.integers(0, 0x7FF),
)
HOST_TYPES = (
    dm.MitCommandFrame,
    dm.SpecialCommand,
    dm.PosVelCommand,
    dm.VelCommand,
    dm.RegisterFrame,
    Garbage,
)


@settings(max_examples=400)
@given(arbitration_id=DISPATCH_IDS, data=st.binary(max_size=8))
def test_classify_host_frame_never_raises(arbitration_id: int, data: bytes) -> None:
    out = dm.classify_host_frame(arbitration_id, data, RANGES)
    assert out is None or isinstance(out, HOST_TYPES)
    if arbitration_id in RANGES:
        assert out is not None
        assert isinstance(out, Garbage) == (len(data) != 8)
    if isinstance(out, Garbage):
        assert (out.arbitration_id, out.data) == (arbitration_id, data) and out.reason


def test_classify_host_frame_outcomes() -> None:
    cmd = dm.MitCommand(0.5, -1.0, 20.0, 1.0, 0.2)
    out = dm.classify_host_frame(1, dm.encode_command(1, cmd, DM4310).data, RANGES)
    assert isinstance(out, dm.MitCommandFrame) and out.motor_id == 1
    assert out.cmd.kp == pytest.approx(20.0, abs=dm.lsb(0, 500, 12))
    assert dm.classify_host_frame(2, dm.DISABLE, RANGES) == dm.SpecialCommand(2, "disable")
    reg = dm.classify_host_frame(0x7FF, dm.encode_register_write(0x10A, 9, 2000).data, RANGES)
    assert reg == dm.RegisterFrame(0x10A, 0x55, 9, 2000)
    assert dm.classify_host_frame(0x7FF, dm.encode_refresh(5).data, RANGES) is None  # not ours
    assert dm.classify_host_frame(3, dm.ENABLE, RANGES) is None
    pv = dm.classify_host_frame(0x101, dm.encode_pos_vel(1, 0.25, 2.0).data, RANGES)
    assert pv == dm.PosVelCommand(1, 0.25, 2.0)
    assert dm.classify_host_frame(0x201, dm.encode_vel(1, -1.5).data, RANGES) == dm.VelCommand(
        1, -1.5
    )
    garbage = dm.classify_host_frame(1, bytes(5), RANGES)
    assert isinstance(garbage, Garbage) and "8 bytes" in garbage.reason
    assert isinstance(dm.classify_host_frame(0x7FF, b"\x01", RANGES), Garbage)


@settings(max_examples=300)
@given(data=st.binary(max_size=8), motor_id=st.sampled_from([1, 2, 0x10A]))
def test_classify_reply_frame_never_raises(data: bytes, motor_id: int) -> None:
    out = dm.classify_reply_frame(0x11, data, motor_id, RANGES[motor_id])
    assert isinstance(out, dm.MitReply | dm.RegisterFrame | Garbage)
    assert isinstance(out, Garbage) == (len(data) != 8)


def test_classify_reply_frame_tells_register_replies_from_feedback() -> None:
    reply = dm.encode_register_reply(0x11, 1, dm.READ, dm.VMAX, 30.0)
    assert dm.classify_reply_frame(0x11, reply.data, 1, DM4310) == dm.RegisterFrame(
        1, 0x33, 22, 30.0
    )
    echo = dm.encode_register_reply(0x11, 1, dm.WRITE, dm.TIMEOUT, 4000)
    assert dm.classify_reply_frame(0x11, echo.data, 1, DM4310) == dm.RegisterFrame(1, 0x55, 9, 4000)
    fb = dm.encode_reply(0x11, 1, 1, 0.3, 0.0, 0.0, 30, 30, DM4310)
    assert isinstance(dm.classify_reply_frame(0x11, fb.data, 1, DM4310), dm.MitReply)


@settings(max_examples=300)
@given(data=st.binary(max_size=8))
def test_decoders_raise_only_codec_error(data: bytes) -> None:
    for decode in (
        lambda d: dm.decode_command(d, DM4310),
        lambda d: dm.decode_reply(d, DM4310),
    ):
        if len(data) == 8:
            decode(data)
        else:
            with pytest.raises(CodecError):
                decode(data)
    for reply in (False, True):
        try:
            out = dm.decode_register(data, reply=reply)
        except CodecError:
            continue
        assert out.motor_id == data[0] | data[1] << 8 and out.op in (0x33, 0x55, 0xAA, 0xCC)


# ---------------------------------------------------------------------------------------------
# Cross-checks with the vendor library (damiao_motor)
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vendor() -> Any:
    return pytest.importorskip("damiao_motor.core.motor")


@pytest.fixture(scope="module")
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    channel = f"damiao-codec-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    yield tx, rx
    tx.shutdown()
    rx.shutdown()


def _vendor_motor(vendor: Any, bus: can.BusABC, rng: MitRange, motor_id: int = 1) -> Any:
    return vendor.DaMiaoMotor(
        motor_id,
        0x10 + motor_id,
        bus,
        motor_type="4310",
        p_min=-rng.p_max,
        p_max=rng.p_max,
        v_min=-rng.v_max,
        v_max=rng.v_max,
        t_min=-rng.t_max,
        t_max=rng.t_max,
    )


def _recv(bus: can.BusABC) -> can.Message:
    msg = bus.recv(timeout=1.0)
    assert msg is not None, "vendor frame not received"
    return msg


wide = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)


@settings(max_examples=300)
@given(
    x=st.floats(allow_nan=False),
    bounds=st.sampled_from([(-12.5, 12.5), (-30.0, 30.0), (0.0, 500.0), (0.0, 5.0), (-54, 54)]),
    bits=st.sampled_from([12, 16]),
)
def test_quantize_matches_vendor(
    vendor: Any, x: float, bounds: tuple[float, float], bits: int
) -> None:
    lo, hi = bounds
    assert dm.quantize(x, lo, hi, bits) == vendor.float_to_uint(x, lo, hi, bits)
    u = dm.quantize(x, lo, hi, bits)
    assert dm.dequantize(u, lo, hi, bits) == vendor.uint_to_float(u, lo, hi, bits)


@pytest.mark.parametrize("model", MODELS)
@settings(max_examples=40, deadline=None)
@given(p=wide, v=wide, kp=wide, kd=wide, t=wide)
def test_command_bytes_match_vendor_encoder(
    vendor: Any, buses: Any, model: str, p: float, v: float, kp: float, kd: float, t: float
) -> None:
    rng = mit_range(model)
    motor = _vendor_motor(vendor, buses[0], rng)
    ours = dm.encode_command(1, dm.MitCommand(p, v, kp, kd, t), rng).data
    assert ours == motor.encode_cmd_msg(p, v, t, kp, kd)  # vendor order: pos, vel, torq, kp, kd


@pytest.mark.parametrize("model", MODELS)
@settings(max_examples=40, deadline=None)
@given(
    p=wide,
    v=wide,
    t=wide,
    status=st.sampled_from([int(s) for s in dm.Status]),
    temps=st.tuples(st.integers(0, 255), st.integers(0, 255)),
)
def test_vendor_decodes_our_reply(
    vendor: Any, buses: Any, model: str, p: float, v: float, t: float, status: int, temps: Any
) -> None:
    rng = mit_range(model)
    motor = _vendor_motor(vendor, buses[0], rng, motor_id=5)
    frame = dm.encode_reply(0x15, 5, status, p, v, t, temps[0], temps[1], rng)
    theirs = motor.decode_sensor_feedback(frame.data, arbitration_id=frame.arbitration_id)
    ours = dm.decode_reply(frame.data, rng)
    assert theirs["can_id"] == ours.motor_low_id == 5
    assert theirs["status_code"] == ours.status == status
    assert theirs["status"].replace("LOST_COMM", "COMM_LOST") == dm.status_name(status)
    assert (theirs["pos"], theirs["vel"], theirs["torq"]) == (ours.p_rad, ours.v_rad_s, ours.t_nm)
    assert (theirs["t_mos"], theirs["t_rotor"]) == temps


def test_special_frames_match_vendor(vendor: Any) -> None:
    motor_cls = vendor.DaMiaoMotor
    assert motor_cls.encode_enable_msg() == dm.encode_special(1, "enable").data
    assert motor_cls.encode_disable_msg() == dm.encode_special(1, "disable").data
    assert motor_cls.encode_save_position_zero_msg() == dm.encode_special(1, "set_zero").data
    assert motor_cls.encode_clear_error_msg() == dm.encode_special(1, "clear_error").data


def test_vendor_register_frames_decode_with_ours(vendor: Any, buses: Any) -> None:
    tx, rx = buses
    motor = _vendor_motor(vendor, tx, DM4310, motor_id=3)
    ranges = {3: DM4310}

    def received(expected: Frame) -> Any:
        msg = _recv(rx)
        assert msg.arbitration_id == expected.arbitration_id == 0x7FF
        assert bytes(msg.data) == expected.data
        return dm.classify_host_frame(msg.arbitration_id, bytes(msg.data), ranges)

    motor.write_register(9, 20000)
    assert received(dm.encode_register_write(3, 9, 20000)) == dm.RegisterFrame(3, 0x55, 9, 20000)
    motor.write_register(22, 10.0)
    assert received(dm.encode_register_write(3, 22, 10.0)) == dm.RegisterFrame(3, 0x55, 22, 10.0)
    motor.write_register(10, 1)
    assert received(dm.encode_register_write(3, 10, 1)).value == 1
    motor.request_register_reading(21)
    assert received(dm.encode_register_read(3, 21)) == dm.RegisterFrame(3, 0x33, 21, None)
    motor.store_parameters()
    assert received(dm.encode_save(3)).op == dm.SAVE
    motor.request_motor_feedback()
    assert received(dm.encode_refresh(3)).op == dm.REFRESH


def test_vendor_mode_commands_decode_with_ours(vendor: Any, buses: Any) -> None:
    tx, rx = buses
    motor = _vendor_motor(vendor, tx, DM4310, motor_id=4)
    ranges = {4: DM4310}
    motor.send_cmd_pos_vel(1.25, 3.0)
    msg = _recv(rx)
    assert dm.classify_host_frame(msg.arbitration_id, bytes(msg.data), ranges) == (
        dm.PosVelCommand(4, 1.25, 3.0)
    )
    motor.send_cmd_vel(-2.5)
    msg = _recv(rx)
    assert dm.classify_host_frame(msg.arbitration_id, bytes(msg.data), ranges) == (
        dm.VelCommand(4, -2.5)
    )
    motor.enable()
    msg = _recv(rx)
    assert dm.classify_host_frame(msg.arbitration_id, bytes(msg.data), ranges) == (
        dm.SpecialCommand(4, "enable")
    )


@pytest.mark.parametrize(
    "rid,value", [(7, 0x11), (9, 20000), (10, 1), (21, 12.5), (22, 30.0), (23, 10.0), (35, 4)]
)
def test_vendor_parses_our_register_read_reply(
    vendor: Any, buses: Any, rid: int, value: float
) -> None:
    motor = _vendor_motor(vendor, buses[0], DM4310, motor_id=2)
    frame = dm.encode_register_reply(0x12, 2, dm.READ, rid, value)
    assert vendor.is_register_reply(frame.data)
    motor.process_feedback_frame(frame.data, arbitration_id=frame.arbitration_id)
    assert motor.registers[rid] == value
    assert dm.decode_register(frame.data, reply=True).value == value


def test_uint32_register_set_matches_vendor_table(vendor: Any) -> None:
    vendor_uint = {rid for rid, info in vendor.REGISTER_TABLE.items() if info.data_type == "uint32"}
    assert vendor_uint == set(dm.UINT32_RIDS)
    assert set(vendor.REGISTER_TABLE) == set(dm.KNOWN_RIDS)
