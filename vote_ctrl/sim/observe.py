"""Observations of the simulated episode: a small state snapshot on the control thread; the
images and the privileged state made from it where the policy runs.

- :class:`SimObservationSource` implements the control loop's ``ObservationSource``:
  ``observe(k, now_s)`` reads the driver (stepping the physics to now) and copies the simulator
  state: proprio, instruction and the raw snapshot in ``Observation.state`` (``sim/...`` keys,
  a few hundred bytes). No rendering, nothing privileged: this is all that crosses to the
  policy worker.
- :class:`SimInputs` runs where the policy runs (the worker process, or the planner thread):
  from the snapshot and the episode it renders ``Observation.images`` (the main camera and
  optionally the wrist camera) with its own copy of the scene, and makes the privileged
  :class:`SimState` the scripted expert reads. Both modes therefore see the same pixels and
  the same numbers.

Frames and units: base frame (= the MuJoCo world), m, rad; quaternions (w, x, y, z).
State keys (``Observation.state``): ``sim/t_s`` (clock time of the snapshot), ``sim/physics_time``
(``MjData.time``), ``sim/qpos`` (nq,), ``sim/qvel`` (nv,), ``sim/mocap_pos`` (nmocap, 3),
``sim/mocap_quat`` (nmocap, 4).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vote_ctrl.policy.base import MAIN_CAMERA, WRIST_CAMERA, Observation
from vote_ctrl.sim.driver import MujocoDriver
from vote_ctrl.sim.render import SnapshotRenderer, check_image_size
from vote_ctrl.sim.scene import THIRD_PERSON_CAMERA, SimScene, SimSnapshot
from vote_ctrl.sim.tasks import BOWL_NAME, Episode
from vote_ctrl.sim.variation import SceneBase, SceneVariation

FloatArray = npt.NDArray[np.float64]
SIM_T = "sim/t_s"
SIM_PHYSICS_TIME = "sim/physics_time"
SIM_QPOS = "sim/qpos"
SIM_QVEL = "sim/qvel"
SIM_MOCAP_POS = "sim/mocap_pos"
SIM_MOCAP_QUAT = "sim/mocap_quat"


@dataclass(frozen=True, eq=False)
class SimState:
    """What only the simulator knows, at one snapshot (the scripted expert's inputs).

    Attributes:
        tcp_pose: (4, 4) measured TCP pose.
        gripper: measured open fraction, 1 = open.
        object_names: task bodies, cubes first then the bowl.
        object_pos: (n, 3) their centres (the bowl: its base centre on the table).
        object_quat: (n, 4) their orientations.
        target_index: index of the instructed cube in ``object_names``.
        target_start_pos: (3,) the instructed cube's centre at the episode start.
        bowl_pos: (3,) the bowl's base centre (put_in_bowl), else None.
    """

    tcp_pose: FloatArray
    gripper: float
    object_names: tuple[str, ...]
    object_pos: FloatArray
    object_quat: FloatArray
    target_index: int
    target_start_pos: FloatArray
    bowl_pos: FloatArray | None = None

    @property
    def target_pos(self) -> FloatArray:
        return self.object_pos[self.target_index]

    @property
    def target_quat(self) -> FloatArray:
        return self.object_quat[self.target_index]

    def pos(self, name: str) -> FloatArray:
        """Centre of the body ``name`` (``red_cube``, ``bowl``)."""
        return self.object_pos[self.object_names.index(name)]


def snapshot_state(snap: SimSnapshot) -> dict[str, np.ndarray]:
    """The raw snapshot as ``Observation.state`` entries (the arrays are shared, read-only)."""
    return {
        SIM_T: np.array(snap.t_s),
        SIM_PHYSICS_TIME: np.array(snap.physics_time_s),
        SIM_QPOS: snap.qpos,
        SIM_QVEL: snap.qvel,
        SIM_MOCAP_POS: snap.mocap_pos,
        SIM_MOCAP_QUAT: snap.mocap_quat,
    }


def snapshot_from_state(state: dict[str, np.ndarray]) -> SimSnapshot:
    """Rebuild the snapshot :func:`snapshot_state` stored; KeyError naming a missing key."""
    required = (SIM_T, SIM_QPOS, SIM_QVEL, SIM_MOCAP_POS, SIM_MOCAP_QUAT)
    missing = [k for k in required if k not in state]
    if missing:
        raise KeyError(f"observation state lacks the simulator snapshot keys {missing}")
    return SimSnapshot(
        t_s=float(state[SIM_T]),
        physics_time_s=float(state.get(SIM_PHYSICS_TIME, state[SIM_T])),
        qpos=state[SIM_QPOS],
        qvel=state[SIM_QVEL],
        mocap_pos=state[SIM_MOCAP_POS],
        mocap_quat=state[SIM_MOCAP_QUAT],
    )


class SimObservationSource:
    """``observe(k, now_s)`` for the control loop: proprio, instruction, the state snapshot.

    Call on the control thread only (it steps the driver's physics to the clock). Proprio is
    ``[q (n joints, rad), gripper open fraction]``; ``state`` holds the raw snapshot
    (:func:`snapshot_state`). No images: :class:`SimInputs` renders them.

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
            proprio=np.append(state.q, state.gripper),
            state=snapshot_state(snap),
        )


class SimInputs:
    """The policy's inputs made from an observation's snapshot (see the module docstring).

    Call it on one thread only: its renderers are created on the first call and bound to that
    thread. :meth:`set_episode` before the first observation of each episode.

    Args:
        scene: a scene of the episode's task (this object's own copy: a worker builds it).
        image_size: ``(height, width)`` of the main camera's image (pixels); None: no image
            (the scripted expert reads privileged state only).
        camera: the scene camera rendered as the main camera.
        wrist_size: also render the wrist camera at this ``(height, width)``; None: no wrist
            image.
        variation: ``[scene]``: each episode's lights, camera (``camera``), colours, table
            texture and distractors, drawn from its seed and written into this scene's model
            (its own copy; built with ``build_scene(variation=...)`` for the last two).
    """

    def __init__(
        self,
        scene: SimScene,
        *,
        image_size: tuple[int, int] | None = None,
        camera: str = THIRD_PERSON_CAMERA,
        wrist_size: tuple[int, int] | None = None,
        variation: SceneVariation | None = None,
    ) -> None:
        if scene.task is None:
            raise ValueError("SimInputs needs a scene with a task")
        self.scene = scene
        self.variation = variation if variation is not None and not variation.is_identity else None
        self._base = SceneBase.of_scene(scene) if self.variation is not None else None
        self._camera_id = scene.camera_id(camera)
        self.renderer: SnapshotRenderer | None = None
        if image_size is not None:
            h, w = image_size
            check_image_size(scene, width=w, height=h)
            self.renderer = SnapshotRenderer(scene, width=w, height=h, camera=camera)
        self.wrist_renderer: SnapshotRenderer | None = None
        if wrist_size is not None:
            self.wrist_renderer = SnapshotRenderer(
                scene, width=wrist_size[1], height=wrist_size[0], camera="wrist"
            )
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
        if self.variation is not None and self._base is not None:  # this episode's scene
            draw = self.variation.draw(episode.seed, episode)
            draw.apply(self.scene.model, self._base, self._camera_id)

    def privileged(self, snap: SimSnapshot) -> SimState:
        """The :class:`SimState` of ``snap`` in the current episode."""
        ep = self.episode
        if ep is None:
            raise RuntimeError("SimInputs.set_episode() before the first observation")
        n = len(self._names)
        pos = np.empty((n, 3))
        quat = np.empty((n, 4))
        for i, obj in enumerate(self.scene.objects):
            if obj.mocap_id >= 0:
                pos[i] = snap.mocap_pos[obj.mocap_id]
                quat[i] = snap.mocap_quat[obj.mocap_id]
            else:
                pos[i] = snap.qpos[obj.qpos_adr : obj.qpos_adr + 3]
                quat[i] = snap.qpos[obj.qpos_adr + 3 : obj.qpos_adr + 7]
        return SimState(
            tcp_pose=self._kinematics.tcp_pose(np.array(snap.qpos[self._arm])).copy(),
            gripper=self._gripper.open_fraction(float(snap.qpos[self._finger])),
            object_names=self._names,
            object_pos=pos,
            object_quat=quat,
            target_index=ep.target_index,
            target_start_pos=ep.objects[ep.target_index].pos_m,
            bowl_pos=pos[self._names.index(BOWL_NAME)] if self._has_bowl else None,
        )

    def __call__(self, obs: Observation) -> Observation:
        """``obs`` with its images rendered and its privileged state made; the input is not
        modified."""
        snap = snapshot_from_state(dict(obs.state))
        images = dict(obs.images)
        if self.renderer is not None:
            images[MAIN_CAMERA] = self.renderer.render(snap)
        if self.wrist_renderer is not None:
            images[WRIST_CAMERA] = self.wrist_renderer.render(snap)
        return dataclasses.replace(obs, images=images, privileged=self.privileged(snap))

    def close(self) -> None:
        """Free the GL contexts (call on the thread that rendered)."""
        for r in (self.renderer, self.wrist_renderer):
            if r is not None:
                r.close()
