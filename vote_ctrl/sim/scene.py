"""Assemble the MuJoCo model of a simulated task: table scene + attached robot + task objects.

One model is compiled per (robot, task): :func:`build_scene` loads ``sim/scenes/<scene>.xml``
(physics options, lights, table, third-person camera) with ``mujoco.MjSpec``, attaches the
robot's MJCF at the origin with every robot name prefixed ``robot/``, and adds the task's bodies
(one free cube per colour, a mocap bowl). Each episode then only sets the initial state
(:meth:`SimScene.reset` with a :class:`~vote_ctrl.sim.tasks.Episode`), so drawing a new episode
never recompiles.

Frames and units: the MuJoCo world frame IS the robot base frame (the robot's base body sits at
the world origin; x forward, z up; the table top is the plane z = 0). Metres, radians,
quaternions (w, x, y, z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np
import numpy.typing as npt

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.resources import data_dir
from vote_ctrl.robot.model import Robot
from vote_ctrl.sim.tasks import (
    BOWL_NAME,
    Episode,
    TaskSpec,
    check_reachable,
    scaled_placement,
    with_placement,
)
from vote_ctrl.sim.variation import SceneVariation, add_to_spec

FloatArray = npt.NDArray[np.float64]
DEFAULT_SCENE = "tabletop"
ROBOT_PREFIX = "robot/"
THIRD_PERSON_CAMERA = "third_person"
WRIST_CAMERA_ALIAS = "wrist"
"""Camera name accepted by :meth:`SimScene.camera_id` for the robot's wrist camera."""
ObjectKind = Literal["cube", "bowl"]
# Where cubes sit in the compiled model before an episode places them: a row on the table
# beyond the workspace, so a model reset without an episode has no overlapping bodies.
_PARK_X_M = 0.6
_PARK_Y0_M = -0.3
_PARK_DY_M = 0.08


class SceneError(VoteCtrlError):
    """A scene file cannot be used (missing, not MJCF, wrong physics options)."""

    def __init__(self, source: str, problem: str) -> None:
        self.source = source
        self.problem = problem
        super().__init__(f"{source}: {problem}")


@dataclass(frozen=True, eq=False)
class SimSnapshot:
    """A copy of the simulator state, safe to hand to another thread (arrays read-only).

    Attributes:
        t_s: clock time of the state (s).
        physics_time_s: ``MjData.time`` (s since the episode's reset).
        qpos, qvel: generalized positions / velocities (model order).
        mocap_pos: (nmocap, 3) mocap body positions (m); mocap_quat: (nmocap, 4) (w, x, y, z).
    """

    t_s: float
    physics_time_s: float
    qpos: FloatArray
    qvel: FloatArray
    mocap_pos: FloatArray
    mocap_quat: FloatArray


def _read_only(values: npt.ArrayLike) -> FloatArray:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class SceneObject:
    """A task body in the compiled model.

    Cubes are free bodies (``qpos_adr``/``dof_adr`` of their free joint; ``mocap_id`` = -1);
    the bowl is a mocap body fixed in place (``mocap_id`` >= 0; ``qpos_adr`` = ``dof_adr`` = -1).
    """

    name: str
    kind: ObjectKind
    body_id: int
    qpos_adr: int
    dof_adr: int
    mocap_id: int


def scene_file(name: str = DEFAULT_SCENE) -> Path:
    """Path of ``sim/scenes/<name>.xml``; SceneError naming the known scenes."""
    root = data_dir("sim") / "scenes"
    path = root / f"{name}.xml"
    if not path.is_file():
        known = sorted(p.stem for p in root.glob("*.xml")) if root.is_dir() else []
        raise SceneError(str(path), f"no such scene; known scenes: {', '.join(known) or 'none'}")
    return path


