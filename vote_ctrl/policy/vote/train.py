"""Training of the VOTE model (bottleneck / isotropic heads) and of the autoregressive baseline.

Loss (docs/vote-method.md, 'Training losses'):
``L_total = lambda_token * L_token + lambda_action * L_action``
with defaults 0.01 / 0.99. ``L_action`` is the L1 in normalized action space for the VOTE heads
and the cross-entropy over the 7 action-bin tokens for the autoregressive baseline; ``L_token``
is the language-model cross-entropy over the instruction words and ``<ACT>``. AdamW
(``weight_decay`` 0.01), linear warm-up then cosine decay to 10 % of ``lr``, gradient-norm
clipping at 10. The paper fine-tunes a pretrained OpenVLA with LoRA at lr 1e-4; we train a
small model from scratch, full-rank, hence the higher default lr 3e-4.

Auxiliary probe (our addition, off by default): with ``aux_weight > 0`` the loss gains
``aux_weight * L_aux``, the L1 of a linear probe on the ``<ACT>`` hidden state against the
dataset's standardized ``extra_<key>`` arrays side by side (``aux_key`` is comma-separated;
default ``target,cubes``: where the instructed cube is relative to the gripper and where every
cube is on the table, privileged simulator state). It gives the vision encoder a direct
signal to localize the cube, which the action L1 alone supplies only weakly on a CPU budget.
The probe is never an input and never runs at inference; its mean/std are in the checkpoint's
``training.aux``.

Validation runs on held-out episodes (seeded split by episode) every ``val_every`` steps and at
the end: mean L_token, L_action and the L1 of the predicted chunk (AR: of the greedily decoded
action at the bin centres) in normalized space, over at most ``val_max_samples`` fixed samples.

Output directory::

    <out_dir>/last/         the latest checkpoint, resumable (optimizer + RNG + step)
    <out_dir>/best/         the checkpoint with the lowest validation L1 (or = last if no val)
    <out_dir>/train_log.jsonl   one JSON object per logged step / validation

Determinism: the weights are initialized from ``seed``; the batch of step s is a pure function
of (seed, s) (a seeded permutation per epoch of the training samples), dropout draws from the
torch RNG seeded by ``seed`` and saved in every checkpoint, so a run resumed from ``last/``
continues bit for bit as if it had never stopped (same thread count, same machine).

Device (``--device auto|cpu|cuda``, :func:`~vote_ctrl.policy.vote.distributed.resolve_device`):
``auto`` is CUDA when torch sees a GPU, else the CPU; ``cuda`` without one is a TrainError
before anything loads. On CUDA ``--precision bf16`` or ``fp16`` is mixed precision (AMP,
float32 master weights): bfloat16 autocast, or float16 autocast with a ``GradScaler`` (its
state is saved in ``last/``); ``fp32`` stays float32. Checkpoints hold CPU tensors (safetensors)
and load on a machine without a GPU. The CUDA path is untested here (no GPU on the machines
this was written on); the device plumbing runs on the CPU in the tests.

Several processes (data-parallel, ``torch.distributed`` + ``DistributedDataParallel``)::

    torchrun --standalone --nproc_per_node 2 -m vote_ctrl.cli train --data DIR --out DIR ...
    torchrun --standalone --nproc_per_node 2 -m vote_ctrl.cli train --out DIR --resume

(one process per GPU on CUDA, backend ``nccl``; ``gloo`` on the CPU, where
``OMP_NUM_THREADS`` / ``--threads`` should split the cores between the processes).
``--batch-size`` is the GLOBAL batch and must divide by the number of processes: step s uses
the same ``batch_indices(s, n, batch_size, seed)`` as one process and rank r takes the r-th
equal slice; the per-rank losses are reweighted by their share of the targets so that DDP's
averaged gradient is the global batch's (see :mod:`vote_ctrl.policy.vote.distributed`). Rank
0 alone validates (the others wait and receive its figures), writes ``last/``, ``best/`` and
the log and draws the progress bar; every rank loads ``last/`` on resume and they check that
they start at the same step.

What is exact: a multi-process run resumed on the same number of processes continues bit for
bit (each rank's RNG state is saved in ``train_state.json``; CPU, gloo, same threads).
Across world sizes the weights agree only to float rounding (the reductions are ordered
differently; AdamW can turn a rounding residue of an exactly-zero gradient into a ~0.1 lr
step of that element), and only with ``--head-dropout 0``: each rank draws its own dropout
masks, so with dropout the runs are equivalent in distribution, not equal. A resume on a
different number of processes is valid but not the continuation of either run (rank 0 keeps
its RNG state, the others start fresh streams from (seed, rank, step)). CUDA runs are not
bit-exact in general (non-deterministic kernels).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import gc
import json
import math
import shlex
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np
import torch

from vote_ctrl.policy.vote.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_training_state,
    save_checkpoint,
)
from vote_ctrl.policy.vote.data import (
    Batch,
    ChunkDataset,
    DatasetError,
    DemoDataset,
    Demonstration,
    NormStats,
    aux_targets,
    chunk_stats,
    dataset_stats,
    split_episodes,
)
from vote_ctrl.policy.vote.distributed import (
    Dist,
    LossModule,
    ddp_loss,
    dist_env,
    local_batch_size,
    loss_counts,
    open_dist,
    rank_seed,
    resolve_device,
    rng_state,
    set_rng_state,
    shard,
)
from vote_ctrl.policy.vote.lerobot_data import dataset_location, open_demos
from vote_ctrl.policy.vote.model import VoteModel, build_model, encode_condition
from vote_ctrl.policy.vote.settings import (
    DATA_FIELDS,
    ModelConfig,
    Precision,
    TrainConfig,
    TrainError,
)
from vote_ctrl.policy.vote.tokenizer import UNK_ID, Tokenizer
from vote_ctrl.progress import RateMeter, TextProgressBar


def autocast(
    precision: Precision, device_type: str = "cpu"
) -> contextlib.AbstractContextManager[Any]:
    """The forward-pass context of ``precision`` on ``device_type``.

    CPU: ``bf16`` runs matmuls and convolutions in bfloat16 (torch autocast; weights,
    optimizer state and the loss reduction stay float32). Faster per step only on a CPU with
    native bfloat16 (AMX), slower on one without (the README's training notes give the figures
    measured here). ``fp32`` changes nothing.

    CUDA: ``bf16`` and ``fp16`` are mixed precision (AMP, float32 master weights), autocast to
    bfloat16 or float16 (the loop then scales the loss with a ``GradScaler``); ``fp32`` is
    float32 throughout. ``fp16`` needs CUDA (refused on the CPU before anything loads).
    """
    if device_type == "cuda":
        if precision == "fp32":
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if precision == "bf16" else torch.float16
        return torch.autocast("cuda", dtype=dtype)
    if precision == "fp16":
        raise TrainError("train --precision fp16 needs CUDA (on the CPU: fp32 or bf16)")
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def forward_context(precision: Precision, device: torch.device) -> contextlib.ExitStack:
    """:func:`autocast` on ``device``; on CUDA also ``device`` as the default device of the
    tensors the loss code creates (its targets are built with ``torch.full`` / ``arange``
    without a device)."""
    stack = contextlib.ExitStack()
    stack.enter_context(_default_device(device))
    stack.enter_context(autocast(precision, device.type))
    return stack


def _default_device(device: torch.device) -> contextlib.AbstractContextManager[Any]:
    """``device`` as the default device of new tensors on CUDA; nothing on the CPU."""
    return device if device.type == "cuda" else contextlib.nullcontext()


def batch_to(batch: Batch, device: torch.device) -> Batch:
    """``batch`` with every tensor on ``device`` (itself on the CPU)."""
    if device.type == "cpu":
        return batch
    moved: dict[str, Any] = {
        f.name: None if getattr(batch, f.name) is None else getattr(batch, f.name).to(device)
        for f in dataclasses.fields(batch)
    }
    return dataclasses.replace(batch, **moved)


@dataclass(frozen=True)
class ValMetrics:
    """Validation figures (normalized action space). ``loss_aux``: L1 of the auxiliary probe
    on standardized targets (None without one)."""

    loss_token: float
    loss_action: float
    l1: float
    num_samples: int
    loss_aux: float | None = None


@dataclass(frozen=True)
class TrainEvent:
    """What the progress callback receives.

    kind: ``step`` after every optimizer step, ``val`` after a validation, ``save`` after a
    checkpoint is written (``path``), ``done`` at the end. Losses are of the latest step;
    ``*_avg`` are exponential moving averages (0.9) for display.
    """

    kind: Literal["step", "val", "save", "done"]
    step: int
    total_steps: int
    loss_token: float
    loss_action: float
    loss_total: float
    loss_token_avg: float
    loss_action_avg: float
    lr: float
    it_per_s: float
    samples_per_s: float
    eta_s: float | None
    val: ValMetrics | None = None
    path: str | None = None


TrainCallback = Callable[[TrainEvent], None]


@dataclass
class TrainResult:
    """Summary of a finished run."""

    out_dir: Path
    last: Path
    best: Path
    step: int
    val: ValMetrics | None
    best_val_l1: float | None
    model_config: ModelConfig
    history: list[dict[str, Any]] = field(default_factory=list)


class TextProgress:
    """The default progress callback: a :class:`TextProgressBar` on stderr."""

    def __init__(self, stream: TextIO | None = None, label: str = "train") -> None:
        self.stream = stream
        self.label = label
        self.bar: TextProgressBar | None = None

    def __call__(self, ev: TrainEvent) -> None:
        if self.bar is None:
            self.bar = TextProgressBar(ev.total_steps, label=self.label, stream=self.stream)
        if ev.kind == "step":
            self.bar.update(
                ev.step,
                rate=ev.it_per_s,
                eta_s=ev.eta_s,
                force=ev.step == ev.total_steps,
                loss_token=ev.loss_token_avg,
                loss_action=ev.loss_action_avg,
            )
        elif ev.kind == "val" and ev.val is not None:
            v = ev.val
            aux = "" if v.loss_aux is None else f"  aux {v.loss_aux:.4f}"
            self.bar.note(
                f"step {ev.step}: val loss_token {v.loss_token:.4f}  loss_action "
                f"{v.loss_action:.4f}  l1 {v.l1:.4f}{aux}  ({v.num_samples} samples)"
            )
        elif ev.kind == "done":
            self.bar.close()


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Learning rate of optimizer step ``step`` (0-based): warm-up, then cosine decay."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    frac = min(1.0, (step - cfg.warmup_steps) / span)
    lo = cfg.min_lr_fraction
    return cfg.lr * (lo + (1 - lo) * 0.5 * (1 + math.cos(math.pi * frac)))


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> np.ndarray:
    """Sample indices of step ``step``: slice of the stream of per-epoch permutations."""
    start = step * batch_size
    out = np.empty(batch_size, dtype=np.int64)
    filled = 0
    while filled < batch_size:
        epoch, offset = divmod(start + filled, n)
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        take = min(batch_size - filled, n - offset)
        out[filled : filled + take] = perm[offset : offset + take]
        filled += take
    return out


def compute_losses(model: VoteModel, batch: Batch, cfg: TrainConfig) -> Any:
    """:meth:`VoteModel.losses` on a collated batch."""
    use_aux = batch.aux is not None and cfg.aux_weight > 0
    return model.losses(
        batch.images,
        batch.proprio,
        batch.prompt_ids,
        batch.act_index,
        batch.actions,
        batch.action_mask,
        lambda_token=cfg.lambda_token,
        lambda_action=cfg.lambda_action,
        aux_target=batch.aux if use_aux else None,
        lambda_aux=cfg.aux_weight if use_aux else 0.0,
        delay=batch.delay,
    )


def draw_delays(step: int, n: int, max_delay: int, seed: int) -> np.ndarray | None:
    """Committed-prefix lengths ``[n]`` of training step ``step``'s batch: uniform in
    ``0..max_delay``, a pure function of (seed, step) like the batch itself (None when the model
    is not conditioned)."""
    if max_delay <= 0:
        return None
    return np.random.default_rng([seed, 0xDE1A7, step]).integers(0, max_delay + 1, size=n)


def val_delays(n: int, max_delay: int) -> np.ndarray | None:
    """Validation's prefix lengths: ``0, 1, .., max_delay`` in turn (fixed, so validations of
    one run compare)."""
    return None if max_delay <= 0 else np.arange(n) % (max_delay + 1)


@torch.no_grad()
def validate(
    model: VoteModel,
    ds: ChunkDataset,
    cfg: TrainConfig,
    indices: np.ndarray,
    device: torch.device | None = None,
) -> ValMetrics:
    """Mean losses and prediction L1 (normalized) over the samples ``indices`` of ``ds``;
    ``model`` lives on ``device`` (default the CPU), where the batches go. Runs in float32
    (no autocast) on any device."""
    dev = torch.device("cpu") if device is None else device
    was_training = model.training
    model.eval()
    tok = act = l1 = aux = 0.0
    n = 0
    for i in range(0, len(indices), cfg.batch_size):
        part = indices[i : i + cfg.batch_size]
        b = batch_to(ds.batch(part, val_delays(len(part), model.cfg.conditioned_delay)), dev)
        k = len(b)
        with _default_device(dev):
            terms = compute_losses(model, b, cfg)
            tok += float(terms.token) * k
            act += float(terms.action) * k
            aux += float(terms.aux) * k
            if model.cfg.is_ar:
                pred = model.generate_actions(b.images, b.proprio, b.prompt_ids, b.act_index)
                l1 += float((pred[:, 0] - b.actions[:, 0]).abs().mean()) * k
            else:
                commit = None
                if b.delay is not None:
                    commit = encode_condition(model.cfg, b.actions, b.delay)
                pred = model.predict_chunk(b.images, b.proprio, b.prompt_ids, b.act_index, commit)
                m = b.action_mask[:, : model.cfg.chunk_size, None].float().expand_as(pred)
                err = (pred - b.actions[:, : model.cfg.chunk_size]).abs() * m
                l1 += float(err.sum() / m.sum().clamp_min(1)) * k
        n += k
    model.train(was_training)
    has_aux = ds.aux is not None and cfg.aux_weight > 0
    return ValMetrics(
        loss_token=tok / max(n, 1),
        loss_action=act / max(n, 1),
        l1=l1 / max(n, 1),
        num_samples=n,
        loss_aux=aux / max(n, 1) if has_aux else None,
    )


def _check_resume(ckpt_cfg: ModelConfig, want: ModelConfig, path: Path) -> None:
    if ckpt_cfg != want:
        diff = {
            k: (v, getattr(want, k)) for k, v in ckpt_cfg.to_dict().items() if getattr(want, k) != v
        }
        raise TrainError(
            f"{path}: cannot resume, the architecture differs from the arguments "
            f"(checkpoint vs now: {diff})"
        )


@dataclass(frozen=True)
class _Data:
    """The dataset as the run uses it: its episodes, the seeded split and the auxiliary
    targets' key and standardization (None without the probe)."""

    demos: DemoDataset
    episodes: list[Demonstration]
    train_eps: list[int]
    val_eps: list[int]
    aux_key: str | None
    aux_norm: tuple[np.ndarray, np.ndarray] | None

    @property
    def image_side(self) -> int:
        return self.demos.meta.image_size[0]

    @property
    def aux_dim(self) -> int:
        return 0 if self.aux_norm is None else int(self.aux_norm[0].shape[0])

    @property
    def action_hz(self) -> float:
        """Action steps per second of the recordings (a velocity target's time base)."""
        return float(self.demos.meta.control_hz or 5.0)

    def info(self, cfg: TrainConfig) -> dict[str, Any]:
        """The dataset's info as the checkpoint answers: a converted space replaces the
        recorded one (which is kept as ``trained_from``)."""
        info = dict(self.demos.meta.info)
        if cfg.action_space != "recorded":
            info["trained_from"] = info.get("action_space", "ee_delta")
            info["action_space"] = cfg.action_space
        return info

    def stats(self, cfg: TrainConfig) -> NormStats:
        """Normalization statistics of the targets the run trains on."""
        if cfg.action_space == "recorded":
            return dataset_stats(self.episodes)
        return chunk_stats(self.episodes, cfg.model.chunk_size, cfg.action_space, self.action_hz)

    def chunks(
        self, which: list[int], tokenizer: Tokenizer, stats: NormStats, chunk: int, cfg: TrainConfig
    ) -> ChunkDataset:
        return ChunkDataset(
            [self.episodes[i] for i in which],
            tokenizer,
            stats,
            chunk,
            pad=cfg.pad,
            aux_key=self.aux_key,
            aux_norm=self.aux_norm,
            wrist=cfg.model.wrist_patch_size > 0,
            space=cfg.action_space,
            action_hz=self.action_hz,
            ahead=cfg.model.state_ahead > 0,
        )


