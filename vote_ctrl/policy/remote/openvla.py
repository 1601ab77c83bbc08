"""The OpenVLA wire: HTTP ``POST /act`` with json-numpy bodies (docs/remote-protocols.md,
'OpenVLA').

Each request is one POST of a JSON object, arrays in json-numpy form
(:mod:`~vote_ctrl.policy.remote.json_arrays`), to the endpoint's path (``/act``):

- ``remote.variant = "openvla"`` (OpenVLA's ``deploy.py``): ``{"image": uint8 [H, W, 3],
  "instruction": str}``, plus ``"unnorm_key"`` when ``remote.unnorm_key`` is set. Two keys of
  vote-ctrl's own server are added only when the server asked for them in its metadata (a
  plain OpenVLA server never sees them): ``"wrist_image"`` when the metadata's ``cameras``
  name a wrist camera, ``"state"`` (float32) when its ``state_dim`` is above 0. The answer is
  one action: a bare ``(D,)`` array (or ``(1, D)``).
- ``remote.variant = "oft"`` (OpenVLA-OFT's server, port 8777): ``{"full_image": ...,
  "wrist_image": ... (when a wrist image is sent), "state": float32, "instruction": str}``.
  The answer is the whole chunk: a list of per-step ``(D,)`` arrays (or one ``[N, D]`` array).

An answer that is a JSON string is the ``encoded`` form and is decoded once more; the string
``"error"`` is how OpenVLA's server reports its own exception (with HTTP 200): a
:class:`~vote_ctrl.policy.remote.client.RemoteError`, as is any status but 200 (its message
carries the status, vote-ctrl's ``X-Error`` header, and the start of the body).

**Connecting** reads ``GET /metadata`` (vote-ctrl's server; the path is at the root whatever
the endpoint's path): a JSON object is the metadata; 404/405 or a body that is not a JSON
object means a plain OpenVLA server, metadata ``{}``. It also checks that the server can be
reached: a refused connection or a timeout is a RemoteError naming the URL at connect time.

**Deadlines.** ``requests``' timeouts bound each socket operation, not an exchange: a server
that trickles bytes would never time out. Each exchange therefore has a total deadline of
``timeout_s``: the answer is read in chunks against it, and a watchdog timer shuts the
connection's socket down when it passes (so a read blocked inside ``requests``, in the headers
or the body, ends at once); either way the result is a RemoteTimeout. The answer is read at
most ``remote.max_response_bytes`` (a larger ``Content-Length`` is refused unread; a body
without one is cut at the limit). Compressed answers are not asked for
(``Accept-Encoding: identity``) and are refused. Proxies and other settings of the environment
are ignored (``trust_env = False``), redirects are not followed. Nothing is ever unpickled.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import requests
import requests.adapters
import urllib3.connection
import urllib3.connectionpool
import urllib3.exceptions

from vote_ctrl.policy.base import WRIST_CAMERA
from vote_ctrl.policy.remote import json_arrays
from vote_ctrl.policy.remote.client import (
    Answer,
    Endpoint,
    RemoteError,
    RemoteObservation,
    RemoteTimeout,
)
from vote_ctrl.policy.remote.msgpack_arrays import PayloadError
from vote_ctrl.policy.remote.settings import RemoteConfig

log = logging.getLogger(__name__)

METADATA_PATH = "/metadata"
MAX_METADATA_BYTES = 1 << 20
"""Largest metadata body read, bytes (and at most ``remote.max_response_bytes``)."""
READ_CHUNK = 64 << 10
"""Bytes asked of the socket per read of an answer."""
INFER_HEADER = "X-Infer-Ms"
ERROR_HEADER = "X-Error"
_PRINTABLE = re.compile(r"[^\x20-\x7e]")


# -- a session whose socket a deadline can cut -----------------------------------------------
class _Cutter:
    """The socket of the transport's connection (recorded when it is made), and a watchdog that
    shuts it down when an exchange's deadline passes."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._generation = 0
        self.fired = False

    def record(self, sock: socket.socket | None) -> None:
        with self._lock:
            self._sock = sock

    def _cut(self, generation: int) -> None:
        with self._lock:
            if generation != self._generation:  # that exchange already ended
                return
            self.fired = True
            sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)

    @contextlib.contextmanager
    def deadline(self, timeout_s: float) -> Iterator[None]:
        """Cut the connection if the block still runs ``timeout_s`` s from now."""
        with self._lock:
            self._generation += 1
            self.fired = False
            generation = self._generation
        timer = threading.Timer(timeout_s, self._cut, (generation,))
        timer.daemon = True
        timer.start()
        try:
            yield
        finally:
            timer.cancel()
            with self._lock:
                self._generation += 1


