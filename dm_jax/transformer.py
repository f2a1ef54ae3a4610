"""Control Transformer (docs/design.md, Control Transformer): pre-LN causal blocks with a cross-attention layer before
each block (Phase II "XAttn"), and a final LayerNorm.

Every attention layer sows its softmax weights ([B, heads, Lq, Lk], before dropout) into the
"intermediates" collection as `weights`; they are kept only where the caller applies the
model with that collection mutable (eval.attention reads the cross-attention layers'), so
training and acting, which do not, are unchanged."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dm_jax.dropout import Dropout

NEG_INF = -1e9


class MultiHeadAttention(nn.Module):
    """q from `x`, k/v from `kv`; q/k/v/out projections with bias; softmax / sqrt(d_head).

    `mask` is boolean and broadcastable to [B, heads, Lq, Lk]. Written out rather than
    `jax.nn.dot_product_attention` because the model puts dropout on the attention weights.
    `rows` (start, total): `x` holds rows start.. of a batch of `total` (dm_jax/dropout.py).
    """

    d_model: int
    heads: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, kv, mask=None, *, deterministic: bool = True, rows=None):
        hd = self.d_model // self.heads
        dense = lambda name: nn.DenseGeneral((self.heads, hd), dtype=self.dtype, name=name)
        q, k, v = dense("query")(x), dense("key")(kv), dense("value")(kv)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) / jnp.sqrt(hd).astype(jnp.float32)
        if mask is not None:
            logits = jnp.where(mask, logits, NEG_INF)
        weights = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        self.sow("intermediates", "weights", weights)
        if self.dropout > 0.0 and not deterministic:
            weights = Dropout(self.dropout)(weights, deterministic=False, rows=rows)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v)
        return nn.DenseGeneral(self.d_model, axis=(-2, -1), dtype=self.dtype, name="out")(out)


def gelu(x):
    """The exact GELU, x * Phi(x), written with erf: the function of `nn.gelu(x, approximate=False)`
    (which uses erfc), within float32 rounding, and about 3x cheaper on a CPU, where XLA expands
    erfc into exponentials and branches but erf into one rational polynomial."""
    return 0.5 * x * (1.0 + jax.lax.erf(x * np.sqrt(0.5).astype(x.dtype)))


class FeedForward(nn.Module):
    d_model: int
    mlp_ratio: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        h = nn.Dense(self.mlp_ratio * self.d_model, dtype=self.dtype, name="fc1")(x)
        return nn.Dense(self.d_model, dtype=self.dtype, name="fc2")(gelu(h))


class CausalBlock(nn.Module):
    d_model: int
    heads: int
    mlp_ratio: int
    dropout: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, mask, *, deterministic: bool = True, rows=None):
        drop = lambda h: Dropout(self.dropout)(h, deterministic=deterministic, rows=rows) if self.dropout else h
        h = nn.LayerNorm(dtype=self.dtype, name="ln1")(x)
        x = x + drop(
            MultiHeadAttention(self.d_model, self.heads, self.dropout, self.dtype, name="attn")(
                h, h, mask, deterministic=deterministic, rows=rows
            )
        )
        h = nn.LayerNorm(dtype=self.dtype, name="ln2")(x)
        return x + drop(FeedForward(self.d_model, self.mlp_ratio, self.dtype, name="mlp")(h))


class CrossAttention(nn.Module):
    """x = x + Attn(LN(x) -> q, prompt -> k, v); x = x + FF(LN(x)). No dropout (docs/design.md, Control Transformer)."""

    d_model: int
    heads: int
    mlp_ratio: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, prompt, prompt_mask):
        mask = prompt_mask[:, None, None, :]  # [B, 1, 1, P]: every query sees the valid prompt
        x = x + MultiHeadAttention(self.d_model, self.heads, 0.0, self.dtype, name="attn")(
            nn.LayerNorm(dtype=self.dtype, name="ln1")(x), prompt, mask
        )
        return x + FeedForward(self.d_model, self.mlp_ratio, self.dtype, name="mlp")(
            nn.LayerNorm(dtype=self.dtype, name="ln2")(x)
        )


class ControlTransformer(nn.Module):
    """[B, L, D] tokens -> [B, L, D]. With `prompt` given, cross-attention layer i runs
    before causal block i, in training and at inference alike (docs/design.md, Departures).
    `rows` (start, total): the tokens are rows start.. of a batch of `total`, run apart, whose
    dropout masks are those rows of the whole batch's (dm_jax/dropout.py)."""

    d_model: int
    layers: int
    heads: int
    mlp_ratio: int
    dropout: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, mask, prompt=None, prompt_mask=None, *, deterministic: bool = True, rows=None):
        for i in range(self.layers):
            if prompt is not None:
                x = CrossAttention(self.d_model, self.heads, self.mlp_ratio, self.dtype, name=f"xattn_{i}")(
                    x, prompt, prompt_mask
                )
            x = CausalBlock(self.d_model, self.heads, self.mlp_ratio, self.dropout, self.dtype, name=f"block_{i}")(
                x, mask, deterministic=deterministic, rows=rows
            )
        return nn.LayerNorm(dtype=self.dtype, name="ln_f")(x)
