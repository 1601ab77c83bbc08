"""Injected faults through the whole runtime: Runner + ArmStack + the Damiao driver + the
emulated OpenArm (virtual bus, wall clock, the policy on the planner thread).

A motor error reaches the driver in the reply that carries it; the servo stage reads the
driver's flags every tick, so the run e-stops at the next servo tick (no tick runs between
the reply and the e-stop, however late this shared machine starts it), the arm is damped, and
the run's record holds the fault.
"""

from __future__ import annotations

import dataclasses
import threading
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from vote_ctrl.config import load_config
from vote_ctrl.drivers.can.damiao_driver import DamiaoDriver
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.emulate.faults import parse_fault
from vote_ctrl.policy.replay import ReplayPolicy
from vote_ctrl.robot import load_robot
from vote_ctrl.robot.motors import mit_range
from vote_ctrl.runtime.host import PolicyAsHost
from vote_ctrl.runtime.inference import start_inference
from vote_ctrl.runtime.runner import Runner
from vote_ctrl.runtime.stack import ArmStack
from vote_ctrl.timing.clock import WallClock

SERVO_HZ = 250.0


class ProprioSource:
    def __init__(self, driver: DamiaoDriver) -> None:
        self.driver = driver

    def observe(self, k: int, now_s: float):  # type: ignore[no-untyped-def]
        from vote_ctrl.policy.base import Observation

        s = self.driver.read()
        return Observation(step=k, t_obs_s=now_s, instruction="hold", proprio=np.append(s.q, 1.0))


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["overtemp:5", "overcurrent:2"])
def test_a_motor_error_e_stops_within_two_servo_periods(fault: str, tmp_path: Path) -> None:
    robot = load_robot("openarm")
    cfg = load_config(
        robot="openarm",
        overrides=[
            "run.clock=wall",
            "planner.mode=thread",
            f"control.servo_hz={SERVO_HZ}",
            # the motor's error is the fault under test: a loaded machine that starves the
            # loop for a few hundred ms must not end the run on stale feedback first
            "watchdog.feedback_timeout_s=5.0",
        ],
    ).config
    can_cfg = CanConfig(interface="virtual", channel=f"estop-{uuid.uuid4().hex}", fd=True)
    cfg = dataclasses.replace(cfg, can=can_cfg)
    record = tmp_path / "bus.log"
    with Emulator(robot, can_cfg) as emu:
        clock = WallClock()
        driver = DamiaoDriver(robot, can_cfg, SERVO_HZ, clock, record_path=record, log=print)
        hold = np.zeros((400, 7))  # zero deltas: the arm holds where it starts
        inference = start_inference(cfg, PolicyAsHost(ReplayPolicy(hold, 8)))
        try:
            stack = ArmStack.build(cfg, robot, driver, max_steps=400)
            runner = Runner(
                cfg, stack, inference, source=ProprioSource(driver), driver=driver, clock=clock
            )
            # The fault comes 1.5 s into the emulator's life: the loop is running by then.
            timer = threading.Timer(
                1.5, lambda: emu.faults.add(parse_fault(f"{fault}@{emu.time_s:.3f}"))
            )
            timer.start()
            result = runner.run(episode={"seed": 0}, max_steps=400)
            timer.cancel()
        finally:
            inference.close()
    faults = result.loop.faults
    assert faults and faults[0].kind == "motor_fault" and faults[0].estop, faults
    assert result.estopped
    seen = min(fb.fault_t_s for fb in driver.feedback.values())
    # The first servo tick to start after the faulting reply e-stops: none runs in between.
    # Counted in ticks, not milliseconds: how late a tick starts is this shared VM's load (the
    # latency in time is `vote-ctrl bench`'s to measure); skipping the check is the bug.
    starts = result.loop.servo["t_start_s"]
    between = starts[(starts > seen) & (starts < faults[0].t_s)]
    assert between.size == 0, (
        f"{between.size} servo ticks ran after the reply before the e-stop "
        f"({1e3 * (faults[0].t_s - seen):.1f} ms)"
    )
    assert faults[0].t_s in starts  # the e-stop is a servo tick's
    # Damped: after the e-stop the healthy joints sink no faster than gravity / KD allows.
    frames = list(can.LogReader(str(record)))
    sent = [m for m in frames if not m.is_rx]
    from vote_ctrl.drivers.can import damiao as dm

    estop_frames = [
        dm.decode_command(bytes(m.data), mit_range("DM8009"))
        for m in sent
        if m.arbitration_id == 0x01 and dm.special_kind(bytes(m.data)) is None
    ]
    assert any(c.kp == 0.0 and c.kd > 4.0 for c in estop_frames)  # zero stiffness, damping
    assert any(bytes(m.data) == dm.DISABLE for m in sent)  # then disabled
