"""``vote-ctrl report RUN_DIR``: PNG plots of a recorded run (matplotlib, headless Agg).

Plots (written next to the episode's arrays, or into ``out``):

- ``period_hist.png``: tick timing. Under the simulated clock every tick starts at its
  deadline in virtual time, so there is no jitter to show: the figure says so, and when the
  run injected lateness (``[lateness]``) it shows that distribution. Under the wall clock:
  lateness (start - deadline) and period error ``|interval - period|`` of the action and the
  servo ticks, log-spaced bins and log-scaled counts, p50 / p99 / p99.9 marked;
- ``joints.png``: commanded and measured joints between their limits (dashed) and the limits
  minus the margin (dotted), and the gripper's open fraction between closed and open;
- ``chunks.png``: chunk timeline: observation time, ready time, and the span of steps each
  chunk contributed to;
- ``committee.png``: committee size per step (0 = held);
- ``safety.png``: safety-filter activity: |v - v_ref| per servo tick, interventions, slack.

Every figure is titled with the run (its directory name), the episode, its seed, the robot,
the task and the policy. Every input problem (a missing or corrupt file, a missing array, an
episode that does not exist, an output folder that cannot be written) is a
:class:`ReportError` naming the file: the CLI prints it as one line and exits with code 2.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import re
import tempfile
import typing
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError

from vote_ctrl.config import Config, file_layer, merge_layers
from vote_ctrl.errors import FileError, VoteCtrlError
from vote_ctrl.record import EpisodeSummary
from vote_ctrl.runlog import read_chunks
from vote_ctrl.runtime.settings import LatenessConfig
from vote_ctrl.schema import read_json
from vote_ctrl.timing.jitter import Percentiles

if typing.TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from vote_ctrl.robot import Robot

ClockKind = Literal["sim", "wall"]

PLOT_NAMES = ("period_hist", "joints", "chunks", "committee", "safety")
"""The PNGs a full episode record gives (``<name>.png``)."""

# Arrays every episode record must hold (the plots cannot be drawn without them).
TICKS_REQUIRED = (
    "loop_t_start_s",
    "loop_t_deadline_s",
    "loop_step",
    "loop_committee",
    "loop_newest_chunk",
    "loop_oldest_chunk",
    "t0_s",
)
SERVO_REQUIRED = ("loop_t_start_s", "loop_t_deadline_s")
CHUNK_COLUMNS = ("request_id", "t_obs_s", "t_ready_s", "status")

# Below this a lateness or period error (us) is drawn in the first log-spaced bin.
FLOOR_US = 0.01
# Periods within this of the nominal one (s) are the simulated clock's (float rounding only).
NOMINAL_TOL_S = 1e-9

_EPISODE_RE = re.compile(r"episode_(\d+)")


class ReportError(FileError):
    """The run directory cannot be plotted, or the plots cannot be written: ``source: key:
    problem``, where the source is the file or folder at fault."""


# -- what the run is -------------------------------------------------------------------------


@dataclass(frozen=True)
class RunInfo:
    """The run and the episode being plotted, and the settings the plots depend on."""

    run_dir: Path
    name: str
    """The run directory's name (e.g. ``20250101-120000-sim``)."""
    episode: int
    episode_dir: Path
    seed: int | None
    """The episode's seed (None when neither its summary nor the config tells)."""
    robot: str
    task: str
    policy: str
    clock: ClockKind | None
    """``[run] clock`` of the config (None when the config does not record it)."""
    action_hz: float
    servo_hz: float
    lateness: LatenessConfig
    """``[lateness]``: the tick lateness the simulated clock injected."""


@dataclass(frozen=True)
class Plot:
    """One PNG written by :func:`make_plots`."""

    path: Path
    title: str
    """The figure's title (see :func:`plot_title`)."""
    texts: tuple[str, ...]
    """Every non-empty text drawn in the figure (titles, labels, legends, annotations)."""


@dataclass(frozen=True)
class LimitLines:
    """The lines drawn on one subplot of ``joints.png`` (units of ``unit``)."""

    name: str
    unit: str
    lower: float
    upper: float
    lower_safe: float | None = None
    """The limit minus the margin (None: the gripper has none)."""
    upper_safe: float | None = None


