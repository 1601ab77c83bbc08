"""Both IK back ends: convergence, limits, unreachable targets, FK(IK(T)) = T."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.control.ik import (
    IKResult,
    IKSolver,
    MinkIK,
    PinocchioIK,
    make_ik,
    rotation_angle,
)
from vote_ctrl.control.settings import IKConfig
from vote_ctrl.robot import Robot, load_robot

POS_TOL_M = 1e-3
ROT_TOL_RAD = 1e-2
BACKENDS = ["mink", "pinocchio"]
MAX_TICKS = 4


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture(scope="module")
def solvers(robot: Robot) -> dict[str, IKSolver]:
    return {
        "mink": make_ik(robot, IKConfig(backend="mink"), tick_s=0.2),
        "pinocchio": make_ik(robot, IKConfig(backend="pinocchio"), tick_s=0.2),
        "mink-osqp": make_ik(robot, IKConfig(backend="mink", solver="osqp"), tick_s=0.2),
    }


def inside_limits(robot: Robot, q: np.ndarray) -> bool:
    return bool(np.all(q >= robot.lower_safe_rad) and np.all(q <= robot.upper_safe_rad))


def solve_ticks(ik: IKSolver, target: np.ndarray, ticks: int = MAX_TICKS) -> IKResult:
    """Solve over up to ``ticks`` action ticks (the per-tick budget may need several)."""
    result = ik.solve(target)
    for _ in range(ticks - 1):
        if result.converged:
            break
        result = ik.solve(target)
    return result


def assert_fk_matches(robot: Robot, q: np.ndarray, target: np.ndarray) -> None:
    """Independent check through Pinocchio FK: the solution reproduces the target."""
    pose = robot.tcp_pose(q)
    assert np.linalg.norm(pose[:3, 3] - target[:3, 3]) < POS_TOL_M
    assert rotation_angle(pose[:3, :3], target[:3, :3]) < ROT_TOL_RAD


def near_home(robot: Robot, delta: np.ndarray) -> np.ndarray:
    return np.clip(robot.home_q + delta, robot.lower_safe_rad, robot.upper_safe_rad)


@pytest.mark.parametrize("backend", [*BACKENDS, "mink-osqp"])
def test_reachable_targets_converge(
    robot: Robot, solvers: dict[str, IKSolver], backend: str
) -> None:
    ik = solvers[backend]
    rng = np.random.default_rng(0)
    for _ in range(8):
        target = robot.tcp_pose(near_home(robot, rng.uniform(-0.4, 0.4, 6)))
        ik.reset(robot.home_q)
        result = solve_ticks(ik, target)
        assert result.converged and result.reachable
        assert result.position_error_m < POS_TOL_M
        assert result.rotation_error_rad < ROT_TOL_RAD
        assert inside_limits(robot, result.q)
        assert_fk_matches(robot, result.q, target)
        np.testing.assert_array_equal(ik.q, result.q)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bridge_step_converges_in_one_tick(
    robot: Robot, solvers: dict[str, IKSolver], backend: str
) -> None:
    ik = solvers[backend]
    ik.reset(robot.home_q)
    target = robot.tcp_pose(robot.home_q)
    target[:3, 3] += [0.03, -0.02, 0.04]
    result = ik.solve(target)
    assert result.converged and result.iterations <= 4
    assert_fk_matches(robot, result.q, target)
    again = ik.solve(target)  # warm start: nothing left to do
    assert again.converged and again.iterations == 0


@settings(max_examples=100, deadline=None)
@given(delta=st.lists(st.floats(-0.5, 0.5), min_size=6, max_size=6))
@pytest.mark.parametrize("backend", BACKENDS)
def test_fk_of_ik_is_identity(
    robot: Robot, solvers: dict[str, IKSolver], backend: str, delta: list[float]
) -> None:
    ik = solvers[backend]
    target = robot.tcp_pose(near_home(robot, np.array(delta)))
    ik.reset(robot.home_q)
    result = solve_ticks(ik, target)
    assert result.converged, result
    assert inside_limits(robot, result.q)
    assert_fk_matches(robot, result.q, target)


@pytest.mark.parametrize("backend", BACKENDS)
def test_out_of_reach_target_flagged_and_limits_kept(
    robot: Robot, solvers: dict[str, IKSolver], backend: str
) -> None:
    ik = solvers[backend]
    ik.reset(robot.home_q)
    target = robot.tcp_pose(robot.home_q)
    target[:3, 3] = [1.0, 0.0, 0.2]  # farther than the arm's summed link lengths
    for _ in range(6):
        result = ik.solve(target)
        assert not result.reachable and not result.converged
        assert inside_limits(robot, result.q)
    # The best feasible configuration reaches toward the target.
    assert result.position_error_m < np.linalg.norm(
        target[:3, 3] - robot.tcp_pose(robot.home_q)[:3, 3]
    )


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("position_m", [(0.0, 0.0, 0.6), (-0.05, 0.0, 0.3), (0.3, 0.0, 0.55)])
def test_unreachable_within_arm_length_flagged(
    robot: Robot,
    solvers: dict[str, IKSolver],
    backend: str,
    position_m: tuple[float, float, float],
) -> None:
    # Pointing down at these points needs joint angles beyond the limits.
    ik = solvers[backend]
    ik.reset(robot.home_q)
    target = robot.tcp_pose(robot.home_q)
    target[:3, 3] = position_m
    flags = []
    for _ in range(6):
        result = ik.solve(target)
        flags.append(result.reachable)
        assert inside_limits(robot, result.q)
    assert not result.converged
    assert flags[-1] is False
    assert result.position_error_m > POS_TOL_M


@pytest.mark.parametrize("backend", BACKENDS)
def test_tick_budget_limits_motion_per_solve(
    robot: Robot, solvers: dict[str, IKSolver], backend: str
) -> None:
    ik = solvers[backend]
    budget = robot.velocity_rad_s * 0.2
    q_goal = robot.home_q.copy()
    q_goal[0] += 1.5  # waist: needs 3 ticks at pi rad/s * 0.2 s
    target = robot.tcp_pose(q_goal)
    ik.reset(robot.home_q)
    q_prev = ik.q
    ticks = 0
    while ticks < 6:
        result = ik.solve(target)
        ticks += 1
        assert np.all(np.abs(result.q - q_prev) <= budget + 1e-9)
        if result.converged:
            break
        assert result.reachable and result.budget_limited
        q_prev = result.q
    assert result.converged and ticks >= 3
    assert_fk_matches(robot, result.q, target)


@pytest.mark.parametrize("backend", BACKENDS)
def test_start_outside_margin_is_clamped(
    robot: Robot, solvers: dict[str, IKSolver], backend: str
) -> None:
    ik = solvers[backend]
    q = robot.home_q.copy()
    q[1] = robot.lower_rad[1]  # inside the hard limit, outside the margin
    ik.reset(q)
    assert inside_limits(robot, ik.q)
    result = ik.solve(robot.tcp_pose(robot.home_q))
    assert inside_limits(robot, result.q)


@pytest.mark.parametrize("backend", BACKENDS)
def test_deterministic(robot: Robot, backend: str) -> None:
    target = robot.tcp_pose(near_home(robot, np.array([0.2, -0.3, 0.25, 0.1, -0.2, 0.3])))
    results = []
    for _ in range(2):
        ik = make_ik(robot, IKConfig(backend=backend), tick_s=0.2)
        ik.reset(robot.home_q)
        results.append(ik.solve(target).q)
    np.testing.assert_array_equal(results[0], results[1])


@pytest.mark.parametrize("backend", BACKENDS)
def test_invalid_target_rejected_without_moving(
    robot: Robot, solvers: dict[str, IKSolver], backend: str
) -> None:
    ik = solvers[backend]
    ik.reset(robot.home_q)
    before = ik.q
    bad = robot.tcp_pose(robot.home_q)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ik.solve(bad)
    with pytest.raises(ValueError, match="shape"):
        ik.solve(np.eye(3))
    skewed = robot.tcp_pose(robot.home_q)
    skewed[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="rotation"):
        ik.solve(skewed)
    np.testing.assert_array_equal(ik.q, before)


def test_q_start_resyncs(robot: Robot, solvers: dict[str, IKSolver]) -> None:
    ik = solvers["pinocchio"]
    ik.reset(robot.home_q)
    q_start = near_home(robot, np.array([0.1, 0.1, -0.1, 0.0, 0.1, 0.0]))
    result = ik.solve(robot.tcp_pose(q_start), q_start=q_start)
    assert result.iterations == 0 and result.converged
    np.testing.assert_allclose(result.q, q_start)


def test_factory_and_config_validation(robot: Robot) -> None:
    assert isinstance(make_ik(robot, IKConfig(backend="mink"), tick_s=0.2), MinkIK)
    assert isinstance(make_ik(robot, IKConfig(backend="pinocchio"), tick_s=0.2), PinocchioIK)
    with pytest.raises(ValueError, match="backend"):
        IKConfig(backend="ikfast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="solver"):
        IKConfig(solver="quadprog-typo")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tick_s"):
        make_ik(robot, IKConfig(), tick_s=0.0)
    with pytest.raises(ValueError, match="max_iterations"):
        IKConfig(max_iterations=0)


def test_rotation_angle() -> None:
    c, s = np.cos(0.3), np.sin(0.3)
    r = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert rotation_angle(np.eye(3), r) == pytest.approx(0.3)
    assert rotation_angle(r, r) == pytest.approx(0.0, abs=1e-15)
    flip = np.diag([1.0, -1.0, -1.0])
    assert rotation_angle(np.eye(3), flip) == pytest.approx(np.pi)