def _load_data(cfg: TrainConfig) -> _Data:
    """Open and check the dataset for ``cfg`` (TrainError naming what does not fit)."""
    demos = open_demos(cfg.dataset)  # lerobot:DIR too
    if len(demos) == 0:
        raise TrainError(f"{cfg.dataset}: dataset has no episodes")
    h, w = demos.meta.image_size
    if h != w:
        raise TrainError(f"{cfg.dataset}: images are {h}x{w}; the model needs square images")
    if cfg.model.wrist_patch_size > 0 and demos.meta.wrist_image_size != demos.meta.image_size:
        raise TrainError(
            f"{cfg.dataset}: --wrist-patch needs wrist images of the camera's size "
            f"{demos.meta.image_size} (record with `vote-ctrl collect --wrist`); "
            f"the dataset has {demos.meta.wrist_image_size or 'none'}"
        )
    if cfg.action_space != "recorded":
        recorded = demos.meta.info.get("action_space", "ee_delta")
        if recorded != "joint_position":
            raise TrainError(
                f"--action-space {cfg.action_space} is made from absolute joint targets: "
                f"{cfg.dataset} records {recorded!r} (collect with --set "
                "policy.action_space='\"joint_position\"')"
            )
        if cfg.model.head == "ar" or cfg.model.conditioned_delay:
            raise TrainError(
                f"--action-space {cfg.action_space} needs a VOTE head without --max-delay or "
                "--state-ahead (the committed prefix is given as absolute targets)"
            )
    train_eps, val_eps = split_episodes(len(demos), cfg.val_fraction, cfg.seed)
    episodes = demos.episodes()
    aux_key: str | None = None
    aux_norm: tuple[np.ndarray, np.ndarray] | None = None
    if cfg.aux_weight > 0:
        if cfg.model.head == "ar":
            raise TrainError(
                "train config: the auxiliary probe is for the VOTE heads "
                "(aux_weight must be 0 with head 'ar')"
            )
        aux_key = cfg.aux_key
        try:
            raw = aux_targets([episodes[i] for i in train_eps], aux_key)
        except DatasetError as e:
            raise TrainError(
                f"{cfg.dataset}: --aux-weight needs extra_{aux_key} in every "
                f"episode ({aux_key!r} names extra_<key> arrays): {e}"
            ) from None
        aux_norm = (raw.mean(0), raw.std(0))
    return _Data(demos, episodes, train_eps, val_eps, aux_key, aux_norm)


