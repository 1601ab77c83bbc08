"""The robot: its validated description plus MuJoCo and Pinocchio models of ONE MJCF file.

Frames: the base frame is the MJCF world frame (the base body must sit at its origin with
identity orientation). Units: m, rad, N.m. Joint vectors are the arm joints in the order of
robot.toml (``[robot.joints].names``); the fingers are not part of them.

Pinocchio model/data split: :class:`Robot` builds an immutable arm-only Pinocchio model once
(fingers locked at the open position). Each :class:`RobotKinematics` owns one preallocated
``pinocchio.Data`` workspace; hand every thread its own (``robot.new_kinematics()``).
"""

from __future__ import annotations

import re
from functools import cached_property
from pathlib import Path

import mujoco
import numpy as np
import numpy.typing as npt
import pinocchio as pin

from vote_ctrl.errors import ResourceError
from vote_ctrl.resources import robot_dir
from vote_ctrl.robot.description import (
    ActionSpec,
    FloatArray,
    GripperSpec,
    JointSpec,
    RobotDescription,
    Workspace,
    load_description,
)
from vote_ctrl.robot.errors import RobotDescriptionError

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_LIMIT_TOLERANCE = 1e-9
_BASE_POSE_TOLERANCE = 1e-12


class RobotKinematics:
    """Forward kinematics, frame Jacobians and gravity of the arm (Pinocchio).

    Owns one ``pinocchio.Data`` workspace: not thread-safe; use :meth:`copy` to get an
    independent instance for another thread (the model is shared, read-only). ``q`` is always
    the arm joint vector (rad, shape (n,)). Poses and Jacobians are in the base frame; the
    Jacobians are LOCAL_WORLD_ALIGNED (origin at the frame, axes of the base frame), linear
    rows first: ``[v; omega] = J(q) @ qdot`` with v in m/s and omega in rad/s.
    """

    def __init__(self, model: pin.Model, tcp_frame: str, wrist_frame: str) -> None:
        self.model = model
        self.data = model.createData()
        self.nq = model.nq
        self.tcp_frame_id = model.getFrameId(tcp_frame)
        self.wrist_frame_id = model.getFrameId(wrist_frame)
        self._tcp_frame = tcp_frame
        self._wrist_frame = wrist_frame
        self._frame_ids: dict[str, int] = {f.name: i for i, f in enumerate(model.frames)}

    def copy(self) -> RobotKinematics:
        """A new instance sharing the model with its own data workspace."""
        return RobotKinematics(self.model, self._tcp_frame, self._wrist_frame)

    def frame_id(self, name: str) -> int:
        """Pinocchio frame id of a body or site name; ValueError when there is none."""
        try:
            return self._frame_ids[name]
        except KeyError:
            known = ", ".join(sorted(self._frame_ids))
            raise ValueError(f"unknown frame {name!r}; known frames: {known}") from None

    def _check(self, q: npt.ArrayLike) -> FloatArray:
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (self.nq,):
            raise ValueError(f"q must have shape ({self.nq},), got {arr.shape}")
        return arr

    # Poses -----------------------------------------------------------------------------------

    def frame_pose(self, q: npt.ArrayLike, frame_id: int) -> FloatArray:
        """4x4 homogeneous pose of frame ``frame_id`` in the base frame (m)."""
        arr = self._check(q)
        pin.forwardKinematics(self.model, self.data, arr)
        return pin.updateFramePlacement(self.model, self.data, frame_id).homogeneous

    def tcp_pose(self, q: npt.ArrayLike) -> FloatArray:
        """4x4 pose of the TCP in the base frame (m)."""
        return self.frame_pose(q, self.tcp_frame_id)

    def frame_position(self, q: npt.ArrayLike, name: str) -> FloatArray:
        """Position (3,) of the named frame (body or site) in the base frame (m)."""
        return self.frame_pose(q, self.frame_id(name))[:3, 3].copy()

    def tcp_position(self, q: npt.ArrayLike) -> FloatArray:
        """TCP position (3,) in the base frame (m)."""
        return self.tcp_pose(q)[:3, 3].copy()

    def wrist_position(self, q: npt.ArrayLike) -> FloatArray:
        """Wrist point position (3,) in the base frame (m)."""
        return self.frame_pose(q, self.wrist_frame_id)[:3, 3].copy()

    # Jacobians -------------------------------------------------------------------------------

    def frame_jacobian_by_id(self, q: npt.ArrayLike, frame_id: int) -> FloatArray:
        """(6, n) LOCAL_WORLD_ALIGNED Jacobian of frame ``frame_id``, linear rows first."""
        arr = self._check(q)
        return pin.computeFrameJacobian(self.model, self.data, arr, frame_id, _LWA)

    def frame_jacobian(self, q: npt.ArrayLike, name: str) -> FloatArray:
        """(6, n) LOCAL_WORLD_ALIGNED Jacobian of the named frame, linear rows first."""
        return self.frame_jacobian_by_id(q, self.frame_id(name))

    def tcp_jacobian(self, q: npt.ArrayLike) -> FloatArray:
        """(6, n) LOCAL_WORLD_ALIGNED TCP Jacobian, linear rows first."""
        return self.frame_jacobian_by_id(q, self.tcp_frame_id)

    def wrist_jacobian(self, q: npt.ArrayLike) -> FloatArray:
        """(6, n) LOCAL_WORLD_ALIGNED wrist Jacobian, linear rows first."""
        return self.frame_jacobian_by_id(q, self.wrist_frame_id)

    def pose_and_jacobian(self, q: npt.ArrayLike, frame_id: int) -> tuple[FloatArray, FloatArray]:
        """Pose (4x4) and LOCAL_WORLD_ALIGNED Jacobian (6, n) of a frame from one FK pass."""
        arr = self._check(q)
        pin.computeJointJacobians(self.model, self.data, arr)
        pose = pin.updateFramePlacement(self.model, self.data, frame_id).homogeneous
        return pose, pin.getFrameJacobian(self.model, self.data, frame_id, _LWA)

    # Dynamics --------------------------------------------------------------------------------

    def gravity(self, q: npt.ArrayLike) -> FloatArray:
        """Generalized gravity torques (n,) in N.m at configuration q (zero velocity).

        Equals MuJoCo's ``qfrc_bias`` on the arm joints at zero velocity, with the fingers at
        the position they are locked at in this model.
        """
        arr = self._check(q)
        return pin.computeGeneralizedGravity(self.model, self.data, arr).copy()


