"""The host's end of a DYNAMIXEL bus: a serial port (pyserial), packets out, status packets in.

Half duplex: one transaction at a time (the caller serializes). Every send first drops what
the input holds (a late reply of an earlier transaction must not be taken for this one's).
Receiving waits for the status packets of the given IDs until a deadline and returns those
that came; bytes that are no packet (noise, a cut packet, a bad CRC) are skipped and counted.
"""

from __future__ import annotations

import os
import select
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import serial

from vote_ctrl.drivers.base import DriverError
from vote_ctrl.drivers.dynamixel.buslog import BusLog
from vote_ctrl.drivers.dynamixel.protocol import BROADCAST_ID, Packet, PacketReader


@dataclass
class PortStats:
    """Counters of one port."""

    tx_packets: int = 0
    tx_bytes: int = 0
    rx_packets: int = 0
    rx_bytes: int = 0
    junk_bytes: int = 0
    bad_crc: int = 0
    timeouts: int = 0
    """Receives that ended at their deadline with a reply missing."""


class DxlPort:
    """A serial port carrying Protocol 2.0 at ``baud`` bit/s (8N1).

    Args:
        path: the device (``/dev/ttyUSB0``, an emulator's pty or its link).
        baud: bit rate, bit/s.
        record_path: the bus log (None: not recorded).
    """

    def __init__(self, path: str, baud: int, *, record_path: Path | None = None) -> None:
        self.path = path
        self.baud = baud
        try:
            self.serial = serial.Serial(path, baud, bytesize=8, parity="N", stopbits=1, timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverError(f"cannot open the DYNAMIXEL port {path}: {exc}") from None
        self._fd = self.serial.fileno()
        self.log = BusLog(record_path) if record_path is not None else None
        self.reader = PacketReader("status")
        self.stats = PortStats()

    @property
    def label(self) -> str:
        return f"{self.path} at {self.baud / 1e6:g} Mbit/s"

    def send(self, *packets: bytes) -> None:
        """Write instruction packets back to back in one write (the input is flushed first):
        a servo tick's writes and its read request cost one system call."""
        ser = self.serial
        stale = self._drain()
        if stale:
            self.stats.junk_bytes += len(stale)
            if self.log is not None:
                self.log.write("rx", stale)
        self.reader.clear()
        data = b"".join(packets)
        try:
            ser.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DriverError(f"writing to {self.path} failed: {exc}") from None
        self.stats.tx_packets += len(packets)
        self.stats.tx_bytes += len(data)
        if self.log is not None:
            for packet in packets:
                self.log.write("tx", packet)

    def _drain(self) -> bytes:
        """What the input holds now (nothing waits)."""
        out = b""
        while select.select([self._fd], [], [], 0)[0]:
            chunk = os.read(self._fd, 4096)
            if not chunk:
                break
            out += chunk
        return out

    def receive(
        self, ids: Sequence[int], timeout_s: float, *, reply_bytes: int = 0
    ) -> dict[int, Packet]:
        """The status packets of ``ids`` that arrive within ``timeout_s`` (a Fast Sync Read's
        one reply: ``ids = [0xFE]``); ``reply_bytes``: how many bytes are expected in all (lets
        the read return the moment they are in)."""
        want = set(ids)
        got: dict[int, Packet] = {}
        deadline = time.monotonic() + timeout_s
        expected = max(reply_bytes, 11 * len(want))
        received = 0
        junk0, crc0 = self.reader.junk_bytes, self.reader.bad_crc
        while want - got.keys():
            left = deadline - time.monotonic()
            if left <= 0:
                self.stats.timeouts += 1
                break
            # select + os.read: pyserial's timeout setter reconfigures the port (termios) on
            # every change, a cost per read the servo tick cannot afford
            try:
                if not select.select([self._fd], [], [], left)[0]:
                    continue
                chunk = os.read(self._fd, max(1, expected - received))
            except OSError as exc:
                raise DriverError(f"reading from {self.path} failed: {exc}") from None
            if not chunk:
                continue
            received += len(chunk)
            self.stats.rx_bytes += len(chunk)
            if self.log is not None:
                self.log.write("rx", chunk)
            for packet in self.reader.feed(chunk):
                if packet.dxl_id in want:
                    got[packet.dxl_id] = packet
                    self.stats.rx_packets += 1
            if received >= expected and want - got.keys():
                expected = received + 11  # noise took some of the budget: read on
        self.stats.junk_bytes += self.reader.junk_bytes - junk0
        self.stats.bad_crc += self.reader.bad_crc - crc0
        return got

    def transact(self, packet: bytes, timeout_s: float, *, reply_bytes: int = 0) -> Packet | None:
        """Send a unicast instruction and return its status (None: no reply in time)."""
        dxl_id = packet[4]
        self.send(packet)
        if dxl_id == BROADCAST_ID:
            return None
        return self.receive([dxl_id], timeout_s, reply_bytes=reply_bytes).get(dxl_id)

    def close(self) -> None:
        """Release the port and the log. Idempotent."""
        if self.serial.is_open:
            self.serial.close()
        if self.log is not None:
            self.log.close()


def latency_timer_ms(path: str) -> int | None:
    """The FTDI latency timer (ms) of a ``/dev/ttyUSBn`` adapter, None where there is none (a
    pty, another kind of adapter): 16 ms by default, which batches every reply."""
    name = Path(path).resolve().name
    node = Path("/sys/bus/usb-serial/devices") / name / "latency_timer"
    try:
        return int(node.read_text().strip())
    except (OSError, ValueError):
        return None
