"""The MJX backend: every adapted task model loads in MJX; the adapted geometry, stepped
by MuJoCo C, tracks the shipped model; MjxEnv agrees with NativeEnv on pick-place (reset,
scripted steps, finger-pad touch forces) and leaves done envs alone.

Tolerances are measured (docs/metaworld_mjx.md): MJX runs float32 and the adapted model's
puck is a 16-sided prism, so the reset observation differs from native by ~1e-3 (the
resting puck's quaternion) and contact phases diverge further (see the tests).
MJX compiles slowly on CPU (reset 55-150 s, step 60-150 s on 2 shared cores, depending on
load): one task, two envs, one compile of each; the slow tests take minutes, not seconds.
"""

import os

import jax
import numpy as np
import pytest

from envs.metaworld import tasks
from envs.metaworld.mjx_model import AdaptReport, adapt_for_mjx, task_xml
from envs.metaworld.native import NativeEnv
from envs.metaworld.reference import eval_rand_vecs
from envs.metaworld.registry import ALL_TASKS

MJX_TASK = "pick-place-v3"
STEPS = 60  # the expert's pads touch the puck at steps 29-31 and hold it after
APPROACH = 25  # steps before any contact with the puck
# measured (docs/metaworld_mjx.md), with ~2.5x headroom:
RESET_OBS_TOL = 3e-3  # MJX reset obs vs native: 1.2e-3 (the resting puck's quaternion)
OBS_TOL = 3e-3  # approach steps: 1.2e-3
REWARD_TOL = 5e-3  # approach steps: 5e-4
OBJ_TOL = 1e-2  # puck position while grasped: 2.9e-3 after 100 steps
NATIVE_RESET_TOL = 2e-3  # adapted vs shipped model, both MuJoCo C: 5.4e-4 (puck quaternion)
NATIVE_POS_TOL = 3e-2  # hand/gripper/puck position over 150 scripted steps: 1.0e-2 (pick-place)


def test_adapted_models_load_in_mjx():
    """All 50 task models (38 distinct files) pass mjx.put_model after adaptation."""
    from mujoco import mjx

    seen = {}
    for name in ALL_TASKS:
        path = task_xml(name)
        if path in seen:
            continue
        rep = AdaptReport()
        m = adapt_for_mjx(path, report=rep)
        mjx.put_model(m)
        seen[path] = rep.contacts_after
        assert rep.contacts_after > 0 and rep.pairs_after <= rep.pairs_before, name
    assert len(seen) == len({task_xml(n) for n in ALL_TASKS})


def native_env_on_model(name, model, num_envs=1, **kw):
    """A NativeEnv stepping `model` (here: the adapted one) instead of the shipped XML."""
    env = NativeEnv(name, num_envs, threads=1, model=model, **kw)
    assert all(m.geom_type.tolist() == model.geom_type.tolist() for m in env._thread_models)
    return env


def _expert_rollout(envs, rv, steps):
    """Step each env with the actions of our expert on the FIRST env's observation."""
    task = envs[0].task
    expert = jax.jit(jax.vmap(task.expert))
    states = [e.reset(rv) for e in envs]
    out = [[np.asarray(s.obs)] for s in states]
    rew = [[] for _ in envs]
    touch = [[] for _ in envs]
    for _ in range(steps):
        a = np.asarray(expert(states[0].obs))
        for i, e in enumerate(envs):
            states[i] = e.step(states[i], a)
            out[i].append(np.asarray(states[i].obs))
            rew[i].append(np.asarray(states[i].reward))
            touch[i].append(np.asarray(states[i].info["grasp_success"]))
    return [np.stack(o) for o in out], [np.stack(r) for r in rew], states


@pytest.mark.parametrize("name", [n for n in ("reach-v3", "pick-place-v3") if n in tasks.ported()])
def test_adapted_model_tracks_shipped_natively(name):
    """Geometry only (no MJX): the adapted model in MuJoCo C vs the shipped one, a scripted
    episode of 150 steps on two variations. Contact makes the puck's spin diverge (its
    quaternion differs by up to 0.15 after a grasp: a 16-gon is not a disc), so positions
    and success are compared, not the quaternion."""
    rv = eval_rand_vecs()[name][:2]
    shipped = NativeEnv(name, 2, threads=1, stop_on_success=False)
    adapted = native_env_on_model(name, adapt_for_mjx(task_xml(name), shipped.task), 2, stop_on_success=False)
    (o0, o1), _, (s0, s1) = _expert_rollout([shipped, adapted], rv, 150)
    assert np.abs(o0[0] - o1[0]).max() < NATIVE_RESET_TOL, np.abs(o0[0] - o1[0]).max(0)
    pos = np.r_[0:7, 36:39]
    assert np.abs(o0[..., pos] - o1[..., pos]).max() < NATIVE_POS_TOL, np.abs(o0[..., pos] - o1[..., pos]).max()
    assert (np.asarray(s0.ever_success) == np.asarray(s1.ever_success)).all()


