#!/usr/bin/env python3
"""Re-run the README's fast example commands and check their output is still the one shown.

An example is checked when a marker comment stands right above its code block:

    <!-- check_doc_examples: vote-ctrl list robots -->
    ```
    $ vote-ctrl list robots
    ...the output the command prints...
    ```

The marker's command must equal the block's ``$`` line. The command runs through ``bash -c``
from the repository root (so a pipe works), and its stdout must match the rest of the block
line for line (trailing whitespace ignored). Only commands that take a few seconds belong
here. Exit status: 0 when every example matches, 1 with a unified diff per mismatch, 2 when
the README has no marked example or a marker is malformed.

Usage: python scripts/check_doc_examples.py [README.md]
"""

from __future__ import annotations

import difflib
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARKER = re.compile(r"^<!-- check_doc_examples: (?P<cmd>.+?) -->\s*$")
TIMEOUT_S = 60


def examples(text: str) -> list[tuple[int, str, list[str]]]:
    """(line number, command, expected output lines) for each marked block."""
    lines = text.splitlines()
    found = []
    for i, line in enumerate(lines):
        m = MARKER.match(line)
        if not m:
            continue
        cmd = m.group("cmd")
        if i + 2 >= len(lines) or not lines[i + 1].startswith("```"):
            raise ValueError(f"line {i + 1}: the marker must stand right above a code block")
        if lines[i + 2] != f"$ {cmd}":
            raise ValueError(f"line {i + 3}: expected '$ {cmd}', found {lines[i + 2]!r}")
        body = []
        for j in range(i + 3, len(lines)):
            if lines[j].startswith("```"):
                break
            body.append(lines[j])
        else:
            raise ValueError(f"line {i + 1}: the code block is not closed")
        found.append((i + 1, cmd, body))
    return found


def run(cmd: str) -> list[str]:
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    out = subprocess.run(
        ["bash", "-c", f"set -o pipefail; {cmd}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"{cmd!r} exited {out.returncode}:\n{out.stderr}")
    return out.stdout.splitlines()


def main(argv: list[str]) -> int:
    readme = Path(argv[1]) if len(argv) > 1 else ROOT / "README.md"
    try:
        marked = examples(readme.read_text())
    except ValueError as e:
        print(f"{readme}: {e}", file=sys.stderr)
        return 2
    if not marked:
        print(f"{readme}: no example marked '<!-- check_doc_examples: ... -->'", file=sys.stderr)
        return 2
    failed = 0
    for line_no, cmd, expected in marked:
        try:
            got = run(cmd)
        except (RuntimeError, subprocess.TimeoutExpired) as e:
            print(f"{readme}:{line_no}: {e}", file=sys.stderr)
            failed += 1
            continue
        want = [s.rstrip() for s in expected]
        have = [s.rstrip() for s in got]
        if want == have:
            print(f"ok    {cmd}")
            continue
        failed += 1
        print(f"DIFF  {cmd}  ({readme}:{line_no})")
        sys.stdout.writelines(
            difflib.unified_diff(
                [s + "\n" for s in want],
                [s + "\n" for s in have],
                fromfile="README (shown)",
                tofile="now (printed)",
            )
        )
    if failed:
        print(f"{failed} of {len(marked)} examples differ from the README", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
