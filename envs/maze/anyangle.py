"""Any-angle start-goal shortest paths: what SPL's l and the difficulty bands are measured in.

The agent is a disc of radius r (config.radius), so its centre moves in the free space
C = {p : distance(p, walls) >= r}: the complement of the wall cells grown by a disc, whose
boundary is straight (offset wall faces) and circular (radius r around each convex wall
corner). The grid distance field (geodesic.py) runs long against the true shortest path in
C (a lattice path cannot take any direction, nor follow a corner's arc). Two methods here:

- `length` (JAX, used by the env): a visibility graph over the vertices of polygons that
  circumscribe each convex corner's arc (POLY_SIDES sides over its 90 degrees). Built once
  per scene in numpy (`graph`: the vertices that lie in C and the all-pairs shortest
  distances between them over segments that stay in C); at reset, the start and the goal
  are joined to every vertex they see, and l = min(|s - g| if s sees g, min over vertices
  u seen from s and v seen from g of |s - u| + D[u, v] + |v - g|). Every segment of that
  path is checked exactly against the wall cells (segment-box distance >= r), so the path
  lies in C and l is never below the true shortest path; it exceeds it by at most
  2 n r tan(pi / 4n) - r pi / 2 per corner wrapped a full 90 degrees (3.7 mm at n = 4).
- `exact_length` (numpy, the reference for tests and measurements): the tangent graph of
  the corner circles, exact for C: nodes are the tangent points of the segments between
  the start, the goal and the circles (both outer and both inner bitangents of every pair
  of circles), edges those segments that stay in C and the arcs between consecutive
  tangent points of a circle that stay in C; Dijkstra from the start.

Both treat the walls as closed unit boxes; only wall cells next to a free cell can come
within r of a path, so only those are checked.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra, shortest_path

POLY_SIDES = 4  # sides of the polygon that circumscribes a corner's 90-degree arc
TOLERANCE = 1e-5  # metres a segment may come closer than r (a polygon edge touches r exactly)


# --- geometry, for numpy and jax.numpy alike -------------------------------------------


def segment_box_distance(p, q, box, xp=np):
    """Distance between segments p-q [..., 2] and closed axis-aligned boxes [..., 4]
    (x0, y0, x1, y1), broadcast: 0 if they meet, else the least of the endpoint-box and
    box corner-segment distances (for a segment and a convex polygon that do not meet,
    the closest pair has a vertex of one of them)."""
    px, py, qx, qy = p[..., 0], p[..., 1], q[..., 0], q[..., 1]
    x0, y0, x1, y1 = box[..., 0], box[..., 1], box[..., 2], box[..., 3]
    dx, dy = qx - px, qy - py

    def slab(lo, hi, start, delta):
        safe = xp.where(xp.abs(delta) < 1e-12, 1e-12, delta)
        a, b = (lo - start) / safe, (hi - start) / safe
        return xp.minimum(a, b), xp.maximum(a, b)

    ax, bx = slab(x0, x1, px, dx)
    ay, by = slab(y0, y1, py, dy)
    t0 = xp.maximum(xp.maximum(ax, ay), 0.0)
    t1 = xp.minimum(xp.minimum(bx, by), 1.0)
    meets = t0 <= t1

    def point_box(x, y):
        ex = xp.maximum(xp.maximum(x0 - x, x - x1), 0.0)
        ey = xp.maximum(xp.maximum(y0 - y, y - y1), 0.0)
        return xp.sqrt(ex * ex + ey * ey)

    length2 = xp.maximum(dx * dx + dy * dy, 1e-18)

    def point_segment(cx, cy):
        t = xp.clip(((cx - px) * dx + (cy - py) * dy) / length2, 0.0, 1.0)
        ex, ey = px + t * dx - cx, py + t * dy - cy
        return xp.sqrt(ex * ex + ey * ey)

    d = xp.minimum(point_box(px, py), point_box(qx, qy))
    for cx, cy in ((x0, y0), (x0, y1), (x1, y0), (x1, y1)):
        d = xp.minimum(d, point_segment(cx, cy))
    return xp.where(meets, 0.0, d)


def point_box_distance(p, box, xp=np):
    ex = xp.maximum(xp.maximum(box[..., 0] - p[..., 0], p[..., 0] - box[..., 2]), 0.0)
    ey = xp.maximum(xp.maximum(box[..., 1] - p[..., 1], p[..., 1] - box[..., 3]), 0.0)
    return xp.sqrt(ex * ex + ey * ey)


# --- scene geometry (numpy) -------------------------------------------------------------


def wall_boxes(walls: np.ndarray, cell_size: float = 1.0) -> np.ndarray:
    """float [B, 4]: the wall cells with a free cell among their 8 neighbours."""
    padded = np.pad(~walls, 1, constant_values=False)
    near_free = np.zeros_like(walls)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near_free |= padded[1 + dy : 1 + dy + walls.shape[0], 1 + dx : 1 + dx + walls.shape[1]]
    ys, xs = np.nonzero(walls & near_free)
    return np.stack([xs, ys, xs + 1, ys + 1], -1).astype(np.float64) * cell_size


def convex_corners(walls: np.ndarray, cell_size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Grid vertices where the walls have a convex corner: exactly one of the four cells
    around the vertex is a wall. Returns (positions [C, 2], the direction [C, 2] of the
    free quadrant's diagonal, e.g. (+1, +1) when the wall is the cell below-left)."""
    w = np.pad(walls, 1, constant_values=True)  # w[y + 1, x + 1] = walls[y, x]; vertex (x, y)
    h, g = walls.shape
    pos, out = [], []
    for y in range(h + 1):
        for x in range(g + 1):
            # cells around vertex (x, y): below-left (x-1, y-1), below-right, above-left, above-right
            cells = {(-1, -1): w[y, x], (1, -1): w[y, x + 1], (-1, 1): w[y + 1, x], (1, 1): w[y + 1, x + 1]}
            wall = [k for k, v in cells.items() if v]
            if len(wall) == 1:
                pos.append((x, y))
                out.append((-wall[0][0], -wall[0][1]))
    return np.asarray(pos, np.float64).reshape(-1, 2) * cell_size, np.asarray(out, np.float64).reshape(-1, 2)


