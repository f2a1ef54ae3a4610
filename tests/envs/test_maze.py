"""The maze env: scenes, reset/step under jit+vmap, collisions, turning, rendering,
geodesic distance, episode bands, metrics and the expert."""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.maze import (
    BANDS,
    DIFFICULTIES,
    MOVE_FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    MazeConfig,
    MazeEnv,
    anyangle,
    episode_metrics,
    expert_action,
    geodesic,
    layout,
    motion,
    rollout,
    scene_names,
    spl,
    success,
)
from envs.maze import episodes as episodes_lib
from envs.maze import scene as scene_lib

CFG = MazeConfig()
NO_RENDER = MazeConfig(render_obs=False)
EVAL = scene_names("eval")
R = CFG.radius


def hand_scene(rows, name="hand", config=CFG):
    """Row i of `rows` is y = i; '#' is a wall."""
    return scene_lib.from_layout(name, layout.from_ascii(rows), seed=0, config=config)


CORRIDOR = ["#######", "#.....#", "#######"]
ROOM = ["#######"] + ["#.....#"] * 5 + ["#######"]
ELL = ["#####", "#...#", "###.#", "###.#", "#####"]


@pytest.fixture(scope="module")
def eval_env():
    return MazeEnv.from_names(EVAL, CFG)


@pytest.fixture(scope="module")
def hand_env():
    return MazeEnv.from_scenes([hand_scene(CORRIDOR), hand_scene(ROOM), hand_scene(ELL)], CFG)


@pytest.fixture(scope="module")
def hand_fns(hand_env):
    return jax.jit(hand_env.reset_to), jax.jit(hand_env.step)


def walk(fns, state, actions):
    step = fns[1]
    states = []
    for a in actions:
        state = step(state, jnp.int32(a))
        states.append(state)
    return state, states


# --- scenes ------------------------------------------------------------------------


def _fingerprint(s) -> str:
    return hashlib.sha256(s.walls.tobytes() + s.face_tex.tobytes() + s.free.tobytes()).hexdigest()


def test_splits_have_the_original_counts_and_unique_names():
    assert scene_names("eval") == ("Convoy", "Beach", "Cooperstown", "Eagerville")
    assert scene_names("heldout") == ("Goffs", "Hominy", "Hillsdale", "Micanopy", "Rosser")
    train = scene_names("train")
    assert len(train) == 72 + 61 + 800
    assert sum(n.startswith("train-gibson-") for n in train) == 72
    assert sum(n.startswith("train-mp3d-") for n in train) == 61
    assert sum(n.startswith("train-hm3d-") for n in train) == 800
    everything = train + scene_names("eval") + scene_names("heldout")
    assert len(set(everything)) == len(everything)


def test_scene_is_a_function_of_its_name_across_processes():
    scene_lib.build.cache_clear()
    a = scene_lib.build("Convoy")
    scene_lib.build.cache_clear()
    b = scene_lib.build("Convoy")
    assert _fingerprint(a) == _fingerprint(b)
    assert _fingerprint(a) != _fingerprint(scene_lib.build("Beach"))
    # Another interpreter (another hash() salt) builds the very same maze.
    code = (
        "import hashlib; from envs.maze.scene import build; s = build('Convoy'); "
        "print(hashlib.sha256(s.walls.tobytes() + s.face_tex.tobytes() + s.free.tobytes()).hexdigest())"
    )
    env = dict(os.environ, PYTHONHASHSEED="12345", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))),
        env=env,
    )
    assert out.stdout.strip() == _fingerprint(a)


def test_scenes_have_rooms_posters_and_connected_free_space():
    from envs.maze import textures

    for name in EVAL + ("train-mp3d-000", "train-hm3d-799"):
        s = scene_lib.build(name)
        assert s.walls[0].all() and s.walls[:, 0].all() and s.walls[-1].all() and s.walls[:, -1].all()
        faces = s.face_tex[s.walls]
        assert ((faces >= textures.POSTER_BASE) & (faces < textures.DOOR)).sum() >= 3
        assert len(np.unique(faces)) >= 5
        assert s.free.sum() > 2000  # >= 20 m^2 of free space at 0.1 m


