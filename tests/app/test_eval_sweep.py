"""``vote-ctrl eval --sweep FILE``: a cell's results are those of the same eval flags, a
re-run skips the finished cells (said, one line each) and re-runs a removed or interrupted
one, and a bad sweep file is one line, exit 2."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from cli_runner import run_cli

SWEEP = """\
robot = "widowx"
policies = ["scripted"]
ensembles = ["none", "vote"]
latencies_ms = [0, 300]
episodes = 2
seed = 100
"""
CELLS = {  # sweep cell -> (its series folder, the series folder of the equivalent eval)
    "scripted-none-0ms": ("scripted_expert-none", "scripted_expert-none-0_ms_auto"),
    "scripted-vote-0ms": ("scripted_expert-vote", "scripted_expert-vote-0_ms_auto"),
    "scripted-none-300ms": ("scripted_expert-none", "scripted_expert-none-300_ms_auto"),
    "scripted-vote-300ms": ("scripted_expert-vote", "scripted_expert-vote-300_ms_auto"),
}


def _sweep(cwd: Path) -> tuple[dict[str, Any], str]:
    res = run_cli("eval", "--sweep", "s.toml", "--out", "out", "--quiet", "--json", cwd=cwd)
    assert res.returncode == 0, res.stderr
    table: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    return table, res.stderr


def _summary(d: Path) -> dict[str, Any]:
    out: dict[str, Any] = json.loads((d / "summary.json").read_text())
    return out


@pytest.mark.slow
def test_a_2x2_sweep_is_the_eval_flags_cell_by_cell_and_resumes(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(SWEEP)
    table, err = _sweep(tmp_path)
    assert [c["cell"] for c in table["cells"]] == list(CELLS)
    assert {c["status"] for c in table["cells"]} == {"ran"}
    res = run_cli(
        *("eval", "--robot", "widowx", "--policy", "scripted", "--ensembles", "none,vote"),
        *("--latency-ms", "0,300", "--episodes", "2", "--seed", "100", "--quiet", "--json"),
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    flags = json.loads(res.stdout.strip().splitlines()[-1])
    run = tmp_path / flags["run_dir"]
    out = tmp_path / "out"
    for cell, (series, flag_series) in CELLS.items():
        assert _summary(out / cell / series) == _summary(run / flag_series), cell
        ours = sorted(p.name for p in (out / cell / series).iterdir())
        assert ours == sorted(p.name for p in (run / flag_series).iterdir())
    by_cell = {c["cell"]: c for c in table["cells"]}
    for c in flags["cells"]:
        name = f"scripted-{c['ensemble']}-{c['latency'].replace(' ', '')}"
        assert by_cell[name]["successes"] == c["successes"], name
    assert "| scripted-vote-300ms |" in (out / "table.md").read_text()

    # a re-run skips every cell, one line each, and runs nothing
    stamps = {c: (out / c / "table.json").stat().st_mtime_ns for c in CELLS}
    again, err = _sweep(tmp_path)
    for cell in CELLS:
        assert f"cell {cell}: done, skipped" in err
    assert {c["status"] for c in again["cells"]} == {"skipped"}
    assert stamps == {c: (out / c / "table.json").stat().st_mtime_ns for c in CELLS}
    assert [c["successes"] for c in again["cells"]] == [c["successes"] for c in table["cells"]]

    # a removed cell and an interrupted one (no table.json yet) run again; the rest skip
    shutil.rmtree(out / "scripted-none-0ms")
    (out / "scripted-vote-300ms" / "table.json").unlink()
    third, err = _sweep(tmp_path)
    status = {c["cell"]: c["status"] for c in third["cells"]}
    assert status == {
        "scripted-none-0ms": "ran",
        "scripted-vote-0ms": "skipped",
        "scripted-none-300ms": "skipped",
        "scripted-vote-300ms": "ran",
    }
    assert "cell scripted-vote-300ms: incomplete or changed, re-run" in err
    for cell, (series, flag_series) in CELLS.items():
        assert _summary(out / cell / series) == _summary(run / flag_series), cell
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('ensemble = ["vote"]\n', "ensemble: unknown key"),
        ('ensembles = ["vote", "nope"]\n', "ensembles: unknown ensemble 'nope'"),
        ('latencies_ms = [0, "fast"]\n', "latencies_ms: expected milliseconds"),
        ('executions = ["later"]\n', "executions: expected 'async', 'sync' or 'auto'"),
        ('shifts = ["nowhere"]\n', "shifts: 'nowhere': no shift named"),
        ("episodes = 0\n", "episodes: expected an integer >= 1"),
        ("seeds = [1, 2]\nepisodes = 2\n", "seeds: give seeds, or episodes (and seed)"),
        ('episodes = "2"\n', "episodes: expected an integer"),
        ("episodes = \n", "invalid TOML"),
    ],
)
def test_a_bad_sweep_file_is_one_line_exit_2(tmp_path: Path, text: str, key: str) -> None:
    (tmp_path / "bad.toml").write_text(text)
    res = run_cli("eval", "--sweep", "bad.toml", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "bad.toml" in lines[0] and key in lines[0], res.stderr
    assert not (tmp_path / "runs").exists()  # refused before anything ran


@pytest.mark.parametrize(
    ("args", "said"),
    [
        (("--sweep", "missing.toml"), "missing.toml: file not found"),
        (("--sweep", "s.toml", "--ensembles", "vote"), "--ensembles: not with --sweep"),
        (("--sweep", "s.toml", "--episodes", "3"), "--episodes: not with --sweep"),
    ],
)
def test_a_missing_file_or_an_axis_flag_beside_it_is_one_line(
    tmp_path: Path, args: tuple[str, ...], said: str
) -> None:
    (tmp_path / "s.toml").write_text(SWEEP)
    res = run_cli("eval", *args, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and said in lines[0], res.stderr
