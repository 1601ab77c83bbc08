"""``vote-ctrl export --format lerobot`` and ``train --data lerobot:DIR`` end to end on a tiny
collected pick_cube dataset: our reader gets the source back (numbers as float32, images
exactly), LeRobot's own loader (the standalone ``lerobot-dataset`` in its referee
environment, offline) reads the same, a short training runs on the import, and a dataset
without a required feature is refused in one line naming it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from cli_runner import run_cli

from vote_ctrl.datasets.lerobot import ACTION_KEY, IMAGE_KEY, STATE_KEY, read_dataset
from vote_ctrl.policy.vote.data import DemoDataset
from vote_ctrl.policy.vote.lerobot_data import LeRobotDemos

REPO = Path(__file__).resolve().parents[2]
REFEREE_PYTHON = REPO / ".venv-lerobot" / "bin" / "python"
REFEREE = REPO / "tests" / "lerobot_referee.py"


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(the collected dataset, its LeRobot export): 2 episodes at 16x16 px."""
    root = tmp_path_factory.mktemp("lerobot")
    res = run_cli(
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
    assert res.returncode == 0, res.stderr
    res = run_cli("export", "--format", "lerobot", "demos", "--out", "lr", cwd=root)
    assert res.returncode == 0, res.stderr
    assert "exported 2 episodes" in res.stdout
    return root / "demos", root / "lr"


def test_the_layout_is_lerobot_v3(exported: tuple[Path, Path]) -> None:
    _, out = exported
    for rel in (
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ):
        assert (out / rel).is_file(), rel
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 5
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    stats = json.loads((out / "meta/stats.json").read_text())
    assert np.asarray(stats[IMAGE_KEY]["mean"]).shape == (3, 1, 1)
    assert set(stats[ACTION_KEY]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}


def test_our_reader_gets_the_source_back(exported: tuple[Path, Path]) -> None:
    src, out = exported
    source, back = DemoDataset(src), LeRobotDemos(out)
    assert len(back) == len(source) == 2
    assert back.meta.control_hz == source.meta.control_hz
    assert back.meta.image_size == source.meta.image_size
    assert (back.meta.proprio_dim, back.meta.action_dim) == (7, 7)
    assert back.meta.info == source.meta.info
    data = read_dataset(out)
    assert data.features[ACTION_KEY].names == [
        "dx",
        "dy",
        "dz",
        "droll",
        "dpitch",
        "dyaw",
        "gripper",
    ]
    assert data.features[STATE_KEY].names is not None
    assert data.features[STATE_KEY].names[-1] == "gripper"
    start = 0
    for a, b, row in zip(source.episodes(), back.episodes(), data.episodes, strict=True):
        assert (row.start, row.length) == (start, a.length)
        start += a.length
        assert (b.instruction, b.task, b.seed, b.success) == (
            a.instruction,
            a.task,
            a.seed,
            a.success,
        )
        np.testing.assert_array_equal(b.images, a.images)
        np.testing.assert_array_equal(b.proprio, a.proprio.astype(np.float32))
        np.testing.assert_array_equal(b.actions, a.actions.astype(np.float32))
        assert set(b.extras) == set(a.extras)
        for k in a.extras:
            np.testing.assert_array_equal(b.extras[k], a.extras[k].astype(np.float32))


@pytest.mark.skipif(
    not REFEREE_PYTHON.exists(),
    reason="no LeRobot referee environment: bash scripts/lerobot_referee_env.sh builds "
    ".venv-lerobot/ (.ci/run does)",
)
def test_lerobot_dataset_loads_the_export_offline(
    exported: tuple[Path, Path], tmp_path: Path
) -> None:
    src, out = exported
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    p = subprocess.run(
        [str(REFEREE_PYTHON), str(REFEREE), str(out)],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    ref = json.loads(p.stdout)
    source = DemoDataset(src)
    ours = json.loads((out / "meta/info.json").read_text())["features"]
    assert ref["fps"] == 5
    assert ref["features"] == ours
    assert ref["camera_keys"] == [IMAGE_KEY]
    assert ref["num_episodes"] == 2 and ref["num_frames"] == source.meta.num_steps
    start = 0
    for e, (row, info) in enumerate(zip(ref["episodes"], source.meta.episodes, strict=True)):
        assert row == {
            "episode_index": e,
            "from": start,
            "to": start + info.length,
            "length": info.length,
            "tasks": [info.instruction],
        }
        start += info.length
    assert ref["tasks"] == sorted({i.instruction for i in source.meta.episodes})
    frames = ref["frames"]
    i = 0
    for e, ep in enumerate(source.episodes()):
        for t in range(ep.length):
            f = frames[i]
            assert (f["index"], f["episode_index"], f["frame_index"]) == (i, e, t)
            assert f["task"] == ep.instruction
            assert f["timestamp"] == pytest.approx(t / 5.0)
            np.testing.assert_array_equal(np.array(f[IMAGE_KEY], np.uint8), ep.images[t])
            np.testing.assert_array_equal(
                np.array(f[STATE_KEY], np.float32), ep.proprio[t].astype(np.float32)
            )
            np.testing.assert_array_equal(
                np.array(f[ACTION_KEY], np.float32), ep.actions[t].astype(np.float32)
            )
            i += 1


def _tiny_train(data: str, out: str, cwd: Path) -> list[str]:
    return [
        "train",
        "--data",
        data,
        "--out",
        out,
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--val-every",
        "2",
        "--save-every",
        "2",
        "--log-every",
        "1",
        "--threads",
        "1",
        "--hidden-size",
        "32",
        "--layers",
        "2",
        "--heads",
        "2",
        "--patch-size",
        "4",
        "--stem-channels",
        "8",
        "--head-blocks",
        "2",
    ]


def test_train_reads_the_export(exported: tuple[Path, Path]) -> None:
    _, out = exported
    cwd = out.parent
    res = run_cli(*_tiny_train(f"lerobot:{out}", "run_lr", cwd), cwd=cwd)
    assert res.returncode == 0, res.stderr
    assert "trained 2 steps" in res.stdout
    assert (cwd / "run_lr" / "best").is_dir()


def test_a_missing_feature_is_named(exported: tuple[Path, Path], tmp_path: Path) -> None:
    _, out = exported
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    info_path = bad / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    del info["features"][ACTION_KEY]
    info_path.write_text(json.dumps(info))
    res = run_cli(*_tiny_train(f"lerobot:{bad}", "run", tmp_path), cwd=tmp_path)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "no feature 'action'" in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_export_refuses_what_is_not_a_collected_dataset(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    res = run_cli("export", "--format", "lerobot", "empty", "--out", "lr", cwd=tmp_path)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "no meta.json" in res.stderr
    res = run_cli("train", "--data", "lerobot:nowhere", "--out", "run", cwd=tmp_path)
    assert res.returncode == 2 and "not a LeRobot v3.0 dataset" in res.stderr
