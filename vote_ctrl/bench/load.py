"""A busy inference-like background load: torch matmuls on one thread or in another process."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from typing import Literal

LoadKind = Literal["none", "thread", "process"]

_PROCESS_CODE = """
import sys, torch
torch.set_num_threads(1)
size = int(sys.argv[1])
a, b = torch.randn(size, size), torch.randn(size, size)
while True:
    a = torch.tanh(a @ b) * 0.5
"""


def _matmul_until(stop: threading.Event, size: int) -> None:
    import torch

    torch.set_num_threads(1)
    a = torch.randn(size, size)
    b = torch.randn(size, size)
    while not stop.is_set():
        a = torch.tanh(a @ b) * 0.5


class BackgroundLoad:
    """Run a load of ``kind`` while the block runs.

    ``thread``: torch matmuls on a thread of this process (one intra-op thread), competing for
    the GIL between ops as an inference thread does; ``process``: the same in a separate
    Python process (competes for CPU only); ``none``: nothing.
    """

    def __init__(self, kind: LoadKind = "thread", size: int = 256) -> None:
        if kind not in ("none", "thread", "process"):
            raise ValueError(f"load must be none, thread or process, got {kind!r}")
        self.kind = kind
        self.size = size
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> BackgroundLoad:
        if self.kind == "thread":
            import torch  # noqa: F401  (import cost paid before timing starts)

            self._thread = threading.Thread(
                target=_matmul_until,
                args=(self._stop, self.size),
                daemon=True,
                name="bench-load",
            )
            self._thread.start()
            time.sleep(0.3)
        elif self.kind == "process":
            self._proc = subprocess.Popen([sys.executable, "-c", _PROCESS_CODE, str(self.size)])
            time.sleep(2.5)  # torch import, then steady state
            if self._proc.poll() is not None:
                raise RuntimeError("the background load process exited at start")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
