"""``vote-ctrl hw --policy ws://...``: a remote policy drives an emulated CAN arm (PiPER),
its images rendered from the emulator's scene at the server's size."""

from __future__ import annotations

import contextlib
import csv
import json
import socket
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.server as ws_server
from cli_runner import run_cli
from emulated_bus import TIMING_SLACK, emulator

from vote_ctrl.policy.remote.msgpack_arrays import packb, unpackb

pytestmark = pytest.mark.slow


class RiseServer:
    """An openpi-style server that asks for 48x64 images and answers "rise 2 mm a step"."""

    def __init__(self) -> None:
        self.images: list[tuple[int, ...]] = []

        def handle(ws: ws_server.ServerConnection) -> None:
            ws.send(packb({"chunk_size": 8, "image_size": [48, 64], "cameras": ["main"]}))
            with contextlib.suppress(websockets.exceptions.ConnectionClosed):
                while True:
                    obs = unpackb(ws.recv())
                    self.images.append(obs["observation/image"].shape)
                    chunk = np.tile(np.array([0, 0, 0.002, 0, 0, 0, 1.0], np.float32), (8, 1))
                    ws.send(packb({"actions": chunk, "server_timing": {"infer_ms": 1.0}}))

        self.server = ws_server.serve(handle, "127.0.0.1", 0, compression=None)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.port = int(self.server.socket.getsockname()[1])


def test_hw_runs_a_remote_policy_on_the_emulated_piper(tmp_path: Path) -> None:
    channel = f"remote-{uuid.uuid4().hex[:8]}"
    with socket.create_server(("127.0.0.1", 0)) as probe:  # a port nothing listens on now
        scene_port = str(probe.getsockname()[1])
    server = RiseServer()
    try:
        with emulator("piper", channel, tmp_path, task="pick_cube", scene_port=scene_port):
            res = run_cli(
                "hw",
                "--robot",
                "piper",
                "--interface",
                "udp_multicast",
                "--can",
                channel,
                "--policy",
                f"ws://127.0.0.1:{server.port}",
                "--scene-port",
                scene_port,
                "--camera",
                "emulator",
                "--yes",
                "--json",
                "--set",
                "hw.max_steps=12",
                "--set",
                'execution.mode="async"',  # a chunk per request in flight, whatever the latency
                *TIMING_SLACK,
                cwd=tmp_path,
            )
    finally:
        server.server.shutdown()
    # rising in place lifts no cube: exit 1 ("no success"), the run itself clean
    assert res.returncode == 1, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["stopped_by"] == "max_steps" and not summary["faults"], summary
    assert summary["policy_errors"] == 0 and summary["chunks"] >= 3, summary
    assert server.images and all(s == (48, 64, 3) for s in server.images)
    run_dir = tmp_path / summary["run_dir"]
    with open(run_dir / "episode_000" / "chunks.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["status"] == "ok"]
    assert len(rows) == summary["chunks"]
    assert all(float(r["server_s"]) == pytest.approx(0.001) for r in rows)
    # recorded as sim records an episode: vote-ctrl report plots a hw run
    res = run_cli("report", str(run_dir), "--out", str(tmp_path / "plots"))
    assert res.returncode == 0, res.stderr
    assert len(res.stdout.split()) >= 4
