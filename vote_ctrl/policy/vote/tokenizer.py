"""A small, self-contained word-level tokenizer for task instructions.

The vocabulary is built from the instructions of a demonstration dataset (a handful of
templates in simulation), so it is small and travels inside the checkpoint's ``config.json``
as a plain list of strings; no external tokenizer files, no downloads.

Id layout of the *model* vocabulary (``ModelConfig.vocab_size`` entries):

```
0 <pad>   1 <bos>   2 <unk>   3 <ACT>   4 .. n_text-1  words (sorted)
[n_text .. vocab_size - num_action_bins)   unused text ids (only to pad the vocabulary to a
                                           LLaMA-sized 32,000 for timing, see bench/policy.py)
[vocab_size - num_action_bins .. vocab_size)   the 256 action-bin tokens of the
                                           autoregressive baseline (the OpenVLA way: the LAST
                                           256 ids of the vocabulary)
```

Text is lower-cased and split into runs of letters/digits and single punctuation marks:
``"Pick up the red cube."`` -> ``<bos> pick up the red cube .``. The prompt the model sees is
``<bos> words... <ACT>`` (``encode_prompt``); the ``<ACT>`` token is the last prompt token.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

PAD, BOS, UNK, ACT = "<pad>", "<bos>", "<unk>", "<ACT>"
SPECIAL_TOKENS: tuple[str, ...] = (PAD, BOS, UNK, ACT)
PAD_ID, BOS_ID, UNK_ID, ACT_ID = 0, 1, 2, 3

_WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")


def split_words(text: str) -> list[str]:
    """Lower-case ``text`` and split it into words and single punctuation marks."""
    return _WORD.findall(text.lower())


@dataclass(frozen=True)
class Tokenizer:
    """Word-level tokenizer; ``vocab`` is the id -> token list (specials first).

    Attributes:
        vocab: every text token, index = id; ``vocab[:4]`` are ``<pad> <bos> <unk> <ACT>``.
        max_len: the longest prompt in tokens, ``<bos>`` and ``<ACT>`` included; longer
            instructions are truncated (their last words dropped, ``<ACT>`` kept) so a novel
            long instruction at run time cannot crash the control loop.
    """

    vocab: tuple[str, ...]
    max_len: int = 32
    _ids: dict[str, int] = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self) -> None:
        if tuple(self.vocab[: len(SPECIAL_TOKENS)]) != SPECIAL_TOKENS:
            raise ValueError(f"tokenizer vocabulary must start with {SPECIAL_TOKENS}")
        if len(set(self.vocab)) != len(self.vocab):
            raise ValueError("tokenizer vocabulary has duplicate entries")
        if self.max_len < 3:
            raise ValueError(f"max_len must be >= 3 (<bos>, a word, <ACT>), got {self.max_len}")
        self._ids.update((t, i) for i, t in enumerate(self.vocab))

    @classmethod
    def from_texts(cls, texts: Iterable[str], *, max_len: int = 32) -> Tokenizer:
        """Build the vocabulary from every word of ``texts`` (sorted, so it is reproducible)."""
        words = sorted({w for t in texts for w in split_words(t)} - set(SPECIAL_TOKENS))
        return cls(vocab=(*SPECIAL_TOKENS, *words), max_len=max_len)

    @property
    def size(self) -> int:
        """Number of text tokens (specials included)."""
        return len(self.vocab)

    def encode(self, text: str) -> list[int]:
        """Word ids of ``text`` (no specials); unknown words map to ``<unk>``."""
        return [self._ids.get(w, UNK_ID) for w in split_words(text)]

    def encode_prompt(self, text: str) -> list[int]:
        """The model prompt ``<bos> words... <ACT>``, at most ``max_len`` ids."""
        words = self.encode(text)[: self.max_len - 2]
        return [BOS_ID, *words, ACT_ID]

    def decode(self, ids: Sequence[int]) -> str:
        """Tokens of ``ids`` joined by spaces (ids outside the text vocabulary shown as <id>)."""
        return " ".join(self.vocab[i] if 0 <= i < self.size else f"<{i}>" for i in ids)

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form stored in the checkpoint's ``config.json``."""
        return {"type": "word", "vocab": list(self.vocab), "max_len": self.max_len}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> Tokenizer:
        """Inverse of :meth:`to_dict` (raises ``ValueError``/``KeyError`` on a bad entry)."""
        if d.get("type") != "word":
            raise ValueError(f"unknown tokenizer type {d.get('type')!r} (expected 'word')")
        vocab = d["vocab"]
        if not isinstance(vocab, list) or not all(isinstance(t, str) for t in vocab):
            raise ValueError("tokenizer vocab must be a list of strings")
        max_len = d["max_len"]
        if not isinstance(max_len, int):
            raise ValueError("tokenizer max_len must be an integer")
        return cls(vocab=tuple(vocab), max_len=max_len)
