"""Task variations (`rand_vec`: object and goal placement) for collection and evaluation.

- Evaluation: seed k of a task is the k-th variation `metaworld.MT50(seed=0)` pre-draws
  for it (`eval_variations`), so our episodes start from exactly the placements upstream
  evaluates (reference.eval_rand_vecs caches the table).
- Collection: fresh uniform draws from the task's reset space (`sample_variations`),
  redrawn where the task's own reset would reject them (Task.valid_rand_vec), one key per
  episode so that episode k of a task is the same whatever the batching.
- Validation: episodes VALIDATION_FIRST_EPISODE + k of the same stream (`validation_variations`),
  drawn as the collected ones are and never collected (a collection stops below that index),
  so that checkpoints and hyper-parameters are chosen without the evaluation seeds.
"""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import numpy as np

from . import reference
from .task import Task

MAX_DRAWS = 64  # rejection sampling: the constraints reject a small share of the box
# The first episode index of the validation variations: a collection holds fewer episodes a task.
VALIDATION_FIRST_EPISODE = 1_000_000
# The variation sets an evaluation can run on: upstream's evaluation table, or validation.
VARIATION_SETS = ("eval", "validation")


def episode_key(seed: int, task: str, k: int) -> jax.Array:
    """The key of episode k of a task: independent of batching and of what ran before."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(task.encode())), k)


def sample_variation(task: Task, key: jax.Array) -> jax.Array:
    """One variation, uniform in the reset space subject to the task's constraints (pure)."""
    low = jnp.asarray(task.reset_low, jnp.float32)
    high = jnp.asarray(task.reset_high, jnp.float32)

    def draw(k):
        return jax.random.uniform(k, low.shape, jnp.float32, low, high)

    def cond(c):
        i, _, rv = c
        return (i < MAX_DRAWS) & ~task.valid_rand_vec(rv, jnp)

    def body(c):
        i, k, _ = c
        k, sub = jax.random.split(k)
        return i + 1, k, draw(sub)

    k0, k1 = jax.random.split(key)
    _, _, rv = jax.lax.while_loop(cond, body, (jnp.int32(0), k0, draw(k1)))
    return rv


def sample_variations(task: Task, seed: int, episodes) -> np.ndarray:
    """float64 [N, R]: the collection variations of the given episode indices."""
    keys = jnp.stack([episode_key(seed, task.name, int(k)) for k in episodes])
    rvs = np.asarray(jax.jit(jax.vmap(lambda k: sample_variation(task, k)))(keys), np.float64)
    ok = np.array([bool(task.valid_rand_vec(rv, np)) for rv in rvs])
    if not ok.all():
        raise RuntimeError(
            f"{task.name}: no valid variation in {MAX_DRAWS} draws for episodes "
            f"{np.asarray(list(episodes))[~ok].tolist()}"
        )
    return rvs


def eval_variations(task_name: str, seeds) -> np.ndarray:
    """float64 [len(seeds), R]: upstream's evaluation variations (seed k -> the k-th)."""
    table = reference.eval_rand_vecs()
    seeds = [int(s) for s in seeds]
    bad = [s for s in seeds if not 0 <= s < reference.N_VARIATIONS]
    if bad:
        raise ValueError(f"evaluation seeds must be in 0..{reference.N_VARIATIONS - 1}, got {bad}")
    return table[task_name][seeds]


def validation_variations(task: Task, seeds, collection_seed: int = 0) -> np.ndarray:
    """float64 [len(seeds), R]: validation seed k of a task is collection episode
    VALIDATION_FIRST_EPISODE + k of stream `collection_seed`: the collected episodes' own
    distribution, none of them collected."""
    seeds = [int(s) for s in seeds]
    bad = [s for s in seeds if s < 0]
    if bad:
        raise ValueError(f"validation seeds must be >= 0, got {bad}")
    return sample_variations(task, collection_seed, [VALIDATION_FIRST_EPISODE + s for s in seeds])


def variations(which: str, task: Task, seeds) -> np.ndarray:
    """The variations of `seeds` in set `which` (VARIATION_SETS)."""
    if which == "eval":
        return eval_variations(task.name, seeds)
    if which == "validation":
        return validation_variations(task, seeds)
    raise ValueError(f"unknown variation set {which!r}; valid: {', '.join(VARIATION_SETS)}")
