"""Parse and strictly validate the ``[robot]`` table of a robot.toml into frozen dataclasses.

Only the ``[robot]`` table (and its sub-tables) is read here; every other top-level table of
robot.toml is a configuration override that the config loader merges. Units: metres, radians,
seconds; positions are in the robot's base frame (x forward, z up). Checks that need the MJCF
compiled (names exist, limits inside the MJCF ranges, home inside the workspace) live in
:mod:`vote_ctrl.robot.model`.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Literal

import numpy as np
import numpy.typing as npt

from vote_ctrl.robot.errors import RobotDescriptionError
from vote_ctrl.strict_toml import StrictTable

FloatArray = npt.NDArray[np.float64]
StepClip = Literal["per_axis", "norm"]
REQUIRED_POSES = ("home", "sleep")
_POSE_TOLERANCE_RAD = 1e-9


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

    def pose(self, name: str) -> FloatArray:
        """Joint angles (rad) of the named pose; ValueError naming the known poses."""
        try:
            return self.poses[name]
        except KeyError:
            known = ", ".join(sorted(self.poses))
            raise ValueError(f"unknown pose {name!r}; known poses: {known}") from None


def _parse_joints(table: StrictTable) -> JointSpec:
    names = table.names("names")
    n = len(names)
    actuators = table.names("actuators", n)
    lower = _frozen(table.numbers("lower_rad", n))
    upper = _frozen(table.numbers("upper_rad", n))
    for i, joint in enumerate(names):
        if lower[i] >= upper[i]:
            raise table.error(
                "lower_rad",
                f"joint {joint!r}: lower limit {lower[i]} must be < upper limit {upper[i]}",
            )
    margin = table.number("margin_rad", lo=0.0)
    span = upper - lower
    narrow = int(np.argmin(span))
    if 2.0 * margin >= span[narrow]:
        raise table.error(
            "margin_rad",
            f"margin {margin} leaves no range for joint {names[narrow]!r} "
            f"(range {span[narrow]:.6g} rad)",
        )
    spec = JointSpec(
        names=names,
        actuators=actuators,
        lower_rad=lower,
        upper_rad=upper,
        margin_rad=margin,
        velocity_rad_s=_frozen(table.numbers("velocity_rad_s", n, positive=True)),
        acceleration_rad_s2=_frozen(table.numbers("acceleration_rad_s2", n, positive=True)),
        jerk_rad_s3=_frozen(table.numbers("jerk_rad_s3", n, positive=True)),
        effort_nm=_frozen(table.numbers("effort_nm", n, positive=True)),
        lower_safe_rad=_frozen(list(lower + margin)),
        upper_safe_rad=_frozen(list(upper - margin)),
    )
    table.finish()
    return spec


def _parse_gripper(table: StrictTable) -> GripperSpec:
    joints = table.names("joints", 2)
    actuator = table.string("actuator")
    closed = table.number("closed_m")
    opened = table.number("open_m")
    if closed >= opened:
        raise table.error("closed_m", f"closed_m {closed} must be < open_m {opened}")
    spec = GripperSpec(
        joints=(joints[0], joints[1]),
        actuator=actuator,
        closed_m=closed,
        open_m=opened,
        velocity_m_s=table.number("velocity_m_s", positive=True),
    )
    table.finish()
    return spec


def _parse_poses(table: StrictTable, joints: JointSpec) -> Mapping[str, FloatArray]:
    poses: dict[str, FloatArray] = {}
    for name, _ in table.items():
        q = _frozen(table.numbers(name, joints.count))
        below = q < joints.lower_safe_rad - _POSE_TOLERANCE_RAD
        above = q > joints.upper_safe_rad + _POSE_TOLERANCE_RAD
        if below.any() or above.any():
            i = int(np.argmax(below | above))
            raise table.error(
                name,
                f"joint {joints.names[i]!r} = {q[i]} rad lies outside its limits minus the "
                f"margin [{joints.lower_safe_rad[i]:.6g}, {joints.upper_safe_rad[i]:.6g}]",
            )
        poses[name] = q
    for required in REQUIRED_POSES:
        if required not in poses:
            raise table.error(required, "missing required pose")
    return MappingProxyType(poses)


def _parse_box(table: StrictTable) -> Box:
    lo = _frozen(table.numbers("lo_m", 3))
    hi = _frozen(table.numbers("hi_m", 3))
    for i, axis in enumerate("xyz"):
        if lo[i] >= hi[i]:
            raise table.error("lo_m", f"{axis}: lo {lo[i]} must be < hi {hi[i]}")
    table.finish()
    return Box(lo_m=lo, hi_m=hi)


def _parse_workspace(table: StrictTable) -> Workspace:
    tcp = _parse_box(table.table("tcp"))
    wrist = _parse_box(table.table("wrist"))
    table_z = table.number("table_z_m")
    if table_z > tcp.hi_m[2]:
        raise table.error(
            "table_z_m", f"table plane {table_z} m lies above the TCP box top {tcp.hi_m[2]}"
        )
    table.finish()
    return Workspace(tcp=tcp, wrist=wrist, table_z_m=table_z)


def _parse_action(table: StrictTable) -> ActionSpec:
    convention = table.string("convention")
    if convention != "bridge":
        raise table.error(
            "convention", f"expected 'bridge' (the only one implemented), got {convention!r}"
        )
    step_clip = table.string("step_clip")
    if step_clip not in ("per_axis", "norm"):
        raise table.error("step_clip", f"expected 'per_axis' or 'norm', got {step_clip!r}")
    open_value = table.number("gripper_open_value")
    if open_value not in (0.0, 1.0):
        raise table.error("gripper_open_value", f"expected 0.0 or 1.0, got {open_value}")
    spec = ActionSpec(
        convention=convention,
        step_clip="per_axis" if step_clip == "per_axis" else "norm",
        max_step_m=table.number("max_step_m", positive=True),
        max_step_rad=table.number("max_step_rad", positive=True),
        binarize_gripper=table.boolean("binarize_gripper"),
        gripper_threshold=table.number("gripper_threshold", lo=0.0, hi=1.0),
        gripper_open_value=open_value,
    )
    table.finish()
    return spec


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
    try:
        with toml_path.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise RobotDescriptionError(source, "", "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise RobotDescriptionError(source, "", f"invalid TOML: {exc}") from None
    if "robot" not in data:
        raise RobotDescriptionError(source, "robot", "missing required table [robot]")
    if not isinstance(data["robot"], dict):
        raise RobotDescriptionError(source, "robot", "expected a table")
    root = StrictTable(data["robot"], source, "robot", RobotDescriptionError)

    name = root.string("name")
    mjcf_rel = root.string("mjcf")
    mjcf_path = (toml_path.parent / mjcf_rel).resolve()
    if not mjcf_path.is_file():
        raise root.error("mjcf", f"MJCF file not found: {mjcf_path}")
    base_body = root.string("base_body")
    tcp_site = root.string("tcp_site")
    wrist_site = root.string("wrist_site")
    camera_site = root.optional_string("camera_site")
    wrist_camera = root.optional_string("wrist_camera")
    joints = _parse_joints(root.table("joints"))
    gripper = _parse_gripper(root.table("gripper"))
    poses = _parse_poses(root.table("poses"), joints)
    workspace = _parse_workspace(root.table("workspace"))
    action = _parse_action(root.table("action"))
    root.finish()

    return RobotDescription(
        name=name,
        source=toml_path,
        mjcf_path=mjcf_path,
        base_body=base_body,
        tcp_site=tcp_site,
        wrist_site=wrist_site,
        camera_site=camera_site,
        wrist_camera=wrist_camera,
        joints=joints,
        gripper=gripper,
        poses=poses,
        workspace=workspace,
        action=action,
    )
