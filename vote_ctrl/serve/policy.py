"""The policy behind ``vote-ctrl serve``: a VOTE checkpoint, its metadata, checked requests
and one inference at a time.

Both protocols (:mod:`~vote_ctrl.serve.openpi`, :mod:`~vote_ctrl.serve.openvla`) turn their
payload into a :class:`PolicyRequest` and call :meth:`ServedPolicy.infer`. What a peer sends
is checked before it reaches the model: images uint8 (or [0, 1] float) ``[H, W, 3]`` of at
most :data:`MAX_IMAGE_SIDE` px, resized with padding to the checkpoint's size; a state vector
of the checkpoint's length, finite; an instruction of at most :data:`MAX_INSTRUCTION` chars.
A bad field is a :class:`RequestError` naming it, answered as an error; the model never sees it.

**One inference at a time.** A request waits (in arrival order, FIFO) while another runs; at
most ``queue`` requests wait, a further one is refused at once (:class:`Busy`), and a waiting
one gives up after ``queue_timeout_s`` (also :class:`Busy`). A robot that waits behind a queue
gets stale chunks anyway: refusing early tells its client to try again.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from vote_ctrl import __version__
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import MAIN_CAMERA, WRIST_CAMERA, Observation
from vote_ctrl.policy.remote.images import ImageError, as_uint8_rgb, resize_with_pad
from vote_ctrl.policy.vote.meta import read_policy_info

MAX_IMAGE_SIDE = 2048
"""Largest image side accepted, px."""
MAX_INSTRUCTION = 1024
MAX_COMMITTED = 64
"""Committed actions a request may carry."""
COMMITTED_KEY = "vote_ctrl/committed"
"""The openpi observation key of the committed prefix (advertised in the metadata)."""
"""Longest instruction accepted, characters."""


class RequestError(VoteCtrlError):
    """A request the policy cannot answer (names the field and what is wrong)."""


class Busy(RequestError):
    """Refused: another inference runs and the queue is full (or the wait timed out)."""


@dataclass(frozen=True)
class PolicyRequest:
    """One observation from a peer (raw, unchecked): ``image`` and ``wrist`` arrays (any
    size; wrist None when not sent), ``state`` (joint positions, rad, then the gripper
    opening; None when not sent), ``instruction``."""

    image: object
    wrist: object = None
    state: object = None
    instruction: object = ""
    committed: object = None
    """The client's committed prefix (``[n, 7]``; None when not sent)."""


class _FifoGate:
    """A lock taken in arrival order, with a bounded queue (see the module docstring)."""

    def __init__(self, queue: int, timeout_s: float) -> None:
        self.queue = queue
        self.timeout_s = timeout_s
        self._cv = threading.Condition()
        self._busy = False
        self._waiting: collections.deque[object] = collections.deque()

    def acquire(self) -> None:
        with self._cv:
            if not self._busy and not self._waiting:
                self._busy = True
                return
            if len(self._waiting) >= self.queue:
                raise Busy(f"busy: an inference runs and {len(self._waiting)} requests wait")
            me = object()
            self._waiting.append(me)
            deadline = time.monotonic() + self.timeout_s
            while self._busy or self._waiting[0] is not me:
                left = deadline - time.monotonic()
                if left <= 0:
                    self._waiting.remove(me)
                    self._cv.notify_all()
                    raise Busy(f"busy: waited {self.timeout_s:g} s for the policy")
                self._cv.wait(left)
            self._waiting.popleft()
            self._busy = True

    def release(self) -> None:
        with self._cv:
            self._busy = False
            self._cv.notify_all()


@dataclass
class ServeStats:
    """Counters of a server (``/healthz`` shows them)."""

    requests: int = 0
    answered: int = 0
    rejected: int = 0
    busy: int = 0
    errors: int = 0
    unauthorized: int = 0


