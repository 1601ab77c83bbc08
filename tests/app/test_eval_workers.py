"""``vote-ctrl eval --workers N``: the same table, per-episode rows and run directory as one
process (timings and CPU placement aside), a bad count refused in one line, and a signal that
stops every worker and keeps what finished."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_runner import run_cli
from watch import LineWatcher

from vote_ctrl.runlog import read_arrays

# Measured durations (s) of the episode records: what one run took, never what it did.
TIMINGS = {
    "chunks.csv": {"compute_s"},
    "ticks.npz": {"loop_compute_s", "arm_ik_s", "arm_ee_s"},
    "servo.npz": {"loop_compute_s", "arm_command_s", "arm_read_s", "arm_servo_path_s"},
}
# Where the episode ran: the CPU plan and the policy worker's pid and CPUs.
PLACEMENT = {"cpus", "inference"}
# The run itself: when it ran, for how long, where.
RUN_FIELDS = {"wall_s", "run_dir"}

EVAL = (
    "eval",
    "--robot",
    "widowx",
    "--policy",
    "scripted",
    "--ensembles",
    "none,vote",
    "--episodes",
    "4",
    "--seed",
    "100",
    "--noise",
    "gaussian:0.012",  # some episodes fail: their directories are compared too
    "--json",
    "--quiet",
)

# Long enough that a signal comes while the workers run (scripted, without noise).
LONG = (*EVAL[:7], "--episodes", "40", "--seed", "100", "--json")


def _eval(cwd: Path, *extra: str) -> tuple[dict[str, Any], Path, str]:
    """An in-process eval: its table.json, its run directory and its stderr."""
    res = run_cli(*EVAL, *extra, cwd=cwd)
    assert res.returncode == 0, res.stderr
    table: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    return table, cwd / table["run_dir"], res.stderr


def _same_episode(a: Path, b: Path) -> None:
    """Two episode directories hold the same record, measured durations and placement aside."""
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    for name in ("ticks.npz", "servo.npz"):
        x, y = read_arrays(a / name), read_arrays(b / name)
        assert sorted(x) == sorted(y), name
        for key in set(x) - TIMINGS[name]:
            assert np.array_equal(x[key], y[key], equal_nan=True), (a / name, key)
    rows = [list(csv.DictReader((d / "chunks.csv").open())) for d in (a, b)]
    assert len(rows[0]) == len(rows[1])
    for r, s in zip(*rows, strict=True):
        assert {k: v for k, v in r.items() if k not in TIMINGS["chunks.csv"]} == {
            k: v for k, v in s.items() if k not in TIMINGS["chunks.csv"]
        }
    for name in ("summary.json", "faults.json"):
        x, y = (json.loads((d / name).read_text()) for d in (a, b))
        if isinstance(x, dict):
            x, y = ({k: v for k, v in d.items() if k not in PLACEMENT} for d in (x, y))
        assert x == y, a / name


@pytest.mark.slow
def test_two_workers_give_the_table_rows_and_records_of_one(tmp_path: Path) -> None:
    one, one_dir, _ = _eval(tmp_path)
    two, two_dir, err = _eval(tmp_path, "--workers", "2")
    assert {k: v for k, v in one.items() if k not in RUN_FIELDS} == {
        k: v for k, v in two.items() if k not in RUN_FIELDS
    }
    assert one["stopped_by"] == "completed" and len(one["cells"]) == 2
    for name in ("table.md", "config.toml"):
        assert (one_dir / name).read_text() == (two_dir / name).read_text()
    assert sorted(str(p.relative_to(one_dir)) for p in one_dir.rglob("*")) == sorted(
        str(p.relative_to(two_dir)) for p in two_dir.rglob("*")
    )
    failed = 0
    for series in ("scripted_expert-none", "scripted_expert-vote"):
        a, b = (json.loads((d / series / "summary.json").read_text()) for d in (one_dir, two_dir))
        assert a == b  # the per-episode rows too, in seed order
        assert [r["seed"] for r in a["per_episode"]] == [100, 101, 102, 103]
        for ep in sorted((one_dir / series).glob("episode_*")):
            _same_episode(ep, two_dir / series / ep.name)
            failed += 1
    assert failed > 0, "no episode failed: nothing of the episode records was compared"
    assert "Traceback" not in err


@pytest.mark.parametrize("bad", ["0", "-3"])
def test_a_bad_worker_count_is_one_line_exit_2(tmp_path: Path, bad: str) -> None:
    res = run_cli(
        "eval", "--robot", "widowx", "--policy", "scripted", "--workers", bad, cwd=tmp_path
    )
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and f"--workers {bad}" in lines[0], res.stderr
    assert not (tmp_path / "runs").exists()  # refused before anything ran


@pytest.mark.slow
def test_a_policy_that_cannot_start_in_the_workers_is_one_line_exit_2(tmp_path: Path) -> None:
    res = run_cli(
        *("eval", "--robot", "widowx", "--policy", "ws://127.0.0.1:9", "--ensembles", "none"),
        *("--episodes", "2", "--workers", "2", "--quiet"),
        cwd=tmp_path,
    )
    assert res.returncode == 2, res.stderr
    errors = [ln for ln in res.stderr.splitlines() if "error" in ln.lower()]
    assert len(errors) == 1 and "could not start" in errors[0], res.stderr
    assert "ws://127.0.0.1:9" in errors[0] and "Traceback" not in res.stderr
    (run,) = (tmp_path / "runs").iterdir()
    assert json.loads((run / "summary.json").read_text())["status"] == "failed"


def _tagged(tag: str) -> list[int]:
    """Live (not zombie) processes whose environment holds ``tag``."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if tag.encode() not in (proc / "environ").read_bytes():
                continue
            state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:  # gone meanwhile, or not ours
            continue
        if state != "Z":
            found.append(int(proc.name))
    return found


