"""What every environment of this project shares: a base State and the env protocol.

Environments are Brax/Playground style: a small object holds the static data (a scene
table, a physics model) as jnp arrays, and `reset` / `step` are pure functions of their
arguments, so `jax.jit(jax.vmap(env.step))` runs thousands of episodes at once with no
Python in the loop. An env adds its own fields to `State` by subclassing it.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from dm_jax.tokenize import STATE_DIM


@struct.dataclass
class State:
    """The part of an episode's state that every env has (one env; vmap adds a batch axis).

    obs:     what the agent sees, uint8 [H, W, 3].
    proprio: the model's state vector, float32 [44] (docs/design.md, Tokens); zeros where a domain has none.
    reward:  float32 [], the reward of the last transition.
    done:    bool [], the episode is over; `step` leaves a done state unchanged.
    steps:   int32 [], actions taken in this episode.
    """

    obs: jax.Array
    proprio: jax.Array
    reward: jax.Array
    done: jax.Array
    steps: jax.Array


class Env(Protocol):
    """The minimal interface the rollout and data-collection code relies on."""

    num_actions: int
    max_steps: int

    def reset(self, rng: jax.Array, *task: Any) -> State:
        """A new episode, a pure function of the key and the env-specific task arguments."""
        ...

    def step(self, state: State, action: jax.Array) -> State:
        """One transition; a pure function, and a no-op on a state that is done."""
        ...


def zero_proprio() -> jax.Array:
    """The state vector of a domain that has none (Habitat, the maze)."""
    return jnp.zeros((STATE_DIM,), jnp.float32)


def keep_if_done(old: State, new: State, fields: tuple[str, ...]) -> State:
    """`new` where the episode was still running, `old` where it was already done.

    Only the named fields are selected, so large fields that a step never changes (a
    per-episode distance field, say) are passed through instead of copied.
    """
    done = old.done
    updates = {f: jax.tree.map(lambda a, b: jnp.where(done, a, b), getattr(old, f), getattr(new, f))
               for f in fields}
    return new.replace(**updates)
