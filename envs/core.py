"""What every environment of this project shares: a base State and the env protocols.

Environments are Brax/Playground style: an object holds the static data (a scene table, a
physics model) and `reset` / `step` map states to states. Two kinds exist:

* `Env`, one episode per call, pure: the maze (envs/maze/env.py). `reset` takes the env's
  own arguments (a key, a scene, a difficulty) and `jax.jit(jax.vmap(env.step))` runs
  thousands of episodes at once with no Python in the loop.
* `BatchEnv`, a batch of one task's episodes held by the env: Meta-World
  (`envs.metaworld.make`, whatever the backend). `reset` takes the batch's task variations,
  `step` the batch's actions, and the physics may live outside the state (MuJoCo C's MjData
  on the native backend), so the calls are not pure there; `render` draws the batch and
  `close` frees what the env holds (threads, GL contexts, render processes).

Both take the state `step` returned last and leave a done episode unchanged. Neither
promises a discrete action count: the maze's `num_actions` is its own, Meta-World's
actions are float vectors. An env adds its own fields to `State` by subclassing it.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
from flax import struct

# The width of every env's state vector (State.proprio): a domain's own entries first,
# zeros after. The model takes state vectors of its own width (dm_jax.tokenize.STATE_DIM),
# which tests/envs/test_core.py keeps equal to this one.
STATE_DIM = 44


@struct.dataclass
class State:
    """The part of an episode's state that every env has (one env; vmap adds a batch axis).

    obs:     what the agent observes: the maze's frame, uint8 [H, W, 3]; Meta-World's
             observation vector, float32 [39].
    proprio: the state vector, float32 [STATE_DIM] (docs/design.md, Tokens): the domain's own
             entries (`pad_state`), zeros where a domain has none.
    reward:  float32 [], the reward of the last transition.
    done:    bool [], the episode is over; `step` leaves a done state unchanged.
    steps:   int32 [], actions taken in this episode.
    """

    obs: jax.Array
    proprio: jax.Array
    reward: jax.Array
    done: jax.Array
    steps: jax.Array


@runtime_checkable
class Env(Protocol):
    """What every env offers: an episode horizon, a reset from the env's own arguments and a
    step that leaves a done episode unchanged."""

    max_steps: int

    def reset(self, *args: Any) -> State:
        """A new episode (a BatchEnv: a batch of them) from the env's own arguments."""
        ...

    def step(self, state: State, action: Any) -> State:
        """One transition of every episode in `state`; a done episode is returned unchanged."""
        ...


@runtime_checkable
class BatchEnv(Env, Protocol):
    """An env that holds a batch of `num_envs` episodes (every state field has that leading
    axis) and draws them.

    reset(variations) -> State, step(state, actions) -> State, as Env;
    render(state) -> (frames uint8 [num_envs, H, W, 3], state): the frames of the state's
    episodes and the state to carry on with (a renderer that threads an execution token
    through the physics returns a new one; the others return it unchanged). An env that
    cannot draw raises an error that says which env can;
    close(): frees the threads, GL contexts and processes the env holds (idempotent).
    """

    num_envs: int

    def render(self, state: State) -> tuple[Any, State]: ...

    def close(self) -> None: ...


def zero_proprio() -> jax.Array:
    """The state vector of a domain that has none (Habitat, the maze)."""
    return jnp.zeros((STATE_DIM,), jnp.float32)


def pad_state(entries) -> jax.Array:
    """One episode's state vector from the domain's own entries [n] (Meta-World's 39-d
    observation): those first, zeros after."""
    n = entries.shape[-1]
    if entries.ndim != 1 or n > STATE_DIM:
        raise ValueError(f"a state vector holds at most {STATE_DIM} entries [n], got shape {tuple(entries.shape)}")
    return zero_proprio().at[:n].set(jnp.asarray(entries, jnp.float32))


def keep_if_done(old: State, new: State, fields: tuple[str, ...]) -> State:
    """`new` where the episode was still running, `old` where it was already done.

    Only the named fields are selected, so large fields that a step never changes (a
    per-episode distance field, say) are passed through instead of copied.
    """
    done = old.done
    updates = {f: jax.tree.map(lambda a, b: jnp.where(done, a, b), getattr(old, f), getattr(new, f)) for f in fields}
    return new.replace(**updates)
