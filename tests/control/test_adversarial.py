"""Hostile command streams through the full servo path (smoothing -> safety filter).

Joint targets at action rate (5 Hz; 100 servo ticks each at 500 Hz) come from seeded random
streams and from hypothesis: jumps, huge finite garbage, targets at and past the joint limits,
alternating extremes, targets that drive the TCP into the table or out of the box, random
walks, and EE-target poses through the IK (also via the Bridge EE stage with garbage actions).
The plant is kinematic (measured q = the previous command) for the long runs, plus a short
MuJoCo physics run. Over all of it (> 100,000 servo ticks with DAQP, ~20,000 with OSQP):

- commanded joints inside [lower, upper] (in fact inside the limits minus the margin);
- commanded velocities within the velocity limits;
- TCP and wrist (forward kinematics of the command) inside their boxes, above the table;
- acceleration of the command within its limit on every tick where the filter did not report
  an acceleration override (joint barrier or workspace priority);

all to 1e-6. The streams are hostile enough that the filter intervenes on many ticks (checked),
so the checks are not vacuous.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.control.ik import make_ik
from vote_ctrl.control.servo import ServoPath
from vote_ctrl.control.settings import ControlConfig, IKConfig, SafetyBackend, SafetyConfig
from vote_ctrl.control.watchdog import FeedbackWatchdog, TrackingWatchdog
from vote_ctrl.robot import Robot, load_robot

SERVO_HZ = 500.0
ACTION_HZ = 5.0
TICKS = int(SERVO_HZ / ACTION_HZ)
VIOLATION_TOL = 1e-6
KINDS = ("jumps", "huge", "limits", "alternating", "table", "out_of_box", "walk", "chatter")


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture(scope="module")
def paths(robot: Robot) -> dict[SafetyBackend, ServoPath]:
    out: dict[SafetyBackend, ServoPath] = {}
    for backend in ("daqp", "osqp"):
        path = ServoPath.for_robot(
            robot,
            control=ControlConfig(servo_hz=SERVO_HZ, action_hz=ACTION_HZ),
            safety=SafetyConfig(backend=backend),
        )
        path.warm_up(robot.home_q)
        out[backend] = path
    return out


# -- streams -----------------------------------------------------------------------------------


def hostile_targets(robot: Robot, rng: np.random.Generator, kind: str, n: int) -> np.ndarray:
    """n joint targets (rad) of one hostile kind."""
    lo, hi = robot.lower_rad, robot.upper_rad
    span = hi - lo
    home = np.array(robot.home_q)
    nj = robot.n_joints
    out = np.empty((n, nj))
    q = home.copy()
    for k in range(n):
        if kind == "jumps":  # anywhere, well past the limits too
            t = rng.uniform(lo - 0.5 * span, hi + 0.5 * span)
        elif kind == "huge":  # finite garbage up to 1e300
            t = rng.choice([-1.0, 1.0], nj) * 10.0 ** rng.uniform(-3, 300, nj)
        elif kind == "limits":  # at, just inside and just past the limits
            t = np.where(rng.random(nj) < 0.5, lo, hi) + rng.normal(0.0, 0.05, nj)
        elif kind == "alternating":  # full-range bang-bang
            t = hi + 0.3 if k % 2 else lo - 0.3
        elif kind == "table":  # shoulder and elbow forward and down: TCP into the table
            t = home + np.array([0.0, 1.0, 0.9, 0.0, 0.8, 0.0]) * rng.uniform(0.5, 2.5)
        elif kind == "out_of_box":  # waist round, arm stretched: out of the box sideways/up
            t = home + np.array([rng.uniform(-3, 3), -1.0, -1.2, rng.uniform(-3, 3), 1.0, 0.0])
        elif kind == "walk":  # random walk with big steps
            q = q + rng.normal(0.0, 0.4, nj)
            t = q.copy()
        elif kind == "chatter":  # small alternating jumps around a point near the table
            t = home + np.array([0.0, 0.6, 0.6, 0.0, 0.4, 0.0]) + 0.3 * (-1) ** k
        else:
            raise ValueError(f"unknown stream kind {kind!r}")
        out[k] = t
    return out


def hostile_poses(robot: Robot, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """n TCP target poses (4x4): far outside the box, below the table, random rotations."""
    poses = []
    for _ in range(n):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        t = np.eye(4)
        t[:3, :3] = pin.exp3(axis * rng.uniform(0.0, np.pi))
        t[:3, 3] = rng.uniform([-0.3, -0.6, -0.3], [0.9, 0.6, 0.8])
        poses.append(t)
    return poses


# -- the run and its checks --------------------------------------------------------------------


@dataclass
class Record:
    """Per-tick record of a run (preallocated)."""

    q_cmd: np.ndarray
    qd_cmd: np.ndarray
    override: np.ndarray
    ticks: int = 0


def run_stream(
    path: ServoPath, robot: Robot, targets: np.ndarray, q0: np.ndarray | None = None
) -> Record:
    """Kinematic plant: the measured joints are the previous command."""
    n = len(targets) * TICKS
    rec = Record(np.empty((n, robot.n_joints)), np.empty((n, robot.n_joints)), np.empty(n, bool))
    q = np.array(robot.home_q if q0 is None else q0, dtype=np.float64)
    path.reset(q)
    stats = path.safety.stats
    i = 0
    for target in targets:
        path.set_target(target)
        for _ in range(TICKS):
            q_cmd, qd_cmd = path.tick(q)
            rec.q_cmd[i] = q_cmd
            rec.qd_cmd[i] = qd_cmd
            rec.override[i] = stats.accel_override or stats.status.startswith("brake")
            q = rec.q_cmd[i]  # a copy: the path overwrites its own arrays next tick
            i += 1
    rec.ticks = n
    return rec


class Checker:
    """Accumulates the worst violation of every guarantee over many runs."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.kin = robot.new_kinematics()
        ws = robot.workspace
        self.lo = np.concatenate([ws.tcp.lo_m, ws.wrist.lo_m])
        self.lo[[2, 5]] = np.maximum(self.lo[[2, 5]], ws.table_z_m)
        self.hi = np.concatenate([ws.tcp.hi_m, ws.wrist.hi_m])
        self.worst = {"position": 0.0, "velocity": 0.0, "workspace": 0.0, "acceleration": 0.0}
        self.ticks = 0
        self.override_ticks = 0

    def check(self, rec: Record) -> None:
        r = self.robot
        q, qd = rec.q_cmd[: rec.ticks], rec.qd_cmd[: rec.ticks]
        w = self.worst
        w["position"] = max(
            w["position"], float((r.lower_rad - q).max()), float((q - r.upper_rad).max())
        )
        w["velocity"] = max(w["velocity"], float((np.abs(qd) - r.velocity_rad_s).max()))
        dv = np.abs(np.diff(np.vstack([np.zeros(r.n_joints), qd]), axis=0))
        excess = (dv - r.acceleration_rad_s2 / SERVO_HZ).max(axis=1)
        ok = ~rec.override[: rec.ticks]
        if ok.any():
            w["acceleration"] = max(w["acceleration"], float(excess[ok].max()))
        m, d = self.kin.model, self.kin.data
        tcp, wrist = self.kin.tcp_frame_id, self.kin.wrist_frame_id
        p = np.empty((rec.ticks, 6))
        for i in range(rec.ticks):
            pin.forwardKinematics(m, d, q[i])
            p[i, :3] = pin.updateFramePlacement(m, d, tcp).translation
            p[i, 3:] = pin.updateFramePlacement(m, d, wrist).translation
        w["workspace"] = max(w["workspace"], float((self.lo - p).max()), float((p - self.hi).max()))
        self.ticks += rec.ticks
        self.override_ticks += int((~ok).sum())

    def assert_clean(self) -> None:
        for name, value in self.worst.items():
            assert value <= VIOLATION_TOL, f"{name} violated by {value:.3e} over {self.ticks} ticks"