@pytest.mark.slow
def test_sigint_stops_every_worker_and_keeps_what_finished(tmp_path: Path) -> None:
    tag = f"VOTE_CTRL_TEST_TAG={uuid.uuid4().hex}"
    env = {**os.environ, "MUJOCO_GL": "egl", tag.split("=")[0]: tag.split("=")[1]}
    proc = subprocess.Popen(
        [sys.executable, "-m", "vote_ctrl.cli", *LONG, "--workers", "2"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stderr is not None
    err = LineWatcher(proc, proc.stderr)
    try:
        err.wait_for("eval, 2 workers  [")  # an episode is done: both workers were started
        assert len(_tagged(tag)) >= 3, "the parent and its 2 workers"
        proc.send_signal(signal.SIGINT)
        out = proc.stdout.read()
        assert proc.wait(timeout=300) == 130, err.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert _tagged(tag) == [], "a worker or its policy worker outlived the command"
    table = json.loads(out.strip().splitlines()[-1])
    assert table["stopped_by"] == "SIGINT"
    run = tmp_path / table["run_dir"]
    assert "Stopped by SIGINT" in (run / "table.md").read_text()
    seeds = table["seeds"]
    ran = 0
    for cell in table["cells"]:
        summary = json.loads((run / cell["dir"] / "summary.json").read_text())
        rows = summary["per_episode"]
        assert [r["seed"] for r in rows] == sorted(r["seed"] for r in rows)  # merged in order
        assert cell["episodes"] == sum(not r["interrupted"] for r in rows)
        ran += cell["episodes"]
        for r in rows:
            if r["interrupted"]:
                assert r["stopped_by"] == "SIGINT"
        by_seed = {r["seed"]: r for r in rows}
        for ep in (run / cell["dir"]).glob("episode_*"):  # the failed and interrupted ones
            kept = json.loads((ep / "summary.json").read_text())
            assert kept["seed"] == seeds[int(ep.name.removeprefix("episode_"))]
            row = by_seed[kept["seed"]]
            assert {k: kept[k] for k in row} == row
    assert 1 <= ran < 2 * 40
    assert "Traceback" not in err.close()
