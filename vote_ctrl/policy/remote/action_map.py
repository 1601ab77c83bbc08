"""A server's actions onto the robot's (``[remote]`` ``action_*``, ``gripper``, ``frame``).

The robot's actions are in ``[policy] action_space``: Bridge's ``[dx, dy, dz, droll, dpitch,
dyaw, gripper]`` by default (metres and radians in the robot's base frame), or joints
``[q_1 .. q_n, gripper]``; the gripper last, absolute with 1 = open. A server may use other
units, another dimension order (or more dims: another arm, a second arm), another gripper
convention or deltas in the tool frame; the map says which, and turns each answer into
``[N, len(action_dims)]`` float64 for the planner, which then validates it like any chunk
(shape, finite, in range). What the map itself cannot read (not a
2-D real array, fewer dims than it names, fewer actions than it needs) is a
:class:`~vote_ctrl.chunks.ChunkRejected` with reason ``shape`` or ``not_array``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vote_ctrl.chunks import ACTION_DIM, ChunkRejected
from vote_ctrl.policy.remote.settings import GripperConvention, RemoteConfig

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ActionMap:
    """How one answer becomes ``chunk_size`` Bridge actions.

    Attributes:
        chunk_size: actions taken from each answer (after ``skip``).
        skip: leading actions dropped (a server whose chunk starts before the observation).
        dims: server dim of each robot dim (the gripper's last).
        scale: factor of each robot dim but the gripper (server units -> m, rad, rad/s).
        gripper: the server's gripper convention (``[remote] gripper``).
        tool_frame: the server's deltas are in the tool frame (rotated into the base frame
            with the tool's orientation at the observation).
    """

    chunk_size: int
    skip: int = 0
    dims: tuple[int, ...] = tuple(range(ACTION_DIM))
    scale: tuple[float, ...] = (1.0,) * (ACTION_DIM - 1)
    gripper: GripperConvention = "bridge"
    tool_frame: bool = False
    exact: bool = False
    """Every answer must hold exactly ``skip + chunk_size`` actions (a chunk size learned
    from the first answer: a server's chunk length does not change)."""

    @classmethod
    def from_config(cls, remote: RemoteConfig, chunk_size: int) -> ActionMap:
        n = len(remote.action_dims) - 1
        scale = tuple(remote.action_scale) or (1.0,) * n
        if len(scale) != n:
            raise ValueError(
                f"remote.action_scale has {len(scale)} factors, expected {n} (one per "
                "remote.action_dims entry but the gripper's) or none"
            )
        if remote.frame == "tool" and len(remote.action_dims) != ACTION_DIM:
            raise ValueError("remote.frame = 'tool' is for end-effector deltas (7 action_dims)")
        return cls(
            chunk_size=chunk_size,
            skip=remote.action_skip,
            dims=tuple(remote.action_dims),
            scale=scale,
            gripper=remote.gripper,
            tool_frame=remote.frame == "tool",
        )

    def __call__(self, actions: object, tool_rotation: FloatArray | None = None) -> FloatArray:
        """``[chunk_size, len(dims)]`` robot actions from the server's ``actions`` (``[N, D]``, or
        ``[D]`` for a server that answers one action). ``tool_rotation``: the tool's 3x3
        orientation in the base frame at the observation (needed when ``tool_frame``)."""
        if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "biuf":
            got = f"dtype {actions.dtype}" if isinstance(actions, np.ndarray) else type(actions)
            raise ChunkRejected("not_array", f"server actions: expected a real array, got {got}")
        arr = actions[None] if actions.ndim == 1 else actions
        need = max(self.dims) + 1
        if arr.ndim != 2 or arr.shape[1] < need:
            raise ChunkRejected(
                "shape",
                f"server actions: expected [N, >= {need}] (remote.action_dims), "
                f"got {list(actions.shape)}",
            )
        if self.exact and arr.shape[0] != self.skip + self.chunk_size:
            raise ChunkRejected(
                "shape",
                f"server actions: {arr.shape[0]} actions, its first answer had "
                f"{self.skip + self.chunk_size} (a server's chunk length is fixed)",
            )
        if arr.shape[0] < self.skip + self.chunk_size:
            raise ChunkRejected(
                "shape",
                f"server actions: {arr.shape[0]} actions, expected at least "
                f"{self.skip + self.chunk_size} (remote.action_skip + chunk size)",
            )
        picked = np.asarray(arr[self.skip : self.skip + self.chunk_size], dtype=np.float64)
        out = picked[:, list(self.dims)] * np.array([*self.scale, 1.0])
        if self.tool_frame:
            if tool_rotation is None:
                raise ValueError("remote.frame = 'tool' needs the tool's orientation")
            out[:, 0:3] = out[:, 0:3] @ tool_rotation.T
            out[:, 3:6] = out[:, 3:6] @ tool_rotation.T  # small rotations: as rotation vectors
        out[:, -1] = to_open_fraction(self.gripper, out[:, -1])
        return out


def to_open_fraction(convention: GripperConvention, g: FloatArray) -> FloatArray:
    """A server's gripper numbers as the robot's (1 = open)."""
    if convention == "inverted":
        return 1.0 - g
    if convention == "signed":
        return (1.0 - g) / 2.0
    return g


def from_open_fraction(convention: GripperConvention, f: FloatArray) -> FloatArray:
    """The inverse of :func:`to_open_fraction` (what a server is sent as the gripper state)."""
    if convention == "inverted":
        return 1.0 - f
    if convention == "signed":
        return 1.0 - 2.0 * f
    return f
