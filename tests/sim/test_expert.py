"""The scripted expert: valid chunks, noise models, and closed-loop success with and without delay.

Closed loop here = the expert's actions through the EE stage (vote_ctrl/control/ee.py), mink IK
(vote_ctrl/control/ik.py) and the MuJoCo driver, one action per action step: between action
steps the IK joint target is ramped in over the first 60% of the period (with its velocity
feed-forward) and the physics is stepped to the SimClock at 500 Hz. The Ruckig / safety-filter
servo path is not involved.

Asynchronous execution: an observation is taken every ``replan_every`` steps; the chunk from
the observation of step k becomes available at step k + d and its action i runs at step k + i
(so i >= d); each step runs the newest available chunk (latest wins, no ensemble).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vote_ctrl.config import load_config
from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.control.ik import IKSolver, make_ik
from vote_ctrl.control.settings import IKConfig
from vote_ctrl.policy.base import Observation, Policy
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.runtime.clocks import build_clock
from vote_ctrl.runtime.host import PolicyAsHost
from vote_ctrl.runtime.inference import ThreadInference
from vote_ctrl.runtime.runner import Runner
from vote_ctrl.runtime.stack import BareStack
from vote_ctrl.sim.driver import MujocoDriver
from vote_ctrl.sim.expert import (
    POINT_DOWN,
    ExpertConfig,
    ExpertNoise,
    ScriptedExpert,
    cube_yaw,
    gripper_yaw,
)
from vote_ctrl.sim.observe import SimInputs, SimObservationSource, SimState
from vote_ctrl.sim.scene import SimScene, build_scene
from vote_ctrl.sim.tasks import SuccessChecker, TaskSpec, load_task, sample_episode, yaw_quat
from vote_ctrl.timing.clock import SimClock

ACTION_HZ = 5.0
SERVO_HZ = 500.0
RAMP_FRACTION = 0.6


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture(scope="module")
def scenes(robot: Robot) -> dict[str, SimScene]:
    return {name: build_scene(robot, load_task(name)) for name in ("pick_cube", "put_in_bowl")}


@dataclass
class EpisodeResult:
    success: bool
    steps: int
    phases: list[str] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)


def run_episode(
    robot: Robot,
    scene: SimScene,
    seed: int,
    *,
    delay: int = 0,
    replan_every: int = 1,
    chunk_size: int = 8,
    noise: ExpertNoise | None = None,
    config: ExpertConfig | None = None,
) -> EpisodeResult:
    """One closed-loop episode (see the module docstring)."""
    task = scene.task
    assert task is not None
    assert delay + replan_every <= chunk_size, "chunks would not cover every step"
    episode = sample_episode(task, seed)
    clock = SimClock()
    driver = MujocoDriver(scene, clock, episode=episode)
    source = SimObservationSource(driver, episode)
    inputs = SimInputs(scene)  # the privileged state the expert reads, from the snapshot
    inputs.set_episode(episode)
    expert = ScriptedExpert.from_robot(
        task, robot, chunk_size=chunk_size, noise=noise, seed=seed, config=config
    )
    assert isinstance(expert, Policy)
    ee = EndEffectorStage.from_robot(robot)
    ik = make_ik(robot, IKConfig(backend="mink"), tick_s=0.2)
    state = driver.connect()
    driver.enable()
    ee.reset(robot.tcp_pose(state.q))
    ik.reset(state.q)
    checker = SuccessChecker(episode)
    servo_steps = round(SERVO_HZ / ACTION_HZ)
    ramp_steps = RAMP_FRACTION * servo_steps
    q_prev = state.q.copy()
    chunks: list[tuple[int, np.ndarray, tuple[str, ...]]] = []  # (obs step, actions, phases)
    result = EpisodeResult(success=False, steps=task.step_limit)
    for k in range(task.step_limit):
        if k % replan_every == 0:
            obs = inputs(source.observe(k, clock.now()))
            chunks.append((k, expert.predict(obs), expert.last.phases))
        ready = [c for c in chunks if c[0] + delay <= k]
        if ready:
            k_obs, actions, phases = ready[-1]
            i = k - k_obs
            assert delay <= i < chunk_size
            action, phase = actions[i], phases[i]
        else:  # nothing predicted for the first d steps: stand still, open
            action, phase = np.r_[np.zeros(6), 1.0], "wait"
        result.phases.append(phase)
        result.actions.append(action)
        target = ee.apply(action)
        driver.set_gripper(target.open_fraction)
        q_goal = ik.solve(target.pose).q
        velocity = (q_goal - q_prev) * SERVO_HZ / ramp_steps
        for j in range(1, servo_steps + 1):
            s = min(1.0, j / ramp_steps)
            clock.advance(1.0 / SERVO_HZ)
            driver.command(q_prev + s * (q_goal - q_prev), velocity if s < 1.0 else 0.0 * velocity)
        q_prev = q_goal
        if checker.update_from(clock.now(), scene, driver.data):
            result.success = True
            result.steps = k + 1
            break
    return result


def in_order(phases: list[str], expected: list[str]) -> bool:
    """``expected`` occurs in ``phases`` as a subsequence."""
    it = iter(phases)
    return all(any(p == e for p in it) for e in expected)


# Closed loop ----------------------------------------------------------------------------------

SEEDS = [0, 1, 2, 3, 4]
# (delay d in steps, replan every r steps): synchronous MPC-style, synchronous whole chunks,
# then delayed execution (d = 1, idle trigger at 50 ms latency; d = 2 and 3).
SCHEDULES = [(0, 1), (0, 8), (1, 1), (2, 2), (3, 4)]


@pytest.mark.parametrize(("delay", "replan_every"), SCHEDULES)
@pytest.mark.parametrize("seed", SEEDS)
def test_pick_cube(
    robot: Robot, scenes: dict[str, SimScene], seed: int, delay: int, replan_every: int
) -> None:
    result = run_episode(robot, scenes["pick_cube"], seed, delay=delay, replan_every=replan_every)
    assert result.success, (result.steps, result.phases)
    # With a delay, a one-step phase (close) can fall in a skipped prefix: the next chunk's
    # lift closes the gripper instead.
    expected = ["approach", "descend", "close", "lift"] if delay == 0 else ["descend", "lift"]
    assert in_order(result.phases, expected), result.phases


@pytest.mark.parametrize("seed", [0, 3, 6])
def test_pick_cube_without_squaring_up(
    robot: Robot, scenes: dict[str, SimScene], seed: int
) -> None:
    # square_up=False: the fingers keep their yaw (no turn about z) and still grasp the cube.
    # Seed 6's cube is turned -0.77 rad (near the diagonal): the pads jam on two edges at an
    # open fraction of ~0.66, which must read as closed, or the expert waits in "close" forever
    # when its first action is the one executed (delay 0, as in `vote-ctrl collect`).
    if seed == 6:
        ep = sample_episode(scenes["pick_cube"].task, seed)
        assert abs(ep.objects[ep.target_index].yaw_rad) > 0.7
    result = run_episode(robot, scenes["pick_cube"], seed, config=ExpertConfig(square_up=False))
    assert result.success, (result.steps, result.phases)
    assert np.abs(np.array(result.actions)[:, 5]).max() < 1e-3  # yaw: pointing-down fixes only


@pytest.mark.parametrize(("delay", "replan_every"), [(0, 1), (1, 1), (3, 4)])
@pytest.mark.parametrize("seed", SEEDS)
def test_put_in_bowl(
    robot: Robot, scenes: dict[str, SimScene], seed: int, delay: int, replan_every: int
) -> None:
    result = run_episode(robot, scenes["put_in_bowl"], seed, delay=delay, replan_every=replan_every)
    assert result.success, (result.steps, result.phases)
    expected = ["approach", "descend", "close", "carry", "lower", "release", "retreat"]
    if delay > 0:
        expected = ["descend", "carry", "lower", "retreat"]
    assert in_order(result.phases, expected), result.phases


def test_executed_actions_are_valid(robot: Robot, scenes: dict[str, SimScene]) -> None:
    result = run_episode(robot, scenes["put_in_bowl"], 0, delay=2, replan_every=2)
    actions = np.array(result.actions)
    assert np.isfinite(actions).all()
    assert np.abs(actions[:, :3]).max() <= robot.action.max_step_m
    assert np.abs(actions[:, 3:6]).max() <= robot.action.max_step_rad
    assert set(actions[:, 6].tolist()) <= {0.0, 1.0}


class RampStages:
    """Test-local action + servo stages: EE -> IK per action tick; the joint target ramped in
    over the first 60% of the action period at servo rate (stand-ins for the Ruckig / safety
    filter path)."""

    def __init__(self, robot: Robot, driver: MujocoDriver, action_hz: float) -> None:
        self.robot = robot
        self.driver = driver
        self.ee = EndEffectorStage.from_robot(robot)
        self.ik: IKSolver = make_ik(robot, IKConfig(backend="mink"), tick_s=0.2)
        self.ramp_s = RAMP_FRACTION / action_hz
        self.q_from = np.zeros(6)
        self.q_goal = np.zeros(6)
        self.t_start = 0.0
        self.started = False

    def _start(self) -> None:
        q = self.driver.read().q
        self.ee.reset(self.robot.tcp_pose(q))
        self.ik.reset(q)
        self.q_from[:] = q
        self.q_goal[:] = q
        self.started = True

    def apply(self, k: int, action: np.ndarray, now_s: float) -> None:
        if not self.started:
            self._start()
        target = self.ee.apply(action)
        self.driver.set_gripper(target.open_fraction)
        self.q_from[:] = self._ramp(now_s)[0]
        self.q_goal[:] = self.ik.solve(target.pose).q
        self.t_start = now_s

    def hold(self, k: int, now_s: float) -> None:
        if not self.started:
            self._start()

    def _ramp(self, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        s = min(1.0, max(0.0, (now_s - self.t_start) / self.ramp_s))
        q = self.q_from + s * (self.q_goal - self.q_from)
        qd = (self.q_goal - self.q_from) / self.ramp_s if s < 1.0 else np.zeros(6)
        return q, qd

    def servo(self, j: int, now_s: float) -> None:
        if self.started:
            self.driver.command(*self._ramp(now_s))


@pytest.mark.parametrize(
    ("task_name", "seed", "ensemble"),
    [("pick_cube", 0, "vote"), ("pick_cube", 1, "none"), ("put_in_bowl", 2, "vote")],
)
def test_full_async_stack(
    robot: Robot, scenes: dict[str, SimScene], task_name: str, seed: int, ensemble: str
) -> None:
    # The real planner (the policy on its thread, rendering there), chunk history, ensemble
    # and control loop under a SimClock with the default 50 ms policy latency.
    resolved = load_config(
        robot="widowx", task=task_name, overrides=[f"ensemble.kind={ensemble}", f"run.seed={seed}"]
    )
    config = resolved.config
    scene = scenes[task_name]
    task = scene.task
    assert task is not None
    episode = sample_episode(task, seed)
    clock = build_clock(config)
    driver = MujocoDriver(scene, clock, episode=episode)
    stages = RampStages(robot, driver, config.control.action_hz)
    checker = SuccessChecker(episode)
    inputs = SimInputs(scene, image_size=(32, 32))
    inputs.set_episode(episode)
    inference = ThreadInference(
        PolicyAsHost(ScriptedExpert.from_robot(task, robot), prepare=inputs)
    ).start()
    runner = Runner(
        config,
        BareStack(stages, stages),
        inference,
        source=SimObservationSource(driver, episode),
        driver=driver,
        clock=clock,
    )
    try:
        result = runner.run(
            max_steps=task.step_limit,
            until=lambda: checker.update_from(clock.now(), scene, driver.data),
        )
    finally:
        inference.close()
    assert result.loop.stopped_by == "until", (result.loop.stopped_by, result.loop.faults)
    assert checker.succeeded
    assert result.planner.chunks > 5 and result.planner.errors == 0
    assert driver.mode == "closed"


# Chunks from hand-made observations -----------------------------------------------------------


def make_obs(
    task: TaskSpec,
    robot: Robot,
    *,
    tcp_xyz: tuple[float, float, float] = (0.29, 0.0, 0.135),
    tcp_yaw: float = 0.0,
    cube_xy: list[tuple[float, float]] | None = None,
    cube_yaws: list[float] | None = None,
    gripper: float = 1.0,
    target: int = 0,
    lift_z: float = 0.0,
) -> Observation:
    n = len(task.cubes.cubes)
    xy = cube_xy or [(0.25 + 0.06 * i, -0.1 + 0.1 * i) for i in range(n)]
    yaws = cube_yaws or [0.0] * n
    pos = np.array([[x, y, task.cubes.half_size_m] for x, y in xy])
    pos[target, 2] += lift_z
    quat = np.array([yaw_quat(a) for a in yaws])
    pose = np.eye(4)
    c, s = np.cos(tcp_yaw), np.sin(tcp_yaw)
    pose[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ POINT_DOWN
    pose[:3, 3] = tcp_xyz
    start = pos[target].copy()
    start[2] -= lift_z
    bowl = None
    if task.bowl is not None:
        bowl = np.array([0.3, 0.15, 0.0])
        pos = np.vstack([pos, bowl])
        quat = np.vstack([quat, [1.0, 0.0, 0.0, 0.0]])
    state = SimState(
        tcp_pose=pose,
        gripper=gripper,
        object_names=task.object_names,
        object_pos=pos,
        object_quat=quat,
        target_index=target,
        target_start_pos=start,
        bowl_pos=bowl,
    )
    return Observation(step=0, t_obs_s=0.0, instruction="", privileged=state)


def check_chunk(actions: np.ndarray, robot: Robot, chunk_size: int) -> None:
    assert actions.shape == (chunk_size, 7) and actions.dtype == np.float64
    assert np.isfinite(actions).all()
    assert np.abs(actions[:, :3]).max() <= robot.action.max_step_m + 1e-12
    assert np.abs(actions[:, 3:6]).max() <= robot.action.max_step_rad + 1e-12
    assert set(actions[:, 6].tolist()) <= {0.0, 1.0}


@settings(max_examples=80, deadline=None)
@given(
    x=st.floats(0.0, 0.6),
    y=st.floats(-0.3, 0.4),
    z=st.floats(0.0, 0.4),
    tcp_yaw=st.floats(-np.pi, np.pi),
    cube_yaw_=st.floats(-np.pi, np.pi),
    gripper=st.floats(0.0, 1.0),
    lift=st.floats(0.0, 0.1),
    kind=st.sampled_from(["pick_cube", "put_in_bowl"]),
    sigma=st.floats(0.0, 0.05),
    chunk_size=st.integers(1, 12),
)
def test_any_observation_gives_a_valid_chunk(
    x: float,
    y: float,
    z: float,
    tcp_yaw: float,
    cube_yaw_: float,
    gripper: float,
    lift: float,
    kind: str,
    sigma: float,
    chunk_size: int,
) -> None:
    robot = load_robot("widowx")
    task = load_task(kind)
    noise = ExpertNoise(
        translation_sigma_m=sigma, rotation_sigma_rad=5 * sigma, wrong_mode_prob=0.5
    )
    expert = ScriptedExpert.from_robot(task, robot, chunk_size=chunk_size, noise=noise)
    obs = make_obs(
        task,
        robot,
        tcp_xyz=(x, y, z),
        tcp_yaw=tcp_yaw,
        gripper=gripper,
        cube_yaws=[cube_yaw_, 0.3, -0.2],
        lift_z=lift,
    )
    check_chunk(expert.predict(obs), robot, chunk_size)


def test_phases_from_the_observed_state(robot: Robot) -> None:
    task = load_task("pick_cube")
    expert = ScriptedExpert.from_robot(task, robot, chunk_size=4)
    cube = (0.3, 0.05)
    xy = [cube, (0.22, -0.1), (0.36, 0.18)]
    expert.predict(make_obs(task, robot, cube_xy=xy))
    assert expert.last.phases[0] == "approach"
    expert.predict(make_obs(task, robot, tcp_xyz=(*cube, 0.085), cube_xy=xy))
    assert expert.last.phases[0] == "descend"
    actions = expert.predict(make_obs(task, robot, tcp_xyz=(*cube, 0.016), cube_xy=xy))
    assert expert.last.phases[:2] == ("close", "lift")
    assert actions[0, 6] == 0.0 and np.abs(actions[0, :6]).max() == 0.0
    assert actions[1, 2] > 0.0  # lifting
    # Gripper closed on the cube: lift. Closed on nothing: reopen.
    expert.predict(
        make_obs(task, robot, tcp_xyz=(*cube, 0.03), cube_xy=xy, gripper=0.4, lift_z=0.015)
    )
    assert expert.last.phases[0] == "lift"
    expert.predict(make_obs(task, robot, tcp_xyz=(0.2, 0.0, 0.03), cube_xy=xy, gripper=0.0))
    assert expert.last.phases[0] == "reopen"


def test_chunk_is_a_continuation(robot: Robot) -> None:
    # Far from the waypoint the plan is a constant velocity: the suffix of a chunk equals the
    # chunk predicted from the state its prefix leads to, so a delayed chunk continues it.
    task = load_task("pick_cube")
    expert = ScriptedExpert.from_robot(task, robot, chunk_size=8)
    xy = [(0.38, 0.18), (0.22, -0.1), (0.30, 0.0)]
    start = make_obs(task, robot, tcp_xyz=(0.12, -0.14, 0.2), cube_xy=xy)
    first = expert.predict(start)
    assert set(expert.last.phases) == {"approach"}
    moved = start.privileged.tcp_pose[:3, 3] + first[:2, :3].sum(axis=0)
    second = expert.predict(make_obs(task, robot, tcp_xyz=tuple(moved), cube_xy=xy))
    np.testing.assert_allclose(second[:6], first[2:], atol=1e-12)
    # Near it the remaining move is spread over min_segment_steps equal steps (never finished
    # in the first step or two, which a delayed execution would skip): 4 cm down to the cube.
    above = make_obs(task, robot, tcp_xyz=(0.38, 0.18, 0.055), cube_xy=xy)
    actions = expert.predict(above)
    m = expert.config.min_segment_steps
    assert expert.last.phases[: m + 1] == ("descend",) * m + ("close",)
    np.testing.assert_allclose(actions[:m, :3], np.tile([0.0, 0.0, -0.04 / m], (m, 1)), atol=1e-12)


def test_wrong_modes(robot: Robot) -> None:
    task = load_task("pick_cube")
    obs = make_obs(task, robot, target=1)
    clean = ScriptedExpert.from_robot(task, robot).predict(obs)
    wrong_cube = ScriptedExpert.from_robot(
        task, robot, noise=ExpertNoise(wrong_mode_prob=1.0, wrong_modes=("object",)), seed=3
    )
    actions = wrong_cube.predict(obs)
    assert wrong_cube.last.wrong_mode == "object" and wrong_cube.last.target_index != 1
    assert not np.allclose(actions[:, :3], clean[:, :3])
    wrong_grip = ScriptedExpert.from_robot(
        task, robot, noise=ExpertNoise(wrong_mode_prob=1.0, wrong_modes=("gripper",))
    )
    flipped = wrong_grip.predict(obs)
    np.testing.assert_array_equal(flipped[:, 6], 1.0 - clean[:, 6])
    np.testing.assert_array_equal(flipped[:, :6], clean[:, :6])


def test_noise_is_seeded(robot: Robot) -> None:
    task = load_task("put_in_bowl")
    obs = make_obs(task, robot)
    noise = ExpertNoise(translation_sigma_m=0.005, rotation_sigma_rad=0.02, wrong_mode_prob=0.3)

    def chunks(seed: int) -> list[np.ndarray]:
        expert = ScriptedExpert.from_robot(task, robot, noise=noise, seed=seed)
        return [expert.predict(obs) for _ in range(5)]

    a, b, c = chunks(1), chunks(1), chunks(2)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    clean = ScriptedExpert.from_robot(task, robot).predict(obs)
    assert not np.array_equal(a[0], clean)


def test_config_and_input_errors(robot: Robot) -> None:
    task = load_task("pick_cube")
    with pytest.raises(ValueError, match="speed_m"):
        ExpertConfig(speed_m=-0.01)
    with pytest.raises(ValueError, match="exceed the per-step clip"):
        ScriptedExpert.from_robot(task, robot, config=ExpertConfig(speed_m=0.08))
    with pytest.raises(ValueError, match="wrong_mode_prob"):
        ExpertNoise(wrong_mode_prob=1.5)
    with pytest.raises(ValueError, match="chunk_size"):
        ScriptedExpert.from_robot(task, robot, chunk_size=0)
    with pytest.raises(KeyError, match="privileged state"):
        ScriptedExpert.from_robot(task, robot).predict(Observation(step=0, t_obs_s=0.0))


def test_yaw_helpers() -> None:
    for yaw in (-2.0, -0.3, 0.0, 0.7, 3.0):
        c, s = np.cos(yaw), np.sin(yaw)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        assert gripper_yaw(rz @ POINT_DOWN) == pytest.approx(yaw)
        assert cube_yaw(yaw_quat(yaw)) == pytest.approx(yaw)
    # A cube tipped onto its side (90 degrees about x) still reports its side faces' yaw.
    tipped = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])
    assert cube_yaw(tipped) == pytest.approx(0.0, abs=1e-9)
