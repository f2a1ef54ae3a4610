"""The three attention masks (docs/design.md, Masks), built once per (context, tokens-per-step).

A step is laid out as [obs_1 .. obs_{K-1}, action] (K = 10 for the paper). Masks are boolean
[L, L] numpy arrays (query row, key column; True = may attend), L = context * K. They are
static: built in numpy at trace time and baked into the compiled program.

- main (block-causal): the observation tokens of step t see each other and everything
  earlier; the action token of t sees step t's observation tokens, itself and everything
  earlier. So no observation token of step t sees a_t.
- inverse: the main mask, and the observation tokens of step t may not see a_{t-1}; the
  inverse-dynamics head then predicts a_{t-1} from o_{t-1} (causal pass) and o_t (this pass).
- bidirectional: all ones (the masked-hindsight pass).
"""

from __future__ import annotations

import functools

import numpy as np


def _layout(context: int, tokens_per_step: int):
    idx = np.arange(context * tokens_per_step)
    step = idx // tokens_per_step
    is_action = (idx % tokens_per_step) == tokens_per_step - 1
    return step, is_action


@functools.cache
def main_mask(context: int, tokens_per_step: int) -> np.ndarray:
    step, is_action = _layout(context, tokens_per_step)
    sq, sk = step[:, None], step[None, :]
    aq, ak = is_action[:, None], is_action[None, :]
    mask = (sk < sq) | ((sk == sq) & (~ak | aq))
    mask.setflags(write=False)
    return mask


@functools.cache
def inverse_mask(context: int, tokens_per_step: int) -> np.ndarray:
    step, is_action = _layout(context, tokens_per_step)
    sq, sk = step[:, None], step[None, :]
    aq, ak = is_action[:, None], is_action[None, :]
    mask = main_mask(context, tokens_per_step) & ~(~aq & ak & (sk == sq - 1))
    mask.setflags(write=False)
    return mask


@functools.cache
def bidirectional_mask(context: int, tokens_per_step: int) -> np.ndarray:
    mask = np.ones((context * tokens_per_step,) * 2, bool)
    mask.setflags(write=False)
    return mask


MASKS = {"main": main_mask, "inverse": inverse_mask, "bidirectional": bidirectional_mask}


def get_mask(kind: str, context: int, tokens_per_step: int) -> np.ndarray:
    if kind not in MASKS:
        raise ValueError(f"unknown mask {kind!r}; valid: {', '.join(MASKS)}")
    return MASKS[kind](context, tokens_per_step)


def with_prefix(mask: np.ndarray, prefix: int) -> np.ndarray:
    """Prefix prompting (GATO-CT): P prompt tokens prepended; every token sees all of them,
    the prompt tokens see only each other. Padding of the prompt is applied at run time."""
    n = mask.shape[0]
    out = np.zeros((prefix + n, prefix + n), bool)
    out[:, :prefix] = True
    out[prefix:, prefix:] = mask
    out.setflags(write=False)
    return out
