"""The runtime's configuration sections: ``[planner]`` (where the policy runs, when it is asked),
``[execution]`` (async, sync, auto), and the simulated clock's ``[latency]`` and ``[lateness]``
models; collected into one Config by :mod:`vote_ctrl.config`."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

from pydantic import Field

from vote_ctrl.schema import Unique, section

LatenessModel = Literal["none", "constant", "normal", "exponential"]
LatencyModel = Literal["constant", "normal", "lognormal", "trace"]


@section("planner")
class PlannerConfig:
    """Where the policy runs and when it is asked for a new chunk (``vote_ctrl.runtime``)."""

    mode: Annotated[
        Literal["process", "thread"],
        Field(
            description=(
                "process = the policy (and, in simulation, its camera rendering) runs in a worker "
                "process; thread = on a thread of the control process (shares the GIL)"
            )
        ),
    ] = "process"
    trigger: Annotated[
        Literal["idle", "every"],
        Field(
            description=(
                "idle = as soon as the previous chunk is done; every = every `every_steps` steps"
            )
        ),
    ] = "idle"
    every_steps: Annotated[
        int, Field(ge=1, le=10000, description="trigger = every: action steps between observations")
    ] = 4
    worker_cpus: Annotated[
        list[Annotated[int, Field(ge=0, le=4095)]],
        Field(
            description=(
                "CPUs the policy worker runs on (empty = auto: the last CPU on a machine with 2 or"
                " more)"
            )
        ),
        Unique,
    ] = dataclasses.field(default_factory=lambda: [])
    start_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=3600.0,
            description="the worker must start and load the policy within this, s",
        ),
    ] = 120.0
    stop_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=600.0,
            description=(
                "how long stop() waits for a running predict() before the worker is killed, s"
            ),
        ),
    ] = 5.0
    virtual_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=3600.0,
            description=(
                "SimClock: real seconds to wait for one chunk before the policy counts as hung"
            ),
        ),
    ] = 120.0


@section("execution")
class ExecutionConfig:
    """How chunks are executed while the next one is computed (``vote_ctrl.runtime.planner``).

    ``async``: the next inference runs while the arm moves; a chunk acts from the first step
    after it is ready (its first actions, for steps already past, are dropped). ``sync`` (the
    stop-and-wait of openpi's and LeRobot's reference clients): execute ``replan_steps``
    actions of a chunk, then hold the arm at rest through the servo path until the next chunk
    is ready, and execute that one from its first action. ``auto`` picks one of the two per
    request from the delay estimate.
    """

    mode: Annotated[
        Literal["async", "sync", "auto"],
        Field(
            description=(
                "async | sync (stop and wait) | auto (sync while the delay estimate exceeds "
                "auto_async_max_fraction of the chunk, else async)"
            )
        ),
    ] = "auto"
    auto_async_max_fraction: Annotated[
        float,
        Field(
            ge=0.0,
            le=1.0,
            description=(
                "auto: the largest estimated delay executed asynchronously, as a fraction of the "
                "policy's chunk (0.25: 2 of 8 actions)"
            ),
        ),
    ] = 0.25
    replan_steps: Annotated[
        int,
        Field(
            ge=1,
            le=1024,
            description="sync: actions executed from each chunk before the next observation",
        ),
    ] = 4
    sync_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=3600.0,
            description=(
                "sync: the arm holds for a chunk this long before the stale-policy watchdog "
                "counts the wait, s"
            ),
        ),
    ] = 10.0
    delay_percentile: Annotated[
        float,
        Field(
            ge=0.0,
            le=100.0,
            description="the delay estimate: this percentile of recent chunk latencies",
        ),
    ] = 90.0
    delay_window: Annotated[
        int, Field(ge=1, le=4096, description="the delay estimate: over the last N chunks")
    ] = 16
    initial_delay_s: Annotated[
        float,
        Field(ge=0.0, le=60.0, description="the delay estimate before any chunk was measured, s"),
    ] = 0.0
    send_committed: Annotated[
        bool,
        Field(
            description=(
                "give each observation the actions already committed for the steps its "
                "inference overlaps (a prefix-conditioned policy reads them)"
            )
        ),
    ] = True
    roll_forward: Annotated[
        bool,
        Field(
            description=(
                "give the policy the joints rolled forward through the committed actions (the "
                "planned joint targets where its chunk starts to act) instead of the measured"
            )
        ),
    ] = False


@section("latency")
class LatencyConfig:
    """Policy latency model served by the SimClock (the planner releases chunks at
    ``t_obs + latency``). Ignored under the wall clock, where latency is real."""

    model: Annotated[LatencyModel, Field(description="constant | normal | lognormal | trace")] = (
        "constant"
    )
    constant_s: Annotated[float, Field(ge=0.0, le=3600.0, description="constant: latency, s")] = (
        0.05
    )
    mean_s: Annotated[float, Field(ge=0.0, le=3600.0, description="normal: mean latency, s")] = 0.05
    std_s: Annotated[
        float, Field(ge=0.0, le=3600.0, description="normal: standard deviation, s")
    ] = 0.01
    median_s: Annotated[
        float, Field(gt=0.0, le=3600.0, description="lognormal: median latency, s")
    ] = 0.05
    sigma: Annotated[
        float, Field(ge=0.0, le=10.0, description="lognormal: sigma of log(latency)")
    ] = 0.25
    trace_path: Annotated[
        str, Field(description="trace: text/CSV/JSON file of recorded latencies, s")
    ] = ""
    min_s: Annotated[
        float, Field(ge=0.0, le=3600.0, description="lower bound applied to every draw, s")
    ] = 0.0


@section("lateness")
class LatenessConfig:
    """Per-tick wake-up lateness injected by the SimClock (jitter tests)."""

    model: Annotated[LatenessModel, Field(description="none | constant | normal | exponential")] = (
        "none"
    )
    constant_s: Annotated[float, Field(ge=0.0, le=60.0, description="constant: lateness, s")] = 0.0
    mean_s: Annotated[
        float, Field(ge=0.0, le=60.0, description="normal: mean, s (draws below 0 become 0)")
    ] = 0.0
    std_s: Annotated[float, Field(ge=0.0, le=60.0, description="normal: standard deviation, s")] = (
        0.002
    )
    exp_mean_s: Annotated[float, Field(gt=0.0, le=60.0, description="exponential: mean, s")] = 0.001
