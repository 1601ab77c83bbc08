"""Watchdogs of the control loop.

Stale policy (DESIGN.md section 5, layer 6): when no prediction covers the current step the
loop holds (the arm decelerates to rest at its last target) and counts the step; if that lasts
longer than ``stale_timeout_s`` (``first_chunk_timeout_s`` before the first chunk, which
allows for policy warm-up), a fault is reported once per outage.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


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

    stale_timeout_s: float = 1.0
    first_chunk_timeout_s: float = 30.0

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

    @property
    def in_fault(self) -> bool:
        return self._faulted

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
        limit = self.stale_timeout_s if self._last_covered is not None else (
            self.first_chunk_timeout_s
        )
        self.last_limit_s = limit
        if not self._faulted and self.uncovered_for(now_s) > limit:
            self._faulted = True
            self.faults += 1
            self.fault_time_s = now_s
            return PolicyState.FAULT
        return PolicyState.HOLDING
