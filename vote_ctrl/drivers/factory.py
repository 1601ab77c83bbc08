"""The driver of a hardware run: the robot's CAN driver, or its DYNAMIXEL driver when the
robot has a ``[robot.servos]`` table and a port is given (or it has no CAN table at all)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from vote_ctrl.config import Config
from vote_ctrl.drivers.base import HardwareDriver
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.robot.model import Robot
from vote_ctrl.timing.clock import Clock


def uses_dynamixel(robot: Robot, config: Config) -> bool:
    """The run drives ``robot`` over its DYNAMIXEL bus."""
    d = robot.description
    return d.servos is not None and (bool(config.dynamixel.port) or d.motors is None)


def with_bus_rate(robot: Robot, config: Config) -> Config:
    """``config`` with the servo rate of the robot's bus: a DYNAMIXEL run ticks at
    ``dynamixel.servo_hz`` (the simulation's rate is no bus's)."""
    if not uses_dynamixel(robot, config):
        return config
    control = dataclasses.replace(config.control, servo_hz=config.dynamixel.servo_hz)
    return dataclasses.replace(config, control=control)


def make_driver(
    robot: Robot,
    config: Config,
    clock: Clock,
    run_dir: Path | None,
    log: Callable[[str], None] | None = None,
) -> HardwareDriver:
    """The driver of ``robot`` at ``config.control.servo_hz``, recording its bus into
    ``run_dir/bus.log`` when given (and the bus section's ``record`` is on)."""
    if uses_dynamixel(robot, config):
        from vote_ctrl.drivers.dynamixel.driver import DynamixelDriver

        record = run_dir / "bus.log" if run_dir is not None and config.dynamixel.record else None
        return DynamixelDriver(
            robot, config.dynamixel, config.control.servo_hz, clock, record_path=record, log=log
        )
    if robot.description.motors is None:
        raise VoteCtrlError(
            f"robot {robot.name!r} has neither a [robot.motors] (CAN) nor a [robot.servos] "
            "(DYNAMIXEL) table: no hardware to drive"
        )
    from vote_ctrl.drivers.can.factory import make_driver as make_can_driver

    record = run_dir / "bus.log" if run_dir is not None and config.can.record else None
    return make_can_driver(robot, config, clock, record, log=log)
