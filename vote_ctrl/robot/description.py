"""Parse and strictly validate the ``[robot]`` table of a robot.toml into frozen dataclasses.

The table's shape, types and ranges are its schema (:class:`_RobotTable`, validated by
:mod:`vote_ctrl.schema`); the checks across keys (lengths equal to the joint count, lower <
upper, poses inside the limits) follow in the functions that build the description.

Only the ``[robot]`` table (and its sub-tables) is read here; every other top-level table of
robot.toml is a configuration override that the config loader merges. Units: metres, radians,
seconds; positions are in the robot's base frame (x forward, z up). Checks that need the MJCF
compiled (names exist, limits inside the MJCF ranges, home inside the workspace) live in
:mod:`vote_ctrl.robot.model`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Literal

import numpy as np
import numpy.typing as npt
from pydantic import AfterValidator, Field

from vote_ctrl.robot.errors import RobotDescriptionError
from vote_ctrl.robot.motors import MotorsSpec, MotorsTable, parse_motors
from vote_ctrl.robot.servos import ServosSpec, ServosTable, parse_servos
from vote_ctrl.schema import (
    Fraction,
    Names,
    NonEmptyStr,
    NonNegative,
    Positive,
    Schema,
    Vec3,
    read_toml,
    validate,
)

FloatArray = npt.NDArray[np.float64]
StepClip = Literal["per_axis", "norm"]
REQUIRED_POSES = ("home", "sleep")
_POSE_TOLERANCE_RAD = 1e-9
_Err = Callable[[str, str], RobotDescriptionError]


def _frozen(values: Sequence[float]) -> FloatArray:
    array = np.asarray(values, dtype=np.float64)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class JointSpec:
    """Arm joints in command order, with their limits.

    Arrays have shape (n,), float64, read-only. Position limits in rad; the IK, the smoother
    and the safety filter keep each joint ``margin_rad`` inside ``[lower_rad, upper_rad]``.
    """

    names: tuple[str, ...]
    actuators: tuple[str, ...]
    lower_rad: FloatArray
    upper_rad: FloatArray
    margin_rad: float
    velocity_rad_s: FloatArray
    acceleration_rad_s2: FloatArray
    jerk_rad_s3: FloatArray
    effort_nm: FloatArray
    lower_safe_rad: FloatArray
    """``lower_rad + margin_rad``."""
    upper_safe_rad: FloatArray
    """``upper_rad - margin_rad``."""

    @property
    def count(self) -> int:
        """Number of arm joints."""
        return len(self.names)


@dataclass(frozen=True)
class GripperSpec:
    """Parallel-jaw gripper: two mirrored slide joints driven by one position actuator.

    A gripper command ``c`` in [0, 1] (1 = open) maps linearly to the left finger's target
    ``closed_m + c * (open_m - closed_m)`` (m); the right finger mirrors it (negative).
    """

    joints: tuple[str, str]
    actuator: str
    closed_m: float
    open_m: float
    velocity_m_s: float

    def finger_target_m(self, command: float) -> float:
        """Left finger target (m) for an open-fraction command in [0, 1] (clamped)."""
        c = min(max(command, 0.0), 1.0)
        return self.closed_m + c * (self.open_m - self.closed_m)

    def open_fraction(self, finger_m: float) -> float:
        """The open fraction in [0, 1] of a left-finger position (m): the inverse of
        :meth:`finger_target_m`, clamped."""
        f = (finger_m - self.closed_m) / (self.open_m - self.closed_m)
        return min(max(f, 0.0), 1.0)


@dataclass(frozen=True, eq=False)
class Box:
    """Axis-aligned box in the base frame: ``lo_m <= p <= hi_m`` per axis (m, shape (3,))."""

    lo_m: FloatArray
    hi_m: FloatArray

    def contains(self, point_m: npt.ArrayLike, tol_m: float = 0.0) -> bool:
        """True when ``point_m`` (3,) lies inside the box grown by ``tol_m`` on every side."""
        p = np.asarray(point_m, dtype=np.float64)
        return bool(np.all(p >= self.lo_m - tol_m) and np.all(p <= self.hi_m + tol_m))


@dataclass(frozen=True, eq=False)
class Workspace:
    """Where the arm may go, base frame (m).

    ``tcp``: box for the commanded TCP target (clamped by the EE stage) and for the TCP point
    in the safety filter. ``wrist``: box for the wrist point in the safety filter.
    ``table_z_m``: height of the table plane.
    """

    tcp: Box
    wrist: Box
    table_z_m: float


@dataclass(frozen=True)
class ActionSpec:
    """The policy's action convention (BridgeData V2 for the WidowX).

    ``step_clip`` says how the per-step limits apply: ``per_axis`` clips each translation
    component to +-``max_step_m`` and each roll/pitch/yaw component to +-``max_step_rad``
    (Bridge), ``norm`` scales the translation (rotation) vector down to that norm.
    ``gripper_open_value`` is the command meaning open (1.0 for Bridge).
    """

    convention: str
    step_clip: StepClip
    max_step_m: float
    max_step_rad: float
    binarize_gripper: bool
    gripper_threshold: float
    gripper_open_value: float


@dataclass(frozen=True)
class RobotPlacement:
    """The robot's own object-placement rectangle for the simulated tasks (base frame, m).

    ``x_m``, ``y_m``: closed ranges (lo, hi) that replace a task's ``task.placement.x_m`` /
    ``y_m`` for this robot (a task file's rectangle is sized for the WidowX's reach); yaw,
    gap and attempts stay the task's. Applied where episodes are drawn
    (:func:`vote_ctrl.sim.scene.task_for_robot`).
    """

    x_m: tuple[float, float]
    y_m: tuple[float, float]


@dataclass(frozen=True, eq=False)
class RobotDescription:
    """A validated robot description (the ``[robot]`` table of robot.toml).

    ``source`` is the robot.toml path, ``mjcf_path`` the resolved MJCF path. ``poses`` maps a
    pose name to arm joint angles (rad, shape (n,), read-only); it always holds ``home`` and
    ``sleep``.
    """

    name: str
    source: Path
    mjcf_path: Path
    base_body: str
    tcp_site: str
    wrist_site: str
    camera_site: str | None
    wrist_camera: str | None
    joints: JointSpec
    gripper: GripperSpec
    poses: Mapping[str, FloatArray]
    workspace: Workspace
    action: ActionSpec
    motors: MotorsSpec | None = None
    """The ``[robot.motors]`` table (bus protocol, motor per joint); None for robots with no
    bus driver."""
    servos: ServosSpec | None = None
    """The ``[robot.servos]`` table (DYNAMIXEL bus, servo per joint); None for robots without
    one."""
    placement: RobotPlacement | None = None
    """The optional ``[robot.placement]`` table: the robot's placement rectangle for the
    simulated tasks; None keeps each task's own."""

    def pose(self, name: str) -> FloatArray:
        """Joint angles (rad) of the named pose; ValueError naming the known poses."""
        try:
            return self.poses[name]
        except KeyError:
            known = ", ".join(sorted(self.poses))
            raise ValueError(f"unknown pose {name!r}; known poses: {known}") from None


