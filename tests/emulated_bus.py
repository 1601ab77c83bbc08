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
