"""Simulated tasks as data: parse ``sim/tasks/<name>.toml``, draw episodes, check success.

Only the ``[task]`` table (and its sub-tables) of a task file is read here; every other
top-level table is a configuration override that :mod:`vote_ctrl.config` merges.

Units: metres, radians, kilograms, seconds. Frame: the robot base frame (x forward, z up); the
table top is the plane ``z = 0`` (the arm's base stands on it). Quaternions are MuJoCo's
``(w, x, y, z)``.

Three parts:

- :func:`load_task` parses and strictly validates a task file (its schema: the ``_*Table``
  models, :mod:`vote_ctrl.schema`; then the checks across keys) into frozen dataclasses
  (:class:`TaskSpec`); an unknown key, a wrong type or a bad range raises :class:`TaskError`
  naming the file and the dotted key.
- :func:`sample_episode` draws one episode for a seed (initial object poses, target colour,
  instruction), deterministically and without overlaps.
- :class:`SuccessChecker` evaluates the task's success criterion on the current object state
  once per action tick and latches success once it has held for ``hold_s``.
"""

from __future__ import annotations

import dataclasses
import math
import string
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict, Field

from vote_ctrl.errors import FileError, ResourceError
from vote_ctrl.resources import task_file
from vote_ctrl.schema import (
    Fraction,
    NonEmptyStr,
    NonNegative,
    Positive,
    Schema,
    read_toml,
    validate,
)

FloatArray = npt.NDArray[np.float64]
TaskKind = Literal["pick", "put_in_bowl"]
TASK_KINDS: tuple[TaskKind, ...] = ("pick", "put_in_bowl")
_Err = Callable[[str, str], "TaskError"]
BOWL_NAME = "bowl"
COLOR_FIELD = "color"
# Sampling stream id mixed into the seed, so a run seed drives the layout stream independently
# of the other streams (latency, lateness, policy noise) it also seeds.
_LAYOUT_STREAM = zlib.crc32(b"vote_ctrl.sim.tasks.layout")
_LAYOUT_RESTARTS = 20
"""Layouts started over before a placement is declared too small."""


class TaskError(FileError):
    """A task file is invalid or cannot be sampled.

    The message names the file, the dotted key and the problem, e.g.
    ``sim/tasks/pick_cube.toml: task.cubes.mass_kg: expected a number > 0, got -1.0``.
    """


# ----------------------------------------------------------------------------------------------
# The typed description


@dataclass(frozen=True)
class CubeSpec:
    """One cube: its colour word (also its name stem: body ``<color>_cube``) and rgba."""

    color: str
    rgba: tuple[float, float, float, float]

    @property
    def name(self) -> str:
        """Body name of the cube in the scene (``red_cube``)."""
        return f"{self.color}_cube"


@dataclass(frozen=True)
class CubeSetSpec:
    """The cubes on the table: one of each colour, all the same size and material.

    ``half_size_m``: half the edge length (m). ``friction``: MuJoCo geom friction (sliding,
    torsional, rolling).
    """

    cubes: tuple[CubeSpec, ...]
    half_size_m: float
    mass_kg: float
    friction: tuple[float, float, float]

    @property
    def footprint_radius_m(self) -> float:
        """Radius of the circle circumscribing a cube's footprint (m)."""
        return self.half_size_m * math.sqrt(2.0)

    def index(self, color: str) -> int:
        """Index of the cube of ``color``; ValueError naming the known colours."""
        for i, cube in enumerate(self.cubes):
            if cube.color == color:
                return i
        known = ", ".join(c.color for c in self.cubes)
        raise ValueError(f"no {color!r} cube; colours: {known}")


@dataclass(frozen=True)
class BowlSpec:
    """A bowl standing on the table: a floor disc and a ring of ``segments`` wall boxes.

    ``inner_radius_m``: radius of the free space inside the wall; ``height_m``: rim height
    above the bowl's base (the table); ``floor_m``: floor thickness (m).
    """

    inner_radius_m: float
    wall_m: float
    height_m: float
    floor_m: float
    segments: int
    rgba: tuple[float, float, float, float]
    friction: tuple[float, float, float]

    @property
    def outer_radius_m(self) -> float:
        """Footprint radius (m)."""
        return self.inner_radius_m + self.wall_m


