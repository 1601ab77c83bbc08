"""Which CPUs the control thread and the policy worker run on.

On a machine with at least 2 CPUs (those this process may use) the control thread and the
worker are pinned to different ones by default: the worker to the last CPU, the control thread
to the rest (``planner.worker_cpus`` and ``realtime.control_cpus`` choose them;
``realtime.pin_cpus = false`` turns pinning off). On one CPU nothing is pinned. The plan
travels with the run record.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any

from vote_ctrl.config import Config
from vote_ctrl.errors import ConfigError


@dataclass(frozen=True)
class CpuPlan:
    """``control``/``worker``: CPU lists to pin to, None for "not pinned"."""

    available: list[int]
    control: list[int] | None
    worker: list[int] | None
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def available_cpus() -> list[int]:
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def plan_cpus(config: Config, available: list[int] | None = None) -> CpuPlan:
    """The CPU plan of ``[realtime]`` and ``[planner]`` on this machine (see the module)."""
    avail = available if available is not None else available_cpus()
    rt, pl = config.realtime, config.planner
    if not rt.pin_cpus:
        return CpuPlan(avail, None, None, "realtime.pin_cpus = false")
    if len(avail) < 2:
        return CpuPlan(avail, None, None, f"{len(avail)} CPU available: nothing to separate")
    for key, cpus in (
        ("planner.worker_cpus", pl.worker_cpus),
        ("realtime.control_cpus", rt.control_cpus),
    ):
        missing = sorted(set(cpus) - set(avail))
        if missing:
            raise ConfigError(
                "configuration",
                key,
                f"CPUs {missing} are not available to this process (it may use {avail})",
            )
    worker = list(pl.worker_cpus) or [avail[-1]]
    control = list(rt.control_cpus) or [c for c in avail if c not in worker]
    if not control:
        raise ConfigError(
            "configuration",
            "planner.worker_cpus",
            f"{worker} leaves no CPU for the control thread (available {avail})",
        )
    return CpuPlan(
        avail, control, worker, "auto" if not (pl.worker_cpus or rt.control_cpus) else "configured"
    )


def pin_thread(cpus: list[int] | None) -> list[int] | None:
    """Pin the calling thread to ``cpus`` (Linux: this thread only); returns the CPUs it may
    now run on (None where unsupported)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    if cpus:
        os.sched_setaffinity(0, cpus)
    return sorted(os.sched_getaffinity(0))
