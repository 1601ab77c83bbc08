"""``vote-ctrl hw``: the same runtime as ``sim``, with a hardware driver in MuJoCo's place (the
robot's CAN driver, or the WidowX's DYNAMIXEL driver: :mod:`vote_ctrl.drivers.factory`).

- ``--check`` (bring-up): connect, print each motor's position, temperature and error state,
  exit without enabling (or writing) anything.
- otherwise: a confirmation prompt (unless ``--yes``), connect, enable, a slow move from the
  measured pose to home (:mod:`vote_ctrl.hw.homing`), then the policy through
  :class:`~vote_ctrl.runtime.runner.Runner` on the wall clock. The run directory holds the
  bus traffic (``bus.log``: candump format on CAN, one packet a line on DYNAMIXEL) and, as
  ``sim`` records an episode, ``episode_000/`` written by the same code as ``sim``'s
  (:mod:`vote_ctrl.record`: ticks, servo, chunks.csv with every policy request, faults and the
  same summary row), so ``vote-ctrl report`` plots it; the run summary is that row plus the bus
  counters.

What the policy sees is the run's plan (:mod:`vote_ctrl.hw.plans`): an emulator's scene
(``scripted``, a checkpoint or a server with ``hw.policy_camera = "emulator"``), OpenCV
cameras (a checkpoint or a server with ``opencv:`` sources), or nothing but the joints
(``replay:FILE``).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vote_ctrl.app.policy import (
    one_action_warning,
    resolve_policy,
    warn_policy,
    with_checkpoint_space,
)
from vote_ctrl.app.summary import stop_words
from vote_ctrl.config import Config, ResolvedConfig
from vote_ctrl.drivers.base import HardwareDriver
from vote_ctrl.drivers.factory import make_driver as make_bus_driver
from vote_ctrl.drivers.factory import uses_dynamixel, with_bus_rate
from vote_ctrl.emulate.scene_link import DEFAULT_PORT
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.hw.plans import RunPlan, plan_for
from vote_ctrl.policy.replay import replay_path
from vote_ctrl.record import episode_summary, write_episode
from vote_ctrl.robot import load_robot
from vote_ctrl.robot.model import Robot
from vote_ctrl.runlog import RunLog
from vote_ctrl.runtime.clocks import build_clock
from vote_ctrl.runtime.homing import Homing
from vote_ctrl.runtime.runner import Runner
from vote_ctrl.runtime.signals import stop_signals
from vote_ctrl.runtime.stack import ArmStack
from vote_ctrl.timing.clock import Clock


@dataclass(frozen=True)
class HwOptions:
    """What ``vote-ctrl hw`` was asked beyond the configuration."""

    check: bool = False
    yes: bool = False
    json: bool = False
    scene_port: int = DEFAULT_PORT


def make_driver(robot: Robot, config: Config, clock: Clock, run_dir: Path | None) -> HardwareDriver:
    """The robot's hardware driver, its warnings on stderr."""
    return make_bus_driver(robot, config, clock, run_dir, log=_warn)


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


def check_command(resolved: ResolvedConfig, opts: HwOptions) -> int:
    """Bring-up: read every motor, print it, enable (and write) nothing."""
    robot = load_robot(resolved.config.run.robot)
    cfg = with_bus_rate(robot, resolved.config)
    driver = make_driver(robot, cfg, build_clock(_wall(cfg)), None)
    try:
        driver.connect()
        rows = driver.check_rows()
    finally:
        driver.close()
    if opts.json:
        print(json.dumps({"robot": robot.name, "bus": driver.label, "joints": rows}))
        return 0
    if driver.bus_kind == "dynamixel":
        _print_servos(robot, driver.label, rows)
    else:
        _print_motors(robot, driver.label, rows)
    return 0


