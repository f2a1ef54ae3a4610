"""Geodesic distance: the free space on a fine grid, the distance field to a goal, lookups.

Free space (numpy, once per scene): a fine cell (0.1 m by default) is free when its centre
is at least the agent radius from every wall cell, and it belongs to the largest connected
free component (so every free fine cell can reach every other one).

The distance field is per GOAL, so it is computed at reset, in JAX: Bellman relaxation
d(p) = min_k d(p + o_k) + c_k to a fixed point, over a 16-neighbour stencil: the 8
king moves plus the 8 knight moves (cost sqrt(5)). Knight moves bring the worst-case
overestimate of the Euclidean distance in open space from 8.2% (8 neighbours) to 2.7%;
a path that hugs a wall corner in a 1 m corridor comes out up to ~6% long (the lattice
cannot follow the radius-wide arc around the corner; tests/envs/test_maze.py pins one).
Two things make it fast and exact:
- integer costs (1000 units per fine cell): in float32 the loop never settles, as each
  new path order shaves an ulp off some sum;
- long jumps: the king moves are also taken 4 and 16 cells at a time where every cell in
  between is free. A jump costs exactly the sum of its unit steps, so the fixed point is
  unchanged, but a corridor is crossed in a few iterations instead of one per cell
  (~80 instead of ~700 iterations on a 72 m serpentine; ~5 ms per goal on one CPU core).
A diagonal step is allowed only where both cells beside it are free (no corner cutting).

The state keeps the field as uint16 centimetres (65535 = not reachable): half the memory
of float32 at 1 cm resolution; lookups are bilinear over the free corners only.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy import ndimage

from .config import MazeConfig

UNITS_PER_FINE = 1000  # integer distance units per fine cell
UNREACHABLE_CM = 65535
_INF = 1 << 30
_KINGS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))
_KNIGHTS = ((-1, -2), (-1, 2), (1, -2), (1, 2), (-2, -1), (-2, 1), (2, -1), (2, 1))
_JUMPS = (1, 4, 16)
_PAD = max(_JUMPS)


def free_space(walls: np.ndarray, config: MazeConfig) -> np.ndarray:
    """bool [F, F]: fine cells whose centre the agent can occupy, in the main component."""
    n, h = config.fine, config.fine_size
    centre = (np.arange(n) + 0.5) * h
    py, px = np.meshgrid(centre, centre, indexing="ij")
    cy, cx = (py // config.cell_size).astype(int), (px // config.cell_size).astype(int)
    padded = np.pad(walls, 1, constant_values=True)
    clearance = np.full((n, n), np.inf)
    # The radius is below half a cell, so only the 3x3 cells around a point can touch it.
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            wy, wx = cy + dy, cx + dx
            is_wall = padded[wy + 1, wx + 1]
            qy = np.clip(py, wy * config.cell_size, (wy + 1) * config.cell_size)
            qx = np.clip(px, wx * config.cell_size, (wx + 1) * config.cell_size)
            clearance = np.where(is_wall, np.minimum(clearance, np.hypot(py - qy, px - qx)), clearance)
    free = clearance >= config.radius
    labels, count = ndimage.label(free)
    if count == 0:
        raise ValueError("the layout has no free space for the agent")
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes))


def _shift(a: jax.Array, dy: int, dx: int, fill) -> jax.Array:
    """out[y, x] = a[y + dy, x + dx], `fill` outside."""
    n = a.shape[0]
    p = jnp.pad(a, _PAD, constant_values=fill)
    return p[_PAD + dy : _PAD + dy + n, _PAD + dx : _PAD + dx + n]


def _stencil(free: jax.Array):
    """The moves and, packed as one bit per move in a uint32 [F, F], where each is allowed."""
    moves, masks = [], []
    for dy, dx in _KINGS:
        ok = free & _shift(free, dy, dx, False)
        if dy and dx:
            ok = ok & _shift(free, dy, 0, False) & _shift(free, 0, dx, False)
        by_len = {1: ok}
        for short, long in zip(_JUMPS[:-1], _JUMPS[1:]):
            m = by_len[short]
            reps = long // short
            acc = m
            for i in range(1, reps):
                acc = acc & _shift(m, i * short * dy, i * short * dx, False)
            by_len[long] = acc
        unit = UNITS_PER_FINE * (math.sqrt(2.0) if dy and dx else 1.0)
        for k in _JUMPS:
            moves.append((k * dy, k * dx, int(round(k * unit))))
            masks.append(by_len[k])
    for dy, dx in _KNIGHTS:
        # The straight segment to a knight's target crosses the two cells beside it.
        sy, sx = (dy // 2, 0) if abs(dy) == 2 else (0, dx // 2)
        ok = free & _shift(free, dy, dx, False) & _shift(free, sy, sx, False) & _shift(free, dy - sy, dx - sx, False)
        moves.append((dy, dx, int(round(UNITS_PER_FINE * math.sqrt(5.0)))))
        masks.append(ok)
    bits = sum(m.astype(jnp.uint32) << i for i, m in enumerate(masks))
    return moves, bits


def distance_field(free: jax.Array, goal: jax.Array) -> jax.Array:
    """int32 [F, F]: geodesic distance in units (UNITS_PER_FINE per fine cell) from every
    free fine cell to the fine cell with flat index `goal`; _INF where unreachable."""
    n = free.shape[0]
    moves, bits = _stencil(free)
    d0 = jnp.full((n * n,), _INF, jnp.int32).at[goal].set(0).reshape(n, n)

    def relax(d):
        padded = jnp.pad(d, _PAD, constant_values=_INF)
        best = d
        for i, (dy, dx, cost) in enumerate(moves):
            neighbour = padded[_PAD + dy : _PAD + dy + n, _PAD + dx : _PAD + dx + n]
            allowed = ((bits >> i) & 1).astype(bool)
            best = jnp.minimum(best, jnp.where(allowed, neighbour + cost, _INF))
        return best

    def body(carry):
        d, _, it = carry
        new = relax(d)
        return new, jnp.any(new != d), it + 1

    # A fixed point is reached in at most one iteration per fine cell; far fewer in practice.
    d, _, _ = lax.while_loop(lambda c: c[1] & (c[2] < n * n), body, (d0, jnp.bool_(True), 0))
    return d


def to_metres(units: jax.Array) -> jax.Array:
    return units.astype(jnp.float32) * (1.0 / UNITS_PER_FINE)


def field_to_cm(units: jax.Array, config: MazeConfig) -> jax.Array:
    """int32 field in units -> uint16 centimetres, UNREACHABLE_CM where unreachable."""
    cm_per_unit = config.fine_size * 100.0 / UNITS_PER_FINE
    cm = jnp.round(units.astype(jnp.float32) * cm_per_unit)
    return jnp.where(units >= _INF, UNREACHABLE_CM, jnp.minimum(cm, UNREACHABLE_CM - 1)).astype(jnp.uint16)


def unit_distance(field_units: jax.Array, flat_index: jax.Array, config: MazeConfig) -> jax.Array:
    """Metres from a fine cell (flat index) to the goal, from an int32 field; inf if unreachable."""
    u = field_units.reshape(-1)[flat_index]
    return jnp.where(u >= _INF, jnp.inf, u.astype(jnp.float32) * (config.fine_size / UNITS_PER_FINE))


def lookup(field_cm: jax.Array, pos: jax.Array, config: MazeConfig) -> jax.Array:
    """Geodesic metres to the goal at a continuous position [.., 2] (x, y): bilinear
    over the free corners of the fine cell around it; inf where none is free."""
    n, h = config.fine, config.fine_size
    gx = pos[..., 0] / h - 0.5
    gy = pos[..., 1] / h - 0.5
    x0, y0 = jnp.floor(gx), jnp.floor(gy)
    fx, fy = gx - x0, gy - y0
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    total = jnp.zeros_like(fx)
    weight = jnp.zeros_like(fx)
    flat = field_cm.reshape(-1)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            yy, xx = jnp.clip(y0 + dy, 0, n - 1), jnp.clip(x0 + dx, 0, n - 1)
            v = flat[yy * n + xx]
            ok = v != UNREACHABLE_CM
            w = jnp.where(ok, wy * wx, 0.0)
            total = total + w * v.astype(jnp.float32)
            weight = weight + w
    return jnp.where(weight > 1e-6, total / jnp.maximum(weight, 1e-6) * 0.01, jnp.inf)
