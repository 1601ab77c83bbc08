"""``vote-ctrl serve --protocol openpi``: the openpi websocket server
(docs/remote-protocols.md, 'openpi').

Per connection: the metadata (:meth:`~vote_ctrl.serve.policy.ServedPolicy.metadata` plus the
observation keys read) as one msgpack message, then in turn an observation map in, an action
map out: ``{"actions": float32 [chunk, 7], "server_timing": {"infer_ms", "prev_total_ms"}}``.

Differences from openpi's own server, on purpose: it binds loopback unless told otherwise; a
message is at most ``max_request_bytes`` (openpi sets no limit); the handshake may require a
token (refused with HTTP 401 before any message is read); at most ``max_connections`` at once
(HTTP 503 beyond); an idle connection is closed after ``idle_timeout_s``. A bad request (not
msgpack, a wrong dtype or shape, a missing key) is answered with a text frame naming what was
wrong and the connection is closed with code 1007; a busy policy with 1013 (try again); a
failure of the model with 1011 (as openpi does). The server itself stays up for the next
client. ``GET /healthz`` answers ``OK``.
"""

from __future__ import annotations

import contextlib
import http
import logging
import math
import threading
import time
from typing import Any

import websockets.exceptions
import websockets.sync.server as ws_server
from websockets.http11 import Request, Response

from vote_ctrl.policy.remote.msgpack_arrays import PayloadError, packb, unpackb
from vote_ctrl.policy.remote.settings import RemoteConfig
from vote_ctrl.serve.access import token_ok
from vote_ctrl.serve.policy import (
    COMMITTED_KEY,
    Busy,
    PolicyRequest,
    RequestError,
    ServedPolicy,
)

log = logging.getLogger(__name__)

CLOSE_INVALID = 1007
CLOSE_INTERNAL = 1011
CLOSE_TRY_AGAIN = 1013


class OpenpiServer:
    """The websocket server of :class:`~vote_ctrl.serve.policy.ServedPolicy` (see the module
    docstring). ``start()`` serves on a thread; ``serve_forever()`` on the caller's.

    Args:
        policy: the served policy.
        host, port: bind address (port 0: any free port; see :attr:`port`).
        token: required bearer token (empty: none).
        keys: ``[remote]``: the observation keys read (LIBERO's names by default).
        max_request_bytes: largest message accepted (larger: closed with 1009).
        max_connections: connections served at once.
        idle_timeout_s: a connection silent this long is closed, s.
    """

    def __init__(
        self,
        policy: ServedPolicy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        token: str = "",
        keys: RemoteConfig | None = None,
        max_request_bytes: int = 16 << 20,
        max_connections: int = 8,
        idle_timeout_s: float = 60.0,
    ) -> None:
        self.policy = policy
        self.keys = keys or RemoteConfig()
        self.token = token
        self.max_request_bytes = max_request_bytes
        self.max_connections = max_connections
        self.idle_timeout_s = idle_timeout_s
        self._open = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        try:
            self._server = ws_server.serve(
                self._handle,
                host,
                port,
                compression=None,
                max_size=max_request_bytes,
                process_request=self._process_request,
                open_timeout=10.0,
                close_timeout=2.0,
                ping_interval=None,
            )
        except OSError as exc:
            raise RequestError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None

    @property
    def port(self) -> int:
        return int(self._server.socket.getsockname()[1])

    def metadata(self) -> dict[str, Any]:
        k = self.keys
        return self.policy.metadata() | {
            "protocol": "openpi",
            "observation_keys": {
                "image": k.image_key,
                "wrist_image": k.wrist_image_key,
                "state": k.state_key,
                "prompt": k.prompt_key,
            },
        }

    # -- life cycle ----------------------------------------------------------------------------
    def start(self) -> OpenpiServer:
        self._thread = threading.Thread(
            target=self._server.serve_forever, name="vote-ctrl-serve-openpi", daemon=True
        )
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def shutdown(self) -> None:
        """Stop accepting, close every connection, return when the server thread ended."""
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join(5.0)

    def __enter__(self) -> OpenpiServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # -- handshake -----------------------------------------------------------------------------
    def _process_request(
        self, conn: ws_server.ServerConnection, request: Request
    ) -> Response | None:
        if request.path == "/healthz":
            return conn.respond(http.HTTPStatus.OK, "OK\n")
        if not token_ok(request.headers.get("Authorization"), self.token):
            self.policy.count("unauthorized")
            log.warning("serve: refused a connection without the right token")
            return conn.respond(http.HTTPStatus.UNAUTHORIZED, "unauthorized: wrong or no token\n")
        with self._lock:
            if self._open >= self.max_connections:
                return conn.respond(
                    http.HTTPStatus.SERVICE_UNAVAILABLE,
                    f"busy: {self._open} connections (at most {self.max_connections})\n",
                )
            self._open += 1
        return None

    # -- one connection ------------------------------------------------------------------------
    def _handle(self, ws: ws_server.ServerConnection) -> None:
        try:
            self._serve(ws)
        except websockets.exceptions.ConnectionClosed:
            pass
        finally:
            with self._lock:
                self._open -= 1

    def _refuse(self, ws: ws_server.ServerConnection, code: int, text: str) -> None:
        log.warning("serve: %s", text)
        with contextlib.suppress(websockets.exceptions.ConnectionClosed):
            ws.send(text)
        ws.close(code, text[:120])

    def _serve(self, ws: ws_server.ServerConnection) -> None:
        ws.send(packb(self.metadata()))
        prev_total_ms = math.nan
        k = self.keys
        while True:
            try:
                data = ws.recv(timeout=self.idle_timeout_s)
            except TimeoutError:
                ws.close(1000, f"idle for {self.idle_timeout_s:g} s")
                return
            t0 = time.perf_counter()
            if isinstance(data, str):
                self._refuse(ws, CLOSE_INVALID, "error: expected a binary msgpack message")
                return
            try:
                obs = unpackb(data, max_bytes=self.max_request_bytes)
            except PayloadError as exc:
                self.policy.count("rejected")
                self._refuse(ws, CLOSE_INVALID, f"error: bad request: {exc}")
                return
            if not isinstance(obs, dict):
                self.policy.count("rejected")
                self._refuse(ws, CLOSE_INVALID, "error: bad request: expected a map")
                return
            req = PolicyRequest(
                image=obs.get(k.image_key),
                wrist=obs.get(k.wrist_image_key) if k.wrist_image_key else None,
                state=obs.get(k.state_key) if k.state_key else None,
                instruction=obs.get(k.prompt_key, ""),
                committed=obs.get(COMMITTED_KEY),
            )
            try:
                actions, infer_s = self.policy.infer(req)
            except Busy as exc:
                self._refuse(ws, CLOSE_TRY_AGAIN, f"error: {exc}")
                return
            except RequestError as exc:
                self._refuse(ws, CLOSE_INVALID, f"error: bad request: {exc}")
                return
            except Exception as exc:  # the model failed: tell the client, stay up
                log.exception("serve: the policy failed")
                self._refuse(ws, CLOSE_INTERNAL, f"error: the policy failed: {exc}")
                return
            timing: dict[str, float] = {"infer_ms": infer_s * 1e3}
            if math.isfinite(prev_total_ms):
                timing["prev_total_ms"] = prev_total_ms
            ws.send(packb({"actions": actions, "server_timing": timing}))
            prev_total_ms = (time.perf_counter() - t0) * 1e3
