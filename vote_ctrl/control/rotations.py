"""Rotations as policies write them, to and from rotation matrices (base frame, batched).

Forms (``[policy] rotation``), each row one rotation:

- ``rpy`` ``[roll, pitch, yaw]`` rad, ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (the Bridge
  convention of the deltas);
- ``axis_angle`` ``[rx, ry, rz]``: the rotation vector (unit axis times angle, rad);
- ``quat`` ``[qx, qy, qz, qw]`` (scalar last), unit norm within :data:`QUAT_NORM_TOLERANCE`;
- ``rot6d`` ``[r00, r10, r20, r01, r11, r21]``: the first two columns of ``R`` (the continuous
  6D form); the third column is their cross product after Gram-Schmidt.

The stack carries rotations as ``rot6d`` (:func:`to_rot6d`): a convex combination of 6D
vectors, orthonormalized again (:func:`rot6d_matrix`), is a rotation near the ones combined,
where an average of angles or of quaternions of either sign is not.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from vote_ctrl.policy.settings import RotationKind

FloatArray = npt.NDArray[np.float64]

ROTATION_DIMS: dict[str, int] = {"rpy": 3, "axis_angle": 3, "quat": 4, "rot6d": 6}
"""Numbers per rotation of each form."""

QUAT_NORM_TOLERANCE = 0.05
"""A quaternion whose norm is farther than this from 1 is refused (not silently normalized):
it is a malformed output, not a rotation."""
ROT6D_MIN_NORM = 1e-3
"""A 6D rotation whose columns are shorter than this, or parallel within it, is degenerate."""


class RotationError(ValueError):
    """A row that is not a rotation of its form (the message names the row)."""


def _rpy_matrices(r: FloatArray) -> FloatArray:
    cr, sr = np.cos(r[:, 0]), np.sin(r[:, 0])
    cp, sp = np.cos(r[:, 1]), np.sin(r[:, 1])
    cy, sy = np.cos(r[:, 2]), np.sin(r[:, 2])
    out = np.empty((r.shape[0], 3, 3))
    out[:, 0, 0] = cy * cp
    out[:, 0, 1] = cy * sp * sr - sy * cr
    out[:, 0, 2] = cy * sp * cr + sy * sr
    out[:, 1, 0] = sy * cp
    out[:, 1, 1] = sy * sp * sr + cy * cr
    out[:, 1, 2] = sy * sp * cr - cy * sr
    out[:, 2, 0] = -sp
    out[:, 2, 1] = cp * sr
    out[:, 2, 2] = cp * cr
    return out


def _axis_angle_matrices(r: FloatArray) -> FloatArray:
    angle = np.linalg.norm(r, axis=1)
    small = angle < 1e-12
    axis = r / np.where(small, 1.0, angle)[:, None]
    k = np.zeros((r.shape[0], 3, 3))
    k[:, 0, 1], k[:, 0, 2] = -axis[:, 2], axis[:, 1]
    k[:, 1, 0], k[:, 1, 2] = axis[:, 2], -axis[:, 0]
    k[:, 2, 0], k[:, 2, 1] = -axis[:, 1], axis[:, 0]
    s, c = np.sin(angle)[:, None, None], (1.0 - np.cos(angle))[:, None, None]
    return np.eye(3) + s * k + c * (k @ k)


def _quat_matrices(r: FloatArray) -> FloatArray:
    norm = np.linalg.norm(r, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE)
    if bad.size:
        i = int(bad[0])
        raise RotationError(
            f"action {i}: quaternion norm {norm[i]:.3f}, expected 1 within {QUAT_NORM_TOLERANCE:g}"
        )
    x, y, z, w = (r / norm[:, None]).T
    out = np.empty((r.shape[0], 3, 3))
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - z * w)
    out[:, 0, 2] = 2 * (x * z + y * w)
    out[:, 1, 0] = 2 * (x * y + z * w)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - x * w)
    out[:, 2, 0] = 2 * (x * z - y * w)
    out[:, 2, 1] = 2 * (y * z + x * w)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _rot6d_matrices(r: FloatArray) -> FloatArray:
    a, b = r[:, 0:3], r[:, 3:6]
    na = np.linalg.norm(a, axis=1)
    e1 = a / np.where(na > 0, na, 1.0)[:, None]
    b_perp = b - np.sum(e1 * b, axis=1)[:, None] * e1
    nb = np.linalg.norm(b_perp, axis=1)
    bad = np.flatnonzero((na < ROT6D_MIN_NORM) | (nb < ROT6D_MIN_NORM * np.maximum(na, 1.0)))
    if bad.size:
        raise RotationError(
            f"action {int(bad[0])}: degenerate 6D rotation (a column is zero "
            "or the two are parallel)"
        )
    e2 = b_perp / nb[:, None]
    e3 = np.cross(e1, e2)
    return np.stack([e1, e2, e3], axis=2)


_TO_MATRICES = {
    "rpy": _rpy_matrices,
    "axis_angle": _axis_angle_matrices,
    "quat": _quat_matrices,
    "rot6d": _rot6d_matrices,
}


def matrices(kind: str, r: npt.ArrayLike) -> FloatArray:
    """Rotation matrices ``[N, 3, 3]`` of the rows ``r [N, dim]`` written in ``kind``.

    Raises:
        RotationError: a quaternion far from unit norm, a degenerate 6D rotation.
    """
    rows = np.asarray(r, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != ROTATION_DIMS[kind]:
        raise RotationError(f"expected [N, {ROTATION_DIMS[kind]}] {kind} rows, got {rows.shape}")
    return _TO_MATRICES[kind](rows)


def to_rot6d(rot: npt.ArrayLike) -> FloatArray:
    """``[N, 3, 3]`` rotations as 6D rows ``[N, 6]`` (their first two columns)."""
    m = np.asarray(rot, dtype=np.float64)
    return np.concatenate([m[:, :, 0], m[:, :, 1]], axis=1)


def rot6d_matrix(r6: npt.ArrayLike) -> FloatArray:
    """The rotation ``(3, 3)`` of one 6D row (Gram-Schmidt); RotationError when degenerate."""
    return _rot6d_matrices(np.asarray(r6, dtype=np.float64).reshape(1, 6))[0]


def written(kind: str, rot: npt.ArrayLike) -> FloatArray:
    """The inverse of :func:`matrices`: ``[N, 3, 3]`` rotations as rows of ``kind`` (rpy with
    pitch in [-pi/2, pi/2]; axis-angle with angle in [0, pi]; quaternions with qw >= 0)."""
    m = np.asarray(rot, dtype=np.float64)
    if kind == "rot6d":
        return to_rot6d(m)
    if kind == "rpy":
        pitch = np.arcsin(np.clip(-m[:, 2, 0], -1.0, 1.0))
        roll = np.arctan2(m[:, 2, 1], m[:, 2, 2])
        yaw = np.arctan2(m[:, 1, 0], m[:, 0, 0])
        return np.column_stack([roll, pitch, yaw])
    q = _matrix_quats(m)
    if kind == "quat":
        return q
    xyz, w = q[:, :3], np.clip(q[:, 3], -1.0, 1.0)
    angle = 2.0 * np.arccos(w)
    s = np.sqrt(np.maximum(1.0 - w * w, 0.0))
    scale = np.where(s > 1e-9, angle / np.where(s > 1e-9, s, 1.0), 2.0)
    return xyz * scale[:, None]


def _matrix_quats(m: FloatArray) -> FloatArray:
    """``[N, 3, 3]`` -> ``[N, 4]`` quaternions ``[x, y, z, w]``, ``w >= 0`` (Shepperd)."""
    out = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        t = np.trace(r)
        if t > 0:
            s = 2.0 * np.sqrt(t + 1.0)
            q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
        else:
            j = int(np.argmax(np.diag(r)))
            a, b = (j + 1) % 3, (j + 2) % 3
            s = 2.0 * np.sqrt(1.0 + r[j, j] - r[a, a] - r[b, b])
            q = [0.0, 0.0, 0.0, (r[b, a] - r[a, b]) / s]
            q[j], q[a], q[b] = s / 4, (r[a, j] + r[j, a]) / s, (r[b, j] + r[j, b]) / s
        qa = np.asarray(q)
        out[i] = -qa if qa[3] < 0 else qa
    return out


__all__ = [
    "QUAT_NORM_TOLERANCE",
    "ROTATION_DIMS",
    "RotationError",
    "RotationKind",
    "matrices",
    "rot6d_matrix",
    "to_rot6d",
    "written",
]