@dataclass
class _Start:
    """The model and optimizer a run starts from: fresh, or restored from ``last/``."""

    model: VoteModel
    model_config: ModelConfig
    tokenizer: Tokenizer
    stats: NormStats
    optimizer: torch.optim.Optimizer
    step: int = 0
    best_l1: float | None = None
    resumed: bool = False
    scaler_state: dict[str, Any] | None = None


FINE_TUNE_NEW = ("commit_proj.",)
"""Parameters a fine-tuned model may add to its starting checkpoint (zero-initialized)."""


def _init_from(
    cfg: TrainConfig, data: _Data, proprio_dim: int
) -> tuple[VoteModel, ModelConfig, Tokenizer, NormStats]:
    """A model starting from ``cfg.init_from``'s weights, with its tokenizer and statistics
    (the data must fit them); the architecture may differ in its conditioning only
    (``max_delay``, ``state_ahead``)."""
    src = Path(cfg.init_from)
    try:
        ckpt = load_checkpoint(src)
    except (OSError, ValueError, CheckpointError) as exc:
        raise TrainError(f"--init-from {src}: {exc}") from None
    tokenizer, stats = ckpt.tokenizer, ckpt.stats
    for text in sorted(set(data.demos.instructions)):  # every word must be in its vocabulary
        if UNK_ID in tokenizer.encode(text):
            raise TrainError(f"--init-from {src}: its tokenizer lacks words of {text!r}")
    mcfg = cfg.model_config(
        tokenizer, data.image_side, proprio_dim, data.aux_dim, data.demos.meta.action_dim
    )
    base = dataclasses.replace(
        mcfg, max_delay=ckpt.config.max_delay, state_ahead=ckpt.config.state_ahead
    )
    if ckpt.config != base:
        diff = {
            k: (v, getattr(base, k))
            for k, v in ckpt.config.to_dict().items()
            if getattr(base, k) != v
        }
        raise TrainError(
            f"--init-from {src}: the architecture differs from the arguments beyond "
            "max_delay and state_ahead "
            f"(checkpoint vs now: {diff})"
        )
    model = build_model(mcfg, seed=cfg.seed)
    res = model.load_state_dict(ckpt.model.state_dict(), strict=False)
    missing = [k for k in res.missing_keys if not k.startswith(FINE_TUNE_NEW)]
    if missing or res.unexpected_keys:
        raise TrainError(
            f"--init-from {src}: weights do not fit (missing {missing}, "
            f"unexpected {res.unexpected_keys})"
        )
    return model, mcfg, tokenizer, stats


