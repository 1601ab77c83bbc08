"""The loopback delay proxy, with real sockets against a small echo server on 127.0.0.1."""

from __future__ import annotations

import contextlib
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from vote_ctrl.serve.delay_proxy import DelayProxy, ProxyError, main, parse_delay_ms

REPO = Path(__file__).resolve().parents[2]
TIMEOUT_S = 10.0  # socket timeout: a hang fails the test instead of stalling the suite


class EchoServer:
    """Accepts on 127.0.0.1 (port 0), echoes each connection until EOF, then shuts down its
    write side and closes."""

    def __init__(self) -> None:
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.05)
        self.address: tuple[str, int] = self._server.getsockname()[:2]
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._acceptor = threading.Thread(target=self._accept, name="echo-accept", daemon=True)
        self._acceptor.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            conn.settimeout(TIMEOUT_S)
            t = threading.Thread(target=self._echo, args=(conn,), name="echo-conn", daemon=True)
            with self._lock:
                self._conns.append(conn)
                self._threads.append(t)
            t.start()

    def _echo(self, conn: socket.socket) -> None:
        with conn, contextlib.suppress(OSError):
            while data := conn.recv(65536):
                conn.sendall(data)
            conn.shutdown(socket.SHUT_WR)

    def close(self) -> None:
        self._stop.set()
        self._acceptor.join(2.0)
        self._server.close()
        with self._lock:
            conns, threads = list(self._conns), list(self._threads)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        for t in threads:
            t.join(2.0)


@pytest.fixture
def echo() -> Iterator[EchoServer]:
    server = EchoServer()
    try:
        yield server
    finally:
        server.close()


@contextlib.contextmanager
def connect(proxy: DelayProxy) -> Iterator[socket.socket]:
    """A client socket to the proxy, closed on exit."""
    s = socket.create_connection(proxy.address, timeout=TIMEOUT_S)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    with s:
        yield s


