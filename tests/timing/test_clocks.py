"""Clocks: SimClock semantics and determinism, WallClock absolute deadlines, time models."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from vote_ctrl.timing import (
    Constant,
    Exponential,
    LogNormal,
    Normal,
    SimClock,
    Trace,
    WallClock,
    jitter_stats,
    load_trace,
    step_at,
    step_time,
)
from vote_ctrl.timing.models import TraceFileError


def test_simclock_jumps_to_deadlines_without_lateness() -> None:
    c = SimClock(10.0)
    assert c.is_virtual and c.now() == 10.0
    c.sleep_until(10.5)
    assert c.now() == 10.5
    c.sleep_until(10.2)  # already past: returns at once, time does not go back
    assert c.now() == 10.5
    c.advance(0.25)
    assert c.now() == 10.75
    with pytest.raises(ValueError):
        c.sleep_until(float("nan"))


def test_simclock_adds_lateness_only_when_it_sleeps() -> None:
    c = SimClock(lateness=Constant(0.003))
    c.sleep_until(1.0)
    assert c.now() == pytest.approx(1.003)
    c.sleep_until(1.001)  # past deadline: no sleep, no lateness
    assert c.now() == pytest.approx(1.003)
    assert c.sleeps == 1


def test_simclock_is_deterministic_under_a_seed() -> None:
    def run(seed: int) -> list[float]:
        c = SimClock(lateness=Normal(0.0, 0.002, seed), latency=LogNormal(0.1, 0.3, seed + 1))
        out = []
        for k in range(200):
            c.sleep_until(k * 0.01)
            out.append(c.now())
            out.append(c.policy_latency())
        return out

    assert run(3) == run(3)
    assert run(3) != run(4)


def test_step_grid_is_exact_at_boundaries() -> None:
    hz, t0 = 46.0, 0.0
    for k in range(0, 46 * 600, 7):
        assert step_at(step_time(k, t0, hz), t0, hz) == k
    t0 = 12345.678
    for k in (0, 1, 45, 46, 27599):
        assert step_at(step_time(k, t0, hz), t0, hz) == k
        assert step_at(step_time(k, t0, hz) - 1e-6, t0, hz) == k - 1


def test_wallclock_sleeps_to_absolute_deadlines_without_drift() -> None:
    # 300 ticks at 200 Hz of real time. Every tick starts at or after its deadline and the
    # lateness does not grow along the run (absolute deadlines): no accumulated drift.
    clock = WallClock(spin_s=0.0005)
    hz, n = 200.0, 300
    t0 = clock.now() + 0.005
    late = np.empty(n)
    for k in range(n):
        d = step_time(k, t0, hz)
        clock.sleep_until(d)
        late[k] = clock.now() - d
    assert np.all(late >= 0.0)
    # Generous bounds: shared CI machines pause; drift would make the tail grow without bound.
    assert np.median(late[-100:]) < 0.002
    assert np.median(late[-100:]) - np.median(late[:100]) < 0.002
    clock.sleep_until(clock.now() - 1.0)  # past: returns at once


def test_wallclock_rejects_bad_spin() -> None:
    with pytest.raises(ValueError):
        WallClock(spin_s=-1.0)
    with pytest.raises(ValueError):
        WallClock(wake_switch_interval_s=1e-4)


def test_models_quantiles_match_samples() -> None:
    n = 40000
    for model, p in [
        (Normal(0.01, 0.002, 1), 0.99),
        (Exponential(0.005, 2), 0.99),
        (LogNormal(0.2, 0.25, 3), 0.9),
    ]:
        samples = np.array([model.sample() for _ in range(n)])
        assert np.all(samples >= 0)
        assert np.quantile(samples, p) == pytest.approx(model.quantile(p), rel=0.03)
    # A normal clipped at zero has its upper quantiles unchanged.
    z = Normal(0.0, 0.002, 5)
    assert z.quantile(0.99) == pytest.approx(0.002 * 2.3263, rel=1e-4)
    assert z.quantile(0.3) == 0.0
    assert Constant(0.346).sample() == 0.346
    with pytest.raises(ValueError):
        Constant(-1.0)


def test_trace_replays_in_order_and_cycles() -> None:
    t = Trace([0.1, 0.2, 0.3])
    assert [t.sample() for _ in range(5)] == [0.1, 0.2, 0.3, 0.1, 0.2]
    shuffled = Trace([0.1, 0.2, 0.3], seed=1, shuffle=True)
    assert {shuffled.sample() for _ in range(50)} == {0.1, 0.2, 0.3}
    with pytest.raises(ValueError, match="#1"):
        Trace([0.1, -0.2])


def test_load_trace_formats_and_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "a.json").write_text(json.dumps([0.1, 0.25]))
    (tmp_path / "b.json").write_text(json.dumps({"latency_s": [0.3]}))
    (tmp_path / "c.csv").write_text("request,latency_s\n0,0.12\n1,0.13 # warm\n")
    (tmp_path / "d.txt").write_text("# recorded on a Jetson\n0.34\n\n0.35\n")
    assert load_trace(tmp_path / "a.json") == [0.1, 0.25]
    assert load_trace(tmp_path / "b.json") == [0.3]
    assert load_trace(tmp_path / "c.csv") == [0.12, 0.13]
    assert load_trace(tmp_path / "d.txt") == [0.34, 0.35]
    (tmp_path / "bad.txt").write_text("0.1\nfast\n")
    with pytest.raises(TraceFileError, match=r"bad.txt:2: not a number: 'fast'"):
        load_trace(tmp_path / "bad.txt")
    (tmp_path / "neg.json").write_text("[0.1, -1]")
    with pytest.raises(TraceFileError, match="finite and >= 0"):
        load_trace(tmp_path / "neg.json")
    with pytest.raises(TraceFileError, match="cannot read"):
        load_trace(tmp_path / "missing.txt")
    (tmp_path / "empty.txt").write_text("")
    with pytest.raises(TraceFileError, match="empty"):
        load_trace(tmp_path / "empty.txt")


def test_jitter_stats_hand_computed() -> None:
    hz = 100.0
    deadlines = np.arange(5) / hz
    starts = deadlines + np.array([0.0, 0.001, 0.0, 0.004, 0.0])
    st = jitter_stats(starts, hz, deadline_s=deadlines, misses=0)
    # intervals: 11, 9, 14, 6 ms -> errors 1, 1, 4, 4 ms
    assert st.period_error.max_us == pytest.approx(4000.0)
    assert st.period_error.p50_us == pytest.approx(2500.0)
    assert st.lateness is not None and st.lateness.max_us == pytest.approx(4000.0)
    assert st.achieved_hz == pytest.approx(100.0)
    assert st.ticks == 5 and math.isclose(st.span_s, 0.04)
    empty = jitter_stats(np.array([]), hz)
    assert empty.ticks == 0 and empty.period_error.p99_us == 0.0
