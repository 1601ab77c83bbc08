"""Observations of the simulated episode: a cheap snapshot on the control thread, the image
rendered later on the planner thread.

- :class:`SimObservationSource` implements the control loop's ``ObservationSource``:
  ``observe(k, now_s)`` reads the driver (stepping the physics to now), copies the simulator
  state and fills the proprioception, the instruction and ``extras`` with privileged state for
  the scripted expert plus the raw snapshot arrays. No rendering (tens of microseconds).
- :class:`ImagePreparer` is the planner's ``prepare``: it renders ``obs.image`` (and optionally a
  wrist image) at the size the policy asks for, from the snapshot in ``obs.extras``, with a
  renderer owned by the calling thread.

Frames and units: base frame (= the MuJoCo world), m, rad; quaternions (w, x, y, z).
Keys of ``extras`` (fixed shapes; n = number of task bodies, cubes first then the bowl):

===================  ========  =================================================================
key                  shape     meaning
===================  ========  =================================================================
``tcp_pose``         (4, 4)    measured TCP pose
``gripper``          ()        measured gripper open fraction, 1 = open
``object_pos``       (n, 3)    task body centres (the bowl: its base centre on the table)
``object_quat``      (n, 4)    task body orientations
``<name>/pos``       (3,)      the same per body name (``red_cube/pos``, ``bowl/pos``)
``<name>/quat``      (4,)
``target_index``     ()        index of the target cube in ``object_pos`` (int64)
``target_pos``       (3,)      the target cube's centre
``target_quat``      (4,)
``target_start_pos`` (3,)      the target cube's centre at the episode start
``bowl_pos``         (3,)      put_in_bowl only: the bowl's base centre
``sim/t_s``          ()        clock time of the snapshot
``sim/physics_time`` ()        MjData.time of the snapshot
``sim/qpos`` etc.              the raw snapshot: ``sim/qpos`` (nq,), ``sim/qvel`` (nv,),
                               ``sim/mocap_pos`` (nmocap, 3), ``sim/mocap_quat`` (nmocap, 4)
===================  ========  =================================================================
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vote_ctrl.policy.base import Observation
from vote_ctrl.sim.driver import MujocoDriver
from vote_ctrl.sim.render import SnapshotRenderer, check_image_size
from vote_ctrl.sim.scene import THIRD_PERSON_CAMERA, SimScene, SimSnapshot
from vote_ctrl.sim.tasks import BOWL_NAME, Episode

TCP_POSE = "tcp_pose"
GRIPPER = "gripper"
OBJECT_POS = "object_pos"
OBJECT_QUAT = "object_quat"
TARGET_INDEX = "target_index"
TARGET_POS = "target_pos"
TARGET_QUAT = "target_quat"
TARGET_START_POS = "target_start_pos"
BOWL_POS = "bowl_pos"
WRIST_IMAGE = "wrist_image"
SIM_T = "sim/t_s"
SIM_PHYSICS_TIME = "sim/physics_time"
SIM_QPOS = "sim/qpos"
SIM_QVEL = "sim/qvel"
SIM_MOCAP_POS = "sim/mocap_pos"
SIM_MOCAP_QUAT = "sim/mocap_quat"


def snapshot_extras(snap: SimSnapshot) -> dict[str, np.ndarray]:
    """The raw snapshot as ``extras`` entries (the arrays are shared, read-only)."""
    return {
        SIM_T: np.array(snap.t_s),
        SIM_PHYSICS_TIME: np.array(snap.physics_time_s),
        SIM_QPOS: snap.qpos,
        SIM_QVEL: snap.qvel,
        SIM_MOCAP_POS: snap.mocap_pos,
        SIM_MOCAP_QUAT: snap.mocap_quat,
    }


def snapshot_from_extras(extras: dict[str, np.ndarray]) -> SimSnapshot:
    """Rebuild the snapshot that :func:`snapshot_extras` stored; KeyError naming a missing key."""
    required = (SIM_T, SIM_QPOS, SIM_QVEL, SIM_MOCAP_POS, SIM_MOCAP_QUAT)
    missing = [k for k in required if k not in extras]
    if missing:
        raise KeyError(f"observation extras lack the simulator snapshot keys {missing}")
    return SimSnapshot(
        t_s=float(extras[SIM_T]),
        physics_time_s=float(extras.get(SIM_PHYSICS_TIME, extras[SIM_T])),
        qpos=extras[SIM_QPOS],
        qvel=extras[SIM_QVEL],
        mocap_pos=extras[SIM_MOCAP_POS],
        mocap_quat=extras[SIM_MOCAP_QUAT],
    )


class SimObservationSource:
    """``observe(k, now_s)`` for the control loop: proprio, instruction, privileged extras.

    Call on the control thread only (it steps the driver's physics to the clock). Proprio is
    ``[q (n joints, rad), gripper open fraction]``. The image stays None; the planner's
    ``prepare`` (:class:`ImagePreparer`) renders it from the snapshot in ``extras``.

    Args:
        driver: the MuJoCo driver of the episode.
        episode: the episode being run (instruction, target cube, start poses).
    """

    def __init__(self, driver: MujocoDriver, episode: Episode) -> None:
        scene = driver.scene
        if scene.task is None or scene.task.name != episode.task.name:
            raise ValueError(f"episode of task {episode.task.name!r} for a scene without it")
        self.driver = driver
        self.scene = scene
        self.episode = episode
        self._kinematics = scene.robot.new_kinematics()
        self._names = tuple(o.name for o in scene.objects)
        self._target = episode.target_index
        self._start = episode.objects[episode.target_index].pos_m
        self._has_bowl = scene.task.bowl is not None

    def observe(self, k: int, now_s: float) -> Observation:
        """The observation of action step ``k`` (state at the latest physics step <= now)."""
        state = self.driver.read()
        snap = self.driver.snapshot()
        scene = self.scene
        data_pos = np.empty((len(self._names), 3))
        data_quat = np.empty((len(self._names), 4))
        extras: dict[str, np.ndarray] = {}
        for i, obj in enumerate(scene.objects):
            if obj.mocap_id >= 0:
                data_pos[i] = snap.mocap_pos[obj.mocap_id]
                data_quat[i] = snap.mocap_quat[obj.mocap_id]
            else:
                data_pos[i] = snap.qpos[obj.qpos_adr : obj.qpos_adr + 3]
                data_quat[i] = snap.qpos[obj.qpos_adr + 3 : obj.qpos_adr + 7]
            extras[f"{obj.name}/pos"] = data_pos[i]
            extras[f"{obj.name}/quat"] = data_quat[i]
        extras[TCP_POSE] = self._kinematics.tcp_pose(state.q).copy()
        extras[GRIPPER] = np.array(state.gripper)
        extras[OBJECT_POS] = data_pos
        extras[OBJECT_QUAT] = data_quat
        extras[TARGET_INDEX] = np.array(self._target, dtype=np.int64)
        extras[TARGET_POS] = data_pos[self._target]
        extras[TARGET_QUAT] = data_quat[self._target]
        extras[TARGET_START_POS] = self._start
        if self._has_bowl:
            extras[BOWL_POS] = data_pos[self._names.index(BOWL_NAME)]
        extras.update(snapshot_extras(snap))
        return Observation(
            step=k,
            t_obs_s=now_s,
            instruction=self.episode.instruction,
            image=None,
            proprio=np.append(state.q, state.gripper),
            extras=extras,
        )


class ImagePreparer:
    """The planner's ``prepare``: renders the image the policy asks for from the snapshot.

    Call it on one thread only (the planner's): its renderer is created on the first call and
    bound to that thread.

    Args:
        scene: the episode's scene.
        width, height: ``obs.image`` size (pixels), e.g. 224 x 224.
        camera: camera of ``obs.image`` (``third_person`` by default).
        wrist_size: also render the wrist camera into ``extras["wrist_image"]`` at this
            (width, height); None: no wrist image.
    """

    def __init__(
        self,
        scene: SimScene,
        width: int = 224,
        height: int = 224,
        *,
        camera: str = THIRD_PERSON_CAMERA,
        wrist_size: tuple[int, int] | None = None,
    ) -> None:
        check_image_size(scene, width, height)
        self.scene = scene
        self.renderer = SnapshotRenderer(scene, width, height, camera=camera)
        self.wrist_renderer: SnapshotRenderer | None = None
        if wrist_size is not None:
            w, h = wrist_size
            self.wrist_renderer = SnapshotRenderer(scene, w, h, camera="wrist")

    def __call__(self, obs: Observation) -> Observation:
        """``obs`` with ``image`` (uint8 [H, W, 3]) rendered; the input is not modified."""
        snap = snapshot_from_extras(obs.extras)
        image = self.renderer.render(snap)
        if self.wrist_renderer is None:
            return dataclasses.replace(obs, image=image)
        extras = dict(obs.extras)
        extras[WRIST_IMAGE] = self.wrist_renderer.render(snap)
        return dataclasses.replace(obs, image=image, extras=extras)

    def close(self) -> None:
        """Free the GL contexts (call on the thread that rendered)."""
        self.renderer.close()
        if self.wrist_renderer is not None:
            self.wrist_renderer.close()
