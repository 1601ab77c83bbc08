"""Faults of the control stack: raised by a stage to end a run, recorded by the loop.

A stage (action stage, servo stage, servo path, wind-down) raises :class:`ControlFault`; the
control loop catches it, records a :class:`Fault` and ends the run; the runner then e-stops
the driver (``estop=True``) or brings the arm to rest and holds it (``estop=False``).
"""

from __future__ import annotations

from dataclasses import dataclass


class ControlFault(Exception):
    """Raised by a stage to end the run on a fault (e.g. stale feedback, limit breach).

    Attributes:
        kind: a short machine-readable name (``stale_feedback``, ``limit_breach``, ...).
        estop: True: the runner e-stops the driver; False: it holds it after winding down.
    """

    def __init__(self, kind: str, message: str, *, estop: bool = True) -> None:
        self.kind = kind
        self.estop = estop
        super().__init__(f"{kind}: {message}")


@dataclass(frozen=True)
class Fault:
    """A fault the run reported.

    Attributes:
        t_s: clock time of the fault, s.
        step: the action step it happened in (-1: during the wind-down).
        kind: as :attr:`ControlFault.kind`.
        message: what happened, for the user.
        estop: whether it e-stopped the arm.
    """

    t_s: float
    step: int
    kind: str
    message: str
    estop: bool