@dataclass(frozen=True, eq=False)
class SimScene:
    """A compiled scene and where the robot and task bodies live in it.

    Index arrays are ``np.intp`` (n,) in the robot's joint order. ``model`` is shared and must
    be treated as read-only; each user (driver, renderer) owns its own ``MjData``.

    Attributes:
        model: the compiled MuJoCo model (world frame = robot base frame).
        robot: the robot (its own arm-only models are separate from ``model``).
        task: the task whose bodies were added, or None for the bare table.
        source: the scene XML file.
        arm_qpos_adr, arm_dof_adr: arm joint addresses in ``qpos`` / ``qvel``.
        finger_qpos_adr: (2,) left, right finger addresses in ``qpos``.
        finger_dof_adr: (2,) left, right finger addresses in ``qvel``.
        arm_actuator_ids: (n,) position actuators of the arm joints.
        gripper_actuator_id: the finger position actuator (target = left finger, m).
        tcp_site_id: the TCP site.
        objects: task bodies, in :attr:`TaskSpec.object_names` order.
        robot_body: (nbody,) bool, True for the robot's bodies.
    """

    model: mujoco.MjModel
    robot: Robot
    task: TaskSpec | None
    source: Path
    arm_qpos_adr: npt.NDArray[np.intp]
    arm_dof_adr: npt.NDArray[np.intp]
    finger_qpos_adr: npt.NDArray[np.intp]
    finger_dof_adr: npt.NDArray[np.intp]
    arm_actuator_ids: npt.NDArray[np.intp]
    gripper_actuator_id: int
    tcp_site_id: int
    objects: tuple[SceneObject, ...]
    robot_body: npt.NDArray[np.bool_]

    # Lookup --------------------------------------------------------------------------------

    def object(self, name: str) -> SceneObject:
        """The task body ``name``; ValueError naming the known bodies."""
        for obj in self.objects:
            if obj.name == name:
                return obj
        known = ", ".join(o.name for o in self.objects) or "none"
        raise ValueError(f"no task object {name!r} in the scene; objects: {known}")

    def camera_id(self, name: str) -> int:
        """Camera id of ``name``: a camera of the model (e.g. ``third_person``), or
        ``wrist`` for the robot's wrist camera; ValueError naming the cameras."""
        full = name
        if name == WRIST_CAMERA_ALIAS and self.robot.description.wrist_camera is not None:
            full = ROBOT_PREFIX + self.robot.description.wrist_camera
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, full)
        if cid < 0:
            known = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise ValueError(f"no camera {name!r}; cameras: {', '.join(known)} (or 'wrist')")
        return int(cid)

    # State access (read from qpos/qvel/mocap: exact after mj_step, no kinematics needed) ------

    def object_position(self, data: mujoco.MjData, name: str) -> FloatArray:
        """Centre (3,) of the task body ``name``, base frame (m); a copy."""
        obj = self.object(name)
        if obj.mocap_id >= 0:
            return np.array(data.mocap_pos[obj.mocap_id])
        return np.array(data.qpos[obj.qpos_adr : obj.qpos_adr + 3])

    def object_quat(self, data: mujoco.MjData, name: str) -> FloatArray:
        """Orientation (4,) (w, x, y, z) of the task body ``name``; a copy."""
        obj = self.object(name)
        if obj.mocap_id >= 0:
            return np.array(data.mocap_quat[obj.mocap_id])
        return np.array(data.qpos[obj.qpos_adr + 3 : obj.qpos_adr + 7])

    def object_speed(self, data: mujoco.MjData, name: str) -> float:
        """Linear speed of the task body's centre (m/s); 0 for the fixed bowl."""
        obj = self.object(name)
        if obj.mocap_id >= 0:
            return 0.0
        return float(np.linalg.norm(data.qvel[obj.dof_adr : obj.dof_adr + 3]))

    def object_touches_robot(self, data: mujoco.MjData, name: str) -> bool:
        """The task body ``name`` is in contact with a robot body (contacts of the last
        ``mj_forward``/``mj_step``)."""
        body = self.object(name).body_id
        geom_body = self.model.geom_bodyid
        for contact in data.contact[: data.ncon]:
            b1 = geom_body[contact.geom1]
            b2 = geom_body[contact.geom2]
            if (b1 == body and self.robot_body[b2]) or (b2 == body and self.robot_body[b1]):
                return True
        return False

    # Snapshots -----------------------------------------------------------------------------

    def snapshot(self, data: mujoco.MjData, t_s: float) -> SimSnapshot:
        """Copy the state of ``data`` (stamped with clock time ``t_s``)."""
        return SimSnapshot(
            t_s=float(t_s),
            physics_time_s=float(data.time),
            qpos=_read_only(data.qpos),
            qvel=_read_only(data.qvel),
            mocap_pos=_read_only(data.mocap_pos),
            mocap_quat=_read_only(data.mocap_quat),
        )

    def load_snapshot(self, data: mujoco.MjData, snap: SimSnapshot) -> None:
        """Load ``snap`` into ``data`` and compute body, camera and light poses (for rendering;
        no dynamics). ValueError when the snapshot does not fit this model."""
        m = self.model
        if (
            snap.qpos.shape != (m.nq,)
            or snap.qvel.shape != (m.nv,)
            or snap.mocap_pos.shape != (m.nmocap, 3)
            or snap.mocap_quat.shape != (m.nmocap, 4)
        ):
            raise ValueError(
                f"snapshot shapes qpos {snap.qpos.shape}, qvel {snap.qvel.shape}, mocap "
                f"{snap.mocap_pos.shape} do not fit this model (nq {m.nq}, nv {m.nv}, "
                f"nmocap {m.nmocap})"
            )
        data.time = snap.physics_time_s
        data.qpos[:] = snap.qpos
        data.qvel[:] = snap.qvel
        data.mocap_pos[:] = snap.mocap_pos
        data.mocap_quat[:] = snap.mocap_quat
        mujoco.mj_kinematics(m, data)
        mujoco.mj_camlight(m, data)

    # Initial state -------------------------------------------------------------------------

    def new_data(self) -> mujoco.MjData:
        """A fresh ``MjData`` for this model (state: the model's reference configuration)."""
        return mujoco.MjData(self.model)

    def reset(
        self,
        data: mujoco.MjData,
        episode: Episode | None = None,
        *,
        q: npt.ArrayLike | None = None,
        finger_m: float | None = None,
    ) -> None:
        """Reset ``data`` to the start of an episode and compute its kinematics.

        Args:
            data: the MjData to reset (time 0, zero velocities).
            episode: initial object poses; None leaves the cubes parked off the workspace.
            q: arm joints (rad), default the robot's home pose.
            finger_m: left finger position (m), default open.

        The actuator targets are set to the same pose, so a first physics step holds still.
        """
        if episode is not None and (self.task is None or episode.task.name != self.task.name):
            have = self.task.name if self.task is not None else "no task"
            raise ValueError(f"episode of task {episode.task.name!r} for a scene of {have}")
        mujoco.mj_resetData(self.model, data)
        q_arm = np.asarray(self.robot.home_q if q is None else q, dtype=np.float64)
        if q_arm.shape != (self.robot.n_joints,):
            raise ValueError(f"q must have shape ({self.robot.n_joints},), got {q_arm.shape}")
        finger = self.robot.gripper.open_m if finger_m is None else float(finger_m)
        data.qpos[self.arm_qpos_adr] = q_arm
        data.qpos[self.finger_qpos_adr[0]] = finger
        data.qpos[self.finger_qpos_adr[1]] = -finger
        data.ctrl[self.arm_actuator_ids] = q_arm
        data.ctrl[self.gripper_actuator_id] = finger
        if episode is not None:
            for pose in episode.objects:
                obj = self.object(pose.name)
                if obj.mocap_id >= 0:
                    data.mocap_pos[obj.mocap_id] = pose.pos_m
                    data.mocap_quat[obj.mocap_id] = pose.quat
                else:
                    data.qpos[obj.qpos_adr : obj.qpos_adr + 3] = pose.pos_m
                    data.qpos[obj.qpos_adr + 3 : obj.qpos_adr + 7] = pose.quat
        mujoco.mj_forward(self.model, data)


