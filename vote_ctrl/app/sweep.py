"""Latency and execution sweeps of ``vote-ctrl eval``: the cells, their table and their plot.

``--latency-ms 0,150,300`` makes one cell per value (a constant latency on the sim clock);
``MEDIAN:SIGMA`` (ms, and sigma of the log) is a lognormal latency, e.g. ``300:0.3``.
``--execution sync,async`` is a second axis. Every cell runs the same seeds. Success is given
with its Wilson 95 % interval; time to success is the mean over the successful episodes, in
action steps (the arm's clock: held steps count).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vote_ctrl.errors import VoteCtrlError

SWEEP_TABLE = "sweep.md"
"""The sweep's Markdown table, written into the eval run directory."""
SWEEP_PLOT = "sweep.png"
"""The sweep's plot (success with Wilson 95 % intervals, steps to success), same directory."""

EXECUTIONS = ("async", "sync", "auto")


@dataclass(frozen=True)
class LatencySpec:
    """One latency cell: its label and the ``[latency]`` keys it sets."""

    label: str
    keys: dict[str, Any]
    ms: float
    """The constant latency, or the lognormal's median, ms (the plot's x)."""


def parse_latency(text: str) -> LatencySpec:
    """``MS`` (constant) or ``MEDIAN_MS:SIGMA`` (lognormal) -> a cell; VoteCtrlError else."""
    t = text.strip()
    try:
        if ":" in t:
            med_s, sig_s = t.split(":", 1)
            median, sigma = float(med_s), float(sig_s)
            if not (median > 0 and math.isfinite(median) and 0 <= sigma <= 5):
                raise ValueError
            return LatencySpec(
                f"{median:g} ms (lognormal, sigma {sigma:g})",
                {"model": "lognormal", "median_s": median / 1000.0, "sigma": sigma},
                median,
            )
        ms = float(t)
        if not (0 <= ms <= 3_600_000 and math.isfinite(ms)):
            raise ValueError
    except ValueError:
        raise VoteCtrlError(
            f"--latency-ms {text!r}: expected milliseconds >= 0 (e.g. 300) or MEDIAN:SIGMA for a "
            "lognormal latency (e.g. 300:0.3, median > 0 ms, 0 <= sigma <= 5)"
        ) from None
    return LatencySpec(f"{ms:g} ms", {"model": "constant", "constant_s": ms / 1000.0}, ms)


def parse_latencies(text: str) -> list[LatencySpec]:
    """A comma-separated ``--latency-ms`` list (no value twice)."""
    specs = [parse_latency(p) for p in text.split(",") if p.strip()]
    if not specs:
        raise VoteCtrlError(f"--latency-ms {text!r}: no value")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise VoteCtrlError(f"--latency-ms {text!r}: a value is given twice")
    return specs


def parse_executions(text: str) -> list[str]:
    """A comma-separated ``--execution`` list of ``async`` / ``sync``."""
    modes = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in modes if m not in EXECUTIONS]
    if bad or not modes or len(set(modes)) != len(modes):
        raise VoteCtrlError(
            f"--execution {text!r}: expected one or more of {', '.join(EXECUTIONS)}, no repeats"
        )
    return modes


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a success rate ``k / n`` (95 % by default); (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def sweep_markdown(cells: list[dict[str, Any]]) -> str:
    """Rows: latency; columns: policy x execution x ensemble; cells ``k/n (lo-hi %), steps``."""
    cols: list[tuple[str, str, str]] = []
    for c in cells:
        key = (c["policy"], c["execution"], c["ensemble"])
        if key not in cols:
            cols.append(key)
    lats: list[str] = []
    for c in cells:
        if c["latency"] not in lats:
            lats.append(c["latency"])
    by = {(c["latency"], c["policy"], c["execution"], c["ensemble"]): c for c in cells}
    head = "| latency | " + " | ".join(f"{p} {x} {e}" for p, x, e in cols) + " |"
    lines = [head, "|---|" + "---|" * len(cols)]
    for lat in lats:
        row = []
        for p, x, e in cols:
            got = by.get((lat, p, x, e))
            if got is None:
                row.append("-")
                continue
            lo, hi = got["wilson95"]
            steps = got["steps_to_success_mean"]
            row.append(
                f"{got['successes']}/{got['episodes']} ({lo * 100:.1f}-{hi * 100:.1f} %), "
                + (f"{steps:.1f} steps" if steps is not None else "- steps")
            )
        lines.append(f"| {lat} | " + " | ".join(row) + " |")
    lines.append("")
    lines.append(
        "Successes of the episodes per cell (Wilson 95 % interval), mean action steps to "
        "success over the successful ones; the same seeds in every cell."
    )
    return "\n".join(lines)


def sweep_plot(cells: list[dict[str, Any]], path: Path, title: str) -> None:
    """PNG: success (Wilson 95 % bars) and mean steps to success against latency, one line
    per policy, execution and ensemble."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_t) = plt.subplots(1, 2, figsize=(11, 4.2))
    lines: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for c in cells:
        lines.setdefault((c["policy"], c["execution"], c["ensemble"]), []).append(c)
    single_policy = len({k[0] for k in lines}) == 1
    for (pol, exe, ens), pts in lines.items():
        pts = sorted(pts, key=lambda c: c["latency_ms"])
        x = [c["latency_ms"] for c in pts]
        y = [100.0 * c["success_rate"] for c in pts]
        # rounding can put a bound a hair past the rate (1.0 vs 0.9999999999999999)
        lo = [max(0.0, 100.0 * (c["success_rate"] - c["wilson95"][0])) for c in pts]
        hi = [max(0.0, 100.0 * (c["wilson95"][1] - c["success_rate"])) for c in pts]
        label = f"{exe} {ens}" if single_policy else f"{pol} {exe} {ens}"
        style = "--" if exe == "sync" else "-"
        ax_s.errorbar(x, y, yerr=[lo, hi], fmt="o" + style, capsize=3, label=label)
        t = [c["steps_to_success_mean"] for c in pts]
        ax_t.plot(
            [xi for xi, ti in zip(x, t, strict=True) if ti is not None],
            [ti for ti in t if ti is not None],
            "o" + style,
            label=label,
        )
    ax_s.set_xlabel("policy latency, ms")
    ax_s.set_ylabel("success, % (Wilson 95 %)")
    ax_s.set_ylim(-2, 102)
    ax_t.set_xlabel("policy latency, ms")
    ax_t.set_ylabel("mean action steps to success")
    for ax in (ax_s, ax_t):
        ax.grid(alpha=0.3)
    ax_s.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
