"""``[can]``: the CAN bus of a hardware run or an emulator (interface, channel, bit timing,
timeouts); collected into one Config by :mod:`vote_ctrl.config`."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from vote_ctrl.schema import section

CanInterface = Literal[
    "socketcan", "virtual", "udp_multicast", "pcan", "slcan", "kvaser", "vector", "gs_usb"
]


@section("can")
class CanConfig:
    """The CAN bus of a hardware run or an emulator (python-can interface and bit timing).

    The interface's link settings live outside Python for SocketCAN
    (``ip link set can0 type can bitrate 1000000``): ``bitrate``/``data_bitrate`` here are what
    the bus runs at, used for adapters that set it themselves (pcan, slcan, ...) and for the
    wire-time model (bus load, the highest servo rate the motors allow).
    """

    interface: Annotated[
        CanInterface, Field(description="python-can interface (socketcan on a real can0)")
    ] = "socketcan"
    channel: Annotated[str, Field(min_length=1, description="bus channel (can0, a name)")] = "can0"
    bitrate: Annotated[
        int, Field(ge=10_000, le=1_000_000, description="nominal (arbitration) bit rate, bit/s")
    ] = 1_000_000
    fd: Annotated[bool, Field(description="CAN FD frames with bit-rate switching")] = False
    data_bitrate: Annotated[
        int, Field(ge=10_000, le=8_000_000, description="CAN FD data-phase bit rate, bit/s")
    ] = 5_000_000
    reply_timeout_s: Annotated[
        float,
        Field(gt=0.0, le=5.0, description="connect/enable: longest wait for a motor's answer"),
    ] = 0.1
    motor_timeout_s: Annotated[
        float,
        Field(
            ge=0.0,
            le=10.0,
            description="motor command timeout set at enable (Damiao register 9; 0 = never)",
        ),
    ] = 0.1
    max_bus_load: Annotated[
        float,
        Field(gt=0.0, le=1.0, description="refuse a servo rate that loads the bus beyond this"),
    ] = 0.9
    record: Annotated[bool, Field(description="record the bus traffic as candump .log")] = True
