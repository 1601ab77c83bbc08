"""The arm's stages for the control loop: EE -> IK at action ticks, servo path -> driver at servo
ticks (docs/design.md, 'Data flow').

- :class:`ArmActionStage` (an ``ActionStage``): the ensemble's action moves the commanded TCP
  target (Bridge convention, clipped, workspace box), the IK turns it into joint targets
  ``q*_k`` and the gripper command goes to the driver. On a hold (no prediction covers the
  step) the servo path decelerates to rest; the next action re-syncs the EE target and the IK
  to where the arm came to rest, so resuming never jumps toward a stale target.
- :class:`ArmServoStage` (a ``ServoStage``): read the driver, check the watchdogs (stale
  feedback, motor fault, tracking error), run the servo path (Ruckig -> safety filter), check
  the command against the hard limits once more, command the driver. Any fault raises
  :class:`~vote_ctrl.control.loop.ControlFault` and the runner e-stops.

Both stages record one row per tick in preallocated column arrays (see ``record``).
Units: rad, rad/s, m; frame: the robot base frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.control.faults import ControlFault
from vote_ctrl.control.ik import IKSolver
from vote_ctrl.control.record import TickRecord
from vote_ctrl.control.servo import ServoPath
from vote_ctrl.control.watchdog import (
    FeedbackWatchdog,
    LimitWatchdog,
    TrackingWatchdog,
    motor_fault_message,
)
from vote_ctrl.drivers.base import Driver
from vote_ctrl.robot.model import Robot
from vote_ctrl.timing.clock import Clock


def action_stage_columns(n: int) -> dict[str, tuple[type, tuple[int, ...]]]:
    """Per-action-tick record of :class:`ArmActionStage` for an arm of ``n`` joints."""
    return {
        "step": (np.int64, ()),
        "held": (np.bool_, ()),
        "target_xyz_m": (np.float64, (3,)),
        "q_target_rad": (np.float64, (n,)),
        "gripper_open": (np.float64, ()),
        "clipped": (np.bool_, ()),
        "workspace_clamped": (np.bool_, ()),
        "ik_position_error_m": (np.float64, ()),
        "ik_rotation_error_rad": (np.float64, ()),
        "ik_reachable": (np.bool_, ()),
        "ee_s": (np.float64, ()),
        "ik_s": (np.float64, ()),
    }


def servo_stage_columns(n: int) -> dict[str, tuple[type, tuple[int, ...]]]:
    """Per-servo-tick record of :class:`ArmServoStage` for an arm of ``n`` joints."""
    return {
        "tick": (np.int64, ()),  # negative: wind-down ticks after the loop ended
        "t_s": (np.float64, ()),
        "q_measured_rad": (np.float64, (n,)),
        "q_cmd_rad": (np.float64, (n,)),
        "qd_cmd_rad_s": (np.float64, (n,)),
        "filter_delta_rad_s": (np.float64, ()),  # |v - v_ref|: how much the filter changed it
        "filter_intervened": (np.bool_, ()),
        "filter_slack_m_s": (np.float64, ()),
        "filter_brake": (np.bool_, ()),
        "read_s": (np.float64, ()),
        "servo_path_s": (np.float64, ()),
        "command_s": (np.float64, ()),
    }


def record_hold(record: TickRecord, k: int, gripper: float) -> None:
    """One action-stage row for a held step ``k`` (the gripper command kept)."""
    i = record.next_row()
    record.col("step")[i] = k
    record.col("held")[i] = True
    record.col("gripper_open")[i] = gripper


class ArmActionStage:
    """Ensemble action -> EE target -> IK joint target (one per action tick)."""

    def __init__(
        self,
        robot: Robot,
        ee: EndEffectorStage,
        ik: IKSolver,
        servo: ServoPath,
        driver: Driver,
        *,
        capacity: int = 4096,
        preview: tuple[EndEffectorStage, IKSolver] | None = None,
        poses: bool = False,
    ) -> None:
        """``preview``: a second EE stage and IK (never the loop's) for :meth:`roll_forward`;
        ``poses``: actions are absolute poses ``[x, y, z, r6 (6), g]`` (``ee_pose``), turned
        into the delta that reaches them (:meth:`EndEffectorStage.delta_to`), so they meet the
        same per-step limits."""
        self.poses = poses
        self.robot = robot
        self.ee = ee
        self.ik = ik
        self.path = servo
        self.driver = driver
        self.preview = preview
        self.record = TickRecord(action_stage_columns(robot.n_joints), capacity)
        self.unreachable = 0
        self.clipped = 0
        self.resyncs = 0
        self._resync = False
        self._gripper = float("nan")

    def start(self, q0: np.ndarray) -> None:
        """Begin from the measured joints ``q0`` (rad): target = the current TCP pose."""
        self.ee.reset(self.robot.tcp_pose(q0))
        self.ik.reset(q0)
        self._resync = False

    def apply(self, k: int, action: np.ndarray, now_s: float) -> None:
        perf = time.perf_counter
        if self._resync:
            q_now = self.path.q_cmd
            self.ee.reset(self.robot.tcp_pose(q_now))
            self.ik.reset(q_now)
            self._resync = False
            self.resyncs += 1
        t0 = perf()
        try:
            target = self.ee.apply(self.ee.delta_to(action) if self.poses else action)
        except ValueError as exc:  # non-finite or malformed: never a move
            raise ControlFault("invalid_action", f"step {k}: {exc}", estop=False) from None
        t1 = perf()
        res = self.ik.solve(target.pose)
        t2 = perf()
        self.path.set_target(res.q)
        if target.open_fraction != self._gripper:
            self.driver.set_gripper(target.open_fraction)
            self._gripper = target.open_fraction
        self.unreachable += not res.reachable
        self.clipped += target.clipped
        rec = self.record
        i = rec.next_row()
        rec.col("step")[i] = k
        rec.col("target_xyz_m")[i] = target.position_m
        rec.col("q_target_rad")[i] = res.q
        rec.col("gripper_open")[i] = target.open_fraction
        rec.col("clipped")[i] = target.clipped
        rec.col("workspace_clamped")[i] = target.workspace_clamped
        rec.col("ik_position_error_m")[i] = res.position_error_m
        rec.col("ik_rotation_error_rad")[i] = res.rotation_error_rad
        rec.col("ik_reachable")[i] = res.reachable
        rec.col("ee_s")[i] = t1 - t0
        rec.col("ik_s")[i] = t2 - t1

    def roll_forward(self, actions: np.ndarray) -> np.ndarray:
        """Joint targets (rad) the stage would plan after ``actions [d, 7]``, from the current
        commanded target (where the arm comes to rest after a hold); the current joint target
        for ``d = 0``. Uses the preview stages: the loop's EE target and IK are untouched."""
        if self.preview is None:
            raise RuntimeError("roll_forward needs the preview EE stage and IK")
        ee, ik = self.preview
        if self._resync:
            q = self.path.q_cmd
            ee.reset(self.robot.tcp_pose(q))
        else:
            q = self.ik.q
            ee.reset(self.ee.target)
        ik.reset(q)
        for a in np.asarray(actions, dtype=np.float64):
            ik.solve(ee.apply(ee.delta_to(a) if self.poses else a).pose)
        return ik.q

    def origin(self) -> np.ndarray:
        """The commanded target as a pose action ``[x, y, z, r6 (6), g]`` (where the arm came
        to rest after a hold): what an ensemble over absolute poses measures displacements
        from."""
        pose = self.robot.tcp_pose(self.path.q_cmd) if self._resync else self.ee.target
        g = self._gripper if self._gripper == self._gripper else 1.0
        return np.concatenate([pose[:3, 3], pose[:3, 0], pose[:3, 1], [g]])

    def hold(self, k: int, now_s: float) -> None:
        self.path.hold()
        self._resync = True
        record_hold(self.record, k, self._gripper)


class ArmServoStage:
    """Driver read -> watchdogs -> servo path -> limit check -> driver command."""

    def __init__(
        self,
        robot: Robot,
        servo: ServoPath,
        driver: Driver,
        *,
        feedback: FeedbackWatchdog,
        tracking: TrackingWatchdog | None,
        capacity: int = 65536,
    ) -> None:
        self.robot = robot
        self.path = servo
        self.driver = driver
        self.feedback = feedback
        self.tracking = tracking
        self.limits = LimitWatchdog(
            np.asarray(robot.lower_rad),
            np.asarray(robot.upper_rad),
            np.asarray(robot.velocity_rad_s),
        )
        self.record = TickRecord(servo_stage_columns(robot.n_joints), capacity)
        self.tap: Callable[[float], None] | None = None
        """Called with the clock time after each command (e.g. video snapshots); keep cheap."""

    def servo(self, j: int, now_s: float) -> None:
        perf = time.perf_counter
        t0 = perf()
        state = self.driver.read()
        msg = self.feedback.check(state.t_s, now_s)
        if msg is not None:
            raise ControlFault("stale_feedback", msg)
        msg = motor_fault_message(state.faults)
        if msg is not None:
            raise ControlFault("motor_fault", msg)
        if self.tracking is not None:
            msg = self.tracking.check(state.q, self.path.q_cmd)
            if msg is not None:
                raise ControlFault("tracking_error", msg)
        t1 = perf()
        q_cmd, qd_cmd = self.path.tick(state.q)
        t2 = perf()
        msg = self.limits.check(q_cmd, qd_cmd)
        if msg is not None:  # a safety layer failed: never send it
            raise ControlFault("limit_breach", msg)
        self.driver.command(q_cmd, qd_cmd)
        t3 = perf()
        stats = self.path.safety.stats
        rec = self.record
        i = rec.next_row()
        rec.col("tick")[i] = j
        rec.col("t_s")[i] = now_s
        rec.col("q_measured_rad")[i] = state.q
        rec.col("q_cmd_rad")[i] = q_cmd
        rec.col("qd_cmd_rad_s")[i] = qd_cmd
        rec.col("filter_delta_rad_s")[i] = stats.delta_norm_rad_s
        rec.col("filter_intervened")[i] = stats.intervened
        rec.col("filter_slack_m_s")[i] = stats.workspace_slack_m_s
        rec.col("filter_brake")[i] = stats.status.startswith("brake")
        rec.col("read_s")[i] = t1 - t0
        rec.col("servo_path_s")[i] = t2 - t1
        rec.col("command_s")[i] = t3 - t2
        if self.tap is not None:
            self.tap(now_s)


def wind_down(
    clock: Clock,
    stage: ArmServoStage,
    servo_hz: float,
    *,
    timeout_s: float = 3.0,
    rest_rad_s: float = 1e-3,
) -> bool:
    """Bring the arm to rest through the servo path (jerk-limited hold), on the servo grid.

    Used after the loop ends (Ctrl-C, stale policy, end of an episode) before the driver
    holds. Returns True when every joint command is below ``rest_rad_s`` (rad/s) within
    ``timeout_s``. Raises ControlFault if a watchdog trips on the way.
    """
    stage.path.hold()
    t0 = clock.now()
    j = 0
    while True:
        j += 1
        t = t0 + j / servo_hz
        clock.sleep_until(t)
        stage.servo(-j, clock.now())
        if float(np.abs(stage.path.qd_cmd).max()) < rest_rad_s and stage.path.smoother.mode in (
            "holding",
        ):
            return True
        if clock.now() - t0 > timeout_s:
            return False