class Robot:
    """A loaded robot: description, MuJoCo model and arm-only Pinocchio kinematics.

    Attributes:
        description: the validated robot.toml description.
        mj_model: the full MuJoCo model (arm, fingers, actuators) compiled from the MJCF.
        pin_model: the arm-only Pinocchio model (fingers locked at ``finger_lock_m``).
        kinematics: this object's own :class:`RobotKinematics` (for the calling thread).
        arm_qpos_adr / arm_dof_adr: (n,) int indices of the arm joints in ``mj_model``.
        finger_qpos_adr: (2,) int indices of the (left, right) finger joints in ``mj_model``.
        arm_actuator_ids: (n,) actuator ids in ``mj_model``; ``gripper_actuator_id`` the
            gripper's.
    """

    def __init__(self, description: RobotDescription) -> None:
        self.description = description
        self.mj_model = _compile_mjcf(description)
        self._check_mujoco(self.mj_model)
        j = description.joints
        self.arm_qpos_adr = np.array(
            [self.mj_model.jnt_qposadr[self.mj_model.joint(n).id] for n in j.names], dtype=np.intp
        )
        self.arm_dof_adr = np.array(
            [self.mj_model.jnt_dofadr[self.mj_model.joint(n).id] for n in j.names], dtype=np.intp
        )
        self.finger_qpos_adr = np.array(
            [
                self.mj_model.jnt_qposadr[self.mj_model.joint(n).id]
                for n in description.gripper.joints
            ],
            dtype=np.intp,
        )
        self.arm_actuator_ids = np.array(
            [self.mj_model.actuator(n).id for n in j.actuators], dtype=np.intp
        )
        self.gripper_actuator_id = int(self.mj_model.actuator(description.gripper.actuator).id)
        self.finger_lock_m = description.gripper.open_m
        self.pin_model = _build_pinocchio(description, self.finger_lock_m)
        self.kinematics = RobotKinematics(
            self.pin_model, description.tcp_site, description.wrist_site
        )
        self._check_workspace()

    # Description shortcuts (read-only float64 arrays of shape (n,)) ----------------------------

    @property
    def name(self) -> str:
        return self.description.name

    @property
    def ref(self) -> str:
        """How another process loads this robot: its name when it is the shipped robot of
        that name, else its folder (absolute): a robot of the user's own, ``--robot ./mine``."""
        try:
            if robot_dir(self.name).resolve() == self.description.source.parent.resolve():
                return self.name
        except ResourceError:
            pass
        return str(self.description.source.parent.resolve())

    @property
    def joints(self) -> JointSpec:
        return self.description.joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.description.joints.names

    @property
    def n_joints(self) -> int:
        return self.description.joints.count

    @property
    def lower_rad(self) -> FloatArray:
        return self.description.joints.lower_rad

    @property
    def upper_rad(self) -> FloatArray:
        return self.description.joints.upper_rad

    @property
    def margin_rad(self) -> float:
        return self.description.joints.margin_rad

    @property
    def lower_safe_rad(self) -> FloatArray:
        """Lower limits plus the safety margin (rad)."""
        return self.description.joints.lower_safe_rad

    @property
    def upper_safe_rad(self) -> FloatArray:
        """Upper limits minus the safety margin (rad)."""
        return self.description.joints.upper_safe_rad

    @property
    def velocity_rad_s(self) -> FloatArray:
        return self.description.joints.velocity_rad_s

    @property
    def acceleration_rad_s2(self) -> FloatArray:
        return self.description.joints.acceleration_rad_s2

    @property
    def jerk_rad_s3(self) -> FloatArray:
        return self.description.joints.jerk_rad_s3

    @property
    def effort_nm(self) -> FloatArray:
        return self.description.joints.effort_nm

    @property
    def home_q(self) -> FloatArray:
        return self.description.pose("home")

    @property
    def sleep_q(self) -> FloatArray:
        return self.description.pose("sleep")

    def pose(self, name: str) -> FloatArray:
        """Joint angles (rad) of a named pose of robot.toml."""
        return self.description.pose(name)

    @property
    def workspace(self) -> Workspace:
        return self.description.workspace

    @property
    def action(self) -> ActionSpec:
        return self.description.action

    @property
    def gripper(self) -> GripperSpec:
        return self.description.gripper

    @property
    def tcp_site(self) -> str:
        return self.description.tcp_site

    @property
    def wrist_site(self) -> str:
        return self.description.wrist_site

    # Kinematics (this object's own workspace; see RobotKinematics) -----------------------------

    def new_kinematics(self) -> RobotKinematics:
        """An independent kinematics workspace for another thread."""
        return self.kinematics.copy()

    def tcp_pose(self, q: npt.ArrayLike) -> FloatArray:
        """4x4 TCP pose in the base frame (m) for arm joints q (rad)."""
        return self.kinematics.tcp_pose(q)

    def tcp_jacobian(self, q: npt.ArrayLike) -> FloatArray:
        """(6, n) LOCAL_WORLD_ALIGNED TCP Jacobian, linear rows first."""
        return self.kinematics.tcp_jacobian(q)

    def frame_position(self, q: npt.ArrayLike, name: str) -> FloatArray:
        """Position (3,) of a named body or site in the base frame (m)."""
        return self.kinematics.frame_position(q, name)

    def frame_jacobian(self, q: npt.ArrayLike, name: str) -> FloatArray:
        """(6, n) LOCAL_WORLD_ALIGNED Jacobian of a named body or site, linear rows first."""
        return self.kinematics.frame_jacobian(q, name)

    def wrist_position(self, q: npt.ArrayLike) -> FloatArray:
        """Wrist point (3,) in the base frame (m)."""
        return self.kinematics.wrist_position(q)

    def wrist_jacobian(self, q: npt.ArrayLike) -> FloatArray:
        """(6, n) LOCAL_WORLD_ALIGNED wrist Jacobian, linear rows first."""
        return self.kinematics.wrist_jacobian(q)

    def gravity(self, q: npt.ArrayLike) -> FloatArray:
        """Gravity torques (n,) in N.m at q (fingers at ``finger_lock_m``)."""
        return self.kinematics.gravity(q)

    # MuJoCo helpers ----------------------------------------------------------------------------

    @cached_property
    def ik_mj_model(self) -> mujoco.MjModel:
        """Arm-only MuJoCo model for differential IK (mink): the same MJCF with the finger
        bodies, the finger equality and all actuators removed, so ``qpos`` is exactly the arm
        joint vector."""
        spec = mujoco.MjSpec.from_file(str(self.description.mjcf_path))
        for eq in list(spec.equalities):
            spec.delete(eq)
        for act in list(spec.actuators):
            spec.delete(act)
        for finger in self.description.gripper.joints:
            spec.delete(spec.joint(finger).parent)
        model = spec.compile()
        if model.nq != self.n_joints:
            raise RobotDescriptionError(
                str(self.description.mjcf_path),
                "",
                f"the arm-only model has {model.nq} position coordinates, expected "
                f"{self.n_joints} (joints other than the arm and finger joints?)",
            )
        return model

    def mj_qpos(self, q: npt.ArrayLike, finger_m: float | None = None) -> FloatArray:
        """A full ``mj_model`` qpos vector with the arm at q and the fingers at ``finger_m``
        (left; right = -left), default ``finger_lock_m``."""
        qpos = self.mj_model.qpos0.copy()
        qpos[self.arm_qpos_adr] = np.asarray(q, dtype=np.float64)
        f = self.finger_lock_m if finger_m is None else finger_m
        qpos[self.finger_qpos_adr[0]] = f
        qpos[self.finger_qpos_adr[1]] = -f
        return qpos

    # Validation against the compiled models ------------------------------------------------------

    def _mjcf_error(self, key: str, problem: str) -> RobotDescriptionError:
        return RobotDescriptionError(
            str(self.description.mjcf_path),
            "",
            f"{problem} (named by robot.{key} in {self.description.source})",
        )

    def _check_mujoco(self, m: mujoco.MjModel) -> None:
        d = self.description
        obj = mujoco.mjtObj

        def find(kind: mujoco.mjtObj, name: str, key: str, what: str) -> int:
            idx = mujoco.mj_name2id(m, kind, name)
            if idx < 0:
                raise self._mjcf_error(key, f"no {what} named {name!r}")
            return int(idx)

        base = find(obj.mjOBJ_BODY, d.base_body, "base_body", "body")
        if m.body_jntnum[base] != 0 or m.body_parentid[base] != 0:
            raise self._mjcf_error(
                "base_body", f"body {d.base_body!r} must be a child of the world without joints"
            )
        data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, data)
        if (
            np.abs(data.xpos[base]).max() > _BASE_POSE_TOLERANCE
            or np.abs(data.xquat[base] - [1.0, 0.0, 0.0, 0.0]).max() > _BASE_POSE_TOLERANCE
        ):
            raise self._mjcf_error(
                "base_body",
                f"body {d.base_body!r} must sit at the origin "
                "with identity orientation (the base frame is the world)",
            )
        find(obj.mjOBJ_SITE, d.tcp_site, "tcp_site", "site")
        find(obj.mjOBJ_SITE, d.wrist_site, "wrist_site", "site")
        if d.camera_site is not None:
            find(obj.mjOBJ_SITE, d.camera_site, "camera_site", "site")
        if d.wrist_camera is not None:
            find(obj.mjOBJ_CAMERA, d.wrist_camera, "wrist_camera", "camera")

        j = d.joints
        previous_adr = -1
        for i, name in enumerate(j.names):
            jid = find(obj.mjOBJ_JOINT, name, "joints.names", "joint")
            if m.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
                raise self._mjcf_error("joints.names", f"joint {name!r} must be a hinge")
            if m.jnt_qposadr[jid] <= previous_adr:
                raise self._mjcf_error(
                    "joints.names",
                    f"joint {name!r} comes before the "
                    "previous arm joint in the MJCF; list them in MJCF order",
                )
            previous_adr = int(m.jnt_qposadr[jid])
            if m.jnt_limited[jid]:
                lo, hi = m.jnt_range[jid]
                low = j.lower_rad[i] < lo - _LIMIT_TOLERANCE
                if low or j.upper_rad[i] > hi + _LIMIT_TOLERANCE:
                    raise self._mjcf_error(
                        "joints.lower_rad" if low else "joints.upper_rad",
                        f"joint {name!r}: limits [{j.lower_rad[i]}, {j.upper_rad[i]}] exceed "
                        f"the MJCF range [{lo}, {hi}]",
                    )
            act = find(obj.mjOBJ_ACTUATOR, j.actuators[i], "joints.actuators", "actuator")
            if (
                m.actuator_trntype[act] != mujoco.mjtTrn.mjTRN_JOINT
                or m.actuator_trnid[act, 0] != jid
            ):
                raise self._mjcf_error(
                    "joints.actuators", f"actuator {j.actuators[i]!r} does not drive joint {name!r}"
                )

        g = d.gripper
        for side, name in zip(("left", "right"), g.joints, strict=True):
            jid = find(obj.mjOBJ_JOINT, name, "gripper.joints", "joint")
            if m.jnt_type[jid] != mujoco.mjtJoint.mjJNT_SLIDE:
                raise self._mjcf_error(
                    "gripper.joints", f"{side} finger joint {name!r} must be a slide joint"
                )
        left = m.joint(g.joints[0]).id
        if m.jnt_limited[left]:
            lo, hi = m.jnt_range[left]
            low = g.closed_m < lo - _LIMIT_TOLERANCE
            if low or g.open_m > hi + _LIMIT_TOLERANCE:
                raise self._mjcf_error(
                    "gripper.closed_m" if low else "gripper.open_m",
                    f"finger targets [{g.closed_m}, {g.open_m}] m exceed the range "
                    f"[{lo}, {hi}] of joint {g.joints[0]!r}",
                )
        act = find(obj.mjOBJ_ACTUATOR, g.actuator, "gripper.actuator", "actuator")
        if m.actuator_trnid[act, 0] != left:
            raise self._mjcf_error(
                "gripper.actuator",
                f"actuator {g.actuator!r} does not drive the left finger joint {g.joints[0]!r}",
            )

        expected = set(j.names) | set(g.joints)
        extra = [m.joint(i).name for i in range(m.njnt) if m.joint(i).name not in expected]
        if extra:
            raise self._mjcf_error(
                "joints.names",
                f"the MJCF has joints that are neither arm nor finger joints: {extra}",
            )

    def _check_workspace(self) -> None:
        ws = self.description.workspace
        home = self.home_q
        for label, box, point in (
            ("TCP", ws.tcp, self.kinematics.tcp_position(home)),
            ("wrist", ws.wrist, self.kinematics.wrist_position(home)),
        ):
            if not box.contains(point):
                raise RobotDescriptionError(
                    str(self.description.source),
                    f"robot.workspace.{label.lower()}",
                    f"the home pose puts the {label} at {np.round(point, 4).tolist()} m, outside "
                    f"the box lo {box.lo_m.tolist()} hi {box.hi_m.tolist()}",
                )


