"""envs/gym_envs.py: Gymnasium vector envs over native Meta-World and the maze. Gymnasium's
own env checker passes on a single-env view of each, and the vector envs reset the episodes
that ended (next-step auto-reset) or those a reset_mask names, leaving the others alone."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, VectorEnv

from envs.gym_envs import MazeVectorEnv, MetaWorldVectorEnv, SingleEnv
from envs.maze import STOP, TURN_LEFT
from envs.metaworld.registry import ALL_TASKS
from envs.metaworld.variations import eval_variations

pytestmark = pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is:UserWarning")


def test_metaworld_single_env_passes_gymnasiums_checker():
    env = SingleEnv(MetaWorldVectorEnv("reach-v3", 1, autoreset_mode=AutoresetMode.DISABLED, threads=1))
    check_env(env, skip_render_check=True)
    env.close()


def test_maze_single_env_passes_gymnasiums_checker():
    env = SingleEnv(MazeVectorEnv(1, scenes="Convoy", image_size=16, autoreset_mode=AutoresetMode.DISABLED))
    check_env(env, skip_render_check=True)


def test_metaworld_vector_env_resets_ended_episodes_on_the_next_step():
    envs = MetaWorldVectorEnv("reach-v3", 2, max_steps=2, threads=1)
    assert isinstance(envs, VectorEnv) and envs.observation_space.shape == (2, 39)
    obs0, _ = envs.reset(seed=3)
    assert obs0 in envs.observation_space and not np.allclose(obs0[0, -3:], obs0[1, -3:])
    act = np.tile(np.array([0.3, 0.1, -0.2, 1.0], np.float32), (2, 1))
    _, r1, term, trunc, info = envs.step(act)
    assert not (term | trunc).any() and np.all(r1 > 0) and info["success"].shape == (2,)
    _, _, term, trunc, _ = envs.step(act)
    assert trunc.all() and not term.any()  # the 2-step horizon truncates; no success stop asked for
    obs3, r3, term, trunc, _ = envs.step(act)  # the next step starts new episodes, ignoring the action
    assert not (term | trunc).any() and (r3 == 0).all()
    assert not np.allclose(obs3[:, -3:], obs0[:, -3:])  # new placements drawn
    obs4, r4, _, _, _ = envs.step(act)
    assert (r4 > 0).all() and not np.allclose(obs4, obs3)
    # a reset_mask starts env 0 again and leaves env 1 where it is
    kept, _ = envs.reset(options={"reset_mask": np.array([True, False])})
    np.testing.assert_array_equal(kept[1], obs4[1])
    assert not np.allclose(kept[0], obs4[0])
    # pinned placements: upstream's evaluation seeds 0 and 1, whatever the generator
    pinned = eval_variations("reach-v3", [0, 1])
    a, _ = envs.reset(seed=1, options={"rand_vecs": pinned})
    b, _ = envs.reset(seed=2, options={"rand_vecs": pinned})
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="unknown reset option 'seeds'"):
        envs.reset(options={"seeds": [0, 1]})
    envs.close()


def test_every_task_builds_its_spaces():
    for task in ALL_TASKS:
        envs = MetaWorldVectorEnv(task, 1, threads=1)
        assert envs.single_observation_space.shape == (39,) and envs.single_action_space.shape == (4,)
        envs.close()


def test_metaworld_image_observations():
    envs = MetaWorldVectorEnv("reach-v3", 2, obs="image", render_size=32, threads=1)
    obs, _ = envs.reset(seed=0)
    assert obs in envs.observation_space
    assert obs["image"].shape == (2, 32, 32, 3) and obs["image"].dtype == np.uint8 and obs["image"].std() > 0
    obs, *_ = envs.step(np.zeros((2, 4), np.float32))
    assert obs["state"].shape == (2, 39) and obs["image"].shape == (2, 32, 32, 3)
    envs.close()


def test_maze_vector_env_terminates_at_stop_and_starts_again():
    envs = MazeVectorEnv(1, scenes="Convoy", image_size=16)
    obs, _ = envs.reset(seed=0)
    assert obs in envs.observation_space and obs["rgb"].shape == (1, 16, 16, 3)
    turned, r, term, trunc, _ = envs.step(np.array([TURN_LEFT]))
    assert not (term | trunc).any() and not np.array_equal(turned["rgb"], obs["rgb"])
    np.testing.assert_array_equal(turned["imagegoal"], obs["imagegoal"])
    _, _, term, trunc, info = envs.step(np.array([STOP]))
    assert term.all() and not trunc.any() and "spl" in info
    _, r, term, trunc, _ = envs.step(np.array([TURN_LEFT]))
    assert (r == 0).all() and not (term | trunc).any()


def test_bad_arguments_name_what_is_wrong():
    with pytest.raises(ValueError, match="obs must be"):
        MetaWorldVectorEnv("reach-v3", 1, obs="depth")
    with pytest.raises(ValueError, match="num_envs=1"):
        SingleEnv(MetaWorldVectorEnv("reach-v3", 2, autoreset_mode=AutoresetMode.DISABLED, threads=1))
    with pytest.raises(ValueError, match="DISABLED"):
        SingleEnv(MetaWorldVectorEnv("reach-v3", 1, threads=1))
    envs = MetaWorldVectorEnv("reach-v3", 2, threads=1)
    with pytest.raises(RuntimeError, match="reset before step"):
        envs.step(np.zeros((2, 4), np.float32))
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="actions must have shape"):
        envs.step(np.zeros((3, 4), np.float32))
    envs.close()


def test_ids_are_registered_and_gym_make_and_make_vec_build_them():
    """`import envs.gym_envs` registers DualMind/Maze-v0 and one id per Meta-World task, each
    with a spec: gym.make gives one episode at a time (a gymnasium.Env), gym.make_vec the
    batched env itself (the spec's vector entry point)."""
    import gymnasium as gym

    assert {f"DualMind/MetaWorld-{t}" for t in ALL_TASKS} | {"DualMind/Maze-v0"} <= set(gym.registry)
    spec = gym.spec("DualMind/Maze-v0")
    assert spec.namespace == "DualMind" and spec.vector_entry_point is not None

    env = gym.make("DualMind/Maze-v0", scenes="Convoy", image_size=16)
    obs, _ = env.reset(seed=0)
    assert env.spec.id == "DualMind/Maze-v0" and obs in env.observation_space
    obs, reward, terminated, truncated, info = env.step(STOP)
    assert terminated and "spl" in info
    envs = gym.make_vec("DualMind/Maze-v0", num_envs=3, scenes="Convoy", image_size=16)
    assert isinstance(envs, MazeVectorEnv) and envs.num_envs == 3
    obs, _ = envs.reset(seed=0)
    assert obs["rgb"].shape == (3, 16, 16, 3)

    env = gym.make("DualMind/MetaWorld-reach-v3", threads=1)
    obs, _ = env.reset(seed=0)
    assert env.spec.id == "DualMind/MetaWorld-reach-v3" and obs.shape == (39,)
    obs, reward, *_ = env.step(env.action_space.sample())
    assert reward > 0
    env.close()
    envs = gym.make_vec("DualMind/MetaWorld-reach-v3", num_envs=2, threads=1)
    assert isinstance(envs, MetaWorldVectorEnv) and envs.task.name == "reach-v3"
    envs.reset(seed=0)
    _, reward, *_ = envs.step(envs.action_space.sample())
    assert reward.shape == (2,)
    envs.close()
