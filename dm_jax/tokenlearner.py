"""From ViT tokens to the Control Transformer's image tokens (docs/design.md, Image tokens).

`TokenLearner` is V1.1: 196 patch tokens -> 8 learned spatial soft-pools -> Linear to D.
`SingleTokenPool` is the `/single` ablation: mean-pool -> LayerNorm -> Linear -> one token.

TokenLearner sows its spatial attention maps ([N, num_tokens, P], each summing to 1 over
the P patch positions) into the "intermediates" collection as `attention_maps`; flax
stores them only when a caller applies the model with that collection mutable
(eval.attention does), so training and acting are unchanged.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


class Pointwise(nn.Module):
    """A 1x1 convolution with `groups` channel groups, computed as one einsum over the
    channels (the parameter is nn.Conv's: kernel [1, 1, C_in / groups, C_out], so
    checkpoints are unchanged): on GPUs, cuDNN's grouped convolution spent its time in
    layout-slicing kernels, where a batched matmul is all the work there is."""

    features: int
    groups: int = 1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        *lead, c = x.shape
        g = self.groups
        if c % g or self.features % g:
            raise ValueError(f"channels {c} -> {self.features} do not split into {g} groups")
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (1, 1, c // g, self.features))
        k = kernel.reshape(c // g, g, self.features // g).astype(self.dtype)
        out = jnp.einsum("...gi,igo->...go", x.astype(self.dtype).reshape(*lead, g, c // g), k)
        return out.reshape(*lead, self.features)


class TokenLearner(nn.Module):
    """[N, P+1, C] ViT tokens (global token last) -> [N, num_tokens, D]."""

    num_tokens: int
    d_model: int
    groups: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens):
        n, p1, c = tokens.shape
        grid = int(round((p1 - 1) ** 0.5))
        if grid * grid != p1 - 1:
            raise ValueError(f"TokenLearner expects a square patch grid plus one global token, got {p1} tokens")
        fmap = tokens[:, :-1].reshape(n, grid, grid, c)  # drop the global token
        # Attention maps: LN -> 1x1 grouped conv C->C -> 1x1 conv C->num_tokens; softmax over positions.
        a = nn.LayerNorm(1e-6, dtype=self.dtype, name="norm")(fmap)
        a = Pointwise(c, self.groups, self.dtype, name="attn_conv1")(a)
        a = Pointwise(self.num_tokens, 1, self.dtype, name="attn_conv2")(a)
        a = a.reshape(n, grid * grid, self.num_tokens).transpose(0, 2, 1)
        a = jax.nn.softmax(a.astype(jnp.float32), axis=-1).astype(self.dtype)
        self.sow("intermediates", "attention_maps", a)
        # Features: the un-normalised map through its own 1x1 grouped conv.
        f = Pointwise(c, self.groups, self.dtype, name="feat_conv")(fmap).reshape(n, grid * grid, c)
        pooled = jnp.einsum("nkp,npc->nkc", a, f)
        return nn.Dense(self.d_model, dtype=self.dtype, name="proj")(pooled)


class SingleTokenPool(nn.Module):
    """[N, P+1, C] -> [N, 1, D]: the single-state-token ablation."""

    d_model: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens):
        x = jnp.mean(tokens, axis=1, keepdims=True)
        x = nn.LayerNorm(1e-6, dtype=self.dtype, name="norm")(x)
        return nn.Dense(self.d_model, dtype=self.dtype, name="proj")(x)
