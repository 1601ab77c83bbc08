"""Planner: latest observation wins, failures are counted not fatal, clean stop, triggers,
priming; the same behaviour whether the policy runs on a thread or in a worker process."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from doubles import StepTaggedPolicy, start, step_action

from vote_ctrl.chunks import ChunkHistory
from vote_ctrl.policy.base import Observation
from vote_ctrl.runtime.host import PolicyAsHost
from vote_ctrl.runtime.inference import Inference, PolicyStartError, ThreadInference
from vote_ctrl.runtime.planner import Planner
from vote_ctrl.runtime.settings import PlannerConfig
from vote_ctrl.timing import Constant, SimClock, WallClock

MODES = ["thread", "process"]


def obs(k: int, t: float = 0.0) -> Observation:
    return Observation(step=k, t_obs_s=t, proprio=np.zeros(7))


def wait_for(cond, timeout: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError("condition not reached")
        time.sleep(0.002)


@pytest.fixture
def running() -> Iterator[list[Inference]]:
    started: list[Inference] = []
    yield started
    for inf in started:
        inf.close()


def make(running: list[Inference], mode: str, policy: str, **kw: object) -> Inference:
    inf = start(mode, policy, **kw)
    running.append(inf)
    inf.reset({"seed": 0})
    return inf


@pytest.mark.parametrize("mode", MODES)
def test_newest_observation_replaces_an_unprocessed_older_one(
    running: list[Inference], mode: str
) -> None:
    clock = WallClock()
    history = ChunkHistory(7, 16)
    inf = make(running, mode, "sleepy", chunk_size=4, sleep_s=0.3)
    p = Planner(inf, history, clock, PlannerConfig(trigger="every", every_steps=1))
    p.offer(obs(0, clock.now()))
    time.sleep(0.1)  # the policy is busy with step 0
    for k in (1, 2, 3):
        p.offer(obs(k, clock.now()))
    wait_for(lambda: (p.poll(clock.now()), p.stats.chunks)[1] == 2)
    assert p.stop()
    assert p.stats.superseded == 2  # 1 and 2 never reached the policy
    statuses = {r.step_obs: r.status for r in p.records}
    assert statuses == {0: "ok", 1: "superseded", 2: "superseded", 3: "ok"}
    history.advance(clock.now())
    np.testing.assert_allclose(history.predictions_for(3, 8)[-1], step_action(3))


@pytest.mark.parametrize("mode", MODES)
def test_idle_trigger_asks_only_when_free(running: list[Inference], mode: str) -> None:
    clock = WallClock()
    inf = make(running, mode, "sleepy", chunk_size=4, sleep_s=0.2)
    p = Planner(inf, ChunkHistory(7, 16), clock, PlannerConfig(trigger="idle"))
    assert p.wants_observation(0, clock.now())
    p.offer(obs(0, clock.now()))
    assert not p.wants_observation(0, clock.now())  # at most one observation per step
    assert not p.wants_observation(1, clock.now())  # busy
    wait_for(lambda: p.wants_observation(2, clock.now()))
    assert p.stats.chunks == 1
    rec = p.records[0]
    assert rec.status == "ok" and rec.compute_s >= 0.2 and rec.t_ready_s <= rec.t_received_s
    assert p.stop()


def test_every_trigger_counts_steps(running: list[Inference]) -> None:
    clock = SimClock(latency=Constant(0.0))
    inf = make(running, "thread", "step_tagged", chunk_size=8)
    p = Planner(inf, ChunkHistory(7, 16), clock, PlannerConfig(trigger="every", every_steps=3))
    asked = []
    for k in range(10):
        if p.wants_observation(k, clock.now()):
            asked.append(k)
            p.offer(obs(k, clock.now()))
    assert p.stop()
    assert asked == [0, 3, 6, 9]


@pytest.mark.parametrize("mode", MODES)
def test_policy_exceptions_and_invalid_outputs_are_counted_not_fatal(
    running: list[Inference], mode: str
) -> None:
    clock = SimClock(latency=Constant(0.01))
    history = ChunkHistory(7, 16, chunk_size=4)
    inf = make(running, mode, "flaky", chunk_size=4)
    p = Planner(inf, history, clock, PlannerConfig(trigger="idle"))
    for k in range(5):
        clock.sleep_until(k * 0.1)
        assert p.wants_observation(k, clock.now())
        p.offer(obs(k, clock.now()))
    assert p.stop()
    assert p.stats.errors == 1 and "ZeroDivisionError" in p.records[0].detail
    assert p.stats.invalid == {"nonfinite": 1, "shape": 1, "not_array": 1}
    assert [r.status for r in p.records] == ["error", "invalid", "invalid", "invalid", "ok"]
    assert p.stats.chunks == 1 and history.stats.added == 1
    assert inf.alive  # a policy bug never ends the worker


@pytest.mark.parametrize("mode", MODES)
def test_simclock_release_at_obs_time_plus_latency(running: list[Inference], mode: str) -> None:
    clock = SimClock(5.0, latency=Constant(0.3))
    history = ChunkHistory(7, 16)
    inf = make(running, mode, "step_tagged", chunk_size=8)
    p = Planner(inf, history, clock, PlannerConfig())
    p.offer(obs(10, clock.now()))
    rec = p.records[0]
    assert rec.t_ready_s == pytest.approx(5.3) and rec.t_start_s == 5.0
    assert not p.wants_observation(11, 5.2)  # busy until 5.3 in virtual time
    history.advance(5.29)
    assert len(history.predictions_for(11, 8)) == 0
    history.advance(5.3)
    assert len(history.predictions_for(12, 8)) == 1
    assert p.wants_observation(12, 5.3)
    assert p.stop()


@pytest.mark.parametrize("mode", MODES)
def test_a_hung_policy_is_given_up_at_stop(running: list[Inference], mode: str) -> None:
    clock = WallClock()
    inf = make(running, mode, "hanging", chunk_size=4, answer=0)
    p = Planner(inf, ChunkHistory(7, 16), clock, PlannerConfig(stop_timeout_s=0.3))
    p.offer(obs(0, clock.now()))
    t = time.monotonic()
    assert p.stop() is False  # infer is stuck; stop returns after the timeout
    assert time.monotonic() - t < 30.0  # it returns (0.3 s timeout), not when infer does
    assert p.records[-1].status == "hung" and p.stats.hung == 1
    assert not inf.alive
    if mode == "process":  # a fresh worker takes over at the next episode
        inf.reset({"seed": 1})
        assert inf.alive and inf.restarts == 1
    else:  # a thread cannot be stopped: the next episode is refused, clearly
        with pytest.raises(PolicyStartError, match="unusable"):
            inf.reset({"seed": 1})


def test_a_hung_policy_under_simclock_stops_being_asked(running: list[Inference]) -> None:
    clock = SimClock(latency=Constant(0.05))
    inf = make(running, "process", "hanging", chunk_size=8, answer=1)
    p = Planner(inf, ChunkHistory(7, 16), clock, PlannerConfig(virtual_timeout_s=0.5))
    p.offer(obs(0))
    clock.sleep_until(0.2)
    assert p.wants_observation(1, 0.2)
    p.offer(obs(1, 0.2))  # waits 0.5 s of real time, then declares the policy hung
    assert p.stats.hung == 1 and p.records[-1].status == "hung"
    assert not p.wants_observation(2, 0.4)
    assert p.stop() is False


@pytest.mark.parametrize("mode", MODES)
def test_prime_then_begin_covers_step_zero_at_t0(running: list[Inference], mode: str) -> None:
    clock = SimClock(2.0, latency=Constant(0.05))
    history = ChunkHistory(7, 16)
    inf = make(running, mode, "step_tagged", chunk_size=8)
    p = Planner(inf, history, clock, PlannerConfig())
    p.prime(obs(0, 1.5), timeout_s=10.0)
    assert len(history.visible()) == 0  # nothing before begin
    p.begin(2.0)
    history.advance(2.0)
    np.testing.assert_allclose(history.predictions_for(0, 8)[0], step_action(0))
    assert p.records[0].primed and p.stats.chunks == 1
    assert not p.wants_observation(0, 2.0)  # step 0 was observed already
    assert p.wants_observation(1, 2.2)
    assert p.stop()


def test_a_failing_first_chunk_is_a_start_error(running: list[Inference]) -> None:
    inf = make(running, "thread", "flaky", chunk_size=4)
    p = Planner(inf, ChunkHistory(7, 16, chunk_size=4), SimClock(), PlannerConfig())
    with pytest.raises(PolicyStartError, match="ZeroDivisionError"):
        p.prime(obs(0), timeout_s=10.0)
    with pytest.raises(PolicyStartError, match="nonfinite"):
        p.prime(obs(0), timeout_s=10.0)


def test_bad_planner_arguments(running: list[Inference]) -> None:
    with pytest.raises(ValueError, match=r"planner\.trigger"):
        PlannerConfig(trigger="sometimes")  # type: ignore[arg-type]
    with pytest.raises(PolicyStartError, match="chunk_size must be a positive int, got 0"):
        make(running, "thread", "step_tagged", chunk_size=0)  # refused when the host is built
    unstarted = ThreadInference(PolicyAsHost(StepTaggedPolicy(4)))  # chunk size not known yet
    assert Planner(unstarted, ChunkHistory(7, 16), SimClock(), PlannerConfig()).chunk_size == 0
    unstarted.chunk_size = -1
    with pytest.raises(ValueError, match="chunk_size must be >= 1"):
        Planner(unstarted, ChunkHistory(7, 16), SimClock(), PlannerConfig())


class UnsaidChunk:
    """A policy that does not say its chunk size (a server with empty metadata): 5 actions,
    then 4 from its third answer on."""

    chunk_size = 0
    learns_chunk_size = True

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, o: Observation) -> np.ndarray:
        self.calls += 1
        n = 5 if self.calls <= 2 else 4
        return np.stack([step_action(o.step + i) for i in range(n)])

    def reset(self, seed: int = 0) -> None:
        self.calls = 0


def test_a_chunk_size_nobody_said_is_learned_from_the_first_chunk() -> None:
    from vote_ctrl.runtime.settings import ExecutionConfig

    inf = ThreadInference(PolicyAsHost(UnsaidChunk())).start()  # type: ignore[arg-type]
    try:
        assert inf.chunk_size == 0
        history = ChunkHistory(7, 16)
        clock = SimClock()
        p = Planner(
            inf,
            history,
            clock,
            PlannerConfig(trigger="every", every_steps=1),
            execution=ExecutionConfig(mode="async"),
        )
        p.prime(obs(0), 10.0)
        assert p.chunk_size == 5 and history.chunk_size == 5
        p.begin(0.0)
        for k in (1, 2):  # on the simulated clock a request runs when it is offered
            clock.advance(0.2)
            p.offer(obs(k, clock.now()))
        assert p.stats.chunks >= 2  # the primed one and the second answer (5 actions)
        assert p.stats.invalid["shape"] >= 1  # the third answered 4: refused, counted
    finally:
        inf.close()
