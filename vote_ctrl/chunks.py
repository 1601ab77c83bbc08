"""Action chunks and the history that answers "which predictions cover step k".

A chunk predicted from the observation of step ``k_obs`` holds actions for steps
``start_step, start_step + 1, ...`` (``start_step = k_obs + offset``). Chunks arrive
asynchronously; the control loop asks, once per action tick, for the predictions that the
newest chunks make for the current step (the committee of the ensemble).

Safety layer 1 (docs/design.md, 'Safety'): a chunk with non-finite values, a wrong shape or values
far outside the action statistics never enters the history; the reason is counted.
Predictions for steps already past are never returned.
"""

from __future__ import annotations

import dataclasses
import threading
from collections import Counter
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from pydantic import Field

from vote_ctrl.schema import section

ACTION_DIM = 7
"""Numbers per action in the Bridge convention: ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``
(metres and radians in the base frame, gripper 1 = open). The one definition."""

REJECT_REASONS = ("not_array", "shape", "nonfinite", "out_of_range", "rotation", "stale")
"""Why a chunk can be refused. ``stale``: every one of its steps was already past on arrival;
``rotation``: an ``ee_pose`` rotation that is none (a non-unit quaternion, a degenerate 6D)."""


@dataclass(frozen=True)
class ActionChunk:
    """N consecutive actions predicted from one observation.

    Attributes:
        start_step: step index of ``actions[0]`` on the control grid.
        actions: float64 array ``[N, action_dim]`` in the robot's action convention
            (unnormalized; e.g. Bridge: metres and radians in the base frame, gripper in [0, 1]).
        t_obs_s: time the observation was taken, s (clock time).
        t_ready_s: time the chunk becomes usable, s (clock time; under SimClock
            ``t_obs + latency``).
        chunk_id: sequence number assigned by the producer (planner), for records.
    """

    start_step: int
    actions: np.ndarray
    t_obs_s: float
    t_ready_s: float
    chunk_id: int = -1

    @property
    def size(self) -> int:
        """Number of actions N."""
        return int(self.actions.shape[0])

    @property
    def end_step(self) -> int:
        """One past the last step covered."""
        return self.start_step + self.size

    @property
    def latency_s(self) -> float:
        """Observation-to-ready latency, s."""
        return self.t_ready_s - self.t_obs_s

    def covers(self, k: int) -> bool:
        return self.start_step <= k < self.end_step


class ChunkRejected(ValueError):
    """An invalid chunk; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


def check_actions(
    actions: object,
    action_dim: int,
    *,
    chunk_size: int | None = None,
    max_abs: np.ndarray | None = None,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Validate a policy output; return it as a read-only float64 ``[N, action_dim]`` copy.
    ``max_abs [d]``: a bound on |value| per dim; ``bounds`` (low, high) ``[d]`` each: the
    range per dim (an absolute space: joint limits), checked instead when given.

    Raises :class:`ChunkRejected` naming what was wrong.
    """
    if not isinstance(actions, np.ndarray):
        raise ChunkRejected("not_array", f"expected a numpy array, got {type(actions).__name__}")
    if actions.ndim != 2 or actions.shape[1] != action_dim or actions.shape[0] < 1:
        raise ChunkRejected("shape", f"expected shape [N, {action_dim}], got {list(actions.shape)}")
    if chunk_size is not None and actions.shape[0] != chunk_size:
        raise ChunkRejected(
            "shape", f"expected {chunk_size} actions (policy chunk_size), got {actions.shape[0]}"
        )
    if not np.issubdtype(actions.dtype, np.number) or np.iscomplexobj(actions):
        raise ChunkRejected("not_array", f"expected real numbers, got dtype {actions.dtype}")
    arr = np.array(actions, dtype=np.float64)  # a private copy: the producer may reuse its buffer
    finite = np.isfinite(arr)
    if not finite.all():
        i, j = np.argwhere(~finite)[0]
        raise ChunkRejected("nonfinite", f"non-finite value {arr[i, j]} at action {i}, dim {j}")
    if bounds is not None:
        lo, hi = bounds
        out = (arr < lo) | (arr > hi)
        if out.any():
            i, j = np.argwhere(out)[0]
            raise ChunkRejected(
                "out_of_range",
                f"{arr[i, j]:.6g} at action {i}, dim {j} is outside [{lo[j]:.6g}, {hi[j]:.6g}]",
            )
    elif max_abs is not None:
        over = np.abs(arr) > max_abs
        if over.any():
            i, j = np.argwhere(over)[0]
            raise ChunkRejected(
                "out_of_range",
                f"|{arr[i, j]:.6g}| at action {i}, dim {j} exceeds the bound {max_abs[j]:.6g}",
            )
    arr.setflags(write=False)
    return arr


