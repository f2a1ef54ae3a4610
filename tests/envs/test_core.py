"""envs.core: the state vector every env gives, and that it fits the model's."""

import jax.numpy as jnp
import numpy as np
import pytest

from dm_jax import tokenize
from envs import core


def test_the_env_state_vector_is_the_model_state_vector():
    assert core.STATE_DIM == tokenize.STATE_DIM


def test_pad_state_puts_the_entries_first_and_zeros_after():
    entries = jnp.arange(1, 40, dtype=jnp.float32)
    out = core.pad_state(entries)
    assert out.shape == (core.STATE_DIM,) and out.dtype == jnp.float32
    np.testing.assert_array_equal(out, tokenize.pad_state(np.asarray(entries)))
    np.testing.assert_array_equal(core.pad_state(jnp.zeros(0)), core.zero_proprio())


def test_pad_state_refuses_too_many_entries_or_a_batch():
    with pytest.raises(ValueError, match="at most 44 entries"):
        core.pad_state(jnp.zeros(45))
    with pytest.raises(ValueError, match="got shape \\(2, 39\\)"):
        core.pad_state(jnp.zeros((2, 39)))
