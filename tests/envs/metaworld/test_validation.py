"""The validation variations: drawn from the collection's own stream past every collected
episode, deterministic, never collected, and what `eval.metaworld --variations validation`
resets its envs to."""

import numpy as np
import pytest

from envs.metaworld import make
from envs.metaworld import tasks as task_lib
from envs.metaworld.collect import collect
from envs.metaworld.variations import (
    VALIDATION_FIRST_EPISODE,
    eval_variations,
    sample_variations,
    validation_variations,
    variations,
)
from eval import metaworld as E
from eval.errors import EvalError
from eval.metaworld import runner as R
from eval.metaworld.evaluation import prepare


def test_validation_variations_are_the_streams_episodes_past_the_collected_ones():
    task = task_lib.make("push-v3")
    val = validation_variations(task, [0, 1, 2])
    assert np.array_equal(val, sample_variations(task, 0, [VALIDATION_FIRST_EPISODE + k for k in range(3)]))
    assert np.array_equal(val, validation_variations(task, [0, 1, 2]))  # a pure function of (task, seed)
    assert all(task.valid_rand_vec(rv, np) for rv in val)
    collected = sample_variations(task, 0, range(50))
    assert not any(np.allclose(v, c) for v in val for c in collected)
    assert not any(np.allclose(v, e) for v in val for e in eval_variations("push-v3", range(50)))
    assert np.array_equal(variations("eval", task, [3]), eval_variations("push-v3", [3]))
    with pytest.raises(ValueError, match="unknown variation set 'test'"):
        variations("test", task, [0])
    with pytest.raises(ValueError, match="validation seeds must be >= 0"):
        validation_variations(task, [-1])


def test_a_collection_never_reaches_the_validation_episodes(tmp_path):
    with pytest.raises(ValueError, match="validation variations start there"):
        collect(["reach-v3"], str(tmp_path / "d"), VALIDATION_FIRST_EPISODE + 1, obs="state")
    assert not (tmp_path / "d").exists()


def _first_obs_policy(seen: list):
    def act(carry, obs, key):
        if not seen:
            seen.append(np.array(obs["obs"]))
        return np.zeros((obs["obs"].shape[0], 4), np.float32), carry

    return E.Policy("first-obs", lambda task_of_env: None, act)


def test_the_evaluator_resets_to_the_set_it_is_given():
    def first_obs(which):
        seen = []
        R.run_tasks(["reach-v3"], _first_obs_policy(seen), [0, 1], max_steps=2, variations=which)
        return seen[0]

    env = make("reach-v3", 2, "native", stop_on_success=False)
    try:
        want = np.asarray(R._on_host([env.reset(validation_variations(env.task, [0, 1]))])[0]["obs"])
    finally:
        env.close()
    got = first_obs("validation")
    np.testing.assert_array_equal(got, want)
    assert not np.allclose(got, first_obs("eval"))


def test_validation_seeds_are_not_capped_at_upstreams_50_and_bad_sets_are_named():
    config = E.Config(checkpoint=None, reference=("random",), tasks=("reach-v3",), seeds=60, variations="validation")
    assert len(prepare(config).policies) == 1
    with pytest.raises(EvalError, match="--seeds must be in 1..50"):
        prepare(E.Config(checkpoint=None, reference=("random",), tasks=("reach-v3",), seeds=60))
    with pytest.raises(EvalError, match="--variations must be one of eval, validation, got 'train'"):
        prepare(E.Config(checkpoint=None, reference=("random",), tasks=("reach-v3",), variations="train"))
