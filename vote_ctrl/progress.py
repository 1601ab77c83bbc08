"""A tiny dependency-free text progress bar (stderr by default).

```
train  [#########---------------] 1200/3000  40%  loss_token 2.314  loss_action 0.0871
       12.3 it/s  ETA 2m26s        (one line on a terminal)
```

On a terminal the bar redraws in place (``\\r``) at most every ``min_interval_s``; on a pipe or
file it prints a full line at most every ``line_interval_s`` so logs stay short. ``note``
prints a message on its own line (e.g. a validation result) without breaking the bar.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def format_duration(seconds: float | None) -> str:
    """``75.0 -> '1m15s'``, ``3700 -> '1h01m'``, ``None -> '?'``."""
    if seconds is None or seconds != seconds or seconds == float("inf"):
        return "?"
    s = max(0, round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class RateMeter:
    """Steps per second over a sliding window of recent updates, and the ETA it implies."""

    def __init__(self, window: int = 20) -> None:
        self.window = window
        self._samples: list[tuple[float, int]] = []

    def update(self, step: int, now: float | None = None) -> None:
        self._samples.append((time.perf_counter() if now is None else now, step))
        del self._samples[: -self.window]

    @property
    def rate(self) -> float:
        """Steps per second (0 until two updates were seen)."""
        if len(self._samples) < 2:
            return 0.0
        (t0, s0), (t1, s1) = self._samples[0], self._samples[-1]
        return (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0

    def eta_s(self, step: int, total: int) -> float | None:
        r = self.rate
        return (total - step) / r if r > 0 else None


class TextProgressBar:
    """Renders ``update(step, **scalars)`` calls as a bar with it/s and ETA.

    Args:
        total: the step count at completion.  label: printed before the bar.
        stream: where to write (stderr).  width: bar characters.
    """

    def __init__(
        self,
        total: int,
        *,
        label: str = "",
        stream: TextIO | None = None,
        width: int = 24,
        min_interval_s: float = 0.1,
        line_interval_s: float = 10.0,
    ) -> None:
        self.total = max(1, int(total))
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = min_interval_s if self.tty else line_interval_s
        self.meter = RateMeter()
        self._last_draw = -float("inf")
        self._drawn = False

    def render(self, step: int, rate: float, eta_s: float | None, scalars: dict[str, float]) -> str:
        """The bar line for ``step`` (no newline)."""
        frac = min(1.0, max(0.0, step / self.total))
        fill = round(frac * self.width)
        bar = "#" * fill + "-" * (self.width - fill)
        vals = "  ".join(f"{k} {v:.4g}" for k, v in scalars.items())
        head = f"{self.label}  " if self.label else ""
        return (
            f"{head}[{bar}] {step:>{len(str(self.total))}}/{self.total} {frac:4.0%}  "
            f"{vals}  {rate:.3g} it/s  ETA {format_duration(eta_s)}"
        )

    def update(
        self,
        step: int,
        *,
        rate: float | None = None,
        eta_s: float | None = None,
        force: bool = False,
        **scalars: float,
    ) -> None:
        """Record progress; redraw when due. ``rate``/``eta_s`` override the meter's."""
        now = time.perf_counter()
        self.meter.update(step, now)
        if not force and now - self._last_draw < self.interval and step < self.total:
            return
        self._last_draw = now
        r = self.meter.rate if rate is None else rate
        eta = self.meter.eta_s(step, self.total) if eta_s is None else eta_s
        line = self.render(step, r, eta, scalars)
        if self.tty:
            self.stream.write("\r\x1b[2K" + line)
            self._drawn = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def note(self, message: str) -> None:
        """Print ``message`` on its own line (the bar is redrawn by the next update)."""
        if self.tty and self._drawn:
            self.stream.write("\r\x1b[2K")
            self._drawn = False
        self.stream.write(message + "\n")
        self.stream.flush()
        self._last_draw = -float("inf")

    def close(self) -> None:
        """End the bar's line."""
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
