"""Typed configuration: one schema, TOML layers merged by precedence, ``--set`` overrides.

Precedence (docs/design.md, 'Configuration'), lowest first::

    the schema's defaults < preset < robots/<name>/robot.toml < sim/tasks/<task>.toml
        < --config FILE < --set section.key=value

Each section is a frozen pydantic dataclass (:func:`vote_ctrl.schema.section`) declared beside
its component, in the ``settings`` module of its package (``[ik]`` and ``[safety]`` in
:mod:`vote_ctrl.control.settings`, ``[can]`` in :mod:`vote_ctrl.drivers.can.settings`, ...;
``[ensemble]`` and ``[chunks]`` in their layer-0 modules) and is the configuration type of that
component; this module collects them into :class:`Config` (only ``[run]`` is its own). A key's
default, range and meaning live in its field and nowhere else;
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

from vote_ctrl.chunks import ChunksConfig
from vote_ctrl.control.settings import (
    ControlConfig,
    IKConfig,
    SafetyConfig,
    SmoothingConfig,
    WatchdogConfig,
)
from vote_ctrl.drivers.can.settings import CanConfig
from vote_ctrl.drivers.dynamixel.settings import DynamixelConfig
from vote_ctrl.ensemble import EnsembleConfig
from vote_ctrl.errors import ConfigError
from vote_ctrl.hw.settings import HwSection
from vote_ctrl.policy.remote.settings import RemoteConfig
from vote_ctrl.policy.settings import PolicySection
from vote_ctrl.resources import preset_file, robot_dir, task_file
from vote_ctrl.runtime.settings import (
    ExecutionConfig,
    LatencyConfig,
    LatenessConfig,
    PlannerConfig,
)
from vote_ctrl.schema import (
    build,
    display_path,
    dump_toml,
    expected,
    fields_of,
    read_toml,
    section,
)
from vote_ctrl.sim.settings import SceneVariationConfig, SimSection
from vote_ctrl.timing.settings import RealtimeConfig

DEFAULTS = "defaults"
"""The source name of the schema's defaults (the lowest layer)."""
DEFAULT_ROBOT = "widowx"
"""The robot of commands that need one and were given none (collect, bench)."""
DEFAULT_TASK = "pick_cube"
"""The task of a run that names none (``run.task`` empty)."""


ClockKind = Literal["sim", "wall"]

# ----------------------------------------------------------------------------------------------
# The run's own section; the others are declared beside their components (imports above).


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
    dynamixel: DynamixelConfig = field(default_factory=DynamixelConfig)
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
    r = config.remote
    if r.action_scale and len(r.action_scale) != len(r.action_dims) - 1:
        key = "remote.action_scale"
        raise ConfigError(
            origin.get(key, origin.get("remote.action_dims", DEFAULTS)),
            key,
            f"expected {len(r.action_dims) - 1} factors (one per remote.action_dims entry but "
            f"the gripper's) or none, got {len(r.action_scale)}",
        )
    if r.frame == "tool" and len(r.action_dims) != 7:
        key = "remote.frame"
        raise ConfigError(
            origin.get(key, DEFAULTS),
            key,
            f"'tool' is for end-effector deltas (7 action_dims), got {len(r.action_dims)}",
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
    "DEFAULT_ROBOT",
    "DEFAULT_TASK",
    "SECTIONS",
    "Config",
    "Flag",
    "Layer",
    "ResolvedConfig",
    "RunConfig",
    "documented_defaults",
    "load_config",
    "merge_layers",
    "override_layer",
    "schema_doc",
]
