"""Vision encoder: a camera image -> a grid of patch tokens of width H.

A small convolutional stem (3x3 conv, SiLU) followed by a ViT-style patchify convolution
(kernel = stride = ``patch_size``) and a learned per-patch position embedding. A 64x64 image
with 8x8 patches gives 8 x 8 = 64 visual tokens, row-major (top-left first). This stands in
for OpenVLA's DINOv2+SigLIP ViT at a size a CPU can train; the decoder treats the tokens
exactly like the (projected) ViT features of a VLA.
"""

from __future__ import annotations

import torch
from torch import nn


class PatchEncoder(nn.Module):
    """``uint8 [B, S, S, 3]`` RGB image -> ``float [B, (S/p)^2, H]`` patch tokens.

    Args:
        image_size: side S of the square input image, px.
        patch_size: side p of a patch, px (S must be a multiple of p).
        hidden_size: token width H.
        stem_channels: channels of the 3x3 stem convolution.
    """

    def __init__(self, image_size: int, patch_size: int, hidden_size: int,
                 stem_channels: int = 32) -> None:
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} is not a multiple of patch {patch_size}")
        self.image_size = image_size
        self.grid = image_size // patch_size
        self.stem = nn.Conv2d(3, stem_channels, kernel_size=3, padding=1)
        self.patchify = nn.Conv2d(stem_channels, hidden_size, kernel_size=patch_size,
                                  stride=patch_size)
        self.pos = nn.Parameter(torch.zeros(1, self.grid * self.grid, hidden_size))
        nn.init.normal_(self.pos, std=0.02)

    @property
    def num_tokens(self) -> int:
        """Visual tokens per image, ``(S / p)^2``."""
        return self.grid * self.grid

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``image`` uint8 ``[B, S, S, 3]`` (channels last, as a camera delivers it)."""
        if image.dim() != 4 or image.shape[1:] != (self.image_size, self.image_size, 3):
            raise ValueError(
                f"expected image [B, {self.image_size}, {self.image_size}, 3], "
                f"got {tuple(image.shape)}")
        x = image.permute(0, 3, 1, 2).to(self.pos.dtype) * (2.0 / 255.0) - 1.0  # [-1, 1]
        x = self.patchify(nn.functional.silu(self.stem(x)))  # [B, H, g, g]
        return x.flatten(2).transpose(1, 2) + self.pos  # [B, g*g, H]
