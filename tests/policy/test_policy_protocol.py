"""The Policy protocol is checked when a host is built, not at the first episode."""

from __future__ import annotations

import numpy as np
import pytest
from doubles import StepTaggedPolicy

from vote_ctrl.policy.base import Observation, check_policy
from vote_ctrl.runtime.host import PolicyAsHost


class NoReset:
    chunk_size = 4

    def predict(self, obs: Observation) -> np.ndarray:
        return np.zeros((4, 7))


class BadChunk(NoReset):
    chunk_size = 0

    def reset(self, seed: int = 0) -> None:
        pass


def test_a_host_refuses_what_is_not_a_policy() -> None:
    good = StepTaggedPolicy(4)
    assert check_policy(good) is good
    with pytest.raises(TypeError, match="NoReset is not a Policy: it lacks reset"):
        PolicyAsHost(NoReset())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="lacks chunk_size, predict, reset"):
        check_policy(object())
    with pytest.raises(TypeError, match="chunk_size must be a positive int, got 0"):
        check_policy(BadChunk())
    host = PolicyAsHost(good)
    host.reset({"seed": 3})
    assert host.infer(Observation(step=5, t_obs_s=0.0)).shape == (4, 7)
