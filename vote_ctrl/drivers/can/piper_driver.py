"""The AgileX PiPER driver (protocol v2, joint position mode, firmware up to S-V1.8-7).

The arm runs its own joint servo: the host sends joint targets, the controller moves its
internal setpoint toward them at the commanded speed percentage and publishes its feedback on
its own (no per-command reply). Per servo tick the host sends 0x151 (CAN command mode, joint
move mode, speed 100 %) + 0x155-0x157 (six joint targets) + 0x159 (gripper); the arm publishes
0x2A1, 0x2A5-0x2A8, 0x251-0x256 at ~200 Hz and 0x261-0x266 at ~40 Hz
(:data:`FEEDBACK_FRAMES_PER_S`).

- ``connect()`` only listens and asks the firmware version (0x4AF, a read): it never sends
  0x471, 0x150, 0x151 or 0x155-0x159. Every joint's angle (0x2A5-0x2A7), fast (0x251-0x256)
  and slow (0x261-0x266) feedback, and the gripper's 0x2A8, must arrive within
  ``[can] reply_timeout_s`` ("no reply from motor 0x03 ... within 100 ms"). A firmware whose
  version does not parse, or is S-V1.8-8 or newer (other MIT code and 0x151/0x2A1 layouts),
  is refused; no answer at all while feedback flows is only warned about.
- ``enable()`` (after an e-stop it first sends the reset 0x150 ``02``, which drops power until
  the enable lands) sends 0x471 ``[07 02]`` every :data:`ENABLE_REPEAT_S` until every joint's
  0x261-0x266 status byte has bit 6 (enabled) set, within :data:`ENABLE_TIMEOUT_FACTOR` x
  ``reply_timeout_s`` (else DriverError naming the joints, and 0x471 ``[07 01]``); then
  enables the gripper at its measured stroke (0x159 status 0x01), selects CAN command + joint
  mode at 100 % (0x151) and at once sends the measured pose as the targets (the first command
  equals the measured pose).
- ``command(q, qd, tau_ff)``: 0x151 + 0x155-0x157 (+ 0x159 with the ``set_gripper`` target).
  ``qd`` and ``tau_ff`` are not sent: joint mode carries positions only (the arm's own servo
  compensates gravity). Targets are clamped into the firmware's joint limits
  (:data:`FIRMWARE_LIMITS_DEG`): the arm rests on its J2/J3 range ends, and a measured pose a
  hair past one would otherwise be refused as "target over limit".
- feedback: joint angles from 0x2A5-0x2A7 (each frame stamps its two joints), velocities and
  torques from 0x251-0x256 (current times the vendor SDK's torque factor), temperatures and
  status bits from 0x261-0x266, the gripper stroke from 0x2A8. Faults (sticky until the next
  ``enable()``): an arm status other than NORMAL in two consecutive 0x2A1 frames while enabled
  -> :data:`FAULT_ARM_STATUS` | status on the joints it concerns (those of the over-limit /
  communication-error bits of B6/B7, else all joints; a joint status error first waits
  :data:`JOINT_ERROR_WAIT_FRAMES` for the joints' own status bytes to name the joint);
  0x2A1 error bits -> the same on their joints; error bits in a joint's status byte ->
  :data:`FAULT_DRIVER_BITS` | bits; a powered-off joint while
  enabled -> FAULT_DISABLED; a joint whose reported angle stops changing while its target
  moves -> :data:`FAULT_FROZEN` (a stuck encoder, or a blocked joint).
- ``hold()``: the measured pose becomes the target, resent by the keeper at the servo rate
  (PiPER has no command watchdog; the vendor says to treat missing commands as hold).
- ``estop()``: the quick stop 0x150 ``01``, a damped stop done by the arm itself (it sinks
  slowly); the keeper resends it until 0x2A1 reads ESTOP (at most :data:`ESTOP_RESEND_S`), and
  sends nothing else.
- ``close()``: disabling (0x471 ``[07 01]``) cuts motor power at once and an unsupported arm
  FALLS. So close() never disables a holding arm directly: when enabled it first quick-stops;
  then it waits until every joint is still (the damped descent ended, the arm resting on its
  range ends or a support) for at most :data:`CLOSE_SETTLE_TIMEOUT_S`, and only then
  disables. If the arm is still moving by then it disables anyway (and says so): whatever
  height is left, the arm drops. Park the arm at its rest pose before closing.

Units: rad, rad/s, N.m, m (stroke = total jaw opening); times in the clock's seconds.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence

import numpy as np

from vote_ctrl.drivers.base import JointState
from vote_ctrl.drivers.can import piper as pp
from vote_ctrl.drivers.can.base import FAULT_DISABLED, CanDriver, DriverError, MotorFeedback
from vote_ctrl.drivers.can.frames import Frame, Garbage
from vote_ctrl.robot.motors import MotorSpec, MotorsSpec

FIRMWARE_LIMITS_DEG = pp.FIRMWARE_LIMITS_DEG
FEEDBACK_FRAMES_PER_S = 11 * 200 + 6 * 40
"""Frames the arm publishes per second: 0x2A1, 0x2A5-0x2A8, 0x251-0x256 at 200 Hz and
0x261-0x266 at 40 Hz (the emulator's rates; docs/can-protocols.md, 'PiPER behaviour and
rates', puts the real total at ~3000/s)."""
SPEED_PCT = 100
"""0x151 speed percentage: the arm's setpoint may move at its full joint speed (3 rad/s)."""
GRIPPER_EFFORT_NM = 1.0
"""Gripping effort sent with every gripper target, N.m (0..5)."""
GRIPPER_MAX_STROKE_M = 0.07
"""Largest jaw opening, m."""
ENABLE_REPEAT_S = 0.01
"""Period of the repeated enable frame, s."""
ENABLE_TIMEOUT_FACTOR = 5.0
"""enable() waits this many ``reply_timeout_s`` for every joint to report itself enabled."""
ESTOP_RESEND_S = 0.2
"""The keeper resends the quick stop until the arm reports ESTOP, at most this long, s."""
FROZEN_TARGET_RAD = 0.02
"""A joint whose target moved this far while its reported angle did not change ..."""
FROZEN_S = 0.1
"""... for this long (s) is faulted FAULT_FROZEN."""
SETTLE_RAD_S = 0.05
"""close(): every joint slower than this (rad/s) ..."""
SETTLE_S = 0.1
"""... for this long (s) counts as at rest."""
CLOSE_SETTLE_TIMEOUT_S = 3.0
"""close() waits at most this long for the arm to come to rest before disabling, s."""

JOINT_ERROR_WAIT_FRAMES = 12
"""A JOINT_STATUS_ERROR arm status waits this many 0x2A1 frames (60 ms, more than two 40 Hz
periods) for a joint's status byte (0x261..) to name the faulted joint; then every joint is
faulted with the arm status."""

FAULT_ARM_STATUS = 0x1000
"""Fault code base of an arm status (0x2A1 B1): ``FAULT_ARM_STATUS | status``."""
FAULT_DRIVER_BITS = 0x2000
"""Fault code base of a joint driver's error bits (0x261.. B5): ``FAULT_DRIVER_BITS | bits``."""
FAULT_FROZEN = 0x4000
"""Fault code of a joint whose reported angle stopped changing while its target moved."""

_BIT_ENABLED = 0x40
_ERROR_BITS = 0xFF & ~_BIT_ENABLED
_BIT_NAMES = {
    0: "low voltage",
    1: "motor over-temperature",
    2: "over-current",
    3: "driver over-temperature",
    4: "collision protection",
    5: "driver error",
    7: "stall protection",
}
_MDEG_SLACK = 1
"""Clamped targets stay this many 0.001 degree inside the limits (rounding)."""


class PiperDriver(CanDriver):
    """An AgileX PiPER arm in joint position mode (see the module docstring)."""

    def _setup(self) -> None:
        """The driver's state, made before the bus opens (the arm streams feedback at once);
        a robot whose joint count is not PiPER's is refused before anything opens."""
        if len(self.motors.joints) != pp.N_JOINTS:
            raise DriverError(
                f"PiPER has {pp.N_JOINTS} joints, {self.robot.name!r} lists "
                f"{len(self.motors.joints)}"
            )
        self._by_number: dict[int, tuple[int, MotorSpec]] = {
            m.motor_id: (j, m) for j, m in enumerate(self.motors.joints)
        }
        lo = [math.radians(a / 1000.0) for a in self._limit_mdeg(0)]
        hi = [math.radians(b / 1000.0) for b in self._limit_mdeg(1)]
        self._motor_lo = np.array(lo)
        self._motor_hi = np.array(hi)
        self._tx_lock = threading.Lock()
        self.firmware: str | None = None
        self._fw_buffer = bytearray()
        self.arm_status: pp.ArmStatus | None = None
        self._bad_status_frames = 0
        self._estop_seen = False
        self._seen_angle: set[int] = set()
        self._seen_high: set[int] = set()
        self._seen_low: set[int] = set()
        self._seen_gripper = False
        self._target_q: np.ndarray | None = None
        self._hold_q: np.ndarray | None = None
        self._gripper_stroke_m: float | None = None
        self._last_raw = np.full(self.n, np.nan)
        self._changed_t = np.zeros(self.n)
        self._target_at_change = np.zeros(self.n)

    @staticmethod
    def _limit_mdeg(side: int) -> list[int]:
        sign = 1 if side == 0 else -1
        return [round(1000 * lim[side]) + sign * _MDEG_SLACK for lim in FIRMWARE_LIMITS_DEG]

    def tick_frames(self, motors: MotorsSpec) -> int:
        """Host frames per tick (0x151, 0x155-0x157, 0x159 with a gripper) plus the arm's
        feedback per servo period."""
        host = 4 + (1 if motors.gripper is not None else 0)
        return host + math.ceil(FEEDBACK_FRAMES_PER_S / self.servo_hz)

    # -- receiving ----------------------------------------------------------------------------

    def _on_frame(self, t_rx: float, arbitration_id: int, data: bytes) -> None:
        frame = pp.parse_arm_frame(arbitration_id, data)
        if frame is None:
            self.unknown_frames += 1
            return
        now = self.clock.now()
        with self._arrived:
            if isinstance(frame, Garbage):
                self.garbage += 1
            elif isinstance(frame, pp.JointFeedback):
                self._angles(frame, now)
            elif isinstance(frame, pp.HighSpeedFeedback):
                self._high_speed(frame)
            elif isinstance(frame, pp.LowSpeedFeedback):
                self._low_speed(frame)
            elif isinstance(frame, pp.ArmStatus):
                self._status(frame)
            elif isinstance(frame, pp.GripperFeedback):
                self._gripper_fb(frame, now)
            elif isinstance(frame, pp.FirmwareChunk) and len(self._fw_buffer) < 256:
                self._fw_buffer += frame.data
            self._arrived.notify_all()

    def _angles(self, f: pp.JointFeedback, now: float) -> None:
        mono = time.monotonic()
        for k, q_motor in enumerate(f.q_rad):
            entry = self._by_number.get(f.first_joint + k)
            if entry is None:
                continue
            j, m = entry
            fb = self.feedback[m.motor_id]
            fb.q = m.to_joint(q_motor)
            fb.t_s = now
            fb.replies += 1
            self._seen_angle.add(m.motor_id)
            target = self._target_q[j] if self._target_q is not None else fb.q
            if q_motor != self._last_raw[j]:
                self._last_raw[j] = q_motor
                self._changed_t[j] = mono
                self._target_at_change[j] = target
            elif (
                self.mode == "enabled"
                and not fb.fault
                and abs(target - self._target_at_change[j]) > FROZEN_TARGET_RAD
                and mono - self._changed_t[j] > FROZEN_S
            ):
                fb.fault = FAULT_FROZEN

    def _high_speed(self, h: pp.HighSpeedFeedback) -> None:
        entry = self._by_number.get(h.joint)
        if entry is None:
            return
        _, m = entry
        fb = self.feedback[m.motor_id]
        fb.qd = m.direction * h.speed_rad_s
        fb.tau = m.direction * h.effort_nm
        self._seen_high.add(m.motor_id)

    def _low_speed(self, s: pp.LowSpeedFeedback) -> None:
        entry = self._by_number.get(s.joint)
        if entry is None:
            return
        _, m = entry
        fb = self.feedback[m.motor_id]
        fb.status = s.status_bits
        fb.temp_c = (float(s.driver_temp_c), float(s.motor_temp_c))
        self._seen_low.add(m.motor_id)
        errors = s.status_bits & _ERROR_BITS
        if errors and not fb.fault:
            fb.fault = FAULT_DRIVER_BITS | errors
        elif self.mode == "enabled" and not s.enabled and not fb.fault:
            fb.fault = FAULT_DISABLED

    def _gripper_fb(self, g: pp.GripperFeedback, now: float) -> None:
        if self.motors.gripper is None:
            return
        fb = self.feedback[self.motors.gripper.motor.motor_id]
        fb.q = g.stroke_m
        fb.tau = g.effort_nm
        fb.t_s = now
        fb.replies += 1
        fb.status = g.status_bits
        self._seen_gripper = True
        errors = g.status_bits & _ERROR_BITS & ~(1 << 7)  # bit 7 = zeroed, not an error
        if errors and not fb.fault:
            fb.fault = FAULT_DRIVER_BITS | errors

    def _status(self, s: pp.ArmStatus) -> None:
        self.arm_status = s
        if s.arm_status == pp.ESTOP:
            self._estop_seen = True
        if self.mode != "enabled":
            self._bad_status_frames = 0
            return
        for j, m in enumerate(self.motors.joints):
            fb = self.feedback[m.motor_id]
            if fb.fault:
                continue
            if s.angle_over_limit[j]:
                fb.fault = FAULT_ARM_STATUS | pp.TARGET_OVER_LIMIT
            elif s.comm_error[j]:
                fb.fault = FAULT_ARM_STATUS | pp.JOINT_COMM_ERROR
        if s.arm_status == pp.NORMAL:
            self._bad_status_frames = 0
            return
        self._bad_status_frames += 1
        if self._bad_status_frames < 2:
            return  # one frame may predate our last command
        if s.arm_status == pp.JOINT_STATUS_ERROR:
            if any(self.feedback[m.motor_id].fault for m in self.motors.joints):
                return  # the joint's own status byte named it
            if self._bad_status_frames < JOINT_ERROR_WAIT_FRAMES:
                return  # wait for the 40 Hz status bytes to name the joint
        for m in self._concerned(s):
            fb = self.feedback[m.motor_id]
            if not fb.fault:
                fb.fault = FAULT_ARM_STATUS | s.arm_status

    def _concerned(self, s: pp.ArmStatus) -> list[MotorSpec]:
        """The joints an arm status is about (all joints when its error bits name none)."""
        joints = self.motors.joints
        chosen: Sequence[bool] = ()
        if s.arm_status == pp.TARGET_OVER_LIMIT:
            chosen = s.angle_over_limit
        elif s.arm_status == pp.JOINT_COMM_ERROR:
            chosen = s.comm_error
        picked = [m for m, c in zip(joints, chosen, strict=False) if c]
        return picked or list(joints)

    def describe_fault(self, fb: MotorFeedback) -> str:
        """Words for a PiPER fault code (arm status, driver bits, frozen feedback)."""
        code = fb.fault
        if code & ~0xFF == FAULT_ARM_STATUS:
            return f"arm status {pp.status_name(code & 0xFF)} (0x2A1)"
        if code & ~0xFF == FAULT_DRIVER_BITS:
            bits = [name for bit, name in _BIT_NAMES.items() if code >> bit & 1]
            return (
                f"joint driver reports {', '.join(bits) or 'an error'} (status 0x{code & 0xFF:02X})"
            )
        if code == FAULT_FROZEN:
            return (
                f"reported angle frozen: the target moved more than {FROZEN_TARGET_RAD} rad but "
                f"the angle did not change for {1e3 * FROZEN_S:.0f} ms (stuck encoder or blocked "
                "joint)"
            )
        return super().describe_fault(fb)

    def _gripper_fraction(self, fb: MotorFeedback) -> float:
        return self.robot.gripper.open_fraction(0.5 * fb.q)

    # -- bring-up -----------------------------------------------------------------------------

    def _missing(self) -> list[MotorSpec]:
        out = [
            m
            for m in self.motors.joints
            if not (
                m.motor_id in self._seen_angle
                and m.motor_id in self._seen_high
                and m.motor_id in self._seen_low
            )
        ]
        if self.motors.gripper is not None and not self._seen_gripper:
            out.append(self.motors.gripper.motor)
        return out

    def _version_text(self) -> str | None:
        text = pp.firmware_version(bytes(self._fw_buffer))
        if text is None or pp.parse_firmware_version(text) is None:
            return None
        return text

    def connect(self) -> JointState:
        """Listen for every joint's feedback and read the firmware version; sends nothing that
        moves, enables or changes a mode (only the 0x4AF query). A driver connects once: a
        second connect is a DriverError (one owner of the life cycle, the Runner)."""
        self._require("connect", "created")
        with self._lock:
            self._fw_buffer.clear()
        self.bus.send(pp.encode_firmware_query())
        timeout = self.cfg.reply_timeout_s
        if not self._wait(lambda: not self._missing(), timeout):
            raise self._no_reply(self._missing()[0])
        if self._wait(lambda: self._version_text() is not None, timeout):
            time.sleep(0.01)  # a longer text may still be arriving in further chunks
        with self._lock:
            raw = bytes(self._fw_buffer)
        text = pp.firmware_version(raw)
        if text is None:
            self.log(
                f"the PiPER on {self.cfg.channel} did not answer the firmware query (0x4AF) "
                f"within {1e3 * timeout:.0f} ms although its feedback arrives: assuming the "
                f"classic layouts (firmware up to S-V1.8-7); check the firmware version"
            )
        else:
            version = pp.parse_firmware_version(text)
            if version is None:
                raise DriverError(
                    f"unknown PiPER firmware version {text!r} on {self.cfg.channel}: this driver "
                    "knows the layouts of firmware up to S-V1.8-7 and refuses to guess"
                )
            if not pp.supports_classic_layouts(version):
                raise DriverError(
                    f"PiPER firmware {text} on {self.cfg.channel} is newer than S-V1.8-7: from "
                    "S-V1.8-8 the MIT move mode and the 0x151/0x2A1 layouts changed, which this "
                    "driver does not implement; refused"
                )
        self.firmware = text
        self.mode = "connected"
        return self.state()

    def enable(self) -> None:
        """Power every joint (0x471 repeated until each reports enabled), enable the gripper,
        select CAN joint mode, and at once target the measured pose. Enabled already: the
        next command is a first command again (it must equal the measured pose)."""
        if self.mode == "enabled":
            self._first_command = True
            return
        self._require("enable", "connected", "estopped")
        self._stop_keeper()
        status = self.arm_status
        if self.mode == "estopped" or (status is not None and status.arm_status == pp.ESTOP):
            self.log(
                "the PiPER is e-stopped: sending the reset (0x150 02) before enabling; the "
                "joints are unpowered until the enable lands"
            )
            self.bus.send(pp.encode_emergency_stop("resume"))
            time.sleep(2 * ENABLE_REPEAT_S)
        with self._lock:
            for fb in self.feedback.values():
                fb.status = -1
                fb.fault = 0
            self._bad_status_frames = 0
        enable = pp.encode_motor_enable(pp.MotorEnable(7, True))
        joints = self.motors.joints

        def all_enabled() -> bool:
            return all(
                (s := self.feedback[m.motor_id].status) >= 0 and s & _BIT_ENABLED for m in joints
            )

        deadline = time.monotonic() + ENABLE_TIMEOUT_FACTOR * self.cfg.reply_timeout_s
        ok = False
        while not ok and time.monotonic() < deadline:
            self.bus.send(enable)
            ok = self._wait(all_enabled, ENABLE_REPEAT_S)
        if not ok:
            bad = [m for m in joints if not (self.feedback[m.motor_id].status & _BIT_ENABLED)]
            self._disable_frames()
            silent = [m for m in bad if self.feedback[m.motor_id].status < 0]
            if silent:
                raise self._no_reply(silent[0], " to enable")
            words = ", ".join(
                f"0x{m.motor_id:02X} ({m.joint}, status 0x{self.feedback[m.motor_id].status:02X})"
                for m in bad
            )
            raise DriverError(
                f"PiPER joints {words} did not report enabled within "
                f"{ENABLE_TIMEOUT_FACTOR * self.cfg.reply_timeout_s * 1e3:.0f} ms; every joint "
                "disabled again"
            )
        state = self.state()
        if self.motors.gripper is not None:
            g = self.feedback[self.motors.gripper.motor.motor_id]
            self._gripper_stroke_m = min(max(g.q, 0.0), GRIPPER_MAX_STROKE_M)
        with self._lock:
            self._estop_seen = False
            self._last_raw[:] = np.nan
        with self._tx_lock:
            self._send_targets(state.q)
        self._first_command = True
        self.mode = "enabled"

    # -- commanding ---------------------------------------------------------------------------

    def _clamp(self, q: np.ndarray) -> np.ndarray:
        """Joint targets clamped into the firmware's limits (joint frame, rad)."""
        out = np.empty(self.n)
        for j, m in enumerate(self.motors.joints):
            p = float(np.clip(m.to_motor(float(q[j])), self._motor_lo[j], self._motor_hi[j]))
            out[j] = m.to_joint(p)
        return out

    def _send_targets(self, q: np.ndarray) -> None:
        """0x151 + 0x155-0x157 (+ 0x159) for joint targets ``q`` (rad); the caller holds
        ``_tx_lock``."""
        q = self._clamp(q)
        with self._lock:
            self._target_q = q
        motors = self.motors.joints
        frames: list[Frame] = [pp.encode_motion_ctrl(pp.MotionCtrl(speed_pct=SPEED_PCT))]
        frames += pp.encode_joint_targets([m.to_motor(float(q[j])) for j, m in enumerate(motors)])
        if self.motors.gripper is not None and self._gripper_stroke_m is not None:
            frames.append(
                pp.encode_gripper_ctrl(
                    pp.GripperCtrl(self._gripper_stroke_m, GRIPPER_EFFORT_NM, pp.GRIPPER_ENABLE)
                )
            )
        self.bus.send_all(frames)

    def command(self, q: np.ndarray, qd: np.ndarray, tau_ff: np.ndarray | None = None) -> None:
        """Joint targets ``q`` (rad) for this tick; ``qd``/``tau_ff`` are checked, not sent
        (joint position mode)."""
        q, qd = self.command_vectors(q, qd)
        with self._tx_lock:
            self._stop_keeper()
            self._send_targets(q)

    def set_gripper(self, open_fraction: float) -> None:
        """Gripper target, open fraction in [0, 1] (-> stroke 0..0.07 m, sent with the next
        tick's targets)."""
        f = float(open_fraction)
        if not np.isfinite(f):
            raise ValueError(f"open_fraction must be finite, got {open_fraction}")
        stroke = 2.0 * self.robot.gripper.finger_target_m(min(1.0, max(0.0, f)))
        self._gripper_stroke_m = min(max(stroke, 0.0), GRIPPER_MAX_STROKE_M)

    def hold(self) -> None:
        """Target the measured pose, resent at the servo rate until the next command."""
        self._require("hold", "connected", "enabled", "estopped")
        if self.mode != "enabled":
            return
        with self._tx_lock:
            self._hold_q = self.state().q
            self._send_targets(self._hold_q)
            self._start_keeper("hold")

    def _hold_frames(self) -> None:
        with self._tx_lock:
            with self._lock:
                holding = self._keeper_mode == "hold"
            if holding and self.mode == "enabled" and self._hold_q is not None:
                self._send_targets(self._hold_q)

    def estop(self) -> None:
        """Quick stop (0x150 01): the arm damps itself; resent until it reports ESTOP."""
        self._require("estop", "connected", "enabled", "estopped")
        if self.mode == "connected":
            return  # nothing energized
        self.mode = "estopped"
        with self._tx_lock:
            self._stop_keeper()
            with self._lock:
                self._estop_seen = False
            self.bus.send(pp.encode_emergency_stop("stop"))
            self._start_keeper("damp", ESTOP_RESEND_S)

    def _estop_frames(self) -> None:
        with self._lock:
            seen = self._estop_seen
        if not seen:
            self.bus.send(pp.encode_emergency_stop("stop"))

    def _disable_frames(self) -> None:
        self.bus.send(pp.encode_motor_enable(pp.MotorEnable(7, False)))

    def reset(self) -> None:
        """Send the reset (0x150 02): clears the arm's errors and e-stop and DROPS POWER on
        every joint (the arm falls if unsupported); the driver returns to "connected"."""
        self._require("reset", "connected", "enabled", "estopped")
        self._stop_keeper()
        self.bus.send(pp.encode_emergency_stop("resume"))
        self.mode = "connected"

    # -- the end ------------------------------------------------------------------------------

    def _settled(self) -> bool:
        """Every joint slower than SETTLE_RAD_S (joints whose speed cannot be trusted, frozen
        or not communicating, are left out)."""
        untrusted = (FAULT_FROZEN, FAULT_ARM_STATUS | pp.JOINT_COMM_ERROR)
        return all(
            abs(fb.qd) < SETTLE_RAD_S
            for fb in (self.feedback[m.motor_id] for m in self.motors.joints)
            if fb.fault not in untrusted
        )

    def close(self) -> None:
        """Quick stop (when enabled), wait for the arm to rest, disable, release the bus (see
        the module docstring: disabling a moving or lifted arm drops it). Idempotent."""
        if self.mode == "closed":
            return
        self._keeper_stop.set()
        if self._keeper is not None:
            self._keeper.join(timeout=1.0)
        if self.mode == "enabled":
            self.mode = "estopped"
            with self._lock:
                self._estop_seen = False
            self.bus.send(pp.encode_emergency_stop("stop"))
            if not self._wait(lambda: self._estop_seen, self.cfg.reply_timeout_s):
                self.bus.send(pp.encode_emergency_stop("stop"))
        if self.mode == "estopped":
            deadline = time.monotonic() + CLOSE_SETTLE_TIMEOUT_S
            still_since: float | None = None
            while time.monotonic() < deadline:
                now = time.monotonic()
                with self._lock:
                    settled = self._settled()
                if not settled:
                    still_since = None
                elif still_since is None:
                    still_since = now
                elif now - still_since >= SETTLE_S:
                    break
                time.sleep(0.01)
            else:
                self.log(
                    f"the PiPER was still moving {CLOSE_SETTLE_TIMEOUT_S:g} s after the quick "
                    "stop: disabling anyway, the arm drops what height is left"
                )
            self._disable_frames()
            time.sleep(0.01)  # let the last feedback land in the record
        self.mode = "closed"
        self.bus.close()
