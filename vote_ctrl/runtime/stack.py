"""The arm stack, built in one place: EE -> IK at action ticks, Ruckig -> safety filter ->
watchdogs -> driver at servo ticks, and the wind-down to rest (docs/design.md, 'Data flow'
and 'Safety').

:meth:`ArmStack.build` makes it from the configuration, the robot and the driver (MuJoCo or a
CAN arm: the stack does not know which). The runner drives it through a small protocol
(:class:`Stack`): ``warm_up`` before the arm is enabled, ``start`` from the measured joints,
the two stages inside the loop, ``wind_down`` after it. :class:`BareStack` carries bare stages
for timing runs and tests that have no arm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.config import Config
from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.control.arm import ArmActionStage, ArmServoStage, wind_down
from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.control.ik import IKSolver, make_ik
from vote_ctrl.control.joint import JointActionStage
from vote_ctrl.control.loop import ActionStage, ServoStage
from vote_ctrl.control.servo import ServoCounters, ServoPath
from vote_ctrl.control.watchdog import FeedbackWatchdog, TrackingWatchdog
from vote_ctrl.drivers.base import Driver
from vote_ctrl.robot.model import Robot
from vote_ctrl.timing.clock import Clock

# Warm-up target offset: far enough that a solve iterates (first-call costs of the QP and the
# Jacobians), small enough to stay inside any workspace.
_WARM_OFFSET_M = 0.002


class Stack(Protocol):
    """What the runner needs from the stages of one episode (read-only: a stack may hold
    more specific stages)."""

    @property
    def action_stage(self) -> ActionStage: ...

    @property
    def servo_stage(self) -> ServoStage | None: ...

    def warm_up(self, q: np.ndarray) -> None: ...

    def start(self, q: np.ndarray) -> None: ...

    def wind_down(self, clock: Clock) -> bool: ...


@dataclass
class BareStack:
    """Stages without an arm (timing runs, tests): nothing to warm, start or bring to rest."""

    action_stage: ActionStage
    servo_stage: ServoStage | None = None

    def warm_up(self, q: np.ndarray) -> None:
        pass

    def start(self, q: np.ndarray) -> None:
        pass

    def wind_down(self, clock: Clock) -> bool:
        return True


def build_servo_path(config: Config, robot: Robot) -> ServoPath:
    """Ruckig -> safety filter as ``[control]``, ``[smoothing]`` and ``[safety]`` say."""
    return ServoPath.for_robot(
        robot, control=config.control, smoothing=config.smoothing, safety=config.safety
    )


def build_ik(config: Config, robot: Robot) -> IKSolver:
    """The IK of ``[ik]``; one solve moves a joint at most velocity / action_hz."""
    return make_ik(robot, config.ik, tick_s=1.0 / config.control.action_hz)


@dataclass
class ArmStack:
    """The whole arm stack of one episode (see the module docstring)."""

    config: Config
    robot: Robot
    driver: Driver
    servo: ServoPath
    ee: EndEffectorStage
    ik: IKSolver
    action_stage: ArmActionStage | JointActionStage
    servo_stage: ArmServoStage

    @classmethod
    def build(cls, config: Config, robot: Robot, driver: Driver, *, max_steps: int) -> ArmStack:
        """The stack for an episode of at most ``max_steps`` action steps (its records are
        sized for that, so they never grow inside the loop). The action stage follows
        ``[policy] action_space``: EE -> IK for ``ee_delta`` and ``ee_pose`` (a pose through
        the delta that reaches it), joint targets for the joint spaces."""
        servo = build_servo_path(config, robot)
        ee = EndEffectorStage.from_robot(robot)
        ik = build_ik(config, robot)
        action: ArmActionStage | JointActionStage
        if ActionSpace.from_config(config.policy).joint:
            action = JointActionStage(
                robot,
                servo,
                driver,
                max_step_rad=config.control.max_joint_step_rad,
                capacity=max_steps + 16,
            )
        else:
            preview = (EndEffectorStage.from_robot(robot), build_ik(config, robot))
            action = ArmActionStage(
                robot,
                ee,
                ik,
                servo,
                driver,
                capacity=max_steps + 16,
                preview=preview,
                poses=config.policy.action_space == "ee_pose",
            )
        wd = config.watchdog
        c = config.control
        servo_stage = ArmServoStage(
            robot,
            servo,
            driver,
            feedback=FeedbackWatchdog(wd.feedback_timeout_s),
            tracking=TrackingWatchdog(
                np.full(robot.n_joints, wd.tracking_error_rad), wd.tracking_ticks
            ),
            capacity=int((max_steps / c.action_hz + 4) * c.servo_hz),
        )
        return cls(config, robot, driver, servo, ee, ik, action, servo_stage)

    def warm_up(self, q: np.ndarray) -> None:
        """Pay every first-call cost before the clock starts: Ruckig and the QP filter
        (``ServoPath.warm_up``), one IK solve that iterates, one EE step. Moves nothing."""
        self.servo.warm_up(q)
        pose = self.robot.tcp_pose(q)
        target = pose.copy()
        target[2, 3] += _WARM_OFFSET_M
        self.ik.reset(q)
        self.ik.solve(target)
        self.ee.reset(pose)
        self.ee.apply(np.zeros(ACTION_DIM))
        self.start(q)

    def start(self, q: np.ndarray) -> None:
        """Begin from the measured joints ``q`` (rad): servo path at rest there, EE target =
        the current TCP pose, IK from q."""
        self.servo.reset(q)
        self.action_stage.start(q)

    def wind_down(self, clock: Clock) -> bool:
        """Decelerate to rest on the servo grid; True when at rest (ControlFault on a
        watchdog trip)."""
        return wind_down(clock, self.servo_stage, self.config.control.servo_hz)

    def counters(self) -> ServoCounters:
        return self.servo.counters()