def _print_motors(robot: Robot, label: str, rows: list[dict[str, Any]]) -> None:
    joints = [r for r in rows if r["joint"] != "gripper"]
    grip = " and the gripper" if len(rows) > len(joints) else ""
    print(f"{robot.name} on {label}: {len(joints)} joints{grip} answered; nothing enabled")
    print(f"{'joint':<12} {'motor':>5} {'position':>14} {'temp C':>12}  state")
    for r in rows:
        temps = "/".join(f"{t:g}" for t in r["temperature_c"])
        if r["position_rad"] is None:  # the gripper: how far open, 0 closed .. 1 open
            where = f"{r['opening']:>8.3f} open"
        else:
            where = f"{r['position_rad']:>8.4f} rad "
        print(
            f"{r['joint']:<12} 0x{r['motor_id']:02X}  {where:>14} {temps:>12}  {r['error'] or 'ok'}"
        )


def _print_servos(robot: Robot, label: str, rows: list[dict[str, Any]]) -> None:
    print(f"{robot.name} on {label}: {len(rows)} servos answered; nothing written")
    print(
        f"{'joint':<22} {'id':>3} {'model':<11} {'fw':>3} {'position':>11} {'temp C':>6} "
        f"{'volt':>5}  torque  state"
    )
    for r in rows:
        print(
            f"{r['joint']:<22} {r['id']:>3} {r['model']:<11} {r['firmware']:>3} "
            f"{r['position_rad']:>7.4f} rad {r['temperature_c']:>6} {r['voltage_v']:>5}  "
            f"{'on' if r['torque'] else 'off':<6}  {r['error'] or 'ok'}"
        )


def _wall(cfg: Config) -> Config:
    return dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, clock="wall"))


def _confirm(robot: Robot, cfg: Config, opts: HwOptions) -> None:
    if opts.yes:
        return
    if not sys.stdin.isatty():
        raise VoteCtrlError("hw moves the arm: confirm at a terminal, or pass --yes")
    bus = (
        cfg.dynamixel.port
        if uses_dynamixel(robot, cfg)
        else f"{cfg.can.interface}:{cfg.can.channel}"
    )
    answer = input(
        f"About to energize the {robot.name} on {bus} and move it to home, then run the "
        "policy. Is the workspace clear? [y/N] "
    )
    if answer.strip().lower() not in ("y", "yes"):
        raise VoteCtrlError("not confirmed: nothing was enabled")


def hw_command(resolved: ResolvedConfig, opts: HwOptions) -> int:
    """Run the policy on the arm (see the module docstring)."""
    if replay_path(resolved.config.policy.name) is None:
        policy = resolve_policy(resolved.config)
        warn_policy(resolved, policy)
        resolved = with_checkpoint_space(resolved, policy)
        # The record names what runs ('default' becomes the shipped checkpoint's directory).
        config = resolved.config
        named = dataclasses.replace(config.policy, name=policy)
        resolved = dataclasses.replace(resolved, config=dataclasses.replace(config, policy=named))
    robot = load_robot(resolved.config.run.robot)
    cfg = with_bus_rate(robot, _wall(resolved.config))
    resolved = dataclasses.replace(resolved, config=cfg)
    plan = plan_for(cfg, robot, opts.scene_port)
    try:
        return _run(resolved, cfg, robot, plan, opts)
    finally:
        plan.close()