def test_unknown_scene_names_raise_with_the_valid_ones():
    with pytest.raises(ValueError, match="Convoy.*Goffs.*train-hm3d-000..799"):
        MazeEnv.from_names(["Springfield"])
    with pytest.raises(ValueError, match="train-gibson-000..071"):
        scene_lib.build("train-gibson-072")
    with pytest.raises(ValueError, match="splits are eval, heldout, train"):
        scene_names("test")


def test_cli_lists_the_splits():
    out = subprocess.run(
        [sys.executable, "-m", "envs.maze"],
        capture_output=True,
        text=True,
        check=True,
        cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))),
    )
    assert "Convoy, Beach, Cooperstown, Eagerville" in out.stdout
    assert "train (933 scenes)" in out.stdout


# --- reset / step under jit and vmap ------------------------------------------------


def test_reset_is_a_function_of_the_key(eval_env):
    reset = jax.jit(eval_env.reset)
    a = reset(jax.random.key(7), 1, 2)
    b = reset(jax.random.key(7), 1, 2)
    c = reset(jax.random.key(8), 1, 2)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.pos), np.asarray(c.pos))
    assert a.obs.shape == (224, 224, 3) and a.obs.dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(a.proprio), np.zeros(44, np.float32))


def test_jit_vmap_over_mixed_scenes(eval_env):
    n = 8
    scenes = jnp.array([0, 1, 2, 3, 3, 2, 1, 0])
    diffs = jnp.array([0, 1, 2, 0, 1, 2, 3, 3])
    state = jax.jit(jax.vmap(eval_env.reset))(jax.random.split(jax.random.key(0), n), scenes, diffs)
    state = jax.jit(jax.vmap(eval_env.step))(state, jnp.array([1, 2, 3, 1, 1, 2, 3, 0], jnp.int32))
    assert state.obs.shape == (n, 224, 224, 3)
    assert state.field.shape == (n, CFG.fine, CFG.fine)
    render_one = jax.jit(eval_env.render)
    for i in range(n):
        s = int(scenes[i])
        # Each env lives in its own scene: on its free space, seen through its walls.
        fine = np.floor(np.asarray(state.pos[i]) / CFG.fine_size).astype(int)
        assert scene_lib.build(EVAL[s]).free[fine[1], fine[0]]
        np.testing.assert_array_equal(np.asarray(state.obs[i]), np.asarray(render_one(s, state.pos[i], state.yaw[i])))
    assert bool(state.done[7]) and int(state.steps[7]) == 1


def test_done_state_is_frozen(hand_env, hand_fns):
    reset_to, step = hand_fns
    s = reset_to(0, jnp.array([1.55, 1.55]), 0.0, jnp.array([5.45, 1.55]), 0.0)
    s = step(s, jnp.int32(STOP))
    assert bool(s.done)
    t = step(s, jnp.int32(MOVE_FORWARD))
    np.testing.assert_array_equal(np.asarray(t.pos), np.asarray(s.pos))
    assert int(t.steps) == int(s.steps) and float(t.reward) == 0.0


def test_episode_ends_after_max_steps():
    env = MazeEnv.from_scenes([hand_scene(ROOM)], MazeConfig(max_steps=5, render_obs=False))
    s = env.reset_to(0, jnp.array([1.55, 1.55]), 0.0, jnp.array([4.45, 4.45]), 0.0)
    for _ in range(5):
        assert not bool(s.done)
        s = env.step(s, jnp.int32(TURN_LEFT))
    assert bool(s.done) and not bool(episode_metrics(s)["success"])


# --- motion --------------------------------------------------------------------------


def test_cannot_walk_through_a_wall(hand_fns):
    reset_to, step = hand_fns
    s = reset_to(0, jnp.array([1.55, 1.55]), 0.0, jnp.array([5.45, 1.55]), 0.0)
    s, states = walk(hand_fns, s, [MOVE_FORWARD] * 30)
    xs = np.array([float(t.pos[0]) for t in states])
    assert np.all(np.diff(xs) >= -1e-6) and xs.max() <= 6.0 - R + 1e-4
    assert xs[-1] == pytest.approx(6.0 - R, abs=1e-4)
    assert float(s.pos[1]) == pytest.approx(1.55, abs=1e-5)  # head-on: no sideways slide
    assert bool(states[-1].collided) and not bool(states[0].collided)


