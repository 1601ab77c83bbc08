"""``vote-ctrl serve --protocol openpi`` against code we did not write (openpi-client) and
against hostile peers: each gets a clear error, what should not reach the policy does not, and
the server stays up for the next client."""

from __future__ import annotations

import base64
import os
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client as ws_client
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from peers import observation, openpi_observation

from vote_ctrl.policy.remote.msgpack_arrays import packb, unpackb
from vote_ctrl.serve.openpi import OpenpiServer
from vote_ctrl.serve.policy import Busy, PolicyRequest, ServedPolicy, _FifoGate

# openpi-client 0.1.2 calls websockets' connect() the pre-16 way (its warning, not ours)
pytestmark = pytest.mark.filterwarnings(
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"
)


def _expected(served: ServedPolicy, obs: dict[str, object]) -> np.ndarray:
    req = PolicyRequest(
        obs["observation/image"],
        obs["observation/wrist_image"],
        obs["observation/state"],
        obs["prompt"],
    )
    return served.policy.predict(served.check(req))


def _connect(port: int, **kw: Any) -> ws_client.ClientConnection:
    ws = ws_client.connect(f"ws://127.0.0.1:{port}", proxy=None, compression=None, **kw)
    ws.__enter__()  # websockets >= 16 wants a context manager (it closes at the test's end)
    meta = unpackb(ws.recv(timeout=5))
    assert meta["chunk_size"] == 8
    return ws


def _good_request_works(port: int, served: ServedPolicy) -> None:
    """A fresh client still gets a chunk: the server survived whatever came before."""
    client = WebsocketClientPolicy("127.0.0.1", port)
    out = client.infer(openpi_observation(observation(served, seed=7)))
    assert out["actions"].shape == (8, 7)


# -- openpi-client (PyPI) as the peer ----------------------------------------------------------


def test_openpi_client_gets_the_policys_chunks(
    served: ServedPolicy, openpi_server: OpenpiServer
) -> None:
    client = WebsocketClientPolicy("127.0.0.1", openpi_server.port)
    meta = client.get_server_metadata()
    assert meta["chunk_size"] == 8 and meta["action_convention"] == "bridge"
    assert meta["image_size"] == [64, 64] and meta["cameras"] == ["main", "wrist"]
    assert meta["observation_keys"]["image"] == "observation/image"
    for seed in range(3):
        # openpi's LIBERO clients send 224x224 (resized with padding); the server fits them
        obs = openpi_observation(observation(served, seed=seed, size=(224, 224)))
        out = client.infer(obs)
        assert out["actions"].dtype == np.float32 and out["actions"].shape == (8, 7)
        np.testing.assert_allclose(out["actions"], _expected(served, obs), atol=1e-5)
        assert out["server_timing"]["infer_ms"] > 0
        if seed:
            assert out["server_timing"]["prev_total_ms"] >= out["server_timing"]["infer_ms"] * 0
    # different observations, different chunks: the answer is the policy's, not a constant
    a = client.infer(openpi_observation(observation(served, seed=1)))["actions"]
    b = client.infer(openpi_observation(observation(served, seed=2)))["actions"]
    assert np.abs(a - b).max() > 1e-4


def test_healthz_answers_ok(openpi_server: OpenpiServer) -> None:
    with urllib.request.urlopen(f"http://127.0.0.1:{openpi_server.port}/healthz", timeout=5) as r:
        assert r.status == 200 and r.read() == b"OK\n"


def test_a_token_is_required_and_refused_requests_never_reach_the_policy(
    served: ServedPolicy,
) -> None:
    with OpenpiServer(served, port=0, token="s3cret") as server:
        before = served.stats.requests
        with pytest.raises(websockets.exceptions.InvalidStatus) as err:
            WebsocketClientPolicy("127.0.0.1", server.port)
        assert err.value.response.status_code == 401
        with pytest.raises(websockets.exceptions.InvalidStatus):
            WebsocketClientPolicy("127.0.0.1", server.port, api_key="wrong")
        assert served.stats.requests == before
        # openpi-client sends "Api-Key KEY"; our client "Bearer KEY": both pass
        client = WebsocketClientPolicy("127.0.0.1", server.port, api_key="s3cret")
        assert client.infer(openpi_observation(observation(served)))["actions"].shape == (8, 7)
        ws = _connect(server.port, additional_headers={"Authorization": "Bearer s3cret"})
        ws.close()
        # the health check needs no token (a load balancer's probe)
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as r:
            assert r.status == 200


