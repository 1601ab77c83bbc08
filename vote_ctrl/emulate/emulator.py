"""An arm's firmware on a CAN bus: the bus, the wire's time, faults, and MuJoCo physics.

:class:`Emulator` puts one emulated arm (:class:`~vote_ctrl.emulate.damiao.DamiaoArm` or
:class:`~vote_ctrl.emulate.piper.PiperArm`, chosen by the robot's ``[robot.motors] protocol``)
on the bus of ``[can]``. Frames are received on the bus adapter's Notifier thread, booked on
the wire timeline (:mod:`vote_ctrl.emulate.timeline`) and answered no earlier than the wire
allows; a 1 kHz thread runs the firmware's timers (command timeouts, PiPER's periodic
feedback) and the scheduled faults (:mod:`vote_ctrl.emulate.faults`); the physics runs in its
own thread (:class:`~vote_ctrl.emulate.physics.ArmPhysics`).

In-process on ``virtual`` (tests) or as its own process on ``udp_multicast``
(``vote-ctrl emulate``). With a task the physics holds the task's objects (the episode drawn
from the seed) and :class:`~vote_ctrl.emulate.scene_link.SceneServer` serves the whole state on
loopback (emulator-only: the scripted expert and the success check read object state no real
arm has).
"""

from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from vote_ctrl.drivers.can.bus import CAN_ERR_BUSOFF, CanBus
from vote_ctrl.drivers.can.frames import Frame
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate.faults import Fault, FaultPlan
from vote_ctrl.emulate.physics import ArmPhysics
from vote_ctrl.emulate.timeline import TURNAROUND_S, FrameSender, WireTimeline
from vote_ctrl.robot.model import Robot
from vote_ctrl.sim.scene import SimScene, build_scene, task_for_robot
from vote_ctrl.sim.tasks import Episode, TaskSpec, sample_episode

TICK_S = 0.001
"""Period of the firmware timer thread, s."""


class Firmware(Protocol):
    """What the emulator needs of an arm's firmware."""

    garbage: int

    def handle(self, arbitration_id: int, data: bytes, now_s: float) -> list[Frame]: ...

    def tick(self, now_s: float) -> None: ...

    def inject_error(self, motor_id: int, code: int) -> None: ...

    def freeze(self, motor_id: int) -> None: ...


class Periodic(Protocol):
    """Firmware that also publishes feedback on its own (PiPER)."""

    def periodic(self, now_s: float) -> list[Frame]: ...


@dataclass
class EmulatorStats:
    """Counters of one emulator run."""

    received: int = 0
    dropped: int = 0
    ignored_silent: int = 0
    replies: int = 0
    garbage_sent: int = 0


