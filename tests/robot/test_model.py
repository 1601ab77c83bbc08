"""The WidowX description and models: kinematics facts, MuJoCo/Pinocchio agreement, errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest

from vote_ctrl.control.ik import PinocchioIK
from vote_ctrl.control.settings import IKConfig
from vote_ctrl.resources import robot_dir
from vote_ctrl.robot import Robot, RobotDescriptionError, load_description, load_robot

TOL_M = 1e-6


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


def random_configurations(robot: Robot, count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(robot.lower_rad, robot.upper_rad) for _ in range(count)]


# Kinematic facts ------------------------------------------------------------------------------


def test_zero_pose_tcp(robot: Robot) -> None:
    pose = robot.tcp_pose(np.zeros(6))
    np.testing.assert_allclose(pose[:3, 3], [0.458325, 0.0, 0.36065], atol=TOL_M)
    np.testing.assert_allclose(pose[:3, :3], np.eye(3), atol=TOL_M)
    np.testing.assert_allclose(pose[3], [0, 0, 0, 1])


@pytest.mark.parametrize(
    ("pose", "tcp_m"),
    [
        ("sleep", (0.123, 0.0, 0.081)),
        ("home", (0.292, -0.006, 0.135)),  # the SimplerEnv reset pose
        ("bridge_neutral", (0.120, -0.019, 0.247)),
    ],
)
def test_named_pose_tcp(robot: Robot, pose: str, tcp_m: tuple[float, float, float]) -> None:
    np.testing.assert_allclose(robot.tcp_pose(robot.pose(pose))[:3, 3], tcp_m, atol=3e-3)


@pytest.mark.parametrize("pose", ["home", "bridge_neutral"])
def test_bridge_poses_point_down(robot: Robot, pose: str) -> None:
    # The TCP x axis (the approach direction) points down.
    approach = robot.tcp_pose(robot.pose(pose))[:3, 0]
    assert approach[2] < -0.99


def test_home_inside_workspace(robot: Robot) -> None:
    assert robot.workspace.tcp.contains(robot.tcp_pose(robot.home_q)[:3, 3])
    assert robot.workspace.wrist.contains(robot.wrist_position(robot.home_q))
    assert robot.workspace.tcp.contains(robot.tcp_pose(robot.sleep_q)[:3, 3])


def test_limit_arrays(robot: Robot) -> None:
    for arr in (
        robot.lower_rad,
        robot.upper_rad,
        robot.lower_safe_rad,
        robot.upper_safe_rad,
        robot.velocity_rad_s,
        robot.acceleration_rad_s2,
        robot.jerk_rad_s3,
        robot.effort_nm,
        robot.home_q,
        robot.sleep_q,
    ):
        assert arr.shape == (6,)
        assert arr.dtype == np.float64
        assert not arr.flags.writeable
    np.testing.assert_allclose(robot.lower_safe_rad, robot.lower_rad + robot.margin_rad)
    np.testing.assert_allclose(robot.upper_safe_rad, robot.upper_rad - robot.margin_rad)
    assert robot.joint_names == (
        "waist",
        "shoulder",
        "elbow",
        "forearm_roll",
        "wrist_angle",
        "wrist_rotate",
    )
    np.testing.assert_allclose(robot.velocity_rad_s, np.pi, rtol=1e-8)


# MuJoCo and Pinocchio agree --------------------------------------------------------------------


def test_mujoco_and_pinocchio_agree(robot: Robot) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    dofs = robot.arm_dof_adr
    for q in random_configurations(robot, 25):
        d.qpos[:] = robot.mj_qpos(q)
        mujoco.mj_forward(m, d)
        for site, pose, jac in (
            (robot.tcp_site, robot.tcp_pose(q), robot.tcp_jacobian(q)),
            (robot.wrist_site, None, robot.wrist_jacobian(q)),
        ):
            sid = m.site(site).id
            if pose is not None:
                np.testing.assert_allclose(pose[:3, 3], d.site_xpos[sid], atol=1e-9)
                np.testing.assert_allclose(pose[:3, :3], d.site_xmat[sid].reshape(3, 3), atol=1e-9)
            np.testing.assert_allclose(robot.frame_position(q, site), d.site_xpos[sid], atol=1e-9)
            mujoco.mj_jacSite(m, d, jacp, jacr, sid)
            assert jac.shape == (6, 6)
            np.testing.assert_allclose(jac[:3], jacp[:, dofs], atol=1e-9)
            np.testing.assert_allclose(jac[3:], jacr[:, dofs], atol=1e-9)


def test_gravity_matches_mujoco_bias(robot: Robot) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    for q in random_configurations(robot, 25, seed=1):
        d.qpos[:] = robot.mj_qpos(q)  # fingers at the position Pinocchio locks them at
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(robot.gravity(q), d.qfrc_bias[robot.arm_dof_adr], atol=1e-9)
    # Not trivially zero: the shoulder carries the arm at home.
    assert abs(robot.gravity(robot.home_q)[1]) > 0.5


def test_pose_and_jacobian_matches_separate_calls(robot: Robot) -> None:
    k = robot.new_kinematics()
    for q in random_configurations(robot, 5, seed=2):
        pose, jac = k.pose_and_jacobian(q, k.tcp_frame_id)
        np.testing.assert_allclose(pose, robot.tcp_pose(q), atol=1e-12)
        np.testing.assert_allclose(jac, robot.tcp_jacobian(q), atol=1e-12)


def test_kinematics_copies_have_their_own_data(robot: Robot) -> None:
    a = robot.new_kinematics()
    b = robot.new_kinematics()
    assert a.data is not b.data and a.model is b.model
    pa = a.tcp_pose(robot.home_q)
    b.tcp_pose(robot.sleep_q)
    np.testing.assert_allclose(pa, a.tcp_pose(robot.home_q))


def test_bad_q_shape_rejected(robot: Robot) -> None:
    with pytest.raises(ValueError, match="shape"):
        robot.tcp_pose(np.zeros(5))
    with pytest.raises(ValueError, match="unknown frame"):
        robot.frame_position(robot.home_q, "no_such_frame")


# The MJCF itself ------------------------------------------------------------------------------


def test_mjcf_structure(robot: Robot) -> None:
    m = robot.mj_model
    assert (m.nq, m.nv, m.nu, m.neq) == (8, 8, 7, 1)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.impratio == pytest.approx(10.0)
    for name, effort in zip(robot.joint_names, robot.effort_nm, strict=True):
        jid = m.joint(name).id
        assert m.dof_frictionloss[m.jnt_dofadr[jid]] == pytest.approx(0.1)
        assert m.dof_armature[m.jnt_dofadr[jid]] == pytest.approx(0.1)
        act = m.actuator(name)
        assert act.gainprm[0] == pytest.approx(50.0)
        np.testing.assert_allclose(act.forcerange, [-1.75 * effort, 1.75 * effort])
        np.testing.assert_allclose(act.ctrlrange, m.jnt_range[jid])
    assert m.actuator("gripper").gainprm[0] == pytest.approx(200.0)
    for name in ("ee_gripper", "wrist", "camera_mount"):
        assert m.site(name).id >= 0
    assert m.cam("wrist_cam").id >= 0


def test_finger_mirror_equality(robot: Robot) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.mj_qpos(robot.home_q, finger_m=0.037)
    d.ctrl[robot.arm_actuator_ids] = robot.home_q
    d.ctrl[robot.gripper_actuator_id] = robot.gripper.closed_m
    for _ in range(500):
        mujoco.mj_step(m, d)
    left, right = d.qpos[robot.finger_qpos_adr]
    assert left == pytest.approx(robot.gripper.closed_m, abs=1e-3)
    assert right == pytest.approx(-left, abs=1e-4)


@pytest.mark.parametrize("pose", ["zero", "home", "sleep", "bridge_neutral"])
@pytest.mark.parametrize("finger_m", [0.015, 0.037])
def test_named_poses_are_collision_free(robot: Robot, pose: str, finger_m: float) -> None:
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.mj_qpos(robot.pose(pose), finger_m=finger_m)
    mujoco.mj_forward(m, d)
    pairs = [(m.geom(c.geom1).name, m.geom(c.geom2).name) for c in d.contact[: d.ncon]]
    assert pairs == []


def test_ik_model_is_arm_only(robot: Robot) -> None:
    m = robot.ik_mj_model
    assert m.nq == 6 and m.nu == 0 and m.neq == 0
    d = mujoco.MjData(m)
    for q in random_configurations(robot, 5, seed=3):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site(robot.tcp_site).xpos, robot.tcp_pose(q)[:3, 3], atol=1e-9)


def test_attaches_into_a_scene_with_a_prefix(robot: Robot) -> None:
    scene = mujoco.MjSpec()
    scene.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    scene.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    scene.option.impratio = 10.0
    scene.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.1])
    arm = mujoco.MjSpec.from_file(str(robot.description.mjcf_path))
    frame = scene.worldbody.add_frame(pos=[0.1, 0.0, 0.0])
    frame.attach_body(arm.body("base_link"), "wx/", "")
    m = scene.compile()
    d = mujoco.MjData(m)
    for name in robot.joint_names:
        d.qpos[m.joint(f"wx/{name}").qposadr[0]] = robot.home_q[robot.joint_names.index(name)]
    mujoco.mj_forward(m, d)
    expected = robot.tcp_pose(robot.home_q)[:3, 3] + [0.1, 0.0, 0.0]
    np.testing.assert_allclose(d.site("wx/ee_gripper").xpos, expected, atol=1e-9)
    assert m.actuator("wx/gripper").id >= 0 and m.cam("wx/wrist_cam").id >= 0


# Malformed robot.toml -------------------------------------------------------------------------


@pytest.fixture
def robot_copy(tmp_path: Path) -> Path:
    dst = tmp_path / "widowx"
    shutil.copytree(robot_dir("widowx"), dst)
    return dst


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def expect_error(folder: Path, *fragments: str) -> RobotDescriptionError:
    with pytest.raises(RobotDescriptionError) as info:
        load_robot(folder)
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, message
    return info.value


def test_copy_loads(robot_copy: Path) -> None:
    r = load_robot(robot_copy)
    assert r.name == "widowx"
    assert r.description.source == robot_copy / "robot.toml"


def test_other_top_level_tables_are_ignored(robot_copy: Path) -> None:
    toml = robot_copy / "robot.toml"
    toml.write_text(toml.read_text() + "\n[sim]\nanything = 1\n")
    assert load_description(robot_copy).name == "widowx"


@pytest.mark.parametrize(
    ("old", "new", "fragments"),
    [
        ('name = "widowx"', 'name = "widowx"\ncolour = "red"', ("robot.colour", "unknown key")),
        ("margin_rad = 0.05", "margin_rad = 0.05\nmargin_deg = 3", ("robot.joints.margin_deg",)),
        ("margin_rad = 0.05", 'margin_rad = "small"', ("robot.joints.margin_rad", "number")),
        ("binarize_gripper = true", "binarize_gripper = 1", ("robot.action.binarize_gripper",)),
        ('tcp_site = "ee_gripper"', "tcp_site = 3", ("robot.tcp_site", "string")),
        (
            "lower_rad = [-3.14158265, -1.88496,",
            "lower_rad = [-3.14158265,",
            ("robot.joints.lower_rad", "expected 6 numbers, got 5"),
        ),
        (
            "upper_rad = [3.14158265, 1.98968,",
            "upper_rad = [3.14158265, -1.9,",
            ("robot.joints.lower_rad", "'shoulder'", "must be <"),
        ),
        (
            "lo_m = [0.10, -0.18, 0.015]",
            "lo_m = [0.50, -0.18, 0.015]",
            ("robot.workspace.tcp.lo_m", "x: lo 0.5 must be < hi 0.45"),
        ),
        ("closed_m = 0.015", "closed_m = 0.04", ("robot.gripper.closed_m", "must be <")),
        (
            "sleep = [0.0, -1.80,",
            "sleep = [0.0, -1.86,",
            ("robot.poses.sleep", "'shoulder'", "outside its limits"),
        ),
        ('mjcf = "wx250s.xml"', 'mjcf = "missing.xml"', ("robot.mjcf", "not found")),
        ("margin_rad = 0.05", "margin_rad = 2.0", ("robot.joints.margin_rad", "no range")),
        ('step_clip = "per_axis"', 'step_clip = "box"', ("robot.action.step_clip",)),
        ("gripper_threshold = 0.5", "gripper_threshold = 1.5", ("robot.action.gripper_threshold",)),
        (
            "home = [-0.0184, 0.0399, 0.2224, -0.0046, 1.3652, 0.0015]",
            "",
            ("robot.poses.home", "missing"),
        ),
    ],
)
def test_bad_robot_toml(robot_copy: Path, old: str, new: str, fragments: tuple[str, ...]) -> None:
    toml = robot_copy / "robot.toml"
    edit(toml, old, new)
    err = expect_error(robot_copy, str(toml), *fragments)
    assert err.source == str(toml)


def test_invalid_toml_syntax(robot_copy: Path) -> None:
    toml = robot_copy / "robot.toml"
    edit(toml, 'name = "widowx"', 'name = "widowx')
    expect_error(robot_copy, str(toml), "invalid TOML")


def test_missing_robot_table(robot_copy: Path) -> None:
    toml = robot_copy / "robot.toml"
    toml.write_text("[control]\naction_hz = 5.0\n")
    expect_error(robot_copy, str(toml), "[robot]")


def test_home_outside_workspace(robot_copy: Path) -> None:
    toml = robot_copy / "robot.toml"
    edit(toml, "hi_m = [0.45, 0.28, 0.25]", "hi_m = [0.25, 0.28, 0.25]")
    expect_error(robot_copy, str(toml), "robot.workspace.tcp", "home pose puts the TCP")


def test_limits_beyond_mjcf_range(robot_copy: Path) -> None:
    edit(
        robot_copy / "robot.toml", "upper_rad = [3.14158265, 1.98968,", "upper_rad = [3.2, 1.98968,"
    )
    expect_error(robot_copy, "wx250s.xml", "'waist'", "exceed the MJCF range")


# Malformed MJCF -------------------------------------------------------------------------------


def test_mjcf_xml_syntax_error(robot_copy: Path) -> None:
    mjcf = robot_copy / "wx250s.xml"
    edit(mjcf, "</worldbody>", "</worldbodyy>")
    expect_error(robot_copy, str(mjcf.resolve()), "MuJoCo could not load it")


def test_mjcf_compile_error(robot_copy: Path) -> None:
    mjcf = robot_copy / "wx250s.xml"
    edit(mjcf, 'joint="left_finger" kp="200"', 'joint="no_such_joint" kp="200"')
    expect_error(robot_copy, str(mjcf.resolve()), "MuJoCo could not load it", "no_such_joint")


def test_mjcf_missing_site(robot_copy: Path) -> None:
    mjcf = robot_copy / "wx250s.xml"
    edit(mjcf, '<site name="ee_gripper"', '<site name="tool"')
    expect_error(robot_copy, str(mjcf.resolve()), "no site named 'ee_gripper'", "tcp_site")


def test_mjcf_missing_joint(robot_copy: Path) -> None:
    mjcf = robot_copy / "wx250s.xml"
    edit(mjcf, '<joint name="elbow"', '<joint name="elbow_pitch"')
    edit(mjcf, 'joint="elbow" forcerange', 'joint="elbow_pitch" forcerange')
    expect_error(robot_copy, str(mjcf.resolve()), "no joint named 'elbow'", "joints.names")


def cut_element(path: Path, opening: str) -> None:
    text = path.read_text()
    start = text.index(opening)
    end = text.index("/>", start) + 2
    path.write_text(text[:start] + text[end:])


def test_mjcf_pinocchio_cannot_load(robot_copy: Path) -> None:
    # Without inertia from geoms, a welded body with no <inertial> is massless: MuJoCo
    # compiles it, Pinocchio rejects it.
    mjcf = robot_copy / "wx250s.xml"
    edit(mjcf, 'autolimits="true"', 'autolimits="true" inertiafromgeom="false"')
    cut_element(mjcf, '<inertial pos="0.009687')
    expect_error(robot_copy, str(mjcf.resolve()), "Pinocchio could not load it")


def test_grasps_and_lifts_a_small_cube(robot: Robot) -> None:
    # The MJCF attached into a table scene: a 3 cm, 50 g cube is pinched and lifted 10 cm.
    scene = mujoco.MjSpec()
    scene.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    scene.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    scene.option.impratio = 10.0
    scene.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.1])
    arm = mujoco.MjSpec.from_file(str(robot.description.mjcf_path))
    scene.worldbody.add_frame().attach_body(arm.body("base_link"), "wx/", "")
    cube = scene.worldbody.add_body(name="cube", pos=[0.30, 0.0, 0.015])
    cube.add_freejoint()
    cube.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.015] * 3, mass=0.05)
    m = scene.compile()
    d = mujoco.MjData(m)

    ik = PinocchioIK(robot, IKConfig(max_iterations=30), tick_s=10.0)
    above = robot.tcp_pose(robot.home_q)
    above[:3, 3] = [0.30, 0.0, 0.12]
    grasp = above.copy()
    grasp[2, 3] = 0.015
    q_above = ik.solve(above, q_start=robot.home_q).q
    q_grasp = ik.solve(grasp).q

    arm_qpos = [m.joint(f"wx/{n}").qposadr[0] for n in robot.joint_names]
    arm_act = [m.actuator(f"wx/{n}").id for n in robot.joint_names]
    gripper = m.actuator("wx/gripper").id
    d.qpos[arm_qpos] = q_above
    d.qpos[m.joint("wx/left_finger").qposadr[0]] = robot.gripper.open_m
    d.qpos[m.joint("wx/right_finger").qposadr[0]] = -robot.gripper.open_m

    def drive(q_from: np.ndarray, q_to: np.ndarray, finger_m: float, seconds: float) -> None:
        steps = int(seconds / m.opt.timestep)
        for i in range(steps):
            s = min(1.0, 2.0 * (i + 1) / steps)  # move in the first half, then settle
            d.ctrl[arm_act] = (1.0 - s) * q_from + s * q_to
            d.ctrl[gripper] = finger_m
            mujoco.mj_step(m, d)

    drive(q_above, q_above, robot.gripper.open_m, 0.5)
    drive(q_above, q_grasp, robot.gripper.open_m, 1.0)
    drive(q_grasp, q_grasp, robot.gripper.closed_m, 0.6)
    drive(q_grasp, q_above, robot.gripper.closed_m, 1.5)
    assert d.body("cube").xpos[2] > 0.10
