"""A Grain pipeline of fixed-length windows over episode datasets (docs/design.md, Sequence).

Every step of every episode ends exactly one window, so an epoch trains on each step once
as the newest step of its context, and a window that would start before the episode is
left-padded with zeros (`step_mask` marks the real steps), as at inference, where the first
steps of an episode have a short context. The loss covers every step of a window, so an
episode's last steps are scored in fewer windows than its middle ones (its last step in one,
against `context` for a middle step). `tail_windows=True` adds the context - 1 windows that
end past the episode's last step (right-padded, masked likewise): then every step is scored
in exactly `context` windows.

The pipeline is a chain of Grain MapDatasets, so every element is a pure function of its
position in the stream:

    per source: range(num windows) -> shuffle -> repeat forever -> (source, window)
    mix by weight -> [first num_epochs * total windows] -> read + augment window -> batch

Batch b is therefore the same whatever the number of worker processes, and the iterator
state is just the index of the next batch: restoring it rebuilds the pipeline starting at
that batch. Augmentation draws from np.random.default_rng((seed', position)), so it is
deterministic too.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Sequence
from typing import Any

import cv2
import grain
import numpy as np
from absl import flags as absl_flags

from dm_jax.data.episodes import DOMAINS, EpisodeDataset
from dm_jax.tokenize import ACTION_DIMS, STATE_DIM

# docs/design.md, Training: RandomResizedCrop(scale 0.8-1.0, torchvision's default aspect 3/4-4/3) and
# brightness jitter 0.2.
CROP_SCALE = (0.8, 1.0)
CROP_RATIO = (3.0 / 4.0, 4.0 / 3.0)
BRIGHTNESS = 0.2

_STATE_VERSION = 1


# --------------------------------------------------------------------------------------
# Image transforms
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """One draw of the training augmentation, applied alike to every frame of a window."""

    top: int
    left: int
    height: int
    width: int
    brightness: float


def sample_augmentation(rng: np.random.Generator, height: int, width: int) -> Augmentation:
    """torchvision's RandomResizedCrop.get_params (10 tries, then a central crop of the
    nearest allowed aspect) plus a brightness factor in [1 - 0.2, 1 + 0.2]."""
    area = height * width
    log_ratio = np.log(CROP_RATIO)
    for _ in range(10):
        target = area * rng.uniform(*CROP_SCALE)
        aspect = math.exp(rng.uniform(*log_ratio))
        w = int(round(math.sqrt(target * aspect)))
        h = int(round(math.sqrt(target / aspect)))
        if 0 < w <= width and 0 < h <= height:
            top = int(rng.integers(0, height - h + 1))
            left = int(rng.integers(0, width - w + 1))
            break
    else:
        in_ratio = width / height
        if in_ratio < CROP_RATIO[0]:
            w, h = width, int(round(width / CROP_RATIO[0]))
        elif in_ratio > CROP_RATIO[1]:
            h, w = height, int(round(height * CROP_RATIO[1]))
        else:
            h, w = height, width
        top, left = (height - h) // 2, (width - w) // 2
    factor = float(rng.uniform(1.0 - BRIGHTNESS, 1.0 + BRIGHTNESS))
    return Augmentation(top, left, h, w, factor)


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    if img.shape[0] == size and img.shape[1] == size:
        return img
    # INTER_AREA averages when shrinking (no aliasing); when enlarging it degenerates to
    # nearest-neighbour, so enlarge bilinearly.
    shrink = img.shape[0] >= size and img.shape[1] >= size
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interpolation)


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 [n, H, W, 3] -> [n, size, size, 3]."""
    out = np.empty((len(frames), size, size, 3), np.uint8)
    for j, f in enumerate(frames):
        out[j] = _resize(f, size)
    return out


