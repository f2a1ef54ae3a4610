"""ViT image encoder (docs/design.md, Image encoder): the MultiMAE-B RGB encoder layout.

Patch embedding (a strided conv, as MultiMAE's RGB input adapter) plus a fixed (frozen)
2-D sin-cos position embedding, one learned global token appended AFTER the patches, pre-LayerNorm
blocks with qkv bias, and no final LayerNorm. Parameter names mirror timm/MultiMAE
(`qkv`, `proj`, `fc1`, `fc2`, `norm1`, `norm2`) so weight conversion is a rename.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dm_jax.config import EncoderConfig

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def sincos_2d(grid: int, width: int) -> np.ndarray:
    """MAE's fixed 2-D sin-cos position embedding, [grid*grid, width].

    Half the channels encode the row, half the column; each half is [sin, cos] over
    width/4 frequencies with temperature 10000.
    """
    if width % 4:
        raise ValueError(f"sin-cos position embedding needs width divisible by 4, got {width}")
    omega = 1.0 / 10000 ** (np.arange(width // 4, dtype=np.float64) / (width / 4.0))
    ys, xs = np.meshgrid(np.arange(grid, dtype=np.float64), np.arange(grid, dtype=np.float64), indexing="ij")

    def encode(pos):
        out = pos.reshape(-1)[:, None] * omega[None]
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    # MAE order: the first half from the w (column) coordinate, the second from h.
    return np.concatenate([encode(xs), encode(ys)], axis=1).astype(np.float32)


def normalize_frames(frames: jax.Array) -> jax.Array:
    """uint8 RGB [..., H, W, 3] -> float32 ImageNet-normalised."""
    x = frames.astype(jnp.float32) / 255.0
    return (x - IMAGENET_MEAN) / IMAGENET_STD


def attention_implementation():
    """The attention backend asked for by DM_JAX_ATTENTION: cudnn (cuDNN's fused flash
    attention, NVIDIA only, 16-bit), pallas (JAX's Pallas/Triton flash kernel,
    `pallas_attention`), lean (`lean_attention`: XLA's kernels, score tensors stored in the
    compute dtype), xla (jax.nn.dot_product_attention's XLA path); unset: None, and
    `resolve_attention` chooses. Read at trace time, so a benchmark can compare backends in
    one process."""
    impl = os.environ.get("DM_JAX_ATTENTION") or None
    if impl not in (None, "xla", "cudnn", "pallas", "lean"):
        raise ValueError(f"DM_JAX_ATTENTION must be xla, cudnn, pallas or lean, got {impl!r}")
    return impl


def cudnn_attention_available(dtype, head_dim: int) -> bool:
    """Whether cuDNN's fused attention can run here: a CUDA GPU of compute capability 8.0
    or later (Ampere, Hopper, ...), a 16-bit compute dtype and a head dimension that is a
    multiple of 8 up to 128 (JAX's own checks in jax._src.cudnn)."""
    if jnp.dtype(dtype) not in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
        return False
    if head_dim % 8 or head_dim > 128 or jax.default_backend() != "gpu":
        return False
    device = jax.local_devices()[0]
    capability = getattr(device, "compute_capability", None)
    if not capability or "cuda" not in getattr(device.client, "platform_version", "").lower():
        return False
    return tuple(int(x) for x in str(capability).split(".")[:2]) >= (8, 0)


def resolve_attention(dtype, head_dim: int) -> str:
    """The encoder's attention backend: DM_JAX_ATTENTION if set, else cuDNN's fused kernel
    where it can run (it made the paper Phase I step 1.6x faster than XLA's attention on an
    H100, docs/performance.md), else XLA's."""
    impl = attention_implementation()
    if impl is not None:
        return impl
    return "cudnn" if cudnn_attention_available(dtype, head_dim) else "xla"


def attention_pad_multiple() -> int:
    """DM_JAX_ATTENTION_PAD: the multiple the cuDNN path pads the 197 tokens to (default 8,
    i.e. 200 tokens, measured on an H100; every encoder matmul runs on the padded rows, so
    256 would cost 30% more of them. JAX's own check only needs an even length when
    training with a bias)."""
    value = os.environ.get("DM_JAX_ATTENTION_PAD", "8")
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"DM_JAX_ATTENTION_PAD must be a positive integer, got {value!r}")
    return int(value)


def cudnn_attention(q, k, v, valid_tokens: int):
    """cuDNN's fused attention on a sequence the encoder has already padded (`ViTEncoder`
    pads its 197 tokens once, not in every layer): only the first `valid_tokens` are
    attended to, and the padded queries come back as zeros. A module-level function so a
    CPU test can stand XLA in for cuDNN."""
    lens = jnp.full((q.shape[0],), valid_tokens, jnp.int32)
    return jax.nn.dot_product_attention(
        q, k, v, implementation="cudnn", query_seq_lengths=lens, key_value_seq_lengths=lens
    )


def pallas_attention(q, k, v, block: int = 128):
    """Flash attention through JAX's Pallas (Triton) kernel, which reads q, k, v in the
    [B, T, H, hd] layout the qkv projection writes (no transposes) and never stores the
    T x T scores. The kernel needs T to be a multiple of its block: the tokens are padded
    and the padding is put in its own segment (segment ids), so real tokens never attend to
    it; the padded rows are cut off. Off the GPU the kernel runs in Pallas' interpreter
    (slow; for tests)."""
    from jax.experimental.pallas.ops.gpu.attention import mha

    b, n, _, hd = q.shape
    pad = -n % block
    q, k, v = (jnp.pad(t, ((0, 0), (0, pad), (0, 0), (0, 0))) for t in (q, k, v))
    segments = jnp.broadcast_to((jnp.arange(n + pad) < n).astype(jnp.int32), (b, n + pad))
    out = mha(q, k, v, segments, sm_scale=hd**-0.5, interpret=jax.default_backend() != "gpu")
    return out[:, :n]


@jax.custom_vjp
def lean_attention(q, k, v):
    """Softmax attention on XLA's own kernels with every T x T tensor stored in the
    compute dtype. jax.nn.dot_product_attention's XLA path writes the scores in float32 and
    keeps float32 probabilities for the backward, so under bf16 the [B, heads, 197, 197]
    tensors move twice the bytes they need; here the scores come out of the matmul in the
    input dtype (accumulated in float32 inside it), the softmax runs in float32 inside one
    fusion, and only bf16 probabilities are kept. The hand-written backward uses
    rowsum(dP * P) = rowsum(dO * O) (as flash attention does), so no float32 T x T tensor
    is ever stored either way. q, k, v: [B, T, H, hd]; q is scaled before the product
    (T x hd elements instead of T x T)."""
    return _lean_forward(q, k, v)[0]


def _lean_forward(q, k, v):
    scale = jnp.asarray(q.shape[-1] ** -0.5, q.dtype)
    scores = jnp.einsum("btnh,bsnh->bnts", q * scale, k, preferred_element_type=jnp.float32).astype(q.dtype)
    probs = jax.nn.softmax(scores.astype(jnp.float32), axis=-1).astype(q.dtype)
    out = jnp.einsum("bnts,bsnh->btnh", probs, v, preferred_element_type=jnp.float32).astype(q.dtype)
    return out, (q, k, v, probs, out)


def _lean_backward(residuals, d_out):
    q, k, v, probs, out = residuals
    f32 = jnp.float32
    scale = q.shape[-1] ** -0.5
    d_v = jnp.einsum("bnts,btnh->bsnh", probs, d_out, preferred_element_type=f32).astype(v.dtype)
    d_probs = jnp.einsum("btnh,bsnh->bnts", d_out, v, preferred_element_type=f32).astype(q.dtype)
    row = jnp.einsum("btnh,btnh->bnt", d_out.astype(f32), out.astype(f32))[..., None]
    d_scores = (probs.astype(f32) * (d_probs.astype(f32) - row) * scale).astype(q.dtype)
    d_q = jnp.einsum("bnts,bsnh->btnh", d_scores, k, preferred_element_type=f32).astype(q.dtype)
    d_k = jnp.einsum("bnts,btnh->bsnh", d_scores, q, preferred_element_type=f32).astype(k.dtype)
    return d_q, d_k, d_v


lean_attention.defvjp(_lean_forward, _lean_backward)


class ViTAttention(nn.Module):
    width: int
    heads: int
    dtype: Any = jnp.float32
    valid_tokens: int | None = None  # set when the sequence carries padding (cuDNN path)
    attention: str = "xla"  # resolve_attention's choice, made once by the encoder

    @nn.compact
    def __call__(self, x):
        b, n, _ = x.shape
        hd = self.width // self.heads
        qkv = nn.Dense(3 * self.width, dtype=self.dtype, name="qkv")(x)
        q, k, v = jnp.split(qkv.reshape(b, n, 3, self.heads, hd), 3, axis=2)
        impl = self.attention
        q, k, v = q[:, :, 0], k[:, :, 0], v[:, :, 0]
        if impl == "pallas":  # q, k, v are already in the compute dtype (the qkv Dense's)
            out = pallas_attention(q, k, v).astype(x.dtype)
        elif impl == "lean":
            out = lean_attention(q, k, v).astype(x.dtype)
        elif impl == "cudnn":
            # cuDNN's fused kernel is 16-bit only and refuses 197-token sequences: the encoder
            # has padded them (valid_tokens)
            q, k, v = (t.astype(jnp.bfloat16) for t in (q, k, v))
            valid = n if self.valid_tokens is None else self.valid_tokens
            try:
                out = cudnn_attention(q, k, v, valid)
            except (NotImplementedError, RuntimeError) as err:  # JAX's trace-time checks
                if attention_implementation() == "cudnn":
                    raise  # asked for by name: say why it cannot run
                # chosen automatically (resolve_attention): XLA's attention on the same tokens
                logging.getLogger(__name__).warning("cuDNN attention refused (%s); using XLA's", err)
                lens = jnp.full((b,), valid, jnp.int32)
                out = jax.nn.dot_product_attention(
                    q, k, v, implementation="xla", query_seq_lengths=lens, key_value_seq_lengths=lens
                )
            out = out.astype(x.dtype)
        else:
            out = jax.nn.dot_product_attention(q, k, v, implementation="xla").astype(x.dtype)
        return nn.Dense(self.width, dtype=self.dtype, name="proj")(out.reshape(b, n, self.width))


class ViTBlock(nn.Module):
    width: int
    heads: int
    mlp_ratio: int
    eps: float
    dtype: Any = jnp.float32
    approximate_gelu: bool = False
    valid_tokens: int | None = None
    attention: str = "xla"

    @nn.compact
    def __call__(self, x):
        x = x + ViTAttention(self.width, self.heads, self.dtype, self.valid_tokens, self.attention, name="attn")(
            nn.LayerNorm(self.eps, dtype=self.dtype, name="norm1")(x)
        )
        h = nn.LayerNorm(self.eps, dtype=self.dtype, name="norm2")(x)
        h = nn.Dense(self.mlp_ratio * self.width, dtype=self.dtype, name="fc1")(h)
        h = nn.gelu(h, approximate=self.approximate_gelu)
        return x + nn.Dense(self.width, dtype=self.dtype, name="fc2")(h)


class PatchEmbed(nn.Module):
    """The stride-p p x p convolution of ViT's patch embedding, computed as one matmul over
    flattened patches (the same parameters as nn.Conv: kernel [p, p, 3, width], bias): XLA
    runs a 3-channel strided convolution far below matmul speed on GPUs.
    [N, S, S, 3] -> [N, (S/p)^2, width]."""

    width: int
    patch: int
    dtype: Any = jnp.float32
    kernel_init: Any = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x):
        p = self.patch
        n, s, _, c = x.shape
        g = s // p
        kernel = self.param("kernel", self.kernel_init, (p, p, c, self.width))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.width,))
        patches = x.reshape(n, g, p, g, p, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, g * g, p * p * c)
        out = patches @ kernel.reshape(p * p * c, self.width).astype(self.dtype)
        return out + bias.astype(self.dtype)


