"""Watchdogs of the control loop.

Servo rate (e-stop): stale feedback, tracking error, a limit breach after filtering, a motor
fault. Thresholds come from ``[watchdog]``
(:class:`~vote_ctrl.control.settings.WatchdogConfig`, where their defaults live). Each
``check`` returns None or a message; the servo stage turns a message into a ``ControlFault`` so
the runner e-stops the driver.

Stale policy (docs/design.md, 'Safety', layer 6): when no prediction covers the current step the
loop holds (the arm decelerates to rest at its last target) and counts the step; if that lasts
longer than ``stale_timeout_s`` (``first_chunk_timeout_s`` before the first chunk, which
allows for policy warm-up), a fault is reported once per outage.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np


class PolicyState(Enum):
    """What the stale-policy watchdog concluded for one action tick."""

    OK = "ok"
    HOLDING = "holding"
    FAULT = "fault"


@dataclass
class StalePolicyWatchdog:
    """Tracks how long the current step has gone uncovered by any prediction.

    Args:
        stale_timeout_s: an outage longer than this (s) after a covered step is a fault.
        first_chunk_timeout_s: allowance (s) from start until the first covered step.
    """

    stale_timeout_s: float
    first_chunk_timeout_s: float

    def __post_init__(self) -> None:
        if not (self.stale_timeout_s > 0 and self.first_chunk_timeout_s > 0):
            raise ValueError("watchdog timeouts must be > 0 s")
        self.reset(0.0)

    def reset(self, t0_s: float) -> None:
        """Start watching at time ``t0_s``."""
        self._t0 = t0_s
        self._last_covered: float | None = None
        self._faulted = False
        self.held_steps = 0
        self.faults = 0
        self.fault_time_s: float | None = None
        self.last_limit_s = self.first_chunk_timeout_s

    def uncovered_for(self, now_s: float) -> float:
        """Seconds since the last covered step (or since start), s."""
        since = self._last_covered if self._last_covered is not None else self._t0
        return now_s - since

    def update(self, covered: bool, now_s: float) -> PolicyState:
        """Feed one action tick. Returns FAULT only on the tick the fault begins."""
        if covered:
            self._last_covered = now_s
            self._faulted = False
            return PolicyState.OK
        self.held_steps += 1
        limit = (
            self.stale_timeout_s if self._last_covered is not None else (self.first_chunk_timeout_s)
        )
        self.last_limit_s = limit
        if not self._faulted and self.uncovered_for(now_s) > limit:
            self._faulted = True
            self.faults += 1
            self.fault_time_s = now_s
            return PolicyState.FAULT
        return PolicyState.HOLDING


# -- servo-rate watchdogs (e-stop) -------------------------------------------------------------


@dataclass
class FeedbackWatchdog:
    """Stale feedback: the newest joint measurement is older than ``timeout_s``.

    A driver whose bus went quiet keeps returning its last frame; commanding on that state is
    flying blind, so the run e-stops.

    Age counts from the first check at the earliest: the runner's collection and set-up just
    before tick 0 hold the GIL, and a bus driver's receive thread could not take the replies
    that arrived meanwhile; they are taken within a tick, and a bus that is really quiet is
    caught ``timeout_s`` after the loop started.
    """

    timeout_s: float

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise ValueError("feedback timeout must be > 0 s")
        self._since_s: float | None = None

    def check(self, t_measured_s: float, now_s: float) -> str | None:
        """None if fresh, else a message."""
        if self._since_s is None:
            self._since_s = now_s
        age = now_s - max(t_measured_s, self._since_s)
        if age > self.timeout_s:
            return f"joint feedback is {age * 1e3:.1f} ms old (limit {self.timeout_s * 1e3:.1f} ms)"
        return None


@dataclass
class TrackingWatchdog:
    """Tracking error: a joint is farther than ``threshold_rad`` from its last command for more
    than ``ticks`` consecutive servo ticks (a collision, a stalled motor, a wrong model)."""

    threshold_rad: np.ndarray
    ticks: int

    def __post_init__(self) -> None:
        self.threshold_rad = np.asarray(self.threshold_rad, dtype=np.float64)
        if np.any(self.threshold_rad <= 0) or self.ticks < 1:
            raise ValueError("tracking thresholds must be > 0 and ticks >= 1")
        self._over = 0
        self._err = np.zeros_like(self.threshold_rad)

    def reset(self) -> None:
        self._over = 0

    def check(self, q_measured: np.ndarray, q_commanded: np.ndarray) -> str | None:
        np.subtract(q_measured, q_commanded, out=self._err)
        np.abs(self._err, out=self._err)
        if np.any(self._err > self.threshold_rad):
            self._over += 1
            if self._over >= self.ticks:
                j = int(np.argmax(self._err / self.threshold_rad))
                return (
                    f"joint {j} is {self._err[j]:.3f} rad from its command for "
                    f"{self._over} servo ticks (limit {self.threshold_rad[j]:.3f} rad)"
                )
        else:
            self._over = 0
        return None


@dataclass
class LimitWatchdog:
    """Limit breach after filtering: a command outside the joint position or velocity limits
    (beyond ``tol``) means a safety layer failed; the run e-stops rather than send it."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray
    tol: float = 1e-6

    def __post_init__(self) -> None:
        self._lo = np.asarray(self.lower_rad, dtype=np.float64) - self.tol
        self._hi = np.asarray(self.upper_rad, dtype=np.float64) + self.tol
        self._v = np.asarray(self.velocity_rad_s, dtype=np.float64) + self.tol
        self._abs = np.zeros_like(self._v)

    def check(self, q_cmd: np.ndarray, qd_cmd: np.ndarray) -> str | None:
        """None when the command is inside the limits (fast path: three comparisons; NaN
        fails them), else a message naming the joint."""
        np.abs(qd_cmd, out=self._abs)
        if (q_cmd >= self._lo).all() and (q_cmd <= self._hi).all() and (self._abs <= self._v).all():
            return None
        if not (np.all(np.isfinite(q_cmd)) and np.all(np.isfinite(qd_cmd))):
            return "non-finite joint command"
        below = self.lower_rad - q_cmd
        above = q_cmd - self.upper_rad
        if below.max() > self.tol or above.max() > self.tol:
            j = int(np.argmax(np.maximum(below, above)))
            return (
                f"joint {j} command {q_cmd[j]:.4f} rad outside "
                f"[{self.lower_rad[j]:.4f}, {self.upper_rad[j]:.4f}]"
            )
        j = int(np.argmax(np.abs(qd_cmd) - self.velocity_rad_s))
        return (
            f"joint {j} velocity command {qd_cmd[j]:.4f} rad/s beyond {self.velocity_rad_s[j]:.4f}"
        )


def motor_fault_message(faults: np.ndarray) -> str | None:
    """A message naming the first faulted joint (non-zero code), or None."""
    if faults.size and np.any(faults):
        j = int(np.flatnonzero(faults)[0])
        return f"motor fault on joint {j} (code {int(faults[j])})"
    return None
