"""``vote-ctrl eval --cluster auto|ray://HOST:PORT``: the eval's jobs as Ray tasks.

The same jobs as ``--workers`` (:class:`~vote_ctrl.app.eval_workers.EvalPlan`: one per
episode, series after series, seeds in order), each a Ray task (one CPU) running vote-ctrl's
own episode function (:func:`~vote_ctrl.app.eval_workers.run_job`) under the run's resolved
configuration. A Ray worker process keeps the policy it last set up (its setup and started
inference) for the next task of the same policy.

Records: a task writes a failed episode into a temporary folder of its own and returns its
files as bytes with its summary row and chunk latencies; the driver writes them into its run
directory, ``<series>/episode_NNN``, exactly where a sequential run puts them. That works on
any cluster (no shared file system is assumed) and costs only the failed episodes' records.

A task that raises, or whose worker dies, is retried once by Ray (``max_retries=1``,
``retry_exceptions=True``); a second failure is recorded as a failed job (its series'
``summary.json`` and the table's ``failed_jobs``, and the exit status is 1), never dropped.

``auto`` is ``ray.init()``: the cluster at ``RAY_ADDRESS`` when set, else a local one with
``VOTE_CTRL_RAY_NUM_CPUS`` CPUs (default: all). Ray is imported only here, when ``--cluster``
is given; it is the ``ray`` extra (``pip install "vote-ctrl[ray]"``).
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import sys
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vote_ctrl.app.eval_workers import EpisodeResult, EvalPlan, Gather, policy_setup, run_job
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.progress import TextProgressBar
from vote_ctrl.runtime.signals import StopRequest

RAY_HINT = 'pip install "vote-ctrl[ray]"'
CPUS_ENV = "VOTE_CTRL_RAY_NUM_CPUS"
"""The CPUs of a local cluster that ``--cluster auto`` starts (default: all)."""
_PASSED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "VOTE_CTRL_DATA")
"""The driver's environment a task needs as well (rendering, the data folders)."""

TaskResult = tuple[EpisodeResult, dict[str, bytes]]
"""A task's return: its result and its failed episode's files (path under the series' run
directory -> bytes; empty when it succeeded)."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise VoteCtrlError(f"--cluster: ray is not installed; {RAY_HINT}") from None
    return ray


def check_cluster(address: str, workers: int) -> None:
    """Refuse a bad ``--cluster`` value, ``--workers`` with it, or a missing ray."""
    if address != "auto" and not (address.startswith("ray://") and len(address) > 6):
        raise VoteCtrlError(f"--cluster {address}: expected auto or ray://HOST:PORT")
    if workers != 1:
        raise VoteCtrlError(
            f"--workers {workers}: not with --cluster (the cluster's CPUs run the episodes)"
        )
    _import_ray()


# -- in a Ray worker ---------------------------------------------------------------------------

_held: dict[str, Any] = {"key": None, "stack": None, "policy": None}


def _close_held() -> None:
    stack = _held["stack"]
    _held.update(key=None, stack=None, policy=None)
    if stack is not None:
        stack.close()


def _policy(plan: EvalPlan, policy: int, token: str) -> tuple[Any, Any]:
    """This process's setup and inference of ``policy`` of the run ``token`` (kept)."""
    key = (token, policy)
    if _held["key"] != key:
        if _held["stack"] is None:
            atexit.register(_close_held)
        _close_held()
        stack = contextlib.ExitStack()
        _held.update(stack=stack, policy=stack.enter_context(policy_setup(plan, policy, print)))
        _held["key"] = key
    s, inference = _held["policy"]
    return s, inference


def episode_task(plan: EvalPlan, job: int, token: str) -> TaskResult:
    """Ray task: job ``job`` of ``plan`` (``token``: the run, whose policies are kept)."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
    s, inference = _policy(plan, plan.series[job // len(plan.seeds)].policy, token)
    with tempfile.TemporaryDirectory(prefix="vote-ctrl-job-") as tmp:
        result = run_job(plan, job, s, inference, run_dir=Path(tmp))
        files = {
            str(f.relative_to(tmp)): f.read_bytes() for f in Path(tmp).rglob("*") if f.is_file()
        }
    return result, files


# -- the driver --------------------------------------------------------------------------------


def _init(ray: Any, address: str) -> bool:
    """Connect to (or start) the cluster unless connected; True when this call did."""
    if ray.is_initialized():
        return False
    env = {k: os.environ[k] for k in _PASSED_ENV if k in os.environ}
    kwargs: dict[str, Any] = {
        "include_dashboard": False,
        "logging_level": logging.ERROR,
        "log_to_driver": False,
        "runtime_env": {"env_vars": env} if env else None,
    }
    local = address == "auto" and not os.environ.get("RAY_ADDRESS")
    if local and os.environ.get(CPUS_ENV):
        try:
            kwargs["num_cpus"] = int(os.environ[CPUS_ENV])
        except ValueError:
            raise VoteCtrlError(
                f"{CPUS_ENV}={os.environ[CPUS_ENV]}: expected a whole number of CPUs"
            ) from None
    try:
        ray.init(address=None if address == "auto" else address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise VoteCtrlError(f"--cluster {address}: could not connect: {first}") from None
    return True


def _why(exc: BaseException) -> str:
    """One line for a failed task: the task's own exception when Ray has it."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {cause}".splitlines()[0]
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"


def _write_files(run_dir: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        path = run_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


def run_ray(
    plan: EvalPlan,
    *,
    address: str,
    stop: StopRequest,
    on_series: Callable[..., None],
    label: str = "eval, ray",
    quiet: bool = False,
    task: Callable[[EvalPlan, int, str], TaskResult] = episode_task,
) -> None:
    """Run ``plan``'s jobs as Ray tasks on the cluster ``address`` (``auto`` or
    ``ray://HOST:PORT``; an already connected ``ray`` is used as it is). ``on_series`` gets
    each series in order, as from :func:`~vote_ctrl.app.eval_workers.run_parallel`, with its
    failed jobs when there are (:class:`~vote_ctrl.app.eval_workers.Gather`). ``task``: the
    function each task runs (tests swap it)."""
    ray = _import_ray()
    started = _init(ray, address)
    gather = Gather(plan, on_series)
    bar = TextProgressBar(plan.jobs, label=label, stream=sys.stderr, line_interval_s=0.0)
    try:
        remote = ray.remote(num_cpus=1, max_retries=1, retry_exceptions=True)(task)
        plan_ref = ray.put(plan)
        token = uuid.uuid4().hex
        jobs = {remote.remote(plan_ref, j, token): j for j in range(plan.jobs)}
        pending = list(jobs)
        while pending:
            if stop.requested:  # no further job; what finished is kept
                for ref in pending:
                    ray.cancel(ref, force=True)
                break
            ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for ref in ready:
                j = jobs[ref]
                try:
                    result, files = ray.get(ref)
                except ray.exceptions.TaskCancelledError:
                    continue
                except ray.exceptions.RayError as exc:  # failed twice (Ray retried it once)
                    gather.add_failed(j, _why(exc))
                else:
                    _write_files(plan.series[j // len(plan.seeds)].run_dir, files)
                    gather.add(j, result.row, result.latencies_s, result.rested)
                if not quiet:
                    bar.update(gather.done, success=gather.successes)
    finally:
        if not quiet:
            bar.close()
        if started:
            ray.shutdown()
    gather.flush_rest()


__all__ = ["CPUS_ENV", "RAY_HINT", "TaskResult", "check_cluster", "episode_task", "run_ray"]
