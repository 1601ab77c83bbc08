"""``vote-ctrl serve --protocol openvla``: the OpenVLA HTTP server
(docs/remote-protocols.md, 'OpenVLA').

Routes: ``POST /act`` (an observation in, actions out), ``GET /metadata``
(:meth:`~vote_ctrl.serve.policy.ServedPolicy.metadata` plus ``protocol``, ``variant`` and the
body keys read; vote-ctrl's extension, read by
:class:`~vote_ctrl.policy.remote.openvla.OpenvlaTransport`), ``GET /healthz`` (``OK``). Other
paths are 404, other methods 405.

**Bodies.** JSON with json-numpy arrays (:mod:`~vote_ctrl.policy.remote.json_arrays`), or
OpenVLA's alternative ``{"encoded": "<that JSON as a string>"}`` (then the answer is encoded
the same way: a JSON string). What is read, by ``variant``:

- ``"openvla"`` (OpenVLA's ``deploy.py``): ``image`` (uint8 ``[H, W, 3]``), ``instruction``
  (str), ``unnorm_key`` (optional; must be a string, otherwise ignored: the checkpoint
  unnormalizes with its own statistics). OpenVLA's body has no wrist image and no state; a
  policy that needs them reads two optional keys of our own, ``wrist_image`` and ``state``
  (float ``[state_dim]``), and a request without them is refused (400) naming the missing
  field: nothing is made up. The answer is the FIRST action of the chunk as a bare float32
  ``(7,)`` array, as OpenVLA's server answers (so the metadata says ``chunk_size: 1``; the
  model's chunk is ``model_chunk_size``).
- ``"oft"`` (OpenVLA-OFT's server): ``full_image``, the first key containing ``wrist`` (JSON
  order), ``state``, ``instruction``; the answer is the whole chunk as a list of float32
  ``(7,)`` arrays.

Every 200 answer carries ``X-Infer-Ms`` (the model's time, ms). Actions follow the Bridge
convention (see the metadata's ``action_units``).

**Errors.** OpenVLA's own clients understand only one failure: the JSON string ``"error"``
(its server answers it with HTTP 200). To stay readable by them while telling everyone else
what went wrong, every failure is answered with the body ``"error"`` and a proper status, and
the reason in an ``X-Error`` header: 400 for a bad request (not JSON, a refused dtype, a
wrong shape, a missing field: the message names it), 401 for a missing or wrong token, 408
for a request not received within ``read_timeout_s``, 411 without a ``Content-Length``
(chunked bodies are refused), 413 for a body over ``max_request_bytes``, 503 when the policy
is busy or ``max_connections`` are open, 500 when the model fails (the exception is logged).

Differences from OpenVLA's server, on purpose: it binds loopback unless told otherwise; a
body is at most ``max_request_bytes`` (refused from its ``Content-Length``, unread); a token,
when set, is checked before the body is read (and for ``/metadata``); at most
``max_connections`` connections at once; a request (its headers, then its body) must arrive
within ``read_timeout_s`` each, in total, so a client that trickles bytes or sends nothing
cannot hold a thread; ``Expect: 100-continue`` is answered only once the request passed the
token and size checks. Connections are kept alive (HTTP/1.1) between good requests and closed
after an error. A handler never lets an exception escape; the server stays up for the next
client.
"""

from __future__ import annotations

import contextlib
import http
import io
import logging
import re
import socket
import socketserver
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Literal

import numpy as np

from vote_ctrl.policy.remote import json_arrays
from vote_ctrl.policy.remote.msgpack_arrays import PayloadError
from vote_ctrl.serve.access import token_ok
from vote_ctrl.serve.policy import Busy, PolicyRequest, RequestError, ServedPolicy

log = logging.getLogger(__name__)

OpenvlaVariant = Literal["openvla", "oft"]
ROUTES = {"/act": "POST", "/metadata": "GET", "/healthz": "GET"}
INFER_HEADER = "X-Infer-Ms"
ERROR_HEADER = "X-Error"
ERROR_BODY = b'"error"'
MAX_LINE = 65536
"""Longest request or header line, bytes."""
MAX_HEAD = 64 << 10
"""Largest request head (request line and headers), bytes."""
LINGER_S = 1.0
"""After refusing a request unread, how long its body is drained before closing, s (so the
client reads the refusal instead of a connection reset)."""
READ_CHUNK = 64 << 10
"""Bytes asked of the socket per read."""
_UNPRINTABLE = re.compile(r"[^\x20-\x7e]")
_DIGITS = re.compile(r"[0-9]{1,19}")


