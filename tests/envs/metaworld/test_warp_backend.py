"""MJX's Warp route (envs/metaworld/warp_backend.py, render_warp.py).

Two halves:
  * Pure pieces that run in the main environment (mujoco 3.3.0, no warp): the batch
    touch-force reduction on a synthetic contact pool against a per-world loop, the
    static-geom poses against MuJoCo C after a reset moves a fixture, the pixel unpacking,
    and the clear error a WarpEnv gives where the route is not installed.
  * WarpEnv itself against NativeEnv, which needs mujoco >= 3.17 with warp-lang
    (`make test-warp` builds that environment, .venv-warp, and runs this file there with
    DM_JAX_REQUIRE_WARP=1, so a broken install fails instead of skipping). On the CPU
    MuJoCo Warp runs its kernels through its own clang; the first run compiles them (~40 s).
"""

from __future__ import annotations

import os
import types

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.metaworld import tasks as task_lib
from envs.metaworld.sim import Index, load_model
from envs.metaworld.warp_backend import StaticGeoms, touch_forces_warp, warp_available

WARP_MISSING = warp_available()
REQUIRE = os.environ.get("DM_JAX_REQUIRE_WARP") == "1"


def needs_warp():
    if WARP_MISSING:
        if REQUIRE:
            pytest.fail(f"DM_JAX_REQUIRE_WARP=1 but {WARP_MISSING}")
        pytest.skip(WARP_MISSING)


# --- pure pieces (no warp needed) ---------------------------------------------------------


def _pick_place_index():
    task = task_lib.make("pick-place-v3")
    return Index.from_model(load_model(task.xml_path), task.touch_geoms)


def test_touch_forces_warp_matches_a_per_world_sum():
    index = _pick_place_index()
    pads = [index.geom["leftpad_geom"], index.geom["rightpad_geom"]]
    touch = [index.geom[g] for g in index.touch_geoms]
    other = 0  # the floor: never a touch geom
    rng = np.random.default_rng(0)
    n_worlds, njmax, C, nacon = 3, 12, 16, 11
    world = rng.integers(0, n_worlds, C)
    a = rng.choice(pads + [other], C)
    b = rng.choice(touch + [other], C)
    swap = rng.random(C) < 0.5  # geom order within a pair does not matter
    geom = np.stack([np.where(swap, b, a), np.where(swap, a, b)], 1)
    row = rng.integers(-1, njmax, C)  # -1: a contact with no constraint row
    efc = rng.uniform(0, 5, (n_worlds, njmax)).astype(np.float32)
    impl = types.SimpleNamespace(
        contact__geom=jnp.asarray(geom),
        contact__worldid=jnp.asarray(world),
        contact__efc_address=jnp.asarray(np.stack([row] * 3, 1)),
        nacon=jnp.asarray([nacon]),
        efc__force=jnp.asarray(efc),
    )
    got = np.asarray(touch_forces_warp(types.SimpleNamespace(_impl=impl), index, n_worlds))
    want = np.zeros((n_worlds, 2, len(touch)))
    for c in range(nacon):  # slots past nacon are stale
        if row[c] < 0:
            continue
        for side, pad in enumerate(pads):
            for k, g in enumerate(touch):
                if set(geom[c]) == {pad, g}:
                    want[world[c], side, k] += efc[world[c], row[c]]
    assert want.sum() > 0
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_touch_forces_warp_without_touch_geoms_is_empty():
    task = task_lib.make("reach-v3")
    index = Index.from_model(load_model(task.xml_path), ())
    assert touch_forces_warp(None, index, 5).shape == (5, 2, 0)


