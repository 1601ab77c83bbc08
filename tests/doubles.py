"""Test doubles for the plant side (policies, stages, a driver). They live in tests/ only."""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vote_ctrl.drivers.base import JointState
from vote_ctrl.policy.base import Observation
from vote_ctrl.runtime.host import HostSpec, PolicyAsHost
from vote_ctrl.runtime.inference import ProcessInference, ThreadInference

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))

STEP_SCALE = 1e-5
"""StepTaggedPolicy writes ``step * STEP_SCALE`` into action dim 0."""


def step_action(step: int, dim: int = 7) -> np.ndarray:
    """The action every StepTaggedPolicy chunk predicts for ``step``."""
    a = np.zeros(dim)
    a[0] = step * STEP_SCALE
    a[1] = 0.01  # never a zero vector
    a[6] = 1.0
    return a


def decode_step(action: np.ndarray) -> int:
    return round(float(action[0]) / STEP_SCALE)


class StepTaggedPolicy:
    """A policy whose action i of a chunk from observation step k is ``step_action(k + i)``.

    Every chunk agrees on every step, so any ensemble returns exactly that step's action: an
    executed action decodes to the step it was predicted for, which exposes stale execution.
    """

    def __init__(self, chunk_size: int = 8, fail_after: int | None = None) -> None:
        self.chunk_size = chunk_size
        self.calls = 0
        self.fail_after = fail_after
        self.seen_steps: list[int] = []

    def predict(self, obs: Observation) -> np.ndarray:
        self.calls += 1
        self.seen_steps.append(obs.step)
        if self.fail_after is not None and self.calls > self.fail_after:
            raise RuntimeError("policy died")
        return np.stack([step_action(obs.step + i) for i in range(self.chunk_size)])

    def reset(self, seed: int = 0) -> None:
        """Nothing per episode."""


class BlockingPolicy:
    """Blocks in predict until released; records the observations it was given."""

    def __init__(self, chunk_size: int = 4) -> None:
        self.chunk_size = chunk_size
        self.release = threading.Event()
        self.entered = threading.Event()
        self.seen: list[int] = []

    def predict(self, obs: Observation) -> np.ndarray:
        self.seen.append(obs.step)
        self.entered.set()
        self.release.wait(10.0)
        self.entered.clear()
        return np.tile(step_action(obs.step), (self.chunk_size, 1))

    def reset(self, seed: int = 0) -> None:
        """Nothing per episode."""


class StepSource:
    """Observation source: an empty observation stamped with step and time."""

    def observe(self, k: int, now_s: float) -> Observation:
        return Observation(step=k, t_obs_s=now_s, instruction="test")


@dataclass
class RecordingStage:
    """Action stage that records what it was asked to do."""

    applied: list[tuple[int, float, np.ndarray]] = field(default_factory=list)
    held: list[tuple[int, float]] = field(default_factory=list)

    def apply(self, k: int, action: np.ndarray, now_s: float) -> None:
        self.applied.append((k, now_s, action.copy()))

    def hold(self, k: int, now_s: float) -> None:
        self.held.append((k, now_s))


class RecordingDriver:
    """A joint-level plant double: integrates commanded positions, records every call."""

    def __init__(self, n: int = 6) -> None:
        self.q = np.zeros(n)
        self.calls: list[str] = []
        self.commands = 0

    def connect(self) -> JointState:
        self.calls.append("connect")
        return JointState(0.0, self.q.copy(), np.zeros_like(self.q))

    def enable(self) -> None:
        self.calls.append("enable")

    def read(self) -> JointState:
        return JointState(0.0, self.q.copy(), np.zeros_like(self.q))

    def command(self, q: np.ndarray, qd: np.ndarray, tau_ff: np.ndarray | None = None) -> None:
        self.q = np.array(q, dtype=float)
        self.commands += 1

    def set_gripper(self, open_fraction: float) -> None:
        self.gripper = open_fraction

    def hold(self) -> None:
        self.calls.append("hold")

    def estop(self) -> None:
        self.calls.append("estop")

    def close(self) -> None:
        self.calls.append("close")


class FlakyPolicy:
    """Raises, returns NaN, a wrong shape, a list, then behaves (``step_action`` chunks)."""

    def __init__(self, chunk_size: int = 4) -> None:
        self.chunk_size = chunk_size
        self.calls = 0

    def predict(self, o: Observation) -> np.ndarray:
        self.calls += 1
        n = self.chunk_size
        if self.calls == 1:
            raise ZeroDivisionError("division by zero in the action head")
        if self.calls == 2:
            return np.full((n, 7), np.nan)
        if self.calls == 3:
            return np.zeros((n - 1, 7))
        if self.calls == 4:
            return [[0.0] * 7] * n  # type: ignore[return-value]
        return np.tile(step_action(o.step), (n, 1))

    def reset(self, seed: int = 0) -> None:
        """Nothing per episode."""


class SleepyPolicy(StepTaggedPolicy):
    """A StepTaggedPolicy that takes ``sleep_s`` per chunk (real time)."""

    def __init__(self, chunk_size: int = 8, sleep_s: float = 0.2) -> None:
        super().__init__(chunk_size)
        self.sleep_s = sleep_s

    def predict(self, obs: Observation) -> np.ndarray:
        time.sleep(self.sleep_s)
        return super().predict(obs)


class HangingPolicy(StepTaggedPolicy):
    """Answers ``answer`` requests, then never returns (a hung inference)."""

    def __init__(self, chunk_size: int = 8, answer: int = 2) -> None:
        super().__init__(chunk_size)
        self.answer = answer

    def predict(self, obs: Observation) -> np.ndarray:
        if self.calls >= self.answer:
            time.sleep(3600.0)
        return super().predict(obs)


class DyingPolicy(StepTaggedPolicy):
    """Answers ``answer`` requests, then ends its process (worker processes only)."""

    def __init__(self, chunk_size: int = 8, answer: int = 2) -> None:
        super().__init__(chunk_size)
        self.answer = answer

    def predict(self, obs: Observation) -> np.ndarray:
        if self.calls >= self.answer:
            os._exit(3)
        return super().predict(obs)


POLICIES = {
    "step_tagged": StepTaggedPolicy,
    "flaky": FlakyPolicy,
    "sleepy": SleepyPolicy,
    "hanging": HangingPolicy,
    "dying": DyingPolicy,
}


def host(policy: str, **kwargs: object) -> PolicyAsHost:
    """Host factory for HostSpec("doubles:host", {"policy": name, ...}), in either process."""
    return PolicyAsHost(POLICIES[policy](**kwargs))  # type: ignore[arg-type]


def spec(policy: str, **kwargs: object) -> HostSpec:
    return HostSpec("doubles:host", {"policy": policy, **kwargs})


def start(mode: str, policy: str, **kwargs: object) -> ThreadInference | ProcessInference:
    """A started inference of ``mode`` ("thread" | "process") running a test policy; the
    worker finds this module through PYTHONPATH."""
    if mode == "thread":
        return ThreadInference(spec(policy, **kwargs)).start()
    path = os.pathsep.join(p for p in (TESTS_DIR, os.environ.get("PYTHONPATH", "")) if p)
    return ProcessInference(
        spec(policy, **kwargs),
        cpus=None,
        env={"PYTHONPATH": path},
        start_timeout_s=60.0,
        timeout_s=30.0,
    ).start()
