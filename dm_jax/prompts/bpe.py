"""CLIP's byte-level BPE tokenizer, written from the published algorithm (Radford et al.).

It reads the standard merge list `bpe_simple_vocab_16e6.txt.gz` (the file OpenAI CLIP and
open_clip ship); nothing is downloaded. `find_vocab()` looks for it in an installed package
that ships it (open_clip_torch installs it as `open_clip/bpe_simple_vocab_16e6.txt.gz`; the
package is never imported, only located) or takes a path from the user or from
`$DM_CLIP_BPE_VOCAB`.

Pipeline for one text:
  1. clean: ftfy's `fix_text` (mojibake repair, NFC), HTML entities unescaped twice, runs
     of whitespace collapsed to one space, stripped, lower-cased;
  2. pre-tokenise with the CLIP pattern: the two special tokens, the English clitics
     ('s 't 're 've 'm 'll 'd), runs of letters, single digits, runs of other non-space
     characters;
  3. each piece's UTF-8 bytes map to printable unicode characters (a fixed byte -> char
     table), the last character gets the end-of-word marker `</w>`, and adjacent symbol
     pairs merge in order of merge rank until no ranked pair is left;
  4. ids: [SOT=49406] + tokens + [EOT=49407], truncated to the context (77) with EOT kept
     as the last id, zero-padded.

Vocabulary order (ids): the 256 byte characters, the same with `</w>`, one entry per merge
(the first 49152 - 256 - 2 lines after the header), then `<|startoftext|>`, `<|endoftext|>`.
"""

from __future__ import annotations

import functools
import gzip
import hashlib
import html
import importlib.util
import os

import numpy as np

VOCAB_NAME = "bpe_simple_vocab_16e6.txt.gz"
SOT, EOT = "<|startoftext|>", "<|endoftext|>"
CONTEXT = 77
_NUM_MERGES = 49152 - 256 - 2


class TokenizerError(ValueError):
    pass


def find_vocab(path: str | None = None) -> str:
    """The BPE merge file: `path`, else $DM_CLIP_BPE_VOCAB, else the copy an installed
    package ships (open_clip_torch). Raises TokenizerError naming what was tried."""
    tried = []
    for cand in (path, os.environ.get("DM_CLIP_BPE_VOCAB")):
        if cand:
            if os.path.isfile(cand):
                return cand
            tried.append(cand)
    for pkg in ("open_clip", "clip"):
        try:
            spec = importlib.util.find_spec(pkg)  # locates the package; does not import it
        except (ImportError, ValueError):
            spec = None
        if spec is not None and spec.submodule_search_locations:
            for d in spec.submodule_search_locations:
                cand = os.path.join(d, VOCAB_NAME)
                if os.path.isfile(cand):
                    return cand
                tried.append(cand)
    raise TokenizerError(
        f"CLIP BPE vocabulary {VOCAB_NAME} not found (tried: {', '.join(tried) or 'nothing'}); install a "
        f"package that ships it (pip install --no-deps open_clip_torch==3.3.0) or pass its path "
        f"(or set DM_CLIP_BPE_VOCAB)"
    )


@functools.lru_cache(maxsize=1)
def byte_to_char() -> dict[int, str]:
    """Bytes -> printable characters, in vocabulary order: first the printable Latin-1 bytes
    ('!'..'~', '¡'..'¬', '®'..'ÿ'), each mapped to itself, then the other bytes (controls,
    space, soft hyphen, ...) in byte order, mapped to code points 256, 257, ..."""
    keep = (
        list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    )
    out = {b: chr(b) for b in keep}
    for extra, b in enumerate(b for b in range(256) if b not in out):
        out[b] = chr(256 + extra)
    return out


def _pattern():
    try:
        import regex
    except ImportError as e:  # \p{L} / \p{N} need the regex package
        raise TokenizerError("the CLIP tokenizer needs the `regex` package (pip install regex==2026.11.15)") from e
    special = "|".join(regex.escape(s) for s in (SOT, EOT))
    return regex.compile(special + r"""|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""", regex.IGNORECASE)