class ViTEncoder(nn.Module):
    """uint8 frames [N, S, S, 3] -> tokens [N, num_patches + 1, width] (global token last).

    Goal conditioning (ModelConfig.goal_fusion), computed by the caller: `patch_add` [N,
    num_patches, width] is added to the patch embedding (the goal image's channels' share of a
    patch embedding over the concatenated channels); `film` [N, depth, 2, width] scales and
    shifts each block's output, x * (1 + gamma) + beta."""

    cfg: EncoderConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, frames, patch_add=None, film=None):
        cfg = self.cfg
        if frames.shape[-3:] != (cfg.image_size, cfg.image_size, 3):
            raise ValueError(f"encoder expects frames [..., {cfg.image_size}, {cfg.image_size}, 3], got {frames.shape}")
        x = normalize_frames(frames).astype(self.dtype)
        x = PatchEmbed(cfg.width, cfg.patch_size, self.dtype, name="patch_embed")(x)
        if patch_add is not None:
            x = x + patch_add.astype(self.dtype)
        n = x.shape[0]
        # A parameter only so that converted checkpoints can bring their own (MultiMAE's
        # buffer, timm's learned table); initialised to the fixed sin-cos code and always
        # frozen (objectives.trainable_labels): a fixed code (docs/design.md, Image encoder).
        pos = self.param("pos_embed", lambda *_: jnp.asarray(sincos_2d(cfg.grid, cfg.width))[None])
        x = x + pos.astype(self.dtype)
        global_token = self.param("global_token", nn.initializers.truncated_normal(0.02), (1, 1, cfg.width))
        x = jnp.concatenate([x, jnp.broadcast_to(global_token.astype(self.dtype), (n, 1, cfg.width))], axis=1)
        tokens = x.shape[1]
        # cuDNN's fused attention needs a padded sequence: pad once here rather than in each
        # of the 12 layers (the per-layer pads and slices cost ~14 ms a Phase I step on an
        # H100 for Pallas' 256). The padded rows stay finite (LayerNorm of zeros is its
        # bias), are never attended to, and are cut off at the end.
        attention = resolve_attention(self.dtype, cfg.width // cfg.heads)
        pad = -tokens % attention_pad_multiple() if attention == "cudnn" else 0
        x = jnp.pad(x, ((0, 0), (0, pad), (0, 0)))
        for i in range(cfg.depth):
            x = ViTBlock(
                cfg.width,
                cfg.heads,
                cfg.mlp_ratio,
                cfg.layernorm_eps,
                self.dtype,
                approximate_gelu=cfg.gelu == "tanh",
                valid_tokens=tokens if attention == "cudnn" else None,
                attention=attention,
                name=f"blocks_{i}",
            )(x)
            if film is not None:
                x = x * (1 + film[:, i, 0, None].astype(self.dtype)) + film[:, i, 1, None].astype(self.dtype)
        return x[:, :tokens]
