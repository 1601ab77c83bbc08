"""Training: losses fall, runs are deterministic, resume continues bit for bit."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from vote_fixtures import (
    IMAGE,
    INSTRUCTIONS,
    PROPRIO,
    synthetic_episode,
    tiny_train_config,
    write_dataset,
)

from vote_ctrl.policy.vote.checkpoint import load_checkpoint
from vote_ctrl.policy.vote.data import ChunkDataset, DatasetWriter, DemoDataset
from vote_ctrl.policy.vote.model import build_model
from vote_ctrl.policy.vote.policy import VotePolicy
from vote_ctrl.policy.vote.train import (
    TextProgress,
    TrainConfig,
    TrainError,
    TrainEvent,
    batch_indices,
    lr_at,
    resume_config,
    train,
    validate,
)
from vote_ctrl.progress import TextProgressBar, format_duration


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=6, length=12)


def _cfg(dataset: Path, out: Path, **kw: Any) -> TrainConfig:
    return tiny_train_config(dataset, out, **kw)  # type: ignore[no-any-return]


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path).model.state_dict()


@pytest.mark.parametrize(
    ("head", "precision"), [("bottleneck", "fp32"), ("ar", "fp32"), ("bottleneck", "bf16")]
)
def test_losses_decrease(dataset: Path, tmp_path: Path, head: str, precision: str) -> None:
    res = train(
        _cfg(
            dataset,
            tmp_path / "out",
            head=head,
            steps=30,
            val_every=30,
            log_every=1,
            save_every=30,
            warmup_steps=3,
            precision=precision,
        )
    )
    steps = [h for h in res.history if h["kind"] == "step"]
    first = np.mean([h["loss_action"] for h in steps[:3]])
    last = np.mean([h["loss_action"] for h in steps[-3:]])
    if head == "ar":
        # cross-entropy over 256 bins starts at ~ln(vocab); L_token may rise as the shared
        # output layer moves probability mass to the bin tokens (lambda_token = 0.01)
        assert last < first - 0.3
    else:
        assert last < 0.8 * first
        tok0 = np.mean([h["loss_token"] for h in steps[:3]])
        assert np.mean([h["loss_token"] for h in steps[-3:]]) < tok0
    assert res.val is not None and res.val.num_samples > 0
    assert (res.best / "config.json").is_file() and (res.last / "optimizer.safetensors").is_file()
    pol = VotePolicy(res.best, num_threads=None)
    assert pol.chunk_size == (1 if head == "ar" else 4)
    # bf16 autocast trains float32 master weights: the checkpoint holds no bfloat16 tensor
    assert {t.dtype for t in _weights(res.best).values()} == {torch.float32}


def test_unknown_precision_is_refused(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(
        ValueError, match=r"train\.precision: expected one of 'fp32', 'bf16', 'fp16'"
    ):
        _cfg(dataset, tmp_path / "out", precision="fp8")


def test_same_seed_same_weights_and_resume_is_exact(dataset: Path, tmp_path: Path) -> None:
    a = train(_cfg(dataset, tmp_path / "a"))
    b = train(_cfg(dataset, tmp_path / "b"))
    wa, wb = _weights(a.last), _weights(b.last)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # interrupted after step 3 (the step-3 checkpoint), then resumed to step 6
    train(_cfg(dataset, tmp_path / "c", steps=3))
    state = json.loads((tmp_path / "c" / "last" / "train_state.json").read_text())
    assert state["step"] == 3
    events: list[TrainEvent] = []
    c = train(_cfg(dataset, tmp_path / "c"), resume=True, progress=events.append)
    assert [e.step for e in events if e.kind == "step"] == [4, 5, 6]
    wc = _weights(c.last)
    assert all(torch.equal(wa[k], wc[k]) for k in wa)
    log = [json.loads(s) for s in (tmp_path / "c" / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if r["kind"] == "val"] == [3, 6]
    training = load_checkpoint(c.last).training
    assert training["step"] == 6 and training["args"]["steps"] == 6
    assert resume_config(tmp_path / "c") == _cfg(dataset, tmp_path / "c")


def test_resume_with_other_architecture_is_refused(dataset: Path, tmp_path: Path) -> None:
    train(_cfg(dataset, tmp_path / "o", steps=2))
    with pytest.raises(TrainError, match="cannot resume"):
        train(_cfg(dataset, tmp_path / "o", steps=4, hidden_size=16), resume=True)


def test_different_seed_differs_and_events(dataset: Path, tmp_path: Path) -> None:
    events: list[TrainEvent] = []
    r = train(_cfg(dataset, tmp_path / "s1", seed=1, steps=3), progress=events.append)
    kinds = [e.kind for e in events]
    assert kinds.count("step") == 3 and kinds.count("val") == 1 and kinds[-1] == "done"
    assert "save" in kinds
    ev = next(e for e in events if e.kind == "step")
    assert ev.total_steps == 3 and ev.loss_action > 0 and ev.samples_per_s >= 0
    r0 = train(_cfg(dataset, tmp_path / "s0", seed=0, steps=3))
    w1, w0 = _weights(r.last), _weights(r0.last)
    assert not all(torch.equal(w1[k], w0[k]) for k in w1)


def test_text_progress_bar_renders(dataset: Path, tmp_path: Path) -> None:
    buf = io.StringIO()
    train(_cfg(dataset, tmp_path / "p", steps=3), progress=TextProgress(stream=buf))
    text = buf.getvalue()
    assert "3/3" in text and "loss_token" in text and "loss_action" in text
    assert "it/s" in text and "ETA" in text and "val loss_token" in text
    bar = TextProgressBar(10, label="x", stream=io.StringIO())
    line = bar.render(5, 2.0, 2.5, {"loss": 0.5})
    assert line.startswith("x  [") and "5/10" in line and "ETA 2s" in line
    assert format_duration(75) == "1m15s" and format_duration(None) == "?"


def test_schedule_and_sampler() -> None:
    cfg = TrainConfig(dataset="", out_dir="", steps=100, warmup_steps=10, lr=1.0)
    assert lr_at(0, cfg) == pytest.approx(0.1) and lr_at(9, cfg) == pytest.approx(1.0)
    assert lr_at(99, cfg) == pytest.approx(0.1, abs=0.01)
    # batches are a pure function of the step; every sample once per epoch
    epoch = np.concatenate([batch_indices(s, 12, 4, seed=0) for s in range(3)])
    assert sorted(epoch.tolist()) == list(range(12))
    assert np.array_equal(batch_indices(5, 12, 5, 0), batch_indices(5, 12, 5, 0))
    with pytest.raises(ValueError, match=r"train\.val_fraction: expected a number in \[0, 1\)"):
        TrainConfig(dataset="", out_dir="", val_fraction=1.5)


def _aux_dataset(root: Path, episodes: int = 8, length: int = 12) -> Path:
    """Synthetic episodes with a bright 4x4 square at a random place; ``extra_target`` is its
    centre in pixels (what an auxiliary localization probe should learn)."""
    rng = np.random.default_rng(3)
    with DatasetWriter(root, image_size=(IMAGE, IMAGE), proprio_dim=PROPRIO, control_hz=5.0) as w:
        for e in range(episodes):
            images, proprio, actions = synthetic_episode(rng, length, e % 2)
            xy = rng.integers(0, IMAGE - 4, (length, 2))
            for t, (x, y) in enumerate(xy):
                images[t, y : y + 4, x : x + 4] = 255
            centre = xy + 2.0
            w.add_episode(
                images,
                proprio,
                actions,
                instruction=INSTRUCTIONS[e % 2],
                task=f"task{e % 2}",
                seed=e,
                extras={"target": centre, "cubes": centre[:, ::-1]},
            )
    return root


def test_aux_probe_learns_and_stays_out_of_inference(tmp_path: Path) -> None:
    data = _aux_dataset(tmp_path / "aux")
    res = train(
        _cfg(
            data,
            tmp_path / "out",
            steps=250,
            val_every=250,
            save_every=250,
            log_every=1,
            warmup_steps=3,
            aux_weight=1.0,
        )
    )
    assert res.model_config.aux_dim == 4  # default keys "target,cubes", side by side
    assert res.val is not None and res.val.loss_aux is not None
    ckpt = load_checkpoint(res.best)
    assert ckpt.training["aux"]["key"] == "target,cubes" and len(ckpt.training["aux"]["std"]) == 4
    model = ckpt.model
    assert model.aux_head is not None
    # the trained probe beats the freshly initialized one on the same samples
    mean, std = (np.array(ckpt.training["aux"][k]) for k in ("mean", "std"))
    ds = ChunkDataset(
        DemoDataset(data).episodes(),
        ckpt.tokenizer,
        ckpt.stats,
        4,
        aux_key="target,cubes",
        aux_norm=(mean, std),
    )
    cfg = _cfg(data, tmp_path, aux_weight=1.0)
    every = np.arange(len(ds))
    fresh = validate(build_model(res.model_config, seed=0), ds, cfg, every)
    trained = validate(model, ds, cfg, every)
    assert trained.loss_aux is not None and fresh.loss_aux is not None
    assert trained.loss_aux < 0.7 * fresh.loss_aux
    # inference never needs the targets: the policy predicts chunks from image/proprio/text
    pol = VotePolicy(res.best, num_threads=None)
    assert pol.chunk_size == 4


def test_aux_weight_needs_the_targets(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(TrainError, match="extra_target"):
        train(_cfg(dataset, tmp_path / "out", aux_weight=0.5))
    with pytest.raises(TrainError, match="aux_weight"):
        train(_cfg(_aux_dataset(tmp_path / "aux"), tmp_path / "out2", head="ar", aux_weight=0.5))
    with pytest.raises(TrainError, match="extra_wrist"):
        train(
            _cfg(
                _aux_dataset(tmp_path / "aux2"),
                tmp_path / "out3",
                aux_weight=0.5,
                aux_key="target,wrist",
            )
        )
    with pytest.raises(ValueError, match=r"train\.aux_weight: expected a number >= 0"):
        _cfg(dataset, tmp_path, aux_weight=-1.0)