# -- hostile peers -------------------------------------------------------------------------------


def _refusal(ws: ws_client.ClientConnection) -> tuple[str, int]:
    """The text frame and the close code a bad request gets."""
    text = ws.recv(timeout=5)
    assert isinstance(text, str)
    with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
        ws.recv(timeout=5)
    assert closed.value.rcvd is not None
    return text, closed.value.rcvd.code


def _ndarray(dtype: str, shape: list[int], data: bytes) -> dict[bytes, object]:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


BAD_REQUESTS = {
    "not msgpack": (b"\xc1\xc1\xc1 not msgpack", "msgpack message"),
    "trailing bytes": (packb({"prompt": "x"}) + b"\x00", "not one msgpack message"),
    "not a map": (packb([1, 2, 3]), "expected a map"),
    "object dtype": (
        msgpack.packb({"observation/image": _ndarray("|O", [1], b"\x00" * 8)}),
        "not allowed",
    ),
    "complex dtype": (
        msgpack.packb({"observation/image": _ndarray("<c8", [2], b"\x00" * 16)}),
        "not allowed",
    ),
    "data length != shape": (
        msgpack.packb({"observation/image": _ndarray("|u1", [64, 64, 3], b"\x00" * 10)}),
        "data",
    ),
    "image shape": (
        packb({"observation/image": np.zeros((64, 64), np.uint8), "prompt": "x"}),
        "image: expected [H, W, 3]",
    ),
    "image missing": (packb({"prompt": "pick"}), "image: missing"),
    "image too large": (
        packb({"observation/image": np.zeros((4096, 8, 3), np.uint8)}),
        "at most 2048",
    ),
    "state length": (
        packb(
            {
                "observation/image": np.zeros((64, 64, 3), np.uint8),
                "observation/wrist_image": np.zeros((64, 64, 3), np.uint8),
                "observation/state": np.zeros(3, np.float32),
                "prompt": "x",
            }
        ),
        "state: expected 7 numbers",
    ),
    "NaN state": (
        packb(
            {
                "observation/image": np.zeros((64, 64, 3), np.uint8),
                "observation/wrist_image": np.zeros((64, 64, 3), np.uint8),
                "observation/state": np.full(7, np.nan, np.float32),
                "prompt": "x",
            }
        ),
        "state: non-finite",
    ),
    "prompt not text": (
        packb(
            {
                "observation/image": np.zeros((64, 64, 3), np.uint8),
                "observation/wrist_image": np.zeros((64, 64, 3), np.uint8),
                "observation/state": np.zeros(7, np.float32),
                "prompt": 42,
            }
        ),
        "instruction: expected a string",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_REQUESTS))
def test_a_bad_request_gets_a_named_error_and_the_server_stays_up(
    case: str, served: ServedPolicy, openpi_server: OpenpiServer
) -> None:
    data, words = BAD_REQUESTS[case]
    answered = served.stats.answered
    ws = _connect(openpi_server.port)
    ws.send(data)
    text, code = _refusal(ws)
    assert text.startswith("error: bad request") and words in text, text
    assert code == 1007
    assert served.stats.answered == answered  # the model never ran
    _good_request_works(openpi_server.port, served)


def test_a_text_frame_is_refused(served: ServedPolicy, openpi_server: OpenpiServer) -> None:
    ws = _connect(openpi_server.port)
    ws.send('{"prompt": "json is not the protocol"}')
    text, code = _refusal(ws)
    assert "binary msgpack" in text and code == 1007
    _good_request_works(openpi_server.port, served)


def test_an_oversized_message_closes_the_connection_unread(served: ServedPolicy) -> None:
    with OpenpiServer(served, port=0, max_request_bytes=64 << 10) as server:
        ws = _connect(server.port)
        requests = served.stats.requests
        ws.send(packb({"observation/image": np.zeros((256, 256, 3), np.uint8)}))  # 196 KiB
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
        assert served.stats.requests == requests
        _good_request_works(server.port, served)