# -- the file schema (the [robot] table as written) -------------------------------------------


class _JointsTable(Schema):
    names: Names
    actuators: Names
    lower_rad: list[float]
    upper_rad: list[float]
    margin_rad: NonNegative
    velocity_rad_s: list[Positive]
    acceleration_rad_s2: list[Positive]
    jerk_rad_s3: list[Positive]
    effort_nm: list[Positive]


class _GripperTable(Schema):
    joints: Annotated[Names, Field(min_length=2, max_length=2)]
    actuator: NonEmptyStr
    closed_m: float
    open_m: float
    velocity_m_s: Positive


class _BoxTable(Schema):
    lo_m: Vec3
    hi_m: Vec3


Interval = Annotated[list[float], Field(min_length=2, max_length=2)]


class _PlacementTable(Schema):
    x_m: Interval
    y_m: Interval


class _WorkspaceTable(Schema):
    tcp: _BoxTable
    wrist: _BoxTable
    table_z_m: float


def _zero_or_one(value: float) -> float:
    if value not in (0.0, 1.0):
        raise ValueError(f"expected 0 or 1 (the command value of an open gripper), got {value}")
    return value


class _ActionTable(Schema):
    convention: Literal["bridge"]
    step_clip: StepClip
    max_step_m: Positive
    max_step_rad: Positive
    binarize_gripper: bool
    gripper_threshold: Fraction
    gripper_open_value: Annotated[float, AfterValidator(_zero_or_one)]


