"""The ``[robot.servos]`` table of robot.toml: which DYNAMIXEL servo drives which joint.

One entry per servo in bus order. A joint driven by two servos (the WidowX's shoulder and
elbow) names the same joint twice: the second is a *shadow* that follows the first through its
Secondary ID and turns the other way (its Drive Mode reverse bit). The gripper servo runs in
PWM mode (as Interbotix's firmware setup does): the driver closes a position loop on the finger
through the horn-and-arm linkage, finger = r sin(theta) + sqrt(L^2 - r^2 cos^2(theta)) (m) for
the servo angle theta (rad, 0 = centre).

Joint angle and servo position relate by ``tick = 2048 + rad * 4096 / (2 pi)`` once the servo's
Drive Mode holds its reverse bit; the position limits written to each servo are its joint's
limits in ticks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Literal, TypeVar

from pydantic import Field

from vote_ctrl.schema import NonEmptyStr, Positive, Schema

E = TypeVar("E", bound=Exception)

GRIPPER = "gripper"


@dataclass(frozen=True)
class Model:
    """One servo model: its model number and the table entries that differ per model."""

    name: str
    number: int
    has_current: bool
    """Current mode, Goal Current and Current Limit exist (XM), else Present Load (XL)."""
    stall_torque_nm: float
    """At 12 V (datasheet), for the emulator's torque limit."""
    no_load_rad_s: float
    """No-load speed at 12 V, rad/s."""


MODELS: dict[str, Model] = {
    "XM430-W350": Model("XM430-W350", 1020, True, 4.1, 46.0 * 2 * math.pi / 60),
    "XL430-W250": Model("XL430-W250", 1060, False, 1.4, 57.0 * 2 * math.pi / 60),
}


@dataclass(frozen=True)
class ServoSpec:
    """One servo on the bus.

    Attributes:
        dxl_id: the servo's ID.
        joint: the joint name (robot.joints.names) or ``"gripper"``.
        joint_index: index into the arm joints (-1: the gripper).
        model: the servo model.
        reverse: its Drive Mode reverse bit.
        shadow_of: the ID of the servo it follows (None: it is a master).
    """

    dxl_id: int
    joint: str
    joint_index: int
    model: Model
    reverse: bool
    shadow_of: int | None = None

    @property
    def is_gripper(self) -> bool:
        return self.joint_index < 0


@dataclass(frozen=True)
class GripperLinkage:
    """The gripper servo's linkage and its finger loop (see the module docstring).

    Attributes:
        horn_radius_m, arm_length_m: r and L of the linkage, m.
        pwm_limit: the largest |Goal PWM| the loop sends (raw units, 885 = 100 %).
        gain_per_m: loop gain: PWM fraction per metre of finger error (1 / m).
    """

    horn_radius_m: float
    arm_length_m: float
    pwm_limit: int
    gain_per_m: float

    def finger_m(self, theta_rad: float) -> float:
        """Finger position (m) at servo angle ``theta_rad``."""
        r, arm = self.horn_radius_m, self.arm_length_m
        c = r * math.cos(theta_rad)
        return r * math.sin(theta_rad) + math.sqrt(max(arm * arm - c * c, 0.0))

    def theta_rad(self, finger_m: float) -> float:
        """The servo angle (rad, in [-pi/2, pi/2]) that puts the finger at ``finger_m``."""
        lo, hi = -math.pi / 2, math.pi / 2
        finger_m = min(max(finger_m, self.finger_m(lo)), self.finger_m(hi))
        for _ in range(50):  # bisection: finger_m is increasing on [-pi/2, pi/2]
            mid = 0.5 * (lo + hi)
            if self.finger_m(mid) < finger_m:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def pwm(self, target_m: float, finger_m: float) -> int:
        """Goal PWM (raw) driving the finger from ``finger_m`` to ``target_m``."""
        u = max(-1.0, min(1.0, (target_m - finger_m) * self.gain_per_m))
        return round(u * self.pwm_limit)