def _clear_segments(p, q, boxes, radius, chunk=4096) -> np.ndarray:
    """bool [M]: segment p[i]-q[i] keeps at least radius - TOLERANCE from every box."""
    ok = np.empty(len(p), bool)
    for i in range(0, len(p), chunk):
        d = segment_box_distance(p[i : i + chunk, None], q[i : i + chunk, None], boxes[None])
        ok[i : i + chunk] = d.min(-1) >= radius - TOLERANCE if len(boxes) else True
    return ok


def _clearance(points, boxes) -> np.ndarray:
    return point_box_distance(points[:, None], boxes[None]).min(-1) if len(boxes) else np.full(len(points), np.inf)


def polygon_vertices(walls: np.ndarray, radius: float, cell_size: float = 1.0, sides: int = POLY_SIDES):
    """float [K, 2]: for every convex corner, the `sides` vertices of the polygon that
    circumscribes its free 90-degree arc of radius `radius`, those in the free space."""
    corners, quadrant = convex_corners(walls, cell_size)
    if not len(corners):
        return np.zeros((0, 2))
    half = math.pi / 4 / sides
    reach = radius / math.cos(half)
    # the free quadrant spans [base, base + 90 deg]; its diagonal is base + 45 deg
    base = np.arctan2(quadrant[:, 1], quadrant[:, 0]) - math.pi / 4
    angles = base[:, None] + half * (2 * np.arange(sides) + 1)[None]
    v = corners[:, None] + reach * np.stack([np.cos(angles), np.sin(angles)], -1)
    v = v.reshape(-1, 2)
    return v[_clearance(v, wall_boxes(walls, cell_size)) >= radius - TOLERANCE]


def graph(walls: np.ndarray, radius: float, cell_size: float = 1.0, sides: int = POLY_SIDES):
    """The visibility graph of a scene (numpy, once per scene): (vertices [K, 2], all-pairs
    shortest distances [K, K] over segments in the free space (inf between vertices that
    cannot reach each other), wall boxes [B, 4])."""
    boxes = wall_boxes(walls, cell_size)
    v = polygon_vertices(walls, radius, cell_size, sides)
    k = len(v)
    i, j = np.triu_indices(k, 1)
    ok = _clear_segments(v[i], v[j], boxes, radius)
    i, j = i[ok], j[ok]
    w = np.linalg.norm(v[i] - v[j], axis=-1)
    adj = csr_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(k, k))
    dist = shortest_path(adj, method="D", directed=False) if k else np.zeros((0, 0))
    return v, dist, boxes


# --- the env's method (JAX) -------------------------------------------------------------


def visible(p: jax.Array, targets: jax.Array, boxes: jax.Array, box_ok: jax.Array, radius: float) -> jax.Array:
    """bool [K]: whether the segment from p [2] to each target [K, 2] keeps the radius
    (less TOLERANCE) from every valid box."""
    d = segment_box_distance(p[None, None], targets[:, None], boxes[None], xp=jnp)
    d = jnp.where(box_ok[None], d, jnp.inf)
    return d.min(-1) >= radius - TOLERANCE


