"""A learned VOTE checkpoint through the whole stack: collect -> train -> sim --policy CKPT.

Tiny sizes (16 px images, a 2-layer model, a few training steps): this checks the plumbing
(image size, proprio, normalization, chunk timing), not success.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_runner import run_cli
from vote_fixtures import TINY_ARCH

from vote_ctrl.policy.vote.train import TrainConfig, train

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("learned")
    p = run_cli(
        "collect",
        "--robot",
        "widowx",
        "--episodes",
        "2",
        "--out",
        "demos",
        "--image-size",
        "16",
        "16",
        cwd=root,
    )
    assert p.returncode == 0, p.stderr
    cfg = TrainConfig.from_flat(
        dataset=str(root / "demos"),
        out_dir=str(root / "train"),
        steps=4,
        batch_size=4,
        val_every=2,
        save_every=2,
        log_every=1,
        num_threads=1,
        **{k: v for k, v in TINY_ARCH.items() if k != "max_text_len"},
    )
    result = train(cfg)
    return result.best


def test_sim_runs_a_checkpoint_through_the_whole_stack(checkpoint: Path, tmp_path: Path) -> None:
    p = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--policy",
        str(checkpoint),
        "--episodes",
        "1",
        "--json",
        "--quiet",
        "--set",
        "watchdog.on_fault=hold",
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["policy"] == str(checkpoint)
    assert res["episodes"] == 1 and res["policy_errors"] == 0
    summary = json.loads((tmp_path / res["run_dir"] / "summary.json").read_text())
    ep = summary["per_episode"][0]
    assert ep["chunks"] > 10 and ep["invalid_chunks"] == 0
    assert ep["action_ticks"] == ep["steps"]  # ran to the task's step limit without faults


def test_eval_compares_two_policies_on_the_same_seeds(checkpoint: Path, tmp_path: Path) -> None:
    p = run_cli(
        "eval",
        "--robot",
        "widowx",
        "--policy",
        f"scripted,{checkpoint}",
        "--ensembles",
        "vote",
        "--episodes",
        "1",
        "--json",
        "--quiet",
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    table = json.loads(p.stdout.strip().splitlines()[-1])
    assert [r["policy"] for r in table["rows"]] == ["scripted expert", checkpoint.name]


@pytest.fixture(scope="module")
def wrist_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("wrist")
    p = run_cli(
        "collect",
        "--robot",
        "widowx",
        "--episodes",
        "3",
        "--out",
        "demos",
        "--seed",
        "10",
        "--image-size",
        "16",
        "16",
        "--wrist",
        "--workers",
        "2",
        cwd=root,
    )
    assert p.returncode == 0, p.stderr
    return root / "demos"


def test_parallel_wrist_collection_merges_shards_in_seed_order(wrist_demos: Path) -> None:
    import numpy as np

    from vote_ctrl.policy.vote.data import DemoDataset

    ds = DemoDataset(wrist_demos)
    seeds = [e.seed for e in ds.meta.episodes]
    assert len(seeds) == 3 and seeds == sorted(seeds) and seeds[0] == 10
    assert [e.file for e in ds.meta.episodes] == [f"episode_{i:05d}.npz" for i in range(3)]
    assert sorted(p.name for p in wrist_demos.iterdir()) == [
        "episode_00000.npz",
        "episode_00001.npz",
        "episode_00002.npz",
        "meta.json",
    ]
    assert ds.meta.wrist_image_size == (16, 16) and ds.meta.info["wrist_camera"] is True
    ep = ds.episode(0)
    assert ep.wrist_images is not None and ep.wrist_images.shape == ep.images.shape
    assert not np.array_equal(ep.wrist_images, ep.images)  # another camera
    # the wrist camera rides on the gripper: its view changes as the arm moves
    assert np.abs(ep.wrist_images[0].astype(int) - ep.wrist_images[-1].astype(int)).mean() > 5


def test_sim_runs_a_wrist_view_checkpoint(wrist_demos: Path, tmp_path: Path) -> None:
    cfg = TrainConfig.from_flat(
        dataset=str(wrist_demos),
        out_dir=str(tmp_path / "train"),
        steps=2,
        batch_size=4,
        val_every=2,
        save_every=2,
        log_every=1,
        num_threads=1,
        wrist_patch_size=8,
        **{k: v for k, v in TINY_ARCH.items() if k != "max_text_len"},
    )
    ckpt = train(cfg).last
    p = run_cli(
        "sim",
        "--robot",
        "widowx",
        "--policy",
        str(ckpt),
        "--episodes",
        "1",
        "--json",
        "--quiet",
        "--set",
        "watchdog.on_fault=hold",
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["policy_errors"] == 0  # the wrist image reached the policy every call
    summary = json.loads((tmp_path / res["run_dir"] / "summary.json").read_text())
    assert summary["per_episode"][0]["chunks"] > 10


def test_wrist_training_needs_wrist_images(checkpoint: Path, tmp_path: Path) -> None:
    from vote_ctrl.policy.vote.train import TrainError

    demos = checkpoint.parent.parent / "demos"
    cfg = TrainConfig.from_flat(
        dataset=str(demos),
        out_dir=str(tmp_path / "t"),
        steps=1,
        wrist_patch_size=8,
        **{k: v for k, v in TINY_ARCH.items() if k != "max_text_len"},
    )
    with pytest.raises(TrainError, match="collect --wrist"):
        train(cfg)
