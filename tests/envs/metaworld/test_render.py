"""Tiled rendering (envs/metaworld/render.py): one readback per batch, the same frames as
mujoco.Renderer one frame at a time (tiled=False). Run with MUJOCO_GL=egl (or osmesa) where
there is no display, as the other rendering tests."""

import mujoco
import numpy as np
import pytest

from envs.metaworld import render as R
from envs.metaworld.native import NativeEnv
from envs.metaworld.render import Renderer, RenderFarm
from envs.metaworld.variations import sample_variations


@pytest.fixture(scope="module")
def envs():
    """3 pick-place and 2 door-open envs (a fixture), different variations, 3 random steps in."""
    rng = np.random.default_rng(0)
    out = []
    for name, n in (("pick-place-v3", 3), ("door-open-v3", 2)):
        env = NativeEnv(name, n, threads=1)
        s = env.reset(sample_variations(env.task, 0, range(n)))
        for _ in range(3):
            s = env.step(s, rng.uniform(-1, 1, (n, 4)))
        out.append(env)
    return out


def _per_frame(env, **kw):
    r = Renderer(env, tiled=False, **kw)
    try:
        return r.render(env)
    finally:
        r.close()


def test_tiled_frames_equal_the_per_frame_path(envs):
    # Exactly equal, not within a tolerance: each env is drawn where mujoco.Renderer draws
    # it (the buffer's origin) and resolved into its tile. Drawn into the tile's viewport
    # instead, llvmpipe changed 1-7 edge pixels a frame (by up to 13 of 255).
    for env in envs:
        n = env.num_envs
        ref = _per_frame(env)
        r = Renderer(env)
        try:
            assert r.tiled and r.grid == ((2, 2, 3) if n == 3 else (2, 1, 2))
            got = r.render(env)
            assert got.shape == (n, 224, 224, 3) and got.dtype == np.uint8
            np.testing.assert_array_equal(got, ref)
            np.testing.assert_array_equal(r.render(env, [n - 1, 0]), ref[[n - 1, 0]])
            np.testing.assert_array_equal(r.frame(env.datas[1]), ref[1])
            assert r.render(env, []).shape == (0, 224, 224, 3)
        finally:
            r.close()
        assert ref.std() > 10 and len({f.tobytes() for f in ref}) == n  # real, different pictures


def test_a_moved_object_changes_only_its_own_tile():
    env = NativeEnv("pick-place-v3", 3, threads=1)
    env.reset(np.repeat(sample_variations(env.task, 0, [0]), 3, 0))  # three identical envs
    r = Renderer(env)
    try:
        before = r.render(env)
        assert all(np.array_equal(before[0], f) for f in before[1:])
        adr = env.base_model.jnt_qposadr[mujoco.mj_name2id(env.base_model, mujoco.mjtObj.mjOBJ_JOINT, "objjoint")]
        env.datas[1].qpos[adr : adr + 2] += (0.08, 0.05)  # the object, 8 cm and 5 cm across the table
        mujoco.mj_forward(env.model(1), env.datas[1])
        after = r.render(env)
        np.testing.assert_array_equal(after[[0, 2]], before[[0, 2]])
        assert np.abs(after[1].astype(int) - before[1]).max(-1).astype(bool).sum() > 40  # a small puck
        np.testing.assert_array_equal(after, _per_frame(env))
    finally:
        r.close()


def test_several_passes_and_threads_give_the_same_frames():
    env = NativeEnv("pick-place-v3", 5, threads=1)
    env.reset(sample_variations(env.task, 1, range(5)))
    ref = _per_frame(env)
    cases = [
        (dict(max_tiles=2), (2, 1, 2)),  # passes of 2, 2, 1 tiles
        (dict(max_buffer=500), (2, 2, 4)),  # 500 px: 2x2 tiles of 224, passes of 4, 1
        (dict(threads=2, max_tiles=2), (2, 1, 2)),  # each thread 2 or 3 envs, 2 passes
        (dict(threads=2), (2, 2, 3)),
    ]
    for kw, grid in cases:
        r = Renderer(env, **kw)
        try:
            assert r.grid == grid, kw
            np.testing.assert_array_equal(r.render(env), ref, err_msg=str(kw))
            np.testing.assert_array_equal(r.render(env, [3, 4, 0]), ref[[3, 4, 0]], err_msg=str(kw))
        finally:
            r.close()
    with pytest.raises(ValueError, match="max_tiles"):
        Renderer(env, max_tiles=0)


def test_render_farm_tiled_and_per_frame_agree(envs):
    farms = [RenderFarm(envs, threads=2), RenderFarm(envs, threads=2, tiled=False)]
    try:
        np.testing.assert_array_equal(farms[0].render(envs), farms[1].render(envs))
    finally:
        for f in farms:
            f.close()


def test_effects_on_are_also_equal(envs):
    env = envs[1]
    r = Renderer(env, effects=True)
    try:
        np.testing.assert_array_equal(r.render(env), _per_frame(env, effects=True))
    finally:
        r.close()


def test_grid_is_near_square_and_capped():
    assert R._grid(1, 224, 4096) == (1, 1, 1)
    assert R._grid(5, 224, 4096) == (3, 2, 5)
    assert R._grid(16, 224, 4096) == (4, 4, 16)
    assert R._grid(17, 224, 4096) == (5, 4, 17)
    assert R._grid(1000, 224, 4096) == (18, 18, 324)  # 4096 // 224 = 18 a side
    assert R._grid(1000, 224, 500) == (2, 2, 4)
    with pytest.raises(ValueError, match="fit"):
        R._grid(4, 224, 200)


def test_no_gl_context_is_a_clear_error(monkeypatch):
    env = NativeEnv("reach-v3", 1, threads=1)
    monkeypatch.setattr(mujoco, "GLContext", None)
    with pytest.raises(RuntimeError, match="MUJOCO_GL=egl"):
        Renderer(env)

    def refuse(w, h):
        raise OSError("no EGL display")

    monkeypatch.setattr(mujoco, "GLContext", refuse)
    with pytest.raises(RuntimeError, match="no EGL display.*MUJOCO_GL=egl"):
        Renderer(env)
