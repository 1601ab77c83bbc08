"""The shared helpers of the control stages: the joint-vector check and the braking bound."""

from __future__ import annotations

import numpy as np
import pytest

from vote_ctrl.control.vectors import BrakingBound, joint_vector, rigid_transform


def test_joint_vector_checks_shape_and_finiteness() -> None:
    q = np.zeros(3)
    assert joint_vector("q", q, 3) is q  # no copy for a float64 array
    np.testing.assert_array_equal(joint_vector("q", [1, 2, 3], 3), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"q_target must have shape \(3,\), got \(2,\)"):
        joint_vector("q_target", [0.0, 0.0], 3)
    with pytest.raises(ValueError, match=r"qd contains NaN or inf: \[0\.0, nan, 0\.0\]"):
        joint_vector("qd", [0.0, np.nan, 0.0], 3)
    assert np.isinf(joint_vector("q", [0.0, np.inf, 0.0], 3, finite=False)[1])


def test_rigid_transform_checks_a_pose() -> None:
    pose = np.eye(4)
    pose[:3, 3] = [0.3, 0.0, 0.1]
    assert rigid_transform("pose", pose) is pose
    with pytest.raises(ValueError, match=r"target must have shape \(4, 4\), got \(3, 3\)"):
        rigid_transform("target", np.eye(3))
    bad = pose.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="pose contains NaN or inf"):
        rigid_transform("pose", bad)
    for broken in (np.diag([1.0, 1.0, -1.0, 1.0]), np.diag([1.0, 1.1, 1.0, 1.0])):
        with pytest.raises(ValueError, match="pose is not a rigid transform"):
            rigid_transform("pose", broken)  # a reflection, a scaled axis
    last = pose.copy()
    last[3, 0] = 1e-9
    with pytest.raises(ValueError, match="last row"):
        rigid_transform("pose", last)


def test_braking_bound_inverts_the_stopping_distance() -> None:
    a = np.array([2.0, 5.0, 10.0])
    c = np.array([0.1, 0.5, 2.0])
    bound = BrakingBound(a, c)
    d = np.array([0.0, 0.3, 1.7])
    v = bound.speed(d, out=np.empty(3))
    assert v[0] == 0.0
    np.testing.assert_allclose(v * v / (2.0 * a) + c * v / a, d, rtol=1e-12, atol=1e-15)
    d_copy = d.copy()
    np.testing.assert_array_equal(bound.speed(d_copy, out=d_copy), v)  # in place


def test_braking_bound_with_half_a_tick_decelerates_by_a_dt_per_tick() -> None:
    """The safety filter's barrier (c = A dt / 2): b(d - b(d) dt) = b(d) - A dt."""
    accel, dt = 4.0, 0.002
    bound = BrakingBound(np.array([accel]), np.array([accel * dt / 2.0]))
    b = bound.speed(np.array([0.05]), out=np.empty(1))
    after = bound.speed(np.array([0.05]) - b * dt, out=np.empty(1))
    np.testing.assert_allclose(after, b - accel * dt, rtol=1e-12)
