"""The emulated arm's body: MuJoCo physics of the robot's own MJCF, stepped to the wall clock.

The firmware emulators (:mod:`vote_ctrl.emulate.damiao`, :mod:`vote_ctrl.emulate.piper`) set
what each joint's motor does; :class:`ArmPhysics` integrates it in a thread of its own, whole
timesteps, so that physics time follows ``time.monotonic()`` from :meth:`start`.

What a joint's motor can do (arm joints, joint frame; the firmware converts from the motor's
frame with the motor's direction and zero offset):

- ``mit(kp, kd, p_des, v_des, t_ff, t_max)``: the MIT law in the motor,
  ``tau = kp (p_des - q) + kd (v_des - qd) + t_ff`` limited to ``+-t_max``. The stiffness and
  damping go through the joint's MuJoCo position actuator (``gain = kp``, ``bias = -kp q -
  kd qd``, integrated implicitly by ``implicitfast``: stiff gains stay stable at a 2 ms step);
  the rest (``kd v_des + t_ff``) through ``qfrc_applied``. When the explicit total exceeds
  ``t_max`` the joint gets the saturated torque alone for that step (a constant torque, as the
  motor's current limit gives).
- ``position(p_des)``: the arm's own servo (PiPER's joint mode): the MJCF's position actuator
  with its own gains, plus gravity and Coriolis compensation from MuJoCo (``qfrc_bias``), as a
  firmware with a dynamic model does.
- ``limp()``: no torque at all (a disabled motor; the arm falls under gravity).
- ``lock(locked)``: a collision the arm cannot push through (fault injection): the joint stays
  where it is whatever the motor does.

The gripper is driven kinematically: ``set_finger(m)`` is the finger actuator's target (m).

Threads: :meth:`step_to` runs on the physics thread; every other method takes the same lock.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from vote_ctrl.sim.scene import SimScene, SimSnapshot
from vote_ctrl.sim.tasks import Episode

FloatArray = npt.NDArray[np.float64]


@dataclass
class JointCommand:
    """What one arm joint's motor applies (joint frame; rad, rad/s, N.m)."""

    mode: str = "limp"  # limp | mit | position
    kp: float = 0.0
    kd: float = 0.0
    p_des: float = 0.0
    v_des: float = 0.0
    t_ff: float = 0.0
    t_max: float = np.inf


