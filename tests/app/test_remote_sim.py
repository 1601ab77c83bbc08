"""The whole loop with the policy on the other side of a socket: ``vote-ctrl serve`` and
``vote-ctrl sim --policy ws://...`` as separate processes, the PyPI ``openpi-server`` as a
server we did not write, a delayed network (our proxy), and a server answering NaN."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import selectors
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.server as ws_server
from cli_runner import run_cli

from vote_ctrl.policy.remote.msgpack_arrays import packb, unpackb

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_line(proc: subprocess.Popen[str], prefix: str, timeout_s: float = 60.0) -> str:
    """The first stdout line of ``proc`` starting with ``prefix`` (the process is up)."""
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not sel.select(timeout=0.5):
            if proc.poll() is not None:
                break
            continue
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith(prefix):
            return line
    err = proc.stderr.read() if proc.stderr and proc.poll() is not None else ""
    raise AssertionError(f"no {prefix!r} line from {proc.args}: {err}")


@contextlib.contextmanager
def process(*cmd: str, ready: str, cwd: Path) -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen(
        [sys.executable, *cmd], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        _wait_line(proc, ready)
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def serve(port: int, cwd: Path, *extra: str) -> contextlib.AbstractContextManager[Any]:
    return process(
        "-m",
        "vote_ctrl.cli",
        "serve",
        "--port",
        str(port),
        *extra,
        ready="vote-ctrl serve:",
        cwd=cwd,
    )


def sim(cwd: Path, *args: str) -> dict[str, Any]:
    res = run_cli("sim", "--robot", "widowx", "--quiet", "--json", *args, cwd=cwd)
    assert res.returncode == 0, res.stderr
    line = json.loads(res.stdout.strip().splitlines()[-1])
    run_dir = cwd / line["run_dir"]
    return json.loads((run_dir / "summary.json").read_text()) | {"run_dir": str(run_dir)}


def chunk_rows(run_dir: str, episode: int = 0) -> list[dict[str, str]]:
    with open(Path(run_dir) / f"episode_{episode:03d}" / "chunks.csv") as f:
        return list(csv.DictReader(f))


def test_serve_then_sim_over_websocket_matches_the_local_run(tmp_path: Path) -> None:
    """The issue's done criterion: ``vote-ctrl serve --policy default --protocol openpi &``
    then ``vote-ctrl sim --robot widowx --policy ws://127.0.0.1:PORT --episodes 5`` succeeds
    as the local policy does (on the simulated clock the two runs are the same episodes)."""
    port = free_port()
    with serve(port, tmp_path, "--policy", "default", "--protocol", "openpi") as server:
        remote = sim(tmp_path, "--policy", f"ws://127.0.0.1:{port}", "--episodes", "5")
        server.send_signal(signal.SIGTERM)
        out, err = server.communicate(timeout=15)
        assert server.returncode == 0, err
    assert "stopped by SIGTERM" in out and "0 errors" in out
    local = sim(tmp_path, "--episodes", "5")
    assert remote["policy"] == f"ws://127.0.0.1:{port}/"
    assert remote["success_rate"] == local["success_rate"] >= 0.8
    pick = ("seed", "success", "steps_to_success", "action_ticks")
    assert [[r[k] for k in pick] for r in remote["per_episode"]] == [
        [r[k] for k in pick] for r in local["per_episode"]
    ]
    assert remote["policy_errors"] == 0
    rows = [r for r in chunk_rows(remote["run_dir"]) if r["status"] == "ok"]
    assert rows and all(0 < float(r["server_s"]) < float(r["compute_s"]) for r in rows)
    assert all(math.isnan(float(r["server_s"])) for r in chunk_rows(local["run_dir"]))


OPENPI_SERVER = textwrap.dedent(
    """
    import json
    import sys
    import numpy as np
    from openpi_server.websocket_policy_server import WebsocketPolicyServer

    class Up:
        '''A small test policy: rise 4 mm per step with the gripper open.'''
        def infer(self, obs):
            assert obs["observation/image"].shape == (224, 224, 3), obs["observation/image"].shape
            assert obs["observation/image"].dtype == np.uint8
            assert obs["observation/state"].shape == (7,)
            assert isinstance(obs["prompt"], str)
            chunk = np.tile(np.array([0, 0, 0.004, 0, 0, 0, 1.0], np.float32), (8, 1))
            return {"actions": chunk}

    print("openpi-server up", flush=True)
    WebsocketPolicyServer(Up(), host="127.0.0.1", port=int(sys.argv[1]),
                          metadata=json.loads(sys.argv[2])).serve_forever()
    """
)


@pytest.mark.parametrize("metadata", ['{"action_horizon": 8}', "{}"])
def test_sim_runs_against_the_pypi_openpi_server(tmp_path: Path, metadata: str) -> None:
    """As openpi serves a checkpoint: metadata with the horizon, or (its serve script's
    usual case) none at all: then the first chunk, before the arm is enabled, tells."""
    port = free_port()
    script = tmp_path / "server.py"
    script.write_text(OPENPI_SERVER)
    with process(str(script), str(port), metadata, ready="openpi-server up", cwd=tmp_path):
        deadline = time.monotonic() + 20
        while True:  # its port opens after the print
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline
                time.sleep(0.1)
        summary = sim(tmp_path, "--policy", f"ws://127.0.0.1:{port}", "--episodes", "1")
    assert summary["policy_errors"] == 0 and summary["episodes"] == 1
    ep = summary["per_episode"][0]
    assert ep["invalid_chunks"] == 0 and ep["chunks"] > 5
    rows = chunk_rows(summary["run_dir"])
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == ep["chunks"] and all(float(r["server_s"]) >= 0 for r in ok)
    ticks = np.load(Path(summary["run_dir"]) / "episode_000" / "ticks.npz")
    action = ticks["loop_action"]
    np.testing.assert_allclose(
        action[:, :6], np.tile([0, 0, 0.004, 0, 0, 0], (len(action), 1)), atol=1e-6
    )
    z = ticks["arm_target_xyz_m"][:, 2]
    assert z[-1] - z[0] > 0.05  # the arm rose as the server said (clamped by the workspace)


def test_a_delayed_network_keeps_the_loop_rate_and_drops_stale_actions(tmp_path: Path) -> None:
    """100-300 ms each way, with jitter, on the wall clock: the loop runs every step on time,
    the planner drops the actions that arrive late, and nothing is an error."""
    port, proxied = free_port(), free_port()
    with (
        serve(port, tmp_path),
        process(
            "-m",
            "vote_ctrl.serve.delay_proxy",
            "--upstream",
            f"127.0.0.1:{port}",
            "--listen",
            f"127.0.0.1:{proxied}",
            "--delay-ms",
            "100:300",
            ready="delay proxy:",
            cwd=tmp_path,
        ),
    ):
        summary = sim(
            tmp_path,
            "--policy",
            f"ws://127.0.0.1:{proxied}",
            "--episodes",
            "1",
            "--clock",
            "wall",
            "--execution",
            "async",  # asynchronous: late actions are dropped (auto would wait for them)
        )
    ep = summary["per_episode"][0]
    assert summary["policy_errors"] == 0 and ep["invalid_chunks"] == 0
    assert ep["action_ticks"] == ep["steps"] and ep["chunks"] >= 5
    assert ep["stale_dropped"] > 0  # late actions were dropped, not executed
    rows = [r for r in chunk_rows(summary["run_dir"]) if r["status"] in ("ok", "stale")]
    lat = np.array([float(r["latency_s"]) for r in rows if r["primed"] == "False"])
    assert np.median(lat) >= 0.2  # at least two one-way delays of >= 100 ms
    # (whether the loop kept its rate on this machine is the bench's figure, not a test's)


class NanAfterFirst:
    """A websocket server whose first chunk is good (unless ``good_first`` is False) and
    every later one NaN."""

    def __init__(self, good_first: bool = True) -> None:
        self.requests = 0

        def handle(ws: ws_server.ServerConnection) -> None:
            ws.send(packb({"chunk_size": 8, "image_size": [64, 64], "cameras": ["main"]}))
            with contextlib.suppress(websockets.exceptions.ConnectionClosed):
                while True:
                    unpackb(ws.recv())
                    self.requests += 1
                    value = 0.0 if self.requests == 1 and good_first else np.nan  # primed: good
                    chunk = np.full((8, 7), value, np.float32)
                    chunk[:, 6] = 1.0
                    ws.send(packb({"actions": chunk}))

        self.server = ws_server.serve(handle, "127.0.0.1", 0, compression=None)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.port = int(self.server.socket.getsockname()[1])


def test_nan_chunks_are_rejected_counted_and_the_arm_holds(tmp_path: Path) -> None:
    peer = NanAfterFirst()
    try:
        summary = sim(tmp_path, "--policy", f"ws://127.0.0.1:{peer.port}", "--episodes", "1")
    finally:
        peer.server.shutdown()
    ep = summary["per_episode"][0]
    assert ep["invalid_chunks"] > 10 and ep["chunks"] == 1  # only the primed chunk entered
    rows = chunk_rows(summary["run_dir"])
    bad = [r for r in rows if r["status"] == "invalid"]
    assert len(bad) == ep["invalid_chunks"] and all("nonfinite" in r["detail"] for r in bad)
    assert ep["held_steps"] >= ep["steps"] - 8  # after the good chunk: holding
    ticks = np.load(Path(summary["run_dir"]) / "episode_000" / "ticks.npz")
    q = ticks["arm_q_target_rad"]
    assert np.isfinite(q).all()
    assert np.abs(q[-1] - q[10]).max() < 1e-6  # held still once the good actions were used


def test_a_policy_that_never_takes_the_arm_fails_the_run_in_one_line(tmp_path: Path) -> None:
    """Every first chunk refused (here NaN; a checkpoint answering in another space reads the
    same): sim and eval say why in one line and exit 2, the episodes recorded, nothing moved
    (eval printed a 0 % cell and exited 0)."""
    peer = NanAfterFirst(good_first=False)
    url = f"ws://127.0.0.1:{peer.port}"
    try:
        runs = [
            run_cli("sim", "--robot", "widowx", "--policy", url, "--episodes", "2", cwd=tmp_path),
            run_cli(
                "eval",
                "--robot",
                "widowx",
                "--policy",
                url,
                "--ensembles",
                "none",
                "--episodes",
                "2",
                "--quiet",
                cwd=tmp_path,
            ),
        ]
    finally:
        peer.server.shutdown()
    for res in runs:
        assert res.returncode == 2, res.stderr
        errors = [line for line in res.stderr.splitlines() if "never took the arm" in line]
        assert len(errors) == 1 and "nonfinite" in errors[0], res.stderr
        assert "Traceback" not in res.stderr
    records = list(tmp_path.glob("runs/*/**/episode_001/summary.json"))
    assert len(records) == 2  # both commands recorded both episodes
    for rec in records:
        ep = json.loads(rec.read_text())
        assert not ep["started"] and ep["servo_ticks"] == 0


def test_serve_refuses_what_it_cannot_serve_and_warns_off_loopback(tmp_path: Path) -> None:
    res = run_cli("serve", "--policy", str(tmp_path), cwd=tmp_path)
    assert res.returncode == 2 and "not a checkpoint directory" in res.stderr
    res = run_cli("serve", "--robot", "piper", "--task", "put_in_bowl", cwd=tmp_path)
    assert res.returncode == 2 and "no policy is shipped" in res.stderr
    res = run_cli("serve", "--port", "70000", cwd=tmp_path)
    assert res.returncode == 2 and "--port" in res.stderr
    port = free_port()
    with process(
        "-m",
        "vote_ctrl.cli",
        "serve",
        "--host",
        "0.0.0.0",
        "--port",
        str(port),
        "--protocol",
        "openpi",
        ready="vote-ctrl serve:",
        cwd=tmp_path,
    ) as proc:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0
    assert "not loopback" in err and "ANYONE" in err
    assert "stopped by SIGINT" in out


@pytest.mark.parametrize("variant", ["oft", "openvla"])
def test_sim_over_openvla_http(variant: str, tmp_path: Path) -> None:
    """``vote-ctrl serve --protocol openvla`` and ``sim --policy http://.../act``: the OFT
    variant carries the whole chunk (the same episodes as the local policy); the OpenVLA
    variant one action per request (chunks of one, voted over as they come)."""
    port = free_port()
    offset = ["--set", "control.step_offset=1"] if variant == "openvla" else []
    url = f"http://127.0.0.1:{port}/act"
    with serve(port, tmp_path, "--protocol", "openvla", "--variant", variant):
        remote = sim(
            tmp_path,
            "--policy",
            url,
            "--episodes",
            "2",
            "--set",
            f"remote.variant={variant!r}",
            *offset,
        )
        if variant == "openvla":  # without the offset: a warning before the first tick
            res = run_cli("sim", "--robot", "widowx", "--quiet", "--policy", url, cwd=tmp_path)
            assert "every action would be dropped as stale" in res.stderr
    assert remote["policy_errors"] == 0
    rows = [r for r in chunk_rows(remote["run_dir"]) if r["status"] == "ok"]
    assert rows and all(0 < float(r["server_s"]) < float(r["compute_s"]) for r in rows)
    if variant == "oft":
        local = sim(tmp_path, "--episodes", "2")
        pick = ("seed", "success", "steps_to_success")
        assert [[r[k] for k in pick] for r in remote["per_episode"]] == [
            [r[k] for k in pick] for r in local["per_episode"]
        ]
    else:
        ep = remote["per_episode"][0]
        assert ep["invalid_chunks"] == 0 and ep["chunks"] > 10
        assert ep["held_steps"] <= 2  # each action executed at the next step


def test_bench_remote_reports_each_protocol_side_by_side() -> None:
    from vote_ctrl.bench.remote import format_table, run_remote_bench

    res = run_remote_bench(calls=3, warmup=1)
    assert set(res["protocols"]) == {"openpi", "openvla", "openvla_oft"}
    assert res["protocols"]["openvla"]["chunk_size"] == 1
    assert res["protocols"]["openvla_oft"]["chunk_size"] == 8
    for rows in res["protocols"].values():
        for label in ("server_size", "224x224"):
            r = rows[label]
            assert r["calls"] == 3 and r["round_trip_ms"]["p50"] > 0
            assert r["in_process_ms"]["p50"] > 0 and r["bytes_sent"] > 0
            assert r["server_infer_ms"] is not None
        assert rows["224x224"]["bytes_sent"] > 5 * rows["server_size"]["bytes_sent"]
    json.dumps(res)
    assert "openvla_oft" in format_table(res)


def test_eval_compares_ensembles_on_a_remote_policy(tmp_path: Path, openpi_server: Any) -> None:
    url = f"ws://127.0.0.1:{openpi_server.port}"
    res = run_cli(
        "eval",
        "--robot",
        "widowx",
        "--policy",
        url,
        "--ensembles",
        "none,vote",
        "--episodes",
        "2",
        "--quiet",
        "--json",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    table = json.loads(res.stdout.strip().splitlines()[-1])
    (row,) = table["rows"]
    assert row["policy"] == url + "/"
    assert row["episodes"] == {"none": 2, "vote": 2}
    assert row["success"] == {"none": 1.0, "vote": 1.0}  # seeds 0 and 1, as the local policy


DROID_SERVER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from openpi_server.websocket_policy_server import WebsocketPolicyServer

    class Turn:
        '''DROID's interface: turn joint 1 at 0.02 of full speed, the gripper open (0).'''
        def infer(self, obs):
            assert obs["observation/exterior_image_1_left"].shape == (224, 224, 3)
            assert obs["observation/wrist_image_left"].shape == (224, 224, 3)
            assert obs["observation/joint_position"].shape == (7,)
            g = obs["observation/gripper_position"]
            assert g.shape == (1,) and 0.0 <= g[0] <= 1.0, g
            chunk = np.zeros((10, 8), np.float32)
            chunk[:, 0] = 0.02
            return {"actions": chunk}

    print("droid-server up", flush=True)
    WebsocketPolicyServer(Turn(), host="127.0.0.1", port=int(sys.argv[1]),
                          metadata={}).serve_forever()
    """
)