def _start(cfg: TrainConfig, data: _Data, last_dir: Path, resume: bool, dist: Dist) -> _Start:
    """A fresh model seeded with ``cfg.seed``, or the checkpoint in ``last_dir`` with its
    optimizer, RNG and step when ``resume`` and it exists (its architecture must match); on
    ``dist.device``. Every rank of a multi-process run loads the same ``last/`` and takes its
    own RNG stream (see :func:`_rank_rng`)."""
    resumed = resume and (last_dir / "config.json").is_file()
    proprio_dim = data.demos.meta.proprio_dim
    if resumed:
        ckpt = load_checkpoint(last_dir)
        tokenizer, stats = ckpt.tokenizer, ckpt.stats
        mcfg = cfg.model_config(
            tokenizer, data.image_side, proprio_dim, data.aux_dim, data.demos.meta.action_dim
        )
        _check_resume(ckpt.config, mcfg, last_dir)
        model = ckpt.model
    elif cfg.init_from:
        model, mcfg, tokenizer, stats = _init_from(cfg, data, proprio_dim)
    else:
        tokenizer = Tokenizer.from_texts(data.demos.instructions, max_len=cfg.model.max_text_len)
        stats = data.stats(cfg)
        mcfg = cfg.model_config(
            tokenizer, data.image_side, proprio_dim, data.aux_dim, data.demos.meta.action_dim
        )
        model = build_model(mcfg, seed=cfg.seed)
    model.train()
    model.to(dist.device)  # before the optimizer: its state lands on the parameters' device
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = _Start(model, mcfg, tokenizer, stats, optimizer, resumed=resumed)
    if resumed:
        ts = load_training_state(last_dir, model, optimizer)  # the CPU RNG of rank 0
        start.step = int(ts["step"])
        start.best_l1 = ts.get("best_val_l1")
        start.scaler_state = ts.get("grad_scaler")
        _rank_rng(cfg, dist, start.step, ts.get("rng"))
    else:
        torch.manual_seed(cfg.seed)  # the dropout stream (CPU and CUDA)
        _rank_rng(cfg, dist, 0, None)
    return start


