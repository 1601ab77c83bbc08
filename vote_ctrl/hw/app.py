"""``vote-ctrl hw``: the same runtime as ``sim``, with a CAN driver in MuJoCo's place.

- ``--check`` (bring-up): connect, print each joint's position, temperature and error state,
  exit without enabling anything.
- otherwise: a confirmation prompt (unless ``--yes``), connect, enable, a slow move from the
  measured pose to home (:mod:`vote_ctrl.hw.homing`), then the policy through
  :class:`~vote_ctrl.runtime.runner.Runner` on the wall clock. The bus traffic is recorded in
  the run directory (``bus.log``, candump format); the summary has the keys of ``sim``'s plus
  the bus counters.

Policies: ``scripted`` and checkpoints need the scene of an emulator started with ``--task``
(camera source ``emulator``: the policy worker renders its images from the emulated scene's
state, read over loopback; emulator-only). Real cameras are not wired yet (see the README).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from vote_ctrl.config import Config, ResolvedConfig
from vote_ctrl.drivers.can.base import CanDriver, DriverError
from vote_ctrl.emulate.scene_link import DEFAULT_PORT, SceneClient, SceneLinkError
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.hw.homing import move_to
from vote_ctrl.policy.base import Observation
from vote_ctrl.robot import load_robot
from vote_ctrl.robot.model import Robot
from vote_ctrl.runlog import RunLog
from vote_ctrl.runtime.clocks import build_clock
from vote_ctrl.runtime.runner import Runner
from vote_ctrl.runtime.signals import stop_signals
from vote_ctrl.runtime.stack import ArmStack
from vote_ctrl.sim.app import expert_config, resolve_policy
from vote_ctrl.sim.host import host_spec
from vote_ctrl.sim.observe import snapshot_state
from vote_ctrl.sim.scene import build_scene, task_for_robot
from vote_ctrl.sim.tasks import SuccessChecker, load_task, sample_episode
from vote_ctrl.timing.clock import Clock


@dataclass(frozen=True)
class HwOptions:
    """What ``vote-ctrl hw`` was asked beyond the configuration."""

    check: bool = False
    yes: bool = False
    json: bool = False
    scene_port: int = DEFAULT_PORT
    home_speed_rad_s: float = 0.3


def make_driver(robot: Robot, config: Config, clock: Clock, record_path: Path | None) -> CanDriver:
    """The CAN driver of the robot's ``[robot.motors] protocol``."""
    motors = robot.description.motors
    if motors is None:
        raise VoteCtrlError(f"robot {robot.name!r} has no [robot.motors] table: not a CAN arm")
    args = (robot, config.can, config.control.servo_hz, clock)
    if motors.protocol == "damiao_mit":
        from vote_ctrl.drivers.can.damiao_driver import DamiaoDriver

        return DamiaoDriver(*args, record_path=record_path, log=_warn)
    from vote_ctrl.drivers.can.piper_driver import PiperDriver

    return PiperDriver(*args, record_path=record_path, log=_warn)


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


def check_command(resolved: ResolvedConfig, opts: HwOptions) -> int:
    """Bring-up: read every joint, print it, enable nothing."""
    cfg = resolved.config
    robot = load_robot(cfg.run.robot)
    driver = make_driver(robot, cfg, build_clock(_wall(cfg)), None)
    try:
        state = driver.connect()
        rows: list[dict[str, Any]] = []
        for j, name in enumerate(robot.joint_names):
            m = driver.motors.joints[j]
            fb = driver.feedback[m.motor_id]
            rows.append(
                {
                    "joint": name,
                    "motor_id": m.motor_id,
                    "position_rad": round(float(state.q[j]), 5),
                    "temperature_c": [round(t, 1) for t in fb.temp_c],
                    "status": fb.status,
                    "error": driver.describe_fault(fb) if fb.fault else None,
                }
            )
    finally:
        driver.close()
    if opts.json:
        print(json.dumps({"robot": robot.name, "bus": driver.bus.label, "joints": rows}))
        return 0
    print(f"{robot.name} on {driver.bus.label}: {len(rows)} joints answered; nothing enabled")
    print(f"{'joint':<12} {'motor':>5} {'position':>10} {'temp C':>12}  state")
    for r in rows:
        temps = "/".join(f"{t:g}" for t in r["temperature_c"])
        print(
            f"{r['joint']:<12} 0x{r['motor_id']:02X}  {r['position_rad']:>8.4f} rad {temps:>12}  "
            f"{r['error'] or 'ok'}"
        )
    return 0


def _wall(cfg: Config) -> Config:
    return dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, clock="wall"))


def _confirm(robot: Robot, cfg: Config, opts: HwOptions) -> None:
    if opts.yes:
        return
    if not sys.stdin.isatty():
        raise VoteCtrlError("hw moves the arm: confirm at a terminal, or pass --yes")
    answer = input(
        f"About to energize the {robot.name} on {cfg.can.interface}:{cfg.can.channel} and move "
        "it to home, then run the policy. Is the workspace clear? [y/N] "
    )
    if answer.strip().lower() not in ("y", "yes"):
        raise VoteCtrlError("not confirmed: nothing was enabled")


