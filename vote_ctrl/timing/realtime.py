"""Real-time measures for the control thread, each applied where the OS allows it.

- SCHED_FIFO at a chosen priority (Linux; needs root or CAP_SYS_NICE / an rtprio limit);
- 1 ns timer slack (``prctl(PR_SET_TIMERSLACK)``) so ``time.sleep`` wakes close to its target;
- a short interpreter switch interval so a spinning control thread hands over the GIL quickly;
- CPU affinity: the control thread on its own CPUs, away from the policy worker's.

What was refused is reported, never raised: the loop runs either way, and the report travels
with the run (and with ``vote-ctrl bench clock``) so figures say what was in force.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from vote_ctrl.timing.settings import RealtimeConfig

_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30


@dataclass
class RealtimeReport:
    """Which measures are in force on the calling thread."""

    sched_fifo: bool = False
    fifo_priority: int | None = None
    fifo_error: str | None = None
    timer_slack_ns: int | None = None
    timer_slack_error: str | None = None
    switch_interval_s: float | None = None
    hold_switch_interval_s: float | None = None
    spin_s: float | None = None
    cpus: list[int] | None = None
    """CPUs the thread may run on while the measures are in force (None: not known)."""
    cpus_error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name or "libc.so.6", use_errno=True)
    except OSError:
        return None


def set_timer_slack(ns: int) -> tuple[int | None, str | None]:
    """Set the calling thread's timer slack; returns (value now in force, error or None)."""
    libc = _libc()
    if libc is None or not sys.platform.startswith("linux"):
        return None, "prctl unavailable on this platform"
    if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        return None, f"prctl(PR_SET_TIMERSLACK) failed: {os.strerror(err)}"
    return int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)), None


def set_fifo(priority: int) -> tuple[bool, str | None]:
    """Put the calling thread under SCHED_FIFO; returns (in force, error or None)."""
    if not hasattr(os, "sched_setscheduler"):
        return False, "SCHED_FIFO unavailable on this platform"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return False, f"sched_setscheduler(SCHED_FIFO, {priority}) refused: {exc.strerror}"
    return True, None


def set_normal() -> None:
    """Return the calling thread to SCHED_OTHER (no-op where unsupported)."""
    if hasattr(os, "sched_setscheduler"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def apply_realtime(
    *,
    sched_fifo: bool = True,
    fifo_priority: int = 80,
    timer_slack_ns: int = 1,
    switch_interval_s: float | None = 1e-4,
    spin_s: float | None = None,
    cpus: list[int] | None = None,
) -> RealtimeReport:
    """Apply the measures to the calling thread (and the interpreter's switch interval);
    ``cpus`` pins the thread (Linux: this thread only)."""
    report = RealtimeReport(spin_s=spin_s)
    if hasattr(os, "sched_setaffinity"):
        if cpus:
            try:
                os.sched_setaffinity(0, cpus)
            except OSError as exc:
                report.cpus_error = f"sched_setaffinity({cpus}) refused: {exc.strerror}"
        report.cpus = sorted(os.sched_getaffinity(0))
    if sched_fifo:
        report.sched_fifo, report.fifo_error = set_fifo(fifo_priority)
        report.fifo_priority = fifo_priority if report.sched_fifo else None
    report.timer_slack_ns, report.timer_slack_error = set_timer_slack(timer_slack_ns)
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    report.switch_interval_s = sys.getswitchinterval()
    return report


@contextlib.contextmanager
def realtime_thread(**kwargs: Any) -> Iterator[RealtimeReport]:
    """Apply :func:`apply_realtime` for the duration of a block, then undo what it changed."""
    old_interval = sys.getswitchinterval()
    old_cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    old_slack: int | None = None
    libc = _libc()
    if libc is not None and sys.platform.startswith("linux"):
        old_slack = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
    report = apply_realtime(**kwargs)
    try:
        yield report
    finally:
        if report.sched_fifo:
            set_normal()
        if old_slack is not None and report.timer_slack_ns is not None:
            set_timer_slack(old_slack)
        sys.setswitchinterval(old_interval)
        if old_cpus is not None and kwargs.get("cpus"):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, old_cpus)


def realtime_from_config(
    rt: RealtimeConfig, cpus: list[int] | None
) -> contextlib.AbstractContextManager[RealtimeReport]:
    """:func:`realtime_thread` with the measures of a ``[realtime]`` section (the loop holds
    the GIL switch interval ``hold_switch_interval_s``), pinned to ``cpus``."""
    return realtime_thread(
        sched_fifo=rt.sched_fifo,
        fifo_priority=rt.fifo_priority,
        timer_slack_ns=rt.timer_slack_ns,
        switch_interval_s=rt.hold_switch_interval_s,
        spin_s=rt.spin_s,
        cpus=cpus,
    )