def _read_config(path: Path) -> tuple[Config, dict[str, str]]:
    """The run's config.toml validated as ``--config`` would read it; every problem is a
    ReportError naming ``path`` and the key."""
    try:
        config, origin = merge_layers([file_layer(path)])
    except FileError as exc:
        raise ReportError(str(path), exc.key, exc.problem) from None
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ReportError(str(path), "", f"cannot read the run's configuration: {why}") from None
    if not config.run.robot:
        raise ReportError(str(path), "run.robot", "missing: the run does not name its robot")
    return config, origin


def _episode_row(path: Path, data: dict[str, Any]) -> EpisodeSummary | None:
    """An episode's summary read back as the typed row every command writes
    (:class:`vote_ctrl.record.EpisodeSummary`); None for a record from before it (no
    ``steps``), which is read by its keys. A malformed row is a ReportError naming it."""
    if "steps" not in data:
        return None
    try:
        return EpisodeSummary.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        raise ReportError(str(path), key, f"{err['msg']} (got {err.get('input')!r})") from None


def _read_summary(path: Path) -> dict[str, Any]:
    """A summary.json as a dict ({} when there is none: a run cut short may lack it)."""
    if not path.exists():
        return {}
    data = read_json(path, ReportError)
    for key, kind in (("seed", int), ("task", str), ("policy", str)):
        value = data.get(key)
        if value is not None and (not isinstance(value, kind) or isinstance(value, bool)):
            raise ReportError(
                str(path), key, f"expected {kind.__name__}, got {type(value).__name__} {value!r}"
            )
    return data


def recorded_episodes(run_dir: Path) -> list[int]:
    """Episode numbers of ``run_dir/episode_NNN/`` folders, ascending."""
    found = []
    for p in run_dir.iterdir():
        m = _EPISODE_RE.fullmatch(p.name)
        if m and p.is_dir():
            found.append(int(m.group(1)))
    return sorted(found)


def _episode_dir(run_dir: Path, episode: int) -> Path:
    """The folder holding the episode's records (the run directory itself for a record
    written at its top, as ``vote-ctrl hw`` does)."""
    if episode < 0:
        raise ReportError(str(run_dir), "episode", f"expected a number >= 0, got {episode}")
    if (run_dir / "ticks.npz").is_file() and not (run_dir / f"episode_{episode:03d}").exists():
        if episode != 0:
            raise ReportError(
                str(run_dir), "episode", f"no episode {episode}: this run recorded one (0)"
            )
        return run_dir
    ep = run_dir / f"episode_{episode:03d}"
    if not ep.is_dir():
        have = recorded_episodes(run_dir)
        listed = ", ".join(str(n) for n in have) if have else "none (no episode_NNN folder)"
        raise ReportError(
            str(run_dir), "episode", f"no episode {episode}; episodes recorded: {listed}"
        )
    return ep


def _policy_label(policy: str) -> str:
    """A checkpoint path by its folder name; names and URLs as they are."""
    if "://" not in policy and ("/" in policy or os.sep in policy):
        return Path(policy).name or policy
    return policy


