"""What a new user met and should not: each case is a defect found by trying the commands, and
each test failed on the code as it was."""

from __future__ import annotations

import argparse
import ast
import json
import os
import shutil
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import imageio.v3 as iio
import pytest
from cli_runner import run_cli

import vote_ctrl
from vote_ctrl.app.policy import policy_warnings, resolve_policy
from vote_ctrl.app.summary import episode_table, stop_words, summary_text
from vote_ctrl.config import load_config

ROOT = Path(__file__).resolve().parents[2]


def vote_ctrl_process(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``vote-ctrl *args`` in a fresh interpreter: what the user's terminal shows, the policy
    worker's stderr included."""
    return subprocess.run(
        [sys.executable, "-m", "vote_ctrl.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )


def one_error_line(res: subprocess.CompletedProcess[str], *words: str) -> None:
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    errors = [ln for ln in res.stderr.splitlines() if "error" in ln.lower()]
    assert len(errors) == 1, res.stderr
    for w in words:
        assert w in errors[0], errors[0]


@pytest.mark.slow
def test_a_policy_that_cannot_start_is_one_line_without_the_workers_traceback(
    tmp_path: Path,
) -> None:
    res = vote_ctrl_process(
        "sim", "--robot", "widowx", "--policy", "ws://127.0.0.1:9", "--episodes", "1", cwd=tmp_path
    )
    one_error_line(res, "could not start", "ws://127.0.0.1:9", "cannot connect")
    bad = tmp_path / "bad"
    shutil.copytree(ROOT / "robots" / "widowx" / "policies" / "pick_cube", bad)
    weights = bad / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    res = vote_ctrl_process("sim", "--robot", "widowx", "--policy", str(bad), cwd=tmp_path)
    one_error_line(res, "could not start", "model.safetensors", "sha256 mismatch")


def test_an_interrupted_episode_is_not_shown_as_a_failure() -> None:
    row = {
        "seed": 3,
        "success": False,
        "interrupted": True,
        "steps_to_success": None,
        "committee_mean": 0.0,
    }
    table = episode_table([row])
    line = table.splitlines()[1]
    assert "interrupted" in line and " no " not in f" {line} "
    summary = {
        "episodes": 0,
        "interrupted_episodes": 1,
        "stopped_by": "SIGINT",
        "success_rate": 0.0,
        "steps_to_success_mean": None,
        "action_ticks": 4,
        "action_misses": 0,
        "servo_ticks": 400,
        "servo_misses": 0,
        "safety_interventions": 0,
        "stale_dropped": 0,
        "chunks": 1,
        "latency_p50_ms": None,
        "run_dir": "runs/x",
    }
    text = summary_text(summary)
    assert "0.0%" not in text and "of 0" not in text
    assert "no episode ran to its end (1 interrupted by SIGINT, not counted)" in text


def test_stop_reasons_are_words() -> None:
    assert stop_words("until") == "ended when the task succeeded"
    assert stop_words("max_steps") == "ended at the step limit"
    assert stop_words("SIGINT") == "stopped by SIGINT"
    assert stop_words("fault:stale_policy") == "stopped by a fault (stale_policy)"
    assert "until" not in stop_words("until")


@pytest.mark.slow
def test_video_records_every_episode(tmp_path: Path) -> None:
    base = (
        "sim",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--quiet",
        "--json",
        "--set",
        "planner.mode=thread",
        "--set",
        "sim.video_fps=5",
    )
    one = run_cli(*base, "--episodes", "1", "--video", "one.mp4", cwd=tmp_path)
    two = run_cli(*base, "--episodes", "2", "--video", "two.mp4", cwd=tmp_path)
    assert one.returncode == 0 and two.returncode == 0, (one.stderr, two.stderr)
    frames_one = iio.imread(tmp_path / "one.mp4").shape[0]
    frames_two = iio.imread(tmp_path / "two.mp4").shape[0]
    rows = json.loads(
        (tmp_path / json.loads(two.stdout.splitlines()[-1])["run_dir"] / "summary.json").read_text()
    )["per_episode"]
    assert len(rows) == 2
    # the second episode (seed 1) adds its own frames: about its length at 5 frames per step
    assert frames_two > frames_one + 0.5 * rows[1]["steps"]


def test_remote_keys_for_a_local_policy_are_said_not_to_apply(tmp_path: Path) -> None:
    res = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--episodes",
        "1",
        "--quiet",
        "--set",
        "remote.variant='oft'",
        "--set",
        "planner.mode=thread",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert "remote.variant (from --set remote.variant='oft') does not apply" in res.stderr


def test_default_where_no_policy_ships_warns_that_the_expert_runs(tmp_path: Path) -> None:
    res = run_cli(
        "sim",
        "--robot",
        "piper",
        "--task",
        "put_in_bowl",
        "--episodes",
        "1",
        "--quiet",
        "--set",
        "planner.mode=thread",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert "no policy ships for robot piper and task put_in_bowl" in res.stderr
    assert "scripted expert" in res.stderr and "privileged" in res.stderr
    widowx = load_config(robot="widowx")  # a policy ships: nothing to warn about
    assert policy_warnings(widowx, resolve_policy(widowx.config)) == []


def test_a_missing_policy_path_says_it_does_not_exist(tmp_path: Path) -> None:
    res = run_cli("sim", "--robot", "widowx", "--policy", "./missing.safetensors", cwd=tmp_path)
    assert res.returncode == 2
    assert "'./missing.safetensors': no such file or directory" in res.stderr
    (tmp_path / "weights.safetensors").write_bytes(b"x")
    res = run_cli("sim", "--robot", "widowx", "--policy", "weights.safetensors", cwd=tmp_path)
    assert res.returncode == 2 and "is a file, not a checkpoint directory" in res.stderr


@pytest.mark.slow
def test_a_closed_pipe_is_not_a_traceback(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "vote_ctrl.cli", "config", "keys"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
    )
    assert proc.stdout is not None and proc.stderr is not None
    assert proc.stdout.readline().startswith("run.")
    proc.stdout.close()  # what `| head -1` does
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err


def test_list_without_a_kind_lists_everything(tmp_path: Path) -> None:
    res = run_cli("list", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    for kind in ("robots:", "tasks:", "policies:"):
        assert kind in res.stdout
    assert "widowx" in res.stdout and "pick_cube" in res.stdout


def _imported_distributions() -> dict[str, set[str]]:
    """For every third-party module vote_ctrl imports, the distributions that provide it
    (normalized names)."""
    owners = metadata.packages_distributions()
    tops: set[str] = set()
    for path in Path(vote_ctrl.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                tops.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                tops.add(node.module.split(".")[0])
    third = tops - set(sys.stdlib_module_names) - {"vote_ctrl", "__future__"}
    return {
        top: {d.lower().replace("_", "-") for d in owners.get(top, [])} for top in sorted(third)
    }


def test_every_imported_package_is_declared() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = set()
    extras = [r for reqs in project["optional-dependencies"].values() for r in reqs]
    for req in [*project["dependencies"], *extras]:
        name = req.split(";")[0]
        for sep in "<>=!~[ ":
            name = name.split(sep)[0]
        declared.add(name.lower().replace("_", "-"))
    # openpi-client and openpi-server are installed without their dependencies (set-up)
    declared |= {"openpi-client", "openpi-server"}
    imported = _imported_distributions()
    missing = {top: sorted(d) for top, d in imported.items() if d and not d & declared}
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
    assert "annotated-types" in imported["annotated_types"]  # the walk sees a direct import


def test_flags_are_typed_values_recorded_as_typed(tmp_path: Path) -> None:
    odd = 'my"ckpt\\v2'  # a quote and a backslash: once TOML text, now the value itself
    res = run_cli("sim", "--robot", "widowx", "--policy", odd, cwd=tmp_path)
    assert res.returncode == 2 and repr(odd) in res.stderr, res.stderr
    res = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--chunk",
        "4",
        "--episodes",
        "1",
        "--quiet",
        "--json",
        "--set",
        "planner.mode=thread",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    run_dir = tmp_path / json.loads(res.stdout.splitlines()[-1])["run_dir"]
    recorded = (run_dir / "config.toml").read_text()
    assert "chunk = 4  # from --chunk 4" in recorded
    assert 'name = "scripted"  # from --policy scripted' in recorded
    assert "--set sim." not in recorded


def test_one_flag_name_per_key_across_commands() -> None:
    from vote_ctrl.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    flags = {
        name: {o for a in p._actions for o in a.option_strings} for name, p in sub.choices.items()
    }
    assert "--can" in flags["hw"] and "--can" in flags["emulate"]
    assert not any("--channel" in f for f in flags.values())
    assert "--seconds" in flags["emulate"] and "--duration" not in flags["emulate"]
