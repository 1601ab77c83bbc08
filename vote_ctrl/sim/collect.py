"""``vote-ctrl collect``: expert demonstrations through the whole stack, in the open demo format
of :mod:`vote_ctrl.policy.vote.data`.

Each episode runs like ``vote-ctrl sim`` (planner -> ensemble -> EE -> IK -> Ruckig -> safety
filter -> MuJoCo) with settings that make every recorded pair a clean supervised sample: zero
policy latency and the idle trigger (one fresh observation every step) and ensemble ``none``
(the action executed at step k is the expert's first action for the observation of step k).
The camera image is rendered on the planner thread at the policy input size, exactly as a
learned policy will see it at run time. Only successful episodes are kept (a failure is
counted and reported, never written).

With expert noise configured (``[sim]`` noise keys), collection is DART-style: the noisy
expert drives the arm, so the data visits states off the clean path, but each step is labelled
with what the CLEAN expert does from the observed state (the same expert without noise, asked
on the same observation). A learned policy thus sees how to recover, never the noise itself.

Every episode also records ``extra_target`` float64 ``[T, 4]``: where the instructed cube is
relative to the gripper at step t, ``[dx, dy, dz]`` (m, base frame, cube centre minus TCP) and
the yaw the gripper must turn to square up with the cube's faces (rad, in [-pi/4, pi/4]).
It also records ``extra_cubes`` float64 ``[T, 3 * n_cubes]``: every cube's centre (m, base
frame), cubes in the task's order (pick_cube: red, green, blue); from the fixed policy camera
that is a plain function of where the cube is in the image. Both are
privileged simulator state, never a policy input: training may use them as auxiliary targets
(``vote-ctrl train --aux-weight``) so the vision encoder learns to localize the cubes.

``wrist=True`` (``vote-ctrl collect --wrist``) also records the robot's wrist camera at the
same size and instant as the policy camera (``wrist_images``), for policies with a wrist view.

``workers=W > 1`` (``--workers``) runs W processes: worker i runs seeds ``seed0 + i``,
``seed0 + i + W``, ... into a shard directory ``<out>/.shard_<i>``, and the shards are merged
into ``<out>`` in seed order (the episode files are moved, not rewritten). A worker that fails
leaves the shards in place and the error names them; nothing recorded is deleted.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import queue
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import Observation
from vote_ctrl.policy.vote.data import DatasetWriter, DemoDataset
from vote_ctrl.robot.model import Robot
from vote_ctrl.sim import observe as keys
from vote_ctrl.sim.expert import (
    ExpertConfig,
    ExpertNoise,
    ScriptedExpert,
    cube_yaw,
    gripper_yaw,
    square_up_offset,
)
from vote_ctrl.sim.observe import ImagePreparer
from vote_ctrl.sim.scene import SimScene
from vote_ctrl.sim.session import run_episode
from vote_ctrl.sim.tasks import TaskSpec


def target_features(extras: dict[str, np.ndarray]) -> np.ndarray:
    """``[dx, dy, dz, dyaw]`` of the instructed cube relative to the TCP (m, base frame; rad,
    wrapped to [-pi/4, pi/4] since a cube repeats every quarter turn) from an observation's
    privileged extras (see :mod:`vote_ctrl.sim.observe`)."""
    pose = np.asarray(extras[keys.TCP_POSE], dtype=np.float64)
    i = int(extras[keys.TARGET_INDEX])
    cube = np.asarray(extras[keys.OBJECT_POS], dtype=np.float64)[i]
    yaw = cube_yaw(np.asarray(extras[keys.OBJECT_QUAT], dtype=np.float64)[i])
    off = square_up_offset(yaw, gripper_yaw(pose[:3, :3]))
    return np.array([*(cube - pose[:3, 3]), off])


def cube_positions(extras: dict[str, np.ndarray], n_cubes: int) -> np.ndarray:
    """Every cube centre, flattened ``[3 * n_cubes]`` (m, base frame)."""
    return np.asarray(extras[keys.OBJECT_POS], dtype=np.float64)[:n_cubes].ravel().copy()


class _Recorder:
    """Wraps the planner's prepare: keeps the image and proprio of every observation, and the
    clean expert's first action for it when a labeller is given (DART-style collection)."""

    def __init__(self, inner: ImagePreparer, n_cubes: int,
                 labeller: ScriptedExpert | None = None) -> None:
        self.inner = inner
        self.n_cubes = n_cubes
        self.labeller = labeller
        self.by_step: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.wrist: dict[int, np.ndarray] = {}
        self.labels: dict[int, np.ndarray] = {}
        self.targets: dict[int, np.ndarray] = {}
        self.cubes: dict[int, np.ndarray] = {}

    def __call__(self, obs: Observation) -> Observation:
        out = self.inner(obs)
        assert out.image is not None
        self.by_step[obs.step] = (out.image.copy(), np.array(obs.proprio, dtype=np.float64))
        if keys.WRIST_IMAGE in out.extras:
            self.wrist[obs.step] = np.array(out.extras[keys.WRIST_IMAGE])
        self.targets[obs.step] = target_features(obs.extras)
        self.cubes[obs.step] = cube_positions(obs.extras, self.n_cubes)
        if self.labeller is not None:
            self.labels[obs.step] = self.labeller.predict(obs)[0].copy()
        return out

    def close(self) -> None:
        self.inner.close()


