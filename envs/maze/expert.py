"""The expert: a greedy follower of the geodesic distance field, pure and batchable.

Like Habitat's shortest-path follower, it only needs the distance to the goal. From the
current pose it tries one forward step along each heading the agent can reach by turning
(yaw + k * 30 degrees, k = 0..11), with the same sliding collision as the env, and reads
the distance field where each step would end. Then:
- STOP once the geodesic distance is within `stop_radius` (below the 1.0 m success
  distance, so a stop always counts, and close enough that the last frame resembles the
  goal image);
- MOVE_FORWARD when the step straight ahead gains at least `forward_ratio` of the best
  heading's gain: within about 25 degrees of the best direction it walks on instead of
  paying a turn for a few centimetres;
- else turn towards the best heading, the shorter way round (left for k = 1..6).
If no heading gains anything it turns left, so it never stands still.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from . import geodesic, motion

STOP_RADIUS = 0.5
FORWARD_RATIO = 0.9


def expert_action(env, state, stop_radius: float = STOP_RADIUS, forward_ratio: float = FORWARD_RATIO) -> jax.Array:
    """int32 []: the expert's action for one MazeState (vmap it for a batch)."""
    cfg = env.config
    headings = round(2 * math.pi / cfg.turn)
    yaws = state.yaw + cfg.turn * jnp.arange(headings, dtype=jnp.float32)
    ends = jax.vmap(lambda y: motion.forward(env.table.walls, state.scene, state.pos, y, cfg)[0])(yaws)
    gain = state.distance_to_goal - geodesic.lookup(state.field, ends, cfg)
    gain = jnp.where(jnp.isfinite(gain), gain, -jnp.inf)
    best = jnp.argmax(gain)
    walk_on = (gain[0] > 1e-3) & (gain[0] >= forward_ratio * gain[best])
    turn = jnp.where((best >= 1) & (best <= headings // 2), motion.TURN_LEFT, motion.TURN_RIGHT)
    turn = jnp.where(gain[best] > 1e-3, turn, motion.TURN_LEFT)
    action = jnp.where(walk_on, motion.MOVE_FORWARD, turn)
    return jnp.where(state.distance_to_goal <= stop_radius, motion.STOP, action).astype(jnp.int32)


def rollout(env, state, policy=None):
    """Runs a batch of states (leading axis) until every episode is done; `policy` maps a
    single state to an action (default: the expert). Returns the final batch of states."""
    policy = policy or (lambda s: expert_action(env, s))
    step = jax.vmap(lambda s: env.step(s, policy(s)))
    return lax.while_loop(lambda s: ~jnp.all(s.done), step, state)


def evaluate(env, episodes_per_cell: int, seed: int = 0, chunk: int = 600) -> dict:
    """The expert's SR and SPL per difficulty, over every scene of `env` x easy/medium/hard
    with `episodes_per_cell` episodes each (the paper's protocol is 100 per scene and
    difficulty). Runs in chunks of `chunk` episodes to bound memory."""
    import numpy as np

    from .episodes import DIFFICULTIES
    from .metrics import episode_metrics

    n_scenes = len(env.names)
    cells = [(s, d) for s in range(n_scenes) for d in range(3)]
    scene = np.repeat([c[0] for c in cells], episodes_per_cell).astype(np.int32)
    diff = np.repeat([c[1] for c in cells], episodes_per_cell).astype(np.int32)
    keys = jax.random.split(jax.random.key(seed), len(scene))
    run = jax.jit(lambda k, s, d: episode_metrics(rollout(env, jax.vmap(env.reset)(k, s, d))))
    parts = []
    for i in range(0, len(scene), chunk):
        parts.append(jax.tree.map(np.asarray, run(keys[i : i + chunk], scene[i : i + chunk], diff[i : i + chunk])))
    m = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out = {}
    for d in range(3):
        sel = diff == d
        out[DIFFICULTIES[d]] = {
            "episodes": int(sel.sum()),
            "success_rate": float(m["success"][sel].mean()),
            "spl": float(m["spl"][sel].mean()),
            "mean_steps": float(m["steps"][sel].mean()),
            "mean_geodesic_m": float(m["geodesic"][sel].mean()),
            "mean_path_m": float(m["path_length"][sel].mean()),
            # Walked length per metre of geodesic distance actually covered (1 = the
            # shortest path); SPL cannot show this, as the early stop makes p < l.
            "path_ratio": float(
                np.mean(m["path_length"][sel] / np.maximum(m["geodesic"][sel] - m["distance_to_goal"][sel], 1e-6))
            ),
        }
    return out
