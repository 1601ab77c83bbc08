"""Every joint action space end to end in simulation: the scripted expert answering in joint
positions, offsets or velocities picks the cube on the CAN arms; hostile joint chunks are
refused and counted and the arm holds inside its limits."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_runner import run_cli, scripted_sim

from vote_ctrl.config import load_config
from vote_ctrl.robot import load_robot
from vote_ctrl.runlog import read_arrays
from vote_ctrl.runtime.inference import start_inference
from vote_ctrl.sim.expert import ScriptedExpert
from vote_ctrl.sim.host import SimPolicyHost
from vote_ctrl.sim.joint_expert import JointSpaceExpert
from vote_ctrl.sim.scene import build_scene
from vote_ctrl.sim.session import run_episode
from vote_ctrl.sim.tasks import load_task

pytestmark = pytest.mark.slow


def sim(tmp_path: Path, robot: str, space: str, episodes: int, *extra: str) -> dict:  # type: ignore[type-arg]
    return scripted_sim(
        tmp_path, robot, episodes, "--set", f'policy.action_space="{space}"', *extra
    )


@pytest.mark.parametrize("space", ["joint_position", "joint_relative", "joint_velocity"])
def test_the_expert_in_each_joint_space_picks_the_cube_on_piper(tmp_path: Path, space: str) -> None:
    run = sim(tmp_path, "piper", space, 2)
    assert run["success_rate"] == 1.0 and run["invalid_chunks"] == 0, run["per_episode"]
    ticks = read_arrays(run["dir"] / "episode_000" / "ticks.npz")
    robot = load_robot("piper")
    q = ticks["arm_q_target_rad"]
    assert np.all(q >= robot.joints.lower_rad) and np.all(q <= robot.joints.upper_rad)
    assert ticks["loop_action"].shape[1] == robot.n_joints + 1  # joints + gripper, no IK


def test_the_openarm_runs_eight_numbers_per_action(tmp_path: Path) -> None:
    run = sim(tmp_path, "openarm", "joint_position", 1, "--ensemble", "vote")
    assert run["success_rate"] == 1.0, run["per_episode"]
    ticks = read_arrays(run["dir"] / "episode_000" / "ticks.npz")
    assert ticks["loop_action"].shape[1] == 8


class GoesWildAfterTheFirst:
    """A joint-space policy whose first chunk is the expert's and every later one asks a joint
    far past its limit."""

    def __init__(self, inner: JointSpaceExpert) -> None:
        self.inner = inner
        self.chunk_size = inner.chunk_size
        self.calls = 0

    def reset(self, seed: int = 0) -> None:
        self.inner.reset(seed)
        self.calls = 0

    def predict(self, obs: object) -> np.ndarray:
        out = self.inner.predict(obs)  # type: ignore[arg-type]
        self.calls += 1
        if self.calls > 1:
            out[:, 1] = 10.0  # rad
        return out


def test_hostile_joint_chunks_are_refused_and_the_arm_holds_inside_its_limits() -> None:
    robot = load_robot("piper")
    task = load_task("pick_cube")
    cfg = load_config(
        robot="piper",
        task="pick_cube",
        overrides=["planner.mode=thread", 'policy.action_space="joint_position"'],
    ).config
    from vote_ctrl.control.action_space import ActionSpace

    space = ActionSpace.from_config(cfg.policy, robot)
    expert = JointSpaceExpert(
        ScriptedExpert.from_robot(task, robot), robot, space, cfg.control.action_hz
    )
    pol = GoesWildAfterTheFirst(expert)
    inference = start_inference(cfg, SimPolicyHost(build_scene(robot, task), task, pol))
    try:
        ep = run_episode(cfg, robot, build_scene(robot, task), task, inference, 0)
    finally:
        inference.close()
    assert ep.run.planner.invalid["out_of_range"] > 0
    assert not ep.success
    servo = ep.servo_stage
    assert np.all(servo["q_cmd_rad"] <= robot.joints.upper_rad + 1e-9)
    assert np.all(servo["q_cmd_rad"] >= robot.joints.lower_rad - 1e-9)
    assert ep.run.loop.stopped_by == "fault:stale_policy"  # held, then gave up on the policy


def test_a_joint_space_with_a_policy_that_answers_in_deltas_is_refused_or_overridden(
    tmp_path: Path,
) -> None:
    """A server whose action map gives too few numbers for the space is refused before
    anything runs (the OpenArm's joints need 8, the default map gives 7). A checkpoint says its
    own space, which wins with a warning (as its chunk size and camera do)."""
    asked = ["--set", 'policy.action_space="joint_position"']
    res = run_cli("sim", "--robot", "openarm", "--policy", "ws://127.0.0.1:9", *asked, cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.splitlines()[-1].endswith(
        "policy.action_space = 'joint_position' on openarm takes 8 numbers per action; "
        "remote.action_dims maps 7 (set one server dim per number, the gripper last)"
    )
    assert not (tmp_path / "runs").exists()  # refused before a run directory was made
    res = run_cli(
        "sim", "--robot", "widowx", "--episodes", "1", "--quiet", "--json", *asked, cwd=tmp_path
    )
    assert res.returncode == 0, res.stderr
    assert "policy.action_space = 'joint_position'" in res.stderr and "does not apply" in res.stderr
    run = tmp_path / json.loads(res.stdout.splitlines()[-1])["run_dir"]
    assert (
        'action_space = "ee_delta"  # from the checkpoint pick_cube'
        in (run / "config.toml").read_text()
    )


JOINTS = 'policy.action_space="joint_position"'


@pytest.mark.parametrize(
    ("robot_name", "space", "recorded", "dims", "train_space"),
    [
        ("widowx", ['policy.action_space="joint_velocity"'], "joint_position", 7, "recorded"),
        ("openarm", [JOINTS], "joint_position", 8, "recorded"),
        (
            "widowx",
            ['policy.action_space="ee_pose"', 'policy.rotation="quat"'],
            "ee_pose",
            10,
            "recorded",
        ),
        ("widowx", [JOINTS], "joint_position", 7, "joint_relative"),
    ],
)
def test_collect_train_and_run_a_policy_in_its_space(
    tmp_path: Path, robot_name: str, space: list[str], recorded: str, dims: int, train_space: str
) -> None:
    """collect in a space -> train -> sim --policy CKPT: the data holds what the stack
    executes (absolute joint targets; poses with a 6D rotation), the checkpoint answers in it
    (or in the space train --action-space made from it) with as many numbers per action (7 on
    the 6-joint arms, 8 on the OpenArm's 7, 10 for a pose), and the run executes it as such
    (plumbing at tiny sizes, not success)."""
    from vote_fixtures import TINY_ARCH

    from vote_ctrl.policy.vote.data import DemoDataset
    from vote_ctrl.policy.vote.meta import read_policy_info
    from vote_ctrl.policy.vote.train import TrainConfig, train

    sets = [arg for kv in space for arg in ("--set", kv)]
    p = run_cli(
        "collect",
        "--robot",
        robot_name,
        "--episodes",
        "2",
        "--out",
        "demos",
        "--image-size",
        "16",
        "16",
        *sets,
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    data = DemoDataset(tmp_path / "demos")
    assert data.meta.info["action_space"] == recorded and data.meta.action_dim == dims
    robot = load_robot(robot_name)
    ep = data.episode(0)
    n = robot.n_joints
    if recorded == "joint_position":
        assert np.all(ep.actions[:, :n] >= robot.joints.lower_rad - 0.05)  # joint targets, rad
        np.testing.assert_allclose(ep.actions[1:, :n], ep.proprio[1:, :n], atol=0.35)
    else:  # the pose of the TCP a step ahead of the observed joints, rotation as 6D columns
        assert data.meta.info["rotation"] == "rot6d"
        tcp = np.array([robot.tcp_pose(q)[:3, 3] for q in ep.proprio[:, :n]])
        np.testing.assert_allclose(ep.actions[1:, :3], tcp[1:], atol=0.03)
        np.testing.assert_allclose(np.linalg.norm(ep.actions[:, 3:6], axis=1), 1.0, atol=1e-9)
    cfg = TrainConfig.from_flat(
        dataset=str(tmp_path / "demos"),
        out_dir=str(tmp_path / "train"),
        steps=2,
        batch_size=4,
        val_every=2,
        save_every=2,
        log_every=1,
        num_threads=1,
        action_space=train_space,
        **{k: v for k, v in TINY_ARCH.items() if k != "max_text_len"},
    )
    ckpt = train(cfg).best
    answers = recorded if train_space == "recorded" else train_space
    assert read_policy_info(ckpt).action_space == answers
    convention = json.loads((ckpt / "config.json").read_text())["action_convention"]
    assert convention.startswith(answers), convention  # not "bridge" for 7 joint numbers
    res = run_cli(
        "sim",
        "--robot",
        robot_name,
        "--policy",
        str(ckpt),
        "--episodes",
        "1",
        "--json",
        "--quiet",
        "--set",
        "watchdog.on_fault=hold",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.splitlines()[-1])
    run = tmp_path / out["run_dir"]
    toml = (run / "config.toml").read_text()
    assert f'action_space = "{answers}"  # from the checkpoint' in toml
    if recorded == "ee_pose":  # asked quat, the checkpoint writes 6D
        assert 'rotation = "rot6d"  # from the checkpoint' in toml
    ticks = read_arrays(run / "episode_000" / "ticks.npz")
    assert ticks["loop_action"].shape[1] == dims
    # eval runs it in its space too (its cells were built without the checkpoint's space, so
    # the first chunk of every episode was refused and the cell read 0 %)
    res = run_cli(
        "eval",
        "--robot",
        robot_name,
        "--policy",
        str(ckpt),
        "--ensembles",
        "none",
        "--episodes",
        "1",
        "--quiet",
        "--json",
        "--set",
        "watchdog.on_fault=hold",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    table = json.loads(res.stdout.splitlines()[-1])
    (cell,) = table["cells"]
    series = json.loads((tmp_path / table["run_dir"] / cell["dir"] / "summary.json").read_text())
    assert series["per_episode"][0]["started"], series["per_episode"][0]["faults"]
    if train_space == "recorded":
        assert out["invalid_chunks"] == 0
    else:  # an untrained offset policy drifts: the limits refuse what passes them, nothing else
        import csv

        with (run / "episode_000" / "chunks.csv").open() as f:
            statuses = {row["status"] for row in csv.DictReader(f)}
        assert statuses <= {"ok", "out_of_range", "stale", "superseded"}, statuses
        q = ticks["arm_q_target_rad"]
        assert np.all(q >= robot.joints.lower_rad) and np.all(q <= robot.joints.upper_rad)


@pytest.mark.parametrize(("absolute", "wrapped"), [("displacement", True), ("raw", False)])
def test_the_vote_over_joint_targets_sees_displacements_unless_asked_raw(
    absolute: str, wrapped: bool
) -> None:
    from vote_ctrl.ensemble import DisplacementEnsemble
    from vote_ctrl.runtime.clocks import build_clock
    from vote_ctrl.runtime.runner import Runner
    from vote_ctrl.runtime.stack import ArmStack
    from vote_ctrl.sim.driver import MujocoDriver
    from vote_ctrl.sim.host import host_spec
    from vote_ctrl.sim.observe import SimObservationSource
    from vote_ctrl.sim.tasks import sample_episode

    robot = load_robot("piper")
    task = load_task("pick_cube")
    cfg = load_config(
        robot="piper",
        task="pick_cube",
        overrides=[
            "planner.mode=thread",
            'policy.action_space="joint_position"',
            f'ensemble.absolute="{absolute}"',
        ],
    ).config
    scene = build_scene(robot, task)
    episode = sample_episode(task, 0)
    clock = build_clock(cfg)
    driver = MujocoDriver(scene, clock, episode=episode)
    inference = start_inference(cfg, host_spec(robot=robot.ref, task=task.ref, chunk=8))
    try:
        runner = Runner(
            cfg,
            ArmStack.build(cfg, robot, driver, max_steps=10),
            inference,
            source=SimObservationSource(driver, episode),
            driver=driver,
            clock=clock,
        )
        assert isinstance(runner.loop.ensemble, DisplacementEnsemble) is wrapped
        assert runner.history.action_dim == robot.n_joints + 1
    finally:
        inference.close()


def test_a_converted_space_needs_absolute_joint_recordings(tmp_path: Path) -> None:
    from vote_fixtures import TINY_ARCH, write_dataset

    from vote_ctrl.policy.vote.settings import TrainError
    from vote_ctrl.policy.vote.train import TrainConfig, train

    cfg = TrainConfig.from_flat(
        dataset=str(write_dataset(tmp_path / "deltas", episodes=2, length=6)),
        out_dir=str(tmp_path / "train"),
        steps=1,
        action_space="joint_velocity",
        **{k: v for k, v in TINY_ARCH.items() if k != "max_text_len"},
    )
    with pytest.raises(
        TrainError, match=r"made from absolute joint targets: .* records 'ee_delta'"
    ):
        train(cfg)