@pytest.mark.parametrize(
    "name,body", [("window-close-v3", "window"), ("drawer-open-v3", "drawer"), ("button-press-topdown-v3", "box")]
)
def test_static_geom_poses_follow_a_moved_fixture(name, body):
    """The poses StaticGeoms computes from body_pos are MuJoCo C's geom_xpos/xmat after the
    same body_pos edit and mj_forward."""
    m = load_model(task_lib.make(name).xml_path)
    st = StaticGeoms(m)
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    assert b in st.bodies, f"{body} should be a static body of {name}"
    moved = [g for g in st.geoms if b in _ancestors(m, m.geom_bodyid[g])]
    assert moved, f"no static geom under {body}"
    m.body_pos[b] += np.array([0.07, -0.05, 0.03])
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    gpos, gmat = st.poses(jnp.asarray(m.body_pos, jnp.float32))
    np.testing.assert_allclose(np.asarray(gpos), d.geom_xpos[st.geoms], atol=2e-6)
    np.testing.assert_allclose(np.asarray(gmat).reshape(-1, 9), d.geom_xmat[st.geoms], atol=2e-6)


def _ancestors(m, b):
    out = {int(b)}
    while b:
        b = m.body_parentid[b]
        out.add(int(b))
    return out


def test_unpack_rgb_channels_and_orientation():
    from envs.metaworld.render_warp import unpack_rgb

    size = 3
    r, g, bl = np.arange(9).reshape(3, 3), 10 + np.arange(9).reshape(3, 3), 20 + np.arange(9).reshape(3, 3)
    packed = (0xFF << 24) | (r << 16) | (g << 8) | bl
    img = np.asarray(unpack_rgb(jnp.asarray(packed.reshape(1, 9), jnp.uint32), size))
    assert img.shape == (1, 3, 3, 3) and img.dtype == np.uint8
    want = np.stack([r, g, bl], -1)[::-1, ::-1]  # turned by 180 degrees, as render.py's frames
    np.testing.assert_array_equal(img[0], want)


def test_a_dataset_keeps_one_renderer(tmp_path):
    from envs.metaworld.collect import RENDERER_FILE, check_renderer

    check_renderer(str(tmp_path), "opengl")
    assert (tmp_path / RENDERER_FILE).exists()
    check_renderer(str(tmp_path), "opengl")  # the same renderer: fine
    with pytest.raises(ValueError, match="rendered by 'opengl'"):
        check_renderer(str(tmp_path), "warp")
    from dm_jax.data import DatasetError, dataset_renderer

    assert dataset_renderer(str(tmp_path)) == "opengl" and dataset_renderer(str(tmp_path / "none")) is None
    (tmp_path / RENDERER_FILE).write_text("{not json")
    with pytest.raises(DatasetError, match="unreadable renderer record"):
        dataset_renderer(str(tmp_path))


@pytest.mark.skipif(WARP_MISSING is None, reason="the route is installed here")
def test_warp_env_says_what_is_missing():
    from envs.metaworld import make

    with pytest.raises(RuntimeError, match="Warp route needs mujoco"):
        make("reach-v3", 2, backend="warp")
    with pytest.raises(ValueError, match="contacts_per_env must be >= 1"):
        make("reach-v3", 2, backend="warp", contacts_per_env=0)


# --- WarpEnv against NativeEnv (mujoco >= 3.17 with warp-lang) ------------------------------


def _closed_loop(name, steps, n=2):
    """The task's expert on NativeEnv; the same actions replayed on WarpEnv (open loop, so a
    difference cannot feed back through the policy). Returns the per-step max |obs| and
    |reward| differences and both success traces."""
    import jax

    from envs.metaworld import make
    from envs.metaworld.variations import eval_variations
    from envs.metaworld.warp_backend import WarpEnv, overflow

    rv = eval_variations(name, range(n))
    we, ne = make(name, n, "warp", stop_on_success=False), make(name, n, threads=1, stop_on_success=False)
    assert isinstance(we, WarpEnv)
    ws, ns = we.reset(rv), ne.reset(rv)
    obs_d = [np.abs(np.asarray(ws.obs) - ns.obs).max()]
    rew_d, ws_succ, ns_succ = [], [], []
    expert = jax.jit(jax.vmap(we.task.expert))
    for _ in range(steps):
        a = np.clip(np.asarray(expert(ns.obs)), -1, 1)
        ws, ns = we.step(ws, a), ne.step(ns, a)
        obs_d.append(np.abs(np.asarray(ws.obs) - ns.obs).max())
        rew_d.append(np.abs(np.asarray(ws.reward) - ns.reward).max())
        ws_succ.append(np.asarray(ws.success))
        ns_succ.append(np.asarray(ns.success))
    return np.array(obs_d), np.array(rew_d), np.array(ws_succ), np.array(ns_succ), overflow(ws)


