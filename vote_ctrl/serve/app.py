"""``vote-ctrl serve``: a vote-ctrl policy to other stacks, over openpi's or OpenVLA's protocol.

Loopback by default: another ``--host`` is an explicit choice and prints a warning (with no
token, anyone who reaches the port drives the policy). The token is ``--token`` or, to keep it
out of the process list, the environment variable ``VOTE_CTRL_TOKEN``. The policy is loaded
and warmed up before the port opens; SIGINT or SIGTERM closes the connections, stops the
server and exits 0 with the server's counts.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Literal

from vote_ctrl.config import DEFAULT_TASK, ResolvedConfig
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.resources import robot_dir
from vote_ctrl.serve.access import is_loopback
from vote_ctrl.serve.policy import ServedPolicy

Protocol = Literal["openpi", "openvla"]
TOKEN_ENV = "VOTE_CTRL_TOKEN"


@dataclass(frozen=True)
class ServeOptions:
    """What ``vote-ctrl serve`` was asked for besides the configuration."""

    policy: str = "default"
    protocol: Protocol = "openpi"
    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    max_request_mb: float = 16.0
    json: bool = False


def resolve_checkpoint(choice: str, robot: str, task: str) -> Path:
    """``default`` (the checkpoint shipped for ``robot`` and ``task``) or a checkpoint
    directory; VoteCtrlError naming what is missing."""
    if choice == "default":
        path = robot_dir(robot) / "policies" / task
        if not (path / "config.json").is_file():
            raise VoteCtrlError(
                f"serve --policy default: no policy is shipped for robot {robot!r}, task "
                f"{task!r} (give a checkpoint directory)"
            )
        return path
    path = Path(choice)
    if not (path / "config.json").is_file():
        raise VoteCtrlError(f"serve --policy {choice!r}: not a checkpoint directory")
    return path


def serve_command(resolved: ResolvedConfig, opts: ServeOptions) -> int:
    cfg = resolved.config
    robot = cfg.run.robot or "widowx"
    task = cfg.run.task or DEFAULT_TASK
    if not 0 <= opts.port <= 65535:
        raise VoteCtrlError(f"serve --port {opts.port}: expected 0..65535")
    if not 0.001 <= opts.max_request_mb <= 1024:
        raise VoteCtrlError(f"serve --max-request-mb {opts.max_request_mb:g}: expected 0.001..1024")
    token = opts.token if opts.token is not None else os.environ.get(TOKEN_ENV, "").strip()
    ckpt = resolve_checkpoint(opts.policy, robot, task)
    policy = ServedPolicy(ckpt, robot=robot, task=task)
    policy.warm_up()
    limit = int(opts.max_request_mb * (1 << 20))
    server: Any
    if opts.protocol == "openpi":
        from vote_ctrl.serve.openpi import OpenpiServer

        server = OpenpiServer(
            policy,
            host=opts.host,
            port=opts.port,
            token=token,
            keys=cfg.remote,
            max_request_bytes=limit,
        )
        url = f"ws://{opts.host}:{server.port}"
    else:
        from vote_ctrl.serve.openvla import OpenvlaServer

        server = OpenvlaServer(
            policy,
            host=opts.host,
            port=opts.port,
            token=token,
            variant=cfg.remote.variant,
            max_request_bytes=limit,
        )
        url = f"http://{opts.host}:{server.port}/act"
    out = sys.stderr if opts.json else sys.stdout
    if not is_loopback(opts.host):
        print(
            f"vote-ctrl serve: warning: listening on {opts.host}, not loopback: "
            + (
                "clients need the token"
                if token
                else "ANYONE who reaches this port can drive "
                "the policy (set --token or VOTE_CTRL_TOKEN)"
            ),
            file=sys.stderr,
        )
    stopped = threading.Event()
    reason: list[str] = []

    def on_signal(signum: int, frame: FrameType | None) -> None:
        reason.append(signal.Signals(signum).name)
        stopped.set()

    # the handlers first: a Ctrl-C right after the banner (which says it stops) must stop
    # cleanly, not raise KeyboardInterrupt
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.perf_counter()
    try:
        info = policy.info
        wrist = " + wrist" if info.wrist_size else ""
        print(
            f"vote-ctrl serve: {opts.protocol} on {url} | policy {ckpt} (chunk {info.chunk_size}, "
            f"image {info.image_size[1]}x{info.image_size[0]}{wrist}, state {info.proprio_dim}) | "
            f"token {'required' if token else 'none'} | one inference at a time | Ctrl-C stops",
            file=out,
            flush=True,
        )
        server.start()
        stopped.wait()
    finally:
        server.shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    st = policy.stats
    summary = {
        "protocol": opts.protocol,
        "url": url,
        "policy": str(ckpt),
        "stopped_by": reason[0] if reason else "completed",
        "uptime_s": round(time.perf_counter() - t0, 1),
        "requests": st.requests,
        "answered": st.answered,
        "rejected": st.rejected,
        "busy": st.busy,
        "errors": st.errors,
        "unauthorized": st.unauthorized,
    }
    print(
        f"vote-ctrl serve: stopped by {summary['stopped_by']} after {summary['uptime_s']} s: "
        f"{st.answered} answered, {st.rejected} rejected, {st.busy} busy, {st.errors} errors, "
        f"{st.unauthorized} unauthorized",
        file=out,
    )
    if opts.json:
        print(json.dumps(summary))
    return 0
