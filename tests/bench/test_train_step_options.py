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


def test_a_data_row_times_the_update_fed_by_the_real_loader(tmp_path):
    from bench.train_step import bench_one
    from dm_jax.data.synthetic import write_synthetic_dataset

    data = str(tmp_path / "ds")
    write_synthetic_dataset(data, num_episodes=4, seed=0, frame_size=0)
    r = bench_one("tiny", 2, 4, False, 2, jax.local_devices()[:1], "state_only", variant="il_only", data=data)
    ld = r["loader"]
    assert ld["dataset"] == data and len(ld["round_ms"]["loader"]) == ld["rounds"]
    assert ld["loader_samples_per_s"] > 0 and ld["synthetic_samples_per_s"] > 0
    assert ld["loader_vs_synthetic"] == pytest.approx(ld["synthetic_step_ms"] / ld["loader_step_ms"])
    assert r["row_peak_rss_mb"] > 0 and len(r["load_avg_1min"]) == 2


def test_step_levers_compares_configs_in_one_process(capsys):
    from bench import step_levers

    step_levers.main(
        ["--preset", "tiny", "--batch", "4", "--steps", "1", "--rounds", "1", "--configs", "default", "slices=1"]
    )
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("phase 2 (dualmind), batch 4")
    assert [line.split()[0] for line in lines[1:]] == ["default", "slices=1"]
    with pytest.raises(SystemExit, match="not default"):
        step_levers.main(["--preset", "tiny", "--batch", "4", "--configs", "fast"])
