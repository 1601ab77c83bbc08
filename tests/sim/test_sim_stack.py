"""The whole stack on MuJoCo: planner -> voting -> EE -> IK -> Ruckig -> safety filter -> MuJoCo.

Real libraries throughout (MuJoCo physics and rendering, Pinocchio, mink, Ruckig, OSQP).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest
from cli_runner import run_cli

from vote_ctrl.config import Config, load_config
from vote_ctrl.policy.base import Observation
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.runlog import read_arrays
from vote_ctrl.runtime.inference import start_inference
from vote_ctrl.sim.expert import ScriptedExpert, expert_noise
from vote_ctrl.sim.host import SimPolicyHost, host_spec
from vote_ctrl.sim.scene import SimScene, build_scene
from vote_ctrl.sim.session import EpisodeResult, run_episode
from vote_ctrl.sim.tasks import TaskSpec, load_task


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture(scope="module")
def worlds(robot: Robot) -> dict[str, tuple[TaskSpec, SimScene]]:
    out = {}
    for name in ("pick_cube", "put_in_bowl"):
        task = load_task(name)
        out[name] = (task, build_scene(robot, task))
    return out


def config(task: str, *overrides: str) -> Config:
    return load_config(robot="widowx", task=task, overrides=list(overrides)).config


def episode(
    robot: Robot,
    worlds,
    task_name: str,
    seed: int,
    *overrides: str,  # type: ignore[no-untyped-def]
    policy=None,
    chunk: int = 8,
    mode: str = "thread",
    **kw,
) -> EpisodeResult:  # type: ignore[no-untyped-def]
    """One episode through the whole stack; the scripted expert (or ``policy``, an object of
    this process: thread mode) runs as sim and eval run it."""
    task, scene = worlds[task_name]
    cfg = config(task_name, f"planner.mode={mode}", *overrides)
    if policy is None:
        host = host_spec(robot=robot.name, task=task.name, chunk=chunk)
    else:
        host = SimPolicyHost(build_scene(robot, task), task, policy)
    inference = start_inference(cfg, host)
    try:
        return run_episode(cfg, robot, scene, task, inference, seed, **kw)
    finally:
        inference.close()


def assert_never_stale(ep: EpisodeResult) -> None:
    """Every executed step used only chunks that were ready at that tick."""
    rec = ep.run.loop.action
    ready = {r.request_id: r.t_ready_s for r in ep.run.chunks}
    for i in np.flatnonzero(rec["committee"] > 0):
        t = rec["t_start_s"][i]
        assert ready[int(rec["newest_chunk"][i])] <= t
        assert ready[int(rec["oldest_chunk"][i])] <= t


@pytest.mark.parametrize(
    ("task_name", "seed"),
    [("pick_cube", 0), ("pick_cube", 1), ("pick_cube", 2), ("put_in_bowl", 0), ("put_in_bowl", 1)],
)
def test_expert_succeeds_through_the_whole_stack(
    robot: Robot,
    worlds,
    task_name: str,  # type: ignore[no-untyped-def]
    seed: int,
) -> None:
    ep = episode(robot, worlds, task_name, seed)
    s = ep.summary()
    assert ep.success, s
    assert s["deadline_misses"] == 0 and s["faults"] == [] and s["policy_errors"] == 0
    assert ep.rested  # the episode ends with the arm brought to rest
    assert_never_stale(ep)
    # The servo path really ran: one command per servo tick, all within the joint limits.
    q = ep.servo_stage["q_cmd_rad"]
    assert len(q) >= len(ep.run.loop.servo)
    assert np.all(q >= robot.lower_rad - 1e-9) and np.all(q <= robot.upper_rad + 1e-9)


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_a_sim_clock_run_is_bit_for_bit_repeatable(robot: Robot, worlds, mode: str) -> None:  # type: ignore[no-untyped-def]
    a = episode(
        robot,
        worlds,
        "pick_cube",
        5,
        "latency.model=lognormal",
        "latency.median_s=0.2",
        "lateness.model=normal",
        "lateness.std_s=0.001",
        mode=mode,
    )
    b = episode(
        robot,
        worlds,
        "pick_cube",
        5,
        "latency.model=lognormal",
        "latency.median_s=0.2",
        "lateness.model=normal",
        "lateness.std_s=0.001",
        mode=mode,
    )
    for name in ("t_start_s", "step", "committee", "action", "newest_chunk"):
        np.testing.assert_array_equal(a.run.loop.action[name], b.run.loop.action[name], name)
    for name in ("q_cmd_rad", "q_measured_rad", "qd_cmd_rad_s", "filter_delta_rad_s"):
        np.testing.assert_array_equal(a.servo_stage[name], b.servo_stage[name], name)
    assert a.success == b.success and a.steps == b.steps


@pytest.mark.slow
def test_thread_and_process_runs_are_the_same_run(robot: Robot, worlds) -> None:  # type: ignore[no-untyped-def]
    # Under the SimClock the planner computes each request in order whatever runs it, so the
    # whole episode (noisy expert: its seeded noise stream lives where the policy runs) is
    # identical in both modes.
    noisy = (
        "sim.noise_translation_m=0.004",
        "sim.noise_rotation_rad=0.02",
        "sim.wrong_mode_prob=0.2",
    )
    runs = []
    for mode in ("thread", "process"):
        task, scene = worlds["pick_cube"]
        cfg = config("pick_cube", f"planner.mode={mode}", *noisy)
        host = host_spec(robot=robot.name, task=task.name, chunk=8, noise=expert_noise(cfg))
        inference = start_inference(cfg, host)
        try:
            runs.append(run_episode(cfg, robot, scene, task, inference, 9))
        finally:
            inference.close()
    a, b = runs
    assert a.run.inference["mode"] == "thread" and b.run.inference["mode"] == "process"
    for name in ("step", "committee", "action", "newest_chunk"):
        np.testing.assert_array_equal(a.run.loop.action[name], b.run.loop.action[name], name)
    for name in ("q_cmd_rad", "q_measured_rad"):
        np.testing.assert_array_equal(a.servo_stage[name], b.servo_stage[name], name)
    assert a.steps == b.steps and a.success == b.success


def test_300_ms_latency_chunk_16_succeeds_and_executes_nothing_stale(robot: Robot, worlds) -> None:  # type: ignore[no-untyped-def]
    for seed in (0, 3):
        ep = episode(
            robot,
            worlds,
            "pick_cube",
            seed,
            "latency.model=constant",
            "latency.constant_s=0.3",
            chunk=16,
        )
        s = ep.summary()
        assert ep.success, s
        assert s["latency_p50_ms"] == pytest.approx(300.0)
        # 300 ms at 5 Hz = 1.5 steps: the first two actions of every chunk are past on arrival
        # (but the primed one, ready at tick 0, and the last, perhaps still pending).
        assert s["stale_dropped"] >= 2 * (s["chunks"] - 2)
        assert ep.run.chunks[0].primed and ep.run.loop.action["committee"][0] > 0
        assert_never_stale(ep)


class HostilePolicy:
    """Drives down into the table, out of the box, and jumps around (within the action range)."""

    def __init__(self, seed: int, chunk_size: int = 8) -> None:
        self.chunk_size = chunk_size
        self.rng = np.random.default_rng(seed)
        self.calls = 0

    def predict(self, obs: Observation) -> np.ndarray:
        self.calls += 1
        mode = self.calls % 4
        a = np.zeros((self.chunk_size, 7))
        if mode == 0:  # straight down into the table
            a[:, 2] = -0.05
        elif mode == 1:  # out of the box, forward and sideways, rolling the wrist
            a[:, 0], a[:, 1], a[:, 3] = 0.05, -0.05, 0.25
        elif mode == 2:  # random jumps over the whole action range
            a[:, :3] = self.rng.uniform(-0.9, 0.9, (self.chunk_size, 3))
            a[:, 3:6] = self.rng.uniform(-3.0, 3.0, (self.chunk_size, 3))
        else:  # down and back toward the base
            a[:, 0], a[:, 2], a[:, 4] = -0.05, -0.05, -0.25
        a[:, 6] = self.rng.integers(0, 2, self.chunk_size)
        return a

    def reset(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.calls = 0


@pytest.mark.parametrize("seed", [0, 1])
def test_a_hostile_policy_cannot_leave_the_box_or_go_below_the_table(
    robot: Robot,
    worlds,  # type: ignore[no-untyped-def]
    seed: int,
) -> None:
    ep = episode(
        robot,
        worlds,
        "pick_cube",
        seed,
        "ensemble.kind=none",
        policy=HostilePolicy(seed),
        max_steps=60,
    )
    assert ep.run.planner.chunks > 20
    box = robot.workspace.tcp
    table_z = robot.workspace.table_z_m
    kin = robot.new_kinematics()
    worst_out, lowest = 0.0, np.inf
    for key in ("q_cmd_rad", "q_measured_rad"):
        for q in ep.servo_stage[key][::5]:
            p = kin.tcp_pose(q)[:3, 3]
            worst_out = max(worst_out, float(np.max(box.lo_m - p)), float(np.max(p - box.hi_m)))
            lowest = min(lowest, float(p[2]))
    # Commanded and measured TCP stay inside the box and above the table (the filter's 6 mm
    # margin in robot.toml absorbs the arm's tracking lag behind the command).
    assert worst_out <= 0.0, worst_out
    assert lowest > table_z
    assert ep.servo_counters.interventions > 0  # the filter was doing the work


def test_wall_clock_episode_runs_in_real_time(robot: Robot, worlds) -> None:  # type: ignore[no-untyped-def]
    t = time.monotonic()
    ep = episode(robot, worlds, "pick_cube", 0, "run.clock=wall", max_steps=10)
    elapsed = time.monotonic() - t
    loop = ep.run.loop
    # Load-independent properties only (timing quality is `vote-ctrl bench loop`'s job): ten
    # action ticks at 5 Hz take at least 1.8 s of real time, each starts at or after its
    # deadline on the grid, and the servo ticks lie on the 500 Hz grid, never more of them
    # than it has.
    act, servo = loop.action, loop.servo
    assert len(act) == 10 and elapsed >= 1.8
    due = act["step"] - act["missed"]  # a tick woken late runs its wake-up's step
    np.testing.assert_allclose(act["t_deadline_s"] - loop.t0_s, due / 5.0, atol=1e-9)
    assert (act["t_start_s"] >= act["t_deadline_s"]).all()
    ticks = (servo["t_deadline_s"] - loop.t0_s) * 500.0
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)
    assert 0 < len(servo) <= 500 * 1.8 + 2
    assert ep.run.realtime is not None


class DyingPolicy:
    """The scripted expert until call ``die_at``, then an exception on every call."""

    def __init__(self, inner: ScriptedExpert, die_at: int) -> None:
        self.inner = inner
        self.chunk_size = inner.chunk_size
        self.die_at = die_at
        self.calls = 0

    def predict(self, obs: Observation) -> np.ndarray:
        self.calls += 1
        if self.calls >= self.die_at:
            raise RuntimeError("CUDA error: device lost (simulated)")
        return self.inner.predict(obs)

    def reset(self, seed: int = 0) -> None:
        self.inner.reset(seed)


def test_a_policy_that_raises_leaves_the_arm_held_and_the_run_recorded(  # type: ignore[no-untyped-def]
    robot: Robot, worlds, tmp_path: Path
) -> None:
    task, _ = worlds["pick_cube"]
    pol = DyingPolicy(ScriptedExpert.from_robot(task, robot, seed=0), die_at=6)
    ep = episode(robot, worlds, "pick_cube", 0, "watchdog.stale_timeout_s=1.0", policy=pol)
    s = ep.summary()
    assert not ep.success and s["policy_errors"] > 0
    assert ep.run.loop.stopped_by == "fault:stale_policy"
    assert ep.rested
    # Held still: after the last covered step the commanded velocity decays to zero and the
    # joints stay put.
    qd = ep.servo_stage["qd_cmd_rad_s"]
    assert np.abs(qd[-50:]).max() < 1e-3
    q = ep.servo_stage["q_measured_rad"]
    assert np.abs(q[-1] - q[-50]).max() < 2e-3
    path = ep.write(tmp_path, 0, config("pick_cube"))
    ticks = read_arrays(path / "ticks.npz")
    assert ticks["loop_held"].sum() == s["held_steps"] > 0
    summary = json.loads((path / "summary.json").read_text())
    assert summary["policy_errors"] == s["policy_errors"]
    assert "stale_policy" in summary["faults"][0]
    assert (path / "chunks.csv").read_text().count("RuntimeError") >= 1


@pytest.mark.slow
def test_sim_command_json_video_and_report(tmp_path: Path) -> None:
    p = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--episodes",
        "1",
        "--json",
        "--video",
        "ep.mp4",
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    for key in (
        "episodes",
        "success_rate",
        "deadline_misses",
        "safety_interventions",
        "stale_dropped",
        "latency_p99_ms",
        "run_dir",
    ):
        assert key in res
    assert res["episodes"] == 1 and res["success_rate"] == 1.0
    assert (tmp_path / "ep.mp4").stat().st_size > 10_000
    run_dir = tmp_path / res["run_dir"]
    assert (run_dir / "config.toml").is_file() and (run_dir / "summary.json").is_file()
    r = run_cli("report", str(run_dir), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for name in ("period_hist", "joints", "chunks", "committee", "safety"):
        assert (run_dir / "episode_000" / f"{name}.png").stat().st_size > 5_000


@pytest.mark.slow
def test_eval_saves_a_table_for_the_same_seeds(tmp_path: Path) -> None:
    p = run_cli(
        "eval",
        "--robot",
        "widowx",
        "--task",
        "pick_cube",
        "--policy",
        "scripted",
        "--ensembles",
        "none,vote",
        "--episodes",
        "2",
        "--noise",
        "wrong_mode:0.2",
        "--json",
        "--quiet",
        "--out",
        "tab",
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    table = json.loads(p.stdout.strip().splitlines()[-1])
    assert table["ensembles"] == ["none", "vote"] and table["seeds"] == [0, 1]
    assert set(table["rows"][0]["success"]) == {"none", "vote"}
    md = (tmp_path / "tab" / "table.md").read_text()
    assert "| policy | none | vote |" in md


def test_sim_rejects_a_bad_policy_path(tmp_path: Path) -> None:
    p = run_cli("sim", "--robot", "widowx", "--policy", "no/such/ckpt", cwd=tmp_path)
    assert p.returncode == 2 and "no/such/ckpt" in p.stderr and "Traceback" not in p.stderr


def collected(tmp_path: Path, *args: str):  # type: ignore[no-untyped-def]
    """`vote-ctrl collect --robot widowx ARGS` at 32x32 into tmp_path/demos, loaded."""
    from vote_ctrl.policy.vote.data import DemoDataset

    p = run_cli(
        "collect",
        "--robot",
        "widowx",
        *args,
        "--out",
        "demos",
        "--image-size",
        "32",
        "32",
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    return DemoDataset(tmp_path / "demos")


def test_collect_writes_a_dataset(tmp_path: Path) -> None:
    ds = collected(tmp_path, "--episodes", "2")
    assert len(ds.meta.episodes) == 2
    ep = ds.episode(0)
    assert ep.images.shape[1:] == (32, 32, 3) and ep.images.dtype == np.uint8
    assert ep.actions.shape == (ep.images.shape[0], 7) and ep.proprio.shape[1] == 7
    assert dataclasses.is_dataclass(ds.meta)
    # the privileged auxiliary target: far from the cube at the start, holding it at the end
    tgt = ep.extras["target"]
    assert tgt.shape == (ep.length, 4) and np.isfinite(tgt).all()
    assert np.abs(tgt[:, 3]).max() <= np.pi / 4 + 1e-9
    assert np.linalg.norm(tgt[0, :3]) > 0.05
    assert np.linalg.norm(tgt[-1, :2]) < 0.015 and abs(tgt[-1, 2]) < 0.03
    cubes = ep.extras["cubes"].reshape(ep.length, 3, 3)  # red, green, blue centres
    colour = ["red", "green", "blue"].index(ep.instruction.split()[-2])
    from vote_ctrl.robot.model import load_robot

    robot = load_robot("widowx")
    tcp = np.array([robot.tcp_pose(q[:6])[:3, 3] for q in ep.proprio])
    np.testing.assert_allclose(cubes[:, colour] - tcp, tgt[:, :3], atol=1e-6)
    assert np.all(np.abs(cubes[0, :, 2] - 0.015) < 1e-3)  # resting on the table at the start
    assert "bowl" not in ep.extras  # pick_cube has no bowl


def test_collect_records_where_the_bowl_is(tmp_path: Path) -> None:
    """put_in_bowl episodes carry extra_bowl: the bowl's base centre minus the TCP (m), the
    carry's goal, for the auxiliary probe; it agrees with the drawn episode and the joints."""
    from vote_ctrl.robot.model import load_robot
    from vote_ctrl.sim.scene import task_for_robot
    from vote_ctrl.sim.tasks import load_task, sample_episode

    ep = collected(tmp_path, "--task", "put_in_bowl", "--episodes", "1", "--seed", "3").episode(0)
    bowl = ep.extras["bowl"]
    assert bowl.shape == (ep.length, 3) and np.isfinite(bowl).all()
    robot = load_robot("widowx")
    drawn = sample_episode(task_for_robot(load_task("put_in_bowl"), robot), ep.seed)
    centre = np.asarray(drawn.pose("bowl").pos_m)
    tcp = np.array([robot.tcp_pose(q[:6])[:3, 3] for q in ep.proprio])
    np.testing.assert_allclose(tcp + bowl, np.broadcast_to(centre, tcp.shape), atol=1e-6)
    # the carry ends over the bowl: the TCP is within the bowl's inner radius of its axis
    assert np.linalg.norm(bowl[0, :2]) > 0.05
    assert np.linalg.norm(bowl[-1, :2]) < drawn.task.bowl.inner_radius_m


