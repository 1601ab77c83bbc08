"""Clocks shared by every component: ``WallClock`` (real time) and ``SimClock`` (virtual time).

Time is a float in seconds on a monotonic axis. Deadlines are absolute: a loop computes the
time of tick k as ``t0 + k / hz`` and sleeps until it, so no error accumulates over long runs
(docs/design.md, 'Time').
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Protocol, runtime_checkable

from vote_ctrl.timing.models import TimeModel

# Tolerance, in periods, when mapping a time to a step index: a time computed as t0 + k/hz may
# round to a hair below the boundary of step k; 1e-9 of a period is far below any real jitter.
_STEP_EPS = 1e-9


def step_at(t_s: float, t0_s: float, hz: float) -> int:
    """Index of the step that time ``t_s`` belongs to on the grid ``t0_s + k / hz``."""
    return math.floor((t_s - t0_s) * hz + _STEP_EPS)


def step_time(k: int, t0_s: float, hz: float) -> float:
    """Start time (deadline) of step ``k`` on the grid ``t0_s + k / hz``, s."""
    return t0_s + k / hz


@runtime_checkable
class Clock(Protocol):
    """One time base for the control loop, the planner and the driver."""

    is_virtual: bool
    """True when time only moves because somebody sleeps (SimClock)."""

    def now(self) -> float:
        """Current time, s (monotonic)."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Return at (or as soon as possible after) absolute time ``t_s``; at once if past."""
        ...


class WallClock:
    """Real time. ``sleep_until`` sleeps coarsely, then spins the last ``spin_s`` seconds.

    ``time.sleep`` oversleeps (timer slack, VM and scheduler wake-up; ``vote-ctrl bench
    clock`` measures by how much), so the final stretch before each deadline
    is a busy-wait on ``time.perf_counter``. Deadlines are absolute, so lateness never
    accumulates into drift.

    GIL hand-off (``wake_switch_interval_s`` / ``hold_switch_interval_s``): while the loop
    sleeps, the interpreter's switch interval is short so that on waking the control thread
    gets the GIL back quickly from a Python-heavy thread; once awake it is long, so a busy
    inference thread cannot force the control thread off the GIL during the spin and the
    tick's work. Equal values (the default, 5 ms each) leave the interval alone while
    sleeping; beside a torch thread that measured best (README, bench clock). ``None`` never
    touches the interval.
    """

    is_virtual = False

    def __init__(
        self,
        spin_s: float | None = None,
        *,
        wake_switch_interval_s: float | None = None,
        hold_switch_interval_s: float | None = None,
    ) -> None:
        if spin_s is None:  # the default of [realtime] (one place)
            from vote_ctrl.timing.settings import RealtimeConfig

            spin_s = RealtimeConfig().spin_s
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise ValueError(f"spin_s must be finite and >= 0, got {spin_s}")
        if (wake_switch_interval_s is None) != (hold_switch_interval_s is None):
            raise ValueError("give both switch intervals or neither")
        self.spin_s = spin_s
        self.wake_switch_interval_s = wake_switch_interval_s
        self.hold_switch_interval_s = hold_switch_interval_s
        self._switch: tuple[float, float] | None = None  # (while sleeping, while spinning)
        if (
            wake_switch_interval_s is not None
            and hold_switch_interval_s is not None
            and wake_switch_interval_s != hold_switch_interval_s
        ):
            self._switch = (wake_switch_interval_s, hold_switch_interval_s)

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t_s: float) -> None:
        clock = time.perf_counter
        remaining = t_s - clock()
        if remaining <= 0.0:
            return
        if remaining > self.spin_s:
            if self._switch is not None:
                sys.setswitchinterval(self._switch[0])
                time.sleep(remaining - self.spin_s)
                sys.setswitchinterval(self._switch[1])
            else:
                time.sleep(remaining - self.spin_s)
        while clock() < t_s:
            pass

    @classmethod
    def from_config(cls, rt: object) -> WallClock:
        """Build from a :class:`vote_ctrl.timing.settings.RealtimeConfig`."""
        wake = getattr(rt, "switch_interval_s", None)
        hold = getattr(rt, "hold_switch_interval_s", None)
        if wake is None or hold is None:
            wake = hold = None
        return cls(
            getattr(rt, "spin_s", None), wake_switch_interval_s=wake, hold_switch_interval_s=hold
        )


class SimClock:
    """Virtual time, deterministic under a seed.

    - ``sleep_until(t)`` jumps to ``t`` and adds one draw of the lateness model (a clock never
      wakes early; a deadline already past returns at once, as a real clock would).
    - ``policy_latency()`` draws from the latency model; the planner releases a chunk at
      ``t_obs + latency`` so asynchronous behaviour is reproducible in tests.

    Only the control loop advances the clock. Other threads may read ``now()``.
    """

    is_virtual = True

    def __init__(
        self,
        start_s: float = 0.0,
        *,
        lateness: TimeModel | None = None,
        latency: TimeModel | None = None,
    ) -> None:
        self._t = float(start_s)
        self._lateness = lateness
        self._latency = latency
        self._lock = threading.Lock()
        self.sleeps = 0
        """Number of sleeps that moved time (lateness draws made)."""

    def now(self) -> float:
        return self._t

    def sleep_until(self, t_s: float) -> None:
        if not math.isfinite(t_s):
            raise ValueError(f"sleep_until needs a finite time, got {t_s}")
        with self._lock:
            if t_s <= self._t:
                return
            late = self._lateness.sample() if self._lateness is not None else 0.0
            self._t = t_s + late
            self.sleeps += 1

    def advance(self, dt_s: float) -> None:
        """Move time forward by ``dt_s`` without lateness (tests, drivers stepping physics)."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"advance needs a finite dt >= 0, got {dt_s}")
        with self._lock:
            self._t += dt_s

    def policy_latency(self) -> float:
        """One draw of the policy-latency model, s (0 when no model was given)."""
        if self._latency is None:
            return 0.0
        return self._latency.sample()

    @property
    def latency_model(self) -> TimeModel | None:
        return self._latency

    @property
    def lateness_model(self) -> TimeModel | None:
        return self._lateness
