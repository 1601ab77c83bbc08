"""One simulated episode through the whole stack: planner -> voting -> EE -> IK -> Ruckig ->
safety filter -> MuJoCo (DESIGN.md sections 1-3).

:func:`run_episode` builds the per-episode objects (clock, driver, stages, observation source,
success checker), runs them through :class:`~vote_ctrl.runtime.runner.Runner` and returns an
:class:`EpisodeResult` with everything the run log, the report and the summary need.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.control.arm import ArmActionStage, ArmServoStage, wind_down
from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.control.ik import make_ik
from vote_ctrl.control.servo import ServoCounters, ServoPath
from vote_ctrl.control.watchdog import FeedbackWatchdog, TrackingWatchdog
from vote_ctrl.drivers.base import JointState
from vote_ctrl.policy.base import Observation, Policy
from vote_ctrl.robot.model import Robot
from vote_ctrl.runtime.runner import Runner, RunResult, build_clock
from vote_ctrl.sim.driver import MujocoDriver
from vote_ctrl.sim.observe import ImagePreparer, SimObservationSource
from vote_ctrl.sim.scene import SimScene, SimSnapshot
from vote_ctrl.sim.tasks import Episode, SuccessChecker, TaskSpec, sample_episode
from vote_ctrl.timing.jitter import Percentiles

Prepare = Callable[[Observation], Observation]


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

    def summary(self) -> dict[str, Any]:
        """One JSON-ready row of the per-episode table."""
        loop = self.run.loop
        lat = np.array([r.t_ready_s - r.t_obs_s for r in self.run.chunks if r.status == "ok"])
        pl = Percentiles.of(lat) if lat.size else None
        committee = loop.action["committee"]
        return {
            "seed": self.seed,
            "instruction": self.episode.instruction,
            "success": self.success,
            "steps": self.steps,
            "steps_to_success": self.steps_to_success,
            "action_ticks": len(loop.action),
            "servo_ticks": len(loop.servo),
            "deadline_misses": loop.action_misses + loop.servo_misses,
            "held_steps": loop.held_steps,
            "committee_mean": float(committee.mean()) if committee.size else 0.0,
            "chunks": self.run.planner.chunks,
            "policy_errors": self.run.planner.errors,
            "invalid_chunks": int(sum(self.run.planner.invalid.values())),
            "stale_dropped": self.run.history.stale_predictions_dropped,
            "safety_interventions": self.servo_counters.interventions,
            "safety_brakes": (self.servo_counters.filter_brakes
                              + self.servo_counters.smoother_brakes),
            "ik_unreachable": self.extra.get("ik_unreachable", 0),
            "latency_p50_ms": round(pl.p50_us / 1e3, 3) if pl else None,
            "latency_p99_ms": round(pl.p99_us / 1e3, 3) if pl else None,
            "faults": [f"{f.kind}: {f.message}" for f in loop.faults],
            "stopped_by": loop.stopped_by,
            "rested": self.rested,
        }


def build_servo_path(robot: Robot, config: Config) -> ServoPath:
    """The smoothing -> safety-filter path configured by ``[smoothing]`` and ``[safety]``."""
    return ServoPath.for_robot(robot, control=config.control, smoothing=config.smoothing,
                               safety=config.safety)


def run_episode(
    config: Config,
    robot: Robot,
    scene: SimScene,
    task: TaskSpec,
    policy: Policy,
    seed: int,
    *,
    image_size: tuple[int, int] | None = None,
    video_fps: float | None = None,
    max_steps: int | None = None,
    prepare: Prepare | None = None,
    camera: str = "policy",
    wrist_size: tuple[int, int] | None = None,
) -> EpisodeResult:
    """Run one episode of ``task`` with ``policy`` (seeded), the whole stack under ``config``.

    Args:
        image_size: (width, height) of ``obs.image`` rendered on the planner thread; None: no
            image (the scripted expert reads privileged state only).
        video_fps: collect snapshots for a video at this rate (simulated time).
        max_steps: action-step limit (default: the task's).
        prepare: replaces the image renderer on the planner thread (e.g. a recording one).
        camera: the scene camera ``obs.image`` is rendered from.
        wrist_size: (width, height) of the wrist camera image in ``obs.extras["wrist_image"]``
            (policies with a wrist view); None: no wrist image.
    """
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, seed=seed))
    episode = sample_episode(task, seed)
    clock = build_clock(config)
    driver = MujocoDriver(scene, clock, episode=episode)
    servo = build_servo_path(robot, config)
    ee = EndEffectorStage.from_robot(robot)
    ik = make_ik(robot, config.ik, tick_s=1.0 / config.control.action_hz)
    action_stage = ArmActionStage(robot, ee, ik, servo, driver,
                                  capacity=(max_steps or task.step_limit) + 16)
    wd = config.watchdog
    servo_stage = ArmServoStage(
        robot, servo, driver,
        feedback=FeedbackWatchdog(wd.feedback_timeout_s),
        tracking=TrackingWatchdog(np.full(robot.n_joints, wd.tracking_error_rad),
                                  wd.tracking_ticks),
        capacity=int(((max_steps or task.step_limit) / config.control.action_hz + 4)
                     * config.control.servo_hz),
    )
    tap = FrameTap(driver, video_fps) if video_fps else None
    servo_stage.tap = tap
    checker = SuccessChecker(episode)
    success_step: list[int] = []

    def until() -> bool:
        ok = checker.update_from(clock.now(), scene, driver.data)
        if ok and not success_step:
            steps = action_stage.record["step"]
            success_step.append(int(steps[-1]) + 1 if steps.size else 0)
        return ok

    def on_start(state: JointState) -> None:
        servo.warm_up(state.q)
        action_stage.start(state.q)

    if prepare is None and image_size is not None:
        prepare = ImagePreparer(scene, *image_size, camera=camera, wrist_size=wrist_size)
    rested: list[bool] = []

    def _wind_down() -> None:
        rested.append(wind_down(clock, servo_stage, config.control.servo_hz))

    runner = Runner(
        config, policy,
        action_stage=action_stage,
        source=SimObservationSource(driver, episode),
        servo_stage=servo_stage,
        driver=driver,
        clock=clock,
        prepare=prepare,
        on_start=on_start,
        wind_down=_wind_down,
    )
    result = runner.run(max_steps=max_steps or task.step_limit, until=until)
    steps = int(result.loop.action["step"][-1]) + 1 if len(result.loop.action) else 0
    return EpisodeResult(
        seed=seed,
        episode=episode,
        success=checker.succeeded,
        steps=steps,
        steps_to_success=success_step[0] if success_step else None,
        run=result,
        action_stage=action_stage.record.as_arrays(),
        servo_stage=servo_stage.record.as_arrays(),
        servo_counters=servo.counters(),
        frames=tap.frames if tap is not None else [],
        rested=bool(rested and rested[0]),
        extra={"ik_unreachable": action_stage.unreachable, "ee_clipped": action_stage.clipped},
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
    log.write_json("summary", ep.summary() | {
        "servo_counters": dataclasses.asdict(ep.servo_counters),
        "planner": dataclasses.asdict(ep.run.planner),
        "history": {"added": ep.run.history.added,
                    "rejected": dict(ep.run.history.rejected),
                    "stale_predictions_dropped": ep.run.history.stale_predictions_dropped},
        "action_jitter": loop.action_jitter(config.control.action_hz).to_dict(),
        "servo_jitter": loop.servo_jitter(config.control.servo_hz).to_dict(),
    })
    return log.path
