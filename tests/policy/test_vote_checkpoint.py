"""Checkpoint directories: exact round trip, corrupt files rejected; VotePolicy on top."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file
from vote_fixtures import IMAGE, PROPRIO, tiny_config, tiny_tokenizer

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.base import MAIN_CAMERA, WRIST_CAMERA, Observation, Policy
from vote_ctrl.policy.vote.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    sha256_file,
)
from vote_ctrl.policy.vote.data import NormStats
from vote_ctrl.policy.vote.model import build_model
from vote_ctrl.policy.vote.policy import PolicyInputError, VotePolicy

Q01 = np.array([-0.03, -0.04, -0.03, -0.08, -0.09, -0.2, 0.0])
Q99 = np.array([0.03, 0.04, 0.04, 0.08, 0.08, 0.2, 1.0])


def _stats() -> NormStats:
    return NormStats(
        q01=Q01,
        q99=Q99,
        mean=np.zeros(7),
        std=np.ones(7),
        min=Q01,
        max=Q99,
        mask=np.array([True] * 6 + [False]),
        proprio_mean=np.full(PROPRIO, 0.1),
        proprio_std=np.full(PROPRIO, 2.0),
    )


def _obs(seed: int = 0, instruction: str = "pick up the red cube") -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        step=3,
        t_obs_s=0.6,
        instruction=instruction,
        images={MAIN_CAMERA: rng.integers(0, 256, (IMAGE, IMAGE, 3), dtype=np.uint8)},
        proprio=rng.standard_normal(PROPRIO),
    )


def _save(tmp_path: Path, head: str = "bottleneck") -> tuple[Path, VotePolicy]:
    model = build_model(tiny_config(head), seed=1)
    path = save_checkpoint(
        tmp_path / f"ckpt_{head}",
        model,
        tiny_tokenizer(),
        _stats(),
        training={"command": "test", "step": 0},
    )
    return path, VotePolicy.from_model(model, tiny_tokenizer(), _stats())


def _rewrite_weights(path: Path, state: dict[str, torch.Tensor]) -> None:
    """Replace the weights and fix the hash, so only the structural check can object."""
    save_file(state, str(path / "model.safetensors"))
    cfg = json.loads((path / "config.json").read_text())
    cfg["weights"]["sha256"] = sha256_file(path / "model.safetensors")
    (path / "config.json").write_text(json.dumps(cfg))


@pytest.mark.parametrize("head", ["bottleneck", "isotropic", "ar"])
def test_round_trip_is_bitwise_exact(tmp_path: Path, head: str) -> None:
    path, original = _save(tmp_path, head)
    loaded = VotePolicy(path, num_threads=None)
    for seed in range(3):
        a, b = original.predict(_obs(seed)), loaded.predict(_obs(seed))
        assert a.dtype == np.float64 and np.array_equal(a, b)
    ck = load_checkpoint(path)
    for k, v in original.model.state_dict().items():
        assert torch.equal(v, ck.model.state_dict()[k])
    assert ck.tokenizer == tiny_tokenizer() and ck.config == original.model.cfg
    assert np.array_equal(ck.stats.proprio_std, _stats().proprio_std)
    cfg = json.loads((path / "config.json").read_text())
    for key in (
        "model",
        "tokenizer",
        "normalization",
        "chunk_size",
        "image_size",
        "head",
        "training",
        "version",
        "weights",
    ):
        assert key in cfg
    assert cfg["weights"]["sha256"] == sha256_file(path / "model.safetensors")


def test_flipped_byte_is_rejected(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    w = path / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0x01
    w.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: sha256 mismatch"):
        load_checkpoint(path)


def test_missing_key_wrong_shape_unexpected_key(tmp_path: Path) -> None:
    path, pol = _save(tmp_path)
    state = {k: v.clone() for k, v in pol.model.state_dict().items()}
    dropped = dict(state)
    del dropped["head.out_proj.bias"]
    _rewrite_weights(path, dropped)
    with pytest.raises(CheckpointError, match=r"missing keys \['head\.out_proj\.bias'\]"):
        load_checkpoint(path)
    wrong = dict(state)
    wrong["tok_emb.weight"] = torch.zeros(5, 32)
    _rewrite_weights(path, wrong)
    with pytest.raises(CheckpointError, match=r"shape/dtype mismatch: tok_emb\.weight"):
        load_checkpoint(path)
    extra = {**state, "bogus.weight": torch.zeros(2)}
    _rewrite_weights(path, extra)
    with pytest.raises(CheckpointError, match="unexpected keys"):
        load_checkpoint(path)
    (path / "model.safetensors").write_bytes(b"garbage")
    cfg = json.loads((path / "config.json").read_text())
    cfg["weights"]["sha256"] = sha256_file(path / "model.safetensors")
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="unreadable safetensors"):
        load_checkpoint(path)


def test_bad_json_version_and_missing_files(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    good = (path / "config.json").read_text()
    (path / "config.json").write_text(good[:-10])
    with pytest.raises(CheckpointError, match=r"config\.json: invalid JSON"):
        load_checkpoint(path)
    cfg = json.loads(good)
    (path / "config.json").write_text(json.dumps({**cfg, "version": 99}))
    with pytest.raises(CheckpointError, match="unsupported checkpoint version 99"):
        load_checkpoint(path)
    (path / "config.json").write_text(json.dumps({**cfg, "model": {**cfg["model"], "x": 1}}))
    with pytest.raises(
        CheckpointError, match=r"model\.x: unknown key; \[model\] has: action_dim, "
    ):
        load_checkpoint(path)
    (path / "config.json").write_text(good)
    (path / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"model\.safetensors: missing"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        load_checkpoint(tmp_path / "nope")
    train_out = tmp_path / "run"
    (train_out / "best").mkdir(parents=True)
    (train_out / "best" / "config.json").write_text(good)
    with pytest.raises(VoteCtrlError, match="training output directory"):
        VotePolicy(train_out)


def test_save_replaces_a_checkpoint_as_a_whole(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    model2 = build_model(tiny_config(), seed=2)
    save_checkpoint(path, model2, tiny_tokenizer(), _stats())
    ck = load_checkpoint(path)
    assert torch.equal(ck.model.tok_emb.weight, model2.tok_emb.weight)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt_bottleneck"]


def test_policy_output_contract(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    pol = VotePolicy(path, num_threads=None)
    assert isinstance(pol, Policy)
    assert pol.chunk_size == 4 and pol.image_size == (IMAGE, IMAGE) and pol.proprio_dim == 7
    out = pol.predict(_obs())
    assert out.shape == (4, 7) and out.dtype == np.float64
    assert ((out[:, 6] >= 0) & (out[:, 6] <= 1)).all()
    assert (out[:, :6] >= Q01[:6] - 1e-9).all() and (out[:, :6] <= Q99[:6] + 1e-7).all()
    norm = pol.predict_normalized(_obs()).numpy().astype(np.float64)
    expect = 0.5 * (np.clip(norm[:, :6], -1, 1) + 1) * (Q99[:6] - Q01[:6] + 1e-8) + Q01[:6]
    assert np.allclose(out[:, :6], expect)
    # a new instruction re-tokenizes (different output), the same one is cached
    assert not np.array_equal(pol.predict(_obs(instruction="put the spoon")), out)
    assert np.array_equal(pol.predict(_obs()), out)


def test_warm_up_runs_forward_passes_and_changes_nothing(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    pol = VotePolicy(path, num_threads=None)
    calls: list[int] = []
    hook = pol.model.head.register_forward_hook(lambda *a: calls.append(1))  # type: ignore[union-attr]
    pol.warm_up(_obs(), calls=3)
    assert len(calls) == 3  # the first forward passes are paid here, not in the loop
    hook.remove()
    fresh = VotePolicy(path, num_threads=None)
    np.testing.assert_array_equal(pol.predict(_obs()), fresh.predict(_obs()))
    import dataclasses

    with pytest.raises(PolicyInputError):  # a bad observation fails at warm-up already
        pol.warm_up(
            dataclasses.replace(_obs(), images={MAIN_CAMERA: np.zeros((3, 3, 3), dtype=np.uint8)})
        )


def test_policy_rejects_bad_observations(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    pol = VotePolicy(path, num_threads=None)
    good = _obs()
    with pytest.raises(PolicyInputError, match="no camera image"):
        pol.predict(Observation(step=0, t_obs_s=0, instruction="x", proprio=good.proprio))
    with pytest.raises(PolicyInputError, match=rf"uint8 \[{IMAGE}, {IMAGE}, 3\]"):
        pol.predict(
            Observation(
                step=0,
                t_obs_s=0,
                images={MAIN_CAMERA: np.zeros((32, 32, 3), np.uint8)},
                proprio=good.proprio,
            )
        )
    with pytest.raises(PolicyInputError, match="uint8"):
        pol.predict(
            Observation(
                step=0,
                t_obs_s=0,
                images={MAIN_CAMERA: good.images[MAIN_CAMERA].astype(np.float32)},
                proprio=good.proprio,
            )
        )
    with pytest.raises(PolicyInputError, match="proprio must be 7"):
        pol.predict(Observation(step=0, t_obs_s=0, images=good.images, proprio=np.zeros(3)))
    assert issubclass(PolicyInputError, VoteCtrlError)


def test_wrist_view_policy_needs_the_wrist_image(tmp_path: Path) -> None:
    model = build_model(tiny_config("bottleneck", wrist_patch_size=8), seed=1)
    path = save_checkpoint(
        tmp_path / "ckpt_wrist",
        model,
        tiny_tokenizer(),
        _stats(),
        training={"command": "test", "step": 0},
    )
    pol = VotePolicy(path, num_threads=None)
    assert pol.wrist_size == (IMAGE, IMAGE)
    good = _obs()
    with pytest.raises(PolicyInputError, match="no wrist image"):
        pol.predict(good)
    with pytest.raises(PolicyInputError, match=r"wrist image .* must be uint8"):
        pol.predict(
            Observation(
                step=0,
                t_obs_s=0,
                proprio=good.proprio,
                images={**good.images, WRIST_CAMERA: np.zeros((8, 8, 3), np.uint8)},
            )
        )
    rng = np.random.default_rng(5)
    with_wrist = [
        Observation(
            step=0,
            t_obs_s=0,
            proprio=good.proprio,
            images={
                **good.images,
                WRIST_CAMERA: rng.integers(0, 256, (IMAGE, IMAGE, 3), dtype=np.uint8),
            },
        )
        for _ in range(2)
    ]
    a, b = (pol.predict(o) for o in with_wrist)
    assert a.shape == (4, 7) and not np.allclose(a, b)  # the wrist image is an input


def test_ar_policy_returns_one_action_from_seven_forward_passes(tmp_path: Path) -> None:
    path, _ = _save(tmp_path, "ar")
    pol = VotePolicy(path, num_threads=None)
    assert pol.chunk_size == 1
    n0 = pol.model.decoder.forward_calls
    out = pol.predict(_obs())
    assert out.shape == (1, 7) and pol.model.decoder.forward_calls - n0 == 7
