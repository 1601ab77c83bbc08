"""Action heads and the 256-bin discretization of the AR baseline (docs/vote-method.md,
'Action heads' and 'Autoregressive baseline').

Bottleneck head (the paper's), W = H / 4:

```
input:  LayerNorm(H) -> Linear(H, W) -> SiLU                      (no dropout)
blocks: num_blocks x  x + Dropout(0.1)( Linear(4W -> W)( SiLU( Linear(W -> 4W)( LayerNorm(x) ) ) ) )
output: LayerNorm(W) -> Linear(W, N*7) -> reshape (B, N, 7)
```

Isotropic head (the ablation): the same residual MLP with every layer at width H, i.e. W = H
(blocks still expand 4x, to 4H, as the bottleneck's do).

Both output a chunk in *normalized* action space: dims 0..5 are trained against targets in
[-1, 1], the gripper (dim 6) against [0, 1] (docs/vote-method.md, 'Action normalization').

Parameter count of a head with input H, width W, N actions, b blocks (LayerNorm has weight and
bias, every Linear a bias): ``2H + (HW + W) + b(2W + 4W^2 + 4W + 4W^2 + W) + 2W + (7NW + 7N)``.
"""

from __future__ import annotations

import torch
from torch import nn

from vote_ctrl.chunks import ACTION_DIM
from vote_ctrl.policy.vote.settings import NUM_BINS


class ResidualBlock(nn.Module):
    """``x + Dropout(Linear(4W->W)(SiLU(Linear(W->4W)(LayerNorm(x)))))``."""

    def __init__(self, width: int, dropout: float = 0.1, expansion: int = 4) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, expansion * width)
        self.act = nn.SiLU()
        self.fc2 = nn.Linear(expansion * width, width)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.drop(self.fc2(self.act(self.fc1(self.norm(x)))))


class ResidualMLPHead(nn.Module):
    """``[B, H]`` hidden state -> ``[B, N, D]`` action chunk through a residual MLP of width W.

    Args:
        hidden: H, the decoder width.  width: W (H/4 bottleneck, H isotropic).
        chunk_size: N.  num_blocks: residual blocks.  dropout: inside the blocks only.
        action_dim: D, numbers per action (7: Bridge deltas).
    """

    def __init__(
        self,
        hidden: int,
        width: int,
        chunk_size: int,
        num_blocks: int,
        dropout: float = 0.1,
        action_dim: int = ACTION_DIM,
    ) -> None:
        super().__init__()
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self.in_norm = nn.LayerNorm(hidden)
        self.in_proj = nn.Linear(hidden, width)
        self.in_act = nn.SiLU()
        self.blocks = nn.ModuleList(ResidualBlock(width, dropout) for _ in range(num_blocks))
        self.out_norm = nn.LayerNorm(width)
        self.out_proj = nn.Linear(width, chunk_size * action_dim)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        x = self.in_act(self.in_proj(self.in_norm(h)))
        for block in self.blocks:
            x = block(x)
        return self.out_proj(self.out_norm(x)).view(h.shape[0], self.chunk_size, self.action_dim)


def bottleneck_head(
    hidden: int,
    chunk_size: int,
    num_blocks: int,
    dropout: float = 0.1,
    action_dim: int = ACTION_DIM,
) -> ResidualMLPHead:
    """The paper's head: width W = H / 4."""
    if hidden % 4:
        raise ValueError(f"bottleneck head needs H divisible by 4, got {hidden}")
    return ResidualMLPHead(hidden, hidden // 4, chunk_size, num_blocks, dropout, action_dim)


def isotropic_head(
    hidden: int,
    chunk_size: int,
    num_blocks: int,
    dropout: float = 0.1,
    action_dim: int = ACTION_DIM,
) -> ResidualMLPHead:
    """The ablation: every layer at width H."""
    return ResidualMLPHead(hidden, hidden, chunk_size, num_blocks, dropout, action_dim)


def head_param_count(
    hidden: int, width: int, chunk_size: int, num_blocks: int, action_dim: int = ACTION_DIM
) -> int:
    """Closed-form parameter count of :class:`ResidualMLPHead` (see the module docstring)."""
    w = width
    block = 2 * w + (w * 4 * w + 4 * w) + (4 * w * w + w)
    return (
        2 * hidden
        + hidden * w
        + w
        + num_blocks * block
        + 2 * w
        + action_dim * chunk_size * w
        + action_dim * chunk_size
    )


# -- the autoregressive baseline's action tokens ---------------------------------------------
# Every dim is cut into NUM_BINS uniform bins over its normalized range: dims 0..5 over
# [-1, 1] (bounds_q99 output), the gripper over [0, 1] (it is not normalized). A value maps to
# bin floor((a - lo) / (hi - lo) * 256) clipped to 0..255 and decodes to the bin centre, so the
# round-trip error is at most half a bin (1/256 for dims 0..5, 1/512 for the gripper).
# (OpenVLA uses 256 edges, i.e. 255 centres, on every dim; we use 256 centres per dim.)

_LO = torch.tensor([-1.0] * 6 + [0.0])
_HI = torch.tensor([1.0] * 7)


def actions_to_bins(a: torch.Tensor) -> torch.Tensor:
    """Normalized actions ``[..., 7]`` -> bin indices ``[..., 7]`` (int64 in 0..255)."""
    lo, hi = _LO.to(a), _HI.to(a)
    idx = torch.floor((a - lo) / (hi - lo) * NUM_BINS)
    return idx.clamp(0, NUM_BINS - 1).long()


def bins_to_actions(idx: torch.Tensor) -> torch.Tensor:
    """Bin indices ``[..., 7]`` -> normalized actions at the bin centres (float32)."""
    lo, hi = _LO, _HI
    return lo + (idx.float() + 0.5) * (hi - lo) / NUM_BINS
