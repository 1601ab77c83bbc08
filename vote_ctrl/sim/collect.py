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
that is a plain function of where the cube is in the image. A task with a bowl
(put_in_bowl) also records ``extra_bowl`` float64 ``[T, 3]``: the bowl's base centre minus
the TCP (m, base frame), where the carry must go. All are privileged simulator state, never
a policy input: training may use them as auxiliary targets (``vote-ctrl train --aux-weight``,
``--aux-keys target,cubes,bowl``) so the vision encoder learns to localize the cubes and the
bowl.

``wrist=True`` (``vote-ctrl collect --wrist``) also records the robot's wrist camera at the
same size and instant as the policy camera (``wrist_images``), for policies with a wrist view.

``workers=W > 1`` (``--workers``) runs W processes: worker i runs seeds ``seed0 + i``,
``seed0 + i + W``, ... into a shard directory ``<out>/.shard_<i>``, and the shards are merged
into ``<out>`` in seed order (the episode files are moved, not rewritten). A worker that fails
leaves the shards in place and the error names them; nothing recorded is deleted.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import queue
import shutil
import signal
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import WRIST_CAMERA, Observation, Policy
from vote_ctrl.policy.vote.data import DatasetWriter, DemoDataset
from vote_ctrl.robot.model import Robot
from vote_ctrl.runtime.inference import ThreadInference
from vote_ctrl.runtime.signals import StopRequest, stop_signals
from vote_ctrl.sim.expert import (
    ExpertConfig,
    ExpertNoise,
    ScriptedExpert,
    cube_yaw,
    gripper_yaw,
    square_up_offset,
)
from vote_ctrl.sim.joint_expert import JointSpaceExpert
from vote_ctrl.sim.observe import SimInputs, SimState
from vote_ctrl.sim.pose_expert import PoseSpaceExpert
from vote_ctrl.sim.scene import SimScene, task_for_robot
from vote_ctrl.sim.session import EpisodeResult, run_episode
from vote_ctrl.sim.tasks import TaskSpec, sample_episode
from vote_ctrl.sim.variation import SceneVariation, varied_task


def target_features(state: SimState) -> np.ndarray:
    """``[dx, dy, dz, dyaw]`` of the instructed cube relative to the TCP (m, base frame; rad,
    wrapped to [-pi/4, pi/4] since a cube repeats every quarter turn) from an observation's
    privileged state."""
    pose = state.tcp_pose
    off = square_up_offset(cube_yaw(state.target_quat), gripper_yaw(pose[:3, :3]))
    return np.array([*(state.target_pos - pose[:3, 3]), off])


def bowl_features(state: SimState) -> np.ndarray:
    """``[dx, dy, dz]`` of the bowl's base centre relative to the TCP (m, base frame).

    Raises:
        ValueError: the task has no bowl.
    """
    if state.bowl_pos is None:
        raise ValueError("this task has no bowl: extra_bowl exists for put_in_bowl only")
    return np.asarray(state.bowl_pos, dtype=np.float64) - state.tcp_pose[:3, 3]


def cube_positions(state: SimState, n_cubes: int) -> np.ndarray:
    """Every cube centre, flattened ``[3 * n_cubes]`` (m, base frame)."""
    return np.asarray(state.object_pos, dtype=np.float64)[:n_cubes].ravel().copy()


