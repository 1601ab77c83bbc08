"""Typed configuration: schema, TOML layers merged by precedence, ``--set`` overrides.

Precedence (DESIGN.md section 6), lowest first::

    config/default.toml < preset < robots/<name>/robot.toml < sim/tasks/<task>.toml
        < --config FILE < --set section.key=value

Every layer is validated as it is merged, so an error names the layer that introduced the bad
value: the file (or the ``--set`` flag), the dotted key and what was expected.

``robot.toml`` and task files also describe the robot or the task: their ``[robot]`` and
``[task]`` tables belong to the robot and task loaders and are skipped here; every other table
in them is a configuration override with the same schema as ``config/default.toml``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from vote_ctrl.errors import ConfigError
from vote_ctrl.resources import data_dir, preset_file, robot_dir, task_file

# ----------------------------------------------------------------------------------------------
# Field helpers. Each constraint lives in the field's metadata; `_check_value` enforces it.


def _num(
    default: float,
    doc: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
) -> Any:
    return field(default=default, metadata={"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open})


def _opt(default: Any, doc: str, **meta: Any) -> Any:
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"doc": doc, **meta})
    return field(default=default, metadata={"doc": doc, **meta})


# ----------------------------------------------------------------------------------------------
# Schema. Sections are frozen dataclasses; names carry units where they matter. Each section is
# THE configuration type of its component (the IK takes an IKConfig, the filter a SafetyConfig,
# ...): a default lives in the field here and nowhere else.


class _Section:
    """Validates every field against its metadata when built directly (tests, Python API):
    ValueError naming ``section.key``. Merged layers were checked before, with the source."""

    def __post_init__(self) -> None:
        name = _SECTION_NAMES.get(type(self).__name__, type(self).__name__)
        hints = _section_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            checked = _check_value(hints[f.name], value, f.metadata)
            if checked is None:
                raise ValueError(f"{name}.{f.name}: expected "
                                 f"{_describe(hints[f.name], f.metadata)}, got {value!r}")
            if checked is not value:
                object.__setattr__(self, f.name, checked)

EnsembleKind = Literal["vote", "none", "temporal", "adaptive", "average", "blend"]
LatenessModel = Literal["none", "constant", "normal", "exponential"]
LatencyModel = Literal["constant", "normal", "lognormal", "trace"]


@dataclass(frozen=True)
class RunConfig(_Section):
    """What a run is: robot, task, seed, clock and where its record goes."""

    robot: str = _opt("", "robot name (robots/<name>/); set by --robot")
    task: str = _opt("", "task name (sim/tasks/<name>.toml); set by --task")
    seed: int = _opt(0, "seed of every random stream of the run", lo=0)
    clock: Literal["sim", "wall"] = _opt("sim", "sim = virtual time, wall = real time")
    runs_dir: str = _opt("runs", "folder that receives one directory per run")


@dataclass(frozen=True)
class ControlConfig(_Section):
    """Rates and the step grid of the control loop (DESIGN.md section 3)."""

    action_hz: float = _num(5.0, "action ticks per second (one ensemble vote each)", lo=0.0,
                            hi=10_000.0, lo_open=True)
    servo_hz: float = _num(500.0, "servo ticks per second (smoothing, safety, driver)", lo=0.0,
                           hi=20_000.0, lo_open=True)
    max_committee: int = _opt(8, "K+1: predictions per step drawn from the newest chunks",
                              lo=1, hi=256)
    step_offset: int = _opt(0, "chunk action i is for step k_obs + i + step_offset", lo=0,
                            hi=64)


@dataclass(frozen=True)
class EnsembleConfig(_Section):
    """How the committee of predictions for one step becomes one action (vote-method.md 6-7)."""

    kind: EnsembleKind = _opt("vote", "vote | none | temporal | adaptive | average | blend")
    tau: float = _num(0.5, "vote: cosine threshold of the agreeing set", lo=-1.0, hi=1.0)
    tie: Literal["upstream", "paper"] = _opt(
        "upstream", "vote: upstream = M wins if |M| >= floor(n/2); paper = M wins if |M| > |N|"
    )
    dims: list[int] = _opt([0, 1, 2, 3, 4, 5, 6], "action dims used by cosine similarities",
                           lo=0, hi=63, nonempty=True, unique=True)
    temporal_m: float = _num(0.01, "temporal: w_i = exp(-m i), i = 0 the oldest", lo=-100.0,
                             hi=100.0)
    adaptive_alpha: float = _num(0.1, "adaptive: w_j = exp(alpha cos(a_j, newest))",
                                 lo=-100.0, hi=100.0)
    blend_w_new: float = _num(0.7, "blend: weight of the newer prediction, pairwise", lo=0.0,
                              hi=1.0)


@dataclass(frozen=True)
class ChunksConfig(_Section):
    """Admission of chunks into the history (safety layer 1: reject)."""

    action_dim: int = _opt(7, "numbers per action", lo=1, hi=64)
    capacity: int = _opt(64, "chunks kept in the history", lo=1, hi=4096)
    max_abs: list[float] = _opt(
        [1.0, 1.0, 1.0, 3.2, 3.2, 3.2, 1.0],
        "per-dim |value| above which a chunk is rejected as far outside the action statistics",
        lo=0.0, lo_open=True, nonempty=True,
    )


@dataclass(frozen=True)
class PlannerConfig(_Section):
    """Where the policy runs and when it is asked for a new chunk (``vote_ctrl.runtime``)."""

    mode: Literal["process", "thread"] = _opt(
        "process", "process = the policy (and, in simulation, its camera rendering) runs in a "
        "worker process; thread = on a thread of the control process (shares the GIL)")
    trigger: Literal["idle", "every"] = _opt(
        "idle", "idle = as soon as the previous chunk is done; every = every `every_steps` steps"
    )
    every_steps: int = _opt(4, "trigger = every: action steps between observations", lo=1,
                            hi=10_000)
    worker_cpus: list[int] = _opt([], "CPUs the policy worker runs on (empty = auto: the last "
                                  "CPU on a machine with 2 or more)", lo=0, hi=4095,
                                  unique=True)
    start_timeout_s: float = _num(120.0, "the worker must start and load the policy within "
                                  "this, s", lo=0.0, hi=3600.0, lo_open=True)
    stop_timeout_s: float = _num(5.0, "how long stop() waits for a running predict() before "
                                 "the worker is killed, s", lo=0.0, hi=600.0, lo_open=True)
    virtual_timeout_s: float = _num(120.0, "SimClock: real seconds to wait for one chunk before "
                                    "the policy counts as hung", lo=0.0, hi=3600.0,
                                    lo_open=True)


@dataclass(frozen=True)
class LatencyConfig(_Section):
    """Policy latency model served by the SimClock (the planner releases chunks at
    ``t_obs + latency``). Ignored under the wall clock, where latency is real."""

    model: LatencyModel = _opt("constant", "constant | normal | lognormal | trace")
    constant_s: float = _num(0.05, "constant: latency, s", lo=0.0, hi=3600.0)
    mean_s: float = _num(0.05, "normal: mean latency, s", lo=0.0, hi=3600.0)
    std_s: float = _num(0.01, "normal: standard deviation, s", lo=0.0, hi=3600.0)
    median_s: float = _num(0.05, "lognormal: median latency, s", lo=0.0, hi=3600.0,
                           lo_open=True)
    sigma: float = _num(0.25, "lognormal: sigma of log(latency)", lo=0.0, hi=10.0)
    trace_path: str = _opt("", "trace: text/CSV/JSON file of recorded latencies, s")
    min_s: float = _num(0.0, "lower bound applied to every draw, s", lo=0.0, hi=3600.0)


@dataclass(frozen=True)
class LatenessConfig(_Section):
    """Per-tick wake-up lateness injected by the SimClock (jitter tests)."""

    model: LatenessModel = _opt("none", "none | constant | normal | exponential")
    constant_s: float = _num(0.0, "constant: lateness, s", lo=0.0, hi=60.0)
    mean_s: float = _num(0.0, "normal: mean, s (draws below 0 become 0)", lo=0.0, hi=60.0)
    std_s: float = _num(0.002, "normal: standard deviation, s", lo=0.0, hi=60.0)
    exp_mean_s: float = _num(0.001, "exponential: mean, s", lo=0.0, hi=60.0, lo_open=True)


@dataclass(frozen=True)
class WatchdogConfig(_Section):
    """Stale-policy watchdog: hold while nothing covers the current step; fault after a while."""

    stale_timeout_s: float = _num(1.0, "no prediction for this long -> stale-policy fault",
                                  lo=0.0, hi=3600.0, lo_open=True)
    first_chunk_timeout_s: float = _num(
        30.0, "allowance for the first chunk (policy warm-up) before the fault", lo=0.0,
        hi=3600.0, lo_open=True,
    )
    on_fault: Literal["hold", "stop"] = _opt("stop", "after a stale-policy fault: keep holding "
                                             "or end the run")
    feedback_timeout_s: float = _num(0.05, "joint feedback older than this -> e-stop, s",
                                     lo=0.0, hi=10.0, lo_open=True)
    tracking_error_rad: float = _num(0.5, "a joint this far from its command ...", lo=0.0,
                                     hi=10.0, lo_open=True)
    tracking_ticks: int = _opt(50, "... for this many servo ticks -> e-stop", lo=1,
                               hi=1_000_000)


@dataclass(frozen=True)
class RealtimeConfig(_Section):
    """How the wall clock meets deadlines (WallClock scheduler, the control thread)."""

    spin_s: float = _num(0.0004, "spin this long before each deadline after a coarse sleep, s",
                         lo=0.0, hi=0.1)
    sched_fifo: bool = _opt(True, "try SCHED_FIFO on the control thread (falls back cleanly)")
    fifo_priority: int = _opt(80, "SCHED_FIFO priority of the control thread", lo=1, hi=99)
    timer_slack_ns: int = _opt(1, "timer slack of the control thread, ns", lo=1,
                               hi=100_000_000)
    switch_interval_s: float = _num(5e-3, "switch interval while the loop sleeps (shorter: the "
                                    "GIL comes back sooner from a Python-heavy thread), s",
                                    lo=1e-6, hi=1.0)
    hold_switch_interval_s: float = _num(5e-3, "switch interval while the loop spins and works "
                                         "(the GIL stays with the control thread), s",
                                         lo=1e-6, hi=1.0)
    control_cpus: list[int] = _opt([], "CPUs the control thread runs on (empty = auto: every "
                                   "CPU but the worker's)", lo=0, hi=4095, unique=True)
    pin_cpus: bool = _opt(True, "pin the control thread and the policy worker to different CPUs "
                          "(on a machine with 2 or more)")
    gc_freeze: bool = _opt(True, "collect and freeze the heap before the loop and pause "
                           "automatic garbage collection until it ends (no collector pauses in "
                           "the loop)")
    start_lead_s: float = _num(0.002, "the first tick's deadline is this far after the loop "
                               "starts (so tick 0 is not late), s", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class IKConfig(_Section):
    """Inverse kinematics at action ticks (``vote_ctrl.control.ik``).

    The defaults keep one solve inside the 1 ms action-tick budget: a warm-started solve for
    one Bridge step needs ~2 iterations (mink + daqp ~110 us each, osqp ~6x more; Pinocchio
    DLS ~45 us each), and 6 iterations bound the worst case (mink + daqp p99 ~0.9 ms). Each
    solve moves a joint at most velocity limit / action_hz (the motion budget of one step).
    """

    backend: Literal["mink", "pinocchio"] = _opt("pinocchio", "pinocchio (damped least "
                                                 "squares) or mink (QP on the MuJoCo model)")
    solver: Literal["daqp", "osqp"] = _opt("daqp", "mink's QP solver")
    max_iterations: int = _opt(6, "iterations per solve (bounds the action-tick cost)", lo=1,
                               hi=100)
    position_tolerance_m: float = _num(1e-4, "converged below this position error, m", lo=0.0,
                                       hi=0.1, lo_open=True)
    rotation_tolerance_rad: float = _num(1e-3, "converged below this rotation error, rad",
                                         lo=0.0, hi=1.0, lo_open=True)
    orientation_weight: float = _num(0.5, "weight of 1 rad of orientation error against 1 m of "
                                     "position error", lo=0.0, hi=100.0, lo_open=True)
    posture_cost: float = _num(1e-3, "mink: cost of the posture task toward home, per rad (a "
                               "regulariser: it biases the converged pose, keep it small)",
                               lo=0.0, hi=10.0)
    lm_damping: float = _num(1.0, "Levenberg-Marquardt damping scale on the squared weighted "
                             "task error", lo=0.0, hi=100.0)
    damping: float = _num(1e-9, "constant diagonal damping (mink global damping; DLS minimum)",
                          lo=0.0, hi=1.0)


@dataclass(frozen=True)
class SmoothingConfig(_Section):
    """Ruckig smoothing at servo ticks (``vote_ctrl.control.smoothing``)."""

    pass_through: bool = _opt(True, "pass consecutive targets through with a target velocity "
                              "(false: stop at every target)")
    resync_error_rad: float = _num(0.05, "re-plan from the command when the filter held the "
                                   "reference back by more than this, rad", lo=0.0, hi=10.0,
                                   lo_open=True)


@dataclass(frozen=True)
class SafetyConfig(_Section):
    """The QP safety filter at servo ticks (``vote_ctrl.control.safety``)."""

    backend: Literal["osqp", "daqp"] = _opt("osqp", "QP solver of the filter")
    base: Literal["measured", "commanded"] = _opt(
        "measured", "integrate commands from the measured joints or from the previous command "
        "(position-servoed arms)")
    kp_1_s: float = _num(20.0, "position feedback gain of the reference velocity, 1/s (at most "
                         "control.servo_hz)", lo=0.0, hi=10_000.0, lo_open=True)
    breach_tolerance_rad: float = _num(0.02, "measured joints this far past a limit -> e-stop, "
                                       "rad", lo=0.0, hi=1.0, lo_open=True)
    workspace_margin_m: float = _num(0.001, "the workspace boxes shrink by this for the filter "
                                     "(linearization; plus the arm's tracking lag), m",
                                     lo=0.0, hi=0.05)
    workspace_decel_m_s2: float = _num(2.0, "deceleration the workspace barrier assumes toward "
                                       "a wall, m/s^2", lo=0.0, hi=100.0, lo_open=True)
    brake_fraction: float = _num(0.9, "fraction of the acceleration limit the joint braking "
                                 "barrier assumes", lo=0.0, hi=1.0, lo_open=True)
    workspace_recover_m_s: float = _num(0.02, "speed at which a point outside its box is pushed "
                                        "back in, m/s", lo=0.0, hi=10.0, lo_open=True)
    workspace_weight: float = _num(1e4, "QP weight per (m/s)^2 of workspace slack (tracking: 1 "
                                   "per (rad/s)^2)", lo=0.0, hi=1e9, lo_open=True)
    workspace_slack_tolerance_m_s: float = _num(
        0.05, "workspace slack above this drops the acceleration window and counts as a slack "
        "use, m/s", lo=0.0, hi=10.0, lo_open=True)
    intervention_tolerance_rad_s: float = _num(1e-4, "|v - v_ref| above this counts as an "
                                               "intervention, rad/s", lo=0.0, hi=10.0,
                                               lo_open=True)
    active_tolerance: float = _num(1e-6, "a row within this of its bound counts as active "
                                   "(rad/s or m/s)", lo=0.0, hi=1.0, lo_open=True)
    skip_qp_when_feasible: bool = _opt(True, "skip the QP when the reference satisfies every row")
    osqp_eps: float = _num(1e-5, "OSQP absolute and relative tolerance", lo=0.0, hi=1.0,
                           lo_open=True)
    osqp_max_iter: int = _opt(4000, "OSQP iteration limit (a run that hits it brakes)", lo=1,
                              hi=1_000_000)
    daqp_iter_limit: int = _opt(1000, "DAQP iteration limit (a run that hits it brakes)", lo=1,
                                hi=1_000_000)


@dataclass(frozen=True)
class SimSection(_Section):
    """`vote-ctrl sim` / `eval` / `collect`: policy, episodes, rendering, expert noise."""

    policy: str = _opt("default", "default (the shipped checkpoint of the robot and task, else "
                       "scripted) | scripted | a checkpoint directory")
    episodes: int = _opt(1, "episodes per run", lo=1, hi=100_000)
    chunk: int = _opt(8, "scripted expert: actions per chunk", lo=1, hi=256)
    camera: str = _opt("policy", "camera the policy sees (a camera of the scene: policy, "
                       "third_person, wrist); a checkpoint trained on another camera wins")
    image_width: int = _opt(64, "policy camera image width when the policy does not say, px",
                            lo=8, hi=640)
    image_height: int = _opt(64, "policy camera image height, px", lo=8, hi=480)
    video_width: int = _opt(320, "--video frame width, px", lo=16, hi=640)
    video_height: int = _opt(240, "--video frame height, px", lo=16, hi=480)
    video_fps: float = _num(20.0, "--video frames per second of simulated time", lo=0.0,
                            hi=100.0, lo_open=True)
    noise_translation_m: float = _num(0.0, "expert noise: gaussian sigma on translation "
                                      "deltas, m", lo=0.0, hi=0.05)
    noise_rotation_rad: float = _num(0.0, "expert noise: gaussian sigma on rotation deltas, rad",
                                     lo=0.0, hi=0.25)
    wrong_mode_prob: float = _num(0.0, "expert noise: probability of a wrong-mode chunk (wrong "
                                  "cube or gripper)", lo=0.0, hi=1.0)
    expert_square_up: bool = _opt(True, "scripted expert: turn the fingers square to the cube "
                                  "before descending (false: keep the yaw)")


@dataclass(frozen=True)
class Config:
    """The resolved configuration of one run."""

    run: RunConfig = field(default_factory=RunConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    chunks: ChunksConfig = field(default_factory=ChunksConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    lateness: LatenessConfig = field(default_factory=LatenessConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    sim: SimSection = field(default_factory=SimSection)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (section -> key -> value), e.g. for JSON."""
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in dataclasses.fields(self)}


