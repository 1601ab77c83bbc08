"""The simulation commands behind the CLI: ``sim``, ``eval`` and ``collect``.

The CLI parses arguments; these functions build the objects from the resolved configuration,
run them, print progress and tables, and leave a run directory (DESIGN.md section 7).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.config import DEFAULT_ROBOT, DEFAULT_TASK, DEFAULTS, Config, ResolvedConfig
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.paths import check_output_dir
from vote_ctrl.policy.remote.client import RemoteError, is_remote, parse_endpoint
from vote_ctrl.policy.vote.meta import read_policy_info
from vote_ctrl.progress import TextProgressBar
from vote_ctrl.resources import robot_dir
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.runlog import RunLog
from vote_ctrl.runtime.host import HostSpec
from vote_ctrl.runtime.inference import Inference, PolicyStartError, start_inference
from vote_ctrl.runtime.signals import StopRequest, exit_code, stop_signals
from vote_ctrl.sim.expert import ExpertConfig, ExpertNoise
from vote_ctrl.sim.host import host_spec
from vote_ctrl.sim.render import check_image_size
from vote_ctrl.sim.scene import SimScene, build_scene
from vote_ctrl.sim.session import EpisodeResult, chunk_latencies_s, run_episode, write_episode
from vote_ctrl.sim.tasks import TaskSpec, load_task
from vote_ctrl.sim.variation import SceneVariation, varied_task


class PolicyChoiceError(VoteCtrlError):
    """``--policy`` names nothing usable."""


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
    camera: str = "policy"
    """The scene camera the policy sees."""
    wrist_size: tuple[int, int] | None = None
    """(height, width) of the wrist image the policy also sees; None: no wrist view."""
    host: HostSpec | None = None
    """How the policy side is built (in the worker, or on the planner thread)."""
    chunk_size: int = 0
    """Actions per chunk of the policy (0: a server's, known once connected)."""
    resolved: ResolvedConfig | None = None
    """The configuration that runs, with where each value came from (what the record keeps)."""


def default_checkpoint(robot: str, task: str) -> Path | None:
    """The checkpoint shipped for ``robot`` and ``task`` (robots/<robot>/policies/<task>/)."""
    path = robot_dir(robot) / "policies" / task
    return path if (path / "config.json").is_file() else None


def resolve_policy(config: Config) -> str:
    """``scripted``, a server (``ws://...``, ``http://...``: checked, not yet connected) or a
    checkpoint directory, from ``sim.policy``."""
    choice = config.sim.policy
    if is_remote(choice):
        try:
            return parse_endpoint(choice).url
        except RemoteError as exc:
            raise PolicyChoiceError(str(exc)) from None
    if choice == "default":
        ckpt = default_checkpoint(config.run.robot, config.run.task or DEFAULT_TASK)
        return str(ckpt) if ckpt is not None else "scripted"
    if choice == "scripted":
        return "scripted"
    path = Path(choice)
    if not path.is_dir():
        raise PolicyChoiceError(
            f"--policy {choice!r}: expected 'scripted', 'default', a checkpoint directory or a "
            "server (ws://HOST:PORT for openpi, http://HOST:PORT/act for OpenVLA)"
        )
    return str(path)


def expert_noise(config: Config) -> ExpertNoise | None:
    s = config.sim
    if s.noise_translation_m == 0 and s.noise_rotation_rad == 0 and s.wrong_mode_prob == 0:
        return None
    return ExpertNoise(
        translation_sigma_m=s.noise_translation_m,
        rotation_sigma_rad=s.noise_rotation_rad,
        wrong_mode_prob=s.wrong_mode_prob,
    )


def expert_config(config: Config) -> ExpertConfig:
    """The scripted expert's motion parameters from ``[sim]``."""
    return ExpertConfig(square_up=config.sim.expert_square_up)


def _given(resolved: ResolvedConfig, key: str) -> str | None:
    """Where ``key`` was set (``--chunk``, a file), or None when it is the default."""
    origin = resolved.origin.get(key, DEFAULTS)
    return None if origin == DEFAULTS else origin


def in_effect(resolved: ResolvedConfig, values: dict[str, Any], why: str) -> ResolvedConfig:
    """``resolved`` with ``values`` (dotted keys) replacing what was asked: a key the user set
    to something else gets a warning naming where it was set, and the record says ``why``
    (``config.toml`` in the run directory is the configuration that ran)."""
    config, origin = resolved.config, dict(resolved.origin)
    for key, value in values.items():
        section, name = key.split(".")
        asked = getattr(getattr(config, section), name)
        if asked == value:
            continue
        where = _given(resolved, key)
        if where is not None:
            print(
                f"vote-ctrl: warning: {key} = {asked!r} (from {where}) does not apply: {why} "
                f"gives {value!r}, which is what runs and is recorded",
                file=sys.stderr,
            )
        part = dataclasses.replace(getattr(config, section), **{name: value})
        config = dataclasses.replace(config, **{section: part})
        origin[key] = why
    return dataclasses.replace(resolved, config=config, origin=origin)


def check_latency(resolved: ResolvedConfig, chunk: int | None) -> None:
    """The simulated policy latency (``--latency-ms``, ``[latency]``) applies to the simulated
    clock only: set on the wall clock it is refused (the latency there is the real one). A
    latency that outlives every chunk's horizon is warned about: no action could execute."""
    config = resolved.config
    keys = [f"latency.{f.name}" for f in dataclasses.fields(config.latency) if f.name != "model"]
    keys.append("latency.model")  # named last: a value is the clearer culprit
    given = [(k, w) for k in keys if (w := _given(resolved, k)) is not None]
    if config.run.clock == "wall" and given:
        key, where = given[0]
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
    image_size: tuple[int, int] | None = None
    wrist_size: tuple[int, int] | None = None
    camera = config.sim.camera
    chunk: int | None = config.sim.chunk
    if is_remote(policy_name):
        chunk = None  # sizes and chunk size: the server's metadata, read where the policy runs
    elif policy_name != "scripted":
        info = read_policy_info(policy_name)
        image_size = info.image_size
        wrist_size = info.wrist_size
        camera = info.camera or camera  # the camera the checkpoint was trained on wins
        chunk = info.chunk_size
        resolved = in_effect(
            resolved,
            {
                "sim.chunk": info.chunk_size,
                "sim.camera": camera,
                "sim.image_width": image_size[1],
                "sim.image_height": image_size[0],
            },
            f"the checkpoint {Path(policy_name).name}",
        )
        config = resolved.config
    check_latency(resolved, chunk)
    try:
        scene.camera_id(camera)
    except ValueError as exc:
        raise VoteCtrlError(f"sim.camera: {exc}") from None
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
        chunk=config.sim.chunk,
        expert=expert_config(config),
        noise=expert_noise(config),
        remote=config.remote if is_remote(policy_name) else None,
        scene_variation=None if variation.is_identity else config.scene,
    )
    return SimSetup(
        config,
        robot,
        task,
        scene,
        policy_name,
        image_size,
        camera,
        wrist_size,
        host,
        chunk or 0,
        resolved,
    )