class _RobotTable(Schema):
    name: NonEmptyStr
    mjcf: NonEmptyStr
    base_body: NonEmptyStr
    tcp_site: NonEmptyStr
    wrist_site: NonEmptyStr
    camera_site: NonEmptyStr | None = None
    wrist_camera: NonEmptyStr | None = None
    joints: _JointsTable
    gripper: _GripperTable
    poses: dict[str, list[float]]
    workspace: _WorkspaceTable
    action: _ActionTable
    motors: MotorsTable | None = None
    servos: ServosTable | None = None
    placement: _PlacementTable | None = None


# -- from the table to the description (checks across keys) -----------------------------------


def _joints(t: _JointsTable, err: _Err) -> JointSpec:
    names = tuple(t.names)
    n = len(names)
    if len(t.actuators) != n:
        raise err("robot.joints.actuators", f"expected {n} names, got {len(t.actuators)}")
    arrays = {}
    for key in (
        "lower_rad",
        "upper_rad",
        "velocity_rad_s",
        "acceleration_rad_s2",
        "jerk_rad_s3",
        "effort_nm",
    ):
        values = getattr(t, key)
        if len(values) != n:
            raise err(f"robot.joints.{key}", f"expected {n} numbers, got {len(values)}")
        arrays[key] = _frozen(values)
    lower, upper = arrays["lower_rad"], arrays["upper_rad"]
    for i, joint in enumerate(names):
        if lower[i] >= upper[i]:
            raise err(
                "robot.joints.lower_rad",
                f"joint {joint!r}: lower limit {lower[i]} must be < upper limit {upper[i]}",
            )
    margin = t.margin_rad
    span = upper - lower
    narrow = int(np.argmin(span))
    if 2.0 * margin >= span[narrow]:
        raise err(
            "robot.joints.margin_rad",
            f"margin {margin} leaves no range for joint {names[narrow]!r} "
            f"(range {span[narrow]:.6g} rad)",
        )
    return JointSpec(
        names=names,
        actuators=tuple(t.actuators),
        lower_rad=lower,
        upper_rad=upper,
        margin_rad=margin,
        velocity_rad_s=arrays["velocity_rad_s"],
        acceleration_rad_s2=arrays["acceleration_rad_s2"],
        jerk_rad_s3=arrays["jerk_rad_s3"],
        effort_nm=arrays["effort_nm"],
        lower_safe_rad=_frozen(list(lower + margin)),
        upper_safe_rad=_frozen(list(upper - margin)),
    )


def _gripper(t: _GripperTable, err: _Err) -> GripperSpec:
    if t.closed_m >= t.open_m:
        raise err("robot.gripper.closed_m", f"closed_m {t.closed_m} must be < open_m {t.open_m}")
    return GripperSpec(
        joints=(t.joints[0], t.joints[1]),
        actuator=t.actuator,
        closed_m=t.closed_m,
        open_m=t.open_m,
        velocity_m_s=t.velocity_m_s,
    )


def _poses(
    table: Mapping[str, list[float]], joints: JointSpec, err: _Err
) -> Mapping[str, FloatArray]:
    poses: dict[str, FloatArray] = {}
    for name, values in table.items():
        if len(values) != joints.count:
            raise err(f"robot.poses.{name}", f"expected {joints.count} numbers, got {len(values)}")
        q = _frozen(values)
        below = q < joints.lower_safe_rad - _POSE_TOLERANCE_RAD
        above = q > joints.upper_safe_rad + _POSE_TOLERANCE_RAD
        if below.any() or above.any():
            i = int(np.argmax(below | above))
            raise err(
                f"robot.poses.{name}",
                f"joint {joints.names[i]!r} = {q[i]} rad lies outside its limits minus the "
                f"margin [{joints.lower_safe_rad[i]:.6g}, {joints.upper_safe_rad[i]:.6g}]",
            )
        poses[name] = q
    for required in REQUIRED_POSES:
        if required not in poses:
            raise err(f"robot.poses.{required}", "missing required pose")
    return MappingProxyType(poses)