SECTIONS: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(Config)}  # type: ignore[misc]
"""Section name -> section dataclass."""

_SECTION_NAMES: dict[str, str] = {cls.__name__: name for name, cls in SECTIONS.items()}

DESCRIPTION_TABLES: dict[str, str] = {"robot": "robot.toml", "task": "task"}
"""Tables that describe a robot or a task (not configuration); allowed only in their files."""


# ----------------------------------------------------------------------------------------------
# Validation


def _describe(tp: Any, meta: Mapping[str, Any]) -> str:
    """Human wording of what a field expects."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if origin is list:
        (inner,) = typing.get_args(tp)
        return "a list of " + _describe(inner, meta).replace("a number", "numbers").replace(
            "an integer", "integers"
        )
    kind = "an integer" if tp is int else "a number"
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None:
        left = "(" if meta.get("lo_open") else "["
        return f"{kind} in {left}{lo:g}, {hi:g}]"
    if lo is not None:
        return f"{kind} {'>' if meta.get('lo_open') else '>='} {lo:g}"
    return kind


def _check_scalar(tp: Any, value: Any, meta: Mapping[str, Any]) -> Any | None:
    """Return the value coerced to ``tp`` or None when it does not fit."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return value if isinstance(value, str) and value in typing.get_args(tp) else None
    if tp is bool:
        return value if isinstance(value, bool) else None
    if tp is str:
        return value if isinstance(value, str) else None
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            return None
        number: float = value
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None
        number = float(value)
        if not math.isfinite(number):
            return None
    else:  # pragma: no cover - schema error, not user error
        raise TypeError(f"unsupported schema type {tp!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (number < lo or (meta.get("lo_open") and number == lo)):
        return None
    if hi is not None and number > hi:
        return None
    return number if tp is float else value


def _check_value(tp: Any, value: Any, meta: Mapping[str, Any]) -> Any | None:
    if typing.get_origin(tp) is list:
        (inner,) = typing.get_args(tp)
        if not isinstance(value, list):
            return None
        items = [_check_scalar(inner, v, meta) for v in value]
        if any(i is None for i in items):
            return None
        if meta.get("nonempty") and not items:
            return None
        if meta.get("unique") and len(set(items)) != len(items):
            return None
        return items
    return _check_scalar(tp, value, meta)


def _section_hints(section_cls: type) -> dict[str, Any]:
    return typing.get_type_hints(section_cls)


def _validate_section(
    name: str, raw: Any, source: str, base: Any
) -> Any:
    """Merge ``raw`` (a table from one layer) over the section instance ``base``."""
    section_cls = SECTIONS[name]
    if not isinstance(raw, dict):
        raise ConfigError(source, name, f"expected a table [{name}], got {type(raw).__name__}")
    hints = _section_hints(section_cls)
    fields = {f.name: f for f in dataclasses.fields(section_cls)}
    updates: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(source, f"{name}.{key}", f"unknown key; [{name}] has: {known}")
        meta = fields[key].metadata
        checked = _check_value(hints[key], value, meta)
        if checked is None:
            extra = ""
            if meta.get("nonempty"):
                extra += ", not empty"
            if meta.get("unique"):
                extra += ", without repeats"
            raise ConfigError(
                source,
                f"{name}.{key}",
                f"expected {_describe(hints[key], meta)}{extra}, got {value!r}",
            )
        updates[key] = checked
    return dataclasses.replace(base, **updates)


# ----------------------------------------------------------------------------------------------
# Layers


@dataclass(frozen=True)
class Layer:
    """One source of configuration values: a parsed TOML file or the ``--set`` flags."""

    source: str
    tables: dict[str, Any]


def display_path(path: Path) -> str:
    """A path as the user would type it: relative to the working directory when inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def read_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file; a syntax error names the file and the line."""
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(display_path(path), "", "file not found") from None
    except IsADirectoryError:
        raise ConfigError(display_path(path), "", "is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(display_path(path), "", f"invalid TOML: {exc}") from None


def file_layer(path: Path, *, description_table: str | None = None) -> Layer:
    """A layer from a TOML file. ``description_table`` ('robot' or 'task') is skipped."""
    tables = read_toml(path)
    source = display_path(path)
    result: dict[str, Any] = {}
    for name, value in tables.items():
        if name == description_table:
            continue
        if name in DESCRIPTION_TABLES:
            raise ConfigError(
                source, name,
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


def override_layer(assignments: Sequence[str]) -> list[Layer]:
    """Layers from ``--set section.key=value`` flags, one per flag so errors name the flag."""
    layers = []
    for item in assignments:
        source = f"--set {item}"
        key, sep, text = item.partition("=")
        key = key.strip()
        section, dot, name = key.partition(".")
        if not sep or not dot or not section or not name or "." in name:
            raise ConfigError(source, key, "expected --set section.key=value")
        if section not in SECTIONS:
            known = ", ".join(SECTIONS)
            raise ConfigError(source, section, f"unknown section; sections are: {known}")
        layers.append(Layer(source, {section: {name: _parse_override_value(text.strip())}}))
    return layers


def merge_layers(layers: Sequence[Layer]) -> tuple[Config, dict[str, str]]:
    """Merge layers in order (later wins). Returns the config and key -> source of its value."""
    sections = {name: cls() for name, cls in SECTIONS.items()}
    origin: dict[str, str] = {}
    for layer in layers:
        for name, raw in layer.tables.items():
            sections[name] = _validate_section(name, raw, layer.source, sections[name])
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
        raise ConfigError(origin.get(key, origin.get("control.servo_hz", "config/default.toml")),
                          key, f"expected at most control.servo_hz = {c.servo_hz:g}, got "
                          f"{c.action_hz:g} (one servo tick at least per action)")
    if config.safety.kp_1_s > c.servo_hz:
        key = "safety.kp_1_s"
        raise ConfigError(origin.get(key, origin.get("control.servo_hz", "config/default.toml")),
                          key, f"expected at most control.servo_hz = {c.servo_hz:g} (1/dt is "
                          f"deadbeat), got {config.safety.kp_1_s:g}")
    both = set(config.planner.worker_cpus) & set(config.realtime.control_cpus)
    if both:
        key = "planner.worker_cpus"
        raise ConfigError(origin.get(key, "config/default.toml"), key,
                          f"CPUs {sorted(both)} are also in realtime.control_cpus: the worker and "
                          "the control thread must not share a CPU")
    dims = config.ensemble.dims
    if max(dims) >= config.chunks.action_dim:
        key = "ensemble.dims"
        raise ConfigError(
            origin.get(key, "config/default.toml"), key,
            f"expected dims < chunks.action_dim = {config.chunks.action_dim}, got {dims}",
        )
    if len(config.chunks.max_abs) != config.chunks.action_dim:
        key = "chunks.max_abs"
        raise ConfigError(
            origin.get(key, "config/default.toml"), key,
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
        """The resolved configuration as TOML (comments name the layer of each non-default)."""
        return dump_toml(self.config, self.origin if with_origin else None)


def load_config(
    *,
    robot: str | None = None,
    task: str | None = None,
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: Sequence[str] = (),
    default_file: Path | None = None,
) -> ResolvedConfig:
    """Resolve the configuration from its layers (see the module docstring for precedence)."""
    layers: list[Layer] = [file_layer(default_file or data_dir("config") / "default.toml")]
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
    layers.extend(override_layer(overrides))
    config, origin = merge_layers(layers)
    return ResolvedConfig(config, origin, tuple(layer.source for layer in layers))


# ----------------------------------------------------------------------------------------------
# Output


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return str(value)


def dump_toml(config: Config, origin: Mapping[str, str] | None = None) -> str:
    """Serialize a configuration as TOML that :func:`load_config` reads back unchanged."""
    lines: list[str] = []
    for section_field in dataclasses.fields(config):
        name = section_field.name
        section = getattr(config, name)
        lines.append(f"[{name}]")
        for f in dataclasses.fields(section):
            text = f"{f.name} = {_toml_value(getattr(section, f.name))}"
            src = origin.get(f"{name}.{f.name}") if origin else None
            if src and not src.endswith("default.toml"):
                text += f"  # from {src}"
            lines.append(text)
        lines.append("")
    return "\n".join(lines)


def schema_doc() -> str:
    """Every key with its type, default and meaning (used to check default.toml is complete)."""
    out = []
    for name, cls in SECTIONS.items():
        hints = _section_hints(cls)
        for f in dataclasses.fields(cls):
            out.append(f"{name}.{f.name}: {_describe(hints[f.name], f.metadata)} -- "
                       f"{f.metadata.get('doc', '')}")
    return "\n".join(out)


__all__ = [
    "SECTIONS",
    "ChunksConfig",
    "Config",
    "ControlConfig",
    "EnsembleConfig",
    "LatencyConfig",
    "LatenessConfig",
    "Layer",
    "PlannerConfig",
    "RealtimeConfig",
    "ResolvedConfig",
    "RunConfig",
    "WatchdogConfig",
    "dump_toml",
    "load_config",
    "merge_layers",
    "override_layer",
    "schema_doc",
]
