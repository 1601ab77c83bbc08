"""The policy worker process, for real: the same chunks as a thread, death and hangs held and
recorded, a fresh worker for the next episode, torch never in the control process."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from doubles import RecordingDriver, RecordingStage, StepSource, start

from vote_ctrl.app.policy import policy_inference
from vote_ctrl.app.sim import setup
from vote_ctrl.config import load_config
from vote_ctrl.policy.base import Observation
from vote_ctrl.runtime.inference import start_inference
from vote_ctrl.runtime.runner import Runner
from vote_ctrl.runtime.stack import BareStack
from vote_ctrl.sim.driver import MujocoDriver
from vote_ctrl.sim.observe import SimObservationSource
from vote_ctrl.sim.session import run_episode
from vote_ctrl.sim.tasks import sample_episode
from vote_ctrl.timing import SimClock


def observations(s, seed: int, n: int) -> list[Observation]:  # type: ignore[no-untyped-def]
    """Snapshots of a moving arm: the real control-side observations of an episode."""
    episode = sample_episode(s.task, seed)
    clock = SimClock()
    driver = MujocoDriver(s.scene, clock, episode=episode)
    q = driver.connect().q
    driver.enable()
    source = SimObservationSource(driver, episode)
    out = []
    for k in range(n):
        target = q + 0.04 * (k + 1) * np.array([1.0, -0.5, 0.5, 0.0, 1.0, 0.5])
        driver.command(target, np.zeros_like(q))
        driver.set_gripper(1.0 - k / n)
        clock.advance(0.2)
        out.append(source.observe(k, clock.now()))
    return out


@pytest.mark.slow
def test_thread_and_process_modes_give_the_same_chunks_for_the_same_observations() -> None:
    # The shipped learned policy: two 64x64 cameras rendered from each snapshot, then torch.
    resolved = load_config(robot="widowx", task="pick_cube")
    s = setup(resolved)
    assert s.policy_name != "scripted" and s.wrist_size is not None
    obs = observations(s, 7, 6)
    chunks = {}
    for mode in ("thread", "process"):
        cfg = dataclasses.replace(
            s.config, planner=dataclasses.replace(s.config.planner, mode=mode)
        )
        inf = start_inference(cfg, s.host)  # type: ignore[arg-type]
        try:
            inf.reset({"seed": 7})
            inf.warm_up(obs[0])
            got = []
            for i, o in enumerate(obs):
                inf.submit(i, o)
                res = inf.wait(i, 60.0)
                assert res is not None and res.status == "ok", res
                got.append(np.asarray(res.actions))
            chunks[mode] = got
        finally:
            inf.close()
    for a, b in zip(chunks["thread"], chunks["process"], strict=True):
        assert a.shape == (8, 7)
        np.testing.assert_array_equal(a, b)  # bit for bit: same pixels, same numbers
    # ... and the arm's motion changes what the policy says (the images are not constant).
    assert not np.array_equal(chunks["process"][0], chunks["process"][-1])


def scripted(*overrides: str):  # type: ignore[no-untyped-def]
    return setup(
        load_config(
            robot="widowx",
            task="pick_cube",
            overrides=[
                "policy.name=scripted",
                "run.clock=wall",
                "planner.mode=process",
                *overrides,
            ],
        )
    )


@pytest.mark.slow
def test_a_killed_worker_is_held_counted_recorded_and_replaced_next_episode() -> None:
    s = scripted("watchdog.stale_timeout_s=0.5")
    with policy_inference(s.config, s.host) as inf:
        first_pid = inf.pid  # type: ignore[attr-defined]

        def kill() -> None:
            time.sleep(1.5)
            os.kill(first_pid, signal.SIGKILL)

        killer = threading.Thread(target=kill)
        killer.start()
        ep = run_episode(s.config, s.robot, s.scene, s.task, inf, 0)
        killer.join()
        row = ep.summary()
        assert row["policy_worker_exits"] == 1 and not ep.success
        assert ep.run.loop.stopped_by == "fault:stale_policy" and ep.run.loop.held_steps > 0
        kinds = [f.kind for f in ep.run.faults]
        assert "stale_policy" in kinds and "policy_worker_died" in kinds
        assert "SIGKILL" in ep.run.planner.last_error
        assert ep.rested and not ep.run.estopped  # held and brought to rest, not e-stopped
        # The next episode gets a fresh worker, started before its arm is enabled.
        ep2 = run_episode(s.config, s.robot, s.scene, s.task, inf, 1)
        assert ep2.success and inf.restarts == 1 and inf.pid != first_pid  # type: ignore[attr-defined]
        assert inf.info()["exits"] == ["killed by SIGKILL"]


def test_a_hung_worker_leaves_the_policy_stale_and_the_arm_held() -> None:
    cfg = load_config(
        overrides=[
            "control.action_hz=20",
            "run.clock=wall",
            "watchdog.stale_timeout_s=0.3",
            "planner.stop_timeout_s=0.2",
        ]
    ).config
    inf = start("process", "hanging", chunk_size=8, answer=4)
    try:
        drv = RecordingDriver()
        res = Runner(cfg, BareStack(RecordingStage()), inf, source=StepSource(), driver=drv).run(
            duration_s=5.0
        )
        assert res.loop.stopped_by == "fault:stale_policy" and res.loop.held_steps > 0
        assert drv.calls == ["connect", "enable", "hold", "close"]
        assert res.planner.hung == 1 and res.chunks[-1].status == "hung"
        assert not inf.alive  # the hung worker was killed at the end of the episode
        inf.reset({"seed": 1})
        assert inf.alive and inf.restarts == 1
    finally:
        inf.close()


@pytest.mark.slow
def test_the_control_process_never_imports_torch_in_process_mode() -> None:
    code = (
        "import sys\n"
        "from vote_ctrl.config import load_config\n"
        "from vote_ctrl.app.policy import policy_inference\n"
        "from vote_ctrl.app.sim import setup\n"
        "from vote_ctrl.sim.session import run_episode\n"
        "s = setup(load_config(robot='widowx', task='pick_cube'))\n"
        "with policy_inference(s.config, s.host) as inf:\n"
        "    ep = run_episode(s.config, s.robot, s.scene, s.task, inf, 0, max_steps=6)\n"
        "print(ep.run.planner.chunks, ep.run.inference['mode'], 'torch' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )
    assert out.returncode == 0, out.stderr
    chunks, mode, torch_loaded = out.stdout.split()
    assert int(chunks) >= 5 and mode == "process" and torch_loaded == "False"


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs")
def test_control_and_worker_run_on_different_cpus() -> None:
    s = scripted()
    with policy_inference(s.config, s.host) as inf:
        ep = run_episode(s.config, s.robot, s.scene, s.task, inf, 0, max_steps=3)
    cpus = ep.run.cpus
    assert cpus is not None and cpus.worker and cpus.control
    assert not set(cpus.worker) & set(cpus.control)
    assert ep.run.inference["cpus"] == cpus.worker
    assert ep.run.realtime is not None and ep.run.realtime.cpus == cpus.control
