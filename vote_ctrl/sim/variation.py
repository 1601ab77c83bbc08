"""Scene variation as data (``[scene]``): lights, the policy camera, the table's colour and
texture, the objects' colours, distractor objects and the placement rectangle, drawn per
episode from its seed.

A :class:`SceneVariation` holds the ranges; :meth:`SceneVariation.draw` turns an episode seed
into a :class:`SceneDraw` (numbers only, from a stream of its own so the episode's object
placement is unchanged), and :meth:`SceneDraw.apply` writes it into a MuJoCo model whose scene
file values it was given (:class:`SceneBase`), so draws never accumulate. Rendering reads these
model fields at each frame (lights, camera pose and field of view, material colours); physics
reads none of them. The same seed gives the same draw in the control process and in the policy
worker. :func:`varied_task` scales the task's placement rectangle (both processes apply it to
the task they draw episodes from).

Distractors and table textures need bodies and materials in the model: :func:`add_to_spec`
adds them when the scene is built (``build_scene(variation=...)``) for the model that renders
the policy's images. A distractor slot is a static body with one box, one cylinder and one
sphere geom, none of which collides (``contype = conaffinity = 0``): distractors are seen by the
policy's cameras (main and wrist), never touched, so the physics and the expert are the ones of
the scene as written. Unused slots are parked below the floor and transparent. Distractors
stand on the table top (z = 0) inside the task's placement rectangle widened by
:data:`DISTRACTOR_MARGIN_M`, at least :data:`DISTRACTOR_GAP_M` clear of the episode's objects
and of each other; colours closer than :data:`COLOR_CLEARANCE` (rgb distance) to a task
object's colour are not drawn, so a distractor never looks like the instructed cube.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np
import numpy.typing as npt

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.resources import data_dir
from vote_ctrl.sim.settings import SceneVariationConfig
from vote_ctrl.sim.tasks import BOWL_NAME, Episode, TaskSpec

if TYPE_CHECKING:
    from vote_ctrl.sim.scene import SimScene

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
    "object_tint": (0.0, 0.9),
    "distractors": (0.0, 6.0),
    "distractor_size_m": (0.005, 0.04),
}
"""What each ``[scene]`` range may span."""
_STREAM = 0x5CE7E
"""Seeds the variation's own random stream (next to the episode seed)."""
_SHAPES = ("box", "cylinder", "sphere")
_SHAPE_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
}
_PARK_M = (0.0, 0.0, -5.0)
"""Where an unused distractor slot waits (below the floor, base frame, m)."""
DISTRACTOR_MARGIN_M = 0.04
"""Distractors may stand this far outside the task's placement rectangle (m)."""
DISTRACTOR_GAP_M = 0.02
"""Clearance between a distractor's footprint and any other footprint (m)."""
COLOR_CLEARANCE = 0.25
"""A palette colour within this rgb distance of a task object's colour is not drawn."""
_PLACE_ATTEMPTS = 200
TEXTURES = ("checker", "grain")
"""The table textures besides ``plain`` (the table material as written)."""


def distractor_name(i: int) -> str:
    """The body of distractor slot ``i``."""
    return f"distractor_{i}"


def texture_material(texture: str) -> str:
    """The table material of texture ``texture`` (``table_<texture>``)."""
    return f"table_{texture}"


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
    """The scene file's values of what a draw changes (copied once from a fresh model), and
    where the variation's own bodies and materials are (-1 / empty when absent)."""

    light_diffuse: FloatArray
    light_dir: FloatArray
    light_directional: npt.NDArray[np.bool_]
    headlight_diffuse: FloatArray
    headlight_ambient: FloatArray
    cam_pos: FloatArray
    cam_quat: FloatArray
    cam_fovy: FloatArray
    mat_rgba: FloatArray
    geom_rgba: FloatArray
    geom_size: FloatArray
    body_pos: FloatArray
    body_quat: FloatArray
    table_mat: int
    table_geom: int
    texture_mats: dict[str, int]
    object_geoms: tuple[int, ...]
    slots: tuple[tuple[int, dict[str, int]], ...]
    """Per distractor slot: its body and its geom of each shape."""

    @classmethod
    def of_scene(cls, scene: SimScene) -> SceneBase:
        """:meth:`of` ``scene``'s model, its task objects' geoms tinted by ``object_tint``."""
        return cls.of(scene.model, tuple(o.body_id for o in scene.objects))

    @classmethod
    def of(cls, model: mujoco.MjModel, object_bodies: tuple[int, ...] = ()) -> SceneBase:
        """The values of ``model`` as compiled; ``object_bodies``: the task's bodies (their
        geoms take ``object_tint``)."""
        obj = mujoco.mjtObj
        table = mujoco.mj_name2id(model, obj.mjOBJ_MATERIAL, "table")
        mats = {
            t: mujoco.mj_name2id(model, obj.mjOBJ_MATERIAL, texture_material(t)) for t in TEXTURES
        }
        bodies = set(object_bodies)
        slots: list[tuple[int, dict[str, int]]] = []
        while (b := mujoco.mj_name2id(model, obj.mjOBJ_BODY, distractor_name(len(slots)))) >= 0:
            geoms = {
                shape: mujoco.mj_name2id(
                    model, obj.mjOBJ_GEOM, f"{distractor_name(len(slots))}_{shape}"
                )
                for shape in _SHAPES
            }
            slots.append((int(b), geoms))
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
            np.array(model.geom_rgba),
            np.array(model.geom_size),
            np.array(model.body_pos),
            np.array(model.body_quat),
            int(table),
            int(mujoco.mj_name2id(model, obj.mjOBJ_GEOM, "table")),
            {t: int(i) for t, i in mats.items() if i >= 0},
            tuple(g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies),
            tuple(slots),
        )


