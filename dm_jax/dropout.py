"""Dropout whose masks are bit for bit those of `flax.linen.Dropout`, computed faster on a CPU.

`nn.Dropout` draws its mask as `jax.random.bernoulli(key, keep, shape)`: Threefry-2x32 over a
counter per element (JAX's partitionable scheme: counter (0, i) for element i, the two output
words xor-ed), then `uniform < keep`. JAX lowers Threefry on the CPU as a rolled loop of 5
steps, each a pass over the whole array; here the same 20 rounds are written out as plain
uint32 arithmetic, which XLA fuses into one vectorised loop (about 8x less CPU time a random
word on the 2-core CPU). The comparison is done on the integers: `uniform` is `(bits >> 9) *
2**-23` exactly, so `uniform < keep` is `(bits >> 9) < ceil(keep * 2**23)`.

Where the key is not a Threefry key (another `jax_default_prng_impl`, a typed key of another
implementation) or JAX's non-partitionable Threefry scheme is configured, `bernoulli_mask`
calls `jax.random.bernoulli` itself, so the mask is always JAX's.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _rotl(x, d: int):
    return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def threefry2x32(k1, k2, x0, x1):
    """The Threefry-2x32 block cipher (20 rounds), elementwise on uint32 arrays: JAX's hash."""
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = x0 ^ _rotl(x1, r)
        x0, x1 = x0 + ks[(i + 1) % 3], x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def _raw_threefry_key(key):
    """The uint32[2] data of a Threefry key, or None where `key` is of another implementation."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if "threefry" not in str(jax.random.key_impl(key)):
            return None
        return jax.random.key_data(key)
    if key.dtype != jnp.uint32 or key.shape != (2,) or jax.config.jax_default_prng_impl != "threefry2x32":
        return None
    return key


def random_bits(key, shape, offset: int = 0) -> jax.Array | None:
    """Elements offset.. of `jax.random.bits(key, (offset + prod(shape),), uint32)`, shaped `shape`,
    for a Threefry key (JAX's bits of a larger array that holds these as its trailing rows);
    None where that is not the scheme."""
    raw = _raw_threefry_key(key)
    size = math.prod(shape)
    if raw is None or not jax.config.jax_threefry_partitionable or offset + size >= 2**32:
        return None
    lo = (lax.iota(jnp.uint32, size) + np.uint32(offset)).reshape(shape)
    b0, b1 = threefry2x32(raw[0], raw[1], jnp.zeros_like(lo), lo)
    return b0 ^ b1


def bernoulli_mask(key, keep: float, shape, rows: tuple[int, int] | None = None) -> jax.Array:
    """`jax.random.bernoulli(key, keep, shape)`, bit for bit, for 0 < keep < 1. With `rows` = (start,
    total): rows start.. of that mask for shape (total, *shape[1:]), as many as shape[0]."""
    shape = tuple(shape)
    if not shape:
        raise ValueError("bernoulli_mask: the mask needs at least one axis")
    start, total = rows if rows is not None else (0, shape[0])
    if start < 0 or start + shape[0] > total:
        raise ValueError(f"rows {rows}: {shape[0]} rows from row {start} are not a slice of {total} rows")
    bits = random_bits(key, shape, start * math.prod(shape[1:]))
    if bits is None:
        return jax.random.bernoulli(key, keep, (total, *shape[1:]))[start : start + shape[0]]
    threshold = math.ceil(float(np.float32(keep)) * 2**23)
    return (bits >> np.uint32(9)) < np.uint32(threshold)


class Dropout(nn.Dropout):
    """`nn.Dropout` (same name, same key from `make_rng`, same mask) with `bernoulli_mask`.

    `rows` = (start, total) says that `inputs` holds rows start.. of a batch of `total` rows (a
    slice the caller runs apart): its mask is then those rows of the whole batch's mask."""

    @nn.compact
    def __call__(self, inputs, deterministic: bool | None = None, rng=None, rows: tuple[int, int] | None = None):
        deterministic = nn.merge_param("deterministic", self.deterministic, deterministic)
        if self.rate == 0.0 or deterministic:
            return inputs
        if self.rate == 1.0:
            return jnp.zeros_like(inputs)
        keep = 1.0 - self.rate
        if rng is None:
            rng = self.make_rng(self.rng_collection)
        shape = [1 if d in self.broadcast_dims else n for d, n in enumerate(inputs.shape)]
        rows = None if 0 in self.broadcast_dims else rows  # one mask row serves every row
        mask = jnp.broadcast_to(bernoulli_mask(rng, keep, shape, rows), inputs.shape)
        return lax.select(mask, inputs / keep, jnp.zeros_like(inputs))
