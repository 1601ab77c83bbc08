"""JointSmoother (real Ruckig): limits at every tick, clamping, pass-through, faults, warm-up."""

from __future__ import annotations

import numpy as np
import pytest

from vote_ctrl.control.settings import SmoothingConfig
from vote_ctrl.control.smoothing import JointSmoother
from vote_ctrl.robot import Robot, load_robot

SERVO_HZ = 500.0
ACTION_HZ = 5.0
TICKS = int(SERVO_HZ / ACTION_HZ)
# Ruckig meets its limits up to floating-point rounding.
REL_TOL = 1e-9
ABS_TOL = 1e-9


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


def make(robot: Robot, pass_through: bool = True) -> JointSmoother:
    s = JointSmoother(
        robot, SmoothingConfig(pass_through=pass_through), servo_hz=SERVO_HZ, action_hz=ACTION_HZ
    )
    s.warm_up(robot.home_q)
    return s


def run(s: JointSmoother, targets: list[np.ndarray], ticks: int = TICKS) -> np.ndarray:
    """Feed one target per action tick; returns (ticks, 3, n) of (q, qd, qdd)."""
    out = []
    for t in targets:
        s.set_target(t)
        for _ in range(ticks):
            q, qd, qdd = s.update()
            out.append(np.stack([q, qd, qdd]))
    return np.array(out)


def assert_within_limits(robot: Robot, traj: np.ndarray, dt: float) -> None:
    vmax = robot.velocity_rad_s
    amax = robot.acceleration_rad_s2
    jmax = robot.jerk_rad_s3
    qd, qdd = traj[:, 1], traj[:, 2]
    assert np.all(np.abs(qd) <= vmax * (1 + REL_TOL) + ABS_TOL), np.abs(qd).max(axis=0)
    assert np.all(np.abs(qdd) <= amax * (1 + REL_TOL) + ABS_TOL), np.abs(qdd).max(axis=0)
    jerk = np.abs(np.diff(qdd, axis=0)) / dt
    assert np.all(jerk <= jmax * (1 + 1e-6) + 1e-6), jerk.max(axis=0)


def test_limits_hold_at_every_tick_on_random_targets(robot: Robot) -> None:
    s = make(robot)
    rng = np.random.default_rng(0)
    span = robot.upper_rad - robot.lower_rad
    targets = [
        rng.uniform(robot.lower_rad - 0.3 * span, robot.upper_rad + 0.3 * span) for _ in range(40)
    ]
    traj = run(s, targets)
    assert_within_limits(robot, traj, s.dt_s)
    assert s.counters.clamped_targets > 0
    assert s.counters.brakes == 0 and s.counters.ruckig_errors == 0


def test_targets_beyond_the_limits_are_clamped(robot: Robot) -> None:
    s = make(robot)
    far = robot.upper_rad + 1.0
    run(s, [far], ticks=3 * TICKS)
    np.testing.assert_array_equal(s.target, robot.upper_safe_rad)
    assert s.counters.clamped_targets == 1
    traj = run(s, [far], ticks=6 * TICKS)  # settles on the clamped target
    assert np.all(traj[:, 0] <= robot.upper_safe_rad + 1e-9)
    np.testing.assert_allclose(traj[-1, 0], robot.upper_safe_rad, atol=1e-9)
    np.testing.assert_allclose(traj[-1, 1], 0.0, atol=1e-9)


def test_ramp_into_a_limit_stops_inside_it(robot: Robot) -> None:
    """Target velocity is cut so the reference can stop before the limit it heads to."""
    s = make(robot)
    q0 = np.array(robot.home_q)
    step = np.zeros(robot.n_joints)
    step[1] = 0.45  # rad per action tick toward the shoulder's upper limit (~0.7 v_max)
    targets = [q0 + k * step for k in range(1, 12)]  # ends far beyond the limit
    traj = run(s, targets)
    traj = np.concatenate([traj, run(s, [targets[-1]], ticks=5 * TICKS)])
    assert_within_limits(robot, traj, s.dt_s)
    assert traj[:, 0, 1].max() <= robot.upper_safe_rad[1] + 1e-9
    np.testing.assert_allclose(traj[-1, 0, 1], robot.upper_safe_rad[1], atol=1e-9)