class _Adapter(requests.adapters.HTTPAdapter):
    """requests' adapter, with one connection per host, no retries, and connection classes that
    hand each new socket to ``cutter``."""

    def __init__(self, cutter: _Cutter) -> None:
        self._cutter = cutter
        super().__init__(pool_connections=1, pool_maxsize=1, max_retries=0)

    def init_poolmanager(
        self, connections: int, maxsize: int, block: bool = False, **pool_kwargs: Any
    ) -> None:
        super().init_poolmanager(connections, maxsize, block, **pool_kwargs)
        cutter = self._cutter

        class Conn(urllib3.connection.HTTPConnection):
            def connect(self) -> None:
                super().connect()
                cutter.record(self.sock)

        class TlsConn(urllib3.connection.HTTPSConnection):
            def connect(self) -> None:
                super().connect()
                cutter.record(self.sock)

        class Pool(urllib3.connectionpool.HTTPConnectionPool):
            ConnectionCls = Conn

        class TlsPool(urllib3.connectionpool.HTTPSConnectionPool):
            ConnectionCls = TlsConn

        self.poolmanager.pool_classes_by_scheme = {"http": Pool, "https": TlsPool}


# -- helpers ------------------------------------------------------------------------------------
def _chain(exc: BaseException) -> Iterator[BaseException]:
    """``exc`` and what it wraps (causes, contexts, arguments, urllib3's ``reason``)."""
    seen: set[int] = set()
    todo: list[BaseException] = [exc]
    while todo and len(seen) < 32:
        e = todo.pop(0)
        if id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        todo.extend(x for x in (e.__cause__, e.__context__) if x is not None)
        todo.extend(a for a in e.args if isinstance(a, BaseException))
        reason = getattr(e, "reason", None)
        if isinstance(reason, BaseException):
            todo.append(reason)


def _reason(exc: BaseException) -> str:
    """The innermost OS-level reason of a requests exception (e.g. "Connection refused")."""
    for e in _chain(exc):
        if isinstance(e, OSError) and e.strerror:
            return e.strerror
    return _shown(str(exc)) or type(exc).__name__


def _refused(exc: BaseException) -> bool:
    """Whether a requests exception is a failure to connect (not a later one)."""
    return any(isinstance(e, urllib3.exceptions.NewConnectionError) for e in _chain(exc))


class _Reader:
    """Reads a streamed response body in chunks against the exchange's deadline."""

    def __init__(
        self, resp: requests.Response, url: str, late: Callable[[], bool], slow: str
    ) -> None:
        self.resp = resp
        self.url = url
        self.late = late
        self.slow = slow

    def __call__(self, max_bytes: int, truncate: bool = False) -> bytes:
        """The body, at most ``max_bytes`` (more: RemoteError, or cut there if ``truncate``);
        RemoteTimeout when the deadline passes."""
        buf = bytearray()
        for chunk in self.resp.iter_content(READ_CHUNK):
            buf += chunk
            if len(buf) > max_bytes:
                if truncate:
                    return bytes(buf[:max_bytes])
                raise RemoteError(
                    f"{self.url}: the answer is larger than {max_bytes} bytes "
                    "(remote.max_response_bytes); not read further"
                )
            if self.late():
                raise RemoteTimeout(self.slow)
        if self.late():
            raise RemoteTimeout(self.slow)
        return bytes(buf)


def _infer_s(value: str | None) -> float:
    """The ``X-Infer-Ms`` header in seconds (NaN when absent or not a finite number >= 0)."""
    if value is None:
        return math.nan
    try:
        ms = float(value)
    except ValueError:
        return math.nan
    return ms / 1e3 if math.isfinite(ms) and ms >= 0 else math.nan


def _shown(text: str, n: int = 200) -> str:
    return _PRINTABLE.sub("?", text[:n])


def _real_array(value: Any, where: str) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise RemoteError(f"{where}: expected an array, got {type(value).__name__}")
    if value.dtype.kind not in "iuf":
        raise RemoteError(f"{where}: expected real numbers, got dtype {value.dtype}")
    return value


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _rows(value: list[Any], url: str) -> np.ndarray:
    """``[N, D]`` from a list of per-step ``(D,)`` arrays (or lists of numbers), or ``[1, D]``
    from a flat list of numbers."""
    if not value:
        raise RemoteError(f"{url}: the answer is an empty list")
    if all(_is_number(v) for v in value):
        return np.asarray(value, dtype=np.float64)[None]
    rows = []
    for i, v in enumerate(value):
        if isinstance(v, list) and v and all(_is_number(x) for x in v):
            v = np.asarray(v, dtype=np.float64)
        row = _real_array(v, f"{url}: answer[{i}]")
        if row.ndim != 1:
            raise RemoteError(
                f"{url}: answer[{i}]: each step must be a (D,) array, got shape {list(row.shape)}"
            )
        rows.append(row)
    dims = {r.shape[0] for r in rows}
    if len(dims) != 1:
        raise RemoteError(f"{url}: ragged answer: steps of {sorted(dims)} dims")
    return np.stack(rows)