def load_run_info(run_dir: Path, episode: int = 0) -> RunInfo:
    """Check the run directory and read what the plots need to know about it.

    Raises:
        ReportError: no such directory, not a run directory (no config.toml), a malformed
            config.toml or summary.json (run or episode), an episode that does not exist
            (the message names those that do).
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise ReportError(str(run_dir), "", "no such run directory")
    if not run_dir.is_dir():
        raise ReportError(str(run_dir), "", "not a directory (expected a run directory)")
    cfg_path = run_dir / "config.toml"
    if not cfg_path.is_file():
        raise ReportError(
            str(run_dir),
            "",
            "not a vote-ctrl run directory (no config.toml; `vote-ctrl sim` writes them "
            "under runs/)",
        )
    config, origin = _read_config(cfg_path)
    ep_dir = _episode_dir(run_dir, episode)
    run_summary = _read_summary(run_dir / "summary.json")
    ep_summary = _read_summary(ep_dir / "summary.json") if ep_dir != run_dir else run_summary
    row = _episode_row(ep_dir / "summary.json", ep_summary) if ep_dir != run_dir else None
    seed = row.seed if row is not None else ep_summary.get("seed")
    if seed is None:
        rows = run_summary.get("per_episode")
        row = rows[episode] if isinstance(rows, list) and 0 <= episode < len(rows) else None
        seed = row.get("seed") if isinstance(row, dict) else None
    if not isinstance(seed, int) or isinstance(seed, bool):
        seed = config.run.seed + episode if "run.seed" in origin else None
    task = run_summary.get("task") or config.run.task or "(default)"
    policy = run_summary.get("policy") or config.policy.name or "(default)"
    return RunInfo(
        run_dir=run_dir,
        name=run_dir.resolve().name,
        episode=episode,
        episode_dir=ep_dir,
        seed=seed,
        robot=config.run.robot,
        task=str(task),
        policy=_policy_label(str(policy)),
        clock=config.run.clock if "run.clock" in origin else None,
        action_hz=float(config.control.action_hz),
        servo_hz=float(config.control.servo_hz),
        lateness=config.lateness,
    )


def plot_title(info: RunInfo) -> str:
    """The title of every figure: run, episode, seed, robot, task and policy."""
    seed = "?" if info.seed is None else str(info.seed)
    return (
        f"run {info.name} | episode {info.episode} | seed {seed} | robot {info.robot} | "
        f"task {info.task} | policy {info.policy}"
    )


# -- the records -----------------------------------------------------------------------------


def load_npz(path: Path, required: Sequence[str]) -> dict[str, np.ndarray]:
    """Every array of a ``.npz`` record (pickles refused), checking the ``required`` keys.

    Raises:
        ReportError: the file is missing, truncated or corrupt (not a zip, a damaged member,
            pickled data), or lacks a required array; the message names the file.
    """
    if not path.is_file():
        raise ReportError(str(path), "", "missing (the episode's record is incomplete)")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("holds one bare array, not a .npz archive of arrays")
        with data:
            arrays = {k: data[k] for k in data.files}
    except (
        OSError,
        EOFError,
        ValueError,
        KeyError,
        zipfile.BadZipFile,
        zlib.error,
        NotImplementedError,  # zipfile: an unsupported compression method
        RuntimeError,  # zipfile: an encrypted member
    ) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ReportError(
            str(path), "", f"cannot read the arrays (truncated or corrupt?): {why}"
        ) from None
    missing = [k for k in required if k not in arrays]
    if missing:
        raise ReportError(str(path), missing[0], f"missing array (needs {', '.join(required)})")
    return arrays


def _check_arrays(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Shapes the plots rely on: ``loop_*`` and ``arm_*`` columns each of one length, the
    timing columns 1-D numbers, ``t0_s`` one number."""
    for prefix in ("loop_", "arm_"):
        cols = {k: v for k, v in arrays.items() if k.startswith(prefix)}
        lengths = {k: (v.shape[0] if v.ndim else -1) for k, v in cols.items()}
        if len(set(lengths.values())) > 1:
            first = next(iter(lengths))
            odd = next(k for k, n in lengths.items() if n != lengths[first])
            raise ReportError(
                str(path),
                odd,
                f"{lengths[odd]} rows, but {first} has {lengths[first]} (a damaged record)",
            )
    for key in ("loop_t_start_s", "loop_t_deadline_s", "arm_t_s"):
        if key in arrays:
            a = arrays[key]
            if a.ndim != 1 or not np.issubdtype(a.dtype, np.number):
                raise ReportError(
                    str(path), key, f"expected a 1-D array of times, got {a.dtype} {a.shape}"
                )
    if "t0_s" in arrays and (
        arrays["t0_s"].size != 1 or not np.issubdtype(arrays["t0_s"].dtype, np.number)
    ):
        raise ReportError(str(path), "t0_s", f"expected one number, got {arrays['t0_s'].shape}")


@dataclass(frozen=True)
class Chunk:
    """One row of chunks.csv (times in s, clock time)."""

    request_id: int
    t_obs_s: float
    t_ready_s: float
    status: str


def load_chunks(path: Path) -> list[Chunk]:
    """The rows of chunks.csv.

    Raises:
        ReportError: missing, unreadable, a column missing, or a value that is not a number.
    """
    if not path.is_file():
        raise ReportError(str(path), "", "missing (the episode's record is incomplete)")
    try:
        rows = read_chunks(path)
    except (csv.Error, UnicodeDecodeError) as exc:
        raise ReportError(str(path), "", f"not a readable CSV file: {exc}") from None
    except VoteCtrlError as exc:
        raise ReportError(str(path), "", str(exc).removeprefix(f"{path}: ")) from None
    out = []
    for i, row in enumerate(rows, start=2):  # line 1 is the header
        missing = [c for c in CHUNK_COLUMNS if row.get(c) is None]
        if missing:
            raise ReportError(str(path), f"line {i}", f"no column {missing[0]!r}")
        try:
            out.append(
                Chunk(
                    int(row["request_id"]),
                    float(row["t_obs_s"]),
                    float(row["t_ready_s"]),
                    str(row["status"]),
                )
            )
        except ValueError as exc:
            raise ReportError(str(path), f"line {i}", f"not a number: {exc}") from None
    return out