def to_goal(goal, nodes, node_ok, dist, boxes, box_ok, radius) -> jax.Array:
    """float [K]: each vertex's shortest distance to `goal` over the graph (inf if none)."""
    seen = visible(goal, nodes, boxes, box_ok, radius) & node_ok
    last = jnp.where(seen, jnp.linalg.norm(nodes - goal, axis=-1), jnp.inf)
    return jnp.min(dist + last[None, :], axis=1, initial=jnp.inf)


def length_from(start, goal, via_goal, nodes, node_ok, boxes, box_ok, radius) -> jax.Array:
    """float []: the any-angle start-goal length, given `to_goal`'s distances (inf if the
    start reaches neither the goal nor any vertex)."""
    direct = visible(start, goal[None], boxes, box_ok, radius)[0]
    seen = visible(start, nodes, boxes, box_ok, radius) & node_ok
    first = jnp.where(seen, jnp.linalg.norm(nodes - start, axis=-1), jnp.inf)
    best = jnp.min(first + via_goal, initial=jnp.inf)
    return jnp.where(direct, jnp.minimum(jnp.linalg.norm(goal - start), best), best).astype(jnp.float32)


def length(start, goal, nodes, node_ok, dist, boxes, box_ok, radius) -> jax.Array:
    """float []: the any-angle start-goal length over one scene's visibility graph."""
    via_goal = to_goal(goal, nodes, node_ok, dist, boxes, box_ok, radius)
    return length_from(start, goal, via_goal, nodes, node_ok, boxes, box_ok, radius)


def table_graph(table, scene):
    """One scene's (nodes, node_ok, node_dist, boxes, box_ok) out of a SceneTable."""
    return table.nodes[scene], table.node_ok[scene], table.node_dist[scene], table.boxes[scene], table.box_ok[scene]


# --- the exact reference (numpy) ---------------------------------------------------------


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


