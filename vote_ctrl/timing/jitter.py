"""Jitter statistics of a periodic loop: period error, lateness, misses, achieved rate.

- period error: ``|t_start[i] - t_start[i-1] - period|``, the irregularity a motor feels;
- lateness: ``t_start[i] - deadline[i]`` for loops that have absolute deadlines;
- misses: steps whose slot passed entirely before their tick started (counted by the loop);
- achieved rate: ticks per second over the span of the run.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Percentiles:
    """Distribution summary, microseconds."""

    p50_us: float
    p90_us: float
    p99_us: float
    p999_us: float
    max_us: float

    @classmethod
    def of(cls, values_s: np.ndarray) -> Percentiles:
        """Summarize durations given in seconds (an empty input gives zeros)."""
        v = np.asarray(values_s, dtype=np.float64)
        if v.size == 0:
            return cls(0.0, 0.0, 0.0, 0.0, 0.0)
        q = np.quantile(v, [0.5, 0.9, 0.99, 0.999]) * 1e6
        return cls(float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(v.max() * 1e6))


@dataclass(frozen=True)
class JitterStats:
    """Timing quality of one periodic stream of ticks."""

    nominal_hz: float
    ticks: int
    span_s: float
    achieved_hz: float
    misses: int
    period_error: Percentiles
    lateness: Percentiles | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def jitter_stats(
    t_start_s: np.ndarray,
    nominal_hz: float,
    *,
    deadline_s: np.ndarray | None = None,
    misses: int = 0,
) -> JitterStats:
    """Statistics of tick start times ``t_start_s`` (s) of a loop running at ``nominal_hz``.

    ``deadline_s`` (same length) enables the lateness summary. ``misses`` is the loop's count of
    steps whose slot passed before their tick ran.
    """
    t = np.asarray(t_start_s, dtype=np.float64)
    period = 1.0 / nominal_hz
    if t.size >= 2:
        span = float(t[-1] - t[0])
        achieved = (t.size - 1) / span if span > 0 else float("inf")
        perr = np.abs(np.diff(t) - period)
    else:
        span, achieved, perr = 0.0, 0.0, np.empty(0)
    late = None
    if deadline_s is not None:
        d = np.asarray(deadline_s, dtype=np.float64)
        if d.shape != t.shape:
            raise ValueError(f"deadlines shape {d.shape} != start times shape {t.shape}")
        late = Percentiles.of(np.maximum(t - d, 0.0))
    return JitterStats(
        nominal_hz=float(nominal_hz),
        ticks=int(t.size),
        span_s=span,
        achieved_hz=float(achieved),
        misses=int(misses),
        period_error=Percentiles.of(perr),
        lateness=late,
    )
