"""A policy on another machine as a :class:`~vote_ctrl.policy.base.Policy`.

:class:`RemotePolicy` does what both protocols share: it connects (and reads what the server
says of itself), prepares the observation (images resized with padding to the server's size,
the state vector, the instruction), sends it through a :class:`Transport` with a deadline,
maps the answer onto the robot's actions (:class:`~vote_ctrl.policy.remote.action_map.ActionMap`)
and keeps the server's own timing. It runs where the policy runs (the worker process, or the
planner thread), so a slow network is a slow policy: the control loop keeps its rate, votes
over what it has, and the planner drops an answer whose actions are all past (stale).

Failures never raise past one request: a refused connection, a deadline, a server error or a
malformed answer fails that request (the planner counts it and the arm holds on what it has),
the connection is dropped, and the next request reconnects after a backoff (``backoff_s``,
doubling up to ``max_backoff_s``). Nothing received is ever unpickled.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol
from urllib.parse import urlsplit

import numpy as np
import numpy.typing as npt

from vote_ctrl.chunks import ChunkRejected
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import MAIN_CAMERA, WRIST_CAMERA, Observation
from vote_ctrl.policy.remote.action_map import ActionMap
from vote_ctrl.policy.remote.images import as_uint8_rgb, resize_with_pad
from vote_ctrl.policy.remote.settings import RemoteConfig

log = logging.getLogger(__name__)

SCHEMES = ("ws://", "wss://", "http://", "https://")


class RemoteError(VoteCtrlError):
    """A remote policy request that failed (connection, deadline, server error, bad answer)."""


class RemoteTimeout(RemoteError):
    """No answer (or no connection) within the deadline."""


def is_remote(choice: str) -> bool:
    """Whether a ``--policy`` value names a server (``ws://``, ``http://``, ...)."""
    return choice.startswith(SCHEMES)


@dataclass(frozen=True)
class Endpoint:
    """A parsed server address: ``scheme`` (ws, wss, http, https), ``host``, ``port``,
    ``path`` (``/act`` for OpenVLA, usually ``/`` for openpi)."""

    scheme: str
    host: str
    port: int
    path: str

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}{self.path}"

    @property
    def protocol(self) -> str:
        """``openpi`` (websocket) or ``openvla`` (HTTP)."""
        return "openpi" if self.scheme in ("ws", "wss") else "openvla"


def parse_endpoint(text: str) -> Endpoint:
    """The :class:`Endpoint` of ``ws://HOST:PORT[/PATH]`` or ``http://HOST:PORT/PATH``;
    RemoteError naming what is wrong (default ports: 8000, as openpi and OpenVLA use)."""
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError as exc:
        raise RemoteError(f"--policy {text!r}: {exc}") from None
    if parts.scheme not in ("ws", "wss", "http", "https") or not parts.hostname:
        raise RemoteError(f"--policy {text!r}: expected ws://HOST:PORT or http://HOST:PORT/act")
    if parts.username or parts.password or parts.query or parts.fragment:
        raise RemoteError(
            f"--policy {text!r}: no user, query or fragment (a token goes in the environment "
            "variable named by remote.token_env)"
        )
    path = parts.path or "/"
    if parts.scheme in ("http", "https") and path == "/":
        path = "/act"
    return Endpoint(parts.scheme, parts.hostname, port or 8000, path)


def token_from_env(remote: RemoteConfig, env: Mapping[str, str] | None = None) -> str:
    """The bearer token (``remote.token_env``'s value; empty: none)."""
    if not remote.token_env:
        return ""
    return (os.environ if env is None else env).get(remote.token_env, "").strip()