def _rank_rng(cfg: TrainConfig, dist: Dist, step: int, saved: Any) -> None:
    """Set this rank's torch RNG (dropout) stream at ``step``.

    ``saved``: the checkpoint's per-rank states (``train_state.json`` ``rng``, None for a
    fresh run or a checkpoint without them). A resume on as many ranks as saved them
    restores each rank's own state: bit-exact. Otherwise rank 0 keeps the state
    :func:`load_training_state` restored (a single-process run's continuation) and every
    other rank starts the stream :func:`rank_seed` (seed, rank, step) gives: a valid run,
    not the one that an unchanged world size would have continued.
    """
    if isinstance(saved, dict) and saved.get("world_size") == dist.world_size:
        set_rng_state(saved["states"][dist.rank], dist.device)
    elif dist.rank > 0:
        torch.manual_seed(rank_seed(cfg.seed, dist.rank, step))


def _provenance(
    cfg: TrainConfig, data: _Data, mcfg: ModelConfig, train_samples: int, command: str | None
) -> dict[str, Any]:
    """What every checkpoint records about how it was trained."""
    aux = data.aux_norm
    return {
        "command": command if command is not None else shlex.join(sys.argv),
        "args": asdict(dataclasses.replace(cfg, model=mcfg)),
        "dataset": dataset_location(cfg.dataset),
        "dataset_episodes": len(data.demos),
        "train_episodes": data.train_eps,
        "val_episodes": data.val_eps,
        "train_samples": train_samples,
        "dataset_info": data.info(cfg),
        "aux": None
        if aux is None
        else {
            "key": data.aux_key,
            "weight": cfg.aux_weight,
            "mean": aux[0].tolist(),
            "std": aux[1].tolist(),
        },
    }


