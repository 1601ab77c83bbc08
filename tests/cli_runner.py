"""``vote-ctrl`` in this process: ``cli.main([...])`` with its output captured.

A subprocess pays a fresh torch + MuJoCo import (seconds) per call; use one only where the
separate process is the point (signals, what a fresh interpreter imports, the entry point).
What a command may change for the whole process is put back afterwards: the working
directory, torch's thread count and the GIL switch interval.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from dataclasses import dataclass
from pathlib import Path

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
