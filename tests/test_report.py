"""``vote-ctrl report``: plots of a real ``vote-ctrl sim`` run, and one clear error (exit code
2, the file named, no traceback) for every bad input.

Three runs are recorded once for the module (scripted widowx, one episode each): the
simulated clock, the simulated clock with injected lateness, and the wall clock. A test that
damages a record works on a copy.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import stat
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from cli_runner import CliResult, run_cli

from vote_ctrl import report
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.report import (
    PLOT_NAMES,
    LimitLines,
    Plot,
    ReportError,
    RunInfo,
    clock_kind,
    describe_lateness,
    format_us,
    joint_limit_lines,
    joints_figure,
    log_bins,
    make_plots,
    percentile_marks,
    periods_are_nominal,
    plot_title,
    report_command,
)
from vote_ctrl.runtime.settings import LatenessConfig

SEED = 7


def _sim(tmp: Path, *extra: str) -> Path:
    """One scripted widowx episode recorded by the real ``vote-ctrl sim``; its run dir."""
    tmp.mkdir(parents=True, exist_ok=True)
    r = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--policy",
        "scripted",
        "--episodes",
        "1",
        "--seed",
        str(SEED),
        "--quiet",
        "--json",
        *extra,
        cwd=tmp,
    )
    assert r.returncode == 0, r.stderr
    return tmp / json.loads(r.stdout.strip().splitlines()[-1])["run_dir"]


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _sim(tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="module")
def late_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _sim(
        tmp_path_factory.mktemp("late"),
        "--set",
        "lateness.model=constant",
        "--set",
        "lateness.constant_s=0.0003",
    )


@pytest.fixture(scope="module")
def wall_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _sim(tmp_path_factory.mktemp("wall"), "--clock", "wall")


@pytest.fixture(scope="module")
def sim_plots(sim_run: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Plot]:
    return make_plots(sim_run, 0, out=tmp_path_factory.mktemp("sim_plots"))


@pytest.fixture
def run_copy(sim_run: Path, tmp_path: Path) -> Path:
    """A copy of the simulated-clock run, free to damage."""
    return Path(shutil.copytree(sim_run, tmp_path / sim_run.name))


def _by_name(plots: list[Plot]) -> dict[str, Plot]:
    return {p.path.stem: p for p in plots}


def _one_clear_error(r: CliResult, *names: str) -> str:
    """Exit code 2, one line on stderr naming every one of ``names``, no traceback."""
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("vote-ctrl: error: ")
    for name in names:
        assert name in lines[0], lines[0]
    assert r.stdout == ""
    return lines[0]


def _pngs(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob("*.png"))


# -- pure functions ----------------------------------------------------------------------------


def test_percentile_marks_of_a_known_distribution() -> None:
    values_s = np.arange(1001) * 1e-6  # 0, 1, ..., 1000 us: quantile q is 1000 q us
    marks = dict(percentile_marks(np.random.default_rng(0).permutation(values_s)))
    assert list(marks) == ["p50", "p99", "p99.9"]
    assert marks["p50"] == pytest.approx(500.0)
    assert marks["p99"] == pytest.approx(990.0)
    assert marks["p99.9"] == pytest.approx(999.0)
    assert dict(percentile_marks(np.zeros(0))) == {"p50": 0.0, "p99": 0.0, "p99.9": 0.0}


def test_format_us_says_its_unit() -> None:
    assert format_us(12.34) == "12.34 us"
    assert format_us(201_300.0) == "201.3 ms"
    assert format_us(999.0) == "999 us"


def test_log_bins_keep_the_core_apart_from_200_ms_outliers() -> None:
    rng = np.random.default_rng(1)
    core_us = rng.normal(20.0, 3.0, 5000).clip(1.0)
    values_us = np.concatenate([core_us, [200_000.0, 210_000.0, 190_000.0]])
    edges = log_bins(values_us)
    assert edges[0] <= core_us.min() and edges[-1] >= values_us.max()
    counts, _ = np.histogram(core_us, bins=edges)
    assert np.count_nonzero(counts) >= 8  # the core has a shape...
    linear, _ = np.histogram(core_us, bins=60, range=(0.0, values_us.max()))
    assert np.count_nonzero(linear) == 1  # ... where 60 linear bins crush it into one
    # zeros (a lateness of exactly 0) do not break the edges
    assert np.all(np.diff(log_bins(np.zeros(10))) > 0)


def test_clock_kind_from_config_or_from_the_data() -> None:
    exact = np.arange(200) / 500.0
    noisy = exact + np.random.default_rng(2).normal(0.0, 20e-6, exact.size)
    assert periods_are_nominal([(exact, 500.0)])
    assert not periods_are_nominal([(exact, 500.0), (noisy, 500.0)])
    assert clock_kind(None, [(exact, 500.0)]) == "sim"
    assert clock_kind(None, [(noisy, 500.0)]) == "wall"
    assert clock_kind("wall", [(exact, 500.0)]) == "wall"  # the recorded clock wins
    assert clock_kind("sim", [(noisy, 500.0)]) == "sim"


def test_describe_lateness() -> None:
    assert describe_lateness(LatenessConfig()) is None
    assert describe_lateness(LatenessConfig(model="constant", constant_s=0.0003)) == (
        "constant 300 us"
    )
    normal = describe_lateness(LatenessConfig(model="normal", mean_s=0.002, std_s=0.0005))
    assert normal is not None and "mean 2 ms" in normal and "std 500 us" in normal


def test_joint_limit_lines_are_the_robot_limits_and_the_gripper_range() -> None:
    from vote_ctrl.robot import load_robot

    robot = load_robot("widowx")
    lines = joint_limit_lines(robot)
    assert [ln.name for ln in lines] == [*robot.joint_names, "gripper"]
    for j, ln in enumerate(lines[:-1]):
        assert (ln.lower, ln.upper) == (robot.lower_rad[j], robot.upper_rad[j])
        assert (ln.lower_safe, ln.upper_safe) == (robot.lower_safe_rad[j], robot.upper_safe_rad[j])
        assert ln.unit == "rad"
    assert (lines[-1].lower, lines[-1].upper, lines[-1].unit) == (0.0, 1.0, "open fraction")


def test_joints_figure_draws_each_limit_dashed_and_in_view() -> None:
    limits = [
        LimitLines("a", "rad", -3.0, 3.0, -2.9, 2.9),
        LimitLines("b", "rad", -1.0, 2.0, -0.9, 1.9),
        LimitLines("gripper", "open fraction", 0.0, 1.0),
    ]
    t = np.linspace(0.0, 2.0, 50)
    q = np.stack([0.1 * np.sin(t), 0.2 + 0.05 * t], axis=1)  # far from every limit
    grip = np.where(t < 1.0, 1.0, 0.0)
    fig = joints_figure(t, q, q + 0.01, t, grip, limits, "title")
    axes = fig.axes
    assert len(axes) == 3
    for ax, lim in zip(axes, limits, strict=True):
        flat = [ln for ln in ax.get_lines() if np.ptp(np.asarray(ln.get_ydata())) == 0]
        dashed = sorted(
            float(np.asarray(ln.get_ydata())[0])
            for ln in flat
            if ln.get_linestyle() == "--" and ln.get_color() == "red"
        )
        assert dashed == [lim.lower, lim.upper]
        dotted = sorted(
            float(np.asarray(ln.get_ydata())[0]) for ln in flat if ln.get_linestyle() == ":"
        )
        assert dotted == ([] if lim.lower_safe is None else [lim.lower_safe, lim.upper_safe])
        lo, hi = ax.get_ylim()
        assert lo < lim.lower and hi > lim.upper  # the limits are on screen
    assert "gripper\n(open fraction)" in [ax.get_ylabel() for ax in axes]


def test_plot_title_names_run_episode_seed_robot_task_policy(tmp_path: Path) -> None:
    info = RunInfo(
        run_dir=tmp_path,
        name="20250101-120000-sim",
        episode=3,
        episode_dir=tmp_path / "episode_003",
        seed=12,
        robot="piper",
        task="stack",
        policy="ckpt",
        clock="sim",
        action_hz=5.0,
        servo_hz=500.0,
        lateness=LatenessConfig(),
    )
    title = plot_title(info)
    for part in (
        "run 20250101-120000-sim",
        "episode 3",
        "seed 12",
        "robot piper",
        "task stack",
        "policy ckpt",
    ):
        assert part in title


# -- plots of real runs ------------------------------------------------------------------------


@pytest.mark.slow
def test_every_plot_is_titled_with_the_run(sim_run: Path, sim_plots: list[Plot]) -> None:
    assert set(_by_name(sim_plots)) == set(PLOT_NAMES)
    for plot in sim_plots:
        for part in (
            f"run {sim_run.name}",
            "episode 0",
            f"seed {SEED}",
            "robot widowx",
            "task pick_cube",
            "policy scripted",
        ):
            assert part in plot.title, (plot.path.name, plot.title)
        assert plot.title in plot.texts  # drawn, not only returned
        assert plot.path.stat().st_size > 5_000


@pytest.mark.slow
def test_sim_clock_period_plot_says_no_jitter(sim_plots: list[Plot]) -> None:
    texts = " ".join(_by_name(sim_plots)["period_hist"].texts)
    assert "simulated clock: no jitter" in texts
    assert "no lateness injected" in texts
    assert "wall clock" not in texts and "p99" not in texts


@pytest.mark.slow
def test_joints_plot_has_every_joint_and_the_gripper(sim_plots: list[Plot]) -> None:
    from vote_ctrl.robot import load_robot

    texts = _by_name(sim_plots)["joints"].texts
    for name in load_robot("widowx").joint_names:
        assert f"{name}\n(rad)" in texts
    assert "gripper\n(open fraction)" in texts
    assert any("closest to a limit" in t for t in texts)


@pytest.mark.slow
def test_injected_lateness_is_plotted_under_the_sim_clock(late_run: Path, tmp_path: Path) -> None:
    plots = _by_name(make_plots(late_run, out=tmp_path))
    texts = " ".join(plots["period_hist"].texts)
    assert "simulated clock: no jitter" in texts
    assert "injected lateness" in texts and "constant 300 us" in texts
    # every tick woke exactly 300 us past its deadline
    assert "p50 = 300 us" in texts and "p99.9 = 300 us" in texts


@pytest.mark.slow
def test_wall_clock_percentiles_match_the_episode_summary(wall_run: Path, tmp_path: Path) -> None:
    plots = _by_name(make_plots(wall_run, out=tmp_path))
    texts = plots["period_hist"].texts
    joined = " ".join(texts)
    assert "wall clock" in joined and "simulated clock" not in joined
    assert "log-scaled counts" in joined
    summary = json.loads((wall_run / "episode_000" / "summary.json").read_text())
    for stream in ("action_jitter", "servo_jitter"):
        for key in ("lateness", "period_error"):
            p = summary[stream][key]
            for label, us in (("p50", p["p50_us"]), ("p99", p["p99_us"]), ("p99.9", p["p999_us"])):
                assert f"{label} = {format_us(us)}" in texts, (stream, key, label)


@pytest.mark.slow
def test_cli_report_writes_next_to_the_episode(run_copy: Path) -> None:
    r = run_cli("report", str(run_copy))
    assert r.returncode == 0, r.stderr
    printed = r.stdout.strip().splitlines()
    assert [Path(p).stem for p in printed] == list(PLOT_NAMES)
    ep = run_copy / "episode_000"
    assert _pngs(ep) == sorted(f"{n}.png" for n in PLOT_NAMES)
    assert all(Path(p).parent == ep for p in printed)
    assert not list(ep.glob(".vote-ctrl-report-*"))  # the write probe is removed


@pytest.mark.slow
def test_out_writes_the_pngs_there_and_not_in_the_run_dir(run_copy: Path, tmp_path: Path) -> None:
    out = tmp_path / "plots"  # missing: created (its parent exists)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert report_command(run_copy, episode=0, out=out) == 0
    printed = [Path(p) for p in buf.getvalue().split()]
    assert [p.parent for p in printed] == [out] * len(PLOT_NAMES)
    assert _pngs(out) == sorted(f"{n}.png" for n in PLOT_NAMES)
    assert list(run_copy.rglob("*.png")) == []


# -- bad input: one clear error ----------------------------------------------------------------


def test_missing_run_dir(tmp_path: Path) -> None:
    missing = tmp_path / "runs" / "nope"
    _one_clear_error(run_cli("report", str(missing)), str(missing), "no such run directory")


def test_not_a_run_dir(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    _one_clear_error(run_cli("report", str(empty)), str(empty), "not a vote-ctrl run directory")
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    _one_clear_error(run_cli("report", str(a_file)), str(a_file), "not a directory")


@pytest.mark.slow
def test_an_episode_that_does_not_exist_names_those_that_do(run_copy: Path) -> None:
    line = _one_clear_error(run_cli("report", str(run_copy), "--episode", "4"), str(run_copy))
    assert "no episode 4; episodes recorded: 0" in line
    res = run_cli("report", str(run_copy), "--episode", "-1")  # argparse: usage, then the error
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "--episode: expected a number >= 0" in res.stderr.strip().splitlines()[-1]


def _half(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _garbage(path: Path) -> None:
    path.write_bytes(b"this is not an npz archive\n" * 20)


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])
    path.write_bytes(bytes(data))


def _bare_npy(path: Path) -> None:
    with path.open("wb") as fh:
        np.save(fh, np.zeros(3))


def _drop_start_times(path: Path) -> None:
    with np.load(path) as data:
        kept = {k: data[k] for k in data.files if k != "loop_t_start_s"}
    with path.open("wb") as fh:
        np.savez(fh, **kept)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ticks.npz", "servo.npz"])
@pytest.mark.parametrize(
    "damage",
    [_half, _empty, _garbage, _flip, _bare_npy, _drop_start_times, Path.unlink],
    ids=lambda f: f.__name__.strip("_"),
)
def test_a_damaged_array_record_is_named(
    run_copy: Path, name: str, damage: Callable[[Path], None]
) -> None:
    path = run_copy / "episode_000" / name
    damage(path)
    line = _one_clear_error(run_cli("report", str(run_copy)), str(path))
    if damage is _drop_start_times:
        assert "loop_t_start_s: missing array" in line
    assert _pngs(run_copy / "episode_000") == []  # nothing was rendered


@pytest.mark.slow
@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (lambda s: s + "\n[oops\n", "invalid TOML"),
        (lambda s: s.replace("action_hz = 5.0", 'action_hz = "fast"'), "control.action_hz"),
        (lambda s: s.replace('robot = "widowx"', 'robot = "no_such_robot"'), "run.robot"),
        (lambda s: s.replace('robot = "widowx"', 'robot = ""'), "run.robot"),
        (lambda s: s.replace('clock = "sim"', 'clock = "sundial"'), "run.clock"),
    ],
    ids=["syntax", "bad_value", "unknown_robot", "no_robot", "bad_clock"],
)
def test_a_malformed_config_is_named(
    run_copy: Path, edit: Callable[[str], str], expect: str
) -> None:
    path = run_copy / "config.toml"
    text = path.read_text()
    assert edit(text) != text
    path.write_text(edit(text))
    _one_clear_error(run_cli("report", str(run_copy)), str(path), expect)


@pytest.mark.slow
@pytest.mark.parametrize("where", ["summary.json", "episode_000/summary.json"])
@pytest.mark.parametrize(
    ("content", "expect"),
    [('{"seed": 1,', "invalid JSON"), ("[1, 2]", "expected an object"), ('{"seed": "x"}', "seed")],
    ids=["truncated", "not_an_object", "bad_seed"],
)
def test_a_malformed_summary_is_named(
    run_copy: Path, where: str, content: str, expect: str
) -> None:
    path = run_copy / where
    path.write_text(content)
    _one_clear_error(run_cli("report", str(run_copy)), str(path), expect)


@pytest.mark.slow
def test_a_malformed_chunk_record_is_named(run_copy: Path) -> None:
    path = run_copy / "episode_000" / "chunks.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[1].replace("0.0", "zero", 1), *lines[2:]]) + "\n")
    _one_clear_error(run_cli("report", str(run_copy)), str(path), "line 2", "not a number")


@pytest.mark.slow
def test_a_read_only_run_dir_suggests_out(run_copy: Path) -> None:
    ep = run_copy / "episode_000"
    mode = ep.stat().st_mode
    ep.chmod(0o555)
    try:
        probe = ep / ".probe"
        try:
            probe.write_text("x")
        except PermissionError:
            pass
        else:
            probe.unlink()
            pytest.skip("permissions are not enforced for this user (root)")
        line = _one_clear_error(run_cli("report", str(run_copy)), str(ep), "read-only")
        assert "--out DIR" in line
        assert _pngs(ep) == []
    finally:
        ep.chmod(stat.S_IMODE(mode))


@pytest.mark.slow
def test_an_unwritable_run_dir_is_caught_before_rendering(
    run_copy: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The probe's own failure, as a read-only mount or a non-root user would see it (the
    # chmod test above cannot run as root, for whom permissions are not enforced).
    def refuse(*args: object, **kwargs: object) -> tuple[int, str]:
        raise PermissionError(13, os.strerror(13))

    monkeypatch.setattr(report.tempfile, "mkstemp", refuse)
    ep = run_copy / "episode_000"
    line = _one_clear_error(run_cli("report", str(run_copy)), str(ep), "Permission denied")
    assert "read-only" in line and "--out DIR" in line
    assert _pngs(ep) == []
    with pytest.raises(ReportError, match="cannot write the plots there") as exc:
        report_command(run_copy, out=run_copy.parent / "elsewhere")
    assert exc.value.source == str(run_copy.parent / "elsewhere")
    assert "--out" not in str(exc.value)  # already given


def test_an_out_dir_that_cannot_be_created(tmp_path: Path) -> None:
    # the output is checked after the run directory, so build a minimal valid one
    run = tmp_path / "run"
    (run / "episode_000").mkdir(parents=True)
    (run / "config.toml").write_text('[run]\nrobot = "widowx"\n')
    out = tmp_path / "no" / "such" / "parent"
    with pytest.raises(VoteCtrlError, match="is missing") as exc:
        report_command(run, out=out)
    assert str(out) in str(exc.value)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(ReportError, match="exists and is not a directory") as exc2:
        report_command(run, out=blocker)
    assert exc2.value.source == str(blocker)


@pytest.mark.slow
def test_a_record_at_the_top_of_the_run_dir(run_copy: Path, tmp_path: Path) -> None:
    # `vote-ctrl hw` writes its one episode's arrays at the top of the run directory
    ep = run_copy / "episode_000"
    for name in ("ticks.npz", "servo.npz", "chunks.csv"):
        (ep / name).rename(run_copy / name)
    shutil.rmtree(ep)
    plots = make_plots(run_copy, out=tmp_path)
    assert [p.path.stem for p in plots] == list(PLOT_NAMES)
    assert f"seed {SEED}" in plots[0].title  # from the run summary's per-episode rows
    line = _one_clear_error(run_cli("report", str(run_copy), "--episode", "1"), str(run_copy))
    assert "this run recorded one (0)" in line


def test_the_episode_summary_is_read_back_as_the_typed_row(run_copy: Path) -> None:
    from vote_ctrl.record import EpisodeSummary

    path = run_copy / "episode_000" / "summary.json"
    row = EpisodeSummary.model_validate(json.loads(path.read_text()))
    assert row.seed == SEED and row.steps > 0  # what every command writes
    data = json.loads(path.read_text())
    data["steps"] = "many"
    path.write_text(json.dumps(data))
    _one_clear_error(run_cli("report", str(run_copy)), "episode_000/summary.json", "steps")
