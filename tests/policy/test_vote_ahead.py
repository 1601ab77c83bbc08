"""Future-state conditioning (``state_ahead``) of the VOTE model: the data shifted, the model
told the delay, the policy's chunk continuing the committed actions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from vote_fixtures import (
    INSTRUCTIONS,
    tiny_config,
    tiny_tokenizer,
    tiny_train_config,
    write_dataset,
)

from vote_ctrl.policy.base import Observation
from vote_ctrl.policy.vote.checkpoint import load_checkpoint
from vote_ctrl.policy.vote.data import (
    ChunkDataset,
    DemoDataset,
    dataset_stats,
    unnormalize_actions,
)
from vote_ctrl.policy.vote.meta import read_policy_info
from vote_ctrl.policy.vote.model import build_model, encode_ahead, encode_condition
from vote_ctrl.policy.vote.policy import VotePolicy
from vote_ctrl.policy.vote.train import train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=6, length=12)


def test_config_and_encoding() -> None:
    cfg = tiny_config(state_ahead=3)
    assert cfg.commit_width == 4 and cfg.conditioned_delay == 3
    assert encode_ahead(torch.tensor([0, 2, 9]), 3).tolist() == [
        [1, 0, 0, 0],
        [0, 0, 1, 0],
        [0, 0, 0, 1],  # past state_ahead: clamped
    ]
    c = encode_condition(cfg, torch.zeros(2, 0, 7), torch.tensor([1, 0]))
    assert c is not None and c.tolist() == [[0, 1, 0, 0], [1, 0, 0, 0]]
    assert encode_condition(tiny_config(), torch.zeros(1, 0, 7), torch.tensor([0])) is None
    with pytest.raises(ValueError, match="two conditionings"):
        tiny_config(state_ahead=2, max_delay=2)
    with pytest.raises(ValueError, match=r"state_ahead .* VOTE head and a proprio"):
        tiny_config(proprio_dim=0, state_ahead=2)
    with pytest.raises(ValueError, match="must be below chunk_size"):
        tiny_config(chunk_size=4, state_ahead=4)


def test_zero_initialized_layer_leaves_the_output_as_without() -> None:
    base = build_model(tiny_config(), seed=0).eval()
    cond = build_model(tiny_config(state_ahead=2), seed=0).eval()
    cond.load_state_dict(base.state_dict(), strict=False)
    img = torch.randint(0, 255, (1, 16, 16, 3), dtype=torch.uint8)
    pro, ids = torch.randn(1, 7), torch.tensor([[1, 4, 5, 3]])
    with torch.no_grad():
        want = base.predict_chunk(img, pro, ids)
        got = cond.predict_chunk(img, pro, ids, commit=encode_ahead(torch.tensor([2]), 2))
        assert torch.allclose(got, want)


def test_batch_takes_joints_and_targets_ahead_within_the_episode(dataset: Path) -> None:
    demos = DemoDataset(dataset)
    eps = [demos.episode(i) for i in range(len(demos))]
    stats = dataset_stats(eps)
    ds = ChunkDataset(eps, tiny_tokenizer(), stats, 4, ahead=True)
    plain = ChunkDataset(eps, tiny_tokenizer(), stats, 4)
    # samples 0 and 10 of episode 0 (length 12, steps 0..11), sample 12 = episode 1's step 0
    b = ds.batch([0, 10, 12], np.array([3, 3, 0]))
    assert b.delay is not None and b.delay.tolist() == [3, 1, 0]  # 10 + 3 is past its end
    for row, (i, d) in enumerate([(0, 3), (10, 1), (12, 0)]):
        assert torch.equal(b.images[row], plain.images[i])  # the image observed
        assert torch.equal(b.proprio[row, :-1], plain.proprio[i + d, :-1])  # joints ahead
        assert b.proprio[row, -1] == plain.proprio[i, -1]  # the gripper as measured
        assert torch.equal(b.actions[row], plain.actions[i + d])  # the chunk from there on
        assert torch.equal(b.action_mask[row], plain.action_mask[i + d])
    # no delay: the plain sample
    z = ds.batch([5], np.array([0]))
    assert torch.equal(z.proprio, plain.proprio[[5]]) and torch.equal(z.actions, plain.actions[[5]])


def _obs(**kw: Any) -> Observation:
    rng = np.random.default_rng(0)
    base: dict[str, Any] = dict(
        step=3,
        t_obs_s=0.6,
        instruction=INSTRUCTIONS[0],
        images={"main": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)},
        proprio=np.linspace(-0.2, 0.3, 7),
    )
    return Observation(**{**base, **kw})


def test_trained_policy_continues_the_committed_actions(dataset: Path, tmp_path: Path) -> None:
    res = train(
        tiny_train_config(
            dataset, tmp_path / "p", state_ahead=2, steps=20, val_every=20, save_every=20
        )
    )
    assert load_checkpoint(res.last).config.state_ahead == 2
    assert read_policy_info(res.last).state_ahead == 2
    pol = VotePolicy(res.last, num_threads=None)
    torch.nn.init.normal_(pol.model.commit_proj.weight)  # type: ignore[union-attr]
    free = pol.predict(_obs())
    committed = np.array([[0.01, -0.01, 0.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.01, 0.0, 0, 0, 0, 0]])
    # the proprio not rolled forward: the committed actions are ignored, the plain chunk
    assert np.array_equal(pol.predict(_obs(committed=committed)), free)
    rolled = pol.predict(_obs(committed=committed, rolled_forward=True))
    assert rolled.shape == free.shape
    assert np.array_equal(rolled[:2], committed)  # what executes until the chunk acts
    # then the prediction made for delay 2, from its first action on
    norm = pol.predict_normalized(_obs(committed=committed, rolled_forward=True)).numpy()
    assert not np.allclose(norm, pol.predict_normalized(_obs()).numpy())  # told d = 2
    out = np.clip(norm.astype(np.float64), -1.0, 1.0)
    want = unnormalize_actions(out, pol.stats)
    want[:, -1] = np.clip(want[:, -1], 0.0, 1.0)
    assert np.allclose(rolled[2:], want[: want.shape[0] - 2])


def test_a_future_state_checkpoint_gets_its_execution_defaults(tmp_path: Path) -> None:
    from vote_ctrl.app.policy import with_checkpoint_execution
    from vote_ctrl.config import load_config
    from vote_ctrl.policy.vote.meta import PolicyInfo

    info = PolicyInfo(tmp_path / "ck", 8, (64, 64), None, None, 7, state_ahead=4)
    r = with_checkpoint_execution(load_config(robot="widowx", task="pick_cube"), info)
    e = r.config.execution
    assert e.roll_forward and e.send_committed and e.auto_async_max_fraction == 0.5
    assert "state ahead up to 4 steps" in r.origin["execution.roll_forward"]
    # what the user set stays (without the roll-forward the policy runs unconditioned)
    asked = load_config(robot="widowx", overrides=["execution.roll_forward=false"])
    kept = with_checkpoint_execution(asked, info).config.execution
    assert not kept.roll_forward and kept.send_committed
    plain = load_config(robot="widowx")
    unconditioned = PolicyInfo(tmp_path / "ck", 8, (64, 64), None, None, 7)
    assert with_checkpoint_execution(plain, unconditioned) is plain
