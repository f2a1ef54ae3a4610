"""The attention weights the model sows: acting with them read out gives the same actions and
context as acting without, and each returned distribution sums to 1 over its own axis."""

import dataclasses

import jax
import numpy as np
import pytest

from dm_jax import policy
from dm_jax.agent import Agent
from dm_jax.config import get_config
from dm_jax.model import init_params
from dm_jax.objectives import get_objective
from dm_jax.prompts import build_prompt_encoder

# two prompts of different lengths, so the shorter one is padded
TEXTS = ["pick up the puck and place it at the goal", "reach the goal"]


@pytest.fixture(scope="module")
def agent():
    cfg = get_config("tiny")
    cfg = cfg.replace(encoder=dataclasses.replace(cfg.encoder, depth=1))
    encoder = build_prompt_encoder("hashed-words", hashed_dim=cfg.text_prompt_dim)
    return Agent(cfg, init_params(cfg, jax.random.PRNGKey(0)), get_objective("dualmind", 2), encoder=encoder)


def _inputs(n: int, step: int, size: int):
    r = np.random.default_rng(step)
    return dict(
        image=r.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        state=r.normal(size=(n, 44)).astype(np.float32),
        timestep=np.full(n, step, np.int32),
    )


def test_reading_the_attention_leaves_acting_unchanged(agent):
    size, n = agent.cfg.encoder.image_size, len(TEXTS)
    prompt = agent.prompt_for_texts(TEXTS)
    plain = policy.make_act(agent.model, agent.objective)
    sown = policy.make_act(agent.model, agent.objective, attention=True)
    ctx_a = ctx_b = agent.init_context(n)
    for step in range(3):  # the context carries over, so later steps see the earlier ones
        inputs, rng = _inputs(n, step, size), jax.random.PRNGKey(step)
        a, vec_a, ctx_a = plain(agent.params, ctx_a, inputs, prompt, rng)
        b, vec_b, ctx_b, attention = sown(agent.params, ctx_b, inputs, prompt, rng)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(vec_a, vec_b)
        for x, y in zip(jax.tree_util.tree_leaves(ctx_a), jax.tree_util.tree_leaves(ctx_b)):
            np.testing.assert_array_equal(x, y)
    # and through the Agent: the same actions as Agent.act
    ctx = agent.init_context(n)
    got, _, _ = agent.act_with_attention(ctx, _inputs(n, 0, size), prompt, jax.random.PRNGKey(0))
    want, _ = agent.act(ctx, _inputs(n, 0, size), prompt, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(got, want)


def test_attention_weights_are_distributions_over_the_right_axis(agent):
    cfg, n = agent.cfg, len(TEXTS)
    prompt = agent.prompt_for_texts(TEXTS)
    _, _, attention = agent.act_with_attention(
        agent.init_context(n), _inputs(n, 0, cfg.encoder.image_size), prompt, jax.random.PRNGKey(0)
    )
    maps = np.asarray(attention["image_tokens"])
    g = cfg.encoder.grid
    assert maps.shape == (n, cfg.image_tokens, g, g)
    np.testing.assert_allclose(maps.sum((-1, -2)), 1.0, rtol=1e-5)  # each token's map over the patches
    assert not np.allclose(maps, 1.0 / (g * g))  # learned maps, not a uniform placeholder
    weights, mask = np.asarray(attention["prompt"]), np.asarray(attention["prompt_mask"])
    p = prompt.tokens.shape[1]
    assert weights.shape == (n, cfg.layers, cfg.heads, p) and mask.shape == (n, p)
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-5)  # over the prompt tokens
    assert mask[1].sum() < mask[0].sum()  # the short prompt is padded ...
    np.testing.assert_array_equal(weights[1][..., ~mask[1]], 0.0)  # ... and its padding gets no weight
    assert (weights[0][..., mask[0]] > 0).all()
