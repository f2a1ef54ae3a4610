"""The prompt-encoder command-line options, shared by the trainers and the evaluators."""

from __future__ import annotations

import argparse
import dataclasses

from dm_jax.prompts.encoders import DEFAULT_TEXT_ENCODER, TEXT_ENCODERS


def add_prompt_args(ap: argparse.ArgumentParser, *, training: bool = False) -> None:
    """--prompt-encoder / --clip-weights / --prompt-cache, and for a trainer (`training`) the
    settings a checkpoint then fixes, --clip-act and --prompt-pooled. Each defaults to None:
    a trainer's TrainConfig default, an evaluator's "as the checkpoint records"."""
    ap.add_argument(
        "--prompt-encoder",
        choices=TEXT_ENCODERS,
        default=None,
        help="frozen text-prompt encoder: minilm (all-MiniLM-L6-v2, offline), clip (CLIP ViT-B/16 text tower; "
        f"needs --clip-weights), hashed-words (no semantics; tests); training's default {DEFAULT_TEXT_ENCODER}, "
        "an evaluator's the checkpoint's",
    )
    ap.add_argument(
        "--clip-weights",
        default=None,
        metavar="PATH",
        help="OpenAI CLIP / open_clip ViT-B/16 checkpoint (.pt/.pth/.safetensors) you have; also encodes "
        "goal images (without it the model's own frozen Phase I encoder does, with a warning)",
    )
    if training:
        ap.add_argument(
            "--clip-act",
            choices=["quick_gelu", "gelu"],
            default=None,
            help="CLIP MLP activation: quick_gelu (OpenAI's weights) or gelu (open_clip's non-quickgelu "
            "ViT-B-16 trainings)",
        )
        ap.add_argument(
            "--prompt-pooled",
            action="store_true",
            default=None,
            help="one pooled prompt token (the original's) instead of the token sequence",
        )
    ap.add_argument(
        "--prompt-cache",
        default=None,
        metavar="DIR",
        help="prompt feature cache (default: <first dataset>/prompt_cache)",
    )


@dataclasses.dataclass(frozen=True)
class PromptOptions:
    """An evaluator's prompt-encoder settings (the flags add_prompt_args gives it): None, as
    the checkpoint records."""

    prompt_encoder: str | None = None
    clip_weights: str | None = None
    prompt_cache: str | None = None
