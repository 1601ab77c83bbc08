"""DYNAMIXEL Protocol 2.0 packets: CRC-16, byte stuffing, instruction and status packets, a
stream parser (both ends: the driver reads status packets, the emulator instruction packets).

Wire format (little-endian)::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | params... | CRC_L CRC_H

``LEN`` counts INST, the (stuffed) params and the CRC. A status packet has INST 0x55 and an
error byte before its params. Byte stuffing: inside INST..params every ``FF FF FD`` becomes
``FF FF FD FD`` (LEN counts the extra byte; the CRC covers the stuffed bytes). The replies to
Fast Sync Read (one packet from ID 0xFE for all servos) are not stuffed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
"""Highest servo ID (253..255 are reserved, 0xFE is broadcast)."""
MAX_LEN = 1024
"""Longest LEN field accepted (the vendor SDK's receive limit); longer is taken as noise."""
STATUS = 0x55
ALERT = 0x80
"""Error-byte bit 7: the servo's Hardware Error Status (address 70) is non-zero."""


class Inst(IntEnum):
    """Instruction codes."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class ResultError(IntEnum):
    """The low seven bits of a status packet's error byte."""

    NONE = 0
    RESULT_FAIL = 1
    INSTRUCTION = 2
    CRC = 3
    DATA_RANGE = 4
    DATA_LENGTH = 5
    DATA_LIMIT = 6
    ACCESS = 7


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 of ``data`` (polynomial 0x8005, init 0, MSB first, no final XOR)."""
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) ^ table[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """``body`` (header..params, no CRC) with a 0xFD added after every ``FF FF FD`` that starts
    at or after the instruction byte (index 7); the LEN field is not updated here."""
    if b"\xff\xff\xfd" not in body[5:]:
        return body  # nothing to stuff (the common case)
    out = bytearray(body[:7])
    for i in range(7, len(body)):
        out.append(body[i])
        if body[i] == 0xFD and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """The inverse of :func:`stuff` on header..params (no CRC)."""
    if b"\xff\xff\xfd\xfd" not in body[5:]:
        return body
    out = bytearray(body[:7])
    n = len(body)
    for i in range(7, n):
        if (
            body[i] == 0xFD
            and i + 1 < n
            and body[i + 1] == 0xFD
            and body[i - 1] == 0xFF
            and body[i - 2] == 0xFF
        ):
            continue
        out.append(body[i])
    return bytes(out)


def _frame(dxl_id: int, payload: bytes, *, stuffed: bool = True) -> bytes:
    """Header, ID, LEN, ``payload`` (INST + params, stuffed unless told), CRC."""
    if not 0 <= dxl_id <= 0xFE:
        raise ValueError(f"servo ID {dxl_id} outside 0..254")
    body = HEADER + bytes((dxl_id, 0, 0)) + payload
    if stuffed:
        body = stuff(body)
    length = len(body) - 7 + 2
    if length > MAX_LEN + 64:
        raise ValueError(f"packet of {length} bytes exceeds the protocol's length")
    body = body[:5] + length.to_bytes(2, "little") + body[7:]
    return body + crc16(body).to_bytes(2, "little")


def instruction(dxl_id: int, inst: int, params: bytes = b"") -> bytes:
    """An instruction packet (stuffed)."""
    return _frame(dxl_id, bytes((inst,)) + params)


def status(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet (stuffed): ``error`` is the error byte (ResultError | ALERT)."""
    return _frame(dxl_id, bytes((STATUS, error)) + params)


# -- instructions ------------------------------------------------------------------------------


def ping(dxl_id: int) -> bytes:
    """Ping: the servo answers its model number (2 bytes) and firmware version (1 byte)."""
    return instruction(dxl_id, Inst.PING)


def read(dxl_id: int, address: int, length: int) -> bytes:
    """Read ``length`` bytes from ``address``."""
    return instruction(dxl_id, Inst.READ, u16(address) + u16(length))


def write(dxl_id: int, address: int, data: bytes) -> bytes:
    """Write ``data`` at ``address`` (the servo answers an empty status)."""
    return instruction(dxl_id, Inst.WRITE, u16(address) + bytes(data))


def reboot(dxl_id: int) -> bytes:
    """Reboot (clears a hardware error; RAM returns to its initial values)."""
    return instruction(dxl_id, Inst.REBOOT)


def sync_read(address: int, length: int, ids: Sequence[int], *, fast: bool = False) -> bytes:
    """Sync Read (or Fast Sync Read) of ``length`` bytes at ``address`` from ``ids``: one
    status per servo in ``ids`` order (Fast: one packet from 0xFE)."""
    inst = Inst.FAST_SYNC_READ if fast else Inst.SYNC_READ
    return instruction(BROADCAST_ID, inst, u16(address) + u16(length) + bytes(ids))


def sync_write(address: int, length: int, data: Mapping[int, bytes]) -> bytes:
    """Sync Write: servo ID -> ``length`` bytes at ``address``; nobody answers."""
    params = bytearray(u16(address) + u16(length))
    for dxl_id, value in data.items():
        if len(value) != length:
            raise ValueError(f"sync write of {length} bytes got {len(value)} for ID {dxl_id}")
        params.append(dxl_id)
        params += value
    return instruction(BROADCAST_ID, Inst.SYNC_WRITE, bytes(params))


def fast_sync_status(replies: Sequence[tuple[int, int, bytes]]) -> bytes:
    """The one reply to a Fast Sync Read: (ID, error, data) per servo, in request order. Not
    stuffed; each servo's CRC covers the packet from its start to that servo's last data byte
    (the last one is the packet's CRC)."""
    if not replies:
        raise ValueError("a fast sync status needs at least one servo")
    total = 8 + sum(len(d) + 4 for _, _, d in replies)
    out = bytearray(HEADER + bytes((BROADCAST_ID,)) + (total - 7).to_bytes(2, "little"))
    out.append(STATUS)
    crc = crc16(out)  # running: each entry's CRC continues it over the bytes since
    for dxl_id, error, data in replies:
        entry = bytes((error, dxl_id)) + data
        crc = crc16(entry, crc)
        tail = crc.to_bytes(2, "little")
        out += entry + tail
        crc = crc16(tail, crc)
    return bytes(out)


def parse_fast_sync(params: bytes, error: int, length: int) -> list[tuple[int, int, bytes]]:
    """The (ID, error, data) entries of a Fast Sync Read reply, from its parsed packet:
    ``error`` is the packet's error byte (the first servo's), ``params`` what follows it, each
    servo ``length`` bytes. ValueError if the sizes do not add up."""
    raw = bytes((error,)) + params
    step = length + 4
    # the last entry's CRC is the packet's own and is not part of params
    if (len(raw) + 2) % step:
        raise ValueError(f"fast sync reply of {len(raw) + 2} bytes is not a multiple of {step}")
    out = []
    for k in range(0, len(raw), step):
        out.append((raw[k + 1], raw[k], raw[k + 2 : k + 2 + length]))
    return out


def u16(value: int) -> bytes:
    return int(value).to_bytes(2, "little")


def u32(value: int) -> bytes:
    """A signed 32-bit control-table value as 4 little-endian bytes."""
    return int(value).to_bytes(4, "little", signed=True)


def signed(data: bytes) -> int:
    """A little-endian two's-complement control-table value."""
    return int.from_bytes(data, "little", signed=True)


# -- parsing -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Packet:
    """One parsed packet.

    Attributes:
        dxl_id: the servo ID (0xFE: broadcast).
        inst: the instruction (0x55 for a status).
        params: the parameters (unstuffed; a status's after its error byte).
        error: a status's error byte (0 for instructions).
        raw: the packet's bytes as on the wire.
    """

    dxl_id: int
    inst: int
    params: bytes
    error: int = 0
    raw: bytes = b""

    @property
    def is_status(self) -> bool:
        return self.inst == STATUS


class PacketReader:
    """Cuts a byte stream into packets: bytes before a header, bad lengths and bad CRCs are
    dropped and counted (the stream resynchronizes on the next header).

    Args:
        want: ``"status"`` (a host: only status packets are packets) or ``"instruction"``
            (a servo: only instruction packets).
    """

    def __init__(self, want: str = "status") -> None:
        if want not in ("status", "instruction"):
            raise ValueError(f"want must be status or instruction, not {want!r}")
        self.want_status = want == "status"
        self.buf = bytearray()
        self.junk_bytes = 0
        self.bad_crc = 0

    def feed(self, data: bytes) -> list[Packet]:
        """Add ``data``; every packet completed by it, in order."""
        self.buf += data
        out: list[Packet] = []
        buf = self.buf
        while True:
            start = _find_header(buf)
            if start < 0:
                # keep a possible header prefix at the end
                keep = _partial_header(buf)
                self.junk_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if start:
                self.junk_bytes += start
                del buf[:start]
            if len(buf) < 8:
                break
            length = buf[5] | buf[6] << 8
            inst = buf[7]
            ok_len = (4 if self.want_status else 3) <= length <= MAX_LEN
            ok_inst = (inst == STATUS) == self.want_status
            if not (ok_len and ok_inst and buf[4] <= 0xFE):
                self.junk_bytes += 1
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                break
            raw = bytes(buf[:total])
            if crc16(raw[:-2]) != (raw[-2] | raw[-1] << 8):
                self.bad_crc += 1
                self.junk_bytes += 1
                del buf[:1]
                continue
            del buf[:total]
            out.append(_decode(raw, self.want_status))
        return out

    def clear(self) -> None:
        """Drop what is buffered (a new transaction starts clean)."""
        self.junk_bytes += len(self.buf)
        self.buf.clear()


def _find_header(buf: bytearray) -> int:
    i = buf.find(HEADER)
    return i


def _partial_header(buf: bytearray) -> int:
    """How many bytes at the end of ``buf`` could begin a header."""
    for k in (3, 2, 1):
        if len(buf) >= k and bytes(buf[-k:]) == HEADER[:k]:
            return k
    return 0


def _decode(raw: bytes, is_status: bool) -> Packet:
    dxl_id = raw[4]
    fast = is_status and dxl_id == BROADCAST_ID
    body = raw[:-2] if fast else unstuff(raw[:-2])
    inst = body[7]
    if is_status:
        return Packet(dxl_id, inst, bytes(body[9:]), error=body[8], raw=raw)
    return Packet(dxl_id, inst, bytes(body[8:]), raw=raw)


def parse(data: bytes, want: str = "status") -> list[Packet]:
    """All packets in ``data`` (see :class:`PacketReader`)."""
    return PacketReader(want).feed(data)


def describe_error(error: int) -> str:
    """Words for a status error byte."""
    words = []
    code = error & 0x7F
    if code:
        try:
            words.append(ResultError(code).name.lower().replace("_", " ") + " error")
        except ValueError:
            words.append(f"error code {code}")
    if error & ALERT:
        words.append("hardware alert")
    return ", ".join(words) or "ok"
