"""The end-effector stage against hand-computed BridgeData-convention cases."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.robot import Robot, load_robot

OPEN_M = 0.037
CLOSED_M = 0.015


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture
def start(robot: Robot) -> np.ndarray:
    return robot.tcp_pose(robot.home_q)


@pytest.fixture
def stage(robot: Robot, start: np.ndarray) -> EndEffectorStage:
    s = EndEffectorStage.from_robot(robot)
    s.reset(start)
    return s


def rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def action(d=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), gripper: float = 1.0) -> np.ndarray:
    return np.array([*d, *rpy, gripper], dtype=np.float64)


def test_pure_translation_in_base_axes(stage: EndEffectorStage, start: np.ndarray) -> None:
    out = stage.apply(action(d=(0.01, -0.02, 0.03)))
    np.testing.assert_allclose(out.pose[:3, 3], start[:3, 3] + [0.01, -0.02, 0.03], atol=1e-15)
    np.testing.assert_allclose(out.pose[:3, :3], start[:3, :3], atol=1e-15)
    assert not out.clipped


def test_rotation_pivots_about_the_tcp_point(stage: EndEffectorStage, start: np.ndarray) -> None:
    out = stage.apply(action(rpy=(0.1, -0.2, 0.15)))
    np.testing.assert_allclose(out.pose[:3, 3], start[:3, 3], atol=1e-15)
    assert not np.allclose(out.pose[:3, :3], start[:3, :3])


def test_roll_is_about_the_base_x_axis(stage: EndEffectorStage, start: np.ndarray) -> None:
    out = stage.apply(action(rpy=(0.2, 0.0, 0.0)))
    # Left-multiplied (base axes), not right-multiplied (tool axes).
    np.testing.assert_allclose(out.pose[:3, :3], rx(0.2) @ start[:3, :3], atol=1e-12)
    assert not np.allclose(out.pose[:3, :3], start[:3, :3] @ rx(0.2), atol=1e-3)


def test_composition_order_is_rz_ry_rx(stage: EndEffectorStage, start: np.ndarray) -> None:
    roll, pitch, yaw = 0.2, -0.15, 0.1
    out = stage.apply(action(rpy=(roll, pitch, yaw)))
    expected = rz(yaw) @ ry(pitch) @ rx(roll) @ start[:3, :3]
    np.testing.assert_allclose(out.pose[:3, :3], expected, atol=1e-12)
    other_order = rx(roll) @ ry(pitch) @ rz(yaw) @ start[:3, :3]
    assert not np.allclose(out.pose[:3, :3], other_order, atol=1e-3)
    # The stage (and the scripted expert) build R with Pinocchio: same convention.
    np.testing.assert_allclose(
        pin.rpy.rpyToMatrix(roll, pitch, yaw), rz(yaw) @ ry(pitch) @ rx(roll)
    )


def test_matches_the_bridge_homogeneous_formula(stage: EndEffectorStage, start: np.ndarray) -> None:
    d = np.array([0.02, 0.01, -0.03])
    roll, pitch, yaw = 0.05, 0.1, -0.2
    out = stage.apply(action(d=d, rpy=(roll, pitch, yaw)))

    def translation(v: np.ndarray) -> np.ndarray:
        t = np.eye(4)
        t[:3, 3] = v
        return t

    delta = np.eye(4)
    delta[:3, :3] = rz(yaw) @ ry(pitch) @ rx(roll)
    delta[:3, 3] = d
    p = start[:3, 3]
    expected = translation(p) @ delta @ translation(-p) @ start
    np.testing.assert_allclose(out.pose, expected, atol=1e-12)


def test_deltas_accumulate_on_the_commanded_target(
    stage: EndEffectorStage, start: np.ndarray
) -> None:
    for _ in range(3):
        out = stage.apply(action(d=(0.01, 0.0, 0.0), rpy=(0.0, 0.0, 0.1)))
    np.testing.assert_allclose(out.pose[:3, 3], start[:3, 3] + [0.03, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out.pose[:3, :3], rz(0.3) @ start[:3, :3], atol=1e-12)
    np.testing.assert_allclose(stage.target, out.pose)


def test_per_axis_clipping(stage: EndEffectorStage, start: np.ndarray) -> None:
    out = stage.apply(action(d=(0.2, -0.3, 0.01)))
    np.testing.assert_allclose(out.pose[:3, 3], start[:3, 3] + [0.05, -0.05, 0.01], atol=1e-15)
    assert out.translation_clipped and not out.rotation_clipped
    stage.reset(start)
    out = stage.apply(action(rpy=(0.5, -0.6, 0.1)))
    np.testing.assert_allclose(
        out.pose[:3, :3], rz(0.1) @ ry(-0.25) @ rx(0.25) @ start[:3, :3], atol=1e-12
    )
    assert out.rotation_clipped and not out.translation_clipped


def test_exact_limit_is_not_flagged(stage: EndEffectorStage, start: np.ndarray) -> None:
    out = stage.apply(action(d=(0.05, -0.05, 0.0), rpy=(0.25, 0.0, -0.25)))
    assert not out.clipped
    np.testing.assert_allclose(out.pose[:3, 3], start[:3, 3] + [0.05, -0.05, 0.0], atol=1e-15)


def test_norm_clipping(robot: Robot, start: np.ndarray) -> None:
    spec = dataclasses.replace(robot.action, step_clip="norm")
    stage = EndEffectorStage(spec, robot.workspace.tcp, robot.gripper)
    stage.reset(start)
    out = stage.apply(action(d=(0.06, 0.08, 0.0)))  # |d| = 0.1 -> scaled to 0.05
    np.testing.assert_allclose(out.pose[:3, 3], start[:3, 3] + [0.03, 0.04, 0.0], atol=1e-15)
    assert out.translation_clipped
    stage.reset(start)
    out = stage.apply(action(rpy=(0.0, 0.3, 0.4)))  # |rpy| = 0.5 -> 0.25
    np.testing.assert_allclose(out.pose[:3, :3], rz(0.2) @ ry(0.15) @ start[:3, :3], atol=1e-12)
    assert out.rotation_clipped


def test_workspace_clamp_without_windup(robot: Robot, stage: EndEffectorStage) -> None:
    hi_x = robot.workspace.tcp.hi_m[0]
    for _ in range(10):
        out = stage.apply(action(d=(0.05, 0.0, 0.0)))
    assert out.pose[0, 3] == pytest.approx(hi_x)
    assert out.workspace_clamped
    out = stage.apply(action(d=(-0.01, 0.0, 0.0)))
    assert out.pose[0, 3] == pytest.approx(hi_x - 0.01)
    assert not out.workspace_clamped


def test_workspace_floor(robot: Robot, stage: EndEffectorStage) -> None:
    for _ in range(10):
        out = stage.apply(action(d=(0.0, 0.0, -0.05)))
    assert out.pose[2, 3] == pytest.approx(robot.workspace.tcp.lo_m[2])
    assert out.workspace_clamped


@pytest.mark.parametrize(
    ("command", "finger_m", "open_fraction"),
    [(0.0, CLOSED_M, 0.0), (0.49, CLOSED_M, 0.0), (0.5, OPEN_M, 1.0), (0.9, OPEN_M, 1.0)],
)
def test_gripper_binarized(
    stage: EndEffectorStage, command: float, finger_m: float, open_fraction: float
) -> None:
    out = stage.apply(action(gripper=command))
    assert out.finger_m == pytest.approx(finger_m)
    assert out.open_fraction == open_fraction


@pytest.mark.parametrize(
    ("command", "finger_m"),
    [(0.25, CLOSED_M + 0.25 * (OPEN_M - CLOSED_M)), (-0.5, CLOSED_M), (1.5, OPEN_M)],
)
def test_gripper_continuous(
    robot: Robot, start: np.ndarray, command: float, finger_m: float
) -> None:
    stage = EndEffectorStage.from_robot(robot, binarize_gripper=False)
    stage.reset(start)
    assert stage.apply(action(gripper=command)).finger_m == pytest.approx(finger_m)


def test_gripper_open_value_zero_inverts(robot: Robot, start: np.ndarray) -> None:
    spec = dataclasses.replace(robot.action, gripper_open_value=0.0)
    stage = EndEffectorStage(spec, robot.workspace.tcp, robot.gripper)
    stage.reset(start)
    assert stage.apply(action(gripper=0.0)).finger_m == pytest.approx(OPEN_M)
    assert stage.apply(action(gripper=1.0)).finger_m == pytest.approx(CLOSED_M)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("index", [0, 4, 6])
def test_non_finite_action_rejected(stage: EndEffectorStage, bad: float, index: int) -> None:
    stage.apply(action(d=(0.01, 0.0, 0.0)))
    before = stage.target
    a = action()
    a[index] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        stage.apply(a)
    np.testing.assert_array_equal(stage.target, before)


def test_wrong_shape_rejected(stage: EndEffectorStage) -> None:
    with pytest.raises(ValueError, match="shape"):
        stage.apply(np.zeros(6))


def test_apply_before_reset_rejected(robot: Robot) -> None:
    stage = EndEffectorStage.from_robot(robot)
    with pytest.raises(ValueError, match="reset"):
        stage.apply(action())


def test_reset_validates_the_pose(robot: Robot, start: np.ndarray) -> None:
    stage = EndEffectorStage.from_robot(robot)
    bad = start.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="rigid"):
        stage.reset(bad)
    bad = start.copy()
    bad[0, 3] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        stage.reset(bad)


def test_result_is_reused_but_copyable(stage: EndEffectorStage) -> None:
    first = stage.apply(action(d=(0.01, 0.0, 0.0)))
    kept = first.copy()
    second = stage.apply(action(d=(0.01, 0.0, 0.0)))
    assert second is first
    assert kept.pose[0, 3] == pytest.approx(second.pose[0, 3] - 0.01)


finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.lists(finite, min_size=7, max_size=7), min_size=1, max_size=20))
def test_target_stays_in_box_and_rigid(robot: Robot, actions: list[list[float]]) -> None:
    stage = EndEffectorStage.from_robot(robot)
    stage.reset(robot.tcp_pose(robot.home_q))
    box = robot.workspace.tcp
    prev = stage.target
    for a in actions:
        out = stage.apply(np.array(a))
        p = out.pose[:3, 3]
        assert box.contains(p)
        assert np.abs(p - prev[:3, 3]).max() <= robot.action.max_step_m + 1e-12
        r = out.pose[:3, :3]
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert out.finger_m in (CLOSED_M, OPEN_M)
        prev = out.pose.copy()
