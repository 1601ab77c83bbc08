"""The run's clock from ``[run]``, ``[latency]``, ``[lateness]`` and ``[realtime]``.

Every random source of a run draws from its own stream of the run seed
(:func:`stream_seed`), so changing one model never shifts another's draws.
"""

from __future__ import annotations

import numpy as np

from vote_ctrl.config import Config
from vote_ctrl.errors import ConfigError
from vote_ctrl.runtime.settings import LatencyConfig, LatenessConfig
from vote_ctrl.timing.clock import Clock, SimClock, WallClock
from vote_ctrl.timing.models import (
    Constant,
    Exponential,
    LogNormal,
    Normal,
    TimeModel,
    Trace,
    load_trace,
)

# Stream ids of the run seed: every random source draws from its own stream.
STREAM_LATENCY = 1
STREAM_LATENESS = 2


def stream_seed(seed: int, stream: int) -> int:
    """A seed for one named random stream of a run (independent of the others)."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0])


def latency_model(cfg: LatencyConfig, seed: int) -> TimeModel:
    """The policy-latency model of ``[latency]`` (seconds)."""
    s = stream_seed(seed, STREAM_LATENCY)
    if cfg.model == "constant":
        return Constant(max(cfg.constant_s, cfg.min_s))
    if cfg.model == "normal":
        return Normal(cfg.mean_s, cfg.std_s, s, floor_s=cfg.min_s)
    if cfg.model == "lognormal":
        return LogNormal(cfg.median_s, cfg.sigma, s, floor_s=cfg.min_s)
    if not cfg.trace_path:
        raise ConfigError(
            "configuration",
            "latency.trace_path",
            "expected a file of recorded latencies for latency.model = 'trace'",
        )
    return Trace(load_trace(cfg.trace_path), s, floor_s=cfg.min_s)


def lateness_model(cfg: LatenessConfig, seed: int) -> TimeModel | None:
    """The tick-lateness model of ``[lateness]`` (None for ``model = "none"``)."""
    s = stream_seed(seed, STREAM_LATENESS)
    if cfg.model == "none":
        return None
    if cfg.model == "constant":
        return Constant(cfg.constant_s)
    if cfg.model == "normal":
        return Normal(cfg.mean_s, cfg.std_s, s)
    return Exponential(cfg.exp_mean_s, s)


def build_clock(config: Config) -> Clock:
    """SimClock (seeded lateness and latency models) or WallClock, per ``run.clock``."""
    if config.run.clock == "sim":
        return SimClock(
            lateness=lateness_model(config.lateness, config.run.seed),
            latency=latency_model(config.latency, config.run.seed),
        )
    return WallClock.from_config(config.realtime)
