"""The QP safety filter at servo rate: the last layer between the reference and the driver.

Each servo tick it picks the joint velocity ``v`` (rad/s, shape (n,)) closest to a reference
velocity and returns the command ``q_cmd = q + v dt`` (rad), ``qd_cmd = v``, where ``q`` is the
configuration the command is integrated from (the measured joints, or the previous command; see
:mod:`vote_ctrl.control.servo`) and ``dt`` the servo period (s).

Reference velocity (rad/s)::

    v_ref = qd_ref + kp (q_ref - qd_ref dt - q) = (1 - kp dt) qd_ref + kp (q_ref - q)

``(q_ref, qd_ref)`` is the smoother's state for the END of this tick, so ``q_ref - qd_ref dt``
is the reference now and ``kp`` (1/s) feeds the tracking error back: ``kp = 1/dt`` is deadbeat
(``q_cmd = q_ref`` when nothing binds); a smaller ``kp`` (default 20/s) keeps measurement noise
from turning into acceleration. ``v_ref`` is clipped to the velocity limits for the QP.

The QP, variables ``x = [v (n), s (6)]``, solved in one or two stages::

    minimize   1/2 |v - v_goal|^2 + w/2 |s|^2
    subject to lo <= v <= hi                  joint position + velocity (+ acceleration)
               l_c <= J_p v - s <= u_c        TCP/wrist boxes + table plane (soft)

Joint rows (hard). With ``d`` the distance of ``q`` to the limit minus the margin on one side
and ``A = 8/9 brake_fraction a_max``, the speed toward that limit is at most
``min(v_max, d/dt, b(d))`` with the discrete braking bound ``b(d) = -A dt/2 +
sqrt((A dt/2)^2 + 2 A d)``: at that speed the joint can still stop before the limit while
decelerating by ``A dt`` per tick (``b(d - b(d) dt) = b(d) - A dt`` exactly, so the bound is
invariant along a consistent trajectory; the one tick where ``d/dt`` takes over asks for up to
``9/8 A = brake_fraction a_max``, hence the 8/9). This is a
second-order (braking) control barrier function ``dh/dt >= -alpha(h)``. If ``q`` is already
beyond the limit minus the margin, the speed outward is 0 (never further out; the cost pulls it
back within the acceleration limit); beyond the hard limit itself ``v`` is forced back, reaching
it in one tick when it is within ``v_max dt``, else at ``v_max``. The result is projected onto
these bounds exactly after the solve, so:

- ``|qd_cmd| <= velocity limit`` always;
- ``q_cmd`` is inside ``[lower_safe, upper_safe]`` whenever ``q`` is (so with ``q`` = the
  previous command, always), inside ``[lower, upper]`` whenever ``q`` is within ``v_max dt`` of
  it, and a ``q`` further out moves back at ``v_max``, never further out.

Acceleration: ``|v - v_prev| <= a_max dt`` (``v_prev`` = the previous command). The window is
first widened, in closed form, just enough to touch the joint box where the joint barrier
demands a harder stop (joint rows outrank acceleration). Stage 1 (``v_goal = v_ref``) keeps
``v`` in the joint box intersected with that window, so the acceleration limit holds exactly.
Only when stage 1 needs workspace slack above ``workspace_slack_tolerance_m_s`` (the workspace
cannot be held within the acceleration limit), stage 2 drops the window and brakes as gently as
the workspace allows: ``v_goal = v_prev`` (least acceleration), joint box only. The workspace
thus outranks acceleration, which outranks tracking. Both cases count as acceleration
overrides.

Workspace rows (soft): the TCP and the wrist point stay in their boxes (robot.toml
``[robot.workspace]``), each shrunk by ``workspace_margin_m`` (the rows are linearized; the
margin absorbs the second-order error, ~1e-5 m per tick), the floor of each box raised to the
table plane ``table_z_m`` where that is higher. Per axis and side, with ``h`` the distance to the
wall, the speed toward it (``J_p v``, m/s; position rows of the LOCAL_WORLD_ALIGNED Jacobians) is
at most ``min(h/dt, b_c(h))``, the same braking bound with ``workspace_decel_m_s2``; a point
outside (``h < 0``) is pushed back at ``min(|h|/dt, workspace_recover_m_s)``. Since the bound
is at most ``h/dt``, one tick with slack ``s`` moves a point at most ``s dt`` past the shrunk
wall, whatever happened before. The weight ``w`` (1e4 per (m/s)^2 against 1 per (rad/s)^2 of
tracking) is moderate because OSQP stalls on larger ones; a problem that is feasible without
slack still gets some, at most ``|J_row| |v_ref| / (1 + w |J_row|^2) <= v_max sqrt(n) /
(2 sqrt(w))`` ~ 0.04 m/s for one wall, i.e. 80 um per tick at 500 Hz, and slack up to the
tolerance (0.05 m/s, 100 um per tick) is accepted in stage 1. Both stay far inside the 1 mm
margin, so the true boxes are kept.

Why this shape: v = 0 satisfies the joint and workspace rows whenever ``q`` is inside the joint
limits and both points are in their boxes, so along any trajectory that starts inside, the only
conflict left is workspace vs acceleration, which stage 2 settles in favour of the workspace.
The slack is quadratic and the acceleration is a bound, not a penalty: OSQP (ADMM) cycled on
exact L1 penalties and stalled on large weight ratios between two soft row groups.

Fast path: when ``v_ref`` already satisfies every row (zero slack) it is the solution and no QP
runs. Back ends: ``"osqp"`` (the required dependency; warm-started, the sparsity pattern fixed
at set-up from a mask with every Jacobian entry structurally present, polishing and printing
off) or ``"daqp"`` (dual active set, exact, warm-started from the previous working set). A
solver failure or a non-solved status, and a non-finite reference, brake instead: ``v``
decelerates toward zero by at most ``a_max dt``, is projected onto the hard joint rows and
scaled toward 0 until it crosses no workspace wall (counted). A non-finite ``q`` raises
:class:`~vote_ctrl.control.loop.ControlFault`.

Everything is preallocated; :meth:`SafetyFilter.filter` returns views of the filter's own
arrays, valid until the next call, and records what it did in :attr:`SafetyFilter.stats` (the
last call: status, ``|v - v_ref|``, acceleration override, slack), :attr:`SafetyFilter.active`
(which rows bound it, derived on first access) and :attr:`SafetyFilter.counters`.

Cost per call (6 joints, 12 variables, 6 workspace rows): measured by ``vote-ctrl bench
pipeline`` (stages ``safety-osqp`` and ``safety-daqp``). Most of it is the Python-side
assembly (kinematics and barrier bounds), not the solve. The back ends live in
:mod:`vote_ctrl.control.qp`.

Units: rad, rad/s, rad/s^2, m, m/s, s. Frame: the base frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from vote_ctrl.control.faults import ControlFault
from vote_ctrl.control.qp import INF, DaqpBackend, OsqpBackend, QPBackend
from vote_ctrl.control.settings import SafetyBackend, SafetyConfig
from vote_ctrl.control.vectors import BrakingBound, joint_vector
from vote_ctrl.robot.model import Robot

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Status = Literal["idle", "pass", "solved", "relaxed", "brake_solver", "brake_input"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_N_CART = 6  # TCP x, y, z and wrist x, y, z
_ACCEL_EXCESS_TOLERANCE = 1e-12  # rad/s: rounding of v_prev +- a dt
_LAST_TICK_FACTOR = 8.0 / 9.0  # see SafetyFilter._init_barriers
# SafetyFilter.active: nothing bound (not cleared yet / cleared), flags to compute, computed.
_ACTIVE_NONE, _ACTIVE_CLEARED, _ACTIVE_PENDING, _ACTIVE_DONE = range(4)


def _clip(x: FloatArray, lo: FloatArray | float, hi: FloatArray | float, out: FloatArray) -> None:
    """``out = min(max(x, lo), hi)`` with two ufunc calls (np.clip's Python wrapper adds a
    per-call overhead that counts at 500 Hz)."""
    np.maximum(x, lo, out=out)
    np.minimum(out, hi, out=out)


@dataclass(slots=True)
class FilterCounters:
    """Event counters since construction or :meth:`SafetyFilter.clear_counters`.

    Attributes:
        calls: filter calls.
        qp_solves: QP runs (stage 1 and stage 2 count one each).
        interventions: calls with ``|v - v_ref| > intervention_tolerance_rad_s``.
        accel_overrides: calls whose command exceeded the acceleration limit: the joint
            barrier widened the window, or stage 2 or a brake overrode it.
        relaxed_solves: stage-2 runs (the workspace needed slack within the acceleration
            limit).
        workspace_slack_uses: calls whose final workspace slack exceeds the tolerance.
        brakes: calls that braked instead (solver failure or invalid reference).
        solver_failures: QP runs that failed or ended unsolved.
        invalid_references: calls with a non-finite ``q_ref`` or ``qd_ref``.
    """

    calls: int = 0
    qp_solves: int = 0
    interventions: int = 0
    accel_overrides: int = 0
    relaxed_solves: int = 0
    workspace_slack_uses: int = 0
    brakes: int = 0
    solver_failures: int = 0
    invalid_references: int = 0

    def clear(self) -> None:
        for f in fields(self):
            setattr(self, f.name, 0)


def _bools(n: int) -> BoolArray:
    return np.zeros(n, dtype=bool)


@dataclass(slots=True)
class FilterStats:
    """What the last :meth:`SafetyFilter.filter` call did (updated in place every call).

    Attributes:
        status: pass (``v_ref`` was feasible), solved (stage 1), relaxed (stage 2),
            brake_solver, brake_input.
        delta_norm_rad_s: ``|v - v_ref|`` with the unclipped reference.
        intervened: ``delta_norm_rad_s > intervention_tolerance_rad_s``.
        accel_override: the command exceeded the acceleration limit this call (the joint
            barrier widened the window, or stage 2 or a brake overrode it).
        accel_excess_rad_s: ``max(|v - v_prev| - a_max dt)`` when overridden, else 0.
        workspace_slack_m_s: largest workspace slack of the QP (0 when no QP ran).
        solver_status: the back end's code of the last QP run (OSQP ``status_val``, DAQP
            exitflag); 0 before any.
    """

    status: Status = "idle"
    delta_norm_rad_s: float = 0.0
    intervened: bool = False
    accel_override: bool = False
    accel_excess_rad_s: float = 0.0
    workspace_slack_m_s: float = 0.0
    solver_status: int = 0


@dataclass(slots=True)
class ActiveConstraints:
    """Which rows bound the last command (see :attr:`SafetyFilter.active`).

    Attributes:
        joint_upper / joint_lower: (n,) the joint position (braking) barrier binds.
        velocity: (n,) the velocity limit binds.
        acceleration: (n,) the acceleration limit binds.
        workspace_upper / workspace_lower: (6,) a wall binds; rows TCP x, y, z, wrist x, y, z
            (lower z: the box floor or the table plane).
    All False when no QP ran (fast path, brake).
    """

    joint_upper: BoolArray
    joint_lower: BoolArray
    velocity: BoolArray
    acceleration: BoolArray
    workspace_upper: BoolArray
    workspace_lower: BoolArray

    @classmethod
    def zeros(cls, n: int) -> ActiveConstraints:
        return cls(_bools(n), _bools(n), _bools(n), _bools(n), _bools(_N_CART), _bools(_N_CART))

    def clear(self) -> None:
        for arr in (
            self.joint_upper,
            self.joint_lower,
            self.velocity,
            self.acceleration,
            self.workspace_upper,
            self.workspace_lower,
        ):
            arr[:] = False


# -- the filter --------------------------------------------------------------------------------


def _check_arguments(dt_s: float, config: SafetyConfig) -> None:
    """ValueError for a servo period or a configuration the filter cannot work with."""
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s}")
    if config.backend not in ("osqp", "daqp"):
        raise ValueError(
            f"unknown safety filter backend {config.backend!r}; expected 'osqp' or 'daqp'"
        )
    if config.kp_1_s * dt_s > 1.0:
        raise ValueError(
            f"safety.kp_1_s * dt_s must be <= 1 (1/dt is deadbeat), got {config.kp_1_s} * {dt_s}"
        )


def _workspace_boxes(robot: Robot, margin: float) -> tuple[FloatArray, FloatArray]:
    """The boxes the filter keeps, (6,) lower and upper corners (TCP xyz, wrist xyz): the
    robot's boxes shrunk by ``margin`` (m), each floor raised to the table plane first."""
    ws = robot.workspace
    lo6 = np.concatenate([ws.tcp.lo_m, ws.wrist.lo_m]).astype(np.float64)
    hi6 = np.concatenate([ws.tcp.hi_m, ws.wrist.hi_m]).astype(np.float64)
    lo6[2] = max(lo6[2], ws.table_z_m)
    lo6[5] = max(lo6[5], ws.table_z_m)
    lo6 += margin
    hi6 -= margin
    if np.any(lo6 >= hi6):
        raise ValueError(
            f"safety.workspace_margin_m = {margin} m leaves an empty workspace box "
            f"(lo {lo6.tolist()}, hi {hi6.tolist()})"
        )
    return lo6, hi6