def _robot(info: RunInfo) -> Robot:
    from vote_ctrl.robot import load_robot

    try:
        return load_robot(info.robot)
    except VoteCtrlError as exc:
        raise ReportError(
            str(info.run_dir / "config.toml"), "run.robot", f"cannot load {info.robot!r}: {exc}"
        ) from None


# -- where the plots go ----------------------------------------------------------------------


def output_dir(info: RunInfo, out: Path | None = None) -> Path:
    """The folder the plots go to (``out``, created when missing, or the episode folder),
    checked writable with a probe file before anything is rendered.

    Raises:
        ReportError: ``out`` cannot be created (its parent is missing, a file is in the way,
            permissions) or the folder cannot be written (a read-only run directory: the
            message suggests ``--out DIR``).
    """
    if out is None:
        target = info.episode_dir
        hint = "; the run directory is read-only: pass --out DIR to write the plots elsewhere"
    else:
        target = Path(out)
        hint = ""
        try:
            target.mkdir(exist_ok=True)
        except FileNotFoundError:
            raise ReportError(
                str(target), "", f"cannot create the output directory: {target.parent} is missing"
            ) from None
        except FileExistsError:
            raise ReportError(str(target), "", "exists and is not a directory") from None
        except OSError as exc:
            raise ReportError(
                str(target), "", f"cannot create the output directory: {exc.strerror or exc}"
            ) from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".vote-ctrl-report-", suffix=".probe", dir=target)
    except OSError as exc:
        raise ReportError(
            str(target), "", f"cannot write the plots there ({exc.strerror or exc}){hint}"
        ) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return target


# -- timing ----------------------------------------------------------------------------------


def periods_are_nominal(
    streams: Sequence[tuple[np.ndarray, float]], tol_s: float = NOMINAL_TOL_S
) -> bool:
    """True when every interval of every ``(t_start_s, hz)`` stream is ``1 / hz`` within
    ``tol_s`` (s): float rounding only, as the simulated clock gives. False when no stream
    has two ticks (nothing tells)."""
    seen = False
    for t, hz in streams:
        t = np.asarray(t, dtype=np.float64)
        if t.size < 2:
            continue
        seen = True
        if not np.all(np.abs(np.diff(t) - 1.0 / hz) <= tol_s):
            return False
    return seen


def clock_kind(recorded: str | None, streams: Sequence[tuple[np.ndarray, float]]) -> ClockKind:
    """The run's clock: ``[run] clock`` when the config records it, else told from the data
    (:func:`periods_are_nominal`: the simulated clock's periods are exact)."""
    if recorded == "sim":
        return "sim"
    if recorded == "wall":
        return "wall"
    return "sim" if periods_are_nominal(streams) else "wall"


def describe_lateness(cfg: LatenessConfig) -> str | None:
    """The injected lateness model in words (None for ``model = "none"``)."""
    if cfg.model == "none":
        return None
    if cfg.model == "constant":
        return f"constant {format_us(cfg.constant_s * 1e6)}"
    if cfg.model == "normal":
        return (
            f"normal, mean {format_us(cfg.mean_s * 1e6)}, std {format_us(cfg.std_s * 1e6)} "
            "(draws below 0 become 0)"
        )
    return f"exponential, mean {format_us(cfg.exp_mean_s * 1e6)}"


def format_us(value_us: float) -> str:
    """A duration given in us, with its unit: ``12.3 us`` below 1 ms, ``201 ms`` above."""
    if abs(value_us) >= 1000.0:
        return f"{value_us / 1000.0:.4g} ms"
    return f"{value_us:.4g} us"


def percentile_marks(values_s: np.ndarray) -> tuple[tuple[str, float], ...]:
    """``(("p50", us), ("p99", us), ("p99.9", us))`` of durations given in s (linear
    interpolation, as ``summary.json``'s jitter statistics; zeros for no values)."""
    p = Percentiles.of(np.asarray(values_s, dtype=np.float64))
    return (("p50", p.p50_us), ("p99", p.p99_us), ("p99.9", p.p999_us))