@dataclass(frozen=True)
class Distractor:
    """One distractor of an episode: ``shape``, ``rgb``, ``half_size_m`` (box half edge,
    cylinder radius and half height, sphere radius), centre ``xy_m`` on the table (base frame)
    and ``yaw_rad`` about z."""

    shape: str
    rgb: tuple[float, float, float]
    half_size_m: float
    xy_m: tuple[float, float]
    yaw_rad: float


@dataclass(frozen=True)
class SceneDraw:
    """One episode's numbers (see :class:`~vote_ctrl.sim.settings.SceneVariationConfig`)."""

    light_scale: float = 1.0
    light_tilt_rad: float = 0.0
    light_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    light_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    camera_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_rotate_rad: float = 0.0
    camera_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    camera_fovy_deg: float = 0.0
    table_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    object_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    table_texture: str = "plain"
    distractors: tuple[Distractor, ...] = ()

    @property
    def is_identity(self) -> bool:
        return self == SceneDraw()

    def apply(self, model: mujoco.MjModel, base: SceneBase, camera_id: int) -> None:
        """Write this draw into ``model`` (from ``base``, the scene file's values); only
        ``camera_id`` (the policy's camera) is moved. A draw the scene was not built for
        (a texture or more distractors than it has) is refused before anything is written."""
        if self.table_texture != "plain" and self.table_texture not in base.texture_mats:
            raise SceneVariationError(
                f"scene.table_textures: {self.table_texture!r} drawn but the scene was built "
                "without it (build_scene(variation=...))"
            )
        if len(self.distractors) > len(base.slots):
            raise SceneVariationError(
                f"scene.distractors: {len(self.distractors)} drawn but the scene has "
                f"{len(base.slots)} slots (build_scene(variation=...))"
            )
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
        table_mat = base.texture_mats.get(self.table_texture, base.table_mat)
        if table_mat >= 0:
            rgba = base.mat_rgba[table_mat].copy()
            rgba[:3] = np.clip(rgba[:3] * np.array(self.table_tint), 0.0, 1.0)
            model.mat_rgba[table_mat] = rgba
        if base.table_geom >= 0 and base.table_mat >= 0:
            model.geom_matid[base.table_geom] = table_mat
        model.geom_rgba[:] = base.geom_rgba
        tint = np.array(self.object_tint)
        for g in base.object_geoms:
            model.geom_rgba[g, :3] = np.clip(base.geom_rgba[g, :3] * tint, 0.0, 1.0)
        self._place_distractors(model, base)

    def _place_distractors(self, model: mujoco.MjModel, base: SceneBase) -> None:
        model.geom_size[:] = base.geom_size
        for i, (body, geoms) in enumerate(base.slots):
            model.body_pos[body] = base.body_pos[body]
            model.body_quat[body] = base.body_quat[body]
            if i >= len(self.distractors):
                continue
            d = self.distractors[i]
            s = d.half_size_m
            model.body_pos[body] = (d.xy_m[0], d.xy_m[1], s)
            model.body_quat[body] = _axis_angle_quat(np.array([0.0, 0.0, 1.0]), d.yaw_rad)
            g = geoms[d.shape]
            model.geom_rgba[g] = (*d.rgb, 1.0)
            model.geom_size[g] = {"box": (s, s, s), "cylinder": (s, s, 0.0)}.get(
                d.shape, (s, 0.0, 0.0)
            )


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
        lo, hi = self.config.distractors
        if lo != int(lo) or hi != int(hi):
            raise SceneVariationError(
                f"scene.distractors: expected whole numbers [lo, hi], got [{lo}, {hi}]"
            )

    @property
    def distractor_slots(self) -> int:
        """How many distractor bodies the scene needs (the range's upper bound)."""
        return int(self.config.distractors[1])

    @property
    def textures(self) -> tuple[str, ...]:
        """The table textures the scene needs besides ``plain``."""
        return tuple(t for t in TEXTURES if t in self.config.table_textures)

    @property
    def is_identity(self) -> bool:
        return self.config == SceneVariationConfig()

    def draw(self, seed: int, episode: Episode | None = None) -> SceneDraw:
        """The draw of episode ``seed`` (its own stream: the episode's placement is unchanged).
        Distractors need ``episode`` (its objects are kept clear, its task's placement
        rectangle is where they stand); without it none are drawn."""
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
            # drawn after the keys above: adding these kept their earlier draws
            object_tint=tint(u(c.object_tint)),
            table_texture=str(c.table_textures[int(rng.integers(len(c.table_textures)))]),
            distractors=_distractors(rng, c, episode),
        )


