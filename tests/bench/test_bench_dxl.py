"""``vote-ctrl bench dxl`` end to end on one baud rate: the emulator in its own process, both
back ends, the wire limit of the tick's bytes. Rates are what the machine gives (printed by
the benchmark, never bounded here)."""

from __future__ import annotations

import pytest

from vote_ctrl.bench.dxl import run_dxl_bench
from vote_ctrl.config import load_config


@pytest.mark.slow
def test_bench_dxl_reports_both_back_ends_against_the_wire_limit() -> None:
    res = run_dxl_bench(0.3, load_config(robot="widowx").config, bauds=(1_000_000,))
    rows = {(r["read"], r["backend"]): r for r in res["rows"]}
    assert set(rows) == {
        (read, backend)
        for read in ("sync_read", "fast_sync_read")
        for backend in ("vote-ctrl codec + pyserial", "dynamixel-sdk")
    }
    ours = rows[("sync_read", "vote-ctrl codec + pyserial")]
    # 6 goals (14 + 6 x 5) + the gripper's PWM (14 + 3) + 9 x 12 bytes read (23 + 9 x 23)
    assert ours["tick_bytes"] == 291 and ours["wire_limit_hz"] == pytest.approx(343.6, abs=0.1)
    assert rows[("fast_sync_read", "dynamixel-sdk")]["tick_bytes"] == 236
    assert all(r["ticks"] > 0 and r["achieved_hz"] > 0 for r in rows.values())
    assert res["default_servo_hz"] == 200.0
