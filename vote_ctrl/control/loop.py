"""The control loop: one action per action tick, one setpoint per servo tick.

Two absolute deadline grids share one start time ``t0`` (docs/design.md, 'Time')::

    action tick k: t0 + k / action_hz      servo tick j: t0 + j / servo_hz

The loop sleeps until the earlier of the two next deadlines. On waking, the step index is
derived from the clock, ``k = floor((now - t0) * action_hz)``, never from a tick counter: a
tick that wakes more than one period late executes the action that belongs to *now* and counts
the steps it skipped as missed deadlines.

At a servo tick it runs the servo stage (smoothing, safety filter, driver). At an action tick
the loop (1) offers an observation to the planner when it asks for one, (2) releases chunks
that became ready, (3) asks the chunk history for the committee of step k, (4) combines it with
the ensemble and hands the action to the action stage, or holds when nothing covers k
(stale-policy watchdog). When both fall due at once (every servo_hz / action_hz ticks) the
servo tick runs first: its deadline is the hard one, and the action tick's work (observation,
EE, IK; its cost is measured by ``vote-ctrl bench pipeline``, ``action_tick``) then delays
nothing until the next servo deadline. The new joint target reaches the smoother one servo
tick later (2 ms at 500 Hz).

Stopping: ``stop()`` (e.g. a signal handler's request) is polled at every tick, so a request
ends the loop within one servo period; the reason it returns becomes ``stopped_by``.
Stages are injected; the loop never imports the planner.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from vote_ctrl.chunks import ChunkHistory
from vote_ctrl.control.faults import ControlFault, Fault
from vote_ctrl.control.record import TickRecord
from vote_ctrl.control.settings import ControlConfig, WatchdogConfig
from vote_ctrl.control.watchdog import PolicyState, StalePolicyWatchdog
from vote_ctrl.ensemble import Ensemble
from vote_ctrl.policy.base import Observation
from vote_ctrl.timing.clock import Clock, step_at, step_time
from vote_ctrl.timing.jitter import JitterStats, jitter_stats

# -- stage protocols ---------------------------------------------------------------------------


@runtime_checkable
class ObservationSink(Protocol):
    """Receives observations (the planner). ``poll`` runs at every servo tick: it takes in
    answers that arrived (cheap when there are none), so the action tick has less to do."""

    def wants_observation(self, k: int, now_s: float) -> bool: ...

    def offer(self, obs: Observation) -> None: ...

    def poll(self, now_s: float) -> None: ...

    def awaiting(self, now_s: float) -> bool:
        """True while an uncovered step is an expected wait (synchronous execution holds the
        arm for its next chunk): the stale-policy watchdog does not count it."""
        ...


@runtime_checkable
class ObservationSource(Protocol):
    """Produces an observation snapshot at step k (cheap; rendering happens off-thread)."""

    def observe(self, k: int, now_s: float) -> Observation: ...


@runtime_checkable
class ActionStage(Protocol):
    """Consumes one action per action tick (EE -> IK), or holds when nothing covers k."""

    def apply(self, k: int, action: np.ndarray, now_s: float) -> None: ...

    def hold(self, k: int, now_s: float) -> None: ...


@runtime_checkable
class ServoStage(Protocol):
    """Runs once per servo tick (Ruckig -> safety filter -> driver)."""

    def servo(self, j: int, now_s: float) -> None: ...


# -- configuration and results -----------------------------------------------------------------


@dataclass
class LoopResult:
    """Everything the loop recorded."""

    t0_s: float
    action: TickRecord
    servo: TickRecord
    faults: list[Fault] = field(default_factory=list)
    action_misses: int = 0
    servo_misses: int = 0
    held_steps: int = 0
    interrupted: bool = False
    """A stop request (signal, Ctrl-C) ended the loop, not the episode's own end."""
    stopped_by: str = ""
    """duration | max_steps | until | fault:<kind> | the stop request's reason (SIGINT, ...)"""

    def action_jitter(self, hz: float) -> JitterStats:
        return jitter_stats(
            self.action["t_start_s"],
            hz,
            deadline_s=self.action["t_deadline_s"],
            misses=self.action_misses,
        )

    def servo_jitter(self, hz: float) -> JitterStats:
        return jitter_stats(
            self.servo["t_start_s"],
            hz,
            deadline_s=self.servo["t_deadline_s"],
            misses=self.servo_misses,
        )