# ----------------------------------------------------------------------------------------------
# Building


def _check_options(model: mujoco.MjModel, source: str) -> None:
    """The settings the arm needs (robots/widowx/wx250s.xml): attach does not copy them."""
    opt = model.opt
    problems = []
    if opt.integrator != mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        problems.append("integrator must be implicitfast")
    if opt.cone != mujoco.mjtCone.mjCONE_ELLIPTIC:
        problems.append("cone must be elliptic")
    if not math.isclose(opt.impratio, 10.0):
        problems.append(f"impratio must be 10, got {opt.impratio}")
    if problems:
        raise SceneError(source, "<option>: " + "; ".join(problems))


def _add_cubes(spec: mujoco.MjSpec, task: TaskSpec) -> None:
    cubes = task.cubes
    for i, cube in enumerate(cubes.cubes):
        body = spec.worldbody.add_body(
            name=cube.name,
            pos=[_PARK_X_M, _PARK_Y0_M + i * _PARK_DY_M, cubes.half_size_m],
        )
        body.add_freejoint(name=f"{cube.name}_free")
        body.add_geom(
            name=f"{cube.name}_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[cubes.half_size_m] * 3,
            mass=cubes.mass_kg,
            friction=list(cubes.friction),
            rgba=list(cube.rgba),
        )


