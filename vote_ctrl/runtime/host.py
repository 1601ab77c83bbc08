"""What runs the policy, on the planner thread or in the worker process: a :class:`PolicyHost`.

A host turns an observation from the control process into a chunk: it prepares the policy's
inputs (in simulation: renders the camera images from the state snapshot in the observation and
adds the privileged state a scripted expert reads; on hardware: reads the cameras) and runs the
policy. The control process never renders and, in process mode, never imports torch.

A host is described by a :class:`HostSpec`: the dotted path of a factory function and
JSON-able keyword arguments, so the same description builds it in this process (thread mode)
or in the worker (process mode), and crosses the process boundary as JSON, never pickle.
"""

from __future__ import annotations

import importlib
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vote_ctrl.chunks import ChunkRejected
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import Observation, Policy, check_policy
from vote_ctrl.runtime.wire import Result, output_result


class HostError(VoteCtrlError):
    """A host description that cannot be built (unknown factory, bad arguments)."""


@runtime_checkable
class PolicyHost(Protocol):
    """The policy with its input preparation (see the module docstring).

    ``reset`` starts an episode (a JSON-able description, e.g. ``{"seed": 3}``); ``warm_up``
    pays first-call costs (renderer, first forward pass) without changing what later calls
    return; ``infer`` returns ``[chunk_size, action_dim]`` for the observation.
    """

    chunk_size: int

    def reset(self, episode: Mapping[str, Any]) -> None: ...

    def warm_up(self, obs: Observation) -> None: ...

    def infer(self, obs: Observation) -> np.ndarray: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class HostSpec:
    """``factory`` ("package.module:function") called with ``args`` builds the host."""

    factory: str
    args: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        module, sep, name = self.factory.partition(":")
        if not sep or not module or not name:
            raise HostError(f"host factory {self.factory!r}: expected 'package.module:function'")
        try:
            json.dumps(self.args, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise HostError(
                f"host factory {self.factory!r}: arguments must be JSON ({exc})"
            ) from None

    def to_json(self) -> dict[str, Any]:
        return {"factory": self.factory, "args": self.args}

    @classmethod
    def from_json(cls, data: Any) -> HostSpec:
        if not (
            isinstance(data, dict)
            and isinstance(data.get("factory"), str)
            and isinstance(data.get("args", {}), dict)
        ):
            raise HostError(f"bad host description {data!r}")
        return cls(data["factory"], dict(data.get("args", {})))

    def build(self) -> PolicyHost:
        """Import the factory and call it (in the process that will run the host)."""
        module, _, name = self.factory.partition(":")
        try:
            fn: Callable[..., PolicyHost] = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as exc:
            raise HostError(f"host factory {self.factory!r} not found: {exc}") from None
        return fn(**self.args)


class PolicyAsHost:
    """A plain :class:`~vote_ctrl.policy.base.Policy` as a host (no input preparation unless
    ``prepare`` is given). For policies built in this process: thread mode only."""

    def __init__(
        self, policy: Policy, prepare: Callable[[Observation], Observation] | None = None
    ) -> None:
        self.policy = check_policy(policy)
        self.prepare = prepare
        self.chunk_size = policy.chunk_size

    def reset(self, episode: Mapping[str, Any]) -> None:
        self.policy.reset(int(episode.get("seed", 0)))

    def warm_up(self, obs: Observation) -> None:
        prepared = self.prepare(obs) if self.prepare is not None else obs
        warm = getattr(self.policy, "warm_up", None)
        if callable(warm):
            warm(prepared)

    def infer(self, obs: Observation) -> np.ndarray:
        prepared = self.prepare(obs) if self.prepare is not None else obs
        return self.policy.predict(prepared)

    def close(self) -> None:
        close = getattr(self.prepare, "close", None)
        if callable(close):
            close()


def describe_error(exc: BaseException) -> str:
    """``"TypeName: message"``: how a policy-side exception travels in a result."""
    return f"{type(exc).__name__}: {exc}"


def server_seconds(host: PolicyHost) -> float:
    """The server's own time for the last inference of a host whose policy is remote (its
    ``server_infer_s``), s; NaN for any other."""
    value = getattr(getattr(host, "policy", host), "server_infer_s", math.nan)
    return float(value) if isinstance(value, int | float) else math.nan


def infer_result(host: PolicyHost, request_id: int, obs: Observation) -> Result:
    """Run ``host.infer(obs)`` and make its :class:`~vote_ctrl.runtime.wire.Result` the same
    way on the planner thread and in the worker: a raised exception is ``error`` (a policy bug,
    or a remote request that failed, never takes the control loop down); a
    :class:`~vote_ctrl.chunks.ChunkRejected` (a remote answer the action map cannot read) is
    ``invalid`` with its reason; the output is checked by :func:`~vote_ctrl.runtime.wire.
    output_result`."""
    t0 = time.perf_counter()
    try:
        actions = host.infer(obs)
    except ChunkRejected as exc:
        t1 = time.perf_counter()
        return Result(
            request_id, "invalid", None, str(exc), t0, t1, t1 - t0, exc.reason, server_seconds(host)
        )
    except Exception as exc:
        t1 = time.perf_counter()
        return Result(request_id, "error", None, describe_error(exc), t0, t1, t1 - t0)
    return output_result(request_id, actions, t0, time.perf_counter(), server_seconds(host))
