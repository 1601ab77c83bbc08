"""MuJoCo driver: the simulated arm behind the :class:`~vote_ctrl.drivers.base.Driver` protocol.

Time: physics is stepped TO THE CLOCK'S TIME. ``connect()`` pins physics time 0 (the episode's
reset) to the clock time ``t0``; every call that needs fresh state (``read``, ``command``,
``set_gripper``, ``hold``, ``estop``) first runs ``mj_step`` until the physics has caught up
with ``clock.now() - t0`` (whole timesteps). Under a SimClock that is as fast as the CPU allows
and deterministic; under a WallClock it is real time. A new setpoint takes effect from the
moment it is commanded (zero-order hold in between).

Actuation (the robot's MJCF position actuators, kp ~50, damping ratio ~0.95):

- ``command(q, qd, tau_ff)`` sets the arm's position targets ``q`` (rad) and a joint torque
  feed-forward applied through ``qfrc_applied``: ``tau_ff`` when given, else gravity
  compensation ``robot.gravity(q)`` (the targets alone sag ~7 mm at the TCP) unless the MJCF
  compensates gravity itself (``gravcomp`` on the arm's bodies, as the PiPER's and the
  OpenArm's, whose firmware holds the arm up: compensating twice lifts the TCP ~1 cm above
  its command), plus the velocity
  feed-forward ``kv * qd`` that turns the actuators' damping ``-kv * qdot`` into damping
  toward the commanded velocity. The feed-forward is clipped to each actuator's force range.
- ``set_gripper(f)``: finger target ``closed_m + f * (open_m - closed_m)`` (m), 1 = open.
- ``hold()`` keeps the measured position (velocity 0, gravity compensated).
- ``estop()``: zero stiffness + damping, then disabled: from then on the position targets
  follow the measured joints at every physics step (so the actuators exert only their damping
  ``-kv * qdot``) and the feed-forward is off: the arm sinks, damped, under gravity. Commands are
  refused until ``enable()`` re-arms from the measured pose.

States: created -> connect() -> connected -> enable() -> enabled <-> estopped; close() ends.
Until enabled the simulated arm is braked: position-held at its pose at reset, gravity
compensated (``connect`` reads only and never moves it).

Threads: the physics is stepped only on the control thread. :meth:`snapshot` copies the state
under the same lock, so any thread may call it; the render thread loads that copy into its
own ``MjData`` (:meth:`vote_ctrl.sim.scene.SimScene.load_snapshot`).

Units: rad, rad/s, N.m; gripper opening reported as the open fraction in [0, 1].
"""

from __future__ import annotations

import math
import threading
from typing import Literal

import mujoco
import numpy as np
import numpy.typing as npt

from vote_ctrl.drivers.base import JointState
from vote_ctrl.sim.scene import SimScene, SimSnapshot
from vote_ctrl.sim.tasks import Episode
from vote_ctrl.timing.clock import Clock

FloatArray = npt.NDArray[np.float64]
DriverMode = Literal["created", "connected", "enabled", "estopped", "closed"]
# A clock time a hair below a timestep boundary still reaches it (float round-off).
_STEP_EPS = 1e-9


class DriverStateError(RuntimeError):
    """A driver call that the driver's state does not allow (e.g. command before enable)."""


