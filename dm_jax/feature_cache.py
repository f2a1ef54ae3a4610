"""An on-disk cache of the frozen image encoder's outputs, for Phase II (docs/design.md, Feature cache).

In DualMind's Phase II the image encoder and the image tokenizer are frozen
(`objectives.trainable_labels`), so the image tokens of a frame, and the ViT tokens of a
goal image, are the same at every step. They are computed once per dataset and read
instead of running the encoder.

Layout of one cache (one per dataset):

    root/manifest.json                what the features were computed from (`identity`), their
                                      shapes, and whether every episode is done ("complete")
    root/pad_frame.npy                float32 [num_image_tokens, D]: the image tokens of an
                                      all-zero frame (the loader's left padding)
    root/pad_goal.npy                 float32 [P+1, C]: the ViT tokens of an all-zero goal image
                                      (an episode without one)
    root/episodes/<id>.goal.npy       float32 [P+1, C]: episode <id>'s goal image, if it has one
    root/episodes/<id>.frames.npy     float32 [L, num_image_tokens, D]: every frame's image tokens
    root/checksums.jsonl              one line per file written: {"file", "crc32"} of its bytes

<id> is the episode file's number in the dataset. Features are of the un-augmented frames,
resized to the encoder's input size exactly as the loader resizes them
(`loader.resize_frames`), so a Phase II run that reads the cache trains without
augmentation. Every file is written under a temporary name and renamed into place
(`os.replace`), then its CRC-32 appended to checksums.jsonl; an episode is done when its
frames file (written after its goal file) and its checksum are there. An interrupted build
leaves whole files only, plus temporaries that the next build deletes, and continues with
the episodes that are not done. Every open checks every file against its checksum: a file
whose bytes differ (damage that keeps its shape, such as a scaled step) is reported (a
FeatureCacheWarning naming it) and recomputed. A cache whose manifest was written for other
parameters, another dataset or another model is refused, naming each field that differs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import threading
import time
import warnings
import zlib
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dm_jax.config import ModelConfig
from dm_jax.data.episodes import NPY_HEADER_LOCK

CACHE_FORMAT = "dualmind-feature-cache"
CACHE_VERSION = 1
MANIFEST = "manifest.json"
CHECKSUMS = "checksums.jsonl"
EPISODES = "episodes"
# The parameters the cached features depend on: the image encoder and the image tokenizer.
ENCODER_KEYS = ("image_encoder", "image_tokenizer")
_TEMP_MARK = ".tmp-"


class FeatureCacheError(ValueError):
    """A feature cache is stale (written for other parameters, data or model) or damaged; the
    message names the cache and what differs."""


class FeatureCacheWarning(UserWarning):
    """A cache file differs from its checksum (damaged on disk) and is recomputed."""


# ----------------------------------------------------------------------------- identity
def params_sha256(params) -> str:
    """SHA-256 (hex) over the image encoder's and tokenizer's arrays: path, dtype, shape, bytes."""
    h = hashlib.sha256()
    tree = {k: params[k] for k in ENCODER_KEYS if k in params}
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        a = np.ascontiguousarray(np.asarray(x))
        h.update(f"{jax.tree_util.keystr(path)}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def identity(cfg: ModelConfig, params, dataset, dtype) -> dict:
    """What a cache's features are a function of: the encoder's parameters (hash), the model
    settings that shape them, the compute dtype, and the dataset (path and fingerprint)."""
    return {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "params_sha256": params_sha256(params),
        "encoder": dataclasses.asdict(cfg.encoder),
        "tokenization": cfg.tokenization,
        "num_image_tokens": cfg.num_image_tokens,
        "tokenlearner_groups": cfg.tokenlearner_groups,
        "d_model": cfg.d_model,
        "dtype": jnp.dtype(dtype).name,
        "frames": "un-augmented, resized as dm_jax.data.loader.resize_frames",
        "dataset": os.path.abspath(str(dataset.root)),
        "dataset_fingerprint": dataset.fingerprint(),
        "dataset_episodes": len(dataset),
        "dataset_steps": int(dataset.lengths.sum()),
    }


def cache_dir(root: str, dataset) -> str:
    """The cache of `dataset` under a cache root: <root>/<dataset folder name>-<8 hex of its path>."""
    path = os.path.abspath(str(dataset.root))
    name = os.path.basename(path.rstrip("/")) or "data"
    return os.path.join(root, f"{name}-{hashlib.sha256(path.encode()).hexdigest()[:8]}")


def _short(v) -> str:
    s = json.dumps(v, sort_keys=True) if not isinstance(v, str) else v
    if isinstance(v, str) and re.fullmatch(r"[0-9a-f]{64}", v):
        return v[:12] + "…"
    return s if len(s) <= 60 else s[:60] + "…"


def check_identity(root: str, want: dict, found: dict) -> None:
    """Refuses a cache whose manifest differs from `want` in any identity field, naming them."""
    diffs = [f"{k}: {_short(want[k])} != {_short(found.get(k))}" for k in want if found.get(k) != want[k]]
    if diffs:
        raise FeatureCacheError(
            f"feature cache {root} is stale (this run != cache): {'; '.join(diffs)}; delete it or pass another "
            f"--feature-cache directory"
        )


# ----------------------------------------------------------------------------- files
def _atomic_save(path: Path, array: np.ndarray) -> int:
    """Writes `array` as float32 .npy under a temporary name, renames it into place and
    returns the CRC-32 of the file's bytes."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array, np.float32), allow_pickle=False)
    data = buf.getvalue()
    tmp = path.with_name(f".{path.name}{_TEMP_MARK}{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return zlib.crc32(data)


def write_features(root: Path, name: str, array: np.ndarray, sums: dict[str, int]) -> None:
    """The cache file `name` (relative to `root`) written whole, then its checksum recorded
    in checksums.jsonl and in `sums`: a file without a record is not trusted."""
    crc = _atomic_save(root / name, array)
    with open(root / CHECKSUMS, "a") as f:
        f.write(json.dumps({"file": name, "crc32": crc}) + "\n")
    sums[name] = crc


def read_checksums(root: Path) -> dict[str, int]:
    """file -> CRC-32 from checksums.jsonl (a later line of a file wins); an unreadable line
    (a torn last line) is skipped, which leaves its file unrecorded and so recomputed."""
    sums: dict[str, int] = {}
    path = root / CHECKSUMS
    if not path.exists():
        return sums
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
            sums[str(rec["file"])] = int(rec["crc32"])
        except (ValueError, KeyError, TypeError):
            continue
    return sums


def _file_crc(path: Path) -> int | None:
    crc = 0
    try:
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                crc = zlib.crc32(chunk, crc)
    except OSError:
        return None
    return crc


def _intact(root: Path, name: str, sums: dict[str, int]) -> bool:
    """Whether cache file `name` is there with its recorded checksum; a file that is there
    but differs is reported (FeatureCacheWarning) before it is recomputed."""
    if name not in sums or not (root / name).exists():
        return False
    if _file_crc(root / name) == sums[name]:
        return True
    warnings.warn(
        f"feature cache file {root / name} is corrupt (its bytes differ from the CRC-32 recorded when it was "
        f"written); recomputing it",
        FeatureCacheWarning,
        stacklevel=3,
    )
    return False


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}{_TEMP_MARK}{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _atomic_json(path: Path, obj: dict) -> None:
    _atomic_text(path, json.dumps(obj, indent=1, sort_keys=True) + "\n")


def _episode_files(eid: str, has_goal: bool) -> list[str]:
    """An episode's cache files, relative to the cache root: its frames', then its goal's."""
    return [f"{EPISODES}/{eid}.frames.npy", *([f"{EPISODES}/{eid}.goal.npy"] if has_goal else [])]


def _load(path: Path, shape: tuple, mmap: bool = True) -> np.ndarray:
    """A float32 array of `shape` from a cache file, or FeatureCacheError naming the file."""
    try:
        with NPY_HEADER_LOCK:  # the header parse is not thread-safe (dm_jax/data/episodes.py)
            a = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise FeatureCacheError(f"feature cache file {path} is unreadable ({e}); delete it to recompute it") from None
    if a.dtype != np.float32 or a.shape != tuple(shape):
        raise FeatureCacheError(
            f"feature cache file {path} is {a.dtype} {list(a.shape)}, expected float32 {list(shape)}; "
            f"delete it to recompute it"
        )
    return a


def _episode_id(dataset, i: int) -> str:
    return str(dataset.meta(i)["file"]).removesuffix(".npz")


# ----------------------------------------------------------------------------- the reader
class FeatureCache:
    """Read access to a complete cache of one dataset: `frames(e, lo, end)` -> float32
    [end - lo + 1, num_image_tokens, D], `goal(e)` -> float32 [P+1, C] (the zero image's
    tokens for an episode without a goal image), and the padding features. Episodes are
    memory-mapped on first use (a bounded number stay open); pickles without them, for
    Grain's worker processes."""

    def __init__(self, root: str, manifest: dict, ids: list[str], lengths: np.ndarray, has_goal: list[bool]):
        self.root = Path(root)
        self.manifest = manifest
        self.ids = ids
        self.lengths = np.asarray(lengths, np.int64)
        self.has_goal = has_goal
        self.frame_shape = tuple(manifest["frame_shape"])
        self.goal_shape = tuple(manifest["goal_shape"])
        self.pad_frame = np.array(_load(self.root / "pad_frame.npy", self.frame_shape, mmap=False))
        self.pad_goal = np.array(_load(self.root / "pad_goal.npy", self.goal_shape, mmap=False))
        self._init_open()

    @property
    def key(self) -> str:
        """16 hex of the manifest's identity: names this cache in a loader's fingerprint."""
        ident = {k: v for k, v in self.manifest.items() if k not in ("complete", "frame_shape", "goal_shape")}
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]

    def _init_open(self):
        self._open: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def __getstate__(self):
        state = self.__dict__.copy()
        del state["_open"], state["_lock"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._init_open()

    def _mapped(self, e: int, kind: str, shape: tuple) -> np.ndarray:
        # The loader reads with several threads; a file is opened once, under the lock.
        with self._lock:
            a = self._open.get((e, kind))
            if a is None:
                a = _load(self.root / EPISODES / f"{self.ids[e]}.{kind}.npy", shape)
                self._open[(e, kind)] = a
                while len(self._open) > 128:
                    self._open.popitem(last=False)
        return a

    def frames(self, e: int, lo: int, end: int) -> np.ndarray:
        return np.array(self._mapped(e, "frames", (int(self.lengths[e]), *self.frame_shape))[lo : end + 1])

    def goal(self, e: int) -> np.ndarray:
        if not self.has_goal[e]:
            return self.pad_goal
        return np.array(self._mapped(e, "goal", self.goal_shape))


# ----------------------------------------------------------------------------- the encoders
def make_encoders(model, params, batch: int = 64) -> tuple[Callable, Callable]:
    """Host functions (uint8 [N, S, S, 3] -> float32 features) of the frozen encoder: frames
    -> image tokens [N, num_image_tokens, D], goal images -> ViT tokens [N, P+1, C]. Each runs
    one jitted program on fixed batches of `batch` (the last one zero-padded), in the model's
    compute dtype; the outputs are cast to float32 (exact from bfloat16)."""
    from dm_jax.model import DualMind

    enc = jax.device_put(params)
    tok = jax.jit(lambda p, x: model.apply({"params": p}, x, method=DualMind.image_tokens).astype(jnp.float32))
    vit = jax.jit(lambda p, x: model.apply({"params": p}, x, method=DualMind.image_features).astype(jnp.float32))

    def chunked(fn):
        def run(images: np.ndarray) -> np.ndarray:
            outs = []
            for lo in range(0, len(images), batch):
                part = images[lo : lo + batch]
                n = len(part)
                if n < batch:
                    part = np.concatenate([part, np.zeros((batch - n, *part.shape[1:]), np.uint8)])
                outs.append(np.asarray(fn(enc, part))[:n])
            return np.concatenate(outs) if outs else np.zeros((0,), np.float32)

        return run

    return chunked(tok), chunked(vit)


# ----------------------------------------------------------------------------- build / open
def _remove_temporaries(root: Path) -> None:
    for d in (root, root / EPISODES):
        if d.is_dir():
            for p in d.iterdir():
                if p.name.startswith(".") and _TEMP_MARK in p.name:
                    p.unlink()


def open_feature_cache(
    root: str,
    dataset,
    ident: dict,
    encode_frames: Callable,
    encode_goals: Callable,
    *,
    image_size: int,
    group_frames: int = 512,
    log: Callable[[str], None] | None = None,
) -> FeatureCache:
    """The complete feature cache of `dataset` in `root`: opened if complete and every file
    matches its checksum, else built or resumed (only the episodes whose files are missing,
    unrecorded or damaged are encoded; a damaged one is reported). A manifest written for
    another `ident` is refused (FeatureCacheError naming the fields). `encode_frames` /
    `encode_goals` are `make_encoders`'s; frames are read and resized as the loader's
    un-augmented path does, `group_frames` at a time."""
    from dm_jax.data.loader import _resize, resize_frames  # the loader's exact resizing

    root_p = Path(root)
    (root_p / EPISODES).mkdir(parents=True, exist_ok=True)
    man_path = root_p / MANIFEST
    manifest = None
    if man_path.exists():
        try:
            manifest = json.loads(man_path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise FeatureCacheError(f"feature cache {root}: {MANIFEST} is not valid JSON ({e}); delete it") from None
        check_identity(root, ident, manifest)
    n = len(dataset)
    ids = [_episode_id(dataset, i) for i in range(n)]
    lengths = dataset.lengths
    has_goal = [dataset.meta(i)["prompt_image"] is not None for i in range(n)]
    # Every file is checked against its checksum: an episode is done when its files are intact.
    sums = read_checksums(root_p)
    pads = ("pad_frame.npy", "pad_goal.npy")
    pads_intact = all([_intact(root_p, name, sums) for name in pads])  # each one checked (and reported)
    todo = [i for i in range(n) if not all(_intact(root_p, name, sums) for name in _episode_files(ids[i], has_goal[i]))]
    if manifest is not None and manifest.get("complete") and not todo and pads_intact:
        return FeatureCache(root, manifest, ids, lengths, has_goal)

    _remove_temporaries(root_p)
    s = image_size
    pad_frame = encode_frames(np.zeros((1, s, s, 3), np.uint8))[0]
    pad_goal = encode_goals(np.zeros((1, s, s, 3), np.uint8))[0]
    manifest = dict(ident, frame_shape=list(pad_frame.shape), goal_shape=list(pad_goal.shape), complete=False)
    if not pads_intact:
        write_features(root_p, pads[0], pad_frame, sums)
        write_features(root_p, pads[1], pad_goal, sums)
    _atomic_json(man_path, manifest)
    if todo and log is not None:
        log(
            f"feature cache {root}: encoding {len(todo)} of {n} episodes "
            f"({int(lengths[todo].sum())} frames) with the frozen image encoder"
        )
    t0, written = time.perf_counter(), 0
    group: list[int] = []
    count = 0
    for j, i in enumerate(todo):
        group.append(i)
        count += int(lengths[i])
        if count < group_frames and j + 1 < len(todo):
            continue
        frames = [resize_frames(dataset.frames(e, range(int(lengths[e]))), s) for e in group]
        feats = encode_frames(np.concatenate(frames))
        goals = [e for e in group if has_goal[e]]
        goal_feats = encode_goals(np.stack([_resize(dataset.prompt_image(e), s) for e in goals])) if goals else []
        goal_of = dict(zip(goals, goal_feats))
        offset = 0
        for e in group:
            length = int(lengths[e])
            frames_name, *goal_name = _episode_files(ids[e], has_goal[e])
            if e in goal_of:
                write_features(root_p, goal_name[0], goal_of[e], sums)
            write_features(root_p, frames_name, feats[offset : offset + length], sums)
            offset += length
        written += count
        group, count = [], 0
    # one line per file left (the latest record of each), then the cache is complete
    keep = [*pads, *(name for i in range(n) for name in _episode_files(ids[i], has_goal[i]))]
    _atomic_text(root_p / CHECKSUMS, "".join(json.dumps({"file": k, "crc32": sums[k]}) + "\n" for k in keep))
    manifest["complete"] = True
    _atomic_json(man_path, manifest)
    if todo and log is not None:
        log(f"feature cache {root}: {written} frames encoded in {time.perf_counter() - t0:.1f} s")
    return FeatureCache(root, manifest, ids, lengths, has_goal)
