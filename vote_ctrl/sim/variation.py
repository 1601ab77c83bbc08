"""Scene variation as data (``[scene]``): lights, the policy camera, the table colour and the
placement rectangle, drawn per episode from its seed.

A :class:`SceneVariation` holds the ranges; :meth:`SceneVariation.draw` turns an episode seed
into a :class:`SceneDraw` (numbers only, from a stream of its own so the episode's object
placement is unchanged), and :meth:`SceneDraw.apply` writes it into a MuJoCo model whose scene
file values it was given (:class:`SceneBase`), so draws never accumulate. Rendering reads these
model fields at each frame (lights, camera pose and field of view, material colours); physics
reads none of them. The same seed gives the same draw in the control process and in the policy
worker. :func:`varied_task` scales the task's placement rectangle (both processes apply it to
the task they draw episodes from).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from vote_ctrl.config import SceneVariationConfig
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.sim.tasks import TaskSpec

FloatArray = npt.NDArray[np.float64]

LIMITS: dict[str, tuple[float, float]] = {
    "light_scale": (0.0, 4.0),
    "light_tilt_deg": (0.0, 60.0),
    "light_tint": (0.0, 0.9),
    "camera_shift_m": (0.0, 0.3),
    "camera_rotate_deg": (0.0, 30.0),
    "camera_fovy_deg": (-30.0, 30.0),
    "table_tint": (0.0, 0.9),
    "placement_scale": (0.1, 3.0),
}
"""What each ``[scene]`` range may span."""
_STREAM = 0x5CE7E
"""Seeds the variation's own random stream (next to the episode seed)."""


class SceneVariationError(VoteCtrlError):
    """A ``[scene]`` range that is not ``[lo, hi]`` inside its limits."""


def _vec3(v: npt.ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64)
    return (float(a[0]), float(a[1]), float(a[2]))


def _unit(rng: np.random.Generator) -> FloatArray:
    v = rng.normal(size=3)
    return v / (np.linalg.norm(v) or 1.0)


def _axis_angle_quat(axis: FloatArray, angle_rad: float) -> FloatArray:
    h = angle_rad / 2.0
    return np.array([math.cos(h), *(math.sin(h) * axis)])


