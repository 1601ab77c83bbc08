"""Typed configuration: one schema, TOML layers merged by precedence, ``--set`` overrides.

Precedence (docs/design.md, 'Configuration'), lowest first::

    the schema's defaults < preset < robots/<name>/robot.toml < sim/tasks/<task>.toml
        < --config FILE < --set section.key=value

Each section is a frozen pydantic dataclass (:func:`vote_ctrl.schema.section`) and THE
configuration type of its component (the IK takes an IKConfig, the filter a SafetyConfig,
...): a key's default, range and meaning live in its field here and nowhere else;
``vote-ctrl config keys`` and ``config show`` are generated from them. Every layer is validated
as it is merged, so an error names the layer that introduced the bad value: the file (or the
``--set`` flag), the dotted key and what was expected (:mod:`vote_ctrl.schema`).

``robot.toml`` and task files also describe the robot or the task: their ``[robot]`` and
``[task]`` tables belong to the robot and task loaders and are skipped here; every other table
in them is a configuration override with the same schema.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field
from pydantic.fields import FieldInfo

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.errors import ConfigError
from vote_ctrl.resources import preset_file, robot_dir, task_file
from vote_ctrl.schema import (
    Unique,
    build,
    display_path,
    dump_toml,
    expected,
    fields_of,
    read_toml,
    section,
)

DEFAULTS = "defaults"
"""The source name of the schema's defaults (the lowest layer)."""
DEFAULT_ROBOT = "widowx"
"""The robot of commands that need one and were given none (collect, bench)."""
DEFAULT_TASK = "pick_cube"
"""The task of a run that names none (``run.task`` empty)."""


ClockKind = Literal["sim", "wall"]
EnsembleKind = Literal["vote", "none", "temporal", "adaptive", "average", "blend", "fresh"]
LatenessModel = Literal["none", "constant", "normal", "exponential"]
LatencyModel = Literal["constant", "normal", "lognormal", "trace"]
IKBackend = Literal["mink", "pinocchio"]
SafetyBackend = Literal["osqp", "daqp"]

# ----------------------------------------------------------------------------------------------
# Schema. Sections are frozen dataclasses; names carry units where they matter.


@section("run")
class RunConfig:
    """What a run is: robot, task, seed, clock and where its record goes."""

    robot: Annotated[str, Field(description="robot name (robots/<name>/); set by --robot")] = ""
    task: Annotated[str, Field(description="task name (sim/tasks/<name>.toml); set by --task")] = ""
    seed: Annotated[int, Field(ge=0, description="seed of every random stream of the run")] = 0
    clock: Annotated[ClockKind, Field(description="sim = virtual time, wall = real time")] = "sim"
    runs_dir: Annotated[str, Field(description="folder that receives one directory per run")] = (
        "runs"
    )


@section("control")
class ControlConfig:
    """Rates and the step grid of the control loop (docs/design.md, 'Time')."""

    action_hz: Annotated[
        float,
        Field(gt=0.0, le=10000.0, description="action ticks per second (one ensemble vote each)"),
    ] = 5.0
    servo_hz: Annotated[
        float,
        Field(gt=0.0, le=20000.0, description="servo ticks per second (smoothing, safety, driver)"),
    ] = 500.0
    max_committee: Annotated[
        int,
        Field(ge=1, le=256, description="K+1: predictions per step drawn from the newest chunks"),
    ] = 8
    step_offset: Annotated[
        int, Field(ge=0, le=64, description="chunk action i is for step k_obs + i + step_offset")
    ] = 0
    max_joint_step_rad: Annotated[
        float,
        Field(
            gt=0.0,
            le=3.2,
            description=(
                "joint action spaces: the most a joint target moves in one action step, rad "
                "(a farther target is clipped toward it and counted)"
            ),
        ),
    ] = 0.15


