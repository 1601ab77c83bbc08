"""Joint-space smoothing at servo rate with Ruckig (jerk-limited online trajectory generation).

The smoother turns the joint targets ``q*_k`` that the IK produces at action rate (e.g. 5 Hz)
into a reference ``(q_ref, qd_ref, qdd_ref)`` at servo rate (e.g. 500 Hz, ``dt = 1/servo_hz``)
that respects the per-joint velocity, acceleration and jerk limits of robot.toml.

Position limits: Ruckig silently ignores them, so every target is clamped into the joint limits
minus the margin (``[lower_safe_rad, upper_safe_rad]``) before it reaches Ruckig. The reference
can still overshoot a limit when a target comes while the reference is moving fast toward it;
the safety filter (:mod:`vote_ctrl.control.safety`) is the layer that guarantees the limits.

Passing consecutive targets through (``pass_through=True``, the default)
-------------------------------------------------------------------------
A target of step k is the pose the arm should reach at the END of step k (Bridge convention:
the action of step k is executed during step k). So at action tick ``t_k`` the smoother asks
Ruckig for the state ``(q*_k, v*_k)`` reached no earlier than one action period later
(``minimum_duration = 1/action_hz``), with the target velocity estimated from consecutive
targets by a backward difference::

    v*_k = (q*_k - q*_{k-1}) * action_hz

Along a path the reference therefore arrives at each target with the path's velocity instead of
stopping there: on a constant-velocity path it moves at exactly that constant velocity, and on
a smooth path it follows the piecewise-cubic-like interpolant through the targets with one
action period of delay (the delay a target "for the end of step k" implies anyway). Ruckig
still bounds velocity, acceleration and jerk, stretching a segment beyond one period when the
limits demand it. ``v*_k`` is made safe before it reaches Ruckig:

- clipped to the velocity limits (Ruckig rejects a target velocity above them);
- zero for a joint whose target was clamped to a limit, for the first target after
  :meth:`~JointSmoother.reset`, :meth:`~JointSmoother.hold` or a brake (no previous target);
- reduced so that the jerk-limited stopping distance from ``q*_k`` at ``v*_k`` fits before the
  limit it heads to: ``d_stop(v) <= v^2/(2 a) + v a/(2 j)`` (an upper bound for a stop from
  zero acceleration, tight for ``v >= a^2/j``; AM-GM shows it also bounds ``v*sqrt(v/j)`` below
  that), solved for ``v``: ``v_max(d) = -a^2/(2 j) + sqrt(a^4/(4 j^2) + 2 a d)``. A reference
  that finished a segment and stops (no next target) thus stops inside the limits.

When a segment finishes with a nonzero target velocity and no next target has come (a late or
missing action tick), Ruckig would extrapolate at that velocity: the smoother instead starts a
jerk-limited stop (Ruckig velocity control to zero; counted as ``coast_stops``) and then holds.
``pass_through=False`` is the stop-at-every-target baseline: target velocity zero and no
minimum duration, i.e. a time-optimal rest-to-rest move to each target.

Faults: a non-finite target is rejected (counted) and starts a controlled brake. A RuckigError
(or a result other than Working/Finished; the Python binding raises ValueError for results it
cannot name, e.g. -101 for a too long trajectory from a corrupt position) starts a controlled
brake from the last valid state with its velocity and acceleration clipped into the limits:
Ruckig velocity control to zero (jerk-limited). If Ruckig fails even there, an
acceleration-limited fallback decelerates to rest. After a brake the smoother holds the
position where it came to rest until the next target.

Real-time use: one :meth:`~JointSmoother.update` per servo tick. Input/output objects and the
result arrays are allocated once; ``update`` returns views of the smoother's own arrays, valid
until the next call (the Python binding hands out three 6-float lists per tick; nothing larger
is allocated). Warm up (:meth:`~JointSmoother.warm_up`) before the loop starts: the first
Ruckig calculation of a process costs many times a later one. Cost: measured by ``vote-ctrl
bench pipeline`` (stage ``ruckig``); a tick that recalculates the trajectory costs several
times one that follows it.

Units: rad, rad/s, rad/s^2, rad/s^3; joint vectors in robot.toml order.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
import numpy.typing as npt
import ruckig

from vote_ctrl.control.settings import SmoothingConfig
from vote_ctrl.control.vectors import BrakingBound, joint_vector
from vote_ctrl.robot.model import Robot

FloatArray = npt.NDArray[np.float64]
Mode = Literal["tracking", "stopping", "holding", "braking", "fallback"]

_RUCKIG_FAILURES = (ruckig.RuckigError, ValueError, RuntimeError)
_OK_RESULTS = (ruckig.Result.Working, ruckig.Result.Finished)


@dataclass(slots=True)
class SmootherCounters:
    """Event counters since construction or the last :meth:`JointSmoother.clear_counters`.

    Attributes:
        updates: servo ticks (``update`` calls).
        targets: targets accepted by ``set_target``.
        clamped_targets: accepted targets with a joint moved into the limits minus the margin.
        invalid_targets: non-finite targets rejected (each starts a brake).
        ruckig_errors: RuckigError or a failed result (each starts a brake).
        brakes: controlled brakes started (invalid target or Ruckig error).
        fallback_ticks: ticks on the acceleration-limited fallback (Ruckig failed even in
            velocity control).
        coast_stops: pass-through segments that finished with no next target, then stopped.
        holds: ``hold`` calls that started a stop.
        recalculations: Ruckig trajectory calculations.
    """

    updates: int = 0
    targets: int = 0
    clamped_targets: int = 0
    invalid_targets: int = 0
    ruckig_errors: int = 0
    brakes: int = 0
    fallback_ticks: int = 0
    coast_stops: int = 0
    holds: int = 0
    recalculations: int = 0

    def clear(self) -> None:
        for f in fields(self):
            setattr(self, f.name, 0)


class JointSmoother:
    """Ruckig at servo rate between action-rate joint targets (see the module docstring).

    Typical use::

        smoother = JointSmoother(robot, SmoothingConfig(), servo_hz=500, action_hz=5)
        smoother.warm_up(q_measured)          # also resets to q_measured
        ...
        smoother.set_target(q_star)           # at each action tick
        q_ref, qd_ref, qdd_ref = smoother.update()   # at each servo tick

    Args:
        robot: joint limits (velocity, acceleration, jerk; positions minus the margin).
        config: the pass-through scheme (``[smoothing]``).
        servo_hz: servo rate (Hz); Ruckig's cycle time is ``1/servo_hz``.
        action_hz: rate of the targets (Hz, at most ``servo_hz``); one segment lasts at least
            ``1/action_hz``.
    """

    def __init__(
        self, robot: Robot, config: SmoothingConfig, *, servo_hz: float, action_hz: float
    ) -> None:
        for name, hz in (("servo_hz", servo_hz), ("action_hz", action_hz)):
            if not (math.isfinite(hz) and hz > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {hz}")
        if action_hz > servo_hz:
            raise ValueError(f"action_hz ({action_hz}) must not exceed servo_hz ({servo_hz})")
        self.config = config
        self.servo_hz = float(servo_hz)
        self.action_hz = float(action_hz)
        self.n = robot.n_joints
        self.dt_s = 1.0 / self.servo_hz
        self.period_s = 1.0 / self.action_hz
        n = self.n
        self.lower_safe_rad = np.array(robot.lower_safe_rad, dtype=np.float64)
        self.upper_safe_rad = np.array(robot.upper_safe_rad, dtype=np.float64)
        self.velocity_rad_s = np.array(robot.velocity_rad_s, dtype=np.float64)
        self.acceleration_rad_s2 = np.array(robot.acceleration_rad_s2, dtype=np.float64)
        self.jerk_rad_s3 = np.array(robot.jerk_rad_s3, dtype=np.float64)
        a, j = self.acceleration_rad_s2, self.jerk_rad_s3
        # v_max(d) = -c + sqrt(c^2 + 2 a d), c = a^2 / (2 j): jerk-limited stopping bound (the
        # safety filter's barrier is the same bound with c = A dt / 2, see BrakingBound).
        self._stop = BrakingBound(a, a * a / (2.0 * j))

        self._otg = ruckig.Ruckig(n, self.dt_s)
        self._inp = ruckig.InputParameter(n)
        self._out = ruckig.OutputParameter(n)
        inp = self._inp
        inp.max_velocity = self.velocity_rad_s
        inp.max_acceleration = self.acceleration_rad_s2
        inp.max_jerk = self.jerk_rad_s3
        inp.synchronization = ruckig.Synchronization.Time
        self._zeros = [0.0] * n

        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._qdd = np.zeros(n)
        self._target = np.zeros(n)
        self._prev_target = np.zeros(n)
        self._target_v = np.zeros(n)
        self._scratch = np.zeros(n)
        self._clamped = np.zeros(n, dtype=bool)
        self._has_prev = False
        self._target_moving = False
        self._segment_done = False
        self._mode: Mode = "holding"
        self.counters = SmootherCounters()
        self._initialized = False

    # State -------------------------------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        """tracking (toward a target), stopping (hold requested or coast stop), holding (at
        rest), braking (after a fault), fallback (Ruckig failed while braking)."""
        return self._mode

    @property
    def q_ref(self) -> FloatArray:
        """The last reference position (rad); the smoother's own array."""
        return self._q

    @property
    def qd_ref(self) -> FloatArray:
        """The last reference velocity (rad/s); the smoother's own array."""
        return self._qd

    @property
    def qdd_ref(self) -> FloatArray:
        """The last reference acceleration (rad/s^2); the smoother's own array."""
        return self._qdd

    @property
    def target(self) -> FloatArray:
        """Copy of the current (clamped) target position (rad)."""
        return self._target.copy()

    @property
    def target_velocity(self) -> FloatArray:
        """Copy of the current target velocity (rad/s)."""
        return self._target_v.copy()

    def clear_counters(self) -> None:
        self.counters.clear()

    # Set-up ------------------------------------------------------------------------------------

    def reset(
        self,
        q: npt.ArrayLike,
        qd: npt.ArrayLike | None = None,
        qdd: npt.ArrayLike | None = None,
    ) -> None:
        """Start from the measured state: position ``q`` (rad), velocity ``qd`` (rad/s) and
        acceleration ``qdd`` (rad/s^2), both zero by default.

        At rest the smoother then holds ``q``; a moving state first stops (jerk-limited). The
        state is taken as measured (not clamped): a state Ruckig cannot handle (e.g. a corrupt
        position of 1e5 rad) makes the next update brake. Forgets the previous target, so the
        next target gets zero target velocity.

        Raises:
            ValueError: wrong shape or NaN/inf, naming the argument.
        """
        n = self.n
        q_arr = joint_vector("q", q, n)
        qd_arr = np.zeros(n) if qd is None else joint_vector("qd", qd, n)
        qdd_arr = np.zeros(n) if qdd is None else joint_vector("qdd", qdd, n)
        self._q[:] = q_arr
        self._qd[:] = qd_arr
        self._qdd[:] = qdd_arr
        self._write_state()
        self._has_prev = False
        if np.any(qd_arr != 0.0) or np.any(qdd_arr != 0.0):
            self._start_velocity_stop("stopping")
        else:
            self._start_hold()
        self._initialized = True

    def resync(self, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> None:
        """Move the current state to ``(q, qd, qdd)`` keeping the mode and the target (the
        servo path uses it when the safety filter held the arm back; anti wind-up). ``qd`` and
        ``qdd`` are clipped into the limits; the caller guarantees finite values."""
        self._q[:] = q
        np.clip(qd, -self.velocity_rad_s, self.velocity_rad_s, out=self._qd)
        np.clip(qdd, -self.acceleration_rad_s2, self.acceleration_rad_s2, out=self._qdd)
        self._write_state()
        if self._mode == "holding":
            # Holding means coming to rest from the state now, then staying there.
            if np.any(self._qd != 0.0) or np.any(self._qdd != 0.0):
                self._start_velocity_stop("stopping")
            else:
                self._start_hold()

    def warm_up(self, q: npt.ArrayLike, moves: int = 8) -> float:
        """Run a few trajectory calculations (position and velocity control) so the first real
        one does not pay the first-call cost, then :meth:`reset` to ``q`` at rest and clear
        the counters. Returns the seconds spent."""
        t0 = time.perf_counter()
        q_arr = joint_vector("q", q, self.n)
        mid = 0.5 * (self.lower_safe_rad + self.upper_safe_rad)
        span = 0.5 * (self.upper_safe_rad - self.lower_safe_rad)
        self.reset(q_arr)
        for i in range(moves):
            frac = 0.1 * ((i % 3) - 1)
            self.set_target(mid + frac * span)
            for _ in range(3):
                self.update()
        self.hold()
        for _ in range(3):
            self.update()
        self.reset(q_arr)
        self.clear_counters()
        return time.perf_counter() - t0

    # Commands ----------------------------------------------------------------------------------

    def set_target(self, q_target: npt.ArrayLike) -> bool:
        """Set the joint target of this action tick (rad), clamped into the joint limits minus
        the margin; True when accepted.

        A target with NaN/inf is rejected: it is counted, starts a controlled brake and the
        call returns False (the stream of targets resumes with the next valid one).

        Raises:
            ValueError: wrong shape, or :meth:`reset` was never called.
        """
        raw = joint_vector("q_target", q_target, self.n, finite=False)  # NaN/inf: a brake
        if not self._initialized:
            raise ValueError("set_target before reset: call reset(q_measured) first")
        c = self.counters
        if not np.isfinite(raw).all():
            c.invalid_targets += 1
            self._brake()
            return False
        if self._mode == "fallback":
            self._write_state()  # the fallback moved the state without Ruckig
        tgt = self._target
        np.clip(raw, self.lower_safe_rad, self.upper_safe_rad, out=tgt)
        clamped = self._clamped
        np.not_equal(tgt, raw, out=clamped)
        any_clamped = bool(clamped.any())
        if any_clamped:
            c.clamped_targets += 1
        c.targets += 1

        v = self._target_v
        if self.config.pass_through and self._has_prev:
            np.subtract(tgt, self._prev_target, out=v)
            v *= self.action_hz
            np.clip(v, -self.velocity_rad_s, self.velocity_rad_s, out=v)
            if any_clamped:
                v[clamped] = 0.0
            # Stopping distance from the target must fit before the limit v heads to.
            d = self._scratch
            np.subtract(self.upper_safe_rad, tgt, out=d)
            np.copyto(d, tgt - self.lower_safe_rad, where=v < 0.0)
            np.maximum(d, 0.0, out=d)
            self._stop.speed(d, out=d)
            np.clip(v, -d, d, out=v)
        else:
            v[:] = 0.0
        self._prev_target[:] = tgt
        self._has_prev = True
        self._target_moving = bool(np.any(v != 0.0))
        self._segment_done = False

        inp = self._inp
        inp.control_interface = ruckig.ControlInterface.Position
        inp.target_position = tgt
        inp.target_velocity = v
        inp.target_acceleration = self._zeros
        inp.minimum_duration = self.period_s if self.config.pass_through else None
        self._mode = "tracking"
        return True

    def hold(self) -> None:
        """Decelerate to rest (jerk-limited) and stay there; forgets the previous target."""
        self._has_prev = False
        if self._mode in ("holding", "stopping", "braking", "fallback"):
            return
        self.counters.holds += 1
        self._start_velocity_stop("stopping")

    # The servo tick ----------------------------------------------------------------------------

    def update(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Advance one servo tick; returns ``(q_ref, qd_ref, qdd_ref)`` for the END of this
        tick (Ruckig's next state), as views of the smoother's own arrays.

        Raises:
            ValueError: :meth:`reset` was never called.
        """
        if not self._initialized:
            raise ValueError("update before reset: call reset(q_measured) first")
        c = self.counters
        c.updates += 1
        if self._segment_done:
            self._segment_done = False
            if self._mode == "tracking":
                c.coast_stops += 1
                self._start_velocity_stop("stopping")
        if self._mode != "fallback" and not self._ruckig_step():
            c.ruckig_errors += 1
            if self._mode == "braking":
                self._mode = "fallback"  # Ruckig failed while braking: decelerate without it
            else:
                self._brake()
                if not self._ruckig_step():
                    c.ruckig_errors += 1
                    self._mode = "fallback"
        if self._mode == "fallback":
            self._fallback_step()
        return self._q, self._qd, self._qdd

    def _ruckig_step(self) -> bool:
        """One Ruckig cycle into the result arrays; False (state untouched) on failure."""
        out = self._out
        try:
            result = self._otg.update(self._inp, out)
        except _RUCKIG_FAILURES:
            return False
        if result not in _OK_RESULTS:
            return False
        if out.new_calculation:
            self.counters.recalculations += 1
        out.pass_to_input(self._inp)
        self._q[:] = out.new_position
        self._qd[:] = out.new_velocity
        self._qdd[:] = out.new_acceleration
        if result == ruckig.Result.Finished:
            mode = self._mode
            if mode == "tracking":
                # Segment done. The next target normally comes before the next update; if it
                # does not, update() stops instead of letting Ruckig extrapolate.
                self._segment_done = self._target_moving
            elif mode in ("stopping", "braking"):
                self._start_hold()
        return True

    # Internals ---------------------------------------------------------------------------------

    def _write_state(self) -> None:
        inp = self._inp
        inp.current_position = self._q
        inp.current_velocity = self._qd
        inp.current_acceleration = self._qdd

    def _start_hold(self) -> None:
        """Position control at rest on the current position."""
        inp = self._inp
        self._qd[:] = 0.0
        self._qdd[:] = 0.0
        self._write_state()
        inp.control_interface = ruckig.ControlInterface.Position
        inp.target_position = self._q
        inp.target_velocity = self._zeros
        inp.target_acceleration = self._zeros
        inp.minimum_duration = None
        self._target[:] = self._q
        self._target_v[:] = 0.0
        self._target_moving = False
        self._segment_done = False
        self._mode = "holding"

    def _start_velocity_stop(self, mode: Mode) -> None:
        """Velocity control to zero velocity and acceleration (a jerk-limited stop)."""
        self._segment_done = False
        inp = self._inp
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.target_velocity = self._zeros
        inp.target_acceleration = self._zeros
        inp.minimum_duration = None
        self._target_v[:] = 0.0
        self._target_moving = False
        self._mode = mode

    def _brake(self) -> None:
        """Controlled brake from the last valid state, clipped into the limits."""
        self.counters.brakes += 1
        self._has_prev = False
        np.clip(self._qd, -self.velocity_rad_s, self.velocity_rad_s, out=self._qd)
        np.clip(self._qdd, -self.acceleration_rad_s2, self.acceleration_rad_s2, out=self._qdd)
        self._write_state()
        self._start_velocity_stop("braking")

    def _fallback_step(self) -> None:
        """Acceleration-limited stop without Ruckig: |qdd| <= the acceleration limit."""
        self.counters.fallback_ticks += 1
        dt = self.dt_s
        v = self._qd
        a = self._qdd
        amax_dt = self.acceleration_rad_s2 * dt
        dv = np.clip(-v, -amax_dt, amax_dt)
        np.divide(dv, dt, out=a)
        self._q += (v + 0.5 * dv) * dt
        v += dv
        v[np.abs(v) < 1e-12] = 0.0
        if not np.any(v != 0.0):
            # At rest: hand back to Ruckig, holding here (a failure there falls back again).
            self._start_hold()
