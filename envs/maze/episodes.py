"""Episode draws: a goal, its distance field, and a start in the difficulty band.

Difficulty is the geodesic start-goal distance (paper A.5): easy 1.5-3 m, medium 3-5 m,
hard 5-10 m; "any" (1.5-10 m) covers all three, for training data. The distance is the
any-angle shortest path length (anyangle.py, within 0.13% of the exact one), which is also
SPL's l. The draw is a pure function of the key: the goal is a uniform free fine cell, its
distance field is computed (geodesic.py), and the start is drawn uniformly from the free
fine cells whose lattice distance lies in [LOWER_SLACK * lo, UPPER_SLACK * hi] until one's
any-angle length lies in [lo, hi] (up to MAX_STARTS draws). Over the evaluation episodes
the lattice distance ran 0.12% below to 8.5% above the exact length (docs/maze.md), so that
range holds every cell of the band, and the start is uniform over the cells whose any-angle
length lies in the band. Only when a goal has no
such start (a goal deep in a small scene, for the hard band) is a new goal drawn, up to
MAX_ATTEMPTS times; `valid` is False if even that failed.

Start and goal sit at fine-cell centres (a 0.1 m lattice). The start heading is uniform.
The goal heading is the first of 4 uniform draws that sees at least GOAL_VIEW_DEPTH
metres ahead (else the deepest of the 4): Habitat's goal images face a random way too,
but one taken 20 cm from a blank wall shows nothing that identifies the goal.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from . import anyangle, geodesic, render
from .config import MazeConfig
from .scene import SceneTable

DIFFICULTIES = ("easy", "medium", "hard", "any")
BANDS = ((1.5, 3.0), (3.0, 5.0), (5.0, 10.0), (1.5, 10.0))
MAX_ATTEMPTS = 8
MAX_STARTS = 16
LOWER_SLACK, UPPER_SLACK = 0.98, 1.15
GOAL_VIEW_DEPTH = 1.5
GOAL_YAW_DRAWS = 4


def difficulty_index(name: str) -> int:
    if name not in DIFFICULTIES:
        raise ValueError(f"unknown difficulty {name!r}; choose one of {', '.join(DIFFICULTIES)}")
    return DIFFICULTIES.index(name)


@struct.dataclass
class Episode:
    start_pos: jax.Array  # float32 [2], metres (x, y)
    start_yaw: jax.Array  # float32 []
    goal_pos: jax.Array  # float32 [2]
    goal_yaw: jax.Array  # float32 []
    field: jax.Array  # uint16 [F, F], geodesic centimetres to the goal
    geodesic: jax.Array  # float32 [], start-goal any-angle shortest path metres (l of SPL)
    valid: jax.Array  # bool [], a start in the band was found


def cell_centre(flat_index: jax.Array, config: MazeConfig) -> jax.Array:
    n, h = config.fine, config.fine_size
    return jnp.stack([(flat_index % n + 0.5) * h, (flat_index // n + 0.5) * h]).astype(jnp.float32)


def sample(table: SceneTable, scene: jax.Array, difficulty: jax.Array, rng: jax.Array, config: MazeConfig) -> Episode:
    free = table.free[scene]
    flat_free = free.reshape(-1)
    band = jnp.asarray(BANDS, jnp.float32)[difficulty]
    to_units = geodesic.UNITS_PER_FINE / config.fine_size
    lo_units, hi_units = LOWER_SLACK * band[0] * to_units, UPPER_SLACK * band[1] * to_units
    graph = anyangle.table_graph(table, scene)
    nodes, node_ok, node_dist, boxes, box_ok = graph

    def attempt(i):
        key = jax.random.fold_in(rng, i)
        k_goal, k_start = jax.random.split(key)
        goal = jax.random.categorical(k_goal, jnp.where(flat_free, 0.0, -jnp.inf))
        goal_pos = cell_centre(goal, config)
        field = geodesic.distance_field(free, goal)
        flat = field.reshape(-1)
        candidate = flat_free & (flat >= lo_units) & (flat <= hi_units)
        logits = jnp.where(candidate, 0.0, -jnp.inf)
        via_goal = anyangle.to_goal(goal_pos, *graph, config.radius)

        def draw(j):
            start = jax.random.categorical(jax.random.fold_in(k_start, j), logits)
            l = anyangle.length_from(
                cell_centre(start, config), goal_pos, via_goal, nodes, node_ok, boxes, box_ok, config.radius
            )
            return start, l, (l >= band[0]) & (l <= band[1])

        def redraw(c):
            return (c[0] + 1,) + draw(c[0] + 1)

        _, start, l, ok = lax.while_loop(
            lambda c: ~c[3] & (c[0] < MAX_STARTS - 1), redraw, (jnp.int32(0),) + draw(jnp.int32(0))
        )
        return goal, start, field, l, ok & jnp.any(candidate)

    def retry(carry):
        i = carry[0] + 1
        return (i,) + attempt(i)

    first = (jnp.int32(0),) + attempt(0)
    _, goal, start, field, l, found = lax.while_loop(lambda c: ~c[5] & (c[0] < MAX_ATTEMPTS - 1), retry, first)

    goal_pos = cell_centre(goal, config)
    k_yaw, k_goal_yaw = jax.random.split(jax.random.fold_in(rng, MAX_ATTEMPTS))
    candidates = jax.random.uniform(k_goal_yaw, (GOAL_YAW_DRAWS,), minval=-jnp.pi, maxval=jnp.pi)
    depth = render.view_depth(table, scene, goal_pos, candidates, config)
    deep = depth >= GOAL_VIEW_DEPTH
    pick = jnp.where(jnp.any(deep), jnp.argmax(deep), jnp.argmax(depth))
    return Episode(
        start_pos=cell_centre(start, config),
        start_yaw=jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi),
        goal_pos=goal_pos,
        goal_yaw=candidates[pick],
        field=geodesic.field_to_cm(field, config),
        geodesic=l,
        valid=found,
    )
