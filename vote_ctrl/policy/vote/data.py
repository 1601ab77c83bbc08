"""Demonstration datasets on disk, action normalization, and the torch dataset of chunks.

On-disk format (open, no pickle): one directory per dataset,

```
<dataset>/
  meta.json               format, version, image size, dims, control rate, episode index
  episode_00000.npz       one file per episode (np.savez_compressed; np.load(allow_pickle=False))
  episode_00001.npz
  ...
```

``meta.json``::

    {"format": "vote-ctrl-demos", "version": 1,
     "image_size": [H, W], "wrist_image_size": [H, W] or null, "proprio_dim": P,
     "action_dim": 7,
     "action_convention": "bridge", "control_hz": 5.0,
     "num_episodes": E, "num_steps": sum of lengths,
     "info": {...free-form provenance from the collector (simulator, camera, expert)...},
     "episodes": [{"file": "episode_00000.npz", "length": T, "task": "...",
                   "instruction": "...", "seed": 0, "success": true}, ...]}

Each ``episode_XXXXX.npz`` holds (T = steps of the episode):

- ``images``   uint8   ``[T, H, W, 3]``  RGB camera image at step t, at the policy input size;
- ``wrist_images`` uint8 ``[T, H, W, 3]`` (only when ``wrist_image_size`` is set) the wrist
  camera's image at step t, the same instant as ``images``;
- ``proprio``  float64 ``[T, P]``        proprioception at step t (WidowX: 6 joint angles, rad,
  then the gripper opening);
- ``actions``  float64 ``[T, D]``        action taken at step t in the dataset's action space,
  the gripper last (``meta.json`` ``action_dim``; D = 7 for Bridge deltas ``[dx, dy, dz,
  droll, dpitch, dyaw, gripper]``, m, rad, base frame, gripper 1 = open);
- ``instruction``, ``task``: 0-d unicode arrays; ``seed``: 0-d int64; ``success``: 0-d bool;
- ``extra_<name>``: optional fixed-dtype arrays from the collector (never object arrays).
  ``vote-ctrl collect`` writes ``extra_target`` float64 ``[T, 4]``, the instructed cube
  relative to the TCP (m, base frame) and the yaw to square up with it (rad), and
  ``extra_cubes`` float64 ``[T, 3 * n_cubes]``, every cube centre (m, base frame); privileged
  simulator state that training may use as auxiliary targets, never as an input.

``meta.json`` is rewritten (atomically) after every episode, so a collection that is
interrupted leaves a readable dataset of the episodes finished so far.

Normalization (docs/vote-method.md, 'Action normalization'; OpenVLA "bounds_q99"): per-dim
q01/q99 over every step of the dataset (``np.quantile``, linear interpolation); dims 0..5
normalized to [-1, 1] and clipped, the gripper left as it is. Proprio is standardized with its
mean/std (our addition: the paper's models take no proprio).

Chunks at episode ends: the chunk of step t holds actions t .. t+N-1; steps past the end are
filled with the episode's last action and, by default (``pad="mask"``), flagged False in
``action_mask`` so the L1 ignores them. ``pad="repeat"`` keeps them in the loss instead (the
repeated last action becomes a target).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
from pydantic import Field

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.errors import FileError
from vote_ctrl.policy.vote.settings import PadMode
from vote_ctrl.policy.vote.tokenizer import PAD_ID, Tokenizer
from vote_ctrl.schema import ImageSize, NonEmptyStr, Positive, Schema, read_json, validate

FORMAT = "vote-ctrl-demos"
VERSION = 1


def normalize_mask(action_dim: int) -> np.ndarray:
    """Dims normalized by bounds_q99: every one but the gripper (the last)."""
    return np.arange(action_dim) < action_dim - 1


class DatasetError(FileError):
    """A dataset directory or episode file is missing, malformed or inconsistent."""

    def __init__(self, path: str | os.PathLike[str], problem: str, key: str = "") -> None:
        self.path = str(path)
        super().__init__(str(path), key, problem)


def _meta_error(source: str, key: str, problem: str) -> DatasetError:
    return DatasetError(source, problem, key)


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


# -- episodes and metadata ---------------------------------------------------------------------


class EpisodeInfo(Schema):
    """Index entry of one episode in ``meta.json`` (validated: the file's schema)."""

    file: NonEmptyStr
    length: Annotated[int, Field(ge=1)]
    task: str
    instruction: str
    seed: int
    success: bool = True


@dataclass(frozen=True)
class Demonstration:
    """One demonstration (an episode of a dataset): arrays of length T (units: see the
    module docstring)."""

    images: np.ndarray  # uint8 [T, H, W, 3]
    proprio: np.ndarray  # float64 [T, P]
    actions: np.ndarray  # float64 [T, D]
    instruction: str
    task: str
    seed: int
    success: bool = True
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    wrist_images: np.ndarray | None = None  # uint8 [T, H, W, 3] when recorded

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


@dataclass(frozen=True)
class DatasetMeta:
    """Parsed ``meta.json``."""

    image_size: tuple[int, int]
    proprio_dim: int
    control_hz: float | None
    episodes: tuple[EpisodeInfo, ...]
    info: dict[str, Any] = field(default_factory=dict)
    action_dim: int = ACTION_DIM
    wrist_image_size: tuple[int, int] | None = None

    @property
    def num_steps(self) -> int:
        return sum(e.length for e in self.episodes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "image_size": list(self.image_size),
            "wrist_image_size": (
                None if self.wrist_image_size is None else list(self.wrist_image_size)
            ),
            "proprio_dim": self.proprio_dim,
            "action_dim": self.action_dim,
            "action_convention": "bridge",
            "control_hz": self.control_hz,
            "num_episodes": len(self.episodes),
            "num_steps": self.num_steps,
            "info": self.info,
            "episodes": [e.model_dump() for e in self.episodes],
        }


class DatasetWriter:
    """Writes a dataset directory episode by episode (what ``vote-ctrl collect`` calls).

    ```
    with DatasetWriter("data/pick_cube", image_size=(64, 64), proprio_dim=7,
                       control_hz=5.0, info={"sim": "widowx"}) as w:
        w.add_episode(images, proprio, actions, instruction="pick up the red cube",
                      task="pick_cube", seed=3)
    ```

    Args:
        root: dataset directory (created; must be empty or absent unless ``overwrite``, or
            ``append=True`` to add episodes to an existing dataset of the same shape).
        image_size: (H, W) of every image, px.  proprio_dim: P.
        wrist_image_size: (H, W) of the wrist images every episode then carries; None: none.
        control_hz: the action rate the actions were recorded at (metadata).
        info: free-form JSON-serializable provenance stored in ``meta.json``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        image_size: tuple[int, int] = (64, 64),
        proprio_dim: int = 7,
        control_hz: float | None = None,
        info: dict[str, Any] | None = None,
        overwrite: bool = False,
        append: bool = False,
        wrist_image_size: tuple[int, int] | None = None,
        action_dim: int = ACTION_DIM,
    ) -> None:
        self.root = Path(root)
        self.action_dim = int(action_dim)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.wrist_image_size = (
            None
            if wrist_image_size is None
            else (int(wrist_image_size[0]), int(wrist_image_size[1]))
        )
        self.proprio_dim = int(proprio_dim)
        self.control_hz = control_hz
        self.info = dict(info or {})
        self.episodes: list[EpisodeInfo] = []
        if self.root.exists() and any(self.root.iterdir()):
            if append:
                meta = read_meta(self.root)
                if (
                    meta.image_size != self.image_size
                    or meta.proprio_dim != self.proprio_dim
                    or meta.wrist_image_size != self.wrist_image_size
                    or meta.action_dim != self.action_dim
                ):
                    raise DatasetError(
                        self.root,
                        f"cannot append: dataset has images "
                        f"{meta.image_size}, wrist images "
                        f"{meta.wrist_image_size}, proprio "
                        f"{meta.proprio_dim} and {meta.action_dim} numbers per action, writer "
                        f"has {self.image_size}, {self.wrist_image_size}, {self.proprio_dim} "
                        f"and {self.action_dim}",
                    )
                self.episodes = list(meta.episodes)
                self.info = {**meta.info, **self.info}
            elif overwrite:
                for p in self.root.glob("episode_*.npz"):
                    p.unlink()
                (self.root / "meta.json").unlink(missing_ok=True)
            else:
                raise DatasetError(
                    self.root,
                    "directory exists and is not empty (vote-ctrl collect --overwrite replaces it)",
                )
        self.root.mkdir(parents=True, exist_ok=True)
        json.dumps(self.info)  # fail now, not after the first episode, if info is not JSON
        self._write_meta()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_episode(
        self,
        images: np.ndarray,
        proprio: np.ndarray,
        actions: np.ndarray,
        *,
        instruction: str,
        task: str,
        seed: int,
        success: bool = True,
        extras: dict[str, np.ndarray] | None = None,
        wrist_images: np.ndarray | None = None,
    ) -> int:
        """Validate and write one episode; returns its index.

        ``images`` uint8 ``[T, H, W, 3]``, ``proprio`` ``[T, P]``, ``actions`` ``[T, D]`` (D:
        the writer's ``action_dim``); ``wrist_images`` uint8 ``[T, h, w, 3]`` exactly when the
        writer has a wrist size.
        """
        images = np.asarray(images)
        proprio = np.asarray(proprio, dtype=np.float64)
        actions = np.asarray(actions, dtype=np.float64)
        t = actions.shape[0] if actions.ndim == 2 else -1
        h, w = self.image_size
        problems = []
        if actions.ndim != 2 or actions.shape[1] != self.action_dim or t < 1:
            problems.append(f"actions must be [T>=1, {self.action_dim}], got {actions.shape}")
        if images.dtype != np.uint8 or images.shape != (t, h, w, 3):
            problems.append(
                f"images must be uint8 [{t}, {h}, {w}, 3], got {images.dtype} {images.shape}"
            )
        arrays: dict[str, np.ndarray] = {}
        if self.wrist_image_size is None:
            if wrist_images is not None:
                problems.append("wrist_images given, but the dataset has no wrist_image_size")
        else:
            wh, ww = self.wrist_image_size
            wrist = None if wrist_images is None else np.asarray(wrist_images)
            if wrist is None or wrist.dtype != np.uint8 or wrist.shape != (t, wh, ww, 3):
                got = "none" if wrist is None else f"{wrist.dtype} {wrist.shape}"
                problems.append(f"wrist_images must be uint8 [{t}, {wh}, {ww}, 3], got {got}")
            else:
                arrays["wrist_images"] = wrist
        if proprio.shape != (t, self.proprio_dim):
            problems.append(f"proprio must be [{t}, {self.proprio_dim}], got {proprio.shape}")
        if not (np.isfinite(actions).all() and np.isfinite(proprio).all()):
            problems.append("actions/proprio contain NaN or inf")
        for name, arr in (extras or {}).items():
            a = np.asarray(arr)
            if a.dtype == object:
                problems.append(f"extra {name!r} is an object array (not allowed)")
            arrays[f"extra_{name}"] = a
        index = len(self.episodes)
        if problems:
            raise DatasetError(self.root / f"episode_{index:05d}.npz", "; ".join(problems))
        name = f"episode_{index:05d}.npz"
        tmp = self.root / f".{name}.tmp.npz"
        record: dict[str, Any] = {
            "images": images,
            "proprio": proprio,
            "actions": actions,
            "instruction": np.array(instruction),
            "task": np.array(task),
            "seed": np.array(int(seed), dtype=np.int64),
            "success": np.array(bool(success)),
            **arrays,
        }
        np.savez_compressed(tmp, **record)
        os.replace(tmp, self.root / name)
        self.episodes.append(
            EpisodeInfo(
                file=name,
                length=t,
                task=task,
                instruction=instruction,
                seed=int(seed),
                success=bool(success),
            )
        )
        self._write_meta()
        return index

    def adopt_episode(self, src: str | os.PathLike[str], info: EpisodeInfo) -> int:
        """Move an episode file written by another writer of the same shape (e.g. a worker's
        shard) into this dataset as the next episode; returns its index. The file is moved,
        not rewritten, so its arrays are exactly those recorded."""
        index = len(self.episodes)
        name = f"episode_{index:05d}.npz"
        os.replace(src, self.root / name)
        self.episodes.append(info.model_copy(update={"file": name}))
        self._write_meta()
        return index

    def _write_meta(self) -> None:
        meta = DatasetMeta(
            image_size=self.image_size,
            proprio_dim=self.proprio_dim,
            control_hz=self.control_hz,
            episodes=tuple(self.episodes),
            info=self.info,
            wrist_image_size=self.wrist_image_size,
            action_dim=self.action_dim,
        )
        _atomic_write_text(self.root / "meta.json", json.dumps(meta.to_dict(), indent=1))

    def close(self) -> None:
        """Write ``meta.json`` a last time (episodes are already on disk)."""
        self._write_meta()


def read_meta(root: str | os.PathLike[str]) -> DatasetMeta:
    """Parse and validate ``<root>/meta.json`` (raises :class:`DatasetError`)."""
    path = Path(root) / "meta.json"
    d = read_json(path, _meta_error, missing="missing (not a vote-ctrl dataset directory?)")
    if d.get("format") != FORMAT:
        raise DatasetError(path, f"not a {FORMAT} file (format={d.get('format')!r})")
    if d.get("version") != VERSION:
        raise DatasetError(
            path, f"unsupported version {d.get('version')!r} (this build reads {VERSION})"
        )
    m = validate(_MetaFile, d, source=str(path), prefix="", error=_meta_error)
    if m.num_episodes != len(m.episodes):
        raise DatasetError(
            path,
            f"num_episodes {m.num_episodes} does not match the "
            f"{len(m.episodes)} episodes listed (truncated?)",
            "num_episodes",
        )
    wrist = m.wrist_image_size
    return DatasetMeta(
        image_size=(m.image_size[0], m.image_size[1]),
        wrist_image_size=None if wrist is None else (wrist[0], wrist[1]),
        proprio_dim=m.proprio_dim,
        control_hz=m.control_hz,
        episodes=tuple(m.episodes),
        info=dict(m.info),
        action_dim=m.action_dim,
    )


class _MetaFile(Schema):
    """The schema of ``meta.json`` (what :meth:`DatasetMeta.to_dict` writes)."""

    format: Literal["vote-ctrl-demos"]
    version: Literal[1]
    image_size: ImageSize
    wrist_image_size: ImageSize | None = None
    proprio_dim: Annotated[int, Field(ge=0)]
    action_dim: Annotated[int, Field(ge=1)] = ACTION_DIM
    action_convention: str = "bridge"
    control_hz: Positive | None = None
    num_episodes: Annotated[int, Field(ge=0)]
    num_steps: Annotated[int, Field(ge=0)]
    info: dict[str, Any] = Field(default_factory=dict)
    episodes: list[EpisodeInfo]


class DemoDataset:
    """Read access to a dataset directory (episodes loaded on demand and validated)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.meta = read_meta(self.root)

    def __len__(self) -> int:
        return len(self.meta.episodes)

    @property
    def instructions(self) -> list[str]:
        return [e.instruction for e in self.meta.episodes]

    def episode(self, i: int) -> Demonstration:
        """Load episode ``i`` (``np.load(allow_pickle=False)``), checked against meta.json."""
        info = self.meta.episodes[i]
        path = self.root / info.file
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as e:
            raise DatasetError(path, f"cannot read episode: {e}") from None
        missing = {"images", "proprio", "actions"} - set(arrays)
        if missing:
            raise DatasetError(path, f"missing arrays {sorted(missing)}")
        ep = Demonstration(
            images=arrays["images"],
            proprio=arrays["proprio"],
            actions=arrays["actions"],
            instruction=info.instruction,
            task=info.task,
            seed=info.seed,
            success=info.success,
            extras={k[6:]: v for k, v in arrays.items() if k.startswith("extra_")},
            wrist_images=arrays.get("wrist_images"),
        )
        t = info.length
        h, w = self.meta.image_size
        if self.meta.wrist_image_size is not None:
            wh, ww = self.meta.wrist_image_size
            wi = ep.wrist_images
            if wi is None or wi.dtype != np.uint8 or wi.shape != (t, wh, ww, 3):
                got = "missing" if wi is None else f"{wi.dtype} {wi.shape}"
                raise DatasetError(
                    path,
                    f"wrist_images must be uint8 [{t}, {wh}, {ww}, 3] "
                    f"(meta.json wrist_image_size), got {got}",
                )
        if (
            ep.actions.shape != (t, self.meta.action_dim)
            or ep.images.shape != (t, h, w, 3)
            or ep.images.dtype != np.uint8
            or ep.proprio.shape != (t, self.meta.proprio_dim)
        ):
            raise DatasetError(
                path,
                f"arrays do not match meta.json (T={t}, image {h}x{w}, "
                f"P={self.meta.proprio_dim}): images {ep.images.shape}, "
                f"proprio {ep.proprio.shape}, actions {ep.actions.shape}",
            )
        return ep

    def episodes(self, indices: Sequence[int] | None = None) -> list[Demonstration]:
        return [self.episode(i) for i in (range(len(self)) if indices is None else indices)]


# -- normalization -----------------------------------------------------------------------------


@dataclass(frozen=True)
class NormStats:
    """Normalization statistics (travel with the checkpoint).

    Attributes (float64 ``[D]`` for actions, ``[P]`` for proprio):
        q01, q99: 1st/99th percentiles of each action dim (bounds_q99).
        mean, std, min, max: of each action dim (informative; the safety layer may use them).
        mask: True for dims normalized by bounds_q99 (0..5), False for the gripper.
        proprio_mean, proprio_std: standardization of the proprio vector.
    """

    q01: np.ndarray
    q99: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    mask: np.ndarray
    proprio_mean: np.ndarray
    proprio_std: np.ndarray

    def to_dict(self) -> dict[str, list[float] | list[bool]]:
        return {k: getattr(self, k).tolist() for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NormStats:
        """Inverse of :meth:`to_dict` (``KeyError``/``ValueError`` on a bad entry)."""
        vals = {
            k: np.asarray(d[k], dtype=bool if k == "mask" else np.float64)
            for k in cls.__dataclass_fields__
        }
        dims = vals["q01"].shape
        for k in ("q01", "q99", "mean", "std", "min", "max", "mask"):
            if vals[k].ndim != 1 or vals[k].shape != dims or dims[0] < 2:
                raise ValueError(
                    f"normalization {k} must have one entry per action dim ({dims}), got "
                    f"shape {vals[k].shape}"
                )
        if vals["proprio_mean"].shape != vals["proprio_std"].shape:
            raise ValueError("proprio_mean and proprio_std differ in shape")
        for k, v in vals.items():
            if k != "mask" and not np.isfinite(v).all():
                raise ValueError(f"normalization {k} holds a non-finite value: {v.tolist()}")
        return cls(**vals)


def compute_stats(actions: np.ndarray, proprio: np.ndarray) -> NormStats:
    """Statistics of stacked ``actions [M, D]`` and ``proprio [M, P]`` (all steps)."""
    a = np.asarray(actions, dtype=np.float64)
    p = np.asarray(proprio, dtype=np.float64)
    return NormStats(
        q01=np.quantile(a, 0.01, axis=0),
        q99=np.quantile(a, 0.99, axis=0),
        mean=a.mean(0),
        std=a.std(0),
        min=a.min(0),
        max=a.max(0),
        mask=normalize_mask(a.shape[1]),
        proprio_mean=p.mean(0) if p.shape[1] else np.zeros(0),
        proprio_std=p.std(0) if p.shape[1] else np.zeros(0),
    )


def dataset_stats(episodes: Sequence[Demonstration]) -> NormStats:
    """:func:`compute_stats` over every step of ``episodes``."""
    return compute_stats(
        np.concatenate([e.actions for e in episodes]), np.concatenate([e.proprio for e in episodes])
    )


CONVERTED_SPACES = ("joint_relative", "joint_velocity")
"""Spaces a policy can be trained in from absolute joint recordings (``train --action-space``)."""


def chunk_targets(
    ep: Demonstration, chunk_size: int, space: str = "recorded", action_hz: float = 5.0
) -> np.ndarray:
    """The raw chunk targets ``[T, N, D]`` of every step of ``ep``: the recorded actions of
    steps ``t .. t + N - 1`` (the last repeated past the end), in ``space``: ``recorded`` as
    they are; from absolute joint targets ``joint_relative`` subtracts the joints observed at
    ``t`` (``proprio[t, :D - 1]``, rad) and ``joint_velocity`` differences them from those
    joints, times ``action_hz`` (rad/s). The gripper (the last dim) stays as recorded."""
    t = ep.length
    idx = np.minimum(np.arange(t)[:, None] + np.arange(chunk_size)[None, :], t - 1)
    w = np.array(ep.actions[idx], dtype=np.float64)  # [T, N, D]
    if space == "recorded":
        return w
    n = w.shape[2] - 1
    q_obs = np.asarray(ep.proprio[:, :n], dtype=np.float64)[:, None, :]  # [T, 1, n]
    if space == "joint_relative":
        w[:, :, :n] -= q_obs
    elif space == "joint_velocity":
        q = w[:, :, :n].copy()
        w[:, :, :n] = np.diff(np.concatenate([q_obs, q], axis=1), axis=1) * action_hz
    else:
        raise ValueError(f"unknown training action space {space!r}")
    return w


def chunk_stats(
    episodes: Sequence[Demonstration], chunk_size: int, space: str, action_hz: float
) -> NormStats:
    """:func:`compute_stats` of the chunk targets in ``space`` (every in-episode window row):
    the statistics a policy answering in a converted space is normalized with."""
    rows = []
    for ep in episodes:
        w = chunk_targets(ep, chunk_size, space, action_hz)
        valid = (np.arange(ep.length)[:, None] + np.arange(chunk_size)[None, :]) < ep.length
        rows.append(w[valid])
    return compute_stats(np.concatenate(rows), np.concatenate([e.proprio for e in episodes]))


def normalize_actions(a: np.ndarray, stats: NormStats) -> np.ndarray:
    """bounds_q99: ``clip(2 (a - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)`` on masked dims.

    ``a [..., D]``; the gripper passes through; a dim with q01 == q99 normalizes to 0.
    """
    a = np.asarray(a, dtype=np.float64)
    lo, hi = stats.q01, stats.q99
    n = np.clip(2.0 * (a - lo) / (hi - lo + 1e-8) - 1.0, -1.0, 1.0)
    n = np.where(lo == hi, 0.0, n)
    return np.where(stats.mask, n, a)


def unnormalize_actions(n: np.ndarray, stats: NormStats) -> np.ndarray:
    """Inverse on masked dims: ``0.5 (n + 1) (q99 - q01 + 1e-8) + q01``; gripper passes."""
    n = np.asarray(n, dtype=np.float64)
    lo, hi = stats.q01, stats.q99
    return np.where(stats.mask, 0.5 * (n + 1.0) * (hi - lo + 1e-8) + lo, n)


def normalize_proprio(p: np.ndarray, stats: NormStats) -> np.ndarray:
    """``(p - mean) / (std + 1e-6)``, ``p [..., P]``."""
    return (np.asarray(p, dtype=np.float64) - stats.proprio_mean) / (stats.proprio_std + 1e-6)


# -- the torch dataset of chunks ---------------------------------------------------------------


@dataclass(frozen=True)
class Batch:
    """A collated batch (every tensor on the CPU).

    images uint8 ``[B, H, W, 3]`` (``[B, 2, H, W, 3]`` with the wrist view); prompt_ids
    int64 ``[B, L]`` (right-padded with ``<pad>``);
    act_index int64 ``[B]`` column of ``<ACT>``; proprio float32 ``[B, P]`` (normalized);
    actions float32 ``[B, N, D]`` normalized; action_mask bool ``[B, N]``; aux float32
    ``[B, D]`` standardized auxiliary targets (None unless the dataset was built with them);
    delay int64 ``[B]`` committed-prefix lengths (None: no conditioning; their steps are already
    out of ``action_mask``) or, for a future-state batch, how many steps ahead each row's
    proprio joints and targets are.
    """

    images: torch.Tensor
    prompt_ids: torch.Tensor
    act_index: torch.Tensor
    proprio: torch.Tensor
    actions: torch.Tensor
    action_mask: torch.Tensor
    aux: torch.Tensor | None = None
    delay: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.images.shape[0])


class ChunkDataset(torch.utils.data.Dataset):
    """Every step of the given episodes as a training sample.

    Item ``i`` is a tuple ``(image uint8 [H, W, 3], prompt ids int64 [L_i], proprio float32 [P],
    actions float32 [N, D] normalized, action_mask bool [N])`` (see the module docstring for
    the padding at episode ends). Everything is normalized once at construction.

    ``aux_key`` names an episode extra (e.g. ``"target"``) to serve as standardized auxiliary
    targets ``(x - mean) / std`` with ``aux_norm = (mean, std)`` (in :meth:`batch` only).

    ``wrist=True`` stacks each step's camera and wrist images: images ``[2, H, W, 3]``.
    ``space`` / ``action_hz``: the targets' space (:func:`chunk_targets`).
    ``ahead=True`` (future-state conditioning): :meth:`batch`'s ``delays`` shift each sample's
    proprio joints and its target chunk that many steps forward in its episode (the image,
    the gripper opening and the auxiliary targets stay the sample's own).
    """

    def __init__(
        self,
        episodes: Sequence[Demonstration],
        tokenizer: Tokenizer,
        stats: NormStats,
        chunk_size: int,
        *,
        pad: PadMode = "mask",
        aux_key: str | None = None,
        aux_norm: tuple[np.ndarray, np.ndarray] | None = None,
        wrist: bool = False,
        space: str = "recorded",
        action_hz: float = 5.0,
        ahead: bool = False,
    ) -> None:
        if pad not in ("mask", "repeat"):
            raise ValueError(f"pad must be 'mask' or 'repeat', got {pad!r}")
        if not episodes:
            raise ValueError("ChunkDataset needs at least one episode")
        self.chunk_size = chunk_size
        self.ahead = ahead
        last: list[np.ndarray] = []  # per sample: the index of its episode's last step
        images: list[np.ndarray] = []
        proprio: list[np.ndarray] = []
        actions: list[np.ndarray] = []
        masks: list[np.ndarray] = []
        prompt_of: list[np.ndarray] = []
        prompts: list[torch.Tensor] = []
        cache: dict[str, int] = {}
        for ep in episodes:
            t = ep.length
            idx = np.arange(t)[:, None] + np.arange(chunk_size)[None, :]  # [T, N]
            valid = idx < t
            actions.append(
                normalize_actions(chunk_targets(ep, chunk_size, space, action_hz), stats)
            )
            masks.append(valid if pad == "mask" else np.ones_like(valid))
            if wrist:
                if ep.wrist_images is None:
                    raise ValueError(f"episode (seed {ep.seed}) has no wrist images")
                images.append(np.stack([ep.images, ep.wrist_images], axis=1))
            else:
                images.append(ep.images)
            proprio.append(normalize_proprio(ep.proprio, stats))
            if ep.instruction not in cache:
                cache[ep.instruction] = len(prompts)
                prompts.append(torch.tensor(tokenizer.encode_prompt(ep.instruction)))
            prompt_of.append(np.full(t, cache[ep.instruction]))
            last.append(np.full(t, sum(len(a) for a in actions) - 1, dtype=np.int64))
        self.images = torch.from_numpy(np.concatenate(images))
        self.proprio = torch.from_numpy(np.concatenate(proprio)).float()
        self.actions = torch.from_numpy(np.concatenate(actions)).float()
        self.action_mask = torch.from_numpy(np.concatenate(masks))
        self.prompts = prompts
        self.prompt_of = np.concatenate(prompt_of)
        self.last = np.concatenate(last)
        self.aux: torch.Tensor | None = None
        if aux_key is not None:
            if aux_norm is None:
                raise ValueError("aux_key needs aux_norm = (mean, std)")
            raw = aux_targets(episodes, aux_key)
            mean, std = (np.asarray(v, dtype=np.float64) for v in aux_norm)
            self.aux = torch.from_numpy((raw - mean) / (std + 1e-6)).float()

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        return (
            self.images[i],
            self.prompts[self.prompt_of[i]],
            self.proprio[i],
            self.actions[i],
            self.action_mask[i],
        )

    def batch(self, indices: Sequence[int] | np.ndarray, delays: np.ndarray | None = None) -> Batch:
        """Collate the samples ``indices`` (faster than collating ``__getitem__`` items).

        ``delays [B]`` (committed-prefix training): sample b's first ``delays[b]`` actions are
        the given prefix, so they leave its ``action_mask``. With ``ahead`` they are the steps
        the proprio joints and targets are taken ahead, cut at the episode's last step (the
        batch's ``delay`` says what was used).
        """
        idx = torch.as_tensor(np.asarray(indices, dtype=np.int64))
        prompts = [self.prompts[j] for j in self.prompt_of[idx.numpy()]]
        src = idx  # where proprio joints and targets come from
        mask = self.action_mask[idx]
        delay = None
        proprio = self.proprio[idx]
        if delays is not None:
            delay = torch.as_tensor(np.asarray(delays, dtype=np.int64))
            if delay.shape != idx.shape:
                raise ValueError(f"delays {tuple(delay.shape)} for {len(idx)} samples")
            if self.ahead:
                delay = torch.minimum(delay, torch.as_tensor(self.last[idx.numpy()]) - idx)
                src = idx + delay
                mask = self.action_mask[src]
                proprio = proprio.clone()
                proprio[:, :-1] = self.proprio[src, :-1]  # joints ahead, the gripper measured
            else:
                mask = mask & (torch.arange(mask.shape[1])[None, :] >= delay[:, None])
        return Batch(
            images=self.images[idx],
            proprio=proprio,
            actions=self.actions[src],
            action_mask=mask,
            aux=None if self.aux is None else self.aux[idx],
            delay=delay,
            **pad_prompts(prompts),
        )


def aux_targets(episodes: Sequence[Demonstration], keys: str) -> np.ndarray:
    """The episodes' ``extra_<key>`` arrays for the comma-separated ``keys``, side by side,
    stacked to float64 ``[M, D]`` (M = all steps, D = the sum of their widths).

    Raises :class:`DatasetError` naming the first episode that lacks an array, has a length
    other than its T, a different width, or non-finite values.
    """
    names = [k.strip() for k in keys.split(",") if k.strip()]
    if not names:
        raise ValueError(f"no auxiliary keys in {keys!r}")
    rows: list[np.ndarray] = []
    for ep in episodes:
        where = f"episode seed {ep.seed}"
        parts = []
        for key in names:
            a = ep.extras.get(key)
            if a is None:
                raise DatasetError(
                    where,
                    f"no extra_{key} array (recollect with this version "
                    "of `vote-ctrl collect`, or train without "
                    "--aux-weight)",
                )
            a = np.asarray(a, dtype=np.float64)
            if a.ndim == 1:
                a = a[:, None]
            if a.ndim != 2 or a.shape[0] != ep.length:
                raise DatasetError(where, f"extra_{key} must be [{ep.length}, D], got {a.shape}")
            if not np.isfinite(a).all():
                raise DatasetError(where, f"extra_{key} contains NaN or inf")
            parts.append(a)
        row = np.concatenate(parts, axis=1)
        if rows and row.shape[1] != rows[0].shape[1]:
            raise DatasetError(
                where,
                f"extra_{keys} have width {row.shape[1]}, earlier episodes {rows[0].shape[1]}",
            )
        rows.append(row)
    return np.concatenate(rows)


def pad_prompts(prompts: Sequence[torch.Tensor]) -> dict[str, torch.Tensor]:
    """Right-pad prompts to ``prompt_ids [B, L]``; ``act_index [B]`` = last real column."""
    lengths = torch.tensor([len(p) for p in prompts])
    out = torch.full((len(prompts), int(lengths.max())), PAD_ID, dtype=torch.long)
    for r, p in enumerate(prompts):
        out[r, : len(p)] = p
    return {"prompt_ids": out, "act_index": lengths - 1}


def collate(items: Sequence[tuple[torch.Tensor, ...]]) -> Batch:
    """``collate_fn`` for a ``torch.utils.data.DataLoader`` over :class:`ChunkDataset`."""
    images, prompts, proprio, actions, masks = zip(*items, strict=True)
    return Batch(
        images=torch.stack(images),
        proprio=torch.stack(proprio),
        actions=torch.stack(actions),
        action_mask=torch.stack(masks),
        **pad_prompts(prompts),
    )


def split_episodes(
    num_episodes: int, val_fraction: float, seed: int
) -> tuple[list[int], list[int]]:
    """Seeded split by episode: ``(train, val)`` index lists (val has >= 1 episode when
    ``val_fraction > 0`` and there are at least 2 episodes)."""
    perm = np.random.default_rng(seed).permutation(num_episodes)
    n_val = 0
    if val_fraction > 0 and num_episodes >= 2:
        n_val = min(max(round(num_episodes * val_fraction), 1), num_episodes - 1)
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())
