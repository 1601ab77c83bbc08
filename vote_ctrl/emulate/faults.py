"""Faults an emulated arm can show, by flag (``--fault KIND[:ARGS][@T]``) or from tests.

| spec | what the emulated arm does |
|---|---|
| ``drop:P`` | loses each received frame with probability P (no action, no reply) |
| ``delay:S`` | every reply leaves S seconds late |
| ``silent:ID`` | motor ID (hex or decimal; PiPER joint 1..6) never answers and ignores frames |
| ``busoff@T`` | from T the emulator leaves the bus (a bus-off error frame, then silence) |
| ``overtemp:ID@T`` / ``overcurrent:ID@T`` | motor ID reports that error from T and stops driving |
| ``overload:ID@T`` | DYNAMIXEL servo ID: an overload error from T (= ``overcurrent``) |
| ``voltage:ID@T`` | DYNAMIXEL servo ID: input voltage out of its limits from T |
| ``watchdog:ID@T`` | DYNAMIXEL servo ID: its Bus Watchdog trips at T (as if the host fell silent) |
| ``freeze:ID@T`` | motor ID's feedback stops changing from T (a stuck encoder) |
| ``garbage:R`` | R random frames per second on the bus (random ids and lengths; DYNAMIXEL: bytes) |
| ``stuck:ID@T`` | joint of motor ID stops moving from T (a collision) |

T is seconds since the emulator started (default 0). Units: s, probability in [0, 1].
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass
from typing import Literal

from vote_ctrl.errors import VoteCtrlError

FaultKind = Literal[
    "drop",
    "delay",
    "silent",
    "busoff",
    "overtemp",
    "overcurrent",
    "freeze",
    "garbage",
    "stuck",
    "overload",
    "voltage",
    "watchdog",
]
KINDS: tuple[FaultKind, ...] = typing.get_args(FaultKind)
_NEEDS_MOTOR = {
    "silent",
    "overtemp",
    "overcurrent",
    "freeze",
    "stuck",
    "overload",
    "voltage",
    "watchdog",
}
_NEEDS_VALUE = {"drop", "delay", "garbage"}


class FaultSpecError(VoteCtrlError):
    """A ``--fault`` value that does not parse."""


@dataclass(frozen=True)
class Fault:
    """One injected fault.

    Attributes:
        kind: see the module table.
        motor: the motor id it affects (None for bus-wide faults).
        value: drop probability, delay s, or garbage frames/s (0 where unused).
        at_s: seconds after the emulator's start when it begins.
    """

    kind: FaultKind
    motor: int | None = None
    value: float = 0.0
    at_s: float = 0.0

    def active(self, t_s: float) -> bool:
        """The fault is on at emulator time ``t_s``."""
        return t_s >= self.at_s


def parse_fault(text: str) -> Fault:
    """Parse ``KIND[:ARG][@T]`` (the module table); FaultSpecError naming what is wrong."""
    spec, _, at = text.strip().partition("@")
    kind, _, arg = spec.partition(":")
    if kind not in KINDS:
        raise FaultSpecError(f"--fault {text!r}: unknown kind {kind!r} (known: {', '.join(KINDS)})")
    at_s = 0.0
    if at:
        at_s = _number(text, at, "time")
        if at_s < 0:
            raise FaultSpecError(f"--fault {text!r}: time must be >= 0 s")
    if kind in _NEEDS_MOTOR:
        if not arg:
            raise FaultSpecError(f"--fault {text!r}: {kind} needs a motor id ({kind}:ID)")
        try:
            motor = int(arg, 0)
        except ValueError:
            raise FaultSpecError(f"--fault {text!r}: motor id {arg!r} is not an integer") from None
        return Fault(kind, motor=motor, at_s=at_s)
    if kind in _NEEDS_VALUE:
        if not arg:
            raise FaultSpecError(f"--fault {text!r}: {kind} needs a value ({kind}:VALUE)")
        value = _number(text, arg, "value")
        if kind == "drop" and not 0.0 <= value <= 1.0:
            raise FaultSpecError(f"--fault {text!r}: drop probability must be in [0, 1]")
        if value < 0:
            raise FaultSpecError(f"--fault {text!r}: value must be >= 0")
        return Fault(kind, value=value, at_s=at_s)
    if arg:
        raise FaultSpecError(f"--fault {text!r}: {kind} takes no argument")
    return Fault(kind, at_s=at_s)


def _number(text: str, value: str, what: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise FaultSpecError(f"--fault {text!r}: {what} {value!r} is not a number") from None
    if not math.isfinite(x):
        raise FaultSpecError(f"--fault {text!r}: {what} must be finite")
    return x


@dataclass
class FaultPlan:
    """The faults of one emulator run, queried by kind and motor."""

    faults: tuple[Fault, ...] = ()

    def add(self, fault: Fault) -> None:
        """Inject ``fault`` (tests may add faults while the emulator runs)."""
        self.faults = (*self.faults, fault)

    def value(self, kind: FaultKind, t_s: float) -> float:
        """The largest value of the active faults of ``kind`` (0 when none)."""
        return max((f.value for f in self.faults if f.kind == kind and f.active(t_s)), default=0.0)

    def on(self, kind: FaultKind, t_s: float, motor: int | None = None) -> bool:
        """A fault of ``kind`` (for ``motor``, when given) is active at ``t_s``."""
        return any(
            f.kind == kind and f.active(t_s) and (motor is None or f.motor == motor)
            for f in self.faults
        )
