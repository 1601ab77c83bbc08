"""A sweep file (TOML) for ``vote-ctrl eval --sweep FILE``: the axes and their cells.

Every key is optional; an axis left out is the configuration's one value::

    robot = "widowx"                      # as --robot
    task = "pick_cube"                    # as --task
    policies = ["scripted", "checkpoints/widowx_pick"]     # as --policy a,b
    ensembles = ["none", "vote", "vote:paper"]             # as --ensembles
    executions = ["sync", "async"]                         # as --execution
    latencies_ms = [0, 150, "300:0.3"]                     # as --latency-ms (MS | MEDIAN:SIGMA)
    shifts = ["none", "dim60", ["light_scale=0.8", "distractors=2"]]  # as --shift (a list:
                                                                      # several --shift)
    episodes = 20                         # with seed: seeds seed .. seed + episodes - 1
    seed = 100                            # (run.seed when left out)
    # seeds = [3, 17, 42]                 # or the seeds themselves
    noise = "gaussian:0.012"              # as --noise, every cell

A cell is one policy x ensemble x execution x latency x shift on every seed: one series of
an eval (:func:`cells`). A bad key or value is a :class:`SweepFileError` naming the file and
the key (:func:`load_sweep`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import AfterValidator, Field

from vote_ctrl.app.sweep import LatencySpec, parse_executions, parse_latency
from vote_ctrl.errors import FileError, VoteCtrlError
from vote_ctrl.schema import NonEmptyStr, Schema, Unique, read_toml, validate

T = TypeVar("T")


class SweepFileError(FileError):
    """A sweep file is invalid: ``FILE: key: problem``."""


def _ensemble(spec: str) -> str:
    from vote_ctrl.app.evaluate import _ensemble_settings
    from vote_ctrl.ensemble import ENSEMBLES

    if _ensemble_settings(spec) is None:
        raise ValueError(
            f"unknown ensemble {spec!r}; choose from {', '.join(ENSEMBLES)} (with :modifiers "
            "as for --ensembles, e.g. vote:paper)"
        )
    return spec


def _latency(value: float | str) -> float | str:
    try:
        parse_latency(str(value))
    except VoteCtrlError:
        raise ValueError(
            f"expected milliseconds >= 0 (e.g. 300) or 'MEDIAN:SIGMA' (e.g. '300:0.3'), got "
            f"{value!r}"
        ) from None
    return value


def _execution(mode: str) -> str:
    try:
        parse_executions(mode)
    except VoteCtrlError:
        raise ValueError(f"expected 'async', 'sync' or 'auto', got {mode!r}") from None
    return mode


def _shift(value: str | list[str]) -> str | list[str]:
    from vote_ctrl.sim.variation import shift_overrides

    parts = [value] if isinstance(value, str) else value
    if parts == ["none"]:
        return value
    if not parts:
        raise ValueError("expected a shift name, KEY=VALUE or a list of them, got []")
    try:
        shift_overrides(parts)
    except VoteCtrlError as exc:
        raise ValueError(str(exc).removeprefix("--shift ")) from None
    return value


Ensemble = Annotated[NonEmptyStr, AfterValidator(_ensemble)]
Latency = Annotated[float | str, AfterValidator(_latency)]
Execution = Annotated[str, AfterValidator(_execution)]
Shift = Annotated[str | list[NonEmptyStr], AfterValidator(_shift)]


class SweepFile(Schema):
    """The top level of a sweep file (see the module docstring)."""

    robot: NonEmptyStr | None = None
    task: NonEmptyStr | None = None
    policies: Annotated[list[NonEmptyStr], Field(min_length=1), Unique] | None = None
    ensembles: Annotated[list[Ensemble], Field(min_length=1), Unique] = Field(
        default_factory=lambda: ["none", "temporal", "adaptive", "average", "vote"]
    )
    executions: Annotated[list[Execution], Field(min_length=1), Unique] | None = None
    latencies_ms: Annotated[list[Latency], Field(min_length=1), Unique] | None = None
    shifts: Annotated[list[Shift], Field(min_length=1)] | None = None
    episodes: Annotated[int, Field(ge=1)] | None = None
    seed: int | None = None
    seeds: Annotated[list[int], Field(min_length=1), Unique] | None = None
    noise: NonEmptyStr | None = None


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file."""

    path: Path
    file: SweepFile

    def seeds(self, run_seed: int) -> list[int]:
        """The seeds every cell runs (``run_seed``: the configuration's ``run.seed``)."""
        f = self.file
        if f.seeds is not None:
            return list(f.seeds)
        first = f.seed if f.seed is not None else run_seed
        return [first + i for i in range(f.episodes if f.episodes is not None else 20)]

    def shifts(self) -> list[list[str]]:
        """Each shift cell as its ``--shift`` arguments ([] for ``"none"``)."""
        if self.file.shifts is None:
            return [[]]
        out = [[s] if isinstance(s, str) else list(s) for s in self.file.shifts]
        return [[] if s == ["none"] else s for s in out]