class _Run:
    """One training run's loop state: the step, the losses, validation, the log and the
    checkpoints. :meth:`run` does the steps; each step is :meth:`optimize` then the
    log / validate / save that falls due. In a multi-process run every rank runs the same
    loop on its share of each batch; only rank 0 validates, logs and writes."""

    def __init__(
        self,
        cfg: TrainConfig,
        start: _Start,
        train_ds: ChunkDataset,
        val_ds: ChunkDataset | None,
        provenance: dict[str, Any],
        progress: TrainCallback | None,
        dist: Dist,
    ) -> None:
        self.cfg, self.s, self.dist = cfg, start, dist
        self.train_ds, self.val_ds = train_ds, val_ds
        self.provenance, self.progress = provenance, progress
        out = Path(cfg.out_dir)
        self.last_dir, self.best_dir = out / "last", out / "best"
        self.log_path = out / "train_log.jsonl"
        if dist.is_main:
            out.mkdir(parents=True, exist_ok=True)
            if not start.resumed:
                self.log_path.unlink(missing_ok=True)
        self.val_idx = np.array([], dtype=np.int64)
        if val_ds is not None:  # a fixed, seeded subset of the validation samples
            perm = np.random.default_rng([cfg.seed, 1 << 20]).permutation(len(val_ds))
            self.val_idx = np.sort(perm[: cfg.val_max_samples])
        self.history: list[dict[str, Any]] = []
        self.meter = RateMeter(window=20)
        self.tok_avg: float | None = None
        self.act_avg: float | None = None
        self.last_terms = (0.0, 0.0, 0.0)
        self.val: ValMetrics | None = None
        self.lr = lr_at(start.step, cfg)
        self.step = start.step
        self.device = dist.device
        # the model behind DDP's forward (gradients averaged over the ranks) when distributed
        # (``fn`` must not hold ``self``: a cycle through the DDP wrapper would leave it to the
        # garbage collector, which may free its reducer after the process group is destroyed,
        # and gloo then aborts the process with "terminate called without an active exception")
        self.ddp = (
            dist.wrap(LossModule(start.model, functools.partial(compute_losses, cfg=cfg)))
            if dist.active
            else None
        )
        self.scaler: torch.amp.GradScaler | None = None
        if self.device.type == "cuda" and cfg.precision == "fp16":  # float16 autocast
            self.scaler = torch.amp.GradScaler("cuda")
            if start.scaler_state:
                self.scaler.load_state_dict(start.scaler_state)

    def log(self, rec: dict[str, Any]) -> None:
        if not self.dist.is_main:
            return
        self.history.append(rec)
        with self.log_path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")

    def emit(self, kind: Any, **kw: Any) -> None:
        if self.progress is None:
            return
        cfg, rate = self.cfg, self.meter.rate
        self.progress(
            TrainEvent(
                kind=kind,
                step=self.step,
                total_steps=cfg.steps,
                loss_token=self.last_terms[0],
                loss_action=self.last_terms[1],
                loss_total=self.last_terms[2],
                loss_token_avg=self.tok_avg or 0.0,
                loss_action_avg=self.act_avg or 0.0,
                lr=self.lr,
                it_per_s=rate,
                samples_per_s=rate * cfg.batch_size,
                eta_s=self.meter.eta_s(self.step, cfg.steps),
                **kw,
            )
        )

    def _forward_backward(
        self, indices: np.ndarray, delays: np.ndarray | None = None
    ) -> tuple[float, float, float, float]:
        """Forward and backward of the global batch ``indices``; this rank's share of it in
        a multi-process run. Returns the global batch's token, action, auxiliary and total
        loss."""
        cfg, dist = self.cfg, self.dist
        if self.ddp is None:  # one process: the whole batch
            batch = batch_to(self.train_ds.batch(indices, delays), self.device)
            with forward_context(cfg.precision, self.device):
                terms = compute_losses(self.s.model, batch, cfg)
            loss = terms.total
            values = (terms.token.item(), terms.action.item(), terms.aux.item(), loss.item())
        else:
            part = shard(indices, dist.rank, dist.world_size)
            host = self.train_ds.batch(
                part,
                None if delays is None else shard(delays, dist.rank, dist.world_size),
            )
            counts = loss_counts(host, self.s.model_config)
            total_counts = dist.all_sum(counts)
            with forward_context(cfg.precision, self.device):
                terms = self.ddp(batch_to(host, self.device))
            use_aux = host.aux is not None and cfg.aux_weight > 0
            lambdas = (cfg.lambda_token, cfg.lambda_action, cfg.aux_weight if use_aux else 0.0)
            loss, share = ddp_loss(terms, counts, total_counts, dist.world_size, lambdas)
            tok, act, aux = dist.all_sum(share).tolist()
            values = (tok, act, aux, lambdas[0] * tok + lambdas[1] * act + lambdas[2] * aux)
        self.s.optimizer.zero_grad(set_to_none=True)
        (loss if self.scaler is None else self.scaler.scale(loss)).backward()
        return values

    def optimize(self) -> None:
        """One optimizer step (``self.step``, 1-based) on its seeded batch; logs it when due."""
        cfg, model, opt = self.cfg, self.s.model, self.s.optimizer
        self.lr = lr_at(self.step - 1, cfg)
        for g in opt.param_groups:
            g["lr"] = self.lr
        indices = batch_indices(self.step - 1, len(self.train_ds), cfg.batch_size, cfg.seed)
        delays = draw_delays(
            self.step - 1, len(indices), self.s.model_config.conditioned_delay, cfg.seed
        )
        tok, act, aux_loss, total = self._forward_backward(indices, delays)
        if self.scaler is not None:
            self.scaler.unscale_(opt)
        gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
        if self.scaler is None:
            opt.step()
        else:
            self.scaler.step(opt)
            self.scaler.update()
        self.last_terms = (tok, act, total)
        self.tok_avg = tok if self.tok_avg is None else 0.9 * self.tok_avg + 0.1 * tok
        self.act_avg = act if self.act_avg is None else 0.9 * self.act_avg + 0.1 * act
        self.meter.update(self.step)
        if self.step % cfg.log_every == 0 or self.step == cfg.steps:
            aux = {"loss_aux": aux_loss} if self.train_ds.aux is not None else {}
            self.log(
                {
                    "kind": "step",
                    "step": self.step,
                    "loss_token": tok,
                    "loss_action": act,
                    "loss_total": self.last_terms[2],
                    **aux,
                    "lr": self.lr,
                    "grad_norm": gnorm,
                    "it_per_s": self.meter.rate,
                }
            )
        self.emit("step")

    def validate(self) -> bool:
        """Validate (on rank 0; the others receive its figures); True if this is the best so
        far (always True without a val split)."""
        if self.val_ds is None:
            return True
        val = None
        if self.dist.is_main:
            val = validate(self.s.model, self.val_ds, self.cfg, self.val_idx, self.device)
        self.val = self.dist.broadcast(val)
        assert self.val is not None
        self.log({"kind": "val", "step": self.step, **asdict(self.val)})
        self.emit("val", val=self.val)
        if self.s.best_l1 is None or self.val.l1 < self.s.best_l1:
            self.s.best_l1 = self.val.l1
            return True
        return False

    def _train_state(self) -> dict[str, Any]:
        """``train_state.json``'s run entries; with several ranks or on CUDA also every
        rank's RNG states (gathered: every rank must call this) and the GradScaler."""
        state: dict[str, Any] = {"step": self.step, "best_val_l1": self.s.best_l1}
        if self.dist.active or self.device.type == "cuda":
            states = self.dist.gather(rng_state(self.device))
            state["rng"] = {"world_size": self.dist.world_size, "states": states}
        if self.scaler is not None:
            state["grad_scaler"] = self.scaler.state_dict()
        return state

    def save(self, best: bool) -> None:
        """``last/`` (resumable) and, when ``best``, ``best/`` (written by rank 0)."""
        s = self.s
        train_state = self._train_state()
        if not self.dist.is_main:
            return
        training = {
            **self.provenance,
            "step": self.step,
            "val": asdict(self.val) if self.val is not None else None,
        }
        save_checkpoint(
            self.last_dir,
            s.model,
            s.tokenizer,
            s.stats,
            training=training,
            optimizer=s.optimizer,
            train_state=train_state,
        )
        self.emit("save", path=str(self.last_dir))
        if best:
            save_checkpoint(self.best_dir, s.model, s.tokenizer, s.stats, training=training)

    def run(self) -> TrainResult:
        cfg, s = self.cfg, self.s
        steps = self.dist.gather(s.step)
        if len(set(steps)) != 1:
            raise TrainError(f"train: the ranks start at different steps {steps} (last/ changed?)")
        self.meter.update(self.step)
        for step in range(s.step + 1, cfg.steps + 1):
            self.step = step
            self.optimize()
            is_best = None
            if step % cfg.val_every == 0 or step == cfg.steps:
                is_best = self.validate()
            if step % cfg.save_every == 0 or step == cfg.steps or is_best:
                self.save(bool(is_best))
        if self.dist.is_main and not self.best_dir.is_dir() and self.last_dir.is_dir():
            # resumed at the very end, or never validated: best = last
            training = load_checkpoint(self.last_dir).training
            save_checkpoint(self.best_dir, s.model, s.tokenizer, s.stats, training=training)
        self.dist.barrier()  # every rank returns once rank 0's files are complete
        self.emit("done", val=self.val)
        return TrainResult(
            out_dir=Path(cfg.out_dir),
            last=self.last_dir,
            best=self.best_dir,
            step=self.step,
            val=self.val,
            best_val_l1=s.best_l1,
            model_config=s.model_config,
            history=self.history,
        )


