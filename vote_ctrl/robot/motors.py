"""Motor catalogue: the value ranges of the MIT packing for each motor model.

The MIT command/reply frames carry position, velocity, gains and torque as unsigned integers
spread over a fixed range per quantity; both ends must use the same range or every value is
scaled wrong. Ranges here are the Damiao tables (docs/can-protocols.md, 'Damiao motor
ranges'); a motor reports its own PMAX/VMAX/TMAX in registers 21-23, which a driver should read
at bring-up and prefer over this table (the public tables disagree, e.g. DM4340 VMAX 8 vs 10).

Units: rad, rad/s, N.m; kp in N.m/rad, kd in N.m.s/rad. Ranges are symmetric: position in
[-p_max, p_max], velocity in [-v_max, v_max], torque in [-t_max, t_max], kp in [0, kp_max],
kd in [0, kd_max].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Literal, TypeVar

from pydantic import Field

from vote_ctrl.schema import NonEmptyStr, NonNegative, Positive, Schema

E = TypeVar("E", bound=Exception)


@dataclass(frozen=True)
class MitRange:
    """The MIT packing range of one motor model (see the module docstring for units)."""

    p_max: float
    v_max: float
    t_max: float
    kp_max: float = 500.0
    kd_max: float = 5.0


DAMIAO_MODELS: dict[str, MitRange] = {
    "DM4310": MitRange(12.5, 30.0, 10.0),
    "DM4310-48V": MitRange(12.5, 50.0, 10.0),
    "DM4340": MitRange(12.5, 8.0, 28.0),
    "DM4340-48V": MitRange(12.5, 10.0, 28.0),
    "DM6006": MitRange(12.5, 45.0, 20.0),
    "DM8006": MitRange(12.5, 45.0, 40.0),
    "DM8009": MitRange(12.5, 45.0, 54.0),
    "DM10010L": MitRange(12.5, 25.0, 200.0),
    "DM10010": MitRange(12.5, 20.0, 200.0),
}
"""Damiao DM-J motors in MIT mode (KP 0..500, KD 0..5 for all)."""

KATZ_DEFAULT = MitRange(12.5, 65.0, 18.0)
"""The mini-cheetah (Katz) firmware defaults, also used by CubeMars AK motors."""


def mit_range(model: str) -> MitRange:
    """The MIT range of ``model`` (a key of :data:`DAMIAO_MODELS`); KeyError naming the known
    models otherwise."""
    try:
        return DAMIAO_MODELS[model]
    except KeyError:
        known = ", ".join(sorted(DAMIAO_MODELS))
        raise KeyError(f"unknown motor model {model!r} (known: {known})") from None


# -- the [robot.motors] table of robot.toml: which motor drives which joint -------------------

Protocol = Literal["damiao_mit", "piper_v2"]
"""Bus protocols: Damiao DM-J motors in MIT mode (OpenArm), AgileX PiPER v2 (joint position)."""


@dataclass(frozen=True)
class MotorSpec:
    """One motor on the bus and how its shaft maps onto a joint.

    Joint and motor positions relate by ``joint = direction * motor + zero_offset_rad`` (rad),
    so ``motor = direction * (joint - zero_offset_rad)``; velocities and torques scale by
    ``direction`` alone.

    Attributes:
        joint: the joint name (robot.joints.names) or ``"gripper"``.
        motor_id: command id on the bus (Damiao CAN id; PiPER motor number 1..7).
        reply_id: the id the motor answers on (Damiao master id; PiPER: 0, fixed ids).
        model: motor model (a key of :data:`DAMIAO_MODELS`, or ``"piper"``).
        direction: +1 or -1.
        zero_offset_rad: joint position at motor zero, rad.
        kp: MIT stiffness sent with every command, N.m/rad (0 for position-mode protocols).
        kd: MIT damping sent with every command, N.m.s/rad.
        torque_limit_nm: largest torque the driver commands (feed-forward included), N.m.
    """

    joint: str
    motor_id: int
    reply_id: int
    model: str
    direction: int
    zero_offset_rad: float
    kp: float
    kd: float
    torque_limit_nm: float

    @property
    def mit(self) -> MitRange | None:
        """The MIT packing range of the model (None for non-MIT motors)."""
        return DAMIAO_MODELS.get(self.model)

    def to_motor(self, joint_value: float) -> float:
        """Joint position (rad) -> motor position (rad)."""
        return self.direction * (joint_value - self.zero_offset_rad)

    def to_joint(self, motor_value: float) -> float:
        """Motor position (rad) -> joint position (rad)."""
        return self.direction * motor_value + self.zero_offset_rad


@dataclass(frozen=True)
class GripperMotorSpec:
    """The gripper motor and its stroke: the motor position of the closed and open jaw.

    Damiao grippers are a rotary motor: ``closed_rad``/``open_rad`` are motor positions (rad).
    PiPER's gripper takes a stroke (total jaw opening, m): ``closed_rad``/``open_rad`` are
    unused (0) and the stroke is twice the finger slide.
    """

    motor: MotorSpec
    closed_rad: float
    open_rad: float

    def motor_target(self, open_fraction: float) -> float:
        """Open fraction in [0, 1] (1 = open) -> motor position (rad), clamped to the stroke."""
        f = min(1.0, max(0.0, open_fraction))
        return self.closed_rad + f * (self.open_rad - self.closed_rad)

    def open_fraction(self, motor_rad: float) -> float:
        """Motor position (rad) -> open fraction (unclamped)."""
        return (motor_rad - self.closed_rad) / (self.open_rad - self.closed_rad)


@dataclass(frozen=True)
class MotorsSpec:
    """The ``[robot.motors]`` table: the bus protocol and one motor per arm joint (in joint
    order), plus the gripper's."""

    protocol: Protocol
    joints: tuple[MotorSpec, ...]
    gripper: GripperMotorSpec | None

    @property
    def all(self) -> tuple[MotorSpec, ...]:
        """Arm motors then the gripper motor."""
        return self.joints + ((self.gripper.motor,) if self.gripper else ())


