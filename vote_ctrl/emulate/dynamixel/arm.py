"""The servos' bodies: what each servo's table does to the physics, and what it reads back.

Frames. A servo's own angle is its joint's angle times -1 where the servo is mounted reversed
(robot.toml ``reverse``), times -1 again where its Drive Mode reverse bit is set; Present
Position = 2048 + angle x 4096 / (2 pi) + Homing Offset (ticks). Only a host that sets the
reverse bit on the reversed servos reads joint-frame positions from all of them. A shadow
(Secondary ID = its master's ID) reports its master's joint in its own frame; its master alone
drives the joint.

Drive. Per arm joint, the master servo with torque on and no hardware error drives the joint:
in Position modes (3, 4, 5) along the profile from where it is to its Goal Position
(:mod:`.profile`), as a position servo (``JointCommand(mode="position")``); in Velocity mode
by integrating Goal Velocity; in PWM and Current modes as a torque (stall torque x PWM
fraction, less the back-EMF). Otherwise the joint is limp. A tripped Bus Watchdog holds where
the trajectory was. The gripper servo moves the finger: in PWM mode the finger target leads
the measured finger by Goal PWM / 885 x :data:`FINGER_LEAD_M` each tick (the jaw stalls on
an object), in Position modes it follows the linkage position of the profile's angle.

Live values: Present Velocity (0.229 rev/min), Present Current (XM: 2.69 mA, from the joint
torque shared among the joint's servos and the torque constant stall torque / stall current)
or Present Load (XL: 0.1 % of stall torque), Present PWM, the trajectory, Moving and Moving
Status, Realtime Tick (ms), Present Input Voltage and Temperature.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from vote_ctrl.drivers.dynamixel.table import (
    CENTRE_TICK,
    CURRENT_UNIT_A,
    DRIVE_TIME_PROFILE,
    MODE_CURRENT,
    MODE_PWM,
    MODE_VELOCITY,
    PWM_MAX,
    RAD_PER_TICK,
    VELOCITY_UNIT_RAD_S,
)
from vote_ctrl.emulate.dynamixel.profile import Profile
from vote_ctrl.emulate.dynamixel.servo import POSITION_MODES, Servo
from vote_ctrl.emulate.physics import ArmPhysics, JointCommand
from vote_ctrl.robot.servos import ServosSpec

STALL_CURRENT_A = {"XM430-W350": 2.3, "XL430-W250": 1.3}
"""Stall current at 12 V (datasheets), A: torque constant = stall torque / this."""
FINGER_LEAD_M = 0.02
"""How far the finger target leads the finger at full Goal PWM, m: through the finger
actuator's 200 N/m that is 4 N at full PWM (1.6 N at the Interbotix 350), the squeeze the
simulated position gripper gives a cube (its target 9 mm past the faces)."""
IN_POSITION_TICKS = 20
"""Moving Status in-position: the present position this close to the goal, ticks."""
FOLLOWING_ERROR_TICKS = 200
"""Moving Status following error: the position this far behind the trajectory, ticks."""
NOMINAL_VOLTAGE = 120
"""Present Input Voltage without a fault, 0.1 V."""
NOMINAL_TEMPERATURE = 35
"""Present Temperature without a fault, deg C."""


@dataclass
class _Drive:
    """One driving servo's state: the last motion it was told and its trajectory."""

    seq: int = -1
    profile: Profile = field(default_factory=lambda: Profile.hold(0.0, 0.0))
    command: str = ""
    """What the physics was last told ("limp", "position", "torque", ...)."""
    p_cmd: float = 0.0