def test_collisions_slide_along_the_wall(hand_fns):
    reset_to, step = hand_fns
    # Heading 30 degrees off the top wall of the room (y = 6): the component along it remains.
    s = reset_to(1, jnp.array([1.55, 5.05]), math.radians(30), jnp.array([5.45, 1.55]), 0.0)
    s, states = walk(hand_fns, s, [MOVE_FORWARD] * 12)
    ys = np.array([float(t.pos[1]) for t in states])
    xs = np.array([float(t.pos[0]) for t in states])
    assert ys.max() <= 6.0 - R + 1e-4
    sliding = np.flatnonzero(np.isclose(ys, 6.0 - R, atol=1e-4))
    assert len(sliding) >= 3
    dx = np.diff(xs[sliding])
    np.testing.assert_allclose(dx, CFG.forward_step * math.cos(math.radians(30)), atol=2e-3)


def test_random_walk_stays_in_free_space():
    env = MazeEnv.from_names(EVAL[:1], NO_RENDER)
    s = env.reset(jax.random.key(3), 0, 3)
    actions = jax.random.choice(jax.random.key(4), 4, (400,), p=jnp.array([0.0, 0.7, 0.15, 0.15]))

    def body(st, a):
        st = env.step(st, a)
        return st, st.pos

    positions = jax.jit(lambda s, a: jax.lax.scan(body, s, a)[1])(s, actions)
    walls = scene_lib.build(EVAL[0]).walls
    table = env.table
    clear = jax.vmap(lambda p: motion.clearance(table.walls.reshape(-1), 0, p, NO_RENDER))(positions)
    assert float(clear.min()) >= R - 1e-3
    cells = np.floor(np.asarray(positions)).astype(int)
    assert not walls[cells[:, 1], cells[:, 0]].any()
    assert np.ptp(np.asarray(positions), axis=0).max() > 1.0  # it did get around


def test_turning_geometry(hand_fns):
    reset_to, step = hand_fns
    s0 = reset_to(1, jnp.array([3.55, 3.55]), 0.0, jnp.array([1.55, 1.55]), 0.0)
    s = step(s0, jnp.int32(TURN_LEFT))
    assert float(s.yaw) == pytest.approx(math.radians(30), abs=1e-6)
    np.testing.assert_array_equal(np.asarray(s.pos), np.asarray(s0.pos))
    assert float(s.path_length) == 0.0
    s = step(s0, jnp.int32(TURN_RIGHT))
    assert float(s.yaw) == pytest.approx(-math.radians(30), abs=1e-6)
    s, _ = walk(hand_fns, s0, [TURN_LEFT] * 12)
    assert math.cos(float(s.yaw)) == pytest.approx(1.0, abs=1e-5)
    # Left is counter-clockwise: three lefts from +x face +y.
    s, _ = walk(hand_fns, s0, [TURN_LEFT] * 3 + [MOVE_FORWARD])
    np.testing.assert_allclose(np.asarray(s.pos), [3.55, 3.55 + CFG.forward_step], atol=1e-5)
    assert float(s.path_length) == pytest.approx(CFG.forward_step, abs=1e-5)


# --- rendering -----------------------------------------------------------------------


def test_render_shape_and_pose_dependence(eval_env):
    render = jax.jit(eval_env.render)
    s = jax.jit(eval_env.reset)(jax.random.key(1), 0, 3)
    a = np.asarray(render(0, s.pos, s.yaw))
    assert a.shape == (224, 224, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, np.asarray(render(0, s.pos, s.yaw)))
    turned = np.asarray(render(0, s.pos, s.yaw + 0.5))
    moved = np.asarray(render(0, s.pos + jnp.array([0.05, 0.0]), s.yaw))
    other_scene = np.asarray(render(1, s.pos, s.yaw))
    for b in (turned, moved, other_scene):
        assert (a != b).any(axis=-1).mean() > 0.01
    # Walls, floor and ceiling are all in view: the image is not one flat colour.
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 20


