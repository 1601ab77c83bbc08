"""The OpenVLA HTTP protocol, both sides, with real sockets on 127.0.0.1: our server (a real
checkpoint behind it) read by an OpenVLA-style client and by our transport, hostile clients
against the server, hostile servers against the transport."""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import math
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import json_numpy
import numpy as np
import pytest
import requests

from vote_ctrl.policy.base import MAIN_CAMERA, WRIST_CAMERA, Observation
from vote_ctrl.policy.remote.client import (
    RemoteError,
    RemoteObservation,
    RemotePolicy,
    RemoteTimeout,
    parse_endpoint,
)
from vote_ctrl.policy.remote.json_arrays import dumps, loads
from vote_ctrl.policy.remote.openvla import OpenvlaTransport
from vote_ctrl.policy.remote.settings import RemoteConfig
from vote_ctrl.serve.openvla import OpenvlaServer
from vote_ctrl.serve.policy import Busy, PolicyRequest, ServedPolicy

INSTRUCTION = "pick up the red cube"
TIMEOUT_S = 10.0  # socket timeouts of the tests: a hang fails a test instead of the suite


# -- fixtures -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def policy(served: ServedPolicy) -> ServedPolicy:
    """The session's served policy (tests/conftest.py), loaded once for every file."""
    return served


@contextlib.contextmanager
def serving(policy: ServedPolicy, **kw: Any) -> Iterator[OpenvlaServer]:
    server = OpenvlaServer(policy, port=0, **kw).start()
    try:
        yield server
    finally:
        server.shutdown()


@pytest.fixture(scope="module")
def server(policy: ServedPolicy) -> Iterator[OpenvlaServer]:
    with serving(policy) as s:
        yield s


@pytest.fixture(scope="module")
def oft_server(policy: ServedPolicy) -> Iterator[OpenvlaServer]:
    with serving(policy, variant="oft") as s:
        yield s


def _url(server: OpenvlaServer, path: str = "/act") -> str:
    return f"http://127.0.0.1:{server.port}{path}"


