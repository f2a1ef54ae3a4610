"""Grid layouts with rooms and corridors, generated from a seed (numpy, at scene build).

The generator is the "rooms and mazes" scheme (Nystrom, 2014) on an odd lattice:
1. scatter non-overlapping odd-sized rooms at odd coordinates;
2. fill the remaining odd cells with winding one-cell corridors (randomised DFS);
3. open doors in the walls that separate two regions: a random spanning tree of the
   regions (so every free cell is reachable), plus a few extra doors that make loops;
4. remove corridor dead ends, so corridors only ever lead somewhere.
Every free cell is then 4-connected to every other one, through openings one cell wide,
which the agent (radius below half a cell) can pass.

A cell is a wall or belongs to a region (a room, a corridor, or a door); regions pick the
wall textures (scene.py), so every room looks different.
"""

from __future__ import annotations

import dataclasses

import numpy as np

WALL = -1


@dataclasses.dataclass(frozen=True)
class Style:
    """What differs between the dataset families: house size, room sizes, loopiness."""

    sizes: tuple[int, ...]  # candidate (odd) extents in cells, per axis, walls included
    room_sizes: tuple[int, ...]  # candidate (odd) room sides in cells
    room_attempts: int
    extra_door_prob: float  # chance that a non-tree door is opened (a loop)


STYLES = {
    # Gibson: single-floor homes and offices of moderate size.
    "gibson": Style(sizes=(13, 15), room_sizes=(3, 5), room_attempts=40, extra_door_prob=0.08),
    # MP3D: large multi-room houses, more rooms, more loops.
    "mp3d": Style(sizes=(15,), room_sizes=(3, 5, 7), room_attempts=80, extra_door_prob=0.15),
    # HM3D: the widest variety of sizes.
    "hm3d": Style(sizes=(11, 13, 15), room_sizes=(3, 5), room_attempts=50, extra_door_prob=0.10),
}


@dataclasses.dataclass(frozen=True)
class Layout:
    """walls: bool [h, w]; region: int32 [h, w], WALL or a region id; kinds[id] is
    "room", "corridor" or "door"."""

    walls: np.ndarray
    region: np.ndarray
    kinds: tuple[str, ...]


def generate(seed: int, family: str) -> Layout:
    style = STYLES[family]
    rng = np.random.default_rng(seed)
    h, w = (int(rng.choice(style.sizes)) for _ in range(2))
    region = np.full((h, w), WALL, np.int32)
    kinds: list[str] = []

    # 1. Rooms: odd sides at odd positions, so a wall line always separates two rooms.
    for _ in range(style.room_attempts):
        rh, rw = (int(rng.choice(style.room_sizes)) for _ in range(2))
        if rh > h - 2 or rw > w - 2:
            continue
        y = 1 + 2 * int(rng.integers(0, (h - rh - 1) // 2 + 1))
        x = 1 + 2 * int(rng.integers(0, (w - rw - 1) // 2 + 1))
        if (region[y - 1 : y + rh + 1, x - 1 : x + rw + 1] == WALL).all():
            region[y : y + rh, x : x + rw] = len(kinds)
            kinds.append("room")

    # 2. Corridors: a randomised depth-first maze grown from every untouched odd cell.
    for y0 in range(1, h - 1, 2):
        for x0 in range(1, w - 1, 2):
            if region[y0, x0] != WALL:
                continue
            rid = len(kinds)
            kinds.append("corridor")
            region[y0, x0] = rid
            stack = [(y0, x0)]
            while stack:
                y, x = stack[-1]
                options = [
                    (dy, dx)
                    for dy, dx in ((-2, 0), (2, 0), (0, -2), (0, 2))
                    if 0 < y + dy < h - 1 and 0 < x + dx < w - 1 and region[y + dy, x + dx] == WALL
                ]
                if not options:
                    stack.pop()
                    continue
                dy, dx = options[int(rng.integers(len(options)))]
                region[y + dy // 2, x + dx // 2] = rid
                region[y + dy, x + dx] = rid
                stack.append((y + dy, x + dx))

    # 3. Doors: Kruskal over the walls that separate two different regions.
    connectors = []
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            if region[y, x] != WALL:
                continue
            for (ay, ax), (by, bx) in (((y, x - 1), (y, x + 1)), ((y - 1, x), (y + 1, x))):
                a, b = region[ay, ax], region[by, bx]
                if a != WALL and b != WALL and a != b:
                    connectors.append((y, x, int(a), int(b)))
    parent = list(range(len(kinds)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    door = len(kinds)
    kinds.append("door")
    for i in rng.permutation(len(connectors)):
        y, x, a, b = connectors[i]
        ra, rb = find(a), find(b)
        near_door = (region[y - 1 : y + 2, x - 1 : x + 2] == door).any()
        if ra != rb:
            parent[ra] = rb
            region[y, x] = door
        elif not near_door and rng.random() < style.extra_door_prob:
            region[y, x] = door

    # 4. Dead ends: a corridor or door cell with at most one free neighbour leads nowhere.
    carvable = np.isin(region, [i for i, k in enumerate(kinds) if k != "room"])
    changed = True
    while changed:
        free = region != WALL
        n = np.zeros_like(region)
        n[1:-1, 1:-1] = free[:-2, 1:-1].astype(int) + free[2:, 1:-1] + free[1:-1, :-2] + free[1:-1, 2:]
        dead = carvable & free & (n <= 1)
        changed = bool(dead.any())
        region[dead] = WALL

    layout = Layout(walls=region == WALL, region=region, kinds=tuple(kinds))
    _check_connected(layout.walls)
    return layout


def from_ascii(rows: list[str] | tuple[str, ...]) -> Layout:
    """A hand-built layout: '#' is a wall, anything else free; all free cells form one
    room. For tests and examples."""
    walls = np.array([[c == "#" for c in row] for row in rows], bool)
    if len({len(r) for r in rows}) != 1:
        raise ValueError("all rows of an ascii layout must have the same length")
    if not (walls[0].all() and walls[-1].all() and walls[:, 0].all() and walls[:, -1].all()):
        raise ValueError("an ascii layout must be enclosed by walls")
    region = np.where(walls, WALL, 0).astype(np.int32)
    _check_connected(walls)
    return Layout(walls=walls, region=region, kinds=("room",))


def _check_connected(walls: np.ndarray) -> None:
    free = ~walls
    start = tuple(np.argwhere(free)[0])
    seen = np.zeros_like(free)
    seen[start] = True
    stack = [start]
    while stack:
        y, x = stack.pop()
        for ny, nx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
            if free[ny, nx] and not seen[ny, nx]:
                seen[ny, nx] = True
                stack.append((ny, nx))
    if (seen != free).any():
        raise ValueError("layout's free cells are not all 4-connected")
