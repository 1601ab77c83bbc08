"""The servo's motion profile: the trajectory from where it is to a new Goal Position.

A trapezoidal velocity profile (triangular when the move is too short to reach the peak),
set either by velocity (Profile Velocity in 0.229 rev/min, Profile Acceleration in
214.577 rev/min^2; acceleration 0 = a velocity step) or, with the Drive Mode time-profile
bit, by time (Profile Velocity = the whole move's ms, Profile Acceleration = each ramp's ms,
at most half of it). Profile Velocity 0 means no profile: the goal at once. Positions in rad
(any frame the caller keeps), times in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vote_ctrl.drivers.dynamixel.table import VELOCITY_UNIT_RAD_S

ACCELERATION_UNIT_RAD_S2 = 214.577 * 2.0 * math.pi / 3600.0
"""One Profile Acceleration unit (214.577 rev/min^2) in rad/s^2."""


@dataclass(frozen=True)
class Profile:
    """One move from ``p0`` to ``p1`` starting at ``t0``: ramps of ``t_ramp`` s at the
    ends, ``t_total`` s in all, peak velocity ``v_peak`` (rad/s, >= 0)."""

    p0: float
    p1: float
    t0: float
    t_total: float
    t_ramp: float
    v_peak: float

    @staticmethod
    def hold(p: float, t0: float) -> Profile:
        """Stay at ``p``."""
        return Profile(p, p, t0, 0.0, 0.0, 0.0)

    @staticmethod
    def by_velocity(p0: float, p1: float, t0: float, v_max: float, a_max: float) -> Profile:
        """A move limited by velocity ``v_max`` (rad/s; <= 0: a step to ``p1``) and
        acceleration ``a_max`` (rad/s^2; <= 0: none)."""
        d = abs(p1 - p0)
        if v_max <= 0.0 or d == 0.0:
            return Profile.hold(p1, t0)
        if a_max <= 0.0:
            return Profile(p0, p1, t0, d / v_max, 0.0, v_max)
        t_ramp = v_max / a_max
        if d < v_max * t_ramp:  # never reaches v_max: triangular
            t_ramp = math.sqrt(d / a_max)
            return Profile(p0, p1, t0, 2.0 * t_ramp, t_ramp, a_max * t_ramp)
        return Profile(p0, p1, t0, d / v_max + t_ramp, t_ramp, v_max)

    @staticmethod
    def by_time(p0: float, p1: float, t0: float, t_total: float, t_ramp: float) -> Profile:
        """A move that takes ``t_total`` s (<= 0: a step) with ramps of ``t_ramp`` s (at
        most half the move)."""
        if t_total <= 0.0 or p0 == p1:
            return Profile.hold(p1, t0)
        t_ramp = min(max(t_ramp, 0.0), 0.5 * t_total)
        v_peak = abs(p1 - p0) / (t_total - t_ramp)
        return Profile(p0, p1, t0, t_total, t_ramp, v_peak)

    @staticmethod
    def from_registers(
        p0: float, p1: float, t0: float, velocity: int, acceleration: int, time_based: bool
    ) -> Profile:
        """The profile the servo's Profile Velocity / Acceleration registers ask for."""
        if time_based:
            return Profile.by_time(p0, p1, t0, velocity * 1e-3, acceleration * 1e-3)
        return Profile.by_velocity(
            p0, p1, t0, velocity * VELOCITY_UNIT_RAD_S, acceleration * ACCELERATION_UNIT_RAD_S2
        )

    def running(self, t: float) -> bool:
        """The move is not over at ``t``."""
        return t < self.t0 + self.t_total

    def at(self, t: float) -> tuple[float, float]:
        """Position (rad) and velocity (rad/s) at time ``t``."""
        s = t - self.t0
        if s >= self.t_total or self.t_total <= 0.0:
            return self.p1, 0.0
        if s <= 0.0:
            return self.p0, 0.0
        sign = 1.0 if self.p1 >= self.p0 else -1.0
        v, tr, tt = self.v_peak, self.t_ramp, self.t_total
        if tr > 0.0 and s < tr:
            dist, vel = 0.5 * v / tr * s * s, v * s / tr
        elif tr > 0.0 and s > tt - tr:
            r = tt - s
            dist, vel = abs(self.p1 - self.p0) - 0.5 * v / tr * r * r, v * r / tr
        else:
            dist, vel = 0.5 * v * tr + v * (s - tr), v
        return self.p0 + sign * dist, sign * vel
