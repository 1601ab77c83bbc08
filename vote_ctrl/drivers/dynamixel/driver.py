"""The WidowX 250 on its DYNAMIXEL bus behind the :class:`~vote_ctrl.drivers.base.Driver`
protocol.

Life cycle (what goes on the bus):

- ``connect()`` reads and writes nothing: it pings every servo of ``[robot.servos]`` (a missing
  servo or a wrong model number is refused, naming it) and reads each one's control table; a
  servo whose Drive Mode does not yet reverse it as its mounting needs is read mirrored, so
  the joints come out in the joint frame before bring-up too.
- ``enable()``: torque off everywhere, then the settings (only those that differ): Return Delay
  Time, Drive Mode (the reverse bit of a reversed servo, the time-profile bit), Operating Mode
  (position; PWM for the gripper), Secondary ID of the shadows, Shutdown (input voltage
  added), the joint limits as position limits, the indirect addresses of the tick's read block;
  a shadow is calibrated onto its master through its Homing Offset; then Goal Position = the
  measured pose, torque on (refused while a servo reports a hardware error), the Bus Watchdog.
  The first ``command`` must equal the measured pose.
- each servo tick, one bus thread does one Sync Write of the arm's goal positions (the shadows
  follow through their Secondary ID), one Sync Write of the gripper's Goal PWM (a position loop
  on the finger through the linkage), and one Sync Read (Fast Sync Read where every firmware
  has it) of a 12-byte indirect block per servo: Hardware Error Status, Bus Watchdog, Present
  Current/Load, Velocity and Position. ``command`` hands its goal to that thread and wakes it;
  while nothing commands (``hold``, e-stop, before ``enable``) it ticks at the servo rate by
  itself, so the Bus Watchdog never fires on an arm that should hold.
- faults, per servo: its Hardware Error Status (the error's bits; it has already cut its
  torque), a tripped Bus Watchdog (:data:`FAULT_WATCHDOG`), ``missed_replies`` servo ticks in
  a row without its reply (:data:`FAULT_NO_REPLY`). A joint's fault is its master's or its
  shadow's; the control loop e-stops on any.
- ``estop()``: goal = the measured pose for ``estop_hold_s``, then torque off. ``close()``:
  torque off, port released.

Units: rad, rad/s, N.m at the joints; ticks (4096 a turn), 0.229 rpm, 2.69 mA on the wire.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vote_ctrl.drivers.base import (
    FIRST_COMMAND_TOL_RAD,
    DriverError,
    JointState,
    command_arrays,
)
from vote_ctrl.drivers.dynamixel import protocol as p
from vote_ctrl.drivers.dynamixel import table as t
from vote_ctrl.drivers.dynamixel.port import DxlPort, latency_timer_ms
from vote_ctrl.drivers.dynamixel.settings import DynamixelConfig
from vote_ctrl.drivers.dynamixel.wire import BITS_PER_BYTE, TickShape, sync_read_bytes
from vote_ctrl.robot.model import Robot
from vote_ctrl.robot.servos import ServoSpec, ServosSpec
from vote_ctrl.timing.clock import Clock

FloatArray = npt.NDArray[np.float64]

FAULT_NO_REPLY = 0x100
"""Fault code of a servo that missed ``missed_replies`` ticks in a row."""
FAULT_WATCHDOG = 0x200
"""Fault code of a servo whose Bus Watchdog tripped (it stopped and refuses goals)."""
FAULT_ALERT = 0x80
"""Fault code of a servo that flags a hardware error before its error byte is known."""

TICK_BLOCK: tuple[tuple[str, int], ...] = (
    ("hardware_error_status", 1),
    ("bus_watchdog", 1),
    ("present_current", 2),
    ("present_velocity", 4),
    ("present_position", 4),
)
"""The tick's read block, mapped onto Indirect Data 1..12 at enable."""
TICK_LENGTH = sum(n for _, n in TICK_BLOCK)
PLAIN_ADDRESS = t.addr("present_current")
PLAIN_LENGTH = 10
"""Before ``enable`` (indirect addresses not yet set): Present Current, Velocity, Position."""
TABLE_READ = t.addr("present_temperature") + 1
"""``connect`` reads each servo's table from address 0 up to this (EEPROM and RAM)."""
STALL_CURRENT_A = {True: 2.3, False: 1.4}
"""Stall current at 12 V (XM430-W350, XL430-W250), A: the torque constant is stall torque over
it."""