@section("ensemble")
class EnsembleConfig:
    """How the committee of predictions for one step becomes one action (docs/vote-method.md,
    'Ensemble voting')."""

    kind: Annotated[
        EnsembleKind,
        Field(description="vote | none | temporal | adaptive | average | blend | fresh"),
    ] = "vote"
    tau: Annotated[
        float, Field(ge=-1.0, le=1.0, description="vote: cosine threshold of the agreeing set")
    ] = 0.5
    tie: Annotated[
        Literal["upstream", "paper"],
        Field(
            description="vote: upstream = M wins if |M| >= floor(n/2); paper = M wins if |M| > |N|"
        ),
    ] = "upstream"
    dims: Annotated[
        list[Annotated[int, Field(ge=0, le=63)]],
        Field(min_length=1, description="action dims used by cosine similarities"),
        Unique,
    ] = dataclasses.field(default_factory=lambda: [0, 1, 2, 3, 4, 5, 6])
    temporal_m: Annotated[
        float, Field(ge=-100.0, le=100.0, description="temporal: w_i = exp(-m i), i = 0 the oldest")
    ] = 0.01
    adaptive_alpha: Annotated[
        float, Field(ge=-100.0, le=100.0, description="adaptive: w_j = exp(alpha cos(a_j, newest))")
    ] = 0.1
    blend_w_new: Annotated[
        float, Field(ge=0.0, le=1.0, description="blend: weight of the newer prediction, pairwise")
    ] = 0.7
    fresh_window: Annotated[
        int,
        Field(
            ge=0,
            le=256,
            description=(
                "fresh: when the agreeing set wins, its members at most this many steps older "
                "than the newest are averaged"
            ),
        ),
    ] = 2
    fresh_gripper: Annotated[
        Literal["voted", "newest", "majority"],
        Field(
            description="fresh: the gripper with the motion's weights, the newest's, or by majority"
        ),
    ] = "voted"
    absolute: Annotated[
        Literal["displacement", "raw"],
        Field(
            description=(
                "joint action spaces: the rule sees the absolute targets as they are (raw, "
                "measured best) or each one's displacement from the commanded target "
                "(displacement)"
            )
        ),
    ] = "raw"


@section("chunks")
class ChunksConfig:
    """Admission of chunks into the history (safety layer 1: reject)."""

    action_dim: Annotated[int, Field(ge=1, le=64, description="numbers per action")] = ACTION_DIM
    capacity: Annotated[int, Field(ge=1, le=4096, description="chunks kept in the history")] = 64
    max_abs: Annotated[
        list[Annotated[float, Field(gt=0.0)]],
        Field(
            min_length=1,
            description=(
                "per-dim |value| above which a chunk is rejected as far outside the action "
                "statistics"
            ),
        ),
    ] = dataclasses.field(default_factory=lambda: [1.0, 1.0, 1.0, 3.2, 3.2, 3.2, 1.0])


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


@section("watchdog")
class WatchdogConfig:
    """Stale-policy watchdog: hold while nothing covers the current step; fault after a while."""

    stale_timeout_s: Annotated[
        float,
        Field(gt=0.0, le=3600.0, description="no prediction for this long -> stale-policy fault"),
    ] = 1.0
    first_chunk_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=3600.0,
            description="allowance for the first chunk (policy warm-up) before the fault",
        ),
    ] = 30.0
    on_fault: Annotated[
        Literal["hold", "stop"],
        Field(description="after a stale-policy fault: keep holding or end the run"),
    ] = "stop"
    feedback_timeout_s: Annotated[
        float, Field(gt=0.0, le=10.0, description="joint feedback older than this -> e-stop, s")
    ] = 0.05
    tracking_error_rad: Annotated[
        float, Field(gt=0.0, le=10.0, description="a joint this far from its command ...")
    ] = 0.5
    tracking_ticks: Annotated[
        int, Field(ge=1, le=1000000, description="... for this many servo ticks -> e-stop")
    ] = 50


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


@section("ik")
class IKConfig:
    """Inverse kinematics at action ticks (``vote_ctrl.control.ik``).

    The defaults keep one solve inside the 1 ms action-tick budget: a warm-started solve for
    one Bridge step needs about 2 iterations, and 6 bound the worst case (each back end's cost
    per solve: ``vote-ctrl bench pipeline``, stages ``ik-mink`` / ``ik-pinocchio``). Each
    solve moves a joint at most velocity limit / action_hz (the motion budget of one step)."""

    backend: Annotated[
        IKBackend,
        Field(description="pinocchio (damped least squares) or mink (QP on the MuJoCo model)"),
    ] = "pinocchio"
    solver: Annotated[Literal["daqp", "osqp"], Field(description="mink's QP solver")] = "daqp"
    max_iterations: Annotated[
        int, Field(ge=1, le=100, description="iterations per solve (bounds the action-tick cost)")
    ] = 6
    position_tolerance_m: Annotated[
        float, Field(gt=0.0, le=0.1, description="converged below this position error, m")
    ] = 1e-4
    rotation_tolerance_rad: Annotated[
        float, Field(gt=0.0, le=1.0, description="converged below this rotation error, rad")
    ] = 1e-3
    orientation_weight: Annotated[
        float,
        Field(
            gt=0.0,
            le=100.0,
            description="weight of 1 rad of orientation error against 1 m of position error",
        ),
    ] = 0.5
    posture_cost: Annotated[
        float,
        Field(
            ge=0.0,
            le=10.0,
            description=(
                "mink: cost of the posture task toward home, per rad (a regulariser: it biases the"
                " converged pose, keep it small)"
            ),
        ),
    ] = 1e-3
    lm_damping: Annotated[
        float,
        Field(
            ge=0.0,
            le=100.0,
            description="Levenberg-Marquardt damping scale on the squared weighted task error",
        ),
    ] = 1.0
    damping: Annotated[
        float,
        Field(
            ge=0.0,
            le=1.0,
            description="constant diagonal damping (mink global damping; DLS minimum)",
        ),
    ] = 1e-9


