"""Where the policy runs: on a thread of the control process or in a worker process.

Both classes give the planner the same small interface (:class:`Inference`): ``reset`` an
episode, ``warm_up`` once, ``submit`` an observation, ``poll`` the results that arrived,
``wait`` for one. The planner validates every result and does all the scheduling, so the two
modes differ only in where :meth:`PolicyHost.infer` runs:

- :class:`ThreadInference` (``planner.mode = "thread"``): a thread of this process. Simple,
  but the policy's Python (and the renderer) share the GIL with the control thread: beside a
  torch forward pass the control loop waits for the interpreter (``vote-ctrl bench loop``).
- :class:`ProcessInference` (``planner.mode = "process"``, the default): a worker process
  (:mod:`vote_ctrl.runtime.worker`) over two pipes, explicit frames (:mod:`vote_ctrl.runtime.wire`),
  no pickle. The control thread shares neither the GIL nor (pinned) a core with inference.

Lifetime: one inference serves every episode of a command (load and warm-up are paid once).
If the worker dies, or a request outlives ``planner.stop_timeout_s`` at the end of an episode
(it is killed then), the next :meth:`ProcessInference.reset` starts a fresh worker (counted in
``restarts``); inside an episode the loop sees a stale policy and holds. A thread cannot be
killed: a hung :class:`ThreadInference` refuses the next episode with a clear error.
"""

from __future__ import annotations

import collections
import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from typing import Any, Literal, Protocol

from vote_ctrl.config import Config
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import Observation
from vote_ctrl.runtime.cpus import plan_cpus
from vote_ctrl.runtime.host import HostSpec, PolicyHost, describe_error, infer_result
from vote_ctrl.runtime.pipe import Channel, ChannelClosed
from vote_ctrl.runtime.wire import (
    Message,
    Result,
    WireError,
    encode,
    observation_message,
    result_from,
)

Mode = Literal["thread", "process"]


class PolicyStartError(VoteCtrlError):
    """The policy could not be started, reset or warmed up (the arm is never enabled)."""