class ServedPolicy:
    """A checkpoint served to other stacks (see the module docstring).

    Args:
        checkpoint: a checkpoint directory (``vote-ctrl train``'s output).
        robot, task: what it was trained for (metadata only).
        num_threads: torch threads of the model.
        queue: requests that may wait for the policy; more are refused.
        queue_timeout_s: a waiting request gives up after this, s.
    """

    def __init__(
        self,
        checkpoint: str | Path,
        *,
        robot: str = "",
        task: str = "",
        num_threads: int = 1,
        queue: int = 4,
        queue_timeout_s: float = 10.0,
    ) -> None:
        from vote_ctrl.policy.vote.policy import VotePolicy

        self.path = Path(checkpoint)
        self.info = read_policy_info(self.path)
        self.policy = VotePolicy(self.path, num_threads=num_threads)
        self.robot = robot
        self.task = task
        self.stats = ServeStats()
        self._gate = _FifoGate(queue, queue_timeout_s)
        self._count_lock = threading.Lock()

    @property
    def chunk_size(self) -> int:
        return self.info.chunk_size

    def metadata(self) -> dict[str, Any]:
        """What a client needs to know (sent on connect, or at ``GET /metadata``)."""
        h, w = self.info.image_size
        cameras = [MAIN_CAMERA] + ([WRIST_CAMERA] if self.info.wrist_size else [])
        meta: dict[str, Any] = {
            "server": f"vote-ctrl {__version__}",
            "policy": self.path.name,
            "robot": self.robot,
            "task": self.task,
            "chunk_size": self.info.chunk_size,
            "action_horizon": self.info.chunk_size,
            "action_dim": 7,
            "action_convention": "bridge",
            "action_units": (
                "[dx, dy, dz, droll, dpitch, dyaw, gripper]: m and rad, deltas per step in the "
                "robot base frame; gripper absolute, 1 = open, 0 = closed"
            ),
            "image_size": [h, w],
            "cameras": cameras,
            "image_format": "uint8 [H, W, 3] RGB; other sizes are resized with padding",
            "state_dim": self.info.proprio_dim,
            "state": "joint positions (rad) then the gripper opening (1 = open)",
            "instruction_format": "the task in plain words, e.g. 'pick up the red cube'",
        }
        if self.info.wrist_size:
            meta["wrist_size"] = list(self.info.wrist_size)
        if self.info.max_delay:
            meta["committed_key"] = COMMITTED_KEY
            meta["max_delay"] = self.info.max_delay
            meta["committed"] = (
                "optional [n, 7] float: the actions already committed for the steps this "
                "inference overlaps (Bridge convention); the chunk continues them"
            )
        return meta

    def check(self, req: PolicyRequest) -> Observation:
        """The observation of ``req``; RequestError naming the first bad field."""
        h, w = self.info.image_size
        images = {MAIN_CAMERA: self._image(req.image, "image", h, w)}
        if self.info.wrist_size is not None:
            if req.wrist is None:
                raise RequestError("wrist image: this policy needs one and none was sent")
            wh, ww = self.info.wrist_size
            images[WRIST_CAMERA] = self._image(req.wrist, "wrist image", wh, ww)
        proprio = np.zeros(0)
        n = self.info.proprio_dim
        if n:
            if req.state is None:
                raise RequestError(f"state: this policy needs {n} values and none was sent")
            state = req.state
            if (
                not isinstance(state, np.ndarray)
                or state.dtype.kind not in "iuf"
                or state.shape != (n,)
            ):
                got = (
                    f"{state.dtype} {list(state.shape)}"
                    if isinstance(state, np.ndarray)
                    else type(state).__name__
                )
                raise RequestError(f"state: expected {n} numbers (float [{n}]), got {got}")
            proprio = state.astype(np.float64)
            if not np.isfinite(proprio).all():
                raise RequestError("state: non-finite values")
        text = req.instruction
        if not isinstance(text, str):
            raise RequestError(f"instruction: expected a string, got {type(text).__name__}")
        if len(text) > MAX_INSTRUCTION:
            raise RequestError(f"instruction: {len(text)} chars, at most {MAX_INSTRUCTION}")
        committed = np.zeros((0, 0))
        if req.committed is not None and self.info.max_delay:
            c = req.committed
            if (
                not isinstance(c, np.ndarray)
                or c.dtype.kind != "f"
                or c.ndim != 2
                or c.shape[1] != 7
                or c.shape[0] > MAX_COMMITTED
                or not np.isfinite(c).all()
            ):
                got = (
                    f"{c.dtype} {list(c.shape)}" if isinstance(c, np.ndarray) else type(c).__name__
                )
                raise RequestError(
                    f"committed: expected finite float [n <= {MAX_COMMITTED}, 7], got {got}"
                )
            committed = c.astype(np.float64)
        return Observation(
            0, 0.0, instruction=text, images=images, proprio=proprio, committed=committed
        )

    @staticmethod
    def _image(raw: object, what: str, h: int, w: int) -> npt.NDArray[np.uint8]:
        if raw is None:
            raise RequestError(f"{what}: missing")
        if isinstance(raw, np.ndarray) and raw.ndim == 3 and max(raw.shape[:2]) > MAX_IMAGE_SIDE:
            raise RequestError(
                f"{what}: {raw.shape[1]}x{raw.shape[0]} px, at most {MAX_IMAGE_SIDE} a side"
            )
        try:
            img = as_uint8_rgb(raw, what)
        except ImageError as exc:
            raise RequestError(str(exc)) from None
        return resize_with_pad(img, h, w)

    def count(self, name: str) -> None:
        with self._count_lock:
            setattr(self.stats, name, getattr(self.stats, name) + 1)

    def infer(self, req: PolicyRequest) -> tuple[npt.NDArray[np.float32], float]:
        """The chunk ``[chunk_size, 7]`` (float32, Bridge convention) for ``req`` and the
        model's time, s. RequestError (bad field, busy) before the model runs."""
        self.count("requests")
        try:
            obs = self.check(req)
        except RequestError:
            self.count("rejected")
            raise
        try:
            self._gate.acquire()
        except Busy:
            self.count("busy")
            raise
        try:
            t0 = time.perf_counter()
            actions = self.policy.predict(obs)
            dt = time.perf_counter() - t0
        except Exception:
            self.count("errors")
            raise
        finally:
            self._gate.release()
        self.count("answered")
        return np.ascontiguousarray(actions, dtype=np.float32), dt

    def warm_up(self) -> None:
        """Pay the model's first-call costs on a blank observation."""
        h, w = self.info.image_size
        blank = np.zeros((h, w, 3), np.uint8)
        wrist = np.zeros((*self.info.wrist_size, 3), np.uint8) if self.info.wrist_size else None
        state = np.zeros(self.info.proprio_dim, np.float32) if self.info.proprio_dim else None
        self.policy.warm_up(self.check(PolicyRequest(blank, wrist, state, "warm up")))
