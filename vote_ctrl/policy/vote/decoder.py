"""A compact LLaMA-style decoder of our own: RMSNorm, rotary positions, SwiGLU, causal SDPA.

Why our own rather than ``transformers``: no extra dependency (and nothing that could fetch
weights or configs at run time), full control of the KV cache (a preallocated per-layer
buffer with an explicit write position, so the autoregressive baseline's 7 decode steps are
exactly 7 forward calls with no hidden re-computation), and it is small enough to read in one
sitting. Layout per layer (pre-norm, as LLaMA):

```
x = x + Wo( attn( rope(Wq RMSNorm(x)), rope(Wk RMSNorm(x)), Wv RMSNorm(x) ) )   causal
x = x + W2( silu(W1 RMSNorm(x)) * W3 RMSNorm(x) )                              SwiGLU
```
followed by a final RMSNorm. Shapes: ``B`` batch, ``T`` new tokens, ``H`` hidden size,
``nh`` heads, ``hd = H / nh``. Rotary embeddings use the "rotate half" form with base
``rope_theta`` over absolute positions ``start .. start + T - 1``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RMSNorm(nn.Module):
    """``x / rms(x) * weight`` over the last dim (no mean subtraction, no bias)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def rope_tables(max_len: int, head_dim: int, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables ``[max_len, head_dim]`` for rotary embeddings (rotate-half layout)."""
    inv = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim))
    ang = torch.arange(max_len, dtype=torch.float64)[:, None] * inv[None, :]
    ang = torch.cat([ang, ang], dim=-1)
    return ang.cos().float(), ang.sin().float()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate ``x [B, nh, T, hd]`` by position tables ``cos, sin [T, hd]``."""
    half = x.shape[-1] // 2
    rot = torch.cat([-x[..., half:], x[..., :half]], dim=-1)
    return x * cos + rot * sin


class KVCache:
    """Preallocated keys/values of every layer: ``[B, nh, max_len, hd]`` each.

    ``length`` is the number of positions written so far; a forward call with a cache writes
    its T new positions at ``length .. length + T - 1`` and then advances ``length``.
    """

    def __init__(
        self,
        num_layers: int,
        batch: int,
        num_heads: int,
        max_len: int,
        head_dim: int,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        shape = (batch, num_heads, max_len, head_dim)
        self.k = [torch.zeros(shape, dtype=dtype) for _ in range(num_layers)]
        self.v = [torch.zeros(shape, dtype=dtype) for _ in range(num_layers)]
        self.max_len = max_len
        self.length = 0


class Attention(nn.Module):
    """Multi-head causal self-attention with rotary positions and an optional KV cache."""

    def __init__(self, hidden: int, num_heads: int) -> None:
        super().__init__()
        self.nh = num_heads
        self.hd = hidden // num_heads
        self.wq = nn.Linear(hidden, hidden, bias=False)
        self.wk = nn.Linear(hidden, hidden, bias=False)
        self.wv = nn.Linear(hidden, hidden, bias=False)
        self.wo = nn.Linear(hidden, hidden, bias=False)

    def forward(
        self,
        x: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        cache: KVCache | None,
        layer: int,
        start: int,
    ) -> torch.Tensor:
        """``x [B, T, H]`` at positions ``start..start+T-1``; returns ``[B, T, H]``."""
        b, t, h = x.shape
        q = self.wq(x).view(b, t, self.nh, self.hd).transpose(1, 2)
        k = self.wk(x).view(b, t, self.nh, self.hd).transpose(1, 2)
        v = self.wv(x).view(b, t, self.nh, self.hd).transpose(1, 2)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if cache is not None:
            cache.k[layer][:, :, start : start + t] = k
            cache.v[layer][:, :, start : start + t] = v
            k = cache.k[layer][:, :, : start + t]
            v = cache.v[layer][:, :, : start + t]
        if start == 0:
            # prefill: square causal mask
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        elif t == 1:
            # one decode step: the new token sees every cached position
            y = F.scaled_dot_product_attention(q, k, v)
        else:
            # several new tokens after a cached prefix: bottom-right aligned causal mask
            qpos = torch.arange(start, start + t)[:, None]
            mask = torch.arange(start + t)[None, :] <= qpos
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.wo(y.transpose(1, 2).reshape(b, t, h))


class SwiGLU(nn.Module):
    """``W2(silu(W1 x) * W3 x)`` with inner width ``inner``."""

    def __init__(self, hidden: int, inner: int) -> None:
        super().__init__()
        self.w1 = nn.Linear(hidden, inner, bias=False)
        self.w3 = nn.Linear(hidden, inner, bias=False)
        self.w2 = nn.Linear(inner, hidden, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


class DecoderLayer(nn.Module):
    """One pre-norm LLaMA block."""

    def __init__(self, hidden: int, num_heads: int, mlp_inner: int, eps: float) -> None:
        super().__init__()
        self.attn_norm = RMSNorm(hidden, eps)
        self.attn = Attention(hidden, num_heads)
        self.mlp_norm = RMSNorm(hidden, eps)
        self.mlp = SwiGLU(hidden, mlp_inner)

    def forward(
        self,
        x: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        cache: KVCache | None,
        layer: int,
        start: int,
    ) -> torch.Tensor:
        x = x + self.attn(self.attn_norm(x), cos, sin, cache, layer, start)
        return x + self.mlp(self.mlp_norm(x))


class Decoder(nn.Module):
    """Stack of ``num_layers`` blocks and a final RMSNorm over input embeddings.

    Args:
        hidden: H.  num_layers: blocks.  num_heads: nh (H must divide, hd must be even).
        mlp_inner: SwiGLU inner width.  max_len: longest sequence (rotary table size).
        rope_theta: rotary base.  eps: RMSNorm epsilon.

    ``forward_calls`` counts calls of :meth:`forward` (the autoregressive tests and the
    benchmark use it to verify 7 forward passes per action).
    """

    rope_cos: torch.Tensor  # buffers [max_len, head_dim]
    rope_sin: torch.Tensor

    def __init__(
        self,
        hidden: int,
        num_layers: int,
        num_heads: int,
        mlp_inner: int,
        max_len: int,
        rope_theta: float = 10000.0,
        eps: float = 1e-5,
    ) -> None:
        super().__init__()
        if hidden % num_heads or (hidden // num_heads) % 2:
            raise ValueError(f"hidden {hidden} must split into {num_heads} heads of even width")
        self.hidden, self.num_layers, self.num_heads = hidden, num_layers, num_heads
        self.head_dim = hidden // num_heads
        self.max_len = max_len
        self.layers = nn.ModuleList(
            DecoderLayer(hidden, num_heads, mlp_inner, eps) for _ in range(num_layers)
        )
        self.norm = RMSNorm(hidden, eps)
        cos, sin = rope_tables(max_len, self.head_dim, rope_theta)
        self.register_buffer("rope_cos", cos, persistent=False)
        self.register_buffer("rope_sin", sin, persistent=False)
        self.forward_calls = 0

    def new_cache(self, batch: int, max_len: int | None = None) -> KVCache:
        """An empty cache for ``batch`` sequences of at most ``max_len`` positions."""
        return KVCache(
            self.num_layers,
            batch,
            self.num_heads,
            max_len or self.max_len,
            self.head_dim,
            self.rope_cos.dtype,
        )

    def forward(self, x: torch.Tensor, cache: KVCache | None = None) -> torch.Tensor:
        """``x [B, T, H]`` embeddings -> ``[B, T, H]`` last-layer hidden states (normed).

        Without a cache the T tokens are a whole sequence (positions 0..T-1). With a cache they
        continue it at positions ``cache.length ..``; the cache is then advanced by T.
        """
        self.forward_calls += 1
        start = cache.length if cache is not None else 0
        t = x.shape[1]
        end = start + t
        if end > (cache.max_len if cache is not None else self.max_len) or end > self.max_len:
            raise ValueError(f"sequence of {end} positions exceeds the decoder's {self.max_len}")
        cos, sin = self.rope_cos[start:end], self.rope_sin[start:end]
        for i, layer in enumerate(self.layers):
            x = layer(x, cos, sin, cache, i, start)
        if cache is not None:
            cache.length = end
        return self.norm(x)
