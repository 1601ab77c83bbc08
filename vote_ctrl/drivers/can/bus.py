"""The bus adapter: one python-can bus, received through a Notifier, recorded as candump.

:class:`CanBus` opens any interface python-can supports (socketcan, virtual, udp_multicast,
pcan, slcan, ...) from the ``[can]`` section (:class:`~.settings.CanConfig`) and hands
every received frame to one handler on the Notifier's thread. What it guarantees to that
handler:

- **Its own frames never come back.** udp_multicast delivers a bus's own frames to itself even
  with ``receive_own_messages=False`` (docs/can-protocols.md, 'Bus rules'), stamped anew on
  receipt; on that interface every sent (id, data) is remembered (a multiset) and the first
  received frame equal to one remembered is dropped as its echo and counted (``echoes``). The
  arms' protocols send host and arm frames on different ids or with different payloads
  (PiPER's firmware query 0x4AF: the request differs from the answer), so an echo is never
  mistaken for a peer's frame. Frames flagged ``is_rx = False`` (local loopback) are dropped too.
- **Error frames are not data.** Error frames are counted (``error_frames``); a bus-off
  (SocketCAN error class ``CAN_ERR_BUSOFF``), a bus state of ERROR (interfaces that report it)
  or ``send_failures_to_fault`` consecutive failed sends mark the bus off
  (:attr:`CanBus.bus_off`, with a reason); the driver turns that into an e-stop.
- **Everything is recorded** when a record path is given: both directions, absolute
  timestamps and FD flags, in candump ``.log`` format (``can.Logger`` picks the format from
  the suffix; ``R``/``T`` mark received/sent frames).

Frames are standard 11-bit ids (``is_extended_id=False``). With ``fd = true`` frames go out as
CAN FD with bit-rate switching; payloads stay 8 bytes (the arms' protocols are classic-sized).
On udp_multicast a channel that is not an IP address names a bus: it maps to the IPv4
administratively scoped group ``239.x.y.z`` given by the first three bytes of its SHA-256 and a
port from the next two, so two processes given the same name meet, and two names do not hear
each other.
"""

from __future__ import annotations

import contextlib
import hashlib
import ipaddress
import queue
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from vote_ctrl.drivers.can.frames import Frame
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.errors import VoteCtrlError

CAN_ERR_BUSOFF = 0x00000040
"""SocketCAN error class bit of a bus-off (linux/can/error.h)."""
CAN_ERR_CRTL = 0x00000004
"""SocketCAN error class bit of a controller problem (error passive / warning in data[1])."""
_ECHO_MEMORY = 8192
"""Distinct sent frames awaiting their echo before the memory is cleared (lost echoes)."""

Handler = Callable[[float, int, bytes], None]
"""Receives (the frame's timestamp, wall-clock epoch s; arbitration id; data) on the Notifier
thread."""


class BusError(VoteCtrlError):
    """The CAN bus cannot be opened or used (a bad interface or channel, a missing driver)."""


def _write_record(writer: can.Listener, messages: queue.SimpleQueue[can.Message | None]) -> None:
    """Write queued messages until the None that ends the record, then close the file."""
    try:
        while (msg := messages.get()) is not None:
            writer.on_message_received(msg)
    finally:
        writer.stop()


def multicast_group(channel: str) -> str:
    """The udp_multicast group of ``channel``: the channel itself when it is an IP address,
    else a ``239.x.y.z`` group derived from its name (see the module docstring)."""
    try:
        ipaddress.ip_address(channel)
        return channel
    except ValueError:
        digest = hashlib.sha256(channel.encode()).digest()
        return f"239.{digest[0]}.{digest[1]}.{max(1, digest[2])}"


UDP_RECEIVE_BUFFER_BYTES = 4 << 20
"""Receive buffer asked for on udp_multicast: the 208 KiB default holds about 250 frames, so a
process stalled for 30 ms at 8,000 frames/s drops frames; 4 MiB holds several seconds' worth
(the kernel caps it at net.core.rmem_max)."""


def _enlarge_udp_buffer(bus: can.BusABC) -> int | None:
    """Enlarge a udp_multicast bus's receive buffer (python-can exposes no option: its socket
    is reached through the bus's internals, best effort); the size granted, None if unknown."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if not isinstance(sock, socket.socket):
        return None
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER_BYTES)
    try:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return None


UDP_PORT = 43113
"""python-can's udp_multicast port, used for channels given as an address."""