def _inputs(seed: int = 7, side: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An image, a wrist image (uint8 [side, side, 3]) and a state (float32 [7]); the same for
    the same seed in any process."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
    state = rng.normal(scale=0.3, size=7).astype(np.float32)
    return image, wrist, state


def _expected(
    policy: ServedPolicy, image: Any, wrist: Any, state: Any, text: str = INSTRUCTION
) -> np.ndarray:
    """The chunk (float32 [8, 7]) the checkpoint itself predicts for this observation."""
    obs = policy.check(PolicyRequest(image, wrist, state, text))
    return np.asarray(policy.policy.predict(obs), dtype=np.float32)


def _body(**payload: Any) -> bytes:
    return dumps(payload)


def _good_body(seed: int = 1) -> bytes:
    image, wrist, state = _inputs(seed, 64)
    return _body(image=image, wrist_image=wrist, state=state, instruction=INSTRUCTION)


def _assert_serves(server: OpenvlaServer) -> None:
    """The server still answers a good request."""
    r = requests.post(_url(server), data=_good_body(), timeout=TIMEOUT_S)
    assert r.status_code == 200, r.headers
    action = json_numpy.loads(r.text)
    assert action.shape == (7,) and action.dtype == np.float32


def _raw(port: int, data: bytes, *, wait_s: float = TIMEOUT_S) -> bytes:
    """Send ``data`` on a new connection, then read until the server closes it."""
    with socket.create_connection(("127.0.0.1", port), timeout=wait_s) as s:
        s.sendall(data)
        return _read_all(s)


def _read_all(s: socket.socket) -> bytes:
    out = b""
    with contextlib.suppress(ConnectionResetError):
        while chunk := s.recv(65536):
            out += chunk
    return out


def _status(response: bytes) -> int:
    return int(response.split(b" ", 2)[1]) if response.startswith(b"HTTP/1.") else 0


# -- (a) an OpenVLA-style client ----------------------------------------------------------------
CLIENT = """
import json, sys
import json_numpy
json_numpy.patch()
import numpy as np
import requests

rng = np.random.default_rng(7)
image = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
wrist = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
state = rng.normal(scale=0.3, size=7).astype(np.float32)
action = requests.post(
    f"http://127.0.0.1:{sys.argv[1]}/act",
    json={"image": image, "wrist_image": wrist, "state": state,
          "instruction": "pick up the red cube"},
).json()
print(json_numpy.dumps({"type": type(action).__name__, "action": action}))
"""


def test_openvla_docstring_client_gets_the_first_action(
    policy: ServedPolicy, server: OpenvlaServer
) -> None:
    """The way OpenVLA's deploy.py docstring shows (json_numpy.patch(), requests.post(json=...)
    ... .json()), in its own process (patching is process-global)."""
    out = subprocess.run(
        [sys.executable, "-c", CLIENT, str(server.port)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    got = json_numpy.loads(out.stdout)
    assert got["type"] == "ndarray"
    action = got["action"]
    assert action.shape == (7,) and action.dtype == np.float32
    image, wrist, state = _inputs(7)
    np.testing.assert_array_equal(action, _expected(policy, image, wrist, state)[0])


def test_openvla_body_without_wrist_or_state_is_refused_naming_the_field(
    policy: ServedPolicy, server: OpenvlaServer
) -> None:
    image, wrist, state = _inputs(3, 64)
    before = policy.stats.answered
    for body, field in [
        (_body(image=image, state=state, instruction=INSTRUCTION), "wrist image"),
        (_body(image=image, wrist_image=wrist, instruction=INSTRUCTION), "state"),
        (_body(wrist_image=wrist, state=state, instruction=INSTRUCTION), "image: missing"),
        (_body(image=image, wrist_image=wrist, state=state), "instruction: missing"),
        (
            _body(
                image=image, wrist_image=wrist, state=state, instruction=INSTRUCTION, unnorm_key=3
            ),
            "unnorm_key",
        ),
    ]:
        r = requests.post(_url(server), data=body, timeout=TIMEOUT_S)
        assert r.status_code == 400
        assert r.json() == "error"
        assert field in r.headers["X-Error"]
    assert policy.stats.answered == before
    # unnorm_key as a string is accepted (and ignored: the checkpoint's own statistics)
    r = requests.post(
        _url(server),
        data=_body(
            image=image, wrist_image=wrist, state=state, instruction=INSTRUCTION, unnorm_key="x"
        ),
        timeout=TIMEOUT_S,
    )
    assert r.status_code == 200
    np.testing.assert_array_equal(
        json_numpy.loads(r.text), _expected(policy, image, wrist, state)[0]
    )


# -- (b) the encoded form -----------------------------------------------------------------------
def test_encoded_body_gets_an_encoded_answer(policy: ServedPolicy, server: OpenvlaServer) -> None:
    image, wrist, state = _inputs(11, 64)
    inner = json_numpy.dumps(
        {"image": image, "wrist_image": wrist, "state": state, "instruction": INSTRUCTION}
    )
    r = requests.post(_url(server), data=json.dumps({"encoded": inner}), timeout=TIMEOUT_S)
    assert r.status_code == 200
    text = r.json()  # a JSON string holding the json-numpy answer
    assert isinstance(text, str)
    action = json_numpy.loads(text)
    np.testing.assert_array_equal(action, _expected(policy, image, wrist, state)[0])
    for bad in ({"encoded": inner, "image": 1}, {"encoded": 5}, {"encoded": "{nope"}):
        r = requests.post(_url(server), data=json.dumps(bad), timeout=TIMEOUT_S)
        assert r.status_code == 400 and r.json() == "error"


# -- (c) the OFT variant ------------------------------------------------------------------------
def test_oft_variant_answers_the_whole_chunk(
    policy: ServedPolicy, oft_server: OpenvlaServer
) -> None:
    image, wrist, state = _inputs(5, 64)
    body = json_numpy.dumps(
        {
            "full_image": image,
            "wrist_image_left": wrist,
            "state": state,
            "instruction": INSTRUCTION,
        }
    )
    r = requests.post(_url(oft_server), data=body, timeout=TIMEOUT_S)
    assert r.status_code == 200
    chunk = json_numpy.loads(r.text)
    assert isinstance(chunk, list) and len(chunk) == 8
    assert all(a.shape == (7,) and a.dtype == np.float32 for a in chunk)
    np.testing.assert_array_equal(np.stack(chunk), _expected(policy, image, wrist, state))
    assert float(r.headers["X-Infer-Ms"]) > 0
    meta = requests.get(_url(oft_server, "/metadata"), timeout=TIMEOUT_S).json()
    assert meta["variant"] == "oft" and meta["chunk_size"] == 8
    r = requests.post(_url(oft_server), data=_good_body(), timeout=TIMEOUT_S)
    assert r.status_code == 400 and "full_image: missing" in r.headers["X-Error"]


# -- (d) our transport + RemotePolicy -----------------------------------------------------------
def _observation(seed: int = 21) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        step=0,
        t_obs_s=0.0,
        instruction=INSTRUCTION,
        images={
            MAIN_CAMERA: rng.integers(0, 256, (120, 160, 3), dtype=np.uint8),
            WRIST_CAMERA: rng.integers(0, 256, (96, 96, 3), dtype=np.uint8),
        },
        proprio=rng.normal(scale=0.3, size=7),
    )


@pytest.mark.parametrize(("variant", "chunk"), [("openvla", 1), ("oft", 8)])
def test_remote_policy_over_our_server(
    policy: ServedPolicy,
    server: OpenvlaServer,
    oft_server: OpenvlaServer,
    variant: str,
    chunk: int,
) -> None:
    remote = dataclasses.replace(RemoteConfig(), variant=variant)
    srv = server if variant == "openvla" else oft_server
    rp = RemotePolicy(
        OpenvlaTransport(parse_endpoint(f"http://127.0.0.1:{srv.port}"), remote), remote
    )
    try:
        assert rp.endpoint.path == "/act"
        assert rp.chunk_size == chunk
        assert rp.image_size == (64, 64) and rp.wrist_size == (64, 64)  # from /metadata
        obs = _observation()
        actions = rp.predict(obs)
        assert actions.shape == (chunk, 7)
        sent = rp.prepare(obs)
        want = _expected(policy, sent.image, sent.wrist, sent.state.astype(np.float32))
        np.testing.assert_array_equal(actions, want[:chunk].astype(np.float64))
        assert math.isfinite(rp.server_infer_s) and rp.server_infer_s > 0
        info = rp.info()
        assert info["answers"] == 1 and info["bytes_sent"] > 2 * 64 * 64 * 3
        assert info["bytes_received"] > 0
        np.testing.assert_array_equal(rp.predict(obs), actions)  # a kept-alive connection
    finally:
        rp.close()


def test_transport_sends_only_openvla_keys_to_a_plain_server() -> None:
    """Without metadata (a plain OpenVLA server): image, instruction, unnorm_key; no wrist
    image or state it never asked for."""
    seen: list[dict[str, Any]] = []

    def answer(conn: socket.socket, method: str, path: str, body: bytes) -> bool:
        if path == "/metadata":
            _send(conn, 404, b'{"detail":"Not Found"}')
            return True
        seen.append(loads(body))
        _send(conn, 200, dumps(np.arange(7, dtype=np.float32)))
        return True

    remote = dataclasses.replace(RemoteConfig(), unnorm_key="bridge_orig")
    with RawServer(answer) as srv:
        rp = RemotePolicy(OpenvlaTransport(parse_endpoint(srv.url), remote), remote)
        try:
            assert rp.chunk_size == 1 and rp.image_size == (224, 224) and rp.wrist_size is None
            actions = rp.predict(_observation())
        finally:
            rp.close()
    np.testing.assert_array_equal(actions, [np.arange(7)])
    assert sorted(seen[0]) == ["image", "instruction", "unnorm_key"]
    assert seen[0]["image"].shape == (224, 224, 3) and seen[0]["unnorm_key"] == "bridge_orig"
    assert math.isnan(rp.server_infer_s)


def test_token_is_required_and_sent(policy: ServedPolicy) -> None:
    with serving(policy, token="s3cret") as srv:
        url = _url(srv)
        before = dataclasses.replace(policy.stats)
        r1 = requests.post(url, data=_good_body(), timeout=TIMEOUT_S)
        r2 = requests.post(
            url, data=_good_body(), headers={"Authorization": "Bearer nope"}, timeout=TIMEOUT_S
        )
        r3 = requests.get(_url(srv, "/metadata"), timeout=TIMEOUT_S)
        assert (r1.status_code, r2.status_code, r3.status_code) == (401, 401, 401)
        assert r1.json() == "error" and "token" in r1.headers["X-Error"]
        assert policy.stats.requests == before.requests  # never reached the policy
        assert policy.stats.unauthorized == before.unauthorized + 3
        assert requests.get(_url(srv, "/healthz"), timeout=TIMEOUT_S).text == "OK\n"

        remote = RemoteConfig()
        with pytest.raises(RemoteError, match=r"token.*VOTE_CTRL_TOKEN"):
            OpenvlaTransport(parse_endpoint(url), remote, "wrong").connect(2.0)
        rp = RemotePolicy(OpenvlaTransport(parse_endpoint(url), remote, "s3cret"), remote)
        try:
            assert rp.predict(_observation()).shape == (1, 7)
        finally:
            rp.close()


# -- the server's routes ------------------------------------------------------------------------
def test_routes_health_metadata_404_405(policy: ServedPolicy, server: OpenvlaServer) -> None:
    r = requests.get(_url(server, "/healthz"), timeout=TIMEOUT_S)
    assert r.status_code == 200 and r.text == "OK\n"
    meta = requests.get(_url(server, "/metadata"), timeout=TIMEOUT_S).json()
    assert meta["protocol"] == "openvla" and meta["variant"] == "openvla"
    assert meta["chunk_size"] == 1 and meta["model_chunk_size"] == 8
    assert meta["image_size"] == [64, 64] and meta["state_dim"] == 7
    assert requests.get(_url(server, "/nope"), timeout=TIMEOUT_S).status_code == 404
    r = requests.get(_url(server), timeout=TIMEOUT_S)
    assert r.status_code == 405 and r.headers["Allow"] == "POST"
    assert requests.put(_url(server), data=b"{}", timeout=TIMEOUT_S).status_code == 405
    assert requests.delete(_url(server, "/healthz"), timeout=TIMEOUT_S).status_code == 405
    assert requests.post(_url(server, "/metadata"), data=b"", timeout=TIMEOUT_S).status_code == 405
    _assert_serves(server)


def test_model_failure_is_500_and_busy_is_503(
    policy: ServedPolicy, server: OpenvlaServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    def boom(obs: Any) -> Any:
        raise RuntimeError("CUDA fell over")

    with monkeypatch.context() as m:
        m.setattr(policy.policy, "predict", boom)
        r = requests.post(_url(server), data=_good_body(), timeout=TIMEOUT_S)
    assert r.status_code == 500 and r.json() == "error" and "failed" in r.headers["X-Error"]

    def busy() -> None:
        raise Busy("busy: test")

    with monkeypatch.context() as m:
        m.setattr(policy._gate, "acquire", busy)
        r = requests.post(_url(server), data=_good_body(), timeout=TIMEOUT_S)
    assert r.status_code == 503 and "busy" in r.headers["X-Error"]
    _assert_serves(server)


# -- (e) hostile clients ------------------------------------------------------------------------
def test_oversized_content_length_is_413_unread(server: OpenvlaServer) -> None:
    head = b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: 999999999\r\n\r\n"
    response = _raw(server.port, head)
    assert _status(response) == 413 and b"X-Error:" in response
    _assert_serves(server)


def test_missing_length_or_chunked_body_is_411(server: OpenvlaServer) -> None:
    r = requests.post(_url(server), data=iter([b'{"a":', b"1}"]), timeout=TIMEOUT_S)
    assert r.status_code == 411 and "chunked" in r.headers["X-Error"]
    assert _status(_raw(server.port, b"POST /act HTTP/1.1\r\nHost: x\r\n\r\n")) == 411
    response = _raw(server.port, b"POST /act HTTP/1.1\r\nContent-Length: 1x\r\n\r\n1x")
    assert _status(response) == 400
    _assert_serves(server)


def test_malformed_json_is_400(server: OpenvlaServer) -> None:
    for body, words in [
        (b"{nope", "not JSON"),
        (b"\xff\xff", "UTF-8"),
        (b"[1, 2]", "JSON object"),
        (b"[" * 10_000, "deeper"),
    ]:
        r = requests.post(_url(server), data=body, timeout=TIMEOUT_S)
        assert r.status_code == 400 and r.json() == "error"
        assert words in r.headers["X-Error"]
    assert _status(_raw(server.port, b"GARBAGE\r\n\r\n")) == 400
    _assert_serves(server)


@pytest.mark.parametrize("dtype", ["|O", "<c8", "<U1", "|S1", "|V1"])
def test_refused_dtype_is_400(server: OpenvlaServer, dtype: str) -> None:
    n = 64 * 64 * 3
    fake = {"__numpy__": base64.b64encode(b"\0" * n * np.dtype(dtype).itemsize).decode()}
    fake["dtype"] = dtype
    body = json.dumps({"image": fake | {"shape": [64, 64, 3]}, "instruction": INSTRUCTION}).encode()
    r = requests.post(_url(server), data=body, timeout=TIMEOUT_S)
    assert r.status_code == 400 and "not allowed" in r.headers["X-Error"]
    _assert_serves(server)


@pytest.mark.parametrize(
    "image",
    [np.zeros((64, 64), np.uint8), np.zeros((64, 64, 4), np.uint8), np.zeros((8, 8, 3), np.int16)],
)
def test_wrong_image_is_400_naming_image(server: OpenvlaServer, image: np.ndarray) -> None:
    _, wrist, state = _inputs(1, 64)
    body = _body(image=image, wrist_image=wrist, state=state, instruction=INSTRUCTION)
    r = requests.post(_url(server), data=body, timeout=TIMEOUT_S)
    assert r.status_code == 400 and "image" in r.headers["X-Error"]
    _assert_serves(server)


def test_trickled_body_and_head_are_cut_off(policy: ServedPolicy) -> None:
    """A client that sends its body (or its headers) a byte at a time gets 408 (or a closed
    connection) after read_timeout_s in total, and the server serves the next request."""
    with serving(policy, read_timeout_s=0.5) as srv:
        for start, drip in [
            (b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: 1000\r\n\r\n", b"{"),
            (b"POST /act HTTP/1.1\r\n", b"X"),
        ]:
            t0 = time.monotonic()
            with socket.create_connection(("127.0.0.1", srv.port), timeout=TIMEOUT_S) as s:
                s.sendall(start)
                response = b""
                while time.monotonic() - t0 < 8.0:
                    if select.select([s], [], [], 0.1)[0]:
                        response = _read_all(s)
                        break
                    try:
                        s.sendall(drip)
                    except OSError:
                        break
            assert _status(response) in (408, 0), response[:100]
            assert time.monotonic() - t0 < 8.0
        _assert_serves(srv)


def test_silent_client_is_closed_and_does_not_block_others(policy: ServedPolicy) -> None:
    with serving(policy, read_timeout_s=0.5) as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=TIMEOUT_S) as s:
            _assert_serves(srv)  # while the silent one is open
            t0 = time.monotonic()
            assert _read_all(s) == b""  # closed by the server, unanswered
            assert time.monotonic() - t0 < 8.0
        _assert_serves(srv)


def test_connections_over_the_limit_get_503(policy: ServedPolicy) -> None:
    with serving(policy, max_connections=2, read_timeout_s=5.0) as srv:
        held = [socket.create_connection(("127.0.0.1", srv.port), timeout=TIMEOUT_S) for _ in "ab"]
        try:
            deadline = time.monotonic() + TIMEOUT_S
            while srv._server._served < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            r = requests.post(_url(srv), data=_good_body(), timeout=TIMEOUT_S)
            assert r.status_code == 503 and "max_connections" in r.headers["X-Error"]
        finally:
            for s in held:
                s.close()
        deadline = time.monotonic() + TIMEOUT_S
        while srv._server._served > 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        _assert_serves(srv)


def test_keep_alive_and_pipelined_requests(server: OpenvlaServer) -> None:
    body = _good_body()
    one = b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n%s" % (len(body), body)
    last = b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    response = _raw(server.port, one + one + last)
    assert response.count(b"HTTP/1.1 200 OK") == 3 and response.endswith(b"OK\n")


def test_expect_100_continue_only_after_the_checks(policy: ServedPolicy) -> None:
    body = _good_body()
    head = b"POST /act HTTP/1.1\r\nHost: x\r\nExpect: 100-continue\r\nContent-Length: %d\r\n%s\r\n"
    with serving(policy, token="t") as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=TIMEOUT_S) as s:
            s.sendall(head % (len(body), b"Authorization: Bearer t\r\n"))
            assert s.recv(4096) == b"HTTP/1.1 100 Continue\r\n\r\n"
            s.sendall(body)
            assert s.recv(4096).startswith(b"HTTP/1.1 200 OK")
        assert _status(_raw(srv.port, head % (len(body), b""))) == 401  # no 100 first


def test_a_body_on_a_get_closes_the_connection(server: OpenvlaServer) -> None:
    response = _raw(
        server.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n\r\nGET /"
    )
    assert response.count(b"HTTP/1.1") == 1 and b"Connection: close" in response


def test_shutdown_closes_kept_alive_connections(policy: ServedPolicy) -> None:
    srv = OpenvlaServer(policy, port=0).start()
    with socket.create_connection(("127.0.0.1", srv.port), timeout=TIMEOUT_S) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        response = b""
        while not response.endswith(b"\r\n\r\nOK\n"):
            chunk = s.recv(4096)
            assert chunk, response
            response += chunk
        assert response.startswith(b"HTTP/1.1 200 OK") and b"Connection: close" not in response
        srv.shutdown()
        assert _read_all(s) == b""  # the kept-alive connection was closed
    with pytest.raises(requests.ConnectionError):
        requests.get(_url(srv, "/healthz"), timeout=TIMEOUT_S)


# -- (f) hostile servers ------------------------------------------------------------------------
Answerer = Callable[[socket.socket, str, str, bytes], bool]


def _send(conn: socket.socket, status: int, body: bytes, extra: str = "") -> None:
    head = f"HTTP/1.1 {status} X\r\nContent-Length: {len(body)}\r\n{extra}\r\n"
    conn.sendall(head.encode() + body)


class RawServer:
    """127.0.0.1, any port; reads each request (head and Content-Length body) and lets
    ``answer(conn, method, path, body)`` reply (False: close the connection). ``/metadata``
    goes to ``answer`` too. Every connection is closed at exit."""

    def __init__(self, answer: Answerer) -> None:
        self.answer = answer
        self.stop = threading.Event()
        self._sock = socket.create_server(("127.0.0.1", 0))
        self._sock.settimeout(0.05)
        self.port = self._sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}/act"
        self._conns: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._acceptor = threading.Thread(target=self._accept, daemon=True)

    def __enter__(self) -> RawServer:
        self._acceptor.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self._acceptor.join(TIMEOUT_S)
        self._sock.close()
        for c in self._conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        for t in self._threads:
            t.join(TIMEOUT_S)

    def _accept(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            conn.settimeout(TIMEOUT_S)
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            self._conns.append(conn)
            self._threads.append(t)
            t.start()

    def _serve(self, conn: socket.socket) -> None:
        buf = b""
        with conn, contextlib.suppress(OSError):
            while not self.stop.is_set():
                while b"\r\n\r\n" not in buf:
                    chunk = conn.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                head, buf = buf.split(b"\r\n\r\n", 1)
                lines = head.decode("latin-1").split("\r\n")
                method, path, _ = lines[0].split(" ", 2)
                length = 0
                for line in lines[1:]:
                    name, _, value = line.partition(":")
                    if name.strip().lower() == "content-length":
                        length = int(value)
                while len(buf) < length:
                    chunk = conn.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                body, buf = buf[:length], buf[length:]
                if not self.answer(conn, method, path, body):
                    return


def _metadata_404(conn: socket.socket, path: str) -> bool:
    if path == "/metadata":
        _send(conn, 404, b"")
        return True
    return False


def _answering(body: bytes, status: int = 200, extra: str = "") -> Answerer:
    def answer(conn: socket.socket, method: str, path: str, _body: bytes) -> bool:
        if _metadata_404(conn, path):
            return True
        _send(conn, status, body, extra)
        return True

    return answer


def _transport(url: str, **remote: Any) -> OpenvlaTransport:
    t = OpenvlaTransport(parse_endpoint(url), dataclasses.replace(RemoteConfig(), **remote))
    assert t.connect(2.0) == {}
    return t


def _remote_obs() -> RemoteObservation:
    image = np.zeros((8, 8, 3), np.uint8)
    return RemoteObservation(image, None, np.zeros(7), INSTRUCTION)


@pytest.mark.parametrize(
    ("body", "words"),
    [
        (b'"error"', "answered 'error'"),
        (json.dumps('"error"').encode(), "answered 'error'"),  # the encoded form of it
        (b'"something else"', "not JSON|a string"),
        (b'{"actions": [1, 2]}', "expected an array"),
        (b"42", "expected an array"),
        (b"null", "expected an array"),
        (b"[]", "empty list"),
        (b"<html>oops</html>", "bad answer"),
        (dumps(np.zeros((2, 7), np.float32)), "remote.variant = 'oft'"),
        (dumps(np.zeros((), np.float32)), "shape"),
        (dumps(np.zeros(7, bool)), "real numbers"),
        (
            json.dumps({"__numpy__": "AAAAAAAAAAA=", "dtype": "<c8", "shape": [1]}).encode(),
            "not allowed",
        ),
    ],
)
def test_bad_answers_are_remote_errors(body: bytes, words: str) -> None:
    with RawServer(_answering(body)) as srv:
        t = _transport(srv.url)
        try:
            with pytest.raises(RemoteError, match=words) as info:
                t.request(_remote_obs(), 2.0)
            assert not isinstance(info.value, RemoteTimeout)
        finally:
            t.close()


def test_oft_answers_list_chunk_or_array_and_ragged_is_refused() -> None:
    rows = [np.full(7, i, np.float32) for i in range(4)]
    for body, shape in [
        (dumps(rows), (4, 7)),
        (dumps(np.zeros((3, 7), np.float64)), (3, 7)),
        (json.dumps([[0.0] * 7, [1.0] * 7]).encode(), (2, 7)),
        (json.dumps(json_numpy.dumps(rows)).encode(), (4, 7)),  # encoded form
    ]:
        with RawServer(_answering(body)) as srv:
            t = _transport(srv.url, variant="oft")
            try:
                answer = t.request(_remote_obs(), 2.0)
            finally:
                t.close()
        assert answer.actions.shape == shape
    with RawServer(_answering(dumps([np.zeros(7), np.zeros(6)]))) as srv:
        t = _transport(srv.url, variant="oft")
        with pytest.raises(RemoteError, match="ragged"):
            t.request(_remote_obs(), 2.0)
        t.close()


def test_http_error_status_carries_its_message() -> None:
    with RawServer(_answering(b'"error"', 400, "X-Error: bad request: image: wrong\r\n")) as srv:
        t = _transport(srv.url)
        with pytest.raises(RemoteError, match=r"HTTP 400.*image: wrong"):
            t.request(_remote_obs(), 2.0)
        t.close()
    with RawServer(_answering(b"Internal Server Error", 500)) as srv:
        t = _transport(srv.url)
        with pytest.raises(RemoteError, match=r"HTTP 500.*Internal Server Error"):
            t.request(_remote_obs(), 2.0)
        t.close()


def test_nan_actions_pass_through_to_the_planner() -> None:
    """NaN is the planner's to reject (chunk validation), not the wire's."""
    nan = np.full(7, np.nan, np.float32)
    with RawServer(_answering(dumps(nan), extra="X-Infer-Ms: 12.5\r\n")) as srv:
        remote = RemoteConfig()
        rp = RemotePolicy(OpenvlaTransport(parse_endpoint(srv.url), remote), remote)
        try:
            actions = rp.predict(_observation())
        finally:
            rp.close()
    assert actions.shape == (1, 7) and np.isnan(actions).all()
    assert rp.server_infer_s == pytest.approx(0.0125)


def test_answer_over_max_response_bytes_is_refused() -> None:
    # announced by Content-Length: refused unread
    big = dumps(np.zeros(4096, np.float32))
    with RawServer(_answering(big)) as srv:
        t = _transport(srv.url, max_response_bytes=1024)
        with pytest.raises(RemoteError, match="announces"):
            t.request(_remote_obs(), 2.0)
        t.close()

    # no Content-Length (read until close): reading stops at the limit
    total = 64 << 20
    sent = [0]

    def flood(conn: socket.socket, method: str, path: str, body: bytes) -> bool:
        if _metadata_404(conn, path):
            return True
        conn.sendall(b"HTTP/1.1 200 OK\r\nConnection: close\r\n\r\n")
        piece = b" " * 65536
        with contextlib.suppress(OSError):
            while sent[0] < total:
                conn.sendall(piece)
                sent[0] += len(piece)
        return False

    with RawServer(flood) as srv:
        t = _transport(srv.url, max_response_bytes=1024)
        with pytest.raises(RemoteError, match="larger than 1024"):
            t.request(_remote_obs(), 5.0)
        t.close()
    assert sent[0] < total


@pytest.mark.parametrize("where", ["never", "head", "body"])
def test_silent_or_trickling_server_times_out(where: str) -> None:
    """A server that never answers, or trickles its status line or its body a byte at a time
    forever: RemoteTimeout within the deadline (plus slack)."""

    def answer(conn: socket.socket, method: str, path: str, body: bytes) -> bool:
        if _metadata_404(conn, path):
            return True
        if where == "never":
            stop.wait(TIMEOUT_S)
            return False
        data = b"HTTP/1.1 200 OK\r\n" if where == "head" else b""
        if where == "body":
            conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: 1000000\r\n\r\n")
        with contextlib.suppress(OSError):
            while not stop.wait(0.02):
                conn.sendall(data[:1] or b" ")
                data = data[1:] + data[:1]
        return False

    with RawServer(answer) as srv:
        stop = srv.stop
        t = _transport(srv.url)
        t0 = time.monotonic()
        with pytest.raises(RemoteTimeout):
            t.request(_remote_obs(), 1.0)
        assert time.monotonic() - t0 < 2.0
        t.close()


def test_server_closing_mid_answer_is_remote_error() -> None:
    def answer(conn: socket.socket, method: str, path: str, body: bytes) -> bool:
        if _metadata_404(conn, path):
            return True
        conn.sendall(b'HTTP/1.1 200 OK\r\nContent-Length: 1000\r\n\r\n{"__nump')
        return False

    with RawServer(answer) as srv:
        t = _transport(srv.url)
        with pytest.raises(RemoteError, match="broke off") as info:
            t.request(_remote_obs(), 2.0)
        assert not isinstance(info.value, RemoteTimeout)
        t.close()


def test_connection_refused_names_the_url() -> None:
    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/act"
    t = OpenvlaTransport(parse_endpoint(url), RemoteConfig())
    with pytest.raises(RemoteError, match=f"127.0.0.1:{port}.*refused"):
        t.connect(2.0)
    with pytest.raises(RemoteError, match="not connected"):
        t.request(_remote_obs(), 1.0)


@pytest.mark.parametrize(
    ("status", "body", "meta"),
    [
        (404, b'{"detail":"Not Found"}', {}),
        (405, b"", {}),
        (200, b"<html>hello</html>", {}),
        (200, b"[1, 2]", {}),
        (200, b'{"chunk_size": 4, "cameras": ["main"]}', {"chunk_size": 4, "cameras": ["main"]}),
    ],
)
def test_metadata_route(status: int, body: bytes, meta: dict[str, Any]) -> None:
    def answer(conn: socket.socket, method: str, path: str, _body: bytes) -> bool:
        assert (method, path) == ("GET", "/metadata")
        _send(conn, status, body)
        return True

    with RawServer(answer) as srv:
        t = OpenvlaTransport(parse_endpoint(srv.url), RemoteConfig())
        assert t.connect(2.0) == meta
        t.close()


def test_metadata_refusals_and_timeout() -> None:
    with RawServer(lambda conn, m, p, b: _send(conn, 403, b"no") or True) as srv:
        t = OpenvlaTransport(parse_endpoint(srv.url), RemoteConfig())
        with pytest.raises(RemoteError, match=r"HTTP 403.*token"):
            t.connect(2.0)
    with RawServer(lambda conn, m, p, b: _send(conn, 502, b"bad gateway") or True) as srv:
        t = OpenvlaTransport(parse_endpoint(srv.url), RemoteConfig())
        with pytest.raises(RemoteError, match="HTTP 502"):
            t.connect(2.0)

    def silent(conn: socket.socket, method: str, path: str, body: bytes) -> bool:
        srv.stop.wait(TIMEOUT_S)
        return False

    with RawServer(silent) as srv:
        t = OpenvlaTransport(parse_endpoint(srv.url), RemoteConfig())
        t0 = time.monotonic()
        with pytest.raises(RemoteTimeout, match="/metadata"):
            t.connect(0.5)
        assert time.monotonic() - t0 < 1.5
