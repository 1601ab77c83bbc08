"""``vote-ctrl bench loop``: the whole stack on the wall clock, the policy on a thread of the
control process against the policy in its worker process, side by side.

Each block is one ``pick_cube`` episode of ``block_s`` seconds through exactly what ``vote-ctrl
sim --clock wall`` runs (MuJoCo physics stepped to the clock, the real policy and its camera
rendering, 500 Hz servo, the robot's action rate, warm start), held to its full length (it
does not stop at success, so the load stays on). Blocks alternate between the two modes in
ABBA order (thread, process, process, thread, ...) with the same seeds, so host noise and
episode content fall on both alike. Both inferences are started (and warmed) before the first
block; each block's statistics start at its first tick and nothing after it is left out.

Figures per mode (servo and action ticks): lateness ``t_start - t_deadline`` p50 / p99 /
p99.9 / max (us), misses (slots that passed before their tick ran), achieved rate; stalls:
servo ticks that started more than 5 ms late; chunk latency (observation to ready, the primed
chunk excluded); chunks. ``ratio_p99`` = thread servo p99 / process servo p99 (and
``ratio_p999``, ``ratio_max`` the same for the tail).

``floor``: the machine's own floor, measured in the same alternation: the WallClock
scheduler alone at the servo rate, with the same real-time measures and CPU, doing nothing
(what ``vote-ctrl bench clock --load none`` measures). A figure of the stack can only be as
good as the floor of the same minute.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vote_ctrl.config import Config, ResolvedConfig
from vote_ctrl.runtime.cpus import plan_cpus
from vote_ctrl.runtime.signals import StopRequest
from vote_ctrl.timing.jitter import Percentiles

MODES = ("thread", "process")
STALL_S = 0.005
TARGETS = {
    "servo_p99_us": 100.0,
    "servo_p999_us": 500.0,
    "stalls_over_5ms": 0,
    "miss_fraction": 0.001,
    "ratio_p99": 5.0,
}
"""What process mode must meet on the project's 2-core VM with the learned default policy."""


def _with(config: Config, **sections: dict[str, Any]) -> Config:
    return dataclasses.replace(
        config,
        **{
            name: dataclasses.replace(getattr(config, name), **values)
            for name, values in sections.items()
        },
    )


def _figures(late_s: list[np.ndarray], starts: list[np.ndarray], misses: int) -> dict[str, Any]:
    late = np.concatenate(late_s) if late_s else np.zeros(0)
    p = Percentiles.of(np.maximum(late, 0.0))
    ticks = int(late.size)
    span = sum(float(s[-1] - s[0]) for s in starts if s.size > 1)
    intervals = sum(max(s.size - 1, 0) for s in starts)
    return {
        "p50_us": round(p.p50_us, 1),
        "p99_us": round(p.p99_us, 1),
        "p999_us": round(p.p999_us, 1),
        "max_us": round(p.max_us, 1),
        "misses": misses,
        "ticks": ticks,
        "achieved_hz": round(intervals / span, 3) if span > 0 else 0.0,
    }