def test_goal_image_is_the_view_from_the_goal_pose(eval_env):
    s = jax.jit(eval_env.reset)(jax.random.key(2), 2, 1)
    goal = np.asarray(jax.jit(eval_env.goal_image)(s))
    at_goal = s.replace(pos=s.goal_pos, yaw=s.goal_yaw)
    after = jax.jit(eval_env.step)(at_goal, jnp.int32(STOP))
    np.testing.assert_array_equal(np.asarray(after.obs), goal)
    assert not np.array_equal(np.asarray(s.obs), goal)


# --- geodesic distance and episodes ----------------------------------------------------


def _field_units(scene, goal_xy):
    free = jnp.asarray(scene.free)
    cell = np.floor(np.asarray(goal_xy) / CFG.fine_size).astype(int)
    return geodesic.distance_field(free, jnp.int32(cell[1] * CFG.fine + cell[0]))


def _field_metres(scene, goal_xy):
    return np.asarray(_field_units(scene, goal_xy)) / geodesic.UNITS_PER_FINE * CFG.fine_size


def _around_corner(s, g, c, r):
    """Shortest path from s to g around a disk of radius r at c (the inflated corner)."""
    s, g, c = map(np.asarray, (s, g, c))
    ds, dg = np.linalg.norm(s - c), np.linalg.norm(g - c)
    # The path wraps the side of the disk away from the wall: the reflex angle here.
    phi = 2 * math.pi - math.acos(np.dot(s - c, g - c) / (ds * dg))
    arc = phi - math.acos(r / ds) - math.acos(r / dg)
    return math.sqrt(ds**2 - r**2) + math.sqrt(dg**2 - r**2) + r * arc


