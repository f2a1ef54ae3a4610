"""envs/brax_envs.py: the maze and MJX Meta-World as brax envs, registered by name, and
brax's training wrappers (vmap, time limit, auto-reset) on them.

The MJX case compiles a reset and a step of one task at batch 2 (minutes on a shared CPU,
as tests/envs/metaworld/test_mjx.py says); the rest is traced with eval_shape.
"""

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

import envs.brax_envs as brax_envs
from envs.maze import MOVE_FORWARD, STOP, episode_metrics
from envs.metaworld.registry import ALL_TASKS


def _one_hot(action: int, n: int) -> jnp.ndarray:
    return jnp.tile(jax.nn.one_hot(action, 4), (n, 1))


def test_names_are_registered():
    assert brax_envs.MAZE_NAME == "dualmind_maze"
    assert brax_envs.metaworld_name("pick-place-v3") == "metaworld_pick_place_v3"
    assert set(brax_envs.REGISTERED) == {"dualmind_maze", *(brax_envs.metaworld_name(t) for t in ALL_TASKS)}
    assert len(brax_envs.REGISTERED) == 51


def test_wrapped_maze_truncates_auto_resets_and_scores_a_stop():
    env = brax.envs.get_environment("dualmind_maze", scenes=["Convoy", "Beach"], difficulty="easy", obs="pointgoal")
    assert isinstance(env, Env) and env.observation_size == 5 and env.action_size == 4
    wrapped = brax.envs.training.wrap(env, episode_length=3)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    assert isinstance(state, State) and state.obs.shape == (2, 5)
    first_pos = np.asarray(state.pipeline_state.pos)
    step = jax.jit(wrapped.step)
    for t in range(3):
        state = step(state, _one_hot(MOVE_FORWARD, 2))
        if t < 2:
            assert not np.asarray(state.done).any()
    # the time limit is brax's: truncated at 3 steps, and the first state is back in place
    assert np.asarray(state.done).all() and np.asarray(state.info["truncation"]).all()
    np.testing.assert_array_equal(np.asarray(state.pipeline_state.pos), first_pos)
    assert (np.asarray(state.pipeline_state.steps) == 0).all()
    # STOP ends the episode (a termination, not a truncation) and reports the maze's own success
    stopped = step(state, _one_hot(STOP, 2))
    assert np.asarray(stopped.done).all() and not np.asarray(stopped.info["truncation"]).any()
    bare = env.step(jax.tree.map(lambda x: x[0], state), jax.nn.one_hot(STOP, 4))
    expect = episode_metrics(bare.pipeline_state)
    assert float(bare.metrics["success"]) == float(expect["success"])
    assert float(bare.metrics["spl"]) == pytest.approx(float(expect["spl"]))
    assert float(bare.reward) == pytest.approx(float(bare.pipeline_state.reward))


def test_metrics_of_brax_wrappers_survive_a_scan_of_steps():
    """brax's evaluator scans EvalWrapper.step, whose reset adds a `reward` metric: a step must
    keep the metrics it was given (the carry's structure) and only update its own."""
    env = brax.envs.get_environment("dualmind_maze", scenes="Convoy", obs="pointgoal")
    wrapped = brax.envs.training.EvalWrapper(brax.envs.training.wrap(env, episode_length=5))

    def unroll(keys):
        state = wrapped.reset(keys)
        state, _ = jax.lax.scan(lambda s, _: (wrapped.step(s, _one_hot(MOVE_FORWARD, 2)), None), state, None, length=2)
        return state

    state = jax.eval_shape(unroll, jax.random.split(jax.random.PRNGKey(0), 2))
    assert set(state.metrics) == {"success", "spl", "reward"}


def test_maze_pixels_follow_brax_vision_keys():
    env = brax.envs.get_environment("dualmind_maze", scenes="Convoy", obs="pixels", image_size=16)
    assert env.observation_size == {"pixels/view": (16, 16, 3), "pixels/goal": (16, 16, 3)}
    wrapped = brax.envs.training.wrap(env, episode_length=10)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    state = jax.eval_shape(wrapped.reset, keys)
    state = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((2, 4), jnp.float32))
    assert {k: (v.shape, v.dtype) for k, v in state.obs.items()} == {
        "pixels/view": ((2, 16, 16, 3), jnp.float32),
        "pixels/goal": ((2, 16, 16, 3), jnp.float32),
    }


