"""Data-parallel training (torchrun, DDP on CPU with gloo, 2 processes) and the device choice.

The key property: two processes that each take half of every global batch, with DDP
averaging their gradients, train the same weights as one process on the whole batch.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from vote_fixtures import TINY_ARCH, write_dataset

from vote_ctrl.policy.vote.checkpoint import load_checkpoint
from vote_ctrl.policy.vote.distributed import dist_env, local_batch_size, resolve_device, shard
from vote_ctrl.policy.vote.train import TrainConfig, TrainError, batch_indices, train

# the CLI flags of TINY_ARCH and of a short run (the flags are generated from TrainConfig)
FLAGS = {
    "--hidden-size": TINY_ARCH["hidden_size"],
    "--layers": TINY_ARCH["num_layers"],
    "--heads": TINY_ARCH["num_heads"],
    "--patch-size": TINY_ARCH["patch_size"],
    "--stem-channels": TINY_ARCH["stem_channels"],
    "--head-blocks": TINY_ARCH["head_blocks"],
    "--max-text-len": TINY_ARCH["max_text_len"],
    "--chunk": 4,
    "--batch-size": 8,
    "--lr": 2e-3,
    "--warmup-steps": 2,
    "--val-every": 2,
    "--save-every": 2,
    "--log-every": 1,
    "--device": "cpu",
    "--threads": 1,
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=6, length=12)


def _torchrun(out: Path, *args: str, data: Path | None = None) -> subprocess.CompletedProcess[str]:
    """The user's command: ``torchrun --standalone --nproc_per_node 2 -m vote_ctrl.cli train``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += ["-m", "vote_ctrl.cli", "train", "--out", str(out), *args]
    if data is not None:
        cmd += ["--data", str(data), *(str(x) for kv in FLAGS.items() for x in kv)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path).model.state_dict()


def _log(out: Path) -> list[dict[str, Any]]:
    return [json.loads(s) for s in (out / "train_log.jsonl").read_text().splitlines()]


def test_two_processes_equal_one_process_on_the_global_batch(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    _torchrun(out, "--steps", "4", "--head-dropout", "0", data=dataset)
    # one writer: one last/, one best/, one log with every step once; no temporary leftovers
    assert sorted(p.name for p in out.iterdir()) == ["best", "last", "train_log.jsonl"]
    log = _log(out)
    assert [r["step"] for r in log if r["kind"] == "step"] == [1, 2, 3, 4]
    assert [r["step"] for r in log if r["kind"] == "val"] == [2, 4]
    training = load_checkpoint(out / "last").training
    assert training["world_size"] == 2 and training["step"] == 4
    # the same run in this process: device auto is the CPU here, global batch 8, one rank
    single = train(
        TrainConfig.from_flat(
            dataset=str(dataset),
            out_dir=str(tmp_path / "single"),
            chunk_size=4,
            steps=4,
            batch_size=8,
            lr=2e-3,
            warmup_steps=2,
            val_every=2,
            save_every=2,
            log_every=1,
            head_dropout=0.0,
            device="auto",
            **TINY_ARCH,
        )
    )
    assert load_checkpoint(single.last).training["device"] == "cpu"
    # the logged losses and gradient norms are the global batch's (each rank's terms are
    # reweighted by its share of the targets), equal to the single process's to rounding
    steps1 = [h for h in single.history if h["kind"] == "step"]
    steps2 = [h for h in log if h["kind"] == "step"]
    for key in ("loss_token", "loss_action", "loss_total", "grad_norm"):
        np.testing.assert_allclose(
            [h[key] for h in steps2], [h[key] for h in steps1], rtol=1e-5, err_msg=key
        )
    # the weights: equal to 1e-5 except where AdamW's first step divides a gradient that is
    # exactly 0 in one process (the L1 signs of a bias cancel) by sqrt(v) + 1e-8 while the
    # two ranks' halves sum to a rounding residue (~1e-10): such an element moves by up to
    # ~0.1 lr in one run and not in the other (3 of ~51k here, by 8.5e-5 with lr 1e-3)
    w1, w2 = _weights(single.last), _weights(out / "last")
    assert w1.keys() == w2.keys()
    diff = torch.cat([(w2[k] - w1[k]).abs().flatten() for k in w1])
    assert int((diff > 1e-5).sum()) <= 1e-3 * diff.numel()
    assert float(diff.max()) < 2e-4  # 0.1 x the peak lr


def test_two_process_resume_is_bit_exact(dataset: Path, tmp_path: Path) -> None:
    # default head dropout 0.1: each rank's own RNG stream must be restored on resume
    whole, part = tmp_path / "whole", tmp_path / "part"
    _torchrun(whole, "--steps", "4", data=dataset)
    _torchrun(part, "--steps", "2", data=dataset)
    state = json.loads((part / "last" / "train_state.json").read_text())
    assert state["step"] == 2 and state["rng"]["world_size"] == 2
    assert len(state["rng"]["states"]) == 2
    assert state["rng"]["states"][0]["cpu"] != state["rng"]["states"][1]["cpu"]
    _torchrun(part, "--resume", "--steps", "4")
    wa, wb = _weights(whole / "last"), _weights(part / "last")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert [r["step"] for r in _log(part) if r["kind"] == "step"] == [1, 2, 3, 4]
    la = [r for r in _log(whole) if r["kind"] == "step"]
    lb = [r for r in _log(part) if r["kind"] == "step"]
    assert [r["loss_total"] for r in la] == [r["loss_total"] for r in lb]


def _launch_env(monkeypatch: pytest.MonkeyPatch, world: int = 2, rank: int = 0) -> None:
    for k, v in {
        "WORLD_SIZE": world,
        "RANK": rank,
        "LOCAL_RANK": rank,
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": 29999,
    }.items():
        monkeypatch.setenv(k, str(v))


def test_global_batch_must_divide_by_the_world_size(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _launch_env(monkeypatch)
    cfg = TrainConfig.from_flat(
        dataset=str(dataset), out_dir=str(tmp_path / "o"), batch_size=7, device="cpu"
    )
    # refused before the process group is joined (which would wait for rank 1) or data loads
    with pytest.raises(
        TrainError, match=r"--batch-size 7: the global batch must divide by the world size 2"
    ):
        train(cfg)
    assert not (tmp_path / "o").exists()
    assert local_batch_size(8, 2) == 4
    # the ranks' slices are disjoint and together the single-process batch
    idx = batch_indices(3, 50, 8, seed=0)
    assert np.array_equal(np.concatenate([shard(idx, r, 2) for r in range(2)]), idx)


def test_launch_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    assert dist_env({}) is None and dist_env({"WORLD_SIZE": "1"}) is None
    env = dist_env(
        {"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1", "MASTER_ADDR": "h", "MASTER_PORT": "1"}
    )
    assert env is not None and (env.world_size, env.rank, env.is_main) == (2, 1, False)
    with pytest.raises(TrainError, match="MASTER_ADDR, MASTER_PORT unset"):
        dist_env({"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"})


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal without a GPU")
def test_device_cuda_without_a_gpu_is_refused(tmp_path: Path) -> None:
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    # before anything loads: the dataset does not even exist
    cfg = TrainConfig(dataset=str(tmp_path / "missing"), out_dir=str(tmp_path / "o"), device="cuda")
    with pytest.raises(TrainError, match=r"--device cuda: torch sees no CUDA GPU"):
        train(cfg)
    with pytest.raises(ValueError, match=r"train\.device: expected one of 'auto', 'cpu', 'cuda'"):
        TrainConfig(dataset="", out_dir="", device="tpu")  # type: ignore[arg-type]