class Inference(Protocol):
    """What the planner needs from where the policy runs (see the module docstring)."""

    mode: Mode
    chunk_size: int
    restarts: int

    def reset(self, episode: Mapping[str, Any]) -> None: ...

    def warm_up(self, obs: Observation) -> None: ...

    def submit(self, request_id: int, obs: Observation) -> None: ...

    def poll(self) -> list[Result]: ...

    def wait(self, request_id: int, timeout_s: float) -> Result | None: ...

    @property
    def alive(self) -> bool: ...

    def abandon(self, why: str) -> None: ...

    def info(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


# -- thread ------------------------------------------------------------------------------------


class ThreadInference:
    """The host on a daemon thread of this process (``planner.mode = "thread"``).

    The host is built, reset, warmed up and run on that one thread (a renderer's GL context is
    bound to the thread that created it). Of several waiting observations only the newest
    runs; the others are answered ``superseded``.

    Args:
        host: a built host, or a spec built on the thread.
        cpus: pin the thread to these CPUs (None: leave it).
        timeout_s: how long ``start``/``reset``/``warm_up`` wait for the thread (None: as
            long as it takes; :func:`start_inference` passes ``planner.start_timeout_s``).
    """

    mode: Mode = "thread"

    def __init__(
        self,
        host: PolicyHost | HostSpec,
        *,
        cpus: list[int] | None = None,
        timeout_s: float | None = None,
    ) -> None:
        self._source = host
        self.host: PolicyHost | None = None
        self.cpus = cpus
        self.timeout_s = timeout_s
        self.chunk_size = 0
        self.restarts = 0
        self._cv = threading.Condition()
        self._commands: collections.deque[tuple[Any, ...]] = collections.deque()
        self._results: list[Result] = []
        self._busy: int | None = None  # request id running
        self._broken = ""
        self._thread: threading.Thread | None = None
        self._ran_on: list[int] | None = None

    # life cycle -----------------------------------------------------------------------------
    def start(self) -> ThreadInference:
        if self._thread is not None:
            return self
        self._thread = threading.Thread(target=self._run, name="vote-ctrl-policy", daemon=True)
        self._thread.start()
        self._call("build", timeout_s=self.timeout_s)
        assert self.host is not None
        self.chunk_size = int(self.host.chunk_size)
        return self

    def close(self) -> None:
        with self._cv:
            self._commands.clear()
            self._commands.append(("close",))
            self._cv.notify_all()
        if self._thread is not None and not self._broken:
            self._thread.join(self.timeout_s if self.timeout_s is not None else 30.0)
        self._thread = None

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and not self._broken

    def abandon(self, why: str) -> None:
        """The running request will not be waited for; a thread cannot be stopped, so this
        inference refuses every later episode."""
        self._broken = why

    def info(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "cpus": self._ran_on,
            "restarts": self.restarts,
            "broken": self._broken or None,
        }

    # control-thread calls -------------------------------------------------------------------
    def _call(self, what: str, *args: Any, timeout_s: float | None) -> None:
        if self._broken:
            raise PolicyStartError(f"the policy thread is unusable: {self._broken}")
        done = threading.Event()
        box: list[str] = []
        with self._cv:
            self._commands.append((what, done, box, *args))
            self._cv.notify_all()
        if not done.wait(timeout_s):
            self._broken = f"{what} did not finish within {timeout_s} s"
            raise PolicyStartError(f"the policy thread: {self._broken}")
        if box and box[0]:
            raise PolicyStartError(f"policy {what} failed: {box[0]}")

    def reset(self, episode: Mapping[str, Any]) -> None:
        with self._cv:  # results of the previous episode are of no use now
            self._results.clear()
        self._call("reset", dict(episode), timeout_s=self.timeout_s)

    def warm_up(self, obs: Observation) -> None:
        self._call("warm", obs, timeout_s=self.timeout_s)

    def submit(self, request_id: int, obs: Observation) -> None:
        with self._cv:
            for i, cmd in enumerate(self._commands):
                if cmd[0] == "infer":  # latest wins: replace the waiting one
                    self._results.append(Result(cmd[1], "superseded"))
                    self._commands[i] = ("infer", request_id, obs)
                    break
            else:
                self._commands.append(("infer", request_id, obs))
            self._cv.notify_all()

    def poll(self) -> list[Result]:
        with self._cv:
            out, self._results = self._results, []
        return out

    def wait(self, request_id: int, timeout_s: float) -> Result | None:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                for i, r in enumerate(self._results):
                    if r.request_id == request_id:
                        return self._results.pop(i)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)

    # the thread -----------------------------------------------------------------------------
    def _run(self) -> None:
        if self.cpus and hasattr(os, "sched_setaffinity"):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, self.cpus)  # this thread only (Linux)
        if hasattr(os, "sched_getaffinity"):
            self._ran_on = sorted(os.sched_getaffinity(0))
        try:
            while True:
                with self._cv:
                    while not self._commands:
                        self._cv.wait()
                    cmd = self._commands.popleft()
                    if cmd[0] == "infer":
                        self._busy = cmd[1]
                if cmd[0] == "close":
                    return
                if cmd[0] == "infer":
                    res = self._infer(cmd[1], cmd[2])
                    with self._cv:
                        self._busy = None
                        self._results.append(res)
                        self._cv.notify_all()
                    continue
                what, done, box = cmd[0], cmd[1], cmd[2]
                try:
                    if what == "build":
                        src = self._source
                        self.host = src.build() if isinstance(src, HostSpec) else src
                    elif what == "reset":
                        assert self.host is not None
                        self.host.reset(cmd[3])
                    elif what == "warm":
                        assert self.host is not None
                        self.host.warm_up(cmd[3])
                    box.append("")
                except Exception as exc:
                    box.append(describe_error(exc))
                done.set()
        finally:
            if self.host is not None:
                with contextlib.suppress(Exception):  # clean-up never masks the outcome
                    self.host.close()

    def _infer(self, rid: int, obs: Observation) -> Result:
        assert self.host is not None
        return infer_result(self.host, rid, obs)


# -- process -----------------------------------------------------------------------------------


