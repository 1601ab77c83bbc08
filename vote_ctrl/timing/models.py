"""Random models of time: tick lateness and policy latency, each drawn from its own seeded stream.

All values are in seconds. Draws are deterministic for a given seed and call order.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from vote_ctrl.errors import VoteCtrlError


class TimeModel(Protocol):
    """A source of non-negative durations in seconds."""

    def sample(self) -> float:
        """Draw one duration, s (>= 0)."""
        ...

    def quantile(self, p: float) -> float:
        """The p-quantile of the distribution, s (used to check reported statistics)."""
        ...


@dataclass
class Constant:
    """Always the same duration."""

    value_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.value_s) and self.value_s >= 0.0):
            raise ValueError(f"constant duration must be finite and >= 0, got {self.value_s}")

    def sample(self) -> float:
        return self.value_s

    def quantile(self, p: float) -> float:
        return self.value_s


class _Seeded:
    def __init__(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)


class Normal(_Seeded):
    """Normal(mean, std) clipped below at ``floor_s`` (a clock never wakes early)."""

    def __init__(self, mean_s: float, std_s: float, seed: int, floor_s: float = 0.0) -> None:
        super().__init__(seed)
        if std_s < 0 or not math.isfinite(mean_s + std_s):
            raise ValueError(f"normal model needs finite mean and std >= 0, got {mean_s}, {std_s}")
        self.mean_s, self.std_s, self.floor_s = mean_s, std_s, floor_s

    def sample(self) -> float:
        return max(self.floor_s, float(self._rng.normal(self.mean_s, self.std_s)))

    def quantile(self, p: float) -> float:
        from statistics import NormalDist

        if self.std_s == 0.0:
            return max(self.floor_s, self.mean_s)
        return max(self.floor_s, NormalDist(self.mean_s, self.std_s).inv_cdf(p))


class Exponential(_Seeded):
    """Exponential with the given mean (heavy-ish tail of occasional long stalls)."""

    def __init__(self, mean_s: float, seed: int) -> None:
        super().__init__(seed)
        if not mean_s > 0:
            raise ValueError(f"exponential model needs mean > 0, got {mean_s}")
        self.mean_s = mean_s

    def sample(self) -> float:
        return float(self._rng.exponential(self.mean_s))

    def quantile(self, p: float) -> float:
        return -self.mean_s * math.log1p(-p)


class LogNormal(_Seeded):
    """Log-normal with the given median and sigma of log(duration): inference latencies."""

    def __init__(self, median_s: float, sigma: float, seed: int, floor_s: float = 0.0) -> None:
        super().__init__(seed)
        if not (median_s > 0 and sigma >= 0):
            raise ValueError(
                f"lognormal model needs median > 0, sigma >= 0, got {median_s}, {sigma}"
            )
        self.mu, self.sigma, self.floor_s = math.log(median_s), sigma, floor_s

    def sample(self) -> float:
        return max(self.floor_s, float(self._rng.lognormal(self.mu, self.sigma)))

    def quantile(self, p: float) -> float:
        from statistics import NormalDist

        z = NormalDist().inv_cdf(p) if self.sigma > 0 else 0.0
        return max(self.floor_s, math.exp(self.mu + self.sigma * z))


class Trace:
    """Replays recorded durations in order, cycling; ``shuffle`` draws them at random instead."""

    def __init__(
        self, values_s: Sequence[float], seed: int = 0, shuffle: bool = False, floor_s: float = 0.0
    ) -> None:
        arr = np.asarray(values_s, dtype=np.float64)
        if arr.ndim != 1 or arr.size == 0:
            raise ValueError("a latency trace needs at least one value")
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            bad = int(np.flatnonzero(~np.isfinite(arr) | (arr < 0))[0])
            raise ValueError(f"latency trace value #{bad} is {arr[bad]!r}: expected finite, >= 0")
        self.values_s = arr
        self.floor_s = floor_s
        self._shuffle = shuffle
        self._rng = np.random.default_rng(seed)
        self._i = 0

    def sample(self) -> float:
        if self._shuffle:
            value = float(self.values_s[self._rng.integers(self.values_s.size)])
        else:
            value = float(self.values_s[self._i % self.values_s.size])
            self._i += 1
        return max(self.floor_s, value)

    def quantile(self, p: float) -> float:
        return max(self.floor_s, float(np.quantile(self.values_s, p)))


class TraceFileError(VoteCtrlError):
    """A latency trace file cannot be read."""


def load_trace(path: str | Path) -> list[float]:
    """Read recorded latencies (s): JSON list, JSON object with ``latency_s``, or text/CSV with
    one number per line (the last column of each line; ``#`` comments and a header skipped)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise TraceFileError(f"{p}: cannot read latency trace: {exc.strerror}") from None
    if p.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TraceFileError(f"{p}: invalid JSON: {exc}") from None
        if isinstance(data, dict):
            data = data.get("latency_s")
        if not isinstance(data, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in data
        ):
            raise TraceFileError(
                f"{p}: expected a list of latencies in seconds (or an object with key 'latency_s')"
            )
        values = [float(v) for v in data]
    else:
        values = []
        for lineno, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            cell = line.replace(";", ",").split(",")[-1].strip()
            try:
                values.append(float(cell))
            except ValueError:
                if values or lineno > 1:
                    raise TraceFileError(f"{p}:{lineno}: not a number: {cell!r}") from None
                # first line may be a header
    if not values:
        raise TraceFileError(f"{p}: the latency trace is empty")
    bad = [v for v in values if not (math.isfinite(v) and v >= 0)]
    if bad:
        raise TraceFileError(f"{p}: latencies must be finite and >= 0 s, found {bad[0]!r}")
    return values
