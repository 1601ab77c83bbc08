"""The scene, the MuJoCo driver, observations and off-thread rendering."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from vote_ctrl.control.ik import PinocchioIK
from vote_ctrl.control.settings import IKConfig
from vote_ctrl.drivers.base import Driver
from vote_ctrl.policy.base import WRIST_CAMERA, Observation
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.sim.driver import DriverStateError, MujocoDriver
from vote_ctrl.sim.observe import SimInputs, SimObservationSource, SimState, snapshot_from_state
from vote_ctrl.sim.render import SnapshotRenderer, render_snapshot
from vote_ctrl.sim.scene import (
    ROBOT_PREFIX,
    THIRD_PERSON_CAMERA,
    SceneError,
    SimScene,
    build_scene,
    scene_file,
)
from vote_ctrl.sim.tasks import Episode, load_task, sample_episode
from vote_ctrl.timing.clock import SimClock, WallClock

SERVO_DT = 0.002


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture(scope="module")
def scene(robot: Robot) -> SimScene:
    return build_scene(robot, load_task("put_in_bowl"))


@pytest.fixture(scope="module")
def episode(scene: SimScene) -> Episode:
    assert scene.task is not None
    return sample_episode(scene.task, 2)


def tcp(robot: Robot, q: np.ndarray) -> np.ndarray:
    return robot.tcp_pose(q)[:3, 3]


def run_servo(clock: SimClock, driver: MujocoDriver, seconds: float, q, qd=None) -> None:
    qd = np.zeros(6) if qd is None else qd
    for _ in range(round(seconds / SERVO_DT)):
        clock.advance(SERVO_DT)
        driver.command(q, qd)


# Scene ----------------------------------------------------------------------------------------


def test_scene_options_and_names(scene: SimScene, robot: Robot) -> None:
    m = scene.model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.impratio == pytest.approx(10.0)
    assert m.opt.timestep == pytest.approx(SERVO_DT)
    assert m.vis.global_.offwidth >= 224 and m.vis.global_.offheight >= 224
    assert [o.name for o in scene.objects] == ["red_cube", "green_cube", "blue_cube", "bowl"]
    assert scene.object("bowl").mocap_id == 0
    assert m.site(scene.tcp_site_id).name == ROBOT_PREFIX + robot.tcp_site
    assert scene.camera_id("wrist") == m.cam(ROBOT_PREFIX + "wrist_cam").id
    with pytest.raises(ValueError, match="no camera 'top'"):
        scene.camera_id("top")


def test_table_top_is_the_base_plane(scene: SimScene, robot: Robot) -> None:
    data = scene.new_data()
    scene.reset(data)
    table = scene.model.geom("table")
    top = data.geom_xpos[table.id][2] + table.size[2]
    assert top == pytest.approx(robot.workspace.table_z_m, abs=1e-12)
    np.testing.assert_allclose(
        data.site_xpos[scene.tcp_site_id], tcp(robot, robot.home_q), atol=1e-9
    )


def test_workspace_in_the_third_person_view(scene: SimScene, robot: Robot) -> None:
    data = scene.new_data()
    scene.reset(data)
    cam = scene.camera_id(THIRD_PERSON_CAMERA)
    pos = data.cam_xpos[cam]
    rot = data.cam_xmat[cam].reshape(3, 3)  # columns: right, up, backward
    focal = 0.5 / np.tan(np.deg2rad(scene.model.cam_fovy[cam]) / 2)  # per image height
    ws = robot.workspace.tcp
    for x in (ws.lo_m[0], ws.hi_m[0]):
        for y in (ws.lo_m[1], ws.hi_m[1]):
            c = rot.T @ (np.array([x, y, robot.workspace.table_z_m]) - pos)
            assert c[2] < 0  # in front of the camera
            u, v = focal * c[0] / -c[2], focal * c[1] / -c[2]  # square image: [-0.5, 0.5]
            assert abs(u) < 0.5 and abs(v) < 0.5, (x, y, u, v)


@pytest.mark.filterwarnings("ignore:Attach conflict")
def test_scene_errors(robot: Robot, tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="no such scene"):
        scene_file("kitchen")
    bare = tmp_path / "bare.xml"
    bare.write_text('<mujoco><worldbody><camera name="third_person"/></worldbody></mujoco>')
    with pytest.raises(SceneError, match="integrator must be implicitfast"):
        build_scene(robot, scene=bare)
    with pytest.raises(SceneError, match="not found"):
        build_scene(robot, scene=tmp_path / "none.xml")


def test_reset_places_the_episode(scene: SimScene, episode: Episode) -> None:
    data = scene.new_data()
    scene.reset(data, episode)
    for pose in episode.objects:
        np.testing.assert_allclose(scene.object_position(data, pose.name), pose.pos_m)
        np.testing.assert_allclose(scene.object_quat(data, pose.name), pose.quat)
    start = data.qpos.copy()
    mujoco.mj_step(scene.model, data, 250)  # 0.5 s: the cubes rest where they were put
    for obj in scene.objects:
        if obj.qpos_adr >= 0:
            xyz = slice(obj.qpos_adr, obj.qpos_adr + 3)
            assert np.abs(data.qpos[xyz] - start[xyz]).max() < 1e-3
    other = sample_episode(load_task("pick_cube"), 0)
    with pytest.raises(ValueError, match="episode of task 'pick_cube'"):
        scene.reset(data, other)


def test_object_touches_robot(scene: SimScene, episode: Episode) -> None:
    data = scene.new_data()
    scene.reset(data, episode)
    name = episode.target_name
    assert not scene.object_touches_robot(data, name)  # on the table
    obj = scene.object(name)
    pad = data.geom_xpos[scene.model.geom(ROBOT_PREFIX + "left_pad").id]
    data.qpos[obj.qpos_adr : obj.qpos_adr + 3] = pad
    mujoco.mj_forward(scene.model, data)
    assert scene.object_touches_robot(data, name)


# Driver ---------------------------------------------------------------------------------------


def test_is_a_driver(scene: SimScene) -> None:
    assert isinstance(MujocoDriver(scene, SimClock()), Driver)


def test_connect_does_not_move(scene: SimScene, episode: Episode, robot: Robot) -> None:
    clock = SimClock(start_s=5.0)
    driver = MujocoDriver(scene, clock, episode=episode)
    before = driver.data.qpos.copy()
    state = driver.connect()
    np.testing.assert_array_equal(driver.data.qpos, before)
    assert driver.physics_time_s == 0.0 and driver.t0_s == 5.0 and state.t_s == 5.0
    np.testing.assert_allclose(state.q, robot.home_q)
    assert state.gripper == pytest.approx(1.0)
    # Braked until enabled: time passes, the arm stays put.
    clock.advance(0.5)
    held = driver.read()
    assert np.abs(held.q - robot.home_q).max() < 2e-3
    with pytest.raises(DriverStateError, match="enable"):
        driver.command(robot.home_q, np.zeros(6))


def test_calls_before_connect_and_after_close(scene: SimScene) -> None:
    driver = MujocoDriver(scene, SimClock())
    with pytest.raises(DriverStateError, match="connect"):
        driver.read()
    driver.connect()
    driver.enable()
    driver.close()
    with pytest.raises(DriverStateError, match="closed"):
        driver.read()
    assert driver.snapshot().qpos.shape == (scene.model.nq,)


def test_physics_follows_the_sim_clock(scene: SimScene) -> None:
    clock = SimClock(start_s=1.0)
    driver = MujocoDriver(scene, clock)
    driver.connect()
    driver.enable()
    clock.advance(0.1)
    assert driver.read().t_s == pytest.approx(1.1)
    assert driver.physics_time_s == pytest.approx(0.1)
    assert driver.data.time == pytest.approx(0.1)
    clock.advance(0.0011)  # less than a timestep: nothing to do
    assert driver.read().t_s == pytest.approx(1.1)
    clock.advance(0.0009)
    assert driver.read().t_s == pytest.approx(1.102)
    clock.sleep_until(3.0)
    driver.hold()
    assert driver.physics_time_s == pytest.approx(2.0)


def test_physics_follows_the_wall_clock(scene: SimScene) -> None:
    clock = WallClock()
    driver = MujocoDriver(scene, clock)
    driver.connect()
    driver.enable()
    time.sleep(0.1)
    state = driver.read()
    assert 0.09 <= driver.physics_time_s <= clock.now() - driver.t0_s + 1e-9
    assert state.t_s == pytest.approx(driver.t0_s + driver.physics_time_s)


def reach_target(robot: Robot) -> np.ndarray:
    ik = PinocchioIK(robot, IKConfig(max_iterations=50), tick_s=10.0)
    goal = robot.tcp_pose(robot.home_q)
    goal[:3, 3] = [0.33, 0.12, 0.06]
    result = ik.solve(goal, q_start=robot.home_q)
    assert result.converged
    return result.q


# With gravity feed-forward the residual is the joints' friction dead band (frictionloss
# 0.1 N.m / kp 50 = 2 mrad per joint: ~1 mm at the TCP); without it the arm sags ~1.5 cm.
@pytest.mark.parametrize(("gravity", "tolerance_mm"), [(True, 2.0), (False, None)])
def test_command_tracks_a_joint_target(
    scene: SimScene, robot: Robot, gravity: bool, tolerance_mm: float | None
) -> None:
    clock = SimClock()
    driver = MujocoDriver(scene, clock, gravity_compensation=gravity)
    q0 = driver.connect().q
    driver.enable()
    q1 = reach_target(robot)
    ramp_s = 1.0
    n = round(ramp_s / SERVO_DT)
    for j in range(1, n + 1):  # a smooth ramp with its velocity feed-forward
        s = 0.5 - 0.5 * np.cos(np.pi * j / n)
        sd = 0.5 * np.pi / ramp_s * np.sin(np.pi * j / n)
        clock.advance(SERVO_DT)
        driver.command(q0 + s * (q1 - q0), sd * (q1 - q0))
    run_servo(clock, driver, 0.5, q1)
    err_mm = 1e3 * float(np.linalg.norm(tcp(robot, driver.read().q) - tcp(robot, q1)))
    if tolerance_mm is not None:
        assert err_mm < tolerance_mm
    else:
        assert err_mm > 5.0


# The PiPER's and the OpenArm's MJCF compensate gravity through their actuators (the firmware
# holds the arm up); the driver must not add robot.gravity on top: done twice, it pushed the
# PiPER's TCP ~11 mm above a low command and its scripted expert never reached the cube.
@pytest.mark.parametrize("name", ["piper", "openarm"])
def test_an_arm_whose_model_compensates_gravity_holds_a_low_pose(name: str) -> None:
    arm = load_robot(name)
    arm_scene = build_scene(arm, load_task("pick_cube"))
    clock = SimClock()
    driver = MujocoDriver(arm_scene, clock)
    assert not driver.gravity_compensation
    q0 = driver.connect().q
    driver.enable()
    goal = arm.tcp_pose(arm.home_q)
    goal[:3, 3] += [0.0, 0.03, -0.05]  # 5 cm lower: the grasp height
    ik = PinocchioIK(arm, IKConfig(max_iterations=50), tick_s=10.0)
    result = ik.solve(goal, q_start=arm.home_q)
    assert result.converged
    n = arm.n_joints
    for j in range(1, 501):  # a 1 s ramp, then 0.5 s of holding
        clock.advance(SERVO_DT)
        driver.command(q0 + min(j / 250, 1.0) * (result.q - q0), np.zeros(n))
    err_mm = 1e3 * float(np.linalg.norm(tcp(arm, driver.read().q) - goal[:3, 3]))
    assert err_mm < 2.0


def test_tau_ff_replaces_gravity(scene: SimScene, robot: Robot) -> None:
    clock = SimClock()
    driver = MujocoDriver(scene, clock)
    q = driver.connect().q
    driver.enable()
    for _ in range(250):
        clock.advance(SERVO_DT)
        driver.command(q, np.zeros(6), tau_ff=np.zeros(6))
    np.testing.assert_allclose(driver.data.qfrc_applied[scene.arm_dof_adr], 0.0)
    assert np.linalg.norm(tcp(robot, driver.read().q) - tcp(robot, q)) > 3e-3


def test_bad_commands(scene: SimScene) -> None:
    driver = MujocoDriver(scene, SimClock())
    driver.connect()
    driver.enable()
    with pytest.raises(ValueError, match="shape"):
        driver.command(np.zeros(5), np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        driver.command(np.full(6, np.nan), np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        driver.set_gripper(float("inf"))


def test_gripper_and_hold(scene: SimScene, robot: Robot) -> None:
    clock = SimClock()
    driver = MujocoDriver(scene, clock)
    q = driver.connect().q
    driver.enable()
    driver.set_gripper(0.0)
    driver.hold()
    for _ in range(200):
        clock.advance(SERVO_DT)
        state = driver.read()
    assert state.gripper == pytest.approx(0.0, abs=0.03)
    left, right = driver.data.qpos[scene.finger_qpos_adr]
    assert right == pytest.approx(-left, abs=1e-4)
    assert np.abs(state.q - q).max() < 2e-3


def test_estop_drops_stiffness(scene: SimScene, robot: Robot) -> None:
    clock = SimClock()
    driver = MujocoDriver(scene, clock)
    q = driver.connect().q
    driver.enable()
    run_servo(clock, driver, 0.2, q)
    driver.estop()
    assert driver.mode == "estopped"
    with pytest.raises(DriverStateError, match="e-stopped"):
        driver.command(q, np.zeros(6))
    driver.hold()  # stays e-stopped
    assert driver.mode == "estopped"
    m, d = scene.model, driver.data
    kv = -m.actuator_biasprm[scene.arm_actuator_ids, 2]
    speeds = []
    for _ in range(250):
        clock.advance(SERVO_DT)
        state = driver.read()
        speeds.append(np.abs(state.qd).max())
        # Only damping acts: no position term, no feed-forward.
        np.testing.assert_allclose(
            d.actuator_force[scene.arm_actuator_ids], -kv * d.qvel[scene.arm_dof_adr], atol=0.2
        )
        assert not d.qfrc_applied[scene.arm_dof_adr].any()
    sag = np.abs(state.q - q).max()
    assert sag > 0.05  # the arm sinks under gravity ...
    assert max(speeds) < 3.0  # ... damped, not in free fall
    driver.enable()  # re-arms from the measured pose
    q_now = driver.read().q
    clock.advance(0.5)
    assert np.abs(driver.read().q - q_now).max() < 5e-3


def test_reset_starts_a_new_episode(scene: SimScene, episode: Episode) -> None:
    clock = SimClock()
    driver = MujocoDriver(scene, clock, episode=episode)
    driver.connect()
    driver.enable()
    clock.advance(0.3)
    driver.read()
    driver.reset(episode)
    assert driver.mode == "created" and driver.physics_time_s == 0.0
    driver.connect()
    assert driver.t0_s == pytest.approx(clock.now())


# Observations and rendering --------------------------------------------------------------------


def test_observe_is_a_snapshot(scene: SimScene, episode: Episode, robot: Robot) -> None:
    clock = SimClock()
    driver = MujocoDriver(scene, clock, episode=episode)
    driver.connect()
    driver.enable()
    source = SimObservationSource(driver, episode)
    clock.advance(0.2)
    obs = source.observe(1, clock.now())
    assert obs.step == 1 and obs.t_obs_s == pytest.approx(0.2) and obs.image is None
    assert obs.instruction == episode.instruction
    assert obs.proprio.shape == (7,)
    np.testing.assert_allclose(obs.proprio[:6], driver.data.qpos[scene.arm_qpos_adr])
    # The control side sends the snapshot only: nothing privileged, nothing rendered.
    assert sorted(obs.state) == sorted(
        ["sim/t_s", "sim/physics_time", "sim/qpos", "sim/qvel", "sim/mocap_pos", "sim/mocap_quat"]
    )
    assert obs.privileged is None and not obs.images
    snap = snapshot_from_state(dict(obs.state))
    assert snap.t_s == pytest.approx(0.2)
    np.testing.assert_array_equal(snap.qpos, driver.data.qpos)
    assert all(isinstance(v, np.ndarray) for v in obs.state.values())
    with pytest.raises(KeyError, match="sim/qpos"):
        snapshot_from_state({})
    # Where the policy runs, SimInputs makes the privileged state from that snapshot.
    inputs = SimInputs(scene)
    inputs.set_episode(episode)
    st = inputs(obs).privileged
    assert isinstance(st, SimState) and st.tcp_pose.shape == (4, 4)
    np.testing.assert_allclose(st.tcp_pose, robot.tcp_pose(obs.proprio[:6]))
    assert st.gripper == obs.proprio[6]
    assert st.object_pos.shape == (4, 3) and st.object_quat.shape == (4, 4)
    assert st.target_index == episode.target_index
    np.testing.assert_allclose(
        st.target_pos, scene.object_position(driver.data, episode.target_name)
    )
    np.testing.assert_allclose(st.target_start_pos, episode.objects[episode.target_index].pos_m)
    assert st.bowl_pos is not None
    np.testing.assert_allclose(st.pos("bowl"), st.bowl_pos)
    np.testing.assert_allclose(st.bowl_pos, scene.object_position(driver.data, "bowl"))
    assert inputs(obs).image is None  # no image size: nothing rendered


def test_render_off_thread(scene: SimScene, episode: Episode) -> None:
    clock = SimClock()
    driver = MujocoDriver(scene, clock, episode=episode)
    driver.connect()
    driver.enable()
    source = SimObservationSource(driver, episode)
    obs = source.observe(0, clock.now())
    prepare = SimInputs(scene, image_size=(48, 64), wrist_size=(32, 32))  # (height, width)
    prepare.set_episode(episode)
    out: dict[str, Observation] = {}
    errors: list[BaseException] = []

    def planner_thread() -> None:
        try:
            out["obs"] = prepare(obs)
            out["again"] = prepare(obs)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)
        finally:
            prepare.close()

    worker = threading.Thread(target=planner_thread)
    worker.start()
    worker.join(60.0)
    assert not errors, errors
    image = out["obs"].image
    assert image is not None and image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert image.std() > 5.0  # not a blank frame
    np.testing.assert_array_equal(image, out["again"].image)  # same snapshot, same image
    wrist = out["obs"].images[WRIST_CAMERA]
    assert wrist.shape == (32, 32, 3) and wrist.std() > 1.0
    assert obs.image is None  # the input observation is untouched


def test_renderer_is_bound_to_its_thread(scene: SimScene) -> None:
    data = scene.new_data()
    scene.reset(data)
    snap = scene.snapshot(data, 0.0)
    renderer = SnapshotRenderer(scene, 32, 32)
    renderer.render(snap)
    errors: list[BaseException] = []

    def other() -> None:
        try:
            renderer.render(snap)
        except RuntimeError as exc:
            errors.append(exc)

    worker = threading.Thread(target=other)
    worker.start()
    worker.join(30.0)
    renderer.close()
    assert errors and "cannot render on thread" in str(errors[0])


def test_image_size_limits(scene: SimScene) -> None:
    with pytest.raises(ValueError, match="offscreen buffer"):
        SnapshotRenderer(scene, 2048, 2048)
    with pytest.raises(ValueError, match="positive"):
        SimInputs(scene, image_size=(0, 32))
    data = scene.new_data()
    scene.reset(data)
    image = render_snapshot(scene, scene.snapshot(data, 0.0), 40, 30)
    assert image.shape == (30, 40, 3)