@pytest.mark.slow
def test_warp_env_grasps_as_native_does():
    """pick-place: touch forces (the grasp reward) come from the shared contact pool."""
    needs_warp()
    obs_d, rew_d, ws_succ, ns_succ, fill = _closed_loop("pick-place-v3", 70)
    assert obs_d.max() < 5e-3, obs_d.max()
    assert rew_d.max() < 5e-2, rew_d.max()
    assert ns_succ.any(0).all(), "the expert should succeed in 70 steps on native"
    np.testing.assert_array_equal(ws_succ.any(0), ns_succ.any(0))
    assert fill["contact_fill"] < 1 and fill["efc_fill"] < 1


@pytest.mark.slow
def test_warp_env_moves_static_fixtures_with_the_reset():
    """window-close: the reset moves the window body (a static fixture); without StaticGeoms
    its frame's collision geoms stay where the model put them and block the sash (the
    episode never succeeds), with it the run follows native."""
    needs_warp()
    obs_d, rew_d, ws_succ, ns_succ, _ = _closed_loop("window-close-v3", 95, n=1)
    assert ns_succ.any(), "the expert should succeed in 95 steps on native"
    assert obs_d.max() < 2e-2, obs_d.max()
    np.testing.assert_array_equal(ws_succ.any(0), ns_succ.any(0))


@pytest.mark.slow
def test_warp_env_done_envs_stay_frozen():
    import jax

    needs_warp()
    from envs.metaworld import make
    from envs.metaworld.variations import eval_variations

    env = make("reach-v3", 2, backend="warp", max_steps=3)
    s = env.reset(eval_variations("reach-v3", range(2)))
    acts = np.ones((2, 4), np.float32)
    for _ in range(3):
        s = env.step(s, acts)
    assert np.asarray(s.done).all()
    s2 = env.step(s, acts)
    for a, b in zip(jax.tree.leaves(s.base()), jax.tree.leaves(s2.base())):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(s.data.qpos), np.asarray(s2.data.qpos))
    with pytest.raises(ValueError, match="actions must have shape"):
        env.step(s, np.ones((3, 4), np.float32))


# --- eval.metaworld on the Warp route (physics and frames) --------------------------------


@pytest.mark.slow
def test_eval_on_warp_matches_native_and_renders(tmp_path):
    """`eval.metaworld --backend warp`: the expert's outcomes are native's, and an image
    policy gets 224x224 frames of the envs' own states from MuJoCo Warp's ray caster, close
    to the OpenGL frames of the same states (a ray caster shades differently: not equal)."""
    import jax

    needs_warp()
    from eval import metaworld as E

    rows = {
        b: E.evaluate_policies(
            ["reach-v3", "window-close-v3"], [E.expert_policy()], range(2), backend=b, log=lambda *a: None
        )
        for b in ("native", "warp")
    }
    for nat, wrp in zip(rows["native"], rows["warp"]):
        assert nat["task"] == wrp["task"] and nat["sr"] == wrp["sr"] == 1.0
        assert max(abs(a - b) for a, b in zip(nat["per_seed"]["first_success"], wrp["per_seed"]["first_success"])) <= 2

    seen = []
    expert = E.expert_policy()

    def act(carry, obs, key):
        seen.append(obs["frames"])
        return expert.act(carry, obs, key)

    looker = E.Policy("looker", expert.init, act, needs_frames=True)
    E.run_tasks(["reach-v3"], looker, [0, 1], backend="warp", max_steps=3)
    assert all(isinstance(f, jax.Array) for f in seen), "Warp frames should reach the policy on the device"
    seen = [np.asarray(f) for f in seen]
    assert len(seen) == 3 and seen[0].shape == (2, 224, 224, 3) and seen[0].dtype == np.uint8
    assert seen[0].std() > 10 and not np.array_equal(seen[0], seen[-1])  # a scene, and it moves
    from envs.metaworld import make
    from envs.metaworld.variations import eval_variations

    env = make("reach-v3", 2)
    gl, _ = env.render(env.reset(eval_variations("reach-v3", [0, 1])))
    env.close()
    assert np.abs(gl.astype(int) - seen[0].astype(int)).mean() < 25
    # the Warp env's own render: the ray caster's frames of its state, and the state back
    wenv = make("reach-v3", 2, backend="warp")
    frames, state = wenv.render(wenv.reset(eval_variations("reach-v3", [0, 1])))
    assert isinstance(frames, jax.Array) and frames.shape == (2, 224, 224, 3) and frames.dtype == jax.numpy.uint8
    assert np.abs(np.asarray(frames).astype(int) - seen[0].astype(int)).mean() < 2  # the same states' frames
    assert int(state.steps.sum()) == 0
    wenv.close()

    gif = tmp_path / "warp.gif"
    assert (
        E.main(
            [
                "--checkpoint",
                "none",
                "--reference",
                "expert",
                "--tasks",
                "reach",
                "--seeds",
                "2",
                "--backend",
                "warp",
                "--video",
                str(gif),
            ]
        )
        == 0
    )
    from PIL import Image

    assert Image.open(gif).size == (2 * 224, 224)


