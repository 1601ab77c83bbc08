"""Wait on what a child process reports (a line on one of its streams), never on a sleep."""

from __future__ import annotations

import subprocess
import threading
import time
from typing import IO


class LineWatcher:
    """Reads ``stream`` line by line on a thread; :meth:`wait_for` blocks until a line holds
    the text (or the process ends, or the timeout passes: AssertionError with what it said)."""

    def __init__(self, proc: subprocess.Popen[str], stream: IO[str]) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._done = False
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self._done = True
            self._cond.notify_all()

    def wait_for(self, text: str, timeout_s: float = 300.0) -> str:
        """The first line containing ``text``."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if text in line:
                        return line
                seen = len(self.lines)
                left = deadline - time.monotonic()
                assert not self._done, f"the process ended before saying {text!r}:\n{self.text()}"
                assert left > 0, f"no line with {text!r} within {timeout_s} s:\n{self.text()}"
                self._cond.wait(min(left, 1.0))

    def text(self) -> str:
        """Everything read so far (all of it once the stream closed: see :meth:`close`)."""
        return "".join(self.lines)

    def close(self, timeout_s: float = 60.0) -> str:
        """Wait for the stream's end; everything it said."""
        self._thread.join(timeout_s)
        return self.text()