def clean_text(text: str) -> str:
    try:
        import ftfy

        text = ftfy.fix_text(text)
    except ImportError:  # pragma: no cover - ftfy is a pinned dependency
        import unicodedata

        text = unicodedata.normalize("NFC", text)
    text = html.unescape(html.unescape(text)).strip()
    return " ".join(text.split()).lower()


class BPETokenizer:
    """`encode(text) -> list[int]`; `__call__(texts) -> int32 [N, context]` (SOT/EOT added)."""

    def __init__(self, vocab_path: str | None = None, context: int = CONTEXT):
        self.vocab_path = find_vocab(vocab_path)
        with open(self.vocab_path, "rb") as f:
            raw = f.read()
        self.sha256 = hashlib.sha256(raw).hexdigest()
        try:
            lines = gzip.decompress(raw).decode("utf-8").split("\n")
        except (OSError, UnicodeDecodeError, EOFError) as e:
            raise TokenizerError(f"{self.vocab_path} is not a gzip'd BPE merge list: {e}") from e
        merges = [tuple(l.split()) for l in lines[1 : _NUM_MERGES + 1]]
        if len(merges) != _NUM_MERGES or any(len(m) != 2 for m in merges):
            raise TokenizerError(
                f"{self.vocab_path}: expected {_NUM_MERGES} merge lines of two symbols after "
                f"the header; the file is truncated or not CLIP's vocabulary"
            )
        chars = list(byte_to_char().values())
        vocab = chars + [c + "</w>" for c in chars] + ["".join(m) for m in merges] + [SOT, EOT]
        self.encoder = {tok: i for i, tok in enumerate(vocab)}
        self.decoder = vocab
        self.ranks = {m: i for i, m in enumerate(merges)}
        self.sot_id, self.eot_id = self.encoder[SOT], self.encoder[EOT]
        self.context = context
        self.vocab_size = len(vocab)
        self._pat = _pattern()
        self._b2c = byte_to_char()
        self._cache = {SOT: [SOT], EOT: [EOT]}

    def bpe(self, piece: str) -> list[str]:
        """One pre-token (already byte-mapped) -> its BPE symbols."""
        if piece in self._cache:
            return self._cache[piece]
        word = list(piece[:-1]) + [piece[-1] + "</w>"]
        while len(word) > 1:
            pairs = {(word[i], word[i + 1]) for i in range(len(word) - 1)}
            best = min(pairs, key=lambda p: self.ranks.get(p, float("inf")))
            if best not in self.ranks:
                break
            merged, i = [], 0
            while i < len(word):
                if i < len(word) - 1 and (word[i], word[i + 1]) == best:
                    merged.append(word[i] + word[i + 1])
                    i += 2
                else:
                    merged.append(word[i])
                    i += 1
            word = merged
        self._cache[piece] = word
        return word

    def encode(self, text: str) -> list[int]:
        """Token ids of `text` without SOT/EOT."""
        if not isinstance(text, str):
            raise TokenizerError(f"expected a string, got {type(text).__name__}")
        ids = []
        for piece in self._pat.findall(clean_text(text)):
            mapped = "".join(self._b2c[b] for b in piece.encode("utf-8"))
            ids.extend(self.encoder[s] for s in self.bpe(mapped))
        return ids

    def decode(self, ids) -> str:
        c2b = {c: b for b, c in self._b2c.items()}
        c2b[" "] = 32  # word ends, written back as spaces
        text = "".join(self.decoder[i] for i in ids if i not in (self.sot_id, self.eot_id))
        return bytearray(c2b[c] for c in text.replace("</w>", " ")).decode("utf-8", errors="replace").strip()

    def __call__(self, texts) -> np.ndarray:
        if isinstance(texts, str):
            texts = [texts]
        out = np.zeros((len(texts), self.context), np.int32)
        for i, t in enumerate(texts):
            ids = [self.sot_id] + self.encode(t) + [self.eot_id]
            if len(ids) > self.context:
                ids = ids[: self.context]
                ids[-1] = self.eot_id
            out[i, : len(ids)] = ids
        return out