def _header_text(text: str, n: int = 300) -> str:
    """``text`` as a safe header value: printable ASCII, at most ``n`` chars."""
    return _UNPRINTABLE.sub("?", text.encode("ascii", "backslashreplace").decode()[:n])


class _HeadTooLarge(Exception):
    """A request line or head over :data:`MAX_LINE` / :data:`MAX_HEAD`."""


class _Reader:
    """Reads a connection against deadlines (each ``recv`` waits only what is left), keeping
    what it read ahead for the next request of the connection."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = bytearray()

    def _recv(self, deadline: float) -> bool:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("deadline passed")
        self.sock.settimeout(left)
        data = self.sock.recv(READ_CHUNK)
        if not data:
            return False
        self.buf += data
        return True

    def wait(self, timeout_s: float) -> bool:
        """Whether a byte arrives within ``timeout_s`` (False: idle too long, or closed)."""
        if self.buf:
            return True
        try:
            return self._recv(time.monotonic() + timeout_s)
        except TimeoutError:
            return False

    def readline(self, deadline: float) -> bytes:
        """One line with its newline (shorter at EOF); _HeadTooLarge past :data:`MAX_LINE`."""
        start = 0
        while True:
            i = self.buf.find(b"\n", start)
            if i >= 0:
                line = bytes(self.buf[: i + 1])
                del self.buf[: i + 1]
                return line
            if len(self.buf) > MAX_LINE:
                raise _HeadTooLarge(f"a line longer than {MAX_LINE} bytes")
            start = len(self.buf)
            if not self._recv(deadline):
                line = bytes(self.buf)
                self.buf.clear()
                return line

    def head(self, deadline: float) -> bytes:
        """The header lines up to and including the blank line."""
        lines: list[bytes] = []
        size = 0
        while True:
            line = self.readline(deadline)
            lines.append(line)
            size += len(line)
            if size > MAX_HEAD or len(lines) > 101:
                raise _HeadTooLarge(f"request headers over {MAX_HEAD} bytes or 100 lines")
            if line in (b"\r\n", b"\n", b""):
                return b"".join(lines)

    def read(self, n: int, deadline: float) -> bytes | None:
        """Exactly ``n`` bytes (None: the peer closed first)."""
        while len(self.buf) < n:
            if not self._recv(deadline):
                return None
        data = bytes(self.buf[:n])
        del self.buf[:n]
        return data


class _Handler(BaseHTTPRequestHandler):
    """One connection (see the module docstring). ``refuse``: over ``max_connections``."""

    server: _HttpServer
    protocol_version = "HTTP/1.1"
    server_version = "vote-ctrl"
    disable_nagle_algorithm = True  # headers and body are two writes: no 40 ms delayed ACK
    default_request_version = "HTTP/1.0"  # a malformed request line still gets headers

    def __init__(
        self,
        request: socket.socket,
        client_address: Any,
        server: _HttpServer,
        *,
        refuse: bool = False,
    ) -> None:
        self.refuse = refuse
        self.owner = server.owner
        self._linger = False
        self._responded = False
        self._expect_100 = False
        super().__init__(request, client_address, server)

    # -- connection --------------------------------------------------------------------------
    def setup(self) -> None:
        super().setup()
        self.rfile.close()  # requests are read through _Reader, against deadlines
        self.rfile = io.BytesIO()
        self.reader = _Reader(self.connection)

    def finish(self) -> None:
        with contextlib.suppress(OSError):
            super().finish()
        if self._linger:
            self._drain()

    def _drain(self) -> None:
        """Send our FIN, then read (and drop) what the client still sends for a moment."""
        sock = self.connection
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_WR)
            end = time.monotonic() + min(LINGER_S, self.owner.read_timeout_s)
            total = 0
            while (left := end - time.monotonic()) > 0 and total <= self.owner.max_request_bytes:
                sock.settimeout(left)
                data = sock.recv(READ_CHUNK)
                if not data:
                    break
                total += len(data)

    def handle(self) -> None:
        try:
            super().handle()
        except OSError as exc:  # the client went away, or a socket error: nothing to answer
            log.debug("serve openvla: %s: connection error: %s", self.address_string(), exc)
        except Exception:
            log.exception("serve openvla: unexpected error in a handler")
            if not self._responded:
                with contextlib.suppress(Exception):
                    self._error(500, "internal error (in the server's log)")

    def handle_one_request(self) -> None:
        self.close_connection = True
        self.command, self.request_version, self.requestline = "", "HTTP/1.1", ""
        self.path = ""
        self._responded = self._expect_100 = False
        timeout = self.owner.read_timeout_s
        if not self.reader.wait(timeout):
            return  # idle (or closed) connection: close it quietly
        deadline = time.monotonic() + timeout
        try:
            line = self.reader.readline(deadline)
            if not line:
                return
            self.raw_requestline = line
            head = self.reader.head(deadline) if line.strip() else b""
        except TimeoutError:
            self._error(408, f"request head not received within {timeout:g} s (read_timeout_s)")
            return
        except _HeadTooLarge as exc:
            self._error(431, f"request head: {exc}")
            return
        self.rfile = io.BytesIO(head)
        if not self.parse_request():  # answered by send_error
            return
        if self.refuse:
            self._error(
                503, f"busy: {self.owner.max_connections} connections open (max_connections)"
            )
            return
        self._route()

    def handle_expect_100(self) -> bool:
        self._expect_100 = True  # answered in _act, after the token and size checks
        return True

    # -- responses ---------------------------------------------------------------------------
    def version_string(self) -> str:
        return self.server_version

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("serve openvla: %s %s", self.address_string(), format % args)

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        self._error(code, message or http.HTTPStatus(code).phrase)

    def _send(self, status: int, body: bytes, content_type: str, headers: dict[str, str]) -> None:
        self._responded = True
        self.connection.settimeout(self.owner.read_timeout_s)  # a client that does not read
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        for k, v in headers.items():
            self.send_header(k, v)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _error(self, status: int, message: str, *, keep_alive: bool = False) -> None:
        """The ``"error"`` answer with ``status`` and ``message`` in X-Error. Unless
        ``keep_alive`` (the request was read whole), the connection is closed after it and
        what the client still sends is drained (:data:`LINGER_S`)."""
        text = _header_text(message)
        level = logging.WARNING if status != 404 else logging.INFO
        log.log(level, "serve openvla: %s %s -> %d: %s", self.command, self.path, status, text)
        if not keep_alive:
            self.close_connection = True
            self._linger = True
        extra = {ERROR_HEADER: text}
        if status == 401:
            extra["WWW-Authenticate"] = "Bearer"
        if status == 405:
            allowed = ROUTES.get(self.path.split("?", 1)[0])
            extra["Allow"] = allowed or ", ".join(sorted(set(ROUTES.values())))
        self._send(status, ERROR_BODY, "application/json", extra)

    # -- routes ------------------------------------------------------------------------------
    def _route(self) -> None:
        path = self.path.split("?", 1)[0]
        method = ROUTES.get(path)
        if (self.command, path) != ("POST", "/act") and (
            self.headers.get("Transfer-Encoding") is not None
            or (self.headers.get("Content-Length") or "0").strip() != "0"
        ):  # a body that will not be read: close after answering
            self.close_connection = True
            self._linger = True
        if self.command not in ("GET", "POST"):
            self._error(405, f"method {self.command} not allowed")
        elif method is None:
            self._error(404, f"no route {_header_text(path, 80)} (POST /act, GET /metadata)")
        elif method != self.command:
            self._error(405, f"{path} takes {method}, not {self.command}")
        elif path == "/healthz":
            self._send(200, b"OK\n", "text/plain; charset=utf-8", {})
        elif not self._authorized():
            return
        elif path == "/metadata":
            body = json_arrays.dumps(self.owner.metadata())
            self._send(200, body, "application/json", {})
        else:
            self._act()

    def _authorized(self) -> bool:
        if token_ok(self.headers.get("Authorization"), self.owner.token):
            return True
        self.owner.policy.count("unauthorized")
        self._error(401, "unauthorized: wrong or no token (Authorization: Bearer TOKEN)")
        return False

    def _body(self) -> bytes | None:
        """The request body, read within ``read_timeout_s`` (None: answered or gone)."""
        o = self.owner
        if self.headers.get("Transfer-Encoding") is not None:
            if self.headers.get("Content-Length") is not None:
                self._error(400, "both Transfer-Encoding and Content-Length")
            else:
                self._error(411, "a Content-Length is required (chunked bodies are refused)")
            return None
        lengths = self.headers.get_all("Content-Length") or []
        if not lengths:
            self._error(411, "a Content-Length is required")
            return None
        if len(set(lengths)) != 1 or not _DIGITS.fullmatch(lengths[0].strip()):
            self._error(400, f"bad Content-Length {_header_text(', '.join(lengths), 60)!r}")
            return None
        n = int(lengths[0])
        if n > o.max_request_bytes:
            self._error(413, f"body of {n} bytes exceeds the limit of {o.max_request_bytes} bytes")
            return None
        if self._expect_100:
            self.connection.settimeout(o.read_timeout_s)
            self.wfile.write(b"HTTP/1.1 100 Continue\r\n\r\n")
        try:
            body = self.reader.read(n, time.monotonic() + o.read_timeout_s)
        except TimeoutError:
            self._error(
                408, f"request body not received within {o.read_timeout_s:g} s (read_timeout_s)"
            )
            return None
        if body is None:
            log.info("serve openvla: %s closed before sending its body", self.address_string())
            self.close_connection = True
        return body

    def _act(self) -> None:
        o = self.owner
        body = self._body()
        if body is None:
            return
        t0 = time.perf_counter()
        encoded = False
        try:
            obj = json_arrays.loads(body, max_bytes=o.max_request_bytes)
            if isinstance(obj, dict) and "encoded" in obj:
                if len(obj) != 1 or not isinstance(obj["encoded"], str):
                    raise PayloadError("'encoded' must be the only key and a JSON string")
                obj = json_arrays.loads(obj["encoded"], max_bytes=o.max_request_bytes)
                encoded = True
            if not isinstance(obj, dict):
                raise PayloadError(f"expected a JSON object, got {type(obj).__name__}")
            req = o.request_of(obj)
        except (PayloadError, RequestError) as exc:
            o.policy.count("rejected")
            self._error(400, f"bad request: {exc}", keep_alive=True)
            return
        try:
            actions, infer_s = o.policy.infer(req)
        except Busy as exc:
            self._error(503, str(exc), keep_alive=True)
            return
        except RequestError as exc:
            self._error(400, f"bad request: {exc}", keep_alive=True)
            return
        except Exception as exc:  # the model failed: tell the client, stay up
            log.exception("serve openvla: the policy failed")
            self._error(500, f"the policy failed: {type(exc).__name__}", keep_alive=True)
            return
        answer: Any = actions[0] if o.variant == "openvla" else list(actions)
        out = json_arrays.dumps(answer)
        if encoded:
            out = json_arrays.dumps(out.decode("ascii"))
        self._send(200, out, "application/json", {INFER_HEADER: f"{infer_s * 1e3:.3f}"})
        log.debug(
            "serve openvla: answered in %.1f ms (model %.1f ms)",
            (time.perf_counter() - t0) * 1e3,
            infer_s * 1e3,
        )


class _HttpServer(ThreadingHTTPServer):
    """The listening socket; one daemon thread per connection, at most ``max_connections``
    served (and as many more answered 503; beyond that, closed at once)."""

    daemon_threads = True
    block_on_close = False

    def __init__(self, owner: OpenvlaServer, host: str, port: int) -> None:
        self.owner = owner
        self.address_family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._lock = threading.Lock()
        self._served = 0
        self._refusing = 0
        self._conns: set[socket.socket] = set()
        super().__init__((host, port), _Handler)

    def server_bind(self) -> None:
        # HTTPServer.server_bind asks DNS for the host's name (getfqdn): slow on some hosts.
        socketserver.TCPServer.server_bind(self)
        host, port = self.server_address[:2]
        self.server_name = str(host)
        self.server_port = int(port)

    def process_request(self, request: Any, client_address: Any) -> None:
        with self._lock:
            if self._served < self.owner.max_connections:
                self._served += 1
                refuse = False
            elif self._refusing < self.owner.max_connections:
                self._refusing += 1
                refuse = True
            else:
                log.warning("serve openvla: too many connections: one closed unanswered")
                self.shutdown_request(request)
                return
            self._conns.add(request)
        t = threading.Thread(
            target=self._run,
            args=(request, client_address, refuse),
            name="vote-ctrl-serve-openvla-conn",
            daemon=True,
        )
        t.start()

    def _run(self, request: socket.socket, client_address: Any, refuse: bool) -> None:
        try:
            _Handler(request, client_address, self, refuse=refuse)
        except Exception:
            self.handle_error(request, client_address)
        finally:
            self.shutdown_request(request)
            with self._lock:
                self._conns.discard(request)
                if refuse:
                    self._refusing -= 1
                else:
                    self._served -= 1

    def handle_error(self, request: Any, client_address: Any) -> None:
        log.exception("serve openvla: error on the connection from %s", client_address)

    def close_connections(self) -> None:
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)


class OpenvlaServer:
    """The HTTP server of :class:`~vote_ctrl.serve.policy.ServedPolicy` (see the module
    docstring). ``start()`` serves on a thread; ``serve_forever()`` on the caller's.

    Args:
        policy: the served policy.
        host, port: bind address (port 0: any free port; see :attr:`port`).
        token: required bearer token (empty: none).
        variant: ``"openvla"`` (one action per request) or ``"oft"`` (the chunk).
        max_request_bytes: largest request body accepted, bytes (larger: 413, unread).
        max_connections: connections served at once (more: 503).
        read_timeout_s: longest wait for a request's head, then for its body (each in total;
            408 after), and for an idle connection's next request (closed after), s.
    """

    def __init__(
        self,
        policy: ServedPolicy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        token: str = "",
        variant: OpenvlaVariant = "openvla",
        max_request_bytes: int = 16 << 20,
        max_connections: int = 8,
        read_timeout_s: float = 10.0,
    ) -> None:
        if variant not in ("openvla", "oft"):
            raise RequestError(f"variant {variant!r}: expected 'openvla' or 'oft'")
        if max_connections < 1 or max_request_bytes < 1 or not read_timeout_s > 0:
            raise RequestError(
                "max_connections and max_request_bytes must be >= 1, read_timeout_s > 0"
            )
        self.policy = policy
        self.token = token
        self.variant: OpenvlaVariant = variant
        self.max_request_bytes = max_request_bytes
        self.max_connections = max_connections
        self.read_timeout_s = read_timeout_s
        self._thread: threading.Thread | None = None
        self._serving = False
        try:
            self._server = _HttpServer(self, host, port)
        except OSError as exc:
            raise RequestError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self._port = int(self._server.socket.getsockname()[1])

    @property
    def port(self) -> int:
        """The port listened on (the one picked when constructed with port 0)."""
        return self._port

    def metadata(self) -> dict[str, Any]:
        """What ``GET /metadata`` answers."""
        meta = self.policy.metadata() | {"protocol": "openvla", "variant": self.variant}
        if self.variant == "openvla":
            meta |= {
                "chunk_size": 1,
                "action_horizon": 1,
                "model_chunk_size": self.policy.chunk_size,
                "body_keys": {
                    "image": "image",
                    "wrist_image": "wrist_image",
                    "state": "state",
                    "instruction": "instruction",
                },
            }
        else:
            meta["body_keys"] = {
                "image": "full_image",
                "wrist_image": "the first key containing 'wrist'",
                "state": "state",
                "instruction": "instruction",
            }
        return meta

    def request_of(self, body: dict[str, Any]) -> PolicyRequest:
        """The :class:`PolicyRequest` of a decoded body (see the module docstring);
        RequestError naming a missing or mistyped field. Values are checked by the policy."""
        if self.variant == "openvla":
            image_key = "image"
            wrist = body.get("wrist_image")
            unnorm = body.get("unnorm_key")
            if unnorm is not None and not isinstance(unnorm, str):
                raise RequestError(f"unnorm_key: expected a string, got {type(unnorm).__name__}")
        else:
            image_key = "full_image"
            wrist_key = next((k for k in body if "wrist" in k), None)
            wrist = body[wrist_key] if wrist_key is not None else None
        if image_key not in body:
            raise RequestError(f"{image_key}: missing")
        if "instruction" not in body:
            raise RequestError("instruction: missing")
        state = body.get("state")
        if isinstance(state, list) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in state
        ):
            state = np.asarray(state, dtype=np.float64)  # a plain JSON list of numbers
        return PolicyRequest(
            image=body[image_key], wrist=wrist, state=state, instruction=body["instruction"]
        )

    # -- life cycle ----------------------------------------------------------------------------
    def start(self) -> OpenvlaServer:
        self._serving = True
        self._thread = threading.Thread(
            target=self._server.serve_forever,
            kwargs={"poll_interval": 0.05},
            name="vote-ctrl-serve-openvla",
            daemon=True,
        )
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._serving = True
        self._server.serve_forever(poll_interval=0.05)

    def shutdown(self) -> None:
        """Stop accepting, close the listening socket and every connection, return when the
        server thread ended (call it from another thread than :meth:`serve_forever`'s)."""
        if self._serving:
            self._server.shutdown()
            self._serving = False
        self._server.server_close()
        self._server.close_connections()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self) -> OpenvlaServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