class ProcessInference:
    """The host in a worker process (``planner.mode = "process"``; see the module docstring).

    Args:
        spec: how the worker builds the host.
        cpus: pin the worker to these CPUs (None: leave it).
        start_timeout_s: the worker must be up, with the host built, within this (s).
        timeout_s: how long ``reset``/``warm_up`` wait for the worker (s).
        env: extra environment for the worker.
    """

    mode: Mode = "process"

    def __init__(
        self,
        spec: HostSpec,
        *,
        cpus: list[int] | None,
        start_timeout_s: float,
        timeout_s: float,
        env: Mapping[str, str] | None = None,
    ) -> None:
        self.spec = spec
        self.cpus = cpus
        self.start_timeout_s = start_timeout_s
        self.timeout_s = timeout_s
        self.env = dict(env or {})
        self.chunk_size = 0
        self.restarts = 0
        self.exits: list[str] = []
        """How each worker that went away ended (``exit code -9``, ...), oldest first."""
        self.pid: int | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._channel: Channel | None = None
        self._results: list[Result] = []
        self._ran_on: list[int] | None = None
        self._dead = ""

    # life cycle -----------------------------------------------------------------------------
    def start(self) -> ProcessInference:
        """Spawn the worker and wait until it has built the host (loaded the policy)."""
        if self._proc is not None:
            return self
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        if self.cpus:
            # Mesa's llvmpipe and OpenMP size their pools by the CPUs they see: keep them on
            # the worker's own (0 = llvmpipe renders on the calling thread).
            env.setdefault("LP_NUM_THREADS", str(len(self.cpus) if len(self.cpus) > 1 else 0))
            env.setdefault("OMP_NUM_THREADS", str(len(self.cpus)))
        env.update(self.env)
        try:
            self._proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "vote_ctrl.runtime.worker",
                    str(to_child_r),
                    str(from_child_w),
                ],
                pass_fds=(to_child_r, from_child_w),
                stdin=subprocess.DEVNULL,
                stdout=sys.__stderr__.fileno() if sys.__stderr__ else subprocess.DEVNULL,
                start_new_session=True,
                env=env,
                close_fds=True,
            )
        finally:
            os.close(to_child_r)
            os.close(from_child_w)
        self.pid = self._proc.pid
        self._channel = Channel(from_child_r, to_child_w)
        self._dead = ""
        try:
            self._channel.send(encode("setup", {"host": self.spec.to_json(), "cpus": self.cpus}))
            msg = self._await("ready", self.start_timeout_s, what="start")
        except PolicyStartError:
            self._kill()
            raise
        self.chunk_size = int(msg.fields["chunk_size"])
        self._ran_on = msg.fields.get("cpus")
        return self

    def _await(self, kind: str, timeout_s: float, *, what: str) -> Message:
        """The next ``kind`` message (results meanwhile are kept for poll)."""
        assert self._channel is not None
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise PolicyStartError(
                    f"policy worker: {what} did not finish within "
                    f"{timeout_s:g} s (planner.start_timeout_s)"
                )
            try:
                msg = self._channel.recv(min(left, 0.5))
            except (ChannelClosed, WireError) as exc:
                self._note_exit()
                raise PolicyStartError(
                    f"policy worker exited during {what} "
                    f"({self._dead or exc}); see its messages above"
                ) from None
            if msg is None:
                if self._proc is not None and self._proc.poll() is not None:
                    self._note_exit()
                    raise PolicyStartError(f"policy worker exited during {what} ({self._dead})")
                continue
            if msg.kind == "fatal":
                raise PolicyStartError(f"policy worker: {msg.fields.get('error')}")
            if msg.kind == "result":
                self._results.append(result_from(msg))
                continue
            if msg.kind != kind:
                raise PolicyStartError(f"policy worker answered {msg.kind!r} to {what}")
            return msg

    def _note_exit(self) -> None:
        if self._proc is None:
            return
        try:
            code = self._proc.wait(1.0)
        except subprocess.TimeoutExpired:
            code = None
        why = f"exit code {code}" if code is not None else "stopped answering"
        if code is not None and code < 0:
            why = f"killed by {signal.Signals(-code).name}"
        if not self._dead:
            self._dead = why
            self.exits.append(why)

    def _kill(self) -> None:
        proc, self._proc = self._proc, None
        if self._channel is not None:
            self._channel.close()
            self._channel = None
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(5.0)

    def close(self) -> None:
        """Ask the worker to exit; kill it if it does not within ``timeout_s`` (or 5 s)."""
        proc = self._proc
        if proc is None:
            return
        if self._channel is not None:
            with contextlib.suppress(ChannelClosed):
                self._channel.send(encode("stop"))
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(min(self.timeout_s, 5.0))
        self._kill()

    @property
    def alive(self) -> bool:
        return self._proc is not None and not self._dead and self._proc.poll() is None

    def abandon(self, why: str) -> None:
        """Kill the worker (a request outlived the episode); the next reset restarts it."""
        if self._proc is not None:
            self._dead = self._dead or f"killed: {why}"
            self.exits.append(self._dead)
        self._kill()

    def info(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "pid": self.pid,
            "cpus": self._ran_on,
            "restarts": self.restarts,
            "exits": list(self.exits),
        }

    # calls ----------------------------------------------------------------------------------
    def _ensure(self) -> None:
        if self._proc is not None and self.alive:
            return
        if self._proc is not None or self._dead:
            self._note_exit()
            self._kill()
            self.restarts += 1
        self.start()

    def _request(self, frame: bytes, reply: str, what: str) -> None:
        """Send ``frame``, wait for ``reply``; PolicyStartError if the worker is gone or the
        host's call failed."""
        assert self._channel is not None
        try:
            self._channel.send(frame)
        except ChannelClosed:
            self._note_exit()
            raise PolicyStartError(f"policy worker exited ({self._dead})") from None
        err = self._await(reply, self.timeout_s, what=what).fields.get("error")
        if err:
            raise PolicyStartError(f"policy {what} failed: {err}")

    def reset(self, episode: Mapping[str, Any]) -> None:
        """Start an episode; a worker that died (or was killed) is replaced first."""
        self._ensure()
        self._results.clear()
        self._request(encode("reset", {"episode": dict(episode)}), "reset_done", "reset")

    def warm_up(self, obs: Observation) -> None:
        self._request(observation_message(-1, obs, kind="warm"), "warm_done", "warm-up")

    def submit(self, request_id: int, obs: Observation) -> None:
        if self._channel is None or self._dead:
            self._results.append(
                Result(
                    request_id,
                    "error",
                    None,
                    f"policy worker is gone ({self._dead or 'not started'})",
                )
            )
            return
        try:
            self._channel.send(observation_message(request_id, obs))
        except ChannelClosed:
            self._note_exit()
            self._results.append(
                Result(request_id, "error", None, f"policy worker is gone ({self._dead})")
            )

    def _drain(self, msgs: list[Message]) -> None:
        for msg in msgs:
            if msg.kind == "result":
                self._results.append(result_from(msg))

    def poll(self) -> list[Result]:
        if self._channel is not None and not self._dead:
            try:
                self._drain(self._channel.poll())
            except (ChannelClosed, WireError):
                self._note_exit()
        out, self._results = self._results, []
        return out

    def wait(self, request_id: int, timeout_s: float) -> Result | None:
        deadline = time.monotonic() + timeout_s
        while True:
            for i, r in enumerate(self._results):
                if r.request_id == request_id:
                    return self._results.pop(i)
            left = deadline - time.monotonic()
            if left <= 0 or self._channel is None or self._dead:
                return None
            try:
                msg = self._channel.recv(left)
            except (ChannelClosed, WireError):
                self._note_exit()
                return None
            if msg is not None:
                self._drain([msg])


def start_inference(config: Config, host: HostSpec | PolicyHost) -> Inference:
    """Start the inference of ``[planner]``: ``mode = "process"`` spawns the worker (a host
    described by a :class:`HostSpec`); ``"thread"`` runs the host on a thread. Either is
    pinned as :func:`~vote_ctrl.runtime.cpus.plan_cpus` says. Raises PolicyStartError."""
    plan = plan_cpus(config)
    pl = config.planner
    if pl.mode == "process":
        if not isinstance(host, HostSpec):
            raise PolicyStartError(
                "a policy object built in this process cannot move to a worker: describe it "
                "with a HostSpec, or run it with --set planner.mode=thread"
            )
        return ProcessInference(
            host, cpus=plan.worker, start_timeout_s=pl.start_timeout_s, timeout_s=pl.start_timeout_s
        ).start()
    return ThreadInference(host, cpus=plan.worker, timeout_s=pl.start_timeout_s).start()
