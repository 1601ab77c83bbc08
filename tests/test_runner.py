"""Runner: composes planner, history, loop and driver; parks the driver whatever happens."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from doubles import RecordingDriver, RecordingStage, StepSource, StepTaggedPolicy, decode_step

from vote_ctrl.config import load_config
from vote_ctrl.control.faults import ControlFault
from vote_ctrl.runtime.runner import Runner, build_clock, latency_model, lateness_model
from vote_ctrl.timing import Constant, Exponential, LogNormal, Normal, SimClock, WallClock


def config(*overrides: str):  # type: ignore[no-untyped-def]
    return load_config(overrides=["control.action_hz=46", *overrides]).config


def test_runner_runs_an_episode_and_parks_the_driver() -> None:
    drv = RecordingDriver()
    stage = RecordingStage()
    r = Runner(config("latency.constant_s=0.1"), StepTaggedPolicy(16), action_stage=stage,
               source=StepSource(), driver=drv)
    res = r.run(duration_s=5.0)
    assert drv.calls == ["connect", "enable", "hold", "close"]
    assert res.initial_state is not None and res.planner_stopped_cleanly
    assert len(res.loop.action) == 230 and res.planner.chunks > 30
    assert all(decode_step(a) == k for k, _, a in stage.applied)
    assert res.realtime is None  # virtual clock: no real-time measures needed


def test_estop_fault_estops_the_driver() -> None:
    class FaultyServo:
        def servo(self, j: int, now_s: float) -> None:
            if j == 100:
                raise ControlFault("tracking_error", "joint 2 is 0.3 rad off its command")

    drv = RecordingDriver()
    r = Runner(config(), StepTaggedPolicy(16), action_stage=RecordingStage(),
               source=StepSource(), servo_stage=FaultyServo(), driver=drv)
    res = r.run(duration_s=5.0)
    assert drv.calls == ["connect", "enable", "estop", "close"]
    assert res.loop.stopped_by == "fault:tracking_error"
    assert res.faults[0].kind == "tracking_error" and res.faults[0].estop


def test_an_exception_in_a_stage_still_parks_the_driver_and_stops_the_planner() -> None:
    class Broken(RecordingStage):
        def apply(self, k: int, action: np.ndarray, now_s: float) -> None:
            raise RuntimeError("bug in a stage")

    drv = RecordingDriver()
    r = Runner(config("latency.constant_s=0.0"), StepTaggedPolicy(8), action_stage=Broken(),
               source=StepSource(), driver=drv)
    with pytest.raises(RuntimeError, match="bug in a stage"):
        r.run(duration_s=2.0)
    assert drv.calls[-2:] == ["estop", "close"]
    assert not r.planner.running


def test_stale_policy_stop_holds_not_estops() -> None:
    drv = RecordingDriver()
    r = Runner(config("watchdog.stale_timeout_s=0.3", "latency.constant_s=0.05"),
               StepTaggedPolicy(8, fail_after=3), action_stage=RecordingStage(),
               source=StepSource(), driver=drv)
    res = r.run(duration_s=20.0)
    assert res.loop.stopped_by == "fault:stale_policy"
    assert drv.calls == ["connect", "enable", "hold", "close"]
    assert res.planner.errors >= 1


def test_models_and_clock_from_config() -> None:
    c = config("latency.model=lognormal", "latency.median_s=0.2", "lateness.model=exponential",
               "lateness.exp_mean_s=0.003", "run.seed=4")
    assert isinstance(latency_model(c.latency, 4), LogNormal)
    assert isinstance(lateness_model(c.lateness, 4), Exponential)
    clock = build_clock(c)
    assert isinstance(clock, SimClock)
    assert isinstance(latency_model(config("latency.model=normal").latency, 0), Normal)
    assert isinstance(latency_model(config().latency, 0), Constant)
    assert lateness_model(config().lateness, 0) is None
    assert isinstance(build_clock(dataclasses.replace(c, run=dataclasses.replace(
        c.run, clock="wall"))), WallClock)
    from vote_ctrl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"latency\.trace_path"):
        latency_model(config("latency.model=trace").latency, 0)


def test_wall_clock_run_is_real_time() -> None:
    import time

    c = config("run.clock=wall", "latency.constant_s=0.0")
    stage = RecordingStage()
    r = Runner(c, StepTaggedPolicy(16), action_stage=stage, source=StepSource())
    t = time.monotonic()
    res = r.run(duration_s=1.0)
    elapsed = time.monotonic() - t
    assert 0.95 < elapsed < 3.0
    assert 44 <= len(res.loop.action) <= 46
    assert res.realtime is not None
    assert all(decode_step(a) == k for k, _, a in stage.applied)
    assert len(stage.applied) > 20  # real inference is fast here: most steps covered
