"""The vendor's own library (damiao-motor 1.0.6) drives the emulated OpenArm motors.

The emulator must answer the vendor's code as the firmware would: enable, a register read
and write, MIT commands with one feedback reply each, routed by the reply's D0 low nibble (the
library routes so; it does not filter ids). Nothing here is shaped around the library: the
same emulator serves our driver (test_damiao_emulator.py).
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator

import pytest

from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.robot import load_robot

damiao_motor = pytest.importorskip("damiao_motor")


@pytest.fixture
def setup() -> Iterator[tuple[Emulator, object]]:
    channel = f"vendor-{uuid.uuid4().hex}"
    emu = Emulator(load_robot("openarm"), CanConfig(interface="virtual", channel=channel))
    ctrl = damiao_motor.DaMiaoController(channel=channel, bustype="virtual")
    try:
        yield emu, ctrl
    finally:
        ctrl.shutdown()
        emu.close()


def wait_for(cond, timeout_s: float = 30.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return False


# The library opens its bus with python-can's deprecated ``bustype`` argument.
@pytest.mark.filterwarnings("ignore:The 'bustype' argument is deprecated:DeprecationWarning")
def test_the_vendor_library_enables_commands_and_reads_back(setup) -> None:  # type: ignore[no-untyped-def]
    emu, ctrl = setup
    motor = ctrl.add_motor(motor_id=0x01, feedback_id=0x11, motor_type="8009")
    motor.enable()
    assert wait_for(lambda: motor.get_states().get("status_code") == 1)
    # Registers: the vendor's read of PMAX/TMAX and its timeout write (ms -> 50 us units).
    assert motor.get_register(21, timeout=1.0) == pytest.approx(12.5)
    assert motor.get_register(23, timeout=1.0) == pytest.approx(54.0)
    motor.set_can_timeout(500)
    assert wait_for(lambda: emu.firmware.motors[0x01].timeout_units == 10000)  # type: ignore[attr-defined]
    # The firmware echoes a register write (op 0x55) on the feedback id; this library takes
    # the echo for a feedback frame (it recognises 0x33 replies only), so its state is garbage
    # until the next feedback: ask for one (register refresh) before reading the position.
    q, _, _ = emu.physics.joints()
    motor.request_motor_feedback()
    assert wait_for(lambda: abs(motor.get_states()["pos"] - q[0]) < 0.01)
    # A base-yaw motion (joint1 carries no gravity load): MIT commands at 200 Hz for 1 s.
    start = motor.get_states()["pos"]
    target = start + 0.4
    for _ in range(200):
        motor.send_cmd_mit(target_position=target, stiffness=60.0, damping=2.0)
        time.sleep(0.005)
    state = motor.get_states()
    assert state["status_code"] == 1
    assert state["pos"] == pytest.approx(target, abs=0.03)
    assert state["can_id"] == 0x01
    # The emulated joint really moved (not only the reported number).
    q, _, _ = emu.physics.joints()
    assert q[0] == pytest.approx(target, abs=0.03)
    motor.disable()
    assert wait_for(lambda: motor.get_states().get("status_code") == 0)
