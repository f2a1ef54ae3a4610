"""The oracle localiser (eval.maze_localise) and the legible scenes (MazeConfig.legible)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.maze import MazeConfig, MazeEnv, render, textures
from envs.maze import layout as layout_lib
from envs.maze import scene as scene_lib
from eval import maze_localise as L

ROOM = ("######", "#....#", "#....#", "#....#", "######")  # 4 x 3 cells


def test_candidate_poses_lie_in_the_free_space_at_every_heading():
    cfg = MazeConfig()
    free = scene_lib.build("Convoy").free
    pos, yaw = L.candidate_poses(free, cfg, 0.5)
    assert len(pos) == len(yaw) and len(pos) % L.HEADINGS == 0
    fine = (pos / cfg.fine_size).astype(int)
    assert free[fine[:, 1], fine[:, 0]].all()
    np.testing.assert_allclose(np.unique(yaw), np.arange(12) * np.pi / 6, atol=1e-6)
    coarse, _ = L.candidate_poses(free, cfg, 1.0)
    assert len(coarse) < len(pos)
    with pytest.raises(ValueError, match="spacing"):
        L.candidate_poses(free, cfg, 0.0)


def test_unit_rows_rank_by_centred_cosine():
    r = np.random.default_rng(0)
    x = jnp.asarray(r.integers(0, 256, (3, 8, 8, 3)), jnp.uint8)
    d = L.pixel_descriptor(x, 4)
    np.testing.assert_allclose(jnp.linalg.norm(d, axis=-1), 1.0, rtol=1e-5)
    brighter = L.pixel_descriptor(jnp.clip(x.astype(jnp.int32) + 10, 0, 255).astype(jnp.uint8), 4)
    score, idx = L.best_views(brighter, d)
    assert list(np.asarray(idx)) == [0, 1, 2] and (np.asarray(score) > 0.9).all()


def test_a_goal_on_the_grid_is_its_own_best_view():
    """A goal pose on the grid, at one of its headings, is matched to its own view (a hit);
    a random view would hit a few percent of the time (the chance)."""
    env = MazeEnv.from_names(("Convoy",), MazeConfig(image_size=64))
    pos, yaw = L.candidate_poses(np.asarray(env.table.free[0]), env.config, 1.0)
    # goal views see at least 3 m ahead, as the env's goal headings do (a bare wall close up
    # looks the same a cell further along it)
    depth = jax.vmap(lambda p, y: render.view_depth(env.table, 0, p, y[None], env.config)[0])(pos, yaw)
    pick = np.flatnonzero(np.asarray(depth) > 3.0)[[0, 10, 20]]
    states = jax.jit(jax.vmap(env.reset_to, in_axes=(None, 0, 0, 0, 0)))(
        0, jnp.asarray(pos[pick]), jnp.asarray(yaw[pick]), jnp.asarray(pos[pick]), jnp.asarray(yaw[pick])
    )
    methods = {"pixels": lambda x: L.pixel_descriptor(x, 64)}
    out = L.localise_scene(env, 0, states, methods, 1.0)
    assert out["methods"]["pixels"]["hits"] == 3 and out["views"] == len(pos)
    assert 0 < out["chance"] < 0.1


def test_wall_runs_split_straight_walls():
    faces = [(1, 0, 1), (2, 0, 1), (3, 0, 1), (0, 1, 3), (0, 2, 3), (0, 4, 3)]
    runs = scene_lib.wall_runs(faces)
    assert sorted(len(r) for r in runs) == [1, 2, 3]
    assert [(1, 0, 1), (2, 0, 1), (3, 0, 1)] in runs


def test_legible_scenes_give_each_wall_its_finish_and_a_poster():
    """MazeConfig(legible=True) changes only the wall textures: each straight wall of a region
    has one finish, no two walls of the scene share one, every wall of 2+ cells carries a
    poster, no poster repeats; the default scene is the one built without the option."""
    cfg = MazeConfig(legible=True)
    room = scene_lib.from_layout("room", layout_lib.from_ascii(ROOM), seed=0, config=cfg)
    plain = scene_lib.from_layout("room", layout_lib.from_ascii(ROOM), seed=0, config=MazeConfig())
    assert np.array_equal(room.walls, plain.walls) and np.array_equal(room.free, plain.free)
    assert len(np.unique(plain.face_tex[plain.face_tex > 0])) <= 2  # one finish (and a poster)
    s = scene_lib.build("Beach", cfg)
    d = scene_lib.build("Beach")
    assert np.array_equal(s.walls, d.walls) and np.array_equal(s.region, d.region)
    faces: dict = {}
    g = s.walls.shape[0]
    for y, x in np.argwhere(s.walls):
        for f, (nx, ny) in enumerate(scene_lib.FACE_NORMALS):
            yy, xx = y + ny, x + nx
            if 0 <= yy < g and 0 <= xx < g and not s.walls[yy, xx]:
                faces.setdefault(int(s.region[yy, xx]), []).append((int(y), int(x), f))
    finishes, posters = [], []
    kinds = layout_lib.generate(scene_lib.splits.scene_seed("Beach"), scene_lib.splits.family_of("Beach")).kinds
    for r, fs in faces.items():
        if kinds[r] == "door":
            continue
        for run in scene_lib.wall_runs(fs):
            tex = [int(s.face_tex[y, x, f]) for y, x, f in run]
            walls = {t for t in tex if t < textures.POSTER_BASE}
            assert len(walls) == 1
            finishes += list(walls)
            on = [t for t in tex if textures.POSTER_BASE <= t < textures.DOOR]
            assert len(on) == (len(run) >= 2)
            posters += on
    assert len(set(finishes)) == len(finishes) and len(set(posters)) == len(posters) > 10
