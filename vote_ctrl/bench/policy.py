"""``vote-ctrl bench policy``: VOTE (one ``<ACT>`` forward per chunk) vs the autoregressive
OpenVLA-style baseline (7 forward passes per action) on the SAME backbone, side by side.

Method (the paper's, docs/vote-method.md, 'Decoding speed'): batch 1, the observation
prepared once, 5 warm-up calls, then ``timed_calls`` (>= 100 by default) timed calls of
``VotePolicy.predict`` (the full path the planner uses: image/proprio to tensors, forward,
unnormalize). Latency
p50/p99 and mean per call; actions per second = actions per call / mean latency (the paper's
throughput); speed-up = ratio of actions per second against the baseline.

Every variant shares the backbone weights (encoder, embeddings, decoder, LM output layer are
copied from one model); only the head differs: bottleneck head at chunk 8 and 16, or the LM
output layer decoding 7 action-bin tokens with the KV cache (prefill + 6 decode steps).

Two configurations:

- ``default``: our CPU model (H=256, 4 layers, 4 heads, 64x64 image, 8x8 patches = 64 visual
  tokens, a proprio token), its small word vocabulary + 256 action bins;
- ``openvla_shaped``: the same body with a LLaMA-sized vocabulary of 32,000 text tokens + 256
  action bins in the embedding and output layer, so the baseline pays for its output layer at
  every decode step as OpenVLA does (randomly initialized weights: timing only).

Explaining the ratio: with ``p`` the prefill (one forward pass over the whole prompt plus the
output layer at its last position), ``d`` one decode step (one token through the decoder plus
the full output layer) and ``v`` the VOTE forward (~ p without the output layer, plus the head),
speed-up = N (p + 6 d) / v ~ N (1 + 6 d / p). The ceiling 7N is reached only if a decode step
cost a whole prefill. The breakdown figures are medians of separately timed calls.

Peak memory: the peak resident set (Linux ``VmHWM``; ``ru_maxrss`` elsewhere) of a fresh
subprocess per variant (tracemalloc does not see torch's allocator, and torch has no CPU
allocator statistics):
``rss_peak_mb`` is the child's peak resident set after building the model and running
warm-up + timed calls, ``delta_mb`` the growth over its peak just before the model was built
(python + torch already imported), i.e. weights + activations + allocator caching.

Training cost: tokens per sample (VOTE: prefix + prompt; AR: + 6 fed-back action tokens) and
the mean time of a full training step (forward, backward, AdamW) at a fixed batch.
"""

from __future__ import annotations

import argparse
import functools
import json
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from vote_ctrl.policy.base import MAIN_CAMERA, Observation
from vote_ctrl.policy.vote.data import NormStats
from vote_ctrl.policy.vote.model import AR_STEPS, ModelConfig, VoteModel, build_model
from vote_ctrl.policy.vote.policy import VotePolicy
from vote_ctrl.policy.vote.settings import NUM_BINS, HeadType
from vote_ctrl.policy.vote.tokenizer import Tokenizer

CONFIG_NAMES: tuple[str, ...] = ("default", "openvla_shaped")
INSTRUCTION = "What action should the robot take to pick the cup?"  # the paper's timing prompt
OPENVLA_TEXT_VOCAB = 32000
# OpenVLA bridge_orig statistics (docs/vote-method.md, 'Action normalization'); timing does
# not depend on them
_BRIDGE_Q01 = [-0.028727, -0.041703, -0.026094, -0.080921, -0.092887, -0.207183, 0.0]
_BRIDGE_Q99 = [0.028310, 0.040855, 0.040162, 0.081920, 0.077929, 0.203826, 1.0]
PAPER_SPEEDUP = {"vote_chunk8": 24.4, "vote_chunk16": 48.8}  # A6000, vs OpenVLA


def _tokenizer() -> Tokenizer:
    return Tokenizer.from_texts(
        [
            INSTRUCTION,
            "pick up the red cube",
            "put the spoon on the towel",
            "put the carrot on the plate",
            "stack the blocks",
        ]
    )


def bench_stats(proprio_dim: int) -> NormStats:
    """bridge_orig bounds; proprio standardized with mean 0 / std 1."""
    q01, q99 = np.array(_BRIDGE_Q01), np.array(_BRIDGE_Q99)
    return NormStats(
        q01=q01,
        q99=q99,
        mean=(q01 + q99) / 2,
        std=(q99 - q01) / 4,
        min=q01,
        max=q99,
        mask=np.array([True] * 6 + [False]),
        proprio_mean=np.zeros(proprio_dim),
        proprio_std=np.ones(proprio_dim),
    )


