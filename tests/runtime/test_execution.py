"""Execution under delay, through the whole stack on the simulated clock: the synchronous hold
and resume, the delay estimate, the committed prefix and the rolled-forward state reaching the
policy (real MuJoCo, Pinocchio/mink, Ruckig, OSQP; the scripted expert as the policy)."""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import numpy as np
import pytest

from vote_ctrl.config import Config, load_config
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import Observation
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.runtime.delay import DelayEstimate, delay_steps
from vote_ctrl.runtime.inference import start_inference
from vote_ctrl.sim.expert import ScriptedExpert
from vote_ctrl.sim.host import SimPolicyHost
from vote_ctrl.sim.scene import SimScene, build_scene
from vote_ctrl.sim.session import EpisodeResult, run_episode
from vote_ctrl.sim.tasks import TaskSpec, load_task


class Recording:
    """The scripted expert, keeping every observation it was given."""

    def __init__(self, inner: ScriptedExpert) -> None:
        self.inner = inner
        self.chunk_size = inner.chunk_size
        self.seen: list[Observation] = []

    def predict(self, obs: Observation) -> np.ndarray:
        self.seen.append(obs)
        return self.inner.predict(obs)

    def reset(self, seed: int = 0) -> None:
        self.inner.reset(seed)
        self.seen.clear()


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot("widowx")


@pytest.fixture(scope="module")
def world(robot: Robot) -> tuple[TaskSpec, SimScene]:
    task = load_task("pick_cube")
    return task, build_scene(robot, task)


def run(
    robot: Robot, world: tuple[TaskSpec, SimScene], *overrides: str, seed: int = 3
) -> tuple[EpisodeResult, Recording, Config]:
    task, scene = world
    cfg = load_config(
        robot="widowx", task="pick_cube", overrides=["planner.mode=thread", *overrides]
    ).config
    pol = Recording(ScriptedExpert.from_robot(task, robot, seed=0))
    inference = start_inference(cfg, SimPolicyHost(build_scene(robot, task), task, pol))
    try:
        ep = run_episode(cfg, robot, scene, task, inference, seed)
    finally:
        inference.close()
    return ep, pol, cfg


def test_delay_steps_and_the_robust_estimate() -> None:
    assert [delay_steps(x, 5.0) for x in (0.0, 0.05, 0.2, 0.4, 0.45, 0.7)] == [0, 1, 1, 2, 3, 4]
    assert delay_steps(float("nan"), 5.0) == 0
    est = DelayEstimate(5.0, percentile=90.0, window=4, initial_s=0.3)
    assert (est.latency_s, est.steps, est.count) == (0.3, 2, 0)
    for x in (0.1, 0.1, 0.1, 2.0):  # one outlier in the window
        est.add(x)
    assert est.steps == delay_steps(float(np.percentile([0.1, 0.1, 0.1, 2.0], 90)), 5.0)
    for x in (0.1, 0.1, 0.1, 0.1):  # it leaves the window: the estimate forgets it
        est.add(x)
    assert est.steps == 1 and est.count == 4
    est.add(float("inf"))
    assert est.count == 4
    with pytest.raises(ValueError):
        DelayEstimate(5.0, window=0)