class Emulator:
    """One emulated arm on one bus.

    Args:
        robot: the robot (its ``[robot.motors]`` table says which firmware).
        can_cfg: the bus (interface, channel, bit rates: the wire timeline uses them).
        task: host the task's objects (None: the arm alone on the table).
        seed: the episode's seed (object placement).
        faults: faults to inject (more can be added to :attr:`faults` while it runs).
        q0: initial joints (rad), default the robot's sleep pose.
        record_path: candump ``.log`` of everything the emulator saw and sent.
    """

    def __init__(
        self,
        robot: Robot,
        can_cfg: CanConfig,
        *,
        task: TaskSpec | None = None,
        seed: int = 0,
        faults: tuple[Fault, ...] = (),
        q0: object = None,
        record_path: Path | None = None,
    ) -> None:
        motors = robot.description.motors
        if motors is None:
            raise ValueError(f"robot {robot.name!r} has no [robot.motors] table: no bus to emulate")
        self.robot = robot
        self.cfg = can_cfg
        if task is not None:
            task = task_for_robot(task, robot)  # the robot's placement, as sim draws it
        self.task = task
        self.episode: Episode | None = sample_episode(task, seed) if task is not None else None
        self.scene: SimScene = build_scene(robot, task)
        self.physics = ArmPhysics(self.scene, episode=self.episode, q0=q0)  # type: ignore[arg-type]
        self.faults = FaultPlan(tuple(faults))
        self.stats = EmulatorStats()
        self.firmware: Firmware
        if motors.protocol == "damiao_mit":
            from vote_ctrl.emulate.damiao import DamiaoArm

            self.firmware = DamiaoArm(self.physics, motors.joints, motors.gripper)
            self._silent_ids = self._damiao_target
        else:
            from vote_ctrl.emulate.piper import PiperArm

            self.firmware = PiperArm(self.physics, motors.joints, faults=self.faults)
            self._silent_ids = self._no_target
        self.timeline = WireTimeline(can_cfg)
        self._rng = random.Random(seed)
        self._t0 = time.monotonic()
        self._busoff = False
        self._fired: set[int] = set()
        self._stop = threading.Event()
        self._fw_lock = threading.Lock()
        self.bus = CanBus(can_cfg, self._on_frame, record_path=record_path, name="emulator")
        self.sender = FrameSender(self._send)
        self.physics.start()
        self._timer = threading.Thread(target=self._run_timer, name="emulator-timer", daemon=True)
        self._timer.start()

    # -- time ---------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Seconds since the emulator started."""
        return time.monotonic() - self._t0

    # -- frames -------------------------------------------------------------------------------

    @staticmethod
    def _damiao_target(arbitration_id: int, data: bytes) -> int | None:
        if arbitration_id == 0x7FF and len(data) >= 2:
            return data[0] | data[1] << 8
        return arbitration_id

    @staticmethod
    def _no_target(arbitration_id: int, data: bytes) -> int | None:
        return None

    def _on_frame(self, t_rx: float, arbitration_id: int, data: bytes) -> None:
        if self._busoff:
            return
        now = self.time_s
        self.stats.received += 1
        drop = self.faults.value("drop", now)
        if drop and self._rng.random() < drop:
            self.stats.dropped += 1
            return
        target = self._silent_ids(arbitration_id, data)
        if target is not None and self.faults.on("silent", now, target):
            self.stats.ignored_silent += 1
            return
        end = self.timeline.arrive(t_rx, len(data))
        with self._fw_lock:
            replies = self.firmware.handle(arbitration_id, data, t_rx)
        delay = self.faults.value("delay", now)
        for frame in replies:
            due = self.timeline.book(end + TURNAROUND_S, len(frame.data)) + delay
            self.sender.at(due, frame)

    def _send(self, frame: Frame) -> None:
        if not self._busoff:
            self.stats.replies += 1
            self.bus.send(frame)

    # -- the firmware's timers and the scheduled faults --------------------------------------

    def _run_timer(self) -> None:
        next_t = time.monotonic()
        garbage_due = 0.0
        while not self._stop.is_set():
            now = self.time_s
            self._fire_faults(now)
            if not self._busoff:
                with self._fw_lock:
                    self.firmware.tick(time.time())
                    periodic = getattr(self.firmware, "periodic", None)
                    frames = periodic(time.time()) if periodic is not None else []
                for frame in frames:
                    joint = _piper_joint_of(frame)
                    if joint is not None and self.faults.on("silent", now, joint):
                        continue
                    self.sender.at(self.timeline.book(time.time(), len(frame.data)), frame)
                rate = self.faults.value("garbage", now)
                if rate > 0:
                    garbage_due += rate * TICK_S
                    while garbage_due >= 1.0:
                        garbage_due -= 1.0
                        self._send_garbage()
            next_t += TICK_S
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()

    def _fire_faults(self, now: float) -> None:
        for i, f in enumerate(self.faults.faults):
            if i in self._fired or not f.active(now):
                continue
            if f.kind == "busoff":
                self._fired.add(i)
                self._go_bus_off()
            elif f.kind in ("overtemp", "overcurrent") and f.motor is not None:
                self._fired.add(i)
                code = 0xB if f.kind == "overtemp" else 0xA
                with self._fw_lock:
                    self.firmware.inject_error(f.motor, code)
            elif f.kind == "freeze" and f.motor is not None:
                self._fired.add(i)
                with self._fw_lock:
                    self.firmware.freeze(f.motor)
            elif f.kind == "stuck" and f.motor is not None:
                self._fired.add(i)
                self.physics.lock(self._joint_of(f.motor), True)

    def _joint_of(self, motor_id: int) -> int:
        motors = self.robot.description.motors
        assert motors is not None
        for j, m in enumerate(motors.joints):
            if m.motor_id == motor_id:
                return j
        raise ValueError(f"no arm motor with id {motor_id:#x}")

    def _go_bus_off(self) -> None:
        """Leave the bus: one error frame reporting bus-off (what the host controller's
        driver reports on a real bus), then silence."""
        self.bus.send_error_frame(CAN_ERR_BUSOFF)
        self._busoff = True

    def _send_garbage(self) -> None:
        """A frame no protocol peer should accept: an unused id, or a known reply id with a
        payload length the protocol never uses."""
        self.stats.garbage_sent += 1
        if self._rng.random() < 0.5:
            ident = self._rng.choice([0x3F0, 0x5A5, 0x6C1, 0x1E0])
            data = bytes(self._rng.getrandbits(8) for _ in range(self._rng.randint(0, 8)))
        else:
            ident = self._rng.choice(self._reply_ids())
            data = bytes(self._rng.getrandbits(8) for _ in range(self._rng.randint(0, 5)))
        self.bus.send(Frame(ident, data))

    def _reply_ids(self) -> list[int]:
        motors = self.robot.description.motors
        assert motors is not None
        if motors.protocol == "damiao_mit":
            return [m.reply_id for m in motors.all]
        return [0x2A1, 0x2A5, 0x2A8, 0x251, 0x261]

    # -- life cycle ---------------------------------------------------------------------------

    def close(self) -> None:
        """Stop every thread and leave the bus. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._timer.join(timeout=2.0)
        self.sender.close()
        self.physics.stop()
        self.bus.close()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _piper_joint_of(frame: Frame) -> int | None:
    """PiPER joint number (1..6) whose per-motor feedback ``frame`` is, else None."""
    ident = frame.arbitration_id
    if 0x251 <= ident <= 0x256:
        return ident - 0x250
    if 0x261 <= ident <= 0x266:
        return ident - 0x260
    return None
