"""Tokenisers and attention masks: exact, hand-checkable cases."""

import jax.numpy as jnp
import numpy as np
import pytest

from dm_jax import masks, tokenize
from dm_jax.config import get_config


def test_action_roundtrip_error_is_bounded():
    x = jnp.linspace(-1.0, 1.0, 20001)
    tok = tokenize.encode_action(x)
    assert int(tok.min()) >= 0 and int(tok.max()) <= 255
    err = jnp.abs(tokenize.decode_action(tok) - x)
    bound = tokenize.max_roundtrip_error()
    assert float(err.max()) <= bound
    assert bound < 0.0065  # half a bin at the steepest point of the mu-law map
    # Bin centres are a fixed point: encode(decode(t)) == t for every token that [-1,1] reaches.
    used = np.unique(np.asarray(tok))
    assert np.array_equal(np.asarray(tokenize.encode_action(tokenize.decode_action(jnp.asarray(used)))), used)


def test_action_token_formula_matches_spec():
    for x in (-1.0, -0.3, 0.0, 0.05, 0.7, 1.0):
        c = np.sign(x) * np.log(1.7 * abs(x) + 1)
        assert int(tokenize.encode_action(jnp.float32(x))) == int(np.clip(np.floor((c + 1) * 128), 0, 255))


def test_bin_centre_not_edge():
    t = tokenize.encode_action(jnp.float32(0.0))
    assert int(t) == 128
    assert 0.0 < float(tokenize.decode_action(t)) < 0.01  # centre of [0, 1/128) in c-space


def test_habitat_actions_roundtrip():
    a = np.array([0, 1, 2, 3])
    vec = tokenize.habitat_action(a)
    assert vec.shape == (4, 5) and np.allclose(vec[:, 0], a / 5) and not vec[:, 1:].any()
    toks = np.asarray(tokenize.habitat_action_tokens())
    assert len(set(toks.tolist())) == 4
    assert np.array_equal(np.asarray(tokenize.encode_action(jnp.asarray(vec)))[:, 0], toks)
    logits = np.full((4, 5, 256), -5.0, np.float32)
    logits[np.arange(4), 0, toks] = 5.0
    assert np.array_equal(np.argmax(np.asarray(tokenize.habitat_logits(jnp.asarray(logits))), -1), a)


def test_metaworld_action_layout_and_state_padding():
    a = np.array([[0.5, -0.5, 2.0, 0.1]], np.float32)
    with pytest.warns(tokenize.ActionClippedWarning, match="largest"):
        v = tokenize.metaworld_action(a)
    assert np.allclose(v, [[0, 0.5, -0.5, 1.0, 0.1]])  # clipped to [-1, 1]
    s = tokenize.pad_state(np.ones((3, 39), np.float32))
    assert s.shape == (3, 44) and s[:, 39:].sum() == 0
    with pytest.raises(ValueError, match="44"):
        tokenize.pad_state(np.ones((45,)))


def test_step_layout():
    assert get_config("paper").tokens_per_step == 10 and get_config("paper").seq_len == 60
    assert get_config("paper", tokenization="single").tokens_per_step == 3
    assert get_config("paper", tokenization="state_only").tokens_per_step == 2


# Two steps of K=3 tokens: [o0 o0' a0 | o1 o1' a1]; rows are queries.
MAIN_2x3 = np.array(
    [
        [1, 1, 0, 0, 0, 0],
        [1, 1, 0, 0, 0, 0],
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 1, 1, 0],
        [1, 1, 1, 1, 1, 0],
        [1, 1, 1, 1, 1, 1],
    ],
    bool,
)
# Inverse: step-1 observation tokens also lose a0.
INVERSE_2x3 = MAIN_2x3.copy()
INVERSE_2x3[3:5, 2] = False


def test_main_mask_cell_by_cell():
    assert np.array_equal(masks.main_mask(2, 3), MAIN_2x3)


def test_inverse_mask_cell_by_cell():
    assert np.array_equal(masks.inverse_mask(2, 3), INVERSE_2x3)
    m = masks.inverse_mask(3, 3)
    # Step-2 obs tokens may still see a0 (two steps back), not a1.
    assert m[6, 2] and not m[6, 5] and m[8, 5]


def test_bidirectional_and_prefix():
    assert masks.bidirectional_mask(2, 3).all()
    pm = masks.with_prefix(masks.main_mask(2, 3), 2)
    assert pm.shape == (8, 8)
    assert pm[:, :2].all() and not pm[:2, 2:].any()
    assert np.array_equal(pm[2:, 2:], MAIN_2x3)


def test_masks_are_cached_and_readonly():
    m = masks.main_mask(6, 10)
    assert m is masks.main_mask(6, 10)
    with pytest.raises(ValueError):
        m[0, 0] = False
    with pytest.raises(ValueError, match="unknown mask"):
        masks.get_mask("diagonal", 6, 10)
