"""CLIP (ViT image tower + causal text tower) in Flax, and a converter from OpenAI CLIP /
open_clip state dicts.

Layout (OpenAI's, which open_clip keeps for its `ViT-B-16`):
  image: conv1 (patch conv, no bias) -> [class_embedding; patches] + positional_embedding
         -> ln_pre -> resblocks -> ln_post (every token) -> pooled = class token @ proj
  text:  token_embedding + positional_embedding -> resblocks (causal mask) -> ln_final
         -> pooled = the EOT token (the largest id of the row) @ text_projection
  resblock: x + attn(ln_1(x)); x + c_proj(act(c_fc(ln_2(x)))), attn = one fused in_proj
  [3W, W] + out_proj; LayerNorm eps 1e-5; act = QuickGELU (x * sigmoid(1.702 x), OpenAI's
  weights) or exact GELU (open_clip's non-`quickgelu` configs). The state dict cannot tell
  the two apart, so `act` is a setting (default quick_gelu, right for OpenAI's ViT-B/16).

Returned per input: `pooled` (embed_dim, 512 for ViT-B/16; not normalised), `tokens` (the
per-token features after the final LayerNorm: image patches [196, 768], text tokens
[77, 512]) and `mask` (text: positions up to and including EOT; image: all patches).

Weights come only from a file the user has (`--clip-weights PATH`: .pt/.pth (also
OpenAI's TorchScript archives), .safetensors or .npz); nothing is downloaded.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
import zipfile
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dm_jax.weights import WeightError, _np, load_state_dict

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
ACTS = ("quick_gelu", "gelu")


@dataclasses.dataclass(frozen=True)
class CLIPConfig:
    embed_dim: int = 512
    image_size: int = 224
    patch_size: int = 16
    vision_width: int = 768
    vision_layers: int = 12
    vision_heads: int = 12
    context: int = 77
    vocab_size: int = 49408
    text_width: int = 512
    text_heads: int = 8
    text_layers: int = 12
    act: str = "quick_gelu"

    def __post_init__(self):
        if self.act not in ACTS:
            raise WeightError(f"CLIP act must be one of {', '.join(ACTS)}; got {self.act!r}")
        if self.vision_width % self.vision_heads or self.text_width % self.text_heads:
            raise WeightError("CLIP widths must be divisible by their head counts")
        if self.image_size % self.patch_size:
            raise WeightError("CLIP image_size must be a multiple of patch_size")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size


VIT_B_16 = CLIPConfig()


def _act(name: str):
    if name == "quick_gelu":
        return lambda x: x * jax.nn.sigmoid(1.702 * x)
    return lambda x: jax.nn.gelu(x, approximate=False)


class ResBlock(nn.Module):
    width: int
    heads: int
    act: str

    @nn.compact
    def __call__(self, x, mask=None):  # x [N, L, W]; mask bool [L, L] (True = may attend)
        n, length, w = x.shape
        hd = w // self.heads
        h = nn.LayerNorm(epsilon=1e-5, name="ln_1")(x)
        qkv = nn.Dense(3 * w, name="in_proj")(h).reshape(n, length, 3, self.heads, hd)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        s = jnp.einsum("nqhd,nkhd->nhqk", q, k) / np.sqrt(hd).astype(np.float32)
        if mask is not None:
            s = jnp.where(mask, s, -jnp.inf)
        a = jnp.einsum("nhqk,nkhd->nqhd", jax.nn.softmax(s, axis=-1), v).reshape(n, length, w)
        x = x + nn.Dense(w, name="out_proj")(a)
        h = nn.LayerNorm(epsilon=1e-5, name="ln_2")(x)
        h = nn.Dense(w, name="c_proj")(_act(self.act)(nn.Dense(4 * w, name="c_fc")(h)))
        return x + h


class VisionTower(nn.Module):
    cfg: CLIPConfig

    @nn.compact
    def __call__(self, pixels):  # float32 [N, S, S, 3], CLIP-normalised
        c = self.cfg
        x = nn.Conv(
            c.vision_width,
            (c.patch_size, c.patch_size),
            (c.patch_size, c.patch_size),
            padding="VALID",
            use_bias=False,
            name="conv1",
        )(pixels)
        n = x.shape[0]
        x = x.reshape(n, -1, c.vision_width)
        cls = self.param("class_embedding", nn.initializers.normal(0.02), (c.vision_width,))
        pos = self.param("positional_embedding", nn.initializers.normal(0.01), (c.grid * c.grid + 1, c.vision_width))
        x = jnp.concatenate([jnp.broadcast_to(cls, (n, 1, c.vision_width)), x], axis=1) + pos
        x = nn.LayerNorm(epsilon=1e-5, name="ln_pre")(x)
        for i in range(c.vision_layers):
            x = ResBlock(c.vision_width, c.vision_heads, c.act, name=f"resblocks_{i}")(x)
        x = nn.LayerNorm(epsilon=1e-5, name="ln_post")(x)
        proj = self.param("proj", nn.initializers.normal(0.02), (c.vision_width, c.embed_dim))
        return x[:, 0] @ proj, x[:, 1:]


class TextTower(nn.Module):
    cfg: CLIPConfig

    @nn.compact
    def __call__(self, ids):  # int32 [N, context]
        c = self.cfg
        length = ids.shape[1]
        x = nn.Embed(c.vocab_size, c.text_width, name="token_embedding")(ids)
        pos = self.param("positional_embedding", nn.initializers.normal(0.01), (c.context, c.text_width))
        x = x + pos[:length]
        causal = jnp.tril(jnp.ones((length, length), bool))
        for i in range(c.text_layers):
            x = ResBlock(c.text_width, c.text_heads, c.act, name=f"resblocks_{i}")(x, causal)
        x = nn.LayerNorm(epsilon=1e-5, name="ln_final")(x)
        eot = jnp.argmax(ids, axis=-1)
        proj = self.param("text_projection", nn.initializers.normal(0.02), (c.text_width, c.embed_dim))
        pooled = x[jnp.arange(x.shape[0]), eot] @ proj
        mask = jnp.arange(length)[None] <= eot[:, None]
        return pooled, x, mask


def normalise_images(images):
    """uint8 [N, H, W, 3] -> CLIP-normalised float32 (resized to the tower's size by the caller)."""
    x = jnp.asarray(images).astype(jnp.float32) / 255.0
    return (x - jnp.asarray(CLIP_MEAN, jnp.float32)) / jnp.asarray(CLIP_STD, jnp.float32)


@functools.partial(jax.jit, static_argnums=0)
def encode_image(cfg: CLIPConfig, params, images):
    """Pure: params["visual"], uint8 [N, H, W, 3] -> dict(pooled [N, E], tokens [N, P, Wv], mask [N, P])."""
    from dm_jax.image_ops import resize_jnp

    images = jnp.asarray(images)
    if images.dtype != jnp.uint8:
        raise ValueError(f"CLIP images must be uint8 [N, H, W, 3], got {images.dtype}")
    pixels = normalise_images(resize_jnp(images, cfg.image_size))
    pooled, tokens = VisionTower(cfg).apply({"params": params}, pixels)
    return dict(pooled=pooled, tokens=tokens, mask=jnp.ones(tokens.shape[:2], bool))


@functools.partial(jax.jit, static_argnums=0)
def encode_text(cfg: CLIPConfig, params, ids):
    """Pure: params["text"], int32 [N, context] -> dict(pooled [N, E], tokens [N, L, Wt], mask [N, L])."""
    pooled, tokens, mask = TextTower(cfg).apply({"params": params}, jnp.asarray(ids, jnp.int32))
    return dict(pooled=pooled, tokens=tokens, mask=mask)


def init_clip(cfg: CLIPConfig, rng) -> dict:
    """Random parameters of both towers (tests; real use converts a checkpoint)."""
    kv, kt = jax.random.split(rng)
    s = cfg.image_size
    vis = VisionTower(cfg).init(kv, jnp.zeros((1, s, s, 3), jnp.float32))["params"]
    txt = TextTower(cfg).init(kt, jnp.zeros((1, cfg.context), jnp.int32))["params"]
    return {"visual": vis, "text": txt}


# ------------------------------------------------------------------ conversion
def _strip_prefix(sd: Mapping[str, Any]) -> dict:
    """Drops a wrapper prefix every key carries (DDP's `module.`, `model.`, `clip.`)."""
    sd = dict(sd)
    changed = True
    while changed and sd:
        changed = False
        for p in ("module.", "model.", "clip."):
            if all(k.startswith(p) for k in sd):
                sd = {k[len(p) :]: v for k, v in sd.items()}
                changed = True
    return sd


def _count_blocks(sd, prefix: str) -> int:
    idx = {int(m.group(1)) for k in sd for m in [re.match(re.escape(prefix) + r"(\d+)\.", k)] if m}
    if not idx:
        return 0
    if idx != set(range(max(idx) + 1)):
        raise WeightError(f"CLIP state dict: blocks under {prefix} are not numbered 0..{max(idx)}")
    return max(idx) + 1


def infer_config(sd: Mapping[str, Any], act: str = "quick_gelu", heads: tuple[int, int] | None = None) -> CLIPConfig:
    """The architecture from the shapes. Head counts are not in a state dict: `heads`
    (vision, text), else width / 64 (OpenAI's and open_clip's convention)."""
    need = [
        "visual.conv1.weight",
        "visual.class_embedding",
        "visual.positional_embedding",
        "visual.proj",
        "token_embedding.weight",
        "positional_embedding",
        "text_projection",
        "ln_final.weight",
    ]
    missing = [k for k in need if k not in sd]
    if missing:
        hint = ""
        if any(k.startswith(("vision_model.", "text_model.")) for k in sd):
            hint = " (this looks like a Hugging Face transformers CLIPModel; convert it to the OpenAI/open_clip layout)"
        elif any(k.startswith("visual.trunk.") for k in sd):
            hint = " (a timm-trunk open_clip model; only the OpenAI ViT layout is supported)"
        raise WeightError(
            f"not an OpenAI CLIP / open_clip ViT state dict: missing {', '.join(missing[:4])}"
            f"{' …' if len(missing) > 4 else ''}{hint}"
        )
    conv = sd["visual.conv1.weight"]
    vw, patch = int(conv.shape[0]), int(conv.shape[-1])
    n_pos = int(sd["visual.positional_embedding"].shape[0]) - 1
    grid = int(round(n_pos**0.5))
    if grid * grid != n_pos:
        raise WeightError(f"CLIP visual.positional_embedding has {n_pos + 1} rows: not 1 + a square grid")
    tw = int(sd["ln_final.weight"].shape[0])
    vh, th = heads if heads is not None else (max(1, vw // 64), max(1, tw // 64))
    return CLIPConfig(
        embed_dim=int(sd["text_projection"].shape[1]),
        image_size=grid * patch,
        patch_size=patch,
        vision_width=vw,
        vision_layers=_count_blocks(sd, "visual.transformer.resblocks."),
        vision_heads=vh,
        context=int(sd["positional_embedding"].shape[0]),
        vocab_size=int(sd["token_embedding.weight"].shape[0]),
        text_width=tw,
        text_heads=th,
        text_layers=_count_blocks(sd, "transformer.resblocks."),
        act=act,
    )


def _convert_blocks(sd, prefix: str, n: int) -> dict:
    def lin(name):
        return {"kernel": sd[f"{name}.weight"].T, "bias": sd[f"{name}.bias"]}

    def ln(name):
        return {"scale": sd[f"{name}.weight"], "bias": sd[f"{name}.bias"]}

    out = {}
    for i in range(n):
        p = f"{prefix}{i}"
        try:
            out[f"resblocks_{i}"] = {
                "ln_1": ln(f"{p}.ln_1"),
                "ln_2": ln(f"{p}.ln_2"),
                "in_proj": {"kernel": sd[f"{p}.attn.in_proj_weight"].T, "bias": sd[f"{p}.attn.in_proj_bias"]},
                "out_proj": lin(f"{p}.attn.out_proj"),
                "c_fc": lin(f"{p}.mlp.c_fc"),
                "c_proj": lin(f"{p}.mlp.c_proj"),
            }
        except KeyError as e:
            raise WeightError(f"CLIP state dict: block {p} is missing {e.args[0]}") from None
    return out


def convert_clip(sd: Mapping[str, Any], cfg: CLIPConfig | None = None, *, act: str = "quick_gelu"):
    """OpenAI / open_clip state dict -> (CLIPConfig, {"visual": ..., "text": ...}) float32.
    `cfg`, when given, must match the architecture read off the shapes."""
    sd = _strip_prefix(sd)
    found = infer_config(
        sd, act if cfg is None else cfg.act, None if cfg is None else (cfg.vision_heads, cfg.text_heads)
    )
    if cfg is not None and cfg != found:
        diffs = [
            f"{f.name}: {getattr(cfg, f.name)!r} != {getattr(found, f.name)!r}"
            for f in dataclasses.fields(cfg)
            if getattr(cfg, f.name) != getattr(found, f.name)
        ]
        raise WeightError(
            f"CLIP checkpoint does not match the requested config (requested != file): {'; '.join(diffs)}"
        )
    cfg = found
    if cfg.vision_layers == 0 or cfg.text_layers == 0:
        raise WeightError(
            "CLIP state dict has no transformer blocks (visual.transformer.resblocks.* / transformer.resblocks.*)"
        )
    sd = {k: _np(v) for k, v in sd.items() if hasattr(v, "shape") and np.ndim(v) > 0 or k == "logit_scale"}
    ln = lambda name: {"scale": sd[f"{name}.weight"], "bias": sd[f"{name}.bias"]}
    try:
        visual = {
            "conv1": {"kernel": sd["visual.conv1.weight"].transpose(2, 3, 1, 0)},
            "class_embedding": sd["visual.class_embedding"],
            "positional_embedding": sd["visual.positional_embedding"],
            "ln_pre": ln("visual.ln_pre"),
            "ln_post": ln("visual.ln_post"),
            "proj": sd["visual.proj"],
        }
        text = {
            "token_embedding": {"embedding": sd["token_embedding.weight"]},
            "positional_embedding": sd["positional_embedding"],
            "ln_final": ln("ln_final"),
            "text_projection": sd["text_projection"],
        }
    except KeyError as e:
        raise WeightError(f"CLIP state dict is missing {e.args[0]}") from None
    visual.update(_convert_blocks(sd, "visual.transformer.resblocks.", cfg.vision_layers))
    text.update(_convert_blocks(sd, "transformer.resblocks.", cfg.text_layers))
    params = {"visual": visual, "text": text}
    _check_shapes(cfg, params)
    return cfg, params


def _check_shapes(cfg: CLIPConfig, params) -> None:
    want = jax.eval_shape(lambda: init_clip(cfg, jax.random.PRNGKey(0)))
    got_flat = dict(jax.tree_util.tree_flatten_with_path(params)[0])
    for path, leaf in jax.tree_util.tree_flatten_with_path(want)[0]:
        key = jax.tree_util.keystr(path)
        if path not in got_flat:
            raise WeightError(f"converted CLIP parameters lack {key}")
        if tuple(got_flat[path].shape) != tuple(leaf.shape):
            raise WeightError(
                f"CLIP parameter {key} has shape {tuple(got_flat[path].shape)}, the architecture "
                f"read from the file expects {tuple(leaf.shape)}"
            )


def _is_torchscript(path: str) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as z:
        return any(n.endswith("constants.pkl") or "/code/" in n for n in z.namelist())


def load_clip_state_dict(path: str) -> dict[str, np.ndarray]:
    """A CLIP checkpoint file -> {name: float32 array}. OpenAI's released `.pt` files are
    TorchScript archives, read through torch.jit (needs torch)."""
    if not os.path.isfile(path):
        raise WeightError(f"CLIP weights file {path} does not exist")
    if path.endswith((".pt", ".pth", ".bin")) and _is_torchscript(path):
        try:
            import torch
        except ImportError as e:
            raise WeightError(
                f"{path} is a TorchScript archive; reading it needs torch (pip install torch==2.13.0)"
            ) from e
        try:
            sd = torch.jit.load(path, map_location="cpu").state_dict()
        except Exception as e:
            raise WeightError(f"cannot read TorchScript CLIP checkpoint {path}: {e}") from e
        return {k: _np(v) for k, v in sd.items()}
    return load_state_dict(path)


def load_clip(path: str, act: str = "quick_gelu", cfg: CLIPConfig | None = None):
    """(CLIPConfig, params) from a file (`cfg`: the expected architecture, if known)."""
    sd = load_clip_state_dict(path)
    try:
        return convert_clip(sd, cfg, act=act)
    except WeightError as e:
        raise WeightError(f"{path}: {e}") from None
