"""``vote-ctrl eval`` latency and execution sweeps: one cell per value on the same seeds,
repeatable bit for bit on the simulated clock, the table and the plot written, bad values
refused in one line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from cli_runner import run_cli

from vote_ctrl.app.sweep import (
    SWEEP_PLOT,
    SWEEP_TABLE,
    parse_executions,
    parse_latencies,
    parse_latency,
    wilson_interval,
)
from vote_ctrl.errors import VoteCtrlError

SWEEP = (
    "eval",
    "--robot",
    "widowx",
    "--policy",
    "scripted",
    "--ensembles",
    "none,fresh",
    "--episodes",
    "2",
    "--seed",
    "11",
    "--latency-ms",
    "0,450,300:0.4",
    "--execution",
    "sync,async",
    "--json",
    "--quiet",
)


def _sweep(tmp_path: Path, name: str) -> dict[str, Any]:
    p = run_cli(*SWEEP, "--out", str(tmp_path / name), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_a_sweep_is_one_cell_per_value_and_repeats_bit_for_bit(tmp_path: Path) -> None:
    a, b = _sweep(tmp_path, "a"), _sweep(tmp_path, "b")
    cells = a["cells"]
    assert len(cells) == 3 * 2 * 2
    assert {c["latency"] for c in cells} == {"0 ms", "450 ms", "300 ms (lognormal, sigma 0.4)"}
    assert {c["execution"] for c in cells} == {"sync", "async"}
    assert all(c["episodes"] == 2 for c in cells)
    # the simulated clock: every figure of every cell is the same in a second run
    strip = [{k: v for k, v in c.items() if k != "dir"} for c in cells]
    assert strip == [{k: v for k, v in c.items() if k != "dir"} for c in b["cells"]]
    assert a["rows"] == b["rows"]
    # sync waits: at 450 ms it takes more steps to succeed than async where both succeed
    by = {(c["latency"], c["execution"], c["ensemble"]): c for c in cells}
    s, x = by[("450 ms", "sync", "none")], by[("450 ms", "async", "none")]
    if s["successes"] and x["successes"]:
        assert s["steps_to_success_mean"] > x["steps_to_success_mean"]
    for name in ("table.md", "table.json", SWEEP_TABLE, SWEEP_PLOT):
        assert (tmp_path / "a" / name).is_file()
    assert (tmp_path / "a" / SWEEP_PLOT).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (tmp_path / "a" / SWEEP_TABLE).read_text()
    assert "| 450 ms |" in md and "scripted expert sync none" in md


def test_latency_and_execution_values_are_checked() -> None:
    assert parse_latency("300").keys == {"model": "constant", "constant_s": 0.3}
    spec = parse_latency("300:0.25")
    assert spec.keys == {"model": "lognormal", "median_s": 0.3, "sigma": 0.25}
    assert [s.ms for s in parse_latencies("0, 150,700")] == [0.0, 150.0, 700.0]
    assert parse_executions("sync,async") == ["sync", "async"]
    for bad in ("-5", "abc", "0:0.3", "300:9", "nan"):
        with pytest.raises(VoteCtrlError, match="--latency-ms"):
            parse_latency(bad)
    with pytest.raises(VoteCtrlError, match="given twice"):
        parse_latencies("300,300")
    for bad in ("fast", "sync,sync", ""):
        with pytest.raises(VoteCtrlError, match="--execution"):
            parse_executions(bad)


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(47, 50)
    assert round(lo * 100, 1) == 83.8 and round(hi * 100, 1) == 97.9
    assert wilson_interval(50, 50)[1] == pytest.approx(1.0) and wilson_interval(0, 0) == (0.0, 1.0)
    assert round(wilson_interval(50, 50)[0] * 100, 1) == 92.9


def test_a_bad_sweep_flag_is_one_line_exit_2(tmp_path: Path) -> None:
    p = run_cli("eval", "--robot", "widowx", "--latency-ms", "fast", cwd=tmp_path)
    assert p.returncode == 2 and "--latency-ms 'fast'" in p.stderr
    assert "Traceback" not in p.stderr
    p = run_cli("sim", "--robot", "widowx", "--execution", "sync,async", cwd=tmp_path)
    assert p.returncode == 2 and "sim runs one mode" in p.stderr


def test_the_plot_takes_every_rate_its_intervals_round_around(tmp_path: Path) -> None:
    """Every k of n, 0 and n included, plots (Wilson's bound for k = n can round a hair below
    the rate, 0.9999999999999999 for 1.0, which matplotlib refuses as a negative error bar)."""
    from vote_ctrl.app.sweep import sweep_plot

    n = 50
    cells = [
        {
            "policy": "p",
            "execution": "auto",
            "ensemble": "none",
            "latency_ms": float(k),
            "success_rate": k / n,
            "wilson95": list(wilson_interval(k, n)),
            "steps_to_success_mean": 30.0 if k else None,
        }
        for k in range(n + 1)
    ]
    sweep_plot(cells, tmp_path / SWEEP_PLOT, "all rates")
    assert (tmp_path / SWEEP_PLOT).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
