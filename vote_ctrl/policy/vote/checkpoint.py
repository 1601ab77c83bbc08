"""Checkpoint directories: weights in safetensors, everything else in JSON; no pickle anywhere.

```
<ckpt>/
  model.safetensors       model weights (float32), keys = VoteModel.state_dict() names
  config.json             format + version, architecture (ModelConfig), head, chunk size, image
                          size, tokenizer vocabulary, normalization statistics, training
                          command/args/step, and the sha256 + parameter count of the weights
  optimizer.safetensors   (training checkpoints) AdamW moments per parameter, the torch RNG
  train_state.json        (training checkpoints) step, optimizer hyper-parameters, sha256 of
                          optimizer.safetensors, best validation so far
```

Loading checks, in order, and raises :class:`CheckpointError` naming the file and the problem:
the directory and files exist; ``config.json`` is valid JSON of the right format and version;
the architecture, tokenizer and statistics entries are well formed and consistent; the weights
file's sha256 matches ``config.json`` (a flipped byte anywhere is caught here); the safetensors
header parses; the key set equals the model's (missing / unexpected keys listed); every shape
and dtype matches.

A directory is written as a whole: into a temporary sibling, then renamed into place, so a
reader never sees a mix of old and new files.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from vote_ctrl import __version__
from vote_ctrl.policy.vote.data import NormStats
from vote_ctrl.policy.vote.meta import (
    CONFIG_FILE,
    FORMAT,
    VERSION,
    CheckpointError,
    _read_json,
    read_config,
)
from vote_ctrl.policy.vote.model import ModelConfig, VoteModel
from vote_ctrl.policy.vote.tokenizer import Tokenizer

WEIGHTS_FILE = "model.safetensors"
OPTIMIZER_FILE = "optimizer.safetensors"
TRAIN_STATE_FILE = "train_state.json"
_RNG_KEY = "rng/torch"


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model (eval mode) and what travels with it."""

    path: Path
    model: VoteModel
    config: ModelConfig
    tokenizer: Tokenizer
    stats: NormStats
    training: dict[str, Any] = field(default_factory=dict)


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# -- saving ------------------------------------------------------------------------------------


def _optimizer_tensors(
    model: VoteModel, optimizer: torch.optim.Optimizer
) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    names = {id(p): n for n, p in model.named_parameters()}
    tensors: dict[str, torch.Tensor] = {}
    groups: list[dict[str, Any]] = []
    for g in optimizer.param_groups:
        hyper = {k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items() if k != "params"}
        hyper["params"] = [names[id(p)] for p in g["params"]]
        groups.append(hyper)
        for p in g["params"]:
            for k, v in optimizer.state.get(p, {}).items():
                tensors[f"{names[id(p)]}/{k}"] = v.detach().clone().contiguous()
    return tensors, groups


def _convention(training: dict[str, Any]) -> str:
    """The human-readable ``action_convention`` of a checkpoint (what reads it: people)."""
    space = str((training.get("dataset_info") or {}).get("action_space") or "ee_delta")
    if space == "ee_delta":
        return "bridge [dx, dy, dz, droll, dpitch, dyaw, gripper], gripper 1=open"
    return f"{space} (training.dataset_info.action_space), the gripper open fraction last"


def save_checkpoint(
    path: str | os.PathLike[str],
    model: VoteModel,
    tokenizer: Tokenizer,
    stats: NormStats,
    *,
    training: dict[str, Any] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    train_state: dict[str, Any] | None = None,
) -> Path:
    """Write the checkpoint directory ``path`` (replacing an existing one as a whole).

    ``training``: provenance stored in ``config.json`` (command line, args, step, metrics).
    ``optimizer`` + ``train_state``: also write the resumable training state; the current
    torch RNG state is saved with it.
    """
    path = Path(path)
    cfg = model.cfg
    if tokenizer.size > cfg.text_vocab_limit:
        raise ValueError(
            f"tokenizer has {tokenizer.size} tokens, model text vocabulary {cfg.text_vocab_limit}"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(tmp / WEIGHTS_FILE), metadata={"format": FORMAT})
    config = {
        "format": FORMAT,
        "version": VERSION,
        "vote_ctrl_version": __version__,
        "model": cfg.to_dict(),
        "head": cfg.head,
        "chunk_size": cfg.chunk_size,
        "image_size": [cfg.image_size, cfg.image_size],
        "proprio_dim": cfg.proprio_dim,
        "action_dim": cfg.action_dim,
        "action_convention": _convention(training or {}),
        "act_position": "the <ACT> token itself (last prompt position)",
        "tokenizer": tokenizer.to_dict(),
        "normalization": {"method": "bounds_q99", **stats.to_dict()},
        "training": training or {},
        "weights": {
            "file": WEIGHTS_FILE,
            "sha256": sha256_file(tmp / WEIGHTS_FILE),
            "num_params": sum(v.numel() for v in state.values()),
        },
    }
    (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=1), encoding="utf-8")
    if optimizer is not None:
        tensors, groups = _optimizer_tensors(model, optimizer)
        tensors[_RNG_KEY] = torch.get_rng_state()
        save_file(tensors, str(tmp / OPTIMIZER_FILE), metadata={"format": FORMAT})
        ts = {
            "format": FORMAT,
            "version": VERSION,
            **(train_state or {}),
            "param_groups": groups,
            "optimizer_sha256": sha256_file(tmp / OPTIMIZER_FILE),
        }
        (tmp / TRAIN_STATE_FILE).write_text(json.dumps(ts, indent=1), encoding="utf-8")
    old = path.parent / f".{path.name}.old-{os.getpid()}"
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
    return path