def varied_task(task: TaskSpec, config: SceneVariationConfig) -> TaskSpec:
    """``task`` marked with ``scene.placement_scale`` (its lower bound: a task has one
    rectangle for all episodes); :func:`~vote_ctrl.sim.scene.task_for_robot` applies it
    wherever episodes are drawn."""
    scale = float(config.placement_scale[0])
    return (
        task if scale == task.placement_scale else dataclasses.replace(task, placement_scale=scale)
    )


def _footprints(episode: Episode) -> list[tuple[float, float, float]]:
    """``(x, y, radius)`` of each object of ``episode`` (m): a cube's circumscribed circle,
    the bowl's outer radius."""
    task = episode.task
    cube_r = task.cubes.half_size_m * math.sqrt(2.0)
    out = []
    for pose in episode.objects:
        r = task.bowl.outer_radius_m if task.bowl is not None and pose.name == BOWL_NAME else cube_r
        out.append((float(pose.pos_m[0]), float(pose.pos_m[1]), r))
    return out


def _palette(config: SceneVariationConfig, episode: Episode) -> list[tuple[float, float, float]]:
    """The distractor colours far enough from every task object's colour."""
    task = episode.task
    taken = [np.array(c.rgba[:3]) for c in task.cubes.cubes]
    if task.bowl is not None:
        taken.append(np.array(task.bowl.rgba[:3]))
    return [
        _vec3(c)
        for c in config.distractor_colors
        if all(np.linalg.norm(np.array(c) - t) >= COLOR_CLEARANCE for t in taken)
    ]


def _distractors(
    rng: np.random.Generator, c: SceneVariationConfig, episode: Episode | None
) -> tuple[Distractor, ...]:
    lo, hi = int(c.distractors[0]), int(c.distractors[1])
    count = int(rng.integers(lo, hi + 1)) if hi > lo else lo
    if count == 0 or episode is None:
        return ()
    colors = _palette(c, episode)
    if not colors:
        raise SceneVariationError(
            f"scene.distractor_colors: every colour is within {COLOR_CLEARANCE} of a colour of "
            f"task {episode.task.name!r}'s objects"
        )
    p = episode.task.placement
    x0, x1 = p.x_m[0] - DISTRACTOR_MARGIN_M, p.x_m[1] + DISTRACTOR_MARGIN_M
    y0, y1 = p.y_m[0] - DISTRACTOR_MARGIN_M, p.y_m[1] + DISTRACTOR_MARGIN_M
    taken = _footprints(episode)
    out: list[Distractor] = []
    for _ in range(count):
        shape = str(c.distractor_shapes[int(rng.integers(len(c.distractor_shapes)))])
        rgb = colors[int(rng.integers(len(colors)))]
        size = float(rng.uniform(c.distractor_size_m[0], c.distractor_size_m[1]))
        radius = size * math.sqrt(2.0)
        for _ in range(_PLACE_ATTEMPTS):
            x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
            if all(
                math.hypot(x - tx, y - ty) >= radius + tr + DISTRACTOR_GAP_M for tx, ty, tr in taken
            ):
                break
        else:
            continue  # no room left for this one (documented: the count is an upper bound then)
        taken.append((x, y, radius))
        out.append(Distractor(shape, rgb, size, (x, y), float(rng.uniform(-math.pi, math.pi))))
    return tuple(out)