class RecordingHost:
    """The collection's policy host (thread mode): the scripted expert drives; every
    observation's rendered image, proprio, privileged targets and (DART) clean label are kept
    per step for the dataset. :meth:`take` hands an episode's records over and clears them."""

    def __init__(
        self,
        robot: Robot,
        scene: SimScene,
        task: TaskSpec,
        *,
        image_size: tuple[int, int],
        camera: str,
        wrist: bool,
        chunk: int,
        noise: ExpertNoise | None,
        motion: ExpertConfig | None,
        variation: SceneVariation | None = None,
        space: ActionSpace | None = None,
        action_hz: float = 5.0,
    ) -> None:
        """``space``: a joint space or ``ee_pose`` the expert answers in (its wrapper); the
        labels are then what the stack executes (absolute joint targets, or poses with a 6D
        rotation) and the gripper's open fraction."""
        self.robot, self.task = robot, task_for_robot(task, robot)
        self.space = space if space is not None and space.absolute else None
        self.action_hz = action_hz
        self.inputs = SimInputs(
            scene,
            image_size=image_size,
            camera=camera,
            wrist_size=image_size if wrist else None,
            variation=variation,
        )
        self.n_cubes = len(task.cubes.cubes)
        self.has_bowl = task.bowl is not None
        self.chunk_size = chunk

        def expert(noise: ExpertNoise | None) -> Policy:
            scripted = ScriptedExpert.from_robot(
                task, robot, chunk_size=chunk, config=motion, noise=noise
            )
            if self.space is None:
                return scripted
            clean = None
            if noise is not None:  # its chain of starts follows the noise-free plan
                clean = ScriptedExpert.from_robot(task, robot, chunk_size=chunk, config=motion)
            if self.space.pose:
                return PoseSpaceExpert(scripted, robot, self.space, clean=clean)
            return JointSpaceExpert(scripted, robot, self.space, action_hz, clean=clean)

        self.expert = expert(noise)  # drives the arm (noisy with DART)
        self.labeller = expert(None) if noise is not None else None  # labels it (clean)
        self._clear()

    def _clear(self) -> None:
        self.by_step: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.wrist: dict[int, np.ndarray] = {}
        self.labels: dict[int, np.ndarray] = {}
        self.targets: dict[int, np.ndarray] = {}
        self.cubes: dict[int, np.ndarray] = {}
        self.bowl: dict[int, np.ndarray] = {}

    def reset(self, episode: Mapping[str, Any]) -> None:
        seed = int(episode["seed"])
        self.inputs.set_episode(sample_episode(self.task, seed))
        self.expert.reset(seed)
        if self.labeller is not None:
            self.labeller.reset(seed)
        self._clear()

    def warm_up(self, obs: Observation) -> None:
        self.inputs(obs)  # creates the GL contexts; records nothing

    def infer(self, obs: Observation) -> np.ndarray:
        out = self.inputs(obs)
        assert out.image is not None and isinstance(out.privileged, SimState)
        self.by_step[obs.step] = (out.image.copy(), np.array(obs.proprio, dtype=np.float64))
        if WRIST_CAMERA in out.images:
            self.wrist[obs.step] = np.array(out.images[WRIST_CAMERA])
        self.targets[obs.step] = target_features(out.privileged)
        self.cubes[obs.step] = cube_positions(out.privileged, self.n_cubes)
        if self.has_bowl:
            self.bowl[obs.step] = bowl_features(out.privileged)
        if self.labeller is not None:
            label = np.asarray(self.labeller.predict(out), dtype=np.float64)
            if self.space is not None:  # recorded as executed: absolute targets
                q_obs = np.asarray(obs.proprio[: self.robot.n_joints], dtype=np.float64)
                label = self.space.executed(label, q_obs, self.action_hz)
            self.labels[obs.step] = label[0].copy()
        return self.expert.predict(out)

    def close(self) -> None:
        self.inputs.close()


def collection_config(config: Config) -> Config:
    """``config`` with the settings that make recorded pairs clean (see the module docstring).

    The policy runs on a thread (``planner.mode = "thread"``): the rendered images must come
    back to this process to be written, and on the SimClock nothing here is real-time.
    """
    return dataclasses.replace(
        config,
        ensemble=dataclasses.replace(config.ensemble, kind="none"),
        latency=dataclasses.replace(config.latency, model="constant", constant_s=0.0),
        lateness=dataclasses.replace(config.lateness, model="none"),
        planner=dataclasses.replace(config.planner, trigger="idle", mode="thread"),
        run=dataclasses.replace(config.run, clock="sim"),
    )