def _dijkstra(free, goal_yx):
    """Reference: plain Dijkstra on the same 16-neighbour lattice (metres)."""
    import heapq

    n = free.shape[0]
    moves = []
    for dy in (-2, -1, 0, 1, 2):
        for dx in (-2, -1, 0, 1, 2):
            if (dy, dx) == (0, 0) or abs(dy) + abs(dx) == 4 or (abs(dy) == 2 and dx == 0) or (abs(dx) == 2 and dy == 0):
                continue
            if abs(dy) == 2 or abs(dx) == 2:  # knight: crosses the two cells beside it
                sy, sx = (dy // 2, 0) if abs(dy) == 2 else (0, dx // 2)
                side = [(sy, sx), (dy - sy, dx - sx)]
            else:  # king: a diagonal needs both orthogonal cells
                side = [(dy, 0), (0, dx)] if dy and dx else []
            moves.append((dy, dx, math.hypot(dy, dx) * CFG.fine_size, side))
    dist = np.full((n, n), np.inf)
    dist[goal_yx] = 0.0
    heap = [(0.0, goal_yx)]
    while heap:
        d, (y, x) = heapq.heappop(heap)
        if d > dist[y, x]:
            continue
        for dy, dx, c, side in moves:
            yy, xx = y + dy, x + dx
            if free[yy, xx] and all(free[y + a, x + b] for a, b in side) and d + c < dist[yy, xx]:
                dist[yy, xx] = d + c
                heapq.heappush(heap, (d + c, (yy, xx)))
    return dist


def test_geodesic_distance_on_hand_built_mazes():
    at = lambda f, xy: f[int(xy[1] / CFG.fine_size), int(xy[0] / CFG.fine_size)]
    corridor = hand_scene(CORRIDOR)
    f = _field_metres(corridor, (5.45, 1.55))
    assert at(f, (1.55, 1.55)) == pytest.approx(3.9, abs=1e-6)
    # The agent's centre keeps the radius from walls: 1 m corridor -> 0.64 m of free space.
    assert corridor.free[15].sum() == pytest.approx((5 - 2 * R) / CFG.fine_size, abs=1)
    assert corridor.free[:, 25].sum() == 6

    # Around the inner corner of an L (wall corner at (3, 2), inflated by the radius): the
    # path hugs the corner, so the lattice's any-angle error is largest here (3.35 m exact,
    # 3.54 m on the 0.1 m 16-neighbour lattice, which a reference Dijkstra confirms).
    ell = hand_scene(ELL)
    f = _field_metres(ell, (3.55, 3.55))
    exact = _around_corner((1.55, 1.55), (3.55, 3.55), (3.0, 2.0), R)
    assert exact == pytest.approx(3.350, abs=1e-3)
    assert exact - 0.01 <= at(f, (1.55, 1.55)) <= 1.06 * exact
    reference = _dijkstra(ell.free, (35, 35))
    assert np.array_equal(np.isfinite(reference), ell.free)
    assert np.abs(np.where(ell.free, f - reference, 0.0)).max() < 2e-4

    # Open room: at most the 16-neighbour stencil's 2.7% above the straight line.
    room = hand_scene(ROOM)
    f = _field_metres(room, (5.05, 2.55))
    for start in ((1.55, 1.55), (1.55, 5.05), (3.05, 5.35), (4.95, 1.25)):
        euclid = math.dist(start, (5.05, 2.55))
        assert euclid - 1e-6 <= at(f, start) <= 1.028 * euclid

    # Walls are unreachable; lookups interpolate between fine-cell centres.
    assert f[~room.free].min() > 1e4 and f[room.free].max() < 10
    cm = geodesic.field_to_cm(_field_units(room, (5.05, 2.55)), CFG)
    assert (np.asarray(cm)[~room.free] == geodesic.UNREACHABLE_CM).all()
    corners = [at(f, (x, y)) for x in (1.95, 2.05) for y in (2.95, 3.05)]
    mid = float(geodesic.lookup(cm, jnp.array([2.0, 3.0]), CFG))
    assert min(corners) - 0.01 <= mid <= max(corners) + 0.01
    assert float(geodesic.lookup(cm, jnp.array([1.55, 1.55]), CFG)) == pytest.approx(at(f, (1.55, 1.55)), abs=0.006)


def test_difficulty_bands_are_respected():
    env = MazeEnv.from_names(EVAL, NO_RENDER)
    n = 16
    scenes = jnp.tile(jnp.arange(4), 3 * n // 4)
    diffs = jnp.repeat(jnp.arange(3), n)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(5), 3 * n), scenes, diffs)
    assert bool(s.valid.all())
    l = np.asarray(s.geodesic)
    for d in range(3):
        lo, hi = BANDS[d]
        sel = np.asarray(diffs) == d
        assert ((l[sel] >= lo) & (l[sel] <= hi)).all(), DIFFICULTIES[d]
    # l is the any-angle length: never shorter than the exact shortest path, and on
    # average within 0.5% of it; the lattice field runs longer.
    planners = [anyangle.ExactPlanner(scene_lib.build(n, CFG).walls, R) for n in EVAL]
    pos, goal = np.asarray(s.pos), np.asarray(s.goal_pos)
    exact = np.array([planners[int(sc)].length(pos[i], goal[i]) for i, sc in enumerate(np.asarray(scenes))])
    assert (l >= exact - 1e-4).all() and np.mean(l / exact - 1) <= 0.005
    lattice = np.asarray(s.distance_to_goal)
    assert (lattice >= l - 0.01).all() and (lattice <= episodes_lib.UPPER_SLACK * l).all()
    assert np.mean(lattice / exact - 1) > np.mean(l / exact - 1)
    # Never shorter than the straight line.
    assert (l >= np.linalg.norm(pos - goal, axis=-1) - 1e-4).all()


# A 1 m wide loop around a 3 x 1 m block: from above the block to below it, the way round
# its left end wraps two of its corners.
DETOUR = ["#######", "#.....#", "#.###.#", "#.....#", "#######"]


def _detour_exact(s, g, r):
    """Around the block's left end, from s = (2, y0) above to g = (2, y1) below: a tangent
    to the circle at corner (2, 2), its arc, the straight run down x = 2 - r, and the
    mirror image at corner (2, 3)."""
    d = abs(s[1] - 2.0)
    tangent = math.sqrt(d**2 - r**2)
    arc = r * (math.pi / 2 - math.acos(r / d))
    return 2 * (tangent + arc) + 1.0


