"""The Driver protocol: what the control loop needs from a simulated or real arm.

Joint vectors are float64 arrays in the robot's joint order (robot.toml): positions in rad (or
m for prismatic joints), velocities in rad/s, torques in N.m.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from vote_ctrl.errors import VoteCtrlError

FIRST_COMMAND_TOL_RAD = 0.05
"""The first command after enable must lie this close to the measured pose, rad."""


class DriverError(VoteCtrlError):
    """A hardware driver cannot go on: a motor does not answer, refuses to enable, a wrong
    state."""


def command_arrays(q: object, qd: object, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``q``, ``qd`` as float64 arrays of shape (n,); ValueError unless both are finite and of
    that shape (a command a driver refuses never reaches the bus)."""
    q_arr = np.asarray(q, dtype=np.float64)
    qd_arr = np.asarray(qd, dtype=np.float64)
    if (
        q_arr.shape != (n,)
        or qd_arr.shape != (n,)
        or not (np.isfinite(q_arr).all() and np.isfinite(qd_arr).all())
    ):
        raise ValueError(f"command needs finite q, qd of shape ({n},)")
    return q_arr, qd_arr


@dataclass(frozen=True)
class JointState:
    """Measured state of the arm at clock time ``t_s``.

    Attributes:
        t_s: clock time of the measurement, s.
        q: joint positions [n].
        qd: joint velocities [n].
        tau: measured joint torques [n] (zeros where the hardware does not report them).
        gripper: gripper opening (m between fingers or normalized, per driver), NaN if none.
        faults: per-joint fault codes (0 = none).
    """

    t_s: float
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gripper: float = float("nan")
    faults: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@runtime_checkable
class Driver(Protocol):
    """A joint-level arm interface (MuJoCo simulation or CAN bus).

    ``connect`` only reads (it never moves the arm); ``enable`` energizes; ``command`` sends one
    servo-rate setpoint; ``set_gripper`` sets the gripper target (open fraction in [0, 1],
    1 = open); ``hold`` keeps the current position; ``estop`` goes to zero stiffness with
    damping and disables; ``close`` releases the connection.
    """

    def connect(self) -> JointState: ...

    def enable(self) -> None: ...

    def read(self) -> JointState: ...

    def command(self, q: np.ndarray, qd: np.ndarray, tau_ff: np.ndarray | None = None) -> None: ...

    def set_gripper(self, open_fraction: float) -> None: ...

    def hold(self) -> None: ...

    def estop(self) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class HardwareDriver(Driver, Protocol):
    """A driver of a real arm's bus (CAN or DYNAMIXEL): what ``vote-ctrl hw`` reports of it.

    ``bus_kind`` names the summary's bus section (``can``, ``dynamixel``); ``bus_load`` is the
    fraction of the bus the servo rate takes; ``check_rows`` describes every motor as
    ``connect`` read it (``hw --check``); ``state`` is the latest feedback after ``close``.
    """

    bus_kind: str
    bus_load: float

    @property
    def label(self) -> str: ...

    def state(self) -> JointState: ...

    def stats(self) -> dict[str, object]: ...

    def fault_messages(self) -> list[str]: ...

    def check_rows(self) -> list[dict[str, object]]: ...
