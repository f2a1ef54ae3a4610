"""On-disk cache of frozen prompt-encoder outputs.

Layout: `<root>/<encoder-key>/<input-sha256>.npz`, one file per task text or goal image,
holding `tokens` [L, dim] float32, `pooled` [dim] float32 and, for checking, the encoder
key and input hash it was written for. The encoder key is `<name>-<16 hex>` of a SHA-256
over the encoder's identity (name, weights hash, tokenizer/vocabulary hash, code version,
settings), so changed weights or code land in another folder and never read stale
features. Files are written to a temporary file in the same folder and renamed
(`os.replace`), so a reader never sees half a file; a file that fails to load or check
is reported (a warning naming it) and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import warnings
from collections.abc import Callable, Sequence

import numpy as np

log = logging.getLogger(__name__)


class CacheWarning(UserWarning):
    pass


def encoder_key(identity: dict) -> str:
    blob = json.dumps(identity, sort_keys=True, separators=(",", ":"))
    name = str(identity.get("name", "encoder")).replace("/", "_")
    return f"{name}-{hashlib.sha256(blob.encode()).hexdigest()[:16]}"


def text_hash(text: str) -> str:
    return hashlib.sha256(b"text\0" + text.encode("utf-8")).hexdigest()


def image_hash(image: np.ndarray) -> str:
    image = np.ascontiguousarray(image)
    head = f"image\0{image.dtype.str}\0{image.shape}\0".encode()
    return hashlib.sha256(head + image.tobytes()).hexdigest()


class PromptCache:
    """`get_or_compute(key, hashes, items, compute)`: cached entries by input hash; the
    misses go to `compute(items) -> list[dict(tokens, pooled)]` in one call."""

    def __init__(self, root: str | None):
        self.root = root
        self.hits = self.misses = 0
        self._mem: dict[tuple[str, str], dict] = {}
        self._writable = True

    def path(self, key: str, h: str) -> str:
        return os.path.join(self.root, key, f"{h}.npz")

    def _load(self, key: str, h: str) -> dict | None:
        if self.root is None:
            return None
        p = self.path(key, h)
        if not os.path.exists(p):
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                entry = {"tokens": np.array(z["tokens"]), "pooled": np.array(z["pooled"])}
                stored_key, stored_hash = str(z["encoder_key"]), str(z["input_sha256"])
            problems = []
            if stored_key != key or stored_hash != h:
                problems.append(f"written for {stored_key}/{stored_hash[:12]}…")
            t, pl = entry["tokens"], entry["pooled"]
            if t.dtype != np.float32 or t.ndim != 2 or t.shape[0] < 1 or pl.dtype != np.float32 or pl.ndim != 1:
                problems.append(f"bad arrays (tokens {t.dtype}{list(t.shape)}, pooled {pl.dtype}{list(pl.shape)})")
            elif not (np.isfinite(t).all() and np.isfinite(pl).all()):
                problems.append("non-finite values")
            if problems:
                raise ValueError("; ".join(problems))
            return entry
        except Exception as e:  # zip/npz errors come in many kinds
            msg = f"prompt cache file {p} is corrupt ({type(e).__name__}: {e}); recomputing it"
            log.warning(msg)
            warnings.warn(msg, CacheWarning, stacklevel=3)
            return None

    def _store(self, key: str, h: str, entry: dict) -> None:
        if self.root is None or not self._writable:
            return
        folder = os.path.join(self.root, key)
        try:
            os.makedirs(folder, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{h[:16]}.", suffix=".tmp", dir=folder)
            try:
                with os.fdopen(fd, "wb") as f:
                    np.savez(
                        f,
                        tokens=np.asarray(entry["tokens"], np.float32),
                        pooled=np.asarray(entry["pooled"], np.float32),
                        encoder_key=np.array(key),
                        input_sha256=np.array(h),
                    )
                os.replace(tmp, self.path(key, h))
            except BaseException:
                if os.path.exists(tmp):
                    os.unlink(tmp)
                raise
        except OSError as e:
            self._writable = False
            msg = f"prompt cache {self.root} is not writable ({e}); features are kept in memory only"
            log.warning(msg)
            warnings.warn(msg, CacheWarning, stacklevel=3)

    def get_or_compute(self, key: str, hashes: Sequence[str], items: Sequence, compute: Callable) -> list[dict]:
        out: list[dict | None] = [None] * len(hashes)
        todo: dict[str, list[int]] = {}
        for i, h in enumerate(hashes):
            entry = self._mem.get((key, h))
            if entry is None and h not in todo:
                entry = self._load(key, h)
                if entry is not None:
                    self._mem[(key, h)] = entry
            if entry is None:
                todo.setdefault(h, []).append(i)
            else:
                out[i] = entry
                self.hits += 1
        if todo:
            first = [idx[0] for idx in todo.values()]
            computed = compute([items[i] for i in first])
            if len(computed) != len(first):
                raise RuntimeError(f"prompt encoder returned {len(computed)} entries for {len(first)} inputs")
            for (h, idx), entry in zip(todo.items(), computed):
                entry = {
                    "tokens": np.asarray(entry["tokens"], np.float32),
                    "pooled": np.asarray(entry["pooled"], np.float32),
                }
                self._store(key, h, entry)
                self._mem[(key, h)] = entry
                self.misses += 1
                for i in idx:
                    out[i] = entry
        return out