# -- tables ------------------------------------------------------------------------------------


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
        lines.append("  ".join(f"{_fmt(r.get(key)):>11}" for key, _ in EPISODE_COLUMNS))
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


def summarize(rows: list[dict[str, Any]], results: list[EpisodeResult]) -> dict[str, Any]:
    """The run's totals. An interrupted episode (a signal) is neither a success nor a failure:
    ``success_rate`` is over the episodes that ran to their end."""
    lat = (
        np.concatenate([chunk_latencies_s(ep.run.chunks) for ep in results])
        if results
        else (np.zeros(0))
    )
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
        "latency_p50_ms": round(float(np.quantile(lat, 0.5)) * 1e3, 3) if lat.size else None,
        "latency_p99_ms": round(float(np.quantile(lat, 0.99)) * 1e3, 3) if lat.size else None,
    }


# -- sim ---------------------------------------------------------------------------------------


def run_episodes(
    s: SimSetup,
    seeds: list[int],
    inference: Inference,
    *,
    run_dir: Path | None,
    stop: StopRequest | None = None,
    video_fps: float | None = None,
    label: str = "episodes",
    quiet: bool = False,
) -> tuple[list[EpisodeResult], list[dict[str, Any]]]:
    """Run ``seeds`` one after the other on ``inference``; a stop request (a signal) ends the
    series after the episode it interrupted (that one is recorded as interrupted)."""
    bar = TextProgressBar(len(seeds), label=label, stream=sys.stderr, line_interval_s=0.0)
    results, rows = [], []
    for i, seed in enumerate(seeds):
        if stop is not None and stop.requested:
            break
        ep = run_episode(
            s.config, s.robot, s.scene, s.task, inference, seed, video_fps=video_fps, stop=stop
        )
        results.append(ep)
        row = ep.summary()
        rows.append(row)
        if run_dir is not None:
            write_episode(run_dir, i, ep, s.config)
        if not quiet:
            bar.update(i + 1, success=sum(r["success"] for r in rows if not r["interrupted"]))
        if ep.run.loop.interrupted:
            how = "brought to rest" if ep.rested else "e-stopped"
            print(
                f"\n{ep.run.loop.stopped_by}: the arm was {how}; the episodes so far are recorded",
                file=sys.stderr,
            )
            break
    if not quiet:
        bar.close()
    return results, rows


