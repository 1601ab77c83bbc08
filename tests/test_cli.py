"""The command line: help, version, config show, errors as one line with exit code 2.

In this process (``cli_runner``) except for the one test of the real entry point.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runner import run_cli

from vote_ctrl import __version__
from vote_ctrl.cli import main


def test_help_and_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"vote-ctrl {__version__}"
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "config" in out and "bench" in out


def test_config_show_prints_resolved_toml(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "show", "--robot", "widowx", "--set", "ensemble.tau=0.3"]) == 0
    out = capsys.readouterr().out
    assert 'robot = "widowx"' in out and "tau = 0.3  # from --set ensemble.tau=0.3" in out
    assert "action_hz = 5.0  # from robots/widowx/robot.toml" in out
    assert main(["config", "show", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["ensemble"]["kind"] == "vote" and data["control"]["servo_hz"] == 500.0


@pytest.mark.parametrize(
    "args, needle",
    [
        (
            ["config", "show", "--set", "ensemble.tau=2"],
            "ensemble.tau: expected a number in [-1, 1], got 2",
        ),
        (["config", "show", "--set", "control.action_hz=-1"], "control.action_hz"),
        (["config", "show", "--robot", "nope"], "unknown robot 'nope'"),
    ],
)
def test_user_errors_exit_2_with_one_line_and_no_traceback(args: list[str], needle: str) -> None:
    p = run_cli(*args)
    assert p.returncode == 2
    assert needle in p.stderr
    assert "Traceback" not in p.stderr and p.stderr.count("\n") == 1


def test_the_entry_point_exits_2_with_one_line(tmp_path: Path) -> None:
    # `python -m vote_ctrl.cli`, as the installed `vote-ctrl` script runs it: the exit status
    # and the single stderr line are what a shell script sees.
    p = subprocess.run(
        [sys.executable, "-m", "vote_ctrl.cli", "config", "show", "--set", "ensemble.tau=2"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr == (
        "vote-ctrl: error: --set ensemble.tau=2: ensemble.tau: expected a number in [-1, 1], "
        "got 2\n"
    )


def test_bad_config_file_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "mine.toml"
    bad.write_text("[ensemble]\ntau = -3\n")
    p = run_cli("config", "show", "--config", str(bad))
    assert p.returncode == 2 and "mine.toml: ensemble.tau" in p.stderr
    assert "Traceback" not in p.stderr


def test_config_keys_lists_the_schema(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "keys"]) == 0
    out = capsys.readouterr().out
    assert "ensemble.tau: a number in [-1, 1]" in out and "control.action_hz" in out


def test_bench_clock_prints_one_json_object_last() -> None:
    # A smoke test of the benchmark's plumbing: no timing is asserted here (shared machines).
    p = run_cli("bench", "clock", "--hz", "200", "--seconds", "0.5", "--load", "none", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    for loop in ("wall", "naive_sleep"):
        for key in ("p50_us", "p99_us", "p999_us", "max_us", "misses", "achieved_hz"):
            assert key in res[loop]
    assert res["hz"] == 200 and "sched_fifo" in res["wall"]["rt"]
    assert 1 <= res["wall"]["ticks"] <= 101  # never more than the 200 Hz grid has in 0.5 s


def test_bench_clock_rejects_bad_rate() -> None:
    p = run_cli("bench", "clock", "--hz", "-5")
    assert p.returncode == 2 and "expected a value > 0" in p.stderr


def test_runs_from_outside_the_checkout(tmp_path: Path) -> None:
    p = run_cli("config", "show", "--robot", "widowx", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert 'robot = "widowx"' in p.stdout


def test_bench_pipeline_smoke() -> None:
    # Plumbing only (no timing asserted): every stage is measured and reported.
    p = run_cli("bench", "pipeline", "--episodes", "1", "--repeats", "1", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert set(res["stages"]) == {
        "ee",
        "ik-mink",
        "ik-pinocchio",
        "ruckig",
        "safety-osqp",
        "safety-daqp",
    }
    for key in ("action_tick", "servo_tick"):
        assert {"p50_us", "p99_us", "max_us"} <= set(res[key]) and res[key]["n"] > 10
