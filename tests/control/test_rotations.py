"""control.rotations: each form a policy writes, against Pinocchio's own conversions; the 6D
form the stack carries stays a rotation under convex combination; malformed rows refused."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.control.rotations import (
    ROTATION_DIMS,
    RotationError,
    matrices,
    rot6d_matrix,
    to_rot6d,
    written,
)


def _random_rotations(seed: int, n: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([pin.exp3(v) for v in rng.normal(size=(n, 3)) * 1.5])


def test_each_form_matches_pinocchio() -> None:
    rot = _random_rotations(0)
    rpy = written("rpy", rot)
    want = np.array([pin.rpy.rpyToMatrix(*r) for r in rpy])
    np.testing.assert_allclose(matrices("rpy", rpy), want, atol=1e-12)
    aa = written("axis_angle", rot)
    np.testing.assert_allclose(np.array([pin.exp3(v) for v in aa]), rot, atol=1e-12)
    np.testing.assert_allclose(matrices("axis_angle", aa), rot, atol=1e-12)
    q = written("quat", rot)  # x, y, z, w
    want = np.array([pin.Quaternion(w, x, y, z).toRotationMatrix() for x, y, z, w in q])
    np.testing.assert_allclose(want, rot, atol=1e-12)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(matrices("rot6d", to_rot6d(rot)), rot, atol=1e-12)


@pytest.mark.parametrize("kind", list(ROTATION_DIMS))
def test_every_form_round_trips(kind: str) -> None:
    rot = _random_rotations(1)
    rows = written(kind, rot)
    assert rows.shape == (rot.shape[0], ROTATION_DIMS[kind])
    np.testing.assert_allclose(matrices(kind, rows), rot, atol=1e-10)


def test_a_quaternion_of_either_sign_is_the_same_rotation_and_a_long_one_is_refused() -> None:
    q = written("quat", _random_rotations(2, 4))
    np.testing.assert_allclose(matrices("quat", -q), matrices("quat", q), atol=1e-12)
    np.testing.assert_allclose(matrices("quat", q * 1.04), matrices("quat", q), atol=1e-12)
    with pytest.raises(RotationError, match=r"action 1: quaternion norm 1\.200"):
        matrices("quat", np.vstack([q[0], q[1] * 1.2]))
    with pytest.raises(RotationError, match=r"quaternion norm 0\.000"):
        matrices("quat", np.zeros((1, 4)))


def test_a_degenerate_6d_rotation_is_refused() -> None:
    with pytest.raises(RotationError, match="degenerate"):
        rot6d_matrix([1, 0, 0, 2, 0, 0])  # parallel columns
    with pytest.raises(RotationError, match="degenerate"):
        rot6d_matrix([0, 0, 0, 0, 1, 0])
    with pytest.raises(RotationError, match=r"expected \[N, 4\] quat rows"):
        matrices("quat", np.zeros((2, 3)))


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(pin.log3(a.T @ b)))


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 8),
    spread=st.floats(0.0, 0.6),
)
def test_a_convex_combination_of_6d_rotations_is_a_rotation_among_them(
    seed: int, n: int, spread: float
) -> None:
    """What an ensemble does to poses: weights on the simplex over 6D rows, then Gram-Schmidt.
    The result is a rotation, and no farther from the first member than the members are from
    each other (plus the orthonormalization's bend, small for a spread under 0.6 rad)."""
    rng = np.random.default_rng(seed)
    base = pin.exp3(rng.normal(size=3))
    rots = np.array([base @ pin.exp3(rng.normal(size=3) * spread / np.sqrt(3)) for _ in range(n)])
    w = rng.dirichlet(np.ones(n))
    out = rot6d_matrix(w @ to_rot6d(rots))
    np.testing.assert_allclose(out.T @ out, np.eye(3), atol=1e-12)
    assert np.linalg.det(out) == pytest.approx(1.0, abs=1e-12)
    widest = max(_angle(a, b) for a in rots for b in rots)
    assert max(_angle(out, r) for r in rots) <= widest + 1e-9