@dataclass(frozen=True)
class RemoteObservation:
    """What goes to the server: ``image`` (uint8 ``[H, W, 3]``, at the server's size),
    ``wrist`` (the same, or None), ``state`` (float64: joint positions, rad, then the gripper
    opening; the server normalizes), ``instruction``."""

    image: npt.NDArray[np.uint8]
    wrist: npt.NDArray[np.uint8] | None
    state: npt.NDArray[np.float64]
    instruction: str
    committed: npt.NDArray[np.float64] | None = None
    """The actions already committed for the steps the inference overlaps (``[n, 7]``, Bridge
    convention), sent only to a server whose metadata names a ``committed_key``."""


@dataclass(frozen=True)
class Answer:
    """One answer: the server's ``actions`` (as received; :class:`ActionMap` reads them),
    the server's own inference time (s; NaN when it does not say), bytes each way."""

    actions: np.ndarray
    server_infer_s: float = math.nan
    bytes_sent: int = 0
    bytes_received: int = 0


class Transport(Protocol):
    """One protocol's wire (:mod:`~vote_ctrl.policy.remote.openpi`,
    :mod:`~vote_ctrl.policy.remote.openvla`). Every failure is a :class:`RemoteError`."""

    endpoint: Endpoint

    def connect(self, timeout_s: float) -> dict[str, Any]:
        """Open the connection; the server's metadata (``{}`` when it sends none)."""
        ...

    def request(self, obs: RemoteObservation, timeout_s: float) -> Answer:
        """Send one observation and wait up to ``timeout_s`` for its answer."""
        ...

    def close(self) -> None: ...


@dataclass
class RemoteStats:
    """Counters of one remote policy (its ``info()``)."""

    requests: int = 0
    answers: int = 0
    failures: int = 0
    connects: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    last_error: str = ""
    failure_kinds: dict[str, int] = field(default_factory=dict)


def _int_pair(value: Any, what: str) -> tuple[int, int]:
    if (
        isinstance(value, list | tuple)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and 8 <= v <= 1024 for v in value)
    ):
        return int(value[0]), int(value[1])
    raise RemoteError(f"server metadata: {what} must be [height, width] in 8..1024, got {value!r}")


@dataclass(frozen=True)
class ServerInfo:
    """What the policy side needs of a server, from its metadata and ``[remote]``.

    ``chunk_size``: actions per answer used; ``image_size``/``wrist_size``: ``(height, width)``
    of what is sent (wrist None: no wrist image); ``metadata``: what the server said."""

    chunk_size: int
    image_size: tuple[int, int]
    wrist_size: tuple[int, int] | None
    metadata: dict[str, Any]
    committed_key: str | None = None
    """The observation key under which the server takes the committed prefix (vote-ctrl's
    server for a prefix-conditioned policy says so in its metadata); None: not sent."""


def server_info(metadata: Mapping[str, Any], remote: RemoteConfig, protocol: str) -> ServerInfo:
    """Read ``metadata`` (untrusted: every value is checked) against ``remote``. Keys read:
    ``chunk_size`` (or openpi's ``action_horizon``), ``image_size`` ``[h, w]``, ``cameras``
    (a list; ``"wrist"`` in it: a wrist image is wanted). ``remote.chunk_size`` wins; without
    either the chunk size is 0, learned from the first answer (openpi's own server sends the
    train config's metadata, usually without one; for openvla: 1)."""
    meta = dict(metadata)
    chunk = remote.chunk_size
    if chunk == 0:
        raw = meta.get("chunk_size", meta.get("action_horizon"))
        if raw is None and protocol == "openvla" and remote.variant == "openvla":
            raw = 1
        if raw is None:  # learned from the first answer (taken before the arm is enabled)
            raw = 0
        elif isinstance(raw, bool) or not isinstance(raw, int) or not 1 <= raw <= 256:
            raise RemoteError(f"server metadata: chunk_size must be an int in 1..256, got {raw!r}")
        chunk = int(raw) - remote.action_skip if raw else 0
        if raw and chunk < 1:
            raise RemoteError(
                f"remote.action_skip = {remote.action_skip} leaves nothing of the server's "
                f"{raw} actions"
            )
    size = (remote.image_height, remote.image_width)
    if "image_size" in meta:
        size = _int_pair(meta["image_size"], "image_size")
    cameras = meta.get("cameras")
    if cameras is not None:
        if not isinstance(cameras, list) or not all(isinstance(c, str) for c in cameras):
            raise RemoteError(f"server metadata: cameras must be a list of names, got {cameras!r}")
        wrist = WRIST_CAMERA in cameras
    elif protocol == "openpi":
        wrist = bool(remote.wrist_image_key)
    else:
        wrist = remote.variant == "oft"
    wrist_size = _int_pair(meta["wrist_size"], "wrist_size") if "wrist_size" in meta else size
    key = meta.get("committed_key")
    if key is not None and (not isinstance(key, str) or not 1 <= len(key) <= 64):
        raise RemoteError(f"server metadata: committed_key must be a short string, got {key!r}")
    return ServerInfo(chunk, size, wrist_size if wrist else None, meta, key)


