"""The AgileX PiPER description and models (robots/piper): kinematics check value, MuJoCo and
Pinocchio agreement, limits, masses, inertias, the bus table."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest

from vote_ctrl.config import load_config
from vote_ctrl.resources import robot_dir
from vote_ctrl.robot import Robot, RobotDescriptionError, load_robot

# The published URDF limits (docs/can-protocols.md, 'PiPER joint limits').
LOWER = [-2.618, 0.0, -2.967, -1.745, -1.22, -2.0944]
UPPER = [2.618, 3.14, 0.0, 1.745, 1.22, 2.0944]
MASSES = {
    "base_link": 1.02,
    "link1": 0.71,
    "link2": 1.16,
    "link3": 0.5,
    "link4": 0.38,
    "link5": 0.383,
    "link6": 0.007,
    "gripper_base": 0.45,
    "link7": 0.025,
    "link8": 0.025,
}


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("piper")


def random_configurations(robot: Robot, count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(robot.lower_rad, robot.upper_rad) for _ in range(count)]


# Kinematic facts ------------------------------------------------------------------------------


def test_flange_at_zero_matches_the_check_value(robot: Robot) -> None:
    k = robot.new_kinematics()
    pose = k.frame_pose(np.zeros(6), k.frame_id("flange"))
    # The vendor's check value (56.1, 0, 213.3) mm; the URDF chain gives (56.142, 0, 213.193).
    np.testing.assert_allclose(pose[:3, 3] * 1e3, [56.1, 0.0, 213.3], atol=0.5)
    np.testing.assert_allclose(pose[:3, 3] * 1e3, [56.142, 0.0, 213.193], atol=0.01)
    # RPY (0, 85 deg, 0): the flange's z axis points forward, 5 degrees down.
    r = pose[:3, :3]
    pitch = math.degrees(math.asin(-r[2, 0]))
    assert pitch == pytest.approx(85.0, abs=0.1)
    assert abs(math.atan2(r[2, 1], r[2, 2])) < 1e-3 and abs(math.atan2(r[1, 0], r[0, 0])) < 1e-3


def test_tcp_is_the_vendor_tool_offset(robot: Robot) -> None:
    for q in random_configurations(robot, 5, seed=4):
        k = robot.new_kinematics()
        flange = k.frame_pose(q, k.frame_id("flange"))
        expected = flange[:3, :3] @ [0.0, 0.0, 0.145] + flange[:3, 3]
        np.testing.assert_allclose(robot.tcp_pose(q)[:3, 3], expected, atol=1e-9)
        # TCP x = the approach axis (flange z), TCP y = the finger axis (flange y).
        np.testing.assert_allclose(robot.tcp_pose(q)[:3, 0], flange[:3, 2], atol=1e-6)
        np.testing.assert_allclose(robot.tcp_pose(q)[:3, 1], flange[:3, 1], atol=1e-6)


def test_home_points_down_inside_the_workspace(robot: Robot) -> None:
    pose = robot.tcp_pose(robot.home_q)
    np.testing.assert_allclose(pose[:3, 3], [0.25, 0.0, 0.085], atol=2e-3)
    assert pose[2, 0] < -0.999 and pose[1, 1] > 0.999  # pointing down, yaw 0
    assert robot.workspace.tcp.contains(pose[:3, 3])
    assert robot.workspace.wrist.contains(robot.wrist_position(robot.home_q))


def test_sleep_is_the_rest_pose_inside_the_margin(robot: Robot) -> None:
    np.testing.assert_allclose(robot.sleep_q, 0.0, atol=0.1)
    assert np.all(robot.sleep_q >= robot.lower_safe_rad)
    assert np.all(robot.sleep_q <= robot.upper_safe_rad)


def test_limits_are_the_published_ones(robot: Robot) -> None:
    assert robot.joint_names == ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
    np.testing.assert_allclose(robot.lower_rad, LOWER)
    np.testing.assert_allclose(robot.upper_rad, UPPER)
    m = robot.mj_model
    for name, lo, hi in zip(robot.joint_names, LOWER, UPPER, strict=True):
        np.testing.assert_allclose(m.jnt_range[m.joint(name).id], [lo, hi])
    np.testing.assert_allclose(m.jnt_range[m.joint("joint7").id], [0.0, 0.035])
    np.testing.assert_allclose(m.jnt_range[m.joint("joint8").id], [-0.035, 0.0])
    np.testing.assert_allclose(robot.velocity_rad_s, 3.0)  # the vendor speed limit
    assert np.all(robot.acceleration_rad_s2 <= 5.0)  # the vendor acceleration limit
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
        for site in (robot.tcp_site, robot.wrist_site, "flange", "camera_mount"):
            sid = m.site(site).id
            pose = k.frame_pose(q, k.frame_id(site))
            np.testing.assert_allclose(pose[:3, 3], d.site_xpos[sid], atol=1e-9)
            np.testing.assert_allclose(pose[:3, :3], d.site_xmat[sid].reshape(3, 3), atol=1e-9)
            mujoco.mj_jacSite(m, d, jacp, jacr, sid)
            jac = k.frame_jacobian(q, site)
            np.testing.assert_allclose(jac[:3], jacp[:, robot.arm_dof_adr], atol=1e-9)
            np.testing.assert_allclose(jac[3:], jacr[:, robot.arm_dof_adr], atol=1e-9)


# Masses and inertias ---------------------------------------------------------------------------


def test_masses_as_published(robot: Robot) -> None:
    m = robot.mj_model
    masses = {m.body(b).name: float(m.body_mass[b]) for b in range(1, m.nbody)}
    assert masses == pytest.approx(MASSES)


# The MJCF itself ------------------------------------------------------------------------------


def test_mjcf_structure(robot: Robot) -> None:
    m = robot.mj_model
    assert (m.nq, m.nv, m.nu, m.neq) == (8, 8, 7, 1)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.impratio == pytest.approx(10.0)
    for name in ("tcp", "wrist", "flange", "camera_mount"):
        assert m.site(name).id >= 0
    assert m.cam("wrist_cam").id >= 0


def test_ik_model_is_arm_only(robot: Robot) -> None:
    m = robot.ik_mj_model
    assert m.nq == 6 and m.nu == 0 and m.neq == 0


# The bus table and config overrides -------------------------------------------------------------


def test_motors_table(robot: Robot) -> None:
    motors = robot.description.motors
    assert motors is not None and motors.protocol == "piper_v2"
    assert [mo.motor_id for mo in motors.joints] == [1, 2, 3, 4, 5, 6]
    assert [mo.reply_id for mo in motors.joints] == [0] * 6
    assert {mo.model for mo in motors.all} == {"piper"}
    assert all(mo.kp == 0.0 and mo.kd == 0.0 for mo in motors.joints)
    np.testing.assert_allclose([mo.torque_limit_nm for mo in motors.joints], robot.effort_nm)
    assert motors.gripper is not None
    assert (motors.gripper.motor.motor_id, motors.gripper.motor.torque_limit_nm) == (7, 5.0)
    assert motors.gripper.motor.mit is None


def test_config_overrides() -> None:
    cfg = load_config(robot="piper").config
    assert cfg.control.servo_hz == 200.0
    assert cfg.can.bitrate == 1_000_000 and cfg.can.fd is False
    assert cfg.safety.base == "commanded"


def test_placement_table(robot: Robot) -> None:
    p = robot.description.placement
    assert p is not None
    assert p.x_m == (0.21, 0.29) and p.y_m == (-0.12, 0.12)


def test_bad_placement_table(tmp_path: Path) -> None:
    dst = tmp_path / "piper"
    shutil.copytree(robot_dir("piper"), dst)
    toml = dst / "robot.toml"
    toml.write_text(toml.read_text().replace("x_m = [0.21, 0.29]", "x_m = [0.29, 0.21]"))
    with pytest.raises(RobotDescriptionError, match=r"robot\.placement\.x_m"):
        load_robot(dst)
