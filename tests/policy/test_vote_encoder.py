"""The vision encoder's deeper stem (CoordConv + stride-2 convolutions)."""

from __future__ import annotations

import pytest
import torch

from vote_ctrl.policy.vote.encoder import PatchEncoder


@pytest.mark.parametrize("layers", [0, 1, 2, 3])
def test_token_grid_is_the_same_for_every_stem_depth(layers: int) -> None:
    enc = PatchEncoder(64, 8, 32, stem_channels=8, stem_layers=layers)
    out = enc(torch.zeros(3, 64, 64, 3, dtype=torch.uint8))
    assert out.shape == (3, 64, 32) and enc.num_tokens == 64


def test_coordinates_make_identical_patches_distinguishable() -> None:
    # A uniform image: without coordinates only the position embedding tells patches apart;
    # with them the convolutional features themselves differ from patch to patch.
    torch.manual_seed(0)
    enc = PatchEncoder(32, 8, 16, stem_channels=4, stem_layers=2)
    with torch.no_grad():
        enc.pos.zero_()
        out = enc(torch.full((1, 32, 32, 3), 128, dtype=torch.uint8))[0]
    assert torch.cdist(out, out).fill_diagonal_(1.0).min() > 1e-4


def test_patch_must_be_divisible_by_the_stem_shrink() -> None:
    with pytest.raises(ValueError, match="2\\*\\*stem_layers"):
        PatchEncoder(64, 8, 32, stem_layers=4)
