"""``vote-ctrl bench pipeline``: per-stage cost of the control path on a realistic trajectory.

The trajectory: the actions the scripted expert commands in real ``pick_cube`` episodes
through the whole stack (recorded once at start, several seeds), replayed through each stage
with a kinematic plant (measured joints = the previous command) so every stage sees the
targets, joint states and filter activity of a real run. Stages, each timed alone on the same
inputs with ``time.perf_counter_ns``:

- ``ee``: Bridge action -> TCP target (EndEffectorStage.apply);
- ``ik-mink`` / ``ik-pinocchio``: TCP target -> joint target (the same targets for both);
- ``ruckig``: one smoother update at servo rate (following the action-rate targets);
- ``safety-osqp`` / ``safety-daqp``: one filter call on the same (q, q_ref, qd_ref) inputs;

and the whole ticks as the loop runs them:

- ``action_tick``: ensemble vote over a committee of 8 + EE + IK (default back end) + target
  hand-over to the smoother;
- ``servo_tick``: ServoPath.tick (Ruckig + safety filter with the default back end) plus the
  limit check; ``servo_tick_daqp`` the same with daqp.

Figures are p50/p99/max in microseconds. One JSON object is printed last on stdout.
"""

from __future__ import annotations

import dataclasses
import gc
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.config import DEFAULT_ROBOT, DEFAULT_TASK, Config, load_config
from vote_ctrl.control.ee import EndEffectorStage
from vote_ctrl.control.ik import make_ik
from vote_ctrl.control.settings import SafetyBackend
from vote_ctrl.control.watchdog import LimitWatchdog
from vote_ctrl.ensemble import ensemble_from_config
from vote_ctrl.robot import Robot, load_robot
from vote_ctrl.runtime.stack import build_servo_path
from vote_ctrl.timing.jitter import Percentiles


def _figures(samples_ns: list[int] | np.ndarray) -> dict[str, float]:
    p = Percentiles.of(np.asarray(samples_ns, dtype=np.float64) * 1e-9)
    return {
        "p50_us": round(p.p50_us, 2),
        "p99_us": round(p.p99_us, 2),
        "max_us": round(p.max_us, 2),
        "n": len(samples_ns),
    }


def record_trajectory(config: Config, robot: Robot, episodes: int) -> list[np.ndarray]:
    """The per-step actions the expert commanded in ``episodes`` pick_cube episodes (run
    through the whole stack, the expert on a thread: only its actions are kept)."""
    from vote_ctrl.runtime.inference import start_inference
    from vote_ctrl.sim.host import host_spec
    from vote_ctrl.sim.scene import build_scene
    from vote_ctrl.sim.session import run_episode
    from vote_ctrl.sim.tasks import load_task

    task = load_task(DEFAULT_TASK)
    scene = build_scene(robot, task)
    config = dataclasses.replace(config, planner=dataclasses.replace(config.planner, mode="thread"))
    spec = host_spec(robot=robot.ref, task=task.ref, chunk=config.policy.chunk)
    inference = start_inference(config, spec)
    out = []
    try:
        for seed in range(episodes):
            ep = run_episode(config, robot, scene, task, inference, seed)
            rec = ep.run.loop.action
            out.append(rec["action"][rec["committee"] > 0].copy())
    finally:
        inference.close()
    return out