def one_action_warning(config: Config, chunk_size: int) -> str | None:
    """A policy answering one action per request (OpenVLA's server) predicts the action of the
    observation's own step, which is past once the answer arrives: with ``control.step_offset
    = 0`` every such action would be dropped as stale. The warning, or None."""
    if chunk_size == 1 and config.control.step_offset == 0:
        return (
            "the policy answers one action per request, for the step of its observation: that "
            "step is past when the answer arrives, so every action would be dropped as stale; "
            "set control.step_offset=1 to execute each at the next step"
        )
    return None


@contextlib.contextmanager
def policy_inference(s: SimSetup) -> Iterator[Inference]:
    """The command's inference (worker process or thread, ``planner.mode``), started and
    loaded before any episode; stopped at the end whatever happens."""
    assert s.host is not None
    try:
        inference = start_inference(s.config, s.host)
    except PolicyStartError as exc:
        raise VoteCtrlError(f"the policy could not start: {exc}") from None
    warning = one_action_warning(s.config, inference.chunk_size)
    if warning:
        print(f"vote-ctrl: warning: {warning}", file=sys.stderr)
    try:
        yield inference
    finally:
        inference.close()


@dataclass(frozen=True)
class SimOptions:
    """What ``vote-ctrl sim`` was asked for besides the configuration."""

    video: Path | None = None
    """Write an MP4 of the first episode here."""
    json: bool = False
    """One JSON summary last on stdout (the table goes to stderr)."""
    quiet: bool = False
    """No progress bar."""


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


def sim_command(resolved: ResolvedConfig, args: SimOptions) -> int:
    from vote_ctrl.sim.video import VideoError, check_video_path, write_video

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
        video_fps = cfg.sim.video_fps if args.video else None
        with stop_signals() as stop:
            with policy_inference(s) as inference:
                results, rows = run_episodes(
                    s,
                    seeds,
                    inference,
                    run_dir=log.path,
                    stop=stop,
                    video_fps=video_fps,
                    quiet=args.quiet,
                )
                worker = inference.info()
            summary = summarize(rows, results) | {
                "robot": cfg.run.robot,
                "task": s.task.name,
                "policy": s.policy_name,
                "ensemble": cfg.ensemble.kind,
                "clock": cfg.run.clock,
                "planner": cfg.planner.mode,
                "inference": worker,
                "stopped_by": stop.reason or "completed",
                "interrupted": stop.requested,
                "rested": bool(results[-1].rested) if results else True,
                "wall_s": round(time.perf_counter() - t0, 2),
                "run_dir": str(log.path),
            }
            record = {"units": UNITS, "per_episode": rows}
            log.write_json("summary", summary | record)  # kept whatever the video does
            video_error = None
            if video_path is not None and results and not stop.requested:
                try:
                    summary["video"] = str(write_video(video_path, s, results[0], cfg))
                except VideoError as exc:
                    video_error = str(exc)
                    summary["video_error"] = video_error
                log.write_json("summary", summary | record)
            print(episode_table(rows, cfg), file=out)
            print(_summary_text(summary), file=out)
            if "video" in summary:
                print(f"video: {summary['video']}", file=out)
            if args.json:
                print(json.dumps(summary))
            if video_error is not None:
                print(f"vote-ctrl: error: {video_error} (the run is recorded)", file=sys.stderr)
                return stop.exit_code or 2
        return stop.exit_code or 0


def _summary_text(sm: dict[str, Any]) -> str:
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
    return (
        f"success {sm['success_rate'] * 100:.1f}% of {sm['episodes']}{stopped}; steps to success "
        f"{steps}; {sm['action_ticks']} action ticks ({sm['action_misses']} late), "
        f"{sm['servo_ticks']} servo ticks ({sm['servo_misses']} late); "
        f"{sm['safety_interventions']} safety-filter interventions; {sm['stale_dropped']} "
        f"stale predictions dropped; {sm['chunks']} chunks{rejected}; {lat}\nrun: {sm['run_dir']}"
    )


# -- collect -----------------------------------------------------------------------------------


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
        scene.camera_id(cfg.sim.camera)
    except ValueError as exc:
        raise VoteCtrlError(f"sim.camera: {exc}") from None
    job = CollectJob(
        config=cfg,
        robot=robot.ref,
        task=task.ref,
        episodes=args.episodes,
        seed0=cfg.run.seed,
        seed_step=1,
        image_size=args.image_size,
        chunk=cfg.sim.chunk,
        noise=expert_noise(cfg),
        motion=expert_config(cfg),
        camera=cfg.sim.camera,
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


__all__ = ["collect_command", "sim_command"]
