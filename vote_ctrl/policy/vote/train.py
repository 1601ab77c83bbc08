"""Training of the VOTE model (bottleneck / isotropic heads) and of the autoregressive baseline.

Loss (vote-method.md section 3): ``L_total = lambda_token * L_token + lambda_action * L_action``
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
"""

from __future__ import annotations

import contextlib
import dataclasses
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
    aux_targets,
    dataset_stats,
    split_episodes,
)
from vote_ctrl.policy.vote.model import VoteModel, build_model
from vote_ctrl.policy.vote.settings import (
    DATA_FIELDS,
    ModelConfig,
    Precision,
    TrainConfig,
    TrainError,
)
from vote_ctrl.policy.vote.tokenizer import Tokenizer
from vote_ctrl.progress import RateMeter, TextProgressBar


def autocast(precision: Precision) -> contextlib.AbstractContextManager[Any]:
    """The forward-pass context of ``precision``: ``bf16`` runs matmuls and convolutions in
    bfloat16 on the CPU (torch autocast; weights, optimizer state and the loss reduction stay
    float32). About 1.35x faster per step on a CPU with AMX (Sapphire Rapids), slower on one
    without native bfloat16. ``fp32`` changes nothing."""
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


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
            self.bar.update(ev.step, rate=ev.it_per_s, eta_s=ev.eta_s,
                            force=ev.step == ev.total_steps,
                            loss_token=ev.loss_token_avg, loss_action=ev.loss_action_avg)
        elif ev.kind == "val" and ev.val is not None:
            v = ev.val
            aux = "" if v.loss_aux is None else f"  aux {v.loss_aux:.4f}"
            self.bar.note(f"step {ev.step}: val loss_token {v.loss_token:.4f}  loss_action "
                          f"{v.loss_action:.4f}  l1 {v.l1:.4f}{aux}  ({v.num_samples} samples)")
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
        out[filled:filled + take] = perm[offset:offset + take]
        filled += take
    return out


def compute_losses(model: VoteModel, batch: Batch, cfg: TrainConfig) -> Any:
    """:meth:`VoteModel.losses` on a collated batch."""
    use_aux = batch.aux is not None and cfg.aux_weight > 0
    return model.losses(batch.images, batch.proprio, batch.prompt_ids, batch.act_index,
                        batch.actions, batch.action_mask, lambda_token=cfg.lambda_token,
                        lambda_action=cfg.lambda_action,
                        aux_target=batch.aux if use_aux else None,
                        lambda_aux=cfg.aux_weight if use_aux else 0.0)


@torch.no_grad()
def validate(model: VoteModel, ds: ChunkDataset, cfg: TrainConfig,
             indices: np.ndarray) -> ValMetrics:
    """Mean losses and prediction L1 (normalized) over the samples ``indices`` of ``ds``."""
    was_training = model.training
    model.eval()
    tok = act = l1 = aux = 0.0
    n = 0
    for i in range(0, len(indices), cfg.batch_size):
        b = ds.batch(indices[i:i + cfg.batch_size])
        k = len(b)
        terms = compute_losses(model, b, cfg)
        tok += float(terms.token) * k
        act += float(terms.action) * k
        aux += float(terms.aux) * k
        if model.cfg.is_ar:
            pred = model.generate_actions(b.images, b.proprio, b.prompt_ids, b.act_index)
            l1 += float((pred[:, 0] - b.actions[:, 0]).abs().mean()) * k
        else:
            pred = model.predict_chunk(b.images, b.proprio, b.prompt_ids, b.act_index)
            m = b.action_mask[:, : model.cfg.chunk_size, None].float().expand_as(pred)
            err = (pred - b.actions[:, : model.cfg.chunk_size]).abs() * m
            l1 += float(err.sum() / m.sum().clamp_min(1)) * k
        n += k
    model.train(was_training)
    has_aux = ds.aux is not None and cfg.aux_weight > 0
    return ValMetrics(loss_token=tok / max(n, 1), loss_action=act / max(n, 1),
                      l1=l1 / max(n, 1), num_samples=n,
                      loss_aux=aux / max(n, 1) if has_aux else None)


def _check_resume(ckpt_cfg: ModelConfig, want: ModelConfig, path: Path) -> None:
    if ckpt_cfg != want:
        diff = {k: (v, getattr(want, k)) for k, v in ckpt_cfg.to_dict().items()
                if getattr(want, k) != v}
        raise TrainError(f"{path}: cannot resume, the architecture differs from the arguments "
                         f"(checkpoint vs now: {diff})")


