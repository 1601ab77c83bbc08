"""The absolute pose space (ee_pose) end to end in simulation: the scripted expert answering in
TCP poses, its rotation in each form, picks the cube through the EE stage's limits and the IK;
a pose whose rotation is none is refused and counted and the arm holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from cli_runner import scripted_sim

from vote_ctrl.config import load_config
from vote_ctrl.control.action_space import ActionSpace
from vote_ctrl.robot import load_robot
from vote_ctrl.runlog import read_arrays
from vote_ctrl.runtime.inference import start_inference
from vote_ctrl.sim.expert import ScriptedExpert
from vote_ctrl.sim.host import SimPolicyHost
from vote_ctrl.sim.pose_expert import PoseSpaceExpert
from vote_ctrl.sim.scene import build_scene
from vote_ctrl.sim.session import run_episode
from vote_ctrl.sim.tasks import load_task

pytestmark = pytest.mark.slow


def sim(tmp_path: Path, robot: str, episodes: int, *extra: str) -> dict:  # type: ignore[type-arg]
    return scripted_sim(tmp_path, robot, episodes, "--set", 'policy.action_space="ee_pose"', *extra)


@pytest.mark.parametrize("rotation", ["rpy", "axis_angle", "quat", "rot6d"])
def test_the_expert_in_poses_picks_the_cube_whatever_the_rotation_form(
    tmp_path: Path, rotation: str
) -> None:
    run = sim(tmp_path, "widowx", 2, "--set", f'policy.rotation="{rotation}"')
    assert run["success_rate"] == 1.0 and run["invalid_chunks"] == 0, run["per_episode"]
    ticks = read_arrays(run["dir"] / "episode_000" / "ticks.npz")
    assert ticks["loop_action"].shape[1] == 10  # executed: position, 6D rotation, gripper
    # the targets stay inside the TCP workspace box (the EE stage's clamp)
    box = load_robot("widowx").workspace.tcp
    xyz = ticks["arm_target_xyz_m"]
    assert np.all(xyz >= np.asarray(box.lo_m) - 1e-9) and np.all(xyz <= np.asarray(box.hi_m) + 1e-9)


def test_voting_over_poses_as_displacements_picks_the_cube_on_piper(tmp_path: Path) -> None:
    run = sim(
        tmp_path,
        "piper",
        1,
        "--ensemble",
        "vote",
        "--set",
        'ensemble.absolute="displacement"',
        "--set",
        'policy.rotation="quat"',
    )
    assert run["success_rate"] == 1.0, run["per_episode"]


class LongQuaternionsAfterTheFirst:
    """A pose policy whose first chunk is the expert's and every later one writes quaternions
    of norm 1.5."""

    def __init__(self, inner: PoseSpaceExpert) -> None:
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
            out[:, 3:7] *= 1.5
        return out


def test_a_pose_whose_rotation_is_none_is_refused_and_the_arm_holds() -> None:
    robot = load_robot("widowx")
    task = load_task("pick_cube")
    cfg = load_config(
        robot="widowx",
        task="pick_cube",
        overrides=[
            "planner.mode=thread",
            'policy.action_space="ee_pose"',
            'policy.rotation="quat"',
        ],
    ).config
    space = ActionSpace.from_config(cfg.policy, robot)
    pol = LongQuaternionsAfterTheFirst(
        PoseSpaceExpert(ScriptedExpert.from_robot(task, robot), robot, space)
    )
    inference = start_inference(cfg, SimPolicyHost(build_scene(robot, task), task, pol))
    try:
        ep = run_episode(cfg, robot, build_scene(robot, task), task, inference, 0)
    finally:
        inference.close()
    assert ep.run.planner.invalid["rotation"] > 0
    assert not ep.success
    assert ep.run.loop.stopped_by == "fault:stale_policy"  # held, then gave up on the policy