@dataclass(frozen=True)
class PlacementSpec:
    """Where initial object centres are drawn (uniformly, base frame).

    ``x_m``, ``y_m``, ``yaw_rad``: closed ranges (lo, hi). ``min_gap_m``: clearance between the
    circles circumscribing two footprints. ``max_attempts``: draws per episode before giving up.
    """

    x_m: tuple[float, float]
    y_m: tuple[float, float]
    yaw_rad: tuple[float, float]
    min_gap_m: float
    max_attempts: int


@dataclass(frozen=True)
class SuccessSpec:
    """Success criterion parameters.

    pick: the target cube's centre is at least ``lift_m`` above its start. put_in_bowl: the
    target cube's centre lies within the bowl's inner radius of its axis, below its rim, moves
    slower than ``rest_speed_m_s`` and touches no part of the robot (released). Either must
    hold for ``hold_s`` without a break. Unused parameters are NaN.
    """

    hold_s: float
    lift_m: float = math.nan
    rest_speed_m_s: float = math.nan


@dataclass(frozen=True)
class TaskSpec:
    """A validated task (the ``[task]`` table of a task file).

    ``instructions`` are templates with one ``{color}`` field; ``step_limit`` is the episode
    length in action steps. ``bowl`` is set exactly when ``kind == "put_in_bowl"``.
    """

    name: str
    source: Path
    kind: TaskKind
    instructions: tuple[str, ...]
    step_limit: int
    cubes: CubeSetSpec
    bowl: BowlSpec | None
    placement: PlacementSpec
    success: SuccessSpec
    placement_scale: float = 1.0
    """``scene.placement_scale``: the placement rectangle is scaled about its centre by this
    when episodes are drawn for a robot (``vote_ctrl.sim.scene.task_for_robot``)."""

    @property
    def ref(self) -> str:
        """How another process loads this task: its name when it is the shipped task of that
        name, else its file (absolute): a task file of the user's own, ``--task ./mine.toml``."""
        try:
            if task_file(self.name).resolve() == Path(self.source).resolve():
                return self.name
        except ResourceError:
            pass
        return str(Path(self.source).resolve())

    @property
    def object_names(self) -> tuple[str, ...]:
        """Names of the task's bodies in scene order: the cubes, then the bowl if any."""
        names = tuple(c.name for c in self.cubes.cubes)
        return (*names, BOWL_NAME) if self.bowl is not None else names

    def error(self, key: str, problem: str) -> TaskError:
        """A TaskError naming this task's file and ``key``."""
        return TaskError(str(self.source), key, problem)


# ----------------------------------------------------------------------------------------------
# The file schema (the [task] table as written), then the checks across keys

Rgba = Annotated[list[Fraction], Field(min_length=4, max_length=4)]
Interval = Annotated[list[float], Field(min_length=2, max_length=2)]


class _CubesTable(Schema):
    half_size_m: Positive
    mass_kg: Positive
    friction: Annotated[list[NonNegative], Field(min_length=3, max_length=3)]
    colors: dict[str, Rgba]


class _BowlTable(Schema):
    inner_radius_m: Positive
    wall_m: Positive
    height_m: Positive
    floor_m: Positive
    segments: Annotated[int, Field(ge=6, le=64)]
    rgba: Rgba
    friction: Annotated[list[NonNegative], Field(min_length=3, max_length=3)]


class _PlacementTable(Schema):
    x_m: Interval
    y_m: Interval
    yaw_rad: Interval
    min_gap_m: NonNegative
    max_attempts: Annotated[int, Field(ge=1, le=1_000_000)]


class _PickSuccess(Schema):
    hold_s: NonNegative
    lift_m: Positive


class _BowlSuccess(Schema):
    hold_s: NonNegative
    rest_speed_m_s: Positive


class _Kind(Schema):
    model_config = ConfigDict(strict=True, extra="ignore", frozen=True)
    kind: Literal["pick", "put_in_bowl"]


class _TaskTable(Schema):
    name: NonEmptyStr
    instructions: Annotated[list[NonEmptyStr], Field(min_length=1)]
    step_limit: Annotated[int, Field(ge=1, le=1_000_000)]
    cubes: _CubesTable
    placement: _PlacementTable


class _PickTask(_TaskTable):
    kind: Literal["pick"]
    success: _PickSuccess


class _BowlTask(_TaskTable):
    kind: Literal["put_in_bowl"]
    bowl: _BowlTable
    success: _BowlSuccess


def _instructions(templates: list[str], err: _Err) -> tuple[str, ...]:
    for template in templates:
        try:
            fields = [f for _, f, _, _ in string.Formatter().parse(template) if f is not None]
        except ValueError as exc:
            raise err("task.instructions", f"bad template {template!r}: {exc}") from None
        if fields != [COLOR_FIELD]:
            raise err(
                "task.instructions",
                f"template {template!r} must contain the field {{{COLOR_FIELD}}} exactly "
                f"once and no other field, found {fields}",
            )
    return tuple(templates)