@section("smoothing")
class SmoothingConfig:
    """Ruckig smoothing at servo ticks (``vote_ctrl.control.smoothing``)."""

    pass_through: Annotated[
        bool,
        Field(
            description=(
                "pass consecutive targets through with a target velocity (false: stop at every "
                "target)"
            )
        ),
    ] = True
    resync_error_rad: Annotated[
        float,
        Field(
            gt=0.0,
            le=10.0,
            description=(
                "re-plan from the command when the filter held the reference back by more than "
                "this, rad"
            ),
        ),
    ] = 0.05


@section("safety")
class SafetyConfig:
    """The QP safety filter at servo ticks (``vote_ctrl.control.safety``)."""

    backend: Annotated[SafetyBackend, Field(description="QP solver of the filter")] = "osqp"
    base: Annotated[
        Literal["measured", "commanded"],
        Field(
            description=(
                "integrate commands from the measured joints or from the previous command "
                "(position-servoed arms)"
            )
        ),
    ] = "measured"
    kp_1_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=10000.0,
            description=(
                "position feedback gain of the reference velocity, 1/s (at most control.servo_hz)"
            ),
        ),
    ] = 20.0
    breach_tolerance_rad: Annotated[
        float,
        Field(gt=0.0, le=1.0, description="measured joints this far past a limit -> e-stop, rad"),
    ] = 0.02
    workspace_margin_m: Annotated[
        float,
        Field(
            ge=0.0,
            le=0.05,
            description=(
                "the workspace boxes shrink by this for the filter (linearization; plus the arm's "
                "tracking lag), m"
            ),
        ),
    ] = 0.001
    workspace_decel_m_s2: Annotated[
        float,
        Field(
            gt=0.0,
            le=100.0,
            description="deceleration the workspace barrier assumes toward a wall, m/s^2",
        ),
    ] = 2.0
    brake_fraction: Annotated[
        float,
        Field(
            gt=0.0,
            le=1.0,
            description="fraction of the acceleration limit the joint braking barrier assumes",
        ),
    ] = 0.9
    workspace_recover_m_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=10.0,
            description="speed at which a point outside its box is pushed back in, m/s",
        ),
    ] = 0.02
    workspace_weight: Annotated[
        float,
        Field(
            gt=0.0,
            le=1000000000.0,
            description="QP weight per (m/s)^2 of workspace slack (tracking: 1 per (rad/s)^2)",
        ),
    ] = 1e4
    workspace_slack_tolerance_m_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=10.0,
            description=(
                "workspace slack above this drops the acceleration window and counts as a slack "
                "use, m/s"
            ),
        ),
    ] = 0.05
    intervention_tolerance_rad_s: Annotated[
        float,
        Field(
            gt=0.0, le=10.0, description="|v - v_ref| above this counts as an intervention, rad/s"
        ),
    ] = 1e-4
    active_tolerance: Annotated[
        float,
        Field(
            gt=0.0,
            le=1.0,
            description="a row within this of its bound counts as active (rad/s or m/s)",
        ),
    ] = 1e-6
    skip_qp_when_feasible: Annotated[
        bool, Field(description="skip the QP when the reference satisfies every row")
    ] = True
    osqp_eps: Annotated[
        float, Field(gt=0.0, le=1.0, description="OSQP absolute and relative tolerance")
    ] = 1e-5
    osqp_max_iter: Annotated[
        int, Field(ge=1, le=1000000, description="OSQP iteration limit (a run that hits it brakes)")
    ] = 4000
    daqp_iter_limit: Annotated[
        int, Field(ge=1, le=1000000, description="DAQP iteration limit (a run that hits it brakes)")
    ] = 1000