@dataclass
class CollectStats:
    """``kept`` episodes written, ``failed`` ones dropped, ``steps`` written; ``stopped_by``:
    the signal that ended the series ("" when it ran to the end; the episode it interrupted
    is neither kept nor counted as failed)."""

    kept: int = 0
    failed: int = 0
    steps: int = 0
    stopped_by: str = ""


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
    stop: StopRequest | None = None,
) -> CollectStats:
    """Record ``episodes`` successful expert episodes (seeds ``seed0``, ``seed0 + seed_step``,
    ..., skipping failures) into the dataset directory ``out``. ``image_size`` is (height,
    width) of the policy camera (and of the wrist camera with ``wrist``); ``motion``: the
    expert's motion parameters (default ExpertConfig()). ``stop``: a signal ends the series;
    the episodes written so far stay a consistent, loadable dataset."""
    cfg = collection_config(config)
    height, width = image_size
    stats = CollectStats()
    info = {
        "simulator": "mujoco",
        "robot": robot.name,
        "task": task.name,
        "camera": camera,
        "wrist_camera": wrist,
        "expert": "ScriptedExpert",
        "chunk": chunk,
        "expert_square_up": (motion or ExpertConfig()).square_up,
        "noise": dataclasses.asdict(noise) if noise else None,
        "labels": "clean expert on the observed state (DART)" if noise else "executed actions",
        "settings": "latency 0, idle trigger, ensemble none (see vote_ctrl/sim/collect.py)",
    }
    if not SceneVariation(config.scene).is_identity:  # what the images were rendered under
        info["scene"] = dataclasses.asdict(config.scene)
    space = ActionSpace.from_config(config.policy, robot)
    if space.joint:  # recorded as executed: absolute joint targets, gripper open fraction
        info["action_space"] = "joint_position"
        info["labels_space"] = f"absolute joint targets (the expert answered in {space.kind})"
    elif space.pose:  # as executed: [x, y, z, r6, g], whatever rotation the expert wrote
        info["action_space"] = "ee_pose"
        info["rotation"] = "rot6d"
        info["labels_space"] = (
            f"absolute TCP poses, 6D rotation (the expert wrote {space.rotation})"
        )
    seed = seed0
    with DatasetWriter(
        out,
        image_size=(height, width),
        proprio_dim=robot.n_joints + 1,
        control_hz=cfg.control.action_hz,
        info=info,
        overwrite=overwrite,
        wrist_image_size=(height, width) if wrist else None,
        action_dim=space.executed_dim(robot.n_joints),
    ) as writer:
        host = RecordingHost(
            robot,
            scene,
            task,
            image_size=image_size,
            camera=camera,
            wrist=wrist,
            chunk=chunk,
            noise=noise,
            motion=motion,
            variation=SceneVariation(config.scene),
            space=space,
            action_hz=cfg.control.action_hz,
        )
        inference = ThreadInference(host).start()
        try:
            while stats.kept < episodes:
                if stop is not None and stop.requested:
                    stats.stopped_by = str(stop.reason)
                    break
                ep = run_episode(cfg, robot, scene, task, inference, seed, stop=stop)
                if ep.run.loop.interrupted:  # neither kept nor a failure: the series ends
                    stats.stopped_by = ep.run.loop.stopped_by
                    break
                _write(writer, host, ep, task, seed, stats, dart=noise is not None, wrist=wrist)
                seed += seed_step
                if progress is not None:
                    progress((seed - seed0) // seed_step, stats)
                if stats.failed > 10 + episodes:
                    break
        finally:
            inference.close()
    return stats


def _write(
    writer: DatasetWriter,
    host: RecordingHost,
    ep: EpisodeResult,
    task: TaskSpec,
    seed: int,
    stats: CollectStats,
    *,
    dart: bool,
    wrist: bool,
) -> None:
    """Add a successful episode's recorded steps to the dataset (else count a failure)."""
    actions = ep.run.loop.action
    steps = actions["step"]
    rows = [
        i
        for i in range(len(steps))
        if actions["committee"][i] > 0 and int(steps[i]) in host.by_step
    ]
    if not (ep.success and rows):
        stats.failed += 1
        return
    at = [int(steps[i]) for i in rows]
    images = np.stack([host.by_step[k][0] for k in at])
    proprio = np.stack([host.by_step[k][1] for k in at])
    labels = np.stack([host.labels[k] for k in at]) if dart else actions["action"][rows]
    extras = {
        "target": np.stack([host.targets[k] for k in at]),
        "cubes": np.stack([host.cubes[k] for k in at]),
    }
    if host.has_bowl:
        extras["bowl"] = np.stack([host.bowl[k] for k in at])
    wrist_images = np.stack([host.wrist[k] for k in at]) if wrist else None
    writer.add_episode(
        images,
        proprio,
        labels,
        instruction=ep.episode.instruction,
        task=task.name,
        seed=seed,
        success=True,
        extras=extras,
        wrist_images=wrist_images,
    )
    stats.kept += 1
    stats.steps += len(rows)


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


def collect_job(
    job: CollectJob,
    out: Path,
    *,
    overwrite: bool = False,
    progress: Callable[[int, CollectStats], None] | None = None,
    stop: StopRequest | None = None,
) -> CollectStats:
    """:func:`collect` of ``job`` in this process (robot, task and scene loaded by name)."""
    from vote_ctrl.robot.model import load_robot
    from vote_ctrl.sim.scene import build_scene
    from vote_ctrl.sim.tasks import load_task

    robot = load_robot(job.robot)
    task = varied_task(load_task(job.task), job.config.scene)
    scene = build_scene(robot, task, variation=SceneVariation(job.config.scene))
    return collect(
        job.config,
        robot,
        scene,
        task,
        out,
        episodes=job.episodes,
        seed0=job.seed0,
        image_size=job.image_size,
        chunk=job.chunk,
        noise=job.noise,
        motion=job.motion,
        overwrite=overwrite,
        progress=progress,
        camera=job.camera,
        wrist=job.wrist,
        seed_step=job.seed_step,
        stop=stop,
    )


def _worker(job: CollectJob, shard: str, index: int, report: Any) -> None:
    """Worker process: collect ``job`` into ``shard``, reporting ``(index, kept, failed,
    steps)`` after every episode and ``(index, "done"|"interrupted"|"error", message)`` at the
    end. It leaves the terminal's process group (a Ctrl-C reaches the parent only, which
    forwards one SIGTERM) and stops its series on that signal like the parent would."""
    os.setpgrp()
    try:

        def progress(_tried: int, st: CollectStats) -> None:
            report.put((index, st.kept, st.failed, st.steps))

        with stop_signals() as stop:
            st = collect_job(job, Path(shard), overwrite=True, progress=progress, stop=stop)
        report.put((index, "interrupted" if st.stopped_by else "done", st.stopped_by))
    except BaseException as exc:  # reported to the parent, which raises
        report.put((index, "error", f"{type(exc).__name__}: {exc}"))


def merge_shards(out: Path, shards: list[Path], *, overwrite: bool = False) -> int:
    """Move the episodes of ``shards`` into the dataset ``out`` in seed order; returns the
    number of episodes. Shard directories are removed once emptied."""
    sources = [DemoDataset(p) for p in shards]
    first = sources[0].meta
    entries = sorted(((e.seed, d, e) for d in sources for e in d.meta.episodes), key=lambda x: x[0])
    with DatasetWriter(
        out,
        image_size=first.image_size,
        proprio_dim=first.proprio_dim,
        control_hz=first.control_hz,
        info=first.info,
        overwrite=overwrite,
        wrist_image_size=first.wrist_image_size,
        action_dim=first.action_dim,
    ) as writer:
        for _, d, e in entries:
            writer.adopt_episode(d.root / e.file, e)
    for p in shards:
        shutil.rmtree(p)
    return len(entries)


def collect_parallel(
    job: CollectJob,
    out: Path,
    *,
    workers: int,
    overwrite: bool = False,
    progress: Callable[[int, CollectStats], None] | None = None,
    stop: StopRequest | None = None,
) -> CollectStats:
    """``collect`` in ``workers`` processes (see the module docstring), merged into ``out``;
    ``workers = 1`` collects straight into ``out`` in this process. On a stop request every
    worker is sent SIGTERM, ends its series, and what they wrote is merged."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers == 1:
        return collect_job(job, out, overwrite=overwrite, progress=progress, stop=stop)
    if out.exists() and not overwrite and any(out.iterdir()):  # shards of a failed run too
        raise VoteCtrlError(f"{out}: directory exists and is not empty (pass --overwrite)")
    out.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")  # MuJoCo/GL state must not be forked
    report = ctx.Queue()
    shards = [out / f".shard_{i}" for i in range(workers)]
    per = [
        job.episodes // workers + (1 if i < job.episodes % workers else 0) for i in range(workers)
    ]
    procs = []
    for i in range(workers):
        part = dataclasses.replace(
            job, episodes=per[i], seed0=job.seed0 + i, seed_step=job.seed_step * workers
        )
        proc = ctx.Process(target=_worker, args=(part, str(shards[i]), i, report), daemon=True)
        proc.start()
        procs.append(proc)
    state = [CollectStats() for _ in range(workers)]
    errors: list[str] = []
    finished = 0
    forwarded = False
    stopped_by = ""
    while finished < workers:
        if stop is not None and stop.requested and not forwarded:
            forwarded, stopped_by = True, str(stop.reason)
            for p in procs:
                if p.is_alive() and p.pid is not None:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(p.pid, signal.SIGTERM)
        try:
            msg = report.get(timeout=0.5)
        except queue.Empty:
            dead = [i for i, p in enumerate(procs) if not p.is_alive() and p.exitcode != 0]
            if dead:
                errors += [f"worker {i} exited with code {procs[i].exitcode}" for i in dead]
                break
            continue
        i = msg[0]
        if msg[1] in ("done", "interrupted"):
            finished += 1
            if msg[1] == "interrupted":
                stopped_by = stopped_by or msg[2]
        elif msg[1] == "error":
            errors.append(f"worker {i}: {msg[2]}")
            finished += 1
        else:
            state[i] = CollectStats(kept=msg[1], failed=msg[2], steps=msg[3])
            if progress is not None:
                total = CollectStats(
                    sum(s.kept for s in state),
                    sum(s.failed for s in state),
                    sum(s.steps for s in state),
                )
                progress(total.kept + total.failed, total)
    for p in procs:
        p.join(timeout=10.0)
    if errors:
        raise VoteCtrlError(
            "collect: " + "; ".join(errors) + f" (recorded shards kept in "
            f"{', '.join(str(p) for p in shards)})"
        )
    merge_shards(out, shards, overwrite=True)
    return CollectStats(
        sum(s.kept for s in state),
        sum(s.failed for s in state),
        sum(s.steps for s in state),
        stopped_by,
    )
