#!/usr/bin/env python3
"""Re-run the documentation's example commands: check their output is still the one shown, or
write the new output in (``--write``).

An example is checked when a marker comment stands right above its code block:

    <!-- check_doc_examples: vote-ctrl list robots -->
    ```
    $ vote-ctrl list robots
    ...the output the command prints...
    ```

The marker's command must equal the block's ``$`` line. The command runs through ``bash -c``
from the repository root (so a pipe works) and must exit 0; its stdout must match the rest of
the block line for line (trailing whitespace ignored). A marker ``exit=N`` before the command
(``<!-- check_doc_examples: exit=2 vote-ctrl config show --set ensemble.tau=2 -->``) expects
that exit status instead, and the block shows stdout followed by stderr (an error line is
part of the example). What differs from run to run by design is compared as a placeholder:
where the checkout lies (an absolute path up to its ``robots/``, ``sim/``, ``config/``, ``runs/``
or ``docs/``) and a run directory's time stamp (``runs/20261225-042021-sim``).
Only commands that take seconds belong here.

Exit status: 0 when every example matches (or was written), 1 with a unified diff per
mismatch, 2 when no file has a marked example or a marker is malformed.

Usage: python scripts/check_doc_examples.py [--write] [FILE.md ...]
    (default: README.md and every page under docs/)
"""

from __future__ import annotations

import argparse
import difflib
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARKER = re.compile(r"^<!-- check_doc_examples: (?:exit=(?P<exit>\d+) )?(?P<cmd>.+?) -->\s*$")
RUN_DIR = re.compile(r"runs/\d{8}-\d{6}(?:-\d+)?-(?P<kind>[a-z]+)")
CHECKOUT = re.compile(r"(?:/[\w.+-]+)+?(?=/(?:robots|sim|config|runs|docs)/)")
"""An absolute path up to one of the checkout's folders: where the checkout lies."""
TIMEOUT_S = 600  # generous: CI runs this on a loaded machine; the examples take seconds


@dataclass(frozen=True)
class Example:
    """One marked block: the marker's line (1-based), the command, the expected exit status,
    the output shown and where it lies in the file (0-based line slice)."""

    line: int
    cmd: str
    exit: int
    shown: list[str]
    body: slice


def examples(text: str) -> list[Example]:
    """Every marked block of ``text``."""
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
        for j in range(i + 3, len(lines)):
            if lines[j].startswith("```"):
                break
        else:
            raise ValueError(f"line {i + 1}: the code block is not closed")
        status = int(m.group("exit") or 0)
        found.append(Example(i + 1, cmd, status, lines[i + 3 : j], slice(i + 3, j)))
    return found


def run(example: Example) -> list[str]:
    """The example's output now (stdout, then stderr when a failing status is expected)."""
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    out = subprocess.run(
        ["bash", "-c", f"set -o pipefail; {example.cmd}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    if out.returncode != example.exit:
        raise RuntimeError(
            f"{example.cmd!r} exited {out.returncode}, expected {example.exit}:\n{out.stderr}"
        )
    text = out.stdout + (out.stderr if example.exit else "")
    return [s.rstrip() for s in text.splitlines()]


def normalized(lines: list[str]) -> list[str]:
    """``lines`` with what differs by design from run to run replaced by placeholders."""
    out = []
    for s in lines:
        s = CHECKOUT.sub("<checkout>", s.rstrip().replace(str(ROOT), "<checkout>"))
        out.append(RUN_DIR.sub(r"runs/<time>-\g<kind>", s))
    return out


def check_file(path: Path, write: bool) -> tuple[int, int]:
    """(examples, mismatches) of one file; with ``write`` the file gets the new outputs."""
    text = path.read_text()
    marked = examples(text)
    lines = text.splitlines()
    failed = 0
    for example in reversed(marked):  # writing from the end keeps earlier slices valid
        where = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{example.line}"
        try:
            got = run(example)
        except (RuntimeError, subprocess.TimeoutExpired) as e:
            print(f"{where}: {e}", file=sys.stderr)
            failed += 1
            continue
        want, have = normalized(example.shown), normalized(got)
        if want == have:
            print(f"ok    {example.cmd}")
            continue
        if write:
            lines[example.body] = got
            print(f"wrote {example.cmd}  ({where})")
            continue
        failed += 1
        print(f"DIFF  {example.cmd}  ({where})")
        sys.stdout.writelines(
            difflib.unified_diff(
                [s + "\n" for s in want],
                [s + "\n" for s in have],
                fromfile="shown",
                tofile="printed now",
            )
        )
    if write:
        path.write_text("\n".join(lines) + "\n")
    return len(marked), failed


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path, help="markdown files (default: all docs)")
    parser.add_argument("--write", action="store_true", help="write the new outputs in")
    args = parser.parse_args(argv)
    files = args.files or [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    total = failed = 0
    for path in files:
        try:
            n, bad = check_file(path, args.write)
        except ValueError as e:
            print(f"{path}: {e}", file=sys.stderr)
            return 2
        total, failed = total + n, failed + bad
    if not total:
        print("no example marked '<!-- check_doc_examples: ... -->'", file=sys.stderr)
        return 2
    if failed:
        print(f"{failed} of {total} examples differ from what the docs show", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
