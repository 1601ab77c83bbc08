"""``vote-ctrl bench remote``: what a policy on the other side of a socket costs.

For each protocol (openpi websocket + msgpack; OpenVLA HTTP + json-numpy, its ``oft`` variant
that answers a chunk) one ``vote-ctrl serve`` process serves the shipped policy on loopback,
and this process times ``calls`` requests through our client's transport (the encode, the
socket both ways, the server's decode, checks, inference and encode, our decode):

- ``round_trip_ms``: p50/p99/max of one request, sent to answered (wall clock);
- ``server_infer_ms``: the model's own time inside the server, as it reports it;
- ``overhead_ms_p50``: the round trip's p50 minus the in-process inference's p50 (the same
  checks and model, called directly in this process: ``in_process_ms``, each request
  followed by its in-process twin, so machine noise falls on both), and their ratio;
- ``bytes_sent`` / ``bytes_received`` per request.

Two image sizes: the size the server's metadata asks for (what our client sends) and 224x224
(what openpi's LIBERO clients send, resized down by the server). Both processes use one torch
thread. Loopback on a shared 2-core VM: figures of this machine, the floor under a real
network's (add its round trip).
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.policy.remote.client import (
    Endpoint,
    RemoteObservation,
    Transport,
    parse_endpoint,
    server_info,
)
from vote_ctrl.policy.remote.openpi import OpenpiTransport
from vote_ctrl.policy.remote.settings import RemoteConfig, RemoteVariant
from vote_ctrl.resources import robot_dir
from vote_ctrl.serve.policy import PolicyRequest, ServedPolicy
from vote_ctrl.timing.jitter import Percentiles

PROTOCOLS: dict[str, tuple[str, RemoteVariant | None]] = {
    "openpi": ("openpi", None),
    "openvla": ("openvla", "openvla"),
    "openvla_oft": ("openvla", "oft"),
}
"""Bench name -> (``serve --protocol``, ``remote.variant``)."""
WIDE = (224, 224)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def serve_process(
    protocol: str, variant: str | None, port: int, robot: str, task: str
) -> Iterator[None]:
    """``vote-ctrl serve`` on loopback ``port``, up (policy loaded) on entry, stopped on exit."""
    cmd = [sys.executable, "-m", "vote_ctrl.cli", "serve", "--protocol", protocol]
    cmd += ["--port", str(port), "--robot", robot, "--task", task]
    if variant:
        cmd += ["--variant", variant]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + 120
        while True:
            if time.monotonic() > deadline or proc.poll() is not None:
                err = proc.stderr.read() if proc.stderr and proc.poll() is not None else ""
                raise RuntimeError(f"vote-ctrl serve did not come up: {err.strip()}")
            if sel.select(timeout=0.5) and proc.stdout.readline().startswith("vote-ctrl serve:"):
                break
        yield
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _transport(endpoint: Endpoint, remote: RemoteConfig) -> Transport:
    if endpoint.protocol == "openpi":
        return OpenpiTransport(endpoint, remote)
    from vote_ctrl.policy.remote.openvla import OpenvlaTransport

    return OpenvlaTransport(endpoint, remote)


def _ms(values_s: list[float]) -> dict[str, float]:
    p = Percentiles.of(np.asarray(values_s))
    return {
        "p50": round(p.p50_us / 1e3, 3),
        "p99": round(p.p99_us / 1e3, 3),
        "max": round(p.max_us / 1e3, 3),
    }


def _observation(
    size: tuple[int, int], wrist: tuple[int, int] | None, state_dim: int, seed: int
) -> RemoteObservation:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
    w = rng.integers(0, 256, (*size, 3), dtype=np.uint8) if wrist is not None else None
    state = rng.uniform(-0.5, 0.5, state_dim)
    return RemoteObservation(image, w, state, "pick up the red cube")


def _local_request(o: RemoteObservation) -> PolicyRequest:
    return PolicyRequest(o.image, o.wrist, o.state.astype(np.float32), o.instruction)


def _time_side_by_side(
    transport: Transport, served: ServedPolicy, obs: list[RemoteObservation], warmup: int
) -> dict[str, Any]:
    """Each observation through the server, then through the in-process policy, alternating
    (whatever the machine does meanwhile falls on both alike)."""
    rtt, local, server, sent, received = [], [], [], 0, 0
    for i, o in enumerate(obs):
        t0 = time.perf_counter()
        ans = transport.request(o, 10.0)
        t1 = time.perf_counter()
        served.infer(_local_request(o))
        t2 = time.perf_counter()
        if i < warmup:
            continue
        rtt.append(t1 - t0)
        local.append(t2 - t1)
        if np.isfinite(ans.server_infer_s):
            server.append(ans.server_infer_s)
        sent, received = ans.bytes_sent, ans.bytes_received
    r = _ms(rtt)
    base = _ms(local)
    return {
        "round_trip_ms": r,
        "in_process_ms": base,
        "server_infer_ms": _ms(server) if server else None,
        "overhead_ms_p50": round(r["p50"] - base["p50"], 3),
        "ratio_p50": round(r["p50"] / base["p50"], 3) if base["p50"] > 0 else None,
        "bytes_sent": sent,
        "bytes_received": received,
        "calls": len(rtt),
    }


def run_remote_bench(
    *,
    robot: str = "widowx",
    task: str = "pick_cube",
    calls: int = 100,
    warmup: int = 5,
    protocols: tuple[str, ...] = tuple(PROTOCOLS),
) -> dict[str, Any]:
    """Time each protocol against the in-process policy (see the module docstring)."""
    ckpt = robot_dir(robot) / "policies" / task
    served = ServedPolicy(ckpt, robot=robot, task=task)
    served.warm_up()
    info = served.info
    n = calls + warmup
    sizes = {"server_size": info.image_size, "224x224": WIDE}
    obs = {
        label: [
            _observation(size, size if info.wrist_size else None, info.proprio_dim, i)
            for i in range(n)
        ]
        for label, size in sizes.items()
    }
    out: dict[str, Any] = {
        "robot": robot,
        "task": task,
        "policy": str(Path(ckpt)),
        "image_size": list(info.image_size),
        "wrist": info.wrist_size is not None,
        "calls": calls,
        "protocols": {},
    }
    for name in protocols:
        protocol, variant = PROTOCOLS[name]
        port = _free_port()
        remote = RemoteConfig(variant=variant or "openvla")
        url = f"ws://127.0.0.1:{port}" if protocol == "openpi" else f"http://127.0.0.1:{port}/act"
        endpoint = parse_endpoint(url)
        with serve_process(protocol, variant, port, robot, task):
            transport = _transport(endpoint, remote)
            meta = transport.connect(10.0)
            rows: dict[str, Any] = {
                "chunk_size": server_info(meta, remote, endpoint.protocol).chunk_size
            }
            for label in sizes:
                rows[label] = _time_side_by_side(transport, served, obs[label], warmup)
            transport.close()
        out["protocols"][name] = rows
    return out


def format_table(res: dict[str, Any]) -> str:
    """A human-readable table of :func:`run_remote_bench`'s result."""
    h, w = res["image_size"]
    lines = [
        f"bench remote: {res['policy']} ({w}x{h}{' + wrist' if res['wrist'] else ''}), "
        f"{res['calls']} calls per row, loopback",
        f"{'':14}{'size':>12}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'server':>9}"
        f"{'local':>9}{'overhead':>10}{'ratio':>7}{'sent B':>9}{'recv B':>8}",
    ]
    for name, rows in res["protocols"].items():
        for label in ("server_size", "224x224"):
            r = rows[label]
            rt = r["round_trip_ms"]
            srv = r["server_infer_ms"]["p50"] if r["server_infer_ms"] else float("nan")
            lines.append(
                f"{name:14}{label:>12}{rt['p50']:>9.2f}{rt['p99']:>9.2f}{rt['max']:>9.2f}"
                f"{srv:>9.2f}{r['in_process_ms']['p50']:>9.2f}"
                f"{r['overhead_ms_p50']:>10.2f}{r['ratio_p50']:>7.2f}"
                f"{r['bytes_sent']:>9}{r['bytes_received']:>8}"
            )
    return "\n".join(lines)
