"""`vote-ctrl bench loop` runs and prints its JSON (a smoke test: no timing is asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def test_bench_loop_prints_both_modes_and_the_floor(tmp_path: Path) -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "vote_ctrl.cli",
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
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MUJOCO_GL": "egl"},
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
        assert 400 <= r["servo"]["ticks"] <= 510 and r["action"]["ticks"] >= 4
        assert r["chunks"] >= 3 and set(r["chunk_latency_ms"]) == {"p50", "p99"}
        assert isinstance(r["stalls_over_5ms"], int)
    assert res["floor"]["servo"]["ticks"] >= 400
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