class ExactPlanner:
    """Exact shortest path lengths in one scene's free space (the tangent graph of the corner
    circles, Dijkstra). The bitangents between circles are found once; `length(start, goal)`
    adds the start's and goal's tangents. A corner's circle can only be followed on its free
    arc (the quadrant opposite its wall cell, narrowed by any wall nearer than r), found by
    sampling every `arc_step` radians."""

    def __init__(self, walls: np.ndarray, radius: float, cell_size: float = 1.0, arc_step: float = 0.002):
        self.radius, self.arc_step = radius, arc_step
        self.boxes = wall_boxes(walls, cell_size)
        self.centres, quadrant = convex_corners(walls, cell_size)
        self.diag = np.arctan2(quadrant[:, 1], quadrant[:, 0])
        n, r = len(self.centres), radius
        # free runs of each circle, over psi = angle - diagonal in [-50, 50] degrees
        self.psi = np.arange(-math.radians(50), math.radians(50) + arc_step / 2, arc_step)
        a = self.diag[:, None] + self.psi[None]
        pts = self.centres[:, None] + r * np.stack([np.cos(a), np.sin(a)], -1)
        free = _clearance(pts.reshape(-1, 2), self.boxes).reshape(a.shape) >= r - TOLERANCE
        starts = free & ~np.pad(free, ((0, 0), (1, 0)))[:, :-1]
        self.run = np.where(free, np.cumsum(starts, axis=1), 0)  # 0: not free; else run id on its circle
        # bitangents of every pair of circles
        i, j = np.triu_indices(n, 1)
        u = self.centres[j] - self.centres[i]
        dist = np.linalg.norm(u, axis=-1)
        u = u / np.maximum(dist, 1e-12)[:, None]
        normal = np.stack([-u[:, 1], u[:, 0]], -1)
        pa, pb, ca, cb = [], [], [], []
        for sign in (1, -1):  # outer: parallel to the centre line
            pa.append(self.centres[i] + sign * r * normal)
            pb.append(self.centres[j] + sign * r * normal)
            ca.append(i)
            cb.append(j)
        inner = dist > 2 * r
        ii, jj, uu, dd = i[inner], j[inner], u[inner], dist[inner]
        theta = np.arctan2(uu[:, 1], uu[:, 0])
        alpha = np.arccos(2 * r / dd)
        mid = (self.centres[ii] + self.centres[jj]) / 2
        for sign in (1, -1):  # inner: through the midpoint, point-symmetric about it
            t = self.centres[ii] + r * np.stack([np.cos(theta + sign * alpha), np.sin(theta + sign * alpha)], -1)
            pa.append(t)
            pb.append(2 * mid - t)
            ca.append(ii)
            cb.append(jj)
        pa, pb, ca, cb = (np.concatenate(x) for x in (pa, pb, ca, cb))
        ok = self._on_free_arc(pa, ca) & self._on_free_arc(pb, cb)
        pa, pb, ca, cb = pa[ok], pb[ok], ca[ok], cb[ok]
        ok = _clear_segments(pa, pb, self.boxes, r)
        self.static = (pa[ok], pb[ok], ca[ok], cb[ok])

    def _run_of(self, p, c):
        rel = p - self.centres[c]
        psi = _wrap(np.arctan2(rel[:, 1], rel[:, 0]) - self.diag[c])
        k = np.rint((psi - self.psi[0]) / self.arc_step).astype(int)
        inside = (k >= 0) & (k < len(self.psi))
        return np.where(inside, self.run[c, np.clip(k, 0, len(self.psi) - 1)], 0), psi

    def _on_free_arc(self, p, c):
        return self._run_of(p, c)[0] > 0

    def _tangents(self, pt):
        """Segments from a point to its two tangent points on every circle."""
        rel = pt - self.centres
        d = np.linalg.norm(rel, axis=-1)
        phi = np.arctan2(rel[:, 1], rel[:, 0])
        alpha = np.arccos(np.minimum(self.radius / np.maximum(d, self.radius), 1.0))
        ends, circles = [], []
        for sign in (1, -1):
            a = phi + sign * alpha
            ends.append(self.centres + self.radius * np.stack([np.cos(a), np.sin(a)], -1))
            circles.append(np.arange(len(self.centres)))
        ends, circles = np.concatenate(ends), np.concatenate(circles)
        ok = self._on_free_arc(ends, circles)
        ends, circles = ends[ok], circles[ok]
        ok = _clear_segments(np.broadcast_to(pt, ends.shape), ends, self.boxes, self.radius)
        return ends[ok], circles[ok]

    def length(self, start, goal) -> float:
        """The exact start-goal length; inf if the goal cannot be reached."""
        s, g = np.asarray(start, np.float64), np.asarray(goal, np.float64)
        if _clear_segments(s[None], g[None], self.boxes, self.radius)[0]:
            return float(np.linalg.norm(g - s))
        pa, pb, ca, cb = self.static
        ts, cs = self._tangents(s)
        tg, cg = self._tangents(g)
        m = len(pa)
        # nodes: 0 start, 1 goal, then the circle ends of the bitangents, then the tangent points
        node_a, node_b = 2 + np.arange(m), 2 + m + np.arange(m)
        node_s = 2 + 2 * m + np.arange(len(ts))
        node_g = node_s[-1] + 1 + np.arange(len(tg)) if len(ts) else 2 + 2 * m + np.arange(len(tg))
        size = 2 + 2 * m + len(ts) + len(tg)
        rows = [node_a, np.zeros(len(ts), int), np.ones(len(tg), int)]
        cols = [node_b, node_s, node_g]
        weights = [np.linalg.norm(pb - pa, axis=-1), np.linalg.norm(ts - s, axis=-1), np.linalg.norm(tg - g, axis=-1)]
        # arcs: consecutive points of the same free run of a circle
        pos = np.concatenate([pa, pb, ts, tg])
        circ = np.concatenate([ca, cb, cs, cg])
        node = np.concatenate([node_a, node_b, node_s, node_g])
        run, psi = self._run_of(pos, circ)
        order = np.lexsort((psi, run, circ))
        circ, run, psi, node = circ[order], run[order], psi[order], node[order]
        same = (circ[1:] == circ[:-1]) & (run[1:] == run[:-1]) & (run[1:] > 0)
        rows.append(node[:-1][same])
        cols.append(node[1:][same])
        weights.append(np.maximum(self.radius * (psi[1:] - psi[:-1])[same], 1e-12))  # a 0-length arc is an edge
        r_, c_, w_ = (np.concatenate(x) for x in (rows, cols, weights))
        w_ = np.maximum(w_, 1e-12)
        # keep the shortest of any repeated edge (a sparse matrix would add them up)
        key = np.minimum(r_, c_) * size + np.maximum(r_, c_)
        order = np.lexsort((w_, key))
        first = np.ones(len(key), bool)
        first[1:] = key[order][1:] != key[order][:-1]
        pick = order[first]
        adj = csr_matrix((w_[pick], (r_[pick], c_[pick])), shape=(size, size))
        return float(dijkstra(adj, directed=False, indices=0)[1])


def exact_length(walls: np.ndarray, start, goal, radius: float, cell_size: float = 1.0) -> float:
    """The exact shortest path length from `start` to `goal` in the free space (one query;
    ExactPlanner for many in one scene)."""
    return ExactPlanner(walls, radius, cell_size).length(start, goal)