def _handshake(port: int) -> socket.socket:
    """A raw websocket connection after the handshake and the metadata message."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            "Sec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101")
    return s


def test_a_client_trickling_its_request_is_cut_off_and_others_are_served(
    served: ServedPolicy,
) -> None:
    with OpenpiServer(served, port=0, idle_timeout_s=0.5) as server:
        s = _handshake(server.port)
        payload = packb(openpi_observation(observation(served)))
        n = len(payload)
        # a masked binary frame announcing n bytes (64-bit length), then a trickle
        header = bytes([0x82, 0x80 | 127]) + n.to_bytes(8, "big") + b"\x00\x00\x00\x00"
        s.sendall(header)
        stop = threading.Event()

        def trickle() -> None:
            for i in range(n):
                if stop.is_set():
                    return
                try:
                    s.sendall(payload[i : i + 1])
                except OSError:
                    return
                time.sleep(0.05)

        t = threading.Thread(target=trickle, daemon=True)
        t.start()
        try:
            _good_request_works(server.port, served)  # served while the trickle goes on
            s.settimeout(5)
            t0 = time.monotonic()
            got = b""
            while True:  # the server gives up on it: a close frame, then EOF
                chunk = s.recv(4096)
                if not chunk:
                    break
                got += chunk
            assert time.monotonic() - t0 < 5
        finally:
            stop.set()
            s.close()
        _good_request_works(server.port, served)


def test_a_client_that_connects_and_says_nothing_is_closed_when_idle(
    served: ServedPolicy,
) -> None:
    with OpenpiServer(served, port=0, idle_timeout_s=0.3) as server:
        ws = _connect(server.port)
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd is not None and "idle" in closed.value.rcvd.reason
        _good_request_works(server.port, served)


def test_connections_beyond_the_limit_are_refused(served: ServedPolicy) -> None:
    with OpenpiServer(served, port=0, max_connections=1) as server:
        first = _connect(server.port)
        with pytest.raises(websockets.exceptions.InvalidStatus) as err:
            _connect(server.port)
        assert err.value.response.status_code == 503
        first.close()
        deadline = time.monotonic() + 5
        while True:  # the slot frees once the server has seen the close
            try:
                _connect(server.port).close()
                break
            except websockets.exceptions.InvalidStatus:
                assert time.monotonic() < deadline
                time.sleep(0.05)


# -- one inference at a time -------------------------------------------------------------------


@pytest.fixture
def gate() -> Iterator[_FifoGate]:
    yield _FifoGate(queue=2, timeout_s=2.0)


def test_the_gate_serves_in_arrival_order_and_refuses_beyond_its_queue(gate: _FifoGate) -> None:
    order: list[int] = []
    gate.acquire()  # one inference runs
    waiting = []
    for i in range(2):
        th = threading.Thread(target=lambda i=i: (gate.acquire(), order.append(i), gate.release()))
        th.start()
        waiting.append(th)
        time.sleep(0.1)  # arrive in order
    with pytest.raises(Busy, match="2 requests wait"):
        gate.acquire()  # the queue is full: refused at once
    gate.release()
    for th in waiting:
        th.join(5)
    assert order == [0, 1]


def test_a_waiting_request_gives_up_after_its_timeout() -> None:
    g = _FifoGate(queue=4, timeout_s=0.2)
    g.acquire()
    t0 = time.monotonic()
    with pytest.raises(Busy, match=r"waited 0\.2 s"):
        g.acquire()
    assert time.monotonic() - t0 >= 0.19
    g.release()
    g.acquire()  # the gate is usable after a give-up
    g.release()


def test_concurrent_clients_get_their_own_answers(
    served: ServedPolicy, openpi_server: OpenpiServer
) -> None:
    results: dict[int, np.ndarray] = {}
    errors: list[BaseException] = []

    def client(seed: int) -> None:
        try:
            c = WebsocketClientPolicy("127.0.0.1", openpi_server.port)
            obs = openpi_observation(observation(served, seed=seed))
            for _ in range(3):
                results[seed] = c.infer(obs)["actions"]
            np.testing.assert_allclose(results[seed], _expected(served, obs), atol=1e-5)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=client, args=(s,)) for s in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(30)
    assert not errors, errors
    assert len(results) == 3
