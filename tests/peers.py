"""Helpers of the remote-policy tests: observations as our planner and as openpi clients make
them."""

from __future__ import annotations

import numpy as np

from vote_ctrl.policy.base import Observation
from vote_ctrl.serve.policy import ServedPolicy


def observation(
    served: ServedPolicy, seed: int = 0, size: tuple[int, int] | None = None
) -> Observation:
    """A valid observation for ``served`` (random images of ``size``, default the policy's)."""
    rng = np.random.default_rng(seed)
    h, w = size or served.info.image_size
    images = {
        "main": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
    }
    proprio = rng.uniform(-0.5, 0.5, served.info.proprio_dim)
    return Observation(0, 0.0, "pick up the red cube", images, proprio)


def openpi_observation(obs: Observation) -> dict[str, object]:
    """``obs`` under openpi's LIBERO keys, as an openpi client sends it."""
    return {
        "observation/image": obs.images["main"],
        "observation/wrist_image": obs.images["wrist"],
        "observation/state": np.asarray(obs.proprio, dtype=np.float32),
        "prompt": obs.instruction,
    }