def log_bins(values_us: np.ndarray, *, per_decade: int = 20, floor_us: float = FLOOR_US) -> Any:
    """Log-spaced histogram edges (us) from the smallest value above ``floor_us`` to the
    largest, ``per_decade`` bins per decade: a core of a few us keeps its shape next to
    outliers of hundreds of ms."""
    v = np.asarray(values_us, dtype=np.float64)
    v = v[np.isfinite(v)]
    pos = v[v > floor_us]
    lo = float(pos.min()) if pos.size else floor_us
    hi = max(float(v.max()) if v.size else lo, lo * 10.0)
    lo_e, hi_e = math.log10(lo), math.log10(hi)
    n = max(10, math.ceil((hi_e - lo_e) * per_decade))
    return np.logspace(lo_e, hi_e, n + 1)


def lateness_s(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """Each tick's start past its deadline, s (``loop_t_start_s - loop_t_deadline_s``)."""
    return np.asarray(arrays["loop_t_start_s"], np.float64) - np.asarray(
        arrays["loop_t_deadline_s"], np.float64
    )


def period_error_s(t_start_s: np.ndarray, hz: float) -> np.ndarray:
    """``|interval - period|`` of consecutive tick starts, s (empty below two ticks)."""
    t = np.asarray(t_start_s, dtype=np.float64)
    return np.abs(np.diff(t) - 1.0 / hz) if t.size >= 2 else np.zeros(0)


def _mark_percentiles(ax: Axes, values_s: np.ndarray, floor_us: float | None) -> None:
    """Vertical lines at p50 / p99 / p99.9, their values (with units) in the legend."""
    colors = ("tab:green", "tab:orange", "tab:red")
    for (label, us), color in zip(percentile_marks(values_s), colors, strict=True):
        x = max(us, floor_us) if floor_us is not None else us
        ax.axvline(x, color=color, ls="--", lw=1.0, label=f"{label} = {format_us(us)}")
    ax.legend(loc="upper right", fontsize=7)


def _log_hist(ax: Axes, values_s: np.ndarray, title: str, what: str) -> None:
    """Log-binned, log-counted histogram of non-negative durations (s) drawn in us."""
    ax.set_title(title, fontsize=9)
    v = np.asarray(values_s, np.float64)
    v = np.maximum(v[np.isfinite(v)], 0.0) * 1e6
    if v.size == 0:
        ax.text(0.5, 0.5, "no ticks", ha="center", va="center", transform=ax.transAxes)
        return
    edges = log_bins(v)
    at_floor = int(np.count_nonzero(v <= FLOOR_US))
    ax.hist(np.clip(v, edges[0], edges[-1]), bins=edges, color="tab:blue")
    ax.set_xscale("log")
    ax.set_yscale("log")
    _mark_percentiles(ax, v * 1e-6, float(edges[0]))
    note = f"; {at_floor} at or below {format_us(FLOOR_US)}" if at_floor else ""
    ax.set_xlabel(f"{what} (us, log scale{note})", fontsize=8)
    ax.set_ylabel("ticks (log scale)", fontsize=8)


def period_figure(
    info: RunInfo, ticks: Mapping[str, np.ndarray], servo: Mapping[str, np.ndarray], title: str
) -> Figure:
    """``period_hist.png``: see the module docstring."""
    from matplotlib.figure import Figure

    streams = (
        ("action", ticks, info.action_hz),
        ("servo", servo, info.servo_hz),
    )
    kind = clock_kind(info.clock, [(s["loop_t_start_s"], hz) for _, s, hz in streams])
    missed = sum(int(np.sum(s["loop_missed"])) for _, s, _ in streams if "loop_missed" in s)
    injected = describe_lateness(info.lateness)
    if kind == "wall":
        fig = Figure(figsize=(11, 6.5), layout="constrained")
        grid = fig.subplots(2, 2)
        for col, (name, s, hz) in enumerate(streams):
            where = f"{name} ticks at {hz:g} Hz"
            _log_hist(grid[0, col], lateness_s(s), f"{where}: lateness", "start - deadline")
            _log_hist(
                grid[1, col],
                period_error_s(s["loop_t_start_s"], hz),
                f"{where}: period error",
                "|interval - period|",
            )
        fig.supxlabel(
            f"wall clock: log-spaced bins, log-scaled counts; {missed} missed steps", fontsize=9
        )
    elif injected is None:
        fig = Figure(figsize=(10, 3.8), layout="constrained")
        axes = fig.subplots(1, 2, sharey=True)
        for ax, (name, s, hz) in zip(axes, streams, strict=True):
            late = lateness_s(s)
            perr = period_error_s(s["loop_t_start_s"], hz)
            t = np.asarray(s["loop_t_start_s"], np.float64) - float(ticks["t0_s"])
            ax.plot(t, late * 1e6, lw=1.0)
            worst = float(np.max(np.abs(late))) * 1e6 if late.size else 0.0
            worst_p = float(perr.max()) * 1e6 if perr.size else 0.0
            ax.set_title(f"{name} ticks at {hz:g} Hz ({late.size} ticks)", fontsize=9)
            ax.set_xlabel("time (s)", fontsize=8)
            ax.text(
                0.5,
                0.65,
                "simulated clock: no jitter",
                ha="center",
                va="center",
                fontsize=14,
                color="tab:gray",
                transform=ax.transAxes,
            )
            ax.text(
                0.5,
                0.3,
                f"max |start - deadline| = {format_us(worst)}\n"
                f"max |interval - period| = {format_us(worst_p)}",
                ha="center",
                va="center",
                fontsize=8,
                color="tab:gray",
                transform=ax.transAxes,
            )
        axes[0].set_ylabel("start - deadline (us)", fontsize=8)
        fig.supxlabel(
            "simulated clock: no jitter (ticks start at their deadlines in virtual time; "
            f"periods are nominal to float precision; no lateness injected); {missed} missed "
            "steps",
            fontsize=9,
        )
    else:
        fig = Figure(figsize=(10, 3.8), layout="constrained")
        axes = fig.subplots(1, 2)
        for ax, (name, s, hz) in zip(axes, streams, strict=True):
            late_us = lateness_s(s) * 1e6
            late_us = late_us[np.isfinite(late_us)]
            ax.set_title(f"{name} ticks at {hz:g} Hz: injected lateness", fontsize=9)
            if late_us.size:
                ax.hist(late_us, bins=50, color="tab:purple")
                ax.set_yscale("log")
                _mark_percentiles(ax, late_us * 1e-6, None)
            ax.set_xlabel("start - deadline (us)", fontsize=8)
            ax.set_ylabel("ticks (log scale)", fontsize=8)
        fig.supxlabel(
            f"simulated clock: no jitter; shown: the lateness injected by [lateness] "
            f"({injected}); {missed} missed steps",
            fontsize=9,
        )
    fig.suptitle(title, fontsize=9)
    return fig


# -- joints ----------------------------------------------------------------------------------


def joint_limit_lines(robot: Robot) -> list[LimitLines]:
    """The limit lines of ``joints.png``: each arm joint (rad: limits, limits minus the
    margin), then the gripper (open fraction: 0 = closed, 1 = open)."""
    lines = [
        LimitLines(
            name=robot.joint_names[j],
            unit="rad",
            lower=float(robot.lower_rad[j]),
            upper=float(robot.upper_rad[j]),
            lower_safe=float(robot.lower_safe_rad[j]),
            upper_safe=float(robot.upper_safe_rad[j]),
        )
        for j in range(robot.n_joints)
    ]
    lines.append(LimitLines(name="gripper", unit="open fraction", lower=0.0, upper=1.0))
    return lines


def joints_figure(
    t_s: np.ndarray,
    q_cmd: np.ndarray,
    q_meas: np.ndarray | None,
    t_grip_s: np.ndarray | None,
    grip: np.ndarray | None,
    limits: Sequence[LimitLines],
    title: str,
    *,
    gripper_note: str = "",
) -> Figure:
    """``joints.png``: one subplot per joint (commanded, measured; ``t_s`` in s, joints in
    rad, shape (ticks, n)) with its limits dashed and the limits minus the margin dotted, then
    the gripper's open fraction (``grip`` at ``t_grip_s``) between closed and open."""
    from matplotlib.figure import Figure

    n = q_cmd.shape[1]
    rows = n + (1 if grip is not None else 0)
    fig = Figure(figsize=(9, 1.5 * rows + 0.8), layout="constrained")
    grid = fig.subplots(rows, 1, sharex=True, squeeze=False)
    axes = list(grid[:, 0])
    for j in range(n):
        ax, lim = axes[j], limits[j]
        q = q_cmd[:, j]
        ax.plot(t_s, q, lw=1.0, label="commanded")
        if q_meas is not None:
            ax.plot(t_s, q_meas[:, j], lw=0.8, ls="--", label="measured")
        _draw_limits(ax, lim, q)
        if q.size:
            gap = float(min(np.min(q - lim.lower), np.min(lim.upper - q)))
            ax.text(
                0.01,
                0.82,
                f"closest to a limit: {gap:.3f} {lim.unit}",
                fontsize=7,
                transform=ax.transAxes,
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1},
            )
        ax.set_ylabel(f"{lim.name}\n({lim.unit})", fontsize=8)
    if grip is not None and t_grip_s is not None:
        ax, lim = axes[n], limits[n]
        ax.step(t_grip_s, grip, where="post", lw=1.0, color="tab:green", label="target")
        _draw_limits(ax, lim, grip)
        ax.set_ylabel(f"{lim.name}\n({lim.unit})", fontsize=8)
        if gripper_note:
            ax.text(
                0.01,
                0.45,
                gripper_note,
                fontsize=7,
                transform=ax.transAxes,
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1},
            )
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel(
        "time (s); red dashed: limits; orange dotted: limits minus the margin", fontsize=8
    )
    fig.suptitle(title, fontsize=9)
    return fig