def add_to_spec(spec: mujoco.MjSpec, variation: SceneVariation) -> None:
    """Add the bodies and materials ``variation`` draws into (``build_scene`` calls this):
    :attr:`SceneVariation.distractor_slots` distractor slots and a table material per
    texture of :attr:`SceneVariation.textures`. Adds nothing for a variation without them."""
    if variation.textures:
        table = spec.material("table")
        rgb = np.ones(3) if table is None else np.array(table.rgba[:3])
        for texture in variation.textures:
            # the material is white: its colour is the texture's (the table's, and darker)
            args: dict[str, object] = {
                "name": f"variation_{texture}",
                "type": mujoco.mjtTexture.mjTEXTURE_2D,
                "width": 128,
                "height": 128,
            }
            if texture == "checker":
                args |= {
                    "builtin": mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                    "rgb1": list(rgb),
                    "rgb2": list(rgb * 0.78),
                }
            else:  # grain: the table's colour with random darker specks
                args |= {
                    "builtin": mujoco.mjtBuiltin.mjBUILTIN_FLAT,
                    "rgb1": list(rgb),
                    "mark": mujoco.mjtMark.mjMARK_RANDOM,
                    "random": 0.25,
                    "markrgb": list(rgb * 0.6),
                }
            spec.add_texture(**args)
            mat = spec.add_material(name=texture_material(texture), rgba=[1.0, 1.0, 1.0, 1.0])
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"variation_{texture}"
            mat.texrepeat = [6.0, 6.0] if texture == "checker" else [2.0, 2.0]
            if table is not None:
                mat.specular, mat.shininess = table.specular, table.shininess
    largest = float(variation.config.distractor_size_m[1])
    for i in range(variation.distractor_slots):
        body = spec.worldbody.add_body(name=distractor_name(i), pos=list(_PARK_M))
        for shape in _SHAPES:
            body.add_geom(
                name=f"{distractor_name(i)}_{shape}",
                type=_SHAPE_TYPES[shape],
                size=[largest, largest, largest],
                rgba=[0.5, 0.5, 0.5, 0.0],
                contype=0,
                conaffinity=0,
                mass=0.01,
            )


_WORD_KEYS = ("table_textures", "distractor_shapes")
"""``[scene]`` keys whose ``--shift`` value is a word (a one-element list)."""


def shifts_file() -> Path:
    """The named shifts (``sim/shifts.toml``)."""
    return data_dir("sim") / "shifts.toml"


def named_shifts() -> dict[str, dict[str, object]]:
    """Every named shift of :func:`shifts_file`: name -> ``{scene key: value}``."""
    path = shifts_file()
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SceneVariationError(f"{path}: {exc}") from None
    return {k: dict(v) for k, v in table.items() if isinstance(v, dict)}


def _fixed(key: str, value: object, source: str) -> str:
    """The ``--set`` override that fixes ``scene.key`` at ``value``."""
    if key not in SceneVariationConfig.__dataclass_fields__:
        known = ", ".join(SceneVariationConfig.__dataclass_fields__)
        raise SceneVariationError(f"{source}: no scene key {key!r} (keys: {known})")
    if key in _WORD_KEYS:
        if not isinstance(value, str) or not value.isidentifier():
            raise SceneVariationError(f"{source}: scene.{key} takes a word, got {value!r}")
        return f'scene.{key}=["{value}"]'
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            value = math.nan
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SceneVariationError(
            f"{source}: scene.{key} takes a number, e.g. light_scale=0.8, got {value!r}"
        )
    return f"scene.{key}=[{float(value)!r}, {float(value)!r}]"


def shift_overrides(shifts: Sequence[str]) -> list[str]:
    """The ``--set`` overrides of ``--shift`` arguments: ``KEY=VALUE`` fixes one ``[scene]``
    key (``[VALUE, VALUE]``; a word for ``table_textures`` / ``distractor_shapes``), ``NAME``
    every key of the named shift in ``sim/shifts.toml``. A bad key, value or name is a
    :class:`SceneVariationError` naming the argument."""
    out: list[str] = []
    presets: dict[str, dict[str, object]] | None = None
    for shift in shifts:
        key, sep, value = (part.strip() for part in shift.partition("="))
        source = f"--shift {shift!r}"
        if sep:
            if not key or not value:
                raise SceneVariationError(f"{source}: expected KEY=VALUE or the name of a shift")
            out.append(_fixed(key, value, source))
            continue
        if key in SceneVariationConfig.__dataclass_fields__:
            raise SceneVariationError(f"{source}: scene.{key} needs a value: {key}=VALUE")
        presets = named_shifts() if presets is None else presets
        if key not in presets:
            raise SceneVariationError(
                f"{source}: no shift named {key!r} in {shifts_file()} (known: "
                f"{', '.join(presets)}); or give KEY=VALUE, e.g. light_scale=0.8"
            )
        out += [_fixed(k, v, f"{source} ({shifts_file().name})") for k, v in presets[key].items()]
    return out
