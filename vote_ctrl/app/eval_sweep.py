"""``vote-ctrl eval --sweep FILE``: every cell of a sweep file, resumable, and one table.

Each cell (:func:`~vote_ctrl.app.sweep_file.cells`) is one eval series, run by
:func:`~vote_ctrl.app.evaluate.eval_command` into ``OUT/<cell>/`` (its run directory: config,
table, the series' summary and failed episodes), sequentially, on ``--workers`` or on a Ray
``--cluster``. Before it runs, ``OUT/<cell>/cell.json`` records what it is (its axes, seeds,
noise and a hash of its resolved configuration); the eval writes ``table.json`` last. A cell
is done when both are there, ``cell.json`` is what it would be now and the table says it
completed with no failed job: a re-run skips it (one line), and runs again every other cell
(an interrupted or removed one from its start). The end, in ``OUT/``: one row per cell (Markdown),
the latency grid (:func:`~vote_ctrl.app.sweep.sweep_markdown`, named by
:data:`~vote_ctrl.app.sweep.SWEEP_TABLE`) and ``table.json``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vote_ctrl.app.evaluate import EvalOptions, _with, eval_command
from vote_ctrl.app.sweep import SWEEP_TABLE, sweep_markdown
from vote_ctrl.app.sweep_file import Cell, Sweep, cells
from vote_ctrl.config import ResolvedConfig
from vote_ctrl.paths import check_output_dir

CELL_FILE = "cell.json"
"""What a cell is, written before it runs (compared on a resume)."""


@dataclass(frozen=True)
class SweepOptions:
    """What ``eval --sweep`` was asked for besides the file."""

    out: Path | None = None
    """The sweep's directory (None: ``<run.runs_dir>/sweep-<file stem>``)."""
    noise: str | None = None
    workers: int = 1
    cluster: str | None = None
    quiet: bool = False
    json: bool = False


def _done(cell_dir: Path, spec: dict[str, Any]) -> dict[str, Any] | None:
    """The cell's table.json when it finished as ``spec`` says, else None."""
    try:
        if json.loads((cell_dir / CELL_FILE).read_text()) != spec:
            return None
        table: dict[str, Any] = json.loads((cell_dir / "table.json").read_text())
    except (OSError, ValueError):
        return None
    if table.get("stopped_by") != "completed" or table.get("failed_jobs") or not table["cells"]:
        return None
    return table


def sweep_command(
    sweep: Sweep, resolve: Callable[[list[str]], ResolvedConfig], args: SweepOptions
) -> int:
    """Run (or resume) ``sweep``; ``resolve(shift)`` is the configuration under the
    ``--shift`` arguments ``shift``. Returns the exit code (a stopped cell's, or 1 when an
    episode job failed)."""
    plan = cells(sweep)
    noise = args.noise if args.noise is not None else sweep.file.noise
    resolved: dict[tuple[str, ...], ResolvedConfig] = {}
    for shift in sweep.shifts():  # every shift's configuration first: a bad one ends here
        resolved[tuple(shift)] = resolve(shift)
    first = resolved[tuple(sweep.shifts()[0])].config
    out = args.out or Path(first.run.runs_dir) / f"sweep-{sweep.path.stem}"
    check_output_dir(out, "eval --out", may_exist=True)
    out.mkdir(parents=True, exist_ok=True)
    stream = sys.stderr if args.json else sys.stdout
    rows: list[dict[str, Any]] = []
    code = 0
    failed = False
    for cell in plan:
        base = resolved[tuple(cell.shift)]
        cfg = _with(base.config, policy={"name": cell.policy}) if cell.policy else base.config
        rc = dataclasses.replace(base, config=cfg)
        seeds = sweep.seeds(cfg.run.seed)
        spec = cell.spec() | {
            "seeds": seeds,
            "noise": noise or "none",
            "config_sha256": hashlib.sha256(rc.to_toml().encode()).hexdigest(),
        }
        cell_dir = out / cell.name
        table = _done(cell_dir, spec)
        status = "skipped"
        if table is not None:
            print(f"cell {cell.name}: done, skipped", file=stream)
        else:
            if cell_dir.exists():
                print(f"cell {cell.name}: incomplete or changed, re-run", file=stream)
                shutil.rmtree(cell_dir)
            cell_dir.mkdir(parents=True)
            (cell_dir / CELL_FILE).write_text(json.dumps(spec, indent=2) + "\n")
            print(f"cell {cell.name}: {len(seeds)} episodes", file=stream)
            code = eval_command(rc, _options(cell, args, noise, seeds, cell_dir))
            table = json.loads((cell_dir / "table.json").read_text())
            status = "ran" if code == 0 else "failed jobs" if code == 1 else "stopped"
            failed = failed or code == 1
        rows.append(_row(cell, table, status))
        if code not in (0, 1):  # a signal stopped the cell: the rest waits for a re-run
            break
    _finish(sweep, out, rows, len(plan), args)
    return code if code not in (0, 1) else int(failed)


