"""Loader batch -> the arrays the loss reads (host side): the model's keys kept, text prompts
looked up in their table, goal images turned into CLIP features or left for the model's own
frozen encoder. Shared by the trainer and the evaluators that score training windows."""

from __future__ import annotations

import numpy as np

from dm_jax.config import ModelConfig
from dm_jax.objectives import Objective
from dm_jax.prompts import PromptEncoder, TextPromptTable

MODEL_KEYS = (
    "image",
    "image_tokens",
    "state",
    "action",
    "timestep",
    "step_mask",
    "prompt_image",
    "prompt_image_mask",
    "prompt_image_features",
    "prompt_features",
    "prompt_mask",
)


def fused_goal_images(batch: dict, cfg: ModelConfig) -> np.ndarray:
    """The goal images a goal-fused image encoder reads beside every frame (goal_fusion early /
    film): the loader's prompt_image, which a feature cache's batches do not carry."""
    if "image_tokens" in batch or "prompt_image" not in batch:
        raise ValueError(
            f"goal_fusion {cfg.goal_fusion} conditions every frame's features on the goal image: the batch needs "
            f"the frames and prompt_image, not cached features (train without --feature-cache)"
        )
    return batch["prompt_image"]


def prepare_batch(
    batch: dict,
    obj: Objective,
    cfg: ModelConfig,
    text_table: TextPromptTable | None,
    encoder: PromptEncoder | None = None,
) -> dict:
    """Loader batch -> the arrays the loss reads: text prompts looked up on the host; goal
    images replaced by their cached CLIP features when `encoder` has CLIP weights (else left
    for the model's own frozen encoder, announced once by a warning, or, from a feature
    cache, given as that encoder's cached goal features). A goal-fused model (goal_fusion early /
    film) also gets the goal images as `goal_image`, for its image encoder."""
    out = {k: batch[k] for k in MODEL_KEYS if k in batch}
    if cfg.fuses_goal and obj.uses_prompt:
        out["goal_image"] = fused_goal_images(batch, cfg)
    if not cfg.uses_images:
        out.pop("image", None)
        out.pop("image_tokens", None)
        out.pop("prompt_image", None)
    clip_images = encoder is not None and encoder.image is not None
    if obj.uses_prompt and cfg.uses_images and "goal_features" in batch and not clip_images:
        # the model's own frozen encoder's output for the goal image, read from the feature cache
        out["prompt_image_features"] = batch["goal_features"]
        out.pop("prompt_image", None)
        out.setdefault("prompt_image_mask", np.asarray(batch["domain"]) == 1)
        if encoder is not None and np.asarray(out["prompt_image_mask"]).any():
            encoder.note_goal_images()
    if not obj.uses_prompt:
        for k in ("prompt_image", "prompt_image_mask", "prompt_image_features", "prompt_features", "prompt_mask"):
            out.pop(k, None)
        return out
    if "prompt_image" in out and "prompt_image_mask" not in out:
        out["prompt_image_mask"] = np.asarray(batch["domain"]) == 1  # goal images: the maze domain
    if encoder is not None and "prompt_image" in out:
        if encoder.image is not None:  # every batch, so the batch structure (and the jitted step) stays fixed
            out["prompt_image_features"], _ = encoder.encode_images(out.pop("prompt_image"))
        elif np.asarray(out["prompt_image_mask"]).any():
            encoder.note_goal_images()
    if text_table is not None and "prompt_id" in batch and len(text_table.texts):
        out["prompt_features"], out["prompt_mask"] = text_table.lookup(batch["prompt_id"])
    return out
