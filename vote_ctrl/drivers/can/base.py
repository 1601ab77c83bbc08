"""What the CAN arm drivers share: the bus, per-joint feedback, the bus-load check, a keeper.

A CAN driver (:class:`~vote_ctrl.drivers.can.damiao_driver.DamiaoDriver`,
:class:`~vote_ctrl.drivers.can.piper_driver.PiperDriver`) implements the
:class:`~vote_ctrl.drivers.base.Driver` protocol over :class:`~vote_ctrl.drivers.can.bus.CanBus`:

- feedback arrives on the bus's Notifier thread and lands in :class:`MotorFeedback`, one per
  motor, stamped with the clock's time; :meth:`CanDriver.read` reports ``t_s`` = the OLDEST
  joint's stamp, so the servo stage's feedback watchdog (``[watchdog] feedback_timeout_s``)
  catches a single silent joint; ``faults`` holds a non-zero code per faulted joint
  (:data:`FAULT_BUS_OFF`, :data:`FAULT_DISABLED`, or the motor's own error code);
- the keeper thread sends hold or damping frames at the servo rate while the control loop is
  not commanding (after ``hold()``, during an e-stop's damped phase), so a motor's command
  timeout never fires on an arm that should be holding;
- states: created -> connect() (reads, never moves) -> connected -> enable() -> enabled ->
  estop() -> estopped; close() disables and releases the bus.

Units: rad, rad/s, N.m; times in the clock's seconds.
"""

from __future__ import annotations

import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vote_ctrl.drivers.base import (
    FIRST_COMMAND_TOL_RAD,
    DriverError,
    JointState,
    command_arrays,
)
from vote_ctrl.drivers.can.airtime import bus_load, max_rate_hz
from vote_ctrl.drivers.can.bus import CanBus
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.robot.model import Robot
from vote_ctrl.robot.motors import MotorSpec, MotorsSpec
from vote_ctrl.timing.clock import Clock

FloatArray = npt.NDArray[np.float64]

FAULT_BUS_OFF = 0x100
"""Fault code of every joint when the bus went off."""
FAULT_DISABLED = 0x200
"""Fault code of a joint whose motor reports itself disabled while it should be enabled."""


@dataclass
class MotorFeedback:
    """The latest reply of one motor (motor frame converted to the joint frame by the driver).

    Attributes:
        t_s: clock time the reply arrived (-inf: never).
        q, qd, tau: joint position (rad), velocity (rad/s), torque (N.m).
        status: the protocol's status code of the motor (see each driver).
        fault: 0, or a fault code (the motor's error, FAULT_DISABLED).
        temp_c: (driver, motor) temperatures, C.
        replies: replies received.
    """

    t_s: float = -np.inf
    q: float = 0.0
    qd: float = 0.0
    tau: float = 0.0
    status: int = 0
    fault: int = 0
    fault_t_s: float = np.inf
    """Clock time the current fault was first seen (inf: none)."""
    temp_c: tuple[float, float] = (float("nan"), float("nan"))
    replies: int = 0


def check_bus_rate(
    cfg: CanConfig, servo_hz: float, frames_per_cycle: int, what: str, *, n_bytes: int = 8
) -> float:
    """The bus load of ``frames_per_cycle`` frames per servo tick at ``servo_hz``; DriverError
    when it exceeds ``cfg.max_bus_load`` (naming the highest rate the bus carries)."""
    kw = {"fd": cfg.fd, "data_bitrate": cfg.data_bitrate}
    load = bus_load(servo_hz, frames_per_cycle, n_bytes, cfg.bitrate, **kw)  # type: ignore[arg-type]
    if load > cfg.max_bus_load:
        best = max_rate_hz(frames_per_cycle, n_bytes, cfg.bitrate, max_load=cfg.max_bus_load, **kw)  # type: ignore[arg-type]
        kind = (
            f"CAN FD {cfg.bitrate / 1e6:g}/{cfg.data_bitrate / 1e6:g} Mbit/s"
            if cfg.fd
            else (f"classic CAN {cfg.bitrate / 1e6:g} Mbit/s")
        )
        raise DriverError(
            f"servo rate {servo_hz:g} Hz needs {100 * load:.0f} % of a {kind} bus for {what} "
            f"({frames_per_cycle} frames a tick); the bus carries at most {best:.0f} Hz at "
            f"{100 * cfg.max_bus_load:.0f} % load (set control.servo_hz, or can.fd/data_bitrate)"
        )
    return load