@dataclass
class ServoFeedback:
    """The latest of one servo (raw wire units).

    Attributes:
        t_s: clock time its last reply arrived (-inf: never).
        position, velocity, current: ticks, 0.229 rpm, 2.69 mA (XL: 0.1 % load).
        hardware_error: its Hardware Error Status (0: none).
        watchdog: its Bus Watchdog register (-1: tripped).
        missed: servo ticks in a row without its reply.
        fault: 0 or a fault code (see the module docstring).
        replies: replies received.
        table: its control table as read by ``connect`` (entry name -> value).
    """

    t_s: float = -math.inf
    position: int = t.CENTRE_TICK
    velocity: int = 0
    current: int = 0
    hardware_error: int = 0
    watchdog: int = 0
    missed: int = 0
    fault: int = 0
    replies: int = 0
    table: dict[str, int] = field(default_factory=dict)
    sign: int = 1
    """-1 while the servo's Drive Mode reverse bit is not yet what its mounting needs (before
    ``enable`` writes it): its positions and velocities are mirrored into the joint frame."""


def check_rate(shape: TickShape, servo_hz: float, baud: int, max_load: float, what: str) -> float:
    """The wire load of ``servo_hz`` ticks of ``shape``; DriverError naming the highest rate
    when it exceeds ``max_load``."""
    load = shape.load(servo_hz, baud)
    if load > max_load:
        best = max_load * shape.max_rate_hz(baud)
        raise DriverError(
            f"servo rate {servo_hz:g} Hz needs {100 * load:.0f} % of the {baud / 1e6:g} Mbit/s "
            f"DYNAMIXEL bus for {what} ({shape.n_bytes} bytes a tick); it carries at most "
            f"{best:.0f} Hz at {100 * max_load:.0f} % (set dynamixel.servo_hz, or a higher "
            "dynamixel.baud)"
        )
    return load