def _run(
    resolved: ResolvedConfig, cfg: Config, robot: Robot, plan: RunPlan, opts: HwOptions
) -> int:
    if plan.task:
        run = dataclasses.replace(cfg.run, task=plan.task, seed=plan.seed)
        cfg = dataclasses.replace(cfg, run=run)
    _confirm(robot, cfg, opts)
    log = RunLog.create(cfg.run.runs_dir, "hw")
    log.write_config(dataclasses.replace(resolved, config=cfg))
    with log.failed_on_error():
        out = sys.stderr if opts.json else sys.stdout
        clock = build_clock(cfg)
        driver = make_driver(robot, cfg, clock, log.path)
        from vote_ctrl.runtime.inference import start_inference

        print(
            f"vote-ctrl hw: {robot.name} on {driver.label}, policy {cfg.policy.name}, "
            f"{plan.describe}, {cfg.control.servo_hz:g} Hz servo, bus load "
            f"{100 * driver.bus_load:.0f} %",
            file=out,
        )
        t0 = time.perf_counter()
        success: list[bool] = []
        result = None
        with stop_signals() as stop:
            inference = start_inference(cfg, plan.host)
            warning = one_action_warning(cfg, inference.chunk_size)
            if warning:
                print(f"vote-ctrl hw: warning: {warning}", file=sys.stderr)
            try:
                stack = ArmStack.build(cfg, robot, driver, max_steps=plan.max_steps)
                until = None
                if plan.success is not None:
                    check = plan.success

                    def until() -> bool:
                        ok = check(clock.now())
                        if ok and not success:
                            success.append(True)
                        return ok

                # the Runner owns the life cycle: connect, enable, home, prime, run, rest, close
                runner = Runner(
                    cfg,
                    stack,
                    inference,
                    source=plan.source(driver),
                    driver=driver,
                    clock=clock,
                    homing=Homing(robot.home_q, cfg.hw.home_speed_rad_s, cfg.control.servo_hz),
                )
                result = runner.run(
                    episode={"seed": plan.seed},
                    max_steps=plan.max_steps,
                    until=until,
                    stop=stop,
                    on_start=lambda: print(
                        "vote-ctrl hw: at home, policy ready: running (Ctrl-C brings the "
                        "arm to rest)",
                        file=out,
                        flush=True,
                    ),
                )
                final = driver.state()  # the last feedback, from before close() let go
            finally:
                inference.close()
                driver.close()
            loop = result.loop if result.started else None
            homed = bool(result.homed)
            initial = result.initial_state
            summary: dict[str, Any] = {
                "robot": robot.name,
                "task": plan.task or None,
                "policy": cfg.policy.name,
                "inputs": plan.describe,
                "seed": plan.seed,
                "success": bool(success) if plan.success is not None else None,
                "homed": homed,
                "initial_q": [round(float(x), 4) for x in initial.q] if initial else None,
                "final_q": [round(float(x), 4) for x in final.q],
                "action_ticks": len(loop.action) if loop else 0,
                "servo_ticks": len(loop.servo) if loop else 0,
                "faults": [f"{f.kind}: {f.message}" for f in loop.faults] if loop else [],
                "motor_faults": driver.fault_messages(),
                "stopped_by": (loop.stopped_by if loop else None) or stop.reason or "completed",
                "interrupted": bool(loop.interrupted) if loop else stop.requested,
                "rested": bool(result.rested),
                driver.bus_kind: driver.stats(),
                "wall_s": round(time.perf_counter() - t0, 2),
                "run_dir": str(log.path),
            }
            if result.started:
                row = episode_summary(
                    result,
                    stack.counters(),
                    seed=plan.seed,
                    success=summary["success"],
                    instruction=plan.instruction or None,
                    ik_unreachable=stack.action_stage.unreachable,
                )
                # the run's keys win (stopped_by from the signal, faults as the loop saw them)
                summary = row.row() | summary
                write_episode(
                    log.path,
                    0,
                    result,
                    (stack.action_stage.record.as_arrays(), stack.servo_stage.record.as_arrays()),
                    stack.counters(),
                    row,
                    cfg,
                )
            if (log.path / "bus.log").exists():
                summary["bus_log"] = str(log.path / "bus.log")
            log.write_json("summary", summary)
        verdict = {True: "success", False: "no success", None: "done"}[summary["success"]]
        print(
            f"{verdict}; {stop_words(summary['stopped_by'])}; "
            f"{summary['servo_ticks']} servo ticks; "
            f"faults: {len(summary['faults'])}; record {log.path}",
            file=out,
        )
        if opts.json:
            print(json.dumps(summary))
        if stop.exit_code:
            return stop.exit_code
        failed = summary["faults"] or summary["success"] is False or not homed
        return 1 if failed else 0