def recv_exactly(s: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            break
        buf += chunk
    return bytes(buf)


def recv_until_eof(s: socket.socket) -> bytes:
    buf = bytearray()
    while chunk := s.recv(65536):
        buf += chunk
    return bytes(buf)


def free_port() -> int:
    """A port that nothing listens on (bound, read and closed again)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


def test_round_trip_is_delayed_both_ways_and_bytes_are_unchanged(echo: EchoServer) -> None:
    payload = bytes(range(256)) * 4
    with DelayProxy(echo.address, delay_s=(0.05, 0.05)) as proxy, connect(proxy) as c:
        t0 = time.perf_counter()
        c.sendall(payload)
        got = recv_exactly(c, len(payload))
        elapsed = time.perf_counter() - t0
    assert got == payload
    assert elapsed >= 0.095  # 0.05 s each way; generous lower bound only


def test_jitter_never_reorders_bytes(echo: EchoServer) -> None:
    sent = b"".join(f"msg {i:04d};".encode() for i in range(200))
    with DelayProxy(echo.address, delay_s=(0.0, 0.03), seed=7) as proxy, connect(proxy) as c:
        for i in range(200):
            c.sendall(f"msg {i:04d};".encode())
        got = recv_exactly(c, len(sent))
    assert got == sent


def test_half_close_delivers_the_full_echo_then_eof(echo: EchoServer) -> None:
    payload = b"request body " * 500
    with DelayProxy(echo.address, delay_s=(0.01, 0.02)) as proxy, connect(proxy) as c:
        c.sendall(payload)
        c.shutdown(socket.SHUT_WR)
        got = recv_until_eof(c)  # returns only once the proxy passed the echo server's EOF on
    assert got == payload


def test_refused_upstream_closes_the_client_and_is_counted(echo: EchoServer) -> None:
    with DelayProxy(("127.0.0.1", free_port()), delay_s=(0.0, 0.0)) as proxy:
        with connect(proxy) as c:
            c.settimeout(6.0)  # EOF or reset within 6 s, else TimeoutError fails the test
            try:
                data = c.recv(1)
            except ConnectionResetError:
                data = b""
        assert data == b""
        assert proxy.stats()["refused_upstream"] == 1
        assert proxy.stats()["connections"] == 1
    # Another proxy, towards a live server, works as usual.
    with DelayProxy(echo.address, delay_s=(0.0, 0.0)) as proxy, connect(proxy) as c:
        c.sendall(b"ping")
        assert recv_exactly(c, 4) == b"ping"
        assert proxy.stats()["refused_upstream"] == 0


def test_stats_count_the_bytes_each_way(echo: EchoServer) -> None:
    with DelayProxy(echo.address, delay_s=(0.0, 0.01)) as proxy:
        with connect(proxy) as c:
            c.sendall(b"x" * 1000)
            assert len(recv_exactly(c, 1000)) == 1000
        with connect(proxy) as c:
            c.sendall(b"y" * 234)
            assert len(recv_exactly(c, 234)) == 234
        stats = proxy.stats()
    assert stats == {"connections": 2, "refused_upstream": 0, "bytes_up": 1234, "bytes_down": 1234}


def test_stop_closes_open_connections_and_is_idempotent(echo: EchoServer) -> None:
    proxy = DelayProxy(echo.address, delay_s=(0.0, 0.0)).start()
    try:
        with connect(proxy) as c:
            c.sendall(b"hello")
            assert recv_exactly(c, 5) == b"hello"
            proxy.stop()
            try:
                rest = c.recv(1)
            except ConnectionResetError:
                rest = b""
            assert rest == b""
    finally:
        proxy.stop()
        proxy.stop()
    assert not [t for t in threading.enumerate() if t.name.startswith(f"delay-proxy-{proxy.port}-")]


def test_parse_delay_ms() -> None:
    assert parse_delay_ms("150") == (0.15, 0.15)
    assert parse_delay_ms("100:300") == (0.1, 0.3)
    assert parse_delay_ms("0") == (0.0, 0.0)
    for bad in ("-1", "300:100", "abc", "nan", "1:2:3", "", "inf", "5:nan"):
        with pytest.raises(ProxyError, match="MS or LO:HI") as info:
            parse_delay_ms(bad)
        assert repr(bad) in str(info.value)


def test_bad_delay_and_listen_address_raise_proxy_error(echo: EchoServer) -> None:
    with pytest.raises(ProxyError, match=r"delay_s.*0\.3.*0\.1"):
        DelayProxy(echo.address, delay_s=(0.3, 0.1))
    for bad in ((-0.1, 0.1), (0.0, float("nan")), (0.0, 61.0)):
        with pytest.raises(ProxyError, match="delay_s"):
            DelayProxy(echo.address, delay_s=bad)
    with DelayProxy(echo.address) as proxy, pytest.raises(ProxyError, match=f":{proxy.port}"):
        DelayProxy(echo.address, listen=proxy.address).start()


def test_main_bad_argument_returns_2_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--delay-ms", "x", "--upstream", "127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "MS or LO:HI" in err
    assert err.count("\n") == 1
    assert main(["--upstream", "nowhere"]) == 2
    assert main([]) == 2
    assert main(["--upstream", "127.0.0.1:1", "--seed", "x"]) == 2
    assert capsys.readouterr().err.count("\n") == 3


@pytest.mark.slow
def test_main_forwards_and_exits_0_on_sigterm(echo: EchoServer) -> None:
    port = free_port()
    upstream = f"{echo.address[0]}:{echo.address[1]}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vote_ctrl.serve.delay_proxy", "--upstream", upstream,
         "--listen", f"127.0.0.1:{port}", "--delay-ms", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,  # `-m` imports vote_ctrl from this checkout
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], TIMEOUT_S)
        assert ready, "the proxy printed nothing"
        line = proc.stdout.readline().strip()
        assert line == (
            f"delay proxy: 127.0.0.1:{port} -> {upstream}, one-way delay 20 ms per segment"
        )
        with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT_S) as c:
            t0 = time.perf_counter()
            c.sendall(b"over the wire")
            assert recv_exactly(c, 13) == b"over the wire"
            assert time.perf_counter() - t0 >= 0.035
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()
