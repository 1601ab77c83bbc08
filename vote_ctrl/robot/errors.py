"""The error raised for a robot description that cannot be used."""

from __future__ import annotations

from vote_ctrl.errors import FileError


class RobotDescriptionError(FileError):
    """robot.toml or the robot's MJCF is invalid.

    The message names the file, the dotted key (or MJCF element) and the problem, e.g.
    ``robots/widowx/robot.toml: robot.joints.lower_rad: expected 6 numbers, got 5``.
    """