def action_columns(action_dim: int) -> dict[str, tuple[type, tuple[int, ...]]]:
    """Columns of the per-action-tick record.

    Deterministic under SimClock: everything but ``compute_s`` (real CPU time of the tick).
    """
    return {
        "t_deadline_s": (np.float64, ()),
        "t_start_s": (np.float64, ()),
        "step": (np.int64, ()),
        "missed": (np.int64, ()),  # steps skipped just before this tick
        "committee": (np.int64, ()),  # predictions for this step (0 = held)
        "age_mean": (np.float64, ()),  # mean steps since the committee's observations (NaN: held)
        "newest_chunk": (np.int64, ()),  # id of the newest chunk in the committee (-1 = none)
        "oldest_chunk": (np.int64, ()),
        "observed": (np.bool_, ()),  # an observation was offered at this tick
        "held": (np.bool_, ()),
        "waiting": (np.bool_, ()),  # held, and expected to: sync execution waits for a chunk
        "action": (np.float64, (action_dim,)),
        "compute_s": (np.float64, ()),
    }


SERVO_COLUMNS: dict[str, tuple[type, tuple[int, ...]]] = {
    "t_deadline_s": (np.float64, ()),
    "t_start_s": (np.float64, ()),
    "tick": (np.int64, ()),
    "missed": (np.int64, ()),
    "compute_s": (np.float64, ()),
}


# -- the loop ----------------------------------------------------------------------------------