def test_bad_options_name_what_is_wrong():
    with pytest.raises(ValueError, match="obs"):
        brax.envs.get_environment("dualmind_maze", obs="depth")
    with pytest.raises(ValueError, match="difficulty"):
        brax.envs.get_environment("dualmind_maze", difficulty="extreme")
    with pytest.raises(ValueError, match="'mjx' or 'warp'.*MetaWorldVectorEnv"):
        brax.envs.get_environment("metaworld_reach_v3", backend="native")
    with pytest.raises(ValueError, match="pass num_envs"):
        brax.envs.get_environment("metaworld_reach_v3", backend="warp")
    with pytest.raises(ValueError, match="variations"):
        brax.envs.get_environment("metaworld_reach_v3", variations="train")
    with pytest.raises(ValueError, match="wrap_batched is for batched envs"):
        brax_envs.wrap_batched(brax.envs.get_environment("dualmind_maze", obs="pointgoal"))


def test_batched_metaworld_traces_with_the_batch_wrappers():
    env = brax.envs.get_environment("metaworld_reach_v3", backend="mjx", num_envs=2, variations="eval")
    wrapped = brax_envs.wrap_batched(env, episode_length=5)
    state = jax.eval_shape(wrapped.reset, jax.ShapeDtypeStruct((2, 2), jnp.uint32))
    state = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((2, 4), jnp.float32))
    assert state.obs.shape == (2, 39) and state.done.shape == (2,) and state.info["truncation"].shape == (2,)
    with pytest.raises(ValueError, match="2 keys"):
        env.reset(jax.random.split(jax.random.PRNGKey(0), 3))


@pytest.mark.slow
def test_mjx_metaworld_wrapped_steps_and_auto_resets():
    env = brax.envs.get_environment("metaworld_reach_v3", backend="mjx")
    assert env.observation_size == 39 and env.action_size == 4 and env.backend == "mjx"
    wrapped = brax.envs.training.wrap(env, episode_length=2)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    shape = jax.eval_shape(wrapped.reset, keys)
    assert shape.obs.shape == (2, 39) and shape.pipeline_state.data.qpos.shape[0] == 2
    state = jax.jit(wrapped.reset)(keys)
    # two different keys: two different placements (the goal is the obs's last 3 numbers)
    assert not np.allclose(np.asarray(state.obs[0, -3:]), np.asarray(state.obs[1, -3:]))
    step = jax.jit(wrapped.step)
    action = jnp.tile(jnp.array([0.5, -0.5, 0.2, 1.0]), (2, 1))
    first = step(state, action)
    second = step(first, action)
    third = step(second, action)
    assert np.isfinite(np.asarray(first.obs)).all() and np.isfinite(np.asarray(first.reward)).all()
    assert not np.asarray(first.done).any() and np.asarray(second.done).all()
    assert np.asarray(second.info["truncation"]).all()
    # auto-reset: the step after the truncation starts from the first state again
    np.testing.assert_allclose(np.asarray(third.obs), np.asarray(first.obs), atol=1e-6)
    assert (np.asarray(third.pipeline_state.steps) == 1).all()


PPO_AS_A_USER_RUNS_IT = """
import json
import brax.envs
import jax
import numpy as np
from brax.training.agents.ppo import train as ppo
import envs.brax_envs  # the registered envs; nothing else to import or patch

env = brax.envs.get_environment("dualmind_maze", scenes="Convoy", difficulty="easy", obs="pointgoal")
snapshots = []
_, params, _ = ppo.train(
    environment=env, num_timesteps=400, episode_length=50, num_envs=4, batch_size=4, num_minibatches=2,
    unroll_length=5, num_updates_per_batch=1, num_evals=1, run_evals=False, seed=0,
    policy_params_fn=lambda step, make, p: snapshots.append((int(step), jax.tree.map(np.asarray, p[1]))),
)
moved = max(float(np.abs(a - b).max()) for a, b in zip(*(jax.tree.leaves(s[1]) for s in (snapshots[0], snapshots[-1]))))
finite = all(bool(np.isfinite(x).all()) for x in jax.tree.leaves(params) if hasattr(x, "shape"))
print("RESULT", json.dumps(dict(steps=snapshots[-1][0], moved=moved, finite=finite)))
"""


def test_brax_ppo_trains_on_the_maze_with_nothing_patched():
    """brax's own PPO on the registered maze, as a user calls it: a fresh interpreter that only
    imports envs.brax_envs (whose shim supplies what brax's training code needs of the pinned
    jax), 400 env steps on the CPU (10 PPO updates of 4 envs x 5 steps x 2 minibatches)."""
    import json
    import os
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, PYTHONPATH=repo, JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir or "")
    res = subprocess.run(
        [sys.executable, "-c", PPO_AS_A_USER_RUNS_IT], cwd=repo, env=env, capture_output=True, text=True, timeout=900
    )
    assert res.returncode == 0, res.stderr[-3000:]
    (line,) = [x for x in res.stdout.splitlines() if x.startswith("RESULT ")]
    out = json.loads(line.removeprefix("RESULT "))
    assert out["steps"] == 400 and out["finite"] and out["moved"] > 0
