"""LeRobotDataset v3.0 on disk, written and read with pyarrow (no LeRobot code).

```
<root>/
  meta/info.json          codebase_version "v3.0", fps, features, totals, path templates
  meta/stats.json         per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
  meta/tasks.parquet      task (the pandas index, a string) -> task_index int64
  meta/episodes/chunk-000/file-000.parquet
                          one row per episode: episode_index, tasks, length,
                          dataset_from_index, dataset_to_index (global frame range),
                          data/chunk_index, data/file_index, meta/episodes/chunk_index,
                          meta/episodes/file_index, stats/<feature>/<stat>, extra columns
  data/chunk-000/file-000.parquet
                          one row per frame: the features, then timestamp (s, float32),
                          frame_index, episode_index, index (global), task_index (int64)
```

A feature is ``{"dtype", "shape", "names"}``: dtype ``image`` is uint8 ``[H, W, 3]`` stored
as PNG in a struct ``{bytes, path}`` (lossless); a numeric dtype (``float32``, ``int64``...)
has shape ``[D]`` (a list column; ``[1]`` is a scalar column). Image statistics are per
channel on [0, 1], shape ``[3, 1, 1]``, as LeRobot's are; numeric ones per dim. The writer
puts everything in one chunk and one file per table (the readers also take several).
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from vote_ctrl.errors import FileError

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
CHUNKS_SIZE = 1000  # files per chunk
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)

# The features vote-ctrl writes (``export --format lerobot``) and reads (``train --data
# lerobot:DIR``); the camera names follow LeRobot's LIBERO datasets.
IMAGE_KEY = "observation.images.image"
"""The policy camera, uint8 [H, W, 3] RGB."""
WRIST_KEY = "observation.images.wrist_image"
"""The wrist camera (optional), uint8 [H, W, 3] RGB, the same instant as the image."""
STATE_KEY = "observation.state"
"""Proprioception float32 [P]: the joints (rad) then the gripper opening."""
ACTION_KEY = "action"
"""The action taken at the frame float32 [D] in the dataset's action space, gripper last."""
EXTRA_PREFIX = "extra."
"""Privileged simulator state (``extra.target``...), never a policy input."""


class LeRobotError(FileError):
    """A LeRobot dataset (or what is to be written as one) is missing, malformed or lacks a
    feature: ``path: key: problem``."""

    def __init__(self, path: str | os.PathLike[str], problem: str, key: str = "") -> None:
        super().__init__(str(path), key, problem)


@dataclass(frozen=True)
class Feature:
    """One feature of ``info.json``: ``dtype`` (``image`` or a numpy dtype name), the shape
    of one frame's value, and the names of its dims (None: unnamed)."""

    dtype: str
    shape: tuple[int, ...]
    names: list[str] | None = None

    @property
    def is_image(self) -> bool:
        return self.dtype in ("image", "video")

    def to_json(self) -> dict[str, Any]:
        return {"dtype": self.dtype, "shape": list(self.shape), "names": self.names}


INDEX_FEATURES = {
    "timestamp": Feature("float32", (1,)),
    "frame_index": Feature("int64", (1,)),
    "episode_index": Feature("int64", (1,)),
    "index": Feature("int64", (1,)),
    "task_index": Feature("int64", (1,)),
}


@dataclass(frozen=True)
class Episode:
    """An episode to write: its ``task`` (a natural-language instruction), every feature's
    frames ``[T, *shape]`` and extra scalar columns for its row of the episodes table."""

    task: str
    frames: dict[str, np.ndarray]
    columns: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(next(iter(self.frames.values())).shape[0])


# -- statistics --------------------------------------------------------------------------------


def _quantile_key(q: float) -> str:
    return f"q{round(q * 100):02d}"