# -- the transport ------------------------------------------------------------------------------
class OpenvlaTransport:
    """HTTP requests to an OpenVLA(-OFT) policy server (see the module docstring).

    Args:
        endpoint: ``http(s)://HOST:PORT/PATH`` (``/act``).
        remote: ``[remote]`` (``variant``, ``unnorm_key``, ``max_response_bytes``).
        token: bearer token sent as ``Authorization: Bearer ...`` (empty: none).
    """

    def __init__(self, endpoint: Endpoint, remote: RemoteConfig, token: str = "") -> None:
        self.endpoint = endpoint
        self.remote = remote
        self.token = token
        self.metadata: dict[str, Any] = {}
        self._session: requests.Session | None = None
        self._cutter = _Cutter()

    @property
    def metadata_url(self) -> str:
        e = self.endpoint
        return Endpoint(e.scheme, e.host, e.port, METADATA_PATH).url

    def _headers(self) -> dict[str, str]:
        h = {"Accept": "application/json", "Accept-Encoding": "identity"}
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        return h

    def _new_session(self) -> requests.Session:
        s = requests.Session()
        s.trust_env = False  # no proxies, .netrc or CA bundles from the environment
        adapter = _Adapter(self._cutter)
        s.mount("http://", adapter)
        s.mount("https://", adapter)
        return s

    # -- one exchange ----------------------------------------------------------------------------
    def _exchange(
        self,
        method: str,
        url: str,
        body: bytes | None,
        timeout_s: float,
        handle: Callable[[requests.Response, _Reader], Any],
    ) -> Any:
        """Send one request and give its response to ``handle`` with a reader of its body; all
        within ``timeout_s`` (else RemoteTimeout), every other failure a RemoteError naming
        ``url``."""
        session = self._session
        if session is None:
            raise RemoteError(f"{self.endpoint.url}: not connected")
        deadline = time.monotonic() + timeout_s
        headers = self._headers()
        if body is not None:
            headers["Content-Type"] = "application/json"
        cutter = self._cutter

        def late() -> bool:
            return cutter.fired or time.monotonic() >= deadline

        slow = f"{url}: no complete answer within {timeout_s:g} s"
        with cutter.deadline(timeout_s):
            try:
                resp = session.request(
                    method,
                    url,
                    data=body,
                    headers=headers,
                    timeout=(timeout_s, timeout_s),
                    stream=True,
                    allow_redirects=False,
                )
            except requests.ConnectTimeout:
                raise RemoteTimeout(f"{url}: no connection within {timeout_s:g} s") from None
            except requests.Timeout:
                raise RemoteTimeout(slow) from None
            except requests.RequestException as exc:
                if late():
                    raise RemoteTimeout(slow) from None
                if _refused(exc):
                    raise RemoteError(f"{url}: cannot connect: {_reason(exc)}") from None
                raise RemoteError(f"{url}: the request failed: {_reason(exc)}") from None
            try:
                return handle(resp, _Reader(resp, url, late, slow))
            except requests.RequestException as exc:
                if late():
                    raise RemoteTimeout(slow) from None
                raise RemoteError(f"{url}: the answer broke off: {_reason(exc)}") from None
            finally:
                resp.close()

    def _check_body(self, resp: requests.Response, url: str, limit: int) -> None:
        """Refuse (unread) an answer announced larger than ``limit`` or compressed."""
        enc = resp.headers.get("Content-Encoding", "identity").strip().lower()
        if enc not in ("", "identity"):
            raise RemoteError(f"{url}: compressed answer ({_shown(enc, 40)}) not accepted")
        length = resp.headers.get("Content-Length")
        if length is not None and length.strip().isdigit() and int(length) > limit:
            raise RemoteError(
                f"{url}: the answer announces {int(length)} bytes, more than {limit} "
                "(remote.max_response_bytes); refused unread"
            )

    def _status_error(self, resp: requests.Response, url: str, read: _Reader) -> RemoteError:
        status = resp.status_code
        why = ""
        if status in (401, 403):
            why = f" (wrong or missing token: remote.token_env = {self.remote.token_env!r})"
        elif status == 503:
            why = " (the server is busy)"
        said = resp.headers.get(ERROR_HEADER)
        said_txt = f": {_shown(said, 300)}" if said else ""
        text = ""
        if resp.headers.get("Content-Encoding", "identity").strip().lower() in ("", "identity"):
            with contextlib.suppress(RemoteError):
                text = read(4096, True).decode("utf-8", "replace")
        body = f"; body: {_shown(text.strip())!r}" if text.strip() else ""
        return RemoteError(f"{url}: HTTP {status}{why}{said_txt}{body}")

    # -- Transport -------------------------------------------------------------------------------
    def connect(self, timeout_s: float) -> dict[str, Any]:
        self.close()
        self._session = self._new_session()
        url = self.metadata_url
        limit = min(self.remote.max_response_bytes, MAX_METADATA_BYTES)

        def handle(resp: requests.Response, read: _Reader) -> dict[str, Any]:
            if resp.status_code in (404, 405):
                log.info(
                    "%s: no metadata route (HTTP %d): a plain OpenVLA server", url, resp.status_code
                )
                return {}
            if resp.status_code != 200:
                raise self._status_error(resp, url, read)
            self._check_body(resp, url, limit)
            data = read(limit, False)
            try:
                meta = json_arrays.loads(data, max_bytes=limit)
            except PayloadError as exc:
                log.info("%s: not JSON metadata (%s): taken as none", url, exc)
                return {}
            if not isinstance(meta, dict):
                log.info("%s: metadata is not a JSON object: taken as none", url)
                return {}
            return meta

        try:
            meta = self._exchange("GET", url, None, timeout_s, handle)
        except RemoteError:
            self.close()
            raise
        self.metadata = meta
        return dict(meta)

    def _payload(self, obs: RemoteObservation) -> dict[str, Any]:
        r = self.remote
        state = np.ascontiguousarray(obs.state, dtype=np.float32)
        if r.variant == "oft":
            payload: dict[str, Any] = {"full_image": obs.image}
            if obs.wrist is not None:
                payload["wrist_image"] = obs.wrist
            payload["state"] = state
            payload["instruction"] = obs.instruction
            return payload
        payload = {"image": obs.image, "instruction": obs.instruction}
        if r.unnorm_key:
            payload["unnorm_key"] = r.unnorm_key
        cameras = self.metadata.get("cameras")
        if obs.wrist is not None and isinstance(cameras, list) and WRIST_CAMERA in cameras:
            payload["wrist_image"] = obs.wrist
        state_dim = self.metadata.get("state_dim")
        if isinstance(state_dim, int) and not isinstance(state_dim, bool) and state_dim > 0:
            payload["state"] = state
        return payload

    def _actions(self, value: Any, url: str) -> np.ndarray:
        """``[N, D]`` actions of a decoded answer (see the module docstring)."""
        if isinstance(value, str):
            if value.strip().lower() == "error":
                raise RemoteError(
                    f"{url}: the server answered 'error' (its exception is in its log)"
                )
            raise RemoteError(f"{url}: the server answered a string: {_shown(value, 120)!r}")
        if isinstance(value, list):
            arr = _rows(value, url)
        elif isinstance(value, np.ndarray):
            arr = _real_array(value, f"{url}: answer")
            if arr.ndim == 1:
                arr = arr[None]
            if arr.ndim != 2 or arr.shape[1] < 1:
                raise RemoteError(
                    f"{url}: expected actions (D,) or [N, D], got shape {list(value.shape)}"
                )
        else:
            got = sorted(value)[:6] if isinstance(value, dict) else type(value).__name__
            raise RemoteError(f"{url}: expected an array or a list of arrays, got {got}")
        if self.remote.variant == "openvla" and arr.shape[0] != 1:
            raise RemoteError(
                f"{url}: expected one action (remote.variant = 'openvla'), got "
                f"{arr.shape[0]}: a server that answers chunks needs remote.variant = 'oft'"
            )
        return arr

    def request(self, obs: RemoteObservation, timeout_s: float) -> Answer:
        url = self.endpoint.url
        try:
            body = json_arrays.dumps(self._payload(obs))
        except PayloadError as exc:
            raise RemoteError(f"{url}: cannot encode the observation: {exc}") from None
        limit = self.remote.max_response_bytes

        def handle(resp: requests.Response, read: _Reader) -> Answer:
            if resp.status_code != 200:
                raise self._status_error(resp, url, read)
            self._check_body(resp, url, limit)
            data = read(limit, False)
            try:
                value = json_arrays.loads(data, max_bytes=limit)
                if isinstance(value, str) and value.strip().lower() != "error":
                    value = json_arrays.loads(value, max_bytes=limit)  # the "encoded" form
            except PayloadError as exc:
                raise RemoteError(f"{url}: bad answer: {exc}") from None
            actions = self._actions(value, url)
            return Answer(actions, _infer_s(resp.headers.get(INFER_HEADER)), len(body), len(data))

        result: Answer = self._exchange("POST", url, body, timeout_s, handle)
        return result

    def close(self) -> None:
        session, self._session = self._session, None
        self._cutter.record(None)
        if session is not None:
            with contextlib.suppress(Exception):  # a broken connection closes quietly
                session.close()
