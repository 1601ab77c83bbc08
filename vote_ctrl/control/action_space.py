"""What a policy's actions mean, as data, and the form the stack executes them in.

Spaces (``[policy] action_space``), ``n`` the arm's joints, the gripper number last:

- ``ee_delta``: ``[dx, dy, dz, droll, dpitch, dyaw, g]`` per step, m and rad in the base frame
  (Bridge; OpenVLA, Octo). Executed as it is: EE target -> IK.
- ``ee_pose``: ``[x, y, z, rotation, g]`` the absolute TCP pose, m, base frame, the rotation
  in ``[policy] rotation`` (rpy, axis_angle, quat, rot6d: :mod:`vote_ctrl.control.rotations`;
  Diffusion Policy on real arms). Executed through the EE stage's per-step limits -> IK.
- ``joint_position``: ``[q_1 .. q_n, g]`` absolute joint targets, rad (ACT, pi0 on ALOHA,
  SmolVLA).
- ``joint_relative``: ``[dq_1 .. dq_n, g]`` offsets from the joints read at the observation,
  rad (what openpi and LeRobot call relative).
- ``joint_velocity``: ``[qd_1 .. qd_n, g]`` rad/s, each held for one action step (DROID).

A chunk of a joint space becomes absolute joint targets when it enters the history
(:meth:`ActionSpace.executed`): relative offsets are added to the observation's joints,
velocities integrated over each step from them. So every prediction for a step is an absolute
target whatever the observation it came from, and the ensembles compare like with like
(docs/design.md, 'Policies and ensembles'). A pose enters as ``[x, y, z, r6 (6), g]``, its
rotation in the 6D form whatever the policy wrote (a convex combination of 6D rotations is
one again after Gram-Schmidt); a quaternion far from unit norm or a degenerate 6D rotation
rejects the chunk. The gripper becomes the open fraction in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vote_ctrl.chunks import ChunkRejected
from vote_ctrl.control.rotations import ROTATION_DIMS, RotationError, matrices, to_rot6d
from vote_ctrl.policy.settings import ActionSpaceKind, GripperKind, PolicySection, RotationKind
from vote_ctrl.robot.model import Robot

FloatArray = npt.NDArray[np.float64]

JOINT_SPACES: tuple[ActionSpaceKind, ...] = ("joint_position", "joint_relative", "joint_velocity")

POSE_DIM = 10
"""Numbers of an executed pose: position (3), 6D rotation (6), gripper open fraction."""
POSE_MARGIN_M = 0.1
"""How far outside the TCP workspace box a pose target may lie before its chunk is rejected
(the stage clamps a target into the box; one far outside it is garbage)."""

LIMIT_MARGIN_RAD = 0.25
"""How far past a joint limit an absolute target may lie before the chunk is rejected as out
of range (a target just past a limit is clamped by the stage, one far past it is garbage). A
learned policy's targets hover at a limit where the task works there (the PiPER's J5 at the
grasp height) and its errors reach 0.05-0.1 rad there: 0.05 refused whole chunks of them."""


@dataclass(frozen=True)
class ActionSpace:
    """A policy's action space and gripper convention (see the module docstring)."""

    kind: ActionSpaceKind = "ee_delta"
    gripper: GripperKind = "open1"
    rotation: RotationKind = "rpy"
    """``ee_pose``: how the rotation is written."""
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
            rotation=policy.rotation,
            gripper_threshold=policy.gripper_threshold,
            gripper_width_m=width,
        )

    @property
    def joint(self) -> bool:
        """A joint space: executed as absolute joint targets, no IK."""
        return self.kind in JOINT_SPACES

    @property
    def pose(self) -> bool:
        """``ee_pose``: absolute TCP poses, executed through the EE stage and the IK."""
        return self.kind == "ee_pose"

    @property
    def absolute(self) -> bool:
        """The actions are absolute targets (a joint space or ``ee_pose``): an ensemble may
        read them as displacements from the commanded target (``ensemble.absolute``)."""
        return self.joint or self.pose

    def dim(self, n_joints: int) -> int:
        """Numbers per action as the policy writes it: 7 for ``ee_delta``, ``n_joints + 1``
        for the joint spaces, 3 + the rotation's + 1 for ``ee_pose``."""
        if self.pose:
            return 3 + ROTATION_DIMS[self.rotation] + 1
        return n_joints + 1 if self.joint else 7

    def executed_dim(self, n_joints: int) -> int:
        """Numbers per action as the stack executes it (:meth:`executed`)."""
        return POSE_DIM if self.pose else self.dim(n_joints)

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
        if self.pose:
            try:
                rot = matrices(self.rotation, a[:, 3:-1])
            except RotationError as exc:
                raise ChunkRejected("rotation", str(exc)) from None
            return np.column_stack([a[:, :3], to_rot6d(rot), g])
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
        around zero for ``ee_delta``; for ``ee_pose`` the TCP workspace box with
        :data:`POSE_MARGIN_M`, the 6D entries in [-1, 1]; the joint limits with
        :data:`LIMIT_MARGIN_RAD` for the joint spaces; an open fraction in [0, 1]."""
        if self.pose:
            box = robot.workspace.tcp
            unit = np.full(6, 1.0 + 1e-9)
            lo = np.concatenate([np.asarray(box.lo_m) - POSE_MARGIN_M, -unit, [0.0]])
            hi = np.concatenate([np.asarray(box.hi_m) + POSE_MARGIN_M, unit, [1.0]])
            return lo, hi
        if not self.joint:
            m = np.asarray(max_abs, dtype=np.float64)
            return -m, m
        lo = np.append(robot.joints.lower_rad - LIMIT_MARGIN_RAD, 0.0)
        hi = np.append(robot.joints.upper_rad + LIMIT_MARGIN_RAD, 1.0)
        return lo, hi