def numeric_stats(a: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dim statistics of ``a [N, D]`` (``np.quantile``, linear interpolation)."""
    x = np.asarray(a, dtype=np.float64).reshape(len(a), -1)
    out = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([len(x)]),
    }
    for q in QUANTILES:
        out[_quantile_key(q)] = np.quantile(x, q, axis=0)
    return out


def channel_histogram(images: np.ndarray) -> np.ndarray:
    """Counts of each uint8 value per channel of ``images [N, H, W, 3]``: int64 ``[3, 256]``."""
    flat = np.asarray(images, dtype=np.uint8).reshape(-1, 3)
    return np.stack([np.bincount(flat[:, c], minlength=256) for c in range(3)]).astype(np.int64)


def image_stats(hist: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """Per-channel statistics on [0, 1] (shape ``[3, 1, 1]``) from :func:`channel_histogram`
    counts, exact; quantiles are the smallest value whose cumulative share reaches q."""
    v = np.arange(256) / 255.0
    n = hist.sum(1).astype(np.float64)
    mean = (hist * v).sum(1) / n
    std = np.sqrt(np.maximum((hist * v**2).sum(1) / n - mean**2, 0.0))
    seen = hist > 0
    lo = np.array([v[np.argmax(s)] for s in seen])
    hi = np.array([v[255 - np.argmax(s[::-1])] for s in seen])
    cum = np.cumsum(hist, axis=1)
    out = {"min": lo, "max": hi, "mean": mean, "std": std}
    out = {k: x.reshape(3, 1, 1) for k, x in out.items()}
    out["count"] = np.array([frames])
    for q in QUANTILES:
        at = [v[int(np.searchsorted(cum[c], q * n[c]))] for c in range(3)]
        out[_quantile_key(q)] = np.array(at).reshape(3, 1, 1)
    return out


# -- writing -----------------------------------------------------------------------------------


def _arrow_type(ft: Feature) -> pa.DataType:
    if ft.is_image:
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = pa.from_numpy_dtype(np.dtype(ft.dtype))
    return scalar if ft.shape == (1,) else pa.list_(scalar, ft.shape[0])


def _png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def _decode_png(data: bytes) -> np.ndarray:
    """uint8 ``[H, W, 3]`` RGB of an encoded image."""
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _column(ft: Feature, values: np.ndarray) -> pa.Array:
    if ft.is_image:
        return pa.array([{"bytes": _png(im), "path": None} for im in values], _arrow_type(ft))
    x = np.ascontiguousarray(values, dtype=np.dtype(ft.dtype))
    if ft.shape == (1,):
        return pa.array(x.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), ft.shape[0])


def _check_episode(ep: Episode, features: dict[str, Feature], where: str) -> None:
    if set(ep.frames) != set(features):
        missing, extra = (
            sorted(set(features) - set(ep.frames)),
            sorted(set(ep.frames) - set(features)),
        )
        raise LeRobotError(where, f"frames for {missing or '-'} missing, {extra or '-'} unknown")
    t = ep.length
    for key, ft in features.items():
        a = ep.frames[key]
        want = (t, *ft.shape)
        if a.shape != want and not (ft.shape == (1,) and a.shape == (t,)):
            raise LeRobotError(where, f"{key} must be {list(want)}, got {list(a.shape)}", key)
        if ft.is_image and a.dtype != np.uint8:
            raise LeRobotError(where, f"{key} must be uint8 images, got {a.dtype}", key)


def _tasks_table(tasks: Sequence[str]) -> pa.Table:
    """``tasks.parquet``: the task string as the pandas index (what LeRobot reads with
    ``pandas.read_parquet``), ``task_index`` its column."""
    table = pa.table(
        {
            "task_index": pa.array(range(len(tasks)), pa.int64()),
            "task": pa.array(tasks, pa.string()),
        }
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }  # fmt: skip
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _json(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def write_dataset(
    root: str | os.PathLike[str],
    *,
    fps: float,
    features: dict[str, Feature],
    episodes: Iterable[Episode],
    robot_type: str | None = None,
    info_extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``episodes`` as a LeRobot v3.0 dataset into the directory ``root`` (created; the
    caller makes sure it is new or empty); returns the ``info.json`` written.

    ``fps``: frames per second of the recording (written as an int when whole).
    ``info_extra``: further JSON entries of ``info.json`` (provenance).
    """
    root = Path(root)
    for key in features:
        if "/" in key or key in INDEX_FEATURES:
            raise LeRobotError(root, f"feature name {key!r} is reserved or holds '/'", key)
    all_features = {**features, **INDEX_FEATURES}
    schema = pa.schema([(k, _arrow_type(ft)) for k, ft in all_features.items()])
    data_file = root / DATA_PATH.format(chunk_index=0, file_index=0)
    data_file.parent.mkdir(parents=True, exist_ok=True)
    numeric: dict[str, list[np.ndarray]] = {k: [] for k, ft in features.items() if not ft.is_image}
    hists = {k: np.zeros((3, 256), np.int64) for k, ft in features.items() if ft.is_image}
    tasks: dict[str, int] = {}
    rows: list[dict[str, Any]] = []
    start = 0
    with pq.ParquetWriter(data_file, schema, compression="snappy") as writer:
        for e, ep in enumerate(episodes):
            _check_episode(ep, features, f"episode {e}")
            t = ep.length
            task_index = tasks.setdefault(ep.task, len(tasks))
            cols = {k: _column(ft, ep.frames[k]) for k, ft in features.items()}
            cols["timestamp"] = pa.array((np.arange(t) / fps).astype(np.float32))
            cols["frame_index"] = pa.array(np.arange(t, dtype=np.int64))
            cols["episode_index"] = pa.array(np.full(t, e, dtype=np.int64))
            cols["index"] = pa.array(np.arange(start, start + t, dtype=np.int64))
            cols["task_index"] = pa.array(np.full(t, task_index, dtype=np.int64))
            writer.write_table(pa.table(cols, schema=schema))
            row: dict[str, Any] = {
                "episode_index": e,
                "tasks": [ep.task],
                "length": t,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": start,
                "dataset_to_index": start + t,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
            for k, ft in features.items():
                if ft.is_image:
                    h = channel_histogram(ep.frames[k])
                    hists[k] += h
                    st = image_stats(h, t)
                else:
                    a = np.asarray(ep.frames[k], dtype=np.dtype(ft.dtype)).reshape(t, -1)
                    numeric[k].append(a)
                    st = numeric_stats(a)
                row.update({f"stats/{k}/{s}": v.tolist() for s, v in st.items()})
            row.update(ep.columns)
            rows.append(row)
            start += t
    if not rows:
        raise LeRobotError(root, "no episodes to write")
    frames = start
    stats: dict[str, dict[str, np.ndarray]] = {}
    for k, ft in features.items():
        stats[k] = (
            image_stats(hists[k], frames)
            if ft.is_image
            else numeric_stats(np.concatenate(numeric[k]))
        )
    episodes_file = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_file.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), episodes_file)
    pq.write_table(_tasks_table(list(tasks)), root / TASKS_PATH)
    (root / STATS_PATH).write_text(json.dumps(_json(stats), indent=2))
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(rows),
        "total_frames": frames,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": int(fps) if float(fps).is_integer() else float(fps),
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if any(ft.dtype == "video" for ft in features.values()) else None,
        "features": {k: ft.to_json() for k, ft in all_features.items()},
        **(info_extra or {}),
    }
    (root / INFO_PATH).write_text(json.dumps(info, indent=2))
    return info


