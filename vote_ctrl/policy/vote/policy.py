"""``VotePolicy``: a trained checkpoint behind the ``Policy`` protocol (docs/design.md,
'Policies and ensembles').

``predict(obs)`` takes the observation's camera image (uint8 ``[S, S, 3]`` exactly at
``image_size``: the simulator renders at that size; nothing is resized here, a wrong size is an
error), its instruction and (if the model uses it) its proprio vector, and returns the chunk
``[chunk_size, D]`` float64, unnormalized, in the action space it was trained in (D = 7 for
Bridge deltas ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``): every dim but the gripper
clipped to [-1, 1] in normalized space, then unnormalized with the checkpoint's bounds_q99
statistics; the gripper (the last dim) clipped to [0, 1] (1 = open). A checkpoint
with a wrist view also needs ``obs.images["wrist"]`` (uint8 ``[S, S, 3]``, the same
instant; the simulator's ``SimInputs`` renders it when ``wrist_size`` is set).

A prefix-conditioned checkpoint (``max_delay > 0``) also reads ``obs.committed``: the actions
already committed for the steps its inference overlaps (up to ``max_delay`` of them are
normalized and given to the model; none committed = delay 0). Its actions ``0..d-1`` are then
the committed ones, returned as given.

A future-state checkpoint (``state_ahead > 0``) reads the committed actions' count ``d`` when
the observation's proprio was rolled forward through them (``obs.rolled_forward``): it is
told ``d`` and its prediction starts at step ``obs.step + d``, so the chunk returned is the
committed actions followed by the first ``N - d`` predicted ones. With a measured proprio it
runs as an unconditioned model (``d = 0``).

VOTE checkpoints: one forward pass per call, ``chunk_size`` = N (8 or 16). Autoregressive
checkpoints: ``chunk_size`` = 1, each call decodes 7 tokens with 7 forward passes.

Threads: ``torch.set_num_threads`` is process-wide. The default ``num_threads=1`` keeps torch's
intra-op pool at one thread, so inference (on the planner thread) occupies at most one core
and never leaves OpenMP workers spin-waiting on the others: on a 2-core machine the control
loop and the physics keep the second core. Pass ``num_threads=None`` to leave torch's setting
alone (e.g. in a process that does nothing else).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import WRIST_CAMERA, Observation
from vote_ctrl.policy.vote.checkpoint import load_checkpoint
from vote_ctrl.policy.vote.data import (
    NormStats,
    normalize_actions,
    normalize_proprio,
    unnormalize_actions,
)
from vote_ctrl.policy.vote.model import VoteModel, encode_ahead, encode_commit
from vote_ctrl.policy.vote.tokenizer import Tokenizer


class PolicyInputError(VoteCtrlError):
    """An observation does not fit the policy (missing image, wrong size or dtype, proprio)."""


class VotePolicy:
    """A VOTE (or autoregressive-baseline) checkpoint as a :class:`Policy`.

    Attributes:
        chunk_size: N actions per call.  image_size: ``(S, S)`` the image must have, px.
        proprio_dim: length of ``obs.proprio`` required (0 = ignored).
        wrist_size: ``(S, S)`` of the wrist image the policy needs, or None (no wrist view).
        head: ``bottleneck`` | ``isotropic`` | ``ar``.  stats: normalization statistics.
        path: the checkpoint directory (None when built from a model in memory).
    """

    def __init__(self, ckpt_dir: str | os.PathLike[str], *, num_threads: int | None = 1) -> None:
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        ckpt = load_checkpoint(ckpt_dir)
        self._setup(ckpt.model, ckpt.tokenizer, ckpt.stats)
        self.path: Path | None = ckpt.path
        self.training = ckpt.training

    @classmethod
    def from_model(
        cls,
        model: VoteModel,
        tokenizer: Tokenizer,
        stats: NormStats,
        *,
        num_threads: int | None = None,
    ) -> VotePolicy:
        """Wrap a model in memory (benchmarks, tests); the model is put in eval mode."""
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self = cls.__new__(cls)
        self._setup(model, tokenizer, stats)
        self.path = None
        self.training = {}
        return self

    def _setup(self, model: VoteModel, tokenizer: Tokenizer, stats: NormStats) -> None:
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.stats = stats
        cfg = model.cfg
        self.chunk_size = cfg.chunk_size
        self.image_size = (cfg.image_size, cfg.image_size)
        self.wrist_size = self.image_size if cfg.num_views == 2 else None
        self.proprio_dim = cfg.proprio_dim
        self.max_delay = cfg.max_delay
        self.state_ahead = cfg.state_ahead
        self.action_dim = cfg.action_dim
        self.head = cfg.head
        self._prompt_text: str | None = None
        self._prompt_ids = torch.zeros(1, 0, dtype=torch.long)

    def _prompt(self, text: str) -> torch.Tensor:
        if text != self._prompt_text:  # the instruction rarely changes: tokenize once
            self._prompt_ids = torch.tensor([self.tokenizer.encode_prompt(text)])
            self._prompt_text = text
        return self._prompt_ids

    def _image(self, img: object, what: str) -> np.ndarray:
        s = self.image_size[0]
        if img is None:
            raise PolicyInputError(
                f"observation has no {what} (the VOTE policy needs an RGB image of {s}x{s})"
            )
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != (s, s, 3):
            got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise PolicyInputError(
                f"{what} must be uint8 [{s}, {s}, 3] (render at the "
                f"policy's image_size {s}x{s}), got {got}"
            )
        out = np.ascontiguousarray(img)
        return out if out.flags.writeable else out.copy()  # torch wants writable memory

    def _inputs(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor | None]:
        img = self._image(obs.image, "camera image")
        if self.wrist_size is not None:
            wrist = self._image(
                obs.images.get(WRIST_CAMERA), f"wrist image (images[{WRIST_CAMERA!r}])"
            )
            img = np.stack([img, wrist])
        image = torch.from_numpy(img)[None]
        if self.proprio_dim == 0:
            return image, None
        p = np.asarray(obs.proprio, dtype=np.float64)
        if p.shape != (self.proprio_dim,) or not np.isfinite(p).all():
            raise PolicyInputError(
                f"proprio must be {self.proprio_dim} finite values (joint "
                f"angles, rad, and gripper opening), got shape {p.shape}"
            )
        return image, torch.from_numpy(normalize_proprio(p, self.stats)).float()[None]

    def _committed(self, obs: Observation) -> np.ndarray:
        """The committed prefix this model is given: ``[d, D]``, d <= max_delay."""
        c = np.asarray(obs.committed, dtype=np.float64)
        d = self.action_dim
        if c.size == 0:
            return np.zeros((0, d))
        if c.ndim != 2 or c.shape[1] != d or not np.isfinite(c).all():
            raise PolicyInputError(
                f"committed actions must be finite [n, {d}] (as the policy's actions), got "
                f"{c.shape}"
            )
        return c[: self.max_delay or self.state_ahead]

    def _ahead(self, obs: Observation) -> np.ndarray:
        """The committed actions a future-state model starts after ``[d, D]`` (none unless the
        proprio was rolled forward through them)."""
        if not obs.rolled_forward:
            return np.zeros((0, self.action_dim))
        return self._committed(obs)

    def predict_normalized(self, obs: Observation) -> torch.Tensor:
        """The model's raw output for ``obs``: ``[chunk_size, D]`` float32, normalized."""
        image, proprio = self._inputs(obs)
        ids = self._prompt(obs.instruction)
        commit = None
        if self.max_delay:
            prefix = self._committed(obs)
            norm = torch.from_numpy(normalize_actions(prefix, self.stats)).float()[None]
            commit = encode_commit(norm, torch.tensor([prefix.shape[0]]), self.max_delay)
        elif self.state_ahead:
            commit = encode_ahead(torch.tensor([self._ahead(obs).shape[0]]), self.state_ahead)
        with torch.inference_mode():
            if self.model.cfg.is_ar:
                return self.model.generate_actions(image, proprio, ids)[0]
            return self.model.predict_chunk(image, proprio, ids, commit=commit)[0]

    def reset(self, seed: int = 0) -> None:
        """Nothing to reset: a call depends on its observation only."""

    def warm_up(self, obs: Observation, calls: int = 3) -> None:
        """Run ``calls`` forward passes on ``obs`` and discard them: torch's first calls
        allocate and pick kernels (the first one here takes ~10x a steady one). Stateless, so
        later outputs are unchanged."""
        for _ in range(calls):
            self.predict_normalized(obs)

    def predict(self, obs: Observation) -> np.ndarray:
        """Chunk ``[chunk_size, D]`` float64, unnormalized (the gripper last, clipped to
        [0, 1]); ``actions[i]`` is for step ``obs.step + i``."""
        out = self.predict_normalized(obs).numpy().astype(np.float64)
        out[:, :-1] = np.clip(out[:, :-1], -1.0, 1.0)
        actions = unnormalize_actions(out, self.stats)
        actions[:, -1] = np.clip(actions[:, -1], 0.0, 1.0)
        if self.max_delay:
            prefix = self._committed(obs)
            actions[: prefix.shape[0]] = prefix  # what will execute for those steps
        elif self.state_ahead:
            prefix = self._ahead(obs)
            d = prefix.shape[0]
            if d:  # predicted from step obs.step + d on: behind what executes until then
                actions = np.concatenate([prefix, actions[: actions.shape[0] - d]])
        return actions