def _box(t: _BoxTable, key: str, err: _Err) -> Box:
    lo, hi = _frozen(t.lo_m), _frozen(t.hi_m)
    for i, axis in enumerate("xyz"):
        if lo[i] >= hi[i]:
            raise err(f"{key}.lo_m", f"{axis}: lo {lo[i]} must be < hi {hi[i]}")
    return Box(lo_m=lo, hi_m=hi)


def _workspace(t: _WorkspaceTable, err: _Err) -> Workspace:
    tcp = _box(t.tcp, "robot.workspace.tcp", err)
    wrist = _box(t.wrist, "robot.workspace.wrist", err)
    if t.table_z_m > tcp.hi_m[2]:
        raise err(
            "robot.workspace.table_z_m",
            f"table plane {t.table_z_m} m lies above the TCP box top {tcp.hi_m[2]}",
        )
    return Workspace(tcp=tcp, wrist=wrist, table_z_m=t.table_z_m)


def _placement(t: _PlacementTable, err: _Err) -> RobotPlacement:
    for key in ("x_m", "y_m"):
        lo, hi = getattr(t, key)
        if lo > hi:
            raise err(
                f"robot.placement.{key}", f"expected [lo, hi] with lo <= hi, got [{lo}, {hi}]"
            )
    return RobotPlacement(x_m=(t.x_m[0], t.x_m[1]), y_m=(t.y_m[0], t.y_m[1]))


def _action(t: _ActionTable) -> ActionSpec:
    return ActionSpec(
        convention=t.convention,
        step_clip=t.step_clip,
        max_step_m=t.max_step_m,
        max_step_rad=t.max_step_rad,
        binarize_gripper=t.binarize_gripper,
        gripper_threshold=t.gripper_threshold,
        gripper_open_value=float(t.gripper_open_value),
    )


def robot_toml_path(path: str | Path) -> Path:
    """robot.toml inside ``path`` when it is a folder, else ``path`` itself."""
    p = Path(path)
    return p / "robot.toml" if p.is_dir() else p


def load_description(path: str | Path) -> RobotDescription:
    """Read and validate the ``[robot]`` table of a robot.toml (a file, or a folder holding it).

    Raises:
        RobotDescriptionError: naming the file, the dotted key and the problem (unreadable or
            invalid TOML, unknown key, wrong type, min > max, pose outside the limits minus the
            margin, MJCF file missing).
    """
    toml_path = robot_toml_path(path)
    source = str(toml_path)
    data = read_toml(toml_path, RobotDescriptionError, source=source)
    if "robot" not in data:
        raise RobotDescriptionError(source, "robot", "missing required table [robot]")
    t = validate(
        _RobotTable, data["robot"], source=source, prefix="robot", error=RobotDescriptionError
    )

    def err(key: str, problem: str) -> RobotDescriptionError:
        return RobotDescriptionError(source, key, problem)

    mjcf_path = (toml_path.parent / t.mjcf).resolve()
    if not mjcf_path.is_file():
        raise err("robot.mjcf", f"MJCF file not found: {mjcf_path}")
    joints = _joints(t.joints, err)
    return RobotDescription(
        name=t.name,
        source=toml_path,
        mjcf_path=mjcf_path,
        base_body=t.base_body,
        tcp_site=t.tcp_site,
        wrist_site=t.wrist_site,
        camera_site=t.camera_site,
        wrist_camera=t.wrist_camera,
        joints=joints,
        gripper=_gripper(t.gripper, err),
        poses=_poses(t.poses, joints, err),
        workspace=_workspace(t.workspace, err),
        action=_action(t.action),
        motors=parse_motors(t.motors, joints.names, err) if t.motors is not None else None,
        servos=parse_servos(t.servos, joints.names, err) if t.servos is not None else None,
        placement=_placement(t.placement, err) if t.placement is not None else None,
    )
