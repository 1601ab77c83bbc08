"""Which policy a command runs and how it starts, for every command that runs one (``sim``,
``eval``, ``hw``, ``bench``): ``--policy`` resolved (``scripted``, ``default``, a checkpoint
directory, a server), what a checkpoint's own settings replace of what was asked (warned,
recorded), and the inference started before any episode and closed after the last.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vote_ctrl.config import DEFAULT_TASK, DEFAULTS, Config, ResolvedConfig
from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.remote.client import RemoteError, is_remote, parse_endpoint
from vote_ctrl.resources import robot_dir
from vote_ctrl.robot.model import Robot
from vote_ctrl.runtime.host import HostSpec
from vote_ctrl.runtime.inference import Inference, PolicyStartError, start_inference

if TYPE_CHECKING:
    from vote_ctrl.policy.vote.meta import PolicyInfo


class PolicyChoiceError(VoteCtrlError):
    """``--policy`` names nothing usable."""


def default_checkpoint(robot: str, task: str) -> Path | None:
    """The checkpoint shipped for ``robot`` and ``task`` (robots/<robot>/policies/<task>/)."""
    path = robot_dir(robot) / "policies" / task
    return path if (path / "config.json").is_file() else None


def resolve_policy(config: Config) -> str:
    """``scripted``, a server (``ws://...``, ``http://...``: checked, not yet connected) or a
    checkpoint directory, from ``policy.name``."""
    choice = config.policy.name
    if is_remote(choice):
        try:
            return parse_endpoint(choice).url
        except RemoteError as exc:
            raise PolicyChoiceError(str(exc)) from None
    if choice == "default":
        ckpt = default_checkpoint(config.run.robot, config.run.task or DEFAULT_TASK)
        return str(ckpt) if ckpt is not None else "scripted"
    if choice == "scripted":
        return "scripted"
    path = Path(choice).expanduser()
    if path.is_dir():
        return str(path)
    expected = (
        "expected 'scripted', 'default', a checkpoint directory or a server (ws://HOST:PORT "
        "for openpi, http://HOST:PORT/act for OpenVLA)"
    )
    if path.exists():
        raise PolicyChoiceError(
            f"--policy {choice!r}: is a file, not a checkpoint directory (a checkpoint is the "
            f"folder holding config.json and model.safetensors: give {str(path.parent)!r}?)"
        )
    if "/" in choice or "." in choice:  # meant as a path
        raise PolicyChoiceError(f"--policy {choice!r}: no such file or directory ({expected})")
    raise PolicyChoiceError(f"--policy {choice!r}: {expected}")


def given(resolved: ResolvedConfig, key: str) -> str | None:
    """Where ``key`` was set (``--chunk``, a file), or None when it is the default."""
    origin = resolved.origin.get(key, DEFAULTS)
    return None if origin == DEFAULTS else origin


def in_effect(resolved: ResolvedConfig, values: dict[str, Any], why: str) -> ResolvedConfig:
    """``resolved`` with ``values`` (dotted keys) replacing what was asked: a key the user set
    to something else gets a warning naming where it was set, and the record says ``why``
    (``config.toml`` in the run directory is the configuration that ran)."""
    config, origin = resolved.config, dict(resolved.origin)
    for key, value in values.items():
        section, name = key.split(".")
        asked = getattr(getattr(config, section), name)
        if asked == value:
            continue
        where = given(resolved, key)
        if where is not None:
            print(
                f"vote-ctrl: warning: {key} = {asked!r} (from {where}) does not apply: {why} "
                f"gives {value!r}, which is what runs and is recorded",
                file=sys.stderr,
            )
        part = dataclasses.replace(getattr(config, section), **{name: value})
        config = dataclasses.replace(config, **{section: part})
        origin[key] = why
    return dataclasses.replace(resolved, config=config, origin=origin)


def checkpoint_space(policy: str) -> str | None:
    """The action space a checkpoint directory answers in (None for anything else)."""
    if policy == "scripted" or is_remote(policy) or policy.startswith("replay:"):
        return None
    from vote_ctrl.policy.vote.meta import read_policy_info

    return read_policy_info(policy).action_space


def with_checkpoint_space(resolved: ResolvedConfig, policy: str) -> ResolvedConfig:
    """``resolved`` with a checkpoint's own action space in effect (warned when another was
    asked), as its chunk size and camera are, and its execution defaults
    (:func:`with_checkpoint_execution`)."""
    space = checkpoint_space(policy)
    if space is None:
        return resolved
    from vote_ctrl.policy.vote.meta import read_policy_info

    info = read_policy_info(policy)
    values: dict[str, Any] = {"policy.action_space": space}
    if space == "ee_pose":
        values["policy.rotation"] = info.rotation
    resolved = in_effect(resolved, values, f"the checkpoint {Path(policy).name}")
    return with_checkpoint_execution(resolved, info)


def with_checkpoint_execution(resolved: ResolvedConfig, info: PolicyInfo) -> ResolvedConfig:
    """A future-state checkpoint (``state_ahead`` d) is sent the rolled-forward state and the
    committed actions, and ``auto`` runs it asynchronously up to d steps of delay; keys the
    user set stay as set (without the roll-forward it runs as an unconditioned policy)."""
    if not info.state_ahead:
        return resolved
    fraction = info.state_ahead / info.chunk_size
    values: dict[str, Any] = {
        "execution.roll_forward": True,
        "execution.send_committed": True,
        "execution.auto_async_max_fraction": max(
            fraction, resolved.config.execution.auto_async_max_fraction
        ),
    }
    values = {k: v for k, v in values.items() if given(resolved, k) is None}
    why = f"the checkpoint {info.path.name} (state ahead up to {info.state_ahead} steps)"
    return in_effect(resolved, values, why)


def check_action_space(
    config: Config,
    policy: str,
    checkpoint_space: str | None = None,
    robot: Robot | None = None,
) -> None:
    """A policy must answer in ``[policy] action_space``, checked in one line before anything
    moves. The scripted expert does in every space (through its joint-space and pose
    wrappers), a checkpoint in the space it was trained in; a server answers in whatever its
    ``[remote]`` action map makes of its actions, which must give as many numbers as the
    space needs on ``robot`` (``remote.action_dims``); replay files hold end-effector
    deltas."""
    space = config.policy.action_space
    if is_remote(policy):
        if robot is None:
            return
        need = ActionSpace.from_config(config.policy, robot).dim(robot.n_joints)
        dims = len(config.remote.action_dims)
        if dims != need:
            raise VoteCtrlError(
                f"policy.action_space = {space!r} on {robot.name} takes {need} numbers per "
                f"action; remote.action_dims maps {dims} (set one server dim per number, the "
                "gripper last)"
            )
        return
    if space == "ee_delta" or policy == "scripted" or space == checkpoint_space:
        return
    what = "a replay" if policy.startswith("replay:") else "a checkpoint"
    raise VoteCtrlError(
        f"policy.action_space = {space!r} with {what} ({policy}): it answers in "
        f"{checkpoint_space or 'ee_delta'}; the other spaces run the scripted expert, a "
        "checkpoint trained in them or a server mapped onto them"
    )


def policy_warnings(resolved: ResolvedConfig, policy: str) -> list[str]:
    """What the user asked that the resolved ``policy`` does not honour, one line each:
    ``[remote]`` keys set for a local policy, and ``--policy default`` where no checkpoint
    ships (the scripted expert runs: it reads the simulator's state, not images)."""
    out = []
    if not is_remote(policy):
        for f in dataclasses.fields(resolved.config.remote):
            where = given(resolved, f"remote.{f.name}")
            if where is not None:
                out.append(
                    f"remote.{f.name} (from {where}) does not apply: the policy is not a server "
                    f"({policy}); [remote] configures ws:// and http:// policies only"
                )
    cfg = resolved.config
    if policy == "scripted" and cfg.policy.name == "default":
        out.append(
            f"no policy ships for robot {cfg.run.robot} and task {cfg.run.task or DEFAULT_TASK}: "
            "--policy default runs the scripted expert, which reads the simulator's privileged "
            "state (object poses), not the cameras; give a checkpoint or a server to run a "
            "learned policy"
        )
    return out


def warn_policy(resolved: ResolvedConfig, policy: str) -> None:
    """Print :func:`policy_warnings` on stderr."""
    for line in policy_warnings(resolved, policy):
        print(f"vote-ctrl: warning: {line}", file=sys.stderr)


def one_action_warning(config: Config, chunk_size: int) -> str | None:
    """A policy answering one action per request (OpenVLA's server) predicts the action of the
    observation's own step, which is past once the answer arrives: with ``control.step_offset
    = 0`` every such action would be dropped as stale. The warning, or None."""
    if chunk_size == 1 and config.control.step_offset == 0:
        return (
            "the policy answers one action per request, for the step of its observation: that "
            "step is past when the answer arrives, so every action would be dropped as stale; "
            "set control.step_offset=1 to execute each at the next step"
        )
    return None


@contextlib.contextmanager
def policy_inference(config: Config, host: HostSpec) -> Iterator[Inference]:
    """The command's inference (worker process or thread, ``planner.mode``), started and
    loaded before any episode; stopped at the end whatever happens."""
    try:
        inference = start_inference(config, host)
    except PolicyStartError as exc:
        raise VoteCtrlError(f"the policy could not start: {exc}") from None
    warning = one_action_warning(config, inference.chunk_size)
    if warning:
        print(f"vote-ctrl: warning: {warning}", file=sys.stderr)
    try:
        yield inference
    finally:
        inference.close()