@pytest.mark.slow
def test_threaded_warp_setup_never_overlaps(monkeypatch):
    """MJX's Warp put_model / make_data switch Warp's process-wide default device to the CPU
    while they run, so a render context built meanwhile in another thread lands on the CPU
    (on an H100: `eval.metaworld --backend warp` failed so, in Warp's CPU compiler).
    eval.metaworld builds its envs and renderers in threads: no two of these calls may overlap.
    (On the CPU the default device is the CPU anyway, so the overlap itself is what is counted.)"""
    import threading
    import time

    needs_warp()
    from mujoco import mjx

    from envs.metaworld import render_warp, warp_backend
    from eval.metaworld import runner as R

    active, peak, count = [0], [0], threading.Lock()

    def counted(fn):
        def wrapper(*args, **kwargs):
            with count:
                active[0] += 1
                peak[0] = max(peak[0], active[0])
            try:
                time.sleep(0.05)  # widen the window that two unserialised calls would share
                return fn(*args, **kwargs)
            finally:
                with count:
                    active[0] -= 1

        return wrapper

    for name in ("put_model", "make_data", "create_render_context"):
        monkeypatch.setattr(mjx, name, counted(getattr(mjx, name)))
    # the compiles run outside the lock and are slow on the CPU: only the setup is under test
    monkeypatch.setattr(warp_backend.WarpEnv, "precompile", lambda self: setattr(self, "state_shape", None) or self)
    monkeypatch.setattr(render_warp.WarpRenderer, "precompile", lambda self, shape: self)
    names = ["reach-v3", "window-close-v3", "drawer-open-v3", "button-press-v3"]
    envs, frames = R._compiled_envs(names, 2, "warp", 10, frames=True, threads=3)
    assert [e.name for e in envs] == names and frames is not None
    assert peak[0] == 1, f"{peak[0]} Warp setup calls ran at once"


@pytest.mark.slow
def test_collect_on_warp(tmp_path):
    """`envs.metaworld.collect --backend warp`: expert episodes with Warp frames in the dataset
    format, waves of one size reuse one compiled env, and the dataset refuses OpenGL frames."""
    needs_warp()
    from dm_jax.data import EpisodeDataset
    from envs.metaworld.collect import collect

    out = str(tmp_path / "mw")
    rows = collect(["reach-v3"], out, 4, batch=2, backend="warp", progress_bar=False, log=lambda *a: None)
    assert rows[0]["episodes"] == 4 and rows[0]["expert_sr"] == 1.0
    ds = EpisodeDataset(out)
    assert len(ds) == 4
    ep = ds.episode(0)
    assert ep.frames.shape[1:] == (224, 224, 3) and len(ep.frames) == len(ep.action)
    with pytest.raises(ValueError, match="rendered by 'warp'"):
        collect(["reach-v3"], out, 6, batch=2, progress_bar=False, log=lambda *a: None)