def _add_bowl(spec: mujoco.MjSpec, task: TaskSpec) -> None:
    """A mocap bowl: a floor disc and a closed ring of wall boxes (outer corners meet)."""
    bowl = task.bowl
    assert bowl is not None
    body = spec.worldbody.add_body(name=BOWL_NAME, pos=[_PARK_X_M, 0.3, 0.0], mocap=True)
    common = {"rgba": list(bowl.rgba), "friction": list(bowl.friction)}
    body.add_geom(
        name=f"{BOWL_NAME}_floor",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[bowl.outer_radius_m, 0.5 * bowl.floor_m, 0.0],
        pos=[0.0, 0.0, 0.5 * bowl.floor_m],
        **common,
    )
    centre_r = bowl.inner_radius_m + 0.5 * bowl.wall_m
    half_chord = bowl.outer_radius_m * math.tan(math.pi / bowl.segments)
    for i in range(bowl.segments):
        angle = 2.0 * math.pi * i / bowl.segments
        body.add_geom(
            name=f"{BOWL_NAME}_wall_{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.5 * bowl.wall_m, half_chord, 0.5 * bowl.height_m],
            pos=[centre_r * math.cos(angle), centre_r * math.sin(angle), 0.5 * bowl.height_m],
            quat=[math.cos(0.5 * angle), 0.0, 0.0, math.sin(0.5 * angle)],
            **common,
        )


def _indices(model: mujoco.MjModel, kind: mujoco.mjtObj, names: tuple[str, ...]) -> list[int]:
    return [int(mujoco.mj_name2id(model, kind, ROBOT_PREFIX + n)) for n in names]


def task_for_robot(task: TaskSpec, robot: Robot) -> TaskSpec:
    """``task`` as drawn for ``robot``: its placement rectangle replaced by the robot's
    ``[robot.placement]`` (robot.toml) when it has one, then scaled by the task's
    ``placement_scale`` (``[scene]``), else ``task`` itself (idempotent).

    Every place that draws episodes for a robot goes through this (the scene, the episode
    session, the policy host, collection), so all of them draw the same layouts."""
    p = robot.description.placement
    placed = task if p is None else with_placement(task, p.x_m, p.y_m)
    return scaled_placement(placed)  # scene.placement_scale, after the robot's rectangle