# -- reading -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeRow:
    """One episode of a read dataset: frames ``start .. start + length - 1`` (global index),
    its tasks, and the other columns of its row (``stats/`` columns left out)."""

    index: int
    length: int
    start: int
    tasks: list[str]
    columns: dict[str, Any]


@dataclass(frozen=True)
class LeRobotData:
    """A LeRobot v3.0 dataset's metadata (frames are read by :meth:`frames`)."""

    root: Path
    info: dict[str, Any]
    features: dict[str, Feature]
    fps: float
    episodes: list[EpisodeRow]

    @property
    def num_frames(self) -> int:
        return sum(e.length for e in self.episodes)

    def require(self, key: str, what: str) -> Feature:
        """The feature ``key`` (LeRobotError naming it, and what it is for, when absent)."""
        if key not in self.features:
            have = ", ".join(k for k in self.features if k not in INDEX_FEATURES)
            raise LeRobotError(
                self.root / INFO_PATH,
                f"no feature {key!r} ({what}); the dataset has {have or 'none'}",
                "features",
            )
        return self.features[key]

    def frames(self, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """Every frame of the features ``keys`` in global index order: images uint8
        ``[N, H, W, 3]``, numeric ``[N, *shape]`` in their dtype."""
        for key in keys:
            if self.features[key].dtype == "video":
                raise LeRobotError(
                    self.root / INFO_PATH,
                    f"{key!r} is a video feature; this build reads image features only",
                    "features",
                )
        paths = sorted((self.root / "data").glob("*/*.parquet"))
        if not paths:
            raise LeRobotError(self.root / "data", "no parquet files")
        try:
            table = pa.concat_tables(
                [pq.read_table(p, columns=[*keys, "index", "episode_index"]) for p in paths]
            )
        except (OSError, pa.ArrowException) as exc:
            raise LeRobotError(self.root / "data", f"cannot read the frames: {exc}") from None
        order = np.argsort(table.column("index").to_numpy(), kind="stable")
        table = table.take(pa.array(order))
        if not np.array_equal(table.column("index").to_numpy(), np.arange(self.num_frames)):
            raise LeRobotError(
                self.root / "data",
                f"frame indices are not 0 .. {self.num_frames - 1} (the episodes' total)",
            )
        ep_of = table.column("episode_index").to_numpy()
        for e in self.episodes:
            if not np.all(ep_of[e.start : e.start + e.length] == e.index):
                raise LeRobotError(
                    self.root / "data", f"frames of episode {e.index} are not where its row says"
                )
        out: dict[str, np.ndarray] = {}
        for key in keys:
            ft = self.features[key]
            col = table.column(key).combine_chunks()
            if ft.is_image:
                raw = col.field("bytes").to_pylist()
                out[key] = np.stack(
                    [np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in raw]
                )
            elif ft.shape == (1,):
                out[key] = col.to_numpy()
            else:
                out[key] = np.asarray(col.flatten().to_numpy()).reshape(len(col), *ft.shape)
        return out


def read_dataset(root: str | os.PathLike[str]) -> LeRobotData:
    """Open the LeRobot v3.0 dataset at ``root`` (LeRobotError on what does not fit)."""
    root = Path(root)
    info_path = root / INFO_PATH
    try:
        info = json.loads(info_path.read_text())
    except FileNotFoundError:
        raise LeRobotError(info_path, "not found (not a LeRobot v3.0 dataset)") from None
    except (OSError, ValueError) as exc:
        raise LeRobotError(info_path, f"cannot read: {exc}") from None
    if not isinstance(info, dict) or info.get("codebase_version") != CODEBASE_VERSION:
        got = info.get("codebase_version") if isinstance(info, dict) else None
        raise LeRobotError(
            info_path, f"codebase_version is {got!r}; this build reads {CODEBASE_VERSION!r}"
        )
    try:
        fps = float(info["fps"])
        features = {
            k: Feature(str(v["dtype"]), tuple(int(s) for s in v["shape"]), v.get("names"))
            for k, v in info["features"].items()
        }
    except (KeyError, TypeError, ValueError) as exc:
        raise LeRobotError(info_path, f"malformed fps or features ({exc})") from None
    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise LeRobotError(root / "meta" / "episodes", "no episode parquet files")
    rows: list[dict[str, Any]] = []
    try:
        for p in paths:
            t = pq.read_table(p)
            t = t.select([c for c in t.column_names if not c.startswith("stats/")])
            rows += t.to_pylist()
        episodes = [
            EpisodeRow(
                index=int(r["episode_index"]),
                length=int(r["length"]),
                start=int(r["dataset_from_index"]),
                tasks=list(r["tasks"]),
                columns=r,
            )
            for r in sorted(rows, key=lambda r: int(r["episode_index"]))
        ]
    except (OSError, pa.ArrowException, KeyError, TypeError) as exc:
        raise LeRobotError(root / "meta" / "episodes", f"malformed episode table ({exc})") from None
    return LeRobotData(root=root, info=info, features=features, fps=fps, episodes=episodes)
