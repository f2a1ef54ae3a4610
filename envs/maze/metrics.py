"""ImageNav episode metrics (docs/design.md, Evaluation: ImageNav maze; Anderson et al. 2018), pure jnp.

success: STOP was called strictly within `success_distance` (1.0 m) of the goal, measured
         by GEODESIC distance (the episode's distance field, geodesic.py), as Habitat's
         ImageNav `Success` measure does: beside a wall or in a doorway a goal 0.9 m away in a
         straight line can be 1.2 m away on foot, and a STOP there fails;
SPL:     success * l / max(p, l), with l the geodesic start-goal distance and p the length
         of the path actually walked;
distance_to_goal: the geodesic distance left when the episode ended.
Episodes end at STOP or after config.max_steps actions; one that ran out of steps has
not succeeded, wherever it stands.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def success(called_stop: jax.Array, geodesic_to_goal: jax.Array, success_distance: float = 1.0) -> jax.Array:
    """STOP called and the geodesic distance to the goal below `success_distance` (strict)."""
    return called_stop & (geodesic_to_goal < success_distance)


def spl(succeeded: jax.Array, geodesic: jax.Array, path_length: jax.Array) -> jax.Array:
    l = jnp.asarray(geodesic, jnp.float32)
    p = jnp.asarray(path_length, jnp.float32)
    return jnp.where(succeeded, l / jnp.maximum(jnp.maximum(p, l), 1e-6), 0.0)


def episode_metrics(state, success_distance: float = 1.0) -> dict[str, jax.Array]:
    """Metrics of (a batch of) maze states; meaningful once `state.done`."""
    s = success(state.called_stop, state.distance_to_goal, success_distance)
    return {
        "success": s,
        "spl": spl(s, state.geodesic, state.path_length),
        "distance_to_goal": state.distance_to_goal,
        "path_length": state.path_length,
        "geodesic": state.geodesic,
        "steps": state.steps,
        "called_stop": state.called_stop,
    }