def collection_config(config: Config) -> Config:
    """``config`` with the settings that make recorded pairs clean (see the module docstring)."""
    return dataclasses.replace(
        config,
        ensemble=dataclasses.replace(config.ensemble, kind="none"),
        latency=dataclasses.replace(config.latency, model="constant", constant_s=0.0),
        lateness=dataclasses.replace(config.lateness, model="none"),
        planner=dataclasses.replace(config.planner, trigger="idle"),
        run=dataclasses.replace(config.run, clock="sim"),
    )


@dataclass
class CollectStats:
    kept: int = 0
    failed: int = 0
    steps: int = 0


def collect(
    config: Config,
    robot: Robot,
    scene: SimScene,
    task: TaskSpec,
    out: Path,
    *,
    episodes: int,
    seed0: int,
    image_size: tuple[int, int],
    chunk: int,
    noise: ExpertNoise | None = None,
    motion: ExpertConfig | None = None,
    overwrite: bool = False,
    progress: Callable[[int, CollectStats], None] | None = None,
    camera: str = "policy",
    wrist: bool = False,
    seed_step: int = 1,
) -> CollectStats:
    """Record ``episodes`` successful expert episodes (seeds ``seed0``, ``seed0 + seed_step``,
    ..., skipping failures) into the dataset directory ``out``. ``image_size`` is (width,
    height) of the policy camera (and of the wrist camera with ``wrist``); ``motion``: the
    expert's motion parameters (default ExpertConfig())."""
    cfg = collection_config(config)
    width, height = image_size
    stats = CollectStats()
    info = {
        "simulator": "mujoco", "robot": robot.name, "task": task.name,
        "camera": camera, "wrist_camera": wrist, "expert": "ScriptedExpert", "chunk": chunk,
        "expert_square_up": (motion or ExpertConfig()).square_up,
        "noise": dataclasses.asdict(noise) if noise else None,
        "labels": "clean expert on the observed state (DART)" if noise else "executed actions",
        "settings": "latency 0, idle trigger, ensemble none (see vote_ctrl/sim/collect.py)",
    }
    seed = seed0
    with DatasetWriter(out, image_size=(height, width), proprio_dim=robot.n_joints + 1,
                       control_hz=cfg.control.action_hz, info=info, overwrite=overwrite,
                       wrist_image_size=(height, width) if wrist else None) as writer:
        while stats.kept < episodes:
            expert = ScriptedExpert.from_robot(task, robot, chunk_size=chunk, config=motion,
                                               noise=noise, seed=seed)
            labeller = (ScriptedExpert.from_robot(task, robot, chunk_size=chunk, config=motion,
                                                  seed=seed)
                        if noise is not None else None)
            recorder = _Recorder(ImagePreparer(scene, width, height, camera=camera,
                                               wrist_size=image_size if wrist else None),
                                 len(task.cubes.cubes), labeller)
            ep = run_episode(cfg, robot, scene, task, expert, seed, image_size=None,
                             prepare=recorder)
            actions = ep.run.loop.action
            steps = actions["step"]
            rows = [i for i in range(len(steps))
                    if actions["committee"][i] > 0 and int(steps[i]) in recorder.by_step]
            if ep.success and rows:
                images = np.stack([recorder.by_step[int(steps[i])][0] for i in rows])
                proprio = np.stack([recorder.by_step[int(steps[i])][1] for i in rows])
                labels = (np.stack([recorder.labels[int(steps[i])] for i in rows])
                          if labeller is not None else actions["action"][rows])
                extras = {name: np.stack([rec[int(steps[i])] for i in rows])
                          for name, rec in (("target", recorder.targets),
                                            ("cubes", recorder.cubes))}
                wrist_images = (np.stack([recorder.wrist[int(steps[i])] for i in rows])
                                if wrist else None)
                writer.add_episode(images, proprio, labels,
                                   instruction=ep.episode.instruction, task=task.name,
                                   seed=seed, success=True, extras=extras,
                                   wrist_images=wrist_images)
                stats.kept += 1
                stats.steps += len(rows)
            else:
                stats.failed += 1
            seed += seed_step
            if progress is not None:
                progress((seed - seed0) // seed_step, stats)
            if stats.failed > 10 + episodes:
                break
    return stats


# -- parallel collection -----------------------------------------------------------------------


@dataclass(frozen=True)
class CollectJob:
    """What a worker process needs to rebuild the run (everything picklable)."""

    config: Config
    robot: str
    task: str
    episodes: int
    seed0: int
    seed_step: int
    image_size: tuple[int, int]
    chunk: int
    noise: ExpertNoise | None
    motion: ExpertConfig | None
    camera: str
    wrist: bool


def collect_job(job: CollectJob, out: Path, *, overwrite: bool = False,
                progress: Callable[[int, CollectStats], None] | None = None) -> CollectStats:
    """:func:`collect` of ``job`` in this process (robot, task and scene loaded by name)."""
    from vote_ctrl.robot.model import load_robot
    from vote_ctrl.sim.scene import build_scene
    from vote_ctrl.sim.tasks import load_task

    robot = load_robot(job.robot)
    task = load_task(job.task)
    scene = build_scene(robot, task)
    return collect(job.config, robot, scene, task, out, episodes=job.episodes,
                   seed0=job.seed0, image_size=job.image_size, chunk=job.chunk,
                   noise=job.noise, motion=job.motion, overwrite=overwrite, progress=progress,
                   camera=job.camera, wrist=job.wrist, seed_step=job.seed_step)


def _worker(job: CollectJob, shard: str, index: int, report: Any) -> None:
    """Worker process: collect ``job`` into ``shard``, reporting ``(index, kept, failed,
    steps)`` after every episode and ``(index, "done"|"error", message)`` at the end."""
    try:
        def progress(_tried: int, st: CollectStats) -> None:
            report.put((index, st.kept, st.failed, st.steps))

        collect_job(job, Path(shard), overwrite=True, progress=progress)
        report.put((index, "done", ""))
    except BaseException as exc:  # reported to the parent, which raises
        report.put((index, "error", f"{type(exc).__name__}: {exc}"))


def merge_shards(out: Path, shards: list[Path], *, overwrite: bool = False) -> int:
    """Move the episodes of ``shards`` into the dataset ``out`` in seed order; returns the
    number of episodes. Shard directories are removed once emptied."""
    sources = [DemoDataset(p) for p in shards]
    first = sources[0].meta
    entries = sorted(((e.seed, d, e) for d in sources for e in d.meta.episodes),
                     key=lambda x: x[0])
    with DatasetWriter(out, image_size=first.image_size, proprio_dim=first.proprio_dim,
                       control_hz=first.control_hz, info=first.info, overwrite=overwrite,
                       wrist_image_size=first.wrist_image_size) as writer:
        for _, d, e in entries:
            writer.adopt_episode(d.root / e.file, e)
    for p in shards:
        shutil.rmtree(p)
    return len(entries)


def collect_parallel(job: CollectJob, out: Path, *, workers: int, overwrite: bool = False,
                     progress: Callable[[int, CollectStats], None] | None = None
                     ) -> CollectStats:
    """``collect`` in ``workers`` processes (see the module docstring), merged into ``out``;
    ``workers = 1`` collects straight into ``out`` in this process."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers == 1:
        return collect_job(job, out, overwrite=overwrite, progress=progress)
    if out.exists() and not overwrite and any(out.iterdir()):  # shards of a failed run too
        raise VoteCtrlError(f"{out}: directory exists and is not empty (pass --overwrite)")
    out.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")  # MuJoCo/GL state must not be forked
    report = ctx.Queue()
    shards = [out / f".shard_{i}" for i in range(workers)]
    per = [job.episodes // workers + (1 if i < job.episodes % workers else 0)
           for i in range(workers)]
    procs = []
    for i in range(workers):
        part = dataclasses.replace(job, episodes=per[i], seed0=job.seed0 + i,
                                   seed_step=job.seed_step * workers)
        proc = ctx.Process(target=_worker, args=(part, str(shards[i]), i, report), daemon=True)
        proc.start()
        procs.append(proc)
    state = [CollectStats() for _ in range(workers)]
    errors: list[str] = []
    finished = 0
    while finished < workers:
        try:
            msg = report.get(timeout=1.0)
        except queue.Empty:
            dead = [i for i, p in enumerate(procs) if not p.is_alive() and p.exitcode != 0]
            if dead:
                errors += [f"worker {i} exited with code {procs[i].exitcode}" for i in dead]
                break
            continue
        i = msg[0]
        if msg[1] == "done":
            finished += 1
        elif msg[1] == "error":
            errors.append(f"worker {i}: {msg[2]}")
            finished += 1
        else:
            state[i] = CollectStats(kept=msg[1], failed=msg[2], steps=msg[3])
            if progress is not None:
                total = CollectStats(sum(s.kept for s in state), sum(s.failed for s in state),
                                     sum(s.steps for s in state))
                progress(total.kept + total.failed, total)
    for p in procs:
        p.join(timeout=10.0)
    if errors:
        raise VoteCtrlError("collect: " + "; ".join(errors) + f" (recorded shards kept in "
                            f"{', '.join(str(p) for p in shards)})")
    merge_shards(out, shards, overwrite=True)
    return CollectStats(sum(s.kept for s in state), sum(s.failed for s in state),
                        sum(s.steps for s in state))
