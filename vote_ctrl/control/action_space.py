"""What a policy's actions mean, as data, and the form the stack executes them in.

Spaces (``[policy] action_space``), ``n`` the arm's joints, the gripper number last:

- ``ee_delta``: ``[dx, dy, dz, droll, dpitch, dyaw, g]`` per step, m and rad in the base frame
  (Bridge; OpenVLA, Octo). Executed as it is: EE target -> IK.
- ``joint_position``: ``[q_1 .. q_n, g]`` absolute joint targets, rad (ACT, pi0 on ALOHA,
  SmolVLA).
- ``joint_relative``: ``[dq_1 .. dq_n, g]`` offsets from the joints read at the observation,
  rad (what openpi and LeRobot call relative).
- ``joint_velocity``: ``[qd_1 .. qd_n, g]`` rad/s, each held for one action step (DROID).

A chunk of a joint space becomes absolute joint targets when it enters the history
(:meth:`ActionSpace.executed`): relative offsets are added to the observation's joints,
velocities integrated over each step from them. So every prediction for a step is an absolute
target whatever the observation it came from, and the ensembles compare like with like
(docs/design.md, 'Policies and ensembles'). The gripper becomes the open fraction in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vote_ctrl.policy.settings import ActionSpaceKind, GripperKind, PolicySection
from vote_ctrl.robot.model import Robot

FloatArray = npt.NDArray[np.float64]

JOINT_SPACES: tuple[ActionSpaceKind, ...] = ("joint_position", "joint_relative", "joint_velocity")

LIMIT_MARGIN_RAD = 0.05
"""How far past a joint limit an absolute target may lie before the chunk is rejected as out
of range (a target just past a limit is clamped by the stage, one far past it is garbage)."""


@dataclass(frozen=True)
class ActionSpace:
    """A policy's action space and gripper convention (see the module docstring)."""

    kind: ActionSpaceKind = "ee_delta"
    gripper: GripperKind = "open1"
    gripper_threshold: float = 0.5
    gripper_width_m: float = 0.08
    """The jaw's full opening, m (``width_m``: a number this wide is fully open)."""

    @classmethod
    def from_config(cls, policy: PolicySection, robot: Robot | None = None) -> ActionSpace:
        width = 0.08
        if robot is not None:  # two mirrored fingers: the jaw opens twice a finger's travel
            g = robot.description.gripper
            width = 2.0 * (g.open_m - g.closed_m)
        return cls(
            kind=policy.action_space,
            gripper=policy.gripper,
            gripper_threshold=policy.gripper_threshold,
            gripper_width_m=width,
        )

    @property
    def joint(self) -> bool:
        """A joint space: executed as absolute joint targets, no IK."""
        return self.kind in JOINT_SPACES

    def dim(self, n_joints: int) -> int:
        """Numbers per action: 7 for ``ee_delta``, ``n_joints + 1`` for the joint spaces."""
        return n_joints + 1 if self.joint else 7

    def open_fraction(self, g: FloatArray) -> FloatArray:
        """The gripper numbers ``g [N]`` as open fractions in [0, 1]."""
        g = np.asarray(g, dtype=np.float64)
        if self.gripper == "open1":
            return g
        if self.gripper == "closed1":
            return 1.0 - g
        if self.gripper == "binary":
            return (g > self.gripper_threshold).astype(np.float64)
        return g / self.gripper_width_m  # width_m

    def from_open_fraction(self, f: FloatArray) -> FloatArray:
        """The inverse of :meth:`open_fraction` (``binary``: 1 above one half, else 0)."""
        f = np.asarray(f, dtype=np.float64)
        if self.gripper == "open1":
            return f
        if self.gripper == "closed1":
            return 1.0 - f
        if self.gripper == "binary":
            return np.where(f > 0.5, self.gripper_threshold + 1.0, self.gripper_threshold - 1.0)
        return f * self.gripper_width_m

    def executed(self, actions: FloatArray, q_obs: FloatArray, action_hz: float) -> FloatArray:
        """``actions [N, dim]`` as the stage executes them: ``ee_delta`` unchanged but for the
        gripper; joint spaces as absolute targets ``[N, n + 1]`` (rad, open fraction) from the
        joints ``q_obs [n]`` read at the observation."""
        a = np.array(actions, dtype=np.float64)
        g = self.open_fraction(a[:, -1])
        if self.kind == "ee_delta":
            a[:, -1] = g
            return a
        q0 = np.asarray(q_obs, dtype=np.float64)
        if self.kind == "joint_position":
            q = a[:, :-1]
        elif self.kind == "joint_relative":
            q = q0 + a[:, :-1]
        else:  # joint_velocity: each velocity held for one step
            q = q0 + np.cumsum(a[:, :-1], axis=0) / action_hz
        return np.column_stack([q, g])

    def bounds(self, robot: Robot, max_abs: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(low, high) of an executed action, beyond which a chunk is rejected: ``max_abs``
        around zero for ``ee_delta``; the joint limits with :data:`LIMIT_MARGIN_RAD` and an
        open fraction in [0, 1] for the joint spaces."""
        if not self.joint:
            m = np.asarray(max_abs, dtype=np.float64)
            return -m, m
        lo = np.append(robot.joints.lower_rad - LIMIT_MARGIN_RAD, 0.0)
        hi = np.append(robot.joints.upper_rad + LIMIT_MARGIN_RAD, 1.0)
        return lo, hi