@dataclass
class HistoryStats:
    """Counters of the history (read by the runner for the run summary)."""

    added: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    stale_predictions_dropped: int = 0
    """Predictions that were never usable: steps already past when their chunk arrived."""
    past_queries: int = 0
    """Queries for a step behind the frontier (answered with nothing)."""


class ChunkHistory:
    """Thread-safe store of recent chunks; the planner adds, the control loop queries.

    Chunks become visible at their ready time: :meth:`advance` (called by the loop with the
    clock's time at each action tick) releases those whose ``t_ready_s`` has come. Under the
    wall clock the planner adds chunks when they are ready, so they are visible at once.
    """

    def __init__(
        self,
        action_dim: int = 7,
        capacity: int = 64,
        *,
        max_abs: np.ndarray | list[float] | None = None,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
        chunk_size: int | None = None,
    ) -> None:
        """``max_abs``: |value| bound per dim; ``bounds``: (low, high) per dim instead (an
        absolute action space)."""
        if action_dim < 1 or capacity < 1:
            raise ValueError("action_dim and capacity must be >= 1")
        self.action_dim = action_dim
        self.capacity = capacity
        self.chunk_size = chunk_size
        self.max_abs = None if max_abs is None else np.asarray(max_abs, dtype=np.float64)
        if self.max_abs is not None and self.max_abs.shape != (action_dim,):
            raise ValueError(f"max_abs must have {action_dim} values, got {self.max_abs.shape}")
        self.bounds = bounds
        if bounds is not None and not (bounds[0].shape == bounds[1].shape == (action_dim,)):
            raise ValueError(f"bounds must have {action_dim} values each")
        self.stats = HistoryStats()
        self._lock = threading.Lock()
        self._pending: list[ActionChunk] = []  # not ready yet, ordered by ready time
        self._chunks: list[ActionChunk] = []  # visible, ordered by (start_step, arrival)
        self._frontier = -(2**62)  # the newest step queried; earlier steps are past
        self._now = -float("inf")
        self._next_id = 0
        # Preallocated committee buffer: predictions_for never allocates large arrays.
        self._committee = np.zeros((capacity, action_dim), dtype=np.float64)
        self._sources = np.zeros((capacity, 2), dtype=np.int64)

    # -- producer side -------------------------------------------------------------------------
    def add(self, chunk: ActionChunk) -> ActionChunk:
        """Validate and store a chunk; returns the stored chunk (actions as a private copy).

        Raises :class:`ChunkRejected` (and counts the reason) for an invalid chunk, or a ready
        one whose steps are all past; such a chunk never enters the history. A chunk whose
        ready time is still ahead waits; if it is wholly stale when released it is dropped
        and counted then.
        """
        try:
            actions = check_actions(
                chunk.actions,
                self.action_dim,
                chunk_size=self.chunk_size,
                max_abs=self.max_abs,
                bounds=self.bounds,
            )
        except ChunkRejected as exc:
            with self._lock:
                self.stats.rejected[exc.reason] += 1
            raise
        with self._lock:
            cid = chunk.chunk_id if chunk.chunk_id >= 0 else self._next_id
            self._next_id = max(self._next_id, cid + 1)
            stored = ActionChunk(chunk.start_step, actions, chunk.t_obs_s, chunk.t_ready_s, cid)
            if stored.t_ready_s <= self._now:
                if not self._insert_visible(stored):
                    raise ChunkRejected(
                        "stale",
                        f"every step of the chunk ({stored.start_step}.."
                        f"{stored.end_step - 1}) is past (now at step {self._frontier})",
                    )
            else:
                self._pending.append(stored)
                self._pending.sort(key=lambda c: c.t_ready_s)
            self.stats.added += 1
        return stored

    def _insert_visible(self, chunk: ActionChunk) -> bool:
        """Store a ready chunk; False (counted) when every one of its steps is past."""
        # Steps up to the frontier are past: those predictions can never be executed.
        past = max(0, min(chunk.end_step, self._frontier + 1) - chunk.start_step)
        if past >= chunk.size:
            self.stats.rejected["stale"] += 1
            self.stats.stale_predictions_dropped += chunk.size
            return False
        self.stats.stale_predictions_dropped += past
        i = len(self._chunks)
        while i > 0 and self._chunks[i - 1].start_step > chunk.start_step:
            i -= 1
        self._chunks.insert(i, chunk)
        if len(self._chunks) > self.capacity:
            del self._chunks[0]
        return True

    # -- consumer side -------------------------------------------------------------------------
    def advance(self, now_s: float) -> int:
        """Make chunks with ``t_ready_s <= now_s`` visible; returns how many were released."""
        with self._lock:
            self._now = max(self._now, now_s)
            n = 0
            while self._pending and self._pending[0].t_ready_s <= self._now:
                self._insert_visible(self._pending.pop(0))
                n += 1
            return n

    def predictions_with_sources(self, k: int, max_n: int) -> tuple[np.ndarray, np.ndarray]:
        """Predictions for step ``k`` from the newest ``max_n`` visible chunks covering k.

        Returns ``(committee [n, action_dim], sources [n, 2])``, oldest chunk first; each source
        row is ``(chunk_id, index in chunk)``. Both are views of preallocated buffers, valid
        until the next call. Step k becomes the frontier: earlier steps are past and any later
        query for them returns nothing.
        """
        if max_n < 1:
            raise ValueError(f"max_n must be >= 1, got {max_n}")
        max_n = min(max_n, self.capacity)
        with self._lock:
            if k < self._frontier:
                self.stats.past_queries += 1
                return self._committee[:0], self._sources[:0]
            if k > self._frontier:
                self._frontier = k
                # Chunks that end before k can never contribute again.
                keep = [c for c in self._chunks if c.end_step > k]
                if len(keep) != len(self._chunks):
                    self._chunks = keep
            n = 0
            for chunk in reversed(self._chunks):  # newest first
                if chunk.covers(k):
                    n += 1
                    if n == max_n:
                        break
            # Fill oldest first.
            row = n
            for chunk in reversed(self._chunks):
                if row == 0:
                    break
                if chunk.covers(k):
                    row -= 1
                    idx = k - chunk.start_step
                    self._committee[row] = chunk.actions[idx]
                    self._sources[row, 0] = chunk.chunk_id
                    self._sources[row, 1] = idx
            return self._committee[:n], self._sources[:n]

    def peek(self, k: int, max_n: int) -> tuple[np.ndarray, np.ndarray]:
        """What :meth:`predictions_with_sources` would answer for a FUTURE step ``k`` with the
        chunks visible now, without moving the frontier (the executor's view of what is
        committed). Returns new arrays ``(committee [n, d], sources [n, 2])``, oldest first."""
        if max_n < 1:
            raise ValueError(f"max_n must be >= 1, got {max_n}")
        with self._lock:
            covering = [c for c in self._chunks if c.covers(k)][-min(max_n, self.capacity) :]
            committee = np.array([c.actions[k - c.start_step] for c in covering], dtype=np.float64)
            sources = np.array([(c.chunk_id, k - c.start_step) for c in covering], dtype=np.int64)
        return committee.reshape(len(covering), self.action_dim), sources.reshape(-1, 2)

    def predictions_for(self, k: int, max_n: int) -> np.ndarray:
        """The committee for step ``k``: ``[n, action_dim]``, oldest first (see
        :meth:`predictions_with_sources`)."""
        return self.predictions_with_sources(k, max_n)[0]

    # -- inspection ----------------------------------------------------------------------------
    @property
    def frontier(self) -> int:
        """The newest step queried so far."""
        return self._frontier

    def visible(self) -> list[ActionChunk]:
        """Snapshot of the visible chunks, oldest first."""
        with self._lock:
            return list(self._chunks)

    def pending(self) -> list[ActionChunk]:
        """Snapshot of the chunks not ready yet."""
        with self._lock:
            return list(self._pending)

    def covers(self, k: int) -> bool:
        """Whether any visible chunk covers step ``k``."""
        with self._lock:
            return any(c.covers(k) for c in self._chunks)


@section("chunks")
class ChunksConfig:
    """Admission of chunks into the history (safety layer 1: reject)."""

    action_dim: Annotated[int, Field(ge=1, le=64, description="numbers per action")] = ACTION_DIM
    capacity: Annotated[int, Field(ge=1, le=4096, description="chunks kept in the history")] = 64
    max_abs: Annotated[
        list[Annotated[float, Field(gt=0.0)]],
        Field(
            min_length=1,
            description=(
                "per-dim |value| above which a chunk is rejected as far outside the action "
                "statistics"
            ),
        ),
    ] = dataclasses.field(default_factory=lambda: [1.0, 1.0, 1.0, 3.2, 3.2, 3.2, 1.0])
