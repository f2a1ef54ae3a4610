"""Maze expert collection into the dataset format, and the batched ImageNav evaluation."""

import jax
import numpy as np
import pytest

from dm_jax import tokenize
from dm_jax.agent import Agent
from dm_jax.config import get_config
from dm_jax.data import EpisodeDataset
from dm_jax.model import init_params
from dm_jax.objectives import get_objective
from dm_jax.prompts import build_prompt_encoder
from envs.maze import NUM_ACTIONS, MazeConfig, MazeEnv, episode_metrics, expert_action, motion
from envs.maze.collect import MOVES, collect, executed_actions, preset_scenes
from eval import report
from eval.habitat import episode_keys, episode_records, policy_keys
from eval.rollout import (
    decoy_goal_images,
    episode_streams,
    expert_policy,
    model_policy,
    random_policy,
    run_episodes,
    run_episodes_pooled,
)

SCENES = ("Convoy", "Beach")


def test_collect_writes_resumes_and_is_deterministic(tmp_path):
    out = tmp_path / "maze"
    s = collect(str(out), SCENES, 2, seed=0, batch=8, progress=False)
    assert all(v["episodes"] == 2 for v in s["scenes"].values())
    ds = EpisodeDataset(out)
    assert len(ds) == 4 and ds.domain == "maze" and ds.frame_size == (224, 224)
    ep = ds.episode(0)
    assert ep.frames.shape == (len(ep.action), 224, 224, 3) and not ep.state.any()
    discrete = np.rint(ep.action[:, 0] * 5).astype(int)
    assert np.allclose(tokenize.habitat_action(discrete), ep.action)
    assert discrete[-1] == 0 and (discrete[:-1] != 0).all()  # one STOP, at the end
    assert ep.success[-1] and not ep.success[:-1].any()
    assert ep.prompt_image.shape == (224, 224, 3)
    # Resume: one more episode per scene; the first two stay as they were.
    collect(str(out), SCENES, 3, seed=0, batch=8, progress=False)
    ds = EpisodeDataset(out)
    assert len(ds) == 6
    np.testing.assert_array_equal(ds.episode(0).action, ep.action)
    # The same episodes as an uninterrupted collection of 3 per scene.
    fresh = tmp_path / "fresh"
    collect(str(fresh), SCENES, 3, seed=0, batch=8, progress=False)
    a = sorted(
        (m["task"], m["seed"], len(EpisodeDataset(out).episode(i).action))
        for i, m in enumerate(EpisodeDataset(out).meta(i) for i in range(6))
    )
    b = sorted(
        (m["task"], m["seed"], len(EpisodeDataset(fresh).episode(i).action))
        for i, m in enumerate(EpisodeDataset(fresh).meta(i) for i in range(6))
    )
    assert a == b


def test_noisy_expert_moves_off_path_and_keeps_the_expert_labels(tmp_path):
    """executed_actions swaps in a random move (never STOP) with probability `noise`, each
    step's draw a function of its episode's key and step alone; the collected episodes then
    walk longer paths than the noiseless expert's, start from the same views with the same
    labels, record their noise, and a folder of one noise refuses a resume with another."""
    expert = jax.numpy.full((64,), motion.STOP, jax.numpy.int32)
    keys = jax.vmap(lambda i: jax.random.PRNGKey(i))(jax.numpy.arange(64))
    steps = jax.numpy.arange(64, dtype=jax.numpy.int32)
    np.testing.assert_array_equal(executed_actions(expert, keys, steps, 0.0), expert)
    noisy = np.asarray(executed_actions(expert, keys, steps, 0.5))
    swapped = noisy != motion.STOP
    assert 10 < swapped.sum() < 54 and set(noisy[swapped]) <= set(MOVES)
    np.testing.assert_array_equal(np.asarray(executed_actions(expert[:5], keys[:5], steps[:5], 0.5)), noisy[:5])

    clean, rough = tmp_path / "clean", tmp_path / "rough"
    collect(str(clean), SCENES, 3, seed=0, batch=8, difficulty="medium", progress=False)
    collect(str(rough), SCENES, 3, seed=0, batch=8, difficulty="medium", noise=0.3, progress=False)
    a, b = EpisodeDataset(clean), EpisodeDataset(rough)
    paths = [sum(d.meta(i)["extra"]["path_length"] for i in range(6)) for d in (a, b)]
    assert paths[1] > paths[0]
    assert all(b.meta(i)["extra"]["expert_noise"] == 0.3 for i in range(6))
    by_key = lambda d: {(d.meta(i)["task"], d.meta(i)["seed"]): d.episode(i) for i in range(6)}
    ea, eb = by_key(a), by_key(b)
    for k in set(ea) & set(eb):
        np.testing.assert_array_equal(ea[k].frames[0], eb[k].frames[0])
        np.testing.assert_array_equal(ea[k].action[0], eb[k].action[0])
    with pytest.raises(ValueError, match="expert noise 0.3, not 0.0"):
        collect(str(rough), SCENES, 4, seed=0, batch=8, difficulty="medium", progress=False)