def _options(
    cell: Cell, args: SweepOptions, noise: str | None, seeds: list[int], cell_dir: Path
) -> EvalOptions:
    return EvalOptions(
        ensembles=[cell.ensemble],
        episodes=len(seeds),
        noise=noise,
        quiet=args.quiet,
        latencies=[cell.latency] if cell.latency else None,
        executions=[cell.execution] if cell.execution else None,
        workers=args.workers,
        cluster=args.cluster,
        seeds=seeds,
        run_dir=cell_dir,
        show_table=False,
    )


def _row(cell: Cell, table: dict[str, Any], status: str) -> dict[str, Any]:
    """The cell's line of the sweep's table (the eval's own cell record, and more)."""
    got: dict[str, Any] = table["cells"][0] if table["cells"] else {}
    return got | {
        "cell": cell.name,
        "shift": " ".join(cell.shift) or "none",
        "status": status,
        "stopped_by": table["stopped_by"],
        "failed_jobs": len(table.get("failed_jobs") or []),
        "seeds": table["seeds"],
    }


def sweep_file_markdown(rows: list[dict[str, Any]], total: int) -> str:
    """One row per cell: its axes, ``k/n`` successes (Wilson 95 %), steps, what happened."""
    lines = [
        "| cell | policy | shift | latency | execution | ensemble | success | steps | status |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "successes" in r:
            lo, hi = r["wilson95"]
            success = f"{r['successes']}/{r['episodes']} ({lo * 100:.1f}-{hi * 100:.1f} %)"
            steps = r["steps_to_success_mean"]
            shown = f"{steps:.1f}" if steps is not None else "-"
        else:
            success, shown = "-", "-"
        status = r["status"] + (f", {r['failed_jobs']} failed jobs" if r["failed_jobs"] else "")
        lines.append(
            f"| {r['cell']} | {r.get('policy', '-')} | {r['shift']} | {r.get('latency', '-')} "
            f"| {r.get('execution', '-')} | {r.get('ensemble', '-')} | {success} | {shown} "
            f"| {status} |"
        )
    lines.append("")
    lines.append(
        f"{len(rows)} of {total} cells; successes of the episodes per cell (Wilson 95 % "
        "interval), mean action steps to success; the same seeds in every cell."
    )
    return "\n".join(lines)


def _finish(
    sweep: Sweep, out: Path, rows: list[dict[str, Any]], total: int, args: SweepOptions
) -> None:
    """Write and print the sweep's tables."""
    md = sweep_file_markdown(rows, total)
    (out / "table.md").write_text(md + "\n")
    grid = [
        r | {"policy": f"{r['policy']} [{r['shift']}]" if sweep.file.shifts else r["policy"]}
        for r in rows
        if "successes" in r
    ]
    if grid:
        (out / SWEEP_TABLE).write_text(sweep_markdown(grid) + "\n")
    table = {"sweep": str(sweep.path), "out": str(out), "cells": rows, "total_cells": total}
    (out / "table.json").write_text(json.dumps(table, indent=2) + "\n")
    stream = sys.stderr if args.json else sys.stdout
    print(md, file=stream)
    print(f"saved {out / 'table.md'}, {SWEEP_TABLE} and table.json", file=stream)
    if args.json:
        print(json.dumps(table))


__all__ = ["SweepOptions", "sweep_command", "sweep_file_markdown"]
