"""The OpenArm v10 right-arm description and models (robots/openarm): MuJoCo and Pinocchio
agreement, the v10 kinematics, limits, masses, inertias, the bus table."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from vote_ctrl.config import load_config
from vote_ctrl.robot import Robot, load_robot

# The published v10 limits of the right arm (docs/can-protocols.md, 'OpenArm v10 kinematics
# and limits').
LOWER = [-1.396263, -1.745329, -1.570796, 0.0, -1.570796, -0.785398, -1.570796]
UPPER = [3.490659, 1.745329, 1.570796, 2.443461, 1.570796, 0.785398, 1.570796]
LINK_MASSES = {
    "link0": 1.143,
    "link1": 1.142,
    "link2": 0.278,
    "link3": 1.074,
    "link4": 0.560,
    "link5": 0.551,
    "link6": 0.385,
    "link7": 0.386,
}
JOINT_AXES = {  # in each joint's own frame
    "joint1": (0, 0, 1),
    "joint2": (-1, 0, 0),
    "joint3": (0, 0, 1),
    "joint4": (0, 1, 0),
    "joint5": (0, 0, 1),
    "joint6": (1, 0, 0),
    "joint7": (0, 1, 0),
}


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("openarm")


def random_configurations(robot: Robot, count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(robot.lower_rad, robot.upper_rad) for _ in range(count)]


# Kinematic facts ------------------------------------------------------------------------------


def test_zero_pose_tcp(robot: Robot) -> None:
    # q = 0 holds the arm straight out to the right (-y) at the J2 height, the hand's approach
    # axis along -y: the sum of the v10 origins (J2 carries rpy (pi/2, 0, 0)).
    z2 = 0.0625 + 0.06
    along = 0.06625 + 0.15375 + 0.0955 + 0.1205 + 0.1001 + 0.08  # J3 .. TCP, along -y
    up = 0.0315 - 0.0315 - 0.0045  # the y offsets of the v10 origins (link frames' y = base z)
    x = -0.0301 + 0.0301 + 0.0375 - 0.0375 + 1e-6
    pose = robot.tcp_pose(np.zeros(7))
    np.testing.assert_allclose(pose[:3, 3], [x, -along, z2 + up], atol=1e-9)
    np.testing.assert_allclose(pose[:3, 0], [0.0, -1.0, 0.0], atol=1e-9)  # approach


def test_joint_axes(robot: Robot) -> None:
    m = robot.mj_model
    for name, axis in JOINT_AXES.items():
        np.testing.assert_allclose(m.jnt_axis[m.joint(name).id], axis)


def test_home_points_down_inside_the_workspace(robot: Robot) -> None:
    pose = robot.tcp_pose(robot.home_q)
    np.testing.assert_allclose(pose[:3, 3], [0.27, -0.03, 0.10], atol=2e-3)
    assert pose[2, 0] < -0.999 and pose[1, 1] > 0.999  # pointing down, yaw 0
    assert robot.workspace.tcp.contains(pose[:3, 3])
    assert robot.workspace.wrist.contains(robot.wrist_position(robot.home_q))


def test_sleep_rests_above_the_table(robot: Robot) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.mj_qpos(robot.sleep_q)
    mujoco.mj_forward(m, d)
    assert robot.tcp_pose(robot.sleep_q)[2, 3] > 0.03  # fingertips 12 mm lower: above z = 0
    arm = [g for g in range(m.ngeom) if m.geom_bodyid[g] != m.body("link0").id]
    assert min(d.geom_xpos[g][2] for g in arm) > 0.02


def test_limits_are_the_published_ones(robot: Robot) -> None:
    assert robot.joint_names == tuple(f"joint{i}" for i in range(1, 8))
    np.testing.assert_allclose(robot.lower_rad, LOWER)
    np.testing.assert_allclose(robot.upper_rad, UPPER)
    m = robot.mj_model
    for name, lo, hi in zip(robot.joint_names, LOWER, UPPER, strict=True):
        np.testing.assert_allclose(m.jnt_range[m.joint(name).id], [lo, hi])
    np.testing.assert_allclose(m.jnt_range[m.joint("finger_joint1").id], [0.0, 0.044])
    np.testing.assert_allclose(m.jnt_range[m.joint("finger_joint2").id], [-0.044, 0.0])
    # Capped far below the published motor speeds (16.75 / 5.45 / 20.94 rad/s).
    np.testing.assert_allclose(robot.velocity_rad_s, 3.0)
    np.testing.assert_allclose(robot.effort_nm, [40, 40, 27, 27, 7, 7, 7])
    for name, effort in zip(robot.joint_names, robot.effort_nm, strict=True):
        np.testing.assert_allclose(m.actuator(name).forcerange, [-effort, effort])


# MuJoCo and Pinocchio agree --------------------------------------------------------------------


def test_mujoco_and_pinocchio_agree(robot: Robot) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    k = robot.new_kinematics()
    for q in random_configurations(robot, 25):
        d.qpos[:] = robot.mj_qpos(q)
        mujoco.mj_forward(m, d)
        for site in (robot.tcp_site, robot.wrist_site, "camera_mount"):
            sid = m.site(site).id
            pose = k.frame_pose(q, k.frame_id(site))
            np.testing.assert_allclose(pose[:3, 3], d.site_xpos[sid], atol=1e-9)
            np.testing.assert_allclose(pose[:3, :3], d.site_xmat[sid].reshape(3, 3), atol=1e-9)
            mujoco.mj_jacSite(m, d, jacp, jacr, sid)
            jac = k.frame_jacobian(q, site)
            assert jac.shape == (6, 7)
            np.testing.assert_allclose(jac[:3], jacp[:, robot.arm_dof_adr], atol=1e-9)
            np.testing.assert_allclose(jac[3:], jacr[:, robot.arm_dof_adr], atol=1e-9)


# Masses and inertias ---------------------------------------------------------------------------


def test_masses_as_published(robot: Robot) -> None:
    m = robot.mj_model
    for name, mass in LINK_MASSES.items():
        assert m.body(name).mass[0] == pytest.approx(mass)
    # Not in the reference: the public v10 export's hand and fingers.
    assert m.body("hand").mass[0] == pytest.approx(0.15)
    assert m.body("left_finger").mass[0] == pytest.approx(0.036)


# The MJCF itself ------------------------------------------------------------------------------


def test_mjcf_structure(robot: Robot) -> None:
    m = robot.mj_model
    assert (m.nq, m.nv, m.nu, m.neq) == (9, 9, 8, 1)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.impratio == pytest.approx(10.0)
    for name in ("hand_tcp", "wrist", "camera_mount"):
        assert m.site(name).id >= 0
    assert m.cam("wrist_cam").id >= 0


def test_ik_model_is_arm_only(robot: Robot) -> None:
    m = robot.ik_mj_model
    assert m.nq == 7 and m.nu == 0 and m.neq == 0


# The bus table and config overrides -------------------------------------------------------------


def test_motors_table(robot: Robot) -> None:
    motors = robot.description.motors
    assert motors is not None and motors.protocol == "damiao_mit"
    assert [mo.motor_id for mo in motors.joints] == list(range(0x01, 0x08))
    assert [mo.reply_id for mo in motors.joints] == list(range(0x11, 0x18))
    assert [mo.model for mo in motors.joints] == ["DM8009"] * 2 + ["DM4340"] * 2 + ["DM4310"] * 3
    for mo, effort in zip(motors.joints, robot.effort_nm, strict=True):
        assert mo.direction == 1 and mo.zero_offset_rad == 0.0
        assert mo.mit is not None
        assert 0.0 < mo.torque_limit_nm <= min(mo.mit.t_max, effort)
        assert 0.0 < mo.kp <= mo.mit.kp_max and 0.0 < mo.kd <= mo.mit.kd_max
    g = motors.gripper
    assert g is not None
    assert (g.motor.motor_id, g.motor.reply_id, g.motor.model) == (0x08, 0x18, "DM4310")
    assert (g.closed_rad, g.open_rad) == (0.0, -1.0)
    assert g.motor_target(1.0) == -1.0 and g.motor_target(0.0) == 0.0


def test_config_overrides() -> None:
    cfg = load_config(robot="openarm").config
    assert cfg.control.servo_hz == 250.0
    assert (cfg.can.bitrate, cfg.can.fd, cfg.can.data_bitrate) == (1_000_000, True, 5_000_000)
    assert cfg.safety.base == "commanded"


def test_placement_table(robot: Robot) -> None:
    p = robot.description.placement
    assert p is not None
    assert p.x_m == (0.20, 0.30) and p.y_m == (-0.16, 0.02)
