"""``vote-ctrl report RUN_DIR``: PNG plots of a recorded run (matplotlib, headless Agg).

Plots (written next to the episode's arrays):

- ``period_hist.png``: histogram of action- and servo-tick period errors (us);
- ``joints.png``: commanded and measured joints against their limits (and the margin);
- ``chunks.png``: chunk timeline: observation time, ready time, and the span of steps each
  chunk contributed to;
- ``committee.png``: committee size per step (0 = held);
- ``safety.png``: safety-filter activity: |v - v_ref| per servo tick, interventions, slack.
"""

from __future__ import annotations

import typing
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.runlog import read_arrays, read_chunks
from vote_ctrl.schema import read_toml

if typing.TYPE_CHECKING:
    from matplotlib.figure import Figure


class ReportError(VoteCtrlError):
    """The run directory cannot be plotted."""


def _episode_dir(run_dir: Path, episode: int) -> Path:
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: not a run directory")
    ep = run_dir / f"episode_{episode:03d}"
    if (run_dir / "ticks.npz").is_file():
        return run_dir
    if not (ep / "ticks.npz").is_file():
        have = sorted(p.name for p in run_dir.glob("episode_*"))
        raise ReportError(f"{run_dir}: no episode {episode} (has: {', '.join(have) or 'none'})")
    return ep


def _run_config(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "config.toml"
    if not path.is_file():
        raise ReportError(f"{path}: missing (is {run_dir} a vote-ctrl run directory?)")
    return read_toml(path)


def make_plots(run_dir: Path, episode: int = 0) -> list[Path]:
    """Write the plots of one episode; returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep_dir = _episode_dir(Path(run_dir), episode)
    cfg = _run_config(Path(run_dir))
    ticks = read_arrays(ep_dir / "ticks.npz")
    servo = read_arrays(ep_dir / "servo.npz")
    chunks = read_chunks(ep_dir / "chunks.csv")
    control = cfg["control"]
    a_hz, s_hz = float(control["action_hz"]), float(control["servo_hz"])
    t0 = float(ticks["t0_s"])
    out: list[Path] = []

    # 1. period histogram
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    for axis, arr, hz, name in (
        (ax[0], ticks["loop_t_start_s"], a_hz, "action"),
        (ax[1], servo["loop_t_start_s"], s_hz, "servo"),
    ):
        if arr.size > 1:
            err = (np.diff(arr) - 1.0 / hz) * 1e6
            axis.hist(err, bins=60, color="tab:blue")
            axis.set_yscale("log")
        axis.set_title(f"{name} ticks at {hz:g} Hz: period error")
        axis.set_xlabel("interval - period (us)")
        axis.set_ylabel("ticks")
    fig.tight_layout()
    out.append(_save(fig, ep_dir / "period_hist.png"))

    # 2. joints vs limits
    robot_name = str(cfg["run"]["robot"])
    from vote_ctrl.robot import load_robot

    robot = load_robot(robot_name)
    q_cmd = servo.get("arm_q_cmd_rad")
    q_meas = servo.get("arm_q_measured_rad")
    if q_cmd is not None and q_cmd.size:
        t = servo["arm_t_s"] - t0
        n = q_cmd.shape[1]
        fig, grid = plt.subplots(n, 1, figsize=(9, 1.6 * n), sharex=True, squeeze=False)
        axes = list(grid[:, 0])
        for j in range(n):
            a = axes[j]
            a.plot(t, q_cmd[:, j], lw=1.0, label="commanded")
            if q_meas is not None:
                a.plot(t, q_meas[:, j], lw=0.8, ls="--", label="measured")
            for lim, style in (
                (robot.lower_rad[j], "-"),
                (robot.upper_rad[j], "-"),
                (robot.lower_safe_rad[j], ":"),
                (robot.upper_safe_rad[j], ":"),
            ):
                a.axhline(lim, color="red", ls=style, lw=0.8)
            lo, hi = q_cmd[:, j].min(), q_cmd[:, j].max()
            pad = max(0.2, 0.2 * (hi - lo))
            a.set_ylim(
                max(robot.lower_rad[j] - 0.05, lo - pad), min(robot.upper_rad[j] + 0.05, hi + pad)
            )
            a.set_ylabel(f"{robot.joint_names[j]}\n(rad)", fontsize=8)
        axes[0].legend(loc="upper right", fontsize=7)
        axes[-1].set_xlabel("time (s); red: limits (solid) and limits minus margin (dotted)")
        fig.tight_layout()
        out.append(_save(fig, ep_dir / "joints.png"))

    # 3. chunk timeline
    fig, ax = plt.subplots(figsize=(9, 4))
    committee = ticks["loop_committee"]
    steps = ticks["loop_step"]
    newest = ticks["loop_newest_chunk"]
    oldest = ticks["loop_oldest_chunk"]
    for row, c in enumerate(chunks):
        rid = int(c["request_id"])
        t_obs, t_ready = float(c["t_obs_s"]) - t0, float(c["t_ready_s"]) - t0
        ax.plot([t_obs, t_ready], [row, row], color="tab:orange", lw=1.5)
        ax.plot(t_obs, row, "o", color="tab:orange", ms=3)
        used = steps[(oldest <= rid) & (newest >= rid) & (committee > 0)]
        if used.size:
            ax.plot(
                [used.min() / a_hz, (used.max() + 1) / a_hz],
                [row, row],
                color="tab:blue",
                lw=3,
                alpha=0.5,
            )
        if c["status"] != "ok":
            ax.plot(t_ready, row, "x", color="red")
    ax.set_xlabel("time (s): orange = observation -> ready, blue = steps it voted on, x = rejected")
    ax.set_ylabel("chunk")
    fig.tight_layout()
    out.append(_save(fig, ep_dir / "chunks.png"))

    # 4. committee
    fig, ax = plt.subplots(figsize=(9, 2.8))
    ax.step(steps, committee, where="post")
    ax.set_xlabel("step")
    ax.set_ylabel("committee size (0 = hold)")
    fig.tight_layout()
    out.append(_save(fig, ep_dir / "committee.png"))

    # 5. safety filter
    delta = servo.get("arm_filter_delta_rad_s")
    if delta is not None and delta.size:
        t = servo["arm_t_s"] - t0
        fig, ax = plt.subplots(2, 1, figsize=(9, 4), sharex=True)
        ax[0].plot(t, delta, lw=0.8)
        ax[0].set_ylabel("|v - v_ref| (rad/s)")
        slack = servo["arm_filter_slack_m_s"]
        ax[1].plot(t, slack, lw=0.8, color="tab:red")
        inter = servo["arm_filter_intervened"].astype(bool)
        ax[1].set_ylabel("workspace slack (m/s)")
        ax[1].set_xlabel(f"time (s); interventions: {int(inter.sum())} of {len(inter)} ticks")
        fig.tight_layout()
        out.append(_save(fig, ep_dir / "safety.png"))
    plt.close("all")
    return out


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=90)
    return path


def report_command(run_dir: Path, *, episode: int = 0) -> int:
    """``vote-ctrl report RUN_DIR``: write the plots of one episode and print their paths."""
    paths = make_plots(run_dir, episode)
    for p in paths:
        print(p)
    return 0
