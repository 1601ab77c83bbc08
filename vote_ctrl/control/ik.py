"""Inverse kinematics for the TCP: one interface, two back ends.

- :class:`MinkIK`: differential IK with mink on the arm-only MuJoCo model (the robot's MJCF
  without the fingers). Tasks: a FrameTask on the TCP site and a light PostureTask toward
  home. Limits: ConfigurationLimit (robot.toml limits minus the margin; passing limits to
  mink REPLACES its default one, so it is listed explicitly), VelocityLimit, and a per-tick
  motion budget. QP solver daqp by default, osqp selectable.
- :class:`PinocchioIK`: damped least squares (Levenberg-Marquardt) on the Pinocchio model with
  the same limits: joints at a bound that the step pushes outward are frozen (active set),
  and every step is scaled, keeping its direction, to stay inside the joint limits minus the
  margin and the motion budget.

Both keep the COMMANDED configuration internally: each :meth:`~IKSolver.solve` starts from the
previous solution (re-sync from measured joints with :meth:`~IKSolver.reset` or ``q_start``)
and iterates up to ``max_iterations`` times, stopping early on convergence. A step that does
not lower the error is undone and retried with more damping (Levenberg-Marquardt; it matters
near the wrist singularity), so the configuration with the lowest error seen is the solution.

Motion budget: one solve moves each joint at most ``velocity_rad_s * tick_s`` from where it
started (``tick_s`` = the action period, 0.2 s at 5 Hz), so the IK never asks the smoother for
more than the joints can do in one action tick. A far target is reached over several ticks
(``budget_limited`` True, ``reachable`` True meanwhile).

Result flags: ``converged``: within ``position_tolerance_m`` and ``rotation_tolerance_rad``.
``reachable`` is False when the target is provably out of reach (farther from the first joint
than the summed link lengths), or when the solver stalled above tolerance (an iteration
lowered the error by < 0.1 % without being held back by the budget, or four damped retries
in a row failed: joint limits, the edge of the workspace, a local minimum); ``q`` is then the
best feasible configuration found. ``q`` always lies inside the joint limits minus the margin.
Deterministic (no randomness; same inputs, same q bit for bit).

Cost: measured by ``vote-ctrl bench pipeline`` (stages ``ik-mink`` and ``ik-pinocchio``).
mink + osqp is several times slower than mink + daqp (qpsolvers rebuilds OSQP every call): not
for the real-time loop.

Units: m, rad. Targets are TCP poses (4x4) in the base frame.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Protocol

import mink
import numpy as np
import numpy.typing as npt
import pinocchio as pin
from qpsolvers.warnings import SparseConversionWarning

from vote_ctrl.control.settings import IKConfig
from vote_ctrl.control.vectors import joint_vector, rigid_transform
from vote_ctrl.robot.model import Robot

FloatArray = npt.NDArray[np.float64]
# An iteration that lowers the weighted squared error by less than this fraction, without
# being held back by the tick budget, is a stall.
_STALL_RELATIVE_DECREASE = 1e-3
# A step that does not lower the error is undone and retried with more damping: the first
# retry adds _REJECT_DAMPING, each further one 10x more; after _MAX_REJECTED_STEPS it stalls.
_REJECT_DAMPING = 1e-4
_MAX_REJECTED_STEPS = 3


@dataclass(frozen=True)
class IKResult:
    """Outcome of one solve.

    Attributes:
        q: (n,) joint solution (rad), inside the joint limits minus the margin.
        converged: position and rotation errors are within tolerance.
        reachable: False when the target is out of reach or the solver stalled (see module).
        position_error_m: |p_target - p(q)| (m).
        rotation_error_rad: angle of R_target^T R(q) (rad).
        iterations: iterations run in this solve (0 when already converged).
        budget_limited: some joint used its whole per-tick motion budget.
    """

    q: FloatArray
    converged: bool
    reachable: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    budget_limited: bool


class IKSolver(Protocol):
    """What the control loop needs from an IK back end."""

    @property
    def q(self) -> FloatArray:
        """Copy of the commanded configuration (rad)."""
        ...

    def reset(self, q: npt.ArrayLike) -> None:
        """Re-sync the commanded configuration (e.g. from measured joints)."""
        ...

    def solve(self, target: npt.ArrayLike, q_start: npt.ArrayLike | None = None) -> IKResult:
        """Solve for a 4x4 TCP target in the base frame, from ``q_start`` if given."""
        ...


def rotation_angle(r_a: FloatArray, r_b: FloatArray) -> float:
    """Angle (rad, in [0, pi]) of the relative rotation ``r_a^T r_b``: ``|log3(r_a^T r_b)|``."""
    w = pin.log3(r_a.T @ r_b)
    return math.sqrt(float(w @ w))


def _reach_bound(robot: Robot) -> tuple[FloatArray, float]:
    """A point fixed in the base frame (the first joint's origin, on its own axis) and an upper
    bound (m) on the TCP's distance from it: the summed lengths of the links after it."""
    model = robot.pin_model
    origin = np.array(model.jointPlacements[1].translation, dtype=np.float64)
    length = sum(
        float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(2, model.njoints)
    )
    tcp = model.frames[model.getFrameId(robot.tcp_site)]
    length += float(np.linalg.norm(tcp.placement.translation))
    return origin, length


class _IKBase:
    """Shared state and the solve loop; back ends implement ``_sync``, ``_pose``, ``_iterate``."""

    def __init__(self, robot: Robot, config: IKConfig, tick_s: float) -> None:
        if not (math.isfinite(tick_s) and tick_s > 0.0):
            raise ValueError(f"tick_s must be a finite number > 0, got {tick_s}")
        self.robot = robot
        self.config = config
        self.tick_s = float(tick_s)
        self.n = robot.n_joints
        self.lower = np.array(robot.lower_safe_rad, dtype=np.float64)
        self.upper = np.array(robot.upper_safe_rad, dtype=np.float64)
        self.budget = np.array(robot.velocity_rad_s, dtype=np.float64) * tick_s
        self._q = np.clip(np.array(robot.home_q, dtype=np.float64), self.lower, self.upper)
        self._q_start = self._q.copy()
        self._best_q = self._q.copy()
        self._lo = np.zeros(self.n)
        self._hi = np.zeros(self.n)
        self._reach_origin, self._reach_m = _reach_bound(robot)
        self._extra_damping = 0.0

    @property
    def q(self) -> FloatArray:
        """Copy of the commanded configuration (rad)."""
        return self._q.copy()

    def reset(self, q: npt.ArrayLike) -> None:
        """Set the commanded configuration, clamped into the joint limits minus the margin."""
        np.clip(joint_vector("q", q, self.n), self.lower, self.upper, out=self._q)

    # Bounds ------------------------------------------------------------------------------------

    def _bounds(self) -> tuple[FloatArray, FloatArray]:
        """Absolute joint bounds for this solve: limits minus margin AND the tick budget."""
        np.maximum(self.lower, self._q_start - self.budget, out=self._lo)
        np.minimum(self.upper, self._q_start + self.budget, out=self._hi)
        return self._lo, self._hi

    def _budget_used(self) -> bool:
        used = np.abs(self._q - self._q_start) >= self.budget * (1.0 - 1e-6)
        return bool(used.any())

    def _out_of_reach(self, target: FloatArray) -> bool:
        return float(np.linalg.norm(target[:3, 3] - self._reach_origin)) > self._reach_m

    # Back-end hooks ----------------------------------------------------------------------------

    def _prepare(self, target: FloatArray) -> None:
        """Per-solve set-up for ``target`` (default: nothing)."""

    def _sync(self) -> None:
        """Compute the kinematics at ``self._q`` (pose, and what the next step needs)."""
        raise NotImplementedError

    def _pose(self) -> tuple[FloatArray, FloatArray]:
        """TCP position (3,) and rotation (3, 3) at ``self._q`` (after ``_sync``)."""
        raise NotImplementedError

    def _iterate(self, target: FloatArray) -> bool:
        """One step toward ``target``: update ``self._q`` in place, inside ``_bounds()``, then
        ``_sync``. False when no step could be computed."""
        raise NotImplementedError

    # The shared solve loop ---------------------------------------------------------------------

    def _errors(self, target: FloatArray) -> tuple[float, float, float]:
        """(position error m, rotation error rad, weighted squared error) at ``self._q``."""
        p, r = self._pose()
        pos_err = float(np.linalg.norm(target[:3, 3] - p))
        rot_err = rotation_angle(target[:3, :3], r)
        w = self.config.orientation_weight
        return pos_err, rot_err, pos_err * pos_err + (w * rot_err) ** 2

    def _converged(self, pos_err: float, rot_err: float) -> bool:
        cfg = self.config
        return pos_err <= cfg.position_tolerance_m and rot_err <= cfg.rotation_tolerance_rad

    def solve(self, target: npt.ArrayLike, q_start: npt.ArrayLike | None = None) -> IKResult:
        """Solve for ``target`` (4x4 TCP pose, base frame) from the commanded configuration
        (or ``q_start``); the best configuration found becomes the new commanded one.

        Raises:
            ValueError: target is not a finite 4x4 rigid transform, or q_start is invalid. The
                commanded configuration is unchanged then.
        """
        t = rigid_transform("target", target)
        if q_start is not None:
            self.reset(q_start)
        self._q_start[:] = self._q
        self._bounds()
        self._prepare(t)
        self._sync()
        best_pos, best_rot, best = self._errors(t)
        best_q = self._best_q
        best_q[:] = self._q
        self._extra_damping = 0.0
        iterations = 0
        rejected = 0
        stalled = False
        while iterations < self.config.max_iterations and not self._converged(best_pos, best_rot):
            ok = self._iterate(t)
            iterations += 1
            if not ok:
                stalled = True
                break
            pos_err, rot_err, err = self._errors(t)
            if err < best:
                progress = err < best * (1.0 - _STALL_RELATIVE_DECREASE)
                best, best_pos, best_rot = err, pos_err, rot_err
                best_q[:] = self._q
                rejected = 0
                self._extra_damping *= 0.1
                if not progress and not self._budget_used():
                    stalled = True
                    break
            else:
                # Levenberg-Marquardt: the step overshot (near a singularity the linear model
                # fails); go back to the best point and damp harder.
                rejected += 1
                self._q[:] = best_q
                self._sync()
                if rejected > _MAX_REJECTED_STEPS:
                    stalled = True
                    break
                self._extra_damping = max(10.0 * self._extra_damping, _REJECT_DAMPING)
        if not np.array_equal(best_q, self._q):
            self._q[:] = best_q
            self._sync()
        converged = self._converged(best_pos, best_rot)
        return IKResult(
            q=self._q.copy(),
            converged=converged,
            reachable=converged or not (stalled or self._out_of_reach(t)),
            position_error_m=best_pos,
            rotation_error_rad=best_rot,
            iterations=iterations,
            budget_limited=self._budget_used(),
        )


class _TickBudgetLimit(mink.Limit):
    """mink limit: this solve's total displacement stays within +-budget per joint.

    ``G dq <= h`` with rows ``dq <= q_start + budget - q`` and ``-dq <= q - q_start + budget``
    (each right-hand side floored at 0 so the QP stays feasible).
    """

    def __init__(self, owner: _IKBase) -> None:
        self._owner = owner
        n = owner.n
        self._g = np.vstack([np.eye(n), -np.eye(n)])
        self._h = np.zeros(2 * n)

    def compute_qp_inequalities(
        self, configuration: mink.Configuration, dt: float
    ) -> mink.Constraint:
        del dt  # The budget is per solve, not per iteration.
        o = self._owner
        q = configuration.data.qpos
        n = o.n
        np.subtract(o._q_start + o.budget, q, out=self._h[:n])
        np.subtract(q, o._q_start - o.budget, out=self._h[n:])
        np.maximum(self._h, 0.0, out=self._h)
        return mink.Constraint(G=self._g, h=self._h)


class MinkIK(_IKBase):
    """mink differential IK on the arm-only MuJoCo model (see the module docstring).

    Each iteration solves one QP with ``dt = tick_s`` (so VelocityLimit bounds one iteration's
    step by velocity * tick_s as well) and integrates the commanded configuration in place.
    """

    def __init__(self, robot: Robot, config: IKConfig, tick_s: float) -> None:
        super().__init__(robot, config, tick_s)
        cfg = self.config
        model = robot.ik_mj_model
        self.model = model
        self.configuration = mink.Configuration(model)
        self.site_id = int(model.site(robot.tcp_site).id)
        self.frame_task = mink.FrameTask(
            frame_name=robot.tcp_site,
            frame_type="site",
            position_cost=1.0,
            orientation_cost=cfg.orientation_weight,
            lm_damping=cfg.lm_damping,
        )
        self.posture_task = mink.PostureTask(model, cost=cfg.posture_cost)
        self.posture_task.set_target(np.array(robot.home_q, dtype=np.float64))
        self.tasks = [self.frame_task, self.posture_task]

        configuration_limit = mink.ConfigurationLimit(
            model, gain=0.95, min_distance_from_limits=robot.margin_rad
        )
        # robot.toml limits (validated to lie inside the MJCF ranges) take precedence.
        configuration_limit.lower[:] = self.lower
        configuration_limit.upper[:] = self.upper
        velocity_limit = mink.VelocityLimit(
            model, dict(zip(robot.joint_names, robot.velocity_rad_s.tolist(), strict=True))
        )
        self.limits: list[mink.Limit] = [
            configuration_limit,
            velocity_limit,
            _TickBudgetLimit(self),
        ]

    def _prepare(self, target: FloatArray) -> None:
        self.frame_task.set_target(mink.SE3.from_matrix(target))

    def _sync(self) -> None:
        self.configuration.update(self._q)

    def _pose(self) -> tuple[FloatArray, FloatArray]:
        data = self.configuration.data
        return data.site_xpos[self.site_id], data.site_xmat[self.site_id].reshape(3, 3)

    def _solve_qp(self) -> FloatArray:
        cfg = self.config
        return mink.solve_ik(
            self.configuration,
            self.tasks,
            self.tick_s,
            cfg.solver,
            damping=cfg.damping + self._extra_damping,
            limits=self.limits,
        )

    def _iterate(self, target: FloatArray) -> bool:
        del target  # Set on the FrameTask in _prepare.
        cfg = self.config
        conf = self.configuration
        try:
            if cfg.solver == "osqp":
                # Every call through qpsolvers warns twice: mink's dense matrices get converted
                # to sparse, and osqp announces a future default of raise_error.
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", SparseConversionWarning)
                    warnings.filterwarnings(
                        "ignore", "The default value of raise_error", PendingDeprecationWarning
                    )
                    v = self._solve_qp()
            else:
                v = self._solve_qp()
        except mink.NoSolutionFound:
            return False
        conf.integrate_inplace(v, self.tick_s)
        # QP solvers meet the bounds only to their tolerance: enforce them exactly.
        q = conf.data.qpos
        np.clip(q, self._lo, self._hi, out=self._q)
        if not np.array_equal(self._q, q):
            conf.update(self._q)
        return True


class PinocchioIK(_IKBase):
    """Damped-least-squares IK on the Pinocchio model (see the module docstring).

    Step: ``dq = Jw^T (Jw Jw^T + lambda I)^-1 ew`` with the weighted LOCAL_WORLD_ALIGNED
    Jacobian ``Jw`` and error ``ew = W [p* - p; log3(R* R^T)]``, and
    ``lambda = damping + lm_damping * |ew|^2``; the scaled step is applied with
    ``pin.integrate`` (``q + dq`` for the arm's revolute joints, so the per-joint bounds on
    ``dq`` are bounds on the new ``q``).
    """

    def __init__(self, robot: Robot, config: IKConfig, tick_s: float) -> None:
        super().__init__(robot, config, tick_s)
        self.kinematics = robot.new_kinematics()
        self._model = self.kinematics.model
        self._frame = self.kinematics.tcp_frame_id
        w = self.config.orientation_weight
        self._w = np.array([1.0, 1.0, 1.0, w, w, w])
        self._e = np.zeros(6)
        self._free = np.ones(self.n, dtype=bool)
        self._pose4 = np.eye(4)
        self._jac = np.zeros((6, self.n))

    def _sync(self) -> None:
        self._pose4, self._jac = self.kinematics.pose_and_jacobian(self._q, self._frame)

    def _pose(self) -> tuple[FloatArray, FloatArray]:
        return self._pose4[:3, 3], self._pose4[:3, :3]

    def _step(self) -> FloatArray:
        """Damped least-squares step; frozen joints' columns are cut from the Jacobian."""
        cfg = self.config
        jw = self._jac * self._w[:, None]
        ew = self._e * self._w
        jw[:, ~self._free] = 0.0
        lam = cfg.damping + self._extra_damping + cfg.lm_damping * float(ew @ ew)
        a = jw @ jw.T
        a.flat[::7] += lam
        return jw.T @ np.linalg.solve(a, ew)

    def _iterate(self, target: FloatArray) -> bool:
        q, pose = self._q, self._pose4
        self._e[:3] = target[:3, 3] - pose[:3, 3]
        self._e[3:] = pin.log3(target[:3, :3] @ pose[:3, :3].T)
        lo = self._lo - q  # allowed displacement
        hi = self._hi - q
        self._free[:] = True
        dq = self._step()
        # Active set: freeze joints at a bound that the step pushes further out; re-solve.
        blocked = ((lo >= -1e-12) & (dq < 0.0)) | ((hi <= 1e-12) & (dq > 0.0))
        if blocked.any():
            self._free[blocked] = False
            dq = self._step()
        # Scale the whole step (keeping its direction) to stay inside the bounds.
        scale = 1.0
        for i in range(self.n):
            if dq[i] > hi[i]:
                scale = min(scale, hi[i] / dq[i])
            elif dq[i] < lo[i]:
                scale = min(scale, lo[i] / dq[i])
        np.clip(pin.integrate(self._model, q, dq * max(scale, 0.0)), self._lo, self._hi, out=q)
        self._sync()
        return True


def make_ik(robot: Robot, config: IKConfig, *, tick_s: float) -> IKSolver:
    """Build the IK back end ``config.backend`` ('mink' or 'pinocchio') for ``robot``;
    ``tick_s`` is the action period (s): one solve moves a joint at most velocity * tick_s."""
    if config.backend == "mink":
        return MinkIK(robot, config, tick_s)
    if config.backend == "pinocchio":
        return PinocchioIK(robot, config, tick_s)
    raise ValueError(f"unknown IK backend {config.backend!r}; expected 'mink' or 'pinocchio'")