def _mode_summary(blocks: list[Any]) -> dict[str, Any]:
    servo_late, servo_starts, action_late, action_starts = [], [], [], []
    s_miss = a_miss = 0
    lat: list[np.ndarray] = []
    faults: list[str] = []
    from vote_ctrl.record import chunk_latencies_s

    for ep in blocks:
        loop = ep.run.loop
        sv, ac = loop.servo, loop.action
        servo_late.append(sv["t_start_s"] - sv["t_deadline_s"])
        servo_starts.append(np.asarray(sv["t_start_s"]))
        action_late.append(ac["t_start_s"] - ac["t_deadline_s"])
        action_starts.append(np.asarray(ac["t_start_s"]))
        s_miss += loop.servo_misses
        a_miss += loop.action_misses
        lat.append(chunk_latencies_s(ep.run.chunks))
        faults += [f"{f.kind}: {f.message}" for f in loop.faults]
    servo = _figures(servo_late, servo_starts, s_miss)
    servo["blocks_p99_us"] = [
        round(float(np.quantile(x, 0.99)) * 1e6, 1) if x.size else 0.0 for x in servo_late
    ]
    all_late = np.concatenate(servo_late) if servo_late else np.zeros(0)
    stalls = [
        [b, round(float(st[i] - st[0]), 3), round(float(x[i]) * 1e3, 2)]
        for b, (x, st) in enumerate(zip(servo_late, servo_starts, strict=True))
        for i in np.flatnonzero(x > STALL_S)
    ]
    latencies = np.concatenate(lat) if lat else np.zeros(0)
    pl = Percentiles.of(latencies)
    return {
        "servo": servo,
        "action": _figures(action_late, action_starts, a_miss),
        "stalls_over_5ms": int(np.sum(all_late > STALL_S)),
        "stalls": stalls,  # [block, seconds into the block, lateness ms] of each stall
        "chunk_latency_ms": {"p50": round(pl.p50_us / 1e3, 2), "p99": round(pl.p99_us / 1e3, 2)},
        "chunks": int(latencies.size),
        "blocks": len(blocks),
        "faults": faults,
    }


def _floor_block(config: Config, seconds: float, cpus: list[int] | None) -> dict[str, Any]:
    from vote_ctrl.bench.clock import Work, wall_loop

    out: dict[str, Any] = {}
    th = threading.Thread(
        target=wall_loop,
        args=(config.control.servo_hz, seconds, Work(0.0), config.realtime, out, cpus),
        name="bench-floor",
    )
    th.start()
    th.join()
    return out


