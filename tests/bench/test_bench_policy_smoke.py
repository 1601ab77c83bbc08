"""Smoke test of ``vote-ctrl bench policy`` at tiny sizes (structure, never wall times)."""

from __future__ import annotations

import json

import pytest
import torch

from vote_ctrl.bench.policy import build_variants, format_table, run_policy_bench

TINY = {
    "hidden_size": 32,
    "num_layers": 1,
    "num_heads": 2,
    "image_size": 16,
    "patch_size": 4,
    "stem_channels": 4,
    "head_blocks": 1,
}


def test_bench_structure_both_configurations() -> None:
    threads = torch.get_num_threads()
    res = run_policy_bench(
        timed_calls=3, warmup=1, train_batch=2, train_steps=1, memory=False, overrides=TINY
    )
    assert torch.get_num_threads() == threads  # restored
    json.dumps(res)
    for name in ("default", "openvla_shaped"):
        r = res[name]
        for key in ("vote_chunk8", "vote_chunk16", "autoregressive"):
            for f in ("latency_p50_ms", "latency_p99_ms", "actions_per_s"):
                assert r[key][f] > 0
            assert r[key]["calls"] == 3
        assert r["vote_chunk8"]["forward_passes"] == 1
        assert r["autoregressive"]["forward_passes"] == 7
        assert r["autoregressive"]["actions_per_call"] == 1
        assert r["vote_chunk16"]["actions_per_call"] == 16
        assert r["ceiling_chunk8"] == 56 and r["ceiling_chunk16"] == 112
        assert r["speedup_chunk8"] > 0 and r["speedup_chunk16"] > 0
        assert r["peak_mem_mb"] is None
        t = r["train"]
        assert t["autoregressive"]["tokens_per_sample"] == t["vote"]["tokens_per_sample"] + 6
        assert "prefill" in r["note"] and r["breakdown_ms"]["ar_decode_step_ms"] > 0
    assert res["openvla_shaped"]["model"]["vocab_size"] == 32000 + 256
    assert "openvla_shaped" in format_table(res)


@pytest.mark.slow
def test_bench_memory_in_subprocesses() -> None:
    res = run_policy_bench(
        configs=("default",),
        chunks=(8,),
        timed_calls=2,
        warmup=1,
        train_steps=0,
        memory=True,
        overrides=TINY,
    )
    mem = res["default"]["peak_mem_mb"]
    assert set(mem) == {"vote_chunk8", "autoregressive"}
    for v in mem.values():
        assert v["rss_peak_mb"] >= v["rss_before_mb"] > 0 and v["delta_mb"] >= 0
    assert "speedup_chunk16" not in res["default"] and res["default"]["train"] is None


def test_variants_share_the_backbone() -> None:
    models = build_variants("default", (8, 16), TINY)
    ref = models["vote_chunk8"].state_dict()
    for m in models.values():
        for k, v in m.state_dict().items():
            if not k.startswith("head."):
                assert torch.equal(v, ref[k])
