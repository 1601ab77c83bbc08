"""``vote-ctrl emulate``: an arm's firmware on a bus until SIGINT/SIGTERM (or ``--seconds``).

A robot with a ``[robot.motors]`` table gets its CAN firmware on ``[can]``; one with only
``[robot.servos]`` (the WidowX) its DYNAMIXEL servos on a pty (``--port PATH`` links it).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from vote_ctrl.config import Config, ResolvedConfig
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.emulate.faults import parse_fault
from vote_ctrl.emulate.process import READY_MARK
from vote_ctrl.emulate.scene_link import DEFAULT_PORT, SceneServer
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.robot import load_robot
from vote_ctrl.robot.model import Robot
from vote_ctrl.runtime.signals import stop_signals
from vote_ctrl.sim.scene import SimSnapshot
from vote_ctrl.sim.tasks import Episode, TaskSpec, load_task


@dataclass(frozen=True)
class EmulateOptions:
    """What ``vote-ctrl emulate`` was asked beyond the configuration."""

    faults: tuple[str, ...] = ()
    scene_port: int = DEFAULT_PORT
    duration_s: float | None = None
    json: bool = False


def emulate_command(resolved: ResolvedConfig, opts: EmulateOptions) -> int:
    """Run the emulator (see :mod:`vote_ctrl.emulate.emulator`)."""
    cfg = resolved.config
    if not cfg.run.robot:
        raise VoteCtrlError("emulate needs --robot (piper, openarm or widowx)")
    robot = load_robot(cfg.run.robot)
    if robot.description.motors is None and robot.description.servos is not None:
        can_flags = [
            v for k, v in resolved.origin.items() if k.startswith("can.") and v.startswith("--")
        ]
        if can_flags:
            raise VoteCtrlError(
                f"robot {robot.name!r} has no [robot.motors] table: {', '.join(can_flags)} "
                "name a CAN bus; its DYNAMIXEL bus is a pty (--port PATH links it)"
            )
        return _emulate_dynamixel(resolved, robot, opts)
    if robot.description.motors is None:
        raise VoteCtrlError(f"robot {robot.name!r} has no [robot.motors] table: nothing to emulate")
    faults = tuple(parse_fault(f) for f in opts.faults)
    task = load_task(cfg.run.task) if cfg.run.task else None
    emulator = Emulator(robot, cfg.can, task=task, seed=cfg.run.seed, faults=faults)
    server = None
    try:
        server = _scene_server(emulator.physics.snapshot, emulator.episode, robot, task, cfg, opts)
        motors = robot.description.motors
        where = f"{cfg.can.interface}:{cfg.can.channel}"
        scene = _scene_words(server, task, cfg.run.seed)
        print(
            f"vote-ctrl emulate: {robot.name} ({motors.protocol}, {len(motors.all)} motors) on "
            f"{where}{scene}; faults: {', '.join(opts.faults) or 'none'}; {READY_MARK}",
            file=sys.stderr,
            flush=True,
        )
        _wait(opts)
    finally:
        if server is not None:
            server.close()
        emulator.close()
    stats: dict[str, Any] = asdict(emulator.stats) | {
        "bus": emulator.bus.stats(),
        "garbage_received": emulator.firmware.garbage,
    }
    _report(stats, opts)
    return 0


def _emulate_dynamixel(resolved: ResolvedConfig, robot: Robot, opts: EmulateOptions) -> int:
    """The robot's DYNAMIXEL servos on a pty (:mod:`vote_ctrl.emulate.dynamixel`)."""
    from vote_ctrl.emulate.dynamixel.emulator import DxlEmulator

    cfg = resolved.config
    servos = robot.description.servos
    assert servos is not None
    faults = tuple(parse_fault(f) for f in opts.faults)
    task = load_task(cfg.run.task) if cfg.run.task else None
    baud = cfg.dynamixel.baud or servos.baud
    link = cfg.dynamixel.port or None
    try:
        emulator = DxlEmulator(
            robot, baud=baud, task=task, seed=cfg.run.seed, faults=faults, link=link
        )
    except ValueError as exc:
        raise VoteCtrlError(f"emulate: {exc}") from None
    server = None
    try:
        server = _scene_server(emulator.physics.snapshot, emulator.episode, robot, task, cfg, opts)
        where = emulator.pty_path + (f" (link {link})" if link else "")
        print(
            f"vote-ctrl emulate: {robot.name} (DYNAMIXEL Protocol 2.0, {len(servos.servos)} "
            f"servos, {_rate_words(baud)}) on {where}; "
            f"{_scene_words(server, task, cfg.run.seed).removeprefix('; ') or 'no scene service'}"
            f"; faults: {', '.join(opts.faults) or 'none'}; {READY_MARK}",
            file=sys.stderr,
            flush=True,
        )
        _wait(opts)
    finally:
        if server is not None:
            server.close()
        emulator.close()
    _report(asdict(emulator.stats), opts)
    return 0


def _scene_server(
    snapshot: Callable[[], SimSnapshot],
    episode: Episode | None,
    robot: Robot,
    task: TaskSpec | None,
    cfg: Config,
    opts: EmulateOptions,
) -> SceneServer | None:
    """The scene service of a run with a task (None without one)."""
    if task is None:
        return None
    assert episode is not None
    info = {
        "robot": robot.name,
        "task": task.name,
        "seed": cfg.run.seed,
        "instruction": episode.instruction,
        "emulator_only": True,
    }
    try:
        return SceneServer(snapshot, info, port=opts.scene_port)
    except OSError as exc:
        raise VoteCtrlError(
            f"--scene-port {opts.scene_port}: cannot listen on 127.0.0.1 ({exc})"
        ) from None


def _scene_words(server: SceneServer | None, task: TaskSpec | None, seed: int) -> str:
    if server is None or task is None:
        return ""
    return f"; scene service 127.0.0.1:{server.port} (task {task.name}, seed {seed})"


def _rate_words(baud: int) -> str:
    return f"{baud / 1e6:g} Mbit/s" if baud >= 1_000_000 else f"{baud / 1e3:g} kbit/s"


def _wait(opts: EmulateOptions) -> None:
    """Until SIGINT/SIGTERM or ``--seconds``."""
    t_end = None if opts.duration_s is None else time.monotonic() + opts.duration_s
    with stop_signals() as stop:
        while not stop.requested and (t_end is None or time.monotonic() < t_end):
            time.sleep(0.05)


def _report(stats: dict[str, Any], opts: EmulateOptions) -> None:
    if opts.json:
        print(json.dumps(stats))
    else:
        print(f"emulator stopped: {stats}", file=sys.stderr)
