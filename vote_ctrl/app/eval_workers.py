"""``vote-ctrl eval --workers N``: the eval's episodes as independent jobs on N local processes.

The parent plans every series of the eval (one per policy x cell x ensemble:
:class:`EvalSeries`, the episode configuration that runs and where its kept episodes go) and
numbers one job per episode, series after series, seeds in order. Each worker process
(spawned: MuJoCo/GL state must not be forked) takes the next job number from a shared counter,
builds a policy's setup and inference once (:func:`~vote_ctrl.app.sim.setup`,
:func:`~vote_ctrl.app.policy.policy_inference`, as the sequential path does per policy), runs
the episode as :func:`~vote_ctrl.app.sim.run_episodes` does, writes it when it failed (as
``episode_NNN``, NNN its seed's place in the series, the name the sequential run gives it) and
reports its summary row and chunk latencies. The parent gathers the rows in seed order: each
series' :class:`~vote_ctrl.app.summary.Series` is what the sequential run returns, handed on
in series order as soon as the series and those before it are complete.

Worker ``i`` runs on CPU ``i`` (mod their number) with its policy worker (the control loop and
the policy take turns on the simulated clock), with one torch thread.

Signals: the workers leave the terminal's process group (a Ctrl-C reaches the parent only);
the parent forwards each signal it gets to every worker and hands out no further job; a worker
ends the episode it runs (recorded as interrupted, as in a sequential run) and exits. What
finished is kept.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing as mp
import os
import queue
import signal
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.app.summary import Series
from vote_ctrl.config import Config, ResolvedConfig
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.progress import TextProgressBar
from vote_ctrl.runtime.cpus import available_cpus
from vote_ctrl.runtime.signals import HANDLED, StopRequest


@dataclass(frozen=True)
class EvalSeries:
    """One series of the eval: ``seeds`` of ``policy`` under ``config``."""

    policy: int
    """Index into :attr:`EvalPlan.policies`."""
    config: Config
    """The configuration every episode of the series runs under."""
    run_dir: Path
    """Where its failed (and interrupted) episodes are written, ``episode_NNN``."""


@dataclass(frozen=True)
class EvalPlan:
    """Everything a worker needs (picklable): job ``j`` is episode ``j % len(seeds)`` of
    series ``j // len(seeds)``."""

    policies: list[ResolvedConfig]
    """Per policy, the configuration :func:`~vote_ctrl.app.sim.setup` builds it from."""
    series: list[EvalSeries]
    seeds: list[int]

    @property
    def jobs(self) -> int:
        return len(self.series) * len(self.seeds)


# -- the worker process ------------------------------------------------------------------------


def _take(counter: Any, total: int) -> int | None:
    """The next job number, or None when every job is handed out."""
    with counter.get_lock():
        j = int(counter.value)
        if j >= total:
            return None
        counter.value = j + 1
        return j


def _one_cpu(index: int) -> None:
    """Keep worker ``index`` on one CPU (``index`` mod their number): its control loop and
    its policy worker (which inherits it) take turns on the simulated clock, and two workers
    never share a CPU while there are enough. Rendering stays on the calling thread, as in a
    pinned policy worker of a sequential run."""
    if hasattr(os, "sched_setaffinity"):
        cpus = available_cpus()
        os.sched_setaffinity(0, [cpus[index % len(cpus)]])
        os.environ["LP_NUM_THREADS"] = "0"


@contextlib.contextmanager
def policy_setup(
    plan: EvalPlan, policy: int, note: Callable[[str], None]
) -> Iterator[tuple[Any, Any]]:
    """The setup and the started inference of ``policy`` in this process. The setup's
    warnings are the parent's (it printed them); the inference's go to ``note``."""
    from vote_ctrl.app.policy import policy_inference
    from vote_ctrl.app.sim import setup

    with contextlib.redirect_stderr(io.StringIO()):
        s = setup(plan.policies[policy])
    said = io.StringIO()
    with contextlib.ExitStack() as held:
        with contextlib.redirect_stderr(said):
            inference = held.enter_context(policy_inference(s.config, s.host))
        if said.getvalue():
            note(said.getvalue())
        yield s, inference


@dataclass(frozen=True)
class EpisodeResult:
    """What one job reports: its summary row, chunk latencies (s), whether the arm was
    brought to rest, and why it was interrupted ("" when it was not)."""

    job: int
    row: dict[str, Any]
    latencies_s: np.ndarray
    rested: bool
    interrupted: str


