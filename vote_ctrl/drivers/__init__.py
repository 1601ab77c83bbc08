"""Drivers: the Driver protocol; MuJoCo; CAN (protocols, bus, emulator)."""

from vote_ctrl.drivers.base import Driver, JointState

__all__ = ["Driver", "JointState"]
