"""The composition root shared by ``sim`` and ``hw``: planner + chunk history + control loop +
driver, built from one configuration (DESIGN.md section 2).

Life cycle: ``driver.connect()`` (reads only) -> ``driver.enable()`` -> planner start ->
control loop -> planner stop -> ``driver.estop()`` after an e-stop fault, else
``driver.hold()`` -> ``driver.close()``. Whatever happens (policy errors, faults, Ctrl-C), the
records are returned so the run can be written.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vote_ctrl.chunks import ChunkHistory, HistoryStats
from vote_ctrl.config import Config, LatencyConfig, LatenessConfig
from vote_ctrl.control.faults import ControlFault, Fault
from vote_ctrl.control.loop import (
    ActionStage,
    ControlLoop,
    LoopResult,
    ObservationSource,
    ServoStage,
)
from vote_ctrl.drivers.base import Driver, JointState
from vote_ctrl.ensemble import ensemble_from_config
from vote_ctrl.policy.base import Observation, Policy
from vote_ctrl.runtime.planner import ChunkRecord, Planner, PlannerStats
from vote_ctrl.timing.clock import Clock, SimClock, WallClock
from vote_ctrl.timing.models import (
    Constant,
    Exponential,
    LogNormal,
    Normal,
    TimeModel,
    Trace,
    load_trace,
)
from vote_ctrl.timing.realtime import RealtimeReport, realtime_thread

log = logging.getLogger(__name__)

# Stream ids of the run seed: every random source draws from its own stream.
STREAM_LATENCY = 1
STREAM_LATENESS = 2


def stream_seed(seed: int, stream: int) -> int:
    """A seed for one named random stream of a run (independent of the others)."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0])


def latency_model(cfg: LatencyConfig, seed: int) -> TimeModel:
    """The policy-latency model of ``[latency]`` (seconds)."""
    s = stream_seed(seed, STREAM_LATENCY)
    if cfg.model == "constant":
        return Constant(max(cfg.constant_s, cfg.min_s))
    if cfg.model == "normal":
        return Normal(cfg.mean_s, cfg.std_s, s, floor_s=cfg.min_s)
    if cfg.model == "lognormal":
        return LogNormal(cfg.median_s, cfg.sigma, s, floor_s=cfg.min_s)
    if not cfg.trace_path:
        from vote_ctrl.errors import ConfigError

        raise ConfigError("configuration", "latency.trace_path",
                          "expected a file of recorded latencies for latency.model = 'trace'")
    return Trace(load_trace(cfg.trace_path), s, floor_s=cfg.min_s)


def lateness_model(cfg: LatenessConfig, seed: int) -> TimeModel | None:
    """The tick-lateness model of ``[lateness]`` (None for ``model = "none"``)."""
    s = stream_seed(seed, STREAM_LATENESS)
    if cfg.model == "none":
        return None
    if cfg.model == "constant":
        return Constant(cfg.constant_s)
    if cfg.model == "normal":
        return Normal(cfg.mean_s, cfg.std_s, s)
    return Exponential(cfg.exp_mean_s, s)


def build_clock(config: Config) -> Clock:
    """SimClock (seeded lateness and latency models) or WallClock, per ``run.clock``."""
    if config.run.clock == "sim":
        return SimClock(
            lateness=lateness_model(config.lateness, config.run.seed),
            latency=latency_model(config.latency, config.run.seed),
        )
    return WallClock.from_config(config.realtime)


def build_history(config: Config, chunk_size: int | None = None) -> ChunkHistory:
    return ChunkHistory(
        config.chunks.action_dim,
        config.chunks.capacity,
        max_abs=config.chunks.max_abs,
        chunk_size=chunk_size,
    )


@dataclass
class RunResult:
    """What one run produced (the run log is written from this)."""

    loop: LoopResult
    planner: PlannerStats
    chunks: list[ChunkRecord]
    history: HistoryStats
    initial_state: JointState | None
    realtime: RealtimeReport | None
    planner_stopped_cleanly: bool
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def faults(self) -> list[Any]:
        return self.loop.faults