def path_targets(robot: Robot, k_max: int) -> list[np.ndarray]:
    """A smooth path that never reverses: joint 0 at 0.3 +- 0.15 rad/s (sinusoid on a ramp)."""
    q0 = np.array(robot.home_q)
    out = []
    for k in range(k_max):
        t = k / ACTION_HZ
        q = q0.copy()
        q[0] = -1.0 + 0.3 * t + 0.15 / 1.5 * np.sin(1.5 * t)
        q[2] = q0[2] + 0.1 * np.sin(0.7 * t)
        out.append(q)
    return out


def test_pass_through_keeps_moving_where_the_baseline_stops(robot: Robot) -> None:
    targets = path_targets(robot, 30)
    speeds = {}
    for pass_through in (True, False):
        s = make(robot, pass_through)
        s.reset(targets[0])
        traj = run(s, targets[1:])
        assert_within_limits(robot, traj, s.dt_s)
        window = traj[3 * TICKS : -TICKS, 1, 0]  # joint 0 after the start-up transient
        speeds[pass_through] = np.abs(window)
    path_min_speed = 0.3 - 0.15
    # Passing through: never below half the path's slowest speed.
    assert speeds[True].min() > 0.5 * path_min_speed
    # Baseline: comes (nearly) to rest again and again (whenever a rest-to-rest move ends
    # before the next target; a longer move is interrupted by it).
    stops = speeds[False].reshape(-1, TICKS).min(axis=1) < 0.05 * path_min_speed
    assert stops.sum() >= len(stops) // 3, stops


def test_constant_velocity_path_is_tracked_at_constant_velocity(robot: Robot) -> None:
    s = make(robot)
    q0 = np.array(robot.home_q)
    v = np.array([0.4, -0.2, 0.1, 0.5, -0.3, 0.6])  # rad/s
    targets = [q0 + v * k / ACTION_HZ for k in range(12)]
    s.reset(q0)
    traj = run(s, targets[1:])
    steady = traj[3 * TICKS :, 1]
    np.testing.assert_allclose(steady, np.broadcast_to(v, steady.shape), atol=1e-9)
    assert s.counters.coast_stops == 0


def test_missing_next_target_stops_instead_of_extrapolating(robot: Robot) -> None:
    s = make(robot)
    q0 = np.array(robot.home_q)
    v = np.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0])
    s.reset(q0)
    run(s, [q0 + v * k / ACTION_HZ for k in range(1, 5)])
    last_target = s.target
    tail = np.array([np.stack(s.update()) for _ in range(3 * TICKS)])  # no new target
    assert s.counters.coast_stops == 1
    assert s.mode == "holding"
    np.testing.assert_allclose(tail[-1, 1], 0.0, atol=1e-12)
    # Stopped within the jerk-limited stopping distance past the last target.
    a, j = robot.acceleration_rad_s2[0], robot.jerk_rad_s3[0]
    d_stop = 0.4**2 / (2 * a) + 0.4 * a / (2 * j)
    overshoot = tail[-1, 0, 0] - last_target[0]
    assert 0.0 < overshoot <= d_stop + 1e-9
    assert_within_limits(robot, tail, s.dt_s)


def test_hold_decelerates_to_rest_and_stays(robot: Robot) -> None:
    s = make(robot)
    q0 = np.array(robot.home_q)
    s.reset(q0)
    run(s, [q0 + 0.3], ticks=40)  # moving now
    assert np.abs(s.qd_ref).max() > 0.1
    s.hold()
    traj = np.array([np.stack(s.update()) for _ in range(2 * TICKS)])
    assert_within_limits(robot, traj, s.dt_s)
    assert s.mode == "holding"
    rest = traj[-1, 0].copy()
    more = np.array([np.stack(s.update()) for _ in range(TICKS)])
    np.testing.assert_array_equal(more[:, 0], np.broadcast_to(rest, more[:, 0].shape))
    np.testing.assert_array_equal(more[:, 1], 0.0)
    assert s.counters.holds == 1


