"""The servo path: smoothing -> safety filter, once per servo tick, before the driver.

:class:`ServoPath` owns a :class:`~vote_ctrl.control.smoothing.JointSmoother` and a
:class:`~vote_ctrl.control.safety.SafetyFilter`. At an action tick the control loop hands it the
IK's joint target (:meth:`ServoPath.set_target`) or asks it to hold; at every servo tick
:meth:`ServoPath.tick` takes the measured joints and returns the command ``(q_cmd, qd_cmd)``
for the driver, and keeps it.

Base of the command: the filter integrates ``q_cmd = q_base + v dt``. ``base="measured"``
(default) uses the measured joints, so every command is within ``v_max dt`` of where the arm
is. ``base="commanded"`` uses the previous command (a rate limiter on the command stream, as
libfranka does), for position-servoed arms whose measured position lags the command: on the
MuJoCo WidowX (position actuators, kp 50 with damping) a command only ``v dt`` ahead of the
measured joints barely moves the arm (a move to bridge_neutral ended 0.74 rad short after 2 s,
gravity fed forward), while ``"commanded"`` reaches it (0.002 rad). The filter's guarantees hold
on ``q_cmd`` either way; with ``"commanded"`` the joint limits hold always, and the tracking
watchdog (:class:`~vote_ctrl.control.watchdog.TrackingWatchdog`, ``[watchdog]
tracking_error_rad``, run by the arm's servo stage before each tick) bounds how far the
measured joints may lag the command.

Anti wind-up: when the filter holds the arm back (a wall, a joint barrier), the smoother's
reference runs ahead. When ``|q_ref - q_cmd|`` exceeds ``resync_error_rad`` on any joint, the
smoother is re-synced to the commanded state, so it re-plans jerk-limited from where the arm
is instead of pulling it through the filter's feedback later (counted).

Faults (:class:`~vote_ctrl.control.loop.ControlFault`, e-stop): measured joints that are not
finite (``invalid_feedback``) or beyond ``[lower, upper]`` by more than
``breach_tolerance_rad`` (``joint_limit_breach``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from vote_ctrl.control.faults import ControlFault
from vote_ctrl.control.safety import SafetyFilter
from vote_ctrl.control.settings import ControlConfig, SafetyConfig, SmoothingConfig
from vote_ctrl.control.smoothing import JointSmoother
from vote_ctrl.control.vectors import joint_vector
from vote_ctrl.robot.model import Robot

FloatArray = npt.NDArray[np.float64]
Base = Literal["measured", "commanded"]


@dataclass(frozen=True)
class ServoCounters:
    """A snapshot of the servo path's counters (see the smoother's and the filter's).

    Attributes:
        ticks: servo ticks.
        resyncs: anti-wind-up re-syncs of the smoother.
        smoother_brakes: controlled brakes of the smoother (invalid target, Ruckig error).
        ruckig_errors: Ruckig failures.
        invalid_targets: rejected non-finite targets.
        filter_brakes: filter brakes (solver failure, invalid reference).
        solver_failures: failed QP runs.
        interventions: ticks where the filter changed the reference velocity.
        accel_overrides: ticks where the acceleration limit was overridden (joint barrier or
            workspace priority).
        workspace_slack_uses: ticks whose workspace slack exceeded the tolerance.
        qp_solves: QP runs.
    """

    ticks: int
    resyncs: int
    smoother_brakes: int
    ruckig_errors: int
    invalid_targets: int
    filter_brakes: int
    solver_failures: int
    interventions: int
    accel_overrides: int
    workspace_slack_uses: int
    qp_solves: int


class ServoPath:
    """Smoother -> safety filter for one servo tick (see the module docstring).

    Args:
        robot: joint limits (breach check) and joint count.
        smoother: the Ruckig stage.
        safety: the QP filter; its ``dt_s`` must equal the smoother's.
        base: what the command is integrated from, "measured" or "commanded"
            (``safety.base``).
        resync_error_rad: anti-wind-up threshold (rad; ``smoothing.resync_error_rad``); None
            disables it.
        breach_tolerance_rad: measured joints beyond the limits by more than this raise a
            ControlFault (rad; ``safety.breach_tolerance_rad``); None disables the check.
        :meth:`for_robot` builds it from the configuration sections.
    """

    def __init__(
        self,
        robot: Robot,
        smoother: JointSmoother,
        safety: SafetyFilter,
        *,
        base: Base,
        resync_error_rad: float | None,
        breach_tolerance_rad: float | None,
    ) -> None:
        if not math.isclose(smoother.dt_s, safety.dt_s, rel_tol=1e-12):
            raise ValueError(
                f"smoother period {smoother.dt_s} s differs from the filter's {safety.dt_s} s"
            )
        if base not in ("measured", "commanded"):
            raise ValueError(f"base must be 'measured' or 'commanded', got {base!r}")
        for name, value in (
            ("resync_error_rad", resync_error_rad),
            ("breach_tolerance_rad", breach_tolerance_rad),
        ):
            if value is not None and not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be None or a finite number > 0, got {value}")
        self.smoother = smoother
        self.safety = safety
        self.base: Base = base
        self.resync_error_rad = resync_error_rad
        self.dt_s = safety.dt_s
        self.joint_names = robot.joint_names
        n = robot.n_joints
        self.n = n
        tol = 0.0 if breach_tolerance_rad is None else breach_tolerance_rad
        self._check_breach = breach_tolerance_rad is not None
        self._breach_lo = np.array(robot.lower_rad, dtype=np.float64) - tol
        self._breach_hi = np.array(robot.upper_rad, dtype=np.float64) + tol
        self._q_cmd = np.zeros(n)
        self._qd_cmd = np.zeros(n)
        self._qdd = np.zeros(n)
        self._err = np.zeros(n)
        self._ticks = 0
        self._resyncs = 0
        self._started = False

    @classmethod
    def for_robot(
        cls,
        robot: Robot,
        *,
        control: ControlConfig | None = None,
        smoothing: SmoothingConfig | None = None,
        safety: SafetyConfig | None = None,
    ) -> ServoPath:
        """The smoother -> filter path for ``robot`` configured by ``[control]`` (rates),
        ``[smoothing]`` (pass-through, anti wind-up) and ``[safety]`` (back end, base, gains,
        breach tolerance); an omitted section takes its defaults."""
        control = control or ControlConfig()
        smoothing = smoothing or SmoothingConfig()
        safety = safety or SafetyConfig()
        smoother = JointSmoother(
            robot, smoothing, servo_hz=control.servo_hz, action_hz=control.action_hz
        )
        return cls(
            robot,
            smoother,
            SafetyFilter(robot, 1.0 / control.servo_hz, safety),
            base=safety.base,
            resync_error_rad=smoothing.resync_error_rad,
            breach_tolerance_rad=safety.breach_tolerance_rad,
        )

    # Commands ----------------------------------------------------------------------------------

    @property
    def q_cmd(self) -> FloatArray:
        """The last commanded positions (rad); the path's own array."""
        return self._q_cmd

    @property
    def qd_cmd(self) -> FloatArray:
        """The last commanded velocities (rad/s); the path's own array."""
        return self._qd_cmd

    def warm_up(self, q: npt.ArrayLike) -> None:
        """Warm up both stages (first-call costs), then :meth:`reset` to ``q`` at rest."""
        self.smoother.warm_up(q)
        self.safety.warm_up(q)
        self.reset(q)

    def reset(self, q: npt.ArrayLike, qd: npt.ArrayLike | None = None) -> None:
        """Start from the measured joints ``q`` (rad) and velocities ``qd`` (rad/s, default 0);
        the first command continues from them (never from zeros).

        Raises:
            ValueError: wrong shape or NaN/inf.
        """
        self.smoother.reset(q, qd)
        self.safety.reset(q, qd)
        self._q_cmd[:] = np.asarray(q, dtype=np.float64)
        self._qd_cmd[:] = 0.0 if qd is None else np.asarray(qd, dtype=np.float64)
        self._started = True

    def set_target(self, q_target: npt.ArrayLike) -> bool:
        """The joint target of this action tick (rad); False when rejected (non-finite: the
        smoother brakes)."""
        return self.smoother.set_target(q_target)

    def hold(self) -> None:
        """Decelerate to rest and stay (stale policy, end of a run)."""
        self.smoother.hold()

    # The servo tick ----------------------------------------------------------------------------

    def tick(self, q_measured: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """One servo tick from the measured joints (rad, float64 (n,)): returns the command
        ``(q_cmd, qd_cmd)`` (rad, rad/s), the path's own arrays (valid until the next tick).

        Raises:
            ControlFault: ``invalid_feedback`` (non-finite joints) or ``joint_limit_breach``.
            ValueError: called before :meth:`reset`, or a wrong shape.
        """
        if not self._started:
            raise ValueError("tick before reset: call reset(q_measured) first")
        # No copy for a float64 array. NaN/inf pass: the filter raises invalid_feedback (and
        # NaN compares False in the breach check).
        q_measured = joint_vector("q_measured", q_measured, self.n, finite=False)
        if self._check_breach and (
            (q_measured < self._breach_lo).any() or (q_measured > self._breach_hi).any()
        ):
            raise ControlFault("joint_limit_breach", self._breach_message(q_measured))
        self._ticks += 1
        q_ref, qd_ref, _ = self.smoother.update()
        base = q_measured if self.base == "measured" else self._q_cmd
        q_cmd, qd_cmd = self.safety.filter(base, q_ref, qd_ref)
        limit = self.resync_error_rad
        if limit is not None:
            err = self._err
            np.subtract(q_ref, q_cmd, out=err)
            np.abs(err, out=err)
            if float(err.max()) > limit:
                self._resyncs += 1
                np.subtract(qd_cmd, self._qd_cmd, out=self._qdd)
                self._qdd *= 1.0 / self.dt_s
                self.smoother.resync(q_cmd, qd_cmd, self._qdd)
        self._q_cmd[:] = q_cmd
        self._qd_cmd[:] = qd_cmd
        return self._q_cmd, self._qd_cmd

    def _breach_message(self, q: FloatArray) -> str:
        out = (q < self._breach_lo) | (q > self._breach_hi)
        parts = [
            f"{self.joint_names[i]} = {q[i]:.4f} rad outside "
            f"[{self._breach_lo[i]:.4f}, {self._breach_hi[i]:.4f}]"
            for i in np.flatnonzero(out)
        ]
        return "measured joints beyond their limits: " + "; ".join(parts)

    # Counters ----------------------------------------------------------------------------------

    def clear_counters(self) -> None:
        """Zero the counters of the path and of both stages."""
        self._ticks = 0
        self._resyncs = 0
        self.smoother.clear_counters()
        self.safety.clear_counters()

    def counters(self) -> ServoCounters:
        """A snapshot of the counters of both stages."""
        sm = self.smoother.counters
        sf = self.safety.counters
        return ServoCounters(
            ticks=self._ticks,
            resyncs=self._resyncs,
            smoother_brakes=sm.brakes,
            ruckig_errors=sm.ruckig_errors,
            invalid_targets=sm.invalid_targets,
            filter_brakes=sf.brakes,
            solver_failures=sf.solver_failures,
            interventions=sf.interventions,
            accel_overrides=sf.accel_overrides,
            workspace_slack_uses=sf.workspace_slack_uses,
            qp_solves=sf.qp_solves,
        )
