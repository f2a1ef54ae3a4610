"""bench/train_step.py's options for image-prompted baselines: --variant, --goal-image, --set."""

import argparse

import jax
import numpy as np
import pytest

from bench.train_step import config_override, model_config, setup, synthetic_batch
from dm_jax.config import get_config
from train.loop import describe_params


def test_set_overrides_reach_the_model_and_its_encoder():
    cfg = model_config("tiny", None, "tanh", {"d_model": 128, "encoder.width": 96, "encoder.depth": 3})
    assert (cfg.d_model, cfg.encoder.width, cfg.encoder.depth, cfg.encoder.gelu) == (128, 96, 3, "tanh")
    assert cfg.layers == get_config("tiny").layers
    assert config_override("layers=4") == ("layers", 4) and config_override("tokenization=single")[1] == "single"
    with pytest.raises(argparse.ArgumentTypeError, match="KEY=VALUE"):
        config_override("layers")
    with pytest.raises(TypeError, match="no_such_field"):
        model_config("tiny", None, "exact", {"no_such_field": 1})


def test_goal_image_batch_prompts_by_image_and_text_batch_by_features():
    cfg = get_config("tiny")
    img = synthetic_batch(cfg, 3, 2, np.random.default_rng(0), goal_image=True)
    assert img["prompt_image"].shape == (3, 64, 64, 3) and img["prompt_image"].dtype == np.uint8
    assert "prompt_features" not in img
    txt = synthetic_batch(cfg, 3, 2, np.random.default_rng(0))
    assert "prompt_image" not in txt and txt["prompt_features"].shape[0] == 3


def test_a_single_phase_variant_trains_the_encoder_that_dualminds_phase_ii_freezes():
    dev = jax.local_devices()[:1]

    def encoder_trainable(variant):
        s = setup("tiny", 2, 2, False, dev, None, "exact", 5, variant=variant, goal_image=True)
        return describe_params(s["state"].params["image_encoder"], s["labels"]["image_encoder"])["trainable"]

    assert encoder_trainable("il_only") > 0
    assert encoder_trainable("dualmind") == 0