def _first_line(message: str) -> str:
    """The useful line of a MuJoCo/Pinocchio error message."""
    match = re.search(r"message:\s*(.+)", message)
    if match:
        return match.group(1).strip()
    lines = [ln.strip() for ln in message.strip().splitlines() if ln.strip()]
    return " ".join(lines[:3]) if lines else message


def _compile_mjcf(d: RobotDescription) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_path(str(d.mjcf_path))
    except ValueError as exc:
        raise RobotDescriptionError(
            str(d.mjcf_path), "", f"MuJoCo could not load it: {_first_line(str(exc))}"
        ) from None


def _build_pinocchio(d: RobotDescription, finger_lock_m: float) -> pin.Model:
    path = str(d.mjcf_path)
    try:
        full = pin.buildModelFromMJCF(path)
    except (ValueError, RuntimeError) as exc:
        raise RobotDescriptionError(
            path, "", f"Pinocchio could not load it: {_first_line(str(exc))}"
        ) from None
    names = list(full.names)
    q_ref = pin.neutral(full)
    lock: list[int] = []
    for name, value in zip(d.gripper.joints, (finger_lock_m, -finger_lock_m), strict=True):
        jid = full.getJointId(name)
        q_ref[full.joints[jid].idx_q] = value
        lock.append(jid)
    model = pin.buildReducedModel(full, lock, q_ref)
    arm = [n for n in model.names if n != "universe"]
    if arm != list(d.joints.names):
        raise RobotDescriptionError(
            path,
            "",
            f"Pinocchio's arm joints {arm} differ from robot.joints.names "
            f"{list(d.joints.names)} (all joints: {names})",
        )
    for site in (d.tcp_site, d.wrist_site):
        if not model.existFrame(site):
            raise RobotDescriptionError(path, "", f"Pinocchio found no frame {site!r}")
    return model


def load_robot(name_or_dir: str | Path) -> Robot:
    """Load a robot by name (``robots/<name>/``), folder, or robot.toml path.

    A ``Path``, or a string naming an existing file or folder, is used as given; any other
    string is a robot name looked up with :func:`vote_ctrl.resources.robot_dir`.

    Raises:
        RobotDescriptionError: robot.toml or the MJCF is invalid (message names file and key).
        ResourceError: no robot of that name.
    """
    if isinstance(name_or_dir, Path) or Path(name_or_dir).exists():
        path = Path(name_or_dir)
    else:
        path = robot_dir(name_or_dir)
    return Robot(load_description(path))
