"""The one factory of CAN arm drivers: the driver of a robot's ``[robot.motors] protocol``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from vote_ctrl.config import Config
from vote_ctrl.drivers.can.base import CanDriver
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.robot.model import Robot
from vote_ctrl.timing.clock import Clock


def make_driver(
    robot: Robot,
    config: Config,
    clock: Clock,
    record_path: Path | None,
    log: Callable[[str], None] | None = None,
) -> CanDriver:
    """The CAN driver of ``robot`` on ``config.can`` at ``config.control.servo_hz`` (Hz),
    recording the bus to ``record_path`` (candump format) when given; ``log`` takes its
    warnings (one line each)."""
    motors = robot.description.motors
    if motors is None:
        raise VoteCtrlError(f"robot {robot.name!r} has no [robot.motors] table: not a CAN arm")
    args = (robot, config.can, config.control.servo_hz, clock)
    if motors.protocol == "damiao_mit":
        from vote_ctrl.drivers.can.damiao_driver import DamiaoDriver

        return DamiaoDriver(*args, record_path=record_path, log=log)
    from vote_ctrl.drivers.can.piper_driver import PiperDriver

    return PiperDriver(*args, record_path=record_path, log=log)
