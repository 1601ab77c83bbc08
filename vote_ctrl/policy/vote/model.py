"""The VOTE model: patch tokens + instruction + ``<ACT>`` through our decoder, then a head.

Sequence layout (one row of the batch; P visual tokens, an optional proprio token, then the
tokenizer's prompt):

```
[ v_0 .. v_{P-1} | u_0 .. u_{Q-1} (wrist view, if any) | s (proprio, if proprio_dim > 0)
  | <bos> w_1 .. w_k <ACT> | pad ... ]
```

A model with a wrist view (``wrist_patch_size > 0``) takes ``images`` of shape
``[B, 2, S, S, 3]``: view 0 the policy camera, view 1 the wrist camera at the same instant. The
wrist view has its own encoder (same stem, coarser patches: the cube is large in it) whose Q
tokens follow the policy camera's; this is our addition for the last centimetre of a grasp,
which a 64 px over-the-shoulder image barely resolves (README).

VOTE heads (``head = "bottleneck" | "isotropic"``): one forward pass; the last-layer hidden
state (after the final RMSNorm) **at the ``<ACT>`` position itself** goes to the action head,
which outputs the whole chunk ``[B, N, D]`` (normalized, D = ``action_dim``). We take the
``<ACT>`` position rather than upstream's "position that predicts ``<ACT>``" (one before it) so
that ``<ACT>`` acts as a learned query token whose own embedding matters, and the position
that precedes it stays a plain language-model position trained by L_token to predict
``<ACT>``. Batches are right-padded after ``<ACT>``; causal attention means no real token ever
sees a pad, so no padding mask is needed. At inference the language-model output layer is
never evaluated.

Autoregressive baseline (``head = "ar"``, OpenVLA style) on the same backbone: the LM output
layer over the full vocabulary predicts 7 action-bin tokens, one forward step each: a prefill
over the prompt (its last position, ``<ACT>``, predicts bin token 1), then 6 KV-cached decode
steps (each feeding the token just chosen). At decode time the full ``[V]`` logits are computed
and the argmax is restricted to the 256 action-bin ids (the last 256 of the vocabulary). One
action per call (``chunk_size = 1``).

Committed-prefix conditioning (``max_delay > 0``, training-time Real-Time Chunking): the
first ``d`` actions of the chunk, those already committed for the steps the inference overlaps,
are an input. :func:`encode_commit` packs them (normalized, zero past ``d``, padded to
``max_delay``) with ``d`` one-hot; a zero-initialized linear layer maps that onto the proprio
token, so a model fine-tuned from an unconditioned checkpoint starts out equal to it. Training
draws ``d`` per sample and takes the L1 on actions ``d..N-1`` only.

Future-state conditioning (``state_ahead > 0``, after VLASH): the proprio is the state ``d``
steps ahead, where the chunk will start acting once the committed actions ran, and the chunk's
actions are for those steps on; only ``d`` one-hot goes through the (zero-initialized) layer.
The image stays the one observed: the model learns where the arm will be from the state and
what the scene is from the picture.

The proprio token is our addition (the paper's VLAs see image + instruction only): in a
low-resolution simulator the joint angles tell the policy what a 64x64 image barely shows. Set
``proprio_dim = 0`` for the paper's inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from vote_ctrl.policy.vote.decoder import Decoder, KVCache
from vote_ctrl.policy.vote.encoder import PatchEncoder
from vote_ctrl.policy.vote.heads import (
    ACTION_DIM,
    actions_to_bins,
    bins_to_actions,
    bottleneck_head,
    isotropic_head,
)
from vote_ctrl.policy.vote.settings import AR_STEPS, HEAD_TYPES, HeadType, ModelConfig
from vote_ctrl.policy.vote.tokenizer import ACT_ID, PAD_ID

IGNORE = -100  # cross-entropy ignore index


def encode_commit(prefix: torch.Tensor, delay: torch.Tensor, max_delay: int) -> torch.Tensor:
    """The committed-prefix input ``[B, max_delay * D + max_delay + 1]``.

    ``prefix [B, n, D]`` normalized actions of D numbers, row b's first ``delay[b]`` are
    committed (n >= the largest delay; rows past ``delay[b]`` are ignored); ``delay [B]`` int in
    ``0..max_delay``.
    """
    b = prefix.shape[0]
    d = delay.long().clamp(0, max_delay)
    vals = torch.zeros(b, max_delay, prefix.shape[-1], dtype=torch.float32, device=prefix.device)
    n = min(max_delay, prefix.shape[1])
    if n:
        keep = torch.arange(n, device=prefix.device)[None, :] < d[:, None]
        vals[:, :n] = prefix[:, :n].float() * keep[..., None]
    onehot = F.one_hot(d, max_delay + 1).float()
    return torch.cat([vals.reshape(b, -1), onehot], dim=1)


def encode_ahead(delay: torch.Tensor, state_ahead: int) -> torch.Tensor:
    """The future-state input ``[B, state_ahead + 1]``: ``delay [B]`` (steps, clamped to
    ``0..state_ahead``) one-hot."""
    return F.one_hot(delay.long().clamp(0, state_ahead), state_ahead + 1).float()


def encode_condition(
    cfg: ModelConfig, actions: torch.Tensor, delay: torch.Tensor
) -> torch.Tensor | None:
    """The conditioning input of a model built with ``cfg`` (None: not conditioned):
    :func:`encode_commit` of the prefix ``actions [B, n, D]`` (normalized) or
    :func:`encode_ahead`; ``delay [B]`` steps."""
    if cfg.state_ahead:
        return encode_ahead(delay, cfg.state_ahead)
    if cfg.max_delay:
        return encode_commit(actions, delay, cfg.max_delay)
    return None


@dataclass(frozen=True)
class LossTerms:
    """Scalar losses of one batch:
    ``total = lambda_token * token + lambda_action * action + lambda_aux * aux``.

    ``action`` is the L1 in normalized space (VOTE heads) or the cross-entropy over the 7
    action tokens (AR). ``aux`` is the L1 of the auxiliary probe on standardized targets (0
    without a probe or targets).
    """

    total: torch.Tensor
    token: torch.Tensor
    action: torch.Tensor
    aux: torch.Tensor


class VoteModel(nn.Module):
    """Vision encoder + token embeddings + decoder + LM output layer + (VOTE) action head.

    Inputs everywhere: ``images`` uint8 ``[B, S, S, 3]`` (``[B, 2, S, S, 3]`` with a wrist
    view: policy camera, then wrist); ``proprio`` float32 ``[B, P]``
    (normalized, ignored if ``proprio_dim == 0``); ``prompt_ids`` int64 ``[B, L]`` right-padded
    ``<bos> words <ACT> <pad>...``; ``act_index`` int64 ``[B]``, the column of ``<ACT>`` in
    ``prompt_ids`` (None = the last column for every row).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.vocab_size == 0:
            raise ValueError(
                "model.vocab_size is 0: set it from the tokenizer (text ids + "
                f"{cfg.num_action_bins} action bins) before building a model"
            )
        self.cfg = cfg
        h = cfg.hidden_size
        self.encoder = PatchEncoder(
            cfg.image_size, cfg.patch_size, h, cfg.stem_channels, cfg.stem_layers, cfg.keypoints
        )
        self.wrist_encoder = (
            PatchEncoder(
                cfg.image_size,
                cfg.wrist_patch_size,
                h,
                cfg.stem_channels,
                cfg.stem_layers,
                cfg.keypoints,
            )
            if cfg.wrist_patch_size
            else None
        )
        self.proprio_proj = nn.Linear(cfg.proprio_dim, h) if cfg.proprio_dim > 0 else None
        self.commit_proj: nn.Linear | None = None
        if cfg.conditioned_delay > 0:
            self.commit_proj = nn.Linear(cfg.commit_width, h)
            nn.init.zeros_(self.commit_proj.weight)
            nn.init.zeros_(self.commit_proj.bias)
        self.tok_emb = nn.Embedding(cfg.vocab_size, h)
        self.decoder = Decoder(
            h,
            cfg.num_layers,
            cfg.num_heads,
            cfg.mlp_width,
            cfg.max_seq_len,
            cfg.rope_theta,
            cfg.norm_eps,
        )
        self.lm_head = nn.Linear(h, cfg.vocab_size, bias=False)
        self.head: nn.Module | None = None
        if cfg.head == "bottleneck":
            self.head = bottleneck_head(
                h, cfg.chunk_size, cfg.head_blocks, cfg.head_dropout, cfg.action_dim
            )
        elif cfg.head == "isotropic":
            self.head = isotropic_head(
                h, cfg.chunk_size, cfg.head_blocks, cfg.head_dropout, cfg.action_dim
            )
        self.aux_head = nn.Linear(h, cfg.aux_dim) if cfg.aux_dim > 0 else None
        self.aux_kp_head = (
            nn.Linear(h, cfg.aux_dim) if cfg.aux_dim > 0 and cfg.keypoints > 0 else None
        )
        self._init_backbone()

    def _init_backbone(self) -> None:
        """LLaMA/GPT-style init: N(0, 0.02), residual output projections scaled by 1/sqrt(2L)."""
        for mod in (self.tok_emb, self.lm_head, self.decoder):
            for p_name, p in mod.named_parameters():
                if p.dim() == 2:
                    std = 0.02
                    if p_name.endswith(("wo.weight", "w2.weight")):
                        std /= math.sqrt(2 * self.cfg.num_layers)
                    nn.init.normal_(p, std=std)

    # -- the shared forward --------------------------------------------------------------------

    def embed(
        self,
        images: torch.Tensor,
        proprio: torch.Tensor | None,
        prompt_ids: torch.Tensor,
        commit: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Input embeddings ``[B, prefix_len + L, H]``; ``commit`` (:func:`encode_commit`, a
        conditioned model only; None = nothing committed) is added to the proprio token."""
        if self.wrist_encoder is None:
            parts = [self.encoder(images)]
        else:
            s = self.cfg.image_size
            if images.dim() != 5 or images.shape[1:] != (2, s, s, 3):
                raise ValueError(
                    f"a model with a wrist view expects images [B, 2, {s}, {s}, 3] "
                    f"(policy camera, wrist), got {tuple(images.shape)}"
                )
            parts = [self.encoder(images[:, 0]), self.wrist_encoder(images[:, 1])]
        if self.proprio_proj is not None:
            if proprio is None or proprio.shape[-1] != self.cfg.proprio_dim:
                got = None if proprio is None else tuple(proprio.shape)
                raise ValueError(f"expected proprio [B, {self.cfg.proprio_dim}], got {got}")
            tok = self.proprio_proj(proprio.to(parts[0].dtype))
            if self.commit_proj is not None:
                if commit is None:
                    zero = torch.zeros(proprio.shape[0], dtype=torch.long, device=proprio.device)
                    commit = encode_condition(
                        self.cfg, proprio.new_zeros(proprio.shape[0], 0, self.cfg.action_dim), zero
                    )
                    assert commit is not None
                tok = tok + self.commit_proj(commit.to(tok.dtype))
            parts.append(tok[:, None])
        parts.append(self.tok_emb(prompt_ids))
        return torch.cat(parts, dim=1)

    def _act_positions(
        self, prompt_ids: torch.Tensor, act_index: torch.Tensor | None
    ) -> torch.Tensor:
        if act_index is None:
            act_index = torch.full((prompt_ids.shape[0],), prompt_ids.shape[1] - 1)
        return act_index.long() + self.cfg.prefix_len

    def act_hidden(
        self,
        images: torch.Tensor,
        proprio: torch.Tensor | None,
        prompt_ids: torch.Tensor,
        act_index: torch.Tensor | None = None,
        commit: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Last-layer hidden state at the ``<ACT>`` position, ``[B, H]`` (see module doc)."""
        hs = self.decoder(self.embed(images, proprio, prompt_ids, commit))
        pos = self._act_positions(prompt_ids, act_index)
        return hs[torch.arange(hs.shape[0]), pos]

    # -- VOTE heads ----------------------------------------------------------------------------

    def predict_chunk(
        self,
        images: torch.Tensor,
        proprio: torch.Tensor | None,
        prompt_ids: torch.Tensor,
        act_index: torch.Tensor | None = None,
        commit: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One forward pass -> normalized chunk ``[B, N, D]`` (VOTE heads only)."""
        if self.head is None:
            raise TypeError("predict_chunk needs a VOTE head; use generate_actions for 'ar'")
        return self.head(self.act_hidden(images, proprio, prompt_ids, act_index, commit))

    # -- autoregressive baseline ---------------------------------------------------------------

    def _bin_argmax(self, logits: torch.Tensor) -> torch.Tensor:
        """``[B, V]`` full-vocabulary logits -> bin index ``[B]`` (argmax over the bin ids)."""
        return logits[:, self.cfg.action_token_start :].argmax(dim=-1)

    def generate_bins(
        self, images: torch.Tensor, proprio: torch.Tensor | None, prompt_ids: torch.Tensor
    ) -> tuple[torch.Tensor, KVCache]:
        """Greedy decode of 7 action-bin tokens: prefill + 6 cached steps = 7 forward passes.

        ``prompt_ids [B, L]`` must end with ``<ACT>`` in every row (no padding; see
        :meth:`generate_actions` for mixed lengths). Returns bins ``[B, 7]`` and the cache
        (its ``length`` is ``prefix_len + L + 6``: the 7th token is never fed back).
        """
        x = self.embed(images, proprio, prompt_ids)
        cache = self.decoder.new_cache(x.shape[0], x.shape[1] + AR_STEPS - 1)
        h = self.decoder(x, cache)
        bins: list[torch.Tensor] = []
        for step in range(AR_STEPS):
            logits = self.lm_head(h[:, -1])  # the full output layer, [B, V]
            b = self._bin_argmax(logits)
            bins.append(b)
            if step < AR_STEPS - 1:
                tok = (b + self.cfg.action_token_start)[:, None]
                h = self.decoder(self.tok_emb(tok), cache)
        return torch.stack(bins, dim=1), cache

    def generate_actions(
        self,
        images: torch.Tensor,
        proprio: torch.Tensor | None,
        prompt_ids: torch.Tensor,
        act_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Greedy AR decode -> normalized action ``[B, 1, 7]`` at the bin centres.

        Rows with different prompt lengths are decoded in groups of equal length.
        """
        if not self.cfg.is_ar:
            raise TypeError("generate_actions is for the autoregressive head")
        b = prompt_ids.shape[0]
        if act_index is None:
            act_index = torch.full((b,), prompt_ids.shape[1] - 1)
        out = torch.empty(b, ACTION_DIM, dtype=torch.long)
        for n in torch.unique(act_index).tolist():
            rows = (act_index == n).nonzero().flatten()
            pro = None if proprio is None else proprio[rows]
            out[rows], _ = self.generate_bins(images[rows], pro, prompt_ids[rows, : n + 1])
        return bins_to_actions(out)[:, None]

    # -- training ------------------------------------------------------------------------------

    def losses(
        self,
        images: torch.Tensor,
        proprio: torch.Tensor | None,
        prompt_ids: torch.Tensor,
        act_index: torch.Tensor,
        actions: torch.Tensor,
        action_mask: torch.Tensor | None = None,
        *,
        lambda_token: float = 0.01,
        lambda_action: float = 0.99,
        aux_target: torch.Tensor | None = None,
        lambda_aux: float = 0.0,
        delay: torch.Tensor | None = None,
    ) -> LossTerms:
        """Training losses of one batch (docs/vote-method.md, 'Training losses').

        ``actions [B, N', D]`` normalized targets (N' >= chunk_size; the first chunk_size are
        used), ``action_mask [B, N']`` True where the target is a real step (False = padded past
        the episode end, excluded from L1). L_token: cross-entropy of the LM output layer on the
        instruction words and ``<ACT>`` (each predicted from the position before it).
        ``aux_target [B, aux_dim]`` (standardized) trains the auxiliary probe on the ``<ACT>``
        hidden state; it needs a model built with ``aux_dim``. ``delay [B]`` (a conditioned
        model): how many leading target actions are given as the committed prefix (the caller
        leaves them out of ``action_mask``: the L1 is on the rest), or (``state_ahead``) how
        many steps ahead the proprio and targets are (the caller shifted them).
        """
        cfg = self.cfg
        b, length = prompt_ids.shape
        p0 = cfg.prefix_len
        act_index = act_index.long()
        # next-token targets over the prompt: position j predicts prompt_ids[j + 1]
        tgt_text = torch.full((b, length), IGNORE, dtype=torch.long)
        nxt = prompt_ids[:, 1:]
        tgt_text[:, :-1] = torch.where(nxt == PAD_ID, IGNORE, nxt)
        if cfg.is_ar:
            bins = actions_to_bins(actions[:, 0]) + cfg.action_token_start  # [B, 7]
            ids = torch.full((b, length + AR_STEPS - 1), PAD_ID, dtype=torch.long)
            ids[:, :length] = prompt_ids
            cols = act_index[:, None] + torch.arange(1, AR_STEPS)[None]  # a_1..a_6 fed back
            ids.scatter_(1, cols, bins[:, :-1])
            x = self.embed(images, proprio, ids)
            kp_token = x[:, cfg.num_main_tokens - 1] if cfg.keypoints else None
            hs = self.decoder(x)[:, p0:]
            logits = self.lm_head(hs)  # [B, L + 6, V]
            tgt_tok = torch.full(ids.shape, IGNORE, dtype=torch.long)
            tgt_tok[:, :length] = tgt_text
            tgt_tok[torch.arange(b), act_index] = IGNORE  # <ACT> predicts a_1, not text
            tgt_act = torch.full(ids.shape, IGNORE, dtype=torch.long)
            tgt_act.scatter_(1, act_index[:, None] + torch.arange(AR_STEPS)[None], bins)
            flat = logits.reshape(-1, cfg.vocab_size)
            token = F.cross_entropy(flat, tgt_tok.flatten(), ignore_index=IGNORE)
            action = F.cross_entropy(flat, tgt_act.flatten(), ignore_index=IGNORE)
            act_h = hs[torch.arange(b), act_index]
        else:
            assert self.head is not None
            commit = None
            if delay is not None:
                commit = encode_condition(cfg, actions, delay)
            x = self.embed(images, proprio, prompt_ids, commit)
            kp_token = x[:, cfg.num_main_tokens - 1] if cfg.keypoints else None
            hs = self.decoder(x)[:, p0:]
            logits = self.lm_head(hs[:, :-1])
            token = F.cross_entropy(
                logits.reshape(-1, cfg.vocab_size), tgt_text[:, :-1].flatten(), ignore_index=IGNORE
            )
            act_h = hs[torch.arange(b), act_index]
            # errors in float32 even under bf16 autocast (targets keep their precision)
            pred = self.head(act_h).float()  # [B, N, D]
            target = actions[:, : cfg.chunk_size].float()
            err = (pred - target).abs()
            if action_mask is None:
                action = err.mean()
            else:
                m = action_mask[:, : cfg.chunk_size, None].to(err.dtype).expand_as(err)
                action = (err * m).sum() / m.sum().clamp_min(1.0)
        if not torch.isfinite(token):  # a batch without text targets (prompt "<bos> <ACT>")
            token = torch.zeros((), dtype=torch.float32)
        aux = torch.zeros(())
        if aux_target is not None:
            if self.aux_head is None or aux_target.shape != (b, cfg.aux_dim):
                raise ValueError(
                    f"aux_target {tuple(aux_target.shape)} needs a model with "
                    f"aux_dim = {aux_target.shape[-1]} (this one: {cfg.aux_dim})"
                )
            tgt = aux_target.float()
            aux = (self.aux_head(act_h).float() - tgt).abs().mean()
            if self.aux_kp_head is not None and kp_token is not None:
                aux = 0.5 * (aux + (self.aux_kp_head(kp_token).float() - tgt).abs().mean())
        total = lambda_token * token + lambda_action * action + lambda_aux * aux
        return LossTerms(total=total, token=token, action=action, aux=aux)


def build_model(cfg: ModelConfig, *, seed: int | None = 0) -> VoteModel:
    """A freshly initialized model; with ``seed`` the weights are reproducible."""
    if seed is None:
        return VoteModel(cfg)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return VoteModel(cfg)


def parameter_counts(model: VoteModel) -> dict[str, int]:
    """Parameters per part: encoder (+ proprio), embedding, decoder, lm_head, head, total."""

    def n(m: nn.Module | None) -> int:
        return 0 if m is None else sum(p.numel() for p in m.parameters())

    counts = {
        "encoder": n(model.encoder) + n(model.wrist_encoder) + n(model.proprio_proj),
        "embedding": n(model.tok_emb),
        "decoder": n(model.decoder),
        "lm_head": n(model.lm_head),
        "head": n(model.head),
        "aux_probe": n(model.aux_head) + n(model.aux_kp_head),
    }
    counts["total"] = sum(counts.values())
    return counts


__all__ = [
    "ACT_ID",
    "AR_STEPS",
    "HEAD_TYPES",
    "HeadType",
    "LossTerms",
    "ModelConfig",
    "VoteModel",
    "build_model",
    "parameter_counts",
]
