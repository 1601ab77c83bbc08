"""``vote-ctrl eval``: the ensemble comparison harness (the shape of the paper's ablation table).

Every ensemble (and every policy, when several are given) runs the SAME seeds, so the
differences in success come from the ensembles alone. The table is printed and saved as
Markdown and JSON: rows are policies, columns ensembles, cells success % over the episodes.

A sweep (``--latency-ms`` with several values, ``--execution sync,async``; see
:mod:`vote_ctrl.app.sweep`) runs every ensemble in every (latency, execution) cell on the same
seeds; the table's rows are then ``policy @ latency execution``, and the sweep's Markdown table
and PNG plot show success (Wilson 95 %) and steps to success against latency.

Every series is planned first (:class:`_Planned`); ``--workers 1`` runs them in this process,
``--workers N`` runs their episodes as jobs on N processes (:mod:`vote_ctrl.app.eval_workers`)
and records what comes back exactly as the sequential run does, series by series in order.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vote_ctrl.app.eval_workers import EvalPlan, EvalSeries, run_parallel
from vote_ctrl.app.policy import policy_inference
from vote_ctrl.app.sim import SimSetup, run_episodes, setup
from vote_ctrl.app.summary import Series, never_ready, summarize
from vote_ctrl.app.sweep import (
    SWEEP_PLOT,
    SWEEP_TABLE,
    LatencySpec,
    sweep_markdown,
    sweep_plot,
    wilson_interval,
)
from vote_ctrl.config import Config, ResolvedConfig
from vote_ctrl.ensemble import ENSEMBLES
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.paths import check_output_dir
from vote_ctrl.policy.remote.client import is_remote
from vote_ctrl.runlog import RunLog
from vote_ctrl.runtime.signals import StopRequest, stop_signals
from vote_ctrl.schema import SchemaError


def parse_noise(text: str | None) -> dict[str, float]:
    """``--noise`` -> ``[sim]`` noise keys.

    ``none``; ``gaussian[:SIGMA_M]`` (translation sigma, rotation sigma 5x that in rad/m);
    ``wrong_mode[:P]``; ``mixed[:SIGMA_M:P]``.
    """
    if text is None or text == "none":
        return {}
    name, *params = text.split(":")
    try:
        values = [float(p) for p in params]
    except ValueError:
        raise VoteCtrlError(f"--noise {text!r}: parameters must be numbers") from None
    if name == "gaussian" and len(values) <= 1:
        sigma = values[0] if values else 0.004
        return {"noise_translation_m": sigma, "noise_rotation_rad": 5.0 * sigma}
    if name == "wrong_mode" and len(values) <= 1:
        return {"wrong_mode_prob": values[0] if values else 0.15}
    if name == "mixed" and len(values) in (0, 2):
        sigma, p = values if values else (0.004, 0.15)
        return {
            "noise_translation_m": sigma,
            "noise_rotation_rad": 5.0 * sigma,
            "wrong_mode_prob": p,
        }
    raise VoteCtrlError(
        f"--noise {text!r}: expected none, gaussian[:SIGMA_M], wrong_mode[:P] or mixed[:SIGMA_M:P]"
    )


def _ensemble_settings(spec: str) -> dict[str, Any] | None:
    """An ``--ensembles`` entry -> ``[ensemble]`` keys (None if unknown).

    ``vote``, ``temporal``, ... use the configured settings; modifiers after ``:`` pin one:
    ``paper`` / ``upstream`` (vote's tie rule), ``7d`` (cosine over all 7 dims) or ``6d``
    (translation and rotation only), e.g. ``vote:6d``, ``vote:paper:7d``, ``adaptive:6d``;
    ``fresh:wN`` (its window, steps) and ``fresh:voted`` / ``fresh:majority`` /
    ``fresh:newest`` (its gripper); ``6d`` / ``7d`` apply to ``fresh`` as to ``vote``.
    """
    kind, *mods = spec.split(":")
    if kind not in ENSEMBLES:
        return None
    out: dict[str, Any] = {"kind": kind}
    for mod in mods:
        if mod in ("paper", "upstream") and kind == "vote":
            out["tie"] = mod
        elif mod in ("6d", "7d") and kind in ("vote", "adaptive", "fresh"):
            out["dims"] = list(range(6 if mod == "6d" else 7))
        elif mod in ("voted", "newest", "majority") and kind == "fresh":
            out["fresh_gripper"] = mod
        elif kind == "fresh" and mod[:1] == "w" and mod[1:].isdigit():
            out["fresh_window"] = int(mod[1:])
        else:
            return None
    return out


def _with(config: Config, **sections: dict[str, Any]) -> Config:
    return dataclasses.replace(
        config,
        **{
            name: dataclasses.replace(getattr(config, name), **values)
            for name, values in sections.items()
        },
    )


def markdown_table(table: dict[str, Any]) -> str:
    ens = table["ensembles"]
    lines = [
        "| policy | " + " | ".join(ens) + " |",
        "|---|" + "---|" * len(ens),
    ]
    partial = False
    for row in table["rows"]:
        cells = []
        for e in ens:
            if e not in row["success"]:
                cells.append("-")
                partial = True
                continue
            n = row.get("episodes", {}).get(e, table["episodes"])
            partial = partial or n != table["episodes"]
            cells.append(
                f"{row['success'][e] * 100:.1f}" + ("" if n == table["episodes"] else f" ({n} ep.)")
            )
        lines.append(f"| {row['policy']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"Success % over {table['episodes']} episodes per cell (seeds "
        f"{table['seeds'][0]}..{table['seeds'][-1]}, the same for every cell); task "
        f"{table['task']}, noise {table['noise']}, latency {table['latency']}."
    )
    failed = table.get("failed_jobs") or []
    if failed:
        lines.append(
            f"{len(failed)} episode job(s) failed twice (retried once) and are not counted: "
            + "; ".join(_failed_line(f) for f in failed)
            + "."
        )
    if table.get("stopped_by", "completed") != "completed" or (partial and not failed):
        lines.append(
            f"Stopped by {table.get('stopped_by')}: '-' cells did not run; a cell "
            "marked (n ep.) ran n episodes to their end (the interrupted one is not "
            "counted)."
        )
    return "\n".join(lines)


@dataclass(frozen=True)
class EvalOptions:
    """What ``vote-ctrl eval`` was asked for besides the configuration."""

    ensembles: list[str]
    """``--ensembles`` entries (a name from the registry, with optional :modifiers)."""
    episodes: int = 20
    noise: str | None = None
    out: Path | None = None
    json: bool = False
    quiet: bool = False
    latencies: list[LatencySpec] | None = None
    """Latency cells (None: the configuration's latency, one cell)."""
    executions: list[str] | None = None
    """Execution cells (None: the configuration's ``execution.mode``)."""
    workers: int = 1
    """Worker processes running the episodes (1: all in this process; see
    :mod:`vote_ctrl.app.eval_workers`)."""
    cluster: str | None = None
    """``auto`` or ``ray://HOST:PORT``: the episodes as Ray tasks (see
    :mod:`vote_ctrl.app.eval_ray`)."""
    seeds: list[int] | None = None
    """The episodes' seeds (None: ``episodes`` seeds from ``run.seed`` on)."""
    run_dir: Path | None = None
    """Write the run here (a sweep's cell) instead of a new directory under ``run.runs_dir``."""
    show_table: bool = True
    """Print the table at the end (a sweep prints its own)."""


def _latency_label(config: Config) -> str:
    lat = config.latency
    if lat.model == "constant":
        return f"{lat.constant_s * 1e3:g} ms"
    if lat.model == "lognormal":
        return f"{lat.median_s * 1e3:g} ms (lognormal, sigma {lat.sigma:g})"
    return lat.model


def _latency_ms(config: Config) -> float:
    lat = config.latency
    return {"constant": lat.constant_s, "lognormal": lat.median_s, "normal": lat.mean_s}.get(
        lat.model, math.nan
    ) * 1e3


@dataclass
class _Planned:
    """One series of the eval as planned: its row, labels and the configuration it runs."""

    policy: int
    label: str
    row: dict[str, Any]
    ens: str
    ccfg: Config
    """The cell's configuration (latency, execution); ``config`` adds the ensemble."""
    config: Config
    sub: Path


def _run_sequential(
    planned: list[_Planned],
    setups: list[SimSetup],
    seeds: list[int],
    *,
    stop: StopRequest,
    quiet: bool,
    finish: Callable[[int, Series], None],
) -> None:
    """Every series in this process, one policy's inference at a time."""
    for _, group in itertools.groupby(enumerate(planned), key=lambda kp: kp[1].policy):
        if stop.requested:
            break
        items = list(group)
        s = setups[items[0][1].policy]
        with policy_inference(s.config, s.host) as inference:
            for k, p in items:
                if stop.requested:
                    break
                s.config = p.config
                p.sub.mkdir(parents=True, exist_ok=True)
                series = run_episodes(
                    s,
                    seeds,
                    inference,
                    run_dir=p.sub,
                    # the failures are kept (and an interrupted one)
                    keep=lambda ep: not ep.success,
                    stop=stop,
                    label=f"{p.row['policy']} {p.ens}",
                    quiet=quiet,
                )
                finish(k, series)


def eval_command(resolved: ResolvedConfig, args: EvalOptions) -> int:
    ensembles = list(args.ensembles)
    settings = {e: _ensemble_settings(e) for e in ensembles}
    bad = [e for e, keys in settings.items() if keys is None]
    if bad or not ensembles:
        raise VoteCtrlError(
            f"--ensembles: unknown {bad}; choose from {', '.join(ENSEMBLES)} "
            "(vote:paper / vote:upstream pick the tie rule)"
        )
    if args.workers < 1:
        raise VoteCtrlError(f"--workers {args.workers}: expected 1 or more worker processes")
    if args.cluster is not None:
        from vote_ctrl.app.eval_ray import check_cluster

        check_cluster(args.cluster, args.workers)
    noise = parse_noise(args.noise)
    if args.out is not None:
        check_output_dir(args.out, "eval --out", may_exist=True)
    policies = [p.strip() for p in (resolved.config.policy.name).split(",") if p.strip()]
    try:
        base = _with(resolved.config, sim=noise) if noise else resolved.config
    except SchemaError as exc:
        raise VoteCtrlError(f"--noise {args.noise}: {exc.problem} ({exc.key})") from None
    log = RunLog(args.run_dir) if args.run_dir else RunLog.create(base.run.runs_dir, "eval")
    log.write_config(dataclasses.replace(resolved, config=base))
    with log.failed_on_error():
        seeds = (
            list(args.seeds)
            if args.seeds is not None
            else [base.run.seed + i for i in range(args.episodes)]
        )
        out = sys.stderr if args.json else sys.stdout
        t0 = time.perf_counter()
        task_name = ""
        stop = StopRequest()
        lats: list[LatencySpec | None] = [*args.latencies] if args.latencies else [None]
        exes: list[str | None] = [*args.executions] if args.executions else [None]
        cells = [(lat, exe) for lat in lats for exe in exes]
        sweep = len(cells) > 1
        sweep_cells: list[dict[str, Any]] = []
        all_rows: list[dict[str, Any]] = []
        planned: list[_Planned] = []
        setups: list[SimSetup] = []
        sources: list[ResolvedConfig] = []
        failed_jobs: list[dict[str, Any]] = []
        unusable: list[str] = []  # series whose policy never took the arm

        def finish(k: int, series: Series, failed: list[dict[str, Any]] | None = None) -> None:
            """Record series ``k`` (its summary.json, its cell of the row and of the sweep);
            ``failed``: its jobs that failed twice (a Ray run), recorded, not counted."""
            p = planned[k]
            ens, row = p.ens, p.row
            sm = summarize(series)
            extra = {"failed_jobs": failed} if failed else {}
            failed_jobs.extend({"series": p.sub.name} | f for f in failed or [])
            RunLog(p.sub).write_json("summary", sm | extra | {"per_episode": series.rows})
            row["success"][ens] = sm["success_rate"]
            row["episodes"][ens] = sm["episodes"]
            row["steps_to_success"][ens] = sm["steps_to_success_mean"]
            row["stale_dropped"][ens] = sm["stale_dropped"]
            row["safety_interventions"][ens] = sm["safety_interventions"]
            why = never_ready(series.rows)
            if why is not None:
                unusable.append(f"{p.label} ({ens}): {why}")
            k_ok = round(sm["success_rate"] * sm["episodes"])
            sweep_cells.append(
                {
                    "policy": p.label,
                    "latency": _latency_label(p.ccfg),
                    "latency_ms": _latency_ms(p.ccfg),
                    "execution": p.ccfg.execution.mode,
                    "ensemble": ens,
                    "episodes": sm["episodes"],
                    "successes": k_ok,
                    "success_rate": sm["success_rate"],
                    "wilson95": list(wilson_interval(k_ok, sm["episodes"])),
                    "steps_to_success_mean": sm["steps_to_success_mean"],
                    "dir": p.sub.name,
                }
            )
            print(
                f"{row['policy']:>24} {ens:>9}: success "
                f"{sm['success_rate'] * 100:5.1f}% of {sm['episodes']}",
                file=out,
            )

        with stop_signals(stop):
            for pi, policy in enumerate(policies):
                cfg = _with(base, policy={"name": policy})
                sources.append(dataclasses.replace(resolved, config=cfg))
                s = setup(sources[-1])
                setups.append(s)
                if s.resolved is not None:
                    # what runs: a checkpoint's own chunk size, image size, camera and action
                    # space (the cells are built from it)
                    cfg = s.resolved.config
                    if len(policies) == 1:
                        log.write_config(s.resolved)
                task_name = s.task.name
                label = (
                    "scripted expert"
                    if s.policy_name == "scripted"
                    else s.policy_name
                    if is_remote(s.policy_name)
                    else Path(s.policy_name).name
                )
                for lat, exe in cells:
                    ccfg = _with(
                        cfg,
                        latency=lat.keys if lat is not None else {},
                        execution={"mode": exe} if exe is not None else {},
                    )
                    cell = f"{_latency_label(ccfg)} {ccfg.execution.mode}"
                    row: dict[str, Any] = {
                        "policy": f"{label} @ {cell}" if sweep else label,
                        "path": s.policy_name,
                        "success": {},
                        "steps_to_success": {},
                        "stale_dropped": {},
                        "safety_interventions": {},
                        "episodes": {},
                    }
                    all_rows.append(row)
                    for ens in ensembles:
                        name = f"{label.replace(' ', '_')}-{ens.replace(':', '_')}"
                        if sweep:
                            name += "-" + cell.replace(" ", "_").replace(",", "")
                        config = _with(ccfg, ensemble=settings[ens] or {})
                        planned.append(_Planned(pi, label, row, ens, ccfg, config, log.path / name))
            plan = EvalPlan(
                sources, [EvalSeries(p.policy, p.config, p.sub) for p in planned], seeds
            )
            if args.cluster is not None:
                from vote_ctrl.app.eval_ray import run_ray

                if not stop.requested:
                    run_ray(
                        plan,
                        address=args.cluster,
                        stop=stop,
                        on_series=finish,
                        label="eval, ray",
                        quiet=args.quiet,
                    )
            elif args.workers == 1:
                _run_sequential(planned, setups, seeds, stop=stop, quiet=args.quiet, finish=finish)
            elif not stop.requested:
                run_parallel(
                    plan,
                    workers=args.workers,
                    stop=stop,
                    on_series=finish,
                    label=f"eval, {args.workers} workers",
                    quiet=args.quiet,
                )
        rows = [r for r in all_rows if r["success"]]  # the (policy, cell) rows that ran
        table = {
            "task": task_name,
            "ensembles": ensembles,
            "episodes": len(seeds),
            "seeds": seeds,
            "noise": args.noise or "none",
            "latency": "swept"
            if args.latencies and len(args.latencies) > 1
            else (
                _latency_label(_with(base, latency=args.latencies[0].keys))
                if args.latencies
                else _latency_label(base)
            ),
            "rows": rows,
            "cells": sweep_cells,
            "stopped_by": stop.reason or "completed",
            "failed_jobs": failed_jobs,
            "wall_s": round(time.perf_counter() - t0, 1),
            "run_dir": str(log.path),
        }
        md = markdown_table(table)
        dest = args.out or log.path
        dest.mkdir(parents=True, exist_ok=True)
        (dest / "table.md").write_text(md + "\n")
        (dest / "table.json").write_text(json.dumps(table, indent=2) + "\n")
        if dest != log.path:
            (log.path / "table.md").write_text(md + "\n")
            (log.path / "table.json").write_text(json.dumps(table, indent=2) + "\n")
        if sweep and sweep_cells:
            smd = sweep_markdown(sweep_cells)
            for d in {dest, log.path}:
                (d / SWEEP_TABLE).write_text(smd + "\n")
                sweep_plot(sweep_cells, d / SWEEP_PLOT, f"{task_name}: {len(seeds)} seeds per cell")
            md = smd
        if args.show_table:
            print(md, file=out)
            print(f"saved {dest / 'table.md'} and table.json; run: {log.path}", file=out)
        if failed_jobs:
            print(
                f"{len(failed_jobs)} episode job(s) failed twice (retried once), recorded in "
                f"{dest / 'table.json'}: " + "; ".join(_failed_line(f) for f in failed_jobs),
                file=sys.stderr,
            )
        if args.json:
            print(json.dumps(table))
        for line in unusable:
            print(
                f"vote-ctrl: error: the policy never took the arm: {line} (recorded in {log.path})",
                file=sys.stderr,
            )
        if unusable:
            return stop.exit_code or 2
        return stop.exit_code or (1 if failed_jobs else 0)


def _failed_line(job: dict[str, Any]) -> str:
    return f"{job['series']} seed {job['seed']}: {job['error']}"
