"""What a series of episodes prints and records: the per-episode table with its legend, the
run's totals over the summary rows (:class:`vote_ctrl.record.EpisodeSummary`) and the one-line
text of them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.record import latency_ms

STOP_WORDS = {
    "until": "ended when the task succeeded",
    "max_steps": "ended at the step limit",
    "duration": "ended at the time limit",
    "completed": "completed",
}


def stop_words(reason: str | None) -> str:
    """Why a run or an episode ended, in words (``stopped_by`` as recorded: ``until``,
    ``max_steps``, ``SIGINT``, ``fault:KIND``, ...)."""
    if not reason:
        return "completed"
    if reason in STOP_WORDS:
        return STOP_WORDS[reason]
    if reason.startswith("fault:"):
        return f"stopped by a fault ({reason.removeprefix('fault:')})"
    return f"stopped by {reason}"


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.1f}"
    return str(v)


EPISODE_COLUMNS = (
    ("seed", "seed"),
    ("success", "success"),
    ("steps_to_success", "steps"),
    ("action_ticks", "act ticks"),
    ("action_misses", "act miss"),
    ("servo_ticks", "servo ticks"),
    ("servo_misses", "servo miss"),
    ("safety_interventions", "filter"),
    ("stale_dropped", "stale"),
    ("committee_mean", "committee"),
    ("latency_p50_ms", "lat p50 ms"),
    ("latency_p99_ms", "lat p99 ms"),
)
EPISODE_LEGEND = (
    "act ticks: action steps run ({action_hz:g} Hz); servo ticks: {servo_hz:g} Hz commands; "
    "miss: ticks that started after their deadline; filter: servo ticks the safety filter "
    "changed; stale: predictions dropped because their step was past; lat: chunk latency, "
    "observation to ready"
)


def episode_table(rows: list[dict[str, Any]], config: Config | None = None) -> str:
    """The per-episode table, with a legend of its units when ``config`` is given."""
    head = "  ".join(f"{title:>11}" for _, title in EPISODE_COLUMNS)
    lines = [head]
    for r in rows:
        # an interrupted episode is neither a success nor a failure
        shown = r | {"success": "interrupted"} if r.get("interrupted") else r
        lines.append("  ".join(f"{_fmt(shown.get(key)):>11}" for key, _ in EPISODE_COLUMNS))
    if config is not None:
        c = config.control
        lines.append(EPISODE_LEGEND.format(action_hz=c.action_hz, servo_hz=c.servo_hz))
    return "\n".join(lines)


UNITS = {
    "action_ticks": "action steps run (control.action_hz)",
    "servo_ticks": "servo commands (control.servo_hz)",
    "deadline_misses": "action_misses + servo_misses",
    "action_misses": "action ticks that started after their deadline",
    "servo_misses": "servo ticks that started after their deadline",
    "safety_interventions": "servo ticks the safety filter changed",
    "stale_dropped": "predictions (one action for one step) dropped: their step was past",
    "chunks": "chunks that entered the history",
    "invalid_chunks": "chunks rejected by the validation (invalid_reasons says why)",
    "policy_errors": "requests whose policy call failed (last_policy_error says why)",
    "latency_p50_ms": "chunk latency, observation to ready, ms",
    "committee_age_mean": "mean steps since the observation of the predictions executed",
    "translation_mm_per_step": "mean |translation| of the executed actions, mm per action step",
    "waiting_steps": "steps the arm held for its next chunk (sync execution)",
}
"""What each count of a summary counts (``summary.json`` carries it as ``units``)."""


def _merged(counts: Iterator[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            out[k] = out.get(k, 0) + int(v)
    return out


@dataclass
class Series:
    """What a series of episodes keeps once each is written: the summary rows, each episode's
    chunk latencies (s, for the run's percentiles) and whether the last one ended at rest."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    latencies_s: list[np.ndarray] = field(default_factory=list)
    rested: bool = True


def summarize(series: Series) -> dict[str, Any]:
    """The run's totals. An interrupted episode (a signal) is neither a success nor a failure:
    ``success_rate`` is over the episodes that ran to their end."""
    rows = series.rows
    lat = np.concatenate(series.latencies_s) if series.latencies_s else np.zeros(0)
    p50, p99 = latency_ms(lat)
    done = [r for r in rows if not r["interrupted"]]
    succ = [r for r in done if r["success"]]
    return {
        "episodes": len(done),
        "interrupted_episodes": len(rows) - len(done),
        "success_rate": len(succ) / len(done) if done else 0.0,
        "steps_to_success_mean": (
            float(np.mean([r["steps_to_success"] for r in succ])) if succ else None
        ),
        "action_ticks": int(sum(r["action_ticks"] for r in rows)),
        "servo_ticks": int(sum(r["servo_ticks"] for r in rows)),
        "deadline_misses": int(sum(r["deadline_misses"] for r in rows)),
        "action_misses": int(sum(r["action_misses"] for r in rows)),
        "servo_misses": int(sum(r["servo_misses"] for r in rows)),
        "chunks": int(sum(r["chunks"] for r in rows)),
        "invalid_chunks": int(sum(r["invalid_chunks"] for r in rows)),
        "invalid_reasons": _merged(r["invalid_reasons"] for r in rows),
        "last_policy_error": next(
            (r["last_policy_error"] for r in reversed(rows) if r["last_policy_error"]), None
        ),
        "safety_interventions": int(sum(r["safety_interventions"] for r in rows)),
        "stale_dropped": int(sum(r["stale_dropped"] for r in rows)),
        "policy_errors": int(sum(r["policy_errors"] for r in rows)),
        "faults": int(sum(len(r["faults"]) for r in rows)),
        "policy_worker_exits": int(sum(r["policy_worker_exits"] for r in rows)),
        "latency_p50_ms": p50,
        "latency_p99_ms": p99,
    }


NOT_READY = "policy_not_ready"


def never_ready(rows: list[dict[str, Any]]) -> str | None:
    """Why the policy never took the arm, when it did not in any episode of ``rows`` (every
    one stopped by ``fault:policy_not_ready``: its first chunk was refused or never came,
    e.g. a checkpoint answering in another space); None when some episode ran."""
    if not rows or any(r.get("stopped_by") != f"fault:{NOT_READY}" for r in rows):
        return None
    faults = [f for f in rows[0].get("faults") or [] if f.startswith(NOT_READY)]
    return faults[0].removeprefix(f"{NOT_READY}: ") if faults else "its first chunk never came"


def summary_text(sm: dict[str, Any]) -> str:
    if sm["latency_p50_ms"] is not None:
        lat = f"chunk latency p50 {sm['latency_p50_ms']} ms, p99 {sm['latency_p99_ms']} ms"
    else:
        lat = "no chunk arrived"
    rejected = ""
    if sm.get("invalid_chunks") or sm.get("policy_errors"):
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(sm.get("invalid_reasons", {}).items()))
        rejected = (
            f"; {sm['invalid_chunks']} chunks rejected{f' ({reasons})' if reasons else ''}, "
            f"{sm['policy_errors']} policy errors"
        )
        if sm.get("last_policy_error"):
            rejected += f" (last: {sm['last_policy_error']})"
    steps = f"{sm['steps_to_success_mean']:.1f}" if sm["steps_to_success_mean"] is not None else "-"
    stopped = (
        f" ({sm['interrupted_episodes']} interrupted by {sm['stopped_by']}, not counted)"
        if sm.get("interrupted_episodes")
        else ""
    )
    if sm["episodes"]:
        rate = f"success {sm['success_rate'] * 100:.1f}% of {sm['episodes']}{stopped}"
    else:
        rate = f"success -: no episode ran to its end{stopped}"
    return (
        f"{rate}; steps to success "
        f"{steps}; {sm['action_ticks']} action ticks ({sm['action_misses']} late), "
        f"{sm['servo_ticks']} servo ticks ({sm['servo_misses']} late); "
        f"{sm['safety_interventions']} safety-filter interventions; {sm['stale_dropped']} "
        f"stale predictions dropped; {sm['chunks']} chunks{rejected}; {lat}\nrun: {sm['run_dir']}"
    )
