"""Runner: the episode life cycle (warm, prime, enable, loop, wind-down, park) whatever
happens: faults, stage bugs, a policy that never starts, stop requests, a second signal."""

from __future__ import annotations

import dataclasses
import signal
import time
from collections.abc import Iterator

import numpy as np
import pytest
from doubles import RecordingDriver, RecordingStage, StepSource, decode_step, start

from vote_ctrl.config import load_config
from vote_ctrl.control.faults import ControlFault
from vote_ctrl.runtime.clocks import build_clock, latency_model, lateness_model
from vote_ctrl.runtime.inference import Inference
from vote_ctrl.runtime.runner import Runner
from vote_ctrl.runtime.signals import EmergencyStop, StopRequest
from vote_ctrl.runtime.stack import BareStack
from vote_ctrl.timing import Constant, Exponential, LogNormal, Normal, SimClock, WallClock


def config(*overrides: str):  # type: ignore[no-untyped-def]
    return load_config(overrides=["control.action_hz=46", *overrides]).config


@pytest.fixture
def inference() -> Iterator[Inference]:
    inf = start("thread", "step_tagged", chunk_size=16)
    yield inf
    inf.close()


class TrackingStack(BareStack):
    """Bare stages that record the life-cycle calls the runner makes."""

    def __init__(
        self,
        action_stage: RecordingStage,
        servo_stage: object = None,
        calls: list[str] | None = None,
        wind: bool = True,
    ) -> None:
        super().__init__(action_stage, servo_stage)  # type: ignore[arg-type]
        self.calls = calls if calls is not None else []
        self.wind = wind

    def warm_up(self, q: np.ndarray) -> None:
        self.calls.append("warm_up")

    def start(self, q: np.ndarray) -> None:
        self.calls.append("start")

    def wind_down(self, clock) -> bool:  # type: ignore[no-untyped-def]
        self.calls.append("wind_down")
        return self.wind


def test_runner_runs_an_episode_and_parks_the_driver(inference: Inference) -> None:
    drv = RecordingDriver()
    stage = RecordingStage()
    stack = TrackingStack(stage)
    cfg = config("latency.constant_s=0.1", "execution.mode=async")  # 0.1 s is 5 steps at 46 Hz
    r = Runner(cfg, stack, inference, source=StepSource(), driver=drv)
    res = r.run(duration_s=5.0)
    assert drv.calls == ["connect", "enable", "hold", "close"]
    assert stack.calls == ["warm_up", "start", "wind_down"]
    assert res.started and res.rested and not res.estopped and res.planner_stopped_cleanly
    assert len(res.loop.action) == 230 and res.planner.chunks > 30
    assert all(decode_step(a) == k for k, _, a in stage.applied)
    # Warm start: the primed chunk covers step 0, so no step is held at the start.
    assert res.chunks[0].primed and stage.applied[0][0] == 0 and not stage.held
    assert res.realtime is None  # virtual clock: no real-time measures needed


def test_estop_fault_estops_the_driver(inference: Inference) -> None:
    class FaultyServo:
        def servo(self, j: int, now_s: float) -> None:
            if j == 100:
                raise ControlFault("tracking_error", "joint 2 is 0.3 rad off its command")

    drv = RecordingDriver()
    stack = TrackingStack(RecordingStage(), FaultyServo())
    res = Runner(config(), stack, inference, source=StepSource(), driver=drv).run(duration_s=5.0)
    assert drv.calls == ["connect", "enable", "estop", "close"]
    assert "wind_down" not in stack.calls and res.estopped and not res.rested
    assert res.loop.stopped_by == "fault:tracking_error"
    assert res.faults[0].kind == "tracking_error" and res.faults[0].estop


def test_an_exception_in_a_stage_still_parks_the_driver(inference: Inference) -> None:
    class Broken(RecordingStage):
        def apply(self, k: int, action: np.ndarray, now_s: float) -> None:
            raise RuntimeError("bug in a stage")

    drv = RecordingDriver()
    r = Runner(
        config("latency.constant_s=0.0"),
        TrackingStack(Broken()),
        inference,
        source=StepSource(),
        driver=drv,
    )
    with pytest.raises(RuntimeError, match="bug in a stage"):
        r.run(duration_s=2.0)
    assert drv.calls[-2:] == ["estop", "close"]


def test_a_policy_that_cannot_start_never_enables_the_arm() -> None:
    inf = start("thread", "flaky", chunk_size=4)  # its first answer raises
    try:
        drv = RecordingDriver()
        res = Runner(
            config(), TrackingStack(RecordingStage()), inf, source=StepSource(), driver=drv
        ).run(duration_s=2.0)
    finally:
        inf.close()
    assert drv.calls == ["connect", "close"]  # read, never energized
    assert not res.started and res.loop.stopped_by == "fault:policy_not_ready"
    assert "ZeroDivisionError" in res.faults[0].message and len(res.loop.action) == 0


