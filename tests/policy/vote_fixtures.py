"""Tiny synthetic demonstrations and model sizes shared by the VOTE policy tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vote_ctrl.policy.vote.data import DatasetWriter
from vote_ctrl.policy.vote.model import ModelConfig
from vote_ctrl.policy.vote.tokenizer import Tokenizer

IMAGE = 16
PROPRIO = 7
INSTRUCTIONS = ("pick up the red cube", "put the spoon on the towel")

# ModelConfig / TrainConfig architecture fields of a model that trains in milliseconds
TINY_ARCH: dict[str, Any] = {
    "hidden_size": 32,
    "num_layers": 2,
    "num_heads": 2,
    "patch_size": 4,
    "stem_channels": 8,
    "head_blocks": 2,
    "max_text_len": 12,
}


def tiny_tokenizer() -> Tokenizer:
    return Tokenizer.from_texts(INSTRUCTIONS, max_len=TINY_ARCH["max_text_len"])


def tiny_config(head: str = "bottleneck", chunk_size: int = 4, **kw: Any) -> ModelConfig:
    fields = {**TINY_ARCH, "image_size": IMAGE, "proprio_dim": PROPRIO, **kw}
    return ModelConfig(
        vocab_size=tiny_tokenizer().size + 256,
        head=head,  # type: ignore[arg-type]
        chunk_size=1 if head == "ar" else chunk_size,
        **fields,
    )


def synthetic_episode(
    rng: np.random.Generator, length: int, task: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images whose colour encodes the task; actions a smooth function of the step and task."""
    t = np.arange(length)[:, None]
    images = rng.integers(0, 40, (length, IMAGE, IMAGE, 3), dtype=np.uint8)
    images[:, :, :, task % 3] += np.uint8(150)
    proprio = np.concatenate([np.sin(0.1 * t + np.arange(6)), (t > length // 2) * 1.0], axis=1)
    actions = np.zeros((length, 7))
    actions[:, :6] = 0.02 * np.sin(0.3 * t + task + np.arange(6)) + 0.002 * rng.standard_normal(
        (length, 6)
    )
    actions[:, 6] = (t[:, 0] < length // 2).astype(float)
    return images, proprio, actions


def write_dataset(root: Path, episodes: int = 6, length: int = 12, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    with DatasetWriter(
        root,
        image_size=(IMAGE, IMAGE),
        proprio_dim=PROPRIO,
        control_hz=5.0,
        info={"source": "synthetic test data"},
    ) as w:
        for e in range(episodes):
            task = e % 2
            images, proprio, actions = synthetic_episode(rng, length + e % 3, task)
            w.add_episode(
                images,
                proprio,
                actions,
                instruction=INSTRUCTIONS[task],
                task=f"task{task}",
                seed=seed * 100 + e,
            )
    return root


def tiny_train_config(dataset: Path, out: Path, **kw: Any) -> Any:
    """A TrainConfig of a tiny model that trains in seconds on :func:`write_dataset`'s data."""
    from vote_ctrl.policy.vote.train import TrainConfig

    base: dict[str, Any] = {
        "chunk_size": 4,
        "steps": 6,
        "batch_size": 8,
        "lr": 2e-3,
        "warmup_steps": 2,
        "val_every": 3,
        "save_every": 3,
        **TINY_ARCH,
    }
    return TrainConfig.from_flat(dataset=str(dataset), out_dir=str(out), **{**base, **kw})
