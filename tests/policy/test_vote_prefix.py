"""Committed-prefix conditioning (training-time Real-Time Chunking) of the VOTE model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from vote_fixtures import INSTRUCTIONS, tiny_config, tiny_train_config, write_dataset

from vote_ctrl.policy.base import Observation
from vote_ctrl.policy.vote.checkpoint import load_checkpoint
from vote_ctrl.policy.vote.data import ChunkDataset, DemoDataset, dataset_stats
from vote_ctrl.policy.vote.model import build_model, encode_commit
from vote_ctrl.policy.vote.policy import PolicyInputError, VotePolicy
from vote_ctrl.policy.vote.settings import ModelConfig
from vote_ctrl.policy.vote.train import TrainConfig, TrainError, draw_delays, train, val_delays


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=6, length=12)


def _cfg(dataset: Path, out: Path, **kw: Any) -> TrainConfig:
    return tiny_train_config(dataset, out, **kw)  # type: ignore[no-any-return]


def test_encode_commit_pads_masks_and_one_hots() -> None:
    prefix = torch.arange(2 * 3 * 7, dtype=torch.float32).reshape(2, 3, 7) + 1.0
    out = encode_commit(prefix, torch.tensor([0, 2]), max_delay=3)
    assert out.shape == (2, 3 * 7 + 4)
    assert torch.all(out[0, :21] == 0) and out[0, 21:].tolist() == [1, 0, 0, 0]
    vals = out[1, :21].reshape(3, 7)
    assert torch.equal(vals[:2], prefix[1, :2]) and torch.all(vals[2] == 0)
    assert out[1, 21:].tolist() == [0, 0, 1, 0]
    # a delay past max_delay is clamped (the rest of the prefix is for steps already stale)
    assert encode_commit(prefix, torch.tensor([9, 9]), 2)[:, -3:].tolist() == [[0, 0, 1]] * 2


def test_config_refuses_what_cannot_be_conditioned() -> None:
    with pytest.raises(ValueError, match=r"max_delay .* VOTE head and a proprio"):
        tiny_config(head="ar", max_delay=2)
    with pytest.raises(ValueError, match=r"max_delay .* VOTE head and a proprio"):
        tiny_config(proprio_dim=0, max_delay=2)
    with pytest.raises(ValueError, match="must be below chunk_size"):
        tiny_config(chunk_size=4, max_delay=4)
    assert tiny_config(max_delay=0).commit_width == 0
    # an old checkpoint's config (no max_delay key) still reads, unconditioned
    d = tiny_config().to_dict()
    del d["max_delay"]
    assert ModelConfig.from_dict(d).max_delay == 0


def test_zero_initialized_prefix_leaves_the_output_as_without() -> None:
    """A conditioned model starts equal to the unconditioned one with the same weights, so a
    fine-tune from a shipped checkpoint starts from that checkpoint's behaviour."""
    base = build_model(tiny_config(), seed=0).eval()
    cond = build_model(tiny_config(max_delay=2), seed=0).eval()
    missing = cond.load_state_dict(base.state_dict(), strict=False).missing_keys
    assert sorted(missing) == ["commit_proj.bias", "commit_proj.weight"]
    img = torch.randint(0, 255, (2, 16, 16, 3), dtype=torch.uint8)
    pro = torch.randn(2, 7)
    ids = torch.tensor([[1, 4, 5, 3], [1, 4, 5, 3]])
    commit = encode_commit(torch.randn(2, 2, 7), torch.tensor([1, 2]), 2)
    with torch.no_grad():
        want = base.predict_chunk(img, pro, ids)
        assert torch.allclose(cond.predict_chunk(img, pro, ids, commit=commit), want)
        # once the prefix layer has weights, the prefix changes the prediction
        torch.nn.init.normal_(cond.commit_proj.weight)  # type: ignore[union-attr]
        assert not torch.allclose(cond.predict_chunk(img, pro, ids, commit=commit), want)


def test_delays_are_seeded_and_the_prefix_leaves_the_loss(dataset: Path) -> None:
    d = draw_delays(5, 64, 3, seed=0)
    assert d is not None and d.min() == 0 and d.max() == 3
    assert np.array_equal(d, draw_delays(5, 64, 3, seed=0))  # type: ignore[arg-type]
    assert not np.array_equal(d, draw_delays(6, 64, 3, seed=0))  # type: ignore[arg-type]
    assert draw_delays(5, 64, 0, seed=0) is None
    assert val_delays(5, 2).tolist() == [0, 1, 2, 0, 1]  # type: ignore[union-attr]
    demos = DemoDataset(dataset)
    eps = [demos.episode(i) for i in range(len(demos))]
    ds = ChunkDataset(eps, _tok(), dataset_stats(eps), 4)
    full = ds.batch([0, 1, 2])
    cut = ds.batch([0, 1, 2], np.array([0, 2, 3]))
    assert cut.delay is not None and cut.delay.tolist() == [0, 2, 3]
    assert torch.equal(cut.action_mask[0], full.action_mask[0])
    assert cut.action_mask[1].tolist() == [False, False, True, True]
    assert cut.action_mask[2].tolist() == [False, False, False, True]


def _tok() -> Any:
    from vote_fixtures import tiny_tokenizer

    return tiny_tokenizer()


def test_trained_policy_uses_and_returns_the_committed_prefix(
    dataset: Path, tmp_path: Path
) -> None:
    res = train(_cfg(dataset, tmp_path / "p", max_delay=2, steps=20, val_every=20, save_every=20))
    pol = VotePolicy(res.last, num_threads=None)
    assert pol.max_delay == 2
    rng = np.random.default_rng(0)
    obs = Observation(
        3,
        0.6,
        instruction=INSTRUCTIONS[0],
        images={"main": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)},
        proprio=np.zeros(7),
    )
    free = pol.predict(obs)
    committed = np.array([[0.01, -0.01, 0.0, 0.0, 0.0, 0.0, 1.0]] * 3)
    out = pol.predict(Observation(**{**obs.__dict__, "committed": committed}))
    # the first min(d, max_delay) actions are the committed ones; the rest is conditioned
    assert np.array_equal(out[:2], committed[:2])
    assert not np.allclose(out[2:], free[2:])
    with pytest.raises(PolicyInputError, match="committed actions must be finite"):
        pol.predict(Observation(**{**obs.__dict__, "committed": np.full((2, 7), np.nan)}))


def test_fine_tune_starts_from_a_checkpoint(dataset: Path, tmp_path: Path) -> None:
    base = train(_cfg(dataset, tmp_path / "base"))
    ft = train(_cfg(dataset, tmp_path / "ft", max_delay=2, steps=3, init_from=str(base.last)))
    a, b = load_checkpoint(base.last), load_checkpoint(ft.last)
    assert b.config.max_delay == 2 and b.tokenizer == a.tokenizer
    assert np.array_equal(b.stats.q01, a.stats.q01)
    # the start was the base's weights: after 3 small steps they are still close, not fresh
    wa, wb = a.model.state_dict(), b.model.state_dict()
    drift = max(float((wa[k] - wb[k]).abs().max()) for k in wa)
    fresh = build_model(b.config, seed=0).state_dict()
    far = max(float((wa[k] - fresh[k]).abs().max()) for k in wa)
    assert drift < far
    with pytest.raises(TrainError, match=r"architecture differs .* beyond max_delay"):
        train(_cfg(dataset, tmp_path / "bad", hidden_size=64, init_from=str(base.last)))
    with pytest.raises(TrainError, match="--init-from"):
        train(_cfg(dataset, tmp_path / "none", init_from=str(tmp_path / "missing")))