@pytest.fixture(scope="module")
def mjx_pair():
    if MJX_TASK not in tasks.ported():
        pytest.skip(f"{MJX_TASK} not ported")
    if "xla_cpu_use_fusion_emitters=false" not in os.environ.get("XLA_FLAGS", "") and jax.default_backend() == "cpu":
        pytest.skip("set XLA_FLAGS=--xla_cpu_use_fusion_emitters=false (MJX is ~8x slower on CPU without it)")
    from envs.metaworld.mjx_backend import MjxEnv

    rv = eval_rand_vecs()[MJX_TASK][:2]
    return MjxEnv(MJX_TASK, 2, stop_on_success=False), NativeEnv(MJX_TASK, 2, threads=1, stop_on_success=False), rv


@pytest.mark.slow
def test_mjx_matches_native(mjx_pair):
    """MJX vs native (shipped model) on the expert's actions: close while nothing touches;
    after the grasp the gripper opening differs (obs[3], up to 0.06 measured: grasp
    penetration differs between MJX's and MuJoCo's box/convex contacts), the puck's
    position agrees to a few mm, and both pads touch the puck at the same steps."""
    mj, nat, rv = mjx_pair
    (on, om), (rn, rm), (sn, sm) = _expert_rollout([nat, mj], rv, STEPS)
    assert np.abs(on[0] - om[0]).max() < RESET_OBS_TOL, ("reset", np.abs(on[0] - om[0]).max(0))
    assert np.abs(on[:APPROACH] - om[:APPROACH]).max() < OBS_TOL, np.abs(on[:APPROACH] - om[:APPROACH]).max()
    assert np.abs(rn[:APPROACH] - rm[:APPROACH]).max() < REWARD_TOL, np.abs(rn[:APPROACH] - rm[:APPROACH]).max()
    assert np.abs(on[:, :, 4:7] - om[:, :, 4:7]).max() < OBJ_TOL, np.abs(on[:, :, 4:7] - om[:, :, 4:7]).max()
    from envs.metaworld.mjx_backend import touch_forces_mjx

    fn = nat._buf["touch"]  # the last step's [B, 2, 1] pad forces on the puck
    fm = np.asarray(jax.vmap(lambda d: touch_forces_mjx(d, mj.task.index))(sm.data))
    assert (fn > 0).all(), fn  # both pads push on the puck natively ...
    assert (fm > 0).all(), fm  # ... and in MJX,
    np.testing.assert_allclose(fm, fn, rtol=0.5)  # with forces of the same size (measured ~6% apart)
    assert (np.asarray(sn.success) == np.asarray(sm.success)).all()


@pytest.mark.slow
def test_mjx_done_state_unchanged(mjx_pair):
    mj, _, rv = mjx_pair
    s = mj.reset(rv)
    s = s.replace(done=np.array([True, False]))
    a = np.tile(np.array([[0.5, -0.3, 0.2, 1.0]], np.float32), (2, 1))
    s2 = mj.step(s, a)
    for old, new in zip(jax.tree.leaves(s), jax.tree.leaves(s2)):
        np.testing.assert_array_equal(np.asarray(old)[0], np.asarray(new)[0])
    assert int(s2.steps[1]) == 1 and int(s2.steps[0]) == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["window-close-v3"])  # the reset that writes qpos without a forward
def test_task_reset_and_step_trace_on_mjx(name):
    """The task's reset (written once against the Sim ops) and a step trace on MjxSim with
    the shapes and dtypes the state promises (eval_shape: no compile)."""
    import jax.numpy as jnp

    from envs.metaworld.mjx_backend import MjxEnv

    env = MjxEnv(name, 1)
    rv = jnp.asarray(eval_rand_vecs()[name][0], jnp.float32)
    st = jax.eval_shape(env.reset_one, rv)
    assert st.obs.shape == (39,) and st.proprio.shape == (44,)
    st2 = jax.eval_shape(env.step_one, st, jnp.zeros(4))
    assert jax.tree.structure(st2) == jax.tree.structure(st)
    assert all(a.shape == b.shape and a.dtype == b.dtype for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(st2)))


def test_native_env_refuses_a_model_of_another_layout():
    from envs.metaworld.sim import load_model

    other = load_model(tasks.make("door-open-v3").xml_path)
    with pytest.raises(ValueError, match="reach-v3: the given model"):
        NativeEnv("reach-v3", 1, model=other)


@pytest.mark.slow
def test_expert_chunks_trace_like_the_whole_rollout():
    """expert_chunk_fn (the parity bench's chunks) and expert_rollout_fn (reset + one chunk)
    give the trajectory layout [T, B, ...] and the env's state structure (eval_shape: no compile)."""
    import jax.numpy as jnp

    from envs.metaworld.mjx_backend import MjxEnv, expert_chunk_fn, expert_rollout_fn

    env = MjxEnv("reach-v3", 2, stop_on_success=False)
    rvs = jnp.asarray(eval_rand_vecs()["reach-v3"][:2], jnp.float32)
    state = jax.eval_shape(jax.vmap(env.reset_one), rvs)
    after, traj = jax.eval_shape(expert_chunk_fn(env, 3), state)
    assert jax.tree.structure(after) == jax.tree.structure(state)
    assert traj["obs"].shape == (3, 2, 39) and traj["success"].shape == (3, 2) and traj["reward"].shape == (3, 2)
    final, whole = jax.eval_shape(expert_rollout_fn(env, 3), rvs)
    assert jax.tree.structure(final) == jax.tree.structure(state)
    assert {k: v.shape for k, v in whole.items()} == {k: v.shape for k, v in traj.items()}
