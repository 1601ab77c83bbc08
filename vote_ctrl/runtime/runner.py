"""One episode through the whole stack: the life cycle shared by ``sim``, ``eval``,
``collect``, ``bench`` and ``hw`` (docs/design.md, 'Data flow', 'Time' and 'Safety').

Life cycle of :meth:`Runner.run`, in order:

1. ``driver.connect()`` (reads the joints, never moves; a driver connects once). With a
   :class:`~vote_ctrl.runtime.homing.Homing` phase (hardware): ``driver.enable()``, the slow
   move home, ``driver.hold()``. Then ``stack.warm_up(q)``: Ruckig, the QP filter and the IK
   pay their first-call costs.
2. ``inference.reset(episode)``; the first real observation; ``planner.prime``: the policy
   warms up on it (renderer, first forward pass) and computes its chunk. If that fails, the
   policy never takes the arm (fault ``policy_not_ready``; without homing it was never
   enabled).
3. ``driver.enable()`` (unless homing enabled it); the stack starts from the joints measured
   now; the primed chunk is put in the history for step 0 at ``t0``; the episode's clock
   starts at ``t0``. So no stage is cold when tick 0 runs.
4. The control loop, on the wall clock with the real-time measures of ``[realtime]`` (the
   control thread pinned away from the worker, SCHED_FIFO where allowed, the garbage collector
   paused), until the episode ends, a fault, or a stop request (a signal).
5. Unless a fault e-stopped it, the arm is brought to rest through the servo path
   (``stack.wind_down``); then ``driver.hold()`` (or ``driver.estop()``), the planner settles
   its requests, ``driver.close()``. A second signal during 4-5 raises
   :class:`~vote_ctrl.runtime.signals.EmergencyStop`: the driver e-stops at once.

Whatever happens, the records come back in :class:`RunResult` so the run can be written.
"""

from __future__ import annotations

import contextlib
import gc
import logging
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vote_ctrl.chunks import ChunkHistory, HistoryStats
from vote_ctrl.config import Config
from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.control.arm import ArmActionStage
from vote_ctrl.control.commit import Commitments
from vote_ctrl.control.faults import ControlFault, Fault
from vote_ctrl.control.joint import JointActionStage
from vote_ctrl.control.loop import (
    SERVO_COLUMNS,
    ControlLoop,
    LoopResult,
    ObservationSource,
    action_columns,
)
from vote_ctrl.control.record import TickRecord
from vote_ctrl.drivers.base import Driver, JointState
from vote_ctrl.ensemble import DisplacementEnsemble, Ensemble, ensemble_from_config
from vote_ctrl.robot.model import Robot
from vote_ctrl.runtime.clocks import build_clock
from vote_ctrl.runtime.cpus import CpuPlan, plan_cpus
from vote_ctrl.runtime.homing import Homing, move_to
from vote_ctrl.runtime.inference import Inference, PolicyStartError
from vote_ctrl.runtime.planner import ChunkRecord, Planner, PlannerStats
from vote_ctrl.runtime.signals import EmergencyStop, StopRequest
from vote_ctrl.runtime.stack import Stack
from vote_ctrl.timing.clock import Clock
from vote_ctrl.timing.realtime import RealtimeReport, realtime_from_config

log = logging.getLogger(__name__)


def build_history(
    config: Config, chunk_size: int | None = None, robot: Robot | None = None
) -> ChunkHistory:
    """The chunk history of ``[chunks]`` (safety layer 1: reject). Sync execution stores the
    ``replan_steps`` actions of a chunk that execute (the planner checked the policy's size).
    A joint action space (``[policy]``, needs the ``robot``) stores absolute joint targets,
    ``n + 1`` numbers, bounded by the joint limits; ``ee_pose`` stores ``[x, y, z, r6, g]``
    poses bounded by the TCP workspace."""
    if chunk_size is not None and config.execution.mode == "sync":
        chunk_size = min(chunk_size, config.execution.replan_steps)
    elif config.execution.mode == "auto":
        chunk_size = None  # both lengths enter; the planner checks the policy's own size
    space = ActionSpace.from_config(config.policy, robot)
    if space.absolute:
        if robot is None:
            raise ValueError(f"policy.action_space {space.kind!r} needs the robot")
        return ChunkHistory(
            space.executed_dim(robot.n_joints),
            config.chunks.capacity,
            bounds=space.bounds(robot, np.asarray(config.chunks.max_abs)),
            chunk_size=chunk_size,
        )
    return ChunkHistory(
        config.chunks.action_dim,
        config.chunks.capacity,
        max_abs=config.chunks.max_abs,
        chunk_size=chunk_size,
    )


