"""``vote-ctrl`` in this process: ``cli.main([...])`` with its output captured.

A subprocess pays a fresh torch + MuJoCo import (seconds) per call; use one only where the
separate process is the point (signals, what a fresh interpreter imports, the entry point).
What a command may change for the whole process is put back afterwards: the working
directory, torch's thread count and the GIL switch interval.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vote_ctrl.cli import main


@dataclass(frozen=True)
class CliResult:
    """What a process would have given: exit status, stdout, stderr."""

    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str, cwd: Path | None = None) -> CliResult:
    """Run ``vote-ctrl *args`` in this process (in ``cwd`` when given)."""
    out, err = io.StringIO(), io.StringIO()
    old_cwd = os.getcwd()
    switch = sys.getswitchinterval()
    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse: --help, --version, usage errors
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    finally:
        os.chdir(old_cwd)
        sys.setswitchinterval(switch)
        torch = sys.modules.get("torch")
        if torch is not None and threads is not None:
            torch.set_num_threads(threads)
    return CliResult(code, out.getvalue(), err.getvalue())


def scripted_sim(cwd: Path, robot: str, episodes: int, *extra: str) -> dict[str, Any]:
    """``vote-ctrl sim --policy scripted`` on a thread-mode planner: the run's summary.json,
    with ``dir`` the run directory (a failed run fails the calling test)."""
    res = run_cli(
        "sim",
        "--robot",
        robot,
        "--policy",
        "scripted",
        "--episodes",
        str(episodes),
        "--quiet",
        "--json",
        "--set",
        "planner.mode=thread",
        *extra,
        cwd=cwd,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.splitlines()[-1])
    summary: dict[str, Any] = json.loads((cwd / out["run_dir"] / "summary.json").read_text())
    return summary | {"dir": cwd / out["run_dir"]}
