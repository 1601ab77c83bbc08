"""``replay:FILE``: a recorded sequence of actions played back as a policy.

The file holds one action per row in the robot's action convention (Bridge: ``[dx, dy, dz,
droll, dpitch, dyaw, gripper]``; m, rad, gripper absolute with 1 = open), recorded at the
action rate: ``.npy`` (a float array ``[T, 7]``) or ``.csv`` (7 numbers per row; a first row
that is not numbers is a header). The chunk for step ``k`` is rows ``k .. k + chunk - 1``;
past the end the arm stays where it is (zero deltas, the last gripper value), so a replay
ends at rest. Every value is checked when the file is read: a row of the wrong length, a
non-finite number or an empty file is an error naming the file and the row, before anything
moves.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import Observation

PREFIX = "replay:"


class ReplayFileError(VoteCtrlError):
    """A replay file that cannot be used (names the file and what is wrong)."""


def load_actions(path: str | Path) -> npt.NDArray[np.float64]:
    """The actions of a replay file, ``[T, 7]`` float64 (see the module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise ReplayFileError(f"replay file {p}: not found")
    if p.suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ReplayFileError(f"replay file {p}: not a readable .npy array ({exc})") from None
        if arr.dtype.kind not in "fiu":
            raise ReplayFileError(f"replay file {p}: dtype {arr.dtype} is not numeric")
        arr = np.asarray(arr, dtype=np.float64)
    elif p.suffix == ".csv":
        arr = _read_csv(p)
    else:
        raise ReplayFileError(f"replay file {p}: expected .npy or .csv, got {p.suffix or 'none'}")
    if arr.ndim != 2 or arr.shape[1] != ACTION_DIM or arr.shape[0] == 0:
        raise ReplayFileError(
            f"replay file {p}: expected [T, {ACTION_DIM}] actions, got shape {list(arr.shape)}"
        )
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ReplayFileError(f"replay file {p}: row {int(np.argmax(bad))} is not finite")
    return arr


def _read_csv(p: Path) -> npt.NDArray[np.float64]:
    rows: list[list[float]] = []
    with p.open(newline="") as f:
        for i, row in enumerate(csv.reader(f)):
            if not row or all(not c.strip() for c in row):
                continue
            try:
                values = [float(c) for c in row]
            except ValueError:
                if i == 0 and not rows:
                    continue  # a header
                raise ReplayFileError(f"replay file {p}: row {i + 1} is not numbers") from None
            if len(values) != ACTION_DIM:
                raise ReplayFileError(
                    f"replay file {p}: row {i + 1} has {len(values)} values, expected {ACTION_DIM}"
                )
            rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, ACTION_DIM)


class ReplayPolicy:
    """Plays ``actions`` back: the chunk for ``obs.step`` (see the module docstring)."""

    def __init__(self, actions: npt.ArrayLike, chunk_size: int = 8) -> None:
        self.actions = np.asarray(actions, dtype=np.float64)
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.chunk_size = chunk_size
        rest = np.zeros(ACTION_DIM)
        rest[-1] = self.actions[-1, -1]
        self._rest = rest

    @property
    def steps(self) -> int:
        """Actions recorded."""
        return int(self.actions.shape[0])

    def reset(self, seed: int = 0) -> None:
        """Nothing to reset: a replay is the same every time."""

    def predict(self, obs: Observation) -> np.ndarray:
        k = max(0, int(obs.step))
        out = np.tile(self._rest, (self.chunk_size, 1))
        part = self.actions[k : k + self.chunk_size]
        out[: len(part)] = part
        return out


def replay_path(choice: str) -> Path | None:
    """The file of a ``replay:FILE`` policy choice, else None."""
    return Path(choice[len(PREFIX) :]) if choice.startswith(PREFIX) else None


__all__ = ["PREFIX", "ReplayFileError", "ReplayPolicy", "load_actions", "replay_path"]
