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


def test_keypoint_token_follows_a_bright_spot() -> None:
    # keypoints add one token; with a keypoint map that responds to brightness, its soft-argmax
    # is where the spot is (x right, y down, both in [-1, 1])
    torch.manual_seed(0)
    enc = PatchEncoder(32, 8, 16, stem_channels=4, stem_layers=1, keypoints=2)
    assert enc.num_tokens == 16 + 1
    with torch.no_grad():
        for conv in (enc.stem, enc.down[0]):
            conv.weight.zero_()
            conv.bias.zero_()
            conv.weight[:, 0, 1, 1] = 1.0  # carry the red channel through (centre tap)
        enc.kp_maps.weight.fill_(4.0)
        enc.kp_maps.bias.zero_()
        enc.kp_log_temp.fill_(-2.0)  # sharp softmax
        enc.kp_proj.weight.zero_()
        enc.kp_proj.bias.zero_()
        enc.kp_proj.weight[0, 0] = 1.0  # token channel 0 = x of keypoint 0
        enc.kp_proj.weight[1, 1] = 1.0  # token channel 1 = y of keypoint 0
    xs = []
    for col in (4, 26):
        img = torch.zeros(1, 32, 32, 3, dtype=torch.uint8)
        img[0, 14:18, col : col + 4, 0] = 255
        with torch.no_grad():
            tok = enc(img)[0, -1]
        xs.append(float(tok[0]))
        assert abs(float(tok[1]) - (16 / 31 * 2 - 1)) < 0.2  # y: the spot's row, near 0
    assert xs[0] < -0.5 and xs[1] > 0.5


def test_keypoints_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="keypoints"):
        PatchEncoder(32, 8, 16, keypoints=-1)