class CanDriver:
    """The shared part of the CAN arm drivers (see the module docstring).

    Args:
        robot: the robot (its ``[robot.motors]`` table).
        cfg: the ``[can]`` section.
        servo_hz: the control loop's servo rate (bus-load check, keeper rate).
        clock: the run's clock (feedback stamps).
        record_path: candump ``.log`` of the bus traffic (None: not recorded).
        log: where warnings go (default: ``warnings.warn``).
    """

    def __init__(
        self,
        robot: Robot,
        cfg: CanConfig,
        servo_hz: float,
        clock: Clock,
        *,
        record_path: Path | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        motors = robot.description.motors
        if motors is None:
            raise DriverError(f"robot {robot.name!r} has no [robot.motors] table")
        self.robot = robot
        self.motors: MotorsSpec = motors
        self.cfg = cfg
        self.servo_hz = servo_hz
        self.clock = clock
        self.log = log or (lambda msg: warnings.warn(msg, stacklevel=3))
        self.n = robot.n_joints
        self.bus_load = check_bus_rate(cfg, servo_hz, self.tick_frames(motors), robot.name)
        self.feedback: dict[int, MotorFeedback] = {m.motor_id: MotorFeedback() for m in motors.all}
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self.mode = "created"
        self._first_command = True
        self._keeper_mode: str | None = None
        self._keeper_until = np.inf
        self._keeper_stop = threading.Event()
        self._keeper: threading.Thread | None = None
        self.garbage = 0
        self.unknown_frames = 0
        self._setup()
        self.bus = CanBus(cfg, self._on_frame, record_path=record_path, name="driver")

    bus_kind = "can"

    @property
    def label(self) -> str:
        """The bus, for messages (interface:channel)."""
        return self.bus.label

    def check_rows(self) -> list[dict[str, object]]:
        """One row per motor as ``connect`` read it (``hw --check``): position (the gripper:
        its opening), temperatures, status and error."""
        state = self.state()
        rows: list[dict[str, object]] = []
        for j, name in enumerate(self.robot.joint_names):
            m = self.motors.joints[j]
            fb = self.feedback[m.motor_id]
            rows.append(
                {
                    "joint": name,
                    "motor_id": m.motor_id,
                    "position_rad": round(float(state.q[j]), 5),
                    "temperature_c": [round(t, 1) for t in fb.temp_c],
                    "status": fb.status,
                    "error": self.describe_fault(fb) if fb.fault else None,
                }
            )
        if self.motors.gripper is not None:
            g = self.motors.gripper.motor
            fb = self.feedback[g.motor_id]
            rows.append(
                {
                    "joint": "gripper",
                    "motor_id": g.motor_id,
                    "position_rad": None,
                    "opening": round(float(state.gripper), 4),
                    "temperature_c": [round(t, 1) for t in fb.temp_c],
                    "status": fb.status,
                    "error": self.describe_fault(fb) if fb.fault else None,
                }
            )
        return rows

    def _setup(self) -> None:
        """The subclass's own state, made before the bus opens (frames may arrive at once)."""

    def tick_frames(self, motors: MotorsSpec) -> int:
        """Frames on the bus per servo tick (both directions), for the bus-load check."""
        raise NotImplementedError

    # -- receiving (Notifier thread) ----------------------------------------------------------

    def _on_frame(self, t_rx: float, arbitration_id: int, data: bytes) -> None:
        raise NotImplementedError

    def _wait(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Wait (bus thread updates) until ``done()`` or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        with self._arrived:
            while not done():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._arrived.wait(left)
        return True

    def _no_reply(self, motor: MotorSpec, what: str = "") -> DriverError:
        ms = 1e3 * self.cfg.reply_timeout_s
        name = "the gripper" if motor.joint == "gripper" else f"joint {motor.joint!r}"
        return DriverError(
            f"no reply from motor 0x{motor.motor_id:02X} ({name}) on {self.cfg.channel} within "
            f"{ms:.0f} ms{what}: is it powered and wired, and is the bus at "
            f"{self.cfg.bitrate} bit/s?"
        )

    # -- state --------------------------------------------------------------------------------

    def _require(self, call: str, *allowed: str) -> None:
        if self.mode not in allowed:
            raise DriverError(f"{call}() in state {self.mode!r} (allowed: {', '.join(allowed)})")

    def state(self) -> JointState:
        """The latest feedback as a JointState (see the module docstring)."""
        with self._lock:
            fbs = [self.feedback[m.motor_id] for m in self.motors.joints]
            q = np.array([f.q for f in fbs])
            qd = np.array([f.qd for f in fbs])
            tau = np.array([f.tau for f in fbs])
            faults = np.array([f.fault for f in fbs], dtype=np.int64)
            stamps = [f.t_s for f in fbs]
            gripper = float("nan")
            if self.motors.gripper is not None:
                g = self.feedback[self.motors.gripper.motor.motor_id]
                stamps.append(g.t_s)
                gripper = self._gripper_fraction(g)
                if g.fault and not faults.any():
                    faults[-1] = g.fault
        if self.bus.bus_off:
            faults[:] = FAULT_BUS_OFF
        return JointState(
            t_s=float(min(stamps)), q=q, qd=qd, tau=tau, gripper=gripper, faults=faults
        )

    def _gripper_fraction(self, fb: MotorFeedback) -> float:
        raise NotImplementedError

    def read(self) -> JointState:
        """The latest feedback (never blocks; the bus thread updates it)."""
        self._require("read", "connected", "enabled", "estopped")
        return self.state()

    def fault_messages(self) -> list[str]:
        """One line per faulted motor (for the run's summary)."""
        out = []
        if self.bus.bus_off:
            out.append(str(self.bus.bus_off_reason))
        with self._lock:
            for m in self.motors.all:
                f = self.feedback[m.motor_id]
                if f.fault:
                    out.append(f"motor 0x{m.motor_id:02X} ({m.joint}): {self.describe_fault(f)}")
        return out

    def describe_fault(self, fb: MotorFeedback) -> str:
        """Words for a feedback's fault code."""
        return {FAULT_DISABLED: "disabled while enabled", FAULT_BUS_OFF: "bus off"}.get(
            fb.fault, f"fault code 0x{fb.fault:X}"
        )

    def command_vectors(self, q: npt.ArrayLike, qd: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``q``, ``qd`` as float64 (n,); ValueError unless both are finite and of that shape.
        A command the driver refuses never reaches the bus."""
        self._require("command", "enabled")
        q_arr, qd_arr = command_arrays(q, qd, self.n)
        self.check_first_command(q_arr)
        return q_arr, qd_arr

    def check_first_command(self, q: np.ndarray) -> None:
        """The first command after enable must equal the measured pose (libfranka's rule)."""
        if not self._first_command:
            return
        self._first_command = False
        measured = self.state().q
        err = np.abs(np.asarray(q) - measured)
        if float(err.max()) > FIRST_COMMAND_TOL_RAD:
            j = int(np.argmax(err))
            self.mode = "estopped"
            self._estop_frames()
            raise DriverError(
                f"first command differs from the measured pose by {err[j]:.3f} rad on joint "
                f"{self.robot.joint_names[j]!r} (tolerance {FIRST_COMMAND_TOL_RAD} rad): refused"
            )

    # -- the Driver protocol (each driver's own) ----------------------------------------------

    def connect(self) -> JointState:
        """Read every joint; never moves, enables nothing."""
        raise NotImplementedError

    def enable(self) -> None:
        """Energize, confirm from feedback, hold the measured pose."""
        raise NotImplementedError

    def command(self, q: np.ndarray, qd: np.ndarray, tau_ff: np.ndarray | None = None) -> None:
        """One servo tick's setpoint."""
        raise NotImplementedError

    def set_gripper(self, open_fraction: float) -> None:
        """Gripper target, open fraction in [0, 1]."""
        raise NotImplementedError

    def hold(self) -> None:
        """Keep the measured pose."""
        raise NotImplementedError

    def estop(self) -> None:
        """Stop: damped, then disabled."""
        raise NotImplementedError

    # -- the keeper ---------------------------------------------------------------------------

    def _start_keeper(self, mode: str, duration_s: float = np.inf) -> None:
        with self._lock:
            self._keeper_mode = mode
            self._keeper_until = time.monotonic() + duration_s
        if self._keeper is None:
            self._keeper = threading.Thread(target=self._keep, name="can-keeper", daemon=True)
            self._keeper.start()

    def _stop_keeper(self) -> None:
        with self._lock:
            self._keeper_mode = None

    def _keep(self) -> None:
        period = 1.0 / self.servo_hz
        next_t = time.monotonic()
        while not self._keeper_stop.is_set():
            with self._lock:
                mode, until = self._keeper_mode, self._keeper_until
            if mode is not None:
                if time.monotonic() >= until:
                    self._keeper_expired(mode)
                    with self._lock:
                        if self._keeper_mode == mode:
                            self._keeper_mode = None
                elif mode == "hold":
                    self._hold_frames()
                else:
                    self._estop_frames()
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()

    def _keeper_expired(self, mode: str) -> None:
        """The damped phase of an e-stop ended: the subclass disables."""

    def _hold_frames(self) -> None:
        raise NotImplementedError

    def _estop_frames(self) -> None:
        raise NotImplementedError

    def _disable_frames(self) -> None:
        raise NotImplementedError

    # -- the Driver protocol's end ------------------------------------------------------------

    def close(self) -> None:
        """Disable the motors (if they were energized) and release the bus. Idempotent."""
        if self.mode == "closed":
            return
        self._keeper_stop.set()
        if self._keeper is not None:
            self._keeper.join(timeout=1.0)
        if self.mode in ("enabled", "estopped"):
            self.mode = "closing"  # the disable's replies (status 0) are not faults
            self._disable_frames()
            time.sleep(0.01)  # let the replies land in the record
        self.mode = "closed"
        self.bus.close()

    def stats(self) -> dict[str, object]:
        """Counters for the run's summary (JSON-ready)."""
        with self._lock:
            replies = {f"0x{m:02X}": f.replies for m, f in self.feedback.items()}
        return {
            **self.bus.stats(),
            "garbage_frames": self.garbage,
            "unknown_frames": self.unknown_frames,
            "replies": replies,
            "bus_load": round(self.bus_load, 4),
            "bus_off": self.bus.bus_off_reason,
        }
