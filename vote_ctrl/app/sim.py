"""``vote-ctrl sim``: episodes of a task through the whole stack on the simulated arm.

:func:`setup` builds what every episode of a run shares (robot, task, scene, the policy's
host) from the resolved configuration; :func:`run_episodes` runs a series, writing each
episode as it ends; :func:`sim_command` prints the table and leaves a run directory
(docs/design.md, 'Runs and records'). ``eval`` and ``bench loop`` use the same two.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from vote_ctrl.app.policy import (
    check_action_space,
    given,
    in_effect,
    policy_inference,
    resolve_policy,
    warn_policy,
    with_checkpoint_execution,
)
from vote_ctrl.app.summary import (
    UNITS,
    Series,
    episode_table,
    never_ready,
    summarize,
    summary_text,
)
from vote_ctrl.config import DEFAULT_TASK, Config, ResolvedConfig
from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.remote.client import is_remote
from vote_ctrl.policy.vote.meta import read_policy_info
from vote_ctrl.progress import TextProgressBar
from vote_ctrl.record import chunk_latencies_s
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.runlog import RunLog
from vote_ctrl.runtime.host import HostSpec
from vote_ctrl.runtime.inference import Inference
from vote_ctrl.runtime.signals import StopRequest, stop_signals
from vote_ctrl.sim.expert import expert_config, expert_noise
from vote_ctrl.sim.host import host_spec
from vote_ctrl.sim.render import check_image_size
from vote_ctrl.sim.scene import SimScene, build_scene
from vote_ctrl.sim.session import EpisodeResult, run_episode
from vote_ctrl.sim.tasks import TaskSpec, load_task
from vote_ctrl.sim.variation import SceneVariation, varied_task
from vote_ctrl.sim.video import VideoRecorder, check_video_path


@dataclass
class SimSetup:
    """What every episode of a run shares."""

    config: Config
    robot: Robot
    task: TaskSpec
    scene: SimScene
    policy_name: str
    """``scripted`` or the checkpoint directory."""
    image_size: tuple[int, int] | None
    """(height, width) the policy sees; None for the scripted expert."""
    host: HostSpec
    """How the policy side is built (in the worker, or on the planner thread)."""
    camera: str = "policy"
    """The scene camera the policy sees."""
    wrist_size: tuple[int, int] | None = None
    """(height, width) of the wrist image the policy also sees; None: no wrist view."""
    chunk_size: int = 0
    """Actions per chunk of the policy (0: a server's, known once connected)."""
    resolved: ResolvedConfig | None = None
    """The configuration that runs, with where each value came from (what the record keeps)."""


def check_latency(resolved: ResolvedConfig, chunk: int | None) -> None:
    """The simulated policy latency (``--latency-ms``, ``[latency]``) applies to the simulated
    clock only: set on the wall clock it is refused (the latency there is the real one). A
    latency that outlives every chunk's horizon is warned about: no action could execute."""
    config = resolved.config
    keys = [f"latency.{f.name}" for f in dataclasses.fields(config.latency) if f.name != "model"]
    keys.append("latency.model")  # named last: a value is the clearer culprit
    asked = [(k, w) for k in keys if (w := given(resolved, k)) is not None]
    if config.run.clock == "wall" and asked:
        key, where = asked[0]
        raise VoteCtrlError(
            f"{key} (from {where}) models the policy's latency on the simulated clock; with "
            "--clock wall the latency is the real one: drop it, or run with --clock sim"
        )
    if config.run.clock != "sim" or not chunk:
        return
    lat = config.latency
    typical = {
        "constant": lat.constant_s,
        "normal": lat.mean_s,
        "lognormal": lat.median_s,
    }.get(lat.model)
    horizon = (chunk + config.control.step_offset) / config.control.action_hz
    if typical is not None and max(typical, lat.min_s) >= horizon:
        print(
            f"vote-ctrl: warning: the policy latency ({max(typical, lat.min_s):g} s, "
            f"latency.{lat.model}) is not shorter than a chunk's horizon ({chunk} actions at "
            f"{config.control.action_hz:g} Hz = {horizon:g} s): every chunk arrives after its "
            "last step, so no action can ever be executed",
            file=sys.stderr,
        )


def setup(resolved: ResolvedConfig) -> SimSetup:
    """Load the robot, the task and the scene, read what the policy needs (a checkpoint's
    config.json only: its weights load where the policy runs) and describe the policy host.
    ``SimSetup.resolved`` is the configuration that runs: a checkpoint's own chunk size,
    image size and camera replace what was asked (with a warning when it was asked)."""
    config = resolved.config
    if not config.run.robot:
        raise VoteCtrlError("sim needs --robot (e.g. --robot widowx)")
    task_name = config.run.task or DEFAULT_TASK
    robot = load_robot(config.run.robot)
    variation = SceneVariation(config.scene)  # checked before anything is built
    task = varied_task(load_task(task_name), config.scene)
    # with the variation's distractor slots and textures (they do not collide): --video shows
    # each episode's scene as the policy saw it
    scene = build_scene(robot, task, variation=None if variation.is_identity else variation)
    policy_name = resolve_policy(config)
    warn_policy(resolved, policy_name)
    image_size: tuple[int, int] | None = None
    wrist_size: tuple[int, int] | None = None
    camera = config.policy.camera
    ckpt_space: str | None = None
    chunk: int | None = config.policy.chunk
    if is_remote(policy_name):
        chunk = None  # sizes and chunk size: the server's metadata, read where the policy runs
    elif policy_name != "scripted":
        info = read_policy_info(policy_name)
        ckpt_space = info.action_space
        image_size = info.image_size
        wrist_size = info.wrist_size
        camera = info.camera or camera  # the camera the checkpoint was trained on wins
        chunk = info.chunk_size
        resolved = in_effect(
            resolved,
            {
                "policy.chunk": info.chunk_size,
                "policy.camera": camera,
                "policy.image_width": image_size[1],
                "policy.image_height": image_size[0],
                "policy.action_space": info.action_space,
                **({"policy.rotation": info.rotation} if info.action_space == "ee_pose" else {}),
            },
            f"the checkpoint {Path(policy_name).name}",
        )
        resolved = with_checkpoint_execution(resolved, info)
        config = resolved.config
    check_action_space(config, policy_name, ckpt_space, robot)
    check_latency(resolved, chunk)
    space = ActionSpace.from_config(config.policy, robot)
    try:
        scene.camera_id(camera)
    except ValueError as exc:
        raise VoteCtrlError(f"policy.camera: {exc}") from None
    if image_size is not None:
        try:
            check_image_size(scene, width=image_size[1], height=image_size[0])
        except ValueError as exc:
            raise VoteCtrlError(f"{policy_name}: {exc}") from None
    host = host_spec(
        robot=robot.ref,
        task=task.ref,
        policy=policy_name,
        camera=camera,
        image_size=image_size,
        wrist_size=wrist_size,
        chunk=config.policy.chunk,
        expert=expert_config(config),
        noise=expert_noise(config),
        remote=config.remote if is_remote(policy_name) else None,
        scene_variation=None if variation.is_identity else config.scene,
        action_space=space if policy_name == "scripted" and space.absolute else None,
        action_hz=config.control.action_hz,
    )
    return SimSetup(
        config,
        robot,
        task,
        scene,
        policy_name,
        image_size,
        host,
        camera,
        wrist_size,
        chunk or 0,
        resolved,
    )


# -- sim ---------------------------------------------------------------------------------------


def run_episodes(
    s: SimSetup,
    seeds: list[int],
    inference: Inference,
    *,
    run_dir: Path | None,
    keep: Callable[[EpisodeResult], bool] | None = None,
    stop: StopRequest | None = None,
    video: VideoRecorder | None = None,
    label: str = "episodes",
    quiet: bool = False,
) -> Series:
    """Run ``seeds`` one after the other on ``inference``. Each episode is written under
    ``run_dir`` as it ends (only those ``keep`` accepts, when given), added to ``video``,
    and let go: the series keeps its summary rows. A stop request (a signal) ends the series
    after the episode it interrupted (that one is recorded as interrupted)."""
    bar = TextProgressBar(len(seeds), label=label, stream=sys.stderr, line_interval_s=0.0)
    series = Series()
    for i, seed in enumerate(seeds):
        if stop is not None and stop.requested:
            break
        ep = run_episode(
            s.config,
            s.robot,
            s.scene,
            s.task,
            inference,
            seed,
            video_fps=video.fps if video is not None else None,
            stop=stop,
        )
        series.rows.append(ep.summary())
        series.latencies_s.append(chunk_latencies_s(ep.run.chunks))
        series.rested = ep.rested
        if run_dir is not None and (keep is None or keep(ep)):
            ep.write(run_dir, i, s.config)
        if video is not None:
            video.add(ep)
        if not quiet:
            done = [r for r in series.rows if not r["interrupted"]]
            bar.update(i + 1, success=sum(bool(r["success"]) for r in done))
        if ep.run.loop.interrupted:
            how = "brought to rest" if ep.rested else "e-stopped"
            print(
                f"\n{ep.run.loop.stopped_by}: the arm was {how}; the episodes so far are recorded",
                file=sys.stderr,
            )
            break
        del ep  # its arrays and frames go now, not at the end of the series
    if not quiet:
        bar.close()
    return series


@dataclass(frozen=True)
class SimOptions:
    """What ``vote-ctrl sim`` was asked for besides the configuration."""

    video: Path | None = None
    """Write an MP4 of every episode here, one after the other."""
    json: bool = False
    """One JSON summary last on stdout (the table goes to stderr)."""
    quiet: bool = False
    """No progress bar."""


def sim_command(resolved: ResolvedConfig, args: SimOptions) -> int:
    video_path = check_video_path(args.video) if args.video else None  # before anything runs
    s = setup(resolved)
    cfg = s.config
    log = RunLog.create(cfg.run.runs_dir, "sim")
    log.write_config(s.resolved or resolved)
    with log.failed_on_error():
        seeds = [cfg.run.seed + i for i in range(cfg.sim.episodes)]
        out = sys.stderr if args.json else sys.stdout
        print(
            f"vote-ctrl sim: robot {cfg.run.robot}, task {s.task.name}, policy "
            f"{s.policy_name}, ensemble {cfg.ensemble.kind}, clock {cfg.run.clock}, "
            f"{cfg.control.action_hz:g} Hz actions / {cfg.control.servo_hz:g} Hz servo, "
            f"planner {cfg.planner.mode}, execution {cfg.execution.mode}, {len(seeds)} "
            "episode(s)",
            file=out,
        )
        t0 = time.perf_counter()
        video = None
        if video_path is not None:
            video = VideoRecorder(video_path, s.scene, s.camera, cfg)
            video.total = len(seeds)
        with stop_signals() as stop:
            with policy_inference(cfg, s.host) as inference:
                series = run_episodes(
                    s, seeds, inference, run_dir=log.path, stop=stop, video=video, quiet=args.quiet
                )
                worker = inference.info()
            summary = summarize(series) | {
                "robot": cfg.run.robot,
                "task": s.task.name,
                "policy": s.policy_name,
                "ensemble": cfg.ensemble.kind,
                "clock": cfg.run.clock,
                "planner": cfg.planner.mode,
                "inference": worker,
                "stopped_by": stop.reason or "completed",
                "interrupted": stop.requested,
                "rested": series.rested,
                "wall_s": round(time.perf_counter() - t0, 2),
                "run_dir": str(log.path),
            }
            record = {"units": UNITS, "per_episode": series.rows}
            log.write_json("summary", summary | record)  # kept whatever the video does
            video_error = None
            if video is not None:
                written = video.close()
                if written is not None:
                    summary["video"] = str(written)
                elif video.error is not None:
                    video_error = video.error
                    summary["video_error"] = video_error
                log.write_json("summary", summary | record)
            print(episode_table(series.rows, cfg), file=out)
            print(summary_text(summary), file=out)
            if "video" in summary:
                print(f"video: {summary['video']}", file=out)
            if args.json:
                print(json.dumps(summary))
            if video_error is not None:
                print(f"vote-ctrl: error: {video_error} (the run is recorded)", file=sys.stderr)
                return stop.exit_code or 2
            why = never_ready(series.rows)
            if why is not None:
                print(
                    f"vote-ctrl: error: the policy never took the arm: {why} (recorded in "
                    f"{log.path})",
                    file=sys.stderr,
                )
                return stop.exit_code or 2
        return stop.exit_code or 0


__all__ = ["SimOptions", "SimSetup", "run_episodes", "setup", "sim_command"]
