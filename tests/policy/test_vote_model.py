"""VOTE model: the bottleneck and isotropic heads as the paper defines them, the <ACT> position,
KV cache, AR."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn
from vote_fixtures import IMAGE, PROPRIO, tiny_config, tiny_tokenizer

from vote_ctrl.policy.vote.decoder import Decoder
from vote_ctrl.policy.vote.heads import (
    ResidualBlock,
    actions_to_bins,
    bins_to_actions,
    bottleneck_head,
    head_param_count,
    isotropic_head,
)
from vote_ctrl.policy.vote.model import AR_STEPS, ModelConfig, build_model, parameter_counts
from vote_ctrl.policy.vote.tokenizer import ACT_ID, BOS_ID, PAD_ID, UNK_ID, Tokenizer


def _inputs(
    cfg: ModelConfig, b: int = 2, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (b, IMAGE, IMAGE, 3), dtype=torch.uint8, generator=g)
    proprio = torch.randn(b, PROPRIO, generator=g)
    ids = torch.tensor([tiny_tokenizer().encode_prompt("pick up the red cube")] * b)
    return images, proprio, ids


# -- heads -------------------------------------------------------------------------------------


@pytest.mark.parametrize(("hidden", "chunk", "blocks"), [(256, 8, 4), (256, 16, 2), (64, 1, 1)])
def test_bottleneck_head_shape_and_parameter_count(hidden: int, chunk: int, blocks: int) -> None:
    head = bottleneck_head(hidden, chunk, blocks)
    out = head(torch.randn(3, hidden))
    assert out.shape == (3, chunk, 7)
    w = hidden // 4
    # from the layer sizes: LN(H) + Linear(H,W) + blocks x [LN(W) + Linear(W,4W) + Linear(4W,W)]
    # + LN(W) + Linear(W, 7N), every LayerNorm/Linear with weight and bias
    expected = (
        2 * hidden
        + (hidden * w + w)
        + blocks * (2 * w + (w * 4 * w + 4 * w) + (4 * w * w + w))
        + 2 * w
        + (w * 7 * chunk + 7 * chunk)
    )
    assert sum(p.numel() for p in head.parameters()) == expected
    assert head_param_count(hidden, w, chunk, blocks) == expected


def test_bottleneck_head_default_size_matches_hand_count() -> None:
    # H=256, W=64, N=8, 4 blocks: 512 + 16448 + 4 * 33216 + 128 + 3640
    assert sum(p.numel() for p in bottleneck_head(256, 8, 4).parameters()) == 153_592


def test_bottleneck_head_layout_is_exactly_as_specified() -> None:
    head = bottleneck_head(64, 8, 3)
    assert isinstance(head.in_norm, nn.LayerNorm) and head.in_norm.normalized_shape == (64,)
    assert (head.in_proj.in_features, head.in_proj.out_features) == (64, 16)
    assert isinstance(head.in_act, nn.SiLU)
    assert len(head.blocks) == 3
    for blk in head.blocks:
        assert isinstance(blk, ResidualBlock)
        assert blk.norm.normalized_shape == (16,)
        assert (blk.fc1.in_features, blk.fc1.out_features) == (16, 64)
        assert isinstance(blk.act, nn.SiLU)
        assert (blk.fc2.in_features, blk.fc2.out_features) == (64, 16)
        assert blk.drop.p == 0.1
    assert head.out_norm.normalized_shape == (16,)
    assert (head.out_proj.in_features, head.out_proj.out_features) == (16, 56)
    # no dropout outside the blocks
    drops = [m for n, m in head.named_modules() if isinstance(m, nn.Dropout)]
    assert len(drops) == 3


def test_block_is_residual_and_dropout_only_in_training() -> None:
    torch.manual_seed(0)
    head = bottleneck_head(32, 4, 2)
    x = torch.randn(5, 32)
    head.eval()
    assert torch.equal(head(x), head(x))
    head.train()
    assert not torch.equal(head(x), head(x))
    blk = head.blocks[0].eval()
    for p in (blk.fc2.weight, blk.fc2.bias):
        nn.init.zeros_(p)
    y = torch.randn(4, 8)
    assert torch.equal(blk(y), y)


def test_isotropic_head_width_is_h() -> None:
    head = isotropic_head(32, 8, 2)
    assert head.in_proj.out_features == 32 and head.blocks[0].fc1.out_features == 128
    assert head(torch.randn(2, 32)).shape == (2, 8, 7)
    assert sum(p.numel() for p in head.parameters()) == head_param_count(32, 32, 8, 2)


# -- the <ACT> position ------------------------------------------------------------------------


def test_act_hidden_state_feeds_the_head() -> None:
    model = build_model(tiny_config()).eval()
    images, proprio, ids = _inputs(model.cfg)
    seen: dict[str, torch.Tensor] = {}
    model.head.register_forward_hook(lambda m, inp, out: seen.__setitem__("x", inp[0]))
    model.decoder.register_forward_hook(lambda m, inp, out: seen.__setitem__("h", out))
    with torch.no_grad():
        model.predict_chunk(images, proprio, ids)
    act_pos = model.cfg.prefix_len + ids.shape[1] - 1
    assert ids[0, -1] == ACT_ID
    assert torch.equal(seen["x"], seen["h"][:, act_pos])


def test_tokens_after_act_do_not_matter_and_act_itself_does() -> None:
    model = build_model(tiny_config()).eval()
    images, proprio, ids = _inputs(model.cfg)
    act = torch.full((2,), ids.shape[1] - 1)
    with torch.no_grad():
        ref = model.predict_chunk(images, proprio, ids, act)
        # right padding / any tokens after <ACT> are invisible under causal attention
        longer = torch.cat([ids, torch.tensor([[5, 6, 7], [PAD_ID] * 3])], dim=1)
        assert torch.allclose(model.predict_chunk(images, proprio, longer, act), ref, atol=1e-6)
        # a word before <ACT> is seen
        changed = ids.clone()
        changed[:, 2] = UNK_ID
        assert not torch.allclose(model.predict_chunk(images, proprio, changed, act), ref)
        # the hidden state is taken AT <ACT> (not one before it): its embedding matters
        other = ids.clone()
        other[:, -1] = UNK_ID
        assert not torch.allclose(model.predict_chunk(images, proprio, other, act), ref)
        # the image matters too
        assert not torch.allclose(model.predict_chunk(images.flip(1), proprio, ids, act), ref)


def test_batch_rows_with_different_prompt_lengths_match_unpadded() -> None:
    model = build_model(tiny_config()).eval()
    tok = tiny_tokenizer()
    images, proprio, _ = _inputs(model.cfg)
    p0 = tok.encode_prompt("pick up the red cube")
    p1 = tok.encode_prompt("put the spoon on the towel")
    n = max(len(p0), len(p1))
    ids = torch.tensor([p0 + [PAD_ID] * (n - len(p0)), p1 + [PAD_ID] * (n - len(p1))])
    act = torch.tensor([len(p0) - 1, len(p1) - 1])
    with torch.no_grad():
        batched = model.predict_chunk(images, proprio, ids, act)
        one = model.predict_chunk(images[:1], proprio[:1], torch.tensor([p0]))
        two = model.predict_chunk(images[1:], proprio[1:], torch.tensor([p1]))
    assert torch.allclose(batched[0], one[0], atol=1e-5)
    assert torch.allclose(batched[1], two[0], atol=1e-5)


# -- decoder and KV cache ----------------------------------------------------------------------


def test_kv_cache_decoding_equals_full_recomputation() -> None:
    torch.manual_seed(0)
    dec = Decoder(32, 2, 2, 64, max_len=40).eval()
    x = torch.randn(2, 20, 32)
    with torch.no_grad():
        full = dec(x)
        cache = dec.new_cache(2, 20)
        parts = [dec(x[:, :12], cache)]  # prefill
        parts.append(dec(x[:, 12:15], cache))  # several tokens after a cached prefix
        parts += [dec(x[:, i : i + 1], cache) for i in range(15, 20)]  # one at a time
    assert cache.length == 20
    assert torch.allclose(torch.cat(parts, dim=1), full, atol=1e-5)


def test_decoder_rejects_too_long_sequences() -> None:
    dec = Decoder(16, 1, 2, 32, max_len=8)
    with pytest.raises(ValueError, match="exceeds"):
        dec(torch.randn(1, 9, 16))


# -- autoregressive baseline -------------------------------------------------------------------


def test_ar_decodes_exactly_seven_tokens_with_seven_forward_passes() -> None:
    model = build_model(tiny_config("ar")).eval()
    images, proprio, ids = _inputs(model.cfg, b=1)
    lm_calls: list[int] = []
    model.lm_head.register_forward_hook(lambda m, i, o: lm_calls.append(o.shape[-1]))
    calls0 = model.decoder.forward_calls
    with torch.no_grad():
        bins, cache = model.generate_bins(images, proprio, ids)
    assert model.decoder.forward_calls - calls0 == AR_STEPS == 7
    assert bins.shape == (1, 7)
    assert cache.length == model.cfg.prefix_len + ids.shape[1] + 6
    # the full output layer (every vocabulary row) is computed at each of the 7 steps
    assert lm_calls == [model.cfg.vocab_size] * 7
    assert ((bins >= 0) & (bins < 256)).all()


def test_ar_cached_decode_equals_full_recomputation() -> None:
    model = build_model(tiny_config("ar"), seed=3).eval()
    images, proprio, ids = _inputs(model.cfg, b=2)
    with torch.no_grad():
        bins, _ = model.generate_bins(images, proprio, ids)
        fed = torch.cat([ids, bins[:, :6] + model.cfg.action_token_start], dim=1)
        hs = model.decoder(model.embed(images, proprio, fed))
        logits = model.lm_head(hs[:, -7:])[..., model.cfg.action_token_start :]
    assert torch.equal(logits.argmax(-1), bins)


def test_ar_generate_actions_groups_prompt_lengths() -> None:
    model = build_model(tiny_config("ar")).eval()
    tok = tiny_tokenizer()
    images, proprio, _ = _inputs(model.cfg)
    p0, p1 = tok.encode_prompt("pick up the red cube"), tok.encode_prompt("put the spoon")
    n = max(len(p0), len(p1))
    ids = torch.tensor([p0 + [PAD_ID] * (n - len(p0)), p1 + [PAD_ID] * (n - len(p1))])
    with torch.no_grad():
        both = model.generate_actions(
            images, proprio, ids, torch.tensor([len(p0) - 1, len(p1) - 1])
        )
        one = model.generate_actions(images[1:], proprio[1:], torch.tensor([p1]))
    assert both.shape == (2, 1, 7)
    assert torch.equal(both[1], one[0])


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=6, max_size=6), st.floats(0, 1))
def test_bins_round_trip_within_half_a_bin(xyz: list[float], grip: float) -> None:
    a = torch.tensor([*xyz, grip], dtype=torch.float64)
    b = actions_to_bins(a)
    assert ((b >= 0) & (b <= 255)).all()
    back = bins_to_actions(b).double()
    assert (back[:6] - a[:6]).abs().max() <= 1 / 256 + 1e-6
    assert abs(back[6] - a[6]) <= 1 / 512 + 1e-6


def test_bins_extremes() -> None:
    b = actions_to_bins(torch.tensor([[-1.0] * 6 + [0.0], [1.0] * 6 + [1.0]]))
    assert b[0].tolist() == [0] * 7 and b[1].tolist() == [255] * 7


# -- losses, config, tokenizer -----------------------------------------------------------------


@pytest.mark.parametrize("head", ["bottleneck", "isotropic", "ar"])
def test_losses_combine_with_lambdas(head: str) -> None:
    model = build_model(tiny_config(head)).eval()
    images, proprio, ids = _inputs(model.cfg)
    act = torch.full((2,), ids.shape[1] - 1)
    actions = torch.rand(2, model.cfg.chunk_size, 7) * 2 - 1
    actions[..., 6] = 1.0
    t = model.losses(images, proprio, ids, act, actions, lambda_token=0.01, lambda_action=0.99)
    assert torch.isclose(t.total, 0.01 * t.token + 0.99 * t.action)
    assert t.token > 0 and t.action > 0
    if head != "ar":
        pred = model.predict_chunk(images, proprio, ids, act)
        assert torch.isclose(t.action, (pred - actions).abs().mean(), atol=1e-6)


def test_l1_ignores_masked_steps() -> None:
    model = build_model(tiny_config(chunk_size=4)).eval()
    images, proprio, ids = _inputs(model.cfg)
    act = torch.full((2,), ids.shape[1] - 1)
    actions = torch.zeros(2, 4, 7)
    mask = torch.tensor([[True, True, False, False], [True] * 4])
    base = model.losses(images, proprio, ids, act, actions, mask).action
    actions[0, 2:] = 100.0  # masked targets: must not change the loss
    assert torch.equal(model.losses(images, proprio, ids, act, actions, mask).action, base)


def test_parameter_counts_and_config_validation() -> None:
    tok = Tokenizer.from_texts(["pick up the cup"])
    counts = parameter_counts(build_model(ModelConfig(vocab_size=tok.size + 256)))
    assert counts["head"] == head_param_count(256, 64, 8, 4)
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert 3_000_000 < counts["total"] < 6_000_000
    with pytest.raises(ValueError, match="chunk_size = 1"):
        ModelConfig(vocab_size=300, head="ar", chunk_size=8)
    with pytest.raises(ValueError, match="multiple of patch"):
        ModelConfig(vocab_size=300, image_size=60)
    with pytest.raises(ValueError, match=r"model\.bogus: unknown key"):
        ModelConfig.from_dict({"vocab_size": 300, "bogus": 1})
    cfg = tiny_config()
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_tokenizer_prompt_unknown_words_and_truncation() -> None:
    tok = Tokenizer.from_texts(["Pick up the red cube."], max_len=5)
    assert tok.vocab[:4] == ("<pad>", "<bos>", "<unk>", "<ACT>")
    ids = tok.encode_prompt("pick the blue cube")
    assert ids[0] == BOS_ID and ids[-1] == ACT_ID and len(ids) == 5
    assert ids[3] == UNK_ID  # "blue"
    assert tok.decode(ids) == "<bos> pick the <unk> <ACT>"
    assert Tokenizer.from_dict(tok.to_dict()) == tok
    assert np.all(np.diff([tok.encode("cube")[0], tok.encode("up")[0]]) != 0)


def test_keypoint_token_and_aux_probes_join_the_loss_only() -> None:
    model = build_model(tiny_config("bottleneck", keypoints=3, aux_dim=5)).eval()
    plain = build_model(tiny_config("bottleneck")).eval()
    assert model.cfg.num_visual_tokens == plain.cfg.num_visual_tokens + 1
    assert model.aux_head is not None and model.aux_kp_head is not None
    counts = parameter_counts(model)
    assert counts["aux_probe"] == 2 * (32 * 5 + 5)
    images, proprio, ids = _inputs(model.cfg)
    act = torch.full((2,), ids.shape[1] - 1)
    actions = torch.rand(2, model.cfg.chunk_size, 7) * 2 - 1
    target = torch.randn(2, 5)
    t = model.losses(images, proprio, ids, act, actions, aux_target=target, lambda_aux=0.5)
    assert torch.isclose(t.total, 0.01 * t.token + 0.99 * t.action + 0.5 * t.aux)
    with torch.no_grad():
        x = model.embed(images, proprio, ids)
        h = model.act_hidden(images, proprio, ids, act)
        kp = x[:, model.cfg.num_visual_tokens - 1]
    want = 0.5 * (
        (model.aux_head(h) - target).abs().mean() + (model.aux_kp_head(kp) - target).abs().mean()
    )
    assert torch.isclose(t.aux, want, atol=1e-6)
    # without targets the aux term is zero and the action loss is unchanged
    t0 = model.losses(images, proprio, ids, act, actions)
    assert float(t0.aux) == 0.0 and torch.isclose(t0.action, t.action)
    with pytest.raises(ValueError, match="aux_dim"):
        plain.losses(images, proprio, ids, act, actions, aux_target=target)


def test_wrist_view_adds_its_own_tokens_and_changes_the_prediction() -> None:
    model = build_model(tiny_config("bottleneck", wrist_patch_size=8, keypoints=2)).eval()
    cfg = model.cfg
    assert cfg.num_views == 2
    assert cfg.num_main_tokens == (IMAGE // 4) ** 2 + 1
    assert cfg.num_wrist_tokens == (IMAGE // 8) ** 2 + 1
    assert cfg.num_visual_tokens == cfg.num_main_tokens + cfg.num_wrist_tokens
    main, proprio, ids = _inputs(cfg, seed=0)
    wrist_a, _, _ = _inputs(cfg, seed=1)
    wrist_b, _, _ = _inputs(cfg, seed=2)
    with torch.no_grad():
        x = model.embed(torch.stack([main, wrist_a], dim=1), proprio, ids)
        a = model.predict_chunk(torch.stack([main, wrist_a], dim=1), proprio, ids)
        b = model.predict_chunk(torch.stack([main, wrist_b], dim=1), proprio, ids)
    assert x.shape[1] == cfg.prefix_len + ids.shape[1]
    assert a.shape == (2, cfg.chunk_size, 7) and not torch.allclose(a, b)
    assert (
        parameter_counts(model)["encoder"]
        > parameter_counts(build_model(tiny_config("bottleneck", keypoints=2)))["encoder"]
    )
    with pytest.raises(ValueError, match=r"wrist view expects images \[B, 2"):
        model.predict_chunk(main, proprio, ids)
    with pytest.raises(ValueError, match="wrist_patch_size"):
        tiny_config("bottleneck", wrist_patch_size=5)
