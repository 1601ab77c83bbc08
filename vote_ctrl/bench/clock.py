"""``vote-ctrl bench clock``: the WallClock scheduler against a naive sleep loop, side by side.

Both loops run in the same process under the same background load, alternating in blocks of a
few seconds so that host noise falls on both alike, each doing about ``work_us`` of numpy work
per tick:

- ``wall``: absolute deadlines ``t0 + k / hz``, coarse sleep then spin (``WallClock``), on a
  thread with the real-time measures of ``[realtime]`` (SCHED_FIFO where allowed, 1 ns timer
  slack, short switch interval);
- ``naive_sleep``: ``time.sleep(max(0, period - elapsed))`` after each tick's work, the way a
  popular async stack paces its robot.

Figures per loop: period error ``|t_i - t_{i-1} - period|`` p50/p99/p99.9/max (us), misses
(wall: steps whose slot passed before the tick ran; naive: intervals of two periods or more,
i.e. a whole tick lost), achieved rate. The wall loop also reports its lateness against the
absolute deadlines.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from vote_ctrl.bench.load import BackgroundLoad, LoadKind
from vote_ctrl.timing.clock import WallClock, step_at, step_time
from vote_ctrl.timing.jitter import Percentiles
from vote_ctrl.timing.realtime import realtime_from_config
from vote_ctrl.timing.settings import RealtimeConfig


class Work:
    """About ``target_us`` of numpy work (small matmuls), calibrated on this machine."""

    def __init__(self, target_us: float = 100.0) -> None:
        rng = np.random.default_rng(0)
        self.a = rng.standard_normal((48, 48))
        self.b = rng.standard_normal((48, 48))
        self.reps = 1
        self.target_us = target_us
        if target_us > 0:
            for _ in range(3):
                t = self._time(self.reps * 8 if self.reps == 1 else self.reps)
                per_rep = t / (self.reps * 8 if self.reps == 1 else self.reps)
                self.reps = max(1, round(target_us * 1e-6 / per_rep))
        self.measured_us = self._time(self.reps) * 1e6 if target_us > 0 else 0.0

    def _time(self, reps: int) -> float:
        samples = []
        for _ in range(30):
            t = time.perf_counter()
            self.run_reps(reps)
            samples.append(time.perf_counter() - t)
        return float(np.median(samples))

    def run_reps(self, reps: int) -> None:
        x = self.a
        for _ in range(reps):
            x = np.tanh(x @ self.b) * 0.5

    def __call__(self) -> None:
        if self.target_us > 0:
            self.run_reps(self.reps)


def _summary(blocks: list[dict[str, Any]], hz: float) -> dict[str, Any]:
    """Figures over several blocks of one loop (intervals never span two blocks)."""
    period = 1.0 / hz
    perr = np.concatenate([np.abs(np.diff(b["starts"]) - period) for b in blocks])
    ticks = sum(b["starts"].size for b in blocks)
    span = sum(float(b["starts"][-1] - b["starts"][0]) for b in blocks if b["starts"].size > 1)
    intervals = sum(max(b["starts"].size - 1, 0) for b in blocks)
    pe = Percentiles.of(perr)
    out: dict[str, Any] = {
        "p50_us": round(pe.p50_us, 2),
        "p99_us": round(pe.p99_us, 2),
        "p999_us": round(pe.p999_us, 2),
        "max_us": round(pe.max_us, 2),
        "misses": int(sum(b["misses"] for b in blocks)),
        "achieved_hz": round(intervals / span, 3) if span > 0 else 0.0,
        "ticks": int(ticks),
    }
    if "deadlines" in blocks[0]:
        late = Percentiles.of(
            np.concatenate([np.maximum(b["starts"] - b["deadlines"], 0.0) for b in blocks])
        )
        out["lateness_p99_us"] = round(late.p99_us, 2)
        out["lateness_max_us"] = round(late.max_us, 2)
    return out


def wall_loop(
    hz: float,
    seconds: float,
    work: Work,
    rt: RealtimeConfig,
    out: dict[str, Any],
    cpus: list[int] | None = None,
) -> None:
    """The WallClock scheduler alone at ``hz`` for ``seconds`` (``work`` per tick), with the
    real-time measures of ``rt`` (and pinned to ``cpus``); fills ``out`` with ``starts``,
    ``deadlines``, ``misses`` and the real-time report ``rt``."""
    with realtime_from_config(rt, cpus) as report:
        clock = WallClock.from_config(rt)
        report.switch_interval_s = rt.switch_interval_s
        report.hold_switch_interval_s = rt.hold_switch_interval_s
        n_max = int(seconds * hz) + 1
        starts = np.zeros(n_max)
        deadlines = np.zeros(n_max)
        t0 = clock.now() + 0.01
        k_next, i, misses = 0, 0, 0
        while i < n_max:
            t_k = step_time(k_next, t0, hz)
            if t_k - t0 >= seconds:
                break
            clock.sleep_until(t_k)
            now = clock.now()
            k = max(step_at(now, t0, hz), k_next)
            starts[i], deadlines[i] = now, t_k
            misses += k - k_next
            k_next = k + 1
            i += 1
            work()
        out["starts"], out["deadlines"], out["misses"] = starts[:i], deadlines[:i], misses
        out["rt"] = report.to_dict()


def _naive_loop(hz: float, seconds: float, work: Work, out: dict[str, Any]) -> None:
    period = 1.0 / hz
    n_max = int(seconds * hz) + 1
    starts = np.zeros(n_max)
    t_first = time.perf_counter()
    i = 0
    while i < n_max:
        t = time.perf_counter()
        if t - t_first >= seconds:
            break
        starts[i] = t
        i += 1
        work()
        elapsed = time.perf_counter() - t
        time.sleep(max(0.0, period - elapsed))
    starts = starts[:i]
    intervals = np.diff(starts)
    out["starts"] = starts
    out["misses"] = int(np.sum(np.floor(intervals / period + 1e-9) >= 2))


def _in_thread(target: Any, *args: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    th = threading.Thread(target=target, args=(*args, out), name="bench-control")
    th.start()
    th.join()
    return out


def run_clock_bench(
    hz: float,
    seconds: float,
    *,
    load: LoadKind = "thread",
    work_us: float = 100.0,
    realtime: RealtimeConfig | None = None,
    block_s: float = 2.0,
) -> dict[str, Any]:
    """Run both loops for ``seconds`` each at ``hz``; return the JSON-ready figures.

    The two loops alternate in blocks of ``block_s`` seconds (wall, naive, wall, ...), so a
    burst of host noise hits both alike and the ratio compares like with like.
    """
    if not (hz > 0 and seconds > 0 and block_s > 0):
        raise ValueError("hz, seconds and block_s must be > 0")
    rt = realtime or RealtimeConfig()
    work = Work(work_us)
    n_blocks = max(1, round(seconds / block_s))
    per_block = seconds / n_blocks
    wall_blocks: list[dict[str, Any]] = []
    naive_blocks: list[dict[str, Any]] = []
    with BackgroundLoad(load):
        for _ in range(n_blocks):
            wall_blocks.append(_in_thread(wall_loop, hz, per_block, work, rt))
            naive_blocks.append(_in_thread(_naive_loop, hz, per_block, work))
    result: dict[str, Any] = {
        "hz": hz,
        "seconds": seconds,
        "blocks": n_blocks,
        "load": load,
        "work_us": round(work.measured_us, 1),
        "wall": _summary(wall_blocks, hz),
        "naive_sleep": _summary(naive_blocks, hz),
    }
    result["wall"]["rt"] = wall_blocks[0]["rt"]
    w, n = result["wall"]["p99_us"], result["naive_sleep"]["p99_us"]
    result["p99_ratio_naive_over_wall"] = round(n / w, 1) if w > 0 else None
    return result


def format_table(res: dict[str, Any]) -> str:
    """Human-readable summary of :func:`run_clock_bench`."""
    lines = [
        f"clock benchmark: {res['hz']:g} Hz for {res['seconds']:g} s each (alternating in "
        f"{res['blocks']} blocks), load={res['load']}, work {res['work_us']:.0f} us/tick",
        f"{'loop':<12} {'p50 us':>9} {'p99 us':>9} {'p99.9 us':>9} {'max us':>9} "
        f"{'misses':>7} {'rate Hz':>9}",
    ]
    for name in ("wall", "naive_sleep"):
        r = res[name]
        lines.append(
            f"{name:<12} {r['p50_us']:>9.1f} {r['p99_us']:>9.1f} {r['p999_us']:>9.1f} "
            f"{r['max_us']:>9.1f} {r['misses']:>7d} {r['achieved_hz']:>9.2f}"
        )
    rt = res["wall"]["rt"]
    fifo = (
        "SCHED_FIFO " + str(rt["fifo_priority"])
        if rt["sched_fifo"]
        else (f"no SCHED_FIFO ({rt['fifo_error']})")
    )
    lines.append(
        f"wall rt: {fifo}, timer slack {rt['timer_slack_ns']} ns, switch interval "
        f"{rt['switch_interval_s']:.0e} s asleep / {rt['hold_switch_interval_s']:.0e} s "
        f"awake, spin {rt['spin_s'] * 1e6:.0f} us"
    )
    lines.append(
        "period error = |interval - period|; p99 ratio naive/wall = "
        f"{res['p99_ratio_naive_over_wall']}"
    )
    return "\n".join(lines)