def run_pipeline_bench(
    *,
    robot_name: str = DEFAULT_ROBOT,
    episodes: int = 6,
    repeats: int = 3,
    disable_gc: bool = False,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Measure every stage; ``repeats`` replays of the ``episodes`` recorded streams."""
    tell = progress or (lambda _m: None)
    config = load_config(robot=robot_name, task=DEFAULT_TASK).config
    robot = load_robot(robot_name)
    tell(f"recording {episodes} expert episodes through the whole stack")
    streams = record_trajectory(config, robot, episodes)
    a_hz, s_hz = config.control.action_hz, config.control.servo_hz
    per_action = round(s_hz / a_hz)
    ensemble = ensemble_from_config(config.ensemble)
    ee = EndEffectorStage.from_robot(robot)
    iks = {
        b: make_ik(robot, dataclasses.replace(config.ik, backend=b), tick_s=1.0 / a_hz)
        for b in ("mink", "pinocchio")
    }
    default_ik = config.ik.backend

    def path_for(backend: SafetyBackend) -> Any:
        cfg = dataclasses.replace(
            config, safety=dataclasses.replace(config.safety, backend=backend)
        )
        return build_servo_path(cfg, robot)

    # Per-stage timing drives smoother and filter by hand; whole-tick timing uses
    # ServoPath.tick on twin paths that receive the same targets.
    stage_paths = {b: path_for(b) for b in ("osqp", "daqp")}
    tick_paths = {b: path_for(b) for b in ("osqp", "daqp")}
    default_safety = config.safety.backend
    limits = LimitWatchdog(
        np.asarray(robot.lower_rad), np.asarray(robot.upper_rad), np.asarray(robot.velocity_rad_s)
    )
    t: dict[str, list[int]] = {
        k: []
        for k in (
            "ee",
            "ik-mink",
            "ik-pinocchio",
            "ruckig",
            "safety-osqp",
            "safety-daqp",
            "action_tick",
            "servo_tick-osqp",
            "servo_tick-daqp",
            "vote",
        )
    }
    rng = np.random.default_rng(0)
    ns = time.perf_counter_ns
    other = "pinocchio" if default_ik == "mink" else "mink"
    gc_was = gc.isenabled()
    if disable_gc:
        gc.disable()
    ticks = 0
    try:
        for rep in range(repeats):
            for si, actions in enumerate(streams):
                tell(f"replay {rep + 1}/{repeats}, stream {si + 1}/{len(streams)}")
                q = robot.home_q.copy()
                ee.reset(robot.tcp_pose(q))
                for ik in iks.values():
                    ik.reset(q)
                for path in (*stage_paths.values(), *tick_paths.values()):
                    path.warm_up(q)
                # Stage paths integrate from their own last command (kinematic plant).
                q_state = {b: q.copy() for b in stage_paths}
                for a in actions:
                    # A committee of 8 as overlapping chunks would give: the action, perturbed.
                    committee = a + rng.normal(0.0, 0.002, (8, ACTION_DIM))
                    committee[:, 6] = a[6]
                    t0 = ns()
                    act = ensemble.combine(committee)
                    t1 = ns()
                    target = ee.apply(act)
                    t2 = ns()
                    res = iks[default_ik].solve(target.pose)
                    t3 = ns()
                    tick_paths[default_safety].set_target(res.q)
                    t4 = ns()
                    iks[other].solve(target.pose)
                    t5 = ns()
                    for path in (
                        *stage_paths.values(),
                        tick_paths["daqp" if default_safety == "osqp" else "osqp"],
                    ):
                        path.set_target(res.q)
                    t["vote"].append(t1 - t0)
                    t["ee"].append(t2 - t1)
                    t[f"ik-{default_ik}"].append(t3 - t2)
                    t[f"ik-{other}"].append(t5 - t4)
                    t["action_tick"].append(t4 - t0)
                    for _ in range(per_action):
                        for backend, path in stage_paths.items():
                            s0 = ns()
                            q_ref, qd_ref, _ = path.smoother.update()
                            s1 = ns()
                            q_cmd, _ = path.safety.filter(q_state[backend], q_ref, qd_ref)
                            s2 = ns()
                            q_state[backend][:] = q_cmd
                            if backend == "osqp":
                                t["ruckig"].append(s1 - s0)
                            t[f"safety-{backend}"].append(s2 - s1)
                        for backend, path in tick_paths.items():
                            q_meas = path.q_cmd.copy()  # kinematic plant: measured = command
                            s0 = ns()
                            q_cmd, qd_cmd = path.tick(q_meas)
                            limits.check(q_cmd, qd_cmd)
                            t[f"servo_tick-{backend}"].append(ns() - s0)
                        ticks += 1
    finally:
        if disable_gc and gc_was:
            gc.enable()
    stages = {
        k: _figures(t[k])
        for k in ("ee", "ik-mink", "ik-pinocchio", "ruckig", "safety-osqp", "safety-daqp")
    }
    out: dict[str, Any] = {
        "robot": robot_name,
        "trajectory": f"{len(streams)} scripted-expert pick_cube episodes x {repeats} replays, "
        f"{sum(len(s) for s in streams) * repeats} action ticks, "
        f"{ticks} servo ticks per back end",
        "defaults": {
            "ik": default_ik,
            "ik_solver": config.ik.solver,
            "safety": default_safety,
            "servo_hz": s_hz,
            "action_hz": a_hz,
        },
        "gc_disabled": disable_gc,
        "stages": stages,
        "vote": _figures(t["vote"]),
        "action_tick": _figures(t["action_tick"]),
        "servo_tick": _figures(t[f"servo_tick-{default_safety}"]),
        "servo_tick_osqp": _figures(t["servo_tick-osqp"]),
        "servo_tick_daqp": _figures(t["servo_tick-daqp"]),
    }
    out["targets"] = {
        "servo_tick_p99_us<=250 (osqp)": out["servo_tick_osqp"]["p99_us"] <= 250,
        "servo_tick_p99_us<=100 (daqp)": out["servo_tick_daqp"]["p99_us"] <= 100,
        "action_tick_p99_us<=1000": out["action_tick"]["p99_us"] <= 1000,
    }
    return out


def format_table(res: dict[str, Any]) -> str:
    lines = [
        f"pipeline benchmark ({res['robot']}): {res['trajectory']}",
        f"{'stage':<18} {'p50 us':>9} {'p99 us':>9} {'max us':>9} {'n':>8}",
    ]
    rows = [
        *res["stages"].items(),
        ("vote (8)", res["vote"]),
        ("action_tick", res["action_tick"]),
        ("servo_tick_osqp", res["servo_tick_osqp"]),
        ("servo_tick_daqp", res["servo_tick_daqp"]),
    ]
    for name, f in rows:
        lines.append(
            f"{name:<18} {f['p50_us']:>9.1f} {f['p99_us']:>9.1f} {f['max_us']:>9.1f} {f['n']:>8d}"
        )
    d = res["defaults"]
    lines.append(
        f"defaults: IK {d['ik']} ({d['ik_solver']}), safety filter {d['safety']}; "
        f"targets met: {res['targets']}"
    )
    return "\n".join(lines)
