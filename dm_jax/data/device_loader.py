"""Windows sampled on the accelerator: a whole dataset in device memory and a jitted gather.

The host loader (dm_jax/data/loader.py) decodes, windows and augments on the CPU; on a GPU
that feeds a small model, the host becomes the bottleneck. `DeviceWindowLoader` instead
decodes every frame once, keeps the dataset on the device (frames as uint8, or the frozen
encoder's cached features, with the state, action and timestep arrays and per-episode
prompt ids) and builds each batch with one jitted function of the batch index:

    batch b of epoch b // steps_per_epoch:
        windows = permutation(key(seed, epoch), num windows)[position in epoch ...]
        -> gather the window's steps (zeros and step_mask False outside the episode)
        -> frames: RandomResizedCrop + brightness drawn from key(seed, stream position)
        -> the model's batch (text prompt features looked up on the device)

The windows are the host loader's: every step of every episode ends one window (with
`tail_windows`, also the context - 1 windows past its last step), and an epoch visits
each window once in a shuffled order; an epoch's last, partial batch is dropped. The
augmentation draws the host loader's distribution (torchvision's RandomResizedCrop with 10
tries, brightness in [0.8, 1.2]) and resamples as OpenCV does on the host (bilinear for
an enlarging crop, pixel-area averaging when shrinking, both with OpenCV's pixel-centre
convention), written as two small matrix products per frame; the draws differ from the
host loader's, which uses NumPy's generator. The state is the index of the next batch, so
resuming is exact.

Every batch has the same structure as `prepare_batch(host loader batch)` (dm_jax/batches.py),
which tests/dm_jax/test_device_loader.py checks window by window. One dataset per loader.
"""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dm_jax.data.episodes import DOMAINS, EpisodeDataset
from dm_jax.data.loader import BRIGHTNESS, CROP_RATIO, CROP_SCALE, _resize
from dm_jax.tokenize import ACTION_DIMS, STATE_DIM

_STATE_VERSION = 1
_TRIES = 10  # RandomResizedCrop's tries before its central-crop fallback


# ----------------------------------------------------------------------------- resampling


def resize_matrix(src: jax.Array, start: jax.Array, size: int, out: int) -> jax.Array:
    """[out, src] weights that resample pixels start .. start + size - 1 of a row of `src`
    pixels to `out` pixels as cv2.resize does: bilinear (INTER_LINEAR) when enlarging or
    keeping the size, pixel-area averaging (INTER_AREA) when shrinking. `start`, `size` are
    traced int32 scalars; `src`, `out` static ints."""
    size_f = size.astype(jnp.float32)
    scale = size_f / out
    i = jnp.arange(out, dtype=jnp.float32)
    cols = jnp.arange(src, dtype=jnp.float32)
    # bilinear, OpenCV's convention: fx = (i + 0.5) * scale - 0.5, clamped to the crop
    fx = (i + 0.5) * scale - 0.5
    sx = jnp.floor(fx)
    frac = fx - sx
    frac = jnp.where(sx < 0, 0.0, frac)
    sx = jnp.where(sx < 0, 0.0, sx)
    frac = jnp.where(sx >= size_f - 1, 0.0, frac)
    sx = jnp.minimum(sx, size_f - 1)
    x0 = start.astype(jnp.float32) + sx
    x1 = start.astype(jnp.float32) + jnp.minimum(sx + 1, size_f - 1)
    linear = (cols[None] == x0[:, None]) * (1 - frac)[:, None] + (cols[None] == x1[:, None]) * frac[:, None]
    # area: output pixel i covers source [i * scale, (i + 1) * scale) of the crop
    lo = i * scale
    hi = lo + scale
    rel = cols - start.astype(jnp.float32)
    overlap = jnp.clip(jnp.minimum(hi[:, None], rel[None] + 1) - jnp.maximum(lo[:, None], rel[None]), 0.0, None)
    area = overlap / scale
    return jnp.where(size > out, area, linear)


def resample(frames: jax.Array, rows: jax.Array, cols: jax.Array, brightness: jax.Array) -> jax.Array:
    """uint8 [T, H, W, 3] -> uint8 [T, S, S, 3]: rows [S, H] and cols [S, W] weights, then the
    brightness factor (rounded and clipped, as cv2.convertScaleAbs)."""
    x = frames.astype(jnp.float32)
    x = jnp.einsum("sh,thwc->tswc", rows, x)
    x = jnp.einsum("rw,tswc->tsrc", cols, x)
    x = jnp.clip(jnp.floor(x + 0.5), 0, 255)  # OpenCV's fixed-point resize rounds halves up
    return jnp.clip(jnp.round(x * brightness), 0, 255).astype(jnp.uint8)


