"""Frame resizing as a pair of small linear maps, identical in numpy and in JAX.

The data loader (numpy, in Grain workers) and the jitted policy (JAX, inside a rollout)
must preprocess frames the same way, or the model sees a different image at evaluation
than in training. A separable resize is `out = Ry @ img @ Rx^T` per channel, with weights
that depend only on the sizes: area averaging when shrinking (what cv2.INTER_AREA does),
bilinear with half-pixel centres when growing (cv2.INTER_LINEAR). The loader uses OpenCV
(6x faster on the host), the policy `resize_jnp`; tests/dm_jax/test_model.py checks that
the two agree to within one intensity level.
"""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=256)
def resize_weights(n_in: int, n_out: int, start: float = 0.0, length: float | None = None) -> np.ndarray:
    """[n_out, n_in] weights mapping the input span [start, start+length) onto n_out pixels."""
    length = float(n_in if length is None else length)
    scale = length / n_out
    w = np.zeros((n_out, n_in), np.float64)
    if scale >= 1.0:  # area: each output pixel averages the input interval it covers
        for i in range(n_out):
            lo, hi = start + i * scale, start + (i + 1) * scale
            for j in range(max(0, int(np.floor(lo))), min(n_in, int(np.ceil(hi)))):
                w[i, j] = max(0.0, min(hi, j + 1) - max(lo, j))
        w /= np.maximum(w.sum(1, keepdims=True), 1e-12)
    else:  # bilinear with half-pixel centres, clamped at the border
        for i in range(n_out):
            x = start + (i + 0.5) * scale - 0.5
            x0 = int(np.floor(x))
            f = x - x0
            for j, wt in ((x0, 1.0 - f), (x0 + 1, f)):
                w[i, min(max(j, 0), n_in - 1)] += wt
    w = w.astype(np.float32)
    w.setflags(write=False)
    return w


def resize_np(frames: np.ndarray, size: int, box: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """uint8 [..., H, W, C] -> uint8 [..., size, size, C]; `box` = (top, left, height, width)
    crops first (RandomResizedCrop)."""
    h, w = frames.shape[-3:-1]
    top, left, bh, bw = box if box is not None else (0.0, 0.0, h, w)
    ry = resize_weights(h, size, float(top), float(bh))
    rx = resize_weights(w, size, float(left), float(bw))
    out = np.einsum("oh,...hwc,pw->...opc", ry, frames.astype(np.float32), rx, optimize=True)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def resize_jnp(frames, size: int):
    """The same map in JAX (no crop): uint8 [..., H, W, C] -> uint8 [..., size, size, C]."""
    import jax.numpy as jnp

    h, w = frames.shape[-3:-1]
    if (h, w) == (size, size):
        return frames
    ry = jnp.asarray(resize_weights(h, size))
    rx = jnp.asarray(resize_weights(w, size))
    out = jnp.einsum("oh,...hwc,pw->...opc", ry, frames.astype(jnp.float32), rx)
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)
