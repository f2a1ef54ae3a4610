"""The column raycaster: one pose -> uint8 [H, W, 3], pure jnp, vmappable.

Per image column, one ray is cast through the wall grid with a DDA (Amanatides-Woo, as in
Wolfenstein-style renderers); the hit gives the perpendicular distance, the wall face and
where along the face it was hit. Each pixel of the column is then a wall texel, or the
floor or the ceiling, whose colour depends on the row only (flat, distance shaded).

What keeps it fast on a CPU (docs/maze.md, Rendering; measured by bench/maze_render.py):
- the DDA is an early-exit while_loop (a fixed-length loop or an unrolled one is slower);
- everything per column (texture base index, shade, the row -> texel-row mapping as a
  fixed-point affine map) is computed once and fenced with lax.optimization_barrier;
  otherwise XLA fuses it into the pixel loop and recomputes it for every pixel;
- texels are uint32 0x00BBGGRR, shaded with one integer multiply for all channels;
- the uint32 frame is fenced again before it is bitcast to bytes, because fusing the
  gather into the byte conversion made the render about 2x slower in a probe.
Camera: pinhole at config.camera_height, horizontal FOV config.hfov_degrees, square image
(so the vertical FOV is the same). Yaw 0 looks along +x, and yaw grows counter-clockwise
(towards +y), so TURN_LEFT adds to it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import textures
from .config import MazeConfig
from .scene import SceneTable

_FOG = 0.12  # shade = side / (1 + _FOG * distance)
_SIDE_SHADE = (0.78, 0.78, 1.0, 1.0)  # per face: x-facing faces darker, a depth cue


def cast_rays(table: SceneTable, scene: jax.Array, pos: jax.Array, dirs: jax.Array, config: MazeConfig):
    """DDA for rays [N, 2] from `pos`, both in CELL units. Returns (t, face, cell_x,
    cell_y): the ray parameter at the hit in cells (the distance along the ray for unit
    directions, the perpendicular distance for camera rays whose forward component is 1),
    the face hit (scene.FACE_NORMALS order) and the wall cell."""
    g = config.grid
    n = dirs.shape[0]
    dx = jnp.where(jnp.abs(dirs[:, 0]) < 1e-9, 1e-9, dirs[:, 0])
    dy = jnp.where(jnp.abs(dirs[:, 1]) < 1e-9, 1e-9, dirs[:, 1])
    ix = jnp.full((n,), jnp.floor(pos[0]), jnp.int32)
    iy = jnp.full((n,), jnp.floor(pos[1]), jnp.int32)
    delta_x, delta_y = jnp.abs(1.0 / dx), jnp.abs(1.0 / dy)
    step_x = jnp.where(dx > 0, 1, -1)
    step_y = jnp.where(dy > 0, 1, -1)
    side_x = jnp.where(dx > 0, ix + 1 - pos[0], pos[0] - ix) * delta_x
    side_y = jnp.where(dy > 0, iy + 1 - pos[1], pos[1] - iy) * delta_y
    walls = table.walls.reshape(-1)
    base = scene * (g * g)

    def cond(c):
        return ~jnp.all(c[5]) & (c[6] < 2 * g + 2)

    def body(c):
        ix, iy, side_x, side_y, on_x, hit, it = c
        go_x = (side_x < side_y) & ~hit
        go_y = ~(side_x < side_y) & ~hit
        ix = ix + jnp.where(go_x, step_x, 0)
        iy = iy + jnp.where(go_y, step_y, 0)
        side_x = side_x + jnp.where(go_x, delta_x, 0.0)
        side_y = side_y + jnp.where(go_y, delta_y, 0.0)
        on_x = jnp.where(go_x, True, jnp.where(go_y, False, on_x))
        cell = base + jnp.clip(iy, 0, g - 1) * g + jnp.clip(ix, 0, g - 1)
        return ix, iy, side_x, side_y, on_x, hit | walls[cell], it + 1

    init = (ix, iy, side_x, side_y, jnp.zeros((n,), bool), jnp.zeros((n,), bool), 0)
    ix, iy, side_x, side_y, on_x, _, _ = lax.while_loop(cond, body, init)
    t = jnp.maximum(jnp.where(on_x, side_x - delta_x, side_y - delta_y), 1e-3)
    face = jnp.where(on_x, jnp.where(step_x > 0, 0, 1), jnp.where(step_y > 0, 2, 3))
    return t, face, jnp.clip(ix, 0, g - 1), jnp.clip(iy, 0, g - 1)


def _row_shades(config: MazeConfig) -> np.ndarray:
    """Per image row: the shade (0..256) of the floor or ceiling seen through it."""
    h, f = config.image_size, config.focal
    offset = np.arange(h) + 0.5 - h / 2
    height = np.where(offset < 0, config.wall_height - config.camera_height, config.camera_height)
    dist = height * f / np.maximum(np.abs(offset), 1e-3)
    shade = np.where(offset < 0, 1.0, 0.9) / (1.0 + _FOG * dist)
    return np.round(256 * shade).astype(np.uint32)


def _shade(texel: jax.Array, s: jax.Array) -> jax.Array:
    """Scales the three packed 8-bit channels by s/256 (s in 0..256) at once."""
    rb = ((texel & 0x00FF00FF) * s >> 8) & 0x00FF00FF
    g = ((texel & 0x0000FF00) * s >> 8) & 0x0000FF00
    return rb | g


def render(table: SceneTable, scene: jax.Array, pos: jax.Array, yaw: jax.Array, config: MazeConfig) -> jax.Array:
    """uint8 [H, W, 3]: the view from `pos` (x, y metres) with heading `yaw` (radians)."""
    h = w = config.image_size
    tv, tu = textures.TEX_V, textures.TEX_U
    forward = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    right = jnp.stack([jnp.sin(yaw), -jnp.cos(yaw)])
    half_width = np.tan(np.radians(config.hfov_degrees) / 2)
    plane = (2 * (np.arange(w) + 0.5) / w - 1) * half_width
    dirs = forward[None] + jnp.asarray(plane, jnp.float32)[:, None] * right[None]
    p = pos / config.cell_size
    t, face, cx, cy = cast_rays(table, scene, p, dirs, config)

    # Per column: texture column base, shade, and v(y) = (y * a_fix + b_fix) >> 16.
    g = config.grid
    hit = jnp.where(face < 2, p[1] + t * dirs[:, 1], p[0] + t * dirs[:, 0])
    t = t * config.cell_size
    u = hit - jnp.floor(hit)
    # Read every face left to right as seen from the room it faces.
    u = jnp.where((face == 0) | (face == 3), 1.0 - u, u)
    u_texel = jnp.clip((u * tu).astype(jnp.int32), 0, tu - 1)
    tex = table.face_tex.reshape(-1)[((scene * g + cy) * g + cx) * 4 + face]
    base = tex * (tv * tu) + u_texel
    a = t / config.focal * (tv / config.wall_height)
    b = (config.wall_height - config.camera_height) * (tv / config.wall_height) + (0.5 - h / 2) * a
    a_fix = jnp.round(a * 65536).astype(jnp.int32)
    b_fix = jnp.round(b * 65536).astype(jnp.int32)
    side = jnp.asarray(_SIDE_SHADE, jnp.float32)[face]
    shade = jnp.clip(jnp.round(256 * side / (1 + _FOG * t)), 0, 256).astype(jnp.uint32)

    # Floor and ceiling: one colour per row.
    rows = jnp.asarray(_row_shades(config))
    upper = jnp.arange(h) < h / 2
    background = _shade(jnp.where(upper, table.ceiling[scene], table.floor[scene]), rows)
    base, shade, a_fix, b_fix, background = lax.optimization_barrier((base, shade, a_fix, b_fix, background))

    y = jnp.arange(h, dtype=jnp.int32)[:, None]
    v = (y * a_fix[None] + b_fix[None]) >> 16
    # One unsigned compare tests 0 <= v < TEX_V; off the wall any in-range texel will do
    # (the background is selected), so a mask (TEX_V is a power of two) replaces a clip.
    on_wall = v.astype(jnp.uint32) < tv
    texel = table.atlas[base[None] + (v & (tv - 1)) * tu]
    pixels = jnp.where(on_wall, _shade(texel, shade[None]), background[:, None])
    pixels = lax.optimization_barrier(pixels)
    return lax.bitcast_convert_type(pixels, jnp.uint8)[..., :3]


def view_depth(table: SceneTable, scene: jax.Array, pos: jax.Array, yaw: jax.Array, config: MazeConfig) -> jax.Array:
    """Distance to the wall straight ahead, for each yaw of a vector [K]."""
    dirs = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
    return cast_rays(table, scene, pos / config.cell_size, dirs, config)[0] * config.cell_size