def run_loop_bench(
    resolved: ResolvedConfig,
    *,
    seconds: float = 60.0,
    block_s: float = 10.0,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """``seconds`` of wall-clock loop per mode in blocks of ``block_s`` (see the module)."""
    from vote_ctrl.app.policy import policy_inference
    from vote_ctrl.app.sim import setup
    from vote_ctrl.sim.session import run_episode

    if not (seconds > 0 and block_s > 0):
        raise ValueError("seconds and block_s must be > 0")
    tell = progress or (lambda _m: None)
    base = _with(resolved.config, run={"clock": "wall"})
    pairs = max(1, round(seconds / block_s))
    per_block = seconds / pairs
    setups = {
        m: setup(dataclasses.replace(resolved, config=_with(base, planner={"mode": m})))
        for m in MODES
    }
    s0 = setups["process"]
    blocks: dict[str, list[Any]] = {m: [] for m in MODES}
    floor: list[dict[str, Any]] = []
    plan = plan_cpus(base)
    stop = StopRequest()
    t_start = time.perf_counter()
    with (
        policy_inference(setups["thread"].config, setups["thread"].host) as thread_inf,
        policy_inference(setups["process"].config, setups["process"].host) as process_inf,
    ):
        inferences = {"thread": thread_inf, "process": process_inf}
        for p in range(pairs):
            order = (*MODES, "floor") if p % 2 == 0 else ("floor", *MODES[::-1])
            for mode in order:
                if mode == "floor":
                    tell(f"block {p + 1}/{pairs}: floor, {per_block:.1f} s")
                    floor.append(_floor_block(base, per_block, plan.control))
                    continue
                s = setups[mode]
                tell(f"block {p + 1}/{pairs}: {mode}, {per_block:.1f} s, seed {seed + p}")
                ep = run_episode(
                    s.config,
                    s.robot,
                    s.scene,
                    s.task,
                    inferences[mode],
                    seed + p,
                    duration_s=per_block,
                    max_steps=int(per_block * s.config.control.action_hz) + 2,
                    stop_at_success=False,
                    stop=stop,
                )
                blocks[mode].append(ep)
        info = {m: inf.info() for m, inf in inferences.items()}
    out: dict[str, Any] = {m: _mode_summary(blocks[m]) for m in MODES}
    out["floor"] = {
        "servo": _figures(
            [b["starts"] - b["deadlines"] for b in floor],
            [b["starts"] for b in floor],
            int(sum(b["misses"] for b in floor)),
        ),
        "stalls_over_5ms": int(sum(np.sum(b["starts"] - b["deadlines"] > STALL_S) for b in floor)),
    }
    ts, ps = out["thread"]["servo"], out["process"]["servo"]
    for key, name in (("p99_us", "ratio_p99"), ("p999_us", "ratio_p999"), ("max_us", "ratio_max")):
        out[name] = round(ts[key] / ps[key], 2) if ps[key] > 0 else None
    proc = out["process"]
    ticks = max(proc["servo"]["ticks"], 1)
    out["targets"] = {
        "servo_p99_us<=100": proc["servo"]["p99_us"] <= TARGETS["servo_p99_us"],
        "servo_p999_us<=500": proc["servo"]["p999_us"] <= TARGETS["servo_p999_us"],
        "stalls_over_5ms==0": proc["stalls_over_5ms"] == TARGETS["stalls_over_5ms"],
        "misses<=0.1%": proc["servo"]["misses"] / ticks <= TARGETS["miss_fraction"],
        "ratio_p99>=5": (out["ratio_p99"] or 0.0) >= TARGETS["ratio_p99"],
    }
    rt = blocks["process"][0].run.realtime if blocks["process"] else None
    out["setup"] = {
        "robot": s0.robot.name,
        "task": s0.task.name,
        "policy": s0.policy_name,
        "seconds_per_mode": seconds,
        "blocks_per_mode": pairs,
        "block_s": round(per_block, 3),
        "servo_hz": base.control.servo_hz,
        "action_hz": base.control.action_hz,
        "cpus": plan.to_dict(),
        "inference": info,
        "realtime": rt.to_dict() if rt is not None else None,
        "gc_freeze": base.realtime.gc_freeze,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    return out


def format_table(res: dict[str, Any]) -> str:
    """Human-readable summary of :func:`run_loop_bench`."""
    su = res["setup"]
    lines = [
        f"loop benchmark: {su['robot']} {su['task']}, policy {su['policy']}, "
        f"{su['servo_hz']:g} Hz servo / {su['action_hz']:g} Hz actions, wall clock, "
        f"{su['blocks_per_mode']} x {su['block_s']:g} s per mode (ABBA), CPUs "
        f"control {su['cpus']['control']} worker {su['cpus']['worker']}",
        f"{'mode':<8} {'tick':<6} {'p50 us':>8} {'p99 us':>8} {'p99.9 us':>9} {'max us':>9} "
        f"{'misses':>7} {'rate Hz':>9} {'stalls':>7} {'lat p50/p99 ms':>15} {'chunks':>7}",
    ]
    for mode in MODES:
        r = res[mode]
        for tick in ("servo", "action"):
            f = r[tick]
            extra = (
                f"{r['stalls_over_5ms']:>7d} {r['chunk_latency_ms']['p50']:>7.1f}/"
                f"{r['chunk_latency_ms']['p99']:<7.1f} {r['chunks']:>7d}"
                if tick == "servo"
                else ""
            )
            lines.append(
                f"{mode:<8} {tick:<6} {f['p50_us']:>8.1f} {f['p99_us']:>8.1f} "
                f"{f['p999_us']:>9.1f} {f['max_us']:>9.1f} {f['misses']:>7d} "
                f"{f['achieved_hz']:>9.2f} {extra}"
            )
    f = res["floor"]["servo"]
    lines.append(
        f"{'floor':<8} {'servo':<6} {f['p50_us']:>8.1f} {f['p99_us']:>8.1f} "
        f"{f['p999_us']:>9.1f} {f['max_us']:>9.1f} {f['misses']:>7d} "
        f"{f['achieved_hz']:>9.2f} {res['floor']['stalls_over_5ms']:>7d}   (the "
        "scheduler alone, same CPU and measures)"
    )
    lines.append(
        f"thread / process servo lateness: p99 {res['ratio_p99']}x, p99.9 "
        f"{res['ratio_p999']}x, max {res['ratio_max']}x; targets met: {res['targets']}"
    )
    return "\n".join(lines)
