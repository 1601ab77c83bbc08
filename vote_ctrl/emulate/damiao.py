"""Damiao DM-J motor firmware in MIT mode (OpenArm), one :class:`DamiaoMotor` per motor.

Behaviour emulated (docs/can-protocols.md, 'Damiao special frames and registers' and 'Damiao
replies and errors'):

- request/response: exactly one feedback reply per MIT command, special frame or refresh,
  on the motor's master id, ``D0 = status << 4 | id & 0xF``; no periodic stream;
- a disabled motor still answers (status 0) and does not drive; ``FF..FC`` enables (holding
  no torque until the first command, as the firmware starts from a zero command), ``FF..FD``
  disables, ``FF..FE`` sets the zero (disabled only), ``FF..FB`` clears an error (the motor
  comes back disabled);
- the MIT law ``tau = kp (p - q) + kd (v - qd) + t_ff`` in the motor, limited to its TMAX;
- registers through 0x7FF: read/write answered on the master id with the value
  (:func:`~vote_ctrl.drivers.can.damiao.encode_register_reply`); register 9 is the command
  timeout (50 us units; 0 = never): when an enabled motor gets no command for longer, it stops
  driving and reports 0xD (communication lost) until enabled again or the error is cleared;
- an injected error (over-temperature 0xB, over-current 0xA) stops the drive and is reported
  in every reply until cleared; temperatures rise in the reply bytes accordingly.

Positions are the motor's (``MotorSpec.to_motor`` of the joint's), rad; torques N.m.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from vote_ctrl.drivers.can import damiao as dm
from vote_ctrl.drivers.can.frames import Frame, Garbage
from vote_ctrl.emulate.physics import ArmPhysics, JointCommand
from vote_ctrl.robot.motors import GripperMotorSpec, MitRange, MotorSpec, mit_range

STALL_S = 0.02
"""A gap between timer ticks (called at 1 kHz) longer than this is the emulator stalling, s."""
QUIET_S = 0.3
"""Seconds without any frame after which command timeouts run on the wall clock, s."""
MOS_TEMP_C = 36.0
ROTOR_TEMP_C = 33.0
HOT_C = 95.0


@dataclass
class DamiaoMotor:
    """One motor's firmware state.

    Attributes:
        spec: the motor (id, master id, model, direction, zero offset).
        joint: arm joint index, or -1 for the gripper motor.
        rng: the MIT range the motor packs with (its registers 21-23 report it).
    """

    spec: MotorSpec
    joint: int
    rng: MitRange
    enabled: bool = False
    status: int = dm.Status.DISABLED
    error: int = 0
    timeout_units: int = 0
    control_mode: int = dm.ControlMode.MIT
    last_command_s: float = 0.0
    zero_shift_rad: float = 0.0
    frozen: tuple[float, float, float] | None = None
    cmd: dm.MitCommand = field(default_factory=lambda: dm.MitCommand(0.0, 0.0, 0.0, 0.0, 0.0))

    def register(self, rid: int) -> int | float | None:
        """The value of register ``rid`` (None: not emulated)."""
        values: dict[int, int | float] = {
            dm.Rid.MASTER_ID: self.spec.reply_id,
            dm.Rid.MOTOR_ID: self.spec.motor_id,
            dm.Rid.TIMEOUT: self.timeout_units,
            dm.Rid.CONTROL_MODE: int(self.control_mode),
            dm.Rid.PMAX: self.rng.p_max,
            dm.Rid.VMAX: self.rng.v_max,
            dm.Rid.TMAX: self.rng.t_max,
        }
        return values.get(rid)


class DamiaoArm:
    """Every motor of an arm on one bus, acting on :class:`ArmPhysics`.

    Args:
        physics: the arm's body.
        joints: arm motors in joint order.
        gripper: the gripper motor (driven kinematically: its position maps to the finger).
    """

    def __init__(
        self, physics: ArmPhysics, joints: tuple[MotorSpec, ...], gripper: GripperMotorSpec | None
    ) -> None:
        self.physics = physics
        self.gripper = gripper
        self.motors: dict[int, DamiaoMotor] = {}
        for j, spec in enumerate(joints):
            self.motors[spec.motor_id] = DamiaoMotor(spec, j, mit_range(spec.model))
        if gripper is not None:
            g = gripper.motor
            self.motors[g.motor_id] = DamiaoMotor(g, -1, mit_range(g.model))
        self.ranges = {m: motor.rng for m, motor in self.motors.items()}
        self.garbage = 0
        self.commands = 0
        self.timeouts = 0
        self.bus_time_s = time.time()
        self._last_tick_s = self.bus_time_s

    # -- frames in ----------------------------------------------------------------------------

    def handle(self, arbitration_id: int, data: bytes, now_s: float) -> list[Frame]:
        """React to one host frame (``now_s``: its bus timestamp, epoch s); the replies it
        causes (0 or 1 frame)."""
        self.bus_time_s = max(self.bus_time_s, now_s)
        decoded = dm.classify_host_frame(arbitration_id, data, self.ranges)
        if decoded is None:
            return []
        if isinstance(decoded, Garbage):
            self.garbage += 1
            return []
        if isinstance(decoded, dm.RegisterFrame):
            return self._register(decoded, now_s)
        motor = self.motors[decoded.motor_id]
        if isinstance(decoded, dm.SpecialCommand):
            self._special(motor, decoded.kind)
        elif isinstance(decoded, dm.MitCommandFrame):
            self.commands += 1
            motor.last_command_s = self.bus_time_s  # the bus timeline (see tick)
            motor.cmd = decoded.cmd
            if motor.status == dm.Status.ENABLED:
                self._drive(motor)
        else:
            return []  # position-velocity / velocity modes: not emulated, no answer
        return [self.reply(motor)]

    def _special(self, motor: DamiaoMotor, kind: str) -> None:
        if kind == "enable":
            if motor.error:
                return  # an error must be cleared first
            motor.enabled = True
            motor.status = dm.Status.ENABLED
            motor.last_command_s = self.bus_time_s
            motor.cmd = dm.MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)
            self._drive(motor)
        elif kind == "disable":
            self._stop(motor, dm.Status.DISABLED)
        elif kind == "clear_error":
            motor.error = 0
            self._stop(motor, dm.Status.DISABLED)
        elif kind == "set_zero" and not motor.enabled:
            p, _, _ = self._measure(motor)
            motor.zero_shift_rad += p

    def _register(self, frame: dm.RegisterFrame, now_s: float) -> list[Frame]:
        motor = self.motors.get(frame.motor_id)
        if motor is None:
            return []
        if frame.op == dm.RegisterOp.REFRESH:
            return [self.reply(motor)]
        if frame.op == dm.RegisterOp.WRITE and frame.value is not None:
            if frame.rid == dm.Rid.TIMEOUT:
                motor.timeout_units = int(frame.value)
            elif frame.rid == dm.Rid.CONTROL_MODE:
                motor.control_mode = int(frame.value)
            elif frame.rid not in (dm.Rid.PMAX, dm.Rid.VMAX, dm.Rid.TMAX):
                return []
        elif frame.op not in (dm.RegisterOp.READ, dm.RegisterOp.WRITE):
            return []
        value = motor.register(frame.rid)
        if value is None:
            return []
        return [
            dm.encode_register_reply(
                motor.spec.reply_id, motor.spec.motor_id, frame.op, frame.rid, value
            )
        ]

    # -- time ---------------------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Command timeouts (call at ~1 kHz with the wall time, epoch s).

        A motor measures its timeout on the bus's time: the stamp of the newest frame the
        emulator has processed. A real motor never lags the bus; an emulator process starved of
        CPU does, and measuring against the wall clock would then time out motors whose
        commands are merely waiting in the receive queue. When the bus has been quiet for
        :data:`QUIET_S` (nothing processed at all: the driver stopped), the wall clock counts.
        """
        gap = now_s - self._last_tick_s
        self._last_tick_s = now_s
        if gap > STALL_S:
            # This process did not run for a while (a collection, the CPU given to others): a
            # real motor would not have stalled, so the stall does not count against commands.
            for motor in self.motors.values():
                motor.last_command_s += gap
            self.bus_time_s += gap
        t = self.bus_time_s if now_s - self.bus_time_s < QUIET_S else now_s
        for motor in self.motors.values():
            if motor.status != dm.Status.ENABLED or motor.timeout_units == 0:
                continue
            if t - motor.last_command_s > dm.timeout_seconds(motor.timeout_units):
                self.timeouts += 1
                self._stop(motor, dm.Status.COMM_LOST)

    def inject_error(self, motor_id: int, code: int) -> None:
        """Motor ``motor_id`` faults with ERR ``code`` (it stops driving)."""
        motor = self.motors[motor_id]
        motor.error = code
        self._stop(motor, code)

    def freeze(self, motor_id: int) -> None:
        """Motor ``motor_id``'s feedback stops changing (a stuck encoder)."""
        motor = self.motors[motor_id]
        motor.frozen = self._measure(motor)

    # -- the drive ----------------------------------------------------------------------------

    def _stop(self, motor: DamiaoMotor, status: int) -> None:
        motor.enabled = False
        motor.status = status
        if motor.joint >= 0:
            self.physics.set_command(motor.joint, JointCommand())
        # A disabled gripper motor leaves the fingers where they are (kinematic gripper).

    def _drive(self, motor: DamiaoMotor) -> None:
        c, s = motor.cmd, motor.spec
        if motor.joint < 0:
            assert self.gripper is not None
            open_fraction = self.gripper.open_fraction(c.p_rad + motor.zero_shift_rad)
            g = self.physics.robot.gripper
            self.physics.set_finger(g.finger_target_m(min(1.0, max(0.0, open_fraction))))
            return
        self.physics.set_command(
            motor.joint,
            JointCommand(
                mode="mit",
                kp=c.kp,
                kd=c.kd,
                p_des=s.to_joint(c.p_rad + motor.zero_shift_rad),
                v_des=s.direction * c.v_rad_s,
                t_ff=s.direction * c.t_ff_nm,
                t_max=motor.rng.t_max,
            ),
        )

    def _measure(self, motor: DamiaoMotor) -> tuple[float, float, float]:
        s = motor.spec
        if motor.joint < 0:
            assert self.gripper is not None
            g = self.physics.robot.gripper
            p = self.gripper.motor_target(g.open_fraction(self.physics.finger_m()))
            return p - motor.zero_shift_rad, 0.0, 0.0
        q, qd, tau = self.physics.joints()
        j = motor.joint
        return (
            s.to_motor(float(q[j])) - motor.zero_shift_rad,
            s.direction * float(qd[j]),
            s.direction * float(tau[j]),
        )

    def reply(self, motor: DamiaoMotor) -> Frame:
        """The motor's feedback frame now."""
        p, v, t = motor.frozen if motor.frozen is not None else self._measure(motor)
        hot = motor.error in (dm.Status.MOS_OVER_TEMP, dm.Status.ROTOR_OVER_TEMP)
        return dm.encode_reply(
            motor.spec.reply_id,
            motor.spec.motor_id,
            motor.status,
            p,
            v,
            t,
            HOT_C if hot else MOS_TEMP_C,
            HOT_C if hot else ROTOR_TEMP_C,
            motor.rng,
        )