@dataclass(frozen=True)
class ServosSpec:
    """The ``[robot.servos]`` table: the bus's baud rate, its servos, the gripper linkage."""

    protocol: Literal["dynamixel_p2"]
    baud: int
    servos: tuple[ServoSpec, ...]
    gripper: GripperLinkage

    @property
    def masters(self) -> tuple[ServoSpec, ...]:
        """The servos that take commands (no shadows), bus order."""
        return tuple(s for s in self.servos if s.shadow_of is None)

    @property
    def arm(self) -> tuple[ServoSpec, ...]:
        """One master per arm joint, in joint order."""
        arm = [s for s in self.masters if not s.is_gripper]
        return tuple(sorted(arm, key=lambda s: s.joint_index))

    @property
    def gripper_servo(self) -> ServoSpec | None:
        return next((s for s in self.masters if s.is_gripper), None)

    def by_id(self, dxl_id: int) -> ServoSpec:
        for s in self.servos:
            if s.dxl_id == dxl_id:
                return s
        raise KeyError(dxl_id)


DxlId = Annotated[int, Field(ge=0, le=252)]


class GripperServoTable(Schema):
    """``[robot.servos.gripper]``."""

    horn_radius_m: Positive
    arm_length_m: Positive
    pwm_limit: Annotated[int, Field(ge=1, le=885)]
    gain_per_m: Positive


class ServosTable(Schema):
    """``[robot.servos]`` as written: per-servo lists in bus order."""

    protocol: Literal["dynamixel_p2"]
    baud: Annotated[int, Field(ge=9600, le=4_500_000)]
    ids: Annotated[list[DxlId], Field(min_length=1)]
    joints: list[NonEmptyStr]
    models: list[NonEmptyStr]
    reverse: list[bool]
    gripper: GripperServoTable


def parse_servos(
    t: ServosTable, joint_names: Sequence[str], err: Callable[[str, str], E]
) -> ServosSpec:
    """Build the :class:`ServosSpec`; ``err(key, problem)`` makes the caller's error (list
    lengths, unique IDs, known models and joints, every joint driven, one gripper servo)."""
    n = len(t.ids)
    for key in ("joints", "models", "reverse"):
        if len(getattr(t, key)) != n:
            raise err(f"robot.servos.{key}", f"expected {n} values, got {len(getattr(t, key))}")
    if len(set(t.ids)) != n:
        raise err("robot.servos.ids", f"IDs must be unique, got {t.ids}")
    masters: dict[str, int] = {}
    servos = []
    for i, (dxl_id, joint, model) in enumerate(zip(t.ids, t.joints, t.models, strict=True)):
        if model not in MODELS:
            raise err(
                f"robot.servos.models[{i}]",
                f"unknown servo model {model!r} (known: {', '.join(MODELS)})",
            )
        if joint != GRIPPER and joint not in joint_names:
            raise err(
                f"robot.servos.joints[{i}]",
                f"{joint!r} is neither an arm joint ({', '.join(joint_names)}) nor 'gripper'",
            )
        shadow = masters.get(joint)
        if shadow is None:
            masters[joint] = dxl_id
        elif joint == GRIPPER:
            raise err(f"robot.servos.joints[{i}]", "only one servo drives the gripper")
        index = -1 if joint == GRIPPER else list(joint_names).index(joint)
        servos.append(ServoSpec(dxl_id, joint, index, MODELS[model], t.reverse[i], shadow))
    missing = [j for j in joint_names if j not in masters]
    if missing:
        raise err("robot.servos.joints", f"no servo drives {', '.join(missing)}")
    if GRIPPER not in masters:
        raise err("robot.servos.joints", "no servo drives the gripper")
    g = t.gripper
    if g.arm_length_m <= g.horn_radius_m:
        raise err("robot.servos.gripper.arm_length_m", "must exceed horn_radius_m")
    linkage = GripperLinkage(g.horn_radius_m, g.arm_length_m, g.pwm_limit, g.gain_per_m)
    return ServosSpec(t.protocol, t.baud, tuple(servos), linkage)
