"""What a checkpoint directory says about its policy, read from ``config.json`` alone: no torch.

The control process needs a checkpoint's chunk size, image sizes and camera to set up a run,
but in process mode the model itself is loaded only in the policy worker
(:mod:`vote_ctrl.runtime.worker`); importing torch in the control process would cost a second
of start-up and a large heap for nothing. :func:`read_policy_info` checks the format and
version like :func:`vote_ctrl.policy.vote.checkpoint.load_checkpoint` does (the full checks,
weights included, run when the worker loads it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.schema import ImageSize, NonEmptyStr, Schema, read_json, validate

FORMAT = "vote-ctrl-policy"
VERSION = 1
CONFIG_FILE = "config.json"


class CheckpointError(VoteCtrlError):
    """A checkpoint directory is missing, corrupt or does not match the model it describes."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


def _read_json(path: Path) -> dict[str, Any]:
    return read_json(path, _config_error)


class _Tokenizer(Schema):
    type: Literal["word"]
    vocab: list[str]
    max_len: Annotated[int, Field(ge=3)]


_Finite = Annotated[float, Field(allow_inf_nan=False)]
"""A statistic must be a real number: a NaN scale would turn every chunk into NaN."""
_PerDim = Annotated[list[_Finite], Field(min_length=2, max_length=64)]
"""One number per action dimension (as many as the model's ``action_dim``: checked on load)."""
_MaskPerDim = Annotated[list[bool], Field(min_length=2, max_length=64)]


class _Normalization(Schema):
    method: Literal["bounds_q99"] = "bounds_q99"
    q01: _PerDim
    q99: _PerDim
    mean: _PerDim
    std: _PerDim
    min: _PerDim
    max: _PerDim
    mask: _MaskPerDim
    proprio_mean: list[_Finite]
    proprio_std: list[_Finite]


class _Weights(Schema):
    file: NonEmptyStr
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
    num_params: Annotated[int, Field(ge=1)]


class CheckpointFile(Schema):
    """The schema of a checkpoint's ``config.json`` (what ``save_checkpoint`` writes). The
    ``model`` table is the model's own section (``ModelConfig``), validated where torch is."""

    format: Literal["vote-ctrl-policy"]
    version: Literal[1]
    vote_ctrl_version: str
    model: dict[str, Any]
    head: str
    chunk_size: Annotated[int, Field(ge=1)]
    image_size: ImageSize
    proprio_dim: Annotated[int, Field(ge=0)]
    action_dim: Annotated[int, Field(ge=1)]
    action_convention: str
    act_position: str
    tokenizer: _Tokenizer
    normalization: _Normalization
    training: dict[str, Any] = Field(default_factory=dict)
    weights: _Weights


def _config_error(source: str, key: str, problem: str) -> CheckpointError:
    return CheckpointError(source, f"{key}: {problem}" if key else problem)


def read_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check ``<path>/config.json`` (format, version, then its schema,
    :class:`CheckpointFile`); returns the parsed dict."""
    root = Path(path)
    if not root.is_dir():
        raise CheckpointError(root, "not a checkpoint directory (does not exist or is a file)")
    cfg_path = root / CONFIG_FILE
    if not cfg_path.is_file():
        hints = [s for s in ("best", "last") if (root / s / CONFIG_FILE).is_file()]
        hint = (
            f"; this looks like a training output directory, pass {root / hints[0]}"
            if hints
            else ""
        )
        raise CheckpointError(cfg_path, f"missing{hint}")
    d = _read_json(cfg_path)
    if d.get("format") != FORMAT:
        raise CheckpointError(cfg_path, f"not a {FORMAT} config (format={d.get('format')!r})")
    if d.get("version") != VERSION:
        raise CheckpointError(
            cfg_path,
            f"unsupported checkpoint version {d.get('version')!r} "
            f"(this build reads version {VERSION})",
        )
    validate(CheckpointFile, d, source=str(cfg_path), prefix="", error=_config_error)
    return d


@dataclass(frozen=True)
class PolicyInfo:
    """What a run needs to know of a checkpoint before the worker loads it.

    Attributes:
        path: the checkpoint directory.
        chunk_size: actions per call.
        image_size: ``(height, width)`` of the camera image, px.
        wrist_size: ``(height, width)`` of the wrist image, or None (no wrist view).
        camera: the scene camera the training data was recorded from (None: unknown).
        proprio_dim: length of the proprio vector the model reads (0: none).
        max_delay: committed actions the model is conditioned on (0: not conditioned).
        state_ahead: steps ahead its proprio may be rolled forward (0: not conditioned).
    """

    path: Path
    chunk_size: int
    image_size: tuple[int, int]
    wrist_size: tuple[int, int] | None
    camera: str | None
    proprio_dim: int
    max_delay: int = 0
    state_ahead: int = 0
    action_space: str = "ee_delta"
    """What its actions mean (its dataset's ``action_space``; Bridge deltas when unsaid)."""
    rotation: str = "rpy"
    """``ee_pose``: how its rotation is written (its dataset's ``rotation``)."""


def read_policy_info(path: str | os.PathLike[str]) -> PolicyInfo:
    """The :class:`PolicyInfo` of checkpoint ``path``; CheckpointError naming what is wrong."""
    root = Path(path)
    d = read_config(root)
    cfg_path = root / CONFIG_FILE
    try:
        model = d["model"]
        chunk = int(model["chunk_size"])
        size = int(model["image_size"])
        wrist = int(model.get("wrist_patch_size", 0))
        proprio = int(model.get("proprio_dim", 0))
        max_delay = int(model.get("max_delay", 0))
        state_ahead = int(model.get("state_ahead", 0))
        info = (d.get("training") or {}).get("dataset_info") or {}
        camera = info.get("camera")
        space = str(info.get("action_space") or "ee_delta")
        rotation = str(info.get("rotation") or "rpy")
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(cfg_path, f"malformed entry: {e!r}") from None
    if chunk < 1 or size < 1:
        raise CheckpointError(cfg_path, f"chunk_size {chunk} and image_size {size} must be >= 1")
    if space not in ("ee_delta", "ee_pose", "joint_position", "joint_relative", "joint_velocity"):
        raise CheckpointError(cfg_path, f"training.dataset_info.action_space: unknown {space!r}")
    if rotation not in ("rpy", "axis_angle", "quat", "rot6d"):
        raise CheckpointError(cfg_path, f"training.dataset_info.rotation: unknown {rotation!r}")
    return PolicyInfo(
        root,
        chunk,
        (size, size),
        (size, size) if wrist else None,
        str(camera) if camera is not None else None,
        proprio,
        max_delay,
        state_ahead,
        space,
        rotation,
    )
