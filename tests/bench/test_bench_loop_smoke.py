"""`vote-ctrl bench loop` runs and prints its JSON (a smoke test: no timing is asserted)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_runner import run_cli


@pytest.mark.slow
def test_bench_loop_prints_both_modes_and_the_floor(tmp_path: Path) -> None:
    out = run_cli(
        "bench",
        "loop",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--seconds",
        "1",
        "--block-s",
        "1",
        "--json",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    for mode in ("thread", "process"):
        r = res[mode]
        for tick in ("servo", "action"):
            assert set(r[tick]) >= {
                "p50_us",
                "p99_us",
                "p999_us",
                "max_us",
                "misses",
                "achieved_hz",
            }
        # never more ticks than the grids have in 1 s (how many ran is load, not plumbing)
        assert 1 <= r["servo"]["ticks"] <= 510 and 1 <= r["action"]["ticks"] <= 6
        assert r["chunks"] >= 1 and set(r["chunk_latency_ms"]) == {"p50", "p99"}
        assert isinstance(r["stalls_over_5ms"], int)
    assert 1 <= res["floor"]["servo"]["ticks"] <= 510
    assert res["ratio_p99"] is None or res["ratio_p99"] > 0
    assert res["setup"]["inference"]["process"]["mode"] == "process"
    assert set(res["targets"]) == {
        "servo_p99_us<=100",
        "servo_p999_us<=500",
        "stalls_over_5ms==0",
        "misses<=0.1%",
        "ratio_p99>=5",
    }
    assert "loop benchmark" in out.stderr  # the table goes to stderr with --json
