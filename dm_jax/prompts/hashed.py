"""`hashed-words`: a frozen, deterministic text encoder with no learned semantics (tests and
a fallback when no real text encoder is installed).

Each lower-cased word maps to a fixed pseudo-random unit vector seeded by a CRC32 of the
word, plus a sin-cos position code. It distinguishes every task text and shares vectors
between texts that share words ("open the drawer" / "close the drawer").
"""

from __future__ import annotations

import re
import zlib

import numpy as np

CODE_VERSION = 1


def _word_vector(word: str, dim: int) -> np.ndarray:
    v = np.random.default_rng(zlib.crc32(word.encode("utf-8"))).standard_normal(dim)
    return (v / np.linalg.norm(v)).astype(np.float32)


def _position_code(pos: int, dim: int) -> np.ndarray:
    freqs = 1.0 / 10000 ** (np.arange(dim // 2) / max(dim // 2, 1))
    code = np.concatenate([np.sin(pos * freqs), np.cos(pos * freqs)])
    return np.pad(code, (0, dim - code.size)).astype(np.float32) * 0.1


def tokenize_words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def encode_one(text: str, dim: int, max_len: int = 32) -> np.ndarray:
    """One text -> its token features [L, dim] (L >= 1)."""
    words = tokenize_words(text)[:max_len] or ["<empty>"]
    return np.stack([_word_vector(w, dim) + _position_code(j, dim) for j, w in enumerate(words)])
