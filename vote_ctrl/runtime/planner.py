"""The planner: runs a Policy on a background thread and feeds chunks into the history.

- The newest observation wins: one that arrives while an older one is still waiting replaces
  it (counted as superseded); the running predict() is never interrupted.
- A policy exception or an invalid output (shape, NaN/inf, far out of range) is counted and
  logged and never reaches the control loop; the planner keeps serving.
- Triggers: ``idle`` asks for a new observation as soon as the previous chunk is done;
  ``every`` asks every ``every_steps`` action steps.
- Wall clock: the chunk is ready when predict() returns (``t_ready = clock.now()``).
  SimClock: the chunk is computed at once but released at ``max(t_obs, busy_until) +
  latency`` from the clock's latency model, so asynchronous behaviour is deterministic.

The control loop talks to the planner only through the :class:`ObservationSink` methods
``wants_observation`` and ``offer`` (it never imports this module).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from vote_ctrl.chunks import ActionChunk, ChunkHistory, ChunkRejected, check_actions
from vote_ctrl.policy.base import Observation, Policy
from vote_ctrl.timing.clock import Clock

log = logging.getLogger(__name__)

Trigger = Literal["idle", "every"]


@dataclass(frozen=True)
class ChunkRecord:
    """What happened to one request (one observation handed to the policy).

    ``status``: ``ok`` (entered the history), ``error`` (predict raised), ``invalid`` (bad
    output), ``stale`` (every action already past on arrival), ``hung`` (predict did not
    return within the virtual-clock allowance).
    """

    request_id: int
    step_obs: int
    t_obs_s: float
    t_start_s: float
    t_ready_s: float
    compute_s: float
    """Wall-clock seconds spent in prepare() + predict() (real cost, even under SimClock)."""
    status: str
    detail: str = ""


@dataclass
class PlannerStats:
    """Counters for the run summary."""

    requests: int = 0
    chunks: int = 0
    superseded: int = 0
    errors: int = 0
    invalid: Counter[str] = field(default_factory=Counter)
    stale: int = 0
    last_error: str = ""


class Planner:
    """Runs ``policy`` asynchronously; the loop offers observations, chunks go to ``history``.

    Args:
        policy: the Policy (``predict(obs) -> [chunk_size, d]``).
        history: where valid chunks go.
        clock: the shared clock (``is_virtual`` selects the deterministic SimClock behaviour).
        trigger: ``"idle"`` or ``"every"``.
        every_steps: steps between observations for ``trigger="every"``.
        step_offset: chunk action i is for step ``obs.step + i + step_offset``.
        prepare: run on the planner thread before predict (e.g. render the camera image from
            a state snapshot), so rendering never runs on the control thread.
        stop_timeout_s: how long :meth:`stop` waits for a running predict().
        virtual_timeout_s: under SimClock, how long (real seconds) the loop waits for
            predict() before declaring the policy hung (the watchdog then takes over).
    """

    def __init__(
        self,
        policy: Policy,
        history: ChunkHistory,
        clock: Clock,
        *,
        trigger: Trigger = "idle",
        every_steps: int = 4,
        step_offset: int = 0,
        prepare: Callable[[Observation], Observation] | None = None,
        stop_timeout_s: float = 5.0,
        virtual_timeout_s: float = 120.0,
    ) -> None:
        if trigger not in ("idle", "every"):
            raise ValueError(f"trigger must be 'idle' or 'every', got {trigger!r}")
        if every_steps < 1:
            raise ValueError(f"every_steps must be >= 1, got {every_steps}")
        chunk_size = int(policy.chunk_size)
        if chunk_size < 1:
            raise ValueError(f"policy chunk_size must be >= 1, got {chunk_size}")
        self.policy = policy
        self.chunk_size = chunk_size
        self.history = history
        self.clock = clock
        self.trigger: Trigger = trigger
        self.every_steps = every_steps
        self.step_offset = step_offset
        self.prepare = prepare
        self.stop_timeout_s = stop_timeout_s
        self.virtual_timeout_s = virtual_timeout_s
        self.stats = PlannerStats()
        self.records: list[ChunkRecord] = []

        self._cv = threading.Condition()
        self._mailbox: Observation | None = None
        self._busy = False  # a request is being computed (wall) / handed over (virtual)
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._last_offer_step: int | None = None
        self._next_id = 0
        # SimClock bookkeeping: when the (virtual) worker becomes free again.
        self._busy_until = -float("inf")
        self._hung = False
        self._done = threading.Event()
        self._pending_virtual: tuple[Observation, float] | None = None

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Start the worker thread (idempotent)."""
        if self._thread is not None:
            return
        self._stopping = False
        self._thread = threading.Thread(target=self._worker, name="vote-ctrl-planner",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> bool:
        """Stop the worker and join it; returns False if predict() was still running after
        ``stop_timeout_s`` (the daemon thread is then abandoned and the fact logged)."""
        with self._cv:
            self._stopping = True
            self._mailbox = None
            self._cv.notify_all()
        thread, self._thread = self._thread, None
        if thread is None:
            return True
        thread.join(self.stop_timeout_s)
        if thread.is_alive():
            log.warning("planner: predict() still running %.1f s after stop; abandoning it",
                        self.stop_timeout_s)
            return False
        return True

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- ObservationSink -----------------------------------------------------------------------
    def wants_observation(self, k: int, now_s: float) -> bool:
        """Whether the loop should take an observation at step ``k`` (time ``now_s``)."""
        if self.clock.is_virtual:
            self._service_virtual(now_s)
        if self.trigger == "every":
            return self._last_offer_step is None or k - self._last_offer_step >= self.every_steps
        if self.clock.is_virtual:
            return not self._hung and now_s >= self._busy_until and self._mailbox is None
        with self._cv:
            return not self._busy and self._mailbox is None

    def offer(self, obs: Observation) -> None:
        """Hand an observation to the planner; the newest replaces one still waiting."""
        if self._thread is None:
            raise RuntimeError("planner not started")
        self._last_offer_step = obs.step
        with self._cv:
            if self._mailbox is not None:
                self.stats.superseded += 1
            self._mailbox = obs
        if self.clock.is_virtual:
            self._service_virtual(obs.t_obs_s)
        else:
            with self._cv:
                self._cv.notify_all()

    # -- virtual-clock scheduling ----------------------------------------------------------------
    def _service_virtual(self, now_s: float) -> None:
        """Under SimClock: if the virtual worker is free at ``now_s``, run the waiting request
        (synchronously on the worker thread) and schedule its chunk's release."""
        if self._hung:
            return
        with self._cv:
            obs = self._mailbox
            if obs is None or now_s < self._busy_until:
                return
            self._mailbox = None
            t_start = max(obs.t_obs_s, self._busy_until)
            self._pending_virtual = (obs, t_start)
            self._busy = True
            self._done.clear()
            self._cv.notify_all()
        if not self._done.wait(self.virtual_timeout_s):
            self._hung = True
            self.stats.errors += 1
            self.stats.last_error = f"predict() did not return within {self.virtual_timeout_s} s"
            log.error("planner: %s; treating the policy as hung", self.stats.last_error)

    # -- worker --------------------------------------------------------------------------------
    def _worker(self) -> None:
        try:
            self._serve()
        finally:
            # Resources that prepare() bound to this thread (e.g. a GL context) are freed here.
            close = getattr(self.prepare, "close", None)
            if callable(close):
                try:
                    close()
                except Exception as exc:  # never let cleanup mask the run's outcome
                    log.warning("planner: prepare.close() failed: %s", exc)

    def _serve(self) -> None:
        virtual = self.clock.is_virtual
        while True:
            with self._cv:
                while not self._stopping and (
                    (virtual and not self._busy) or (not virtual and self._mailbox is None)
                ):
                    self._cv.wait()
                if self._stopping:
                    return
                if virtual:
                    assert self._pending_virtual is not None
                    obs, t_start = self._pending_virtual
                    self._pending_virtual = None
                else:
                    obs, self._mailbox = self._mailbox, None
                    t_start = self.clock.now()
                    self._busy = True
            try:
                self._run_request(obs, t_start)
            finally:
                with self._cv:
                    self._busy = False
                if virtual:
                    self._done.set()

    def _run_request(self, obs: Observation, t_start_s: float) -> None:
        rid = self._next_id
        self._next_id += 1
        self.stats.requests += 1
        wall0 = time.perf_counter()
        status, detail = "ok", ""
        actions: np.ndarray | None = None
        try:
            prepared = self.prepare(obs) if self.prepare is not None else obs
            raw = self.policy.predict(prepared)
            actions = check_actions(raw, self.history.action_dim, chunk_size=self.chunk_size,
                                    max_abs=self.history.max_abs)
        except ChunkRejected as exc:
            status, detail = "invalid", f"{exc.reason}: {exc}"
            self.stats.invalid[exc.reason] += 1
        except Exception as exc:  # a policy bug must never take the control loop down
            status, detail = "error", f"{type(exc).__name__}: {exc}"
            self.stats.errors += 1
        compute_s = time.perf_counter() - wall0
        if self.clock.is_virtual:
            latency = self.clock.policy_latency()  # type: ignore[attr-defined]
            t_ready = t_start_s + latency
            self._busy_until = t_ready
        else:
            t_ready = self.clock.now()
        if status != "ok":
            self.stats.last_error = detail
            self._log_problem(rid, status, detail)
        else:
            assert actions is not None
            chunk = ActionChunk(obs.step + self.step_offset, actions, obs.t_obs_s, t_ready, rid)
            try:
                self.history.add(chunk)
                self.stats.chunks += 1
            except ChunkRejected as exc:
                status, detail = exc.reason, str(exc)
                if exc.reason == "stale":
                    self.stats.stale += 1
                else:
                    self.stats.invalid[exc.reason] += 1
        self.records.append(
            ChunkRecord(rid, obs.step, obs.t_obs_s, t_start_s, t_ready, compute_s, status, detail)
        )

    def _log_problem(self, rid: int, status: str, detail: str) -> None:
        n = self.stats.errors + sum(self.stats.invalid.values())
        if n <= 5 or n % 100 == 0:
            log.warning("planner: request %d %s: %s (%d so far)", rid, status, detail, n)
