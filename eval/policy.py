"""The one policy protocol both evaluators drive (eval.rollout for the maze, eval.metaworld's
runner for Meta-World): `init(...)` makes the policy's carry, then every step
`act(carry, obs, keys) -> (actions, carry)` acts on the whole batch."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any


@dataclasses.dataclass(frozen=True)
class Policy:
    """A named batched policy.

    eval.rollout (the maze, inside jit, pure): init(states, keys) and act(carry, states, keys),
    with the env states [N] and one PRNG key per episode [N].
    eval.metaworld (the host loop over several tasks' envs): init(task_of_env: list[str]) and
    act(carry, obs, key), with obs the dict of obs [N, 39], proprio [N, 44], steps [N] and, for
    a policy that `needs_frames`, frames uint8 [N, H, W, 3] (a numpy array from the OpenGL
    renderers, a jax.Array on the device on the Warp route), and one PRNG key for the step;
    actions float32 [N, 4].
    """

    name: str
    init: Callable[..., Any]
    act: Callable[..., tuple[Any, Any]]
    needs_frames: bool = False