def test_anyangle_lengths_on_hand_built_layouts():
    cases = [
        # straight corridor: the straight line
        (CORRIDOR, (1.25, 1.55), (5.55, 1.55), 4.3),
        # one corner of an L (corner (3, 2))
        (ELL, (1.55, 1.55), (3.55, 3.55), _around_corner((1.55, 1.55), (3.55, 3.55), (3.0, 2.0), R)),
        # a detour round the end of a block (two corners)
        (DETOUR, (2.0, 1.5), (2.0, 3.5), _detour_exact((2.0, 1.5), (2.0, 3.5), R)),
    ]
    env = MazeEnv.from_scenes([hand_scene(rows) for rows, *_ in cases], NO_RENDER)
    reset_to = jax.jit(env.reset_to)
    for i, (rows, start, goal, known) in enumerate(cases):
        walls = layout.from_ascii(rows).walls
        exact = anyangle.exact_length(walls, start, goal, R)
        assert exact == pytest.approx(known, abs=1e-4), rows
        s = reset_to(i, jnp.array(start), 0.0, jnp.array(goal), 0.0)
        l = float(s.geodesic)
        # The env's l: never shorter than the exact path, and within the polygon's bound
        # (3.7 mm per corner wrapped a full 90 degrees).
        assert exact - 1e-5 <= l <= exact + 2 * 0.0037 + 1e-5, rows
    assert _detour_exact((2.0, 1.5), (2.0, 3.5), R) == pytest.approx(2.0656, abs=1e-4)
    # The lattice field at the ELL's start runs ~6% long; the any-angle l does not.
    s = reset_to(1, jnp.array([1.55, 1.55]), 0.0, jnp.array([3.55, 3.55]), 0.0)
    assert float(s.distance_to_goal) > 1.04 * float(s.geodesic)


def test_anyangle_segment_box_distance():
    box = np.array([1.0, 1.0, 2.0, 2.0])
    seg = lambda p, q: float(anyangle.segment_box_distance(np.array(p, float), np.array(q, float), box))
    assert seg((0.0, 1.5), (0.5, 1.5)) == pytest.approx(0.5)  # endpoint to a face
    assert seg((0.0, 0.0), (3.0, 3.0)) == 0.0  # through the box
    assert seg((0.0, 1.5), (3.0, 1.5)) == 0.0  # through, from outside both ends
    assert seg((2.5, 0.0), (2.5, 3.0)) == pytest.approx(0.5)  # parallel to a face
    assert seg((0.0, 3.0), (3.0, 3.0)) == pytest.approx(1.0)
    assert seg((2.0, 3.0), (3.0, 2.0)) == pytest.approx(math.sqrt(0.5))  # past a corner


# --- metrics -----------------------------------------------------------------------


def test_spl_and_success_formulas():
    # Habitat's rule: STOP and a geodesic distance strictly below 1 m.
    s = success(jnp.array([True, True, True, False, True]), jnp.array([0.5, 0.999, 1.0, 0.2, 1.01]))
    np.testing.assert_array_equal(np.asarray(s), [True, True, False, False, False])
    got = spl(jnp.array([True, True, False]), jnp.array([4.0, 4.0, 4.0]), jnp.array([5.0, 3.0, 4.0]))
    np.testing.assert_allclose(np.asarray(got), [0.8, 1.0, 0.0])