def test_sync_holds_at_rest_until_the_chunk_then_resumes_from_its_first_action(
    robot: Robot, world: tuple[TaskSpec, SimScene]
) -> None:
    ep, pol, cfg = run(
        robot,
        world,
        "execution.mode=sync",
        "execution.replan_steps=4",
        "latency.model=constant",
        "latency.constant_s=0.5",
    )
    rec = ep.run.loop.action
    assert ep.success and not ep.run.loop.faults
    chunks = [c for c in ep.run.chunks if c.status == "ok"]
    assert len(chunks) >= 3
    delay = delay_steps(0.5, cfg.control.action_hz)  # 3 steps at 5 Hz
    for prev, nxt in itertools.pairwise(chunks):
        # the next observation is taken when the previous chunk's 4 actions are used up...
        assert nxt.step_obs == prev.start_step + 4
        # ...and its chunk acts from its FIRST action once ready: the arm waited `delay` steps
        assert nxt.start_step == nxt.step_obs + delay
    steps = rec["step"]
    held = rec["held"]
    for c in chunks[1:]:
        if c.start_step > int(steps.max()):
            continue  # the episode ended (success) while it was computed
        wait = (steps >= c.step_obs) & (steps < c.start_step)
        assert held[wait].all() and rec["waiting"][wait].all()  # expected holds
        # the chunk's first action executes at its start step: nothing of it was dropped
        i = int(np.flatnonzero(steps == c.start_step)[0])
        assert rec["newest_chunk"][i] == c.request_id and not held[i]
    # held steps are at rest: the servo path brought the arm to a stop before each chunk
    first_wait = chunks[1].step_obs + delay - 1
    t_wait = rec["t_start_s"][int(np.flatnonzero(steps == first_wait)[0])]
    servo = ep.servo_stage
    i = int(np.searchsorted(servo["t_s"], t_wait))
    assert np.abs(servo["qd_cmd_rad_s"][i]).max() < 1e-3
    # sync observations carry no delay and nothing committed: the arm waits for them
    assert all(o.delay_steps == 0 and o.committed.size == 0 for o in pol.seen)
    # the stale-policy watchdog stayed calm (0.6 s holds, 1 s limit, but counted as expected)
    assert ep.run.loop.stopped_by == "until"


def test_sync_with_a_replan_longer_than_the_chunk_is_refused(
    robot: Robot, world: tuple[TaskSpec, SimScene]
) -> None:
    with pytest.raises(VoteCtrlError, match="replan_steps 9 exceeds the policy's chunk of 8"):
        run(robot, world, "execution.mode=sync", "execution.replan_steps=9")


def test_async_observations_carry_the_delay_and_exactly_the_actions_that_then_execute(
    robot: Robot, world: tuple[TaskSpec, SimScene]
) -> None:
    ep, pol, cfg = run(
        robot,
        world,
        "latency.model=constant",
        "latency.constant_s=0.7",
        "ensemble.kind=none",
        "execution.mode=async",
        "execution.roll_forward=true",
    )
    rec = ep.run.loop.action
    arm = ep.action_stage
    d = delay_steps(0.7, cfg.control.action_hz)  # 4 steps
    # warm-start chunk: nothing measured yet; every later one carries the measured delay
    real = [o for o in pol.seen[1:]]
    assert real and all(o.delay_steps == d for o in real[1:])
    checked = 0
    for o in real[1:]:
        k = o.step
        if k + d > int(rec["step"].max()):
            continue
        # the prefix: shape [d, 7], and exactly the actions the loop executed at k..k+d-1
        assert o.committed.shape == (d, 7)
        rows = [int(np.flatnonzero(rec["step"] == j)[0]) for j in range(k, k + d)]
        np.testing.assert_array_equal(o.committed, rec["action"][rows])
        # the rolled-forward joints: the IK targets the arm stage planned after those actions
        assert o.rolled_forward
        j = int(np.flatnonzero(arm["step"] == k + d - 1)[0])
        np.testing.assert_allclose(o.proprio[:6], arm["q_target_rad"][j], atol=1e-9)
        checked += 1
    assert checked >= 3
    # the record says what each observation carried
    oks = [c for c in ep.run.chunks if c.status == "ok" and not c.primed]
    assert {c.delay_steps for c in oks[1:]} == {d} and {c.committed for c in oks[1:]} == {d}


def test_switches_turn_the_prefix_and_the_roll_forward_off(
    robot: Robot, world: tuple[TaskSpec, SimScene]
) -> None:
    _, pol, _ = run(
        robot,
        world,
        "latency.model=constant",
        "latency.constant_s=0.45",
        "execution.mode=async",
        "execution.send_committed=false",
    )
    later = pol.seen[2:]
    assert later and all(o.committed.size == 0 and not o.rolled_forward for o in later)
    assert all(o.delay_steps == 3 for o in later)


def _summary(ep: EpisodeResult) -> dict[str, Any]:
    s = ep.summary()
    return {k: v for k, v in s.items() if "_ms" not in k}


