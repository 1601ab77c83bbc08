"""Where the control thread and the policy worker run."""

from __future__ import annotations

import pytest

from vote_ctrl.config import load_config
from vote_ctrl.errors import ConfigError
from vote_ctrl.runtime.cpus import plan_cpus


def cfg(*overrides: str):  # type: ignore[no-untyped-def]
    return load_config(overrides=list(overrides)).config


def test_auto_plan_separates_control_and_worker() -> None:
    p = plan_cpus(cfg(), available=[0, 1])
    assert (p.control, p.worker, p.reason) == ([0], [1], "auto")
    p = plan_cpus(cfg(), available=[0, 1, 2, 3])
    assert (p.control, p.worker) == ([0, 1, 2], [3])


def test_one_cpu_or_pinning_off_pins_nothing() -> None:
    assert plan_cpus(cfg(), available=[0]).control is None
    p = plan_cpus(cfg("realtime.pin_cpus=false"), available=[0, 1])
    assert p.control is None and p.worker is None and "pin_cpus" in p.reason


def test_configured_cpus_win_and_are_checked() -> None:
    p = plan_cpus(
        cfg("planner.worker_cpus=[2, 3]", "realtime.control_cpus=[0]"), available=[0, 1, 2, 3]
    )
    assert (p.control, p.worker, p.reason) == ([0], [2, 3], "configured")
    assert plan_cpus(cfg("planner.worker_cpus=[0]"), available=[0, 1]).control == [1]
    with pytest.raises(ConfigError, match=r"planner\.worker_cpus: CPUs \[7\] are not available"):
        plan_cpus(cfg("planner.worker_cpus=[7]"), available=[0, 1])
    with pytest.raises(ConfigError, match="leaves no CPU for the control thread"):
        plan_cpus(cfg("planner.worker_cpus=[0, 1]"), available=[0, 1])