def _friction(values: list[float], key: str, err: _Err) -> tuple[float, float, float]:
    slide, torsion, roll = values
    if slide <= 0.0:
        raise err(key, f"sliding friction must be > 0, got {slide}")
    return (slide, torsion, roll)


def _rgba(values: list[float]) -> tuple[float, float, float, float]:
    r, g, b, a = values
    return (r, g, b, a)


def _cubes(t: _CubesTable, err: _Err) -> CubeSetSpec:
    cubes: list[CubeSpec] = []
    for word, rgba in t.colors.items():
        if not word.isidentifier() or not word.islower():
            raise err(
                f"task.cubes.colors.{word}",
                "a colour word must be a lower-case identifier (it names the cube body)",
            )
        cubes.append(CubeSpec(color=word, rgba=_rgba(rgba)))
    if not cubes:
        raise err("task.cubes.colors", "expected at least one colour")
    return CubeSetSpec(
        cubes=tuple(cubes),
        half_size_m=t.half_size_m,
        mass_kg=t.mass_kg,
        friction=_friction(t.friction, "task.cubes.friction", err),
    )


def _bowl(t: _BowlTable, cubes: CubeSetSpec, err: _Err) -> BowlSpec:
    spec = BowlSpec(
        inner_radius_m=t.inner_radius_m,
        wall_m=t.wall_m,
        height_m=t.height_m,
        floor_m=t.floor_m,
        segments=t.segments,
        rgba=_rgba(t.rgba),
        friction=_friction(t.friction, "task.bowl.friction", err),
    )
    if spec.floor_m >= spec.height_m:
        raise err(
            "task.bowl.floor_m",
            f"floor {spec.floor_m} m must be thinner than the rim height {spec.height_m}",
        )
    if spec.inner_radius_m <= cubes.footprint_radius_m:
        raise err(
            "task.bowl.inner_radius_m",
            f"inner radius {spec.inner_radius_m} m leaves no room for a cube (footprint "
            f"radius {cubes.footprint_radius_m:.4f} m)",
        )
    if spec.floor_m + cubes.half_size_m >= spec.height_m:
        raise err(
            "task.bowl.height_m",
            f"rim height {spec.height_m} m: a cube resting on the floor has its centre at "
            f"{spec.floor_m + cubes.half_size_m:.4f} m, not below the rim",
        )
    return spec


def _placement(t: _PlacementTable, err: _Err) -> PlacementSpec:
    for key in ("x_m", "y_m", "yaw_rad"):
        lo, hi = getattr(t, key)
        if lo > hi:
            raise err(f"task.placement.{key}", f"expected [lo, hi] with lo <= hi, got [{lo}, {hi}]")
    if abs(t.yaw_rad[0]) > math.pi or abs(t.yaw_rad[1]) > math.pi:
        raise err("task.placement.yaw_rad", f"expected values in [-pi, pi], got {t.yaw_rad}")
    return PlacementSpec(
        x_m=(t.x_m[0], t.x_m[1]),
        y_m=(t.y_m[0], t.y_m[1]),
        yaw_rad=(t.yaw_rad[0], t.yaw_rad[1]),
        min_gap_m=t.min_gap_m,
        max_attempts=t.max_attempts,
    )


def parse_task(data: Mapping[str, Any], source: str | Path) -> TaskSpec:
    """Validate the ``[task]`` table of an already parsed task file.

    Args:
        data: the whole parsed TOML document (other top-level tables are ignored here).
        source: the file it came from, for error messages and :attr:`TaskSpec.source`.

    Raises:
        TaskError: naming the file, the dotted key and the problem.
    """
    src = str(source)

    def err(key: str, problem: str) -> TaskError:
        return TaskError(src, key, problem)

    if "task" not in data:
        raise TaskError(src, "task", "missing required table [task]")
    table = data["task"]
    kind = validate(_Kind, table, source=src, prefix="task", error=TaskError).kind
    if kind == "pick" and isinstance(table, dict) and "bowl" in table:
        raise err("task.bowl", f"a bowl belongs to put_in_bowl tasks, not to kind {kind!r}")
    t: _PickTask | _BowlTask
    bowl: BowlSpec | None = None
    if kind == "pick":
        t = validate(_PickTask, table, source=src, prefix="task", error=TaskError)
        cubes = _cubes(t.cubes, err)
        success = SuccessSpec(hold_s=t.success.hold_s, lift_m=t.success.lift_m)
    else:
        t = validate(_BowlTask, table, source=src, prefix="task", error=TaskError)
        cubes = _cubes(t.cubes, err)
        bowl = _bowl(t.bowl, cubes, err)
        success = SuccessSpec(hold_s=t.success.hold_s, rest_speed_m_s=t.success.rest_speed_m_s)
    return TaskSpec(
        name=t.name,
        source=Path(source),
        kind=kind,
        instructions=_instructions(t.instructions, err),
        step_limit=t.step_limit,
        cubes=cubes,
        bowl=bowl,
        placement=_placement(t.placement, err),
        success=success,
    )


