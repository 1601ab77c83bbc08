"""What the executor has already committed: the actions the loop will run for the next steps
with the chunks it holds now, and the joints those actions lead to.

A new chunk's inference overlaps the next ``d`` steps (the delay): they will execute the
committee of the chunks already visible. :meth:`Commitments.actions` returns those actions
(the ensemble over :meth:`~vote_ctrl.chunks.ChunkHistory.peek`, the same rule, committee size
and ages the loop will use), so a prefix-conditioned policy can continue them, and
:meth:`Commitments.rolled_proprio` turns them into the joint targets the stack will have
planned where the new chunk starts to act (the state a policy conditioned on the future state
expects). Exact when no other chunk arrives before those steps (one request in flight at a
time, the planner's ``idle`` trigger); an estimate otherwise.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vote_ctrl.chunks import ChunkHistory
from vote_ctrl.ensemble import Ensemble

RollForward = Callable[[np.ndarray], np.ndarray]
"""Committed actions ``[d, D]`` -> the joint targets (rad) the arm stage plans after them."""


class Commitments:
    """The committed actions and the rolled-forward state (see the module docstring).

    Args:
        history: the chunk history the loop reads.
        ensemble: the loop's ensemble.
        max_committee: the loop's committee size.
        roll: the arm stage's look-ahead (None: no arm, the proprio is never rolled).
    """

    def __init__(
        self,
        history: ChunkHistory,
        ensemble: Ensemble,
        max_committee: int,
        roll: RollForward | None = None,
    ) -> None:
        self.history = history
        self.ensemble = ensemble
        self.max_committee = max_committee
        self.roll = roll

    def actions(self, start: int, n: int) -> np.ndarray:
        """The actions the loop will execute for steps ``start .. start + n - 1``:
        ``[m, action_dim]`` with ``m <= n`` (it stops at the first step nothing covers)."""
        out = np.zeros((max(n, 0), self.history.action_dim))
        m = 0
        for j in range(start, start + max(n, 0)):
            committee, sources = self.history.peek(j, self.max_committee)
            if committee.shape[0] == 0:
                break
            out[m] = self.ensemble.combine(committee, sources[:, 1])
            m += 1
        return out[:m]

    def rolled_proprio(self, committed: np.ndarray, proprio: np.ndarray) -> np.ndarray | None:
        """``proprio`` (``[q (n joints, rad), gripper...]``) with the joints replaced by the
        targets planned after ``committed`` (the gripper stays measured: a closed jaw around
        a cube reads its width, not the command). None without an arm stage."""
        if self.roll is None:
            return None
        q = np.asarray(self.roll(committed), dtype=np.float64)
        out = np.array(proprio, dtype=np.float64)
        if out.shape[0] < q.shape[0]:
            raise ValueError(f"proprio of {out.shape[0]} values for {q.shape[0]} joints")
        out[: q.shape[0]] = q
        return out