class Runner:
    """Composes planner, chunk history, control loop and driver for one run.

    Args:
        config: resolved configuration.
        policy: the policy the planner runs.
        action_stage: receives one action per step (EE -> IK in the full stack).
        source: builds observations (a state snapshot; rendering goes in ``prepare``).
        servo_stage: servo-rate stage (Ruckig -> safety -> driver in the full stack).
        driver: the arm (None for pure timing runs).
        clock: defaults to :func:`build_clock` of the configuration.
        prepare: run on the planner thread before predict (e.g. rendering).
        on_start: called with the measured state after ``connect``/``enable``, before the
            loop (stages start from the measured joints, warm up).
        wind_down: called after the loop ends without an e-stop fault (Ctrl-C, stale policy,
            end of the episode) to bring the arm to rest before the driver holds.
    """

    def __init__(
        self,
        config: Config,
        policy: Policy,
        *,
        action_stage: ActionStage,
        source: ObservationSource,
        servo_stage: ServoStage | None = None,
        driver: Driver | None = None,
        clock: Clock | None = None,
        prepare: Callable[[Observation], Observation] | None = None,
        on_start: Callable[[JointState], None] | None = None,
        wind_down: Callable[[], None] | None = None,
    ) -> None:
        self.config = config
        self.on_start = on_start
        self.wind_down = wind_down
        self.clock = clock if clock is not None else build_clock(config)
        self.history = build_history(config, policy.chunk_size)
        self.planner = Planner(
            policy,
            self.history,
            self.clock,
            trigger=config.planner.trigger,
            every_steps=config.planner.every_steps,
            step_offset=config.control.step_offset,
            prepare=prepare,
            stop_timeout_s=config.planner.stop_timeout_s,
        )
        self.loop = ControlLoop(
            self.clock,
            self.history,
            ensemble_from_config(config.ensemble),
            config.control,
            config.watchdog,
            action_stage=action_stage,
            servo_stage=servo_stage,
            observer=self.planner,
            source=source,
        )
        self.driver = driver

    def run(
        self,
        *,
        duration_s: float | None = None,
        max_steps: int | None = None,
        until: Callable[[], bool] | None = None,
        stop: Callable[[], str | None] | None = None,
    ) -> RunResult:
        """Run one episode; always stops the planner and parks the driver."""
        initial: JointState | None = None
        driver = self.driver
        if driver is not None:
            initial = driver.connect()
            driver.enable()
        rt_report: RealtimeReport | None = None
        estop = False
        try:
            if self.on_start is not None and initial is not None:
                self.on_start(initial)
        except BaseException:
            if driver is not None:
                driver.hold()
                driver.close()
            raise
        self.planner.start()
        try:
            rt = self.config.realtime
            ctx = (
                realtime_thread(
                    sched_fifo=rt.sched_fifo,
                    fifo_priority=rt.fifo_priority,
                    timer_slack_ns=rt.timer_slack_ns,
                    switch_interval_s=rt.hold_switch_interval_s,
                    spin_s=rt.spin_s,
                )
                if not self.clock.is_virtual
                else contextlib.nullcontext(None)
            )
            with ctx as rt_report:
                lead = 0.0 if self.clock.is_virtual else self.config.realtime.start_lead_s
                result = self.loop.run(
                    t0_s=self.clock.now() + lead, duration_s=duration_s, max_steps=max_steps,
                    until=until, stop=stop,
                )
            estop = any(f.estop for f in result.faults)
            if not estop and self.wind_down is not None:
                try:
                    self.wind_down()
                except ControlFault as exc:  # a fault while coming to rest still e-stops
                    estop = True
                    result.faults.append(Fault(self.clock.now(), -1, exc.kind, str(exc), True))
        except BaseException:
            estop = True
            raise
        finally:
            clean = self.planner.stop()
            if driver is not None:
                try:
                    if estop:
                        driver.estop()
                    else:
                        driver.hold()
                finally:
                    driver.close()
        for f in result.faults:
            log.warning("fault at step %d (t=%.3f s): %s", f.step, f.t_s, f.message)
        return RunResult(
            loop=result,
            planner=self.planner.stats,
            chunks=list(self.planner.records),
            history=self.history.stats,
            initial_state=initial,
            realtime=rt_report,
            planner_stopped_cleanly=clean,
        )
