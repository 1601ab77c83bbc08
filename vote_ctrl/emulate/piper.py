"""AgileX PiPER controller firmware (protocol v2, classic layouts, firmware "S-V1.6-3").

Behaviour emulated (docs/can-protocols.md, 'PiPER frames, host to arm', 'PiPER feedback
layouts' and 'PiPER behaviour and rates'):

- **No per-command answer.** The arm publishes its feedback on its own: 0x2A1 status,
  0x2A5-0x2A7 joint angles, 0x2A8 gripper and 0x251-0x256 per-joint speed/current every
  :data:`HIGH_PERIOD_S` (200 Hz), 0x261-0x266 per-joint voltage/temperatures/status every
  :data:`LOW_PERIOD_S` (40 Hz) (rates: the consistent inference of docs/can-protocols.md,
  'PiPER behaviour and rates', not a spec).
  The only answer to a host frame is the firmware text to a 0x4AF query.
- **Start-up**: standby (control mode 0), every joint unpowered (limp: the arm rests).
- **0x471** ``[7|0xFF, 02]`` enables the six joints after :data:`ENABLE_DELAY_S` (``[n, 02]``,
  n = 1..6, that joint alone); an enabled joint holds the position it had when it came on with
  the arm's own servo (physics ``position`` mode: the MJCF position actuator plus gravity
  compensation). ``[.., 01]`` cuts power at once (limp; the arm falls if unsupported; 7 and
  0xFF also disable the gripper). A joint with an error does not enable until a reset.
- **0x151** sets the control mode (0x01 CAN command), move mode (0x01 joint) and speed percent.
  Joint targets 0x155-0x157 count only in CAN mode + joint move mode, not e-stopped; a target
  outside the firmware's joint limits (:data:`JOINT_LIMITS_DEG`) sets that joint's angle-over-
  limit bit (0x2A1 B6) and arm status TARGET_OVER_LIMIT and is not applied; the bit stays until
  a valid target for that joint arrives or a reset. An enabled joint's internal setpoint moves
  toward its target at ``speed_pct`` % of :data:`MAX_JOINT_SPEED_RAD_S` (rate limit in
  :meth:`PiperArm.tick`, 1 kHz). No command watchdog: the last target is held forever.
- **0x159** gripper: status 0x01/0x03 enables, 0x00/0x02 disables (the jaw stays where it is);
  while enabled the finger target is ``stroke / 2`` (the stroke is the total jaw opening).
- **0x150** ``01`` quick stop: arm status ESTOP; every powered joint is damped (physics
  ``mit`` with kp = 0, kd = :data:`ESTOP_KD` per joint, no gravity compensation: the arm sinks
  slowly);
  targets and gripper commands are ignored, enables too. ``02`` reset: errors and over-limit
  bits cleared, e-stop left, status normal, standby, every joint and the gripper unpowered
  until enabled again.
- **Faults** (:mod:`vote_ctrl.emulate.faults`): ``overtemp:n`` / ``overcurrent:n`` set joint
  n's motor over-temperature (bit 1) / over-current (bit 2) in its low-speed status byte, the
  arm status JOINT_STATUS_ERROR (9; not 0x0E/0x0F, which are the controller's and the brake
  resistor's over-temperatures) and cut that joint's drive (limp); over-temperature also
  shows :data:`HOT_C` in the temperature fields. ``freeze:n``: joint n's reported angle, speed
  and current stop changing (a stuck encoder). ``silent:n``: the emulator drops joint n's
  0x251/0x261 frames; here the joint's communication-error bit (0x2A1 B7) is set and the arm
  status reads JOINT_COMM_ERROR while the fault is active.

Frames and units: joint angles on the wire are the motor's (``MotorSpec.to_motor`` of the
joint's; PiPER's direction is +1 and offset 0); rad, rad/s, N.m, m on this API. The current in
0x251-0x256 is ``tau / k`` with ``k`` the vendor SDK's current->torque factor
(:data:`~vote_ctrl.drivers.can.piper.EFFORT_PER_AMP_J1_J3` 1.18125 N.m/A for J1-J3,
:data:`~vote_ctrl.drivers.can.piper.EFFORT_PER_AMP_J4_J6` 0.95844 N.m/A for J4-J6), so a
host using the SDK's conversion reads back the physics torque. The position field of
0x251-0x256 (unit undocumented) carries the motor angle in 0.001 rad.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from vote_ctrl.drivers.can import piper as pp
from vote_ctrl.drivers.can.frames import Frame, Garbage
from vote_ctrl.emulate.faults import FaultPlan
from vote_ctrl.emulate.physics import ArmPhysics, JointCommand
from vote_ctrl.robot.motors import MotorSpec

FIRMWARE_TEXT = "S-V1.6-3"
"""What the emulated controller answers to a 0x4AF query (a classic-layout firmware)."""
HIGH_PERIOD_S = 0.005
"""Period of 0x2A1, 0x2A5-0x2A8 and 0x251-0x256, s (200 Hz)."""
LOW_PERIOD_S = 0.025
"""Period of 0x261-0x266, s (40 Hz)."""
ENABLE_DELAY_S = 0.03
"""From the enable frame to a powered, holding joint (brake release, driver start), s."""
MAX_JOINT_SPEED_RAD_S = 3.0
"""Joint speed of the internal setpoint at 100 %, rad/s (the 0x474 maximum)."""
ESTOP_KD: tuple[float, ...] = (10.0, 10.0, 10.0, 2.0, 2.0, 2.0)
"""Damping of each powered joint J1..J6 after a quick stop, N.m.s/rad. The arm sinks at
``gravity torque / kd``: J2/J3 carry up to ~5.6/4.7 N.m (arm stretched), so kd 10 keeps them
under ~0.6 rad/s; the wrist joints carry < 1 N.m, so kd 2 gives < 0.5 rad/s."""
JOINT_LIMITS_DEG = pp.FIRMWARE_LIMITS_DEG
"""The firmware's joint limits J1..J6 (degrees, docs/can-protocols.md, 'PiPER joint limits'),
the same as robot.toml's."""
BUS_VOLTAGE_V = 24.0
DRIVER_TEMP_C = 38
MOTOR_TEMP_C = 35
HOT_C = 95
"""Temperatures reported by a joint with an injected over-temperature, C."""
IDLE_BUS_CURRENT_A = 0.08
"""Bus current of a powered joint at rest, A."""
REACHED_RAD = math.radians(0.5)
"""0x2A1 B4 motion status reads "reached" (0) when every joint is this close to its target."""
ERR_MOTOR_OVER_TEMP = 0xB
"""inject_error code: motor over-temperature (the emulator's fault code, Damiao's numbering)."""
ERR_OVER_CURRENT = 0xA
"""inject_error code: over-current."""