def test_the_droid_preset_runs_a_joint_velocity_server_on_the_openarm(tmp_path: Path) -> None:
    """``--preset openpi-droid`` against the PyPI openpi-server with DROID's observation keys
    (the gripper position on its own): its joint velocities, scaled from [-1, 1] to rad/s and
    integrated over 15 Hz steps, turn joint 1 by 0.2 rad x 0.02 per step."""
    port = free_port()
    script = tmp_path / "droid.py"
    script.write_text(DROID_SERVER)
    with process(str(script), str(port), ready="droid-server up", cwd=tmp_path):
        deadline = time.monotonic() + 20
        while True:  # its port opens after the print
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline
                time.sleep(0.1)
        res = run_cli(
            "sim",
            "--robot",
            "openarm",
            "--preset",
            "openpi-droid",
            "--policy",
            f"ws://127.0.0.1:{port}",
            "--episodes",
            "1",
            "--ensemble",
            "none",
            "--quiet",
            "--json",
            cwd=tmp_path,
        )
    assert res.returncode == 0, res.stderr
    run_dir = tmp_path / json.loads(res.stdout.strip().splitlines()[-1])["run_dir"]
    summary = json.loads((run_dir / "summary.json").read_text())
    ep = summary["per_episode"][0]
    assert summary["policy_errors"] == 0 and ep["invalid_chunks"] == 0 and ep["chunks"] > 5
    ticks = np.load(run_dir / "episode_000" / "ticks.npz")
    assert ticks["loop_action"].shape[1] == 8  # 7 joints + gripper, absolute once executed
    # each chunk integrates from the joints measured at its observation (DROID's way), so a
    # step's increment varies with how far the arm lags; over the run joint 1 turns at the rate
    q = ticks["arm_q_target_rad"][:, 0]
    slope = np.polyfit(np.arange(len(q)), q, 1)[0]
    assert slope == pytest.approx(0.2 * 0.02, rel=0.15), slope
    assert np.all(np.diff(q) > 0)
    np.testing.assert_array_equal(ticks["arm_gripper_open"], 1.0)  # DROID's 0: open
