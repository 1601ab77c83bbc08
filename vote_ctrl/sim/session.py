"""One simulated episode through the whole stack: planner -> voting -> EE -> IK -> Ruckig ->
safety filter -> MuJoCo.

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
from vote_ctrl.record import EpisodeSummary, episode_summary, write_episode
from vote_ctrl.robot.model import Robot
from vote_ctrl.runtime.clocks import build_clock
from vote_ctrl.runtime.inference import Inference
from vote_ctrl.runtime.runner import Runner, RunResult
from vote_ctrl.runtime.signals import StopRequest
from vote_ctrl.runtime.stack import ArmStack
from vote_ctrl.sim.driver import MujocoDriver
from vote_ctrl.sim.observe import SimObservationSource
from vote_ctrl.sim.scene import SimScene, SimSnapshot, task_for_robot
from vote_ctrl.sim.tasks import Episode, SuccessChecker, TaskSpec, sample_episode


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

    def record(self) -> EpisodeSummary:
        """The episode's typed summary row (:mod:`vote_ctrl.record`)."""
        return episode_summary(
            self.run,
            self.servo_counters,
            seed=self.seed,
            success=self.success,
            steps_to_success=self.steps_to_success,
            instruction=self.episode.instruction,
            ik_unreachable=int(self.extra.get("ik_unreachable", 0)),
        )

    def summary(self) -> dict[str, Any]:
        """One JSON-ready row of the per-episode table."""
        return self.record().row()

    def write(self, run_dir: Path, index: int, config: Config) -> Path:
        """Write the episode under ``run_dir/episode_NNN/`` (see
        :func:`vote_ctrl.record.write_episode`)."""
        return write_episode(
            run_dir,
            index,
            self.run,
            (self.action_stage, self.servo_stage),
            self.servo_counters,
            self.record(),
            config,
        )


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
