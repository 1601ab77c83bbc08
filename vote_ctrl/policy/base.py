"""The Policy protocol and the observation it sees (docs/design.md, 'Policies and ensembles').

The policy package never imports the simulator: an observation is plain data.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

MAIN_CAMERA = "main"
"""Key of the policy's main camera in :attr:`Observation.images` (which scene camera or device
it is, is the host's business)."""
WRIST_CAMERA = "wrist"
"""Key of the wrist camera in :attr:`Observation.images`."""


@dataclass(frozen=True)
class Observation:
    """What the policy sees at step ``step`` (taken at clock time ``t_obs_s``).

    Attributes:
        step: action-step index k_obs on the control grid when the observation was taken.
        t_obs_s: clock time of the observation, s.
        instruction: natural-language task instruction.
        images: camera images by role (:data:`MAIN_CAMERA`, :data:`WRIST_CAMERA`), uint8
            ``[H, W, 3]``; empty until the host has made them (rendered or read).
        proprio: proprioception (joint positions, rad, and gripper opening), float64.
        state: the raw robot state the host prepares the inputs from (in simulation the
            simulator snapshot, ``sim/...`` keys); this is what crosses to the policy worker.
            Not a policy input.
        privileged: ground truth only a simulator knows (``vote_ctrl.sim.observe.SimState``),
            for the scripted expert; None otherwise. A learned policy never reads it.
        delay_steps: the executor's estimate of how many action steps pass before this
            observation's chunk can act (its first ``delay_steps`` actions will be stale).
        committed: ``[n, action_dim]`` the actions already committed for steps ``step ..
            step + n - 1`` (the prefix the new chunk overlaps), in the robot's action
            convention; ``[0, 0]`` when the executor does not send it.
        rolled_forward: ``proprio`` is not the measured state but the state rolled forward
            through the committed actions to step ``step + n`` (where the new chunk starts
            to act): joint targets the stack already planned, and the commanded gripper.
    """

    step: int
    t_obs_s: float
    instruction: str = ""
    images: Mapping[str, np.ndarray] = field(default_factory=dict)
    proprio: np.ndarray = field(default_factory=lambda: np.zeros(0))
    state: Mapping[str, np.ndarray] = field(default_factory=dict)
    privileged: Any = None
    delay_steps: int = 0
    committed: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    rolled_forward: bool = False

    @property
    def image(self) -> np.ndarray | None:
        """The main camera's image (None when there is none yet)."""
        return self.images.get(MAIN_CAMERA)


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

    def reset(self, seed: int = 0) -> None:
        """Start an episode (``seed``: for a policy with randomness of its own)."""
        ...


def check_policy(policy: object) -> Policy:
    """``policy`` if it implements :class:`Policy` (``chunk_size``, ``predict``, ``reset``);
    TypeError naming what it lacks otherwise (before anything runs, not at the first episode).
    """
    if not isinstance(policy, Policy):
        missing = [n for n in ("chunk_size", "predict", "reset") if not hasattr(policy, n)]
        raise TypeError(
            f"{type(policy).__name__} is not a Policy: it lacks "
            f"{', '.join(missing)} (see vote_ctrl.policy.base.Policy)"
        )
    size = policy.chunk_size
    learned = size == 0 and getattr(policy, "learns_chunk_size", False)
    if isinstance(size, bool) or not isinstance(size, int) or (size < 1 and not learned):
        raise TypeError(f"{type(policy).__name__}.chunk_size must be a positive int, got {size!r}")
    return policy
