"""Homing, a phase of :class:`~vote_ctrl.runtime.runner.Runner` on hardware: a slow move from
the measured pose to a target pose, before the policy takes over.

Joint-space cosine blend ``q(s) = q0 + (q1 - q0) (1 - cos(pi s)) / 2``, ``s = t / T``: zero
velocity at both ends, peak joint speed ``pi |q1 - q0| / (2 T)``; ``T`` makes the fastest
joint peak at ``speed_rad_s``. Commands go out at the servo rate on the run's clock; the
gripper opens. A stop request (a signal) ends the move where it is, holding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vote_ctrl.drivers.base import Driver
from vote_ctrl.runtime.signals import StopRequest
from vote_ctrl.timing.clock import Clock


@dataclass(frozen=True)
class Homing:
    """Where and how fast the Runner moves the enabled arm before priming the policy."""

    target_q: npt.NDArray[np.float64]
    """Joint targets, rad (the robot's home)."""
    speed_rad_s: float
    """Peak joint speed of the move, rad/s."""
    servo_hz: float
    """Command rate of the move, Hz."""


def move_duration_s(q0: npt.ArrayLike, q1: npt.ArrayLike, speed_rad_s: float) -> float:
    """Seconds the blend takes so that no joint exceeds ``speed_rad_s`` (rad/s)."""
    if not speed_rad_s > 0:
        raise ValueError(f"speed must be > 0 rad/s, got {speed_rad_s}")
    span = float(np.max(np.abs(np.asarray(q1) - np.asarray(q0)), initial=0.0))
    return math.pi * span / (2.0 * speed_rad_s)


def move_to(
    driver: Driver,
    clock: Clock,
    target: npt.ArrayLike,
    servo_hz: float,
    speed_rad_s: float,
    *,
    stop: StopRequest | None = None,
) -> bool:
    """Move the enabled arm from its measured pose to ``target`` (rad); False when a stop
    request ended the move early (the arm is left holding)."""
    q0 = driver.read().q.copy()
    q1 = np.asarray(target, dtype=np.float64)
    duration = move_duration_s(q0, q1, speed_rad_s)
    driver.set_gripper(1.0)
    period = 1.0 / servo_hz
    t0 = clock.now()
    k = 0
    while True:
        if stop is not None and stop.requested:
            driver.hold()
            return False
        t = k * period
        s = 1.0 if duration == 0 else min(1.0, t / duration)
        blend = 0.5 * (1.0 - math.cos(math.pi * s))
        rate = 0.0 if duration == 0 else 0.5 * math.pi * math.sin(math.pi * s) / duration
        driver.command(q0 + (q1 - q0) * blend, (q1 - q0) * rate)
        if s >= 1.0:
            return True
        k += 1
        clock.sleep_until(t0 + k * period)
