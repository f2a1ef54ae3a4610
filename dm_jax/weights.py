"""Converters from PyTorch ViT checkpoints to our Flax image encoder (dm_jax/vit.py).

Two source layouts:
- MultiMAE-B (what DualMind starts from): `input_adapters.rgb.proj.{weight,bias}` (patch
  conv), `input_adapters.rgb.pos_emb` [1, C, g, g] (fixed sin-cos buffer), `global_tokens`
  [1, n, C] (appended after the patches), `encoder.{i}.{norm1,attn.qkv,attn.proj,norm2,
  mlp.fc1,mlp.fc2}`; the other input adapters and the decoders are ignored.
- timm `vit_base_patch16_224`: `patch_embed.proj`, `cls_token`, `pos_embed` [1, 1+N, C]
  (learned, the class token's entry first), `blocks.{i}.…`, `norm`, `head` (both ignored: we
  have no final LayerNorm, docs/design.md, Image encoder). The class token plays our global token: attention is
  order-free, so moving it after the patches changes nothing, and its position embedding
  is folded into the token itself.

Position tables of another grid size are resized bicubically to ours. A state dict is a
mapping of names to numpy arrays (or torch tensors); `load_state_dict` reads `.pth`/`.pt`
(torch, if installed), `.npz` and `.safetensors` (if installed) files. Nothing here
downloads anything.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from typing import Any

import numpy as np

from dm_jax.config import EncoderConfig


class WeightError(ValueError):
    pass


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor
        x = x.detach().cpu().float().numpy()
    return np.asarray(x, np.float32)


def load_state_dict(path: str) -> dict[str, np.ndarray]:
    """A checkpoint file -> {name: float32 array}; `model`/`state_dict` wrappers unwrapped."""
    if not os.path.exists(path):
        raise WeightError(f"weights file {path} does not exist")
    if path.endswith(".npz"):
        try:  # allow_pickle=False: an object array (a pickle) is refused, never executed
            with np.load(path, allow_pickle=False) as z:
                sd = {k: z[k] for k in z.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise WeightError(f"{path}: not a .npz of numeric arrays ({type(e).__name__}: {e})") from None
    elif path.endswith(".safetensors"):
        try:
            from safetensors.numpy import load_file
        except ImportError as e:
            raise WeightError(f"{path}: reading .safetensors needs the safetensors package") from e
        try:
            sd = load_file(path)
        except Exception as e:  # the Rust reader raises its own SafetensorError for a damaged file
            raise WeightError(f"{path}: not a readable .safetensors file ({type(e).__name__}: {e})") from None
    else:
        try:
            import torch
        except ImportError as e:
            raise WeightError(f"{path}: reading a PyTorch checkpoint needs torch (pip install torch==2.13.0)") from e
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise WeightError(f"cannot read PyTorch checkpoint {path}: {e}") from e
    for key in ("model", "state_dict", "module"):
        if isinstance(sd, Mapping) and key in sd and isinstance(sd[key], Mapping):
            sd = sd[key]
    if not isinstance(sd, Mapping):
        raise WeightError(f"{path}: holds a {type(sd).__name__}, not a state dict (names -> arrays)")
    out = {}
    for k, v in sd.items():
        try:
            out[k] = _np(v)
        except (TypeError, ValueError) as e:
            raise WeightError(f"{path}: entry {k!r} is not a numeric array ({e})") from None
    return out


def resize_pos_embed(table: np.ndarray, grid: int) -> np.ndarray:
    """[g*g, C] position table -> [grid*grid, C] (bicubic, as timm's resample_abs_pos_embed)."""
    import jax
    import jax.numpy as jnp

    g = int(round(table.shape[0] ** 0.5))
    if g * g != table.shape[0]:
        raise WeightError(f"position table of {table.shape[0]} entries is not a square grid")
    if g == grid:
        return table
    out = jax.image.resize(jnp.asarray(table.reshape(g, g, -1)), (grid, grid, table.shape[1]), "cubic")
    return np.asarray(out).reshape(grid * grid, -1)


def _blocks(sd: Mapping[str, np.ndarray], prefix: str, cfg: EncoderConfig) -> dict[str, Any]:
    def lin(name):
        return {"kernel": sd[f"{name}.weight"].T, "bias": sd[f"{name}.bias"]}

    def ln(name):
        return {"scale": sd[f"{name}.weight"], "bias": sd[f"{name}.bias"]}

    out = {}
    for i in range(cfg.depth):
        p = f"{prefix}{i}"
        out[f"blocks_{i}"] = {
            "norm1": ln(f"{p}.norm1"),
            "norm2": ln(f"{p}.norm2"),
            "attn": {"qkv": lin(f"{p}.attn.qkv"), "proj": lin(f"{p}.attn.proj")},
            "fc1": lin(f"{p}.mlp.fc1"),
            "fc2": lin(f"{p}.mlp.fc2"),
        }
    return out


def _patch(sd, name) -> dict[str, np.ndarray]:
    w = sd[f"{name}.weight"]  # [C_out, 3, p, p] -> flax [p, p, 3, C_out]
    return {"kernel": w.transpose(2, 3, 1, 0), "bias": sd[f"{name}.bias"]}


def _check(sd: Mapping[str, np.ndarray], required: list[str], cfg: EncoderConfig, what: str, width: int) -> None:
    missing = [k for k in required if k not in sd]
    if missing:
        raise WeightError(
            f"not a {what} state dict: missing {', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}"
        )
    if width != cfg.width:
        raise WeightError(f"{what} checkpoint has width {width}, the encoder config has width {cfg.width}")


def from_timm(sd: Mapping[str, Any], cfg: EncoderConfig) -> dict[str, Any]:
    sd = {k: _np(v) for k, v in sd.items()}
    req = ["patch_embed.proj.weight", "cls_token", "pos_embed"] + [f"blocks.{cfg.depth - 1}.attn.qkv.weight"]
    _check(sd, req, cfg, "timm ViT", sd.get("cls_token", np.zeros((1, 1, cfg.width))).shape[-1])
    if f"blocks.{cfg.depth}.attn.qkv.weight" in sd:
        raise WeightError(f"timm ViT checkpoint has more than the config's {cfg.depth} blocks")
    pos = sd["pos_embed"][0]
    params = {
        "patch_embed": _patch(sd, "patch_embed.proj"),
        "pos_embed": resize_pos_embed(pos[1:], cfg.grid)[None],
        "global_token": (sd["cls_token"][0, 0] + pos[0])[None, None],
    }
    params.update(_blocks(sd, "blocks.", cfg))
    return params


def from_multimae(sd: Mapping[str, Any], cfg: EncoderConfig) -> dict[str, Any]:
    sd = {k: _np(v) for k, v in sd.items()}
    req = ["input_adapters.rgb.proj.weight", "global_tokens", f"encoder.{cfg.depth - 1}.attn.qkv.weight"]
    _check(sd, req, cfg, "MultiMAE", sd.get("global_tokens", np.zeros((1, 1, cfg.width))).shape[-1])
    if f"encoder.{cfg.depth}.attn.qkv.weight" in sd:
        raise WeightError(f"MultiMAE checkpoint has more than the config's {cfg.depth} blocks")
    if sd["global_tokens"].shape[1] != 1:
        raise WeightError(f"MultiMAE checkpoint has {sd['global_tokens'].shape[1]} global tokens; the model uses one")
    params = {"patch_embed": _patch(sd, "input_adapters.rgb.proj"), "global_token": sd["global_tokens"][:, :1]}
    if "input_adapters.rgb.pos_emb" in sd:
        pe = sd["input_adapters.rgb.pos_emb"][0]  # [C, g, g]
        params["pos_embed"] = resize_pos_embed(pe.reshape(pe.shape[0], -1).T, cfg.grid)[None]
    else:
        from dm_jax.vit import sincos_2d

        params["pos_embed"] = sincos_2d(cfg.grid, cfg.width)[None]
    params.update(_blocks(sd, "encoder.", cfg))
    return params


def detect_layout(sd: Mapping[str, Any]) -> str:
    if "input_adapters.rgb.proj.weight" in sd:
        return "multimae"
    if "patch_embed.proj.weight" in sd and "cls_token" in sd:
        return "timm"
    raise WeightError(
        "unrecognised ViT checkpoint: expected MultiMAE (input_adapters.rgb.*) or "
        "timm (patch_embed.*, cls_token) parameter names"
    )


def convert_encoder(sd: Mapping[str, Any], cfg: EncoderConfig) -> dict[str, Any]:
    layout = detect_layout(sd)
    return from_multimae(sd, cfg) if layout == "multimae" else from_timm(sd, cfg)


def load_encoder_into(params: dict, path: str, cfg: EncoderConfig) -> dict:
    """`params` with its image encoder replaced by the converted checkpoint at `path`;
    every converted array must match the shape already in `params`."""
    import jax

    new = convert_encoder(load_state_dict(path), cfg)
    cur = params["image_encoder"]
    flat_cur = dict(jax.tree_util.tree_flatten_with_path(cur)[0])
    flat_new = dict(jax.tree_util.tree_flatten_with_path(new)[0])
    if set(flat_cur) != set(flat_new):
        extra = sorted(map(jax.tree_util.keystr, set(flat_new) - set(flat_cur)))
        miss = sorted(map(jax.tree_util.keystr, set(flat_cur) - set(flat_new)))
        raise WeightError(f"{path}: converted encoder does not match the model (missing {miss[:3]}, extra {extra[:3]})")
    for k, v in flat_new.items():
        if tuple(v.shape) != tuple(flat_cur[k].shape):
            raise WeightError(
                f"{path}: {jax.tree_util.keystr(k)} has shape {tuple(v.shape)}, the model "
                f"expects {tuple(flat_cur[k].shape)}"
            )
    return dict(params, image_encoder=jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), new))