def test_nan_target_brakes_and_is_counted(robot: Robot) -> None:
    s = make(robot)
    q0 = np.array(robot.home_q)
    s.reset(q0)
    run(s, [q0 + 0.4], ticks=40)
    bad = q0.copy()
    bad[3] = np.nan
    assert s.set_target(bad) is False
    assert s.counters.invalid_targets == 1 and s.counters.brakes == 1
    assert s.mode == "braking"
    traj = np.array([np.stack(s.update()) for _ in range(2 * TICKS)])
    assert_within_limits(robot, traj, s.dt_s)
    assert s.mode == "holding"
    np.testing.assert_allclose(traj[-1, 1], 0.0, atol=1e-12)
    # The stream resumes with the next valid target.
    assert s.set_target(q0)
    assert s.mode == "tracking"


def test_ruckig_error_brakes_within_limits(robot: Robot) -> None:
    """A corrupt measured position (1e5 rad) makes Ruckig fail (trajectory far too long)."""
    s = make(robot)
    corrupt = np.array(robot.home_q)
    corrupt[0] = 1e5
    s.reset(corrupt, qd=np.full(robot.n_joints, 0.5))
    s.set_target(robot.home_q)
    traj = np.array([np.stack(s.update()) for _ in range(TICKS)])
    assert s.counters.ruckig_errors >= 1
    assert s.counters.brakes == 1
    assert_within_limits(robot, traj, s.dt_s)
    assert s.mode == "holding"
    np.testing.assert_allclose(traj[-1, 1], 0.0, atol=1e-12)


def test_reset_from_a_moving_state_stops_jerk_limited(robot: Robot) -> None:
    s = make(robot)
    qd0 = np.array([1.0, -0.5, 0.2, 0.0, 0.3, -1.0])
    s.reset(robot.home_q, qd=qd0)
    assert s.mode == "stopping"
    traj = np.array([np.stack(s.update()) for _ in range(TICKS)])
    assert_within_limits(robot, traj, s.dt_s)
    np.testing.assert_allclose(traj[0, 1], qd0, atol=0.01)  # continuous, no jump
    assert s.mode == "holding"


def test_warm_up_leaves_the_smoother_as_if_fresh(robot: Robot) -> None:
    fresh = JointSmoother(robot, SmoothingConfig(), servo_hz=SERVO_HZ, action_hz=ACTION_HZ)
    warmed = JointSmoother(robot, SmoothingConfig(), servo_hz=SERVO_HZ, action_hz=ACTION_HZ)
    spent = warmed.warm_up(robot.home_q)
    assert spent > 0.0
    assert warmed.counters.updates == 0 and warmed.counters.targets == 0
    assert warmed.mode == "holding"
    np.testing.assert_array_equal(warmed.q_ref, robot.home_q)
    fresh.reset(robot.home_q)
    targets = path_targets(robot, 6)
    np.testing.assert_array_equal(run(warmed, targets), run(fresh, targets))


def test_bad_calls_raise_named_errors(robot: Robot) -> None:
    s = JointSmoother(robot, SmoothingConfig(), servo_hz=SERVO_HZ, action_hz=ACTION_HZ)
    with pytest.raises(ValueError, match="set_target before reset"):
        s.set_target(robot.home_q)
    with pytest.raises(ValueError, match="update before reset"):
        s.update()
    s.reset(robot.home_q)
    with pytest.raises(ValueError, match=r"q_target must have shape \(6,\)"):
        s.set_target(np.zeros(5))
    with pytest.raises(ValueError, match="qd contains NaN"):
        s.reset(robot.home_q, qd=np.full(6, np.nan))
    with pytest.raises(ValueError, match="action_hz"):
        JointSmoother(robot, SmoothingConfig(), servo_hz=100.0, action_hz=200.0)
