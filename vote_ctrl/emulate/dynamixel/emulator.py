"""A DYNAMIXEL arm on a pty: the servos' tables and firmware, the wire's time, faults, and
MuJoCo physics.

:class:`DxlEmulator` puts the robot's ``[robot.servos]`` (one :class:`~.servo.Servo` each, at
their robot.toml IDs and the bus's baud rate) on a pty (:mod:`.wire`): a client (the vendor
SDK, our driver) opens :attr:`DxlEmulator.port` as it would a USB adapter. Packets are
answered on the wire thread (:mod:`.instructions`); a timer at the physics' timestep runs the
profiles and commands the joints (:mod:`.arm`), the Bus Watchdogs, and the scheduled faults
(:mod:`vote_ctrl.emulate.faults`); the physics runs in its own thread
(:class:`~vote_ctrl.emulate.physics.ArmPhysics`). In-process (tests, benchmarks) or as
``vote-ctrl emulate --robot widowx``.

Faults: ``overtemp`` / ``overload`` (= ``overcurrent``) / ``voltage``:ID@T raise that hardware
error (Present Temperature or Input Voltage reads out of limits until reboot; an error counts
only where the servo's Shutdown enables it: the default 0x34 leaves input voltage out),
``watchdog:ID@T`` trips its Bus Watchdog, ``stuck:ID@T`` locks its joint, ``freeze:ID@T``
freezes its feedback, ``silent:ID`` silences it, ``garbage:R`` sends R bursts of noise per
second, ``drop:P`` loses packets, ``delay:S`` delays replies, ``busoff@T`` silences the bus.
"""

from __future__ import annotations

import random
import threading
import time
import traceback
from pathlib import Path

from vote_ctrl.drivers.dynamixel.protocol import Packet
from vote_ctrl.drivers.dynamixel.table import (
    BAUD_CODES,
    HW_INPUT_VOLTAGE,
    HW_OVERHEATING,
    HW_OVERLOAD,
)
from vote_ctrl.emulate.dynamixel.arm import DxlArm
from vote_ctrl.emulate.dynamixel.instructions import READS, ServoChain
from vote_ctrl.emulate.dynamixel.servo import Servo
from vote_ctrl.emulate.dynamixel.wire import DxlStats, PtyWire
from vote_ctrl.emulate.faults import Fault, FaultPlan
from vote_ctrl.emulate.physics import ArmPhysics
from vote_ctrl.robot.model import Robot
from vote_ctrl.sim.scene import SimScene, build_scene, task_for_robot
from vote_ctrl.sim.tasks import Episode, TaskSpec, sample_episode

__all__ = ["DxlEmulator", "DxlStats"]

_ONE_SHOT = ("overtemp", "overcurrent", "overload", "voltage", "watchdog", "stuck", "freeze")