class DxlArm:
    """The servos ``servos`` (power-up order of ``spec``) on ``physics``.

    Not thread-safe: the emulator calls :meth:`tick` and :meth:`refresh` under its lock.
    """

    def __init__(self, physics: ArmPhysics, spec: ServosSpec, servos: Sequence[Servo]) -> None:
        self.physics = physics
        self.linkage = spec.gripper
        self.servos = tuple(servos)
        by_id = {s.spec.dxl_id: s for s in servos}
        self.masters = tuple(by_id[s.dxl_id] for s in spec.arm)
        """One master per arm joint, joint order."""
        grip = spec.gripper_servo
        self.gripper = by_id[grip.dxl_id] if grip is not None else None
        self._master_of = {
            sp.dxl_id: by_id[sp.shadow_of if sp.shadow_of is not None else sp.dxl_id]
            for sp in spec.servos
        }
        self._share = {
            j: sum(1 for s in spec.servos if s.joint_index == j) for j in range(physics.n)
        }
        self._drive = {s.spec.dxl_id: _Drive() for s in (*self.masters, self.gripper) if s}
        self.frozen: set[int] = set()
        """Power-up IDs whose feedback no longer changes (a stuck encoder)."""
        self._t0 = time.monotonic()
        self._live_phys_t = -1.0
        self._grip_theta = self._theta(physics.finger_m())
        self._grip_t = physics.time_s
        self._grip_rate = 0.0

    # -- frames -----------------------------------------------------------------------------

    def _theta(self, finger_m: float) -> float:
        return self.linkage.theta_rad(finger_m)

    @staticmethod
    def _goal_angle(s: Servo) -> float:
        """The servo's Goal Position as its joint's angle (rad; the gripper: linkage angle)."""
        ticks = s.read("goal_position") - s.read("homing_offset") - CENTRE_TICK
        return ticks * RAD_PER_TICK * s.drive_sign * s.mount_sign

    # -- drive --------------------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Run every driving servo's profile to ``now_s`` (monotonic s) and command the
        physics."""
        q, qd, _ = self.physics.joints()
        for j, s in enumerate(self.masters):
            self._drive_joint(j, s, float(q[j]), float(qd[j]), now_s)
        if self.gripper is not None:
            self._drive_gripper(self.gripper, now_s)

    def _restart(self, s: Servo, d: _Drive, here: float, now_s: float) -> None:
        """A new motion: the profile from where the trajectory is to the goal."""
        d.seq = s.goal_seq
        if s.watchdog_tripped:
            d.profile = Profile.hold(here, now_s)
            return
        time_based = bool(s.read("drive_mode") & DRIVE_TIME_PROFILE)
        d.profile = Profile.from_registers(
            here,
            self._goal_angle(s),
            now_s,
            s.read("profile_velocity"),
            s.read("profile_acceleration"),
            time_based,
        )

    def _drive_joint(self, j: int, s: Servo, q: float, qd: float, now_s: float) -> None:
        d = self._drive[s.spec.dxl_id]
        sign = s.drive_sign * s.mount_sign
        if not s.torque_on or s.hardware_error:
            d.profile = Profile.hold(q, now_s)
            d.p_cmd = q
            if d.command != "limp":
                self.physics.set_command(j, JointCommand(mode="limp"))
                d.command = "limp"
            d.seq = -1
            return
        mode = s.mode
        if mode in POSITION_MODES:
            if d.seq != s.goal_seq:
                here = d.profile.at(now_s)[0] if d.command == "position" else q
                self._restart(s, d, here, now_s)
            p, _ = d.profile.at(now_s)
            self.physics.set_command(j, JointCommand(mode="position", p_des=p))
            d.command = "position"
            return
        n = self._share[j]
        stall = s.model.stall_torque_nm * n
        if mode == MODE_VELOCITY:
            if d.command != "velocity":
                d.p_cmd = q
                d.profile = Profile.hold(q, now_s)
            v = 0.0 if s.watchdog_tripped else s.read("goal_velocity") * VELOCITY_UNIT_RAD_S * sign
            dt = max(0.0, now_s - d.profile.t0)
            d.p_cmd = min(max(d.p_cmd + v * dt, q - 0.2), q + 0.2)
            d.profile = Profile.hold(d.p_cmd, now_s)
            self.physics.set_command(j, JointCommand(mode="position", p_des=d.p_cmd))
            d.command = "velocity"
            return
        if mode == MODE_PWM:
            u = s.read("goal_pwm") / PWM_MAX
        elif mode == MODE_CURRENT:
            kt = s.model.stall_torque_nm / STALL_CURRENT_A[s.model.name]
            u = s.read("goal_current") * CURRENT_UNIT_A * kt / s.model.stall_torque_nm
        else:
            u = 0.0
        if s.watchdog_tripped:
            u = 0.0
        kd = stall / s.model.no_load_rad_s
        cmd = JointCommand(mode="mit", kd=kd, t_ff=stall * u * sign, t_max=stall)
        self.physics.set_command(j, cmd)
        d.profile = Profile.hold(q, now_s)
        d.command = "torque"

    def _drive_gripper(self, s: Servo, now_s: float) -> None:
        d = self._drive[s.spec.dxl_id]
        finger = self.physics.finger_m()
        if not s.torque_on or s.hardware_error:
            if d.command != "limp":
                self.physics.set_finger(finger)
                d.command = "limp"
            d.seq = -1
            return
        if s.mode == MODE_PWM:
            u = 0.0 if s.watchdog_tripped else s.read("goal_pwm") / PWM_MAX
            self.physics.set_finger(finger + u * s.drive_sign * s.mount_sign * FINGER_LEAD_M)
            d.command = "pwm"
            return
        if s.mode in POSITION_MODES:
            if d.seq != s.goal_seq:
                here = d.profile.at(now_s)[0] if d.command == "position" else self._theta(finger)
                self._restart(s, d, here, now_s)
            theta, _ = d.profile.at(now_s)
            self.physics.set_finger(self.linkage.finger_m(theta))
            d.command = "position"
            return
        if d.command != "hold":  # modes a gripper does not use: hold where it is
            self.physics.set_finger(finger)
            d.command = "hold"

    def stick(self, dxl_id: int) -> None:
        """Lock the joint of servo ``dxl_id`` (power-up ID) where it is (a collision)."""
        s = self._master_of[dxl_id]
        if s is self.gripper:
            self.physics.set_finger(self.physics.finger_m())
            return
        self.physics.lock(s.spec.joint_index, True)

    # -- live values --------------------------------------------------------------------------

    def refresh_changed(self, now_s: float) -> None:
        """Before a read at ``now_s`` (monotonic s): the Realtime Tick, and the live entries
        if a write changed what they depend on (Drive Mode, Homing Offset, torque, ...)."""
        tick_ms = int((now_s - self._t0) * 1000.0) & 0x7FFF
        for s in self.servos:
            s.poke("realtime_tick", tick_ms)
        if any(s.dirty for s in self.servos):
            self.refresh(now_s, force=True)

    def refresh(self, now_s: float, *, force: bool = False) -> None:
        """Write the live entries of every servo for ``now_s`` (monotonic s; the timer calls
        it each physics step): skipped when the physics has not stepped and no table changed
        since the last time."""
        phys_t = self.physics.time_s
        if not force and phys_t == self._live_phys_t and not any(s.dirty for s in self.servos):
            return
        self._live_phys_t = phys_t
        tick_ms = int((now_s - self._t0) * 1000.0) & 0x7FFF
        q, qd, tau = self.physics.joints()
        finger = self.physics.finger_m()
        theta = self._theta(finger)
        if phys_t > self._grip_t:
            self._grip_rate = (theta - self._grip_theta) / (phys_t - self._grip_t)
            self._grip_theta, self._grip_t = theta, phys_t
        for s in self.servos:
            s.dirty = False
            s.poke("realtime_tick", tick_ms)
            if s.spec.dxl_id in self.frozen:
                continue
            master = self._master_of[s.spec.dxl_id]
            drive = self._drive.get(master.spec.dxl_id)
            if master is self.gripper:
                angle, rate = theta, self._grip_rate
                u = s.read("goal_pwm") / PWM_MAX if s.torque_on and s.mode == MODE_PWM else 0.0
                torque = u * s.model.stall_torque_nm * (1.0 - min(1.0, abs(rate) / 6.0))
            else:
                j = s.spec.joint_index
                angle, rate = float(q[j]), float(qd[j])
                torque = float(tau[j]) / self._share[j]
            self._write_live(s, angle, rate, torque, drive, now_s)

    def _write_live(
        self, s: Servo, angle: float, rate: float, torque: float, drive: _Drive | None, now_s: float
    ) -> None:
        sign = s.drive_sign * s.mount_sign
        homing = s.read("homing_offset")
        position = round(CENTRE_TICK + sign * angle / RAD_PER_TICK) + homing
        s.poke("present_position", position)
        velocity = round(sign * rate / VELOCITY_UNIT_RAD_S)
        s.poke("present_velocity", velocity)
        m = s.model
        if m.has_current:
            kt = m.stall_torque_nm / STALL_CURRENT_A[m.name]
            limit = s.read("current_limit")
            current = sign * torque / kt / CURRENT_UNIT_A
            s.poke("present_current", round(min(max(current, -limit), limit)))
        else:
            load = sign * torque / m.stall_torque_nm * 1000.0
            s.poke("present_current", round(min(max(load, -1000.0), 1000.0)))
        pwm = PWM_MAX * (sign * torque / m.stall_torque_nm + sign * rate / m.no_load_rad_s)
        pwm_limit = s.read("pwm_limit")
        s.poke("present_pwm", round(min(max(pwm, -pwm_limit), pwm_limit)))
        if drive is not None and drive.command in ("position", "velocity"):
            p_traj, v_traj = drive.profile.at(now_s)
            running = drive.profile.running(now_s)
        else:
            p_traj, v_traj, running = angle, rate, False
        traj = round(CENTRE_TICK + sign * p_traj / RAD_PER_TICK) + homing
        s.poke("position_trajectory", traj)
        s.poke("velocity_trajectory", round(sign * v_traj / VELOCITY_UNIT_RAD_S))
        moving = running or abs(velocity) > s.read("moving_threshold")
        s.poke("moving", int(moving))
        status = 0
        if s.torque_on and abs(s.read("goal_position") - position) <= IN_POSITION_TICKS:
            status |= 0x01
        if running:
            status |= 0x02
        if s.torque_on and abs(traj - position) > FOLLOWING_ERROR_TICKS:
            status |= 0x08
        s.poke("moving_status", status)
        s.poke(
            "present_input_voltage", s.sensor_faults.get("present_input_voltage", NOMINAL_VOLTAGE)
        )
        s.poke(
            "present_temperature", s.sensor_faults.get("present_temperature", NOMINAL_TEMPERATURE)
        )
