"""The VOTE policy: a small LLaMA-style VLA of our own with one ``<ACT>`` token per chunk.

Modules (one concept each):

- ``tokenizer``: word-level instruction vocabulary with ``<pad> <bos> <unk> <ACT>``;
- ``encoder``: camera image -> patch tokens;
- ``decoder``: LLaMA-style decoder (RMSNorm, rotary, SwiGLU, causal SDPA, KV cache);
- ``heads``: bottleneck and isotropic action heads and the 256-bin action discretization of
  the autoregressive baseline (docs/vote-method.md, 'Action heads', 'Autoregressive baseline');
- ``model``: ``ModelConfig`` and ``VoteModel``, which composes them (VOTE heads and the
  OpenVLA-style autoregressive baseline on the same backbone);
- ``data``: the on-disk demonstration format (writer, reader), normalization statistics and the
  torch dataset of action chunks;
- ``train``: the training loop (resumable, deterministic under a seed);
- ``checkpoint``: checkpoint directories (safetensors + JSON, hashed, validated on load);
- ``policy``: ``VotePolicy``, the ``Policy`` used by the planner.

Nothing here imports the simulator. Import the submodules directly (this file imports nothing,
so ``vote_ctrl.policy.vote.data`` can be used without loading the model code).
"""
