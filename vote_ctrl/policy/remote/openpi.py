"""The openpi wire: websocket + msgpack (docs/remote-protocols.md, 'openpi').

On connect the server sends one msgpack message, its metadata (a map, maybe empty). Then,
strictly in turn: the client sends an observation map, the server answers an action map
``{"actions": [H, D], "server_timing": {"infer_ms": ...}, ...}``. A text frame is the server's
error (openpi servers send their traceback that way, then close with 1011).

Observation keys are ``[remote]``'s (LIBERO's names by default): ``image_key`` and
``wrist_image_key`` (uint8 ``[H, W, 3]``), ``state_key`` (float32 vector: the joints, rad,
and the gripper opening; with ``gripper_state_key`` the joints alone and the gripper under that
key, ``[1]``, in the server's gripper convention), ``prompt_key``.

Because the exchange is strictly alternating, a request that misses its deadline leaves the
connection unusable (its answer could arrive as the answer to the next one): the connection is
closed and the next request opens a new one (:class:`~vote_ctrl.policy.remote.client.RemotePolicy`
does, after its backoff).
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np
import websockets.exceptions
import websockets.sync.client

from vote_ctrl.policy.remote.action_map import from_open_fraction
from vote_ctrl.policy.remote.client import (
    Answer,
    Endpoint,
    RemoteError,
    RemoteObservation,
    RemoteTimeout,
)
from vote_ctrl.policy.remote.msgpack_arrays import PayloadError, packb, unpackb
from vote_ctrl.policy.remote.settings import RemoteConfig


def _closed(exc: websockets.exceptions.ConnectionClosed) -> str:
    if exc.sent is not None and exc.sent.code == 1009:  # we refused a message over max_size
        return "the answer was larger than remote.max_response_bytes (closed unread)"
    frame = exc.rcvd
    if frame is None:
        return "the connection was closed without a close frame"
    reason = f": {frame.reason}" if frame.reason else ""
    if frame.code == 1009:
        return "the answer was larger than remote.max_response_bytes (close 1009)"
    return f"the server closed the connection (code {frame.code}{reason})"


def _server_error(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1][:300] if lines else "(empty)"


class OpenpiTransport:
    """One websocket connection to an openpi policy server (see the module docstring).

    Args:
        endpoint: ``ws://HOST:PORT[/PATH]``.
        remote: ``[remote]`` (observation keys, response size limit).
        token: bearer token sent as ``Authorization: Bearer ...`` (empty: none).
    """

    def __init__(self, endpoint: Endpoint, remote: RemoteConfig, token: str = "") -> None:
        self.endpoint = endpoint
        self.remote = remote
        self.token = token
        self.committed_key: str | None = None
        """Where the server takes the committed prefix (its metadata's ``committed_key``)."""
        self._ws: websockets.sync.client.ClientConnection | None = None

    def connect(self, timeout_s: float) -> dict[str, Any]:
        self.close()
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        url = self.endpoint.url
        try:
            ws = websockets.sync.client.connect(
                url,
                open_timeout=timeout_s,
                close_timeout=1.0,
                compression=None,
                max_size=self.remote.max_response_bytes,
                additional_headers=headers,
                proxy=None,
                ping_interval=None,
            )
            ws.__enter__()  # the context-manager form (websockets >= 16 warns otherwise)
        except TimeoutError:
            raise RemoteTimeout(f"{url}: no connection within {timeout_s:g} s") from None
        except websockets.exceptions.InvalidStatus as exc:
            status = exc.response.status_code
            why = " (wrong or missing token: remote.token_env)" if status in (401, 403) else ""
            raise RemoteError(
                f"{url}: the server refused the connection: HTTP {status}{why}"
            ) from None
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            raise RemoteError(f"{url}: cannot connect: {exc}") from None
        self._ws = ws
        try:
            first = ws.recv(timeout=timeout_s)
        except TimeoutError:
            self.close()
            raise RemoteTimeout(
                f"{url}: no metadata within {timeout_s:g} s of connecting"
            ) from None
        except websockets.exceptions.ConnectionClosed as exc:
            self.close()
            raise RemoteError(f"{url}: before its metadata, {_closed(exc)}") from None
        if isinstance(first, str):
            self.close()
            raise RemoteError(
                f"{url}: the server sent an error instead of its metadata: {_server_error(first)}"
            )
        try:
            meta = unpackb(first, max_bytes=self.remote.max_response_bytes)
        except PayloadError as exc:
            self.close()
            raise RemoteError(f"{url}: bad metadata: {exc}") from None
        if not isinstance(meta, dict) or not all(isinstance(k, str) for k in meta):
            self.close()
            raise RemoteError(f"{url}: metadata must be a map with string keys")
        key = meta.get("committed_key")
        self.committed_key = key if isinstance(key, str) and key else None
        return meta

    def request(self, obs: RemoteObservation, timeout_s: float) -> Answer:
        ws = self._ws
        if ws is None:
            raise RemoteError(f"{self.endpoint.url}: not connected")
        r = self.remote
        payload: dict[str, Any] = {r.image_key: obs.image, r.prompt_key: obs.instruction}
        if obs.wrist is not None and r.wrist_image_key:
            payload[r.wrist_image_key] = obs.wrist
        if r.gripper_state_key:  # DROID's form: the joints, and the gripper on its own
            g = from_open_fraction(r.gripper, obs.state[-1:])
            payload[r.gripper_state_key] = g.astype(np.float32)
            if r.state_key:
                payload[r.state_key] = obs.state[:-1].astype(np.float32)
        elif r.state_key:
            payload[r.state_key] = obs.state.astype(np.float32)
        if obs.committed is not None and self.committed_key:
            payload[self.committed_key] = obs.committed.astype(np.float32)
        data = packb(payload)
        url = self.endpoint.url
        try:
            ws.send(data)
            reply = ws.recv(timeout=timeout_s)
        except TimeoutError:
            raise RemoteTimeout(f"{url}: no answer within {timeout_s:g} s") from None
        except websockets.exceptions.ConnectionClosed as exc:
            raise RemoteError(f"{url}: {_closed(exc)}") from None
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            raise RemoteError(f"{url}: {exc}") from None
        if isinstance(reply, str):
            raise RemoteError(f"{url}: server error: {_server_error(reply)}")
        try:
            msg = unpackb(reply, max_bytes=r.max_response_bytes)
        except PayloadError as exc:
            raise RemoteError(f"{url}: bad answer: {exc}") from None
        if not isinstance(msg, dict) or "actions" not in msg:
            got = sorted(map(str, msg))[:8] if isinstance(msg, dict) else type(msg).__name__
            raise RemoteError(f"{url}: the answer has no 'actions' (got {got})")
        actions = msg["actions"]
        if not isinstance(actions, np.ndarray):
            raise RemoteError(f"{url}: 'actions' must be an array, got {type(actions).__name__}")
        return Answer(actions, _infer_s(msg.get("server_timing")), len(data), len(reply))

    def close(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            with contextlib.suppress(Exception):  # a broken connection closes quietly
                ws.close()


def _infer_s(timing: Any) -> float:
    """``server_timing["infer_ms"]`` in seconds (NaN when absent or not a finite number)."""
    if isinstance(timing, dict):
        ms = timing.get("infer_ms")
        if isinstance(ms, int | float) and not isinstance(ms, bool) and math.isfinite(ms):
            return max(0.0, float(ms)) / 1e3
    return math.nan