def load_task(name_or_path: str | Path) -> TaskSpec:
    """Load a task by name (``sim/tasks/<name>.toml``) or from a TOML file path.

    A ``Path``, or a string naming an existing file, is read as given; any other string is a
    task name looked up with :func:`vote_ctrl.resources.task_file`.

    Raises:
        TaskError: the file is unreadable, not TOML, or its ``[task]`` table is invalid.
        ResourceError: no task of that name.
    """
    if isinstance(name_or_path, Path) or Path(name_or_path).is_file():
        path = Path(name_or_path)
    else:
        path = task_file(name_or_path)
    return parse_task(read_toml(path, TaskError, source=str(path)), path)


def with_placement(task: TaskSpec, x_m: tuple[float, float], y_m: tuple[float, float]) -> TaskSpec:
    """``task`` with its placement rectangle replaced by ``x_m`` x ``y_m`` (base frame, m);
    yaw range, gap and attempts stay. The same object when nothing changes.

    Raises:
        TaskError: naming ``task.placement.x_m`` / ``y_m`` when a range has lo > hi.
    """
    for key, (lo, hi) in (("x_m", x_m), ("y_m", y_m)):
        if lo > hi:
            raise task.error(
                f"task.placement.{key}", f"expected [lo, hi] with lo <= hi, got [{lo}, {hi}]"
            )
    p = task.placement
    xy = ((float(x_m[0]), float(x_m[1])), (float(y_m[0]), float(y_m[1])))
    if (p.x_m, p.y_m) == xy:
        return task
    return dataclasses.replace(task, placement=dataclasses.replace(p, x_m=xy[0], y_m=xy[1]))


def check_reachable(task: TaskSpec, lo_m: npt.ArrayLike, hi_m: npt.ArrayLike) -> None:
    """Check that every object footprint drawn by ``task`` lies inside a TCP box.

    Args:
        lo_m, hi_m: (3,) corners of the robot's TCP workspace box (base frame, m); only x and
            y are used (the table is below the box floor by design).

    Raises:
        TaskError: naming ``task.placement.x_m`` or ``task.placement.y_m``.
    """
    lo = np.asarray(lo_m, dtype=np.float64)
    hi = np.asarray(hi_m, dtype=np.float64)
    margin = task.cubes.half_size_m
    for axis, key, (a, b) in ((0, "x_m", task.placement.x_m), (1, "y_m", task.placement.y_m)):
        if a - margin < lo[axis] or b + margin > hi[axis]:
            raise task.error(
                f"task.placement.{key}",
                f"range [{a}, {b}] plus the cube half size {margin} m leaves the robot's TCP "
                f"workspace [{lo[axis]}, {hi[axis]}] m",
            )


# ----------------------------------------------------------------------------------------------
# Episodes


@dataclass(frozen=True, eq=False)
class ObjectPose:
    """Initial pose of one task body: ``pos_m`` (3,) base frame, ``quat`` (4,) (w, x, y, z)."""

    name: str
    pos_m: FloatArray
    quat: FloatArray
    yaw_rad: float


@dataclass(frozen=True, eq=False)
class Episode:
    """One draw of a task: where everything starts and what to do.

    ``objects`` follow :attr:`TaskSpec.object_names` (cubes, then the bowl). The target is the
    cube ``objects[target_index]``.
    """

    task: TaskSpec
    seed: int
    target_index: int
    instruction: str
    objects: tuple[ObjectPose, ...]

    @property
    def target(self) -> CubeSpec:
        return self.task.cubes.cubes[self.target_index]

    @property
    def target_color(self) -> str:
        return self.target.color

    @property
    def target_name(self) -> str:
        return self.target.name

    def pose(self, name: str) -> ObjectPose:
        """Initial pose of the named body; ValueError naming the known bodies."""
        for obj in self.objects:
            if obj.name == name:
                return obj
        known = ", ".join(o.name for o in self.objects)
        raise ValueError(f"no object {name!r} in this episode; objects: {known}")


