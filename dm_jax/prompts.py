"""Text prompt features for Phase II (spec 3): a frozen table, one row per task text.

The prompt encoder is frozen, so every distinct task text is encoded once into a feature
sequence [L, prompt_dim] with a mask, and training/acting look rows up by `prompt_id`.

`hashed-words` is the built-in offline encoder: each lower-cased word maps to a fixed
pseudo-random unit vector seeded by a CRC32 of the word, plus a sin-cos position code. It
is frozen and deterministic, distinguishes every task text, and shares vectors between
texts that share words ("open the drawer" / "close the drawer"); it carries no learned
semantics. (Goal images are encoded by the model's own frozen image encoder instead: see
`objectives.prompt_inputs`.)
"""

from __future__ import annotations

import re
import zlib

import numpy as np

TEXT_ENCODERS = ("hashed-words",)


def _word_vector(word: str, dim: int) -> np.ndarray:
    v = np.random.default_rng(zlib.crc32(word.encode("utf-8"))).standard_normal(dim)
    return (v / np.linalg.norm(v)).astype(np.float32)


def _position_code(pos: int, dim: int) -> np.ndarray:
    freqs = 1.0 / 10000 ** (np.arange(dim // 2) / max(dim // 2, 1))
    code = np.concatenate([np.sin(pos * freqs), np.cos(pos * freqs)])
    return np.pad(code, (0, dim - code.size)).astype(np.float32) * 0.1


def tokenize_words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def encode_texts(texts, dim: int, *, encoder: str = "hashed-words", max_len: int = 32):
    """texts -> (features float32 [N, L, dim], mask bool [N, L]); L = the longest text."""
    if encoder not in TEXT_ENCODERS:
        raise ValueError(f"unknown text encoder {encoder!r}; valid: {', '.join(TEXT_ENCODERS)}")
    words = [tokenize_words(t)[:max_len] or ["<empty>"] for t in texts]
    length = max([len(w) for w in words] + [1])
    feats = np.zeros((len(texts), length, dim), np.float32)
    mask = np.zeros((len(texts), length), bool)
    for i, ws in enumerate(words):
        for j, w in enumerate(ws):
            feats[i, j] = _word_vector(w, dim) + _position_code(j, dim)
            mask[i, j] = True
    return feats, mask


class TextPromptTable:
    """Host-side lookup: prompt_id [B] -> (features [B, L, dim], mask [B, L]); id -1 = none."""

    def __init__(self, texts, dim: int, encoder: str = "hashed-words"):
        self.texts = list(texts)
        self.encoder = encoder
        self.dim = dim
        if self.texts:
            self.features, self.mask = encode_texts(self.texts, dim, encoder=encoder)
        else:
            self.features, self.mask = np.zeros((0, 1, dim), np.float32), np.zeros((0, 1), bool)

    def lookup(self, prompt_id: np.ndarray):
        prompt_id = np.asarray(prompt_id)
        if len(self.texts) == 0:
            return (np.zeros(prompt_id.shape + (1, self.dim), np.float32), np.zeros(prompt_id.shape + (1,), bool))
        safe = np.clip(prompt_id, 0, len(self.texts) - 1)
        has = (prompt_id >= 0)[..., None]
        return self.features[safe] * has[..., None], self.mask[safe] & has
