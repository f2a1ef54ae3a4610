"""Native backend vs the `metaworld` package, task by task: the same variation and the
scripted policy's actions give the same observation, reward, success and info per step,
and our jnp expert emits the scripted policy's action on the same observation."""

import numpy as np
import pytest

from envs.metaworld import tasks
from envs.metaworld.native import NativeEnv
from envs.metaworld.reference import compare_rollout, eval_rand_vecs

STEPS = 80  # long enough to reach/grasp in most tasks; success itself is checked by the expert test


@pytest.fixture(scope="module")
def variations():
    return eval_rand_vecs()


@pytest.mark.parametrize("name", tasks.ported())
def test_native_matches_metaworld(name, variations):
    env = NativeEnv(name, 1, stop_on_success=False, threads=1)
    rv = variations[name][3]
    r = compare_rollout(env, rv, STEPS)
    assert r["reset_obs"] < 1e-5, r
    assert r["obs"] < 1e-4, r
    assert r["reward"] < 1e-3, r
    assert r["success_mismatch"] == 0, r
    for k, d in r["info"].items():
        assert d < 1e-3, (k, r)
    assert r["expert_action"] < 1e-4, r
