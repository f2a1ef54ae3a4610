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


@pytest.mark.slow
@pytest.mark.parametrize(
    "name,seeds", [("peg-insert-side-v3", [8, 9]), ("soccer-v3", [0, 1]), ("box-close-v3", [2, 3])]
)
def test_expert_outcomes_match_metaworld(name, seeds):
    """Whole episodes (to the first success or 500 steps): our jnp expert in our env
    succeeds exactly where metaworld's policy in metaworld's env does (these seeds include
    one upstream failure each)."""
    from bench.metaworld_expert import ours_success, upstream_success
    from envs.metaworld.variations import eval_variations

    ours, _ = ours_success(name, seeds, "native")
    up, _ = upstream_success(name, eval_variations(name, seeds))
    assert ours == up
    assert not all(up)  # the case is meaningful: a failure is reproduced too


@pytest.mark.parametrize("name", ["button-press-v3", "door-open-v3"])  # resets that move fixtures
def test_threads_and_batching_do_not_change_episodes(name, variations):
    """A batch stepped on 2 threads (models shared per thread, per-env body/site positions
    swapped in) gives the same episodes as each env alone: identical physics and obs (the
    reward may differ in the last float32 bit: XLA vectorises batch 4 and batch 1 apart)."""
    import jax

    rvs = variations[name][:4]
    batch = NativeEnv(name, 4, threads=2, stop_on_success=False)
    expert = jax.jit(jax.vmap(batch.task.expert))
    s = batch.reset(rvs)
    singles = [NativeEnv(name, 1, threads=1, stop_on_success=False) for _ in range(4)]
    ss = [e.reset(rv[None]) for e, rv in zip(singles, rvs)]
    for _ in range(30):
        a = np.asarray(expert(s.obs))
        s = batch.step(s, a)
        ss = [e.step(x, a[i : i + 1]) for i, (e, x) in enumerate(zip(singles, ss))]
    for i in range(4):
        np.testing.assert_array_equal(np.asarray(s.obs[i]), np.asarray(ss[i].obs[0]))
        assert float(s.reward[i]) == pytest.approx(float(ss[i].reward[0]), rel=1e-6)


@pytest.mark.parametrize("name", ["reach-v3", "pick-place-v3", "door-open-v3"])
def test_thread_count_does_not_change_the_batch(name, variations):
    """The same batch on 1 and 3 threads: the whole state bit for bit, step by step, through
    envs finishing (a done env is not stepped) and a second reset. The physics runs on the
    threads, the mocap/ctrl writes and the snapshot gather (pad forces included) on the
    calling thread; this pins that split to the serial order's numbers."""
    import jax

    rvs = variations[name][:6]
    one, three = NativeEnv(name, 6, threads=1), NativeEnv(name, 6, threads=3)
    expert = jax.jit(jax.vmap(one.task.expert))
    a_state, b_state = one.reset(rvs), three.reset(rvs)
    rng = np.random.default_rng(0)
    some_done = some_touch = False
    for k in range(70):
        if k == 50:
            a_state, b_state = one.reset(rvs[::-1]), three.reset(rvs[::-1])
        a = np.asarray(expert(a_state.obs))
        if k % 4 == 0:  # off the expert's path now and then
            a = np.clip(a + rng.uniform(-1, 1, a.shape), -1, 1).astype(np.float32)
        a_state, b_state = one.step(a_state, a), three.step(b_state, a)
        for x, y in zip(jax.tree.leaves(a_state), jax.tree.leaves(b_state)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        some_done |= bool(np.asarray(a_state.done).any()) and not bool(np.asarray(a_state.done).all())
        some_touch |= bool(one._buf["touch"].any())
    one.close(), three.close()
    if name == "reach-v3":
        assert some_done  # the case is meaningful: a part of the batch stopped stepping
    if name == "pick-place-v3":
        assert some_touch  # the pad forces were nonzero for some env


PIN_SCRIPT = """
import jax, numpy as np
jax.config.update("jax_default_device", jax.devices()[1])   # stands in for a GPU default
from envs.metaworld.native import NativeEnv
from envs.metaworld.variations import eval_variations
env = NativeEnv("reach-v3", 2, threads=1)
s = env.reset(eval_variations("reach-v3", [0, 1]))
s = env.step(s, np.zeros((2, 4), np.float32))
print("DEVICES", sorted({str(d) for x in jax.tree.leaves(s) for d in x.devices()}))
"""


def test_native_runs_its_jitted_functions_on_the_cpu_device():
    """NativeEnv is the CPU backend: its obs/reward/success functions run on the host's first
    CPU device even where JAX's default device is another (a GPU on the GPU machine, where
    they would otherwise go to the card on every step of every task). A second host device
    as the default stands in for the GPU."""
    import os
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    env = dict(
        os.environ,
        PYTHONPATH=repo,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS="--xla_force_host_platform_device_count=2 --xla_cpu_use_fusion_emitters=false",
    )
    res = subprocess.run([sys.executable, "-c", PIN_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    line = [l for l in res.stdout.splitlines() if l.startswith("DEVICES")][-1]
    assert line == "DEVICES ['cpu:0']", line