@section("hw")
class HwSection:
    """`vote-ctrl hw`: the camera sources, the instruction, homing, the run's length."""

    policy_camera: Annotated[
        str,
        Field(
            min_length=1,
            description=(
                "the policy's main camera: opencv:/dev/video0 | opencv:INDEX | opencv:FILE.mp4 "
                "| emulator (an emulated arm's scene, vote-ctrl emulate --task) | none (not set: "
                "a policy that sees a camera is refused); set by --camera"
            ),
        ),
    ] = "none"
    wrist_camera: Annotated[
        str,
        Field(min_length=1, description="the wrist camera (same forms; none: no wrist view)"),
    ] = "none"
    instruction: Annotated[
        str, Field(description="instruction given to the policy without an emulator scene")
    ] = "pick up the red cube"
    home_speed_rad_s: Annotated[
        float, Field(gt=0.0, le=2.0, description="peak joint speed of the move to home, rad/s")
    ] = 0.3
    max_steps: Annotated[
        int,
        Field(
            ge=0,
            le=1_000_000,
            description="action steps (0: the task's limit, or a replay's length)",
        ),
    ] = 0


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


Range = Annotated[
    list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)
]
TableTexture = Literal["plain", "checker", "grain"]
DistractorShape = Literal["box", "cylinder", "sphere"]
RGB = Annotated[list[Annotated[float, Field(ge=0.0, le=1.0)]], Field(min_length=3, max_length=3)]
DISTRACTOR_PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.93, 0.80, 0.12),  # yellow
    (0.55, 0.25, 0.70),  # purple
    (0.95, 0.50, 0.10),  # orange
    (0.92, 0.92, 0.92),  # white
    (0.15, 0.15, 0.15),  # black
    (0.10, 0.70, 0.75),  # cyan
    (0.95, 0.55, 0.70),  # pink
    (0.45, 0.30, 0.18),  # brown
)
"""The default distractor colours: none of them near pick_cube's red, green and blue."""


