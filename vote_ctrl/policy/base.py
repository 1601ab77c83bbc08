"""The Policy protocol and the observation it sees (DESIGN.md section 4).

The policy package never imports the simulator: an observation is plain data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Observation:
    """What the policy sees at step ``step`` (taken at clock time ``t_obs_s``).

    Attributes:
        step: action-step index k_obs on the control grid when the observation was taken.
        t_obs_s: clock time of the observation, s.
        instruction: natural-language task instruction.
        image: camera image ``[H, W, 3]`` uint8 (None until rendered; see ``Planner.prepare``).
        proprio: proprioception (e.g. joint positions, rad, and gripper opening), float64.
        extras: named fixed-shape arrays a policy may use (e.g. a wrist image, privileged
            simulator state for a scripted expert).
    """

    step: int
    t_obs_s: float
    instruction: str = ""
    image: np.ndarray | None = None
    proprio: np.ndarray = field(default_factory=lambda: np.zeros(0))
    extras: dict[str, np.ndarray] = field(default_factory=dict)


@runtime_checkable
class Policy(Protocol):
    """Maps an observation to a chunk of ``chunk_size`` actions.

    ``predict`` returns ``ndarray [chunk_size, 7]``: unnormalized actions in the robot's action
    convention (Bridge: ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``, metres and radians in
    the base frame, gripper 1 = open). ``actions[i]`` is for step ``obs.step + i``.
    """

    chunk_size: int

    def predict(self, obs: Observation) -> np.ndarray:
        """One chunk for the observation (may take tens to hundreds of ms)."""
        ...
