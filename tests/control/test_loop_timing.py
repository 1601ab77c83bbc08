"""Timing-jitter tests of the control loop at 46 Hz (the paper's edge throughput) on SimClock.

Every chunk comes from a real Planner (the policy on its thread) and enters a real
ChunkHistory; the policy tags
each action with the step it is for (tests/doubles.py), so an executed action tells which
step it was predicted for and stale execution cannot hide.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from doubles import RecordingStage, StepSource, StepTaggedPolicy, decode_step

from vote_ctrl.chunks import ChunkHistory
from vote_ctrl.control.loop import ControlLoop, LoopResult
from vote_ctrl.control.settings import ControlConfig, WatchdogConfig
from vote_ctrl.ensemble import make_ensemble
from vote_ctrl.runtime.host import PolicyAsHost
from vote_ctrl.runtime.inference import ThreadInference
from vote_ctrl.runtime.planner import Planner
from vote_ctrl.runtime.settings import ExecutionConfig, PlannerConfig
from vote_ctrl.timing import Constant, Exponential, LogNormal, Normal, SimClock, TimeModel

HZ = 46.0
PERIOD = 1.0 / HZ


def run_loop(
    *,
    seconds: float,
    latency: TimeModel | None = None,
    lateness: TimeModel | None = None,
    chunk: int = 16,
    trigger: str = "idle",
    every: int = 4,
    ensemble: str = "vote",
    max_committee: int = 8,
    first_chunk_timeout_s: float = 30.0,
    stale_timeout_s: float = 1.0,
    on_fault: str = "hold",
    policy: StepTaggedPolicy | None = None,
    servo_hz: float | None = None,
) -> tuple[LoopResult, Planner, ChunkHistory, RecordingStage]:
    clock = SimClock(lateness=lateness, latency=latency or Constant(0.05))
    history = ChunkHistory(7, 64, max_abs=[1.0] * 7)
    pol = policy or StepTaggedPolicy(chunk)
    inference = ThreadInference(PolicyAsHost(pol)).start()
    planner = Planner(
        inference,
        history,
        clock,
        PlannerConfig(trigger=trigger, every_steps=every),  # type: ignore[arg-type]
        execution=ExecutionConfig(mode="async"),  # these tests are about async timing
        action_hz=HZ,
    )
    stage = RecordingStage()

    class NullServo:
        def __init__(self) -> None:
            self.ticks = 0

        def servo(self, j: int, now_s: float) -> None:
            self.ticks += 1

    loop = ControlLoop(
        clock,
        history,
        make_ensemble(ensemble),
        ControlConfig(action_hz=HZ, servo_hz=servo_hz or 500.0, max_committee=max_committee),
        WatchdogConfig(
            stale_timeout_s=stale_timeout_s,
            first_chunk_timeout_s=first_chunk_timeout_s,
            on_fault=on_fault,
        ),  # type: ignore[arg-type]
        action_stage=stage,
        servo_stage=NullServo() if servo_hz else None,
        observer=planner,
        source=StepSource(),
    )
    try:
        result = loop.run(duration_s=seconds)
    finally:
        assert planner.stop()
        inference.close()
    return result, planner, history, stage


def assert_never_stale(result: LoopResult, planner: Planner, stage: RecordingStage) -> None:
    """Each executed action was predicted for the step of its tick, by a chunk already ready."""
    rec = result.action
    steps = rec["step"]
    applied = {k: a for k, _, a in stage.applied}
    ready = {r.request_id: r.t_ready_s for r in planner.records}
    for i in np.flatnonzero(rec["committee"] > 0):
        k = int(steps[i])
        assert decode_step(applied[k]) == k
        assert decode_step(rec["action"][i]) == k
        assert ready[int(rec["newest_chunk"][i])] <= rec["t_start_s"][i]
        assert ready[int(rec["oldest_chunk"][i])] <= rec["t_start_s"][i]
    assert len(applied) == int(np.sum(rec["committee"] > 0))


@pytest.mark.slow
def test_no_jitter_exactly_46_ticks_per_second_for_600_s() -> None:
    result, planner, _, stage = run_loop(seconds=600.0)
    rec = result.action
    t = rec["t_start_s"] - result.t0_s
    assert len(rec) == 46 * 600
    per_second = np.bincount(np.floor(t).astype(int), minlength=600)
    assert per_second.shape == (600,) and np.all(per_second == 46)
    assert result.action_misses == 0 and not rec["missed"].any()
    # Zero drift: every tick starts exactly at its absolute deadline t0 + k / 46.
    np.testing.assert_array_equal(rec["t_start_s"], rec["t_deadline_s"])
    np.testing.assert_array_equal(rec["step"], np.arange(46 * 600))
    assert rec["t_start_s"][-1] - result.t0_s == (46 * 600 - 1) / 46.0
    jit = result.action_jitter(HZ)
    assert jit.period_error.max_us < 1e-3 and jit.achieved_hz == pytest.approx(46.0, abs=1e-9)
    assert_never_stale(result, planner, stage)


@pytest.mark.slow
def test_normal_lateness_reported_p99_matches_the_injected_distribution() -> None:
    model = Normal(0.0, 0.002, seed=7)
    result, planner, _, stage = run_loop(seconds=600.0, lateness=model)
    jit = result.action_jitter(HZ)
    assert jit.lateness is not None
    expected_p99_us = model.quantile(0.99) * 1e6  # 2.326 sigma = 4653 us
    # 27,600 draws: the standard error of the p99 estimate is ~1 %; allow 4 %.
    assert jit.lateness.p99_us == pytest.approx(expected_p99_us, rel=0.04)
    assert jit.lateness.p50_us == pytest.approx(0.0, abs=1.0)  # half the draws clip to 0
    assert jit.lateness.p90_us == pytest.approx(model.quantile(0.9) * 1e6, rel=0.04)
    # Period error |l_k - l_(k-1)|: bounded by the sum of two lateness draws.
    assert jit.period_error.p99_us <= 2 * jit.lateness.p999_us
    assert result.action_misses == 0  # sigma 2 ms never reaches one period (21.7 ms)
    assert len(result.action) == 46 * 600
    assert_never_stale(result, planner, stage)


def test_late_ticks_count_misses_and_execute_the_current_step() -> None:
    # Exponential lateness, mean 6 ms: P(late > 21.7 ms) = exp(-3.62) ~ 2.7 % of ticks.
    result, planner, _, stage = run_loop(
        seconds=300.0, lateness=Exponential(0.006, seed=3), chunk=24
    )
    rec = result.action
    late = rec["t_start_s"] - rec["t_deadline_s"]
    steps = rec["step"]
    # The step is derived from the clock, not from a tick counter.
    np.testing.assert_array_equal(steps, np.floor((rec["t_start_s"] - result.t0_s) * HZ + 1e-9))
    # A tick later than one period is a miss; the steps it skipped are counted.
    missed = rec["missed"]
    np.testing.assert_array_equal(missed > 0, late >= PERIOD - 1e-12)
    assert missed.sum() == result.action_misses == steps[-1] + 1 - len(rec)
    assert 0.01 < np.mean(missed > 0) < 0.05
    np.testing.assert_array_equal(np.diff(steps), 1 + missed[1:])
    # The late tick executes the action of the current step, never the missed one.
    executed = {k for k, _, _ in stage.applied}
    skipped = set(range(int(steps[-1]) + 1)) - set(steps.tolist())
    assert skipped and not (executed & skipped)
    assert_never_stale(result, planner, stage)
    assert result.action_jitter(HZ).misses == result.action_misses


def expected_committee(
    k: int, obs_steps: list[int], ready_steps: list[float], n: int, max_n: int
) -> int:
    """Chunks released by tick k (ready time <= k / hz) that cover step k."""
    count = sum(1 for o, r in zip(obs_steps, ready_steps, strict=True) if r <= k and o <= k < o + n)
    return min(count, max_n)


@pytest.mark.parametrize(
    "chunk, trigger, every", [(48, "idle", 4), (48, "every", 20), (40, "every", 17)]
)
def test_346_ms_latency_committee_sizes_match_the_arithmetic(
    chunk: int, trigger: str, every: int
) -> None:
    lat = 0.346
    d = lat * HZ  # 15.92 steps of delay
    result, planner, history, stage = run_loop(
        seconds=60.0, latency=Constant(lat), chunk=chunk, trigger=trigger, every=every
    )
    # Observation steps: idle -> the first tick at or after the previous chunk is ready, i.e.
    # every ceil(d) = 16 steps; every -> every `every` steps (never busy: every > d).
    step_gap = math.ceil(d) if trigger == "idle" else every
    n_steps = len(result.action)
    obs = list(range(0, n_steps, step_gap))
    assert [r.step_obs for r in planner.records] == obs
    ready = [o + d for o in obs]
    got = result.action["committee"]
    want = [expected_committee(k, obs, ready, chunk, 8) for k in range(n_steps)]
    np.testing.assert_array_equal(got, want)
    assert max(want) >= 2  # overlapping chunks vote
    # The first ceil(d) steps of every chunk were never usable: dropped as stale.
    assert history.stats.stale_predictions_dropped >= (len(obs) - 1) * math.ceil(d)
    assert_never_stale(result, planner, stage)


@pytest.mark.parametrize("lat", [0.346, 0.5])
def test_latency_beyond_the_chunk_horizon_holds_and_reports(lat: float) -> None:
    # Chunk 16 at 46 Hz spans 16 / 46 = 0.3478 s. With 346 ms of latency a chunk is ready
    # 15.92 steps after its observation: the first tick that could use it is step 16, one past
    # its last action. Nothing is ever executable; the watchdog holds and reports.
    result, planner, history, stage = run_loop(
        seconds=10.0, latency=Constant(lat), chunk=16, first_chunk_timeout_s=2.0, on_fault="hold"
    )
    rec = result.action
    assert not stage.applied and len(stage.held) == len(rec) == 460
    assert np.all(rec["committee"] == 0) and np.all(rec["held"])
    # Idle trigger: one observation every ceil(lat * 46) steps, each chunk wholly stale.
    assert planner.stats.chunks == math.ceil(len(rec) / math.ceil(lat * HZ))
    # Every released chunk was dropped as stale; the last may still be in flight at the end.
    assert len(history.pending()) <= 1 and not history.visible()
    assert history.stats.rejected["stale"] + len(history.pending()) == planner.stats.chunks
    faults = [f for f in result.faults if f.kind == "stale_policy"]
    assert len(faults) == 1  # reported once per outage
    assert 2.0 < faults[0].t_s - result.t0_s <= 2.0 + PERIOD + 1e-9  # first tick past 2 s
    assert "no prediction covers step" in faults[0].message


def test_watchdog_stops_the_run_when_the_policy_dies() -> None:
    pol = StepTaggedPolicy(16, fail_after=5)
    result, planner, _, stage = run_loop(
        seconds=30.0, latency=Constant(0.1), policy=pol, stale_timeout_s=0.5, on_fault="stop"
    )
    assert planner.stats.errors > 0 and "policy died" in planner.stats.last_error
    assert result.stopped_by == "fault:stale_policy"
    fault = result.faults[-1]
    last_covered = result.action["t_start_s"][result.action["committee"] > 0][-1]
    assert 0.5 < fault.t_s - last_covered <= 0.5 + PERIOD + 1e-9
    assert result.held_steps > 0 and stage.held
    assert_never_stale(result, planner, stage)


def test_same_seed_gives_an_identical_per_tick_record() -> None:
    def once(seed: int) -> dict[str, np.ndarray]:
        result, planner, _, _ = run_loop(
            seconds=120.0,
            latency=LogNormal(0.2, 0.4, seed),
            lateness=Normal(0.0, 0.004, seed),
            chunk=16,
            servo_hz=500.0,
        )
        cols = result.action.as_arrays()
        cols.pop("compute_s")  # real CPU time, not part of the simulated record
        cols.update(
            {f"servo_{k}": v for k, v in result.servo.as_arrays().items() if k != "compute_s"}
        )
        cols["chunk_ready"] = np.array([r.t_ready_s for r in planner.records])
        return cols

    a, b, c = once(11), once(11), once(12)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert not np.array_equal(a["t_start_s"], c["t_start_s"])


def test_servo_and_action_grids_share_one_time_base() -> None:
    result, planner, _, stage = run_loop(seconds=20.0, servo_hz=500.0)
    assert len(result.action) == 46 * 20 and len(result.servo) == 500 * 20
    assert result.servo_misses == 0 and result.action_misses == 0
    np.testing.assert_array_equal(result.servo["t_start_s"], result.servo["t_deadline_s"])
    np.testing.assert_array_equal(result.servo["tick"], np.arange(500 * 20))
    assert_never_stale(result, planner, stage)


def test_random_latency_and_lateness_never_execute_stale_predictions() -> None:
    result, planner, history, stage = run_loop(
        seconds=300.0,
        latency=LogNormal(0.1, 0.5, 5),
        lateness=Exponential(0.004, 6),
        chunk=16,
        ensemble="average",
        trigger="every",
        every=3,
    )
    assert planner.stats.superseded > 0  # latency > 3 steps: newer observations replaced
    assert history.stats.stale_predictions_dropped > 0
    assert (result.action["committee"] > 0).mean() > 0.3
    assert_never_stale(result, planner, stage)


def result_steps(stage: RecordingStage) -> list[tuple[int, float]]:
    return [*stage.held, *((k, t) for k, t, _ in stage.applied)]


@pytest.mark.slow
def test_records_grow_past_their_initial_capacity_without_losing_rows() -> None:
    # An open-ended run (no duration or step limit: it stops when `until` says so) starts with a
    # record for 60 s and grows.
    clock = SimClock(latency=Constant(0.0))
    history = ChunkHistory(7, 64)
    inference = ThreadInference(PolicyAsHost(StepTaggedPolicy(16))).start()
    planner = Planner(inference, history, clock, PlannerConfig())
    stage = RecordingStage()
    loop = ControlLoop(
        clock,
        history,
        make_ensemble("vote"),
        ControlConfig(action_hz=HZ),
        WatchdogConfig(),
        action_stage=stage,
        observer=planner,
        source=StepSource(),
    )
    try:
        result = loop.run(until=lambda: len(result_steps(stage)) >= 5000)
    finally:
        planner.stop()
        inference.close()
    assert result.stopped_by == "until" and len(result.action) == 5000
    np.testing.assert_array_equal(result.action["step"], np.arange(5000))
    np.testing.assert_allclose(result.action["t_start_s"], np.arange(5000) / HZ)
    assert [decode_step(a) for a in result.action["action"][1:]] == list(range(1, 5000))