@dataclass
class RunResult:
    """What one episode produced (the run log is written from this).

    ``started``: the policy primed and the arm was enabled (False: the loop never ran).
    ``rested``: the arm was brought to rest through the servo path (False after an e-stop, a
    wind-down that timed out, or when it never started).
    """

    loop: LoopResult
    planner: PlannerStats
    chunks: list[ChunkRecord]
    history: HistoryStats
    initial_state: JointState | None
    realtime: RealtimeReport | None
    planner_stopped_cleanly: bool
    started: bool = True
    rested: bool = False
    estopped: bool = False
    cpus: CpuPlan | None = None
    inference: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    homed: bool | None = None
    """With a homing phase: whether the arm reached home (False: a signal cut the move);
    None without one."""

    @property
    def faults(self) -> list[Fault]:
        return self.loop.faults


@contextlib.contextmanager
def paused_gc(enabled: bool) -> Iterator[None]:
    """Collect, freeze the heap and pause automatic collection for the block: no collector
    pause inside the loop (it allocates little, all freed by reference counting)."""
    if not enabled:
        yield
        return
    was = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was:
            gc.enable()


def _empty_loop(t0_s: float, action_dim: int) -> LoopResult:
    return LoopResult(
        t0_s=t0_s,
        action=TickRecord(action_columns(action_dim), 1),
        servo=TickRecord(SERVO_COLUMNS, 1),
    )


