"""A loopback TCP proxy that delays every byte it forwards: a network with latency, for tests.

Remote-policy clients (the websocket and the HTTP client) are tested against a policy server
through this proxy, and the README's delayed-network comparison runs through it too::

    python -m vote_ctrl.serve.delay_proxy --upstream 127.0.0.1:8000 --listen 127.0.0.1:8001 \\
        --delay-ms 100:300

Every accepted connection gets its own upstream connection; bytes are forwarded both ways.

Delay model: each segment the proxy receives (one ``recv``) is delivered after a one-way delay
drawn uniformly from ``[lo, hi]`` seconds, by a ``random.Random`` per direction per connection
seeded from ``seed`` and the connection's index (so a run is repeatable). Delivery keeps TCP
order: a segment leaves at ``max(previous delivery of that direction, receive time + delay)``,
so jitter never reorders bytes, and a request/response round trip adds between ``2 * lo`` and
``2 * hi`` (more while a direction is backed up behind a slower segment). End of stream (FIN)
travels like a segment: after all the data before it, with its own delay, and is passed on as
``shutdown(SHUT_WR)`` while the other direction keeps running (half-close). An error (reset)
on either side closes both sockets.

Limits: no loss, no duplication, no bandwidth cap, no segmentation of its own (a segment is
whatever one ``recv`` returned, up to 64 KiB); the delay is added on top of loopback's own.
Segments in flight are buffered without bound, so a fast sender is never slowed down (meant
for request/response traffic, not bulk transfers).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import queue
import random
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType, TracebackType
from typing import NoReturn

from vote_ctrl.errors import VoteCtrlError

__all__ = ["DelayProxy", "ProxyError", "main", "parse_delay_ms"]

MAX_DELAY_S = 60.0
"""Largest one-way delay accepted, seconds."""
CONNECT_TIMEOUT_S = 5.0
"""How long the proxy waits for the upstream to accept a connection, seconds."""
JOIN_TIMEOUT_S = 2.0
"""How long ``stop`` waits for the proxy's threads, in total, seconds."""
_RECV_BYTES = 65536
_ACCEPT_POLL_S = 0.1

# A queued item: (delivery time on time.monotonic(), seconds; the bytes, or None for EOF).
_Item = tuple[float, bytes | None]


class ProxyError(VoteCtrlError):
    """A bad delay, address or argument for the delay proxy, or a listen address in use."""


def _check_delay(delay_s: tuple[float, float]) -> tuple[float, float]:
    """Validate a ``(lo, hi)`` one-way delay in seconds; return it as floats."""
    try:
        lo, hi = (float(v) for v in delay_s)
    except (TypeError, ValueError) as e:
        raise ProxyError(f"delay_s: expected (lo, hi) seconds, got {delay_s!r}") from e
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi <= MAX_DELAY_S):
        raise ProxyError(
            f"delay_s: expected finite seconds with 0 <= lo <= hi <= {MAX_DELAY_S:g}, "
            f"got ({lo!r}, {hi!r})"
        )
    return lo, hi


def parse_delay_ms(text: str) -> tuple[float, float]:
    """Parse a one-way delay in milliseconds, ``"150"`` or ``"100:300"`` (``LO:HI``), into a
    ``(lo, hi)`` pair in seconds: ``"150" -> (0.15, 0.15)``, ``"100:300" -> (0.1, 0.3)``.

    Raises ProxyError (naming the text and the expected form) for anything else: not numbers,
    nan or infinity, negative, ``LO > HI``, more than 60000 ms, or more than two parts."""
    expected = (
        f"bad delay {text!r}: expected MS or LO:HI in milliseconds, "
        f"0 <= LO <= HI <= {MAX_DELAY_S * 1000:g}"
    )
    parts = text.split(":")
    if len(parts) > 2:
        raise ProxyError(expected)
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ProxyError(expected) from None
    lo_ms, hi_ms = values[0], values[-1]
    if not (
        math.isfinite(lo_ms) and math.isfinite(hi_ms) and 0.0 <= lo_ms <= hi_ms <= MAX_DELAY_S * 1e3
    ):
        raise ProxyError(expected)
    return lo_ms / 1000.0, hi_ms / 1000.0


class _Direction:
    """One direction of a connection pair: a reader that stamps segments and a writer that
    delivers them at their time."""

    def __init__(
        self, name: str, src: socket.socket, dst: socket.socket, rng: random.Random
    ) -> None:
        self.name = name  # "up" (client to server) or "down" (server to client)
        self.src = src
        self.dst = dst
        self.rng = rng
        self.queue: queue.Queue[_Item] = queue.Queue()


