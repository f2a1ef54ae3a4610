"""Tokenisers shared by data, losses and policy (docs/design.md, Tokens).

One place for: the 44-d state padding, the mu-law action tokeniser (5 dims x 256 bins) with
bin-centre decoding, and the conversions between each domain's native action and the shared
5-d action vector. Everything here is a pure jnp function, usable inside `jit`/`vmap`; the
data writers call the same functions on numpy inputs.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

STATE_DIM = 44
ACTION_DIMS = 5
ACTION_BINS = 256
MU = 1.7  # c = sign(x) * log(MU |x| + 1)

# Each domain's episode horizon, the most steps an episode runs: Meta-World's 500-step path
# length and Habitat ImageNav's 1000 steps. A stored timestep lies in [0, horizon).
HORIZONS = {"metaworld": 500, "maze": 1000}

# Habitat ImageNav's discrete actions become [a / 5, 0, 0, 0, 0].
HABITAT_ACTIONS = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")
NUM_HABITAT_ACTIONS = len(HABITAT_ACTIONS)


def pad_state(state):
    """Zero-pads the last axis (Meta-World's 39-d observation) to 44."""
    xp = jnp if isinstance(state, jnp.ndarray) else np
    n = state.shape[-1]
    if n > STATE_DIM:
        raise ValueError(f"state has {n} dims, more than the {STATE_DIM} the model takes")
    pad = [(0, 0)] * (state.ndim - 1) + [(0, STATE_DIM - n)]
    return xp.pad(state, pad)


def encode_action(x):
    """Continuous action in [-1, 1] -> int32 token in 0..255 (docs/design.md, Tokens)."""
    x = jnp.asarray(x, jnp.float32)
    c = jnp.sign(x) * jnp.log(MU * jnp.abs(x) + 1.0)
    return jnp.clip(jnp.floor((c + 1.0) * (ACTION_BINS / 2)), 0, ACTION_BINS - 1).astype(jnp.int32)


def decode_action(tokens):
    """Token -> the action at the centre of its bin (docs/design.md, Departures: the release used the edge)."""
    c = (tokens.astype(jnp.float32) + 0.5) / (ACTION_BINS / 2) - 1.0
    return jnp.sign(c) * (jnp.exp(jnp.abs(c)) - 1.0) / MU


def max_roundtrip_error() -> float:
    """Upper bound of |decode(encode(x)) - x| over x in [-1, 1]: half a bin times the
    largest slope dx/dc = exp(|c|)/MU, reached at |x| = 1."""
    c_max = float(np.log(MU + 1.0))
    return 0.5 / (ACTION_BINS / 2) * float(np.exp(c_max + 1.0 / ACTION_BINS)) / MU


class ActionClippedWarning(UserWarning):
    """Meta-World actions outside [-1, 1] were clipped to it before they were stored."""


def metaworld_action(a4):
    """Meta-World's 4-d action -> the shared [0, a1, a2, a3, a4], clipped to [-1, 1] as the
    Meta-World env clips what it is given (so the stored action is the one executed). On
    host (numpy) data a clipped value is announced by an ActionClippedWarning; NaN stays NaN
    (and `Episode` refuses it)."""
    xp = jnp if isinstance(a4, jnp.ndarray) else np
    if xp is np:
        a4 = np.asarray(a4)
        outside = np.abs(a4) > 1.0
        if outside.any():
            import warnings

            warnings.warn(
                f"metaworld_action: {int(outside.sum())} action values outside [-1, 1] (largest |a| "
                f"{float(np.abs(a4[outside]).max()):g}) clipped to [-1, 1], as the Meta-World env clips them",
                ActionClippedWarning,
                stacklevel=2,
            )
    a4 = xp.clip(a4, -1.0, 1.0)
    return xp.concatenate([xp.zeros_like(a4[..., :1]), a4], axis=-1)


def metaworld_from_action(a5):
    return a5[..., 1:]


def habitat_action(a):
    """Discrete ImageNav action (0..3) -> the shared [a/5, 0, 0, 0, 0]."""
    xp = jnp if isinstance(a, jnp.ndarray) else np
    a = xp.asarray(a)
    out = xp.zeros(a.shape + (ACTION_DIMS,), xp.float32)
    if xp is np:
        out[..., 0] = a / 5.0
        return out
    return out.at[..., 0].set(a / 5.0)


def habitat_action_tokens():
    """The dim-0 token of each of the 4 discrete actions, in action order."""
    return encode_action(jnp.arange(NUM_HABITAT_ACTIONS, dtype=jnp.float32) / 5.0)


def habitat_logits(logits):
    """[..., 5, 256] action logits -> [..., 4] logits of the discrete ImageNav actions
    (dim 0 restricted to the 4 valid tokens: the 4-way softmax of docs/design.md, Evaluation: ImageNav maze)."""
    return jnp.take(logits[..., 0, :], habitat_action_tokens(), axis=-1)