def bench_model_config(
    name: str, *, head: HeadType, chunk_size: int, overrides: dict[str, Any] | None = None
) -> ModelConfig:
    """The architecture of configuration ``name`` with the given head.

    ``overrides``: ModelConfig fields to change (e.g. tiny sizes for a smoke test).
    """
    if name not in CONFIG_NAMES:
        raise ValueError(f"unknown bench configuration {name!r}; choose from {CONFIG_NAMES}")
    text = _tokenizer().size if name == "default" else OPENVLA_TEXT_VOCAB
    fields: dict[str, Any] = {"vocab_size": text + NUM_BINS, **(overrides or {})}
    return ModelConfig(head=head, chunk_size=chunk_size, **fields)


def _variants(chunks: Sequence[int]) -> list[tuple[str, HeadType, int]]:
    return [(f"vote_chunk{n}", "bottleneck", n) for n in chunks] + [("autoregressive", "ar", 1)]


def build_variants(
    name: str, chunks: Sequence[int], overrides: dict[str, Any] | None, seed: int = 0
) -> dict[str, VoteModel]:
    """One model per variant, all with the backbone weights of the first one."""
    models: dict[str, VoteModel] = {}
    backbone: dict[str, torch.Tensor] | None = None
    for key, head, n in _variants(chunks):
        m = build_model(
            bench_model_config(name, head=head, chunk_size=n, overrides=overrides), seed=seed
        )
        if backbone is None:
            backbone = {k: v for k, v in m.state_dict().items() if not k.startswith("head.")}
        else:
            missing, unexpected = m.load_state_dict(backbone, strict=False)
            assert not unexpected and all(k.startswith("head.") for k in missing)
        models[key] = m.eval()
    return models


def _observation(cfg: ModelConfig, seed: int) -> Observation:
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    return Observation(
        step=0,
        t_obs_s=0.0,
        instruction=INSTRUCTION,
        images={MAIN_CAMERA: rng.integers(0, 256, (s, s, 3), dtype=np.uint8)},
        proprio=rng.standard_normal(cfg.proprio_dim) * 0.3,
    )


