"""The vendor's own SDK (piper_sdk 0.6.2) drives the emulated PiPER as it drives the arm.

The SDK connects, queries the firmware, enables the arm through 0x471 until the low-speed
feedback reports every joint enabled, switches to CAN joint mode (0x151), commands a joint
motion (0x155-0x157) and reads it back (0x2A5-0x2A7) and the arm status (0x2A1). The same
emulator serves our PiperDriver (test_piper_emulator.py); nothing is shaped around the SDK.
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable, Iterator

import pytest

from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.emulate.piper import JOINT_LIMITS_DEG
from vote_ctrl.robot import load_robot

piper_sdk = pytest.importorskip("piper_sdk")

pytestmark = pytest.mark.filterwarnings(
    "ignore:The 'bustype' argument is deprecated:DeprecationWarning"
)


def wait_for(
    cond: Callable[[], bool], timeout_s: float = 30.0, every: Callable[[], object] | None = None
) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if every is not None:
            every()
        if cond():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture
def sdk_and_emulator() -> Iterator[tuple[object, Emulator]]:
    channel = f"piper-vendor-{uuid.uuid4().hex}"
    emu = Emulator(load_robot("piper"), CanConfig(interface="virtual", channel=channel))
    piper = piper_sdk.C_PiperInterface_V2(can_name=channel, judge_flag=False, can_auto_init=False)
    piper.CreateCanBus(channel, bustype="virtual", judge_flag=False)
    piper.ConnectPort()
    try:
        yield piper, emu
    finally:
        piper.DisconnectPort()
        emu.close()


def joints_rad(piper: object) -> list[float]:
    js = piper.GetArmJointMsgs().joint_state  # type: ignore[attr-defined]
    return [math.radians(getattr(js, f"joint_{i}") / 1000.0) for i in range(1, 7)]


def test_the_vendor_sdk_enables_moves_and_reads_back(sdk_and_emulator) -> None:  # type: ignore[no-untyped-def]
    piper, emu = sdk_and_emulator
    assert wait_for(lambda: piper.GetArmStatus().time_stamp > 0)  # feedback flows
    assert not any(piper.GetArmEnableStatus())
    assert wait_for(lambda: piper.EnablePiper())  # 0x471 until bit 6 is set
    # the other joints hold where they are, inside the firmware's limits: a disabled arm rests
    # on its stops and sags past them by a hair, and the firmware refuses a target past a limit
    start = [
        min(max(q, math.radians(lo + 0.5)), math.radians(hi - 0.5))
        for q, (lo, hi) in zip(joints_rad(piper), JOINT_LIMITS_DEG, strict=True)
    ]
    target = list(start)
    target[0] = start[0] + 0.3  # J1 (base yaw) by 0.3 rad
    target_mdeg = [round(math.degrees(q) * 1000) for q in target]

    def command() -> None:
        piper.MotionCtrl_2(0x01, 0x01, 50, 0x00)  # CAN command mode, joint move, 50 % speed
        piper.JointCtrl(*target_mdeg)

    assert wait_for(lambda: abs(joints_rad(piper)[0] - target[0]) < 0.01, every=command)
    status = piper.GetArmStatus().arm_status
    assert status.ctrl_mode == 0x01  # CAN command mode fed back
    assert status.arm_status == 0x00  # normal
    q, _, _ = emu.physics.joints()
    assert q[0] == pytest.approx(target[0], abs=0.01)  # the emulated joint moved
    # A target over J1's limit (+-150 degrees) is refused and reported as such.
    over = list(target_mdeg)
    over[0] = 170_000
    piper.MotionCtrl_2(0x01, 0x01, 50, 0x00)
    piper.JointCtrl(*over)
    assert wait_for(lambda: piper.GetArmStatus().arm_status.arm_status == 0x04)
    assert abs(joints_rad(piper)[0] - target[0]) < 0.02  # it did not go there