class ControlLoop:
    """Composes the per-tick stages on one clock.

    Args:
        clock: shared clock.
        history: chunk history (filled by the planner).
        ensemble: committee -> action.
        control: rates and the committee size (``[control]``).
        watchdog: stale-policy timeouts and what a stale-policy fault does (``[watchdog]``).
        action_stage: receives the action of each step (or a hold).
        servo_stage: runs at servo rate (None: no servo ticks, e.g. timing tests).
        observer: the planner's observation sink (None: chunks come from elsewhere).
        source: makes observations for the observer.
    """

    def __init__(
        self,
        clock: Clock,
        history: ChunkHistory,
        ensemble: Ensemble,
        control: ControlConfig,
        watchdog: WatchdogConfig,
        *,
        action_stage: ActionStage,
        servo_stage: ServoStage | None = None,
        observer: ObservationSink | None = None,
        source: ObservationSource | None = None,
    ) -> None:
        if (observer is None) != (source is None):
            raise ValueError("observer and source go together")
        self.clock = clock
        self.history = history
        self.ensemble = ensemble
        self.control = control
        self.on_stale_fault = watchdog.on_fault
        self.action_stage = action_stage
        self.servo_stage = servo_stage
        self.observer = observer
        self.source = source
        self.watchdog = StalePolicyWatchdog(
            watchdog.stale_timeout_s, watchdog.first_chunk_timeout_s
        )
        self._action_dim = history.action_dim
        self.result: LoopResult | None = None
        """The records of the current (or last) run, also while it runs: what an exception
        that ends the run from outside (an emergency stop) leaves of it."""

    def run(
        self,
        *,
        t0_s: float | None = None,
        duration_s: float | None = None,
        max_steps: int | None = None,
        until: Callable[[], bool] | None = None,
        stop: Callable[[], str | None] | None = None,
    ) -> LoopResult:
        """Run until ``duration_s`` of clock time, ``max_steps`` action steps, ``until()`` true
        (checked after each action tick, e.g. task success), a fault, a stop request
        (``stop()`` returns a reason, polled at every tick) or Ctrl-C. Returns the records;
        never raises for a stage fault (see ``result.faults``).

        ``t0_s``: clock time of tick 0 (default: now); the runner sets it a little ahead on
        the wall clock so that tick 0 is not late.
        """
        if duration_s is None and max_steps is None and until is None and stop is None:
            raise ValueError("give duration_s, max_steps, until or stop: the loop must end")
        clock = self.clock
        a_hz, s_hz = self.control.action_hz, self.control.servo_hz
        t0 = clock.now() if t0_s is None else t0_s
        t_end = t0 + duration_s if duration_s is not None else float("inf")
        self.watchdog.reset(t0)
        result = self._new_result(t0, duration_s, max_steps)
        self.result = result
        k_next, j_next = 0, 0  # the next action step and servo tick due
        servo = self.servo_stage
        try:
            while True:
                t_a = step_time(k_next, t0, a_hz)
                t_s = step_time(j_next, t0, s_hz) if servo is not None else float("inf")
                t_next = min(t_a, t_s)
                if t_next >= t_end:
                    result.stopped_by = "duration"
                    break
                clock.sleep_until(t_next)
                if self._stop_requested(stop, result):
                    break
                now = clock.now()
                # Servo tick first when both are due (its deadline is the hard one).
                if servo is not None and now >= t_s:
                    j = self._servo_tick(result, t_s, now, j_next, k_next)
                    if j is None:  # a fault ended the run
                        break
                    j_next = j + 1
                    if now >= t_a:
                        now = clock.now()
                if now >= t_a:
                    k, end = self._timed_action_tick(result, t_a, now, k_next)
                    k_next = k + 1
                    if end or self._reached_end(result, max_steps, until):
                        break
        except KeyboardInterrupt:
            result.interrupted = True
            result.stopped_by = "SIGINT"
        result.held_steps = self.watchdog.held_steps
        return result

    # Steps of the run --------------------------------------------------------------------------

    def _new_result(self, t0: float, duration_s: float | None, max_steps: int | None) -> LoopResult:
        """An empty result whose records are sized for the whole run (at most an hour; 60 s
        when the run has no length), so they never grow (reallocate) inside it."""
        a_hz, s_hz = self.control.action_hz, self.control.servo_hz
        span_s = duration_s if duration_s is not None and np.isfinite(duration_s) else None
        if max_steps is not None:
            span_s = min(span_s, max_steps / a_hz) if span_s is not None else max_steps / a_hz
        span_s = 60.0 if span_s is None else min(span_s, 3600.0)
        return LoopResult(
            t0_s=t0,
            action=TickRecord(action_columns(self._action_dim), int(span_s * a_hz) + 2),
            servo=TickRecord(
                SERVO_COLUMNS, int(span_s * s_hz) + 2 if self.servo_stage is not None else 1
            ),
        )

    @staticmethod
    def _stop_requested(stop: Callable[[], str | None] | None, result: LoopResult) -> bool:
        """Poll the stop request (every tick); True (reason recorded) when it asks to end."""
        if stop is None:
            return False
        reason = stop()
        if not reason:
            return False
        result.stopped_by = reason
        result.interrupted = True
        return True

    def _servo_tick(
        self, result: LoopResult, t_s: float, now: float, j_next: int, k_next: int
    ) -> int | None:
        """Servo tick due at ``t_s`` (woken at ``now``): record it, run the servo stage, let
        the observer take in answers. Returns the tick index run, None when a stage fault
        ended the run (recorded against the last action step, ``k_next - 1``)."""
        servo = self.servo_stage
        assert servo is not None
        c0 = time.perf_counter()
        j = max(step_at(now, result.t0_s, self.control.servo_hz), j_next)
        srec = result.servo
        si = srec.next_row()
        srec.col("t_deadline_s")[si] = t_s
        srec.col("t_start_s")[si] = now
        srec.col("tick")[si] = j
        srec.col("missed")[si] = j - j_next
        result.servo_misses += j - j_next
        try:
            servo.servo(j, now)
        except ControlFault as exc:
            self._fault(result, now, k_next - 1, exc)
            return None
        if self.observer is not None:
            self.observer.poll(now)
        srec.col("compute_s")[si] = time.perf_counter() - c0
        return j

    def _timed_action_tick(
        self, result: LoopResult, t_a: float, now: float, k_next: int
    ) -> tuple[int, bool]:
        """Action tick due at ``t_a`` (woken at ``now``): the step is the one of ``now``
        (skipped steps count as missed), recorded and timed around :meth:`_action_tick`.
        Returns the step run and whether the run must end."""
        c0 = time.perf_counter()
        k = step_at(now, result.t0_s, self.control.action_hz)
        if k < k_next:  # float edge: a wake-up a hair before the boundary
            k = k_next
        rec = result.action
        col = rec.col  # re-fetched per write: the record may grow (reallocate) at next_row()
        i = rec.next_row()
        col("t_deadline_s")[i] = t_a
        col("t_start_s")[i] = now
        col("step")[i] = k
        col("missed")[i] = k - k_next
        result.action_misses += k - k_next
        end = self._action_tick(k, now, i, result)
        col("compute_s")[i] = time.perf_counter() - c0
        return k, end

    @staticmethod
    def _reached_end(
        result: LoopResult, max_steps: int | None, until: Callable[[], bool] | None
    ) -> bool:
        """After an action tick: True (reason recorded) at ``max_steps`` or when ``until()``."""
        if max_steps is not None and len(result.action) >= max_steps:
            result.stopped_by = "max_steps"
            return True
        if until is not None and until():
            result.stopped_by = "until"
            return True
        return False

    def _fault(self, result: LoopResult, now: float, k: int, exc: ControlFault) -> None:
        result.faults.append(Fault(now, k, exc.kind, str(exc), exc.estop))
        result.stopped_by = f"fault:{exc.kind}"

    def _action_tick(self, k: int, now: float, i: int, result: LoopResult) -> bool:
        """One action tick; returns True when the run must end."""
        rec = result.action
        observed = False
        if self.observer is not None and self.observer.wants_observation(k, now):
            assert self.source is not None
            self.observer.offer(self.source.observe(k, now))
            observed = True
        self.history.advance(now)
        committee, sources = self.history.predictions_with_sources(k, self.control.max_committee)
        n = committee.shape[0]
        rec.col("committee")[i] = n
        rec.col("observed")[i] = observed
        expected = n == 0 and self.observer is not None and self.observer.awaiting(now)
        state = self.watchdog.update(n > 0 or expected, now)
        rec.col("waiting")[i] = expected
        try:
            if n > 0:
                action = self.ensemble.combine(committee, sources[:, 1])
                rec.col("action")[i] = action
                rec.col("age_mean")[i] = float(sources[:, 1].mean())
                rec.col("newest_chunk")[i] = sources[-1, 0]
                rec.col("oldest_chunk")[i] = sources[0, 0]
                self.action_stage.apply(k, action, now)
            else:
                rec.col("held")[i] = True
                rec.col("age_mean")[i] = np.nan
                rec.col("newest_chunk")[i] = -1
                rec.col("oldest_chunk")[i] = -1
                self.action_stage.hold(k, now)
        except ControlFault as exc:
            self._fault(result, now, k, exc)
            return True
        if state is PolicyState.FAULT:
            limit = self.watchdog.last_limit_s
            stop = self.on_stale_fault == "stop"
            result.faults.append(
                Fault(
                    now,
                    k,
                    "stale_policy",
                    f"no prediction covers step {k}: none for "
                    f"{self.watchdog.uncovered_for(now):.3f} s (limit {limit:g} s); holding",
                    estop=False,
                )
            )
            if stop:
                result.stopped_by = "fault:stale_policy"
                return True
        return False
