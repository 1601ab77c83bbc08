"""Clocks, time models, real-time measures and jitter statistics."""

from vote_ctrl.timing.clock import Clock, SimClock, WallClock, step_at, step_time
from vote_ctrl.timing.jitter import JitterStats, Percentiles, jitter_stats
from vote_ctrl.timing.models import (
    Constant,
    Exponential,
    LogNormal,
    Normal,
    TimeModel,
    Trace,
    load_trace,
)

__all__ = [
    "Clock",
    "Constant",
    "Exponential",
    "JitterStats",
    "LogNormal",
    "Normal",
    "Percentiles",
    "SimClock",
    "TimeModel",
    "Trace",
    "WallClock",
    "jitter_stats",
    "load_trace",
    "step_at",
    "step_time",
]