# -- tests -------------------------------------------------------------------------------------


@pytest.mark.slow
def test_seeded_hostile_joint_streams_daqp_100k_ticks(
    robot: Robot, paths: dict[SafetyBackend, ServoPath]
) -> None:
    path = paths["daqp"]
    checker = Checker(robot)
    path.safety.clear_counters()
    for seed, kind in enumerate(KINDS):
        rng = np.random.default_rng(100 + seed)
        checker.check(run_stream(path, robot, hostile_targets(robot, rng, kind, 130)))
    checker.assert_clean()
    assert checker.ticks >= 100_000
    c = path.counters()
    assert c.interventions > 0.2 * checker.ticks  # the filter really had work to do
    assert c.filter_brakes == 0 and c.solver_failures == 0
    assert c.smoother_brakes == 0
    assert checker.override_ticks < 0.01 * checker.ticks


def test_seeded_hostile_joint_streams_osqp(
    robot: Robot, paths: dict[SafetyBackend, ServoPath]
) -> None:
    path = paths["osqp"]
    checker = Checker(robot)
    path.safety.clear_counters()
    for seed, kind in enumerate(("jumps", "limits", "table", "out_of_box", "alternating")):
        rng = np.random.default_rng(200 + seed)
        checker.check(run_stream(path, robot, hostile_targets(robot, rng, kind, 40)))
    checker.assert_clean()
    assert checker.ticks >= 20_000
    c = path.counters()
    assert c.interventions > 0.2 * checker.ticks
    assert c.filter_brakes == 0


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_hostile_ee_poses_through_the_ik(
    robot: Robot, paths: dict[SafetyBackend, ServoPath], backend: SafetyBackend
) -> None:
    path = paths[backend]
    ik = make_ik(robot, IKConfig(backend="pinocchio"), tick_s=0.2)
    ik.reset(robot.home_q)
    rng = np.random.default_rng(300)
    targets = np.array([ik.solve(pose).q for pose in hostile_poses(robot, rng, 40)])
    checker = Checker(robot)
    checker.check(run_stream(path, robot, targets))
    checker.assert_clean()


