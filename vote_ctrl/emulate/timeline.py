"""The emulated bus's time: frames occupy the wire one at a time, at the configured bit rate.

python-can's virtual and udp_multicast buses deliver a frame in microseconds whatever its
length; a real 1 Mbit/s bus takes 111 us per 8-byte frame. :class:`WireTimeline` books every
frame the emulator sees or sends onto one timeline (first ready, first on the wire), so a
reply leaves no earlier than the wire allows after the command that asked for it and after
every frame already booked; :class:`FrameSender` sends booked frames at their time on a
thread of its own. Times are wall-clock epoch seconds (python-can message timestamps).
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable

from vote_ctrl.drivers.can.airtime import frame_time_s
from vote_ctrl.drivers.can.frames import Frame
from vote_ctrl.drivers.can.settings import CanConfig

TURNAROUND_S = 20e-6
"""A motor controller's time from the end of a command to the start of its reply, s."""


class WireTimeline:
    """One bus's occupancy (thread-safe)."""

    def __init__(self, cfg: CanConfig) -> None:
        self._cfg = cfg
        self._busy_until = 0.0
        self._lock = threading.Lock()

    def frame_time_s(self, n_bytes: int) -> float:
        """Seconds one frame of ``n_bytes`` takes on this bus."""
        c = self._cfg
        return frame_time_s(n_bytes, c.bitrate, fd=c.fd, data_bitrate=c.data_bitrate)

    def arrive(self, t_rx: float, n_bytes: int) -> float:
        """Book a frame received at ``t_rx``; the time its last bit is on the wire."""
        with self._lock:
            end = max(t_rx, self._busy_until + self.frame_time_s(n_bytes))
            self._busy_until = end
            return end

    def book(self, ready_s: float, n_bytes: int) -> float:
        """Book a frame ready to go at ``ready_s``; the time its last bit is on the wire."""
        with self._lock:
            end = max(ready_s, self._busy_until) + self.frame_time_s(n_bytes)
            self._busy_until = end
            return end


class FrameSender:
    """Sends frames at their booked times (a heap and a thread)."""

    def __init__(self, send: Callable[[Frame], object]) -> None:
        self._send = send
        self._heap: list[tuple[float, int, Frame]] = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="emulator-sender", daemon=True)
        self._thread.start()

    def at(self, due_s: float, frame: Frame) -> None:
        """Send ``frame`` at wall time ``due_s`` (epoch s)."""
        with self._cv:
            heapq.heappush(self._heap, (due_s, next(self._seq), frame))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and not self._heap:
                    self._cv.wait()
                if self._stop:
                    return
                due, _, frame = self._heap[0]
                delay = due - time.time()
                if delay > 0:
                    self._cv.wait(timeout=delay)
                    continue
                heapq.heappop(self._heap)
            self._send(frame)

    def close(self) -> None:
        """Stop; frames not yet sent are dropped."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=1.0)