class DxlEmulator:
    """The robot's DYNAMIXEL servos on a pty.

    Args:
        robot: the robot (its ``[robot.servos]`` table).
        baud: the bus's rate, bit/s (a servo Baud Rate: 57600, 1M, 2M, 3M, 4M, ...); None:
            the robot's.
        task: host the task's objects (None: the arm alone on the table).
        seed: the episode's seed (object placement) and the noise's.
        faults: faults to inject (more can be added to :attr:`faults` while it runs).
        q0: initial joints (rad), default the robot's sleep pose.
        link: make a symlink to the pty here (:attr:`port` is then the link).
        record_path: a log of every chunk on the wire (time, direction, hex).
        firmware: every servo's Firmware Version (Fast Sync Read from 45).
        wire_time: model the wire's time (False: replies as fast as the pty goes).
    """

    def __init__(
        self,
        robot: Robot,
        *,
        baud: int | None = None,
        task: TaskSpec | None = None,
        seed: int = 0,
        faults: tuple[Fault, ...] = (),
        q0: object = None,
        link: str | Path | None = None,
        record_path: Path | None = None,
        firmware: int = 46,
        wire_time: bool = True,
    ) -> None:
        spec = robot.description.servos
        if spec is None:
            raise ValueError(f"robot {robot.name!r} has no [robot.servos] table: no bus to emulate")
        self.robot = robot
        self.spec = spec
        self.baud = baud or spec.baud
        if self.baud not in BAUD_CODES:
            rates = ", ".join(str(b) for b in BAUD_CODES)
            raise ValueError(f"baud {self.baud} is no DYNAMIXEL Baud Rate ({rates})")
        if task is not None:
            task = task_for_robot(task, robot)
        self.task = task
        self.episode: Episode | None = sample_episode(task, seed) if task is not None else None
        self.scene: SimScene = build_scene(robot, task)
        self.physics = ArmPhysics(self.scene, episode=self.episode, q0=q0)  # type: ignore[arg-type]
        code = BAUD_CODES[self.baud]
        self.servos = tuple(Servo(s, baud_code=code, firmware=firmware) for s in spec.servos)
        self._by_id = {s.spec.dxl_id: s for s in self.servos}
        self.arm = DxlArm(self.physics, spec, self.servos)
        self.faults = FaultPlan(tuple(faults))
        self.stats = DxlStats()
        self.wire_time = wire_time
        self._t0 = time.monotonic()
        self.chain = ServoChain(self.servos, code, silent=self._silent)
        self._lock = threading.Lock()
        self._rng = random.Random(seed)
        self._fired: set[int] = set()
        self._stop = threading.Event()
        self.wire = PtyWire(
            self.baud,
            self._on_packet,
            self.stats,
            link=link,
            record_path=record_path,
            wire_time=wire_time,
            garbage_rate=lambda: self.faults.value("garbage", self.time_s),
            seed=seed,
        )
        self.port: str = self.wire.port
        """What a client opens (the link if one was asked for, else the pty's slave)."""
        self.physics.start()
        self._timer = threading.Thread(target=self._run_timer, name="dxl-timer", daemon=True)
        self._timer.start()

    # -- what tests read ------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Seconds since the emulator started (the faults' clock)."""
        return time.monotonic() - self._t0

    @property
    def pty_path(self) -> str:
        """The pty's slave device (/dev/pts/N)."""
        return self.wire.pty_path

    def servo(self, dxl_id: int) -> Servo:
        """The servo of power-up ID ``dxl_id`` (robot.toml): ``.read(name)`` reads an entry
        (live values are at most a few ms old)."""
        try:
            return self._by_id[dxl_id]
        except KeyError:
            raise KeyError(f"no servo with ID {dxl_id} (IDs {sorted(self._by_id)})") from None

    # -- packets --------------------------------------------------------------------------------

    def _silent(self, dxl_id: int) -> bool:
        return self.faults.on("silent", self.time_s, dxl_id)

    def _on_packet(self, p: Packet, end_s: float) -> list[tuple[float, bytes]]:
        now = self.time_s
        if self.faults.on("busoff", now):
            return []
        drop = self.faults.value("drop", now)
        if drop and self._rng.random() < drop:
            self.stats.dropped += 1
            return []
        with self._lock:
            if p.inst in READS:
                self.arm.refresh_changed(time.monotonic())
            replies = self.chain.handle(p, end_s)
        self.stats.ignored_silent = self.chain.ignored_silent
        self.stats.error_replies = self.chain.errors
        delay = self.faults.value("delay", now)
        out = []
        for r in replies:
            out.append(((r.delay_s if self.wire_time else 0.0) + delay, r.data))
            delay = 0.0
        return out

    # -- the timer: profiles, watchdogs, faults -------------------------------------------------

    def _run_timer(self) -> None:
        period = self.physics.timestep_s
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._timer_step()
            except Exception:  # a bug must not stop the servos' clocks: say it, go on
                self.stats.internal_errors += 1
                traceback.print_exc()
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()

    def _timer_step(self) -> None:
        self._fire_faults(self.time_s)
        mono = time.monotonic()
        with self._lock:
            for s in self.servos:
                if s.watchdog_due(mono):
                    s.trip_watchdog()
            self.arm.tick(mono)
            self.arm.refresh(mono)

    def _fire_faults(self, now: float) -> None:
        for i, f in enumerate(self.faults.faults):
            if i in self._fired or f.kind not in _ONE_SHOT or not f.active(now):
                continue
            self._fired.add(i)
            s = self._by_id.get(f.motor) if f.motor is not None else None
            if s is None:
                continue
            with self._lock:
                self._apply_fault(f, s)

    def _apply_fault(self, f: Fault, s: Servo) -> None:
        if f.kind == "overtemp":
            s.sensor_faults["present_temperature"] = s.read("temperature_limit") + 5
            s.trip(HW_OVERHEATING)
        elif f.kind in ("overload", "overcurrent"):
            s.trip(HW_OVERLOAD)
        elif f.kind == "voltage":
            s.sensor_faults["present_input_voltage"] = max(0, s.read("min_voltage_limit") - 10)
            s.trip(HW_INPUT_VOLTAGE)
        elif f.kind == "watchdog":
            s.trip_watchdog()
        elif f.kind == "stuck":
            self.arm.stick(s.spec.dxl_id)
        elif f.kind == "freeze":
            self.arm.frozen.add(s.spec.dxl_id)
        s.dirty = True

    # -- life cycle -----------------------------------------------------------------------------

    def close(self) -> None:
        """Stop every thread, remove the link, close the pty. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._timer.join(timeout=2.0)
        self.wire.close()
        self.physics.stop()

    def __enter__(self) -> DxlEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
