"""The planner: asks the policy for chunks and feeds the valid ones into the chunk history.

The policy runs elsewhere (:mod:`vote_ctrl.runtime.inference`: a worker process by default,
or a thread); the planner lives in the control process and does everything else the same way
for both: when to ask, what to do with an answer, what to record.

- **Priming** (warm start): before the episode's clock starts, :meth:`Planner.prime` warms the
  policy up on the first real observation and gets its chunk; :meth:`Planner.begin` puts that
  chunk in the history for step 0 at ``t0``. So tick 0 already has an action, and no first
  inference, renderer or GL context is created while the loop runs.
- The newest observation wins: one that arrives while an older one waits replaces it (counted
  as superseded); a running ``infer`` is never interrupted.
- Every answer is validated here (shape, NaN/inf, far out of range; safety layer 1): a policy
  exception or an invalid output is counted and recorded and never reaches the control loop.
- Triggers: ``idle`` asks for a new observation as soon as no request is outstanding;
  ``every`` every ``every_steps`` action steps. At most one observation per step.
- Wall clock: results are taken in at action ticks (:meth:`wants_observation`, on the control
  thread, never blocking); a chunk is ready when ``infer`` returned (``t_ready``: the
  worker's ``perf_counter``, the same monotonic clock).
- SimClock: the request runs at once, the control thread waiting for it (virtual time stands
  still), and its chunk is released at ``max(t_obs, busy_until) + latency`` from the clock's
  latency model: deterministic whatever the mode, since the policy sees the same observations
  in the same order. A request that does not return within ``planner.virtual_timeout_s`` real
  seconds marks the policy hung (the stale-policy watchdog takes over).
- A worker that dies is counted (``worker_exits``) and its request recorded as an error; no
  more observations are offered, so the loop holds (stale policy) until the episode ends.

Execution (``[execution]``):

- ``async``: as above; each chunk acts from the first step after it is ready.
- ``sync`` (stop and wait, openpi's broker): a chunk keeps its first ``replan_steps`` actions
  and acts from the first step after it is ready (step 0 at ``t0`` for the primed one);
  the next observation is taken at the first step no chunk covers, and the arm holds at rest
  through the servo path until its chunk is ready (:meth:`Planner.awaiting` tells the loop
  that this hold is expected, so the stale-policy watchdog stays calm for up to
  ``execution.sync_timeout_s``).
- ``auto``: per request, ``sync`` while the delay estimate exceeds
  ``execution.auto_async_max_fraction`` of the chunk, ``async`` otherwise (a chunk used so many
  steps after its observation was measured to fail the task; see docs/execution.md).
- The delay estimate (:class:`~vote_ctrl.runtime.delay.DelayEstimate`) is fed with every
  chunk's latency; async observations carry it (``Observation.delay_steps``), the actions
  already committed for the steps it covers (``committed``, when ``send_committed``) and, with
  ``roll_forward``, the joints rolled forward through them
  (:class:`~vote_ctrl.control.commit.Commitments`). Sync observations carry delay 0 and
  nothing committed: the arm waits for their chunk.

The control loop talks to the planner only through ``wants_observation``, ``offer``,
``poll`` and ``awaiting`` (it never imports this module).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from vote_ctrl.chunks import ActionChunk, ChunkHistory, ChunkRejected, check_actions
from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.control.commit import Commitments
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import Observation
from vote_ctrl.runtime.delay import DelayEstimate
from vote_ctrl.runtime.inference import Inference, PolicyStartError
from vote_ctrl.runtime.settings import ExecutionConfig, PlannerConfig
from vote_ctrl.runtime.wire import Result
from vote_ctrl.timing.clock import Clock, SimClock

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChunkRecord:
    """What happened to one request (one observation handed to the policy).

    ``status``: ``ok`` (entered the history), ``error`` (the policy raised, or its worker
    died), ``invalid`` (bad output), ``stale`` (every action already past on arrival),
    ``superseded`` (a newer observation replaced it before it ran), ``hung`` (no answer
    within the allowance). ``primed``: the warm-start chunk, computed (with the warm-up) before
    the clock started and ready at tick 0 (``t_ready_s = t0``; statistics of the loop leave it
    out).
    """

    request_id: int
    step_obs: int
    t_obs_s: float
    t_start_s: float
    t_ready_s: float
    compute_s: float
    """Seconds spent in the host's infer (prepare + predict), measured where it ran."""
    status: str
    detail: str = ""
    primed: bool = False
    t_received_s: float = math.nan
    """Clock time the control process took the answer in (wall clock; NaN under SimClock)."""
    server_s: float = math.nan
    """A remote policy's inference time as its server reports it, s (NaN: not remote, or the
    server does not say); ``compute_s - server_s`` is the network and the encoding."""
    delay_steps: int = 0
    """The delay estimate the observation carried, action steps."""
    committed: int = 0
    """Committed actions the observation carried."""
    start_step: int = -1
    """Step of the chunk's first action in the history (-1: it never entered)."""
    execution: str = "async"
    """How the chunk was executed: ``async`` or ``sync`` (``auto`` picks one per request)."""