def test_parallel_collect_reports_a_failing_worker_and_keeps_its_shards(tmp_path: Path) -> None:
    from vote_ctrl.errors import VoteCtrlError
    from vote_ctrl.sim.collect import CollectJob, collect_parallel

    cfg = load_config(
        robot="widowx", task="pick_cube", preset=None, config_file=None, overrides=[]
    ).config
    job = CollectJob(
        config=cfg,
        robot="widowx",
        task="pick_cube",
        episodes=2,
        seed0=0,
        seed_step=1,
        image_size=(16, 16),
        chunk=8,
        noise=None,
        motion=None,
        camera="no_such_camera",
        wrist=False,
    )
    out = tmp_path / "demos"
    with pytest.raises(VoteCtrlError, match=r"worker 0: .*no_such_camera.*shards kept in"):
        collect_parallel(job, out, workers=2)
    assert sorted(p.name for p in out.iterdir()) == [".shard_0", ".shard_1"]
    with pytest.raises(VoteCtrlError, match="not empty"):  # a rerun keeps the shards
        collect_parallel(dataclasses.replace(job, camera="policy"), out, workers=2)
    (out / "episode_00000.npz").write_bytes(b"recorded earlier")
    with pytest.raises(VoteCtrlError, match="not empty"):
        collect_parallel(dataclasses.replace(job, camera="policy"), out, workers=2)
    assert (out / "episode_00000.npz").read_bytes() == b"recorded earlier"
