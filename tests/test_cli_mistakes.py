"""User mistakes through the CLI: each is one line on stderr and exit 2 before anything runs
(no traceback, no run directory, nothing created), and options that do not apply are said so
and recorded as what ran."""

from __future__ import annotations

import argparse
import json
import re
import shutil
from pathlib import Path

import pytest
from cli_runner import CliResult, run_cli

from vote_ctrl.cli import build_parser
from vote_ctrl.config import load_config
from vote_ctrl.robot import load_robot
from vote_ctrl.sim.tasks import load_task

ROOT = Path(__file__).resolve().parents[1]


def refused(res: CliResult, *words: str) -> None:
    """Exit 2, one line naming the problem, no traceback."""
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert lines, res.stderr
    for w in words:
        assert w in lines[-1], lines[-1]


def no_runs(cwd: Path) -> None:
    assert not (cwd / "runs").exists() or not any((cwd / "runs").iterdir())


# -- collect -------------------------------------------------------------------------------------


def test_collect_refuses_bad_outputs_and_counts(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    base = ("collect", "--robot", "widowx", "--episodes", "1")
    refused(run_cli(*base, "--out", "afile", cwd=tmp_path), "--out afile", "not a directory")
    refused(
        run_cli(*base, "--out", "missing/sub", cwd=tmp_path), "parent missing", "does not exist"
    )
    assert not (tmp_path / "missing").exists()  # never created
    refused(run_cli(*base, "--out", "/proc/demos"), "cannot write")
    for workers in ("0", "-2"):
        refused(run_cli(*base, "--out", "d", "--workers", workers, cwd=tmp_path), "--workers")
    refused(run_cli(*base, "--out", "d", "--image-size", "0", "0", cwd=tmp_path), "--image-size")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "episode_000.npz").write_text("x")
    refused(run_cli(*base, "--out", "full", cwd=tmp_path), "not empty", "--overwrite")
    assert not (tmp_path / "d").exists()