def yaw_quat(yaw_rad: float) -> FloatArray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw_rad`` about the base z axis."""
    return np.array([math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)])


def _frozen(values: FloatArray) -> FloatArray:
    values.setflags(write=False)
    return values


def sample_episode(task: TaskSpec, seed: int) -> Episode:
    """Draw the episode of ``task`` for ``seed`` (the same seed gives the same episode).

    Every object centre is drawn uniformly in the placement rectangle with a uniform yaw;
    draws that bring two footprints (circumscribed circles) closer than ``min_gap_m`` are
    rejected; when ``max_attempts`` draws in a row fail to place the next object, the layout
    starts over (up to 20 times). Cubes rest on the table (centre at ``half_size_m``), the
    bowl stands on it. The target colour and the instruction template are drawn uniformly.

    Raises:
        TaskError: naming ``task.placement`` when no layout was found.
    """
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng([seed, _LAYOUT_STREAM])
    p = task.placement
    radii = [task.cubes.footprint_radius_m] * len(task.cubes.cubes)
    if task.bowl is not None:
        radii.append(task.bowl.outer_radius_m)
    # Place the largest footprint first: rejection sampling then succeeds sooner.
    order = sorted(range(len(radii)), key=lambda i: -radii[i])
    xy = np.zeros((len(radii), 2))
    placed: list[int] = []
    attempts = 0
    restarts = 0
    while len(placed) < len(radii):
        if attempts >= p.max_attempts:
            # The objects placed so far leave no room for the next one: start the layout over
            # (the same stream, so every seed that fits without it keeps its layout).
            restarts += 1
            if restarts > _LAYOUT_RESTARTS:
                raise task.error(
                    "task.placement",
                    f"no non-overlapping layout of {len(radii)} objects found in "
                    f"{_LAYOUT_RESTARTS + 1} x {p.max_attempts} draws (seed {seed}): widen "
                    "x_m/y_m or lower min_gap_m",
                )
            placed.clear()
            attempts = 0
        attempts += 1
        i = order[len(placed)]
        candidate = np.array([rng.uniform(*p.x_m), rng.uniform(*p.y_m)])
        if all(
            np.linalg.norm(candidate - xy[j]) >= radii[i] + radii[j] + p.min_gap_m for j in placed
        ):
            xy[i] = candidate
            placed.append(i)
    yaws = rng.uniform(p.yaw_rad[0], p.yaw_rad[1], size=len(radii))
    target_index = int(rng.integers(len(task.cubes.cubes)))
    template = task.instructions[int(rng.integers(len(task.instructions)))]

    objects: list[ObjectPose] = []
    for i, name in enumerate(task.object_names):
        z = task.cubes.half_size_m if i < len(task.cubes.cubes) else 0.0
        objects.append(
            ObjectPose(
                name=name,
                pos_m=_frozen(np.array([xy[i, 0], xy[i, 1], z])),
                quat=_frozen(yaw_quat(float(yaws[i]))),
                yaw_rad=float(yaws[i]),
            )
        )
    cube = task.cubes.cubes[target_index]
    return Episode(
        task=task,
        seed=seed,
        target_index=target_index,
        instruction=template.format(**{COLOR_FIELD: cube.color}),
        objects=tuple(objects),
    )


# ----------------------------------------------------------------------------------------------
# Success


def lifted(cube_pos_m: npt.ArrayLike, start_pos_m: npt.ArrayLike, lift_m: float) -> bool:
    """pick criterion: the cube centre is at least ``lift_m`` above its start (m)."""
    return float(np.asarray(cube_pos_m)[2]) - float(np.asarray(start_pos_m)[2]) >= lift_m


def in_bowl(
    cube_pos_m: npt.ArrayLike,
    cube_speed_m_s: float,
    bowl_pos_m: npt.ArrayLike,
    bowl: BowlSpec,
    rest_speed_m_s: float,
    touching_robot: bool = False,
) -> bool:
    """put_in_bowl criterion: the cube centre lies within the inner radius of the bowl axis,
    between the bowl's base and its rim, moves slower than ``rest_speed_m_s`` and has been
    released (``touching_robot`` False: held still inside the bowl does not count).

    ``bowl_pos_m`` is the bowl's base centre (on the table), base frame (m).
    """
    c = np.asarray(cube_pos_m, dtype=np.float64)
    b = np.asarray(bowl_pos_m, dtype=np.float64)
    radial = math.hypot(float(c[0] - b[0]), float(c[1] - b[1]))
    height = float(c[2] - b[2])
    return (
        radial <= bowl.inner_radius_m
        and 0.0 < height < bowl.height_m
        and cube_speed_m_s < rest_speed_m_s
        and not touching_robot
    )


class ObjectStateReader(Protocol):
    """Reads task bodies from simulator data (implemented by the scene)."""

    def object_position(self, data: Any, name: str) -> FloatArray:
        """Centre of the named body (3,), base frame (m)."""
        ...

    def object_speed(self, data: Any, name: str) -> float:
        """Linear speed of the named body's centre (m/s)."""
        ...

    def object_touches_robot(self, data: Any, name: str) -> bool:
        """The named body is in contact with any body of the robot."""
        ...