# -- loading -----------------------------------------------------------------------------------


def load_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Load and validate a checkpoint directory (see the module docstring for the checks)."""
    root = Path(path)
    d = read_config(root)
    cfg_path = root / CONFIG_FILE
    try:
        cfg = ModelConfig.from_dict(d["model"])
        tokenizer = Tokenizer.from_dict(d["tokenizer"])
        stats = NormStats.from_dict(d["normalization"])
    except ValueError as e:  # the schema passed (read_config): what is left is consistency
        raise CheckpointError(cfg_path, str(e)) from None
    expected_sha = str(d["weights"]["sha256"])
    if tokenizer.size > cfg.text_vocab_limit:
        raise CheckpointError(
            cfg_path,
            f"tokenizer has {tokenizer.size} tokens but the model's "
            f"text vocabulary holds {cfg.text_vocab_limit}",
        )
    if stats.q01.shape != (cfg.action_dim,) or int(d["action_dim"]) != cfg.action_dim:
        raise CheckpointError(
            cfg_path,
            f"action statistics have {stats.q01.shape[0]} entries and action_dim says "
            f"{d['action_dim']}, model expects {cfg.action_dim}",
        )
    if cfg.proprio_dim and stats.proprio_mean.shape != (cfg.proprio_dim,):
        raise CheckpointError(
            cfg_path,
            f"proprio statistics have {stats.proprio_mean.shape} "
            f"entries, model expects {cfg.proprio_dim}",
        )
    if tokenizer.max_len > cfg.max_text_len:
        raise CheckpointError(
            cfg_path,
            f"tokenizer max_len {tokenizer.max_len} exceeds the "
            f"model's max_text_len {cfg.max_text_len}",
        )
    w_path = root / WEIGHTS_FILE
    if not w_path.is_file():
        raise CheckpointError(w_path, "missing")
    actual_sha = sha256_file(w_path)
    if actual_sha != expected_sha:
        raise CheckpointError(
            w_path,
            f"sha256 mismatch: file has {actual_sha[:16]}..., "
            f"config.json expects {expected_sha[:16]}... (corrupt or replaced)",
        )
    try:
        state = load_file(str(w_path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(w_path, f"unreadable safetensors file: {e}") from None
    model = VoteModel(cfg)
    check_state_dict(w_path, model.state_dict(), state)
    model.load_state_dict(state, strict=True)
    model.eval()
    return Checkpoint(
        path=root,
        model=model,
        config=cfg,
        tokenizer=tokenizer,
        stats=stats,
        training=dict(d.get("training") or {}),
    )


def check_state_dict(
    where: Path, expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor]
) -> None:
    """Raise :class:`CheckpointError` unless ``got`` has exactly ``expected``'s keys, shapes
    and dtypes (the message lists up to 5 offending keys)."""
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        raise CheckpointError(where, "; ".join(parts) + " (architecture does not match)")
    bad = [
        f"{k}: {tuple(got[k].shape)} {got[k].dtype}, expected {tuple(v.shape)} {v.dtype}"
        for k, v in expected.items()
        if got[k].shape != v.shape or got[k].dtype != v.dtype
    ]
    if bad:
        raise CheckpointError(where, "shape/dtype mismatch: " + "; ".join(bad[:5]))


def load_training_state(
    path: str | os.PathLike[str], model: VoteModel, optimizer: torch.optim.Optimizer
) -> dict[str, Any]:
    """Restore the optimizer (moments, hyper-parameters) and the torch RNG from ``path``.

    ``model`` must already hold the checkpoint's weights. Returns ``train_state.json``.
    """
    root = Path(path)
    ts_path = root / TRAIN_STATE_FILE
    ts = _read_json(ts_path)
    if ts.get("format") != FORMAT or ts.get("version") != VERSION:
        raise CheckpointError(ts_path, f"not a version {VERSION} {FORMAT} training state")
    o_path = root / OPTIMIZER_FILE
    if not o_path.is_file():
        raise CheckpointError(o_path, "missing (not a resumable training checkpoint)")
    if sha256_file(o_path) != ts.get("optimizer_sha256"):
        raise CheckpointError(o_path, "sha256 mismatch with train_state.json (corrupt)")
    try:
        tensors = load_file(str(o_path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(o_path, f"unreadable safetensors file: {e}") from None
    params = dict(model.named_parameters())
    try:
        groups = ts["param_groups"]
        order = [n for g in groups for n in g["params"]]
        if sorted(order) != sorted(params):
            raise CheckpointError(ts_path, "optimizer parameters do not match the model")
        index = {n: i for i, n in enumerate(order)}
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, v in tensors.items():
            if key == _RNG_KEY:
                continue
            name, _, slot = key.rpartition("/")
            if name not in index:
                raise CheckpointError(o_path, f"state for unknown parameter {name!r}")
            state.setdefault(index[name], {})[slot] = v
        sd = {
            "state": state,
            "param_groups": [
                {
                    **{k: (tuple(v) if k == "betas" else v) for k, v in g.items() if k != "params"},
                    "params": [index[n] for n in g["params"]],
                }
                for g in groups
            ],
        }
        optimizer.load_state_dict(sd)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(ts_path, f"cannot restore the optimizer: {e!r}") from None
    if _RNG_KEY in tensors:
        torch.set_rng_state(tensors[_RNG_KEY])
    return ts