def _time_calls(fn: Callable[[], object], warmup: int, calls: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(calls):
        t = time.perf_counter_ns()
        fn()
        out.append((time.perf_counter_ns() - t) * 1e-6)
    return out


def _latency(samples_ms: list[float], actions_per_call: int, forward_passes: int) -> dict[str, Any]:
    mean = statistics.fmean(samples_ms)
    return {
        "latency_p50_ms": round(float(np.percentile(samples_ms, 50)), 3),
        "latency_p99_ms": round(float(np.percentile(samples_ms, 99)), 3),
        "latency_mean_ms": round(mean, 3),
        "actions_per_call": actions_per_call,
        "forward_passes": forward_passes,
        "actions_per_s": round(actions_per_call / (mean * 1e-3), 2),
        "calls": len(samples_ms),
    }


def _breakdown(
    models: dict[str, VoteModel], obs: Observation, policy: VotePolicy, warmup: int, calls: int
) -> dict[str, float]:
    """Median ms of the parts: encoder, VOTE forward, AR prefill, one AR decode step, the
    output layer alone on one position."""
    ar = models["autoregressive"]
    vote = models[next(k for k in models if k.startswith("vote"))]
    image, proprio = policy._inputs(obs)
    ids = policy._prompt(obs.instruction)
    med = statistics.median
    with torch.inference_mode():
        x = ar.embed(image, proprio, ids)
        s = x.shape[1]
        cache = ar.decoder.new_cache(1, s + AR_STEPS - 1)

        def prefill() -> None:
            cache.length = 0
            h = ar.decoder(ar.embed(image, proprio, ids), cache)
            ar._bin_argmax(ar.lm_head(h[:, -1]))

        prefill()
        tok = torch.tensor([[ar.cfg.action_token_start + 128]])

        def decode_step() -> None:
            cache.length = s
            h = ar.decoder(ar.tok_emb(tok), cache)
            ar._bin_argmax(ar.lm_head(h[:, -1]))

        hid = torch.zeros(1, ar.cfg.hidden_size)
        parts = {
            "encoder_ms": med(_time_calls(lambda: vote.encoder(image), warmup, calls)),
            "vote_forward_ms": med(
                _time_calls(lambda: vote.predict_chunk(image, proprio, ids), warmup, calls)
            ),
            "ar_prefill_ms": med(_time_calls(prefill, warmup, calls)),
            "ar_decode_step_ms": med(_time_calls(decode_step, warmup, calls)),
            "lm_head_one_position_ms": med(_time_calls(lambda: ar.lm_head(hid), warmup, calls)),
        }
    parts = {k: round(v, 4) for k, v in parts.items()}
    parts["prompt_tokens"] = s
    return parts


def _train_cost(
    name: str,
    chunks: Sequence[int],
    overrides: dict[str, Any] | None,
    batch: int,
    steps: int,
    seed: int,
) -> dict[str, Any]:
    """Mean training-step time (forward + backward + AdamW) at ``batch`` for VOTE and AR."""
    tok = _tokenizer()
    prompt = tok.encode_prompt(INSTRUCTION)
    out: dict[str, Any] = {"batch": batch, "steps_timed": steps}
    n = chunks[0]
    runs: list[tuple[str, HeadType, int]] = [("vote", "bottleneck", n), ("autoregressive", "ar", 1)]
    for key, head, chunk in runs:
        cfg = bench_model_config(name, head=head, chunk_size=chunk, overrides=overrides)
        model = build_model(cfg, seed=seed).train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        g = torch.Generator().manual_seed(seed)
        images = torch.randint(
            0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=g
        )
        proprio = torch.randn(batch, cfg.proprio_dim, generator=g)
        ids = torch.tensor([prompt] * batch)
        act_index = torch.full((batch,), len(prompt) - 1)
        actions = torch.rand(batch, chunk, 7, generator=g) * 2 - 1
        actions[..., 6] = (actions[..., 6] > 0).float()

        def step(
            model: VoteModel = model,
            opt: torch.optim.Optimizer = opt,
            ids: torch.Tensor = ids,
            actions: torch.Tensor = actions,
            images: torch.Tensor = images,
            proprio: torch.Tensor = proprio,
            act_index: torch.Tensor = act_index,
        ) -> None:
            terms = model.losses(images, proprio, ids, act_index, actions)
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()

        ms = statistics.fmean(_time_calls(step, 1, steps))
        tokens = cfg.prefix_len + len(prompt) + (AR_STEPS - 1 if head == "ar" else 0)
        out[key] = {
            "chunk": chunk,
            "tokens_per_sample": tokens,
            "step_ms": round(ms, 2),
            "samples_per_s": round(batch / (ms * 1e-3), 1),
            "actions_supervised_per_sample": chunk,
        }
    out["step_time_ratio_ar_over_vote"] = round(
        out["autoregressive"]["step_ms"] / out["vote"]["step_ms"], 3
    )
    return out


def _maxrss_mb() -> float:
    """Peak resident set of this process, MiB.

    Linux: ``VmHWM`` of ``/proc/self/status`` (the high-water mark of this address space).
    ``ru_maxrss`` is the fallback elsewhere; on Linux it is unusable in a child because it
    carries the parent's peak across fork + exec.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _child_memory(spec: dict[str, Any]) -> dict[str, float]:
    """Runs in the subprocess: peak RSS of building one variant and calling it."""
    torch.set_num_threads(int(spec["threads"]))
    torch.zeros(8) @ torch.zeros(8)  # touch torch's kernels before the baseline
    before = _maxrss_mb()
    cfg = bench_model_config(
        spec["config"], head=spec["head"], chunk_size=spec["chunk"], overrides=spec["overrides"]
    )
    model = build_model(cfg, seed=spec["seed"])
    policy = VotePolicy.from_model(model, _tokenizer(), bench_stats(cfg.proprio_dim))
    obs = _observation(cfg, spec["seed"])
    _time_calls(lambda: policy.predict(obs), spec["warmup"], spec["calls"])
    peak = _maxrss_mb()
    return {
        "rss_before_mb": round(before, 1),
        "rss_peak_mb": round(peak, 1),
        "delta_mb": round(peak - before, 1),
    }


def _memory(
    name: str,
    chunks: Sequence[int],
    overrides: dict[str, Any] | None,
    threads: int,
    warmup: int,
    calls: int,
    seed: int,
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, head, n in _variants(chunks):
        spec = {
            "config": name,
            "head": head,
            "chunk": n,
            "overrides": overrides,
            "threads": threads,
            "warmup": warmup,
            "calls": calls,
            "seed": seed,
        }
        proc = subprocess.run(
            [sys.executable, "-m", "vote_ctrl.bench.policy", "--child", json.dumps(spec)],
            capture_output=True,
            text=True,
            timeout=600,
            check=False,
        )
        if proc.returncode != 0:
            raise RuntimeError(f"memory child for {name}/{key} failed: {proc.stderr[-2000:]}")
        out[key] = json.loads(proc.stdout.strip().splitlines()[-1])
    return out


def _note(r: dict[str, Any], chunks: Sequence[int]) -> str:
    b = r["breakdown_ms"]
    p, d, v = b["ar_prefill_ms"], b["ar_decode_step_ms"], b["vote_forward_ms"]
    lm = b["lm_head_one_position_ms"]
    parts = [
        f"AR = prefill {p:.2f} ms + 6 x decode step {d:.2f} ms (output layer alone "
        f"{lm:.2f} ms/position, {100 * lm / d:.0f}% of a step) = {p + 6 * d:.2f} ms per action; "
        f"VOTE = one forward {v:.2f} ms per chunk (encoder {b['encoder_ms']:.2f} ms).",
        f"speed-up ~ N (p + 6d) / v = N x {(p + 6 * d) / v:.2f}; with v ~ p that is "
        f"N (1 + 6 d/p), d/p = {d / p:.2f}.",
    ]
    for n in chunks:
        parts.append(
            f"chunk {n}: measured {r[f'speedup_chunk{n}']:.1f}x, predicted "
            f"{n * (p + 6 * d) / v:.1f}x, ceiling 7N = {7 * n}."
        )
    dom = "the output layer" if lm > 0.5 * d else "the per-layer decoder work and call overhead"
    parts.append(
        f"A decode step is dominated by {dom}; the ceiling 7N would need a decode step "
        "to cost a whole prefill, which a KV cache avoids."
    )
    return " ".join(parts)


def run_policy_bench(
    *,
    configs: Sequence[str] = CONFIG_NAMES,
    timed_calls: int = 100,
    warmup: int = 5,
    chunks: Sequence[int] = (8, 16),
    num_threads: int = 1,
    train_batch: int = 16,
    train_steps: int = 10,
    memory: bool = True,
    overrides: dict[str, Any] | None = None,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-ready figures (see the module docstring).

    Args:
        configs: which of ``default`` / ``openvla_shaped`` to measure.
        timed_calls / warmup: calls per variant (paper: 100 / 5).
        chunks: VOTE chunk sizes (bottleneck head).
        num_threads: torch intra-op threads (1 = ``VotePolicy``'s default).
        train_batch / train_steps: the training-cost measurement (0 steps = skip).
        memory: measure peak RSS in one subprocess per variant (slow: imports torch each).
        overrides: ModelConfig fields applied to every configuration (tiny smoke tests).
        progress: called with a short message before each stage.
    """
    if timed_calls < 1 or warmup < 0:
        raise ValueError("timed_calls must be >= 1 and warmup >= 0")
    chunks = tuple(int(n) for n in chunks)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    tell = progress or (lambda _m: None)
    result: dict[str, Any] = {
        "method": {
            "batch": 1,
            "warmup_calls": warmup,
            "timed_calls": timed_calls,
            "torch_threads": num_threads,
            "instruction": INSTRUCTION,
            "actions_per_s": "actions per call / mean latency (paper's method)",
            "timed_path": "VotePolicy.predict(obs) with obs prepared once",
            "device": "cpu",
            "torch": torch.__version__,
        },
        "paper_reference_speedup": PAPER_SPEEDUP,
    }
    try:
        for name in configs:
            tell(f"{name}: building models")
            models = build_variants(name, chunks, overrides, seed)
            any_cfg = next(iter(models.values())).cfg
            obs = _observation(any_cfg, seed)
            tok, stats = _tokenizer(), bench_stats(any_cfg.proprio_dim)
            r: dict[str, Any] = {
                "model": {
                    "hidden_size": any_cfg.hidden_size,
                    "num_layers": any_cfg.num_layers,
                    "num_heads": any_cfg.num_heads,
                    "vocab_size": any_cfg.vocab_size,
                    "image_size": any_cfg.image_size,
                    "visual_tokens": any_cfg.num_visual_tokens,
                    "params": {
                        k: sum(p.numel() for p in m.parameters()) for k, m in models.items()
                    },
                }
            }
            policies = {k: VotePolicy.from_model(m, tok, stats) for k, m in models.items()}
            for key, pol in policies.items():
                tell(f"{name}: timing {key}")
                calls0 = pol.model.decoder.forward_calls
                samples = _time_calls(functools.partial(pol.predict, obs), warmup, timed_calls)
                passes = (pol.model.decoder.forward_calls - calls0) // (warmup + timed_calls)
                r[key] = _latency(samples, pol.chunk_size, passes)
            ar_aps = r["autoregressive"]["actions_per_s"]
            for n in chunks:
                r[f"speedup_chunk{n}"] = round(r[f"vote_chunk{n}"]["actions_per_s"] / ar_aps, 2)
                r[f"ceiling_chunk{n}"] = AR_STEPS * n
            tell(f"{name}: breakdown")
            r["breakdown_ms"] = _breakdown(
                models, obs, policies["autoregressive"], warmup, timed_calls
            )
            r["note"] = _note(r, chunks)
            if memory:
                tell(f"{name}: peak memory (one subprocess per variant)")
                r["peak_mem_mb"] = _memory(
                    name, chunks, overrides, num_threads, warmup, timed_calls, seed
                )
            else:
                r["peak_mem_mb"] = None
            if train_steps > 0:
                tell(f"{name}: training cost")
                r["train"] = _train_cost(name, chunks, overrides, train_batch, train_steps, seed)
            else:
                r["train"] = None
            result[name] = r
    finally:
        torch.set_num_threads(old_threads)
    return result


def format_table(res: dict[str, Any]) -> str:
    """Human-readable summary of :func:`run_policy_bench`."""
    m = res["method"]
    lines = [
        f"policy benchmark: batch 1, {m['warmup_calls']} warm-up + {m['timed_calls']} "
        f"timed calls, {m['torch_threads']} torch thread(s), {m['device']}"
    ]
    for name in CONFIG_NAMES:
        if name not in res:
            continue
        r = res[name]
        mod = r["model"]
        lines.append("")
        lines.append(
            f"[{name}] H={mod['hidden_size']} layers={mod['num_layers']} "
            f"vocab={mod['vocab_size']} image={mod['image_size']}px "
            f"({mod['visual_tokens']} visual tokens)"
        )
        lines.append(
            f"{'variant':<16} {'params':>10} {'fwd/call':>8} {'p50 ms':>9} "
            f"{'p99 ms':>9} {'actions/s':>10} {'speed-up':>9} {'peak MB':>8}"
        )
        for key in [k for k in r if k.startswith("vote_chunk")] + ["autoregressive"]:
            v = r[key]
            n = key.removeprefix("vote_chunk")
            sp = f"{r[f'speedup_chunk{n}']:.1f}x" if key != "autoregressive" else "1.0x"
            mem = r["peak_mem_mb"][key]["rss_peak_mb"] if r["peak_mem_mb"] else float("nan")
            lines.append(
                f"{key:<16} {mod['params'][key]:>10,} {v['forward_passes']:>8} "
                f"{v['latency_p50_ms']:>9.2f} {v['latency_p99_ms']:>9.2f} "
                f"{v['actions_per_s']:>10.1f} {sp:>9} {mem:>8.0f}"
            )
        b = r["breakdown_ms"]
        lines.append(
            f"breakdown: encoder {b['encoder_ms']:.2f} ms, VOTE forward "
            f"{b['vote_forward_ms']:.2f} ms, AR prefill {b['ar_prefill_ms']:.2f} ms, "
            f"AR decode step {b['ar_decode_step_ms']:.2f} ms (output layer "
            f"{b['lm_head_one_position_ms']:.2f} ms)"
        )
        if r["train"]:
            t = r["train"]
            lines.append(
                f"train (batch {t['batch']}): VOTE {t['vote']['tokens_per_sample']} "
                f"tok/sample {t['vote']['step_ms']:.0f} ms/step "
                f"({t['vote']['samples_per_s']:.0f} samples/s); AR "
                f"{t['autoregressive']['tokens_per_sample']} tok/sample "
                f"{t['autoregressive']['step_ms']:.0f} ms/step "
                f"({t['autoregressive']['samples_per_s']:.0f} samples/s)"
            )
        lines.append("note: " + r["note"])
    return "\n".join(lines)


def _main(argv: Sequence[str] | None = None) -> int:
    """``python -m vote_ctrl.bench.policy`` (the CLI is ``vote-ctrl bench policy``)."""
    ap = argparse.ArgumentParser(prog="python -m vote_ctrl.bench.policy")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--configs", default=",".join(CONFIG_NAMES))
    ap.add_argument("--calls", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(_child_memory(json.loads(args.child))))
        return 0
    res = run_policy_bench(
        configs=args.configs.split(","),
        timed_calls=args.calls,
        warmup=args.warmup,
        num_threads=args.threads,
        memory=not args.no_memory,
        progress=lambda msg: print(msg, file=sys.stderr),
    )
    print(format_table(res), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(_main())