def test_collect_presets_and_errors():
    assert preset_scenes("tiny") == ("Convoy", "Beach", "Cooperstown", "Eagerville")
    assert len(preset_scenes("habitat50k")) == 72 + 61 + 800 + 4
    assert len(preset_scenes("ood100")) == 5
    with pytest.raises(ValueError, match="valid"):
        preset_scenes("habitat1m")


def test_evaluate_expert_beats_random_on_the_same_episodes():
    env = MazeEnv.from_names(SCENES)
    recs = episode_records(
        env,
        [expert_policy(env, expert_action), random_policy(NUM_ACTIONS)],
        episodes=3,
        seeds=2,
        difficulties=("easy", "hard"),
    )
    assert len(recs) == 2 * 2 * 2 * 3 * 2
    exp = [r for r in recs if r["policy"] == "expert"]
    rnd = [r for r in recs if r["policy"] == "random"]
    assert np.mean([r["success"] for r in exp]) >= 0.9
    assert np.mean([r["spl"] for r in exp]) > np.mean([r["spl"] for r in rnd])
    # Same episodes for both: the same (scene, difficulty, seed) multiset.
    key = lambda r: (r["scene"], r["difficulty"], r["seed"])
    assert sorted(map(key, exp)) == sorted(map(key, rnd))
    # first_seed: seed 1 alone gives seed 1's episodes of the two-seed run
    later = episode_records(
        env, [random_policy(NUM_ACTIONS)], episodes=3, seeds=1, difficulties=("easy", "hard"), first_seed=1
    )
    assert later == [r for r in rnd if r["seed"] == 1]
    with pytest.raises(ValueError, match="first_seed"):
        episode_records(env, [random_policy(NUM_ACTIONS)], episodes=1, seeds=1, first_seed=-1)


def micro_agent() -> Agent:
    """An untrained one-layer IL-only agent of the tiny preset (goal images through its own encoder)."""
    cfg = get_config("tiny", layers=1, encoder={"depth": 1})
    return Agent(
        cfg,
        init_params(cfg, jax.random.PRNGKey(0)),
        get_objective("il_only", 2),
        encoder=build_prompt_encoder("hashed-words", hashed_dim=cfg.text_prompt_dim),
    )


def test_model_policy_runs_in_the_maze():
    """An Agent in the jitted maze rollout, its goal images encoded by the model's own encoder
    (no CLIP weights), greedy and sampled."""
    agent = micro_agent()
    env = MazeEnv.from_names(SCENES, MazeConfig(max_steps=8))
    for greedy in (True, False):
        recs = episode_records(
            env, [model_policy(agent, env, greedy=greedy)], episodes=2, seeds=1, difficulties=("easy",)
        )
        assert len(recs) == 4 and all(0.0 <= r["spl"] <= 1.0 for r in recs)


def test_decoy_goals_are_other_goals_of_the_same_scene_and_band():
    """The decoy prompt of an episode is the goal view of another episode of its scene and
    band, drawn from its own key: it differs from the episode's own goal, it is the same
    whichever episodes share the batch, and the model's decoy row is scored at the own goal."""
    env = MazeEnv.from_names(SCENES)
    keys = jax.numpy.concatenate([episode_keys(0, name, 1, 3) for name in SCENES])
    scenes = jax.numpy.repeat(jax.numpy.arange(2), 3)
    states = jax.vmap(env.reset)(keys, scenes, jax.numpy.full((6,), 1))
    init_keys, _ = episode_streams(policy_keys(keys))
    own = np.asarray(jax.vmap(env.goal_image)(states))
    decoys = np.asarray(decoy_goal_images(env, states, init_keys))
    assert decoys.shape == own.shape
    assert all(not np.array_equal(d, o) for d, o in zip(decoys, own))
    half = jax.tree.map(lambda x: x[3:], states)
    assert np.array_equal(np.asarray(decoy_goal_images(env, half, init_keys[3:])), decoys[3:])

    agent = micro_agent()
    small = MazeEnv.from_names(SCENES, MazeConfig(max_steps=6))
    policies = [model_policy(agent, small), model_policy(agent, small, decoy_goals=True)]
    recs = episode_records(small, policies, episodes=2, seeds=1, difficulties=("easy",))
    assert sorted({r["policy"] for r in recs}) == ["model", "model (decoy goals)"]
    assert all(r["steps"] <= 6 and r["stopped"] in (0.0, 1.0) for r in recs)