def apply_augmentation(frames: np.ndarray, aug: Augmentation, size: int) -> np.ndarray:
    """Crop, resize to size x size, then scale brightness (clipped to 0..255)."""
    crop = frames[:, aug.top : aug.top + aug.height, aug.left : aug.left + aug.width]
    out = resize_frames(crop, size)
    for j in range(len(out)):  # saturating uint8 multiply, several times faster than numpy
        cv2.convertScaleAbs(out[j], dst=out[j], alpha=aug.brightness)
    return out


# --------------------------------------------------------------------------------------
# Grain transforms (module-level classes: Grain pickles them into worker processes)
# --------------------------------------------------------------------------------------


class _Tag(grain.transforms.Map):
    """window index -> (source, window index in this source's epoch)."""

    def __init__(self, source: int, num_windows: int):
        self.source = source
        self.num_windows = num_windows

    def map(self, element):
        return self.source, int(element) % self.num_windows


@dataclasses.dataclass
class _Source:
    dataset: EpisodeDataset
    offsets: np.ndarray  # int64 [n + 1]: window index of each episode's first step
    task_id: np.ndarray  # int32 [n]
    prompt_id: np.ndarray  # int32 [n], -1 = no prompt text
    domain_id: int


class _MakeWindow(grain.transforms.MapWithIndex):
    """(source, window) at stream position `index` -> one sample dict."""

    def __init__(
        self,
        sources: list[_Source],
        context: int,
        image_size: int,
        with_images: bool,
        augment: bool,
        seed: int,
        features: list | None = None,
        prompt_images: bool = True,
        tail_windows: bool = False,
    ):
        self.tail_windows = tail_windows
        self.sources = sources
        self.context = context
        self.image_size = image_size
        self.with_images = with_images
        self.augment = augment
        self.seed = seed
        self.features = features  # per source, a FeatureCache (dm_jax/feature_cache.py), or None
        self.prompt_images = prompt_images

    def map_with_index(self, index: int, element) -> dict[str, np.ndarray]:
        k, w = element
        src = self.sources[k]
        ds = src.dataset
        e = int(np.searchsorted(src.offsets, w, side="right")) - 1
        c = self.context
        # The window holds episode steps end - c + 1 .. end; those outside the episode are
        # padding: `pad` before its first step, `back` after its last (tail windows only).
        end = w - int(src.offsets[e])
        last = int(ds.lengths[e]) - 1
        lo, hi = max(0, end - c + 1), min(end, last)
        pad = max(0, c - 1 - end)
        back = c - pad - (hi - lo + 1)
        arrays = ds.arrays(e)
        valid = slice(pad, c - back)

        def window(a, shape, dtype):
            out = np.zeros((c, *shape), dtype)
            out[valid] = a[lo : hi + 1]
            return out

        sample = {
            "state": window(arrays["state"], (STATE_DIM,), np.float32),
            "action": window(arrays["action"], (ACTION_DIMS,), np.float32),
            "reward": window(arrays["reward"], (), np.float32),
            "timestep": window(arrays["timestep"], (), np.int32),
            "step_mask": (np.arange(c) >= pad) & (np.arange(c) < c - back),
            "prompt_id": np.int32(src.prompt_id[e]),
            "domain": np.int32(src.domain_id),
            "task_id": np.int32(src.task_id[e]),
            "source": np.int32(k),
            "episode": np.int32(e),
        }
        if self.features is not None:
            fc = self.features[k]
            tokens = np.empty((c, *fc.frame_shape), np.float32)
            tokens[:] = fc.pad_frame
            tokens[valid] = fc.frames(e, lo, hi)
            sample["image_tokens"] = tokens
            sample["goal_features"] = fc.goal(e)
            if self.prompt_images:
                s = self.image_size
                prompt = ds.prompt_image(e)
                sample["prompt_image"] = np.zeros((s, s, 3), np.uint8) if prompt is None else _resize(prompt, s)
        elif self.with_images:
            s = self.image_size
            frames = ds.frames(e, range(lo, hi + 1))
            if self.augment:
                rng = np.random.default_rng((self.seed, index))
                aug = sample_augmentation(rng, frames.shape[1], frames.shape[2])
                frames = apply_augmentation(frames, aug, s)
            else:
                frames = resize_frames(frames, s)
            image = np.zeros((c, s, s, 3), np.uint8)
            image[valid] = frames
            sample["image"] = image
            prompt = ds.prompt_image(e)
            sample["prompt_image"] = np.zeros((s, s, 3), np.uint8) if prompt is None else _resize(prompt, s)
        return sample