def run_job(
    plan: EvalPlan,
    job: int,
    s: Any,
    inference: Any,
    *,
    stop: StopRequest | None = None,
    run_dir: Path | None = None,
) -> EpisodeResult:
    """Episode ``job`` of ``plan`` on the setup ``s`` (of its series' policy) and its
    ``inference``, as :func:`~vote_ctrl.app.sim.run_episodes` runs it; written when it failed
    as ``episode_NNN`` under ``run_dir`` (default: its series' run directory)."""
    from vote_ctrl.record import chunk_latencies_s
    from vote_ctrl.sim.session import run_episode

    series = plan.series[job // len(plan.seeds)]
    i = job % len(plan.seeds)
    ep = run_episode(series.config, s.robot, s.scene, s.task, inference, plan.seeds[i], stop=stop)
    if not ep.success:  # the failures are kept (and an interrupted one)
        ep.write(run_dir or series.run_dir, i, series.config)
    how = "brought to rest" if ep.rested else "e-stopped"
    note = f"{ep.run.loop.stopped_by}: the arm was {how}" if ep.run.loop.interrupted else ""
    return EpisodeResult(job, ep.summary(), chunk_latencies_s(ep.run.chunks), ep.rested, note)


def _work(plan: EvalPlan, counter: Any, report: Any, index: int, stop: StopRequest) -> None:
    def note(text: str) -> None:
        report.put(("note", index, text))

    with contextlib.ExitStack() as held:
        current = -1
        s = inference = None
        while not stop.requested:
            j = _take(counter, plan.jobs)
            if j is None:
                break
            series = plan.series[j // len(plan.seeds)]
            if series.policy != current:
                held.close()
                s, inference = held.enter_context(policy_setup(plan, series.policy, note))
                current = series.policy
                if stop.requested:  # a signal while the policy started: the job is not run
                    break
            assert s is not None and inference is not None
            r = run_job(plan, j, s, inference, stop=stop)
            report.put(("episode", index, j, r.row, r.latencies_s, r.rested, r.interrupted))
            if r.interrupted:
                break


def _worker(plan: EvalPlan, counter: Any, report: Any, index: int) -> None:
    """Worker process ``index``: run jobs until none is left or a signal came; reports
    ``("episode", index, job, row, latencies_s, rested, interrupted_note)`` per episode, then
    ``("done", index)`` or ``("error", index, is_vote_ctrl_error, message)``."""
    os.setpgrp()
    os.environ["OMP_NUM_THREADS"] = "1"  # its policy worker's torch too
    try:
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(1)
        _one_cpu(index)
        from vote_ctrl.runtime.signals import stop_signals

        with stop_signals() as stop:
            # blocked since the parent started it: one that came meanwhile is handled now
            signal.pthread_sigmask(signal.SIG_UNBLOCK, HANDLED)
            _work(plan, counter, report, index, stop)
        report.put(("done", index))
    except BaseException as exc:  # reported to the parent, which raises
        report.put(("error", index, isinstance(exc, VoteCtrlError), f"{exc}"))


# -- the parent --------------------------------------------------------------------------------


class Gather:
    """The rows reported so far, handed on per series in series order: ``on_series(k,
    series)``, or ``on_series(k, series, failed)`` when jobs of it failed (``failed``: their
    ``{"seed", "error"}``)."""

    def __init__(self, plan: EvalPlan, on_series: Callable[..., None]) -> None:
        self.plan = plan
        self.on_series = on_series
        n = len(plan.seeds)
        self.rows: list[list[tuple[dict[str, Any], np.ndarray, bool] | str | None]] = [
            [None] * n for _ in plan.series
        ]
        self.next = 0
        self.done = 0
        self.successes = 0

    def add(self, job: int, row: dict[str, Any], latencies_s: np.ndarray, rested: bool) -> None:
        n = len(self.plan.seeds)
        self.rows[job // n][job % n] = (row, latencies_s, rested)
        self.done += 1
        self.successes += bool(row["success"]) and not row["interrupted"]
        self._flush_ready()

    def add_failed(self, job: int, error: str) -> None:
        """Job ``job`` failed (after its retry): recorded, not counted."""
        n = len(self.plan.seeds)
        self.rows[job // n][job % n] = error
        self.done += 1
        self._flush_ready()

    def _flush_ready(self) -> None:
        while self.next < len(self.plan.series) and all(
            r is not None for r in self.rows[self.next]
        ):
            self.flush_next()

    def flush_next(self) -> None:
        """Hand on the next series (what of it ran; nothing when none of it did)."""
        got = [r for r in self.rows[self.next] if r is not None and not isinstance(r, str)]
        failed = [
            {"seed": self.plan.seeds[i], "error": r}
            for i, r in enumerate(self.rows[self.next])
            if isinstance(r, str)
        ]
        if got or failed:
            series = Series()
            for row, lat, rested in got:
                series.rows.append(row)
                series.latencies_s.append(lat)
                series.rested = rested
            if failed:
                self.on_series(self.next, series, failed)
            else:
                self.on_series(self.next, series)
        self.next += 1

    def flush_rest(self) -> None:
        while self.next < len(self.plan.series):
            self.flush_next()


def _signal_all(procs: list[Any], signum: int) -> None:
    for p in procs:
        if p.is_alive() and p.pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signum)


def run_parallel(
    plan: EvalPlan,
    *,
    workers: int,
    stop: StopRequest,
    on_series: Callable[[int, Series], None],
    label: str = "eval",
    quiet: bool = False,
) -> None:
    """Run ``plan``'s jobs on ``workers`` processes; ``on_series(k, series)`` gets each series
    that ran (in full, or its finished episodes after a stop), in series order. One progress
    bar on stderr counts the episodes of every worker.

    Raises:
        VoteCtrlError: a worker failed (the others are stopped first; the series handed on
            and the episodes written stay).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    n = min(workers, plan.jobs)
    ctx = mp.get_context("spawn")  # MuJoCo/GL state must not be forked
    counter = ctx.Value("i", 0)
    report = ctx.Queue()
    procs = [
        ctx.Process(target=_worker, args=(plan, counter, report, i), daemon=True) for i in range(n)
    ]
    # Started with the stop signals blocked (they inherit it): a Ctrl-C to the terminal's
    # group before a worker has left it waits for its handlers, rather than being a
    # KeyboardInterrupt in its start-up; the parent's own wait until its mask is back.
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, HANDLED)
    try:
        for p in procs:
            p.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    gather = Gather(plan, on_series)
    bar = TextProgressBar(plan.jobs, label=label, stream=sys.stderr, line_interval_s=0.0)
    notes: set[str] = set()
    errors: list[tuple[bool, str]] = []
    forwarded: list[int] = []
    finished: set[int] = set()
    try:
        while len(finished) < n:
            asked = [s for s in (stop.signum, _second(stop)) if s is not None]
            if len(asked) > len(forwarded) or (errors and not forwarded):
                with counter.get_lock():
                    counter.value = plan.jobs  # no further job
                for signum in asked[len(forwarded) :] or [signal.SIGTERM]:
                    _signal_all(procs, signum)
                    forwarded.append(signum)
            try:
                msg = report.get(timeout=0.5)
            except queue.Empty:
                for i, p in enumerate(procs):
                    # killed (what it said is all read; a clean exit's "done" is on its way)
                    if i not in finished and not p.is_alive() and p.exitcode != 0:
                        finished.add(i)
                        if not stop.requested:  # else: a signal ended it before its handlers
                            errors.append((False, f"worker {i} exited with code {p.exitcode}"))
                continue
            kind, i = msg[0], msg[1]
            if kind == "episode":
                _, _, job, row, lat, rested, interrupted = msg
                gather.add(job, row, lat, rested)
                if not quiet:
                    bar.update(gather.done, success=gather.successes)
                if interrupted and interrupted not in notes:
                    notes.add(interrupted)
                    print(f"\n{interrupted}; the episodes so far are recorded", file=sys.stderr)
            elif kind == "note":
                for line in msg[2].splitlines():
                    if line not in notes:
                        notes.add(line)
                        print(line, file=sys.stderr)
            elif kind == "done":
                finished.add(i)
            elif kind == "error":
                finished.add(i)
                errors.append((msg[2], msg[3] if msg[2] else f"worker {i}: {msg[3]}"))
    finally:
        if len(finished) < n:  # an error in this process: the workers go too
            _signal_all(procs, signal.SIGTERM)
        for p in procs:
            p.join(timeout=60.0)
        for p in procs:
            if p.is_alive():
                p.kill()
                p.join()
        report.close()
        if not quiet:
            bar.close()
    if errors:
        raise VoteCtrlError("; ".join(sorted({m for _, m in errors})))
    gather.flush_rest()


def _second(stop: StopRequest) -> int | None:
    """The number of the second signal the parent got, if any."""
    return int(signal.Signals[stop.second]) if stop.second else None


__all__ = ["EpisodeResult", "EvalPlan", "EvalSeries", "policy_setup", "run_job", "run_parallel"]