def build_scene(
    robot: Robot,
    task: TaskSpec | None = None,
    *,
    scene: str | Path = DEFAULT_SCENE,
    timestep_s: float | None = None,
    variation: SceneVariation | None = None,
) -> SimScene:
    """Compile the scene with ``robot`` attached at the origin and the bodies of ``task``.

    Args:
        robot: the robot; its MJCF is attached with the prefix ``robot/``.
        task: adds one free cube per colour and, for put_in_bowl, the mocap bowl. Its
            placement rectangle (the robot's own, see :func:`task_for_robot`; ``.task`` of
            the scene is that version) must lie inside the robot's TCP workspace box.
        scene: a scene name (``sim/scenes/<name>.xml``) or an XML path.
        timestep_s: physics timestep override (s); default the scene's (0.002 s).
        variation: ``[scene]`` of the model that renders the policy's images: adds its
            distractor slots and table textures (:func:`vote_ctrl.sim.variation.add_to_spec`;
            none of them collides, so the physics is the scene's as written).

    Raises:
        SceneError: the scene file is missing, invalid, or lacks the physics options.
        TaskError: the task's placement leaves the robot's workspace.
    """
    is_path = isinstance(scene, Path) or scene.endswith(".xml")
    path = Path(scene) if is_path else scene_file(str(scene))
    source = str(path)
    if not path.is_file():
        raise SceneError(source, "scene file not found")
    if timestep_s is not None and not (math.isfinite(timestep_s) and 0.0 < timestep_s <= 0.01):
        raise ValueError(f"timestep_s must be in (0, 0.01] s, got {timestep_s}")
    if task is not None:
        task = task_for_robot(task, robot)
        ws = robot.workspace.tcp
        check_reachable(task, ws.lo_m, ws.hi_m)
    try:
        spec = mujoco.MjSpec.from_file(source)
    except ValueError as exc:
        raise SceneError(source, f"MuJoCo could not load it: {exc}") from None
    arm = mujoco.MjSpec.from_file(str(robot.description.mjcf_path))
    spec.worldbody.add_frame().attach_body(arm.body(robot.description.base_body), ROBOT_PREFIX, "")
    if task is not None:
        _add_cubes(spec, task)
        if task.bowl is not None:
            _add_bowl(spec, task)
    if variation is not None:
        add_to_spec(spec, variation)
    if timestep_s is not None:
        spec.option.timestep = timestep_s
    try:
        model = spec.compile()
    except ValueError as exc:
        raise SceneError(source, f"the scene with {robot.name!r} does not compile: {exc}") from None
    _check_options(model, source)
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, THIRD_PERSON_CAMERA) < 0:
        raise SceneError(source, f"no camera named {THIRD_PERSON_CAMERA!r}")

    obj = mujoco.mjtObj
    d = robot.description
    arm_joints = _indices(model, obj.mjOBJ_JOINT, d.joints.names)
    finger_joints = _indices(model, obj.mjOBJ_JOINT, d.gripper.joints)
    objects: list[SceneObject] = []
    if task is not None:
        for name in task.object_names:
            body = model.body(name)
            if name == BOWL_NAME:
                objects.append(SceneObject(name, "bowl", body.id, -1, -1, int(body.mocapid[0])))
            else:
                jnt = int(model.body_jntadr[body.id])
                objects.append(
                    SceneObject(
                        name,
                        "cube",
                        body.id,
                        int(model.jnt_qposadr[jnt]),
                        int(model.jnt_dofadr[jnt]),
                        -1,
                    )
                )

    robot_body = np.array(
        [model.body(b).name.startswith(ROBOT_PREFIX) for b in range(model.nbody)], dtype=bool
    )
    robot_body.setflags(write=False)

    def intp(values: list[int]) -> npt.NDArray[np.intp]:
        arr = np.array(values, dtype=np.intp)
        arr.setflags(write=False)
        return arr

    return SimScene(
        model=model,
        robot=robot,
        task=task,
        source=path,
        arm_qpos_adr=intp([int(model.jnt_qposadr[j]) for j in arm_joints]),
        arm_dof_adr=intp([int(model.jnt_dofadr[j]) for j in arm_joints]),
        finger_qpos_adr=intp([int(model.jnt_qposadr[j]) for j in finger_joints]),
        finger_dof_adr=intp([int(model.jnt_dofadr[j]) for j in finger_joints]),
        arm_actuator_ids=intp(_indices(model, obj.mjOBJ_ACTUATOR, d.joints.actuators)),
        gripper_actuator_id=_indices(model, obj.mjOBJ_ACTUATOR, (d.gripper.actuator,))[0],
        tcp_site_id=_indices(model, obj.mjOBJ_SITE, (d.tcp_site,))[0],
        objects=tuple(objects),
        robot_body=robot_body,
    )