# --------------------------------------------------------------------------------------
# The loader
# --------------------------------------------------------------------------------------


def _short(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + " …"


def _derive_seed(seed: int, *keys: int) -> int:
    """A 32-bit seed for one use (one source's shuffle, the augmentation), decorrelated from
    the others; Grain's shuffle adds the epoch to its seed, so seed + k would collide."""
    return int(np.random.SeedSequence([seed, *keys]).generate_state(1)[0])


class WindowLoader:
    """Iterates numpy batch dicts; `get_state()` / `set_state()` resume exactly.

    The state is a small JSON-able dict: the index of the next batch and a fingerprint of
    everything that decides the batch sequence (datasets' window counts, weights, seed,
    sizes, flags; not num_workers, which does not change the batches). Iterating twice
    continues the same stream; `close()` stops the worker processes.
    """

    def __init__(
        self,
        batches: grain.MapDataset,
        *,
        num_workers: int,
        read_threads: int,
        fingerprint: str,
        settings: dict | None = None,
        steps_per_epoch: int,
        num_batches: int | None,
        tasks: list[str],
        prompt_texts: list[str],
    ):
        self._batches = batches
        self._num_workers = num_workers
        self._read_threads = read_threads
        self._fingerprint = fingerprint
        self._settings = settings or {}  # what the fingerprint hashes, to name what changed
        self.steps_per_epoch = steps_per_epoch
        self.num_batches = num_batches  # None: an endless stream
        self.tasks = tasks
        self.prompt_texts = prompt_texts
        self._next_batch = 0
        self._iter = None

    def _start(self):
        ds = self._batches[self._next_batch :]
        # Few threads and a short buffer: an element is a whole batch of frames.
        ds = ds.to_iter_dataset(
            grain.ReadOptions(num_threads=self._read_threads, prefetch_buffer_size=max(1, self._read_threads))
        )
        if self._num_workers > 0:
            # Grain 0.2.18 reads an absl flag in mp_prefetch and fails in programs that never
            # parsed flags (google/grain#1355, fixed upstream by reading the default).
            if not absl_flags.FLAGS.is_parsed():
                absl_flags.FLAGS.mark_as_parsed()
            ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=self._num_workers, per_worker_buffer_size=2))
        self._iter = iter(ds)

    def __iter__(self) -> WindowLoader:
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self._iter is None:
            self._start()
        batch = next(self._iter)
        self._next_batch += 1
        return batch

    def get_state(self) -> dict[str, Any]:
        return {
            "version": _STATE_VERSION,
            "next_batch": self._next_batch,
            "fingerprint": self._fingerprint,
            "settings": self._settings,
        }

    def set_state(self, state: dict[str, Any] | str | bytes) -> None:
        if isinstance(state, (str, bytes)):
            state = json.loads(state)
        if state.get("version") != _STATE_VERSION:
            raise ValueError(f"loader state version {state.get('version')!r}, expected {_STATE_VERSION}")
        if state.get("fingerprint") != self._fingerprint:
            saved = state.get("settings") or {}
            diffs = [
                f"{k}: {_short(self._settings.get(k))} != {_short(saved.get(k))}"
                for k in sorted(set(saved) | set(self._settings))
                if saved.get(k) != self._settings.get(k)
            ]
            raise ValueError(
                "loader state was saved for different data or settings ("
                + (
                    "now != saved: " + "; ".join(diffs)
                    if diffs
                    else "datasets, weights, seed, context, batch or image size, flags"
                )
                + ")"
            )
        self.close()
        self._next_batch = int(state["next_batch"])

    def close(self) -> None:
        if self._iter is not None:
            close = getattr(self._iter, "close", None)
            if close is not None:
                close()
            self._iter = None

    def __enter__(self) -> WindowLoader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_loader(
    sources: Sequence[tuple[EpisodeDataset, float]],
    *,
    context: int = 6,
    image_size: int,
    batch_size: int,
    seed: int,
    num_workers: int = 0,
    augment: bool = True,
    shuffle: bool = True,
    num_epochs: int | None = None,
    drop_remainder: bool = True,
    read_threads: int = 2,
    features: Sequence | None = None,
    prompt_images: bool = True,
    tail_windows: bool = False,
) -> WindowLoader:
    """Batches of `context`-step windows from several datasets mixed by weight.

    Batch dict (B = batch_size, T = context, S = image_size):
      image uint8 [B,T,S,S,3] and prompt_image uint8 [B,S,S,3]: only when every source has
        frames and S > 0; padded steps and missing prompt images are zeros;
      state f32 [B,T,44], action f32 [B,T,5], reward f32 [B,T], timestep i32 [B,T],
      step_mask bool [B,T] (False on the padding: left, and with `tail_windows` right);
      prompt_id i32 [B] (index into `loader.prompt_texts`, -1 = none), task_id i32 [B]
        (index into `loader.tasks`), domain i32 [B] (index into episodes.DOMAINS);
      source i32 [B], episode i32 [B]: where the window came from (bookkeeping).

    An epoch is the total number of windows over all sources; with several sources each
    contributes by weight, so small sources repeat within an "epoch" and large ones do not
    finish. With one source, epoch e is exactly one pass in its own shuffled order.
    `num_epochs=None` streams forever. `augment` applies the augmentation of docs/design.md, Training (only to
    frames; the prompt image is only resized); without it frames are resized with INTER_AREA.
    `features`, one FeatureCache per source (dm_jax/feature_cache.py), replaces the frames by
    the frozen encoder's cached output: `image` and `prompt_image` give way to
    image_tokens f32 [B,T,num_image_tokens,D] (padded steps: the zero frame's tokens) and
    goal_features f32 [B,P+1,C] (no goal image: the zero image's); `prompt_images=True`
    still adds the resized prompt_image (for a CLIP goal-image encoder). The features are of
    un-augmented frames, so `augment` must be False with them.
    `num_workers > 0` runs the pipeline in spawned processes (Grain's mp_prefetch): the main
    script needs an `if __name__ == "__main__":` guard. `read_threads` decode in parallel
    within each process (OpenCV releases the GIL).
    """
    if not sources:
        raise ValueError("make_loader needs at least one (dataset, weight) source")
    if context < 1 or batch_size < 1 or image_size < 0 or seed < 0:
        raise ValueError(
            f"bad loader sizes: context={context}, batch_size={batch_size}, image_size={image_size}, seed={seed}"
        )
    if num_epochs is not None and num_epochs < 1:
        raise ValueError(f"num_epochs must be >= 1 or None, got {num_epochs}")
    datasets = [ds for ds, _ in sources]
    weights = [float(w) for _, w in sources]
    if min(weights) <= 0:
        raise ValueError(f"source weights must be positive, got {weights}")
    for ds in datasets:
        if int(ds.lengths.sum()) == 0:
            raise ValueError(f"{ds.root}: no episodes")
    with_frames = [ds.has_frames for ds in datasets]
    with_images = image_size > 0 and all(with_frames)
    if image_size > 0 and any(with_frames) and not all(with_frames):
        raise ValueError("some sources have frames and some do not; pass image_size=0 to train on states only")

    if features is not None:
        if len(features) != len(datasets):
            raise ValueError(f"{len(datasets)} sources but {len(features)} feature caches")
        if augment:
            raise ValueError("cached features are of un-augmented frames: pass augment=False with features")
        if not with_images:
            raise ValueError("feature caches need image data (every source with frames and image_size > 0)")
        for ds, fc in zip(datasets, features):
            if len(fc.lengths) != len(ds) or not np.array_equal(fc.lengths, ds.lengths):
                raise ValueError(f"feature cache {fc.root} does not cover the episodes of {ds.root}")

    tasks = sorted(set().union(*(ds.tasks for ds in datasets)))
    prompt_texts = sorted(set().union(*(ds.prompt_texts for ds in datasets)))
    task_ids = {t: i for i, t in enumerate(tasks)}
    prompt_ids = {p: i for i, p in enumerate(prompt_texts)}
    tail = context - 1 if tail_windows else 0  # windows ending past an episode's last step
    tables = []
    for ds in datasets:
        tables.append(
            _Source(
                dataset=ds,
                offsets=np.concatenate([[0], np.cumsum(ds.lengths + tail)]).astype(np.int64),
                task_id=np.array([task_ids[t] for t in ds.column("task")], np.int32),
                prompt_id=np.array([prompt_ids.get(p, -1) for p in ds.column("prompt_text")], np.int32),
                domain_id=DOMAINS.index(ds.domain),
            )
        )
    num_windows = [int(ds.lengths.sum()) + tail * len(ds) for ds in datasets]
    total = sum(num_windows)
    if batch_size > total:  # a batch would repeat windows, assembled one by one (a silent hang when huge)
        raise ValueError(
            f"batch_size {batch_size} is larger than the {total} windows of one epoch of "
            f"{', '.join(str(ds.root) for ds in datasets)}: give a batch size of at most {total}"
        )

    streams = []
    for k, n in enumerate(num_windows):
        s = grain.MapDataset.range(n)
        if shuffle:
            s = s.shuffle(seed=_derive_seed(seed, 0, k))
        # Repeating each source before mixing keeps the weights exact for the whole run
        # (mix of finite datasets stops at the first exhausted one); the shuffle reseeds
        # each epoch.
        streams.append(s.repeat().map(_Tag(k, n)))
    stream = streams[0] if len(streams) == 1 else grain.MapDataset.mix(streams, weights)
    num_samples = None if num_epochs is None else num_epochs * total
    if num_samples is not None:
        stream = stream[:num_samples]
    stream = stream.map_with_index(
        _MakeWindow(
            tables,
            context,
            image_size,
            with_images,
            augment,
            _derive_seed(seed, 1),
            None if features is None else list(features),
            prompt_images,
            tail_windows,
        )
    )
    batches = stream.batch(batch_size, drop_remainder=drop_remainder)

    per_epoch = total // batch_size if drop_remainder else -(-total // batch_size)
    num_batches = None
    if num_samples is not None:
        num_batches = num_samples // batch_size if drop_remainder else -(-num_samples // batch_size)
        if num_batches == 0:
            raise ValueError(f"{num_samples} windows make no batch of {batch_size} with drop_remainder=True")
    settings = {
        "windows": num_windows,
        "episodes": [len(ds) for ds in datasets],
        "weights": weights,
        "tasks": tasks,
        "prompt_texts": prompt_texts,
        "context": context,
        "image_size": image_size if with_images else 0,
        "batch_size": batch_size,
        "seed": seed,
        "augment": augment,
        "shuffle": shuffle,
        "num_epochs": num_epochs,
        "drop_remainder": drop_remainder,
    }
    if features is not None:  # only then, so a loader without caches keeps its fingerprint
        settings["feature_caches"] = [fc.key for fc in features]
    if tail_windows:  # likewise
        settings["tail_windows"] = True
        settings["prompt_images"] = prompt_images
    fingerprint = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
    return WindowLoader(
        batches,
        num_workers=num_workers,
        read_threads=read_threads,
        fingerprint=fingerprint,
        settings=json.loads(json.dumps(settings)),
        steps_per_epoch=per_epoch,
        num_batches=num_batches,
        tasks=tasks,
        prompt_texts=prompt_texts,
    )
