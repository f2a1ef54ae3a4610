"""eval.prompt_use: teacher-forced BC of a checkpoint with its own, another window's and a
blank prompt."""

import json

import jax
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


def write_discrete_action_dataset(root, n: int):
    """Maze-domain episodes (goal-image prompts) whose actions are ImageNav's four, drawn at random."""
    import dataclasses

    from dm_jax.data import DatasetWriter
    from dm_jax.data.synthetic import episode_seed, make_episode
    from dm_jax.tokenize import habitat_action

    rng = np.random.default_rng(0)
    with DatasetWriter(root) as w:
        for i in range(n):
            ep = make_episode(episode_seed(0, i), frame_size=64, max_len=10)
            acts = habitat_action(rng.integers(0, 4, len(ep.action))).astype(np.float32)
            w.append(dataclasses.replace(ep, domain="maze", prompt_text=None, action=acts))


def test_scores_split_by_the_experts_action_add_up_to_the_whole(tmp_path, capsys):
    """On ImageNav data each prompt row is split by the expert's action; scored over one batch,
    the step-weighted mean of the per-action accuracies is the row's accuracy, and the steps
    counted are the batch's valid steps."""
    from dm_jax.agent import Agent
    from dm_jax.objectives import loss_fn
    from eval.prompt_use import habitat_action_classes, training_batches

    data = str(tmp_path / "discrete")
    write_discrete_action_dataset(data, 6)
    run(tcfg(tmp_path / "il", data, phase=2, steps=3, ckpt_every=3, variant="il_only"))
    rows = main(["--checkpoint", str(tmp_path / "il"), "--data", data, "--batches", "1", "--batch-size", "8"])
    assert "BC accuracy by the expert's action" in capsys.readouterr().out
    agent = Agent.load(str(tmp_path / "il"))
    (batch,) = training_batches(agent, [data], 1, 8, 0)
    valid = int(np.asarray(batch["step_mask"]).sum())
    for r in rows.values():
        by = r["by_action"]
        assert set(by) <= {"STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"} and len(by) >= 2
        assert sum(v["steps"] for v in by.values()) == valid
        weighted = sum(v["accuracy"] * v["steps"] for v in by.values()) / valid
        assert weighted == pytest.approx(r["accuracy"], abs=1e-6)

    # score_mask narrows what the BC metrics average over, not what the trunk sees: one scored
    # step gives an accuracy of 0 or 1, the full mask the unmasked figures.
    model, obj = agent.model, agent.objective
    one = lambda b: loss_fn(agent.params, b, jax.random.PRNGKey(0), model=model, obj=obj, train=False)[1]  # noqa: E731
    plain = one(batch)
    full = one(dict(batch, score_mask=batch["step_mask"]))
    assert float(full["bc_acc"]) == pytest.approx(float(plain["bc_acc"])) and float(full["loss_bc"]) == pytest.approx(
        float(plain["loss_bc"])
    )
    first = np.zeros(batch["step_mask"].shape, bool)
    first[np.unravel_index(np.argmax(np.asarray(batch["step_mask"])), first.shape)] = True
    single = float(one(dict(batch, score_mask=jnp.asarray(first)))["bc_acc"])
    assert single in (0.0, 1.0)
    assert habitat_action_classes(batch).shape == batch["step_mask"].shape
