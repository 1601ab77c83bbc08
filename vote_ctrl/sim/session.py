"""One simulated episode through the whole stack: planner -> voting -> EE -> IK -> Ruckig ->
safety filter -> MuJoCo (DESIGN.md sections 1-3).

:func:`run_episode` builds what is particular to a simulated episode (the episode draw, the
clock, the MuJoCo driver, the observation source, the success check) and hands the rest to the
runtime: :class:`~vote_ctrl.runtime.stack.ArmStack` (the arm stack, the same for hardware) and
:class:`~vote_ctrl.runtime.runner.Runner` (the life cycle). It returns an
:class:`EpisodeResult` with everything the run log, the report and the summary need.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.control.servo import ServoCounters
from vote_ctrl.robot.model import Robot
from vote_ctrl.runtime.clocks import build_clock
from vote_ctrl.runtime.inference import Inference
from vote_ctrl.runtime.planner import ChunkRecord
from vote_ctrl.runtime.runner import Runner, RunResult
from vote_ctrl.runtime.signals import StopRequest
from vote_ctrl.runtime.stack import ArmStack
from vote_ctrl.sim.driver import MujocoDriver
from vote_ctrl.sim.observe import SimObservationSource
from vote_ctrl.sim.scene import SimScene, SimSnapshot, task_for_robot
from vote_ctrl.sim.tasks import Episode, SuccessChecker, TaskSpec, sample_episode
from vote_ctrl.timing.jitter import Percentiles


@dataclass
class FrameTap:
    """Collects state snapshots for a video at ``fps`` of simulated time (cheap: a copy of
    qpos/qvel on the control thread; rendering happens after the episode, off that thread)."""

    driver: MujocoDriver
    fps: float
    frames: list[SimSnapshot] = field(default_factory=list)
    _next_t: float = -math.inf

    def __call__(self, now_s: float) -> None:
        if now_s >= self._next_t:
            self.frames.append(self.driver.snapshot())
            self._next_t = (now_s if self._next_t == -math.inf else self._next_t) + 1.0 / self.fps


def chunk_latencies_s(records: list[ChunkRecord]) -> np.ndarray:
    """Observation-to-ready latency (s) of every chunk that entered the history inside the
    loop (the primed chunk was computed before the clock started: left out)."""
    return np.array([r.t_ready_s - r.t_obs_s for r in records if r.status == "ok" and not r.primed])


@dataclass
class EpisodeResult:
    """What one episode produced."""

    seed: int
    episode: Episode
    success: bool
    steps: int
    """Action steps executed (the step index of the last tick + 1)."""
    steps_to_success: int | None
    run: RunResult
    action_stage: dict[str, np.ndarray]
    servo_stage: dict[str, np.ndarray]
    servo_counters: ServoCounters
    frames: list[SimSnapshot]
    rested: bool
    extra: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """One JSON-ready row of the per-episode table."""
        loop = self.run.loop
        lat = chunk_latencies_s(self.run.chunks)
        pl = Percentiles.of(lat) if lat.size else None
        committee = loop.action["committee"]
        moving = committee > 0
        ages = loop.action["age_mean"][moving]
        step_mm = np.linalg.norm(loop.action["action"][moving, :3], axis=1) * 1e3
        return {
            "seed": self.seed,
            "instruction": self.episode.instruction,
            "success": self.success,
            "steps": self.steps,
            "steps_to_success": self.steps_to_success,
            "action_ticks": len(loop.action),
            "servo_ticks": len(loop.servo),
            "deadline_misses": loop.action_misses + loop.servo_misses,
            "action_misses": loop.action_misses,
            "servo_misses": loop.servo_misses,
            "held_steps": loop.held_steps,
            "committee_mean": float(committee.mean()) if committee.size else 0.0,
            "committee_age_mean": float(ages.mean()) if ages.size else None,
            "translation_mm_per_step": float(step_mm.mean()) if step_mm.size else None,
            "waiting_steps": int(loop.action["waiting"].sum()),
            "chunks": self.run.planner.chunks,
            "policy_errors": self.run.planner.errors,
            "invalid_chunks": int(sum(self.run.planner.invalid.values())),
            "invalid_reasons": dict(self.run.planner.invalid),
            "last_policy_error": self.run.planner.last_error or None,
            "stale_dropped": self.run.history.stale_predictions_dropped,
            "safety_interventions": self.servo_counters.interventions,
            "safety_brakes": (
                self.servo_counters.filter_brakes + self.servo_counters.smoother_brakes
            ),
            "ik_unreachable": self.extra.get("ik_unreachable", 0),
            "latency_p50_ms": round(pl.p50_us / 1e3, 3) if pl else None,
            "latency_p99_ms": round(pl.p99_us / 1e3, 3) if pl else None,
            "faults": [f"{f.kind}: {f.message}" for f in loop.faults],
            "stopped_by": loop.stopped_by,
            "interrupted": loop.interrupted,
            "started": self.run.started,
            "rested": self.rested,
            "policy_worker_exits": self.run.planner.worker_exits,
            "policy_hung": self.run.planner.hung,
        }


def run_episode(
    config: Config,
    robot: Robot,
    scene: SimScene,
    task: TaskSpec,
    inference: Inference,
    seed: int,
    *,
    video_fps: float | None = None,
    max_steps: int | None = None,
    duration_s: float | None = None,
    stop_at_success: bool = True,
    stop: StopRequest | None = None,
) -> EpisodeResult:
    """Run one episode of ``task`` (seeded) through the whole stack under ``config``; the
    policy runs on ``inference`` (reset here for this episode's seed).

    Args:
        video_fps: collect snapshots for a video at this rate (simulated time).
        max_steps: action-step limit (default: the task's).
        duration_s: clock-time limit (default: none).
        stop_at_success: end the episode when the task succeeds (False: run to the limit,
            e.g. for a benchmark under a constant load).
        stop: the stop request of the command's signal handlers.
    """
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, seed=seed))
    episode = sample_episode(task_for_robot(task, robot), seed)
    clock = build_clock(config)
    driver = MujocoDriver(scene, clock, episode=episode)
    steps_limit = max_steps or task.step_limit
    stack = ArmStack.build(config, robot, driver, max_steps=steps_limit)
    tap = FrameTap(driver, video_fps) if video_fps else None
    stack.servo_stage.tap = tap
    checker = SuccessChecker(episode)
    success_step: list[int] = []
    action_record = stack.action_stage.record

    def until() -> bool:
        ok = checker.update_from(clock.now(), scene, driver.data)
        if ok and not success_step:
            steps = action_record["step"]
            success_step.append(int(steps[-1]) + 1 if steps.size else 0)
        return ok and stop_at_success

    runner = Runner(
        config,
        stack,
        inference,
        source=SimObservationSource(driver, episode),
        driver=driver,
        clock=clock,
    )
    result = runner.run(
        episode={"seed": seed}, max_steps=steps_limit, duration_s=duration_s, until=until, stop=stop
    )
    steps = int(result.loop.action["step"][-1]) + 1 if len(result.loop.action) else 0
    return EpisodeResult(
        seed=seed,
        episode=episode,
        success=checker.succeeded,
        steps=steps,
        steps_to_success=success_step[0] if success_step else None,
        run=result,
        action_stage=stack.action_stage.record.as_arrays(),
        servo_stage=stack.servo_stage.record.as_arrays(),
        servo_counters=stack.counters(),
        frames=tap.frames if tap is not None else [],
        rested=result.rested,
        extra={
            "ik_unreachable": stack.action_stage.unreachable,
            "ee_clipped": stack.action_stage.clipped,
        },
    )


def write_episode(run_dir: Path, index: int, ep: EpisodeResult, config: Config) -> Path:
    """Write one episode's arrays and records under ``run_dir/episode_NNN/``."""
    from vote_ctrl.runlog import RunLog

    log = RunLog(run_dir / f"episode_{index:03d}")
    loop = ep.run.loop
    ticks = {f"loop_{k}": v for k, v in loop.action.as_arrays().items()}
    ticks.update({f"arm_{k}": v for k, v in ep.action_stage.items()})
    ticks["t0_s"] = np.array(loop.t0_s)
    log.write_arrays("ticks", ticks)
    servo = {f"loop_{k}": v for k, v in loop.servo.as_arrays().items()}
    servo.update({f"arm_{k}": v for k, v in ep.servo_stage.items()})
    log.write_arrays("servo", servo)
    log.write_chunks(ep.run.chunks)
    log.write_json("faults", [dataclasses.asdict(f) for f in loop.faults])
    log.write_json(
        "summary",
        ep.summary()
        | {
            "servo_counters": dataclasses.asdict(ep.servo_counters),
            "planner": dataclasses.asdict(ep.run.planner),
            "history": {
                "added": ep.run.history.added,
                "rejected": dict(ep.run.history.rejected),
                "stale_predictions_dropped": ep.run.history.stale_predictions_dropped,
            },
            "action_jitter": loop.action_jitter(config.control.action_hz).to_dict(),
            "servo_jitter": loop.servo_jitter(config.control.servo_hz).to_dict(),
            "cpus": ep.run.cpus.to_dict() if ep.run.cpus else None,
            "inference": ep.run.inference,
            "realtime": ep.run.realtime.to_dict() if ep.run.realtime else None,
        },
    )
    return log.path