class _Pair:
    """One accepted client connection and its upstream connection, with their four threads."""

    def __init__(self, proxy: DelayProxy, index: int, client: socket.socket) -> None:
        self._proxy = proxy
        self.index = index
        self._client = client
        self._upstream: socket.socket | None = None
        self._lock = threading.Lock()
        self._aborted = threading.Event()
        self._live = 1  # threads still running; the last one closes the sockets
        self._closed = False
        self._directions: list[_Direction] = []
        self.threads: list[threading.Thread] = []

    def start(self) -> None:
        """Start the first thread: it connects upstream, then reads client to server."""
        self._spawn("up-read", self._connect_and_read_up)

    def _spawn(self, role: str, target: Callable[[], None]) -> None:
        """Start a thread counted in ``_live`` (the caller counted it already)."""

        def run() -> None:
            try:
                target()
            finally:
                self._exit()

        t = threading.Thread(
            target=run, name=f"delay-proxy-{self._proxy.port}-c{self.index}-{role}", daemon=True
        )
        with self._lock:
            self.threads.append(t)
        t.start()

    def _connect_and_read_up(self) -> None:
        try:
            upstream = socket.create_connection(self._proxy.upstream, timeout=CONNECT_TIMEOUT_S)
        except OSError:
            # Counted before the client's socket closes, so a client that saw EOF sees it.
            self._proxy._count("refused_upstream", 1)
            return
        upstream.settimeout(None)
        upstream.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        seed = self._proxy.seed
        up = _Direction("up", self._client, upstream, random.Random(f"{seed}:{self.index}:up"))
        down = _Direction(
            "down", upstream, self._client, random.Random(f"{seed}:{self.index}:down")
        )
        with self._lock:
            if self._aborted.is_set():
                upstream.close()
                return
            self._upstream = upstream
            self._directions = [up, down]
            self._live += 3
        self._spawn("down-read", lambda: self._read(down))
        self._spawn("up-write", lambda: self._write(up))
        self._spawn("down-write", lambda: self._write(down))
        self._read(up)

    def _read(self, d: _Direction) -> None:
        """Receive segments from ``d.src`` and queue each with its delivery time."""
        lo, hi = self._proxy.delay_s
        counter = "bytes_up" if d.name == "up" else "bytes_down"
        last = 0.0
        try:
            while not self._aborted.is_set():
                data = d.src.recv(_RECV_BYTES)
                if self._aborted.is_set():
                    return
                at = max(last, time.monotonic() + d.rng.uniform(lo, hi))
                last = at
                if not data:
                    d.queue.put((at, None))
                    return
                self._proxy._count(counter, len(data))
                d.queue.put((at, data))
        except OSError:
            self.abort()

    def _write(self, d: _Direction) -> None:
        """Deliver queued segments to ``d.dst`` at their times; pass EOF on as SHUT_WR."""
        try:
            while True:
                at, data = d.queue.get()
                if self._aborted.is_set():
                    return
                wait_s = at - time.monotonic()
                if wait_s > 0 and self._aborted.wait(wait_s):
                    return
                if data is None:
                    d.dst.shutdown(socket.SHUT_WR)
                    return
                d.dst.sendall(data)
        except OSError:
            self.abort()

    def abort(self) -> None:
        """Tear the pair down: wake every thread; the last one to exit closes the sockets."""
        with self._lock:
            self._aborted.set()
            if not self._closed:
                for s in (self._client, self._upstream):
                    if s is not None:
                        with contextlib.suppress(OSError):
                            s.shutdown(socket.SHUT_RDWR)
            for d in self._directions:
                d.queue.put((0.0, None))

    def _exit(self) -> None:
        with self._lock:
            self._live -= 1
            if self._live > 0:
                return
            self._closed = True
            self._client.close()
            if self._upstream is not None:
                self._upstream.close()
        self._proxy._forget(self)