class ArmPhysics:
    """The robot in ``scene`` (with the task's objects when the scene has them).

    Args:
        scene: a scene compiled for the emulator alone (its model's actuator gains are
            rewritten per step for the MIT law: never share it with a renderer that reads
            gains, nor with a MujocoDriver).
        episode: initial object poses (None: cubes parked).
        q0: initial arm joints (rad), default the robot's ``sleep`` pose (an arm at rest).
    """

    def __init__(
        self, scene: SimScene, *, episode: Episode | None = None, q0: npt.ArrayLike | None = None
    ) -> None:
        self.scene = scene
        self.model = scene.model
        self.robot = scene.robot
        self.n = self.robot.n_joints
        self.data = scene.new_data()
        q_start = self.robot.description.pose("sleep") if q0 is None else np.asarray(q0)
        scene.reset(self.data, episode, q=q_start)
        self.timestep_s = float(self.model.opt.timestep)
        m = self.model
        self._act = np.asarray(scene.arm_actuator_ids)
        self._qadr = np.asarray(scene.arm_qpos_adr)
        self._dadr = np.asarray(scene.arm_dof_adr)
        self._grip_act = scene.gripper_actuator_id
        self._finger_qadr = int(scene.finger_qpos_adr[0])
        self._native_gain = m.actuator_gainprm[self._act, 0].copy()
        self._native_bias = m.actuator_biasprm[self._act, :3].copy()
        # The MIT law's actuator must not be clipped by the MJCF's position-servo ctrl range.
        m.actuator_ctrllimited[self._act] = 0
        m.actuator_forcelimited[self._act] = 0
        # A motor does not know gravity: the model's gravity compensation (an idealization for
        # position-servoed simulation) is off; the driver's feed-forward (Damiao) or the
        # firmware's own model (PiPER, qfrc_bias) must hold the arm up.
        m.body_gravcomp[:] = 0.0
        self.commands = [JointCommand() for _ in range(self.n)]
        self._locked: dict[int, float] = {}
        self._lock = threading.Lock()
        self._steps = 0
        self._t0 = 0.0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.data.ctrl[self._grip_act] = self.data.qpos[self._finger_qadr]
        self._apply()
        mujoco.mj_forward(m, self.data)

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start the physics thread (physics time 0 = now)."""
        self._t0 = time.monotonic() - self._steps * self.timestep_s
        self._thread = threading.Thread(target=self._run, name="emulator-physics", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the physics thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.step_to(time.monotonic() - self._t0)
            next_t = self._t0 + (self._steps + 1) * self.timestep_s
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    @property
    def time_s(self) -> float:
        """Physics time, s since start."""
        return self._steps * self.timestep_s

    def step_to(self, t_s: float, max_steps: int = 50) -> int:
        """Step whole timesteps until physics time reaches ``t_s`` (at most ``max_steps``: a
        stalled process catches up gradually instead of freezing); the number stepped."""
        done = 0
        while (self._steps + 1) * self.timestep_s <= t_s + 1e-9 and done < max_steps:
            with self._lock:
                self._apply()
                mujoco.mj_step(self.model, self.data)
                for j, q_lock in self._locked.items():
                    self.data.qpos[self._qadr[j]] = q_lock
                    self.data.qvel[self._dadr[j]] = 0.0
                self._steps += 1
            done += 1
        return done

    # -- what the motors do -------------------------------------------------------------------

    def set_command(self, j: int, cmd: JointCommand) -> None:
        """Joint ``j``'s motor applies ``cmd`` from the next step on."""
        with self._lock:
            self.commands[j] = cmd

    def set_finger(self, finger_m: float) -> None:
        """Left-finger target (m), clamped to the gripper's range."""
        g = self.robot.gripper
        with self._lock:
            self.data.ctrl[self._grip_act] = min(max(finger_m, g.closed_m - 0.01), g.open_m)

    def lock(self, j: int, locked: bool) -> None:
        """Hold joint ``j`` where it is (a collision) or release it."""
        with self._lock:
            if locked:
                self._locked[j] = float(self.data.qpos[self._qadr[j]])
            else:
                self._locked.pop(j, None)

    def _apply(self) -> None:
        m, d = self.model, self.data
        q = d.qpos[self._qadr]
        qd = d.qvel[self._dadr]
        for j, c in enumerate(self.commands):
            a, dof = self._act[j], self._dadr[j]
            if c.mode == "position":
                m.actuator_gainprm[a, 0] = self._native_gain[j]
                m.actuator_biasprm[a, :3] = self._native_bias[j]
                d.ctrl[a] = c.p_des
                d.qfrc_applied[dof] = d.qfrc_bias[dof]
                continue
            if c.mode == "mit":
                total = c.kp * (c.p_des - q[j]) + c.kd * (c.v_des - qd[j]) + c.t_ff
                if abs(total) <= c.t_max:
                    m.actuator_gainprm[a, 0] = c.kp
                    m.actuator_biasprm[a, :3] = (0.0, -c.kp, -c.kd)
                    d.ctrl[a] = c.p_des
                    d.qfrc_applied[dof] = c.kd * c.v_des + c.t_ff
                    continue
                m.actuator_gainprm[a, 0] = 0.0
                m.actuator_biasprm[a, :3] = 0.0
                d.qfrc_applied[dof] = float(np.sign(total)) * c.t_max
                continue
            m.actuator_gainprm[a, 0] = 0.0
            m.actuator_biasprm[a, :3] = 0.0
            d.qfrc_applied[dof] = 0.0

    # -- what the sensors read ----------------------------------------------------------------

    def joints(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Arm joint positions (rad), velocities (rad/s) and motor torques (N.m) now."""
        with self._lock:
            d = self.data
            tau = d.actuator_force[self._act] + d.qfrc_applied[self._dadr]
            return d.qpos[self._qadr].copy(), d.qvel[self._dadr].copy(), tau.copy()

    def finger_m(self) -> float:
        """Left finger position (m)."""
        with self._lock:
            return float(self.data.qpos[self._finger_qadr])

    def snapshot(self) -> SimSnapshot:
        """A copy of the whole state (objects included), physics time in s."""
        with self._lock:
            return self.scene.snapshot(self.data, self.time_s)
