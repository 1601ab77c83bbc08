"""The servos' answers to instruction packets: who executes, who replies, and with what.

A servo listens when its Baud Rate register is the bus's rate (and no fault silences it). A
unicast packet runs on the servo of that ID and, silently, on every servo whose Secondary ID it
is (never an EEPROM write there); only the primary replies. Broadcast packets (ID 0xFE) run on
every servo; only Ping, the Sync and Bulk Reads and their Fast forms are answered. Status
Return Level: 0 answers Ping only, 1 adds the reads, 2 everything. Sync and Bulk Read replies
come one per servo in the request's order; Fast Sync / Fast Bulk Read answer one packet from
0xFE (firmware 45 and later). A bad parameter length gets Data Length Error, an unknown
instruction Instruction Error.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from vote_ctrl.drivers.dynamixel.protocol import (
    BROADCAST_ID,
    HEADER,
    STATUS,
    Inst,
    Packet,
    ResultError,
    crc16,
    fast_sync_status,
    status,
)
from vote_ctrl.emulate.dynamixel.servo import Servo

FAST_FIRMWARE = 45
"""The first firmware version with Fast Sync Read."""
READS = (Inst.READ, Inst.SYNC_READ, Inst.FAST_SYNC_READ, Inst.BULK_READ, Inst.FAST_BULK_READ)
"""The instructions that read the table (a Status Return Level of 1 still answers them)."""
_RESET_KEEP = (0xFF, 0x01, 0x02)


@dataclass(frozen=True)
class Reply:
    """One status packet: ``data`` goes on the wire ``delay_s`` after the wire is free (the
    replying servo's Return Delay Time)."""

    dxl_id: int
    data: bytes
    delay_s: float


class ServoChain:
    """The servos on one bus.

    Args:
        servos: the servos, in bus order.
        baud_code: the bus's Baud Rate code (servos set otherwise hear nothing).
        silent: ``silent(dxl_id)`` is true for a servo that neither answers nor executes
            (an injected fault); called with the servo's power-up ID.
    """

    def __init__(
        self,
        servos: Sequence[Servo],
        baud_code: int,
        silent: Callable[[int], bool] = lambda dxl_id: False,
    ) -> None:
        self.servos = tuple(servos)
        self.baud_code = baud_code
        self.silent = silent
        self.ignored_silent = 0
        """Packets a silenced servo would have executed."""
        self.errors = 0
        """Replies that carried an error code (not counting Alert)."""

    def _listening(self) -> list[Servo]:
        out = []
        for s in self.servos:
            if s.baud_code != self.baud_code:
                continue
            if self.silent(s.spec.dxl_id):
                self.ignored_silent += 1
                continue
            out.append(s)
        return out

    def handle(self, p: Packet, now_s: float) -> list[Reply]:
        """Execute ``p`` (arrived at ``now_s``, s); the replies in wire order."""
        servos = self._listening()
        if p.dxl_id == BROADCAST_ID:
            return self._broadcast(p, servos, now_s)
        primary = next((s for s in servos if s.dxl_id == p.dxl_id), None)
        shadows = [s for s in servos if s.secondary_id == p.dxl_id and s is not primary]
        for s in (primary, *shadows):
            if s is not None:
                s.heard(now_s)
        for s in shadows:
            self._unicast(s, p, secondary=True)
        if primary is None:
            return []
        code, params = self._unicast(primary, p, secondary=False)
        if p.inst != Inst.PING:
            level = primary.status_return_level
            if level == 0 or (level == 1 and p.inst not in READS):
                return []
        return [self._status(primary, code, params)]

    def _status(self, s: Servo, code: int, params: bytes = b"") -> Reply:
        if code:
            self.errors += 1
        packet = status_packet(s.dxl_id, s.error_byte(code), params)
        return Reply(s.dxl_id, packet, s.return_delay_s)

    def _unicast(self, s: Servo, p: Packet, *, secondary: bool) -> tuple[int, bytes]:
        """Run ``p`` on ``s``: (result, status params)."""
        prm = p.params
        inst = p.inst
        if inst == Inst.PING:
            return ResultError.NONE, bytes(s.table[0:2]) + bytes((s.firmware,))
        if inst == Inst.READ:
            if len(prm) != 4:
                return ResultError.DATA_LENGTH, b""
            return s.read_bytes(_u16(prm, 0), _u16(prm, 2))
        if inst in (Inst.WRITE, Inst.REG_WRITE):
            if len(prm) < 3:
                return ResultError.DATA_LENGTH, b""
            if inst == Inst.REG_WRITE:
                return (ResultError.ACCESS if secondary else s.register(_u16(prm, 0), prm[2:])), b""
            return s.write_bytes(_u16(prm, 0), prm[2:], secondary=secondary), b""
        if inst == Inst.ACTION:
            return s.action(), b""
        if inst == Inst.REBOOT:
            s.reboot()
            return ResultError.NONE, b""
        if inst == Inst.FACTORY_RESET:
            keep = prm[0] if len(prm) == 1 else -1
            if keep not in _RESET_KEEP:
                return ResultError.DATA_RANGE, b""
            if not secondary:
                s.factory_reset(keep)
            return ResultError.NONE, b""
        if inst == Inst.CLEAR:
            return ResultError.NONE, b""
        return ResultError.INSTRUCTION, b""

    # -- broadcast ------------------------------------------------------------------------------

    def _broadcast(self, p: Packet, servos: list[Servo], now_s: float) -> list[Reply]:
        inst, prm = p.inst, p.params
        if inst in (Inst.SYNC_READ, Inst.FAST_SYNC_READ):
            if len(prm) < 5:
                return []
            address, length = _u16(prm, 0), _u16(prm, 2)
            return self._reads(
                [(i, address, length) for i in prm[4:]], servos, now_s, inst == Inst.FAST_SYNC_READ
            )
        if inst in (Inst.BULK_READ, Inst.FAST_BULK_READ):
            if not prm or len(prm) % 5:
                return []
            items = [(prm[k], _u16(prm, k + 1), _u16(prm, k + 3)) for k in range(0, len(prm), 5)]
            return self._reads(items, servos, now_s, inst == Inst.FAST_BULK_READ)
        if inst == Inst.SYNC_WRITE:
            if len(prm) < 4:
                return []
            address, length = _u16(prm, 0), _u16(prm, 2)
            step = length + 1
            body = prm[4:]
            if length < 1 or len(body) % step:
                return []
            for k in range(0, len(body), step):
                self._write_to(body[k], address, body[k + 1 : k + step], servos, now_s)
            return []
        if inst == Inst.BULK_WRITE:
            k = 0
            while k + 5 <= len(prm):
                length = _u16(prm, k + 3)
                if length < 1 or k + 5 + length > len(prm):
                    break
                self._write_to(prm[k], _u16(prm, k + 1), prm[k + 5 : k + 5 + length], servos, now_s)
                k += 5 + length
            return []
        if inst == Inst.FACTORY_RESET and prm[:1] == b"\xff":
            return []  # a broadcast reset of everything is refused
        replies = []
        for s in servos:
            s.heard(now_s)
            code, params = self._unicast(s, p, secondary=False)
            if inst == Inst.PING:
                replies.append(self._status(s, code, params))
        replies.sort(key=lambda r: r.dxl_id)
        return replies

    def _write_to(
        self, dxl_id: int, address: int, data: bytes, servos: list[Servo], now_s: float
    ) -> None:
        """One servo's part of a Sync or Bulk Write (its primary and its shadows)."""
        for s in servos:
            if s.dxl_id == dxl_id:
                s.heard(now_s)
                s.write_bytes(address, data)
            elif s.secondary_id == dxl_id:
                s.heard(now_s)
                s.write_bytes(address, data, secondary=True)

    def _reads(
        self, items: list[tuple[int, int, int]], servos: list[Servo], now_s: float, fast: bool
    ) -> list[Reply]:
        """Sync / Bulk Read of (ID, address, length): one status per servo present, in the
        request's order (Fast: one packet from 0xFE)."""
        by_id = {s.dxl_id: s for s in servos}
        for s in servos:  # shadows hear their master's slot too
            if s.secondary_id is not None and any(s.secondary_id == i for i, _, _ in items):
                s.heard(now_s)
        found: list[tuple[Servo, int, bytes]] = []
        for dxl_id, address, length in items:
            servo = by_id.get(dxl_id)
            if servo is None:
                continue
            servo.heard(now_s)
            if servo.status_return_level == 0 or (fast and servo.firmware < FAST_FIRMWARE):
                continue
            code, data = servo.read_bytes(address, length)
            if fast and code:
                data = bytes(length)  # keeps every entry of the one packet the same size
            found.append((servo, code, data))
        if not found:
            return []
        if fast:
            entries = [(s.dxl_id, s.error_byte(code), data) for s, code, data in found]
            self.errors += sum(1 for _, code, _ in found if code)
            return [Reply(BROADCAST_ID, fast_sync_status(entries), found[0][0].return_delay_s)]
        return [self._status(s, code, data) for s, code, data in found]


def status_packet(dxl_id: int, error: int, params: bytes) -> bytes:
    """:func:`~vote_ctrl.drivers.dynamixel.protocol.status`, quicker when nothing needs
    stuffing (the common case: the wire thread builds every reply)."""
    n = len(params) + 4
    body = HEADER + bytes((dxl_id, n & 0xFF, n >> 8, STATUS, error)) + params
    if b"\xff\xff\xfd" in body[4:]:
        return status(dxl_id, error, params)
    return body + crc16(body).to_bytes(2, "little")


def _u16(data: bytes, k: int) -> int:
    return data[k] | data[k + 1] << 8
