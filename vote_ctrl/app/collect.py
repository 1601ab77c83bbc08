"""``vote-ctrl collect``: scripted demonstrations into a dataset (the collection itself is
:mod:`vote_ctrl.sim.collect`)."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vote_ctrl.config import DEFAULT_ROBOT, DEFAULT_TASK, ResolvedConfig
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.paths import check_output_dir
from vote_ctrl.progress import TextProgressBar
from vote_ctrl.robot import load_robot
from vote_ctrl.runtime.signals import exit_code, stop_signals
from vote_ctrl.sim.expert import expert_config, expert_noise
from vote_ctrl.sim.scene import build_scene
from vote_ctrl.sim.tasks import load_task


@dataclass(frozen=True)
class CollectOptions:
    """What ``vote-ctrl collect`` was asked for besides the configuration."""

    out: Path
    episodes: int = 100
    image_size: tuple[int, int] = (64, 64)
    """(height, width) of the dataset's images (and of the wrist camera's)."""
    wrist: bool = False
    workers: int = 1
    overwrite: bool = False


def collect_command(resolved: ResolvedConfig, args: CollectOptions) -> int:
    from vote_ctrl.sim.collect import CollectJob, collect_parallel

    cfg = resolved.config
    check_output_dir(
        args.out,
        "collect --out",
        may_exist=args.overwrite,
        hint="add --overwrite to replace the dataset there",
    )
    robot = load_robot(cfg.run.robot or DEFAULT_ROBOT)
    task = load_task(cfg.run.task or DEFAULT_TASK)
    scene = build_scene(robot, task)
    bar = TextProgressBar(args.episodes, label=f"collect {task.name}", stream=sys.stderr)

    def progress(tried: int, st: Any) -> None:
        bar.update(st.kept, failed=st.failed, steps=st.steps)

    t0 = time.perf_counter()
    try:
        scene.camera_id(cfg.policy.camera)
    except ValueError as exc:
        raise VoteCtrlError(f"policy.camera: {exc}") from None
    job = CollectJob(
        config=cfg,
        robot=robot.ref,
        task=task.ref,
        episodes=args.episodes,
        seed0=cfg.run.seed,
        seed_step=1,
        image_size=args.image_size,
        chunk=cfg.policy.chunk,
        noise=expert_noise(cfg),
        motion=expert_config(cfg),
        camera=cfg.policy.camera,
        wrist=args.wrist,
    )
    with stop_signals() as stop:
        st = collect_parallel(
            job,
            args.out,
            workers=args.workers,
            overwrite=args.overwrite,
            progress=progress,
            stop=stop,
        )
        bar.close()
        print(
            f"collected {st.kept} episodes ({st.steps} steps, {st.failed} failed and dropped) "
            f"in {time.perf_counter() - t0:.0f} s -> {args.out}"
        )
        if st.stopped_by or stop.requested:
            print(
                f"collect: stopped by {st.stopped_by or stop.reason}; the interrupted episode "
                f"was dropped, the {st.kept} before it are in {args.out}",
                file=sys.stderr,
            )
            return stop.exit_code or exit_code(st.stopped_by)
    if st.kept < args.episodes:
        raise VoteCtrlError(f"collect: only {st.kept} of {args.episodes} episodes succeeded")
    return 0


__all__ = ["CollectOptions", "collect_command"]