class DelayProxy:
    """A TCP proxy from ``listen`` to ``upstream`` that delays each direction by a one-way
    delay drawn per segment from ``delay_s = (lo, hi)`` seconds (see the module docstring).

    ``listen`` port 0 picks a free port (read it from ``port`` after ``start``). ``seed``
    makes the delays repeatable: connection ``i`` draws from generators seeded by
    ``(seed, i, direction)``. Use as a context manager, or call ``start`` and ``stop``."""

    def __init__(
        self,
        upstream: tuple[str, int],
        *,
        listen: tuple[str, int] = ("127.0.0.1", 0),
        delay_s: tuple[float, float] = (0.1, 0.3),
        seed: int = 0,
    ) -> None:
        self.delay_s = _check_delay(delay_s)
        self.upstream = (str(upstream[0]), int(upstream[1]))
        self.listen = (str(listen[0]), int(listen[1]))
        self.seed = int(seed)
        self._lock = threading.Lock()
        self._stats = {"connections": 0, "refused_upstream": 0, "bytes_up": 0, "bytes_down": 0}
        self._pairs: set[_Pair] = set()
        self._stopping = threading.Event()
        self._server: socket.socket | None = None
        self._address: tuple[str, int] | None = None
        self._acceptor: threading.Thread | None = None
        self._stopped = False

    def start(self) -> DelayProxy:
        """Bind ``listen`` and start accepting; return self. Raises ProxyError if the address
        cannot be bound, or if the proxy was started before."""
        if self._server is not None or self._stopped:
            raise ProxyError("delay proxy: start() called twice (make a new DelayProxy)")
        host, port = self.listen
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            server = socket.create_server((host, port), family=family, backlog=128)
        except (OSError, OverflowError) as e:
            raise ProxyError(f"delay proxy: cannot listen on {host}:{port}: {e}") from e
        server.settimeout(_ACCEPT_POLL_S)
        self._server = server
        self._address = (str(server.getsockname()[0]), int(server.getsockname()[1]))
        self._acceptor = threading.Thread(
            target=self._accept_loop, name=f"delay-proxy-{self.port}-accept", daemon=True
        )
        self._acceptor.start()
        return self

    def stop(self) -> None:
        """Stop accepting, close every connection and wait (up to 2 s) for the threads.
        Idempotent; a proxy that never started does nothing."""
        with self._lock:
            if self._stopped or self._server is None:
                return
            self._stopped = True
        self._stopping.set()
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        if self._acceptor is not None:
            self._acceptor.join(max(0.0, deadline - time.monotonic()))
        with self._lock:
            pairs = list(self._pairs)
        for pair in pairs:
            pair.abort()
        for pair in pairs:
            with pair._lock:
                threads = list(pair.threads)
            for t in threads:
                t.join(max(0.0, deadline - time.monotonic()))

    def __enter__(self) -> DelayProxy:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int]:
        """The bound listen address ``(host, port)``; ProxyError before ``start``."""
        if self._address is None:
            raise ProxyError("delay proxy: not started")
        return self._address

    @property
    def port(self) -> int:
        """The bound listen port (the real one when ``listen`` asked for port 0)."""
        return self.address[1]

    def stats(self) -> dict[str, int]:
        """Counters since start: ``connections`` (clients accepted), ``refused_upstream``
        (clients closed because the upstream refused or timed out), ``bytes_up`` (bytes received
        from clients for the server) and ``bytes_down`` (received from the server for clients).
        """
        with self._lock:
            return dict(self._stats)

    def _count(self, key: str, n: int) -> None:
        with self._lock:
            self._stats[key] += n

    def _forget(self, pair: _Pair) -> None:
        with self._lock:
            self._pairs.discard(pair)

    def _accept_loop(self) -> None:
        server = self._server
        assert server is not None
        index = 0
        try:
            while not self._stopping.is_set():
                try:
                    client, _ = server.accept()
                except TimeoutError:
                    continue
                except OSError:
                    if self._stopping.is_set():
                        return
                    time.sleep(_ACCEPT_POLL_S)  # e.g. out of file descriptors: back off
                    continue
                if self._stopping.is_set():
                    client.close()
                    return
                client.settimeout(None)
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                pair = _Pair(self, index, client)
                index += 1
                with self._lock:
                    self._stats["connections"] += 1
                    self._pairs.add(pair)
                pair.start()
        finally:
            server.close()


def _parse_address(text: str, *, what: str, allow_zero: bool) -> tuple[str, int]:
    """``"HOST:PORT"`` (IPv6 as ``[::1]:PORT``) -> ``(host, port)``; ProxyError otherwise."""
    host, sep, port_text = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    low = 0 if allow_zero else 1
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not sep or not host or not low <= port <= 65535:
        raise ProxyError(f"bad {what} {text!r}: expected HOST:PORT with port {low}-65535")
    return host, port


class _ArgumentParser(argparse.ArgumentParser):
    """An argparse parser that raises ProxyError instead of printing usage and exiting."""

    def error(self, message: str) -> NoReturn:
        raise ProxyError(message)


def _format_ms(delay_s: tuple[float, float]) -> str:
    lo_ms, hi_ms = (round(v * 1000.0, 3) for v in delay_s)
    return f"{lo_ms:g} ms" if lo_ms == hi_ms else f"{lo_ms:g}-{hi_ms:g} ms"


def main(argv: list[str] | None = None) -> int:
    """Run a delay proxy until SIGINT or SIGTERM; return 0, or 2 after a bad argument."""
    parser = _ArgumentParser(
        prog="python -m vote_ctrl.serve.delay_proxy",
        description="Forward TCP connections with a one-way delay per segment (tests only).",
    )
    parser.add_argument("--upstream", required=True, metavar="HOST:PORT", help="the server")
    parser.add_argument(
        "--listen", default="127.0.0.1:8001", metavar="HOST:PORT", help="default 127.0.0.1:8001"
    )
    parser.add_argument(
        "--delay-ms",
        default="100:300",
        metavar="MS|LO:HI",
        help="one-way delay per segment, milliseconds, uniform in [LO, HI] (default 100:300)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the delays (default 0)")
    try:
        args = parser.parse_args(argv)
        upstream = _parse_address(args.upstream, what="--upstream", allow_zero=False)
        listen = _parse_address(args.listen, what="--listen", allow_zero=True)
        delay_s = parse_delay_ms(args.delay_ms)
        proxy = DelayProxy(upstream, listen=listen, delay_s=delay_s, seed=args.seed).start()
    except ProxyError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    done = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        done.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        host, port = proxy.address
        print(
            f"delay proxy: {host}:{port} -> {upstream[0]}:{upstream[1]}, "
            f"one-way delay {_format_ms(delay_s)} per segment",
            flush=True,
        )
        while not done.wait(0.2):
            pass
    finally:
        proxy.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
