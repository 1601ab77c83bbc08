"""``vote-ctrl bench dxl``: the highest sustained servo tick rate of the WidowX's nine servos
against the emulated bus in another process, beside the wire limit of the same bytes.

For each baud rate (1 and 4 Mbit/s) one ``vote-ctrl emulate --robot widowx --port LINK``
process models the wire at that rate (10 bits a byte, Return Delay Time 0). For each read mode
(Sync Read, Fast Sync Read) a driver connects, enables, and then runs servo ticks back to back
for ``seconds`` on the wall clock: one Sync Write of the six arm goals, one of the gripper's
PWM, one Sync Read of the 12-byte block from all nine servos. Per row:

- ``wire_limit_hz``: 1 / (the tick's bytes x 10 / baud), the rate of a bus never idle;
- ``sustained_hz``: ticks per second, where no servo missed the driver's fault threshold of
  ticks in a row (``dynamixel.missed_replies``, 2; ``missed``: ticks where some servo's reply
  came too late); ``of_wire``: the rate over the wire limit;
- ``tick_us``: each tick's wall time, p50/p99/max; ``cpu_us_per_tick``: the CPU time this
  process spent per tick (the SDK polls the port while it waits, our port sleeps in
  ``select``: on a machine that also runs the policy and the renderer that is the cost).

The same ticks through ROBOTIS's dynamixel-sdk (``GroupSyncWrite`` x 2, ``GroupSyncRead``)
when it is installed, so the faster of the two back ends is a measurement, not a guess.
``default_servo_hz`` is what ``vote-ctrl hw --robot widowx`` runs at (``dynamixel.servo_hz``);
``default_within_measured`` says whether every 1 Mbit/s row sustains it. Emulation on a shared
machine: the emulator, the driver and their interpreters share the CPUs.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.drivers.dynamixel import table as t
from vote_ctrl.drivers.dynamixel.driver import TICK_LENGTH, DynamixelDriver
from vote_ctrl.drivers.dynamixel.wire import TickShape
from vote_ctrl.emulate.process import EmulatorProcess, dxl_emulate_argv
from vote_ctrl.robot import load_robot
from vote_ctrl.robot.model import Robot
from vote_ctrl.timing.clock import WallClock
from vote_ctrl.timing.jitter import Percentiles

BAUDS = (1_000_000, 4_000_000)


def _us(values: np.ndarray) -> dict[str, float] | None:
    if values.size == 0:
        return None
    p = Percentiles.of(values)
    return {"p50": round(p.p50_us, 1), "p99": round(p.p99_us, 1), "max": round(p.max_us, 1)}


def _ours(
    robot: Robot, config: Config, port: str, baud: int, fast: bool, seconds: float
) -> dict[str, Any]:
    cfg = dataclasses.replace(
        config.dynamixel, port=port, baud=baud, fast_sync_read="on" if fast else "off"
    )
    drv = DynamixelDriver(robot, cfg, cfg.servo_hz, WallClock(), background=False)
    try:
        drv.connect()
        drv.enable()
        drv.tick()
        q = drv.read().q
        drv.command(q, np.zeros_like(q))
        drv.set_gripper(1.0)
        times = []
        missed = 0
        t_end = time.perf_counter() + seconds
        t0, cpu0 = time.perf_counter(), time.process_time()
        while (now := time.perf_counter()) < t_end:
            drv.tick()
            times.append(time.perf_counter() - now)
            if any(fb.missed for fb in drv.feedback.values()):
                missed += 1
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        shape = drv.shape()
        faulted = any(fb.fault for fb in drv.feedback.values())
    finally:
        drv.close()
    return _row(
        baud, fast, "vote-ctrl codec + pyserial", shape, times, elapsed, cpu, missed, faulted
    )


def _sdk(robot: Robot, port: str, baud: int, fast: bool, seconds: float) -> dict[str, Any] | None:
    try:
        import dynamixel_sdk as sdk
    except ImportError:
        return None
    spec = robot.description.servos
    assert spec is not None
    ph = sdk.PacketHandler(2.0)
    ph_port = sdk.PortHandler(port)
    if not ph_port.openPort() or not ph_port.setBaudRate(baud):
        return {"baud": baud, "backend": "dynamixel-sdk", "error": f"cannot open {port}"}
    try:
        ids = [s.dxl_id for s in spec.servos]
        goal = sdk.GroupSyncWrite(ph_port, ph, t.addr("goal_position"), 4)
        for s in spec.arm:
            pos, _, _ = ph.read4ByteTxRx(ph_port, s.dxl_id, t.addr("present_position"))
            goal.addParam(s.dxl_id, list(int(pos).to_bytes(4, "little")))
        for s in spec.servos:
            ph.write1ByteTxRx(ph_port, s.dxl_id, t.addr("torque_enable"), 1)
        pwm = sdk.GroupSyncWrite(ph_port, ph, t.addr("goal_pwm"), 2)
        if spec.gripper_servo is not None:
            pwm.addParam(spec.gripper_servo.dxl_id, [0, 0])
        read = sdk.GroupSyncRead(ph_port, ph, t.INDIRECT_DATA, TICK_LENGTH)
        for i in ids:
            read.addParam(i)
        times = []
        missed = run = longest = 0  # failed ticks; the longest run of them (2: a fault)
        t0, cpu0 = time.perf_counter(), time.process_time()
        t_end = t0 + seconds
        while (now := time.perf_counter()) < t_end:
            goal.txPacket()
            pwm.txPacket()
            comm = read.fastSyncRead() if fast else read.txRxPacket()
            times.append(time.perf_counter() - now)
            failed = comm != sdk.COMM_SUCCESS
            missed += failed
            run = run + 1 if failed else 0
            longest = max(longest, run)
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        for s in spec.servos:
            ph.write1ByteTxRx(ph_port, s.dxl_id, t.addr("torque_enable"), 0)
    finally:
        ph_port.closePort()
    shape = TickShape(((len(spec.arm), 4), (1, 2)), len(ids), TICK_LENGTH, fast)
    return _row(baud, fast, "dynamixel-sdk", shape, times, elapsed, cpu, missed, longest >= 2)


def _row(
    baud: int,
    fast: bool,
    backend: str,
    shape: TickShape,
    times: list[float],
    elapsed: float,
    cpu: float,
    missed: int,
    faulted: bool,
) -> dict[str, Any]:
    """One row of the module docstring."""
    wire = shape.max_rate_hz(baud)
    rate = len(times) / elapsed
    return {
        "baud": baud,
        "read": "fast_sync_read" if fast else "sync_read",
        "backend": backend,
        "tick_bytes": shape.n_bytes,
        "wire_limit_hz": round(wire, 1),
        "sustained_hz": None if faulted else round(rate, 1),
        "achieved_hz": round(rate, 1),
        "of_wire": round(rate / wire, 3),
        "ticks": len(times),
        "missed": missed,
        "tick_us": _us(np.array(times)),
        "cpu_us_per_tick": round(1e6 * cpu / max(len(times), 1), 1),
    }


def run_dxl_bench(seconds: float, config: Config, bauds: tuple[int, ...] = BAUDS) -> dict[str, Any]:
    """The rows of the module docstring, and the verdict on the default servo rate."""
    robot = load_robot("widowx")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="vote-ctrl-dxl-") as tmp:
        for baud in bauds:
            link = str(Path(tmp) / f"ttyDXL{baud}")
            cmd = dxl_emulate_argv("widowx", link, baud=baud, duration_s=None)
            with EmulatorProcess(cmd):
                for fast in (False, True):
                    rows.append(_ours(robot, config, link, baud, fast, seconds))
                    sdk_row = _sdk(robot, link, baud, fast, seconds)
                    if sdk_row is not None:
                        rows.append(sdk_row)
    default = config.dynamixel.servo_hz
    at_1m = [r for r in rows if r["baud"] == 1_000_000 and r["backend"] != "dynamixel-sdk"]
    return {
        "robot": "widowx",
        "seconds": seconds,
        "rows": rows,
        "default_servo_hz": default,
        "default_within_measured": bool(at_1m)
        and all((r["sustained_hz"] or 0.0) >= default for r in at_1m),
    }


def format_table(res: dict[str, Any]) -> str:
    lines = [
        f"{'baud':>9} {'read':<15} {'backend':<27} {'bytes':>5} {'wire Hz':>8} "
        f"{'sustained':>9} {'of wire':>7} {'tick p50/p99/max us':>22} {'missed':>6} "
        f"{'CPU us':>6}"
    ]
    for r in res["rows"]:
        if "error" in r:
            lines.append(f"{r['baud']:>9} {r['backend']}: {r['error']}")
            continue
        us = r["tick_us"] or {}
        tick = f"{us.get('p50', 0):.0f}/{us.get('p99', 0):.0f}/{us.get('max', 0):.0f}"
        sustained = f"{r['sustained_hz']:.0f}" if r["sustained_hz"] else "-"
        lines.append(
            f"{r['baud']:>9} {r['read']:<15} {r['backend']:<27} {r['tick_bytes']:>5} "
            f"{r['wire_limit_hz']:>8.0f} {sustained:>9} {r['of_wire']:>7.2f} {tick:>22} "
            f"{r['missed']:>6} {r['cpu_us_per_tick']:>6.0f}"
        )
    lines.append(
        f"default servo rate {res['default_servo_hz']:g} Hz: "
        f"{'within' if res['default_within_measured'] else 'NOT within'} what 1 Mbit/s sustained"
    )
    return "\n".join(lines)