CanId = Annotated[int, Field(ge=0, le=0x7FF)]
Direction = Annotated[int, Field(ge=-1, le=1)]


class MotorsTable(Schema):
    """``[robot.motors]`` as written: per-joint lists in joint order."""

    protocol: Protocol
    ids: Annotated[list[CanId], Field(min_length=1)]
    reply_ids: list[CanId]
    models: list[NonEmptyStr]
    direction: list[Direction]
    zero_offset_rad: list[float]
    kp: list[NonNegative]
    kd: list[NonNegative]
    torque_limit_nm: list[Positive]
    gripper: GripperMotorTable | None = None


class GripperMotorTable(Schema):
    """``[robot.motors.gripper]``."""

    id: CanId
    reply_id: CanId
    model: NonEmptyStr
    direction: Direction = 1
    kp: NonNegative = 0.0
    kd: NonNegative = 0.0
    torque_limit_nm: Positive
    closed_rad: float = 0.0
    open_rad: float = 0.0


MotorsTable.model_rebuild()

_PIPER_MODEL = "piper"


def _check_model(protocol: Protocol, model: str, key: str, err: Callable[[str, str], E]) -> None:
    if protocol == "damiao_mit" and model not in DAMIAO_MODELS:
        known = ", ".join(sorted(DAMIAO_MODELS))
        raise err(key, f"unknown Damiao motor model {model!r} (known: {known})")
    if protocol == "piper_v2" and model != _PIPER_MODEL:
        raise err(key, f"PiPER joints take model {_PIPER_MODEL!r}, got {model!r}")


def parse_motors(
    t: MotorsTable, joint_names: Sequence[str], err: Callable[[str, str], E]
) -> MotorsSpec:
    """Build the :class:`MotorsSpec` from the validated table; ``err(key, problem)`` makes the
    caller's error (lengths must equal the joint count, ids unique, torque limits within the
    motor's MIT range, a zero direction refused)."""
    n = len(joint_names)
    for key in ("ids", "reply_ids", "models", "direction", "zero_offset_rad", "kp", "kd"):
        if len(getattr(t, key)) != n:
            raise err(f"robot.motors.{key}", f"expected {n} values, got {len(getattr(t, key))}")
    if len(t.torque_limit_nm) != n:
        raise err(
            "robot.motors.torque_limit_nm", f"expected {n} values, got {len(t.torque_limit_nm)}"
        )
    motors = []
    for i, joint in enumerate(joint_names):
        motors.append(
            MotorSpec(
                joint=joint,
                motor_id=t.ids[i],
                reply_id=t.reply_ids[i],
                model=t.models[i],
                direction=t.direction[i],
                zero_offset_rad=t.zero_offset_rad[i],
                kp=t.kp[i],
                kd=t.kd[i],
                torque_limit_nm=t.torque_limit_nm[i],
            )
        )
    gripper = None
    if t.gripper is not None:
        g = t.gripper
        gripper = GripperMotorSpec(
            motor=MotorSpec(
                joint="gripper",
                motor_id=g.id,
                reply_id=g.reply_id,
                model=g.model,
                direction=g.direction,
                zero_offset_rad=0.0,
                kp=g.kp,
                kd=g.kd,
                torque_limit_nm=g.torque_limit_nm,
            ),
            closed_rad=g.closed_rad,
            open_rad=g.open_rad,
        )
        if t.protocol == "damiao_mit" and g.closed_rad == g.open_rad:
            raise err("robot.motors.gripper.open_rad", "must differ from closed_rad")
    spec = MotorsSpec(protocol=t.protocol, joints=tuple(motors), gripper=gripper)
    for i, m in enumerate(spec.all):
        key = "robot.motors.gripper" if m.joint == "gripper" else "robot.motors"
        idx = "" if m.joint == "gripper" else f"[{i}]"
        _check_model(t.protocol, m.model, f"{key}.model{'s' if idx else ''}{idx}", err)
        if m.direction == 0:
            raise err(f"{key}.direction{idx}", "must be +1 or -1, got 0")
        rng = m.mit
        if rng is not None and m.torque_limit_nm > rng.t_max:
            raise err(
                f"{key}.torque_limit_nm{idx}",
                f"{m.torque_limit_nm} N.m exceeds the {m.model}'s range {rng.t_max} N.m",
            )
        if rng is not None and (m.kp > rng.kp_max or m.kd > rng.kd_max):
            raise err(
                f"{key}.kp{idx}", f"kp/kd beyond the MIT range 0..{rng.kp_max}/0..{rng.kd_max}"
            )
    ids = [m.motor_id for m in spec.all]
    if len(set(ids)) != len(ids):
        raise err("robot.motors.ids", f"motor ids must be unique, got {ids}")
    if t.protocol == "damiao_mit":
        replies = [m.reply_id for m in spec.all]
        if len(set(replies)) != len(replies) or set(replies) & set(ids):
            raise err(
                "robot.motors.reply_ids", "reply ids must be unique and differ from the command ids"
            )
        if len({i & 0xF for i in ids}) != len(ids):
            raise err(
                "robot.motors.ids",
                "motor ids must differ in their low nibble (replies carry only it)",
            )
    return spec