@dataclass
class PlannerStats:
    """Counters for the run summary."""

    requests: int = 0
    chunks: int = 0
    superseded: int = 0
    errors: int = 0
    invalid: Counter[str] = field(default_factory=Counter)
    stale: int = 0
    hung: int = 0
    worker_exits: int = 0
    last_error: str = ""


@dataclass
class _Pending:
    step: int
    t_obs_s: float
    t_start_s: float  # virtual start (SimClock) or the time it was sent
    delay_steps: int = 0
    committed: int = 0
    sync: bool = False
    q_obs: np.ndarray | None = None  # the joints read at the observation (joint spaces)


class Planner:
    """Runs requests on ``inference``; the loop offers observations, chunks go to ``history``.

    Args:
        inference: where the policy runs (reset for this episode by the runner).
        history: where valid chunks go.
        clock: the shared clock (``is_virtual`` selects the deterministic SimClock behaviour).
        config: ``[planner]`` (trigger, every_steps, timeouts).
        step_offset: chunk action i is for step ``obs.step + i + step_offset``.
        execution: ``[execution]`` (mode, replan_steps, the delay estimate, what observations
            carry); None: asynchronous with the section's other defaults.
        action_hz: the control grid's action rate (the delay in steps, sync's start steps).
        commitments: the committed actions and the roll-forward (None: observations carry
            neither).
    """

    def __init__(
        self,
        inference: Inference,
        history: ChunkHistory,
        clock: Clock,
        config: PlannerConfig,
        *,
        step_offset: int = 0,
        execution: ExecutionConfig | None = None,
        action_hz: float = 5.0,
        commitments: Commitments | None = None,
        action_space: ActionSpace | None = None,
    ) -> None:
        """``action_space``: what the policy's actions mean (None: Bridge deltas, executed as
        they are); a joint space's chunks become absolute joint targets as they enter the
        history (:meth:`ActionSpace.executed`)."""
        chunk_size = int(inference.chunk_size)
        if chunk_size < 0:
            raise ValueError(f"policy chunk_size must be >= 1 (0: learned), got {chunk_size}")
        self._sim = clock if isinstance(clock, SimClock) else None  # its latency model
        if clock.is_virtual and self._sim is None:
            raise TypeError(f"a virtual clock must be a SimClock, got {type(clock).__name__}")
        self.inference = inference
        self.history = history
        self.clock = clock
        self.config = config
        self.chunk_size = chunk_size
        self.step_offset = step_offset
        self.stats = PlannerStats()
        self.records: list[ChunkRecord] = []
        self._next_id = 0
        self._pending: dict[int, _Pending] = {}
        self._last_offer_step: int | None = None
        self._mailbox: Observation | None = None  # SimClock: waits for the virtual worker
        self._busy_until = -math.inf
        self._hung = False
        self._dead = False
        self._primed: tuple[Observation, np.ndarray] | None = None
        self._primed_record: ChunkRecord | None = None
        # without a configuration the planner executes asynchronously (the runner always
        # passes ``[execution]``, whose default is auto)
        self.execution = execution if execution is not None else ExecutionConfig(mode="async")
        self._last_sync = self.execution.mode == "sync"  # the mode of the latest request
        self.replan_steps = self.execution.replan_steps
        if chunk_size:  # 0: a server that did not say; the first chunk tells (prime)
            self._set_chunk_size(chunk_size)
        self.action_hz = float(action_hz)
        e = self.execution
        self.delay = DelayEstimate(
            self.action_hz, e.delay_percentile, e.delay_window, e.initial_delay_s
        )
        self.commitments = commitments
        space = action_space
        self.action_space = space if space is not None and space != ActionSpace() else None
        # numbers per action as the policy writes them (a pose's rotation form; the history
        # holds them as executed)
        self._raw_dim = history.action_dim
        if self.action_space is not None and self.action_space.pose:
            self._raw_dim = self.action_space.dim(0)
        self._t0: float | None = None
        self._sent_s = -math.inf  # when the request in flight was sent (sync's allowance)

    def _set_chunk_size(self, n: int) -> None:
        """The policy's chunk size ``n``: auto (the default) executes a shorter chunk whole;
        an explicit sync must fit its ``replan_steps``."""
        self.chunk_size = n
        self.replan_steps = min(self.execution.replan_steps, n)
        if self.execution.mode == "sync" and self.execution.replan_steps > n:
            raise VoteCtrlError(
                f"execution.replan_steps {self.execution.replan_steps} exceeds the policy's "
                f"chunk of {n} actions"
            )

    # -- warm start ----------------------------------------------------------------------------
    def prime(self, obs: Observation, timeout_s: float) -> None:
        """Warm the policy up on ``obs`` (the first real observation) and compute its chunk,
        before the clock starts. Raises PolicyStartError when there is no valid chunk."""
        t_start = self.clock.now()
        self.inference.warm_up(obs)
        rid = self._new_id()
        self.inference.submit(rid, obs)
        res = self.inference.wait(rid, timeout_s)
        if res is None:
            raise PolicyStartError(
                f"no first chunk within {timeout_s:g} s (watchdog.first_chunk_timeout_s)"
            )
        if res.status != "ok":
            raise PolicyStartError(f"the first chunk failed ({res.status}): {res.detail}")
        try:
            actions = self._validate(res.actions)
        except ChunkRejected as exc:
            raise PolicyStartError(f"the first chunk is invalid ({exc.reason}): {exc}") from None
        if not self.chunk_size:  # learned: every later chunk must have this length
            self._set_chunk_size(int(actions.shape[0]))
            if self.history.chunk_size is None and self.execution.mode != "auto":
                sync = self.execution.mode == "sync"
                self.history.chunk_size = self.replan_steps if sync else self.chunk_size
            log.info("planner: the policy's chunk size is %d (its first chunk)", self.chunk_size)
        self.stats.requests += 1
        self._primed = (obs, actions)
        self._primed_record = ChunkRecord(
            rid,
            obs.step,
            obs.t_obs_s,
            t_start,
            math.nan,
            res.compute_s,
            "ok",
            primed=True,
            server_s=res.server_s,
        )

    def begin(self, t0_s: float) -> None:
        """Put the primed chunk in the history for its step, ready at ``t0_s`` (the episode's
        tick 0; the arm was held still from the observation until then)."""
        if self._primed is None:
            return
        obs, actions = self._primed
        self._primed = None
        assert self._primed_record is not None
        self._t0 = t0_s
        start = obs.step + self.step_offset
        rec = dataclasses.replace(
            self._primed_record, t_ready_s=t0_s, t_received_s=t0_s, start_step=start
        )
        self.records.append(rec)
        sync = self.execution.mode == "sync"  # auto starts async: nothing measured yet
        self.history.add(
            ActionChunk(
                start, self._executed(actions, sync, self._q_obs(obs)), t0_s, t0_s, rec.request_id
            )
        )
        self.stats.chunks += 1
        self._last_offer_step = obs.step
        self._busy_until = t0_s

    # -- ObservationSink -----------------------------------------------------------------------
    def wants_observation(self, k: int, now_s: float) -> bool:
        """Whether the loop should take an observation at step ``k`` (time ``now_s``); takes
        in the answers that arrived (wall clock) or runs a waiting request (SimClock)."""
        virtual = self.clock.is_virtual
        if virtual:
            self._service_virtual(now_s)
        else:
            self._take_results(now_s)
        if self._dead or self._hung:
            return False
        if self._last_offer_step is not None and k <= self._last_offer_step:
            return False
        if self.sync_now():  # stop and wait: when the chunk is used up and nothing is in flight
            if self.history.covers(k) or self.history.pending():
                return False
            if virtual:
                return now_s >= self._busy_until and self._mailbox is None
            return not self._pending
        if self.config.trigger == "every":
            return self._last_offer_step is None or (
                k - self._last_offer_step >= self.config.every_steps
            )
        if virtual:
            return now_s >= self._busy_until and self._mailbox is None
        return not self._pending

    def poll(self, now_s: float) -> None:
        """Take in the answers that arrived (wall clock; at every servo tick). Under SimClock
        there is nothing to do: requests run when offered."""
        if not self.clock.is_virtual:
            self._take_results(now_s)

    def awaiting(self, now_s: float) -> bool:
        """Sync execution: True while the arm holds for a chunk asked for less than
        ``execution.sync_timeout_s`` ago (an expected hold, not a stale policy)."""
        if not self._last_sync or self._dead or self._hung:
            return False
        waiting = bool(self._pending) or self._mailbox is not None or bool(self.history.pending())
        return waiting and now_s - self._sent_s <= self.execution.sync_timeout_s

    def sync_now(self) -> bool:
        """Whether the next request is executed stop-and-wait: ``sync``, or ``auto`` with the
        delay estimate above ``execution.auto_async_max_fraction`` of the chunk."""
        mode = self.execution.mode
        if mode == "auto":
            limit = self.execution.auto_async_max_fraction * self.chunk_size
            return self.delay.steps > limit + 1e-9
        return mode == "sync"

    def condition(self, obs: Observation, sync: bool = False) -> Observation:
        """``obs`` with what the execution tells the policy: the delay estimate, the
        committed actions and (``roll_forward``) the rolled-forward joints (async only)."""
        if sync:
            return obs
        e = self.execution
        d = self.delay.steps
        n = max(0, d - self.step_offset)
        c = self.commitments
        if c is None or n == 0 or not (e.send_committed or e.roll_forward):
            return dataclasses.replace(obs, delay_steps=d)
        self.history.advance(obs.t_obs_s)  # chunks ready by now act in these steps too
        committed = c.actions(obs.step + self.step_offset, n)
        proprio, rolled = obs.proprio, False
        if e.roll_forward and obs.proprio.size:
            new = c.rolled_proprio(committed, obs.proprio)
            if new is not None:
                proprio, rolled = new, True
        return dataclasses.replace(
            obs,
            delay_steps=d,
            committed=committed if e.send_committed else np.zeros((0, 0)),
            proprio=proprio,
            rolled_forward=rolled,
        )

    def offer(self, obs: Observation) -> None:
        """Hand an observation to the policy; the newest replaces one still waiting."""
        self._last_offer_step = obs.step
        if self._t0 is None:
            self._t0 = obs.t_obs_s - obs.step / self.action_hz
        sync = self.sync_now()
        self._last_sync = sync
        obs = self.condition(obs, sync)
        self._sent_s = obs.t_obs_s
        if self.clock.is_virtual:
            if self._mailbox is not None:
                self.stats.superseded += 1
            self._mailbox = obs
            self._service_virtual(obs.t_obs_s)
            return
        rid = self._new_id()
        self.stats.requests += 1
        self._pending[rid] = _Pending(
            obs.step,
            obs.t_obs_s,
            self.clock.now(),
            obs.delay_steps,
            obs.committed.shape[0],
            sync,
            self._q_obs(obs),
        )
        self.inference.submit(rid, obs)

    # -- end of the episode --------------------------------------------------------------------
    def stop(self) -> bool:
        """Settle outstanding requests: wait up to ``planner.stop_timeout_s`` for them, then
        give the inference up (a worker is killed; the next episode starts a new one).
        Returns False when something had to be given up."""
        clean = not self._hung
        for rid in list(self._pending):
            res = self.inference.wait(rid, self.config.stop_timeout_s)
            if res is not None:
                self._handle(res, self.clock.now())
        for rid, p in list(self._pending.items()):
            self._record(
                rid,
                p,
                math.nan,
                0.0,
                "hung",
                f"no answer {self.config.stop_timeout_s:g} s after the episode ended",
            )
            self.stats.hung += 1
            clean = False
        self._pending.clear()
        if not clean and self.inference.alive:
            self.inference.abandon("a request outlived the episode")
        self._take_dead()
        return clean

    # -- internals -----------------------------------------------------------------------------
    def _new_id(self) -> int:
        rid = self._next_id
        self._next_id += 1
        return rid

    def _validate(self, actions: object) -> np.ndarray:
        """Shape and finiteness of a policy output; its range too for Bridge deltas (a joint
        space's or a pose's range is checked once absolute, by the history); a pose's
        rotation is a rotation."""
        checked = check_actions(
            actions,
            self._raw_dim,
            chunk_size=self.chunk_size or None,
            max_abs=self.history.max_abs if self.action_space is None else None,
        )
        if self.action_space is not None and self.action_space.pose:
            self.action_space.executed(checked, np.zeros(0), self.action_hz)  # raises
        return checked

    def _take_results(self, now_s: float) -> None:
        for res in self.inference.poll():
            self._handle(res, now_s)
        self._take_dead()

    def _take_dead(self) -> None:
        if self._dead or self.inference.alive:
            return
        self._dead = True
        self.stats.worker_exits += 1
        why = getattr(self.inference, "exits", None)
        detail = f"policy worker died ({why[-1] if why else 'gone'})"
        self.stats.last_error = detail
        log.error("planner: %s; holding until the episode ends", detail)
        for rid, p in list(self._pending.items()):
            self._record(rid, p, math.nan, 0.0, "error", detail)
            self.stats.errors += 1
        self._pending.clear()

    def _handle(self, res: Result, now_s: float) -> None:
        p = self._pending.pop(res.request_id, None)
        if p is None:
            return  # an answer nobody waits for (a previous episode's): dropped
        t_ready = min(res.t_done_s, now_s) if math.isfinite(res.t_done_s) else now_s
        self._finish(res, p, t_ready, res.t_start_s, now_s)

    def _executed(
        self, actions: np.ndarray, sync: bool, q_obs: np.ndarray | None = None
    ) -> np.ndarray:
        """The part of a chunk that may execute (sync keeps ``replan_steps`` actions), in the
        form the stage executes (a joint space: absolute targets from ``q_obs``, rad)."""
        part = actions[: self.replan_steps] if sync else actions
        if self.action_space is None:
            return part
        q0 = q_obs if q_obs is not None else np.zeros(self.history.action_dim - 1)
        return self.action_space.executed(part, q0, self.action_hz)

    def _q_obs(self, obs: Observation) -> np.ndarray | None:
        """The arm joints of ``obs`` (its proprio less the gripper), for a joint space."""
        if self.action_space is None or not self.action_space.joint:
            return None
        return np.array(obs.proprio[: self.history.action_dim - 1], dtype=np.float64)

    def _start_step(self, p: _Pending, t_ready: float) -> int:
        """Step of a chunk's first action: its observation's (async) or, sync, the first
        step not yet executed at or after its ready time (it acts from its first action)."""
        if not p.sync:
            return p.step + self.step_offset
        first = self.history.frontier + 1
        if self.clock.is_virtual and self._t0 is not None:
            at = math.ceil((t_ready - self._t0) * self.action_hz - 1e-9)
            first = max(first, at)
        return max(first, p.step + self.step_offset)

    def _finish(
        self, res: Result, p: _Pending, t_ready: float, t_start: float, received: float
    ) -> None:
        status, detail = res.status, res.detail
        start = -1
        if status == "superseded":
            self.stats.superseded += 1
        elif status == "error":
            self.stats.errors += 1
        elif status == "invalid":
            self.stats.invalid[res.reason or "not_array"] += 1
            detail = f"{res.reason or 'not_array'}: {detail}"
        elif status == "ok":
            try:
                actions = self._validate(res.actions)
            except ChunkRejected as exc:
                status, detail = "invalid", f"{exc.reason}: {exc}"
                self.stats.invalid[exc.reason] += 1
            else:
                start = self._start_step(p, t_ready)
                chunk = ActionChunk(
                    start,
                    self._executed(actions, p.sync, p.q_obs),
                    p.t_obs_s,
                    t_ready,
                    res.request_id,
                )
                try:
                    self.history.add(chunk)
                    self.stats.chunks += 1
                    self.delay.add(t_ready - p.t_obs_s)
                except ChunkRejected as exc:
                    status, detail = exc.reason, str(exc)
                    if exc.reason == "stale":
                        self.stats.stale += 1
                    else:
                        self.stats.invalid[exc.reason] += 1
        if status in ("error", "invalid"):
            self.stats.last_error = detail
            n = self.stats.errors + sum(self.stats.invalid.values())
            if n <= 5 or n % 100 == 0:
                log.warning(
                    "planner: request %d %s: %s (%d so far)", res.request_id, status, detail, n
                )
        self.records.append(
            ChunkRecord(
                res.request_id,
                p.step,
                p.t_obs_s,
                t_start,
                t_ready,
                res.compute_s,
                status,
                detail,
                t_received_s=received,
                server_s=res.server_s,
                delay_steps=p.delay_steps,
                committed=p.committed,
                start_step=start if status == "ok" else -1,
                execution="sync" if p.sync else "async",
            )
        )
        if status == "ok" and log.isEnabledFor(logging.INFO):  # `vote-ctrl -v`
            log.info(
                "planner: chunk %d (observed at step %d) ready for step %d, %.1f ms",
                res.request_id,
                p.step,
                start,
                (t_ready - p.t_obs_s) * 1e3,
            )

    def _record(
        self, rid: int, p: _Pending, t_ready: float, compute_s: float, status: str, detail: str
    ) -> None:
        self.records.append(
            ChunkRecord(rid, p.step, p.t_obs_s, p.t_start_s, t_ready, compute_s, status, detail)
        )

    def _service_virtual(self, now_s: float) -> None:
        """Under SimClock: if the virtual worker is free at ``now_s``, run the waiting request
        (the control thread waits for it) and schedule its chunk's release."""
        obs = self._mailbox
        if obs is None or self._hung or self._dead or now_s < self._busy_until:
            return
        self._mailbox = None
        rid = self._new_id()
        self.stats.requests += 1
        t_start = max(obs.t_obs_s, self._busy_until)
        p = _Pending(
            obs.step,
            obs.t_obs_s,
            t_start,
            obs.delay_steps,
            obs.committed.shape[0],
            self._last_sync,
            self._q_obs(obs),
        )
        self.inference.submit(rid, obs)
        res = self.inference.wait(rid, self.config.virtual_timeout_s)
        if res is None:
            self._take_dead()
            if self._dead:
                self.stats.errors += 1
                self._record(rid, p, math.nan, 0.0, "error", self.stats.last_error)
                return
            self._hung = True
            self.stats.hung += 1
            self.stats.errors += 1
            self.stats.last_error = (
                f"predict() did not return within {self.config.virtual_timeout_s:g} s"
            )
            log.error("planner: %s; treating the policy as hung", self.stats.last_error)
            self._record(rid, p, math.nan, 0.0, "hung", self.stats.last_error)
            return
        latency = self._sim.policy_latency() if self._sim is not None else 0.0
        t_ready = t_start + latency
        self._busy_until = t_ready
        self._finish(res, p, t_ready, t_start, math.nan)
