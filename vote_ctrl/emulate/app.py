"""``vote-ctrl emulate``: an arm's firmware on a bus until SIGINT/SIGTERM (or ``--seconds``)."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass

from vote_ctrl.config import ResolvedConfig
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.emulate.faults import parse_fault
from vote_ctrl.emulate.process import READY_MARK
from vote_ctrl.emulate.scene_link import DEFAULT_PORT, SceneServer
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.robot import load_robot
from vote_ctrl.runtime.signals import stop_signals
from vote_ctrl.sim.tasks import load_task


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
        raise VoteCtrlError("emulate needs --robot (piper or openarm)")
    robot = load_robot(cfg.run.robot)
    if robot.description.motors is None:
        raise VoteCtrlError(f"robot {robot.name!r} has no [robot.motors] table: nothing to emulate")
    faults = tuple(parse_fault(f) for f in opts.faults)
    task = load_task(cfg.run.task) if cfg.run.task else None
    emulator = Emulator(robot, cfg.can, task=task, seed=cfg.run.seed, faults=faults)
    server = None
    try:
        if task is not None:
            assert emulator.episode is not None
            info = {
                "robot": robot.name,
                "task": task.name,
                "seed": cfg.run.seed,
                "instruction": emulator.episode.instruction,
                "emulator_only": True,
            }
            try:
                server = SceneServer(emulator.physics.snapshot, info, port=opts.scene_port)
            except OSError as exc:
                raise VoteCtrlError(
                    f"--scene-port {opts.scene_port}: cannot listen on 127.0.0.1 ({exc})"
                ) from None
        motors = robot.description.motors
        where = f"{cfg.can.interface}:{cfg.can.channel}"
        scene = (
            f"; scene service 127.0.0.1:{server.port} (task {task.name}, seed {cfg.run.seed})"
            if server and task
            else ""
        )
        print(
            f"vote-ctrl emulate: {robot.name} ({motors.protocol}, {len(motors.all)} motors) on "
            f"{where}{scene}; faults: {', '.join(opts.faults) or 'none'}; {READY_MARK}",
            file=sys.stderr,
            flush=True,
        )
        t_end = None if opts.duration_s is None else time.monotonic() + opts.duration_s
        with stop_signals() as stop:
            while not stop.requested and (t_end is None or time.monotonic() < t_end):
                time.sleep(0.05)
    finally:
        if server is not None:
            server.close()
        emulator.close()
    stats = asdict(emulator.stats) | {
        "bus": emulator.bus.stats(),
        "garbage_received": emulator.firmware.garbage,
    }
    if opts.json:
        print(json.dumps(stats))
    else:
        print(f"emulator stopped: {stats}", file=sys.stderr)
    return 0