class SafetyFilter:
    """QP safety filter over joint velocities at servo rate (see the module docstring).

    Args:
        robot: limits, workspace boxes and kinematics (the filter takes its own Pinocchio
            data workspace).
        dt_s: servo period (s).
        config: back end ("osqp" or "daqp"), gains, weights and solver settings
            (``[safety]``).
    """

    def __init__(self, robot: Robot, dt_s: float, config: SafetyConfig) -> None:
        _check_arguments(dt_s, config)
        self.config = config
        self.backend_name: SafetyBackend = config.backend
        self.dt_s = float(dt_s)
        self.n = robot.n_joints
        self._init_limits(robot)
        self._init_kinematics(robot)
        lo6, hi6 = _workspace_boxes(robot, config.workspace_margin_m)
        self.box_lo_m = lo6
        """Lower corners the filter keeps, (6,) = TCP xyz, wrist xyz (margin, table applied)."""
        self.box_hi_m = hi6
        """Upper corners the filter keeps, (6,) = TCP xyz, wrist xyz (margin applied)."""
        self._init_barriers(robot.margin_rad)
        self._init_qp_layout()
        self._init_tick_state()
        # The back end is set up on a real problem: the rows at the home configuration.
        home = np.array(robot.home_q, dtype=np.float64)
        self._set_kinematics(home)
        self._bounds(home)
        self._backend = self._make_backend()

    # Set-up ------------------------------------------------------------------------------------

    def _init_limits(self, robot: Robot) -> None:
        """Joint limits (rad, rad/s, rad/s^2) and the per-tick acceleration step."""
        self.lower_rad = np.array(robot.lower_rad, dtype=np.float64)
        self.upper_rad = np.array(robot.upper_rad, dtype=np.float64)
        self.lower_safe_rad = np.array(robot.lower_safe_rad, dtype=np.float64)
        self.upper_safe_rad = np.array(robot.upper_safe_rad, dtype=np.float64)
        self.velocity_rad_s = np.array(robot.velocity_rad_s, dtype=np.float64)
        self.acceleration_rad_s2 = np.array(robot.acceleration_rad_s2, dtype=np.float64)
        self._adt = self.acceleration_rad_s2 * self.dt_s
        self._neg_vmax = -self.velocity_rad_s

    def _init_kinematics(self, robot: Robot) -> None:
        """The filter's own Pinocchio data and the TCP and wrist frames."""
        kin = robot.new_kinematics()
        self._model = kin.model
        self._data = kin.data
        self._tcp_id = kin.tcp_frame_id
        self._wrist_id = kin.wrist_frame_id
        self._p = np.zeros(_N_CART)  # TCP and wrist positions at q (m)

    def _init_barriers(self, margin_rad: float) -> None:
        """Constants of the braking barriers (see :meth:`_bounds`), one element per wall:
        [joint upper (n), joint lower (n), box upper (6), box lower (6)]."""
        cfg = self.config
        n = self.n
        nb = 2 * n + 2 * _N_CART
        # The smooth bound b is exact between ticks (b(d - b dt) = b - A dt) but the last tick,
        # where min(b, d/dt) switches to d/dt, can ask for up to 9/8 A: scale A by 8/9 so the
        # peak deceleration is the configured one.
        decel = _LAST_TICK_FACTOR * np.concatenate(
            [
                np.tile(cfg.brake_fraction * self.acceleration_rad_s2, 2),
                np.full(2 * _N_CART, cfg.workspace_decel_m_s2),
            ]
        )
        # b(h) = -c + sqrt(c^2 + 2 A h) with c = A dt / 2: the smoother's stopping bound with
        # a per-tick instead of a jerk-limited stopping distance (see BrakingBound).
        self._brake_bound = BrakingBound(decel, decel * self.dt_s / 2.0)
        cap = np.concatenate([np.tile(self.velocity_rad_s, 2), np.full(12, INF)])
        self._h_cap = cap * cap / (2.0 * decel) + cap * self.dt_s / 2.0  # b(h_cap) = cap
        self._extra = np.concatenate(
            [np.full(2 * n, margin_rad / self.dt_s), np.zeros(2 * _N_CART)]
        )
        self._floor = np.concatenate(
            [np.tile(-self.velocity_rad_s, 2), np.full(12, -cfg.workspace_recover_m_s)]
        )
        self._h = np.zeros(nb)
        self._hd = np.zeros(nb)
        self._lim = np.zeros(nb)
        self._tmp = np.zeros(nb)

    def _init_qp_layout(self) -> None:
        """QP arrays: x = [v (n), s (6)]; rows = [x bounds; G x], G = [J_p, -I] (workspace).
        The named boxes are views into the row bounds ``_lo`` / ``_up``."""
        n = self.n
        n_x = n + _N_CART
        n_g = _N_CART
        self._n_x = n_x
        g = np.zeros((n_g, n_x))
        g[:, n:] = -np.eye(_N_CART)
        self._g = g
        self._g_jac = g[:, 0:n]
        self._lo = np.full(n_x + n_g, -INF)
        self._up = np.full(n_x + n_g, INF)
        self._lo_v = self._lo[0:n]  # the stage's box on v
        self._up_v = self._up[0:n]
        self._lo_box = self._lo[n_x:]
        self._up_box = self._up[n_x:]
        self._lo_j = np.zeros(n)  # joint box (position barrier + velocity limit)
        self._up_j = np.zeros(n)
        self._lo_acc = np.zeros(n)  # acceleration window (widened to touch the joint box)
        self._up_acc = np.zeros(n)
        self._f = np.zeros(n_x)
        self._vals = np.zeros(n_x + n_g)  # [x; G x] of a candidate v with zero slack
        self._vals_g = self._vals[n_x:]
        self._hit_lo = _bools(n_x + n_g)
        self._hit_up = _bools(n_x + n_g)

    def _init_tick_state(self) -> None:
        """Per-tick state, scratch arrays and results."""
        n = self.n
        self._v_prev = np.zeros(n)
        self._v_raw = np.zeros(n)
        self._v_ref = np.zeros(n)
        self._v = np.zeros(n)
        self._q_cmd = np.zeros(n)
        self._s = np.zeros(n)
        self._mask = _bools(n)
        self._mask2 = _bools(n)
        self._force_qp = False
        self._v_prev_last = np.zeros(n)  # v_prev of the last call (for the active flags)
        self._active = ActiveConstraints.zeros(n)
        self._active_state = _ACTIVE_NONE
        self.stats = FilterStats()
        self.counters = FilterCounters()

    def _make_backend(self) -> QPBackend:
        """The configured QP back end, set up on the current rows."""
        cfg = self.config
        h_diag = np.concatenate([np.ones(self.n), np.full(_N_CART, cfg.workspace_weight)])
        if self.backend_name == "daqp":
            return DaqpBackend(h_diag, self._f, self._lo, self._up, self._g, cfg.daqp_iter_limit)
        return OsqpBackend(
            h_diag,
            self._f,
            self._lo,
            self._up,
            self._g,
            (0, _N_CART, self.n),
            cfg.osqp_eps,
            cfg.osqp_max_iter,
        )

    # State -------------------------------------------------------------------------------------

    @property
    def v_prev(self) -> FloatArray:
        """The previous commanded velocity (rad/s), the base of the acceleration rows."""
        return self._v_prev

    def clear_counters(self) -> None:
        self.counters.clear()

    def reset(self, q: npt.ArrayLike, qd: npt.ArrayLike | None = None) -> None:
        """Start from joints ``q`` (rad) moving at ``qd`` (rad/s, default 0): the previous
        command becomes ``(q, qd)``.

        Raises:
            ValueError: wrong shape or NaN/inf, naming the argument.
        """
        q_arr = joint_vector("q", q, self.n)
        qd_arr = np.zeros(self.n) if qd is None else joint_vector("qd", qd, self.n)
        self._v_prev[:] = qd_arr
        self._v[:] = qd_arr
        self._q_cmd[:] = q_arr
        self.stats.status = "idle"

    def warm_up(self, q: npt.ArrayLike, solves: int = 6) -> None:
        """Run the QP (both stages) a few times at ``q`` so the first real call does not pay
        first-call costs, then :meth:`reset` to ``q`` at rest and clear the counters."""
        q_arr = np.asarray(q, dtype=np.float64)
        self.reset(q_arr)
        self._force_qp = True
        try:
            qd = np.zeros(self.n)
            for i in range(solves):
                qd[:] = self.velocity_rad_s * (0.5 if i % 2 else -0.5)
                self.filter(q_arr, q_arr, qd)
                self._relax()
                self._solve(2)
        finally:
            self._force_qp = False
        self.reset(q_arr)
        self.clear_counters()

    # The servo tick ----------------------------------------------------------------------------

    def filter(
        self, q: FloatArray, q_ref: FloatArray, qd_ref: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """One servo tick: ``(q_cmd, qd_cmd)`` (rad, rad/s) from the configuration ``q`` (rad)
        and the smoother's ``q_ref`` (rad), ``qd_ref`` (rad/s), all float64 arrays (n,).

        Returns views of the filter's own arrays (valid until the next call).

        Raises:
            ControlFault: ``q`` is not finite (kind ``invalid_feedback``).
        """
        cfg = self.config
        c = self.counters
        st = self.stats
        c.calls += 1
        if not math.isfinite(float(q.sum())):
            raise ControlFault(
                "invalid_feedback", f"joint positions are not finite: {np.asarray(q).tolist()}"
            )
        self._set_kinematics(q)
        self._bounds(q)

        v = self._v
        v_ref = self._v_ref
        v_raw = self._v_raw
        kp = cfg.kp_1_s
        np.subtract(q_ref, q, out=v_raw)
        v_raw *= kp
        np.multiply(qd_ref, 1.0 - kp * self.dt_s, out=self._s)
        v_raw += self._s
        if not math.isfinite(float(v_raw.sum())):  # NaN/inf anywhere in q_ref or qd_ref
            c.invalid_references += 1
            v_raw[:] = self._v_prev
            self._brake("brake_input")
            return self._finish(q)
        _clip(v_raw, self._neg_vmax, self.velocity_rad_s, v_ref)

        if cfg.skip_qp_when_feasible and not self._force_qp and self._feasible(v_ref):
            v[:] = v_ref
            st.status = "pass"
            st.workspace_slack_m_s = 0.0
            self._active_state = _ACTIVE_NONE
            return self._finish(q)

        n = self.n
        np.negative(v_ref, out=self._f[0:n])
        x = self._solve(1)
        if x is not None and self._slack(x) > cfg.workspace_slack_tolerance_m_s:
            # The workspace cannot be held within the acceleration limit: brake as gently as
            # the workspace allows (joint box only, least acceleration).
            c.relaxed_solves += 1
            self._relax()
            x = self._solve(2)
            if x is not None:
                self._slack(x)
        if x is None:
            self._brake("brake_solver")
            return self._finish(q)

        v[:] = x[0:n]
        # The stage's box exactly (OSQP meets it only to its tolerance).
        _clip(v, self._lo_v, self._up_v, v)
        if st.workspace_slack_m_s > cfg.workspace_slack_tolerance_m_s:
            c.workspace_slack_uses += 1
        self._active_state = _ACTIVE_PENDING
        return self._finish(q)

    # Internals ---------------------------------------------------------------------------------

    def _solve(self, stage: int) -> FloatArray | None:
        """Run the back end; None (counted) on failure. Sets the status for the stage."""
        self.counters.qp_solves += 1
        try:
            x, code = self._backend.solve(self._f, self._lo, self._up, self._g)
        except (ValueError, RuntimeError, ArithmeticError):
            x, code = None, -1000
        self.stats.solver_status = code
        if x is None:
            self.counters.solver_failures += 1
            return None
        self.stats.status = "solved" if stage == 1 else "relaxed"
        return x

    def _set_kinematics(self, q: FloatArray) -> None:
        """FK and the position Jacobians of the TCP and the wrist (into G and ``_p``)."""
        model, data = self._model, self._data
        pin.computeJointJacobians(model, data, q)
        p = self._p
        p[0:3] = pin.updateFramePlacement(model, data, self._tcp_id).translation
        p[3:6] = pin.updateFramePlacement(model, data, self._wrist_id).translation
        jac = self._g_jac
        jac[0:3] = pin.getFrameJacobian(model, data, self._tcp_id, _LWA)[0:3]
        jac[3:6] = pin.getFrameJacobian(model, data, self._wrist_id, _LWA)[0:3]

    def _bounds(self, q: FloatArray) -> None:
        """Joint, acceleration and workspace row bounds from q and the previous command."""
        n = self.n
        h, hd, lim, p = self._h, self._hd, self._lim, self._p
        # Distances to the walls: [joint upper, joint lower, box upper, box lower].
        np.subtract(self.upper_safe_rad, q, out=h[0:n])
        np.subtract(q, self.lower_safe_rad, out=h[n : 2 * n])
        np.subtract(self.box_hi_m, p, out=h[2 * n : 2 * n + 6])
        np.subtract(p, self.box_lo_m, out=h[2 * n + 6 :])
        np.multiply(h, 1.0 / self.dt_s, out=hd)
        # Inside: min(h/dt, b(h), cap) = min(h/dt, b(clip(h, 0, h_cap))) with
        # b(h) = -c + sqrt(c^2 + 2 A h) increasing and b(h_cap) = cap.
        _clip(h, 0.0, self._h_cap, lim)
        self._brake_bound.speed(lim, out=lim)
        np.minimum(lim, hd, out=lim)
        outside = float(np.minimum.reduce(h)) < 0.0
        if outside:
            # Never further out; joints beyond the hard limit and points outside their box
            # are pushed back (floor: -v_max for joints, -recover speed for points). (With
            # every h >= 0 this is a no-op: lim >= 0 >= tmp.)
            tmp = self._tmp
            np.add(hd, self._extra, out=tmp)
            _clip(tmp, self._floor, 0.0, tmp)
            np.maximum(lim, tmp, out=lim)
        lo_j, up_j = self._lo_j, self._up_j
        up_j[:] = lim[0:n]
        np.negative(lim[n : 2 * n], out=lo_j)
        if outside:
            np.minimum(lo_j, up_j, out=lo_j)
        self._up_box[:] = lim[2 * n : 2 * n + 6]
        np.negative(lim[2 * n + 6 :], out=self._lo_box)
        # Acceleration window, widened to touch the joint box (joint rows outrank it).
        up_acc, lo_acc = self._up_acc, self._lo_acc
        np.add(self._v_prev, self._adt, out=up_acc)
        np.maximum(up_acc, lo_j, out=up_acc)
        np.subtract(self._v_prev, self._adt, out=lo_acc)
        np.minimum(lo_acc, up_j, out=lo_acc)
        # Stage 1 box: joint box within the acceleration window (never empty).
        np.maximum(lo_j, lo_acc, out=self._lo_v)
        np.minimum(up_j, up_acc, out=self._up_v)

    def _relax(self) -> None:
        """Stage 2: the joint box only, goal = the previous command (least acceleration)."""
        self._lo_v[:] = self._lo_j
        self._up_v[:] = self._up_j
        np.negative(self._v_prev, out=self._f[0 : self.n])

    def _feasible(self, v: FloatArray) -> bool:
        """True when v with zero slack satisfies every row."""
        vals = self._vals
        vals[0 : self.n] = v
        np.dot(self._g_jac, v, out=self._vals_g)
        return not (
            np.less(vals, self._lo, out=self._hit_lo).any()
            or np.greater(vals, self._up, out=self._hit_up).any()
        )

    def _brake(self, status: Status) -> None:
        """Decelerate toward zero by at most a_max dt, project onto the hard joint rows, then
        scale down (toward v = 0, which satisfies them when inside) until no workspace row is
        crossed. Rare: allocates."""
        v = self._v
        np.clip(self._v_prev, -self._adt, self._adt, out=self._s)
        np.subtract(self._v_prev, self._s, out=v)
        np.clip(v, self._lo_j, self._up_j, out=v)
        jv = self._g_jac @ v
        up, lo = self._up_box, self._lo_box
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(jv > up, up / jv, np.where(jv < lo, lo / jv, 1.0))
        scale = min(max(float(ratio.min()), 0.0), 1.0)
        if scale < 1.0:
            v *= scale
        self.counters.brakes += 1
        st = self.stats
        st.status = status
        st.workspace_slack_m_s = 0.0
        self._active_state = _ACTIVE_NONE

    def _slack(self, x: FloatArray) -> float:
        """Largest workspace slack |s| of a QP solution x, into the stats."""
        s = x[self.n :]
        value = max(float(np.maximum.reduce(s)), -float(np.minimum.reduce(s)))
        self.stats.workspace_slack_m_s = value
        return value

    @property
    def active(self) -> ActiveConstraints:
        """Which rows bound the last command (the QP solution, workspace rows taken with zero
        slack). Computed on first access after a call (keeps the servo tick lean); the arrays
        are the filter's own, valid until the next call."""
        act = self._active
        if self._active_state == _ACTIVE_PENDING:
            self._compute_active(act)
            self._active_state = _ACTIVE_DONE
        elif self._active_state == _ACTIVE_NONE:
            act.clear()
            self._active_state = _ACTIVE_CLEARED
        return act

    def _compute_active(self, act: ActiveConstraints) -> None:
        tol = self.config.active_tolerance
        v = self._v
        s = self._s
        vmax = self.velocity_rad_s
        # Joint barrier / velocity limit: v at the joint box, told apart by the bound.
        at, barrier = self._mask, self._mask2
        np.subtract(self._up_j, v, out=s)
        np.less_equal(s, tol, out=at)
        np.less(self._up_j, vmax, out=barrier)
        np.logical_and(at, barrier, out=act.joint_upper)
        np.greater(at, barrier, out=act.velocity)  # at and not barrier
        np.subtract(v, self._lo_j, out=s)
        np.less_equal(s, tol, out=at)
        np.greater(self._lo_j, -vmax, out=barrier)
        np.logical_and(at, barrier, out=act.joint_lower)
        np.greater(at, barrier, out=at)
        act.velocity |= at
        # Acceleration: |v - v_prev| at a_max dt.
        np.subtract(v, self._v_prev_last, out=s)
        np.abs(s, out=s)
        s -= self._adt
        np.greater_equal(s, -tol, out=act.acceleration)
        # Workspace walls.
        jv = self._g_jac @ v
        np.less_equal(self._up_box - jv, tol, out=act.workspace_upper)
        np.less_equal(jv - self._lo_box, tol, out=act.workspace_lower)

    def _finish(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """q_cmd = q + v dt; statistics; v becomes the previous command."""
        v = self._v
        st = self.stats
        c = self.counters
        s = self._s
        np.subtract(v, self._v_raw, out=s)
        delta = math.sqrt(float(np.dot(s, s)))
        st.delta_norm_rad_s = delta
        st.intervened = delta > self.config.intervention_tolerance_rad_s
        if st.intervened:
            c.interventions += 1
        np.subtract(v, self._v_prev, out=s)
        np.abs(s, out=s)
        s -= self._adt
        excess = float(s.max())
        # Stage 1 and the fast path keep the (widened) window exactly: an excess means the
        # joint barrier widened it or stage 2 / a brake overrode it.
        st.accel_override = excess > _ACCEL_EXCESS_TOLERANCE
        st.accel_excess_rad_s = excess if st.accel_override else 0.0
        if st.accel_override:
            c.accel_overrides += 1
        np.multiply(v, self.dt_s, out=self._q_cmd)
        self._q_cmd += q
        self._v_prev_last[:] = self._v_prev
        self._v_prev[:] = v
        return self._q_cmd, v
