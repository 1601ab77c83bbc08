"""The emulated bus's wire: a pty pair, and the time bytes would take on a real bus.

The host opens the pty's slave end (:attr:`PtyWire.port`, or a symlink made at ``link``) like
a USB adapter; one thread reads the master end, cuts the stream into instruction packets
(:class:`~vote_ctrl.drivers.dynamixel.protocol.PacketReader`) and writes the replies back.

A pty moves bytes at memory speed whatever baud rate the host set, so the wire's time is
modelled (8N1: 10 bits per byte): a request occupies ``len x 10 / baud`` s from its arrival
(or from when the wire is free), each reply starts after the request's end (or the previous
reply's) plus the replying servo's Return Delay Time and takes its own wire time; a reply is
written when its last byte would arrive. The thread sleeps until shortly before (select's
timeout) and spins only the last :data:`SPIN_S`. A host whose pty speed differs from the bus's
(a known termios rate) is heard as noise: its bytes are dropped, as framing errors would be.
Injected noise (``garbage``) goes out while the wire is idle.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import select
import termios
import threading
import time
import traceback
import tty
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from vote_ctrl.drivers.dynamixel.protocol import Packet, PacketReader
from vote_ctrl.errors import VoteCtrlError

BITS_PER_BYTE = 10
"""8N1: a start bit, eight data bits, a stop bit."""
SPIN_S = 3e-4
"""The last stretch before a reply is due is spun, not slept (sleep overshoots), s."""
IDLE_S = 0.05
"""Longest sleep of the wire thread (it checks for close this often), s."""
GARBAGE_MAX_BYTES = 24
"""Longest burst of injected noise, bytes."""
_RATES: tuple[int, ...] = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000)
_RATES += (921600, 1000000, 1152000, 1500000, 2000000, 2500000, 3000000, 3500000, 4000000)
_TERMIOS_RATE = {getattr(termios, f"B{r}"): r for r in _RATES if hasattr(termios, f"B{r}")}

OnPacket = Callable[[Packet, float], Sequence[tuple[float, bytes]]]
"""``on_packet(packet, end_s)``: the replies, (delay s before it starts, bytes) each, in wire
order, to a request whose last byte is on the wire at ``end_s`` (monotonic s)."""


class PortLinkError(VoteCtrlError):
    """The link to the pty cannot be made (a file that is not a symlink is in the way)."""


@dataclass
class DxlStats:
    """Counters of one emulator run."""

    packets: int = 0
    """Instruction packets received (good CRC)."""
    replies: int = 0
    """Status packets written."""
    bad_crc: int = 0
    junk_bytes: int = 0
    """Received bytes that were no packet (before a header, bad CRC, bad length)."""
    bytes_in: int = 0
    bytes_out: int = 0
    garbage_sent: int = 0
    """Bursts of injected noise."""
    garbage_bytes: int = 0
    baud_mismatch_bytes: int = 0
    """Bytes from a host at another baud rate (dropped)."""
    overflow_bytes: int = 0
    """Reply bytes the pty would not take (nobody reading)."""
    ignored_silent: int = 0
    """Packets a silenced servo ignored."""
    dropped: int = 0
    """Packets lost to the ``drop`` fault."""
    error_replies: int = 0
    """Replies with an error code (Access, Data Range, ...)."""
    internal_errors: int = 0
    """Packets the emulator failed on (a bug; the traceback went to stderr)."""


class PtyWire:
    """The pty and its wire thread.

    Args:
        baud: the bus's rate, bit/s (the wire time; a host's pty at another known rate is
            noise).
        on_packet: answers a packet (see :data:`OnPacket`), on the wire thread.
        stats: the counters to update.
        link: make a symlink here to the pty's slave (an existing symlink is replaced, any
            other file refused); removed at close.
        record_path: write every chunk seen and sent here (``time_s rx|tx|noise hex`` lines).
        wire_time: model the wire's time (False: replies at once).
        garbage_rate: bursts of noise per second now (called on the wire thread).
        seed: the noise's random seed.
    """

    def __init__(
        self,
        baud: int,
        on_packet: OnPacket,
        stats: DxlStats,
        *,
        link: str | Path | None = None,
        record_path: Path | None = None,
        wire_time: bool = True,
        garbage_rate: Callable[[], float] = lambda: 0.0,
        seed: int = 0,
    ) -> None:
        self.baud = baud
        self.byte_s = BITS_PER_BYTE / baud if wire_time else 0.0
        self._on_packet = on_packet
        self.stats = stats
        self._garbage_rate = garbage_rate
        self._rng = random.Random(seed)
        self.master, self._slave = os.openpty()
        # raw before any client opens it: a fresh pty echoes and cooks what it is sent
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.pty_path = os.ttyname(self._slave)
        self.link = _make_link(Path(link), self.pty_path) if link is not None else None
        self.port = str(self.link) if self.link is not None else self.pty_path
        """What a client opens."""
        self._reader = PacketReader(want="instruction")
        self._busy_until = 0.0
        self._t0 = time.monotonic()
        self._record: TextIO | None = open(record_path, "w") if record_path else None  # noqa: SIM115
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dxl-wire", daemon=True)
        self._thread.start()

    # -- the thread -----------------------------------------------------------------------------

    def _run(self) -> None:
        pending: deque[tuple[float, bytes]] = deque()
        next_noise = math.inf
        while not self._stop.is_set():
            now = time.monotonic()
            while pending and pending[0][0] <= now:
                self._write(pending.popleft()[1], "tx")
                self.stats.replies += 1
                now = time.monotonic()
            rate = self._garbage_rate()
            if rate <= 0.0:
                next_noise = math.inf
            elif next_noise == math.inf:
                next_noise = now + self._rng.expovariate(rate)
            elif now >= next_noise and not pending and self._busy_until <= now:
                self._send_noise(now)
                next_noise = now + self._rng.expovariate(rate)
            if pending:
                wait = pending[0][0] - now
                last = len(pending) == 1
                if last and wait <= SPIN_S:
                    due = pending[0][0]
                    while time.monotonic() < due:
                        pass
                    continue
                timeout = wait - SPIN_S if last else wait
            else:
                timeout = IDLE_S
                if next_noise < math.inf:
                    timeout = min(timeout, max(next_noise, self._busy_until) - now)
            try:
                ready, _, _ = select.select([self.master], [], [], max(timeout, 0.0))
            except (OSError, ValueError):
                return
            if ready:
                self._receive(pending)

    def _receive(self, pending: deque[tuple[float, bytes]]) -> None:
        try:
            data = os.read(self.master, 65536)
        except BlockingIOError:
            return
        except OSError:  # no client has the slave open (cannot happen while we hold it)
            time.sleep(0.01)
            return
        t_rx = time.monotonic()
        st = self.stats
        st.bytes_in += len(data)
        self._log("rx", data, t_rx)
        host = self._host_rate()
        if host is not None and host != self.baud:
            st.baud_mismatch_bytes += len(data)
            return
        packets = self._reader.feed(data)
        st.junk_bytes = self._reader.junk_bytes
        st.bad_crc = self._reader.bad_crc
        for p in packets:
            st.packets += 1
            end = max(t_rx, self._busy_until) + len(p.raw) * self.byte_s
            t = end
            try:
                replies = self._on_packet(p, end)
            except Exception:  # a bug must not silence the whole bus: say it, go on
                st.internal_errors += 1
                traceback.print_exc()
                replies = ()
            for delay_s, reply in replies:
                t += delay_s
                t += len(reply) * self.byte_s
                pending.append((t, reply))
            self._busy_until = t

    def _host_rate(self) -> int | None:
        """The baud rate the host set on the pty (None: unknown, e.g. a custom rate)."""
        try:
            return _TERMIOS_RATE.get(termios.tcgetattr(self.master)[5])
        except termios.error:
            return None

    def _send_noise(self, now: float) -> None:
        n = self._rng.randint(1, GARBAGE_MAX_BYTES)
        noise = self._rng.randbytes(n)
        self._busy_until = max(now, self._busy_until) + n * self.byte_s
        self.stats.garbage_sent += 1
        self.stats.garbage_bytes += n
        self._write(noise, "noise")

    def _write(self, data: bytes, what: str) -> None:
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        except OSError:
            return
        self.stats.bytes_out += n
        self.stats.overflow_bytes += len(data) - n
        self._log(what, data, time.monotonic())

    def _log(self, what: str, data: bytes, t: float) -> None:
        if self._record is not None:
            self._record.write(f"{t - self._t0:.6f} {what} {data.hex()}\n")

    # -- life cycle ---------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the thread, remove the link, close the pty. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self.link is not None and self.link.is_symlink():
            with contextlib.suppress(OSError):
                if os.readlink(self.link) == self.pty_path:
                    self.link.unlink()
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self._record is not None:
            self._record.close()
            self._record = None


def _make_link(link: Path, target: str) -> Path:
    if link.is_symlink():
        link.unlink()
    elif link.exists():
        raise PortLinkError(f"--port {link}: exists and is not a symlink; not replacing it")
    link.symlink_to(target)
    return link