def multicast_port(channel: str) -> int:
    """The UDP port of ``channel``: python-can's default for an address, else one derived from
    the name (43200..45199). Linux delivers a group's datagrams to every socket bound to the
    port that joined any group (IP_MULTICAST_ALL), so two named buses must not share a port."""
    try:
        ipaddress.ip_address(channel)
        return UDP_PORT
    except ValueError:
        digest = hashlib.sha256(channel.encode()).digest()
        return 43200 + int.from_bytes(digest[3:5], "big") % 2000


def bus_kwargs(cfg: CanConfig) -> dict[str, Any]:
    """The ``can.Bus`` keyword arguments of ``cfg``: only those each interface understands."""
    kw: dict[str, Any] = {"interface": cfg.interface, "receive_own_messages": False}
    if cfg.interface == "udp_multicast":
        kw["channel"] = multicast_group(cfg.channel)
        kw["port"] = multicast_port(cfg.channel)
        kw["fd"] = True  # carries classic and FD frames alike
    elif cfg.interface == "virtual":
        kw["channel"] = cfg.channel
    elif cfg.interface == "socketcan":
        kw["channel"] = cfg.channel
        kw["fd"] = cfg.fd  # bit timing is the link's (ip link), not the socket's
    else:
        kw["channel"] = cfg.channel
        kw["bitrate"] = cfg.bitrate
        if cfg.fd:
            kw["fd"] = True
            kw["data_bitrate"] = cfg.data_bitrate
    return kw


