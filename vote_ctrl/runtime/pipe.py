"""A message channel over a pair of pipe file descriptors (one per direction).

Writes block until the whole frame is in the pipe (the peer reads promptly; a frame is a few
hundred bytes). Reads never block unless asked to: :meth:`Channel.poll` takes whatever has
arrived, :meth:`Channel.recv` waits up to a timeout. End of file (the peer exited or closed its
end) raises :class:`ChannelClosed`; a malformed frame raises
:class:`~vote_ctrl.runtime.wire.WireError`.
"""

from __future__ import annotations

import contextlib
import os
import select
import time

from vote_ctrl.runtime.wire import FrameReader, Message

_READ_BYTES = 1 << 16


class ChannelClosed(EOFError):
    """The peer closed its end of the pipe (or exited)."""


class Channel:
    """Frames over ``read_fd`` / ``write_fd`` (both owned: :meth:`close` closes them)."""

    def __init__(self, read_fd: int, write_fd: int) -> None:
        self.read_fd = read_fd
        self.write_fd = write_fd
        os.set_blocking(read_fd, False)
        self._reader = FrameReader()
        self._inbox: list[Message] = []
        self._eof = False
        self.bytes_in = 0
        self.bytes_out = 0

    def send(self, frame: bytes) -> None:
        """Write one frame (``wire.encode``) entirely; ChannelClosed when the peer is gone."""
        view = memoryview(frame)
        try:
            while view:
                n = os.write(self.write_fd, view)
                view = view[n:]
                self.bytes_out += n
        except (BrokenPipeError, OSError) as exc:
            raise ChannelClosed(f"the peer closed the pipe ({exc})") from None

    def _read_available(self) -> None:
        while not self._eof:
            try:
                data = os.read(self.read_fd, _READ_BYTES)
            except BlockingIOError:
                return
            if not data:
                self._eof = True
                return
            self.bytes_in += len(data)
            self._inbox.extend(self._reader.feed(data))

    def poll(self) -> list[Message]:
        """Every message that has arrived (possibly none); never blocks. ChannelClosed once
        the peer is gone and nothing is left to read."""
        self._read_available()
        out, self._inbox = self._inbox, []
        if not out and self._eof:
            raise ChannelClosed("the peer closed the pipe")
        return out

    def recv(self, timeout_s: float | None) -> Message | None:
        """The next message, waiting up to ``timeout_s`` (None: for ever); None on time-out."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            self._read_available()
            if self._inbox:
                return self._inbox.pop(0)
            if self._eof:
                raise ChannelClosed("the peer closed the pipe")
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            if wait == 0.0:
                return None
            select.select([self.read_fd], [], [], wait)

    def close(self) -> None:
        for fd in (self.read_fd, self.write_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
