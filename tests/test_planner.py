"""Planner: latest observation wins, failures are counted not fatal, clean stop, triggers."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from doubles import BlockingPolicy, StepTaggedPolicy, step_action

from vote_ctrl.chunks import ChunkHistory
from vote_ctrl.policy.base import Observation
from vote_ctrl.runtime.planner import Planner
from vote_ctrl.timing import Constant, SimClock, WallClock


def obs(k: int, t: float = 0.0) -> Observation:
    return Observation(step=k, t_obs_s=t)


def wait_for(cond, timeout: float = 5.0) -> None:  # type: ignore[no-untyped-def]
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError("condition not reached")
        time.sleep(0.001)


def test_newest_observation_replaces_an_unprocessed_older_one() -> None:
    clock = WallClock()
    history = ChunkHistory(7, 16)
    pol = BlockingPolicy(4)
    p = Planner(pol, history, clock, trigger="every", every_steps=1)
    p.start()
    try:
        p.offer(obs(0, clock.now()))
        assert pol.entered.wait(5.0)  # the worker is busy with step 0
        for k in (1, 2, 3):
            p.offer(obs(k, clock.now()))
        assert p.stats.superseded == 2  # 1 and 2 never reached the policy
        pol.release.set()
        wait_for(lambda: p.stats.chunks == 2)
    finally:
        assert p.stop()
    assert pol.seen == [0, 3]
    history.advance(clock.now())
    np.testing.assert_allclose(history.predictions_for(3, 8)[-1], step_action(3))


def test_idle_trigger_asks_only_when_free() -> None:
    clock = WallClock()
    pol = BlockingPolicy(4)
    p = Planner(pol, ChunkHistory(7, 16), clock, trigger="idle")
    p.start()
    try:
        assert p.wants_observation(0, clock.now())
        p.offer(obs(0, clock.now()))
        assert pol.entered.wait(5.0)
        assert not p.wants_observation(1, clock.now())
        pol.release.set()
        wait_for(lambda: p.stats.chunks == 1)
        wait_for(lambda: p.wants_observation(2, clock.now()))
    finally:
        p.stop()


def test_every_trigger_counts_steps() -> None:
    clock = SimClock(latency=Constant(0.0))
    p = Planner(StepTaggedPolicy(8), ChunkHistory(7, 16), clock, trigger="every", every_steps=3)
    p.start()
    try:
        asked = []
        for k in range(10):
            if p.wants_observation(k, clock.now()):
                asked.append(k)
                p.offer(obs(k, clock.now()))
    finally:
        p.stop()
    assert asked == [0, 3, 6, 9]


class FlakyPolicy:
    """Raises, returns NaN, returns a wrong shape, then behaves."""

    chunk_size = 4

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, o: Observation) -> np.ndarray:
        self.calls += 1
        if self.calls == 1:
            raise ZeroDivisionError("division by zero in the action head")
        if self.calls == 2:
            return np.full((4, 7), np.nan)
        if self.calls == 3:
            return np.zeros((3, 7))
        if self.calls == 4:
            return [[0.0] * 7] * 4  # type: ignore[return-value]
        return np.tile(step_action(o.step), (4, 1))


def test_policy_exceptions_and_invalid_outputs_are_counted_not_fatal() -> None:
    clock = SimClock(latency=Constant(0.01))
    history = ChunkHistory(7, 16)
    p = Planner(FlakyPolicy(), history, clock, trigger="idle")  # type: ignore[arg-type]
    p.start()
    try:
        for k in range(5):
            clock.sleep_until(k * 0.1)
            assert p.wants_observation(k, clock.now())
            p.offer(obs(k, clock.now()))
    finally:
        assert p.stop()
    assert p.stats.errors == 1 and "ZeroDivisionError" in p.records[0].detail
    assert p.stats.invalid == {"nonfinite": 1, "shape": 1, "not_array": 1}
    assert [r.status for r in p.records] == ["error", "invalid", "invalid", "invalid", "ok"]
    assert p.stats.chunks == 1 and history.stats.added == 1
    assert p.running is False


def test_simclock_release_at_obs_time_plus_latency() -> None:
    clock = SimClock(5.0, latency=Constant(0.3))
    history = ChunkHistory(7, 16)
    p = Planner(StepTaggedPolicy(8), history, clock)
    p.start()
    try:
        p.offer(obs(10, clock.now()))
        rec = p.records[0]
        assert rec.t_ready_s == pytest.approx(5.3) and rec.t_start_s == 5.0
        assert not p.wants_observation(11, 5.2)  # busy until 5.3 in virtual time
        history.advance(5.29)
        assert len(history.predictions_for(11, 8)) == 0
        history.advance(5.3)
        assert len(history.predictions_for(12, 8)) == 1
        assert p.wants_observation(12, 5.3)
    finally:
        p.stop()


def test_stop_joins_cleanly_and_reports_a_hung_policy() -> None:
    clock = WallClock()
    pol = BlockingPolicy(4)
    p = Planner(pol, ChunkHistory(7, 16), clock, stop_timeout_s=0.2)
    p.start()
    p.offer(obs(0, clock.now()))
    assert pol.entered.wait(5.0)
    t = time.monotonic()
    assert p.stop() is False  # predict() is stuck; stop returns after the timeout
    assert time.monotonic() - t < 2.0
    pol.release.set()
    idle = Planner(StepTaggedPolicy(4), ChunkHistory(7, 16), clock)
    idle.start()
    assert idle.running
    assert idle.stop() is True and not idle.running
    assert threading.active_count() < 10


def test_offer_before_start_is_an_error() -> None:
    p = Planner(StepTaggedPolicy(4), ChunkHistory(7, 16), SimClock())
    with pytest.raises(RuntimeError, match="not started"):
        p.offer(obs(0))


def test_bad_planner_arguments() -> None:
    with pytest.raises(ValueError, match="trigger"):
        Planner(StepTaggedPolicy(4), ChunkHistory(7, 16), SimClock(), trigger="sometimes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="chunk_size"):
        Planner(StepTaggedPolicy(0), ChunkHistory(7, 16), SimClock())