class SuccessChecker:
    """The task's success criterion, evaluated once per action tick, with the hold timer.

    :meth:`update` takes the current state; the criterion must hold at every update for
    ``hold_s`` of clock time (from the first update where it held) for success, which then
    stays latched. Evaluated at action ticks only (0.2 s apart at 5 Hz), so a break shorter
    than a tick can go unseen; success is declared at the first tick at least ``hold_s``
    after the criterion started to hold.
    """

    def __init__(self, episode: Episode) -> None:
        self.episode = episode
        self.task = episode.task
        self._start = episode.objects[episode.target_index].pos_m
        self.reset()

    def reset(self) -> None:
        """Forget the hold timer and the latched success."""
        self.holding_since_s: float | None = None
        self.succeeded = False
        self.success_time_s: float | None = None
        self.last_condition = False

    def condition(
        self,
        target_pos_m: npt.ArrayLike,
        target_speed_m_s: float = 0.0,
        bowl_pos_m: npt.ArrayLike | None = None,
        touching_robot: bool = False,
    ) -> bool:
        """The instantaneous criterion for the target cube's centre (base frame, m), speed
        (m/s), the bowl's base centre and whether the cube touches the robot."""
        if self.task.kind == "pick":
            return lifted(target_pos_m, self._start, self.task.success.lift_m)
        assert self.task.bowl is not None
        if bowl_pos_m is None:
            raise ValueError("put_in_bowl success needs the bowl position")
        return in_bowl(
            target_pos_m,
            target_speed_m_s,
            bowl_pos_m,
            self.task.bowl,
            self.task.success.rest_speed_m_s,
            touching_robot,
        )

    def update(
        self,
        t_s: float,
        target_pos_m: npt.ArrayLike,
        target_speed_m_s: float = 0.0,
        bowl_pos_m: npt.ArrayLike | None = None,
        touching_robot: bool = False,
    ) -> bool:
        """Evaluate the criterion at time ``t_s`` (s); True once success is latched."""
        self.last_condition = self.condition(
            target_pos_m, target_speed_m_s, bowl_pos_m, touching_robot
        )
        if self.succeeded:
            return True
        if not self.last_condition:
            self.holding_since_s = None
            return False
        if self.holding_since_s is None:
            self.holding_since_s = t_s
        if t_s - self.holding_since_s >= self.task.success.hold_s - 1e-9:
            self.succeeded = True
            self.success_time_s = t_s
        return self.succeeded

    def update_from(self, t_s: float, reader: ObjectStateReader, data: Any) -> bool:
        """:meth:`update` from simulator data read through the scene (``reader``)."""
        name = self.episode.target_name
        if self.task.bowl is None:
            return self.update(t_s, reader.object_position(data, name))
        return self.update(
            t_s,
            reader.object_position(data, name),
            reader.object_speed(data, name),
            reader.object_position(data, BOWL_NAME),
            reader.object_touches_robot(data, name),
        )


def scaled_placement(task: TaskSpec) -> TaskSpec:
    """``task`` with its placement rectangle scaled about its centre by ``placement_scale``
    (then 1: idempotent)."""
    scale = task.placement_scale
    if scale == 1.0:
        return task
    p = task.placement

    def scaled(r: tuple[float, float]) -> tuple[float, float]:
        mid, half = (r[0] + r[1]) / 2.0, (r[1] - r[0]) / 2.0 * scale
        return (mid - half, mid + half)

    return dataclasses.replace(
        with_placement(task, scaled(p.x_m), scaled(p.y_m)), placement_scale=1.0
    )
