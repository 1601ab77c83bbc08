"""End-effector stage: a policy action -> the next commanded TCP target pose and finger target.

Action convention (BridgeData V2 / SimplerEnv WidowX), ``a = [dx, dy, dz, droll, dpitch, dyaw,
gripper]``:

- Translation ``d`` (m) along the BASE frame axes; rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)``
  (rad) about the base frame axes, pivoting about the current target TCP point ``p``.
- The delta applies to the previous COMMANDED target ``T_prev`` (never the measured pose):
  ``T_next = T(p) [R | d] T(-p) T_prev``, i.e. ``p_next = p_prev + d`` and
  ``R_next = R @ R_prev``.
- Per-step clip, ``per_axis`` (Bridge, the default): each of dx, dy, dz to +-max_step_m and
  each of droll, dpitch, dyaw to +-max_step_rad, independently. ``norm``: the translation
  (rotation) vector is scaled down to that norm, keeping its direction.
- The clipped target position is then clamped into the TCP workspace box (flagged).
- Gripper: an absolute command, ``gripper_open_value`` (1.0 for Bridge) = open. With
  ``binarize_gripper`` (WidowX) the open fraction is 1 when it is >= ``gripper_threshold``,
  else 0; otherwise it is clipped to [0, 1]. Finger target (m) =
  ``closed_m + open_fraction * (open_m - closed_m)``.

Non-finite or wrongly shaped input raises ValueError and leaves the stage unchanged. The stage
reuses preallocated buffers (only Pinocchio's ``rpyToMatrix`` returns a new 3x3 per call);
:meth:`EndEffectorStage.apply` returns the stage's own :class:`EETarget`, valid until the next
call (use ``.copy()`` to keep one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.control.rotations import RotationError, rot6d_matrix
from vote_ctrl.control.vectors import rigid_transform
from vote_ctrl.robot.description import ActionSpec, Box, GripperSpec, StepClip
from vote_ctrl.robot.model import Robot

FloatArray = npt.NDArray[np.float64]


@dataclass(slots=True)
class EETarget:
    """Output of one EE step (base frame).

    Attributes:
        pose: (4, 4) commanded TCP target pose (m).
        finger_m: left finger position target (m); the right finger mirrors it.
        open_fraction: gripper command actually used, in [0, 1] (1 = open).
        translation_clipped: the translation delta hit the per-step limit.
        rotation_clipped: the rotation delta hit the per-step limit.
        workspace_clamped: the target position was pulled back into the workspace box.
    """

    pose: FloatArray = field(default_factory=lambda: np.eye(4))
    finger_m: float = 0.0
    open_fraction: float = 1.0
    translation_clipped: bool = False
    rotation_clipped: bool = False
    workspace_clamped: bool = False

    @property
    def position_m(self) -> FloatArray:
        """View of the target TCP position (3,)."""
        return self.pose[:3, 3]

    @property
    def rotation(self) -> FloatArray:
        """View of the target TCP rotation matrix (3, 3)."""
        return self.pose[:3, :3]

    @property
    def clipped(self) -> bool:
        """Any limit (step clip or workspace clamp) changed the action."""
        return self.translation_clipped or self.rotation_clipped or self.workspace_clamped

    def copy(self) -> EETarget:
        return EETarget(
            pose=self.pose.copy(),
            finger_m=self.finger_m,
            open_fraction=self.open_fraction,
            translation_clipped=self.translation_clipped,
            rotation_clipped=self.rotation_clipped,
            workspace_clamped=self.workspace_clamped,
        )


def _clip(vec: FloatArray, limit: float, mode: StepClip) -> bool:
    """Clip ``vec`` (3,) in place per axis or on its norm; True when it changed."""
    if mode == "per_axis":
        if float(np.abs(vec).max()) <= limit:
            return False
        np.clip(vec, -limit, limit, out=vec)
        return True
    norm = math.sqrt(float(vec @ vec))
    if norm <= limit:
        return False
    vec *= limit / norm
    return True


class EndEffectorStage:
    """Stateful Bridge-convention action integrator holding the previous commanded target.

    Call :meth:`reset` with the measured TCP pose before the first :meth:`apply`.
    """

    def __init__(
        self,
        action: ActionSpec,
        workspace: Box,
        gripper: GripperSpec,
        *,
        binarize_gripper: bool | None = None,
    ) -> None:
        """Args:
        action: per-step limits, clip mode, gripper threshold and sense.
        workspace: box (base frame, m) the target position is clamped into.
        gripper: finger mapping (closed_m, open_m).
        binarize_gripper: override ``action.binarize_gripper`` when not None.
        """
        self.max_step_m = action.max_step_m
        self.max_step_rad = action.max_step_rad
        self.step_clip: StepClip = action.step_clip
        self.binarize_gripper = (
            action.binarize_gripper if binarize_gripper is None else binarize_gripper
        )
        self.gripper_threshold = action.gripper_threshold
        self.gripper_open_value = action.gripper_open_value
        self.lo_m = np.array(workspace.lo_m, dtype=np.float64)
        self.hi_m = np.array(workspace.hi_m, dtype=np.float64)
        self.finger_closed_m = gripper.closed_m
        self.finger_open_m = gripper.open_m

        self._target = np.eye(4)
        self._has_target = False
        self._d = np.zeros(3)
        self._rpy = np.zeros(3)
        self._r_next = np.eye(3)
        self._p = np.zeros(3)
        self._out = EETarget()

    @classmethod
    def from_robot(cls, robot: Robot, *, binarize_gripper: bool | None = None) -> EndEffectorStage:
        """A stage with the robot's action convention, TCP workspace box and gripper."""
        return cls(
            robot.action,
            robot.workspace.tcp,
            robot.gripper,
            binarize_gripper=binarize_gripper,
        )

    @property
    def target(self) -> FloatArray:
        """Copy of the current commanded target pose (4, 4); ValueError before reset()."""
        if not self._has_target:
            raise ValueError("no target yet: call reset(pose) with the measured TCP pose first")
        return self._target.copy()

    def reset(self, pose: npt.ArrayLike) -> None:
        """Start from ``pose`` (4, 4), the measured TCP pose in the base frame.

        The pose is taken as is (not clamped); a pose outside the workspace box is pulled into
        it by the next :meth:`apply` (flagged ``workspace_clamped``).
        """
        self._target[:] = rigid_transform("pose", pose)
        self._has_target = True

    def apply(self, action: npt.ArrayLike) -> EETarget:
        """Integrate one action into the commanded target; returns the stage's own result.

        Raises:
            ValueError: action is not 7 finite numbers, or reset() was never called. The
                commanded target is unchanged then.
        """
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a.tolist()}")
        if not self._has_target:
            raise ValueError("no target yet: call reset(pose) with the measured TCP pose first")

        out = self._out
        d, rpy, p = self._d, self._rpy, self._p
        d[:] = a[0:3]
        rpy[:] = a[3:6]
        out.translation_clipped = _clip(d, self.max_step_m, self.step_clip)
        out.rotation_clipped = _clip(rpy, self.max_step_rad, self.step_clip)

        # Rotation about the target point in base axes: the position only translates.
        # pin.rpy.rpyToMatrix(r, p, y) = Rz(y) Ry(p) Rx(r); it allocates one 3x3 but is faster
        # than writing the nine entries into a preallocated matrix from Python.
        r = pin.rpy.rpyToMatrix(float(rpy[0]), float(rpy[1]), float(rpy[2]))
        np.matmul(r, self._target[:3, :3], out=self._r_next)
        np.add(self._target[:3, 3], d, out=p)
        np.clip(p, self.lo_m, self.hi_m, out=self._target[:3, 3])
        out.workspace_clamped = bool((self._target[:3, 3] != p).any())
        self._target[:3, :3] = self._r_next

        g = float(a[6])
        open_fraction = g if self.gripper_open_value == 1.0 else 1.0 - g
        if self.binarize_gripper:
            open_fraction = 1.0 if open_fraction >= self.gripper_threshold else 0.0
        else:
            open_fraction = min(max(open_fraction, 0.0), 1.0)
        out.open_fraction = open_fraction
        out.finger_m = self.finger_closed_m + open_fraction * (
            self.finger_open_m - self.finger_closed_m
        )
        out.pose[:] = self._target
        return out

    def delta_to(self, pose_action: npt.ArrayLike) -> FloatArray:
        """The Bridge action ``[d (3), rpy (3), g]`` that moves the commanded target to the
        absolute pose ``pose_action [x, y, z, r6 (6), g]`` (m, base frame; the rotation's 6D
        form, orthonormalized here): so an absolute pose passes the same per-step clip and
        workspace clamp as a delta (:meth:`apply`). ValueError: malformed, or no target yet.
        """
        a = np.asarray(pose_action, dtype=np.float64)
        if a.shape != (10,) or not np.isfinite(a).all():
            raise ValueError(f"a pose action is 10 finite numbers, got {a.tolist()}")
        if not self._has_target:
            raise ValueError("no target yet: call reset(pose) with the measured TCP pose first")
        try:
            rot = rot6d_matrix(a[3:9])
        except RotationError as exc:
            raise ValueError(str(exc)) from None
        out = np.empty(ACTION_DIM)
        out[0:3] = a[0:3] - self._target[:3, 3]
        out[3:6] = pin.rpy.matrixToRpy(rot @ self._target[:3, :3].T)
        out[6] = a[9]
        return out
