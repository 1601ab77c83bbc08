"""SIGINT, SIGTERM and SIGHUP during a command that moves an arm.

First signal: a stop request. The control loop polls it at every servo tick and ends; the
runner brings the arm to rest through the servo path (jerk-limited), holds it, stops the
policy worker, and the command writes its run record (``"stopped_by": "SIGTERM"``, ``"rested":
true|false``) and exits with ``128 + signal number`` (130, 143, 129). A series (``eval``,
``collect``, several ``sim`` episodes) stops at the first signal.

Second signal while the arm moves (the loop or its wind-down is running): the e-stop path at
once. The handler raises :class:`EmergencyStop` in the control thread; the runner e-stops the
driver (zero stiffness + damping, then disabled) and the command still writes what it has. A
second signal while nothing moves (set-up, writing records) is only noted: the command is
already on its way out, and cutting it short would lose the record.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

HANDLED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class EmergencyStop(BaseException):
    """A second stop signal while the arm moved: e-stop now (a BaseException, so that no
    ``except Exception`` on the way swallows it)."""

    def __init__(self, signame: str) -> None:
        self.signame = signame
        super().__init__(f"{signame} during the wind-down: emergency stop")


class StopRequest:
    """What the signals asked for; also the control loop's ``stop`` callable.

    Attributes:
        reason: name of the first signal (``"SIGTERM"``), or None.
        signum: its number.
        second: name of a second signal, or None.
        moving: set by the runner while the arm is enabled (loop and wind-down); a second
            signal then raises :class:`EmergencyStop`.
    """

    def __init__(self) -> None:
        self.reason: str | None = None
        self.signum: int | None = None
        self.second: str | None = None
        self.moving = False

    def __call__(self) -> str | None:
        return self.reason

    @property
    def requested(self) -> bool:
        return self.reason is not None

    @property
    def exit_code(self) -> int | None:
        """``128 + signal number`` after a signal, else None."""
        return None if self.signum is None else 128 + self.signum

    def request(self, signum: int) -> None:
        """Note a signal (what the handler does; tests and the API may call it too)."""
        name = signal.Signals(signum).name
        if self.reason is None:
            self.reason, self.signum = name, signum
            return
        self.second = self.second or name
        if self.moving:
            raise EmergencyStop(name)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.request(signum)


def exit_code(signame: str) -> int:
    """``128 + number`` of a signal named like ``"SIGTERM"`` (130 for an unknown name)."""
    try:
        return 128 + int(signal.Signals[signame])
    except KeyError:
        return 130


@contextlib.contextmanager
def stop_signals(stop: StopRequest | None = None) -> Iterator[StopRequest]:
    """Install the handlers for the block (main thread only; elsewhere the request is only
    usable by hand), then restore the previous ones."""
    stop = stop or StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.signal(s, stop._handle) for s in HANDLED}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