def test_stale_policy_stop_holds_not_estops() -> None:
    inf = start("thread", "hanging", chunk_size=8, answer=3)
    try:
        drv = RecordingDriver()
        cfg = config(
            "watchdog.stale_timeout_s=0.3",
            "latency.constant_s=0.05",
            "planner.virtual_timeout_s=0.5",
            "planner.stop_timeout_s=0.2",
        )
        res = Runner(
            cfg, TrackingStack(RecordingStage()), inf, source=StepSource(), driver=drv
        ).run(duration_s=20.0)
    finally:
        inf.close()
    assert res.loop.stopped_by == "fault:stale_policy"
    assert drv.calls == ["connect", "enable", "hold", "close"]
    assert res.planner.hung == 1 and res.loop.held_steps > 0


def test_a_stop_request_ends_the_loop_and_rests_the_arm(inference: Inference) -> None:
    stop = StopRequest()

    class StopAt(RecordingStage):
        def apply(self, k: int, action: np.ndarray, now_s: float) -> None:
            super().apply(k, action, now_s)
            if k == 20:
                stop.request(signal.SIGTERM)

    drv = RecordingDriver()
    stack = TrackingStack(StopAt())
    res = Runner(config(), stack, inference, source=StepSource(), driver=drv).run(
        duration_s=10.0, stop=stop
    )
    assert res.loop.interrupted and res.loop.stopped_by == "SIGTERM"
    assert len(res.loop.action) == 21 and stack.calls[-1] == "wind_down" and res.rested
    assert drv.calls == ["connect", "enable", "hold", "close"] and stop.exit_code == 143


def test_a_second_signal_during_the_wind_down_estops_at_once(inference: Inference) -> None:
    stop = StopRequest()

    class SecondSignal(TrackingStack):
        def wind_down(self, clock) -> bool:  # type: ignore[no-untyped-def]
            self.calls.append("wind_down")
            stop.request(signal.SIGINT)  # raises EmergencyStop: the arm is moving
            raise AssertionError("not reached")

    class StopAt(RecordingStage):
        def apply(self, k: int, action: np.ndarray, now_s: float) -> None:
            super().apply(k, action, now_s)
            if k == 5:
                stop.request(signal.SIGHUP)

    drv = RecordingDriver()
    res = Runner(config(), SecondSignal(StopAt()), inference, source=StepSource(), driver=drv).run(
        duration_s=10.0, stop=stop
    )
    assert drv.calls == ["connect", "enable", "estop", "close"]
    assert res.estopped and not res.rested and res.loop.stopped_by == "SIGHUP"
    assert res.faults[-1].kind == "emergency_stop" and stop.second == "SIGINT"
    assert len(res.loop.action) == 6  # what ran is still recorded
    assert not stop.moving
    with pytest.raises(EmergencyStop):  # (what the handler does while the arm moves)
        s = StopRequest()
        s.request(signal.SIGTERM)
        s.moving = True
        s.request(signal.SIGTERM)


def test_models_and_clock_from_config() -> None:
    c = config(
        "latency.model=lognormal",
        "latency.median_s=0.2",
        "lateness.model=exponential",
        "lateness.exp_mean_s=0.003",
        "run.seed=4",
    )
    assert isinstance(latency_model(c.latency, 4), LogNormal)
    assert isinstance(lateness_model(c.lateness, 4), Exponential)
    clock = build_clock(c)
    assert isinstance(clock, SimClock)
    assert isinstance(latency_model(config("latency.model=normal").latency, 0), Normal)
    assert isinstance(latency_model(config().latency, 0), Constant)
    assert lateness_model(config().lateness, 0) is None
    assert isinstance(
        build_clock(dataclasses.replace(c, run=dataclasses.replace(c.run, clock="wall"))), WallClock
    )
    from vote_ctrl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"latency\.trace_path"):
        latency_model(config("latency.model=trace").latency, 0)


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_wall_clock_run_is_real_time(mode: str) -> None:
    inf = start(mode, "step_tagged", chunk_size=16)
    try:
        c = config("run.clock=wall", "latency.constant_s=0.0")
        stage = RecordingStage()
        r = Runner(c, TrackingStack(stage), inf, source=StepSource())
        t = time.monotonic()
        res = r.run(duration_s=1.0)
        elapsed = time.monotonic() - t
    finally:
        inf.close()
    # What holds however loaded the machine is (how close to the deadlines the ticks start is
    # measured by `vote-ctrl bench loop` and `bench clock`, not asserted here): the loop never
    # runs ahead of the wall clock, never runs more ticks than its 46 Hz grid has, runs each
    # tick at its own deadline or after it, and executes the action predicted for its step.
    assert elapsed >= 1.0 - 1e-3
    act = res.loop.action
    assert 1 <= len(act) <= 46
    # a tick's deadline is the one it was due at; woken late, it runs the step of its wake-up
    # and counts the steps it skipped (a loaded machine skips some)
    due = act["step"] - act["missed"]
    np.testing.assert_allclose(act["t_deadline_s"] - res.loop.t0_s, due / 46.0, atol=1e-9)
    assert (act["t_start_s"] >= act["t_deadline_s"]).all()
    assert np.all(np.diff(act["step"]) >= 1)
    assert res.realtime is not None and res.cpus is not None
    assert stage.applied and all(decode_step(a) == k for k, _, a in stage.applied)
    assert res.inference["mode"] == mode
