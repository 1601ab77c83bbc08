"""The device a training run uses and multi-process data-parallel training (torch.distributed).

Device (:func:`resolve_device`): ``auto`` is ``cuda`` when ``torch.cuda.is_available()``, else
``cpu``; ``cuda`` without a GPU is a :class:`TrainError` naming ``--device cuda`` before
anything loads. Under a multi-process launch rank ``r`` uses ``cuda:<LOCAL_RANK>``.

Data parallelism (:func:`dist_env`, :func:`open_dist`, :class:`Dist`): ``torchrun`` starts one
process per rank and sets ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT``; with ``WORLD_SIZE > 1`` the run joins the process group (``nccl`` on CUDA,
``gloo`` on the CPU) and wraps the model in ``DistributedDataParallel``. ``batch_size`` is the
GLOBAL batch: step ``s`` draws the same ``batch_indices(s, n, batch_size, seed)`` as a
single-process run and rank ``r`` takes the ``r``-th contiguous slice of ``batch_size /
WORLD_SIZE`` samples (:func:`shard`).

The model's losses are means over different counts (the L1 over unmasked chunk steps, the
cross-entropy over non-padding prompt tokens), so the plain DDP average of per-rank means is
not the mean over the global batch. :func:`loss_counts` gives each rank's counts, and
:func:`ddp_loss` weights each term by ``WORLD_SIZE * local_count / global_count``: DDP's
averaged gradient is then the gradient of the single-process loss on the whole global batch,
and :func:`ddp_loss` also returns the global loss values for the log.
"""

from __future__ import annotations

import contextlib
import datetime
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.distributed as tdist
from torch import nn

from vote_ctrl.policy.vote.data import Batch
from vote_ctrl.policy.vote.model import LossTerms
from vote_ctrl.policy.vote.settings import ModelConfig, TrainError
from vote_ctrl.policy.vote.tokenizer import PAD_ID

DeviceKind = Literal["auto", "cpu", "cuda"]
DIST_ENV = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
"""The environment variables of a torchrun launch."""
TIMEOUT_S = 1800.0
"""Seconds a collective waits for the other ranks (validation on rank 0 included)."""


@dataclass(frozen=True)
class DistEnv:
    """A multi-process launch's place: ``world_size`` processes, this one is ``rank`` (0 is
    the one that writes), ``local_rank`` on its machine (its GPU index on CUDA)."""

    world_size: int
    rank: int
    local_rank: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def dist_env(environ: Mapping[str, str] | None = None) -> DistEnv | None:
    """The torchrun launch described by ``environ`` (default ``os.environ``), or None for a
    single process (no ``WORLD_SIZE``, or ``WORLD_SIZE=1``). A launch missing one of
    :data:`DIST_ENV` or with a bad rank is a :class:`TrainError`."""
    env = os.environ if environ is None else environ
    if int(env.get("WORLD_SIZE", "1") or "1") <= 1:
        return None
    missing = [k for k in DIST_ENV if not env.get(k)]
    if missing:
        raise TrainError(
            f"train: WORLD_SIZE={env['WORLD_SIZE']} but {', '.join(missing)} unset "
            "(launch with `torchrun --nproc_per_node N -m vote_ctrl.cli train ...`)"
        )
    world, rank, local = int(env["WORLD_SIZE"]), int(env["RANK"]), int(env["LOCAL_RANK"])
    if not 0 <= rank < world or local < 0:
        raise TrainError(f"train: RANK={rank} / LOCAL_RANK={local} outside WORLD_SIZE={world}")
    return DistEnv(world, rank, local)


