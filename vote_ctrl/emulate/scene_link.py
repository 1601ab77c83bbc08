"""The emulator's scene on loopback: its whole simulated state, for a hw run against it.

EMULATOR-ONLY. A real arm has no such service: this serves what only a simulator knows (the
objects' poses), so that a ``vote-ctrl hw`` run against ``vote-ctrl emulate --task`` can
render its camera images from the emulated scene (camera source ``emulator``; the renderer is
the one ``sim`` uses, in the policy worker), run the scripted expert, and check success.

Protocol (TCP on 127.0.0.1, one connection per client): the client sends a request frame of
:mod:`vote_ctrl.runtime.wire` (kind ``"state"`` or ``"info"``); the server answers one frame:
``"state"`` with the snapshot arrays (:func:`vote_ctrl.sim.observe.snapshot_state`) and the
emulator time, or ``"info"`` with robot, task, seed and the episode's instruction. Frames are
size-checked before use and never pickled; a malformed request closes that connection only.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable
from typing import Any

from vote_ctrl.runtime.wire import FrameReader, Message, WireError, encode
from vote_ctrl.sim.observe import snapshot_from_state, snapshot_state
from vote_ctrl.sim.scene import SimSnapshot

DEFAULT_PORT = 47311
"""Loopback port of the scene service (``vote-ctrl emulate --scene-port``)."""
_RECV = 65536


class SceneLinkError(ConnectionError):
    """The emulator's scene service is unreachable or answered wrongly."""


class SceneServer:
    """Serves ``snapshot()`` and ``info`` on ``127.0.0.1:port`` (0 = any free port)."""

    def __init__(
        self, snapshot: Callable[[], SimSnapshot], info: dict[str, Any], *, port: int = 0
    ) -> None:
        self._snapshot = snapshot
        self._info = info
        self._sock = socket.create_server(("127.0.0.1", port))
        self._sock.settimeout(0.2)
        self.port = int(self._sock.getsockname()[1])
        self._stop = threading.Event()
        self.bad_requests = 0
        self._thread = threading.Thread(target=self._accept, name="scene-link", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        reader = FrameReader()
        with conn:
            conn.settimeout(1.0)
            while not self._stop.is_set():
                try:
                    data = conn.recv(_RECV)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    return
                try:
                    requests = reader.feed(data)
                except WireError:
                    self.bad_requests += 1
                    return
                for req in requests:
                    reply = self._answer(req)
                    if reply is None:
                        self.bad_requests += 1
                        return
                    try:
                        conn.sendall(reply)
                    except OSError:
                        return

    def _answer(self, req: Message) -> bytes | None:
        if req.kind == "info":
            return encode("info", self._info)
        if req.kind == "state":
            snap = self._snapshot()
            return encode("state", {"t_s": snap.t_s}, snapshot_state(snap))
        return None

    def close(self) -> None:
        """Stop serving."""
        self._stop.set()
        self._sock.close()
        self._thread.join(timeout=1.0)


class SceneClient:
    """Asks an emulator's :class:`SceneServer` for its state (one request at a time)."""

    def __init__(self, port: int = DEFAULT_PORT, *, timeout_s: float = 1.0) -> None:
        try:
            self._sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        except OSError as exc:
            raise SceneLinkError(
                f"no emulator scene service on 127.0.0.1:{port} ({exc}): start "
                "`vote-ctrl emulate ... --task TASK` first"
            ) from None
        self._reader = FrameReader()
        self._lock = threading.Lock()

    def _ask(self, kind: str) -> Message:
        with self._lock:
            try:
                self._sock.sendall(encode(kind))
                while True:
                    data = self._sock.recv(_RECV)
                    if not data:
                        raise SceneLinkError("the emulator closed its scene service")
                    msgs = self._reader.feed(data)
                    if msgs:
                        return msgs[0]
            except (OSError, WireError) as exc:
                raise SceneLinkError(f"emulator scene service: {exc}") from None

    def info(self) -> dict[str, Any]:
        """Robot, task, seed and instruction of the emulated episode."""
        return dict(self._ask("info").fields)

    def snapshot(self) -> SimSnapshot:
        """The emulated scene's state now."""
        msg = self._ask("state")
        if msg.kind != "state":
            raise SceneLinkError(f"expected a state frame, got {msg.kind!r}")
        try:
            return snapshot_from_state(dict(msg.arrays))
        except (KeyError, ValueError) as exc:
            raise SceneLinkError(f"emulator state frame: {exc}") from None

    def close(self) -> None:
        """Close the connection."""
        self._sock.close()


__all__ = ["DEFAULT_PORT", "SceneClient", "SceneLinkError", "SceneServer"]
