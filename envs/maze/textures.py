"""The texture atlas every scene draws its walls from (numpy, built once, deterministic).

Three kinds of texture, each TEX_V x TEX_U texels (rows top to bottom of a wall, columns
left to right across one cell face):
- wall finishes: PATTERNS x HUES combinations (bricks, planks, tiles, ...), one per room;
- posters: a framed glyph (circle, cross, ...) in a colour, the landmarks that make a goal
  view recognisable; a scene never repeats one;
- a wooden door frame, drawn on the sides of every doorway.
Texels are packed as uint32 0x00BBGGRR, so that the renderer shades all three channels with
one integer multiply and the frame's bytes come out in R, G, B order (render.py).
"""

from __future__ import annotations

import colorsys
import functools

import numpy as np

TEX_V, TEX_U = 64, 32  # TEX_V must be a power of two: render.py masks texel rows with it

PATTERNS = (
    "plaster",
    "bricks",
    "planks",
    "stripes",
    "checker",
    "tiles",
    "diagonal",
    "dots",
    "waves",
    "wainscot",
    "diamonds",
    "pillars",
)
HUES = 12
GLYPHS = ("disc", "ring", "square", "diamond", "cross", "x", "triangle", "bars", "columns", "arrow", "half", "target")
POSTER_COLOURS = 8

NUM_WALL = len(PATTERNS) * HUES
POSTER_BASE = NUM_WALL
NUM_POSTERS = len(GLYPHS) * POSTER_COLOURS
DOOR = POSTER_BASE + NUM_POSTERS
NUM_TEXTURES = DOOR + 1


def wall_texture(pattern: int, hue: int) -> int:
    return pattern * HUES + hue


def poster_texture(glyph: int, colour: int) -> int:
    return POSTER_BASE + glyph * POSTER_COLOURS + colour


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """uint8 [..., 3] -> uint32 [...] as 0x00BBGGRR."""
    rgb = rgb.astype(np.uint32)
    return rgb[..., 0] | (rgb[..., 1] << 8) | (rgb[..., 2] << 16)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v)) * 255.0


def _pattern_mask(name: str, v: np.ndarray, u: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Accent weight in [0, 1] per texel; v, u are texel coordinates."""
    if name == "plaster":
        return 0.35 * noise
    if name == "bricks":
        row = v // 8
        joint = (v % 8 == 0) | (((u + 8 * (row % 2)) % 16) == 0)
        return np.where(joint, 1.0, 0.15 * noise)
    if name == "planks":
        return np.where(u % 8 == 0, 1.0, 0.25 * noise + 0.15 * ((u // 8) % 2))
    if name == "stripes":
        return ((v // 6) % 2).astype(float)
    if name == "checker":
        return (((v // 8) + (u // 8)) % 2).astype(float)
    if name == "tiles":
        return ((v % 10 == 0) | (u % 10 == 0)).astype(float)
    if name == "diagonal":
        return (((v + u) // 6) % 2).astype(float)
    if name == "dots":
        return (((v % 10) - 5) ** 2 + ((u % 10) - 5) ** 2 <= 6).astype(float)
    if name == "waves":
        return (np.sin(u / TEX_U * 4 * np.pi + v / 5.0) > 0.3).astype(float)
    if name == "wainscot":
        return np.where(v >= 40, 0.8 + 0.2 * (u % 6 == 0), np.where(v == 39, 1.0, 0.1 * noise))
    if name == "diamonds":
        return ((np.abs((v % 16) - 8) + np.abs((u % 16) - 8)) <= 4).astype(float)
    if name == "pillars":
        return np.where((u < 4) | (u >= TEX_U - 4), 1.0, 0.1 * noise)
    raise ValueError(name)


def _glyph_mask(name: str, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Glyph coverage on a picture area, y and x in [-1, 1]."""
    r = np.hypot(x, y)
    if name == "disc":
        return r < 0.7
    if name == "ring":
        return (r < 0.8) & (r > 0.45)
    if name == "square":
        return (np.abs(x) < 0.6) & (np.abs(y) < 0.6)
    if name == "diamond":
        return np.abs(x) + np.abs(y) < 0.75
    if name == "cross":
        return (np.abs(x) < 0.22) | (np.abs(y) < 0.22)
    if name == "x":
        return (np.abs(x - y) < 0.3) | (np.abs(x + y) < 0.3)
    if name == "triangle":
        return (y > -0.7) & (y < 0.7) & (np.abs(x) < (y + 0.7) * 0.6)
    if name == "bars":
        return ((y + 1) * 3 % 2) < 1
    if name == "columns":
        return ((x + 1) * 3 % 2) < 1
    if name == "arrow":
        return ((np.abs(y) < 0.2) & (x < 0.2)) | ((x >= 0.2) & (np.abs(y) < 0.8 - x))
    if name == "half":
        return x + 0.3 * y > 0
    if name == "target":
        return (r < 0.25) | ((r > 0.5) & (r < 0.75))
    raise ValueError(name)


@functools.cache
def atlas() -> np.ndarray:
    """uint32 [NUM_TEXTURES, TEX_V, TEX_U], packed texels."""
    rng = np.random.default_rng(20231017)
    v, u = np.meshgrid(np.arange(TEX_V), np.arange(TEX_U), indexing="ij")
    out = np.zeros((NUM_TEXTURES, TEX_V, TEX_U, 3))

    for p, name in enumerate(PATTERNS):
        for c in range(HUES):
            hue = c / HUES
            base = _hsv(hue, 0.35 + 0.25 * (p % 3) / 2, 0.85)
            accent = _hsv(hue + 0.04, 0.6, 0.45)
            a = _pattern_mask(name, v, u, rng.random((TEX_V, TEX_U)))[..., None]
            out[wall_texture(p, c)] = (1 - a) * base + a * accent

    # Posters: a dark frame, a light picture area at eye level, a coloured glyph.
    top, bottom, left, right = 14, 46, 3, 29
    inner = (v > top + 1) & (v < bottom - 1) & (u > left + 1) & (u < right - 1)
    frame = (v >= top) & (v <= bottom) & (u >= left) & (u <= right) & ~inner
    gy = (v - (top + bottom) / 2) / ((bottom - top) / 2 - 2)
    gx = (u - (left + right) / 2) / ((right - left) / 2 - 2)
    wall = _hsv(0.1, 0.08, 0.8) * (1 - 0.1 * rng.random((TEX_V, TEX_U, 1)))
    for g, name in enumerate(GLYPHS):
        glyph = inner & _glyph_mask(name, gy, gx)
        for c in range(POSTER_COLOURS):
            ink = _hsv(c / POSTER_COLOURS, 0.9, 0.9)
            paper = _hsv(c / POSTER_COLOURS + 0.5, 0.25, 0.25 + 0.7 * (g % 2))
            tex = wall.copy()
            tex[frame] = (40, 30, 20)
            tex[inner] = paper
            tex[glyph] = ink
            out[poster_texture(g, c)] = tex

    grain = 0.15 * np.sin(u / 2.0 + 3 * rng.random((TEX_V, TEX_U)))[..., None]
    edge = ((u < 3) | (u >= TEX_U - 3) | (v < 3))[..., None]
    out[DOOR] = np.where(edge, (60, 35, 15), (120, 75, 40) * (1 + grain))

    return pack_rgb(np.clip(out, 0, 255).round().astype(np.uint8))