def _draw_limits(ax: Axes, lim: LimitLines, values: np.ndarray) -> None:
    """Dashed limit lines (dotted safe band) and a y range that shows them and the data."""
    ax.axhline(lim.lower, color="red", ls="--", lw=0.9)
    ax.axhline(lim.upper, color="red", ls="--", lw=0.9)
    for safe in (lim.lower_safe, lim.upper_safe):
        if safe is not None:
            ax.axhline(safe, color="tab:orange", ls=":", lw=0.9)
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    lo = min(lim.lower, float(v.min())) if v.size else lim.lower
    hi = max(lim.upper, float(v.max())) if v.size else lim.upper
    pad = 0.06 * (hi - lo) if hi > lo else 0.1
    ax.set_ylim(lo - pad, hi + pad)


# -- the report ------------------------------------------------------------------------------


def _texts(fig: Figure) -> tuple[str, ...]:
    from matplotlib.text import Text

    return tuple(t.get_text() for t in fig.findobj(Text) if isinstance(t, Text) and t.get_text())


def _save(fig: Figure, path: Path, title: str) -> Plot:
    try:
        fig.savefig(path, dpi=90)
    except OSError as exc:
        raise ReportError(str(path), "", f"cannot write the plot: {exc.strerror or exc}") from None
    return Plot(path=path, title=title, texts=_texts(fig))


