"""What a run leaves behind (docs/design.md, 'Runs and records'), in open formats (no pickle).

``runs/<time>-<command>/``::

    config.toml      the resolved configuration (re-loadable with --config)
    ticks.npz        per-action-tick arrays (timing, step, committee, action, ...)
    servo.npz        per-servo-tick arrays (timing, commanded/measured joints, filter activity)
    chunks.csv       one row per policy request (obs time, ready time, latency, status)
    faults.json      faults reported by the loop
    summary.json     success, timing percentiles, misses, faults, counters

Files are written atomically (temporary file, then rename), so an interrupted run never leaves
a half-written file in place of a good one.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.config import ResolvedConfig
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.runtime.planner import ChunkRecord


class RunLogError(VoteCtrlError):
    """A run directory cannot be created or read."""


def new_run_dir(runs_dir: str | Path, command: str, *, stamp: str | None = None) -> Path:
    """Create ``runs_dir/<YYYYmmdd-HHMMSS>-<command>[-n]/`` and return it."""
    root = Path(runs_dir)
    stamp = stamp or time.strftime("%Y%m%d-%H%M%S")
    for n in range(1000):
        path = root / (f"{stamp}-{command}" + (f"-{n}" if n else ""))
        try:
            path.mkdir(parents=True, exist_ok=False)
            return path
        except FileExistsError:
            continue
        except OSError as exc:
            raise RunLogError(f"cannot create run directory {path}: {exc.strerror}") from None
    raise RunLogError(f"too many runs named {stamp}-{command} in {root}")


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _jsonable(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class RunLog:
    """Writes one run directory."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)

    @classmethod
    def create(cls, runs_dir: str | Path, command: str) -> RunLog:
        return cls(new_run_dir(runs_dir, command))

    def write_config(self, resolved: ResolvedConfig) -> Path:
        out = self.path / "config.toml"
        header = "# resolved configuration; layers: " + " < ".join(resolved.layers) + "\n"
        _atomic_write_bytes(out, (header + resolved.to_toml()).encode())
        return out

    def write_arrays(self, name: str, arrays: Mapping[str, np.ndarray]) -> Path:
        out = self.path / f"{name}.npz"
        buf = io.BytesIO()
        record: dict[str, Any] = {k: np.asarray(v) for k, v in arrays.items()}
        np.savez_compressed(buf, **record)
        _atomic_write_bytes(out, buf.getvalue())
        return out

    def write_chunks(self, records: Sequence[ChunkRecord]) -> Path:
        out = self.path / "chunks.csv"
        buf = io.StringIO()
        fields = [f.name for f in dataclasses.fields(ChunkRecord)] + ["latency_s"]
        w = csv.writer(buf)
        w.writerow(fields)
        for r in records:
            row = dataclasses.asdict(r)
            w.writerow([*(row[f] for f in fields[:-1]), r.t_ready_s - r.t_obs_s])
        _atomic_write_bytes(out, buf.getvalue().encode())
        return out

    @contextlib.contextmanager
    def failed_on_error(self) -> Iterator[None]:
        """Mark the run failed if the block raises (``summary.json``: ``"status": "failed"``
        and the error), so a directory never holds only a config that looks like a run; the
        exception goes on."""
        try:
            yield
        except BaseException as exc:
            if not (self.path / "summary.json").exists():
                why = str(exc) or type(exc).__name__
                with contextlib.suppress(OSError):
                    self.write_json("summary", {"status": "failed", "error": why})
            raise

    def write_json(self, name: str, data: Any) -> Path:
        out = self.path / f"{name}.json"
        _atomic_write_bytes(out, (json.dumps(_jsonable(data), indent=2) + "\n").encode())
        return out


def read_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Load a ``.npz`` written by :class:`RunLog` (pickles refused)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise RunLogError(f"{path}: cannot read run arrays: {exc}") from None


def read_chunks(path: str | Path) -> list[dict[str, str]]:
    try:
        with Path(path).open(newline="") as fh:
            return list(csv.DictReader(fh))
    except OSError as exc:
        raise RunLogError(f"{path}: cannot read chunk records: {exc.strerror}") from None
