"""The action stage of the joint spaces: an absolute joint target per action tick, no IK.

The ensemble's action ``[q_1 .. q_n, g]`` (rad, open fraction: the planner made relative
offsets and velocities absolute) becomes the servo path's target after two limits: a joint
moves at most ``control.max_joint_step_rad`` from the previous target in one step (farther is
clipped toward it, counted), and a target beyond a joint limit is clamped inside it (the
limits less their margin, counted). Ruckig, the QP filter and the watchdogs downstream are
the same as for end-effector actions; the gripper's open fraction is binarized after the
ensemble when the robot says so (``[robot.action] binarize_gripper``), as the EE stage does.
A hold re-syncs the target to where the arm came to
rest, as the end-effector stage does. Units: rad; records as
:func:`~vote_ctrl.control.arm.action_stage_columns` (the TCP column: the target's TCP).
"""

from __future__ import annotations

import time

import numpy as np

from vote_ctrl.control.arm import action_stage_columns, record_hold
from vote_ctrl.control.faults import ControlFault
from vote_ctrl.control.record import TickRecord
from vote_ctrl.control.servo import ServoPath
from vote_ctrl.drivers.base import Driver
from vote_ctrl.robot.model import Robot


class JointActionStage:
    """Ensemble action (absolute joints + gripper) -> servo path target (see the module)."""

    def __init__(
        self,
        robot: Robot,
        servo: ServoPath,
        driver: Driver,
        *,
        max_step_rad: float,
        capacity: int = 4096,
    ) -> None:
        self.robot = robot
        self.path = servo
        self.driver = driver
        self.max_step_rad = float(max_step_rad)
        self.record = TickRecord(action_stage_columns(robot.n_joints), capacity)
        self.lower = robot.joints.lower_safe_rad
        self.upper = robot.joints.upper_safe_rad
        self.clipped = 0
        """Action ticks whose target was farther than one step and was clipped toward it."""
        self.limit_clamped = 0
        """Action ticks whose target lay beyond a joint limit and was clamped inside it."""
        self.unreachable = 0  # no IK: nothing is unreachable (the record's column stays True)
        self.resyncs = 0
        self.q = np.zeros(robot.n_joints)
        self._gripper = float("nan")
        self._resync = False

    def start(self, q0: np.ndarray) -> None:
        """Begin from the measured joints ``q0`` (rad)."""
        self.q = np.array(q0, dtype=np.float64)
        self._resync = False

    def origin(self) -> np.ndarray:
        """The current commanded target ``[q (rad), gripper open fraction]``: what an
        ensemble over absolute targets measures displacements from."""
        q = self.path.q_cmd if self._resync else self.q
        g = self._gripper if self._gripper == self._gripper else 1.0
        return np.append(q, g)

    def _next(self, q_from: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        """The target after ``action`` from ``q_from``: (q, clipped, clamped)."""
        want = action[: self.robot.n_joints]
        step = np.clip(want - q_from, -self.max_step_rad, self.max_step_rad)
        q = q_from + step
        inside = np.clip(q, self.lower, self.upper)
        return inside, bool(np.any(step != want - q_from)), bool(np.any(inside != q))

    def apply(self, k: int, action: np.ndarray, now_s: float) -> None:
        t0 = time.perf_counter()
        a = np.asarray(action, dtype=np.float64)
        n = self.robot.n_joints
        if a.shape != (n + 1,) or not np.isfinite(a).all():
            raise ControlFault(
                "invalid_action",
                f"step {k}: expected {n + 1} finite numbers (joints, gripper), got {a.tolist()}",
                estop=False,
            )
        if self._resync:
            self.q = np.array(self.path.q_cmd, dtype=np.float64)
            self._resync = False
            self.resyncs += 1
        q, clipped, clamped = self._next(self.q, a)
        self.q = q
        self.path.set_target(q)
        g = float(np.clip(a[n], 0.0, 1.0))
        act = self.robot.action
        if act.binarize_gripper:  # as the EE stage does: after the ensemble, open or closed
            g = 1.0 if g >= act.gripper_threshold else 0.0
        if g != self._gripper:
            self.driver.set_gripper(g)
            self._gripper = g
        self.clipped += clipped
        self.limit_clamped += clamped
        rec = self.record
        i = rec.next_row()
        rec.col("step")[i] = k
        rec.col("target_xyz_m")[i] = self.robot.tcp_pose(q)[:3, 3]
        rec.col("q_target_rad")[i] = q
        rec.col("gripper_open")[i] = g
        rec.col("clipped")[i] = clipped
        rec.col("workspace_clamped")[i] = clamped
        rec.col("ik_reachable")[i] = True
        rec.col("ee_s")[i] = time.perf_counter() - t0

    def roll_forward(self, actions: np.ndarray) -> np.ndarray:
        """Joint targets (rad) the stage would plan after ``actions [d, n + 1]`` from the
        current target (the same step and limit clipping); the current target for d = 0."""
        q = self.origin()[: self.robot.n_joints]
        for a in np.asarray(actions, dtype=np.float64):
            q = self._next(q, a)[0]
        return q

    def hold(self, k: int, now_s: float) -> None:
        self.path.hold()
        self._resync = True
        record_hold(self.record, k, self._gripper)