class Runner:
    """Composes the stack, the planner (on ``inference``) and the control loop for one
    episode (see the module docstring).

    Args:
        config: resolved configuration.
        stack: the stages (:class:`~vote_ctrl.runtime.stack.ArmStack` for an arm).
        inference: where the policy runs (one per command, shared by its episodes).
        source: builds observations on the control thread (a state snapshot; rendering
            happens where the policy runs).
        driver: the arm (None for timing runs without one).
        clock: defaults to :func:`~vote_ctrl.runtime.clocks.build_clock` of the config.
    """

    def __init__(
        self,
        config: Config,
        stack: Stack,
        inference: Inference,
        *,
        source: ObservationSource,
        driver: Driver | None = None,
        clock: Clock | None = None,
        homing: Homing | None = None,
    ) -> None:
        self.config = config
        self.homing = homing
        self.homed: bool | None = None
        self._enabled = False
        self._episode: dict[str, Any] = {}
        self.stack = stack
        self.inference = inference
        self.source = source
        self.driver = driver
        self.clock = clock if clock is not None else build_clock(config)
        stage = stack.action_stage
        robot = stage.robot if isinstance(stage, ArmActionStage | JointActionStage) else None
        self.history = build_history(config, inference.chunk_size or None, robot)
        ensemble: Ensemble = ensemble_from_config(config.ensemble)
        roll = None  # bare stages (timing runs) cannot roll the state forward
        if isinstance(stage, ArmActionStage) and stage.preview is not None:
            roll = stage.roll_forward
        space = None
        if isinstance(stage, JointActionStage) or (
            isinstance(stage, ArmActionStage) and stage.poses
        ):
            if isinstance(stage, JointActionStage):
                roll = stage.roll_forward
            # absolute targets: the rule may vote on displacements from the commanded target
            if config.ensemble.absolute == "displacement":
                ensemble = DisplacementEnsemble(ensemble, stage.origin)
            space = ActionSpace.from_config(config.policy, stage.robot)
        self.planner = Planner(
            inference,
            self.history,
            self.clock,
            config.planner,
            step_offset=config.control.step_offset,
            execution=config.execution,
            action_hz=config.control.action_hz,
            commitments=Commitments(self.history, ensemble, config.control.max_committee, roll),
            action_space=space,
        )
        self.loop = ControlLoop(
            self.clock,
            self.history,
            ensemble,
            config.control,
            config.watchdog,
            action_stage=stack.action_stage,
            servo_stage=stack.servo_stage,
            observer=self.planner,
            source=source,
        )

    def _realtime(self, plan: CpuPlan) -> contextlib.AbstractContextManager[Any]:
        if self.clock.is_virtual:
            return contextlib.nullcontext(None)
        return realtime_from_config(self.config.realtime, plan.control)

    def run(
        self,
        *,
        episode: Mapping[str, Any] | None = None,
        duration_s: float | None = None,
        max_steps: int | None = None,
        until: Callable[[], bool] | None = None,
        stop: StopRequest | None = None,
        on_start: Callable[[], None] | None = None,
    ) -> RunResult:
        """Run one episode (``episode``: what ``inference.reset`` gets, e.g. the seed);
        ``on_start`` is called once the arm is enabled and the policy primed, just before the
        loop's first tick (a command says there that the arm runs)."""
        stop = stop if stop is not None else StopRequest()
        self._episode = dict(episode or {})
        clock, driver, cfg = self.clock, self.driver, self.config
        plan = plan_cpus(cfg)
        initial: JointState | None = None
        try:
            if driver is not None:
                initial = driver.connect()
                q = initial.q
                if self.homing is not None:
                    q = self._home(driver, stop)
                self.stack.warm_up(q)
            self.inference.reset(dict(episode or {}))
            self.planner.prime(
                self.source.observe(0, clock.now()), cfg.watchdog.first_chunk_timeout_s
            )
        except PolicyStartError as exc:
            log.error("the policy is not ready: %s; the arm was not enabled", exc)
            loop = _empty_loop(clock.now(), self.history.action_dim)
            loop.faults.append(Fault(clock.now(), -1, "policy_not_ready", str(exc), False))
            loop.stopped_by = "fault:policy_not_ready"
            return self._finish(loop, initial, None, plan, started=False, rested=False, estop=False)
        except BaseException:
            if driver is not None:
                with contextlib.suppress(Exception):
                    driver.close()
            raise
        if stop.requested:  # a signal during set-up: the policy never takes the arm
            loop = _empty_loop(clock.now(), self.history.action_dim)
            loop.stopped_by, loop.interrupted = str(stop.reason), True
            # never enabled: at rest; cut while homing: it held where the signal found it
            rested = not self._enabled
            return self._finish(
                loop, initial, None, plan, started=False, rested=rested, estop=False
            )
        return self._run_enabled(
            initial,
            plan,
            stop,
            duration_s=duration_s,
            max_steps=max_steps,
            until=until,
            on_start=on_start,
        )

    def _home(self, driver: Driver, stop: StopRequest) -> Any:
        """The homing phase: enable, the slow move home, hold; the joints measured after."""
        assert self.homing is not None
        h = self.homing
        driver.enable()
        self._enabled = True
        stop.moving = True
        try:
            self.homed = move_to(
                driver, self.clock, h.target_q, h.servo_hz, h.speed_rad_s, stop=stop
            )
        finally:
            stop.moving = False
        driver.hold()  # the keeper holds home while the policy is primed
        return driver.read().q

    def _run_enabled(
        self,
        initial: JointState | None,
        plan: CpuPlan,
        stop: StopRequest,
        *,
        duration_s: float | None,
        max_steps: int | None,
        until: Callable[[], bool] | None,
        on_start: Callable[[], None] | None = None,
    ) -> RunResult:
        clock, driver, cfg = self.clock, self.driver, self.config
        estop = rested = False
        rt_report: RealtimeReport | None = None
        loop: LoopResult | None = None
        if driver is not None and not self._enabled:
            driver.enable()
            self._enabled = True
        stop.moving = True
        try:
            if driver is not None:
                self.stack.start(driver.read().q)
            lead = 0.0 if clock.is_virtual else cfg.realtime.start_lead_s
            with (
                self._realtime(plan) as rt_report,
                paused_gc(cfg.realtime.gc_freeze and not clock.is_virtual),
            ):
                if on_start is not None:
                    on_start()
                log.info("runner: episode %s: the loop starts", dict(self._episode))
                t0 = clock.now() + lead  # after the collection: tick 0 is not late
                self.planner.begin(t0)
                loop = self.loop.run(
                    t0_s=t0, duration_s=duration_s, max_steps=max_steps, until=until, stop=stop
                )
                estop = any(f.estop for f in loop.faults)
                if not estop:
                    try:
                        rested = self.stack.wind_down(clock)
                    except ControlFault as exc:  # a fault while coming to rest still e-stops
                        estop = True
                        loop.faults.append(Fault(clock.now(), -1, exc.kind, str(exc), True))
        except EmergencyStop as exc:
            estop, rested = True, False
            loop = loop or self.loop.result or _empty_loop(clock.now(), self.history.action_dim)
            loop.faults.append(Fault(clock.now(), -1, "emergency_stop", str(exc), True))
            loop.interrupted = True
            loop.stopped_by = loop.stopped_by if stop.reason is None else str(stop.reason)
        except BaseException:
            estop = True
            self._park(estop=True)
            self.planner.stop()
            raise
        finally:
            stop.moving = False
        self._park(estop=estop)
        assert loop is not None
        return self._finish(
            loop, initial, rt_report, plan, started=True, rested=rested, estop=estop
        )

    def _park(self, *, estop: bool) -> None:
        driver = self.driver
        if driver is None:
            return
        try:
            if estop:
                driver.estop()
            else:
                driver.hold()
        finally:
            driver.close()

    def _finish(
        self,
        loop: LoopResult,
        initial: JointState | None,
        rt_report: RealtimeReport | None,
        plan: CpuPlan,
        *,
        started: bool,
        rested: bool,
        estop: bool,
    ) -> RunResult:
        if not started and self.driver is not None:
            with contextlib.suppress(Exception):
                self.driver.close()
        clean = self.planner.stop()
        stats = self.planner.stats
        if stats.worker_exits:
            loop.faults.append(
                Fault(self.clock.now(), -1, "policy_worker_died", stats.last_error, False)
            )
        for f in loop.faults:
            log.warning("fault at step %d (t=%.3f s): %s", f.step, f.t_s, f.message)
        return RunResult(
            loop=loop,
            planner=stats,
            chunks=list(self.planner.records),
            history=self.history.stats,
            initial_state=initial,
            realtime=rt_report,
            planner_stopped_cleanly=clean,
            homed=self.homed,
            started=started,
            rested=rested,
            estopped=estop,
            cpus=plan,
            inference=self.inference.info(),
        )
