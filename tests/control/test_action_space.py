"""Action spaces as data: what each space's numbers become, the gripper conventions, the
bounds a chunk is held to, voting on absolute targets, and the joint action stage's limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.chunks import ActionChunk, ChunkHistory, ChunkRejected
from vote_ctrl.config import load_config
from vote_ctrl.control.action_space import LIMIT_MARGIN_RAD, ActionSpace
from vote_ctrl.control.faults import ControlFault
from vote_ctrl.control.joint import JointActionStage
from vote_ctrl.ensemble import DisplacementEnsemble, VoteEnsemble, make_ensemble
from vote_ctrl.robot import load_robot
from vote_ctrl.runtime.stack import build_servo_path

HZ = 5.0


def test_joint_spaces_become_absolute_targets_from_the_observed_joints() -> None:
    q_obs = np.array([0.1, -0.2, 0.3])
    raw = np.array([[0.5, 0.0, -0.5, 1.0], [1.0, 0.5, 0.0, 0.0]])
    pos = ActionSpace("joint_position").executed(raw, q_obs, HZ)
    np.testing.assert_array_equal(pos, raw)  # already absolute
    rel = ActionSpace("joint_relative").executed(raw, q_obs, HZ)
    np.testing.assert_allclose(rel[:, :3], q_obs + raw[:, :3])
    vel = ActionSpace("joint_velocity").executed(raw, q_obs, HZ)
    np.testing.assert_allclose(vel[0, :3], q_obs + raw[0, :3] / HZ)  # held for one step
    np.testing.assert_allclose(vel[1, :3], q_obs + (raw[0, :3] + raw[1, :3]) / HZ)
    for out in (pos, rel, vel):
        np.testing.assert_array_equal(out[:, 3], [1.0, 0.0])  # the gripper as it was (open1)


def test_ee_deltas_are_executed_as_they_are() -> None:
    raw = np.array([[0.01, 0.0, -0.02, 0.0, 0.1, 0.0, 1.0]])
    np.testing.assert_array_equal(ActionSpace().executed(raw, np.zeros(6), HZ), raw)


@pytest.mark.parametrize(
    ("gripper", "numbers", "open_fraction"),
    [
        ("open1", [1.0, 0.0, 0.25], [1.0, 0.0, 0.25]),
        ("closed1", [1.0, 0.0, 0.25], [0.0, 1.0, 0.75]),
        ("binary", [0.9, 0.1, 0.5], [1.0, 0.0, 0.0]),  # open above the threshold 0.5
        ("width_m", [0.08, 0.0, 0.02], [1.0, 0.0, 0.25]),
    ],
)
def test_gripper_conventions(
    gripper: str, numbers: list[float], open_fraction: list[float]
) -> None:
    space = ActionSpace("joint_position", gripper=gripper, gripper_width_m=0.08)  # type: ignore[arg-type]
    np.testing.assert_allclose(space.open_fraction(np.array(numbers)), open_fraction)
    back = space.open_fraction(space.from_open_fraction(np.array([0.0, 1.0])))
    np.testing.assert_allclose(back, [0.0, 1.0])


def test_the_gripper_width_is_the_robots_jaw() -> None:
    robot = load_robot("piper")
    cfg = load_config(robot="piper", overrides=['policy.gripper="width_m"']).config
    g = robot.description.gripper
    assert ActionSpace.from_config(cfg.policy, robot).gripper_width_m == pytest.approx(
        2 * (g.open_m - g.closed_m)
    )


def test_a_joint_chunk_is_held_to_the_joint_limits() -> None:
    robot = load_robot("piper")
    space = ActionSpace("joint_position")
    lo, hi = space.bounds(robot, np.ones(7))
    np.testing.assert_allclose(lo[:-1], robot.joints.lower_rad - LIMIT_MARGIN_RAD)
    assert (lo[-1], hi[-1]) == (0.0, 1.0)
    history = ChunkHistory(7, bounds=(lo, hi))
    q = 0.5 * (robot.joints.lower_rad + robot.joints.upper_rad)
    good = np.tile(np.append(q, 1.0), (4, 1))
    history.add(ActionChunk(0, good, 0.0, 0.0))
    far = good.copy()
    far[2, 1] = robot.joints.upper_rad[1] + 0.5  # garbage: far past a limit
    with pytest.raises(ChunkRejected, match="outside") as err:
        history.add(ActionChunk(1, far, 0.0, 0.0))
    assert err.value.reason == "out_of_range"
    near = good.copy()
    near[1, 4] = robot.joints.upper_rad[4] + 0.1  # a learned policy's error at a limit
    history.add(ActionChunk(1, near, 0.0, 0.0))  # kept: the joint stage clamps it
    nan = good.copy()
    nan[0, 0] = np.nan
    with pytest.raises(ChunkRejected) as err:
        history.add(ActionChunk(1, nan, 0.0, 0.0))
    assert err.value.reason == "nonfinite"
    assert history.stats.rejected == {"out_of_range": 1, "nonfinite": 1}


def test_voting_on_absolute_targets_compares_displacements() -> None:
    """Two nearby joint vectors have a cosine near 1 whatever they do: the plain vote would
    average a prediction that goes back with two that go forward; on displacements from the
    commanded target the one going back is outvoted."""
    origin = np.array([1.2, -0.8, 1.5, 0.3, 0.0])
    d = np.array([0.05, 0.02, -0.03, 0.01, 0.0])
    committee = np.stack([origin - d, origin + d, origin + d])  # oldest first
    plain = VoteEnsemble().combine(committee)
    np.testing.assert_allclose(plain, committee.mean(axis=0))  # all "agree": a mean
    voted = DisplacementEnsemble(VoteEnsemble(), lambda: origin).combine(committee)
    np.testing.assert_allclose(voted, origin + d)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.lists(st.floats(-3.0, 3.0), min_size=5, max_size=5), min_size=1, max_size=8),
    st.lists(st.floats(-3.0, 3.0), min_size=5, max_size=5),
    st.sampled_from(["vote", "fresh", "none", "temporal", "average", "adaptive", "blend"]),
)
def test_every_rule_over_absolute_targets_stays_a_convex_combination(
    rows: list[list[float]], origin: list[float], kind: str
) -> None:
    c = np.array(rows)
    o = np.array(origin)
    out = DisplacementEnsemble(make_ensemble(kind), lambda: o).combine(c, np.arange(len(c))[::-1])
    assert np.all(out >= c.min(axis=0) - 1e-9) and np.all(out <= c.max(axis=0) + 1e-9)


def _stage(robot_name: str = "piper", max_step: float = 0.1) -> JointActionStage:
    robot = load_robot(robot_name)
    cfg = load_config(robot=robot_name).config

    class Gripper:
        def __init__(self) -> None:
            self.commands: list[float] = []

        def set_gripper(self, f: float) -> None:
            self.commands.append(f)

    servo = build_servo_path(cfg, robot)
    stage = JointActionStage(robot, servo, Gripper(), max_step_rad=max_step)  # type: ignore[arg-type]
    q0 = 0.5 * (robot.joints.lower_safe_rad + robot.joints.upper_safe_rad)
    servo.reset(q0)
    stage.start(q0)
    return stage


def test_the_joint_stage_limits_each_step_and_clamps_to_the_joint_limits() -> None:
    stage = _stage(max_step=0.1)
    q0 = stage.q.copy()
    far = q0.copy()
    far[0] += 1.0
    stage.apply(0, np.append(far, 1.0), 0.0)
    assert stage.q[0] == pytest.approx(q0[0] + 0.1) and stage.clipped == 1  # one step of 0.1
    beyond = stage.q.copy()
    beyond[1] = stage.upper[1] + 0.05  # within one step of the limit's far side
    stage.q[1] = stage.upper[1] - 0.01
    stage.apply(1, np.append(beyond, 1.0), 0.2)
    assert stage.q[1] == pytest.approx(stage.upper[1]) and stage.limit_clamped == 1
    rec = stage.record.as_arrays()
    assert rec["clipped"].tolist() == [True, False] and rec["workspace_clamped"].tolist() == [
        False,
        True,
    ]


def test_the_joint_stage_refuses_malformed_actions_and_rolls_forward_like_it_applies() -> None:
    stage = _stage()
    n = stage.robot.n_joints
    with pytest.raises(ControlFault, match="finite numbers"):
        stage.apply(0, np.full(n + 1, np.nan), 0.0)
    with pytest.raises(ControlFault, match=f"expected {n + 1}"):
        stage.apply(0, np.zeros(n), 0.0)
    q0 = stage.q.copy()
    plan = np.array([np.append(q0 + 0.3, 0.0), np.append(q0 + 0.05, 0.0)])
    rolled = stage.roll_forward(plan)
    np.testing.assert_array_equal(stage.q, q0)  # looking ahead moves nothing
    for k, a in enumerate(plan):
        stage.apply(k, a, 0.0)
    np.testing.assert_allclose(rolled, stage.q)
    assert stage.driver.commands == [0.0]  # type: ignore[attr-defined]  # binarized, once


def test_a_pose_enters_as_position_6d_rotation_and_open_fraction() -> None:
    from vote_ctrl.control.rotations import matrices, written

    rng = np.random.default_rng(3)
    rot = matrices("axis_angle", rng.normal(size=(4, 3)))
    xyz = rng.uniform(0.1, 0.3, size=(4, 3))
    for form, width in (("rpy", 3), ("axis_angle", 3), ("quat", 4), ("rot6d", 6)):
        space = ActionSpace("ee_pose", gripper="closed1", rotation=form)
        assert space.dim(6) == 3 + width + 1 and space.executed_dim(6) == 10
        raw = np.column_stack([xyz, written(form, rot), [0.0, 1.0, 0.25, 1.0]])
        out = space.executed(raw, np.zeros(6), HZ)
        np.testing.assert_allclose(out[:, :3], xyz)
        np.testing.assert_allclose(out[:, 3:6], rot[:, :, 0], atol=1e-12)  # R's columns
        np.testing.assert_allclose(out[:, 6:9], rot[:, :, 1], atol=1e-12)
        np.testing.assert_allclose(out[:, 9], [1.0, 0.0, 0.75, 0.0])  # closed1 -> open fraction
    with pytest.raises(ChunkRejected, match="quaternion norm") as e:
        ActionSpace("ee_pose", rotation="quat").executed(
            np.array([[0, 0, 0.2, 0, 0, 0, 2.0, 1]]), np.zeros(6), HZ
        )
    assert e.value.reason == "rotation"


def test_a_pose_far_outside_the_workspace_is_out_of_range() -> None:
    robot = load_robot("widowx")
    space = ActionSpace("ee_pose")
    lo, hi = space.bounds(robot, np.ones(7))
    box = robot.workspace.tcp
    np.testing.assert_allclose(lo[:3], np.asarray(box.lo_m) - 0.1)
    history = ChunkHistory(10, 4, bounds=(lo, hi))
    inside = np.concatenate([np.asarray(box.lo_m) + 0.01, [1, 0, 0, 0, 1, 0], [1.0]])
    history.add(ActionChunk(0, inside[None, :], 0.0, 0.0, 0))
    far = inside.copy()
    far[2] = box.hi_m[2] + 0.5
    with pytest.raises(ChunkRejected) as e:
        history.add(ActionChunk(1, far[None, :], 0.0, 0.0, 1))
    assert e.value.reason == "out_of_range"


def test_the_ee_stage_reaches_a_pose_through_its_step_limits() -> None:
    """An absolute pose becomes the delta that reaches it: a near pose is reached exactly, a
    far one only by the step limit (the same clip as a Bridge delta)."""
    import pinocchio as pin

    from vote_ctrl.control.ee import EndEffectorStage
    from vote_ctrl.control.rotations import to_rot6d

    robot = load_robot("widowx")
    ee = EndEffectorStage.from_robot(robot)
    start = robot.tcp_pose(robot.home_q)
    ee.reset(start)
    near_rot = pin.exp3(np.array([0.0, 0.02, 0.01])) @ start[:3, :3]
    near = np.concatenate([start[:3, 3] + [0.005, 0.0, -0.004], to_rot6d(near_rot[None])[0], [1]])
    out = ee.apply(ee.delta_to(near))
    np.testing.assert_allclose(out.pose[:3, 3], near[:3], atol=1e-12)
    np.testing.assert_allclose(out.pose[:3, :3], near_rot, atol=1e-9)
    assert not out.clipped
    far = near.copy()
    far[0] += 0.5
    out = ee.apply(ee.delta_to(far))
    assert out.translation_clipped
    step = robot.action.max_step_m
    assert out.pose[0, 3] == pytest.approx(near[0] + step, abs=1e-12)
    with pytest.raises(ValueError, match="degenerate"):
        ee.delta_to(np.concatenate([near[:3], np.zeros(6), [1.0]]))