def _rotate(v: FloatArray, axis: FloatArray, angle_rad: float) -> FloatArray:
    """``v`` rotated by ``angle_rad`` about unit ``axis`` (Rodrigues)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return v * c + np.cross(axis, v) * s + axis * np.dot(axis, v) * (1 - c)


@dataclass(frozen=True)
class SceneBase:
    """The scene file's values of what a draw changes (copied once from a fresh model)."""

    light_diffuse: FloatArray
    light_dir: FloatArray
    light_directional: npt.NDArray[np.bool_]
    headlight_diffuse: FloatArray
    headlight_ambient: FloatArray
    cam_pos: FloatArray
    cam_quat: FloatArray
    cam_fovy: FloatArray
    mat_rgba: FloatArray
    table_mat: int

    @classmethod
    def of(cls, model: mujoco.MjModel) -> SceneBase:
        table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "table")
        return cls(
            np.array(model.light_diffuse),
            np.array(model.light_dir),
            np.array(model.light_type == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
            if hasattr(model, "light_type")
            else np.array(model.light_directional, dtype=bool),
            np.array(model.vis.headlight.diffuse),
            np.array(model.vis.headlight.ambient),
            np.array(model.cam_pos),
            np.array(model.cam_quat),
            np.array(model.cam_fovy),
            np.array(model.mat_rgba),
            int(table),
        )


@dataclass(frozen=True)
class SceneDraw:
    """One episode's numbers (see :class:`~vote_ctrl.config.SceneVariationConfig`)."""

    light_scale: float = 1.0
    light_tilt_rad: float = 0.0
    light_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    light_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    camera_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_rotate_rad: float = 0.0
    camera_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    camera_fovy_deg: float = 0.0
    table_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def is_identity(self) -> bool:
        return self == SceneDraw()

    def apply(self, model: mujoco.MjModel, base: SceneBase, camera_id: int) -> None:
        """Write this draw into ``model`` (from ``base``, the scene file's values); only
        ``camera_id`` (the policy's camera) is moved."""
        tint = np.array(self.light_tint)
        model.light_diffuse[:] = np.clip(base.light_diffuse * self.light_scale * tint, 0.0, 1.0)
        dirs = np.array(base.light_dir)
        if self.light_tilt_rad:
            axis = np.array(self.light_axis)
            for i in np.flatnonzero(base.light_directional):
                dirs[i] = _rotate(dirs[i], axis, self.light_tilt_rad)
        model.light_dir[:] = dirs
        model.vis.headlight.diffuse[:] = np.clip(
            base.headlight_diffuse * self.light_scale * tint, 0.0, 1.0
        )
        model.vis.headlight.ambient[:] = np.clip(
            base.headlight_ambient * self.light_scale * tint, 0.0, 1.0
        )
        model.cam_pos[:] = base.cam_pos
        model.cam_quat[:] = base.cam_quat
        model.cam_fovy[:] = base.cam_fovy
        if camera_id >= 0:
            model.cam_pos[camera_id] = base.cam_pos[camera_id] + np.array(self.camera_shift)
            if self.camera_rotate_rad:
                q = np.empty(4)
                turn = _axis_angle_quat(np.array(self.camera_axis), self.camera_rotate_rad)
                mujoco.mju_mulQuat(q, base.cam_quat[camera_id], turn)
                model.cam_quat[camera_id] = q
            model.cam_fovy[camera_id] = float(
                np.clip(base.cam_fovy[camera_id] + self.camera_fovy_deg, 5.0, 170.0)
            )
        model.mat_rgba[:] = base.mat_rgba
        if base.table_mat >= 0:
            rgba = base.mat_rgba[base.table_mat].copy()
            rgba[:3] = np.clip(rgba[:3] * np.array(self.table_tint), 0.0, 1.0)
            model.mat_rgba[base.table_mat] = rgba


@dataclass(frozen=True)
class SceneVariation:
    """The ``[scene]`` ranges, checked (see the module docstring)."""

    config: SceneVariationConfig = dataclasses.field(default_factory=SceneVariationConfig)

    def __post_init__(self) -> None:
        for name, (lo_limit, hi_limit) in LIMITS.items():
            lo, hi = getattr(self.config, name)
            if not lo <= hi:
                raise SceneVariationError(
                    f"scene.{name}: expected [lo, hi] with lo <= hi, got [{lo}, {hi}]"
                )
            if lo < lo_limit or hi > hi_limit:
                raise SceneVariationError(
                    f"scene.{name}: [{lo}, {hi}] leaves [{lo_limit}, {hi_limit}]"
                )

    @property
    def is_identity(self) -> bool:
        return self.config == SceneVariationConfig()

    def draw(self, seed: int) -> SceneDraw:
        """The draw of episode ``seed`` (its own stream: the episode's placement is unchanged)."""
        if self.is_identity:
            return SceneDraw()
        rng = np.random.default_rng([int(seed), _STREAM])
        c = self.config

        def u(r: list[float]) -> float:
            return float(rng.uniform(r[0], r[1])) if r[0] != r[1] else float(r[0])

        def tint(amount: float) -> tuple[float, float, float]:
            return _vec3(1.0 + amount * rng.choice([-1.0, 1.0], size=3))

        shift = u(c.camera_shift_m) * _unit(rng)
        return SceneDraw(
            light_scale=u(c.light_scale),
            light_tilt_rad=math.radians(u(c.light_tilt_deg)),
            light_axis=_vec3(_unit(rng)),
            light_tint=tint(u(c.light_tint)),
            camera_shift=_vec3(shift),
            camera_rotate_rad=math.radians(u(c.camera_rotate_deg)),
            camera_axis=_vec3(_unit(rng)),
            camera_fovy_deg=u(c.camera_fovy_deg),
            table_tint=tint(u(c.table_tint)),
        )


def varied_task(task: TaskSpec, config: SceneVariationConfig) -> TaskSpec:
    """``task`` marked with ``scene.placement_scale`` (its lower bound: a task has one
    rectangle for all episodes); :func:`~vote_ctrl.sim.scene.task_for_robot` applies it
    wherever episodes are drawn."""
    scale = float(config.placement_scale[0])
    return (
        task if scale == task.placement_scale else dataclasses.replace(task, placement_scale=scale)
    )
