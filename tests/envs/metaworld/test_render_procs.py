"""ProcessRenderFarm (envs/metaworld/render_procs.py): frames drawn in worker processes are
the in-process Renderer's, bit for bit; failures are one clear error, never a hang; close()
frees the processes and the shared memory. Run with MUJOCO_GL=egl (or osmesa) where there
is no display, as the other rendering tests."""

import os
import signal
from multiprocessing import shared_memory

import numpy as np
import pytest

from envs.metaworld.native import NativeEnv
from envs.metaworld.render import Renderer
from envs.metaworld.render_procs import ProcessRenderFarm
from envs.metaworld.variations import sample_variations


def _envs():
    """2 pick-place and 2 door-open envs (door-open's reset edits body positions), reset."""
    out = []
    for name in ("pick-place-v3", "door-open-v3"):
        env = NativeEnv(name, 2, threads=1)
        state = env.reset(sample_variations(env.task, 0, [3, 5]))
        out.append((env, state))
    return out


def _step(pairs, rng, n=3):
    for _ in range(n):
        for j, (env, s) in enumerate(pairs):
            pairs[j] = (env, env.step(s, rng.uniform(-1, 1, (env.num_envs, 4))))


def _reference(envs):
    frames = []
    for env in envs:
        r = Renderer(env)
        try:
            frames.append(r.render(env))
        finally:
            r.close()
    return np.concatenate(frames)


@pytest.mark.parametrize("procs", [2, 1])
def test_farm_frames_equal_the_in_process_renderer(procs):
    rng = np.random.default_rng(procs)
    pairs = _envs()
    envs = [e for e, _ in pairs]
    with ProcessRenderFarm(envs, procs) as farm:
        assert farm.shares == ([(0, 2), (2, 4)] if procs == 2 else [(0, 4)])
        # right after the reset too: stale positions (pick-place's reset moves the goal site
        # after its last mj_forward) travel as they are
        np.testing.assert_array_equal(farm.render(envs), _reference(envs))
        _step(pairs, rng)
        first = farm.render(envs)
        ref = _reference(envs)
        assert first.shape == (4, 224, 224, 3) and first.dtype == np.uint8
        np.testing.assert_array_equal(first, ref)
        assert len({f.tobytes() for f in ref}) == 4  # four different pictures
        np.testing.assert_array_equal(farm.render(envs, [3, 0]), ref[[3, 0]])
        _step(pairs, rng)  # the state travels: new frames, still the renderer's
        second = farm.render(envs)
        np.testing.assert_array_equal(second, _reference(envs))
        assert all(not np.array_equal(a, b) for a, b in zip(first, second))
        assert farm.render(envs, []).shape == (0, 224, 224, 3)
        with pytest.raises(ValueError, match="draws"):
            farm.render(envs[:1])


@pytest.mark.parametrize("gl,stage", [("no-such-gl", "import mujoco"), ("disable", "renderer")])
def test_a_worker_without_gl_is_one_clear_error(gl, stage):
    env = NativeEnv("reach-v3", 1, threads=1)
    # (the worker's own report, not the farm's "gave no answer within 60 s": its failure was seen)
    with pytest.raises(RuntimeError, match=f"{stage} failed: no MuJoCo renderer with MUJOCO_GL={gl}"):
        ProcessRenderFarm(env, 1, mujoco_gl=gl, timeout=60)


def test_close_frees_everything_and_a_dead_worker_is_a_clear_error():
    env = NativeEnv("reach-v3", 2, threads=1)
    env.reset(sample_variations(env.task, 0, [0, 1]))
    with ProcessRenderFarm(env, 2) as farm:
        np.testing.assert_array_equal(farm.render(env), _reference([env]))
        procs, names = list(farm._procs), [b.name for b in farm._blocks]
    assert all(p.exitcode is not None for p in procs)  # stopped
    for name in names:  # unlinked
        with pytest.raises(FileNotFoundError):
            shared_memory.SharedMemory(name=name)
    with pytest.raises(RuntimeError, match="closed"):
        farm.render(env)
    farm.close()  # again: nothing to do

    farm = ProcessRenderFarm(env, 2, timeout=60)
    names = [b.name for b in farm._blocks]
    os.kill(farm.pids[1], signal.SIGKILL)
    # (the death itself, not the farm's "gave no answer within 60 s": it was seen while waiting)
    with pytest.raises(RuntimeError, match="render worker 1 .*killed by SIGKILL.*MUJOCO_GL="):
        farm.render(env)
    with pytest.raises(RuntimeError, match="closed"):  # a failure closes the farm
        farm.render(env)
    for name in names:
        with pytest.raises(FileNotFoundError):
            shared_memory.SharedMemory(name=name)