class CanBus:
    """One open bus: send frames, receive them through ``handler`` on the Notifier thread.

    Args:
        cfg: the ``[can]`` section (interface, channel, FD).
        handler: called for every received data frame that is not an echo of ours.
        record_path: candump ``.log`` file receiving both directions (None: no record).
        send_failures_to_fault: consecutive failed sends that mark the bus off.
        name: who owns the bus (for messages), e.g. ``"driver"``, ``"emulator"``.

    Raises:
        BusError: the interface or channel cannot be opened (message names both).
    """

    def __init__(
        self,
        cfg: CanConfig,
        handler: Handler,
        *,
        record_path: Path | None = None,
        send_failures_to_fault: int = 20,
        name: str = "driver",
    ) -> None:
        self.cfg = cfg
        self.name = name
        self._handler = handler
        self._lock = threading.Lock()
        self._echoes = cfg.interface == "udp_multicast"
        self._sent: Counter[tuple[int, bytes]] = Counter()
        self._send_failures = 0
        self._send_failures_to_fault = send_failures_to_fault
        self.frames_sent = 0
        self.frames_received = 0
        self.echoes = 0
        self.error_frames = 0
        self.foreign_frames = 0
        self.send_errors = 0
        self.bus_off_reason: str | None = None
        self.receive_buffer_bytes: int | None = None
        self.last_send_error: str | None = None
        try:
            self._bus = can.Bus(**bus_kwargs(cfg))
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
            raise BusError(
                f"cannot open CAN interface {cfg.interface!r} channel {cfg.channel!r}: {exc}"
            ) from exc
        if cfg.interface == "udp_multicast":
            self.receive_buffer_bytes = _enlarge_udp_buffer(self._bus)
        # The record is written on a thread of its own: a send on the servo path only queues
        # the message (no file I/O there).
        self._record_q: queue.SimpleQueue[can.Message | None] | None = None
        self._recorder: threading.Thread | None = None
        if record_path is not None:
            record_path.parent.mkdir(parents=True, exist_ok=True)
            writer = can.Logger(str(record_path))
            self._record_q = queue.SimpleQueue()
            self._recorder = threading.Thread(
                target=_write_record, args=(writer, self._record_q), name="can-record", daemon=True
            )
            self._recorder.start()
        self.record_path = record_path
        self._notifier = can.Notifier(self._bus, [self._on_message], timeout=0.05)
        self._closed = False

    @property
    def label(self) -> str:
        """``interface:channel`` for messages."""
        return f"{self.cfg.interface}:{self.cfg.channel}"

    @property
    def bus_off(self) -> bool:
        """The bus went off (error frames, bus state, or repeated send failures)."""
        return self.bus_off_reason is not None

    # -- sending ------------------------------------------------------------------------------

    def message(self, frame: Frame) -> can.Message:
        """The python-can message of ``frame`` (standard id; FD with BRS when configured)."""
        return can.Message(
            arbitration_id=frame.arbitration_id,
            data=frame.data,
            is_extended_id=False,
            is_fd=self.cfg.fd,
            bitrate_switch=self.cfg.fd,
            channel=self.cfg.channel,
        )

    def send(self, frame: Frame) -> bool:
        """Send one frame; False (counted, never raised) when the interface refuses it."""
        msg = self.message(frame)
        msg.timestamp = time.time()
        msg.is_rx = False
        if self._echoes:
            key = (frame.arbitration_id, bytes(frame.data))
            with self._lock:
                if len(self._sent) > _ECHO_MEMORY:
                    self._sent.clear()  # echoes lost on the way (UDP): start afresh
                self._sent[key] += 1
        try:
            self._bus.send(msg, timeout=0.01)
        except (can.CanError, OSError, ValueError) as exc:
            self.send_errors += 1
            self._send_failures += 1
            self.last_send_error = str(exc)
            if self._send_failures >= self._send_failures_to_fault and not self.bus_off:
                self.bus_off_reason = (
                    f"{self._send_failures} consecutive sends failed on {self.label} (last: {exc})"
                )
            return False
        self._send_failures = 0
        self.frames_sent += 1
        self._record(msg)
        return True

    def send_error_frame(self, error_class: int) -> bool:
        """Send an error frame of SocketCAN ``error_class`` (emulators: what a host's
        controller reports on a real bus, e.g. :data:`CAN_ERR_BUSOFF`)."""
        msg = can.Message(
            arbitration_id=error_class, is_error_frame=True, is_extended_id=False, data=bytes(8)
        )
        try:
            self._bus.send(msg, timeout=0.01)
        except (can.CanError, OSError, ValueError):
            return False
        return True

    def send_all(self, frames: list[Frame] | tuple[Frame, ...]) -> int:
        """Send frames in order; the number sent."""
        return sum(self.send(f) for f in frames)

    # -- receiving ----------------------------------------------------------------------------

    def _on_message(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.error_frames += 1
            self._record(msg)
            if msg.arbitration_id & CAN_ERR_BUSOFF and not self.bus_off:
                self.bus_off_reason = f"bus-off reported on {self.label}"
            return
        if not msg.is_rx:
            self.echoes += 1
            return
        if self._echoes:
            key = (msg.arbitration_id, bytes(msg.data))
            with self._lock:
                if self._sent[key] > 0:
                    self._sent[key] -= 1
                    if self._sent[key] == 0:
                        del self._sent[key]
                    self.echoes += 1
                    return
        self._record(msg)
        if msg.is_extended_id or msg.is_remote_frame:
            self.foreign_frames += 1  # neither protocol uses them
            return
        self.frames_received += 1
        # The message's own stamp (the kernel's receive time on SocketCAN, the send time on
        # virtual and udp_multicast): the time the frame was on the wire, not the moment this
        # thread got to it.
        stamp = msg.timestamp if msg.timestamp else time.time()
        self._handler(stamp, msg.arbitration_id, bytes(msg.data))

    def _record(self, msg: can.Message) -> None:
        if self._record_q is not None:
            self._record_q.put(msg)

    def check_state(self) -> None:
        """Poll the interface's bus state where it reports one (pcan, kvaser, ...)."""
        try:
            state = self._bus.state
        except (NotImplementedError, AttributeError, can.CanError):
            return
        if state == can.BusState.ERROR and not self.bus_off:
            self.bus_off_reason = f"bus state ERROR on {self.label}"

    def stats(self) -> dict[str, int]:
        """Frame counters (JSON-ready)."""
        return {
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "echoes_ignored": self.echoes,
            "error_frames": self.error_frames,
            "foreign_frames": self.foreign_frames,
            "send_errors": self.send_errors,
        }

    def close(self) -> None:
        """Stop receiving, flush the record, release the interface. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._notifier.stop(timeout=1.0)
        if self._record_q is not None and self._recorder is not None:
            self._record_q.put(None)  # after every frame queued so far
            self._recorder.join(timeout=5.0)
            self._record_q = None
        self._bus.shutdown()

    def __enter__(self) -> CanBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