class RemotePolicy:
    """A :class:`~vote_ctrl.policy.base.Policy` whose ``predict`` is a request to a server.

    Connects at construction (a server that cannot be reached, or says nothing usable, is an
    error before anything moves). ``chunk_size``, ``image_size`` and ``wrist_size`` come from
    :func:`server_info`. After each :meth:`predict`, :attr:`server_infer_s` is the server's own
    inference time (s; NaN when it does not report one).

    Args:
        transport: the protocol's wire (not yet connected).
        remote: ``[remote]``.
        tool_rotation: for ``remote.frame = "tool"``: the tool's 3x3 orientation in the base
            frame for an observation's proprio vector (None otherwise).
    """

    def __init__(
        self,
        transport: Transport,
        remote: RemoteConfig,
        *,
        tool_rotation: Any = None,
    ) -> None:
        self.transport = transport
        self.remote = remote
        self.endpoint = transport.endpoint
        self.stats = RemoteStats()
        self.server_infer_s = math.nan
        self._tool_rotation = tool_rotation
        if remote.frame == "tool" and tool_rotation is None:
            raise RemoteError("remote.frame = 'tool' needs the robot's kinematics")
        self._connected = False
        self._backoff_s = remote.backoff_s
        self._next_try = 0.0
        metadata = self._connect()
        self.info_ = server_info(metadata, remote, self.endpoint.protocol)
        self.chunk_size = self.info_.chunk_size
        self.learns_chunk_size = self.chunk_size == 0
        """The server said no chunk size: the first answer's length is it, and a later
        answer of another length is rejected (``shape``, counted)."""
        self.image_size = self.info_.image_size
        self.wrist_size = self.info_.wrist_size
        self.map = ActionMap.from_config(remote, max(self.chunk_size, 1))
        conv = metadata.get("action_convention")
        if isinstance(conv, str) and conv != "bridge" and remote.gripper == "bridge":
            log.warning(
                "remote policy %s says its actions are %r; [remote] maps them as Bridge "
                "actions (set remote.action_* / remote.gripper if they differ)",
                self.endpoint.url,
                conv,
            )

    # -- connection ----------------------------------------------------------------------------
    def _connect(self) -> dict[str, Any]:
        self.stats.connects += 1
        metadata = self.transport.connect(self.remote.connect_timeout_s)
        self._connected = True
        self._backoff_s = self.remote.backoff_s
        return metadata

    def _fail(self, kind: str, exc: RemoteError) -> RemoteError:
        """Count ``exc``, drop the connection, schedule the next attempt; ``exc`` to raise."""
        message = str(exc)
        self.stats.failures += 1
        self.stats.failure_kinds[kind] = self.stats.failure_kinds.get(kind, 0) + 1
        self.stats.last_error = message
        self.transport.close()
        self._connected = False
        self._next_try = time.monotonic() + self._backoff_s
        self._backoff_s = min(2.0 * self._backoff_s, self.remote.max_backoff_s)
        return exc

    def _ensure_connected(self) -> None:
        if self._connected:
            return
        wait = self._next_try - time.monotonic()
        if wait > 0:
            raise RemoteError(
                f"{self.endpoint.url}: not connected ({self.stats.last_error}); "
                f"next attempt in {wait:.2f} s"
            )
        try:
            self._connect()
        except RemoteError as exc:
            raise self._fail("connect", exc) from None

    # -- Policy --------------------------------------------------------------------------------
    def prepare(self, obs: Observation) -> RemoteObservation:
        """The payload of ``obs``: images resized with padding, state, instruction."""
        h, w = self.image_size
        image = obs.images.get(MAIN_CAMERA)
        if image is None:
            raise RemoteError("the observation has no main camera image")
        main = resize_with_pad(as_uint8_rgb(image, "main image"), h, w)
        wrist = None
        if self.wrist_size is not None:
            raw = obs.images.get(WRIST_CAMERA)
            if raw is None:
                raise RemoteError("the server wants a wrist image and the observation has none")
            wh, ww = self.wrist_size
            wrist = resize_with_pad(as_uint8_rgb(raw, "wrist image"), wh, ww)
        state = np.asarray(obs.proprio, dtype=np.float64)
        committed = None
        if self.info_.committed_key is not None and obs.committed.size:
            committed = np.asarray(obs.committed, dtype=np.float64)
        return RemoteObservation(main, wrist, state, obs.instruction, committed)

    def predict(self, obs: Observation) -> np.ndarray:
        """One chunk ``[chunk_size, 7]`` from the server (Bridge convention; see the module
        docstring for failures). A malformed answer raises ChunkRejected (counted invalid)."""
        self.server_infer_s = math.nan
        payload = self.prepare(obs)
        self._ensure_connected()
        self.stats.requests += 1
        try:
            answer = self.transport.request(payload, self.remote.request_timeout_s)
        except RemoteError as exc:
            kind = "timeout" if isinstance(exc, RemoteTimeout) else "request"
            raise self._fail(kind, exc) from None
        self._backoff_s = self.remote.backoff_s
        self.stats.answers += 1
        self.stats.bytes_sent += answer.bytes_sent
        self.stats.bytes_received += answer.bytes_received
        self.server_infer_s = answer.server_infer_s
        rot = None
        if self._tool_rotation is not None and self.remote.frame == "tool":
            rot = self._tool_rotation(payload.state)
        if self.chunk_size == 0:
            self._learn_chunk_size(answer.actions)
        return self.map(answer.actions, rot)

    def _learn_chunk_size(self, actions: object) -> None:
        """The chunk size from the first answer ``[N, D]`` (less ``remote.action_skip``);
        from then on every answer must have that length."""
        rows = actions.shape[0] if isinstance(actions, np.ndarray) and actions.ndim == 2 else 1
        n = rows - self.remote.action_skip
        if n < 1:
            raise ChunkRejected(
                "shape",
                f"server actions: {rows} actions leave none after remote.action_skip = "
                f"{self.remote.action_skip}",
            )
        self.chunk_size = n
        self.map = dataclasses.replace(ActionMap.from_config(self.remote, n), exact=True)
        log.info("remote policy %s: %d actions per chunk (its first answer)", self.endpoint.url, n)

    def reset(self, seed: int = 0) -> None:
        """Nothing to reset on the client; a dropped connection is retried at once."""
        self._next_try = 0.0

    def info(self) -> dict[str, Any]:
        s = self.stats
        return {
            "endpoint": self.endpoint.url,
            "protocol": self.endpoint.protocol,
            "chunk_size": self.chunk_size,
            "image_size": list(self.image_size),
            "wrist_size": list(self.wrist_size) if self.wrist_size else None,
            "requests": s.requests,
            "answers": s.answers,
            "failures": dict(s.failure_kinds),
            "connects": s.connects,
            "bytes_sent": s.bytes_sent,
            "bytes_received": s.bytes_received,
            "last_error": s.last_error or None,
        }

    def close(self) -> None:
        self.transport.close()
        self._connected = False
