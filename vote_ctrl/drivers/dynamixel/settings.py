"""``[dynamixel]``: the DYNAMIXEL serial bus of a hardware run or an emulator (port, baud rate,
servo settings written at bring-up, the servo rate, timeouts); collected into one Config by
:mod:`vote_ctrl.config`."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from vote_ctrl.schema import section


@section("dynamixel")
class DynamixelConfig:
    """The DYNAMIXEL bus of a hardware run (``vote-ctrl hw --port``) or an emulator.

    The baud rate is the servos' own (their Baud Rate register); the adapter is opened at it.
    On an FTDI adapter (the U2D2) the kernel's latency timer (16 ms by default) batches every
    reply: set it to 1 ms (docs/servo-bus.md, 'On a real arm').
    """

    port: Annotated[
        str, Field(description="serial device of the bus (/dev/ttyUSB0; an emulator's pty)")
    ] = ""
    baud: Annotated[
        int,
        Field(
            description="bus bit rate, bit/s (0: the robot's [robot.servos] baud)",
            ge=0,
            le=4_500_000,
        ),
    ] = 0
    servo_hz: Annotated[
        float,
        Field(
            gt=0.0,
            le=2000.0,
            description=(
                "servo rate of a hw run on this bus, Hz (replaces control.servo_hz there; one "
                "Sync Write and one Sync Read per tick); refused above what the wire carries"
            ),
        ),
    ] = 200.0
    fast_sync_read: Annotated[
        Literal["auto", "on", "off"],
        Field(
            description=(
                "read the servos with Fast Sync Read (one reply packet for all): auto = where "
                "every servo's firmware has it (v45 and later)"
            )
        ),
    ] = "auto"
    return_delay_us: Annotated[
        int,
        Field(
            ge=0,
            le=508,
            description="Return Delay Time written to every servo at bring-up, us (2 us steps)",
        ),
    ] = 0
    bus_watchdog_ms: Annotated[
        int,
        Field(
            ge=0,
            le=2540,
            description=(
                "Bus Watchdog written at bring-up, ms (20 ms steps; 0 = off): a servo stops "
                "when the host falls silent this long"
            ),
        ),
    ] = 100
    profile_ms: Annotated[
        int,
        Field(
            ge=0,
            le=32767,
            description=(
                "time-based profile of the arm servos, ms (0: none, the goal is tracked at "
                "once; the stack already sends smooth goals)"
            ),
        ),
    ] = 0
    reply_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=5.0,
            description="bring-up and one-off reads: longest wait for a servo's status packet",
        ),
    ] = 0.05
    read_margin_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=0.1,
            description=(
                "servo tick: the wait for a Sync Read's replies beyond their wire time, s "
                "(USB latency; a servo later than this has missed the tick)"
            ),
        ),
    ] = 0.003
    missed_replies: Annotated[
        int,
        Field(
            ge=1,
            le=100,
            description="consecutive missed servo ticks of one servo that make a fault",
        ),
    ] = 2
    estop_hold_s: Annotated[
        float,
        Field(
            ge=0.0,
            le=10.0,
            description=(
                "e-stop: how long the servos hold the measured pose before torque goes off, s"
            ),
        ),
    ] = 0.5
    max_bus_load: Annotated[
        float,
        Field(gt=0.0, le=1.0, description="refuse a servo rate that loads the wire beyond this"),
    ] = 0.8
    record: Annotated[
        bool, Field(description="record the bus traffic (bus.log: time, direction, bytes)")
    ] = True
