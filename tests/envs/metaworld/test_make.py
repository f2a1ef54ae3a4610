"""envs.metaworld.make: one entry point and one protocol (envs.core.BatchEnv) over the
native and MJX backends (the Warp route's are in test_warp_backend.py, which needs
mujoco >= 3.17): the same episodes, frames where a backend draws, clear errors for a bad
backend or option, and MJX's solver patched only by an env's construction."""

import os
import subprocess
import sys

import jax
import mujoco
import numpy as np
import pytest

from envs import core
from envs.metaworld import BACKENDS, backend_options, make
from envs.metaworld.env import MetaWorldState
from envs.metaworld.render import Renderer
from envs.metaworld.variations import eval_variations

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def test_native_env_is_a_batch_env_with_a_meta_world_state():
    env = make("reach-v3", 2, threads=1)
    try:
        assert env.backend == "native" and isinstance(env, core.BatchEnv) and isinstance(env, core.Env)
        state = env.reset(eval_variations("reach-v3", range(2)))
        assert isinstance(state, MetaWorldState) and isinstance(state, core.State)
        assert state.obs.shape == (2, 39) and state.proprio.shape == (2, 44)
    finally:
        env.close()


@pytest.mark.slow
def test_native_and_mjx_through_make_agree_for_a_few_steps():
    """The parity test of test_mjx.py (same task, batch and settings, so the same compiled
    programs), over the expert's first steps, where nothing touches the puck yet."""
    if "xla_cpu_use_fusion_emitters=false" not in os.environ.get("XLA_FLAGS", "") and jax.default_backend() == "cpu":
        pytest.skip("set XLA_FLAGS=--xla_cpu_use_fusion_emitters=false (MJX is ~8x slower on CPU without it)")
    from tests.envs.metaworld.test_mjx import OBS_TOL, RESET_OBS_TOL, REWARD_TOL

    name, n, steps = "pick-place-v3", 2, 5
    native = make(name, n, threads=1, stop_on_success=False)
    mjx = make(name, n, backend="mjx", stop_on_success=False)
    assert mjx.backend == "mjx" and isinstance(mjx, core.BatchEnv)
    rv = eval_variations(name, range(n))
    sn, sm = native.reset(rv), mjx.reset(rv)
    assert isinstance(sm, MetaWorldState)
    assert np.abs(np.asarray(sm.obs) - sn.obs).max() < RESET_OBS_TOL
    expert = jax.jit(jax.vmap(native.task.expert))
    for _ in range(steps):
        a = np.clip(np.asarray(expert(sn.obs)), -1, 1)
        sn, sm = native.step(sn, a), mjx.step(sm, a)
        assert np.abs(np.asarray(sm.obs) - sn.obs).max() < OBS_TOL
        assert np.abs(np.asarray(sm.reward) - sn.reward).max() < REWARD_TOL
        assert np.abs(sn.reward).min() > 0  # rewards, not zeros on both
    np.testing.assert_array_equal(np.asarray(sm.steps), sn.steps)
    native.close()
    mjx.close()


def test_native_render_gives_the_envs_frames():
    env = make("reach-v3", 2, threads=1, render_size=64)
    try:
        state = env.reset(eval_variations("reach-v3", [0, 1]))
        frames, back = env.render(state)
        assert back is state
        assert frames.shape == (2, 64, 64, 3) and frames.dtype == np.uint8 and frames.std() > 10
        ref = Renderer(env, size=64)
        try:
            np.testing.assert_array_equal(frames, ref.render(env))
            state = env.step(state, np.ones((2, 4), np.float32))
            moved, _ = env.render(state)
            np.testing.assert_array_equal(moved, ref.render(env))
        finally:
            ref.close()
        assert not np.array_equal(moved, frames)
    finally:
        env.close()
    env.close()  # idempotent


def test_native_render_procs_draws_the_same_frames_in_a_worker():
    here = make("reach-v3", 2, threads=1)
    there = make("reach-v3", 2, threads=1, render_procs=1)
    try:
        rv = eval_variations("reach-v3", [2, 3])
        a, b = here.reset(rv), there.reset(rv)
        assert type(there.renderer()).__name__ == "ProcessRenderFarm"
        np.testing.assert_array_equal(here.render(a)[0], there.render(b)[0])
    finally:
        here.close()
        there.close()
    assert there._renderer is None


def test_mjx_render_says_which_backends_draw():
    env = make("reach-v3", 1, backend="mjx")
    with pytest.raises(NotImplementedError, match=r"reach-v3: backend 'mjx' .* no renderer; .*'native'.*'warp'"):
        env.render(None)


def test_bad_backend_and_options_are_one_line_errors():
    with pytest.raises(ValueError, match=r"unknown Meta-World backend 'jax'; valid: native, mjx, warp$"):
        make("reach-v3", 1, backend="jax")
    with pytest.raises(ValueError, match=r"backend 'mjx' has no option 'threads'; its options: goal_observable"):
        make("reach-v3", 1, backend="mjx", threads=2)
    with pytest.raises(ValueError, match=r"backend 'native' has no option 'cone'"):
        make("reach-v3", 1, cone="pyramidal")
    # checked before the env is built, so also where the Warp route is not installed
    with pytest.raises(ValueError, match=r"backend 'warp' has no option 'render_procs'"):
        make("reach-v3", 1, backend="warp", render_procs=2)
    with pytest.raises(ValueError, match=r"unknown camera 'top' for reach-v3; cameras: .*corner2"):
        make("reach-v3", 1, camera="top")
    with pytest.raises(ValueError, match=r"render_procs must be an int >= 0, got -1"):
        make("reach-v3", 1, render_procs=-1)
    with pytest.raises(ValueError, match=r"render_threads must be an int >= 1, got 0"):
        make("reach-v3", 1, render_threads=0)
    for backend in BACKENDS:
        assert {"goal_observable", "stop_on_success", "max_steps"} <= set(backend_options(backend))


def test_mjx_takes_the_adaptation_s_fields_as_options():
    env = make("reach-v3", 1, backend="mjx", cone="pyramidal", max_steps=7)
    assert env.options.cone == "pyramidal" and env.max_steps == 7
    assert env.model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL


_SOLVER_PROBE = """
from mujoco.mjx._src import solver
from envs.metaworld import make, mjx_backend, mjx_solver
assert solver._update_gradient is mjx_solver.ORIGINAL_UPDATE_GRADIENT, "patched at import"
make("reach-v3", 1, backend="mjx")
assert solver._update_gradient is mjx_solver.update_gradient, "not patched by the env's construction"
make("reach-v3", 1, backend="mjx")
assert solver._update_gradient is mjx_solver.update_gradient
print("ok")
"""


def test_mjx_solver_is_patched_by_an_env_not_by_an_import():
    """In a fresh interpreter (this one's earlier tests built MJX envs)."""
    env = {k: v for k, v in os.environ.items() if k != "DM_JAX_MJX_DENSE_ELLIPTIC"}
    env.setdefault("JAX_PLATFORMS", "cpu")
    out = subprocess.run(
        [sys.executable, "-c", _SOLVER_PROBE], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
