"""Dataset format (writer/reader), bounds_q99 normalization, chunk dataset padding."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from vote_fixtures import IMAGE, INSTRUCTIONS, PROPRIO, tiny_tokenizer, write_dataset

from vote_ctrl.errors import VoteCtrlError
from vote_ctrl.policy.vote.data import (
    ChunkDataset,
    DatasetError,
    DatasetWriter,
    DemoDataset,
    NormStats,
    collate,
    compute_stats,
    dataset_stats,
    normalize_actions,
    split_episodes,
    unnormalize_actions,
)
from vote_ctrl.policy.vote.tokenizer import Tokenizer

BRIDGE_Q01 = np.array([-0.028727, -0.041703, -0.026094, -0.080921, -0.092887, -0.207183, 0])
BRIDGE_Q99 = np.array([0.028310, 0.040855, 0.040162, 0.081920, 0.077929, 0.203826, 1])


def _stats(q01: np.ndarray = BRIDGE_Q01, q99: np.ndarray = BRIDGE_Q99) -> NormStats:
    z = np.zeros(7)
    return NormStats(
        q01=q01,
        q99=q99,
        mean=z,
        std=z,
        min=q01,
        max=q99,
        mask=np.array([True] * 6 + [False]),
        proprio_mean=np.zeros(PROPRIO),
        proprio_std=np.ones(PROPRIO),
    )


# -- format ------------------------------------------------------------------------------------


def test_writer_reader_round_trip(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", episodes=3, length=5)
    meta = json.loads((root / "meta.json").read_text())
    assert meta["format"] == "vote-ctrl-demos" and meta["version"] == 1
    assert meta["image_size"] == [IMAGE, IMAGE] and meta["num_episodes"] == 3
    assert [e["file"] for e in meta["episodes"]] == [f"episode_{i:05d}.npz" for i in range(3)]
    ds = DemoDataset(root)
    assert len(ds) == 3 and ds.meta.control_hz == 5.0
    ep = ds.episode(1)
    assert ep.images.dtype == np.uint8 and ep.images.shape == (6, IMAGE, IMAGE, 3)
    assert ep.proprio.shape == (6, PROPRIO) and ep.actions.shape == (6, 7)
    assert ep.instruction == INSTRUCTIONS[1] and ep.task == "task1" and ep.seed == 1
    # open format: readable without pickle, strings are plain unicode arrays
    with np.load(root / "episode_00001.npz", allow_pickle=False) as z:
        assert str(z["instruction"]) == INSTRUCTIONS[1]
        assert np.array_equal(z["actions"], ep.actions)


def test_writer_rejects_bad_episodes_and_non_empty_dirs(tmp_path: Path) -> None:
    w = DatasetWriter(tmp_path / "ds", image_size=(8, 8), proprio_dim=3)
    good_img = np.zeros((4, 8, 8, 3), np.uint8)
    with pytest.raises(DatasetError, match="images must be uint8"):
        w.add_episode(
            good_img.astype(np.float32),
            np.zeros((4, 3)),
            np.zeros((4, 7)),
            instruction="x",
            task="t",
            seed=0,
        )
    with pytest.raises(DatasetError, match="proprio must be"):
        w.add_episode(
            good_img, np.zeros((4, 2)), np.zeros((4, 7)), instruction="x", task="t", seed=0
        )
    with pytest.raises(DatasetError, match="NaN"):
        w.add_episode(
            good_img, np.zeros((4, 3)), np.full((4, 7), np.nan), instruction="x", task="t", seed=0
        )
    assert (
        w.add_episode(
            good_img,
            np.zeros((4, 3)),
            np.zeros((4, 7)),
            instruction="x",
            task="t",
            seed=0,
            extras={"obj_pos": np.ones((4, 3))},
        )
        == 0
    )
    w.close()
    assert DemoDataset(tmp_path / "ds").episode(0).extras["obj_pos"].shape == (4, 3)
    with pytest.raises(DatasetError, match="not empty"):
        DatasetWriter(tmp_path / "ds", image_size=(8, 8), proprio_dim=3)
    w2 = DatasetWriter(tmp_path / "ds", image_size=(8, 8), proprio_dim=3, append=True)
    w2.add_episode(good_img, np.zeros((4, 3)), np.zeros((4, 7)), instruction="y", task="t", seed=1)
    assert len(DemoDataset(tmp_path / "ds")) == 2
    with pytest.raises(DatasetError, match="cannot append"):
        DatasetWriter(tmp_path / "ds", image_size=(16, 16), proprio_dim=3, append=True)


def test_wrist_images_round_trip_and_are_checked(tmp_path: Path) -> None:
    w = DatasetWriter(tmp_path / "ds", image_size=(8, 8), proprio_dim=3, wrist_image_size=(8, 8))
    img = np.zeros((4, 8, 8, 3), np.uint8)
    wrist = np.full((4, 8, 8, 3), 7, np.uint8)
    with pytest.raises(DatasetError, match="wrist_images must be uint8 \\[4, 8, 8, 3\\], got none"):
        w.add_episode(img, np.zeros((4, 3)), np.zeros((4, 7)), instruction="x", task="t", seed=0)
    w.add_episode(
        img,
        np.zeros((4, 3)),
        np.zeros((4, 7)),
        instruction="x",
        task="t",
        seed=0,
        wrist_images=wrist,
    )
    w.close()
    ds = DemoDataset(tmp_path / "ds")
    assert ds.meta.wrist_image_size == (8, 8)
    assert np.array_equal(ds.episode(0).wrist_images, wrist)
    stacked = ChunkDataset(
        ds.episodes(), Tokenizer.from_texts(["x"]), dataset_stats(ds.episodes()), 2, wrist=True
    )
    assert stacked.images.shape == (4, 2, 8, 8, 3)
    assert np.array_equal(stacked.images[:, 1].numpy(), wrist)
    plain = write_dataset(tmp_path / "plain", episodes=1, length=4)
    assert DemoDataset(plain).meta.wrist_image_size is None
    with pytest.raises(ValueError, match="no wrist images"):
        ChunkDataset(
            DemoDataset(plain).episodes(),
            tiny_tokenizer(),
            dataset_stats(DemoDataset(plain).episodes()),
            2,
            wrist=True,
        )
    w2 = DatasetWriter(tmp_path / "nowrist", image_size=(8, 8), proprio_dim=3)
    with pytest.raises(DatasetError, match="no wrist_image_size"):
        w2.add_episode(
            img,
            np.zeros((4, 3)),
            np.zeros((4, 7)),
            instruction="x",
            task="t",
            seed=0,
            wrist_images=wrist,
        )


def test_reader_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"meta\.json: missing"):
        DemoDataset(tmp_path)
    root = write_dataset(tmp_path / "ds", episodes=2, length=4)
    (root / "meta.json").write_text("{not json")
    with pytest.raises(VoteCtrlError, match=r"meta\.json: invalid JSON"):
        DemoDataset(root)
    root = write_dataset(tmp_path / "ds2", episodes=2, length=4)
    meta = json.loads((root / "meta.json").read_text())
    meta["episodes"][0]["length"] = 99
    (root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"episode_00000\.npz: arrays do not match"):
        DemoDataset(root).episode(0)
    meta["version"] = 7
    (root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="unsupported version 7"):
        DemoDataset(root)


# -- normalization -----------------------------------------------------------------------------


def test_normalize_formula_and_gripper_untouched() -> None:
    s = _stats()
    a = np.array([0.01, -0.05, 0.0, 0.081920, -0.2, 0.1, 0.7])
    n = normalize_actions(a, s)
    expected = np.clip(
        2 * (a[:6] - BRIDGE_Q01[:6]) / (BRIDGE_Q99[:6] - BRIDGE_Q01[:6] + 1e-8) - 1, -1, 1
    )
    assert np.array_equal(n[:6], expected)
    assert n[6] == 0.7
    assert n[1] == -1.0 and n[4] == -1.0  # clipped
    u = unnormalize_actions(np.array([-1, 1, 0, 0, 0, 0, 0.3]), s)
    assert np.isclose(u[0], BRIDGE_Q01[0]) and np.isclose(u[1], BRIDGE_Q99[1])
    assert u[6] == 0.3


def test_constant_dim_normalizes_to_zero() -> None:
    q = BRIDGE_Q01.copy()
    q[2] = BRIDGE_Q99[2]
    n = normalize_actions(np.array([0.0, 0.0, 5.0, 0, 0, 0, 1]), _stats(q01=q))
    assert n[2] == 0.0


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7))
def test_normalization_round_trip(u: list[float]) -> None:
    s = _stats()
    a = BRIDGE_Q01 + np.array(u) * (BRIDGE_Q99 - BRIDGE_Q01)  # inside the bounds
    back = unnormalize_actions(normalize_actions(a, s), s)
    assert np.allclose(back, a, rtol=0, atol=1e-9)


def test_stats_from_data_and_json_round_trip(tmp_path: Path) -> None:
    ds = DemoDataset(write_dataset(tmp_path / "ds", episodes=4, length=6))
    eps = ds.episodes()
    s = dataset_stats(eps)
    allact = np.concatenate([e.actions for e in eps])
    assert np.array_equal(s.q01, np.quantile(allact, 0.01, axis=0))
    assert np.array_equal(s.q99, np.quantile(allact, 0.99, axis=0))
    assert s.mask.tolist() == [True] * 6 + [False]
    back = NormStats.from_dict(json.loads(json.dumps(s.to_dict())))
    for k in s.__dataclass_fields__:
        assert np.array_equal(getattr(back, k), getattr(s, k))
    with pytest.raises(ValueError, match=r"normalization q99 must have one entry per action dim"):
        NormStats.from_dict({**s.to_dict(), "q01": [0.0] * 6})
    s2 = compute_stats(np.zeros((3, 7)), np.zeros((3, 0)))
    assert s2.proprio_mean.shape == (0,)
    s10 = compute_stats(np.zeros((3, 10)), np.zeros((3, 8)))  # a 6D pose: all but g normalized
    assert s10.mask.tolist() == [True] * 9 + [False]


# -- chunk dataset -----------------------------------------------------------------------------


def test_chunks_mask_or_repeat_past_the_episode_end(tmp_path: Path) -> None:
    ds = DemoDataset(write_dataset(tmp_path / "ds", episodes=1, length=5))
    ep = ds.episode(0)
    stats = dataset_stats([ep])
    tok = tiny_tokenizer()
    cd = ChunkDataset([ep], tok, stats, chunk_size=4)
    assert len(cd) == 5
    image, prompt, proprio, actions, mask = cd[3]
    assert image.dtype == torch.uint8 and image.shape == (IMAGE, IMAGE, 3)
    assert prompt.tolist() == tok.encode_prompt(ep.instruction)
    norm = normalize_actions(ep.actions, stats)
    assert mask.tolist() == [True, True, False, False]
    assert np.allclose(actions.numpy(), norm[[3, 4, 4, 4]], atol=1e-7)  # last action repeated
    assert proprio.dtype == torch.float32 and proprio.shape == (PROPRIO,)
    rep = ChunkDataset([ep], tok, stats, chunk_size=4, pad="repeat")
    assert rep[3][4].all() and torch.equal(rep[3][3], actions)


def test_batch_collation_right_pads_prompts(tmp_path: Path) -> None:
    ds = DemoDataset(write_dataset(tmp_path / "ds", episodes=2, length=4))
    eps = ds.episodes()
    tok = tiny_tokenizer()
    cd = ChunkDataset(eps, tok, dataset_stats(eps), chunk_size=2)
    idx = [0, len(cd) - 1]
    b = cd.batch(idx)
    lens = [len(tok.encode_prompt(e.instruction)) for e in eps]
    assert b.prompt_ids.shape == (2, max(lens))
    assert b.act_index.tolist() == [n - 1 for n in lens]
    assert (b.prompt_ids[torch.arange(2), b.act_index] == 3).all()  # <ACT>
    c = collate([cd[i] for i in idx])
    for name in ("images", "prompt_ids", "act_index", "proprio", "actions", "action_mask"):
        assert torch.equal(getattr(b, name), getattr(c, name))


def test_split_by_episode_is_seeded_and_disjoint() -> None:
    tr, va = split_episodes(20, 0.1, seed=3)
    assert (tr, va) == split_episodes(20, 0.1, seed=3)
    assert len(va) == 2 and not set(tr) & set(va) and sorted(tr + va) == list(range(20))
    assert split_episodes(20, 0.1, seed=4) != (tr, va)
    assert split_episodes(2, 0.1, seed=0)[1] != []  # at least one val episode
    assert split_episodes(1, 0.1, seed=0) == ([0], [])
    assert split_episodes(5, 0.0, seed=0) == ([0, 1, 2, 3, 4], [])


@pytest.mark.parametrize("space", ["joint_relative", "joint_velocity"])
def test_converted_chunk_targets_execute_back_to_the_recorded_joint_targets(space: str) -> None:
    """train --action-space: targets made from absolute joint recordings, read back the way
    the stack executes that space (ActionSpace.executed from the observed joints), are the
    recorded targets again, window by window."""
    from vote_ctrl.control.action_space import ActionSpace
    from vote_ctrl.policy.vote.data import Demonstration, chunk_stats, chunk_targets

    rng = np.random.default_rng(5)
    t, n, hz = 9, 6, 5.0
    q = np.cumsum(rng.normal(scale=0.05, size=(t, n)), axis=0)
    actions = np.column_stack([q + 0.03, rng.uniform(0, 1, t)])  # targets lead the joints
    ep = Demonstration(
        images=np.zeros((t, 4, 4, 3), dtype=np.uint8),
        proprio=np.column_stack([q, np.ones(t)]),
        actions=actions,
        instruction="pick",
        task="pick_cube",
        seed=0,
    )
    absolute = chunk_targets(ep, 4)
    converted = chunk_targets(ep, 4, space, hz)
    assert not np.allclose(converted[:, :, :n], absolute[:, :, :n])
    for step in range(t):
        back = ActionSpace(space).executed(converted[step], q[step], hz)
        np.testing.assert_allclose(back, absolute[step], atol=1e-12)
    stats = chunk_stats([ep], 4, space, hz)
    assert stats.q01.shape == (n + 1,) and stats.mask.tolist() == [True] * n + [False]
    with pytest.raises(ValueError, match="unknown training action space"):
        chunk_targets(ep, 4, "ee_pose")