def test_collect_refuses_a_read_only_directory(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        probe = ro / "probe"
        try:
            probe.write_text("x")
            probe.unlink()
            pytest.skip("permission bits are not enforced here (root)")
        except OSError:
            pass
        res = run_cli("collect", "--robot", "widowx", "--out", str(ro / "d"), "--episodes", "1")
        refused(res, "cannot write")
    finally:
        ro.chmod(0o755)


# -- train ---------------------------------------------------------------------------------------


def test_train_refuses_a_file_and_an_existing_run_without_resume(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    refused(run_cli("train", "--data", "d", "--out", "afile", cwd=tmp_path), "not a directory")
    run = tmp_path / "run"
    (run / "best").mkdir(parents=True)
    (run / "train_log.jsonl").write_text("{}\n")
    refused(
        run_cli("train", "--data", "d", "--out", "run", cwd=tmp_path),
        "not empty",
        "--resume",
        "--overwrite",
    )
    assert (run / "best").is_dir()  # nothing of it was touched
    refused(run_cli("train", "--out", "run", "--resume", "--overwrite", cwd=tmp_path), "pick one")


# -- eval ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("noise", "words"),
    [
        ("wrong_mode:2", "expected a number in [0, 1]"),
        ("gaussian:-0.01", "expected a number in [0, 0.05]"),
        ("gaussian:x", "must be numbers"),
        ("loud", "expected none, gaussian"),
    ],
)
def test_eval_noise_is_checked_before_anything_runs(noise: str, words: str, tmp_path: Path) -> None:
    res = run_cli("eval", "--robot", "widowx", "--noise", noise, "--episodes", "1", cwd=tmp_path)
    refused(res, "--noise", words)
    no_runs(tmp_path)


def test_eval_out_must_be_a_writable_directory(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    res = run_cli("eval", "--robot", "widowx", "--out", "afile", "--episodes", "1", cwd=tmp_path)
    refused(res, "eval --out afile", "not a directory")
    no_runs(tmp_path)  # refused before the first cell, not after the last


# -- sim -------------------------------------------------------------------------------------


def test_options_a_checkpoint_overrides_are_warned_and_recorded_as_run(tmp_path: Path) -> None:
    res = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--chunk",
        "16",
        "--set",
        "policy.image_width=32",
        "--quiet",
        "--json",
        "--set",
        "hw.max_steps=1",
        "--episodes",
        "1",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert "policy.chunk = 16" in res.stderr and "does not apply" in res.stderr
    assert "policy.image_width = 32" in res.stderr
    run_dir = tmp_path / json.loads(res.stdout.strip().splitlines()[-1])["run_dir"]
    recorded = load_config(config_file=run_dir / "config.toml").config
    assert recorded.policy.chunk == 8 and recorded.policy.image_width == 64
    assert "from the checkpoint pick_cube" in (run_dir / "config.toml").read_text()


def test_simulated_latency_on_the_wall_clock_is_refused(tmp_path: Path) -> None:
    res = run_cli(
        "sim", "--robot", "widowx", "--clock", "wall", "--latency-ms", "100", cwd=tmp_path
    )
    refused(res, "latency.constant_s", "--clock wall")
    no_runs(tmp_path)


def test_a_latency_beyond_every_horizon_is_warned(tmp_path: Path) -> None:
    res = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--latency-ms",
        "100000",
        "--quiet",
        "--json",
        cwd=tmp_path,
    )
    assert "no action can ever be executed" in res.stderr


def test_a_checkpoint_with_nan_statistics_is_refused(tmp_path: Path) -> None:
    ckpt = tmp_path / "nan"
    shutil.copytree(ROOT / "robots" / "widowx" / "policies" / "pick_cube", ckpt)
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["normalization"]["q99"][0] = float("nan")
    (ckpt / "config.json").write_text(json.dumps(cfg))
    res = run_cli("sim", "--robot", "widowx", "--policy", str(ckpt), cwd=tmp_path)
    refused(res, "config.json", "normalization.q99")
    no_runs(tmp_path)


def test_a_run_that_fails_to_start_is_marked_failed(tmp_path: Path) -> None:
    res = run_cli("sim", "--robot", "widowx", "--policy", "ws://127.0.0.1:9", cwd=tmp_path)
    refused(res, "could not start", "ws://127.0.0.1:9")
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "failed" and "Connection refused" in summary["error"]


def test_the_table_and_summary_say_what_they_count(tmp_path: Path) -> None:
    res = run_cli(
        "sim", "--robot", "widowx", "--policy", "scripted", "--json", "--quiet", cwd=tmp_path
    )
    assert res.returncode == 0, res.stderr
    head = next(ln for ln in res.stderr.splitlines() if "seed" in ln and "success" in ln)
    assert "act miss" in head and "servo miss" in head and "servo ticks" in head
    assert "act ticks: action steps run (5 Hz)" in res.stderr
    # the late count is said, whatever it is on this machine
    assert re.search(r"\d+ action ticks \(\d+ late\)", res.stderr), res.stderr
    line = json.loads(res.stdout.strip().splitlines()[-1])
    assert line["interrupted"] is False
    assert line["servo_ticks"] > 50 * line["action_ticks"]
    assert line["deadline_misses"] == line["action_misses"] + line["servo_misses"]
    summary = json.loads((tmp_path / line["run_dir"] / "summary.json").read_text())
    assert "servo_ticks" in summary["units"] and "action_ticks" in summary["units"]


# -- your own robot and task; list ---------------------------------------------------------------


def test_a_robot_folder_and_a_task_file_of_ones_own_by_relative_path(tmp_path: Path) -> None:
    mine = tmp_path / "myrobot"
    shutil.copytree(ROOT / "robots" / "widowx", mine, ignore=shutil.ignore_patterns("policies"))
    task = (ROOT / "sim" / "tasks" / "pick_cube.toml").read_text()
    assert "step_limit = 60" in task
    (tmp_path / "short.toml").write_text(task.replace("step_limit = 60", "step_limit = 7"))
    res = run_cli(
        "sim",
        "--robot",
        "./myrobot",
        "--task",
        "./short.toml",
        "--policy",
        "scripted",
        "--json",
        "--quiet",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    line = json.loads(res.stdout.strip().splitlines()[-1])
    assert line["action_ticks"] == 7  # the task file's own limit ran
    # the worker loads them by absolute path, whatever its working directory
    robot = load_robot(mine)
    assert robot.ref == str(mine.resolve()) and load_robot("widowx").ref == "widowx"
    assert load_task(tmp_path / "short.toml").ref == str((tmp_path / "short.toml").resolve())
    refused(run_cli("sim", "--robot", "./nothere", cwd=tmp_path), "has no robot.toml")
    refused(run_cli("sim", "--robot", "widowx", "--task", "./no.toml", cwd=tmp_path), "not found")


@pytest.mark.parametrize(
    ("kind", "names"),
    [
        ("robots", ["widowx", "piper", "openarm"]),
        ("tasks", ["pick_cube", "put_in_bowl"]),
        (
            "policies",
            ["default", "scripted", "widowx/pick_cube", "widowx/put_in_bowl", "ws://HOST:PORT"],
        ),
    ],
)
def test_list(kind: str, names: list[str]) -> None:
    res = run_cli("list", kind)
    assert res.returncode == 0, res.stderr
    firsts = [ln.split()[0] for ln in res.stdout.splitlines()]
    assert set(names) <= set(firsts)
    assert all(len(ln.split(None, 1)) == 2 for ln in res.stdout.splitlines())  # described


def test_every_flag_has_help() -> None:
    missing = []

    def walk(p: argparse.ArgumentParser, path: str) -> None:
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    walk(sp, f"{path} {name}")
            elif not a.help:
                missing.append(f"{path} {a.option_strings or a.dest}")

    walk(build_parser(), "vote-ctrl")
    assert not missing


def test_messages_use_the_cli_words() -> None:
    text = (ROOT / "vote_ctrl" / "policy" / "vote" / "data.py").read_text()
    assert "pass overwrite=True" not in text
    assert "vote-ctrl collect --overwrite" in text


# -- output paths of sim and report; the sweep of the other commands -----------------------------


@pytest.mark.parametrize(
    ("video", "words"),
    [
        ("/etc/passwd/x.mp4", "is not a directory"),
        ("/proc/x.mp4", "cannot create a file"),
        ("nonexistent_dir/x.mp4", "does not exist"),
        ("x.avi", "ending in .mp4"),
    ],
)
def test_a_bad_video_path_is_refused_before_the_first_tick(
    video: str, words: str, tmp_path: Path
) -> None:
    refused(run_cli("sim", "--robot", "widowx", "--video", video, cwd=tmp_path), words)
    no_runs(tmp_path)
    assert not (tmp_path / "nonexistent_dir").exists()


def test_report_out_writes_the_plots_elsewhere(tmp_path: Path) -> None:
    res = run_cli(
        "sim", "--robot", "widowx", "--policy", "scripted", "--json", "--quiet", cwd=tmp_path
    )
    run_dir = tmp_path / json.loads(res.stdout.strip().splitlines()[-1])["run_dir"]
    res = run_cli("report", str(run_dir), "--out", str(tmp_path / "plots"))
    assert res.returncode == 0, res.stderr
    written = [Path(p) for p in res.stdout.split()]
    assert written and all(p.parent == tmp_path / "plots" and p.is_file() for p in written)
    assert not list((run_dir / "episode_000").glob("*.png"))
    refused(run_cli("report", str(run_dir), "--out", str(tmp_path / "no" / "plots")), "no")


@pytest.mark.parametrize(
    "args",
    [
        ["bench", "policy", "--calls", "0"],
        ["bench", "policy", "--threads", "0"],
        ["bench", "policy", "--warmup", "-1"],
        ["bench", "pipeline", "--episodes", "0"],
        ["bench", "pipeline", "--repeats", "0"],
        ["bench", "remote", "--warmup", "-1"],
        ["bench", "remote", "--protocols", "carrier-pigeon"],
        ["emulate", "--robot", "piper", "--seconds", "-1"],
        ["serve", "--port", "70000"],
        ["hw", "--robot", "piper", "--scene-port", "-3"],
        ["report", "runs", "--episode", "-1"],
    ],
)
def test_the_other_commands_range_check_their_flags(args: list[str], tmp_path: Path) -> None:
    res = run_cli(*args, cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "error:" in res.stderr.strip().splitlines()[-1]
