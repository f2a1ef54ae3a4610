"""The prompt-encoder command-line options, shared by the trainers and the evaluators."""

from __future__ import annotations

import argparse

from dm_jax.prompts.encoders import DEFAULT_TEXT_ENCODER, TEXT_ENCODERS


def add_prompt_args(ap: argparse.ArgumentParser, *, defaults: bool = True) -> None:
    """--prompt-encoder / --clip-weights / --clip-act / --prompt-pooled / --prompt-cache
    (the evaluators pass `defaults=False`: None means "as the checkpoint records", and the
    settings a checkpoint fixes, --clip-act and --prompt-pooled, are not offered)."""
    ap.add_argument(
        "--prompt-encoder",
        choices=TEXT_ENCODERS,
        default=DEFAULT_TEXT_ENCODER if defaults else None,
        help="frozen text-prompt encoder: minilm (all-MiniLM-L6-v2, offline; the default), clip (CLIP "
        "ViT-B/16 text tower; needs --clip-weights), hashed-words (no semantics; tests)",
    )
    ap.add_argument(
        "--clip-weights",
        default=None,
        metavar="PATH",
        help="OpenAI CLIP / open_clip ViT-B/16 checkpoint (.pt/.pth/.safetensors) you have; also encodes "
        "goal images (without it the model's own frozen Phase I encoder does, with a warning)",
    )
    if defaults:
        ap.add_argument(
            "--clip-act",
            choices=["quick_gelu", "gelu"],
            default="quick_gelu",
            help="CLIP MLP activation: quick_gelu (OpenAI's weights) or gelu (open_clip's non-quickgelu "
            "ViT-B-16 trainings)",
        )
        ap.add_argument(
            "--prompt-pooled",
            action="store_true",
            help="one pooled prompt token (the original's) instead of the token sequence",
        )
    ap.add_argument(
        "--prompt-cache",
        default=None,
        metavar="DIR",
        help="prompt feature cache (default: <first dataset>/prompt_cache)",
    )