def make_plots(run_dir: Path | str, episode: int = 0, *, out: Path | None = None) -> list[Plot]:
    """Write the plots of one episode into ``out`` (default: the episode's folder).

    The inputs are checked and the output folder is probed before anything is rendered.

    Raises:
        ReportError: see :func:`load_run_info`, :func:`output_dir`, :func:`load_npz` and
            :func:`load_chunks`; any other file-system error, naming its file.
    """
    try:
        return _make_plots(Path(run_dir), episode, out)
    except OSError as exc:  # one the checks did not foresee (e.g. an unreadable folder)
        where = exc.filename if exc.filename else run_dir
        raise ReportError(str(where), "", exc.strerror or str(exc)) from None


def _make_plots(run_dir: Path, episode: int, out: Path | None) -> list[Plot]:
    from matplotlib.figure import Figure

    info = load_run_info(run_dir, episode)
    target = output_dir(info, out)
    ep_dir = info.episode_dir
    ticks = load_npz(ep_dir / "ticks.npz", TICKS_REQUIRED)
    servo = load_npz(ep_dir / "servo.npz", SERVO_REQUIRED)
    _check_arrays(ep_dir / "ticks.npz", ticks)
    _check_arrays(ep_dir / "servo.npz", servo)
    chunks = load_chunks(ep_dir / "chunks.csv")
    robot = _robot(info)
    q_cmd = servo.get("arm_q_cmd_rad")
    if q_cmd is not None:
        if "arm_t_s" not in servo:
            raise ReportError(str(ep_dir / "servo.npz"), "arm_t_s", "missing array")
        for key in ("arm_q_cmd_rad", "arm_q_measured_rad"):
            a = servo.get(key)
            if a is not None and (a.ndim != 2 or a.shape[1] != robot.n_joints):
                raise ReportError(
                    str(ep_dir / "servo.npz"),
                    key,
                    f"shape {a.shape}, but robot {robot.name} has {robot.n_joints} joints",
                )
    title = plot_title(info)
    a_hz = info.action_hz
    t0 = float(np.asarray(ticks["t0_s"]).reshape(-1)[0])
    plots: list[Plot] = []

    # 1. tick timing
    fig = period_figure(info, ticks, servo, title)
    plots.append(_save(fig, target / "period_hist.png", title))

    # 2. joints and gripper against their limits
    if q_cmd is not None and q_cmd.size:
        # the gripper target of each action step, at the step's time on the grid
        grip, grip_step = ticks.get("arm_gripper_open"), ticks.get("arm_step")
        if grip is None or grip_step is None or grip.shape != grip_step.shape:
            grip = grip_step = None
        g = robot.gripper
        fig = joints_figure(
            servo["arm_t_s"] - t0,
            q_cmd,
            servo.get("arm_q_measured_rad"),
            grip_step / a_hz if grip_step is not None else None,
            grip,
            joint_limit_lines(robot),
            title,
            gripper_note=(
                f"target; 0 = closed ({g.closed_m * 1e3:.1f} mm finger), "
                f"1 = open ({g.open_m * 1e3:.1f} mm)"
            ),
        )
        plots.append(_save(fig, target / "joints.png", title))

    # 3. chunk timeline
    fig = Figure(figsize=(9, 4), layout="constrained")
    ax = fig.subplots()
    committee = ticks["loop_committee"]
    steps = ticks["loop_step"]
    newest = ticks["loop_newest_chunk"]
    oldest = ticks["loop_oldest_chunk"]
    for row, c in enumerate(chunks):
        t_obs, t_ready = c.t_obs_s - t0, c.t_ready_s - t0
        ax.plot([t_obs, t_ready], [row, row], color="tab:orange", lw=1.5)
        ax.plot(t_obs, row, "o", color="tab:orange", ms=3)
        used = steps[(oldest <= c.request_id) & (newest >= c.request_id) & (committee > 0)]
        if used.size:
            ax.plot(
                [used.min() / a_hz, (used.max() + 1) / a_hz],
                [row, row],
                color="tab:blue",
                lw=3,
                alpha=0.5,
            )
        if c.status != "ok":
            ax.plot(t_ready, row, "x", color="red")
    ax.set_xlabel("time (s): orange = observation -> ready, blue = steps it voted on, x = rejected")
    ax.set_ylabel("chunk")
    fig.suptitle(title, fontsize=9)
    plots.append(_save(fig, target / "chunks.png", title))

    # 4. committee
    fig = Figure(figsize=(9, 3), layout="constrained")
    ax = fig.subplots()
    ax.step(steps, committee, where="post")
    ax.set_xlabel("step")
    ax.set_ylabel("committee size (0 = hold)")
    fig.suptitle(title, fontsize=9)
    plots.append(_save(fig, target / "committee.png", title))

    # 5. safety filter
    delta = servo.get("arm_filter_delta_rad_s")
    if delta is not None and delta.size and "arm_t_s" in servo:
        t = servo["arm_t_s"] - t0
        fig = Figure(figsize=(9, 4.3), layout="constrained")
        axs = fig.subplots(2, 1, sharex=True)
        axs[0].plot(t, delta, lw=0.8)
        axs[0].set_ylabel("|v - v_ref| (rad/s)")
        slack = servo.get("arm_filter_slack_m_s")
        if slack is not None:
            axs[1].plot(t, slack, lw=0.8, color="tab:red")
        inter = servo.get("arm_filter_intervened")
        n_inter = int(inter.astype(bool).sum()) if inter is not None else 0
        axs[1].set_ylabel("workspace slack (m/s)")
        axs[1].set_xlabel(f"time (s); interventions: {n_inter} of {len(delta)} ticks")
        fig.suptitle(title, fontsize=9)
        plots.append(_save(fig, target / "safety.png", title))
    return plots


def report_command(run_dir: Path, *, episode: int = 0, out: Path | None = None) -> int:
    """``vote-ctrl report RUN_DIR [--episode N] [--out DIR]``: write the plots of one
    episode (into ``out``, created when missing, or the episode's folder) and print their
    paths, one a line. Returns 0; every problem is a :class:`ReportError`."""
    for plot in make_plots(run_dir, episode, out=out):
        print(plot.path)
    return 0
