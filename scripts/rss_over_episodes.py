#!/usr/bin/env python3
"""Resident memory of a vote-ctrl command's control process over its episodes.

Runs the command (everything after ``--``), reads its progress bar on stderr (one line per
episode: ``... 17/200 ...``) and samples the control process's VmRSS (``/proc/PID/status``)
at each line, so each figure belongs to an episode count. The policy worker is a separate
process and is not counted. Prints one JSON object: the RSS after the first episode, the
largest after it, the growth (MB) and the samples.

Usage: python scripts/rss_over_episodes.py -- vote-ctrl sim --robot widowx --episodes 200
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

PROGRESS = re.compile(r"\]\s+(\d+)/(\d+)\s")


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def main(argv: list[str]) -> int:
    if "--" not in argv:
        print(__doc__, file=sys.stderr)
        return 2
    cmd = argv[argv.index("--") + 1 :]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    samples: list[tuple[int, float]] = []
    for line in proc.stderr:
        m = PROGRESS.search(line)
        if m:
            mb = rss_mb(proc.pid)
            if mb is not None:
                samples.append((int(m.group(1)), round(mb, 1)))
    code = proc.wait()
    if len(samples) < 2:
        print(json.dumps({"command": cmd, "exit": code, "error": "fewer than 2 samples"}))
        return 1
    first = samples[0][1]
    later = max(mb for _, mb in samples[1:])
    print(
        json.dumps(
            {
                "command": " ".join(cmd),
                "exit": code,
                "episodes": samples[-1][0],
                "rss_after_first_mb": first,
                "rss_max_after_first_mb": later,
                "rss_last_mb": samples[-1][1],
                "growth_mb": round(later - first, 1),
                "samples": samples[:: max(1, len(samples) // 20)],
            }
        )
    )
    return 0 if code == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