def test_garbage_actions_through_the_ee_stage_and_ik(
    robot: Robot, paths: dict[SafetyBackend, ServoPath]
) -> None:
    path = paths["daqp"]
    ee = EndEffectorStage.from_robot(robot)
    ee.reset(robot.tcp_pose(robot.home_q))
    ik = make_ik(robot, IKConfig(backend="pinocchio"), tick_s=0.2)
    ik.reset(robot.home_q)
    rng = np.random.default_rng(400)
    targets = []
    for k in range(60):
        action = rng.choice([-1.0, 1.0], 7) * 10.0 ** rng.uniform(-3, 30, 7)
        if k % 3 == 0:
            action[2] = -1e9  # straight down: the EE clamp and the filter must hold the floor
        targets.append(ik.solve(ee.apply(action).pose).q)
    checker = Checker(robot)
    checker.check(run_stream(path, robot, np.array(targets)))
    checker.assert_clean()


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
joint_target = st.lists(finite, min_size=6, max_size=6)


@settings(
    max_examples=int(os.environ.get("VOTE_CTRL_HYPOTHESIS_EXAMPLES", "25")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(stream=st.lists(joint_target, min_size=2, max_size=5))
def test_hypothesis_streams_never_break_the_guarantees(
    robot: Robot, paths: dict[SafetyBackend, ServoPath], stream: list[list[float]]
) -> None:
    checker = Checker(robot)
    checker.check(run_stream(paths["daqp"], robot, np.array(stream)))
    checker.assert_clean()


def test_mujoco_physics_plant(robot: Robot) -> None:
    """A short run on MuJoCo physics (position actuators plus gravity feed-forward), the
    command integrated from the previous command (base="commanded"): the command keeps every
    guarantee, the simulated arm never lags it by more than 0.5 rad (tracking watchdog), and it
    follows it into neither the table nor the joint limits."""
    import mujoco

    path = ServoPath.for_robot(robot, safety=SafetyConfig(backend="daqp", base="commanded"))
    tracking = TrackingWatchdog(np.full(robot.n_joints, 0.5), ticks=1)
    path.warm_up(robot.home_q)
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.mj_qpos(robot.home_q)
    mujoco.mj_forward(m, d)
    assert m.opt.timestep == pytest.approx(1.0 / SERVO_HZ)
    qadr, dadr, act = robot.arm_qpos_adr, robot.arm_dof_adr, robot.arm_actuator_ids
    rng = np.random.default_rng(500)
    targets = np.concatenate(
        [hostile_targets(robot, rng, kind, 4) for kind in ("table", "jumps", "limits")]
    )
    n = len(targets) * TICKS
    rec = Record(np.empty((n, 6)), np.empty((n, 6)), np.empty(n, bool))
    measured = np.empty((n, 6))
    path.reset(d.qpos[qadr])
    i = 0
    for target in targets:
        path.set_target(target)
        for _ in range(TICKS):
            q_meas = d.qpos[qadr].copy()
            measured[i] = q_meas
            assert tracking.check(q_meas, path.q_cmd) is None
            q_cmd, qd_cmd = path.tick(q_meas)
            rec.q_cmd[i], rec.qd_cmd[i] = q_cmd, qd_cmd
            st_ = path.safety.stats
            rec.override[i] = st_.accel_override or st_.status.startswith("brake")
            d.ctrl[act] = q_cmd
            d.qfrc_applied[dadr] = d.qfrc_bias[dadr]  # gravity (+ Coriolis) feed-forward
            mujoco.mj_step(m, d)
            i += 1
    rec.ticks = n
    checker = Checker(robot)
    checker.check(rec)
    checker.assert_clean()
    assert np.all(measured >= robot.lower_rad - 0.02) and np.all(measured <= robot.upper_rad + 0.02)
    tcp_z = np.array([robot.kinematics.tcp_position(q)[2] for q in measured[::10]])
    assert tcp_z.min() > robot.workspace.table_z_m  # the real arm never touched the table


# -- the servo path itself ---------------------------------------------------------------------


def test_servo_path_starts_from_the_measured_joints(robot: Robot) -> None:
    path = ServoPath.for_robot(robot, safety=SafetyConfig(backend="daqp"))
    q0 = np.array(robot.pose("bridge_neutral"))
    path.reset(q0)
    path.set_target(robot.home_q)
    q_cmd, qd_cmd = path.tick(q0)
    assert np.all(np.abs(q_cmd - q0) <= robot.velocity_rad_s / SERVO_HZ + 1e-12)
    assert np.all(np.abs(qd_cmd) <= robot.acceleration_rad_s2 / SERVO_HZ + 1e-12)


def test_servo_path_resyncs_the_smoother_when_held_back(robot: Robot) -> None:
    path = ServoPath.for_robot(robot, safety=SafetyConfig(backend="daqp"))
    path.warm_up(robot.home_q)
    rng = np.random.default_rng(600)
    run_stream(path, robot, hostile_targets(robot, rng, "table", 10))
    c = path.counters()
    assert c.resyncs > 0 and c.interventions > 0 and c.ticks == 10 * TICKS
    path.clear_counters()
    c = path.counters()
    assert c.resyncs == 0 and c.ticks == 0 and c.interventions == 0


def test_servo_path_faults_on_bad_feedback(robot: Robot) -> None:
    from vote_ctrl.control.faults import ControlFault

    path = ServoPath.for_robot(
        robot, safety=SafetyConfig(backend="daqp", breach_tolerance_rad=0.02)
    )
    path.reset(robot.home_q)
    q = np.array(robot.home_q)
    q[2] = robot.upper_rad[2] + 0.03
    with pytest.raises(ControlFault, match="joint_limit_breach: measured joints beyond") as exc:
        path.tick(q)
    assert "elbow" in str(exc.value) and exc.value.estop
    q = np.array(robot.home_q)
    q[0] = np.nan
    with pytest.raises(ControlFault, match="invalid_feedback"):
        path.tick(q)
    with pytest.raises(ValueError, match="tick before reset"):
        ServoPath.for_robot(robot, safety=SafetyConfig(backend="daqp")).tick(np.array(robot.home_q))


def test_servo_stage_faults_when_the_arm_lags_its_command(robot: Robot) -> None:
    """The tracking watchdog, checked by the servo stage before each servo-path tick: a joint
    farther than tracking_error_rad from the previous command is a tracking_error e-stop."""
    from doubles import RecordingDriver

    from vote_ctrl.control.arm import ArmServoStage
    from vote_ctrl.control.faults import ControlFault

    path = ServoPath.for_robot(robot, safety=SafetyConfig(backend="daqp"))
    driver = RecordingDriver(robot.n_joints)
    driver.q = np.array(robot.home_q)
    stage = ArmServoStage(
        robot,
        path,
        driver,
        feedback=FeedbackWatchdog(1.0),
        tracking=TrackingWatchdog(np.full(robot.n_joints, 0.1), ticks=1),
    )
    path.reset(robot.home_q)
    stage.servo(0, 0.0)
    driver.q = path.q_cmd.copy()
    driver.q[4] += 0.09  # within the threshold
    stage.servo(1, 0.0)
    driver.q = path.q_cmd.copy()
    driver.q[4] += 0.15  # the arm is not where it was told to be
    with pytest.raises(ControlFault, match=r"tracking_error: joint 4 is 0\.150 rad") as exc:
        stage.servo(2, 0.0)
    assert exc.value.estop