def test_the_lognormal_delay_run_is_deterministic(
    robot: Robot, world: tuple[TaskSpec, SimScene]
) -> None:
    args = (
        "latency.model=lognormal",
        "latency.median_s=0.3",
        "latency.sigma=0.8",
        "execution.delay_window=4",
        "execution.mode=async",
    )
    a, pa, _ = run(robot, world, *args, seed=5)
    b, pb, _ = run(robot, world, *args, seed=5)
    assert _summary(a) == _summary(b)
    assert [o.delay_steps for o in pa.seen] == [o.delay_steps for o in pb.seen]
    assert len({o.delay_steps for o in pa.seen[2:]}) >= 2  # the estimate follows the draws
    recs = [dataclasses.astuple(c)[:5] for c in a.run.chunks]
    assert recs == [dataclasses.astuple(c)[:5] for c in b.run.chunks]


def test_sync_on_the_wall_clock_restarts_each_chunk_from_its_first_action() -> None:
    """The same semantics with real time: the policy thread sleeps 60 ms per chunk."""
    from doubles import RecordingStage, SleepyPolicy, StepSource, decode_step

    from vote_ctrl.chunks import ChunkHistory
    from vote_ctrl.control.loop import ControlLoop
    from vote_ctrl.control.settings import ControlConfig, WatchdogConfig
    from vote_ctrl.ensemble import make_ensemble
    from vote_ctrl.runtime.host import PolicyAsHost
    from vote_ctrl.runtime.inference import ThreadInference
    from vote_ctrl.runtime.planner import Planner
    from vote_ctrl.runtime.settings import ExecutionConfig, PlannerConfig
    from vote_ctrl.timing import WallClock

    clock = WallClock()
    history = ChunkHistory(7, 64, chunk_size=4)
    inference = ThreadInference(PolicyAsHost(SleepyPolicy(8, sleep_s=0.06))).start()
    planner = Planner(
        inference,
        history,
        clock,
        PlannerConfig(),
        execution=ExecutionConfig(mode="sync", replan_steps=4),
        action_hz=20.0,
    )
    stage = RecordingStage()
    loop = ControlLoop(
        clock,
        history,
        make_ensemble("vote"),
        ControlConfig(action_hz=20.0, servo_hz=200.0, max_committee=8),
        WatchdogConfig(stale_timeout_s=0.5, first_chunk_timeout_s=30.0),
        action_stage=stage,
        observer=planner,
        source=StepSource(),
    )
    try:
        result = loop.run(max_steps=60)
    finally:
        assert planner.stop()
        inference.close()
    rec = result.action
    applied = {k: a for k, _, a in stage.applied}
    oks = [c for c in planner.records if c.status == "ok"]
    assert len(oks) >= 3 and not result.faults
    for c in oks:
        if c.start_step > int(rec["step"].max()):
            continue
        assert c.start_step > c.step_obs  # it acted only once ready
        for i in range(4):  # its 4 actions, from the first, on consecutive steps
            k = c.start_step + i
            if k in applied:
                assert decode_step(applied[k]) == c.step_obs + i
    # between chunks the loop held, and said the holds were expected
    held = rec["held"]
    assert held.any() and np.array_equal(held, rec["waiting"])


def test_auto_runs_async_under_a_short_delay_and_waits_under_a_long_one(
    robot: Robot, world: tuple[TaskSpec, SimScene]
) -> None:
    short, _, _ = run(robot, world, "execution.mode=auto", "latency.constant_s=0.3")
    long, _, _ = run(robot, world, "execution.mode=auto", "latency.constant_s=0.7")
    assert {c.execution for c in short.run.chunks if c.status == "ok"} == {"async"}
    oks = [c for c in long.run.chunks if c.status == "ok" and not c.primed]
    # the first request knows no delay yet (async); from the first measured 700 ms on, sync
    assert oks[0].execution == "async" and {c.execution for c in oks[1:]} == {"sync"}
    assert all(c.start_step == c.step_obs + 4 for c in oks[1:])
    assert long.run.loop.action["waiting"].any() and not short.run.loop.action["waiting"].any()
    assert long.success and short.success