def test_sampled_evaluation_does_not_depend_on_the_batch():
    """Each episode's reset and sampled actions come from its own key: --batch 3 and
    --batch 8 give the same per-episode results, for the model sampling its softmax and for
    the random policy."""
    agent = micro_agent()
    env = MazeEnv.from_names(SCENES[:1], MazeConfig(max_steps=12))
    policies = [model_policy(agent, env, greedy=False), random_policy(NUM_ACTIONS)]
    run = lambda batch: episode_records(
        env, policies, episodes=3, seeds=1, difficulties=("easy", "medium"), batch=batch
    )
    three, eight = run(3), run(8)
    assert len(three) == 2 * 6 and three == eight
    # The draws differ between episodes (a per-episode key, not one shared stream).
    assert len({r["distance_to_goal"] for r in three if r["policy"] == "random"}) > 1


def test_pooled_slots_give_each_episode_what_a_lock_step_batch_gives():
    """run_episodes_pooled on fewer slots than episodes (each slot refilled with the next
    episode when its own ends) returns, per episode, the final metrics that one lock-step
    batch of all of them (run_episodes) gives: the same keys, the same step counts."""
    agent = micro_agent()
    env = MazeEnv.from_names(SCENES[:1], MazeConfig(max_steps=10))
    keys = policy_keys(episode_keys(0, SCENES[0], 0, 6))
    states = jax.vmap(env.reset)(episode_keys(0, SCENES[0], 0, 6), jax.numpy.zeros(6, int), jax.numpy.zeros(6, int))
    metrics = lambda st: episode_metrics(st, env.config.success_distance)
    for pol in (random_policy(NUM_ACTIONS), model_policy(agent, env, greedy=False)):
        lock = jax.device_get(metrics(run_episodes(env, pol, states, keys)))
        assert len(set(lock["steps"].tolist())) > 1  # episodes of different lengths: slots are refilled unevenly
        for slots in (1, 2, 6, 9):
            pooled = jax.device_get(run_episodes_pooled(env, pol, states, keys, slots, metrics))
            for k in ("steps", "distance_to_goal", "path_length", "called_stop", "success"):
                np.testing.assert_array_equal(pooled[k], lock[k], err_msg=f"{pol.name}, {slots} slots: {k}")


def test_report_mean_and_std_over_seeds():
    recs = [
        dict(policy="p", scene="A", difficulty="easy", seed=s, success=v, spl=v / 2)
        for s, vals in ((0, (1, 1, 0, 0)), (1, (1, 1, 1, 1)))
        for v in vals
    ]
    rows = report.aggregate(recs, ("policy", "scene", "difficulty"), ("success", "spl"))
    assert rows[0]["success"] == pytest.approx(0.75) and rows[0]["success_std"] == pytest.approx(0.25)
    assert rows[0]["spl"] == pytest.approx(0.375) and rows[-1]["scene"] == "overall"
    md = report.markdown(rows, ("policy", "scene", "difficulty"), ("success", "spl"))
    assert "0.750 ± 0.250" in md


def test_cli_outputs_and_errors(tmp_path, capsys):
    import json
    import subprocess
    import sys

    from eval.habitat import main as eval_main

    rows = eval_main(
        [
            "--scenes",
            "Convoy",
            "--episodes",
            "2",
            "--seeds",
            "2",
            "--difficulties",
            "easy",
            "--json",
            str(tmp_path / "r.json"),
            "--markdown",
            str(tmp_path / "r.md"),
            "--video",
            str(tmp_path / "v.gif"),
            "--video-episodes",
            "2",
        ]
    )
    from PIL import Image

    gif = Image.open(tmp_path / "v.gif")
    assert gif.size == (2 * 224, 2 * 224) and gif.n_frames > 3  # [obs | goal] per episode row
    assert [r["policy"] for r in rows] == ["expert", "expert", "random", "random"]
    data = json.load(open(tmp_path / "r.json"))
    assert data["rows"][0]["episodes"] == 4 and data["greedy"] is True
    assert "| expert | Convoy | easy |" in open(tmp_path / "r.md").read()
    for cmd in (
        ["-m", "eval.habitat", "--scenes", "Atlantis", "--episodes", "1"],
        ["-m", "envs.maze.collect", "--out", str(tmp_path / "x"), "--scenes", "Atlantis"],
        ["-m", "eval.habitat", "--checkpoint", str(tmp_path / "none")],
    ):
        res = subprocess.run([sys.executable, *cmd], capture_output=True, text=True)
        assert res.returncode != 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
        assert "Atlantis" in res.stderr or "does not exist" in res.stderr
