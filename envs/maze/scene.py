"""A scene (one maze, numpy) and the scene table (many scenes stacked as jnp arrays).

A Scene is everything the env needs about one maze, built once from its name:
the wall grid padded to config.grid, a texture per wall FACE (the finish of the room the
face looks into, a poster, or a door frame), floor and ceiling colours, the fine free
space of the geodesic distance (geodesic.py), and the visibility graph of the any-angle
start-goal length (anyangle.py). Building is deterministic in the name.

Scenes are batched by stacking: every scene has the same padded shapes, so a SceneTable
holds [S, ...] arrays and an episode only carries its scene's index. A batch of envs can
then mix scenes freely (eval runs 4 scenes x 3 difficulties in one vmap).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import anyangle, splits, textures
from . import layout as layout_lib
from .config import MazeConfig
from .geodesic import free_space

# Wall faces, by the direction their outward normal points: -x, +x, -y, +y. A ray moving
# in +x hits face 0 of the wall cell it enters, and so on (render.py).
FACE_NORMALS = ((-1, 0), (1, 0), (0, -1), (0, 1))

_FLOORS = (
    (150, 110, 75),
    (120, 120, 125),
    (170, 150, 120),
    (95, 80, 70),
    (140, 60, 50),
    (70, 90, 110),
    (180, 175, 165),
    (110, 130, 90),
)
_CEILINGS = ((235, 235, 230), (220, 215, 200), (200, 210, 220), (245, 240, 225))


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    name: str
    walls: np.ndarray  # bool [G, G], indexed [y, x]
    face_tex: np.ndarray  # int32 [G, G, 4], texture of each face of each wall cell
    floor: np.ndarray  # uint8 [3]
    ceiling: np.ndarray  # uint8 [3]
    free: np.ndarray  # bool [F, F], fine free space of the agent's centre
    region: np.ndarray  # int32 [G, G], region of each free cell (layout.WALL on walls)
    nodes: np.ndarray  # float [K, 2], the visibility graph's vertices (anyangle.graph)
    node_dist: np.ndarray  # float [K, K], all-pairs shortest distances between them (inf: none)
    boxes: np.ndarray  # float [B, 4], the wall cells next to free space, (x0, y0, x1, y1) metres


def _pad(a: np.ndarray, g: int, fill) -> np.ndarray:
    h, w = a.shape
    if h > g or w > g:
        raise ValueError(f"layout {h}x{w} does not fit the {g}x{g} grid")
    out = np.full((g, g), fill, a.dtype)
    out[:h, :w] = a
    return out


def from_layout(name: str, lay: layout_lib.Layout, seed: int, config: MazeConfig) -> Scene:
    """Textures, posters and colours for a layout; deterministic in `seed`."""
    rng = np.random.default_rng([seed, 1])
    g = config.grid
    walls = _pad(lay.walls, g, True)
    region = _pad(lay.region, g, layout_lib.WALL)

    # A distinct finish per room or corridor; every door gets the wooden frame.
    finishes = rng.permutation(textures.NUM_WALL)
    region_tex = np.array(
        [textures.DOOR if kind == "door" else finishes[i % textures.NUM_WALL] for i, kind in enumerate(lay.kinds)],
        np.int32,
    )
    face_tex = np.zeros((g, g, 4), np.int32)
    faces_of_region: dict[int, list[tuple[int, int, int]]] = {}
    for y, x in np.argwhere(walls):
        for f, (nx, ny) in enumerate(FACE_NORMALS):
            yy, xx = y + ny, x + nx
            if 0 <= yy < g and 0 <= xx < g and not walls[yy, xx]:
                r = int(region[yy, xx])
                face_tex[y, x, f] = region_tex[r]
                faces_of_region.setdefault(r, []).append((int(y), int(x), f))

    # Landmarks: posters on random faces of each room (two in larger rooms) and of longer
    # corridors; no poster repeats within a scene.
    posters = iter(rng.permutation(textures.NUM_POSTERS))
    for r, faces in sorted(faces_of_region.items()):
        kind = lay.kinds[r]
        if kind == "door":
            continue
        count = (1 + (len(faces) > 14)) if kind == "room" else int(len(faces) >= 10)
        for i in rng.choice(len(faces), size=min(count, len(faces)), replace=False):
            y, x, f = faces[i]
            p = next(posters, None)
            if p is None:
                break
            face_tex[y, x, f] = textures.POSTER_BASE + p

    if config.legible:
        face_tex = _legible_faces(face_tex, faces_of_region, lay.kinds, seed)

    nodes, node_dist, boxes = anyangle.graph(walls, config.radius, config.cell_size)
    return Scene(
        name=name,
        walls=walls,
        face_tex=face_tex,
        floor=np.array(_FLOORS[rng.integers(len(_FLOORS))], np.uint8),
        ceiling=np.array(_CEILINGS[rng.integers(len(_CEILINGS))], np.uint8),
        free=free_space(walls, config),
        region=region,
        nodes=nodes,
        node_dist=node_dist,
        boxes=boxes,
    )


def wall_runs(faces: list[tuple[int, int, int]]) -> list[list[tuple[int, int, int]]]:
    """A region's wall faces (y, x, face) grouped into straight walls: runs of adjacent faces
    with the same normal on the same grid line, in order along it."""
    lines: dict[tuple[int, int], list[tuple[int, int, int]]] = {}
    for y, x, f in faces:  # faces 0/1 look along x: they line up along y on column x; 2/3 the other way
        lines.setdefault((f, x if f < 2 else y), []).append((y, x, f))
    runs = []
    for (f, _), line in sorted(lines.items()):
        line.sort(key=lambda t: t[0] if f < 2 else t[1])
        run = [line[0]]
        for prev, face in zip(line, line[1:]):
            along = (face[0] - prev[0]) if f < 2 else (face[1] - prev[1])
            if along == 1:
                run.append(face)
            else:
                runs.append(run)
                run = [face]
        runs.append(run)
    return runs


def _legible_faces(face_tex: np.ndarray, faces_of_region: dict, kinds: list[str], seed: int) -> np.ndarray:
    """MazeConfig.legible: each straight wall of a room or corridor its own finish (none
    repeated in the scene while the atlas has new ones) and a poster in the middle of each wall
    of two cells or more (none repeated), so that a view names the wall it faces."""
    rng = np.random.default_rng([seed, 2])
    out = face_tex.copy()
    finishes = iter(rng.permutation(textures.NUM_WALL))
    posters = iter(rng.permutation(textures.NUM_POSTERS))
    for r, faces in sorted(faces_of_region.items()):
        if kinds[r] == "door":
            continue
        for run in wall_runs(faces):
            finish = next(finishes, None)
            if finish is None:  # more walls than finishes: start the permutation again
                finishes = iter(rng.permutation(textures.NUM_WALL))
                finish = next(finishes)
            for y, x, f in run:
                out[y, x, f] = finish
            poster = next(posters, None) if len(run) >= 2 else None
            if poster is not None:
                y, x, f = run[len(run) // 2]
                out[y, x, f] = textures.POSTER_BASE + poster
    return out


@functools.cache
def build(name: str, config: MazeConfig = MazeConfig()) -> Scene:
    """The scene of a registered name (splits.py); ValueError for an unknown name."""
    seed = splits.scene_seed(name)
    return from_layout(name, layout_lib.generate(seed, splits.family_of(name)), seed, config)


@struct.dataclass
class SceneTable:
    """Scenes stacked along a leading axis S, plus the shared texture atlas."""

    walls: jax.Array  # bool [S, G, G]
    face_tex: jax.Array  # int32 [S, G, G, 4]
    floor: jax.Array  # uint32 [S], packed 0x00BBGGRR
    ceiling: jax.Array  # uint32 [S]
    free: jax.Array  # bool [S, F, F]
    atlas: jax.Array  # uint32 [NUM_TEXTURES * TEX_V * TEX_U], flat
    # The any-angle graphs, padded to the table's largest (at least 1): node_ok / box_ok
    # mark the real entries; node_dist is inf to and from padding.
    nodes: jax.Array  # float32 [S, K, 2]
    node_ok: jax.Array  # bool [S, K]
    node_dist: jax.Array  # float32 [S, K, K]
    boxes: jax.Array  # float32 [S, B, 4]
    box_ok: jax.Array  # bool [S, B]
    names: tuple[str, ...] = struct.field(pytree_node=False)

    @classmethod
    def stack(cls, scenes: list[Scene] | tuple[Scene, ...]) -> SceneTable:
        if not scenes:
            raise ValueError("a scene table needs at least one scene")
        k = max(1, max(len(s.nodes) for s in scenes))
        b = max(1, max(len(s.boxes) for s in scenes))
        nodes = np.zeros((len(scenes), k, 2), np.float32)
        node_dist = np.full((len(scenes), k, k), np.inf, np.float32)
        boxes = np.zeros((len(scenes), b, 4), np.float32)
        for i, s in enumerate(scenes):
            nodes[i, : len(s.nodes)] = s.nodes
            node_dist[i, : len(s.nodes), : len(s.nodes)] = s.node_dist
            boxes[i, : len(s.boxes)] = s.boxes
        return cls(
            walls=jnp.asarray(np.stack([s.walls for s in scenes])),
            face_tex=jnp.asarray(np.stack([s.face_tex for s in scenes])),
            floor=jnp.asarray(textures.pack_rgb(np.stack([s.floor for s in scenes]))),
            ceiling=jnp.asarray(textures.pack_rgb(np.stack([s.ceiling for s in scenes]))),
            free=jnp.asarray(np.stack([s.free for s in scenes])),
            atlas=jnp.asarray(textures.atlas().reshape(-1)),
            nodes=jnp.asarray(nodes),
            node_ok=jnp.asarray(np.arange(k)[None] < np.array([len(s.nodes) for s in scenes])[:, None]),
            node_dist=jnp.asarray(node_dist),
            boxes=jnp.asarray(boxes),
            box_ok=jnp.asarray(np.arange(b)[None] < np.array([len(s.boxes) for s in scenes])[:, None]),
            names=tuple(s.name for s in scenes),
        )

    @property
    def size(self) -> int:
        return len(self.names)
