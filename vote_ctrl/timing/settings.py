"""``[realtime]``: how the wall clock meets its deadlines (sleeps, spins, scheduling, CPUs, the
garbage collector); collected into one Config by :mod:`vote_ctrl.config`."""

from __future__ import annotations

import dataclasses
from typing import Annotated

from pydantic import Field

from vote_ctrl.schema import Unique, section


@section("realtime")
class RealtimeConfig:
    """How the wall clock meets deadlines (WallClock scheduler, the control thread)."""

    spin_s: Annotated[
        float,
        Field(
            ge=0.0,
            le=0.1,
            description="spin this long before each deadline after a coarse sleep, s",
        ),
    ] = 0.0004
    sched_fifo: Annotated[
        bool, Field(description="try SCHED_FIFO on the control thread (falls back cleanly)")
    ] = True
    fifo_priority: Annotated[
        int, Field(ge=1, le=99, description="SCHED_FIFO priority of the control thread")
    ] = 80
    timer_slack_ns: Annotated[
        int, Field(ge=1, le=100000000, description="timer slack of the control thread, ns")
    ] = 1
    switch_interval_s: Annotated[
        float,
        Field(
            ge=1e-06,
            le=1.0,
            description=(
                "switch interval while the loop sleeps (shorter: the GIL comes back sooner from a "
                "Python-heavy thread), s"
            ),
        ),
    ] = 5e-3
    hold_switch_interval_s: Annotated[
        float,
        Field(
            ge=1e-06,
            le=1.0,
            description=(
                "switch interval while the loop spins and works (the GIL stays with the control "
                "thread), s"
            ),
        ),
    ] = 5e-3
    control_cpus: Annotated[
        list[Annotated[int, Field(ge=0, le=4095)]],
        Field(
            description="CPUs the control thread runs on (empty = auto: every CPU but the worker's)"
        ),
        Unique,
    ] = dataclasses.field(default_factory=lambda: [])
    pin_cpus: Annotated[
        bool,
        Field(
            description=(
                "pin the control thread and the policy worker to different CPUs (on a machine with"
                " 2 or more)"
            )
        ),
    ] = True
    gc_freeze: Annotated[
        bool,
        Field(
            description=(
                "collect and freeze the heap before the loop and pause automatic garbage "
                "collection until it ends (no collector pauses in the loop)"
            )
        ),
    ] = True
    start_lead_s: Annotated[
        float,
        Field(
            ge=0.0,
            le=1.0,
            description=(
                "the first tick's deadline is this far after the loop starts (so tick 0 is not "
                "late), s"
            ),
        ),
    ] = 0.002