def sample_crop(key: jax.Array, height: int, width: int) -> tuple[jax.Array, ...]:
    """torchvision's RandomResizedCrop.get_params (10 tries, then a central crop of the
    nearest allowed aspect) and a brightness factor, as loader.sample_augmentation draws
    them: (top, left, h, w, brightness)."""
    k_area, k_ratio, k_top, k_left, k_bright = jax.random.split(key, 5)
    area = height * width
    target = area * jax.random.uniform(k_area, (_TRIES,), minval=CROP_SCALE[0], maxval=CROP_SCALE[1])
    log_ratio = np.log(CROP_RATIO)
    aspect = jnp.exp(jax.random.uniform(k_ratio, (_TRIES,), minval=log_ratio[0], maxval=log_ratio[1]))
    w = jnp.round(jnp.sqrt(target * aspect)).astype(jnp.int32)
    h = jnp.round(jnp.sqrt(target / aspect)).astype(jnp.int32)
    ok = (w > 0) & (w <= width) & (h > 0) & (h <= height)
    first = jnp.argmax(ok)
    found = ok.any()
    in_ratio = width / height
    if in_ratio < CROP_RATIO[0]:
        fw, fh = width, int(round(width / CROP_RATIO[0]))
    elif in_ratio > CROP_RATIO[1]:
        fh, fw = height, int(round(height * CROP_RATIO[1]))
    else:
        fh, fw = height, width
    h = jnp.where(found, h[first], fh)
    w = jnp.where(found, w[first], fw)
    u_top = jax.random.uniform(k_top)
    u_left = jax.random.uniform(k_left)
    top = jnp.where(found, jnp.floor(u_top * (height - h + 1)).astype(jnp.int32), (height - fh) // 2)
    left = jnp.where(found, jnp.floor(u_left * (width - w + 1)).astype(jnp.int32), (width - fw) // 2)
    bright = jax.random.uniform(k_bright, minval=1.0 - BRIGHTNESS, maxval=1.0 + BRIGHTNESS)
    return top, left, h, w, bright


# ----------------------------------------------------------------------------- host-side build


def _gather_host(ds: EpisodeDataset, read, shape: tuple, dtype, threads: int) -> np.ndarray:
    """Every episode's `read(e)` ([length, *shape]) written in place into one host array, on
    `threads` threads (JPEG decoding in OpenCV releases the GIL)."""
    lengths = ds.lengths.astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    out = np.empty((int(starts[-1]), *shape), dtype)

    def one(e: int) -> None:
        out[starts[e] : starts[e + 1]] = read(e)

    with ThreadPoolExecutor(max(1, threads)) as pool:
        list(pool.map(one, range(len(ds))))
    return out


class DeviceWindowLoader:
    """Iterates model batches (device arrays) built on the device; `get_state()` /
    `set_state()` resume exactly, as WindowLoader's.

    dataset: one EpisodeDataset. image_size > 0 with frames: `image` batches (augmented
    when `augment`); `feature_cache` (a FeatureCache of the dataset) instead gives
    `image_tokens` and the goal images' cached features. `text_table` (a TextPromptTable over
    `self.prompt_texts`, made by the caller with `set_text_table`) turns prompt ids into
    features; `uses_prompt=False` leaves every prompt key out, as prepare_batch does for an
    objective without prompts.
    """

    on_device = True  # the trainer takes its batches as they are (no prepare_batch, no transfer)

    def __init__(
        self,
        dataset: EpisodeDataset,
        *,
        context: int,
        image_size: int,
        batch_size: int,
        seed: int,
        augment: bool = True,
        shuffle: bool = True,
        feature_cache=None,
        tail_windows: bool = False,
        uses_prompt: bool = True,
        decode_threads: int = 16,
        device=None,
    ):
        if context < 1 or batch_size < 1 or image_size < 0 or seed < 0:
            raise ValueError(
                f"bad loader sizes: context={context}, batch_size={batch_size}, image_size={image_size}, seed={seed}"
            )
        ds = dataset
        if len(ds) == 0 or int(ds.lengths.sum()) == 0:
            raise ValueError(f"{ds.root}: no episodes")
        with_images = image_size > 0 and ds.has_frames
        if feature_cache is not None:
            if augment:
                raise ValueError("cached features are of un-augmented frames: pass augment=False with features")
            if not with_images:
                raise ValueError("a feature cache needs image data (frames and image_size > 0)")
            if not np.array_equal(feature_cache.lengths, ds.lengths):
                raise ValueError(f"feature cache {feature_cache.root} does not cover the episodes of {ds.root}")
        device = device or jax.devices()[0]
        self.context, self.batch_size, self.image_size = context, batch_size, image_size
        self.augment, self.shuffle, self.uses_prompt = augment and with_images, shuffle, uses_prompt
        self.tasks = list(ds.tasks)
        self.prompt_texts = list(ds.prompt_texts)
        self.domain_id = DOMAINS.index(ds.domain)
        lengths = ds.lengths.astype(np.int64)
        tail = context - 1 if tail_windows else 0
        self.num_windows = int(lengths.sum()) + tail * len(ds)
        if self.num_windows < batch_size:
            raise ValueError(f"{self.num_windows} windows make no batch of {batch_size}")
        self.steps_per_epoch = self.num_windows // batch_size
        self.num_batches = None

        arrays = [ds.arrays(e) for e in range(len(ds))]
        cat = lambda name, dtype: np.concatenate([a[name] for a in arrays]).astype(dtype)
        task_ids = {t: i for i, t in enumerate(self.tasks)}
        prompt_ids = {p: i for i, p in enumerate(self.prompt_texts)}
        put = lambda a: jax.device_put(a, device)
        data = {
            "starts": put(np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int32)),
            "lengths": put(lengths.astype(np.int32)),
            "offsets": put(np.concatenate([[0], np.cumsum(lengths + tail)]).astype(np.int32)),
            "state": put(cat("state", np.float32).reshape(-1, STATE_DIM)),
            "action": put(cat("action", np.float32).reshape(-1, ACTION_DIMS)),
            "timestep": put(cat("timestep", np.int32)),
            "task_id": put(np.array([task_ids[t] for t in ds.column("task")], np.int32)),
            "prompt_id": put(np.array([prompt_ids.get(p, -1) for p in ds.column("prompt_text")], np.int32)),
        }
        s = image_size
        has_goal = [ds.prompt_image(e) is not None for e in range(len(ds))] if with_images else []
        self.goal_images = any(has_goal)
        if feature_cache is not None:
            fc = feature_cache
            read = lambda e: fc.frames(e, 0, int(lengths[e]) - 1)
            data["tokens"] = put(_gather_host(ds, read, fc.frame_shape, np.float32, decode_threads))
            data["pad_tokens"] = put(np.asarray(fc.pad_frame, np.float32))
            data["goal_features"] = put(np.stack([fc.goal(e) for e in range(len(ds))]).astype(np.float32))
        elif with_images:
            read = lambda e: ds.frames(e, range(int(lengths[e])))
            data["frames"] = put(_gather_host(ds, read, (*ds.frame_size, 3), np.uint8, decode_threads))
            goals = [ds.prompt_image(e) for e in range(len(ds))]
            data["prompt_image"] = put(
                np.stack([np.zeros((s, s, 3), np.uint8) if g is None else _resize(g, s) for g in goals])
            )
        self.frame_shape = tuple(data["frames"].shape[1:3]) if "frames" in data else None
        self._data = data
        self._text = None
        self._key = jax.random.PRNGKey(seed)
        self._next_batch = 0
        settings = {
            "loader": "device",
            "windows": [self.num_windows],
            "episodes": [len(ds)],
            "tasks": self.tasks,
            "prompt_texts": self.prompt_texts,
            "context": context,
            "image_size": image_size if with_images else 0,
            "batch_size": batch_size,
            "seed": seed,
            "augment": self.augment,
            "shuffle": shuffle,
            "tail_windows": tail_windows,
        }
        if feature_cache is not None:
            settings["feature_caches"] = [feature_cache.key]
        self._settings = json.loads(json.dumps(settings))
        self._fingerprint = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
        self._batch_fn = jax.jit(self._batch)

    @property
    def nbytes(self) -> int:
        """Device bytes the dataset takes."""
        return int(sum(a.nbytes for a in jax.tree.leaves(self._data)))

    def set_text_table(self, table) -> None:
        """Text prompt features for every id in `self.prompt_texts` (a TextPromptTable), kept
        on the device; without it no prompt features are given."""
        if table is None or not len(table.texts):
            self._text = None
            return
        if list(table.texts) != self.prompt_texts:
            raise ValueError("the text prompt table must cover this loader's prompt_texts in order")
        self._text = (jnp.asarray(table.features), jnp.asarray(table.mask))

    # ------------------------------------------------------------------ the jitted batch

    def windows(self, b: jax.Array) -> jax.Array:
        """int32 [B]: the windows of batch b (indices into the loader's window table)."""
        epoch = b // self.steps_per_epoch
        pos = (b % self.steps_per_epoch) * self.batch_size
        if self.shuffle:
            epoch_key = jax.random.fold_in(jax.random.fold_in(self._key, 0), epoch)
            order = jax.random.permutation(epoch_key, self.num_windows)
        else:
            order = jnp.arange(self.num_windows, dtype=jnp.int32)
        return jax.lax.dynamic_slice_in_dim(order, pos, self.batch_size).astype(jnp.int32)

    def _batch(self, d: dict, b: jax.Array, text) -> dict[str, jax.Array]:
        c = self.context
        w = self.windows(b)
        e = jnp.searchsorted(d["offsets"], w, side="right").astype(jnp.int32) - 1
        end = w - d["offsets"][e]
        step = end[:, None] - (c - 1) + jnp.arange(c)[None]  # [B, T] episode step of each slot
        last = d["lengths"][e][:, None] - 1
        mask = (step >= 0) & (step <= last)
        g = d["starts"][e][:, None] + jnp.clip(step, 0, last)
        m = mask[..., None]
        out = {
            "state": d["state"][g] * m,
            "action": d["action"][g] * m,
            "timestep": d["timestep"][g] * mask,
            "step_mask": mask,
        }
        if "tokens" in d:
            out["image_tokens"] = jnp.where(m[..., None], d["tokens"][g], d["pad_tokens"])
        if "frames" in d:
            out["image"] = self._images(b, d["frames"][g], mask)
        if not self.uses_prompt:
            return out
        domain = jnp.full(e.shape, self.domain_id, jnp.int32)
        if "goal_features" in d:
            out["prompt_image_features"] = d["goal_features"][e]
            out["prompt_image_mask"] = domain == 1
        elif "prompt_image" in d:
            out["prompt_image"] = d["prompt_image"][e]
            out["prompt_image_mask"] = domain == 1
        if text is not None:
            features, tmask = text
            pid = d["prompt_id"][e]
            safe = jnp.clip(pid, 0, features.shape[0] - 1)
            has = (pid >= 0)[:, None]
            out["prompt_features"] = features[safe] * has[..., None]
            out["prompt_mask"] = tmask[safe] & has
        return out

    def _images(self, b: jax.Array, frames: jax.Array, mask: jax.Array) -> jax.Array:
        """uint8 [B, T, H, W, 3] gathered frames -> [B, T, S, S, 3], zero outside the episode."""
        bsz, (hh, ww), s = frames.shape[0], self.frame_shape, self.image_size
        if self.augment:
            keys = jax.vmap(lambda j: jax.random.fold_in(jax.random.fold_in(self._key, 1), b * bsz + j))(
                jnp.arange(bsz)
            )
            top, left, h, w, bright = jax.vmap(lambda k: sample_crop(k, hh, ww))(keys)
        else:
            top = left = jnp.zeros((bsz,), jnp.int32)
            h, w = jnp.full((bsz,), hh, jnp.int32), jnp.full((bsz,), ww, jnp.int32)
            bright = jnp.ones((bsz,), jnp.float32)
        rows = jax.vmap(lambda t, n: resize_matrix(hh, t, n, s))(top, h)
        cols = jax.vmap(lambda t, n: resize_matrix(ww, t, n, s))(left, w)
        img = jax.vmap(resample)(frames, rows, cols, bright)
        return img * mask[..., None, None, None].astype(jnp.uint8)

    # ------------------------------------------------------------------ iteration and state

    def __iter__(self) -> DeviceWindowLoader:
        return self

    def __next__(self) -> dict[str, jax.Array]:
        # the dataset is an argument, not a constant captured by the trace
        batch = self._batch_fn(self._data, jnp.int32(self._next_batch), self._text)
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
        if state.get("version") != _STATE_VERSION or state.get("fingerprint") != self._fingerprint:
            saved = state.get("settings") or {}
            diffs = [
                f"{k}: {self._settings.get(k)!r} != {saved.get(k)!r}"
                for k in sorted(set(saved) | set(self._settings))
                if saved.get(k) != self._settings.get(k)
            ]
            raise ValueError(
                "loader state was saved for different data or settings (now != saved: "
                + ("; ".join(diffs) or "version")
                + ")"
            )
        self._next_batch = int(state["next_batch"])

    def close(self) -> None:
        self._data = {}
