"""The inference delay estimate: how many action steps pass before a new chunk can act.

A chunk observed at step k and ready ``L`` seconds later first acts at step
``k + ceil(L * action_hz)`` (the first action tick at or after its ready time), so its first
``d = ceil(L * action_hz)`` actions are for steps already executed from older chunks. The
planner measures ``L`` of every chunk that entered the history (wall clock: the worker's
``infer`` and the transport; SimClock: the latency model's draw, so the estimate is
deterministic), keeps the last ``window`` and reports a high percentile: one slow outlier
moves it for ``window`` chunks only, and the warm-up (the primed chunk, computed before the
clock starts) never counts.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

_EPS = 1e-9  # a latency of exactly n action periods is n steps, not n + 1


def delay_steps(latency_s: float, action_hz: float) -> int:
    """Action steps a chunk ``latency_s`` old misses: ``ceil(latency_s * action_hz)``."""
    if not math.isfinite(latency_s) or latency_s <= 0.0:
        return 0
    return max(0, math.ceil(latency_s * action_hz - _EPS))


class DelayEstimate:
    """A robust running estimate of the chunk latency (s) and the delay (steps).

    Args:
        action_hz: the control grid's action rate.
        percentile: which percentile of the window (e.g. 90).
        window: how many recent chunks count.
        initial_s: the estimate before any chunk was measured, s.
    """

    def __init__(
        self, action_hz: float, percentile: float = 90.0, window: int = 16, initial_s: float = 0.0
    ) -> None:
        if action_hz <= 0 or not 0.0 <= percentile <= 100.0 or window < 1 or initial_s < 0:
            raise ValueError(
                "delay estimate: action_hz > 0, percentile in [0, 100], window >= 1 and "
                f"initial_s >= 0 required, got {action_hz}, {percentile}, {window}, {initial_s}"
            )
        self.action_hz = float(action_hz)
        self.percentile = float(percentile)
        self.initial_s = float(initial_s)
        self._samples: deque[float] = deque(maxlen=window)

    def add(self, latency_s: float) -> None:
        """Record one chunk's observation-to-ready latency, s (non-finite: ignored)."""
        if math.isfinite(latency_s) and latency_s >= 0.0:
            self._samples.append(float(latency_s))

    @property
    def count(self) -> int:
        """Latencies in the window."""
        return len(self._samples)

    @property
    def latency_s(self) -> float:
        """The estimated latency, s (``initial_s`` until a chunk was measured)."""
        if not self._samples:
            return self.initial_s
        return float(np.percentile(np.fromiter(self._samples, float), self.percentile))

    @property
    def steps(self) -> int:
        """The estimated delay in action steps (:func:`delay_steps` of :attr:`latency_s`)."""
        return delay_steps(self.latency_s, self.action_hz)
