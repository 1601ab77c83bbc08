"""Arm firmware emulators on a CAN bus, backed by MuJoCo physics of the robot's own MJCF."""