def load_sweep(path: Path) -> Sweep:
    """Read and validate ``path``; SweepFileError (``FILE: key: problem``) else."""
    source = str(path)
    data = read_toml(path, SweepFileError, source=source)
    f = validate(SweepFile, data, source=source, prefix="", error=SweepFileError)
    if f.seeds is not None and (f.episodes is not None or f.seed is not None):
        raise SweepFileError(source, "seeds", "give seeds, or episodes (and seed), not both")
    shifts = [tuple([s] if isinstance(s, str) else s) for s in f.shifts or []]
    if len(set(shifts)) != len(shifts):
        raise SweepFileError(source, "shifts", "a shift is given twice")
    if f.latencies_ms is not None:
        labels = [parse_latency(str(v)).label for v in f.latencies_ms]
        if len(set(labels)) != len(labels):
            raise SweepFileError(source, "latencies_ms", "a latency is given twice")
    return Sweep(path, f)


@dataclass(frozen=True)
class Cell:
    """One cell of a sweep: one eval series, run into ``out / name``."""

    name: str
    policy: str | None
    """``policy.name`` (None: the configuration's)."""
    ensemble: str
    execution: str | None
    latency: LatencySpec | None
    shift: list[str]
    """Its ``--shift`` arguments ([]: none)."""

    def spec(self) -> dict[str, Any]:
        """What the cell is, as JSON (compared on a resume)."""
        return {
            "policy": self.policy,
            "ensemble": self.ensemble,
            "execution": self.execution,
            "latency": self.latency.label if self.latency else None,
            "shift": self.shift,
        }


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+=-]+", "_", text).strip("_") or "_"


def _latency_slug(spec: LatencySpec) -> str:
    return _slug(spec.label.replace(" ms", "ms").replace("(lognormal, sigma ", "ln"))


def _axis(values: list[T] | None) -> list[T | None]:
    """An axis' values; ``[None]`` (the configuration's one) when the file names none."""
    return list(values) if values is not None else [None]


def cells(sweep: Sweep) -> list[Cell]:
    """Every cell: shifts, then policies, latencies, executions and ensembles (the last
    varies fastest). A cell's name holds the value of every axis the file names, e.g.
    ``scripted-vote-300ms-async-dim60``."""
    f = sweep.file
    out: list[Cell] = []
    for shift in sweep.shifts():
        for policy in _axis(f.policies):
            for lat_v in _axis(f.latencies_ms):
                lat = parse_latency(str(lat_v)) if lat_v is not None else None
                for exe in _axis(f.executions):
                    for ens in f.ensembles:
                        parts = [Path(policy).name if policy else "policy", ens]
                        if lat is not None:
                            parts.append(_latency_slug(lat))
                        if exe is not None:
                            parts.append(exe)
                        if f.shifts is not None:
                            parts.append("+".join(shift) if shift else "noshift")
                        name = "-".join(_slug(p) for p in parts)
                        out.append(Cell(name, policy, ens, exe, lat, shift))
    names = [c.name for c in out]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise SweepFileError(
            str(sweep.path),
            "policies",
            f"two cells would be named {dup!r} (policies with the same folder name?)",
        )
    return out


__all__ = ["Cell", "Sweep", "SweepFile", "SweepFileError", "cells", "load_sweep"]