class DynamixelDriver:
    """The arm of ``robot.description.servos`` on ``cfg.port`` (see the module docstring).

    Args:
        robot: the robot (its ``[robot.servos]`` table).
        cfg: the ``[dynamixel]`` section.
        servo_hz: the servo rate, Hz.
        clock: the run's clock (feedback stamps).
        record_path: the bus log (None: not recorded).
        log: where warnings go (default: ``warnings.warn``).
        background: run the bus thread (False: the caller calls :meth:`tick` itself, as the
            benchmark does to find the highest rate).
    """

    bus_kind = "dynamixel"

    def __init__(
        self,
        robot: Robot,
        cfg: DynamixelConfig,
        servo_hz: float,
        clock: Clock,
        *,
        record_path: Path | None = None,
        log: Callable[[str], None] | None = None,
        background: bool = True,
    ) -> None:
        servos = robot.description.servos
        if servos is None:
            raise DriverError(f"robot {robot.name!r} has no [robot.servos] table")
        if not cfg.port:
            raise DriverError("no DYNAMIXEL port: give --port /dev/ttyUSB0 (or set dynamixel.port)")
        self.robot = robot
        self.spec: ServosSpec = servos
        self.cfg = cfg
        self.servo_hz = servo_hz
        self.clock = clock
        self.log = log or (lambda msg: warnings.warn(msg, stacklevel=3))
        self.baud = cfg.baud or servos.baud
        if self.baud not in t.BAUD_CODES:
            rates = ", ".join(f"{b:g}" for b in t.BAUD_CODES)
            raise DriverError(f"dynamixel.baud {self.baud}: the servos run at one of {rates} bit/s")
        self.n = robot.n_joints
        self.ids = [s.dxl_id for s in servos.servos]
        self.arm = servos.arm
        self.gripper_servo = servos.gripper_servo
        self.fast = cfg.fast_sync_read == "on"
        self.bus_load = check_rate(self.shape(), servo_hz, self.baud, cfg.max_bus_load, robot.name)
        self.feedback: dict[int, ServoFeedback] = {i: ServoFeedback() for i in self.ids}
        self.mode = "created"
        self._lock = threading.Lock()  # feedback, goals, mode
        self._io = threading.Lock()  # the port: one transaction at a time
        self._kick = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._layout = (PLAIN_ADDRESS, PLAIN_LENGTH)
        self._goal: dict[int, int] | None = None
        self._commanding = False
        self._finger_target_m: float | None = None
        self._torque = False
        self._estop_until = math.inf
        self._first_command = True
        self.ticks = 0
        self.background = background
        self.errors: list[str] = []
        self.port = DxlPort(cfg.port, self.baud, record_path=record_path)
        timer = latency_timer_ms(cfg.port)
        if timer is not None and timer > 1:
            self.log(
                f"{cfg.port}: the USB adapter's latency timer is {timer} ms: every reply waits "
                "for it (set it to 1: docs/servo-bus.md, 'On a real arm')"
            )

    # -- wire ---------------------------------------------------------------------------------

    def shape(self) -> TickShape:
        """The tick this driver runs (see :mod:`vote_ctrl.drivers.dynamixel.wire`)."""
        writes = [(len(self.arm), 4)]
        if self.gripper_servo is not None:
            writes.append((1, 2))
        return TickShape(
            tuple(writes), len(self.ids), TICK_LENGTH, self.fast, float(self.cfg.return_delay_us)
        )

    @property
    def label(self) -> str:
        return self.port.label

    # -- transactions (the caller holds self._io) ---------------------------------------------

    def _name(self, servo: ServoSpec) -> str:
        what = "the gripper" if servo.is_gripper else f"joint {servo.joint!r}"
        if servo.shadow_of is not None:
            what += f", shadow of servo {servo.shadow_of}"
        return f"servo {servo.dxl_id} ({what})"

    def _status(self, packet: bytes, servo: ServoSpec, what: str, reply_bytes: int = 0) -> p.Packet:
        status = self.port.transact(packet, self.cfg.reply_timeout_s, reply_bytes=reply_bytes)
        if status is None:
            raise DriverError(
                f"no reply from {self._name(servo)} on {self.label} within "
                f"{1e3 * self.cfg.reply_timeout_s:.0f} ms ({what}): is it powered and wired, and "
                f"does it run at {self.baud} bit/s?"
            )
        if status.error & 0x7F:
            raise DriverError(
                f"{self._name(servo)} refused {what}: {p.describe_error(status.error)}"
            )
        return status

    def _read(self, servo: ServoSpec, name: str) -> int:
        e = t.BY_NAME[name]
        status = self._status(p.read(servo.dxl_id, e.address, e.size), servo, f"reading {name}")
        if len(status.params) != e.size:
            raise DriverError(f"{self._name(servo)}: {name} came back {len(status.params)} bytes")
        return int.from_bytes(status.params, "little", signed=e.signed)

    def _write(self, servo: ServoSpec, name: str, value: int) -> None:
        e = t.BY_NAME[name]
        data = int(value).to_bytes(e.size, "little", signed=e.signed or value < 0)
        self._status(p.write(servo.dxl_id, e.address, data), servo, f"writing {name} = {value}")

    def _set(self, servo: ServoSpec, name: str, value: int) -> None:
        """Write ``name`` unless the servo already holds ``value`` (EEPROM wears)."""
        table = self.feedback[servo.dxl_id].table
        if table.get(name) != value:
            self._write(servo, name, value)
            table[name] = value

    # -- connect ------------------------------------------------------------------------------

    def connect(self) -> JointState:
        """Ping every servo, check its model, read its table; never writes."""
        if self.mode != "created":
            raise DriverError(f"connect() in state {self.mode!r}")
        fws = []
        with self._io:
            for s in self.spec.servos:
                status = self._status(p.ping(s.dxl_id), s, "ping")
                if len(status.params) != 3:
                    raise DriverError(
                        f"{self._name(s)}: a ping reply of {len(status.params)} bytes"
                    )
                number = status.params[0] | status.params[1] << 8
                if number != s.model.number:
                    other = t.MODEL_BY_NUMBER.get(number)
                    named = f"a {other.name}" if other else "an unknown model"
                    raise DriverError(
                        f"{self._name(s)} is {named} (model number {number}); robot.toml says "
                        f"{s.model.name} ({s.model.number})"
                    )
                fws.append(status.params[2])
                raw = self._status(
                    p.read(s.dxl_id, 0, TABLE_READ), s, "reading its control table"
                ).params
                if len(raw) != TABLE_READ:
                    raise DriverError(f"{self._name(s)}: its table came back {len(raw)} bytes")
                table = {
                    e.name: int.from_bytes(
                        raw[e.address : e.address + e.size], "little", signed=e.signed
                    )
                    for e in t.ENTRIES
                    if e.address + e.size <= TABLE_READ
                }
                fb = self.feedback[s.dxl_id]
                fb.table = table
                fb.position = table["present_position"]
                fb.velocity = table["present_velocity"]
                fb.current = table["present_current"]
                fb.hardware_error = table["hardware_error_status"]
                fb.sign = 1 if bool(table["drive_mode"] & t.DRIVE_REVERSE) == s.reverse else -1
                fb.t_s = self.clock.now()
        if self.cfg.fast_sync_read == "auto":
            self.fast = min(fws) >= 45
            self.bus_load = check_rate(
                self.shape(), self.servo_hz, self.baud, self.cfg.max_bus_load, self.robot.name
            )
        self.firmware = dict(zip(self.ids, fws, strict=True))
        self.mode = "connected"
        if self.background:
            self._thread = threading.Thread(target=self._run, name="dxl-bus", daemon=True)
            self._thread.start()
        return self.state()

    # -- enable -------------------------------------------------------------------------------

    def enable(self) -> None:
        """Bring the servos up (see the module docstring) and hold the measured pose."""
        if self.mode != "connected":
            raise DriverError(f"enable() in state {self.mode!r} (allowed: connected)")
        with self._io:
            for s in self.spec.servos:
                self._write(s, "torque_enable", 0)
                self.feedback[s.dxl_id].table["torque_enable"] = 0
                self._write(s, "bus_watchdog", 0)  # a trip left from before refuses goals
            for s in self.spec.servos:
                self._configure(s)
            for s in self.spec.servos:
                if s.shadow_of is not None:
                    self._calibrate_shadow(s)
            for s in self.spec.servos:
                err = self._read(s, "hardware_error_status")
                if err:
                    raise DriverError(
                        f"{self._name(s)} reports {t.describe_hardware_error(err)}: it keeps its "
                        "torque off until rebooted (power-cycle the arm); nothing was enabled"
                    )
            goal = {}
            for s in self.arm:
                # an unpowered arm may rest a tick past a limit: the servo refuses such a goal
                tab = self.feedback[s.dxl_id].table
                lo, hi = tab.get("min_position_limit", 0), tab.get("max_position_limit", 4095)
                present = self._read(s, "present_position")
                goal[s.dxl_id] = min(max(present, lo), hi)
                self._write(s, "goal_position", goal[s.dxl_id])
            if self.gripper_servo is not None:
                self._write(self.gripper_servo, "goal_pwm", 0)
            for s in self.spec.servos:
                self._write(s, "torque_enable", 1)
            self._torque = True
            wd = self.cfg.bus_watchdog_ms // 20
            if wd:
                for s in self.spec.servos:
                    self._write(s, "bus_watchdog", wd)
            for s in self.spec.servos:
                if self._read(s, "torque_enable") != 1:
                    raise DriverError(f"{self._name(s)} did not take torque on")
            with self._lock:
                for fb in self.feedback.values():
                    fb.sign = 1
                self._layout = (t.INDIRECT_DATA, TICK_LENGTH)
                self._goal = goal
                self._first_command = True
                self.mode = "enabled"
        # the feedback from before the Drive Modes were written is in the old frame: one tick
        # now, so read(), hold() and the first command see the joints as they are
        self.tick()

    def _configure(self, s: ServoSpec) -> None:
        drive = (t.DRIVE_REVERSE if s.reverse else 0) | (
            t.DRIVE_TIME_PROFILE if self.cfg.profile_ms and not s.is_gripper else 0
        )
        self._set(s, "return_delay_time", self.cfg.return_delay_us // 2)
        self._set(s, "drive_mode", drive)
        self._set(s, "operating_mode", t.MODE_PWM if s.is_gripper else t.MODE_POSITION)
        self._set(s, "secondary_id", s.shadow_of if s.shadow_of is not None else 255)
        # input voltage joins the shutdown causes (the factory default leaves it out): a
        # supply out of range stops the servo, and the driver sees it as a fault
        self._set(s, "shutdown", self.feedback[s.dxl_id].table.get("shutdown", 0x34) | 0x01)
        if not s.is_gripper:
            j = s.joint_index
            lo = self.robot.description.joints.lower_rad[j]
            hi = self.robot.description.joints.upper_rad[j]
            self._set(s, "min_position_limit", max(0, t.rad_to_tick(lo)))
            self._set(s, "max_position_limit", min(t.TICKS_PER_REV - 1, t.rad_to_tick(hi)))
        address = t.addr
        k = 0
        for name, size in TICK_BLOCK:
            for b in range(size):
                self._set(s, f"indirect_address_{k + 1}", address(name) + b)
                k += 1
        if not s.is_gripper:
            pv = self.cfg.profile_ms
            self._write(s, "profile_velocity", pv)
            self._write(s, "profile_acceleration", pv // 4)

    def _calibrate_shadow(self, s: ServoSpec) -> None:
        """Homing Offset so that the shadow reads what its master reads (the two shafts are
        one joint; a shadow that disagrees fights its master)."""
        assert s.shadow_of is not None
        master = self.spec.by_id(s.shadow_of)
        diff = self._read(master, "present_position") - self._read(s, "present_position")
        if diff:
            offset = self.feedback[s.dxl_id].table.get("homing_offset", 0) + diff
            self._write(s, "homing_offset", offset)
            self.feedback[s.dxl_id].table["homing_offset"] = offset

    # -- the servo tick -----------------------------------------------------------------------

    def _run(self) -> None:
        period = 1.0 / self.servo_hz
        while not self._stop.is_set():
            with self._lock:
                wait = 2.0 * period if self._commanding else period
            self._kick.wait(wait)
            self._kick.clear()
            if self._stop.is_set():
                break
            try:
                self.tick()
            except DriverError as exc:  # the port is gone: every servo is missing
                self.errors.append(str(exc))
                with self._lock:
                    for fb in self.feedback.values():
                        fb.fault = fb.fault or FAULT_NO_REPLY
                self._stop.wait(period)

    def tick(self) -> None:
        """One servo tick now: the goals and the gripper's PWM out, every servo's block in
        (the bus thread's work; see the module docstring)."""
        with self._lock:
            goal = dict(self._goal) if self._goal is not None and self._torque else None
            torque_off = self.mode == "estopped" and time.monotonic() >= self._estop_until
            pwm = self._gripper_pwm() if self._torque else None
            address, length = self._layout
        packets = []
        with self._io:
            if torque_off and self._torque:
                packets.append(
                    p.sync_write(t.addr("torque_enable"), 1, dict.fromkeys(self.ids, b"\0"))
                )
                with self._lock:
                    self._torque = False
                    self._goal = None
                goal = pwm = None
            if goal:
                goals = {i: p.u32(v) for i, v in goal.items()}
                packets.append(p.sync_write(t.addr("goal_position"), 4, goals))
            if pwm is not None and self.gripper_servo is not None:
                pwm_data = {self.gripper_servo.dxl_id: pwm.to_bytes(2, "little", signed=True)}
                packets.append(p.sync_write(t.addr("goal_pwm"), 2, pwm_data))
            packets.append(p.sync_read(address, length, self.ids, fast=self.fast))
            self.port.send(*packets)
            _, reply_bytes = sync_read_bytes(len(self.ids), length, fast=self.fast)
            # the replies come after every byte sent and every servo's Return Delay Time
            wire_bytes = sum(len(pk) for pk in packets) + reply_bytes
            delays = 1 if self.fast else len(self.ids)
            timeout = (
                wire_bytes * BITS_PER_BYTE / self.baud
                + delays * self.cfg.return_delay_us * 1e-6
                + self.cfg.read_margin_s
            )
            if self.fast:
                got = self.port.receive([p.BROADCAST_ID], timeout, reply_bytes=reply_bytes)
                entries: dict[int, tuple[int, bytes]] = {}
                fast = got.get(p.BROADCAST_ID)
                if fast is not None:
                    with contextlib.suppress(ValueError):
                        for dxl_id, err, raw in p.parse_fast_sync(fast.params, fast.error, length):
                            entries[dxl_id] = (err, raw)
            else:
                got = self.port.receive(self.ids, timeout, reply_bytes=reply_bytes)
                entries = {i: (pk.error, pk.params) for i, pk in got.items()}
        now = self.clock.now()
        with self._lock:
            self.ticks += 1
            for dxl_id in self.ids:
                self._update(dxl_id, entries.get(dxl_id), now, length)

    def _update(
        self, dxl_id: int, entry: tuple[int, bytes] | None, now: float, length: int
    ) -> None:
        fb = self.feedback[dxl_id]
        if entry is None or len(entry[1]) != length:
            fb.missed += 1
            if fb.missed >= self.cfg.missed_replies and not fb.fault:
                fb.fault = FAULT_NO_REPLY
            return
        err, data = entry
        fb.missed = 0
        fb.replies += 1
        fb.t_s = now
        if length == TICK_LENGTH:
            fb.hardware_error = data[0]
            fb.watchdog = int.from_bytes(data[1:2], "little", signed=True)
            fb.current = int.from_bytes(data[2:4], "little", signed=True)
            fb.velocity = int.from_bytes(data[4:8], "little", signed=True)
            fb.position = int.from_bytes(data[8:12], "little", signed=True)
        else:
            fb.current = int.from_bytes(data[0:2], "little", signed=True)
            fb.velocity = int.from_bytes(data[2:6], "little", signed=True)
            fb.position = int.from_bytes(data[6:10], "little", signed=True)
        if fb.fault:
            return
        if fb.hardware_error:
            fb.fault = fb.hardware_error
        elif err & p.ALERT:
            fb.fault = FAULT_ALERT
        elif fb.watchdog < 0 and self.mode == "enabled":
            fb.fault = FAULT_WATCHDOG

    def _gripper_pwm(self) -> int | None:
        g = self.gripper_servo
        if g is None or self._finger_target_m is None:
            return None
        finger = self.spec.gripper.finger_m(t.tick_to_rad(self.feedback[g.dxl_id].position))
        return self.spec.gripper.pwm(self._finger_target_m, finger)

    # -- state --------------------------------------------------------------------------------

    def state(self) -> JointState:
        """The latest feedback: ``t_s`` is the oldest arm or gripper servo's stamp (a silent
        servo ages the whole state); shadows' faults count on their joint."""
        with self._lock:
            q = np.zeros(self.n)
            qd = np.zeros(self.n)
            tau = np.zeros(self.n)
            faults = np.zeros(self.n, dtype=np.int64)
            stamps = []
            for s in self.arm:
                fb = self.feedback[s.dxl_id]
                j = s.joint_index
                q[j] = fb.sign * t.tick_to_rad(fb.position)
                qd[j] = fb.sign * fb.velocity * t.VELOCITY_UNIT_RAD_S
                tau[j] = self._torque_nm(s, fb.current)
                faults[j] = fb.fault
                stamps.append(fb.t_s)
            for s in self.spec.servos:
                fb = self.feedback[s.dxl_id]
                if s.shadow_of is not None and fb.fault and not faults[s.joint_index]:
                    faults[s.joint_index] = fb.fault
            gripper = float("nan")
            g = self.gripper_servo
            if g is not None:
                fb = self.feedback[g.dxl_id]
                stamps.append(fb.t_s)
                finger = self.spec.gripper.finger_m(t.tick_to_rad(fb.position))
                gripper = self.robot.gripper.open_fraction(finger)
                if fb.fault and not faults.any():
                    faults[-1] = fb.fault
        return JointState(
            t_s=float(min(stamps)), q=q, qd=qd, tau=tau, gripper=gripper, faults=faults
        )

    @staticmethod
    def _torque_nm(s: ServoSpec, raw: int) -> float:
        if s.model.has_current:
            kt = s.model.stall_torque_nm / STALL_CURRENT_A[True]
            return raw * t.CURRENT_UNIT_A * kt
        return raw * 1e-3 * s.model.stall_torque_nm

    def read(self) -> JointState:
        """The latest feedback (never blocks; the bus thread updates it)."""
        if self.mode not in ("connected", "enabled", "estopped"):
            raise DriverError(f"read() in state {self.mode!r}")
        return self.state()

    # -- commands -----------------------------------------------------------------------------

    def command(self, q: np.ndarray, qd: np.ndarray, tau_ff: np.ndarray | None = None) -> None:
        """One servo tick's goal (joint positions, rad); ``qd`` is checked, ``tau_ff`` unused
        (position servos)."""
        if self.mode != "enabled":
            raise DriverError(f"command() in state {self.mode!r} (allowed: enabled)")
        q_arr, _ = command_arrays(q, qd, self.n)
        if self._first_command:
            self._first_command = False
            err = np.abs(q_arr - self.state().q)
            if float(err.max()) > FIRST_COMMAND_TOL_RAD:
                j = int(np.argmax(err))
                self.estop()
                raise DriverError(
                    f"first command differs from the measured pose by {err[j]:.3f} rad on joint "
                    f"{self.robot.joint_names[j]!r} (tolerance {FIRST_COMMAND_TOL_RAD} rad): "
                    "refused"
                )
        goal = {s.dxl_id: t.rad_to_tick(float(q_arr[s.joint_index])) for s in self.arm}
        with self._lock:
            self._goal = goal
            self._commanding = True
        self._kick.set()

    def set_gripper(self, open_fraction: float) -> None:
        """Gripper target: open fraction in [0, 1] (1 = open) -> finger position (m), from the
        linkage's closed end to the robot's open finger."""
        if not math.isfinite(open_fraction):
            raise ValueError("gripper target must be finite")
        g = self.robot.gripper
        f = min(max(open_fraction, 0.0), 1.0)
        # closed means the linkage's end: the loop squeezes whatever the jaw holds (a target at
        # the contact would hold it with no force)
        lo = self.spec.gripper.finger_m(-math.pi / 2)
        with self._lock:
            self._finger_target_m = lo + f * (g.open_m - lo)

    def hold(self) -> None:
        """Keep the measured pose (the bus thread keeps writing it)."""
        if self.mode != "enabled":
            return
        with self._lock:
            self._goal = {s.dxl_id: self.feedback[s.dxl_id].position for s in self.arm}
            self._commanding = False

    def estop(self) -> None:
        """Hold the measured pose for ``estop_hold_s``, then torque off."""
        if self.mode not in ("enabled", "connected"):
            return
        with self._lock:
            if self._torque:
                self._goal = {s.dxl_id: self.feedback[s.dxl_id].position for s in self.arm}
            self._commanding = False
            self._estop_until = time.monotonic() + self.cfg.estop_hold_s
            self.mode = "estopped"
        self._kick.set()

    def close(self) -> None:
        """Torque off (if it was on), stop the bus thread, release the port. Idempotent."""
        if self.mode == "closed":
            return
        self._stop.set()
        self._kick.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._torque:
            with self._io, contextlib.suppress(DriverError):
                self.port.send(
                    p.sync_write(t.addr("torque_enable"), 1, dict.fromkeys(self.ids, b"\0"))
                )
                time.sleep(0.002)  # the packet's wire time before the port closes
            self._torque = False
        self.mode = "closed"
        self.port.close()

    # -- reports ------------------------------------------------------------------------------

    def describe_fault(self, code: int) -> str:
        """Words for a fault code."""
        if code == FAULT_NO_REPLY:
            return f"no reply for {self.cfg.missed_replies} servo ticks"
        if code == FAULT_WATCHDOG:
            return "bus watchdog tripped"
        if code == FAULT_ALERT:
            return "hardware alert"
        return t.describe_hardware_error(code)

    def fault_messages(self) -> list[str]:
        """One line per faulted servo (for the run's summary)."""
        out = list(self.errors[:1])
        with self._lock:
            for s in self.spec.servos:
                fb = self.feedback[s.dxl_id]
                if fb.fault:
                    out.append(f"{self._name(s)}: {self.describe_fault(fb.fault)}")
        return out

    def check_rows(self) -> list[dict[str, object]]:
        """One row per servo as ``connect`` read it (``hw --check``): positions in the joint
        frame (a servo not yet reversed by its Drive Mode mirrored back; the gripper's is its
        horn angle)."""
        rows: list[dict[str, object]] = []
        with self._lock:
            for s in self.spec.servos:
                fb = self.feedback[s.dxl_id]
                tab = fb.table
                err = tab.get("hardware_error_status", 0)
                rows.append(
                    {
                        "joint": s.joint + (" (shadow)" if s.shadow_of is not None else ""),
                        "id": s.dxl_id,
                        "model": s.model.name,
                        "firmware": self.firmware.get(s.dxl_id),
                        "position_rad": round(fb.sign * t.tick_to_rad(fb.position), 4),
                        "temperature_c": tab.get("present_temperature"),
                        "voltage_v": round(0.1 * tab.get("present_input_voltage", 0), 1),
                        "torque": bool(tab.get("torque_enable")),
                        "error": t.describe_hardware_error(err) if err else None,
                    }
                )
        return rows

    def stats(self) -> dict[str, object]:
        """Counters for the run's summary (JSON-ready)."""
        st = self.port.stats
        with self._lock:
            replies = {str(i): fb.replies for i, fb in self.feedback.items()}
        return {
            "port": self.port.path,
            "baud": self.baud,
            "ticks": self.ticks,
            "fast_sync_read": self.fast,
            "tx_packets": st.tx_packets,
            "rx_packets": st.rx_packets,
            "junk_bytes": st.junk_bytes,
            "bad_crc": st.bad_crc,
            "timeouts": st.timeouts,
            "replies": replies,
            "bus_load": round(self.bus_load, 4),
        }
