"""The scripted expert in a joint action space: a joint-space policy with a known answer.

The expert plans end-effector deltas; this wrapper turns each chunk into what a joint-space
policy would send: the deltas through an EE stage and the IK give joint targets
``q_1 .. q_N`` (rad). They start where the end-effector stack would apply the first delta, the
target the wrapper planned for the step before the observation (the commanded target, which
leads the measured joints), or from the observed joints ``q_obs`` when it planned none for
that step (the first chunk, after a gap). Sent as ``joint_position`` (the targets),
``joint_relative`` (``q_i - q_obs``) or ``joint_velocity`` (``(q_i - q_{i-1}) * action_hz``,
``q_0 = q_obs``, rad/s), with the gripper in the space's convention. It lets every joint space
be checked end to end in simulation, and collects joint-space demonstrations.

With a noisy expert, ``clean`` is its noise-free twin (same seed): the targets it plans carry
the start of the next chunk, so each chunk's noise stays in that chunk, as a learned policy's
errors do, instead of adding up along the chain of starts.
"""

from __future__ import annotations

import numpy as np

from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.control.ik import make_ik
from vote_ctrl.control.settings import IKConfig
from vote_ctrl.policy.base import Observation, Policy
from vote_ctrl.robot.model import Robot


class JointSpaceExpert:
    """``expert`` (a Bridge-delta policy) answering in ``space`` (a joint space)."""

    def __init__(
        self,
        expert: Policy,
        robot: Robot,
        space: ActionSpace,
        action_hz: float,
        clean: Policy | None = None,
    ):
        if not space.joint:
            raise ValueError(f"JointSpaceExpert needs a joint space, got {space.kind!r}")
        self.expert = expert
        self.clean = clean
        self.robot = robot
        self.space = space
        self.action_hz = float(action_hz)
        self.chunk_size = expert.chunk_size
        self._ee = EndEffectorStage.from_robot(robot)
        self._ik = make_ik(robot, IKConfig(), tick_s=1.0 / self.action_hz)
        self._planned: tuple[int, np.ndarray] | None = None  # (first step, targets [N, n])

    def reset(self, seed: int = 0) -> None:
        self.expert.reset(seed)
        if self.clean is not None:
            self.clean.reset(seed)
        self._planned = None

    def _start(self, step: int, q_obs: np.ndarray) -> np.ndarray:
        """Where the first delta applies: the target planned for ``step - 1``, else q_obs."""
        if self._planned is not None:
            first, q = self._planned
            i = step - 1 - first
            if 0 <= i < q.shape[0]:
                return np.array(q[i])
        return q_obs

    def targets(self, deltas: np.ndarray, q_from: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint targets ``[N, n]`` (rad) the deltas ``[N, 7]`` lead to from ``q_from``, and
        the gripper open fractions ``[N]`` the EE stage makes of them."""
        self._ee.reset(self.robot.tcp_pose(q_from))
        self._ik.reset(q_from)
        out = np.zeros((deltas.shape[0], self.robot.n_joints))
        grip = np.zeros(deltas.shape[0])
        for i, a in enumerate(deltas):
            target = self._ee.apply(a)
            out[i] = self._ik.solve(target.pose).q
            grip[i] = target.open_fraction
        return out, grip

    def predict(self, obs: Observation) -> np.ndarray:
        deltas = np.asarray(self.expert.predict(obs), dtype=np.float64)
        n = self.robot.n_joints
        q_obs = np.asarray(obs.proprio[:n], dtype=np.float64)
        start = self._start(obs.step, q_obs)
        q, grip = self.targets(deltas, start)
        if self.clean is not None:  # the chain of starts follows the noise-free plan
            plan, _ = self.targets(np.asarray(self.clean.predict(obs), dtype=np.float64), start)
            self._planned = (obs.step, plan)
        else:
            self._planned = (obs.step, q)
        if self.space.kind == "joint_relative":
            joints = q - q_obs
        elif self.space.kind == "joint_velocity":
            joints = np.diff(np.vstack([q_obs, q]), axis=0) * self.action_hz
        else:
            joints = q
        return np.column_stack([joints, self.space.from_open_fraction(grip)])
