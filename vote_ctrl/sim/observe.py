"""Observations of the simulated episode: a small state snapshot on the control thread; the
images and the privileged state made from it where the policy runs.

- :class:`SimObservationSource` implements the control loop's ``ObservationSource``:
  ``observe(k, now_s)`` reads the driver (stepping the physics to now) and copies the simulator
  state: proprio, instruction and the raw snapshot arrays in ``extras`` (``sim/...`` keys, a
  few hundred bytes). No rendering, nothing privileged: this is all that crosses to the policy
  worker.
- :class:`SimInputs` runs where the policy runs (the worker process, or the planner thread):
  from the snapshot in ``obs.extras`` and the episode it renders ``obs.image`` (and optionally
  a wrist image) with its own copy of the scene, and adds the privileged state the scripted
  expert reads. Both modes therefore see the same pixels and the same numbers.

Frames and units: base frame (= the MuJoCo world), m, rad; quaternions (w, x, y, z).
Keys of ``extras`` (fixed shapes; n = number of task bodies, cubes first then the bowl). The
control side sends only the ``sim/...`` snapshot keys; :class:`SimInputs` adds the others and
``wrist_image`` where the policy runs:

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
    """``observe(k, now_s)`` for the control loop: proprio, instruction, the state snapshot.

    Call on the control thread only (it steps the driver's physics to the clock). Proprio is
    ``[q (n joints, rad), gripper open fraction]``; ``extras`` holds the raw snapshot
    (:func:`snapshot_extras`). The image stays None; :class:`SimInputs` renders it.

    Args:
        driver: the MuJoCo driver of the episode.
        episode: the episode being run (its instruction).
    """

    def __init__(self, driver: MujocoDriver, episode: Episode) -> None:
        scene = driver.scene
        if scene.task is None or scene.task.name != episode.task.name:
            raise ValueError(f"episode of task {episode.task.name!r} for a scene without it")
        self.driver = driver
        self.episode = episode

    def observe(self, k: int, now_s: float) -> Observation:
        """The observation of action step ``k`` (state at the latest physics step <= now)."""
        state = self.driver.read()
        snap = self.driver.snapshot()
        return Observation(
            step=k,
            t_obs_s=now_s,
            instruction=self.episode.instruction,
            image=None,
            proprio=np.append(state.q, state.gripper),
            extras=snapshot_extras(snap),
        )


class SimInputs:
    """The policy's inputs made from an observation's snapshot (see the module docstring).

    Call it on one thread only: its renderers are created on the first call and bound to that
    thread. :meth:`set_episode` before the first observation of each episode.

    Args:
        scene: a scene of the episode's task (this object's own copy: a worker builds it).
        image_size: ``(height, width)`` of ``obs.image`` (pixels); None: no image (the scripted
            expert reads privileged state only).
        camera: camera of ``obs.image``.
        wrist_size: also render the wrist camera into ``extras["wrist_image"]`` at this
            ``(height, width)``; None: no wrist image.
    """

    def __init__(
        self,
        scene: SimScene,
        *,
        image_size: tuple[int, int] | None = None,
        camera: str = THIRD_PERSON_CAMERA,
        wrist_size: tuple[int, int] | None = None,
    ) -> None:
        if scene.task is None:
            raise ValueError("SimInputs needs a scene with a task")
        self.scene = scene
        self.renderer: SnapshotRenderer | None = None
        if image_size is not None:
            h, w = image_size
            check_image_size(scene, width=w, height=h)
            self.renderer = SnapshotRenderer(scene, width=w, height=h, camera=camera)
        self.wrist_renderer: SnapshotRenderer | None = None
        if wrist_size is not None:
            self.wrist_renderer = SnapshotRenderer(scene, width=wrist_size[1],
                                                   height=wrist_size[0], camera="wrist")
        self._kinematics = scene.robot.new_kinematics()
        self._arm = np.asarray(scene.arm_qpos_adr)
        self._finger = int(scene.finger_qpos_adr[0])
        self._gripper = scene.robot.gripper
        self._names = tuple(o.name for o in scene.objects)
        self._has_bowl = scene.task.bowl is not None
        self.episode: Episode | None = None

    def set_episode(self, episode: Episode) -> None:
        if self.scene.task is None or episode.task.name != self.scene.task.name:
            raise ValueError(f"episode of task {episode.task.name!r} for a scene of another")
        self.episode = episode

    def privileged(self, snap: SimSnapshot) -> dict[str, np.ndarray]:
        """The privileged state of ``snap`` (the keys of the module docstring)."""
        ep = self.episode
        if ep is None:
            raise RuntimeError("SimInputs.set_episode() before the first observation")
        n = len(self._names)
        pos = np.empty((n, 3))
        quat = np.empty((n, 4))
        extras: dict[str, np.ndarray] = {}
        for i, obj in enumerate(self.scene.objects):
            if obj.mocap_id >= 0:
                pos[i] = snap.mocap_pos[obj.mocap_id]
                quat[i] = snap.mocap_quat[obj.mocap_id]
            else:
                pos[i] = snap.qpos[obj.qpos_adr : obj.qpos_adr + 3]
                quat[i] = snap.qpos[obj.qpos_adr + 3 : obj.qpos_adr + 7]
            extras[f"{obj.name}/pos"] = pos[i]
            extras[f"{obj.name}/quat"] = quat[i]
        target = ep.target_index
        extras[TCP_POSE] = self._kinematics.tcp_pose(np.array(snap.qpos[self._arm])).copy()
        extras[GRIPPER] = np.array(self._gripper.open_fraction(float(snap.qpos[self._finger])))
        extras[OBJECT_POS] = pos
        extras[OBJECT_QUAT] = quat
        extras[TARGET_INDEX] = np.array(target, dtype=np.int64)
        extras[TARGET_POS] = pos[target]
        extras[TARGET_QUAT] = quat[target]
        extras[TARGET_START_POS] = ep.objects[target].pos_m
        if self._has_bowl:
            extras[BOWL_POS] = pos[self._names.index(BOWL_NAME)]
        return extras

    def __call__(self, obs: Observation) -> Observation:
        """``obs`` with ``image`` (uint8 [H, W, 3]) rendered and the privileged state added;
        the input is not modified."""
        snap = snapshot_from_extras(obs.extras)
        extras = dict(obs.extras)
        extras.update(self.privileged(snap))
        image = self.renderer.render(snap) if self.renderer is not None else obs.image
        if self.wrist_renderer is not None:
            extras[WRIST_IMAGE] = self.wrist_renderer.render(snap)
        return dataclasses.replace(obs, image=image, extras=extras)

    def close(self) -> None:
        """Free the GL contexts (call on the thread that rendered)."""
        for r in (self.renderer, self.wrist_renderer):
            if r is not None:
                r.close()
