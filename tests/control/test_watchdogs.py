"""Servo-rate watchdogs: stale feedback, tracking error, limit breach, motor fault."""

from __future__ import annotations

import numpy as np
import pytest

from vote_ctrl.control.watchdog import (
    FeedbackWatchdog,
    LimitWatchdog,
    TrackingWatchdog,
    motor_fault_message,
)


def test_feedback_watchdog() -> None:
    w = FeedbackWatchdog(0.05)
    assert w.check(1.0, 1.04) is None
    assert w.check(1.1, 1.12) is None
    msg = w.check(1.1, 1.3)
    assert msg is not None and "200.0 ms old" in msg


def test_feedback_age_counts_from_the_first_check() -> None:
    """Replies the runner's pre-loop collection kept a receive thread from taking are not
    stale at tick 0; a bus that stays quiet is caught one timeout after the first check."""
    w = FeedbackWatchdog(0.05)
    assert w.check(1.0, 1.3) is None  # tick 0: the measurement predates the loop
    assert w.check(1.0, 1.34) is None
    msg = w.check(1.0, 1.36)
    assert msg is not None and "60.0 ms old" in msg
    with pytest.raises(ValueError):
        FeedbackWatchdog(0.0)


def test_tracking_watchdog_needs_consecutive_ticks() -> None:
    w = TrackingWatchdog(np.full(3, 0.1), ticks=3)
    q = np.zeros(3)
    far = np.array([0.0, 0.2, 0.0])
    assert w.check(far, q) is None and w.check(far, q) is None
    assert w.check(q, q) is None  # back within: the count restarts
    assert w.check(far, q) is None and w.check(far, q) is None
    msg = w.check(far, q)
    assert msg is not None and msg.startswith("joint 1 is 0.200 rad")


def test_limit_watchdog_fast_path_and_messages() -> None:
    w = LimitWatchdog(np.array([-1.0, -2.0]), np.array([1.0, 2.0]), np.array([3.0, 3.0]))
    assert w.check(np.array([0.5, -1.9]), np.array([2.9, -3.0])) is None
    assert w.check(np.array([1.0 + 5e-7, 0.0]), np.zeros(2)) is None  # within tol 1e-6
    m = w.check(np.array([0.0, 2.1]), np.zeros(2))
    assert m is not None and "joint 1 command 2.1000 rad outside [-2.0000, 2.0000]" in m
    m = w.check(np.zeros(2), np.array([0.0, -3.5]))
    assert m is not None and "joint 1 velocity command -3.5000" in m
    assert w.check(np.array([np.nan, 0.0]), np.zeros(2)) == "non-finite joint command"
    assert w.check(np.zeros(2), np.array([0.0, np.inf])) == "non-finite joint command"


def test_motor_fault_message() -> None:
    assert motor_fault_message(np.zeros(6, dtype=np.int64)) is None
    assert motor_fault_message(np.zeros(0, dtype=np.int64)) is None
    assert motor_fault_message(np.array([0, 0, 5, 0])) == "motor fault on joint 2 (code 5)"
