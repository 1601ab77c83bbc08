"""``vote-ctrl bench can``: the CAN driver against the emulated arm in another process.

For each bus configuration (classic 1 Mbit/s; CAN FD 1/5 Mbit/s) one ``vote-ctrl emulate``
process runs on udp_multicast (the wire timeline models that configuration's bit rates), and
for each servo rate a fresh driver connects, enables, and holds the measured pose at that rate
for ``seconds`` on the wall clock (the command stream of a real run, without the policy):

- round trip: a command's send to its reply's time on the wire, per motor, p50/p99/max (us);
- servo lateness: each tick's start past its deadline ``t0 + k / hz`` (us, p50/p99/max);
- frames/s both ways, the bus load the wire model gives at that rate, replies missing;
- ``answered_every_tick``: no reply missing (none older than the reply timeout);
  ``sustained``: that, and the round trip p99 <= 1 ms. The wire sets a floor under the round
  trip: a tick's commands go out back to back, so the last motor's reply comes at least
  ``2 x motors`` frame times after the first command (``wire_floor_last_reply_us``: 1.8 ms
  for 8 motors on classic 1 Mbit/s, 0.77 ms on FD 1/5 Mbit/s).

A rate the driver refuses (the bus load would pass ``can.max_bus_load``) is reported as
refused with the wire model's ceiling. The highest sustained rate of each configuration is
the figure to quote. Emulation on a shared 2-core VM: the emulator, the driver and python's
GIL share the CPUs, so these are figures of this machine, not of a bus.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from typing import Any

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.drivers.can.airtime import frame_time_s, max_rate_hz
from vote_ctrl.drivers.can.base import CanDriver, DriverError
from vote_ctrl.drivers.can.factory import make_driver
from vote_ctrl.emulate.process import EmulatorProcess, emulate_argv
from vote_ctrl.robot import load_robot
from vote_ctrl.robot.model import Robot
from vote_ctrl.timing.clock import WallClock
from vote_ctrl.timing.jitter import Percentiles

CONFIGS: dict[str, dict[str, Any]] = {
    "classic_1M": {"fd": False, "bitrate": 1_000_000},
    "fd_1M_5M": {"fd": True, "bitrate": 1_000_000, "data_bitrate": 5_000_000},
}
ROUND_TRIP_TARGET_US = 1000.0


def _connect(robot: Robot, config: Config, timeout_s: float = 30.0) -> CanDriver:
    deadline = time.monotonic() + timeout_s
    while True:
        drv = make_driver(robot, config, WallClock(), None)
        try:
            drv.connect()
            return drv
        except DriverError:
            drv.close()
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def _stats_us(values: np.ndarray) -> dict[str, float] | None:
    if values.size == 0:
        return None
    p = Percentiles.of(values)
    return {"p50": round(p.p50_us, 1), "p99": round(p.p99_us, 1), "max": round(p.max_us, 1)}


def hold_at_rate(drv: CanDriver, hz: float, seconds: float) -> dict[str, Any]:
    """Hold the measured pose at ``hz`` for ``seconds``; the figures of the module docstring."""
    drv.enable()
    q = drv.read().q.copy()
    zeros = np.zeros_like(q)
    sent0, recv0 = drv.bus.frames_sent, drv.bus.frames_received
    rt0 = len(getattr(drv, "round_trips_s", []))
    miss0 = int(getattr(drv, "missing_replies", 0))
    period = 1.0 / hz
    n = int(seconds * hz)
    lateness = np.empty(n)
    t0 = time.monotonic() + 0.01
    for k in range(n):
        deadline = t0 + k * period
        while (now := time.monotonic()) < deadline:
            if deadline - now > 0.0005:
                time.sleep(deadline - now - 0.0004)
        lateness[k] = now - deadline
        drv.command(q, zeros)
    elapsed = time.monotonic() - t0
    time.sleep(0.05)  # the last replies
    round_trips = np.array(getattr(drv, "round_trips_s", [])[rt0:])
    missing = int(getattr(drv, "missing_replies", 0)) - miss0
    replies_expected = n * len(drv.motors.all)
    out: dict[str, Any] = {
        "servo_hz": hz,
        "ticks": n,
        "round_trip_us": _stats_us(round_trips),
        "lateness_us": _stats_us(lateness),
        "frames_sent_per_s": round((drv.bus.frames_sent - sent0) / elapsed, 1),
        "frames_received_per_s": round((drv.bus.frames_received - recv0) / elapsed, 1),
        "bus_load_pct": round(100 * drv.bus_load, 1),
        "replies": int(round_trips.size),
        "replies_expected": replies_expected,
        "replies_missing": max(missing, replies_expected - int(round_trips.size)),
    }
    rt = out["round_trip_us"]
    if not hasattr(drv, "round_trips_s"):  # PiPER: no request/response; its feedback streams
        out.update(replies=None, replies_expected=None, replies_missing=None)
        out["answered_every_tick"] = None
        out["sustained"] = not drv.read().faults.any()  # fresh feedback, no fault
        return out
    out["answered_every_tick"] = out["replies_missing"] == 0
    out["sustained"] = bool(
        out["answered_every_tick"] and rt is not None and rt["p99"] <= ROUND_TRIP_TARGET_US
    )
    return out


def run_can_bench(
    robot_name: str, rates: list[float], seconds: float, config: Config
) -> dict[str, Any]:
    """The bench of the module docstring; a JSON-ready dict."""
    robot = load_robot(robot_name)
    motors = robot.description.motors
    if motors is None:
        raise DriverError(f"robot {robot_name!r} has no [robot.motors] table")
    frames = 2 * len(motors.all)
    # Damiao: one command and one reply per motor per tick. PiPER: 5 host frames a tick and a
    # feedback stream at its own rate (~3,000 frames/s): no per-command reply, no such floor;
    # its driver checks its own bus load.
    request_response = motors.protocol == "damiao_mit"
    results: dict[str, Any] = {}
    for name, bus in CONFIGS.items():
        can = dataclasses.replace(
            config.can,
            interface="udp_multicast",
            channel=f"vote-ctrl-bench-{uuid.uuid4().hex[:8]}",
            reply_timeout_s=0.2,
            **bus,
        )
        cfg = dataclasses.replace(config, can=can)
        ceiling = max_rate_hz(
            frames,
            8,
            can.bitrate,
            fd=can.fd,
            data_bitrate=can.data_bitrate,
            max_load=can.max_bus_load,
        )
        floor_frame_s = frame_time_s(8, can.bitrate, fd=can.fd, data_bitrate=can.data_bitrate)
        rows: list[dict[str, Any]] = []
        cmd = emulate_argv(
            robot_name,
            can.interface,
            can.channel,
            bus=can,
            duration_s=60 + len(rates) * (seconds + 5),
        )
        with EmulatorProcess(cmd) as emu:
            for hz in rates:
                cfg_hz = dataclasses.replace(
                    cfg, control=dataclasses.replace(cfg.control, servo_hz=hz)
                )
                try:
                    drv = _connect(robot, cfg_hz)
                except DriverError as exc:
                    why = str(exc)
                    if not emu.running:
                        why += f" (the emulator exited: {emu.stderr.strip()[-500:]})"
                    rows.append({"servo_hz": hz, "refused": why})
                    continue
                try:
                    rows.append(hold_at_rate(drv, hz, seconds))
                finally:
                    drv.close()
        sustained = [float(r["servo_hz"]) for r in rows if r.get("sustained")]
        answered = [float(r["servo_hz"]) for r in rows if r.get("answered_every_tick")]
        results[name] = {
            "bitrate": can.bitrate,
            "fd": can.fd,
            "data_bitrate": can.data_bitrate if can.fd else None,
            "wire_ceiling_hz": round(ceiling, 1) if request_response else None,
            "highest_sustained_hz": max(sustained) if sustained else None,
            "highest_answered_every_tick_hz": max(answered) if answered else None,
            # A tick's commands go out back to back and the replies follow them on the wire:
            # the last motor's reply cannot come sooner than 2 x motors frame times.
            "wire_floor_last_reply_us": round(1e6 * frames * floor_frame_s, 1)
            if request_response
            else None,
            "rates": rows,
        }
    return {
        "bench": "can",
        "robot": robot_name,
        "motors": len(motors.all),
        "protocol": motors.protocol,
        "seconds_per_rate": seconds,
        "interface": "udp_multicast (emulator in its own process)",
        "round_trip_target_us": ROUND_TRIP_TARGET_US,
        "configs": results,
    }


def format_table(res: dict[str, Any]) -> str:
    """A human-readable table of :func:`run_can_bench`'s result."""
    lines = [
        f"bench can: {res['robot']} ({res['motors']} motors, {res['protocol']}), {res['interface']}"
    ]
    for name, c in res["configs"].items():
        lines.append(
            f"{name}: wire ceiling {c['wire_ceiling_hz']} Hz, highest sustained "
            f"{c['highest_sustained_hz']} Hz, every motor answered every tick up to "
            f"{c['highest_answered_every_tick_hz']} Hz, wire floor of the last reply "
            f"{c['wire_floor_last_reply_us']} us"
        )
        for r in c["rates"]:
            if "refused" in r:
                lines.append(f"  {r['servo_hz']:>6g} Hz  refused: {r['refused']}")
                continue
            rt = r["round_trip_us"] or {}
            lat = r["lateness_us"] or {}
            lines.append(
                f"  {r['servo_hz']:>6g} Hz  load {r['bus_load_pct']:>5.1f} %  round trip p50 "
                f"{rt.get('p50')} p99 {rt.get('p99')} us  lateness p99 {lat.get('p99')} us  "
                f"missing {r['replies_missing']}/{r['replies_expected']}"
                f"{'  sustained' if r['sustained'] else ''}"
            )
    return "\n".join(lines)
