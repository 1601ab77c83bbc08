"""Real signals to real commands: SIGTERM, SIGINT and SIGHUP bring the arm to rest, stop the
worker, write the record and exit 128 + the signal number; series stop at the first signal."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from watch import LineWatcher

from vote_ctrl.policy.vote.data import DemoDataset
from vote_ctrl.runlog import read_arrays

pytestmark = pytest.mark.slow


def launch(*args: str, cwd: Path) -> subprocess.Popen[str]:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.Popen(
        [sys.executable, "-m", "vote_ctrl.cli", *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def wait_for_worker(proc: subprocess.Popen[str], timeout: float = 60.0) -> int:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        kids = children(proc.pid)
        if kids:
            return kids[0]
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("no worker process appeared")


def gone(pid: int, timeout: float = 5.0) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if not Path(f"/proc/{pid}").exists():
            return True
        status = Path(f"/proc/{pid}/status").read_text() if Path(f"/proc/{pid}").exists() else ""
        if "State:\tZ" in status:
            return True
        time.sleep(0.05)
    return False


def test_sigterm_to_a_wall_clock_sim_rests_the_arm_and_exits_143(tmp_path: Path) -> None:
    proc = launch(
        "-v",  # the planner says when each chunk is ready: the wait below is on that
        "sim",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--clock",
        "wall",
        "--episodes",
        "3",
        "--json",
        cwd=tmp_path,
    )
    worker = wait_for_worker(proc)
    assert proc.stderr is not None and proc.stdout is not None
    err_lines = LineWatcher(proc, proc.stderr)
    # the first episode's loop runs and its arm moves: its fourth chunk is in
    err_lines.wait_for("ready for step 4,")
    proc.send_signal(signal.SIGTERM)
    out = proc.stdout.read()
    assert proc.wait(timeout=60) == 143, err_lines.close()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["stopped_by"] == "SIGTERM" and summary["rested"] is True
    assert summary["interrupted_episodes"] == 1 and summary["episodes"] == 0
    run = tmp_path / summary["run_dir"]
    on_disk = json.loads((run / "summary.json").read_text())
    assert on_disk["stopped_by"] == "SIGTERM" and on_disk["per_episode"][0]["interrupted"]
    assert on_disk["per_episode"][0]["stopped_by"] == "SIGTERM"
    # Decelerated to rest through the servo path (recorded: negative ticks): the commanded
    # speed falls to zero, not cut at once.
    servo = read_arrays(run / "episode_000" / "servo.npz")
    speed = np.abs(servo["arm_qd_cmd_rad_s"]).max(axis=1)
    wind = servo["arm_tick"] < 0
    assert wind.sum() >= 2 and speed[-1] < 1e-3
    assert speed[wind][0] > 1e-2  # it was moving when the signal came
    assert np.all(np.diff(speed[wind][-10:]) <= 1e-9)
    assert gone(worker), "the policy worker outlived the command"


def interrupt_collect(cwd: Path, out_dir: Path, written: str, *args: str) -> str:
    """Start a long collect, SIGINT it once an episode file matching ``written`` exists;
    returns stderr after asserting the exit code 130."""
    proc = launch(
        "collect",
        "--episodes",
        "200",
        "--out",
        str(out_dir),
        "--image-size",
        "16",
        "16",
        *args,
        cwd=cwd,
    )
    t_end = time.monotonic() + 300
    while not list(out_dir.glob(written)):  # an episode is kept: the next one is under way
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < t_end, "no episode was written"
        time.sleep(0.1)  # polls for the file (the wait is on the file, not on this)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    return err


def test_sigint_stops_collect_and_leaves_a_loadable_dataset(tmp_path: Path) -> None:
    out_dir = tmp_path / "demos"
    err = interrupt_collect(tmp_path, out_dir, "episode_*.npz")
    assert "stopped by SIGINT" in err and "interrupted episode was dropped" in err
    data = DemoDataset(out_dir)
    n = len(data.meta.episodes)
    assert 1 <= n < 200
    assert sorted(p.name for p in out_dir.glob("episode_*.npz")) == sorted(
        e.file for e in data.meta.episodes
    )  # no half-written episode on disk
    for i in range(n):
        ep = data.episode(i)
        assert ep.images.shape[0] == ep.actions.shape[0] > 0


def test_sigint_stops_a_parallel_collect_and_merges_what_was_kept(tmp_path: Path) -> None:
    out_dir = tmp_path / "demos"
    interrupt_collect(tmp_path, out_dir, ".shard_*/episode_*.npz", "--workers", "2")
    data = DemoDataset(out_dir)
    assert 1 <= len(data.meta.episodes) < 200
    assert not list(out_dir.glob(".shard_*"))  # merged
    seeds = [e.seed for e in data.meta.episodes]
    assert seeds == sorted(seeds)


def test_sighup_stops_an_eval_series_and_marks_the_table(tmp_path: Path) -> None:
    proc = launch(
        "eval",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--episodes",
        "40",
        "--ensembles",
        "none,vote",
        "--json",
        cwd=tmp_path,
    )
    wait_for_worker(proc)
    assert proc.stderr is not None and proc.stdout is not None
    err_lines = LineWatcher(proc, proc.stderr)
    err_lines.wait_for("none  [")  # the first episode of the first cell is done
    proc.send_signal(signal.SIGHUP)
    out = proc.stdout.read()
    assert proc.wait(timeout=60) == 129, err_lines.close()
    table = json.loads(out.strip().splitlines()[-1])
    assert table["stopped_by"] == "SIGHUP"
    row = table["rows"][0]
    assert "vote" not in row["success"]  # the series stopped: vote never ran
    assert row["episodes"]["none"] < 40  # the interrupted episode is not counted
    assert (
        "Stopped by SIGHUP"
        in (
            Path(table["run_dir"])
            if Path(table["run_dir"]).is_absolute()
            else tmp_path / table["run_dir"]
        )
        .joinpath("table.md")
        .read_text()
    )