@section("scene")
class SceneVariationConfig:
    """How each episode's scene differs from the scene file, drawn from the episode's seed
    (the same draw wherever the episode runs). Each key is a range ``[lo, hi]``: a value is
    drawn uniformly in it per episode; ``[v, v]`` fixes it (``vote-ctrl eval --shift
    KEY=V``). The defaults change nothing (the scene as written). Magnitudes are drawn, their
    directions (camera shift and rotation axis, light tilt axis, tint) from the same stream.
    """

    light_scale: Annotated[
        Range, Field(description="factor on every light's diffuse and on the headlight")
    ] = dataclasses.field(default_factory=lambda: [1.0, 1.0])
    light_tilt_deg: Annotated[
        Range, Field(description="directional lights tilted by this angle, deg (random axis)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    light_tint: Annotated[
        Range, Field(description="light colour: each channel scaled by 1 +- this (random signs)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    camera_shift_m: Annotated[
        Range, Field(description="policy camera moved by this distance, m (random direction)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    camera_rotate_deg: Annotated[
        Range, Field(description="policy camera turned by this angle, deg (random axis)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    camera_fovy_deg: Annotated[
        Range, Field(description="added to the policy camera's field of view, deg")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    table_tint: Annotated[
        Range, Field(description="table colour: each channel scaled by 1 +- this (random signs)")
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    placement_scale: Annotated[
        Range,
        Field(description="the task's placement rectangle scaled about its centre (fixed: lo)"),
    ] = dataclasses.field(default_factory=lambda: [1.0, 1.0])
    object_tint: Annotated[
        Range,
        Field(description="cube and bowl colours: each channel scaled by 1 +- this (random signs)"),
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    table_textures: Annotated[
        list[TableTexture],
        Field(min_length=1, description="the table top's look, one drawn per episode"),
    ] = dataclasses.field(default_factory=lambda: ["plain"])
    distractors: Annotated[
        Range,
        Field(description="extra objects on the table (a whole number drawn in [lo, hi])"),
    ] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    distractor_shapes: Annotated[
        list[DistractorShape],
        Field(min_length=1, description="each distractor's shape, drawn from these"),
    ] = dataclasses.field(default_factory=lambda: ["box", "cylinder", "sphere"])
    distractor_colors: Annotated[
        list[RGB],
        Field(
            min_length=1,
            description="each distractor rgb, drawn from these (skipped: near a task colour)",
        ),
    ] = dataclasses.field(default_factory=lambda: [list(c) for c in DISTRACTOR_PALETTE])
    distractor_size_m: Annotated[
        Range, Field(description="a distractor's half size (box, cylinder radius, sphere), m")
    ] = dataclasses.field(default_factory=lambda: [0.012, 0.022])


RemoteVariant = Literal["openvla", "oft"]
GripperConvention = Literal["bridge", "inverted", "signed"]
DeltaFrame = Literal["base", "tool"]


@section("remote")
class RemoteConfig:
    """A policy on another machine (``--policy ws://HOST:PORT`` for openpi, ``--policy
    http://HOST:PORT/act`` for OpenVLA): what is sent, how long to wait, and how the server's
    actions map onto the robot's (Bridge: ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``, m and
    rad, gripper 1 = open). Defaults: openpi's LIBERO observation names, the Bridge convention.
    """

    variant: Annotated[
        RemoteVariant,
        Field(description="http:// servers: openvla = one (7,) action per POST; oft = a chunk"),
    ] = "openvla"
    image_key: Annotated[
        str, Field(min_length=1, description="openpi: observation key of the main image")
    ] = "observation/image"
    wrist_image_key: Annotated[
        str, Field(description="openpi: key of the wrist image (empty: none is sent)")
    ] = "observation/wrist_image"
    state_key: Annotated[
        str, Field(description="openpi: key of the state (joints, rad, and gripper; empty: none)")
    ] = "observation/state"
    prompt_key: Annotated[
        str, Field(min_length=1, description="openpi: key of the instruction")
    ] = "prompt"
    image_width: Annotated[
        int,
        Field(
            ge=8,
            le=1024,
            description="images are resized with padding to this width, px (server metadata wins)",
        ),
    ] = 224
    image_height: Annotated[
        int, Field(ge=8, le=1024, description="... and this height, px (server metadata wins)")
    ] = 224
    unnorm_key: Annotated[
        str, Field(description="openvla: the dataset statistics to unnormalize with (empty: none)")
    ] = ""
    chunk_size: Annotated[
        int,
        Field(
            ge=0,
            le=256,
            description=(
                "actions used per answer (0: the server's metadata, 1 for openvla, else refused)"
            ),
        ),
    ] = 0
    action_skip: Annotated[
        int,
        Field(
            ge=0,
            le=255,
            description="leading actions of each answer dropped (a chunk that starts earlier)",
        ),
    ] = 0
    action_dims: Annotated[
        list[Annotated[int, Field(ge=0, le=63)]],
        Field(
            min_length=7,
            max_length=7,
            description="which server dim gives dx, dy, dz, droll, dpitch, dyaw, gripper",
        ),
    ] = dataclasses.field(default_factory=lambda: [0, 1, 2, 3, 4, 5, 6])
    action_scale: Annotated[
        list[Annotated[float, Field(allow_inf_nan=False)]],
        Field(
            min_length=6,
            max_length=6,
            description="factor per delta dim (server units -> m and rad)",
        ),
    ] = dataclasses.field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    gripper: Annotated[
        GripperConvention,
        Field(
            description=(
                "server gripper: bridge = 1 open, 0 closed; inverted = 1 closed, 0 open; "
                "signed = -1 open, +1 closed (LIBERO)"
            )
        ),
    ] = "bridge"
    frame: Annotated[
        DeltaFrame,
        Field(description="frame of the server's deltas: base, or tool (rotated into base)"),
    ] = "base"
    connect_timeout_s: Annotated[
        float, Field(gt=0.0, le=120.0, description="connecting (and the metadata), s")
    ] = 5.0
    request_timeout_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=120.0,
            description="one request, sent to answered, s (then the connection is renewed)",
        ),
    ] = 2.0
    backoff_s: Annotated[
        float, Field(gt=0.0, le=60.0, description="first wait before reconnecting, s (doubles)")
    ] = 0.25
    max_backoff_s: Annotated[
        float, Field(gt=0.0, le=600.0, description="longest wait between reconnects, s")
    ] = 5.0
    max_response_bytes: Annotated[
        int,
        Field(ge=1024, le=1 << 30, description="a larger answer is refused unread, bytes"),
    ] = 8 << 20
    token_env: Annotated[
        str,
        Field(
            description=(
                "environment variable holding the server's bearer token (empty or unset: none; "
                "the token itself is never written to a run record)"
            )
        ),
    ] = "VOTE_CTRL_TOKEN"


ActionSpaceKind = Literal["ee_delta", "joint_position", "joint_relative", "joint_velocity"]
"""What a policy's actions mean (see :mod:`vote_ctrl.control.action_space`)."""
GripperKind = Literal["open1", "closed1", "binary", "width_m"]
"""A policy's gripper number: 1 = open (Bridge), 1 = closed, open above a threshold, or the jaw
opening in metres."""


@section("policy")
class PolicySection:
    """Which policy a command runs and what it sees (``sim``, ``eval``, ``collect``, ``hw``,
    ``bench``); a checkpoint's own chunk size, camera and image size win (warned)."""

    name: Annotated[
        str,
        Field(
            description=(
                "default (the shipped checkpoint of the robot and task, else scripted) | scripted "
                "| a checkpoint directory | ws://HOST:PORT (openpi server) | http://HOST:PORT/act "
                "(OpenVLA server) | replay:FILE (hw); set by --policy"
            )
        ),
    ] = "default"
    chunk: Annotated[
        int,
        Field(
            ge=1,
            le=256,
            description=(
                "actions per chunk of the scripted expert and of a replay (a checkpoint says "
                "its own); set by --chunk"
            ),
        ),
    ] = 8
    camera: Annotated[
        str,
        Field(
            description=(
                "camera the policy sees (a camera of the scene: policy, third_person, wrist); a "
                "checkpoint trained on another camera wins"
            )
        ),
    ] = "policy"
    image_width: Annotated[
        int,
        Field(
            ge=8, le=640, description="policy camera image width when the policy does not say, px"
        ),
    ] = 64
    image_height: Annotated[
        int, Field(ge=8, le=480, description="policy camera image height, px")
    ] = 64
    action_space: Annotated[
        ActionSpaceKind,
        Field(
            description=(
                "what the actions mean: ee_delta (Bridge [dx dy dz droll dpitch dyaw g]) | "
                "joint_position (absolute, rad) | joint_relative (offsets from the joints at the "
                "observation) | joint_velocity (rad/s over each step); a checkpoint says its own"
            )
        ),
    ] = "ee_delta"
    gripper: Annotated[
        GripperKind,
        Field(
            description=(
                "the gripper number: open1 (1 open, 0 closed) | closed1 (1 closed) | binary "
                "(open above gripper_threshold) | width_m (jaw opening, m)"
            )
        ),
    ] = "open1"
    gripper_threshold: Annotated[
        float, Field(ge=-10.0, le=10.0, description="binary gripper: open above this value")
    ] = 0.5


@section("sim")
class SimSection:
    """`vote-ctrl sim` / `eval` / `collect`: episodes, video, the scripted expert's noise and
    motion (the policy and what it sees: ``[policy]``)."""

    episodes: Annotated[int, Field(ge=1, le=100000, description="episodes per run")] = 1
    video_width: Annotated[int, Field(ge=16, le=640, description="--video frame width, px")] = 320
    video_height: Annotated[int, Field(ge=16, le=480, description="--video frame height, px")] = 240
    video_fps: Annotated[
        float, Field(gt=0.0, le=100.0, description="--video frames per second of simulated time")
    ] = 20.0
    noise_translation_m: Annotated[
        float,
        Field(ge=0.0, le=0.05, description="expert noise: gaussian sigma on translation deltas, m"),
    ] = 0.0
    noise_rotation_rad: Annotated[
        float,
        Field(ge=0.0, le=0.25, description="expert noise: gaussian sigma on rotation deltas, rad"),
    ] = 0.0
    wrong_mode_prob: Annotated[
        float,
        Field(
            ge=0.0,
            le=1.0,
            description="expert noise: probability of a wrong-mode chunk (wrong cube or gripper)",
        ),
    ] = 0.0
    expert_square_up: Annotated[
        bool,
        Field(
            description=(
                "scripted expert: turn the fingers square to the cube before descending (false: "
                "keep the yaw)"
            )
        ),
    ] = True


@dataclass(frozen=True)
class Config:
    """The resolved configuration of one run."""

    run: RunConfig = field(default_factory=RunConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    chunks: ChunksConfig = field(default_factory=ChunksConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    lateness: LatenessConfig = field(default_factory=LatenessConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    policy: PolicySection = field(default_factory=PolicySection)
    sim: SimSection = field(default_factory=SimSection)
    can: CanConfig = field(default_factory=CanConfig)
    hw: HwSection = field(default_factory=HwSection)
    remote: RemoteConfig = field(default_factory=RemoteConfig)
    scene: SceneVariationConfig = field(default_factory=SceneVariationConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (section -> key -> value), e.g. for JSON or TOML."""
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in dataclasses.fields(self)}


SECTIONS: dict[str, type] = typing.get_type_hints(Config)
"""Section name -> section dataclass."""

DESCRIPTION_TABLES: dict[str, str] = {"robot": "robot.toml", "task": "task"}
"""Tables that describe a robot or a task (not configuration); allowed only in their files."""


def section_fields(name: str) -> dict[str, FieldInfo]:
    """The pydantic fields of section ``name`` (type, constraints, description, default)."""
    return fields_of(SECTIONS[name])


# ----------------------------------------------------------------------------------------------
# Layers


@dataclass(frozen=True)
class Layer:
    """One source of configuration values: a parsed TOML file or the ``--set`` flags."""

    source: str
    tables: dict[str, Any]


def file_layer(path: Path, *, description_table: str | None = None) -> Layer:
    """A layer from a TOML file. ``description_table`` ('robot' or 'task') is skipped."""
    tables = read_toml(path, ConfigError)
    source = display_path(path)
    result: dict[str, Any] = {}
    for name, value in tables.items():
        if name == description_table:
            continue
        if name in DESCRIPTION_TABLES:
            raise ConfigError(
                source,
                name,
                f"a [{name}] table belongs in {DESCRIPTION_TABLES[name]} files, not here",
            )
        if name not in SECTIONS:
            known = ", ".join(SECTIONS)
            raise ConfigError(source, name, f"unknown section; sections are: {known}")
        result[name] = value
    return Layer(source, result)


def _parse_override_value(text: str) -> Any:
    """A ``--set`` value is read as a TOML value; anything that is not (``vote``) is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


@dataclass(frozen=True)
class Flag:
    """A command-line flag's typed value for one key: ``--chunk 16`` is
    ``Flag("policy.chunk", 16, "--chunk 16")``. No TOML text is built from it, so a quote or a
    backslash in a path stays what it is; the record names the flag as typed."""

    key: str
    value: Any
    shown: str


def flag_layers(flags: Sequence[Flag]) -> list[Layer]:
    """One layer per flag (an error names the flag as the user typed it)."""
    layers = []
    for f in flags:
        section_name, _, name = f.key.partition(".")
        if section_name not in SECTIONS or not name:
            raise ValueError(f"flag {f.shown!r}: {f.key!r} is not a section.key")
        layers.append(Layer(f.shown, {section_name: {name: f.value}}))
    return layers


def override_layer(assignments: Sequence[str]) -> list[Layer]:
    """Layers from ``--set section.key=value`` flags, one per flag so errors name the flag."""
    layers = []
    for item in assignments:
        source = f"--set {item}"
        key, sep, text = item.partition("=")
        key = key.strip()
        section_name, dot, name = key.partition(".")
        if not sep or not dot or not section_name or not name or "." in name:
            raise ConfigError(source, key, "expected --set section.key=value")
        if section_name not in SECTIONS:
            known = ", ".join(SECTIONS)
            raise ConfigError(source, section_name, f"unknown section; sections are: {known}")
        layers.append(Layer(source, {section_name: {name: _parse_override_value(text.strip())}}))
    return layers


MOVED_KEYS = {
    "sim.policy": "policy.name",
    "sim.chunk": "policy.chunk",
    "sim.camera": "policy.camera",
    "sim.image_width": "policy.image_width",
    "sim.image_height": "policy.image_height",
}
"""Keys that moved to another section: a file or --set that still uses one is told where."""


def _merge_section(name: str, raw: Any, source: str, base: Any) -> Any:
    """Merge ``raw`` (a table from one layer) over the section instance ``base``."""
    if not isinstance(raw, dict):
        raise ConfigError(source, name, f"expected a table [{name}], got {type(raw).__name__}")
    for old, new in MOVED_KEYS.items():
        section, key = old.split(".")
        if section == name and key in raw:
            raise ConfigError(source, old, f"moved: it is {new} now")
    return build(
        SECTIONS[name],
        dataclasses.asdict(base) | raw,
        source=source,
        error=ConfigError,
    )


def merge_layers(layers: Sequence[Layer]) -> tuple[Config, dict[str, str]]:
    """Merge layers over the defaults in order (later wins). Returns the config and
    key -> source of its value (keys left at their default have none)."""
    sections = {name: cls() for name, cls in SECTIONS.items()}
    origin: dict[str, str] = {}
    for layer in layers:
        for name, raw in layer.tables.items():
            sections[name] = _merge_section(name, raw, layer.source, sections[name])
            for key in raw:
                origin[f"{name}.{key}"] = layer.source
    config = Config(**sections)
    _cross_check(config, origin)
    return config, origin


def _cross_check(config: Config, origin: Mapping[str, str]) -> None:
    """Constraints that span keys."""
    c = config.control
    if c.action_hz > c.servo_hz:
        key = "control.action_hz"
        raise ConfigError(
            origin.get(key, origin.get("control.servo_hz", DEFAULTS)),
            key,
            f"expected at most control.servo_hz = {c.servo_hz:g}, got "
            f"{c.action_hz:g} (one servo tick at least per action)",
        )
    if config.safety.kp_1_s > c.servo_hz:
        key = "safety.kp_1_s"
        raise ConfigError(
            origin.get(key, origin.get("control.servo_hz", DEFAULTS)),
            key,
            f"expected at most control.servo_hz = {c.servo_hz:g} (1/dt is "
            f"deadbeat), got {config.safety.kp_1_s:g}",
        )
    both = set(config.planner.worker_cpus) & set(config.realtime.control_cpus)
    if both:
        key = "planner.worker_cpus"
        raise ConfigError(
            origin.get(key, DEFAULTS),
            key,
            f"CPUs {sorted(both)} are also in realtime.control_cpus: the worker and "
            "the control thread must not share a CPU",
        )
    dims = config.ensemble.dims
    if max(dims) >= config.chunks.action_dim:
        key = "ensemble.dims"
        raise ConfigError(
            origin.get(key, DEFAULTS),
            key,
            f"expected dims < chunks.action_dim = {config.chunks.action_dim}, got {dims}",
        )
    if len(config.chunks.max_abs) != config.chunks.action_dim:
        key = "chunks.max_abs"
        raise ConfigError(
            origin.get(key, DEFAULTS),
            key,
            f"expected {config.chunks.action_dim} numbers (chunks.action_dim), "
            f"got {len(config.chunks.max_abs)}",
        )


@dataclass(frozen=True)
class ResolvedConfig:
    """A merged configuration together with where each value came from."""

    config: Config
    origin: dict[str, str]
    layers: tuple[str, ...]

    def to_toml(self, *, with_origin: bool = True) -> str:
        """The resolved configuration as TOML (comments name the layer of each non-default),
        read back unchanged by ``--config``."""
        notes = (
            {k: f"from {v}" for k, v in self.origin.items() if v != DEFAULTS}
            if with_origin
            else None
        )
        return dump_toml(self.config.to_dict(), notes)


def load_config(
    *,
    robot: str | None = None,
    task: str | None = None,
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: Sequence[str] = (),
    flags: Sequence[Flag] = (),
) -> ResolvedConfig:
    """Resolve the configuration from its layers (see the module docstring for precedence)."""
    layers: list[Layer] = []
    if preset:
        layers.append(file_layer(preset_file(preset)))
    if robot:
        layers.append(file_layer(robot_dir(robot) / "robot.toml", description_table="robot"))
        layers.append(Layer("--robot", {"run": {"robot": robot}}))
    if task:
        layers.append(file_layer(task_file(task), description_table="task"))
        layers.append(Layer("--task", {"run": {"task": task}}))
    if config_file:
        layers.append(file_layer(Path(config_file)))
    layers.extend(flag_layers(flags))  # the shortcut flags beat the files; --set beats them
    layers.extend(override_layer(overrides))
    config, origin = merge_layers(layers)
    return ResolvedConfig(config, origin, (DEFAULTS, *(layer.source for layer in layers)))


# ----------------------------------------------------------------------------------------------
# Documentation, generated from the schema


def schema_doc() -> str:
    """Every key with what it expects, its default and its meaning (``vote-ctrl config
    keys``)."""
    out = []
    for name in SECTIONS:
        default = dataclasses.asdict(SECTIONS[name]())
        for key, info in section_fields(name).items():
            out.append(
                f"{name}.{key}: {expected(info.annotation, info.metadata)}; default "
                f"{default[key]!r} -- {info.description or ''}"
            )
    return "\n".join(out)


def documented_defaults() -> str:
    """The defaults as TOML with each key's meaning as a comment (``vote-ctrl config show``
    with no layers says the same, without the comments)."""
    notes = {
        f"{name}.{key}": info.description or ""
        for name in SECTIONS
        for key, info in section_fields(name).items()
    }
    return dump_toml(Config().to_dict(), notes)


__all__ = [
    "DEFAULTS",
    "SECTIONS",
    "ChunksConfig",
    "Config",
    "ControlConfig",
    "EnsembleConfig",
    "IKConfig",
    "LatencyConfig",
    "LatenessConfig",
    "Layer",
    "PlannerConfig",
    "RealtimeConfig",
    "ResolvedConfig",
    "RunConfig",
    "SafetyConfig",
    "SimSection",
    "SmoothingConfig",
    "WatchdogConfig",
    "documented_defaults",
    "load_config",
    "merge_layers",
    "override_layer",
    "schema_doc",
]
