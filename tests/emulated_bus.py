"""An emulated arm in its own process on udp_multicast, and the timing slack of runs against it.

``TIMING_SLACK``: ``vote-ctrl hw`` overrides for tests that check the CAN path (the arm moves,
the pick succeeds, a signal is handled), not its deadlines. Here the emulator, the driver, the
policy worker and the test share two vCPUs of a shared VM; the project's CI has seen an 85 ms
feedback gap (limit 50 ms) and a Damiao command timeout (100 ms) fire at the first tick from
that alone, and with five more busy processes a command gap over 1 s. The bounds are tested
where they are the point: the feedback watchdog in tests/control/test_watchdogs.py, the
motors' command timeout in tests/emulate/test_damiao_emulator.py, faulted and frozen motors in
tests/emulate/test_fault_estop.py and tests/emulate/test_piper_emulator.py; the defaults stay
what a real arm gets.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vote_ctrl.emulate.process import EmulatorProcess, emulate_argv

TIMING_SLACK: tuple[str, ...] = (
    "--set",
    "watchdog.feedback_timeout_s=2.0",
    "--set",
    "can.motor_timeout_s=3.0",
)


def emulator(
    robot: str,
    channel: str,
    cwd: Path | None = None,
    *,
    task: str | None = None,
    scene_port: int | str | None = None,
    faults: tuple[str, ...] = (),
    duration_s: float = 90.0,
    json: bool = False,
) -> EmulatorProcess:
    """``vote-ctrl emulate`` for ``robot`` on udp_multicast ``channel`` (the robot's own bit
    rates), not yet started: use it as a context manager."""
    cmd = emulate_argv(
        robot,
        "udp_multicast",
        channel,
        duration_s=duration_s,
        task=task,
        scene_port=None if scene_port is None else int(scene_port),
        faults=faults,
        json=json,
    )
    return EmulatorProcess(cmd, cwd=cwd)


DXL_SLACK: tuple[str, ...] = (
    "--set",
    "watchdog.feedback_timeout_s=2.0",
    "--set",
    "dynamixel.read_margin_s=0.05",
    "--set",
    "dynamixel.missed_replies=10",
    "--set",
    "dynamixel.bus_watchdog_ms=2000",
)
"""``vote-ctrl hw`` overrides for tests of the DYNAMIXEL path (not its deadlines): a loaded
machine delays the emulator's replies and the driver's ticks beyond what a real bus allows."""


def dxl_emulator(
    link: Path,
    cwd: Path | None = None,
    *,
    task: str | None = None,
    seed: int | None = None,
    scene_port: int | str | None = None,
    faults: tuple[str, ...] = (),
    duration_s: float = 120.0,
) -> EmulatorProcess:
    """``vote-ctrl emulate --robot widowx --port LINK``, not yet started (a context manager)."""
    cmd = [sys.executable, "-m", "vote_ctrl.cli", "emulate", "--robot", "widowx"]
    cmd += ["--port", str(link), "--seconds", f"{duration_s:g}"]
    if task is not None:
        cmd += ["--task", task]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    if scene_port is not None:
        cmd += ["--scene-port", str(scene_port)]
    for f in faults:
        cmd += ["--fault", f]
    return EmulatorProcess(cmd, cwd=cwd)
