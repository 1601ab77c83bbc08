"""Policy hosts of a hardware run whose inputs come from the arm's own side (no emulator scene):
a replay, or a checkpoint fed by real cameras (the images travel in the observation).

Built where the policy runs (the worker by default) from a :class:`~vote_ctrl.runtime.host.
HostSpec`, as every host is.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.remote.settings import RemoteConfig
from vote_ctrl.policy.replay import ReplayPolicy, load_actions
from vote_ctrl.robot import load_robot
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


def remote(url: str, remote: Mapping[str, Any], robot: str, wrist: bool) -> PolicyAsHost:
    """A server (``ws://...``, ``http://...``) fed by the hw cameras; ``wrist``: a wrist camera
    is there (a server that wants one and gets none is refused here, before the arm moves)."""
    from vote_ctrl.policy.remote.connect import connect_remote

    policy = connect_remote(url, RemoteConfig(**dict(remote)), robot=load_robot(robot))
    if policy.wrist_size is not None and not wrist:
        policy.close()
        raise VoteCtrlError(f'{url} wants a wrist image: set hw.wrist_camera = "opencv:DEVICE"')
    return PolicyAsHost(policy)


def remote_spec(url: str, remote: RemoteConfig, robot: str, wrist: bool) -> HostSpec:
    """The host description of :func:`remote`."""
    return HostSpec(
        f"{__name__}:remote",
        {"url": url, "remote": asdict(remote), "robot": robot, "wrist": wrist},
    )
