"""The settings of the VOTE policy's model and training runs: torch-free, so the CLI builds
its ``train`` flags from these fields (names, types, ranges, help text) without importing
torch, and a checkpoint's ``config.json`` is validated where torch is not loaded.

:class:`ModelConfig` is the architecture (stored in the checkpoint's ``config.json``);
:class:`TrainConfig` nests it with the run's settings (stored in ``training.args``). Both are
:func:`vote_ctrl.schema.section` dataclasses: validated on construction, a default in one
place.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.schema import section

if TYPE_CHECKING:
    from vote_ctrl.policy.vote.tokenizer import Tokenizer

NUM_BINS = 256
"""Action-bin tokens of the autoregressive baseline (OpenVLA: 256 per dimension)."""
HeadType = Literal["bottleneck", "isotropic", "ar"]
HEAD_TYPES: tuple[str, ...] = ("bottleneck", "isotropic", "ar")
AR_STEPS = ACTION_DIM  # forward passes per action of the autoregressive baseline
PadMode = Literal["mask", "repeat"]
Precision = Literal["fp32", "bf16", "fp16"]
TrainSpace = Literal["recorded", "joint_relative", "joint_velocity"]


class TrainError(VoteCtrlError):
    """A training run cannot start or resume (bad arguments, mismatched checkpoint)."""


@section("model")
class ModelConfig:
    """Architecture of a :class:`VoteModel` (stored in the checkpoint's ``config.json``).

    Attributes:
        vocab_size: total embedding/output rows: text ids, optional unused padding ids, and the
            ``num_action_bins`` action tokens at the very end (0: not known yet, set from the
            tokenizer when training; a model cannot be built without it).
        head: ``bottleneck`` (paper), ``isotropic`` (ablation) or ``ar`` (OpenVLA baseline).
        chunk_size: N actions per prediction (must be 1 for ``ar``).
        hidden_size: H.  num_layers / num_heads: decoder depth and heads.
        mlp_inner: SwiGLU width; 0 = LLaMA's rule ``8H/3`` rounded up to a multiple of 32.
        image_size: side of the square RGB input, px.  patch_size: px per patch side.
        stem_channels: channels of the encoder's 3x3 stem.
        stem_layers: stride-2 conv layers (with coordinate channels) before the patchify.
        keypoints: spatial soft-argmax keypoints summarized in one extra visual token (0 = none).
        proprio_dim: length of the proprio vector (one extra token); 0 = not used.
        wrist_patch_size: px per patch of the wrist view's encoder; 0 = no wrist view.
        max_text_len: longest prompt in tokens (``<bos>``, words, ``<ACT>``).
        num_action_bins: action-bin tokens at the end of the vocabulary (256, OpenVLA).
        head_blocks: residual blocks of a VOTE head.  head_dropout: their dropout.
        rope_theta: rotary base.  norm_eps: RMSNorm epsilon.
        aux_dim: outputs of the auxiliary probe, a linear layer on the ``<ACT>`` hidden state
            trained to predict privileged simulator targets (e.g. where the instructed cube
            is); 0 = no probe. With keypoints a second probe reads the keypoint token (a
            short path into the encoder). Training only: inference never runs them.
        max_delay: committed-prefix conditioning (training-time Real-Time Chunking): the model
            is also given the first ``d <= max_delay`` actions of its chunk, the ones already
            committed for the steps its inference overlaps, and predicts the rest consistently
            with them. The prefix (normalized, padded to ``max_delay``) and ``d`` one-hot go
            through a linear layer added to the proprio token. 0 = no conditioning.
        state_ahead: future-state conditioning: the model is given the proprio rolled forward
            ``d <= state_ahead`` steps (the state at which its chunk will start acting, after
            the committed actions) with ``d`` one-hot, and predicts the chunk from that step
            on; the image stays the one observed. 0 = no conditioning. Exclusive with
            ``max_delay``.
    """

    vocab_size: Annotated[
        int,
        Field(
            ge=0, description="embedding rows: text ids, padding, action bins (from the tokenizer)"
        ),
    ] = 0
    head: Annotated[
        HeadType,
        Field(
            description="bottleneck (paper) | isotropic (ablation) | ar (OpenVLA-style baseline)"
        ),
    ] = "bottleneck"
    chunk_size: Annotated[int, Field(ge=1, description="actions per chunk (1 for ar)")] = 8
    hidden_size: Annotated[int, Field(ge=4, description="decoder width H")] = 256
    num_layers: Annotated[int, Field(ge=1, description="decoder layers")] = 4
    num_heads: Annotated[int, Field(ge=1, description="attention heads")] = 4
    mlp_inner: Annotated[
        int, Field(ge=0, description="SwiGLU width (0: 8H/3 rounded up to 32)")
    ] = 0
    image_size: Annotated[
        int, Field(ge=1, description="side of the square camera image, px (from the dataset)")
    ] = 64
    patch_size: Annotated[int, Field(ge=1, description="px per patch side")] = 8
    stem_channels: Annotated[int, Field(ge=1, description="channels of the encoder's stem")] = 32
    stem_layers: Annotated[
        int, Field(ge=0, description="stride-2 conv layers (CoordConv) before the patchify")
    ] = 0
    keypoints: Annotated[
        int,
        Field(
            ge=0, description="spatial soft-argmax keypoints as one extra visual token (0 = none)"
        ),
    ] = 0
    proprio_dim: Annotated[
        int, Field(ge=0, description="proprio vector length (from the dataset; 0 = none)")
    ] = 7
    action_dim: Annotated[
        int,
        Field(
            ge=2,
            le=64,
            description=(
                "numbers per action, the gripper last (from the dataset: 7 for Bridge deltas, "
                "n joints + 1, 10 for a pose with a 6D rotation)"
            ),
        ),
    ] = ACTION_DIM
    max_text_len: Annotated[int, Field(ge=3, description="longest prompt in tokens")] = 32
    num_action_bins: Annotated[
        int, Field(ge=2, description="action-bin tokens at the end of the vocabulary")
    ] = NUM_BINS
    head_blocks: Annotated[int, Field(ge=1, description="residual blocks of the action head")] = 4
    head_dropout: Annotated[float, Field(ge=0, lt=1, description="dropout of the action head")] = (
        0.1
    )
    rope_theta: Annotated[float, Field(gt=0, description="rotary base")] = 10000.0
    norm_eps: Annotated[float, Field(gt=0, description="RMSNorm epsilon")] = 1e-5
    aux_dim: Annotated[
        int,
        Field(ge=0, description="auxiliary probe outputs (from the dataset's targets; 0 = none)"),
    ] = 0
    wrist_patch_size: Annotated[
        int, Field(ge=0, description="px per patch of a wrist view's encoder (0 = no wrist view)")
    ] = 0
    max_delay: Annotated[
        int,
        Field(
            ge=0,
            le=64,
            description="committed-prefix conditioning: up to this many actions given (0 = none)",
        ),
    ] = 0
    state_ahead: Annotated[
        int,
        Field(
            ge=0,
            le=64,
            description="future-state conditioning: proprio up to this many steps ahead, the "
            "chunk predicted from there (0 = none)",
        ),
    ] = 0

    def __post_init__(self) -> None:
        if self.head not in HEAD_TYPES:
            raise ValueError(f"head must be one of {HEAD_TYPES}, got {self.head!r}")
        if self.head == "ar" and self.chunk_size != 1:
            raise ValueError("the autoregressive baseline predicts one action: chunk_size = 1")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        if self.hidden_size % self.num_heads or (self.hidden_size // self.num_heads) % 2:
            raise ValueError(
                f"hidden_size {self.hidden_size} must split into "
                f"{self.num_heads} heads of even width"
            )
        if self.hidden_size % 4:
            raise ValueError(f"hidden_size must be divisible by 4, got {self.hidden_size}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}"
            )
        if self.head == "ar" and self.num_action_bins != NUM_BINS:
            raise ValueError(f"the autoregressive head needs {NUM_BINS} action bins")
        if self.head == "ar" and self.action_dim != ACTION_DIM:
            raise ValueError(
                f"the autoregressive baseline decodes {ACTION_DIM} action tokens (Bridge "
                f"deltas), not {self.action_dim}"
            )
        if self.vocab_size and self.vocab_size < 4 + self.num_action_bins:
            raise ValueError(
                f"vocab_size {self.vocab_size} leaves no room for the 4 special "
                f"tokens and {self.num_action_bins} action bins"
            )
        if self.max_text_len < 3:
            raise ValueError("max_text_len must be >= 3")
        if self.aux_dim < 0:
            raise ValueError(f"aux_dim must be >= 0, got {self.aux_dim}")
        if self.wrist_patch_size < 0 or (
            self.wrist_patch_size and self.image_size % self.wrist_patch_size
        ):
            raise ValueError(
                f"wrist_patch_size {self.wrist_patch_size} must be 0 (no wrist "
                f"view) or divide image_size {self.image_size}"
            )

        if self.max_delay:
            if self.head == "ar" or self.proprio_dim == 0:
                raise ValueError(
                    "max_delay (committed-prefix conditioning) needs a VOTE head and a proprio "
                    "token (the prefix embedding is added to it)"
                )
            if self.max_delay >= self.chunk_size:
                raise ValueError(
                    f"max_delay {self.max_delay} must be below chunk_size {self.chunk_size}: "
                    "some of the chunk must be left to predict"
                )
        if self.state_ahead:
            if self.max_delay:
                raise ValueError("state_ahead and max_delay are two conditionings: pick one")
            if self.head == "ar" or self.proprio_dim == 0:
                raise ValueError(
                    "state_ahead (future-state conditioning) needs a VOTE head and a proprio "
                    "token (the state it is given)"
                )
            if self.state_ahead >= self.chunk_size:
                raise ValueError(
                    f"state_ahead {self.state_ahead} must be below chunk_size {self.chunk_size}"
                )

    @property
    def conditioned_delay(self) -> int:
        """The largest delay the model is conditioned on, steps (0: not conditioned)."""
        return self.max_delay or self.state_ahead

    @property
    def commit_width(self) -> int:
        """Inputs of the conditioning embedding: ``max_delay`` actions of ``action_dim``
        numbers and a one-hot ``d`` (prefix), or the one-hot ``d`` alone (state ahead)."""
        if self.state_ahead:
            return self.state_ahead + 1
        return self.max_delay * self.action_dim + self.max_delay + 1 if self.max_delay else 0

    @property
    def mlp_width(self) -> int:
        """SwiGLU inner width actually used."""
        if self.mlp_inner > 0:
            return self.mlp_inner
        return 32 * math.ceil(8 * self.hidden_size / 3 / 32)

    @property
    def num_views(self) -> int:
        """Camera images per observation: 1, or 2 with a wrist view."""
        return 2 if self.wrist_patch_size else 1

    @property
    def num_main_tokens(self) -> int:
        """Tokens of the policy camera: patches (+1 keypoint token, the last of them)."""
        return (self.image_size // self.patch_size) ** 2 + (1 if self.keypoints else 0)

    @property
    def num_wrist_tokens(self) -> int:
        """Tokens of the wrist view (0 without one)."""
        if not self.wrist_patch_size:
            return 0
        return (self.image_size // self.wrist_patch_size) ** 2 + (1 if self.keypoints else 0)

    @property
    def num_visual_tokens(self) -> int:
        """Visual tokens of every view."""
        return self.num_main_tokens + self.num_wrist_tokens

    @property
    def prefix_len(self) -> int:
        """Tokens before the prompt: visual tokens and the proprio token."""
        return self.num_visual_tokens + (1 if self.proprio_dim > 0 else 0)

    @property
    def max_seq_len(self) -> int:
        """Longest sequence: prefix, prompt and (AR) 6 fed-back action tokens."""
        return self.prefix_len + self.max_text_len + AR_STEPS - 1

    @property
    def text_vocab_limit(self) -> int:
        """Ids below this are text ids (the tokenizer's vocabulary must fit)."""
        return self.vocab_size - self.num_action_bins

    @property
    def action_token_start(self) -> int:
        """Id of action bin 0 (bins occupy the last ``num_action_bins`` ids)."""
        return self.vocab_size - self.num_action_bins

    @property
    def is_ar(self) -> bool:
        return self.head == "ar"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; an unknown key or a bad value is a ``SchemaError``
        (a ValueError) naming ``model.<key>``."""
        return cls(**d)


DATA_FIELDS = ("vocab_size", "image_size", "proprio_dim", "aux_dim", "action_dim")
"""ModelConfig fields a training run takes from the tokenizer and the dataset, not from flags."""


@section("train")
class TrainConfig:
    """Everything a training run depends on (stored in the checkpoint's ``training.args``).

    ``model`` is the architecture (:class:`ModelConfig`); its :data:`DATA_FIELDS` are filled
    from the tokenizer and the dataset when the run starts (the recorded args hold the values
    used).
    """

    dataset: Annotated[str, Field(description="dataset written by `vote-ctrl collect`")] = ""
    action_space: Annotated[
        TrainSpace,
        Field(
            description=(
                "what the policy learns to answer in: recorded (the dataset's space) | "
                "joint_relative (offsets from the joints at the observation) | joint_velocity "
                "(rad/s over each step), both made from absolute joint recordings"
            )
        ),
    ] = "recorded"
    out_dir: Annotated[
        str, Field(description="training directory (checkpoints in DIR/best and DIR/last)")
    ] = ""
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    steps: Annotated[int, Field(ge=1, description="optimizer steps")] = 3000
    batch_size: Annotated[int, Field(ge=1, description="samples per step")] = 32
    lr: Annotated[float, Field(gt=0, description="AdamW peak learning rate")] = 3e-4
    weight_decay: Annotated[float, Field(ge=0, description="AdamW weight decay")] = 0.01
    warmup_steps: Annotated[int, Field(ge=0, description="linear warm-up steps")] = 100
    min_lr_fraction: Annotated[
        float, Field(ge=0, le=1, description="the cosine ends at this fraction of lr")
    ] = 0.1
    grad_clip: Annotated[float, Field(gt=0, description="gradient norm clip")] = 10.0
    lambda_token: Annotated[float, Field(ge=0, description="weight of the token loss")] = 0.01
    lambda_action: Annotated[float, Field(ge=0, description="weight of the action loss")] = 0.99
    val_fraction: Annotated[
        float, Field(ge=0, lt=1, description="episodes held out for validation")
    ] = 0.1
    val_every: Annotated[int, Field(ge=1, description="steps between validations")] = 250
    val_max_samples: Annotated[int, Field(ge=1, description="validation samples used")] = 1024
    save_every: Annotated[int, Field(ge=1, description="steps between saves")] = 500
    log_every: Annotated[int, Field(ge=1, description="steps between log lines")] = 10
    seed: Annotated[
        int, Field(description="seed of the initialization, the split and the batches")
    ] = 0
    pad: Annotated[
        PadMode, Field(description="chunks past an episode's end: mask or repeat the last action")
    ] = "mask"
    use_proprio: Annotated[
        bool, Field(description="feed the joints and gripper as a proprio token")
    ] = True
    num_threads: Annotated[int | None, Field(ge=1, description="torch threads (none: all)")] = None
    text_vocab_size: Annotated[
        int, Field(ge=0, description="pad the text vocabulary to this (0: the tokenizer's size)")
    ] = 0
    aux_weight: Annotated[
        float, Field(ge=0, description="weight of the auxiliary localization probe (0 = off)")
    ] = 0.0
    aux_key: Annotated[
        str, Field(description="dataset extra_<key> arrays the probe predicts, comma-separated")
    ] = "target,cubes"
    precision: Annotated[
        Precision,
        Field(description="forward-pass precision; bf16 autocast is faster on a CPU with AMX"),
    ] = "fp32"
    init_from: Annotated[
        str,
        Field(
            description="a checkpoint whose weights, tokenizer and normalization start the run "
            "(fine-tuning; layers it lacks, such as the prefix embedding, start at zero)"
        ),
    ] = ""
    device: Annotated[
        Literal["auto", "cpu", "cuda"],
        Field(
            description="where to train: auto (cuda if available, else cpu) | cpu | cuda "
            "(AMP: bf16 autocast with --precision bf16, else fp16 autocast + GradScaler)"
        ),
    ] = "auto"

    @classmethod
    def from_flat(cls, **values: Any) -> TrainConfig:
        """A config from flat keys (flags, old checkpoints' args): ModelConfig's fields go to
        ``model``, the rest to the run. An autoregressive head predicts one action: its
        chunk size is 1."""
        arch = {f.name for f in dataclasses.fields(ModelConfig)}
        model = {k: v for k, v in values.items() if k in arch}
        run = {k: v for k, v in values.items() if k not in arch}
        if isinstance(run.get("model"), dict):
            model = {**run.pop("model"), **model}
        if model.get("head") == "ar":
            model["chunk_size"] = 1  # one action per call, whatever the chunk flag says
        return cls(**run, model=ModelConfig(**model))

    def model_config(
        self,
        tokenizer: Tokenizer,
        image_size: int,
        proprio_dim: int,
        aux_dim: int = 0,
        action_dim: int = ACTION_DIM,
    ) -> ModelConfig:
        """The model of this run: the architecture with the data's sizes."""
        text = max(tokenizer.size, self.text_vocab_size)
        try:
            return dataclasses.replace(
                self.model,
                vocab_size=text + self.model.num_action_bins,
                image_size=image_size,
                proprio_dim=proprio_dim if self.use_proprio else 0,
                aux_dim=aux_dim if self.aux_weight > 0 else 0,
                action_dim=action_dim,
            )
        except ValueError as e:
            raise TrainError(f"train config: {e}") from None
