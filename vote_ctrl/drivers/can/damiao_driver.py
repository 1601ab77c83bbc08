"""The Damiao MIT driver (OpenArm): one MIT command and one reply per motor per servo tick.

- ``connect()`` asks every motor for its feedback (register refresh, 0x7FF op 0xCC) and its
  MIT ranges (registers 21-23); it sends no command frame and enables nothing. A motor that
  does not answer within ``[can] reply_timeout_s`` is a :class:`DriverError` naming it
  ("no reply from motor 0x03 on can0 within 100 ms"). A motor reporting ranges other than
  its model's table is warned about and packed with what it reports.
- ``enable()`` writes the command timeout (register 9, ``[can] motor_timeout_s``; 0 never
  times out: warned) and MIT mode (register 10), enables every motor, confirms status 1 from
  each reply, and at once holds the measured pose (the first command equals the measured
  position; the motors would otherwise hold a zero command: no torque).
- ``command(q, qd, tau_ff)``: per motor ``p = q``, ``v = qd``, ``kp``/``kd`` from robot.toml,
  ``t_ff`` = Pinocchio gravity at ``q`` (or ``tau_ff`` when given), clipped to the motor's
  ``torque_limit_nm``; the gripper motor gets its stroke target in the same tick.
- a reply with an error status (over-voltage ... overload), or status 0 / 0xD while enabled,
  marks that joint faulted (the servo stage e-stops); replies that do not decode are counted.
- ``estop()``: zero stiffness with the most damping the MIT range allows (KD max, 5 N.m.s/rad
  on Damiao motors) at the servo rate for :data:`ESTOP_DAMP_S`, then disable;
  ``close()`` disables.

Routing: replies are matched to motors by arbitration id (the master id); a reply whose D0
low nibble names another motor is counted as garbage.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from vote_ctrl.drivers.base import JointState
from vote_ctrl.drivers.can import damiao as dm
from vote_ctrl.drivers.can.base import (
    FAULT_DISABLED,
    CanDriver,
    DriverError,
    MotorFeedback,
)
from vote_ctrl.drivers.can.frames import Frame, Garbage
from vote_ctrl.robot.motors import MitRange, MotorSpec, MotorsSpec, mit_range

ESTOP_DAMP_S = 1.0
"""Duration of the damped phase before the motors are disabled, s."""
_RANGE_RIDS = (dm.Rid.PMAX, dm.Rid.VMAX, dm.Rid.TMAX)


class DamiaoDriver(CanDriver):
    """An arm of Damiao motors in MIT mode (see the module docstring for the protocol)."""

    def _setup(self) -> None:
        """Codec ranges, reply routing and round-trip bookkeeping."""
        self.ranges: dict[int, MitRange] = {m.motor_id: mit_range(m.model) for m in self.motors.all}
        self._by_reply = {m.reply_id: m for m in self.motors.all}
        self._index = {m.motor_id: j for j, m in enumerate(self.motors.joints)}
        self._registers: dict[tuple[int, int], int | float] = {}
        self._kin = self.robot.new_kinematics()
        self._gripper_target = 1.0
        # Send times of the commands still awaiting their reply, per motor, oldest first: a
        # reply answers the oldest command (one reply per command, in order); a command
        # unanswered after reply_timeout_s counts as a missing reply.
        self._pending: dict[int, deque[float]] = {m.motor_id: deque() for m in self.motors.all}
        self.missing_replies = 0
        self.round_trips_s: list[float] = []

    def tick_frames(self, motors: MotorsSpec) -> int:
        """One command and one reply per motor."""
        return 2 * len(motors.all)

    # -- receiving ----------------------------------------------------------------------------

    def _on_frame(self, t_rx: float, arbitration_id: int, data: bytes) -> None:
        motor = self._by_reply.get(arbitration_id)
        if motor is None:
            self.unknown_frames += 1
            return
        frame = dm.classify_reply_frame(
            arbitration_id, data, motor.motor_id, self.ranges[motor.motor_id]
        )
        now = self.clock.now()
        with self._arrived:
            if isinstance(frame, Garbage):
                self.garbage += 1
            elif isinstance(frame, dm.RegisterFrame):
                if frame.value is not None:
                    self._registers[(motor.motor_id, frame.rid)] = frame.value
            elif frame.motor_low_id != motor.motor_id & 0xF:
                self.garbage += 1
            else:
                self._update(motor, frame, now, t_rx)
            self._arrived.notify_all()

    def _update(self, motor: MotorSpec, r: dm.MitReply, now: float, t_rx: float) -> None:
        fb = self.feedback[motor.motor_id]
        fb.t_s = now
        fb.replies += 1
        if motor.joint == "gripper":
            fb.q = r.p_rad
        else:
            fb.q = motor.to_joint(r.p_rad)
        fb.qd = motor.direction * r.v_rad_s
        fb.tau = motor.direction * r.t_nm
        fb.status = r.status
        fb.temp_c = (float(r.t_mos_c), float(r.t_rotor_c))
        was = fb.fault
        if dm.is_fault(r.status):
            fb.fault = r.status
        elif self.mode == "enabled" and r.status == dm.Status.DISABLED and not fb.fault:
            fb.fault = FAULT_DISABLED
        if fb.fault and not was:
            fb.fault_t_s = now
        pending = self._pending[motor.motor_id]
        while pending and t_rx - pending[0] > self.cfg.reply_timeout_s:
            pending.popleft()
            self.missing_replies += 1
        if pending and pending[0] <= t_rx and len(self.round_trips_s) < 1_000_000:
            self.round_trips_s.append(t_rx - pending.popleft())

    def describe_fault(self, fb: MotorFeedback) -> str:
        if fb.fault < 0x10:
            return dm.status_name(fb.fault)
        return super().describe_fault(fb)

    def _gripper_fraction(self, fb: MotorFeedback) -> float:
        assert self.motors.gripper is not None
        return self.motors.gripper.open_fraction(fb.q)

    # -- bring-up -----------------------------------------------------------------------------

    def connect(self) -> JointState:
        """Read every motor (refresh + range registers); never moves, enables nothing.
        A driver connects once: a second connect is a DriverError (one owner of the life
        cycle, the Runner)."""
        self._require("connect", "created")
        for m in self.motors.all:
            self.bus.send(dm.encode_refresh(m.motor_id))
            for rid in _RANGE_RIDS:
                self.bus.send(dm.encode_register_read(m.motor_id, rid))
        for m in self.motors.all:
            fb = self.feedback[m.motor_id]
            if not self._wait(lambda fb=fb: fb.replies > 0, self.cfg.reply_timeout_s):  # type: ignore[misc]
                raise self._no_reply(m)
        self._wait(
            lambda: len(self._registers) >= 3 * len(self.motors.all), self.cfg.reply_timeout_s
        )
        for m in self.motors.all:
            self._adopt_ranges(m)
        self.mode = "connected"
        return self.state()

    def _adopt_ranges(self, m: MotorSpec) -> None:
        table = self.ranges[m.motor_id]
        got = [self._registers.get((m.motor_id, int(rid))) for rid in _RANGE_RIDS]
        if any(v is None for v in got):
            self.log(
                f"motor 0x{m.motor_id:02X} did not report its PMAX/VMAX/TMAX: packing with the "
                f"{m.model} table ({table.p_max}/{table.v_max}/{table.t_max})"
            )
            return
        p, v, t = (float(x) for x in got)  # type: ignore[arg-type]
        if not all(np.isfinite([p, v, t])) or min(p, v, t) <= 0:
            self.log(f"motor 0x{m.motor_id:02X} reported unusable ranges {got}: using the table")
            return
        if not np.allclose([p, v, t], [table.p_max, table.v_max, table.t_max], rtol=1e-4):
            self.log(
                f"motor 0x{m.motor_id:02X} ({m.model}) reports PMAX/VMAX/TMAX {p:g}/{v:g}/{t:g}, "
                f"the table says {table.p_max:g}/{table.v_max:g}/{table.t_max:g}: using the motor's"
            )
            self.ranges[m.motor_id] = MitRange(p, v, t, table.kp_max, table.kd_max)

    def enable(self) -> None:
        """Set the command timeout, MIT mode, enable, confirm, hold the measured pose."""
        if self.mode == "enabled":
            self._first_command = True
            self._hold_frames()
            return
        self._require("enable", "connected", "estopped")
        units = dm.timeout_units(self.cfg.motor_timeout_s)
        if units == 0:
            self.log(
                "[can] motor_timeout_s = 0: the motors will never stop on their own if "
                "commands stop"
            )
        for m in self.motors.all:
            self._registers.pop((m.motor_id, int(dm.Rid.TIMEOUT)), None)
            self.bus.send(dm.encode_register_write(m.motor_id, dm.Rid.TIMEOUT, units))
            self.bus.send(
                dm.encode_register_write(m.motor_id, dm.Rid.CONTROL_MODE, int(dm.ControlMode.MIT))
            )
        self._wait(
            lambda: all(
                (m.motor_id, int(dm.Rid.TIMEOUT)) in self._registers for m in self.motors.all
            ),
            self.cfg.reply_timeout_s,
        )
        for m in self.motors.all:
            got = self._registers.get((m.motor_id, int(dm.Rid.TIMEOUT)))
            if got != units:
                self.log(
                    f"motor 0x{m.motor_id:02X} did not confirm its command timeout "
                    f"({units} units, got {got})"
                )
        with self._lock:
            for fb in self.feedback.values():
                fb.status = -1
                fb.fault, fb.fault_t_s = 0, np.inf
        for m in self.motors.all:
            self.bus.send(dm.encode_special(m.motor_id, "clear_error"))
        time.sleep(0.002)
        for m in self.motors.all:
            self.bus.send(dm.encode_special(m.motor_id, "enable"))
        ok = self._wait(
            lambda: all(
                self.feedback[m.motor_id].status == dm.Status.ENABLED for m in self.motors.all
            ),
            self.cfg.reply_timeout_s,
        )
        if not ok:
            bad = [
                m for m in self.motors.all if self.feedback[m.motor_id].status != dm.Status.ENABLED
            ]
            self._disable_frames()
            m = bad[0]
            status = self.feedback[m.motor_id].status
            if status < 0:
                raise self._no_reply(m, " to enable")
            raise DriverError(
                f"motor 0x{m.motor_id:02X} ({m.joint}) did not enable: it reports "
                f"{dm.status_name(status)}; every motor disabled again"
            )
        self.mode = "enabled"
        self._first_command = True
        self._hold_frames()

    # -- commanding ---------------------------------------------------------------------------

    def _frame(
        self, m: MotorSpec, p_motor: float, v_motor: float, kp: float, kd: float, t_motor: float
    ) -> Frame:
        t = float(np.clip(t_motor, -m.torque_limit_nm, m.torque_limit_nm))
        return dm.encode_command(
            m.motor_id, dm.MitCommand(p_motor, v_motor, kp, kd, t), self.ranges[m.motor_id]
        )

    def _send_tick(self, frames: list[tuple[MotorSpec, Frame]]) -> None:
        for m, frame in frames:
            pending = self._pending[m.motor_id]
            with self._lock:
                now = time.time()
                while pending and now - pending[0] > self.cfg.reply_timeout_s:
                    pending.popleft()
                    self.missing_replies += 1
                pending.append(now)
            self.bus.send(frame)

    def command(self, q: np.ndarray, qd: np.ndarray, tau_ff: np.ndarray | None = None) -> None:
        """One MIT command per motor (see the module docstring)."""
        q, qd = self.command_vectors(q, qd)
        self._stop_keeper()
        tau = self._kin.gravity(q) if tau_ff is None else np.asarray(tau_ff, dtype=np.float64)
        frames = []
        for j, m in enumerate(self.motors.joints):
            frames.append(
                (
                    m,
                    self._frame(
                        m, m.to_motor(q[j]), m.direction * qd[j], m.kp, m.kd, m.direction * tau[j]
                    ),
                )
            )
        frames += self._gripper_frames()
        self._send_tick(frames)

    def _gripper_frames(self) -> list[tuple[MotorSpec, Frame]]:
        g = self.motors.gripper
        if g is None:
            return []
        p = g.motor_target(self._gripper_target)
        return [(g.motor, self._frame(g.motor, p, 0.0, g.motor.kp, g.motor.kd, 0.0))]

    def set_gripper(self, open_fraction: float) -> None:
        """Gripper target, open fraction in [0, 1] (sent with the next tick's commands)."""
        f = float(open_fraction)
        if not np.isfinite(f):
            raise ValueError(f"open_fraction must be finite, got {open_fraction}")
        self._gripper_target = min(1.0, max(0.0, f))

    def hold(self) -> None:
        """Hold the measured pose (and keep holding at the servo rate until commanded)."""
        self._require("hold", "connected", "enabled", "estopped")
        if self.mode == "enabled":
            self._hold_frames()
            self._start_keeper("hold")

    def _hold_frames(self) -> None:
        state = self.state()
        tau = self._kin.gravity(state.q)
        frames = [
            (m, self._frame(m, m.to_motor(state.q[j]), 0.0, m.kp, m.kd, m.direction * tau[j]))
            for j, m in enumerate(self.motors.joints)
        ]
        self._send_tick(frames + self._gripper_frames())

    def estop(self) -> None:
        """Zero stiffness with damping for ESTOP_DAMP_S, then disable."""
        self._require("estop", "connected", "enabled", "estopped")
        if self.mode == "connected":
            return  # nothing energized
        self.mode = "estopped"
        self._estop_frames()
        self._start_keeper("damp", ESTOP_DAMP_S)

    def _estop_frames(self) -> None:
        frames = [
            (m, self._frame(m, 0.0, 0.0, 0.0, self.ranges[m.motor_id].kd_max, 0.0))
            for m in self.motors.joints
        ]
        self._send_tick(frames + self._gripper_frames())  # the gripper keeps its grip

    def _keeper_expired(self, mode: str) -> None:
        if mode == "damp":
            self._disable_frames()

    def _disable_frames(self) -> None:
        for m in self.motors.all:
            self.bus.send(dm.encode_special(m.motor_id, "disable"))

    def stats(self) -> dict[str, object]:
        rt = np.array(self.round_trips_s) * 1e6
        out = super().stats()
        out["missing_replies"] = self.missing_replies
        if rt.size:
            out["round_trip_us"] = {
                "p50": round(float(np.percentile(rt, 50)), 1),
                "p99": round(float(np.percentile(rt, 99)), 1),
                "max": round(float(rt.max()), 1),
                "n": int(rt.size),
            }
        return out