class MujocoDriver:
    """The simulated arm of a :class:`~vote_ctrl.sim.scene.SimScene`, stepped to ``clock``.

    Args:
        scene: the compiled scene (robot + task bodies); its model is shared and never
            modified here. The physics timestep is the model's (``build_scene(timestep_s=)``).
        clock: the shared clock; the physics follows ``clock.now()``.
        episode: initial object poses (None: the cubes stay parked off the workspace).
        q0: initial arm joints (rad), default the robot's home pose.
        finger0_m: initial left finger position (m), default open.
        gravity_compensation: add ``robot.gravity(q)`` when ``command`` gets no ``tau_ff``
            (and in the braked and held states); None (default): only when no arm body of
            the model has ``gravcomp`` (the model does not compensate gravity itself).
        velocity_feedforward: add ``kv * qd`` from ``command``'s ``qd``.
    """

    def __init__(
        self,
        scene: SimScene,
        clock: Clock,
        *,
        episode: Episode | None = None,
        q0: npt.ArrayLike | None = None,
        finger0_m: float | None = None,
        gravity_compensation: bool | None = None,
        velocity_feedforward: bool = True,
    ) -> None:
        self.scene = scene
        self.robot = scene.robot
        self.model = scene.model
        self.clock = clock
        if gravity_compensation is None:
            arm_bodies = scene.model.dof_bodyid[scene.arm_dof_adr]
            gravity_compensation = not bool((scene.model.body_gravcomp[arm_bodies] > 0).any())
        self.gravity_compensation = gravity_compensation
        self.velocity_feedforward = velocity_feedforward
        self.data = scene.new_data()
        """The driver's MjData: read it on the control thread only (use snapshot elsewhere)."""
        self.timestep_s = float(self.model.opt.timestep)
        m = self.model
        self._arm_qpos = scene.arm_qpos_adr
        self._arm_dof = scene.arm_dof_adr
        self._arm_act = scene.arm_actuator_ids
        self._grip_act = scene.gripper_actuator_id
        self._finger_qpos = int(scene.finger_qpos_adr[0])
        self._kv = np.array(-m.actuator_biasprm[self._arm_act, 2], dtype=np.float64)
        self._force_lo = np.array(m.actuator_forcerange[self._arm_act, 0], dtype=np.float64)
        self._force_hi = np.array(m.actuator_forcerange[self._arm_act, 1], dtype=np.float64)
        limited = m.actuator_forcelimited[self._arm_act].astype(bool)
        self._force_lo[~limited] = -np.inf
        self._force_hi[~limited] = np.inf
        self._gripper = self.robot.gripper
        # Its own Pinocchio workspace: robot.kinematics may be in use on another thread.
        self._kinematics = self.robot.new_kinematics()
        self._n = self.robot.n_joints
        self._ff = np.zeros(self._n)
        self._zeros = np.zeros(self._n, dtype=np.int64)
        self._lock = threading.Lock()
        self._mode: DriverMode = "created"
        self._t0_s = 0.0
        self._steps = 0
        self.reset(episode, q0=q0, finger0_m=finger0_m)

    # Life cycle ------------------------------------------------------------------------------

    @property
    def mode(self) -> DriverMode:
        """created, connected, enabled, estopped or closed."""
        return self._mode

    @property
    def t0_s(self) -> float:
        """Clock time of physics time 0 (set by connect)."""
        return self._t0_s

    def reset(
        self,
        episode: Episode | None = None,
        *,
        q0: npt.ArrayLike | None = None,
        finger0_m: float | None = None,
    ) -> None:
        """Put the simulation at the start of an episode (braked); connect() again after."""
        with self._lock:
            self.scene.reset(self.data, episode, q=q0, finger_m=finger0_m)
            self._steps = 0
            self._mode = "created"
            self._set_feedforward(self.data.qpos[self._arm_qpos], None, None)

    def connect(self) -> JointState:
        """Pin physics time 0 to ``clock.now()`` and read the state; never moves the arm."""
        with self._lock:
            if self._mode == "closed":
                raise DriverStateError("connect() after close(): make a new driver")
            self._t0_s = self.clock.now() - self._steps * self.timestep_s
            if self._mode == "created":
                self._mode = "connected"
            return self._state()

    def enable(self) -> None:
        """Energize, holding the measured pose (also re-arms after an e-stop)."""
        with self._lock:
            self._require("enable", ("connected", "enabled", "estopped"))
            self._advance()
            self._hold_here()
            self._mode = "enabled"

    def close(self) -> None:
        """Release the driver; later calls other than snapshot() raise."""
        with self._lock:
            self._mode = "closed"

    # Reading ---------------------------------------------------------------------------------

    def read(self) -> JointState:
        """Advance the physics to the clock, then measure the arm.

        ``tau`` is the actuator torque plus the applied feed-forward (N.m); ``gripper`` is the
        open fraction of the left finger in [0, 1].
        """
        with self._lock:
            self._require("read", ("connected", "enabled", "estopped"))
            self._advance()
            return self._state()

    def snapshot(self) -> SimSnapshot:
        """A copy of the full simulator state (any thread; does not step the physics)."""
        with self._lock:
            return self.scene.snapshot(self.data, self._t0_s + self._steps * self.timestep_s)

    @property
    def physics_time_s(self) -> float:
        """Physics time of the current state (s since reset)."""
        return self._steps * self.timestep_s

    # Commanding ------------------------------------------------------------------------------

    def command(self, q: np.ndarray, qd: np.ndarray, tau_ff: np.ndarray | None = None) -> None:
        """New arm setpoint: position targets ``q`` (rad), velocity ``qd`` (rad/s), optional
        torque feed-forward ``tau_ff`` (N.m; replaces gravity compensation when given)."""
        q_arr = self._vector("q", q)
        qd_arr = self._vector("qd", qd)
        tau_arr = None if tau_ff is None else self._vector("tau_ff", tau_ff)
        with self._lock:
            self._require("command", ("enabled",))
            self._advance()
            self.data.ctrl[self._arm_act] = q_arr
            self._set_feedforward(q_arr, qd_arr, tau_arr)

    def set_gripper(self, open_fraction: float) -> None:
        """Finger target for an open fraction in [0, 1] (clamped; 1 = open)."""
        f = float(open_fraction)
        if not math.isfinite(f):
            raise ValueError(f"open_fraction must be finite, got {open_fraction}")
        with self._lock:
            self._require("set_gripper", ("enabled",))
            self._advance()
            self.data.ctrl[self._grip_act] = self._gripper.finger_target_m(f)

    def hold(self) -> None:
        """Keep the measured position (velocity 0). After an e-stop it stays e-stopped."""
        with self._lock:
            self._require("hold", ("connected", "enabled", "estopped"))
            self._advance()
            if self._mode != "estopped":
                self._hold_here()

    def estop(self) -> None:
        """Zero stiffness + damping, then disabled (see the module docstring)."""
        with self._lock:
            self._require("estop", ("connected", "enabled", "estopped"))
            self._advance()
            self._mode = "estopped"
            self.data.qfrc_applied[self._arm_dof] = 0.0
            self._limp()

    # Internals (called with the lock held) ---------------------------------------------------

    def _require(self, call: str, allowed: tuple[DriverMode, ...]) -> None:
        if self._mode not in allowed:
            hint = {
                "created": "call connect() first",
                "connected": "call enable() first",
                "estopped": "the arm is e-stopped: enable() re-arms it",
                "closed": "the driver is closed",
            }.get(self._mode, "")
            raise DriverStateError(f"{call}() in state {self._mode!r}: {hint}")

    def _vector(self, name: str, value: npt.ArrayLike) -> FloatArray:
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (self._n,):
            raise ValueError(f"{name} must have shape ({self._n},), got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
        return arr

    def _set_feedforward(
        self, q: FloatArray, qd: FloatArray | None, tau_ff: FloatArray | None
    ) -> None:
        ff = self._ff
        if tau_ff is not None:
            ff[:] = tau_ff
        elif self.gravity_compensation:
            ff[:] = self._kinematics.gravity(q)
        else:
            ff[:] = 0.0
        if qd is not None and self.velocity_feedforward:
            ff += self._kv * qd
        np.clip(ff, self._force_lo, self._force_hi, out=ff)
        self.data.qfrc_applied[self._arm_dof] = ff

    def _hold_here(self) -> None:
        q = np.array(self.data.qpos[self._arm_qpos])
        self.data.ctrl[self._arm_act] = q
        self._set_feedforward(q, None, None)

    def _limp(self) -> None:
        """Targets = measured positions: the actuators exert only their damping."""
        d = self.data
        d.ctrl[self._arm_act] = d.qpos[self._arm_qpos]
        d.ctrl[self._grip_act] = d.qpos[self._finger_qpos]

    def _advance(self) -> None:
        """Step the physics until it reaches the clock (whole timesteps)."""
        target = math.floor((self.clock.now() - self._t0_s) / self.timestep_s + _STEP_EPS)
        n = target - self._steps
        if n <= 0:
            return
        if self._mode == "estopped":
            for _ in range(n):
                self._limp()
                mujoco.mj_step(self.model, self.data)
        else:
            mujoco.mj_step(self.model, self.data, n)
        self._steps = target

    def _state(self) -> JointState:
        d = self.data
        opening = self._gripper.open_fraction(float(d.qpos[self._finger_qpos]))
        return JointState(
            t_s=self._t0_s + self._steps * self.timestep_s,
            q=np.array(d.qpos[self._arm_qpos]),
            qd=np.array(d.qvel[self._arm_dof]),
            tau=np.array(d.actuator_force[self._arm_act]) + d.qfrc_applied[self._arm_dof],
            gripper=opening,
            faults=self._zeros.copy(),
        )
