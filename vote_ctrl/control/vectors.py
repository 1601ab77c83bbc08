"""Array helpers shared by the control stages.

- :func:`joint_vector`: the one shape / finiteness check for joint vectors handed to the IK,
  the smoother, the safety filter and the servo path.
- :func:`rigid_transform`: the one check for a (4, 4) pose (the EE stage's start, the IK's
  target).
- :class:`BrakingBound`: the braking (stopping) speed bound of the smoother's target
  velocities and of the filter's position barriers.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def joint_vector(name: str, value: npt.ArrayLike, n: int, *, finite: bool = True) -> FloatArray:
    """``value`` as a float64 array of shape ``(n,)`` (no copy when it already is one).

    ``finite=False`` leaves NaN/inf to the caller (a stage that turns them into a brake or a
    fault instead of a ValueError).

    Raises:
        ValueError: ``"<name> must have shape (n,), got <shape>"``, or with ``finite``
            ``"<name> contains NaN or inf: [...]"``.
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if finite and not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    return arr


ORTHONORMAL_TOLERANCE = 1e-6
"""Largest entry of ``|R^T R - I|`` accepted in a rotation matrix."""
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def rigid_transform(name: str, value: npt.ArrayLike) -> FloatArray:
    """``value`` as a float64 (4, 4) homogeneous transform (no copy when it already is one).

    Raises:
        ValueError: ``"<name> must have shape (4, 4), got <shape>"``, ``"<name> contains NaN
            or inf"``, or ``"<name> is not a rigid transform ..."`` when the rotation block is
            not orthonormal with determinant +1 or the last row is not exactly [0, 0, 0, 1].
    """
    t = np.asarray(value, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {t.shape}")
    if not np.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf")
    r = t[:3, :3]
    if (
        np.abs(r.T @ r - np.eye(3)).max() > ORTHONORMAL_TOLERANCE
        or np.linalg.det(r) <= 0.0
        or not np.array_equal(t[3], _LAST_ROW)
    ):
        raise ValueError(
            f"{name} is not a rigid transform (rotation not orthonormal with determinant +1, "
            "or last row not [0, 0, 0, 1])"
        )
    return t


class BrakingBound:
    """Largest speed from which a stop fits within a distance, per element.

    Stopping model: from speed ``v >= 0`` the stop takes ``d(v) = v^2 / (2 a) + c v / a``,
    so the bound is its inverse, ``v(d) = -c + sqrt(c^2 + 2 a d)`` (increasing, ``v(0) = 0``).
    Two stages use it with their own ``a`` and ``c``:

    - the smoother (jerk-limited stop from zero acceleration): ``a`` = the acceleration limit,
      ``c = a^2 / (2 j)`` (the jerk ramp);
    - the safety filter (a stop that decelerates by ``A dt`` per servo tick): ``a = A``,
      ``c = A dt / 2`` (half a tick).

    Args:
        a: deceleration(s) (> 0), scalar or array.
        c: the model's offset ``c`` (>= 0), same shape.
    """

    def __init__(self, a: npt.ArrayLike, c: npt.ArrayLike) -> None:
        self.a = np.asarray(a, dtype=np.float64)
        self.c = np.asarray(c, dtype=np.float64)
        self._c2 = self.c * self.c
        self._two_a = 2.0 * self.a

    def speed(self, d: FloatArray, out: FloatArray) -> FloatArray:
        """``out = v(d)`` for distances ``d >= 0`` (``out`` may be ``d``); no allocation."""
        np.multiply(d, self._two_a, out=out)
        out += self._c2
        np.sqrt(out, out=out)
        out -= self.c
        return out