def resolve_device(requested: DeviceKind, local_rank: int = 0) -> torch.device:
    """The device of ``--device requested``: ``auto`` = ``cuda`` if available, else ``cpu``;
    ``cuda`` is ``cuda:<local_rank>``. Raises :class:`TrainError` for ``cuda`` without a GPU
    (or without GPU ``local_rank``)."""
    if requested == "cpu" or (requested == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if requested not in ("auto", "cuda"):
        raise TrainError(f"train --device: expected auto, cpu or cuda, got {requested!r}")
    if not torch.cuda.is_available():
        raise TrainError(
            "train --device cuda: torch sees no CUDA GPU (torch.cuda.is_available() is False; "
            f"torch {torch.__version__}, built for CUDA {torch.version.cuda or 'none'}); "
            "use --device cpu or auto"
        )
    if local_rank >= torch.cuda.device_count():
        raise TrainError(
            f"train --device cuda: LOCAL_RANK {local_rank} but only "
            f"{torch.cuda.device_count()} GPU(s) visible (one process per GPU)"
        )
    return torch.device("cuda", local_rank)


def local_batch_size(batch_size: int, world_size: int) -> int:
    """Samples per rank of a global batch of ``batch_size``; a :class:`TrainError` unless
    ``world_size`` divides it."""
    if batch_size % world_size:
        raise TrainError(
            f"train --batch-size {batch_size}: the global batch must divide by the world size "
            f"{world_size} (each of the {world_size} processes takes an equal share); use e.g. "
            f"{max(world_size, batch_size - batch_size % world_size)}"
        )
    return batch_size // world_size


def shard(indices: np.ndarray, rank: int, world_size: int) -> np.ndarray:
    """Rank ``rank``'s contiguous slice of a global batch's ``indices`` (disjoint, equal)."""
    k = local_batch_size(len(indices), world_size)
    return indices[rank * k : (rank + 1) * k]


def rank_seed(seed: int, rank: int, step: int = 0) -> int:
    """The torch (dropout) seed of rank ``rank``: ``seed`` itself for rank 0 of a fresh run
    (its stream is a single-process run's), a hash of (seed, rank, step) otherwise."""
    if rank == 0 and step == 0:
        return seed
    return int(np.random.SeedSequence([seed & 0xFFFFFFFF, rank, step, 7]).generate_state(1)[0])


def loss_counts(batch: Batch, cfg: ModelConfig) -> torch.Tensor:
    """float64 ``[3]``: how many targets :meth:`VoteModel.losses` averages over in ``batch``
    for the token, action and auxiliary terms (mirrors its normalizers: non-padding
    next-token targets of the prompt; D x unmasked chunk steps (D = ``action_dim``), or 7 bins
    per sample for the AR head; one row per sample for the probe)."""
    tok = (batch.prompt_ids[:, 1:] != PAD_ID).sum()
    if cfg.is_ar:
        act = torch.tensor(cfg.action_dim * len(batch))
    else:
        act = cfg.action_dim * batch.action_mask[:, : cfg.chunk_size].sum()
    return torch.stack([tok.double(), act.double(), torch.tensor(float(len(batch)))]).double()


def ddp_loss(
    terms: LossTerms,
    counts: torch.Tensor,
    global_counts: torch.Tensor,
    world_size: int,
    lambdas: tuple[float, float, float],
) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss this rank back-propagates and its share of the global losses.

    ``counts`` / ``global_counts``: :func:`loss_counts` of this rank's and of the whole
    global batch; ``lambdas``: the token, action and auxiliary weights. Returns ``(loss,
    share)``: ``loss = world_size * sum(lambda * term * count / global_count)`` (DDP's mean
    of its gradients is the gradient of the global-batch loss) and ``share [3]`` float64, the
    detached ``term * count / global_count`` whose sum over ranks is the global token, action
    and auxiliary loss.
    """
    w = (counts / global_counts.clamp_min(1.0)).tolist()
    parts = (terms.token, terms.action, terms.aux)
    loss = sum(
        (world_size * lam * wi * t for lam, wi, t in zip(lambdas, w, parts, strict=True) if lam),
        start=torch.zeros((), device=terms.total.device),
    )
    share = torch.stack([t.detach().double().cpu() * wi for t, wi in zip(parts, w, strict=True)])
    return loss, share


class LossModule(nn.Module):
    """``forward(batch) = fn(model, batch)``: puts the model's loss computation behind
    ``forward`` so that ``DistributedDataParallel`` (which hooks ``forward``) syncs it."""

    def __init__(self, model: nn.Module, fn: Callable[[Any, Batch], LossTerms]) -> None:
        super().__init__()
        self.model = model
        self.fn = fn

    def forward(self, batch: Batch) -> LossTerms:
        return self.fn(self.model, batch)


class Dist:
    """The collectives a training run needs; every method is a no-op (or the identity) in a
    single process (``env`` None), so the loop reads the same either way."""

    def __init__(self, env: DistEnv | None, device: torch.device) -> None:
        self.env, self.device = env, device

    @property
    def world_size(self) -> int:
        return 1 if self.env is None else self.env.world_size

    @property
    def rank(self) -> int:
        return 0 if self.env is None else self.env.rank

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.env is not None

    def wrap(self, module: nn.Module) -> nn.Module:
        """``module`` in ``DistributedDataParallel`` (gradients averaged over the ranks), or
        ``module`` itself in a single process."""
        if self.env is None:
            return module
        ids = [self.device.index] if self.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(module, device_ids=ids)

    def all_sum(self, x: torch.Tensor) -> torch.Tensor:
        """The element-wise sum of ``x`` over the ranks (a new CPU tensor of ``x``'s dtype)."""
        if self.env is None:
            return x.clone()
        y = x.to(self.device, copy=True)
        tdist.all_reduce(y, op=tdist.ReduceOp.SUM)
        return y.cpu()

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank (picklable)."""
        if self.env is None:
            return obj
        box = [obj]
        tdist.broadcast_object_list(box, src=0, device=self._obj_device)
        return box[0]

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj`` in rank order, on every rank."""
        if self.env is None:
            return [obj]
        out: list[Any] = [None] * self.world_size
        tdist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.env is not None:
            tdist.barrier(device_ids=[self.device.index] if self.device.type == "cuda" else None)

    @property
    def _obj_device(self) -> torch.device | None:
        return self.device if self.device.type == "cuda" else None


def rng_state(device: torch.device) -> dict[str, str | None]:
    """This process's torch RNG states as hex: ``cpu`` and (on CUDA) ``cuda``."""
    cuda = (
        torch.cuda.get_rng_state(device).numpy().tobytes().hex() if device.type == "cuda" else None
    )
    return {"cpu": torch.get_rng_state().numpy().tobytes().hex(), "cuda": cuda}


def set_rng_state(state: Mapping[str, str | None], device: torch.device) -> None:
    """Restore an :func:`rng_state` (its ``cuda`` part only on CUDA)."""

    def tensor(h: str) -> torch.Tensor:
        return torch.frombuffer(bytearray(bytes.fromhex(h)), dtype=torch.uint8).clone()

    cpu = state.get("cpu")
    if cpu:
        torch.set_rng_state(tensor(cpu))
    cuda = state.get("cuda")
    if cuda and device.type == "cuda":
        torch.cuda.set_rng_state(tensor(cuda), device)


@contextlib.contextmanager
def open_dist(env: DistEnv | None, device: torch.device) -> Iterator[Dist]:
    """Join the process group of ``env`` (``nccl`` on CUDA, ``gloo`` on the CPU; rendezvous
    from ``MASTER_ADDR`` / ``MASTER_PORT``) for the block, and leave it at the end, also on an
    error. A single process (``env`` None) joins nothing."""
    if env is None:
        yield Dist(None, device)
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    tdist.init_process_group(
        backend,
        init_method="env://",
        rank=env.rank,
        world_size=env.world_size,
        timeout=datetime.timedelta(seconds=TIMEOUT_S),
    )
    try:
        yield Dist(env, device)
    finally:
        with contextlib.suppress(RuntimeError, ValueError):
            tdist.destroy_process_group()
