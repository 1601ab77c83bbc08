"""The scripted expert in the absolute pose space (``ee_pose``): a pose policy with a known answer.

The expert plans end-effector deltas; this wrapper integrates each chunk, through an EE stage
(the robot's per-step clip and workspace box), into the absolute TCP poses a pose policy would
send, ``[x, y, z, rotation, g]`` (m, base frame), the rotation written in the space's form.
Like :class:`~vote_ctrl.sim.joint_expert.JointSpaceExpert`, the poses start where the stack
would apply the first delta: the pose planned for the step before the observation, or the
TCP pose of the observed joints when none was planned for it; a noisy expert's noise-free
twin (``clean``) carries that chain of starts.
"""

from __future__ import annotations

import numpy as np

from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.control.rotations import written
from vote_ctrl.policy.base import Observation, Policy
from vote_ctrl.robot.model import Robot


class PoseSpaceExpert:
    """``expert`` (a Bridge-delta policy) answering in ``space`` (``ee_pose``)."""

    def __init__(
        self, expert: Policy, robot: Robot, space: ActionSpace, clean: Policy | None = None
    ):
        if not space.pose:
            raise ValueError(f"PoseSpaceExpert needs the ee_pose space, got {space.kind!r}")
        self.expert = expert
        self.clean = clean
        self.robot = robot
        self.space = space
        self.chunk_size = expert.chunk_size
        self._ee = EndEffectorStage.from_robot(robot)
        self._planned: tuple[int, np.ndarray] | None = None  # (first step, poses [N, 4, 4])

    def reset(self, seed: int = 0) -> None:
        self.expert.reset(seed)
        if self.clean is not None:
            self.clean.reset(seed)
        self._planned = None

    def _start(self, step: int, q_obs: np.ndarray) -> np.ndarray:
        """Where the first delta applies: the pose planned for ``step - 1``, else the TCP
        pose of ``q_obs``."""
        if self._planned is not None:
            first, poses = self._planned
            i = step - 1 - first
            if 0 <= i < poses.shape[0]:
                return np.array(poses[i])
        return self.robot.tcp_pose(q_obs)

    def poses(self, deltas: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP poses ``[N, 4, 4]`` the deltas ``[N, 7]`` lead to from ``start`` (4, 4), and
        the gripper open fractions ``[N]``."""
        self._ee.reset(start)
        out = np.zeros((deltas.shape[0], 4, 4))
        grip = np.zeros(deltas.shape[0])
        for i, a in enumerate(deltas):
            target = self._ee.apply(a)
            out[i] = target.pose
            grip[i] = target.open_fraction
        return out, grip

    def predict(self, obs: Observation) -> np.ndarray:
        deltas = np.asarray(self.expert.predict(obs), dtype=np.float64)
        q_obs = np.asarray(obs.proprio[: self.robot.n_joints], dtype=np.float64)
        start = self._start(obs.step, q_obs)
        poses, grip = self.poses(deltas, start)
        if self.clean is not None:  # the chain of starts follows the noise-free plan
            plan, _ = self.poses(np.asarray(self.clean.predict(obs), dtype=np.float64), start)
            self._planned = (obs.step, plan)
        else:
            self._planned = (obs.step, poses)
        rotation = written(self.space.rotation, poses[:, :3, :3])
        return np.column_stack([poses[:, :3, 3], rotation, self.space.from_open_fraction(grip)])
