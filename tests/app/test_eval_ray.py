"""``vote-ctrl eval --cluster``: on a local 2-CPU Ray cluster, the table, the per-episode rows
and the run directory of ``--workers 1``; a failing task retried once, then recorded; a
missing ray or a bad address one line, exit 2."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cli_runner import run_cli

from vote_ctrl.app.eval_workers import EvalPlan, EvalSeries
from vote_ctrl.app.summary import Series
from vote_ctrl.config import load_config
from vote_ctrl.runtime.signals import StopRequest

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(
    not HAS_RAY, reason='ray is not installed (pip install "vote-ctrl[ray]"; the dev extra has it)'
)
RUN_FIELDS = {"wall_s", "run_dir"}
EVAL = (
    *("eval", "--robot", "widowx", "--policy", "scripted", "--ensembles", "none,vote"),
    *("--episodes", "3", "--seed", "100", "--noise", "gaussian:0.012", "--json", "--quiet"),
)


@pytest.fixture(scope="module")
def cluster() -> Iterator[None]:
    """One local 2-CPU cluster for the module (``--cluster auto`` finds it connected)."""
    import ray

    env = {k: os.environ[k] for k in ("MUJOCO_GL",) if k in os.environ}
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": env} if env else None,
    )
    try:
        yield
    finally:
        ray.shutdown()


def _eval(cwd: Path, *extra: str) -> tuple[dict[str, Any], Path, str]:
    res = run_cli(*EVAL, *extra, cwd=cwd)
    assert res.returncode == 0, res.stderr
    table: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    return table, cwd / table["run_dir"], res.stderr


@needs_ray
@pytest.mark.slow
def test_a_local_cluster_gives_the_table_of_one_worker(tmp_path: Path, cluster: None) -> None:
    one, one_dir, _ = _eval(tmp_path, "--workers", "1")
    ray, ray_dir, err = _eval(tmp_path, "--cluster", "auto")
    assert {k: v for k, v in one.items() if k not in RUN_FIELDS} == {
        k: v for k, v in ray.items() if k not in RUN_FIELDS
    }
    assert one["failed_jobs"] == [] and one["stopped_by"] == "completed"
    assert (one_dir / "table.md").read_text() == (ray_dir / "table.md").read_text()
    assert sorted(str(p.relative_to(one_dir)) for p in one_dir.rglob("*")) == sorted(
        str(p.relative_to(ray_dir)) for p in ray_dir.rglob("*")
    )
    kept = 0
    for series in ("scripted_expert-none", "scripted_expert-vote"):
        a, b = (json.loads((d / series / "summary.json").read_text()) for d in (one_dir, ray_dir))
        assert a == b  # the per-episode rows, in seed order
        for ep in (one_dir / series).glob("episode_*"):  # a failed episode's record came back
            x, y = (
                json.loads((d / series / ep.name / "summary.json").read_text())
                for d in (one_dir, ray_dir)
            )
            assert {k: v for k, v in x.items() if k not in {"cpus", "inference"}} == {
                k: v for k, v in y.items() if k not in {"cpus", "inference"}
            }
            kept += 1
    assert kept > 0, "no episode failed: no record was gathered from a task"
    assert "Traceback" not in err


@needs_ray
@pytest.mark.slow
def test_a_failing_task_is_retried_once_then_recorded(tmp_path: Path, cluster: None) -> None:
    from vote_ctrl.app.eval_ray import TaskResult, episode_task, run_ray

    resolved = load_config(robot="widowx", task="pick_cube", overrides=["policy.name=scripted"])
    plan = EvalPlan([resolved], [EvalSeries(0, resolved.config, tmp_path / "series")], [100, 101])
    marks = tmp_path / "attempts"
    marks.mkdir()

    def flaky(plan: EvalPlan, job: int, token: str) -> TaskResult:
        """Job 0 fails its first attempt only, job 1 every attempt."""
        attempts = marks / f"job{job}"
        n = len(attempts.read_text().splitlines()) if attempts.exists() else 0
        with attempts.open("a") as fh:
            fh.write("attempt\n")
        if job == 1 or n == 0:
            raise RuntimeError(f"injected failure of job {job}")
        return episode_task(plan, job, token)

    got: list[tuple[int, Series, list[dict[str, Any]]]] = []

    def on_series(k: int, series: Series, failed: list[dict[str, Any]] | None = None) -> None:
        got.append((k, series, failed or []))

    run_ray(plan, address="auto", stop=StopRequest(), on_series=on_series, quiet=True, task=flaky)
    assert (marks / "job0").read_text().count("attempt") == 2  # failed, retried, ran
    assert (marks / "job1").read_text().count("attempt") == 2  # failed, retried once, recorded
    ((k, series, failed),) = got
    assert k == 0 and [r["seed"] for r in series.rows] == [100]
    assert [f["seed"] for f in failed] == [101]
    assert "injected failure of job 1" in failed[0]["error"]
    assert "\n" not in failed[0]["error"]


def test_a_missing_ray_is_one_line_naming_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    res = run_cli(*EVAL, "--cluster", "auto", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and 'pip install "vote-ctrl[ray]"' in lines[0], res.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    ("extra", "said"),
    [
        (("--cluster", "here"), "--cluster here: expected auto or ray://HOST:PORT"),
        (("--cluster", "auto", "--workers", "2"), "--workers 2: not with --cluster"),
    ],
)
def test_a_bad_cluster_is_one_line_exit_2(
    tmp_path: Path, extra: tuple[str, ...], said: str
) -> None:
    res = run_cli(*EVAL, *extra, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and said in lines[0], res.stderr
