"""BERT's uncased WordPiece tokenizer, written from the published algorithm (Devlin et al.).

Reads a `vocab.txt` (one token a line; the line number is the id). For one text:
  1. clean: drop NUL, U+FFFD and control characters; every whitespace character -> a space;
  2. put spaces around CJK ideographs (each becomes its own word);
  3. split on whitespace; per word: lower-case, NFD-decompose and drop combining marks
     (accents), then split off every punctuation character (ASCII symbols count as
     punctuation, as in BERT) as its own word;
  4. WordPiece per word: greedy longest match from the left, continuation pieces carry the
     `##` prefix; a word with no full segmentation (or longer than 100 characters) is [UNK];
  5. ids: [CLS] + pieces + [SEP], truncated to `max_len` (keeping [SEP]).
"""

from __future__ import annotations

import hashlib
import os
import unicodedata

import numpy as np


class WordPieceError(ValueError):
    pass


def _is_whitespace(ch: str) -> bool:
    return ch in " \t\n\r" or unicodedata.category(ch) == "Zs"


def _is_control(ch: str) -> bool:
    if ch in "\t\n\r":
        return False
    return unicodedata.category(ch).startswith("C")


def _is_punctuation(ch: str) -> bool:
    cp = ord(ch)
    if 33 <= cp <= 47 or 58 <= cp <= 64 or 91 <= cp <= 96 or 123 <= cp <= 126:
        return True
    return unicodedata.category(ch).startswith("P")


_CJK = (
    (0x4E00, 0x9FFF),
    (0x3400, 0x4DBF),
    (0x20000, 0x2A6DF),
    (0x2A700, 0x2B73F),
    (0x2B740, 0x2B81F),
    (0x2B820, 0x2CEAF),
    (0xF900, 0xFAFF),
    (0x2F800, 0x2FA1F),
)


def _is_cjk(cp: int) -> bool:
    return any(lo <= cp <= hi for lo, hi in _CJK)


def basic_tokenize(text: str) -> list[str]:
    chars = []
    for ch in text:
        cp = ord(ch)
        if cp == 0 or cp == 0xFFFD or _is_control(ch):
            continue
        if _is_whitespace(ch):
            chars.append(" ")
        elif _is_cjk(cp):
            chars.extend((" ", ch, " "))
        else:
            chars.append(ch)
    words = []
    for word in "".join(chars).split():
        word = "".join(c for c in unicodedata.normalize("NFD", word.lower()) if unicodedata.category(c) != "Mn")
        cur = ""
        for ch in word:
            if _is_punctuation(ch):
                if cur:
                    words.append(cur)
                words.append(ch)
                cur = ""
            else:
                cur += ch
        if cur:
            words.append(cur)
    return words


class WordPieceTokenizer:
    def __init__(self, vocab_path: str, max_len: int = 256, max_word_chars: int = 100):
        if not os.path.isfile(vocab_path):
            raise WordPieceError(f"WordPiece vocabulary {vocab_path} does not exist")
        with open(vocab_path, "rb") as f:
            raw = f.read()
        self.sha256 = hashlib.sha256(raw).hexdigest()
        tokens = raw.decode("utf-8").split("\n")
        if tokens and tokens[-1] == "":
            tokens = tokens[:-1]
        self.vocab = {t.rstrip("\r"): i for i, t in enumerate(tokens)}
        for special in ("[CLS]", "[SEP]", "[UNK]", "[PAD]"):
            if special not in self.vocab:
                raise WordPieceError(f"{vocab_path} lacks the special token {special}: not a BERT vocabulary")
        self.cls_id, self.sep_id = self.vocab["[CLS]"], self.vocab["[SEP]"]
        self.unk_id, self.pad_id = self.vocab["[UNK]"], self.vocab["[PAD]"]
        self.max_len, self.max_word_chars = max_len, max_word_chars
        self.vocab_path = vocab_path

    def wordpiece(self, word: str) -> list[int]:
        if len(word) > self.max_word_chars:
            return [self.unk_id]
        out, start = [], 0
        while start < len(word):
            end = len(word)
            piece = None
            while end > start:
                sub = word[start:end] if start == 0 else "##" + word[start:end]
                if sub in self.vocab:
                    piece = self.vocab[sub]
                    break
                end -= 1
            if piece is None:
                return [self.unk_id]
            out.append(piece)
            start = end
        return out

    def encode(self, text: str) -> list[int]:
        """[CLS] + ids + [SEP], at most max_len ids."""
        if not isinstance(text, str):
            raise WordPieceError(f"expected a string, got {type(text).__name__}")
        ids = [i for w in basic_tokenize(text) for i in self.wordpiece(w)]
        return [self.cls_id] + ids[: self.max_len - 2] + [self.sep_id]

    def __call__(self, texts, pad_to_multiple: int = 1):
        """texts -> (ids int32 [N, L], mask bool [N, L]); L = the longest, rounded up."""
        enc = [self.encode(t) for t in texts]
        length = max([len(e) for e in enc] + [1])
        length = -(-length // pad_to_multiple) * pad_to_multiple
        ids = np.full((len(enc), length), self.pad_id, np.int32)
        mask = np.zeros((len(enc), length), bool)
        for i, e in enumerate(enc):
            ids[i, : len(e)] = e
            mask[i, : len(e)] = True
        return ids, mask
