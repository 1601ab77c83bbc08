"""Vision encoder: a camera image -> a grid of patch tokens of width H.

A small convolutional stem (3x3 conv, SiLU) followed by a ViT-style patchify convolution
(kernel = stride = ``patch_size``) and a learned per-patch position embedding.

``stem_layers > 0`` deepens the stem for small objects: two coordinate channels (x, y in
[-1, 1], "CoordConv") join the RGB input, then ``stem_layers`` stride-2 3x3 convolutions
(doubling the channels) shrink the image before a patchify of ``patch_size / 2**stem_layers``,
so the token grid is the same. A one-layer stem with an 8 px linear patchify localized 3 cm
cubes in a 64 px view to only ~2-3 cm in closed loop (README). A 64x64 image
with 8x8 patches gives 8 x 8 = 64 visual tokens, row-major (top-left first).

``keypoints = K > 0`` adds one token after the patch tokens: a spatial soft-argmax (Levine et
al. 2016, as in robomimic and Diffusion Policy) over K feature maps of the stem gives K expected
image positions (x, y in [-1, 1]), projected to width H. Coordinates of small objects then reach
the decoder as numbers instead of having to be read off which patch lights up. This stands in
for OpenVLA's DINOv2+SigLIP ViT at a size a CPU can train; the decoder treats the tokens
exactly like the (projected) ViT features of a VLA.
"""

from __future__ import annotations

import torch
from torch import nn


def _xy_grid(side: int) -> torch.Tensor:
    """Pixel-centre coordinates ``[2, side, side]``: x then y, each in [-1, 1], row-major."""
    lin = torch.linspace(-1.0, 1.0, side)
    yy, xx = torch.meshgrid(lin, lin, indexing="ij")
    return torch.stack([xx, yy])


class PatchEncoder(nn.Module):
    """``uint8 [B, S, S, 3]`` RGB image -> ``float [B, (S/p)^2, H]`` patch tokens.

    Args:
        image_size: side S of the square input image, px.
        patch_size: side p of a patch, px (S must be a multiple of p).
        hidden_size: token width H.
        stem_channels: channels of the 3x3 stem convolution.
    """

    coords: torch.Tensor  # buffer [1, 2, S, S] (with stem layers)
    kp_grid: torch.Tensor  # buffer [side*side, 2] (with keypoints)

    def __init__(
        self,
        image_size: int,
        patch_size: int,
        hidden_size: int,
        stem_channels: int = 32,
        stem_layers: int = 0,
        keypoints: int = 0,
    ) -> None:
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} is not a multiple of patch {patch_size}")
        shrink = 2**stem_layers
        if stem_layers < 0 or patch_size % shrink:
            raise ValueError(
                f"patch_size {patch_size} is not a multiple of 2**stem_layers ({shrink})"
            )
        self.image_size = image_size
        self.grid = image_size // patch_size
        self.stem_layers = stem_layers
        self.stem = nn.Conv2d(
            3 + (2 if stem_layers else 0), stem_channels, kernel_size=3, padding=1
        )
        layers: list[nn.Module] = []
        ch = stem_channels
        for _ in range(stem_layers):
            layers += [nn.Conv2d(ch, 2 * ch, kernel_size=3, stride=2, padding=1), nn.SiLU()]
            ch *= 2
        self.down = nn.Sequential(*layers)  # empty (no parameters) for stem_layers = 0
        p = patch_size // shrink
        self.patchify = nn.Conv2d(ch, hidden_size, kernel_size=p, stride=p)
        if stem_layers:
            self.register_buffer("coords", _xy_grid(image_size)[None], persistent=False)
        self.pos = nn.Parameter(torch.zeros(1, self.grid * self.grid, hidden_size))
        nn.init.normal_(self.pos, std=0.02)
        if keypoints < 0:
            raise ValueError(f"keypoints must be >= 0, got {keypoints}")
        self.keypoints = keypoints
        if keypoints:
            self.register_buffer(
                "kp_grid", _xy_grid(image_size // shrink).flatten(1).T, persistent=False
            )  # [side*side, 2]
            self.kp_maps = nn.Conv2d(ch, keypoints, kernel_size=1)
            self.kp_log_temp = nn.Parameter(torch.zeros(()))
            self.kp_proj = nn.Linear(2 * keypoints, hidden_size)

    @property
    def num_tokens(self) -> int:
        """Visual tokens per image, ``(S / p)^2`` (+1 with keypoints)."""
        return self.grid * self.grid + (1 if self.keypoints else 0)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``image`` uint8 ``[B, S, S, 3]`` (channels last, as a camera delivers it)."""
        if image.dim() != 4 or image.shape[1:] != (self.image_size, self.image_size, 3):
            raise ValueError(
                f"expected image [B, {self.image_size}, {self.image_size}, 3], "
                f"got {tuple(image.shape)}"
            )
        x = image.permute(0, 3, 1, 2).to(self.pos.dtype) * (2.0 / 255.0) - 1.0  # [-1, 1]
        if self.stem_layers:
            x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], dim=1)
        f = self.down(nn.functional.silu(self.stem(x)))  # [B, C, S', S']
        tokens = self.patchify(f).flatten(2).transpose(1, 2) + self.pos  # [B, g*g, H]
        if not self.keypoints:
            return tokens
        logits = self.kp_maps(f).flatten(2) * torch.exp(-self.kp_log_temp)  # [B, K, S'*S']
        xy = torch.softmax(logits, dim=-1) @ self.kp_grid  # [B, K, 2] expected positions
        kp = self.kp_proj(xy.flatten(1))[:, None]  # [B, 1, H]
        return torch.cat([tokens, kp], dim=1)
