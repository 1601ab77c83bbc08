"""The emulated wire: frames occupy the bus for their time at the configured bit rate, so a
reply never comes sooner than a real bus allows (issue: the bus is a physical limit)."""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest

from vote_ctrl.drivers.can import damiao as dm
from vote_ctrl.drivers.can.airtime import frame_time_s
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.emulate.emulator import Emulator
from vote_ctrl.emulate.timeline import TURNAROUND_S, WireTimeline
from vote_ctrl.robot import load_robot


def test_the_timeline_books_frames_one_after_another() -> None:
    line = WireTimeline(CanConfig(fd=False, bitrate=1_000_000))
    ft = frame_time_s(8, 1_000_000)
    assert ft == pytest.approx(111e-6)
    ends = [line.arrive(100.0, 8) for _ in range(3)]  # three frames received at once
    assert ends == pytest.approx([100.0, 100.0 + ft, 100.0 + 2 * ft])
    reply = line.book(ends[-1] + TURNAROUND_S, 8)
    assert reply == pytest.approx(100.0 + 3 * ft + TURNAROUND_S)
    assert line.book(0.0, 8) == pytest.approx(reply + ft)  # ready long ago: still after


@pytest.mark.parametrize(("fd", "n_frames"), [(False, 16), (True, 16)])
def test_eight_replies_take_the_wire_time_of_sixteen_frames(fd: bool, n_frames: int) -> None:
    cfg = CanConfig(interface="virtual", channel=f"wire-{uuid.uuid4().hex}", fd=fd)
    robot = load_robot("openarm")
    motors = robot.description.motors
    assert motors is not None
    with Emulator(robot, cfg) as emu:
        bus = can.Bus(interface="virtual", channel=cfg.channel)
        got: list[can.Message] = []
        done = threading.Event()

        def listen() -> None:
            while len(got) < len(motors.all) and not done.is_set():
                msg = bus.recv(0.5)
                if msg is not None and msg.arbitration_id in {m.reply_id for m in motors.all}:
                    got.append(msg)

        t = threading.Thread(target=listen)
        t.start()
        time.sleep(0.05)
        t0 = time.time()
        for m in motors.all:  # refreshes: every motor answers with a feedback frame
            frame = dm.encode_refresh(m.motor_id)
            bus.send(
                can.Message(
                    arbitration_id=frame.arbitration_id,
                    data=frame.data,
                    is_extended_id=False,
                    timestamp=time.time(),
                )
            )
        t.join(timeout=2.0)
        done.set()
        bus.shutdown()
        assert emu.stats.replies >= len(motors.all)
    assert len(got) == len(motors.all)
    floor = n_frames * frame_time_s(8, cfg.bitrate, fd=fd, data_bitrate=cfg.data_bitrate)
    last = max(m.timestamp for m in got)
    assert last - t0 >= floor * 0.98  # never sooner than the wire allows
