"""Policy hosts of a hardware run whose inputs come from the arm's own side (no emulator scene):
a replay, or a checkpoint fed by real cameras (the images travel in the observation).

Built where the policy runs (the worker by default) from a :class:`~vote_ctrl.runtime.host.
HostSpec`, as every host is.
"""

from __future__ import annotations

from vote_ctrl.policy.replay import ReplayPolicy, load_actions
from vote_ctrl.runtime.host import HostSpec, PolicyAsHost


def replay(path: str, chunk: int = 8) -> PolicyAsHost:
    """``replay:FILE``: the recorded actions played back, ``chunk`` per chunk."""
    return PolicyAsHost(ReplayPolicy(load_actions(path), chunk))


def checkpoint(path: str, torch_threads: int = 1) -> PolicyAsHost:
    """A VOTE checkpoint; its images come in ``obs.images`` (the hw cameras)."""
    from vote_ctrl.policy.vote.policy import VotePolicy

    return PolicyAsHost(VotePolicy(path, num_threads=torch_threads))


def replay_spec(path: str, chunk: int) -> HostSpec:
    """The host description of :func:`replay`."""
    return HostSpec(f"{__name__}:replay", {"path": path, "chunk": chunk})


def checkpoint_spec(path: str, torch_threads: int = 1) -> HostSpec:
    """The host description of :func:`checkpoint`."""
    return HostSpec(f"{__name__}:checkpoint", {"path": path, "torch_threads": torch_threads})
