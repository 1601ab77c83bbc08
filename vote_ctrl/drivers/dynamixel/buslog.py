"""The bus log of a DYNAMIXEL run (``bus.log``): every packet the host wrote or read, one line
each::

    (1766660000.123456) tx FFFFFD00FE0900820000040001020304...
    (1766660000.125601) rx FFFFFD0001...

Time is the host's wall clock (s, Unix epoch) when the bytes left or arrived; ``tx`` host to
servos, ``rx`` servos to host; the bytes as on the wire, in hex.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import IO

FLUSH_LINES = 200
"""Lines written between flushes of the bus log."""


class BusLog:
    """Appends packets to ``path``. Written from the bus thread every servo tick, so lines are
    buffered and flushed every :data:`FLUSH_LINES` lines (a quarter second at 200 Hz) and at
    close, not one system call per packet."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: IO[str] | None = path.open("w")
        self._lock = threading.Lock()
        self._pending = 0

    def write(self, direction: str, data: bytes) -> None:
        if not data:
            return
        line = f"({time.time():.6f}) {direction} {data.hex().upper()}\n"
        with self._lock:
            if self._file is not None:
                self._file.write(line)
                self._pending += 1
                if self._pending >= FLUSH_LINES:
                    self._file.flush()
                    self._pending = 0

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


def read_bus_log(path: Path) -> list[tuple[float, str, bytes]]:
    """The (time s, direction, bytes) lines of a bus log; ValueError naming a bad line."""
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            stamp, direction, data = line.split()
            if direction not in ("tx", "rx") or not (stamp[0] == "(" and stamp[-1] == ")"):
                raise ValueError
            out.append((float(stamp[1:-1]), direction, bytes.fromhex(data)))
        except ValueError:
            raise ValueError(f"{path}:{n}: not a bus log line: {line[:60]!r}") from None
    return out