def train(cfg: TrainConfig, *, progress: TrainCallback | None = None, resume: bool = False,
          command: str | None = None) -> TrainResult:
    """Train per ``cfg``; ``resume=True`` continues from ``<out_dir>/last`` if it exists.

    ``progress`` receives :class:`TrainEvent` values (``TextProgress()`` draws a bar on
    stderr). ``command`` is recorded in the checkpoint (default: this process's argv).
    Returns a :class:`TrainResult`; raises :class:`TrainError`, ``DatasetError`` or
    ``CheckpointError`` for user mistakes.
    """
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    out = Path(cfg.out_dir)
    last_dir, best_dir = out / "last", out / "best"
    demos = DemoDataset(cfg.dataset)
    if len(demos) == 0:
        raise TrainError(f"{cfg.dataset}: dataset has no episodes")
    h, w = demos.meta.image_size
    if h != w:
        raise TrainError(f"{cfg.dataset}: images are {h}x{w}; the model needs square images")
    wrist = cfg.model.wrist_patch_size > 0
    if wrist and demos.meta.wrist_image_size != demos.meta.image_size:
        raise TrainError(f"{cfg.dataset}: --wrist-patch needs wrist images of the camera's size "
                         f"{demos.meta.image_size} (record with `vote-ctrl collect --wrist`); "
                         f"the dataset has {demos.meta.wrist_image_size or 'none'}")
    train_eps, val_eps = split_episodes(len(demos), cfg.val_fraction, cfg.seed)
    episodes = demos.episodes()
    aux_key: str | None = None
    aux_norm: tuple[np.ndarray, np.ndarray] | None = None
    aux_dim = 0
    if cfg.aux_weight > 0:
        if cfg.model.head == "ar":
            raise TrainError("train config: the auxiliary probe is for the VOTE heads "
                             "(aux_weight must be 0 with head 'ar')")
        aux_key = cfg.aux_key
        try:
            raw = aux_targets([episodes[i] for i in train_eps], aux_key)
        except DatasetError as e:
            raise TrainError(f"{cfg.dataset}: --aux-weight needs extra_{aux_key} in every "
                             f"episode ({aux_key!r} names extra_<key> arrays): {e}") from None
        aux_norm = (raw.mean(0), raw.std(0))
        aux_dim = raw.shape[1]

    start_step, best_l1 = 0, None
    resumed = resume and (last_dir / "config.json").is_file()
    if resumed:
        ckpt = load_checkpoint(last_dir)
        tokenizer, stats = ckpt.tokenizer, ckpt.stats
        mcfg = cfg.model_config(tokenizer, h, demos.meta.proprio_dim, aux_dim)
        _check_resume(ckpt.config, mcfg, last_dir)
        model = ckpt.model
    else:
        tokenizer = Tokenizer.from_texts(demos.instructions, max_len=cfg.model.max_text_len)
        stats = dataset_stats(episodes)
        mcfg = cfg.model_config(tokenizer, h, demos.meta.proprio_dim, aux_dim)
        model = build_model(mcfg, seed=cfg.seed)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if resumed:
        ts = load_training_state(last_dir, model, optimizer)
        start_step = int(ts["step"])
        best_l1 = ts.get("best_val_l1")
    else:
        torch.manual_seed(cfg.seed)

    chunk = mcfg.chunk_size
    train_ds = ChunkDataset([episodes[i] for i in train_eps], tokenizer, stats, chunk,
                            pad=cfg.pad, aux_key=aux_key, aux_norm=aux_norm, wrist=wrist)
    val_ds = (ChunkDataset([episodes[i] for i in val_eps], tokenizer, stats, chunk, pad=cfg.pad,
                           aux_key=aux_key, aux_norm=aux_norm, wrist=wrist)
              if val_eps else None)
    val_idx = np.array([], dtype=np.int64)
    if val_ds is not None:
        perm = np.random.default_rng([cfg.seed, 1 << 20]).permutation(len(val_ds))
        val_idx = np.sort(perm[: cfg.val_max_samples])

    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.jsonl"
    if not resumed:
        log_path.unlink(missing_ok=True)
    argv = command if command is not None else shlex.join(sys.argv)
    provenance = {
        "command": argv, "args": asdict(dataclasses.replace(cfg, model=mcfg)),
        "dataset": str(Path(cfg.dataset).resolve()),
        "dataset_episodes": len(demos), "train_episodes": train_eps, "val_episodes": val_eps,
        "train_samples": len(train_ds),
        "dataset_info": demos.meta.info,
        "aux": None if aux_norm is None else {
            "key": aux_key, "weight": cfg.aux_weight, "mean": aux_norm[0].tolist(),
            "std": aux_norm[1].tolist()},
    }
    history: list[dict[str, Any]] = []

    def log(rec: dict[str, Any]) -> None:
        history.append(rec)
        with log_path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")

    meter = RateMeter(window=20)
    tok_avg = act_avg = None
    last_terms = (0.0, 0.0, 0.0)
    val: ValMetrics | None = None
    lr = lr_at(start_step, cfg)

    def event(kind: Any, step: int, **kw: Any) -> TrainEvent:
        rate = meter.rate
        return TrainEvent(kind=kind, step=step, total_steps=cfg.steps,
                          loss_token=last_terms[0], loss_action=last_terms[1],
                          loss_total=last_terms[2], loss_token_avg=tok_avg or 0.0,
                          loss_action_avg=act_avg or 0.0, lr=lr, it_per_s=rate,
                          samples_per_s=rate * cfg.batch_size,
                          eta_s=meter.eta_s(step, cfg.steps), **kw)

    def save(step: int, best: bool) -> None:
        nonlocal best_l1
        training = {**provenance, "step": step,
                    "val": asdict(val) if val is not None else None}
        state = {"step": step, "best_val_l1": best_l1}
        save_checkpoint(last_dir, model, tokenizer, stats, training=training,
                        optimizer=optimizer, train_state=state)
        if progress:
            progress(event("save", step, path=str(last_dir)))
        if best:
            save_checkpoint(best_dir, model, tokenizer, stats, training=training)

    def run_val(step: int) -> bool:
        """Validate; True if this is the best so far (always True without a val split)."""
        nonlocal val, best_l1
        if val_ds is None:
            return True
        val = validate(model, val_ds, cfg, val_idx)
        log({"kind": "val", "step": step, **asdict(val)})
        if progress:
            progress(event("val", step, val=val))
        if best_l1 is None or val.l1 < best_l1:
            best_l1 = val.l1
            return True
        return False

    meter.update(start_step)
    step = start_step
    for step in range(start_step + 1, cfg.steps + 1):
        lr = lr_at(step - 1, cfg)
        for g in optimizer.param_groups:
            g["lr"] = lr
        batch = train_ds.batch(batch_indices(step - 1, len(train_ds), cfg.batch_size,
                                             cfg.seed))
        with autocast(cfg.precision):
            terms = compute_losses(model, batch, cfg)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
        optimizer.step()
        last_terms = (terms.token.item(), terms.action.item(), terms.total.item())
        last_aux = terms.aux.item()
        tok_avg = last_terms[0] if tok_avg is None else 0.9 * tok_avg + 0.1 * last_terms[0]
        act_avg = last_terms[1] if act_avg is None else 0.9 * act_avg + 0.1 * last_terms[1]
        meter.update(step)
        if step % cfg.log_every == 0 or step == cfg.steps:
            log({"kind": "step", "step": step, "loss_token": last_terms[0],
                 "loss_action": last_terms[1], "loss_total": last_terms[2],
                 **({"loss_aux": last_aux} if aux_key is not None else {}), "lr": lr,
                 "grad_norm": gnorm, "it_per_s": meter.rate})
        if progress:
            progress(event("step", step))
        is_best = None
        if step % cfg.val_every == 0 or step == cfg.steps:
            is_best = run_val(step)
        if step % cfg.save_every == 0 or step == cfg.steps or is_best:
            save(step, bool(is_best))

    if not best_dir.is_dir() and last_dir.is_dir():
        # resumed at the very end, or never validated: best = last
        ckpt_training = load_checkpoint(last_dir).training
        save_checkpoint(best_dir, model, tokenizer, stats, training=ckpt_training)
    if progress:
        progress(event("done", step, val=val))
    return TrainResult(out_dir=out, last=last_dir, best=best_dir, step=step, val=val,
                       best_val_l1=best_l1, model_config=mcfg, history=history)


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
