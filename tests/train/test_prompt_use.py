"""eval.prompt_use: teacher-forced BC of a checkpoint with its own, another window's and a
blank prompt."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from eval.prompt_use import main, prompt_variants
from tests.train.test_feature_cache import tcfg, write_goal_image_dataset
from train.loop import run


def test_prompt_variants_move_only_the_prompt():
    b = {
        "prompt_image": jnp.arange(3 * 2 * 2 * 3, dtype=jnp.uint8).reshape(3, 2, 2, 3) + 1,
        "prompt_image_mask": jnp.array([True, False, True]),
        "action": jnp.arange(6.0).reshape(3, 2),
    }
    v = prompt_variants(b)
    assert set(v) == {"own", "other", "blank"}
    assert v["own"] is b
    np.testing.assert_array_equal(v["other"]["prompt_image"][1], b["prompt_image"][0])
    np.testing.assert_array_equal(v["other"]["prompt_image_mask"], [True, True, False])
    np.testing.assert_array_equal(v["other"]["action"], b["action"])
    assert not np.asarray(v["blank"]["prompt_image"]).any()
    np.testing.assert_array_equal(v["blank"]["action"], b["action"])
    text = {"prompt_features": jnp.arange(6.0).reshape(3, 2, 1), "prompt_mask": jnp.ones((3, 2), bool)}
    assert set(prompt_variants(text)) == {"own", "other"}  # no blank text prompt


def test_cli_scores_a_phase2_run_and_refuses_phase1(tmp_path, capsys):
    data = str(tmp_path / "goals")
    write_goal_image_dataset(data, 6)
    run(tcfg(tmp_path / "p1", data, phase=1, steps=2, ckpt_every=2))
    run(tcfg(tmp_path / "p2", data, phase=2, steps=2, ckpt_every=2, init_from=str(tmp_path / "p1")))
    out = tmp_path / "use.json"
    args = ["--checkpoint", str(tmp_path / "p2"), "--data", data, "--batches", "2", "--batch-size", "4"]
    rows = main(args + ["--json", str(out)])
    assert set(rows) == {"own", "other", "blank"}
    assert all(0.0 <= r["accuracy"] <= 1.0 and np.isfinite(r["loss_bc"]) for r in rows.values())
    assert json.loads(out.read_text())["rows"] == rows
    assert "| blank |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="error: .*Phase I"):
        main(["--checkpoint", str(tmp_path / "p1"), "--data", data])