def test_spl_on_hand_built_episodes(hand_fns):
    reset_to, _ = hand_fns
    start, goal = jnp.array([1.55, 1.55]), jnp.array([4.55, 1.55])

    # Straight to the goal: 10 steps (2.5 m) leave 0.5 m; l = 3 m > p -> SPL 1.
    s = reset_to(0, start, 0.0, goal, 0.0)
    assert float(s.geodesic) == pytest.approx(3.0, abs=1e-4)
    s, _ = walk(hand_fns, s, [MOVE_FORWARD] * 10 + [STOP])
    m = episode_metrics(s)
    assert bool(m["success"]) and float(m["spl"]) == pytest.approx(1.0)
    assert float(m["distance_to_goal"]) == pytest.approx(0.5, abs=0.01)
    assert float(s.reward) == pytest.approx(2.5 - 0.01 + 0.0, abs=0.01)

    # A detour: start 2.5 m from the goal facing away, 0.5 m the wrong way, turn around,
    # 3 m to the goal: p = 3.5 m, l = 2.5 m, SPL = 2.5 / 3.5.
    s = reset_to(0, start + jnp.array([0.5, 0.0]), math.pi, goal, 0.0)
    s, _ = walk(hand_fns, s, [MOVE_FORWARD] * 2 + [TURN_LEFT] * 6 + [MOVE_FORWARD] * 12 + [STOP])
    assert float(s.geodesic) == pytest.approx(2.5, abs=1e-4)
    assert float(s.path_length) == pytest.approx(3.5, abs=1e-4)
    m = episode_metrics(s)
    assert bool(m["success"]) and float(m["spl"]) == pytest.approx(2.5 / 3.5, abs=1e-4)

    # Stopping 1.5 m short fails (SPL 0), and so does walking to the goal without STOP.
    s = reset_to(0, start, 0.0, goal, 0.0)
    s, _ = walk(hand_fns, s, [MOVE_FORWARD] * 6 + [STOP])
    m = episode_metrics(s)
    assert not bool(m["success"]) and float(m["spl"]) == 0.0
    assert float(m["distance_to_goal"]) == pytest.approx(1.5, abs=0.01)
    s = reset_to(0, start, 0.0, goal, 0.0)
    s, _ = walk(hand_fns, s, [MOVE_FORWARD] * 12)
    assert not bool(s.done) and not bool(episode_metrics(s)["success"])


# A wall cell whose corner (2, 2) juts into an L-shaped room.
CORNER = ["#####", "##..#", "#...#", "#...#", "#####"]


def test_success_is_geodesic_beside_a_wall_corner():
    env = MazeEnv.from_scenes([hand_scene(CORNER)], NO_RENDER)
    reset_to, step = jax.jit(env.reset_to), jax.jit(env.step)
    goal = jnp.array([2.25, 1.55])  # right of the wall cell
    beside = jnp.array([1.55, 2.25])  # above it: 0.99 m in a straight line, ~1.19 m around the corner
    s = reset_to(0, beside, 0.0, goal, 0.0)
    assert bool(s.valid)
    assert float(jnp.linalg.norm(beside - goal)) < 1.0 < float(s.distance_to_goal)
    s = step(s, jnp.int32(STOP))
    m = episode_metrics(s)
    assert bool(s.done) and not bool(m["success"]) and float(m["spl"]) == 0.0
    assert float(s.reward) == pytest.approx(-0.01, abs=1e-4)  # the slack penalty, no success bonus
    # In sight of the goal, 0.7 m away: the same STOP succeeds, with the bonus.
    s = step(reset_to(0, jnp.array([2.25, 2.25]), 0.0, goal, 0.0), jnp.int32(STOP))
    assert float(s.distance_to_goal) == pytest.approx(0.7, abs=0.02)
    assert bool(episode_metrics(s)["success"]) and float(s.reward) == pytest.approx(2.5 - 0.01, abs=1e-4)


# --- expert ----------------------------------------------------------------------------


def test_expert_succeeds_in_every_band():
    env = MazeEnv.from_names(["Convoy"], NO_RENDER)
    n = 64
    diffs = jnp.repeat(jnp.arange(3), n)
    run = jax.jit(lambda k, d: rollout(env, jax.vmap(env.reset)(k, jnp.zeros_like(d), d)))
    final = run(jax.random.split(jax.random.key(11), 3 * n), diffs)
    m = jax.tree.map(np.asarray, episode_metrics(final))
    for d in range(3):
        sel = np.asarray(diffs) == d
        assert m["success"][sel].mean() >= 0.95, DIFFICULTIES[d]
        assert m["spl"][sel].mean() >= 0.85, DIFFICULTIES[d]
    # The expert is a pure per-state function: batched == one by one.
    s = jax.vmap(env.reset)(jax.random.split(jax.random.key(12), 4), jnp.zeros(4, jnp.int32), jnp.arange(4) % 3)
    batched = jax.jit(jax.vmap(lambda st: expert_action(env, st)))(s)
    one = jax.jit(lambda st: expert_action(env, st))
    single = [int(one(jax.tree.map(lambda x, i=i: x[i], s))) for i in range(4)]
    assert batched.dtype == jnp.int32 and list(np.asarray(batched)) == single