class EmulatorSource:
    """Observations of a hw run against an emulator with a task: proprio from the CAN driver,
    the scene state (for rendering and the scripted expert) from the emulator over loopback."""

    def __init__(self, driver: CanDriver, client: SceneClient, instruction: str) -> None:
        self.driver = driver
        self.client = client
        self.instruction = instruction

    def observe(self, k: int, now_s: float) -> Observation:
        state = self.driver.read()
        snap = self.client.snapshot()
        return Observation(
            step=k,
            t_obs_s=now_s,
            instruction=self.instruction,
            proprio=np.append(state.q, state.gripper),
            state=snapshot_state(snap),
        )


def hw_command(resolved: ResolvedConfig, opts: HwOptions) -> int:
    """Run the policy on the CAN arm (see the module docstring)."""
    cfg = _wall(resolved.config)
    robot = load_robot(cfg.run.robot)
    policy = resolve_policy(cfg)
    try:
        client = SceneClient(opts.scene_port)
        info = client.info()
    except SceneLinkError as exc:
        raise VoteCtrlError(
            f"--policy {policy}: needs camera source 'emulator' (its scene): {exc}"
        ) from None
    if info.get("robot") != robot.name:
        raise VoteCtrlError(f"the emulator emulates {info.get('robot')!r}, not {robot.name!r}")
    task = task_for_robot(load_task(str(info["task"])), robot)
    seed = int(info["seed"])
    episode = sample_episode(task, seed)
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, task=task.name, seed=seed))
    _confirm(robot, cfg, opts)
    log = RunLog.create(cfg.run.runs_dir, "hw")
    log.write_config(dataclasses.replace(resolved, config=cfg))
    out = sys.stderr if opts.json else sys.stdout
    clock = build_clock(cfg)
    driver = make_driver(robot, cfg, clock, log.path / "bus.log" if cfg.can.record else None)
    scene = build_scene(robot, task)
    data = scene.new_data()
    checker = SuccessChecker(episode)
    host = host_spec(
        robot=robot.name,
        task=task.name,
        policy=policy,
        chunk=cfg.sim.chunk,
        expert=expert_config(cfg),
    )
    from vote_ctrl.runtime.inference import start_inference

    print(
        f"vote-ctrl hw: {robot.name} on {driver.bus.label}, policy {policy}, task {task.name} "
        f"(emulator scene, seed {seed}), {cfg.control.servo_hz:g} Hz servo, bus load "
        f"{100 * driver.bus_load:.0f} %",
        file=out,
    )
    t0 = time.perf_counter()
    summary: dict[str, Any] = {}
    with stop_signals() as stop:
        inference = start_inference(cfg, host)
        try:
            state = driver.connect()
            driver.enable()
            homed = move_to(
                driver, clock, robot.home_q, cfg.control.servo_hz, opts.home_speed_rad_s, stop=stop
            )
            driver.hold()  # the keeper holds home while the runner primes the policy
            steps_limit = task.step_limit
            stack = ArmStack.build(cfg, robot, driver, max_steps=steps_limit)

            def until() -> bool:
                scene.load_snapshot(data, client.snapshot())
                mujoco.mj_forward(scene.model, data)
                return checker.update_from(clock.now(), scene, data)

            runner = Runner(
                cfg,
                stack,
                inference,
                source=EmulatorSource(driver, client, episode.instruction),
                driver=driver,
                clock=clock,
            )
            result = (
                runner.run(episode={"seed": seed}, max_steps=steps_limit, until=until, stop=stop)
                if homed
                else None
            )
        except DriverError:
            driver.close()
            raise
        finally:
            inference.close()
            client.close()
        driver.close()
        loop = result.loop if result is not None else None
        summary = {
            "robot": robot.name,
            "task": task.name,
            "policy": policy,
            "seed": seed,
            "success": bool(checker.succeeded),
            "homed": homed,
            "initial_q": [round(float(x), 4) for x in state.q],
            "action_ticks": len(loop.action) if loop else 0,
            "servo_ticks": len(loop.servo) if loop else 0,
            "faults": [f"{f.kind}: {f.message}" for f in loop.faults] if loop else [],
            "motor_faults": driver.fault_messages(),
            "stopped_by": (loop.stopped_by if loop else None) or stop.reason or "completed",
            "interrupted": bool(loop.interrupted) if loop else stop.requested,
            "rested": bool(result.rested) if result else False,
            "can": driver.stats(),
            "wall_s": round(time.perf_counter() - t0, 2),
            "run_dir": str(log.path),
        }
        if cfg.can.record:
            summary["bus_log"] = str(log.path / "bus.log")
        log.write_json("summary", summary)
    print(
        f"{'success' if summary['success'] else 'no success'}; stopped by "
        f"{summary['stopped_by']}; {summary['servo_ticks']} servo ticks; "
        f"faults: {len(summary['faults'])}; record {log.path}",
        file=out,
    )
    if opts.json:
        print(json.dumps(summary))
    return stop.exit_code or (0 if summary["success"] else 1)