def train(
    cfg: TrainConfig,
    *,
    progress: TrainCallback | None = None,
    resume: bool = False,
    command: str | None = None,
) -> TrainResult:
    """Train per ``cfg``; ``resume=True`` continues from ``<out_dir>/last`` if it exists.

    ``progress`` receives :class:`TrainEvent` values (``TextProgress()`` draws a bar on
    stderr). ``command`` is recorded in the checkpoint (default: this process's argv).
    Under torchrun (``WORLD_SIZE > 1``) this is one rank of a data-parallel run: it joins
    the process group first (before anything is read or written) and leaves it at the end;
    ``progress`` is called on rank 0 only and the other ranks' result has an empty
    ``history``. Returns a :class:`TrainResult`; raises :class:`TrainError`, ``DatasetError``
    or ``CheckpointError`` for user mistakes.
    """
    env = dist_env()
    local_batch_size(cfg.batch_size, 1 if env is None else env.world_size)
    device = resolve_device(cfg.device, 0 if env is None else env.local_rank)
    if cfg.precision == "fp16" and device.type != "cuda":
        raise TrainError("train --precision fp16 needs CUDA (on the CPU: fp32 or bf16)")
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    with open_dist(env, device) as dist:
        data = _load_data(cfg)
        start = _start(cfg, data, Path(cfg.out_dir) / "last", resume, dist)
        chunk = start.model_config.chunk_size
        train_ds = data.chunks(data.train_eps, start.tokenizer, start.stats, chunk, cfg)
        val_ds = (
            data.chunks(data.val_eps, start.tokenizer, start.stats, chunk, cfg)
            if data.val_eps
            else None
        )
        provenance = _provenance(cfg, data, start.model_config, len(train_ds), command)
        provenance["world_size"] = dist.world_size
        provenance["device"] = str(device)
        shown = progress if dist.is_main else None
        run = _Run(cfg, start, train_ds, val_ds, provenance, shown, dist)
        try:
            return run.run()
        finally:
            run.ddp = None  # DDP's reducer goes before the process group does (open_dist)
            del run
            gc.collect()


def resume_config(out_dir: str | Path) -> TrainConfig:
    """The :class:`TrainConfig` recorded in ``<out_dir>/last`` (to resume with the same args)."""
    path = Path(out_dir) / "last"
    ckpt_args = load_checkpoint(path).training.get("args")
    if not isinstance(ckpt_args, dict):
        raise CheckpointError(path / "config.json", "no training args recorded")
    args = dict(ckpt_args)
    if isinstance(args.get("model"), dict):  # the data's sizes are derived again on resume
        args["model"] = {k: v for k, v in args["model"].items() if k not in DATA_FIELDS}
    try:
        return TrainConfig.from_flat(**args)  # nested (now) or flat (older runs)
    except (TypeError, ValueError) as e:
        raise CheckpointError(path / "config.json", f"bad training args: {e}") from None
