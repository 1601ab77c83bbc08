"""Model checks every hand-written CAN robot passes (PiPER, OpenArm): dynamics agree with
MuJoCo, inertias are physical, the gripper mirror holds, home holds under gravity, the named
poses are collision-free. Per-robot facts (kinematics, limits, masses, motors) stay in
test_piper.py and test_openarm.py."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from vote_ctrl.robot import Robot, load_robot


@pytest.fixture(scope="module", params=["piper", "openarm"])
def robot(request: pytest.FixtureRequest) -> Robot:
    return load_robot(request.param)


def random_configurations(robot: Robot, count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(robot.lower_rad, robot.upper_rad) for _ in range(count)]


def contacts(robot: Robot, q: np.ndarray, finger_m: float) -> list[tuple[str, str]]:
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.mj_qpos(q, finger_m=finger_m)
    mujoco.mj_forward(m, d)
    return [(m.geom(c.geom1).name, m.geom(c.geom2).name) for c in d.contact[: d.ncon]]


def test_gravity_matches_mujoco_bias(robot: Robot) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    for q in random_configurations(robot, 10, seed=1):
        d.qpos[:] = robot.mj_qpos(q)
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(robot.gravity(q), d.qfrc_bias[robot.arm_dof_adr], atol=1e-9)
    assert abs(robot.gravity(robot.home_q)[1]) > 1.0


def test_inertias_are_physical(robot: Robot) -> None:
    m = robot.mj_model
    for b in range(1, m.nbody):
        i1, i2, i3 = m.body_inertia[b]
        assert min(i1, i2, i3) > 0.0, m.body(b).name
        assert i1 + i2 >= i3 and i2 + i3 >= i1 and i1 + i3 >= i2, m.body(b).name


def test_finger_mirror_equality(robot: Robot) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.mj_qpos(robot.home_q, finger_m=robot.gripper.open_m)
    d.ctrl[robot.arm_actuator_ids] = robot.home_q
    d.ctrl[robot.gripper_actuator_id] = robot.gripper.closed_m
    for _ in range(500):
        mujoco.mj_step(m, d)
    left, right = d.qpos[robot.finger_qpos_adr]
    assert left == pytest.approx(robot.gripper.closed_m, abs=1e-3)
    assert right == pytest.approx(-left, abs=1e-4)


def test_holds_home_under_gravity(robot: Robot) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.mj_qpos(robot.home_q)
    d.ctrl[robot.arm_actuator_ids] = robot.home_q
    d.ctrl[robot.gripper_actuator_id] = robot.gripper.open_m
    for _ in range(1000):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.qpos[robot.arm_qpos_adr], robot.home_q, atol=2e-3)


@pytest.mark.parametrize("pose", ["home", "sleep"])
@pytest.mark.parametrize("finger_m", [0.0, 0.03])
def test_named_poses_are_collision_free(robot: Robot, pose: str, finger_m: float) -> None:
    assert contacts(robot, robot.pose(pose), finger_m) == []
