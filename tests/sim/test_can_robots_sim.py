"""The PiPER and the OpenArm on the simulated pick_cube task: the scripted expert through the
whole stack (planner -> voting -> EE -> IK -> Ruckig -> safety filter -> MuJoCo, as
`vote-ctrl sim` runs it), and the robots' own placement rectangles ([robot.placement])."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from vote_ctrl.config import load_config
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.runtime.inference import start_inference
from vote_ctrl.sim.host import SimPolicyHost, host_spec
from vote_ctrl.sim.scene import build_scene, task_for_robot
from vote_ctrl.sim.session import run_episode
from vote_ctrl.sim.tasks import TaskError, load_task, sample_episode, with_placement

ROBOTS = ("piper", "openarm")


@pytest.fixture(scope="module")
def robots() -> dict[str, Robot]:
    return {name: load_robot(name) for name in (*ROBOTS, "widowx")}


@pytest.mark.parametrize(("name", "seed"), [("piper", 3), ("openarm", 4)])
def test_scripted_expert_picks_the_cube(robots: dict[str, Robot], name: str, seed: int) -> None:
    robot = robots[name]
    task = load_task("pick_cube")
    scene = build_scene(robot, task)
    cfg = load_config(robot=name, task="pick_cube", overrides=["planner.mode=thread"]).config
    inference = start_inference(cfg, host_spec(robot=name, task=task.name, chunk=cfg.policy.chunk))
    try:
        ep = run_episode(cfg, robot, scene, task, inference, seed)
    finally:
        inference.close()
    assert ep.success, ep.summary()
    assert ep.steps_to_success is not None and ep.steps_to_success < 40
    assert ep.run.loop.faults == []
    # Drawn in the robot's rectangle, not the task file's.
    p = robot.description.placement
    assert p is not None
    for obj in ep.episode.objects:
        assert p.x_m[0] <= obj.pos_m[0] <= p.x_m[1] and p.y_m[0] <= obj.pos_m[1] <= p.y_m[1]


@pytest.mark.parametrize("name", ROBOTS)
def test_cameras_render(robots: dict[str, Robot], name: str) -> None:
    robot = robots[name]
    scene = build_scene(robot, load_task("pick_cube"))
    data = scene.new_data()
    scene.reset(data, sample_episode(scene.task, 0))  # type: ignore[arg-type]
    with mujoco.Renderer(scene.model, 32, 32) as renderer:
        for camera in ("policy", "wrist"):
            renderer.update_scene(data, camera=scene.camera_id(camera))
            image = renderer.render()
            assert image.shape == (32, 32, 3) and image.std() > 1.0


# Placement ------------------------------------------------------------------------------------


def test_widowx_keeps_the_task_rectangle(robots: dict[str, Robot]) -> None:
    task = load_task("pick_cube")
    assert robots["widowx"].description.placement is None
    assert task_for_robot(task, robots["widowx"]) is task
    assert build_scene(robots["widowx"], task).task is task


@pytest.mark.parametrize("name", ROBOTS)
def test_robot_rectangle_replaces_the_tasks(robots: dict[str, Robot], name: str) -> None:
    robot = robots[name]
    task = load_task("pick_cube")
    p = robot.description.placement
    assert p is not None
    scene = build_scene(robot, task)  # check_reachable passes on the robot's rectangle
    assert scene.task is not None and scene.task is not task
    assert (scene.task.placement.x_m, scene.task.placement.y_m) == (p.x_m, p.y_m)
    assert scene.task.placement.yaw_rad == task.placement.yaw_rad
    assert task_for_robot(scene.task, robot) is scene.task  # idempotent
    # Every place that draws episodes draws the same ones: the session, the policy host.
    host = SimPolicyHost(scene, task, policy=_Still())
    for seed in range(5):
        ep = sample_episode(scene.task, seed)
        other = sample_episode(host.task, seed)
        assert ep.target_index == other.target_index
        for a, b in zip(ep.objects, other.objects, strict=True):
            np.testing.assert_array_equal(a.pos_m, b.pos_m)
        for obj in ep.objects:
            assert p.x_m[0] <= obj.pos_m[0] <= p.x_m[1]
            assert p.y_m[0] <= obj.pos_m[1] <= p.y_m[1]
    host.close()


def test_with_placement_checks_ranges() -> None:
    task = load_task("pick_cube")
    assert with_placement(task, task.placement.x_m, task.placement.y_m) is task
    with pytest.raises(TaskError, match=r"task\.placement\.y_m"):
        with_placement(task, (0.2, 0.3), (0.1, -0.1))


class _Still:
    """A policy that never moves (only its episode draw is used here)."""

    chunk_size = 1

    def reset(self, seed: int = 0) -> None:
        pass

    def predict(self, obs: object) -> np.ndarray:
        return np.zeros((1, 7))
