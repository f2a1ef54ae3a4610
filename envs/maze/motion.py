"""The agent's actions and how they move it: turns, forward steps, collisions with walls.

Actions are Habitat ImageNav's (dm_jax.tokenize.HABITAT_ACTIONS): STOP=0, MOVE_FORWARD=1
(0.25 m), TURN_LEFT=2, TURN_RIGHT=3 (30 degrees; left is counter-clockwise, towards +y).

The agent is a disk (config.radius). Collisions SLIDE, as habitat-sim does by default
(allow_sliding): a step into a wall keeps the part of the motion along the wall. The step
is taken in two halves; after each, the disk is pushed out of every wall cell it overlaps
(the 3x3 cells around it suffice: the radius is below half a cell), the four side cells
first, then the four corner cells, so that sliding along a flat wall made of several cells
meets no seam. Each half is shorter than the radius, so the centre never enters a wall
cell and the push direction is always defined. Should the disk still overlap a wall
afterwards (it cannot in one-cell-wide corridors), the move is refused.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dm_jax.tokenize import HABITAT_ACTIONS

from .config import MazeConfig

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = (
    HABITAT_ACTIONS.index(a) for a in ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")
)
NUM_ACTIONS = len(HABITAT_ACTIONS)

_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (1, -1), (-1, 1), (1, 1))


def wrap_angle(a: jax.Array) -> jax.Array:
    """Into [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def turn(yaw: jax.Array, action: jax.Array, config: MazeConfig) -> jax.Array:
    delta = jnp.where(action == TURN_LEFT, config.turn, jnp.where(action == TURN_RIGHT, -config.turn, 0.0))
    return wrap_angle(yaw + delta)


def _wall_cell(walls_flat: jax.Array, scene_base: jax.Array, ix, iy, g: int):
    inside = (ix >= 0) & (ix < g) & (iy >= 0) & (iy < g)
    cell = scene_base + jnp.clip(iy, 0, g - 1) * g + jnp.clip(ix, 0, g - 1)
    return ~inside | walls_flat[cell]


def _push_out(walls_flat, scene_base, p, config: MazeConfig):
    g, c, r = config.grid, config.cell_size, config.radius
    cx = jnp.floor(p[0] / c).astype(jnp.int32)
    cy = jnp.floor(p[1] / c).astype(jnp.int32)
    for dx, dy in _NEIGHBOURS:
        ix, iy = cx + dx, cy + dy
        wall = _wall_cell(walls_flat, scene_base, ix, iy, g)
        lo = jnp.stack([ix, iy]).astype(jnp.float32) * c
        q = jnp.clip(p, lo, lo + c)
        v = p - q
        dist = jnp.sqrt(jnp.sum(v * v))
        push = wall & (dist < r)
        p = jnp.where(push, q + v / jnp.maximum(dist, 1e-6) * r, p)
    return p


def clearance(walls_flat, scene_base, p, config: MazeConfig) -> jax.Array:
    """Distance from `p` to the nearest wall among the 3x3 cells around it."""
    g, c = config.grid, config.cell_size
    cx = jnp.floor(p[0] / c).astype(jnp.int32)
    cy = jnp.floor(p[1] / c).astype(jnp.int32)
    best = jnp.float32(jnp.inf)
    for dx, dy in ((0, 0),) + _NEIGHBOURS:
        ix, iy = cx + dx, cy + dy
        wall = _wall_cell(walls_flat, scene_base, ix, iy, g)
        lo = jnp.stack([ix, iy]).astype(jnp.float32) * c
        dist = jnp.sqrt(jnp.sum((p - jnp.clip(p, lo, lo + c)) ** 2))
        best = jnp.where(wall, jnp.minimum(best, dist), best)
    return best


def forward(
    walls: jax.Array, scene: jax.Array, pos: jax.Array, yaw: jax.Array, config: MazeConfig
) -> tuple[jax.Array, jax.Array]:
    """One MOVE_FORWARD from `pos` along `yaw` with sliding. `walls` is the table's
    bool [S, G, G]. Returns (new position, collided)."""
    g = config.grid
    walls_flat = walls.reshape(-1)
    base = scene * (g * g)
    half = 0.5 * config.forward_step * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    p = pos
    for _ in range(2):
        p = _push_out(walls_flat, base, p + half, config)
    ok = clearance(walls_flat, base, p, config) >= config.radius - 1e-4
    p = jnp.where(ok, p, pos)
    wanted = pos + 2 * half
    collided = jnp.sum((p - wanted) ** 2) > 1e-8
    return p, collided
