"""One episode's record, written the same way by every command that runs the arm (``sim``,
``eval``, ``hw``): the typed summary row and the files under ``episode_NNN/``.

An episode is written as soon as it ends and its arrays are let go: a series keeps only its
:class:`EpisodeSummary` rows (a few hundred bytes each), so a 700-episode evaluation holds
what one episode holds. ``vote-ctrl report`` reads the rows back through the same model.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from vote_ctrl.config import Config
from vote_ctrl.control.servo import ServoCounters
from vote_ctrl.runlog import RunLog
from vote_ctrl.runtime.planner import ChunkRecord
from vote_ctrl.runtime.runner import RunResult
from vote_ctrl.timing.jitter import Percentiles


def chunk_latencies_s(records: list[ChunkRecord]) -> np.ndarray:
    """Observation-to-ready latency (s) of every chunk that entered the history inside the
    loop (the primed chunk was computed before the clock started: left out)."""
    return np.array([r.t_ready_s - r.t_obs_s for r in records if r.status == "ok" and not r.primed])


def latency_ms(latencies_s: np.ndarray) -> tuple[float | None, float | None]:
    """(p50, p99) of chunk latencies in ms, rounded to the microsecond; (None, None) when no
    chunk arrived. The one place these percentiles are computed."""
    if not np.asarray(latencies_s).size:
        return None, None
    p = Percentiles.of(latencies_s)
    return round(p.p50_us / 1e3, 3), round(p.p99_us / 1e3, 3)


class EpisodeSummary(BaseModel):
    """One row of a run's per-episode table (``summary.json``'s ``per_episode`` and
    ``episode_NNN/summary.json``). Counts are per episode; times in ms or steps as named."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    seed: int | None
    instruction: str | None = None
    success: bool | None
    """None: the run has no success check (hw without a task)."""
    steps: int
    """Action steps executed (the step index of the last tick + 1)."""
    steps_to_success: int | None = None
    action_ticks: int
    servo_ticks: int
    deadline_misses: int
    action_misses: int
    servo_misses: int
    held_steps: int
    committee_mean: float
    committee_age_mean: float | None
    translation_mm_per_step: float | None
    waiting_steps: int
    chunks: int
    policy_errors: int
    invalid_chunks: int
    invalid_reasons: dict[str, int]
    last_policy_error: str | None
    stale_dropped: int
    safety_interventions: int
    safety_brakes: int
    ik_unreachable: int
    latency_p50_ms: float | None
    latency_p99_ms: float | None
    faults: list[str]
    stopped_by: str | None
    interrupted: bool
    started: bool
    rested: bool
    policy_worker_exits: int
    policy_hung: int
    """Requests the planner gave up on as hung."""

    def row(self) -> dict[str, Any]:
        """The JSON-ready dict (what the tables and the run summary read)."""
        return self.model_dump()


def episode_summary(
    run: RunResult,
    counters: ServoCounters,
    *,
    seed: int | None,
    success: bool | None,
    steps_to_success: int | None = None,
    instruction: str | None = None,
    ik_unreachable: int = 0,
) -> EpisodeSummary:
    """The summary row of one episode from what the Runner returned and the servo path's
    counters."""
    loop = run.loop
    committee = loop.action["committee"]
    moving = committee > 0
    ages = loop.action["age_mean"][moving]
    step_mm = np.linalg.norm(loop.action["action"][moving, :3], axis=1) * 1e3
    p50, p99 = latency_ms(chunk_latencies_s(run.chunks))
    steps = int(loop.action["step"][-1]) + 1 if len(loop.action) else 0
    return EpisodeSummary(
        seed=seed,
        instruction=instruction,
        success=success,
        steps=steps,
        steps_to_success=steps_to_success,
        action_ticks=len(loop.action),
        servo_ticks=len(loop.servo),
        deadline_misses=loop.action_misses + loop.servo_misses,
        action_misses=loop.action_misses,
        servo_misses=loop.servo_misses,
        held_steps=loop.held_steps,
        committee_mean=float(committee.mean()) if committee.size else 0.0,
        committee_age_mean=float(ages.mean()) if ages.size else None,
        translation_mm_per_step=float(step_mm.mean()) if step_mm.size else None,
        waiting_steps=int(loop.action["waiting"].sum()),
        chunks=run.planner.chunks,
        policy_errors=run.planner.errors,
        invalid_chunks=int(sum(run.planner.invalid.values())),
        invalid_reasons=dict(run.planner.invalid),
        last_policy_error=run.planner.last_error or None,
        stale_dropped=run.history.stale_predictions_dropped,
        safety_interventions=counters.interventions,
        safety_brakes=counters.filter_brakes + counters.smoother_brakes,
        ik_unreachable=ik_unreachable,
        latency_p50_ms=p50,
        latency_p99_ms=p99,
        faults=[f"{f.kind}: {f.message}" for f in loop.faults],
        stopped_by=loop.stopped_by,
        interrupted=loop.interrupted,
        started=run.started,
        rested=run.rested,
        policy_worker_exits=run.planner.worker_exits,
        policy_hung=run.planner.hung,
    )


def write_episode(
    run_dir: Path,
    index: int,
    run: RunResult,
    arm: tuple[dict[str, np.ndarray], dict[str, np.ndarray]],
    counters: ServoCounters,
    summary: EpisodeSummary,
    config: Config,
) -> Path:
    """Write one episode under ``run_dir/episode_NNN/``: ``ticks.npz`` (the loop's and the
    arm stage's per-action-tick arrays, ``t0_s``), ``servo.npz``, ``chunks.csv``,
    ``faults.json`` and ``summary.json`` (the row plus counters, jitter and CPU placement).
    ``arm`` is (action stage, servo stage) arrays."""
    log = RunLog(run_dir / f"episode_{index:03d}")
    loop = run.loop
    action_stage, servo_stage = arm
    ticks = {f"loop_{k}": v for k, v in loop.action.as_arrays().items()}
    ticks.update({f"arm_{k}": v for k, v in action_stage.items()})
    ticks["t0_s"] = np.array(loop.t0_s)
    log.write_arrays("ticks", ticks)
    servo = {f"loop_{k}": v for k, v in loop.servo.as_arrays().items()}
    servo.update({f"arm_{k}": v for k, v in servo_stage.items()})
    log.write_arrays("servo", servo)
    log.write_chunks(run.chunks)
    log.write_json("faults", [dataclasses.asdict(f) for f in loop.faults])
    log.write_json(
        "summary",
        summary.row()
        | {
            "servo_counters": dataclasses.asdict(counters),
            "planner": dataclasses.asdict(run.planner),
            "history": {
                "added": run.history.added,
                "rejected": dict(run.history.rejected),
                "stale_predictions_dropped": run.history.stale_predictions_dropped,
            },
            "action_jitter": loop.action_jitter(config.control.action_hz).to_dict(),
            "servo_jitter": loop.servo_jitter(config.control.servo_hz).to_dict(),
            "cpus": run.cpus.to_dict() if run.cpus else None,
            "inference": run.inference,
            "realtime": run.realtime.to_dict() if run.realtime else None,
        },
    )
    return log.path