_BIT_OVER_TEMP = 1 << 1
_BIT_OVER_CURRENT = 1 << 2
_BIT_ENABLED = 1 << 6
_GRIPPER_ENABLE_CODES = (pp.GRIPPER_ENABLE, pp.GRIPPER_ENABLE_CLEAR_ERROR)


@dataclass
class PiperJoint:
    """One joint driver's state inside the controller.

    Attributes:
        spec: the motor (number 1..6, direction, zero offset).
        index: arm joint index (0..5) in the physics.
        powered: the driver is energized (bit 6 of its status byte).
        enable_at: wall time (s) when a pending enable takes effect (None: none pending).
        target: the last accepted joint target, rad (joint frame).
        setpoint: the rate-limited setpoint the joint servo follows, rad.
        error_bits: fault bits of the status byte (bit 1 over-temp, bit 2 over-current).
        over_limit: the last target for this joint was outside the limits.
        frozen: (q, qd, tau) the feedback is stuck at (None: live).
    """

    spec: MotorSpec
    index: int
    powered: bool = False
    enable_at: float | None = None
    target: float = 0.0
    setpoint: float = 0.0
    error_bits: int = 0
    over_limit: bool = False
    frozen: tuple[float, float, float] | None = None


class PiperArm:
    """The PiPER controller with its six joint drivers and the gripper, on :class:`ArmPhysics`.

    Args:
        physics: the arm's body.
        joints: the six arm motors in joint order (motor numbers 1..6).
        faults: the emulator's fault plan (``silent`` faults show in the status frame).
        clock: the emulator's time (s since its start, the faults' time base); default:
            seconds since this firmware was created (the emulator creates it at its start).
    """

    def __init__(
        self,
        physics: ArmPhysics,
        joints: tuple[MotorSpec, ...],
        *,
        faults: FaultPlan,
        clock: Callable[[], float] | None = None,
    ) -> None:
        if len(joints) != pp.N_JOINTS:
            raise ValueError(f"PiPER has {pp.N_JOINTS} joints, got {len(joints)} motors")
        self.physics = physics
        self.faults = faults
        t0 = time.monotonic()
        self._clock = clock or (lambda: time.monotonic() - t0)
        q, _, _ = physics.joints()
        self.joints: list[PiperJoint] = []
        for j, spec in enumerate(joints):
            joint = PiperJoint(spec, j, target=float(q[j]), setpoint=float(q[j]))
            self.joints.append(joint)
        self._by_number = {jt.spec.motor_id: jt for jt in self.joints}
        self.ctrl_mode = pp.CTRL_MODE_STANDBY
        self.move_mode = pp.MOVE_P
        self.speed_pct = 0
        self.estopped = False
        self.gripper_enabled = False
        self.gripper_effort_nm = 0.0
        self.gripper_target_m = 2.0 * physics.finger_m()
        self.garbage = 0
        self.targets_received = 0
        self.targets_ignored = 0
        self._last_tick: float | None = None
        self._next_high: float | None = None
        self._next_low: float | None = None

    # -- frames in ----------------------------------------------------------------------------

    def handle(self, arbitration_id: int, data: bytes, now_s: float) -> list[Frame]:
        """React to one host frame at wall time ``now_s``; the firmware text for a 0x4AF
        query, else nothing (PiPER answers no command)."""
        frame = pp.parse_host_frame(arbitration_id, data)
        if frame is None:
            return []
        if isinstance(frame, Garbage):
            self.garbage += 1
        elif isinstance(frame, pp.FirmwareQuery):
            if frame.code == pp.FIRMWARE_QUERY_CODE:
                return list(pp.encode_firmware_reply(FIRMWARE_TEXT))
        elif isinstance(frame, pp.MotorEnable):
            self._motor_enable(frame, now_s)
        elif isinstance(frame, pp.EmergencyStop):
            if frame.action == "stop":
                self._quick_stop()
            elif frame.action == "resume":
                self._reset()
        elif isinstance(frame, pp.MotionCtrl):
            self.ctrl_mode = frame.ctrl_mode
            self.move_mode = frame.move_mode
            self.speed_pct = min(100, frame.speed_pct)
        elif isinstance(frame, pp.JointTargets):
            self._targets(frame)
        elif isinstance(frame, pp.GripperCtrl):
            self._gripper(frame)
        return []

    def _motor_enable(self, m: pp.MotorEnable, now_s: float) -> None:
        if m.motor in (7, pp.MOTOR_ALL):
            chosen = self.joints
        elif m.motor in self._by_number:
            chosen = [self._by_number[m.motor]]
        else:
            return
        if not m.enable:
            for jt in chosen:
                jt.powered = False
                jt.enable_at = None
                self.physics.set_command(jt.index, JointCommand())
            if len(chosen) > 1:
                self.gripper_enabled = False
            return
        if self.estopped:
            return  # after a quick stop the vendor requires a reset first
        for jt in chosen:
            if not jt.powered and jt.enable_at is None and not jt.error_bits:
                jt.enable_at = now_s + ENABLE_DELAY_S

    def _power_on(self, jt: PiperJoint) -> None:
        """The joint's driver comes on, holding where the joint is now."""
        q, _, _ = self.physics.joints()
        jt.powered = True
        jt.enable_at = None
        jt.target = jt.setpoint = float(q[jt.index])
        self.physics.set_command(jt.index, JointCommand(mode="position", p_des=jt.setpoint))

    def _targets_allowed(self) -> bool:
        return self.ctrl_mode == pp.CTRL_MODE_CAN and self.move_mode == pp.MOVE_J

    def _targets(self, t: pp.JointTargets) -> None:
        self.targets_received += 1
        if self.estopped or not self._targets_allowed():
            self.targets_ignored += 1
            return
        for k, q_motor in enumerate(t.q_rad):
            jt = self._by_number.get(t.first_joint + k)
            if jt is None:
                continue
            lo, hi = JOINT_LIMITS_DEG[t.first_joint + k - 1]
            mdeg = pp.rad_to_mdeg(q_motor)
            if not round(1000 * lo) <= mdeg <= round(1000 * hi):
                jt.over_limit = True
                continue
            jt.over_limit = False
            jt.target = jt.spec.to_joint(q_motor)

    def _gripper(self, g: pp.GripperCtrl) -> None:
        if self.estopped:
            return
        self.gripper_enabled = g.status_code in _GRIPPER_ENABLE_CODES
        if self.gripper_enabled:
            self.gripper_target_m = min(
                max(g.stroke_m, 0.0), 2.0 * self.physics.robot.gripper.open_m
            )
            self.gripper_effort_nm = g.effort_nm
            self.physics.set_finger(0.5 * self.gripper_target_m)

    def _quick_stop(self) -> None:
        self.estopped = True
        for jt in self.joints:
            jt.enable_at = None
            if jt.powered:
                kd = ESTOP_KD[jt.index]
                self.physics.set_command(jt.index, JointCommand(mode="mit", kp=0.0, kd=kd))

    def _reset(self) -> None:
        self.estopped = False
        self.ctrl_mode = pp.CTRL_MODE_STANDBY
        self.gripper_enabled = False
        q, _, _ = self.physics.joints()
        for jt in self.joints:
            jt.powered = False
            jt.enable_at = None
            jt.error_bits = 0
            jt.over_limit = False
            jt.target = jt.setpoint = float(q[jt.index])
            self.physics.set_command(jt.index, JointCommand())

    # -- time ---------------------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Pending enables and the setpoints' rate limit (call at ~1 kHz, wall time s)."""
        dt = 0.0 if self._last_tick is None else max(0.0, min(now_s - self._last_tick, 0.05))
        self._last_tick = now_s
        step = MAX_JOINT_SPEED_RAD_S * self.speed_pct / 100.0 * dt
        for jt in self.joints:
            if jt.enable_at is not None and now_s >= jt.enable_at:
                self._power_on(jt)
                continue
            if not jt.powered or self.estopped or jt.setpoint == jt.target:
                continue
            err = jt.target - jt.setpoint
            jt.setpoint = jt.target if abs(err) <= step else jt.setpoint + math.copysign(step, err)
            self.physics.set_command(jt.index, JointCommand(mode="position", p_des=jt.setpoint))

    def inject_error(self, motor_id: int, code: int) -> None:
        """Joint ``motor_id`` (1..6) faults: ``code`` 0xB over-temperature, 0xA over-current
        (other codes: a driver error, bit 5); its drive is cut (limp)."""
        jt = self._by_number[motor_id]
        jt.error_bits |= {
            ERR_MOTOR_OVER_TEMP: _BIT_OVER_TEMP,
            ERR_OVER_CURRENT: _BIT_OVER_CURRENT,
        }.get(code, 1 << 5)
        jt.powered = False
        jt.enable_at = None
        self.physics.set_command(jt.index, JointCommand())

    def freeze(self, motor_id: int) -> None:
        """Joint ``motor_id`` (1..6)'s reported angle, speed and current stop changing."""
        jt = self._by_number[motor_id]
        q, qd, tau = self.physics.joints()
        jt.frozen = (float(q[jt.index]), float(qd[jt.index]), float(tau[jt.index]))

    # -- frames out ---------------------------------------------------------------------------

    def periodic(self, now_s: float) -> list[Frame]:
        """The feedback due at wall time ``now_s`` (call at ~1 kHz): the 200 Hz group every
        :data:`HIGH_PERIOD_S`, the 40 Hz group every :data:`LOW_PERIOD_S`."""
        out: list[Frame] = []
        if self._next_high is None or self._next_low is None:
            self._next_high = self._next_low = now_s
        high, low = now_s >= self._next_high, now_s >= self._next_low
        if not (high or low):
            return out
        measured = self._measure()
        if high:
            self._next_high = _next_due(self._next_high, HIGH_PERIOD_S, now_s)
            out += self.high_speed_frames(measured)
        if low:
            self._next_low = _next_due(self._next_low, LOW_PERIOD_S, now_s)
            out += self.low_speed_frames(measured)
        return out

    def _measure(self) -> list[tuple[float, float, float]]:
        """(q, qd, tau) per joint in the joint frame, frozen joints at their frozen values."""
        q, qd, tau = self.physics.joints()
        return [
            jt.frozen if jt.frozen is not None else (float(q[j]), float(qd[j]), float(tau[j]))
            for j, jt in enumerate(self.joints)
        ]

    def arm_status(self, measured: list[tuple[float, float, float]]) -> pp.ArmStatus:
        """The 0x2A1 content now (``measured``: (q, qd, tau) per joint)."""
        t = self._clock()
        comm = [self.faults.on("silent", t, jt.spec.motor_id) for jt in self.joints]
        over = [jt.over_limit for jt in self.joints]
        if self.estopped:
            status = pp.ESTOP
        elif any(jt.error_bits for jt in self.joints):
            status = pp.JOINT_STATUS_ERROR
        elif any(comm):
            status = pp.JOINT_COMM_ERROR
        elif any(over):
            status = pp.TARGET_OVER_LIMIT
        else:
            status = pp.NORMAL
        reached = all(
            abs(jt.target - m[0]) < REACHED_RAD
            for jt, m in zip(self.joints, measured, strict=True)
            if jt.powered
        )
        return pp.ArmStatus(
            ctrl_mode=self.ctrl_mode,
            arm_status=int(status),
            mode_feed=self.move_mode,
            teach_status=0,
            motion_status=0 if reached else 1,
            trajectory_num=0,
            err_code=pp.err_code_from_flags(over, comm),
        )

    def high_speed_frames(self, measured: list[tuple[float, float, float]]) -> list[Frame]:
        """0x2A1, 0x2A5-0x2A7, 0x2A8, 0x251-0x256 for the measured joints."""
        out = [pp.encode_arm_status(self.arm_status(measured))]
        out += pp.encode_joint_feedback(
            [jt.spec.to_motor(m[0]) for jt, m in zip(self.joints, measured, strict=True)]
        )
        finger = self.physics.finger_m()
        gripping = self.gripper_enabled and 2.0 * finger > self.gripper_target_m + 0.002
        g_bits = _BIT_ENABLED if self.gripper_enabled else 0
        out.append(
            pp.encode_gripper_feedback(
                pp.GripperFeedback(
                    stroke_m=2.0 * finger,
                    effort_nm=self.gripper_effort_nm if gripping else 0.0,
                    status_bits=g_bits,
                )
            )
        )
        for jt, (q, qd, tau) in zip(self.joints, measured, strict=True):
            n = jt.spec.motor_id
            k = pp.EFFORT_PER_AMP_J1_J3 if n <= 3 else pp.EFFORT_PER_AMP_J4_J6
            d = jt.spec.direction
            out.append(
                pp.encode_high_speed(
                    pp.HighSpeedFeedback(
                        joint=n,
                        speed_rad_s=d * qd,
                        current_a=d * tau / k,
                        position=round(1000.0 * jt.spec.to_motor(q)),
                    )
                )
            )
        return out

    def low_speed_frames(self, measured: list[tuple[float, float, float]]) -> list[Frame]:
        """0x261-0x266: 24 V, temperatures, status bits (bit 6 powered), bus current."""
        out = []
        for jt, (_q, qd, tau) in zip(self.joints, measured, strict=True):
            hot = bool(jt.error_bits & _BIT_OVER_TEMP)
            bits = jt.error_bits | (_BIT_ENABLED if jt.powered else 0)
            amps = (IDLE_BUS_CURRENT_A + abs(tau * qd) / BUS_VOLTAGE_V) if jt.powered else 0.0
            out.append(
                pp.encode_low_speed(
                    pp.LowSpeedFeedback(
                        joint=jt.spec.motor_id,
                        voltage_v=BUS_VOLTAGE_V,
                        driver_temp_c=HOT_C if hot else DRIVER_TEMP_C,
                        motor_temp_c=HOT_C if hot else MOTOR_TEMP_C,
                        status_bits=bits,
                        bus_current_a=amps,
                    )
                )
            )
        return out


def _next_due(due: float, period: float, now: float) -> float:
    """The next deadline on the ``period`` grid after ``now`` (skips missed slots)."""
    due += period
    return due if due > now else now + period
