"""The training step's math is what it was before its CPU speed-ups: the dropout masks bit for bit,
the GELU, the accuracy's argmax and the trunk run in batch slices, and three updates of Phase I,
Phase II and IL-only against values recorded from the step as it was before them
(tests/dm_jax/data/step_reference.json, written by `record` below from that code)."""

import json
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dm_jax import config as config_lib
from dm_jax import dropout as dropout_lib
from dm_jax import model as model_lib
from dm_jax import objectives as obj_lib
from dm_jax.transformer import gelu
from train import loop as loop_lib

REFERENCE = os.path.join(os.path.dirname(__file__), "data", "step_reference.json")
# A small state-only model: the cpu preset's trunk, narrowed (fast on the CPU; heads as the preset's)
TINY = dict(d_model=16, layers=2, heads=2, max_timestep=16, text_prompt_dim=8)
RUNS = {"phase1": (1, "dualmind"), "phase2": (2, "dualmind"), "il_only": (2, "il_only")}
BATCH, STEPS, LR, PROMPT_LEN = 8, 3, 1e-3, 4


def _batch(cfg, phase: int) -> dict:
    rng = np.random.default_rng(0)
    t = cfg.context
    out = dict(
        state=rng.normal(size=(BATCH, t, 44)).astype(np.float32),
        action=rng.uniform(-1, 1, (BATCH, t, 5)).astype(np.float32),
        timestep=np.broadcast_to(np.arange(t, dtype=np.int32), (BATCH, t)).copy(),
        step_mask=np.ones((BATCH, t), bool),
    )
    out["step_mask"][0, :2] = False  # a left-padded window
    if phase == 2:
        out["prompt_features"] = rng.normal(size=(BATCH, PROMPT_LEN, cfg.text_prompt_dim)).astype(np.float32)
        out["prompt_mask"] = np.ones((BATCH, PROMPT_LEN), bool)
    return {k: jnp.asarray(v) for k, v in out.items()}


def record(config=config_lib, model=model_lib, objectives=obj_lib, loop=loop_lib) -> dict:
    """Three updates of each run from the same start: every step's metrics, and per parameter the
    norm of its change and the change's projection on a fixed random direction. The modules are
    arguments so that the same function records the reference from another version of the code."""
    out = {}
    for name, (phase, variant) in RUNS.items():
        cfg = config.get_config("cpu", **TINY)
        obj = objectives.get_objective(variant, phase)
        params = model.init_params(cfg, jax.random.PRNGKey(0))
        labels = objectives.trainable_labels(params, cfg, obj)
        tx = loop.make_optimizer(loop.TrainConfig(workdir="", data=(), phase=phase, lr=LR), labels, 100)
        target = objectives.init_target(params) if obj.needs_target else None
        state = loop.TrainState(jnp.zeros((), jnp.int32), params, tx.init(params), target, jax.random.PRNGKey(1))
        update = jax.jit(loop.make_update_fn(model.DualMind(cfg), obj, tx, labels, 0.005))
        batch, metrics = _batch(cfg, phase), []
        for _ in range(STEPS):
            state, m = update(state, batch, jnp.int32(2), jnp.int32(1))
            metrics.append({k: float(v) for k, v in jax.device_get(m).items()})
        moved = {}
        for (path, new), old in zip(
            jax.tree_util.tree_leaves_with_path(state.params), jax.tree_util.tree_leaves(params)
        ):
            d = np.asarray(new, np.float64) - np.asarray(old, np.float64)
            r = np.random.default_rng(0).normal(size=d.shape)  # a fixed direction per shape
            moved[jax.tree_util.keystr(path)] = [float(np.linalg.norm(d)), float((d * r).sum())]
        out[name] = dict(metrics=metrics, moved=moved)
    return out


@pytest.fixture(scope="module")
def reference():
    with open(REFERENCE) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def now():
    return record()


@pytest.mark.parametrize("run", list(RUNS))
def test_three_updates_give_the_recorded_losses_and_metrics(reference, now, run):
    for before, after in zip(reference[run]["metrics"], now[run]["metrics"], strict=True):
        assert before.keys() == after.keys()
        for k in before:
            assert after[k] == pytest.approx(before[k], rel=1e-5, abs=1e-6), (run, k)


def _is_key_bias(name: str) -> bool:
    # Softmax ignores a shift shared by a row's logits, so a key bias's gradient is 0 in exact
    # arithmetic; Adam turns its rounding noise into steps of ~0.1 lr whatever the noise.
    return "['key']['bias']" in name


@pytest.mark.parametrize("run", list(RUNS))
def test_three_updates_move_the_parameters_as_recorded(reference, now, run):
    before, after = reference[run]["moved"], now[run]["moved"]
    assert before.keys() == after.keys()  # the same parameter tree
    for name, (norm, proj) in before.items():
        norm_now, proj_now = after[name]
        if _is_key_bias(name):
            assert norm_now < STEPS * LR and norm < STEPS * LR, name  # only rounding noise moves them
            continue
        assert norm_now == pytest.approx(norm, rel=1e-3, abs=1e-7), name
        assert proj_now == pytest.approx(proj, rel=1e-3, abs=1e-3 * norm), name


@pytest.mark.parametrize("impl", ["raw", "typed"])
@pytest.mark.parametrize("shape", [(256, 12, 128), (3, 4, 5, 5), (7,)])
@pytest.mark.parametrize("keep", [0.9, 0.5, 0.123])
def test_bernoulli_mask_is_jax_random_bernoulli_bit_for_bit(impl, shape, keep):
    for seed in range(3):
        key = jax.random.PRNGKey(seed) if impl == "raw" else jax.random.key(seed)
        want = jax.random.bernoulli(key, keep, shape)
        got = jax.jit(dropout_lib.bernoulli_mask, static_argnums=(1, 2))(key, keep, shape)
        assert got.dtype == jnp.bool_ and got.shape == shape
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_bernoulli_mask_rows_are_rows_of_the_whole_batch_mask():
    key, shape = jax.random.PRNGKey(5), (10, 3, 4)
    whole = np.asarray(jax.random.bernoulli(key, 0.9, shape))
    for start, n in [(0, 5), (5, 5), (3, 4)]:
        part = dropout_lib.bernoulli_mask(key, 0.9, (n, 3, 4), rows=(start, 10))
        np.testing.assert_array_equal(np.asarray(part), whole[start : start + n])
    with pytest.raises(ValueError, match="not a slice of 10 rows"):
        dropout_lib.bernoulli_mask(key, 0.9, (6, 3, 4), rows=(5, 10))


def test_bernoulli_mask_falls_back_to_jax_for_other_prng_implementations():
    key = jax.random.key(3, impl="rbg")
    assert dropout_lib.random_bits(key, (4, 5)) is None
    np.testing.assert_array_equal(
        np.asarray(dropout_lib.bernoulli_mask(key, 0.9, (4, 5), rows=(4, 8))),
        np.asarray(jax.random.bernoulli(key, 0.9, (8, 5)))[4:],
    )


def test_dropout_is_flax_dropout():
    x = jax.random.normal(jax.random.PRNGKey(0), (6, 12, 16))
    rngs = {"dropout": jax.random.PRNGKey(7)}
    for rate, bdims in [(0.1, ()), (0.5, (1,)), (0.3, (0,))]:
        want = nn.Dropout(rate, broadcast_dims=bdims).apply({}, x, deterministic=False, rngs=rngs)
        got = dropout_lib.Dropout(rate, broadcast_dims=bdims).apply({}, x, deterministic=False, rngs=rngs)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert dropout_lib.Dropout(0.1).apply({}, x, deterministic=True) is x


def test_gelu_is_the_exact_gelu():
    x = jnp.linspace(-12.0, 12.0, 20001)
    np.testing.assert_allclose(gelu(x), nn.gelu(x, approximate=False), rtol=1e-6, atol=1e-6)
    grad = lambda f: jax.vmap(jax.grad(f))(x)
    np.testing.assert_allclose(grad(gelu), grad(lambda v: nn.gelu(v, approximate=False)), rtol=1e-5, atol=1e-6)


def test_first_argmax_is_argmax_ties_included():
    x = jax.random.randint(jax.random.PRNGKey(0), (64, 5, 256), 0, 8).astype(jnp.float32)  # many ties
    np.testing.assert_array_equal(np.asarray(obj_lib.first_argmax(x)), np.asarray(jnp.argmax(x, -1)))


def test_the_trunk_in_batch_slices_is_the_whole_batch_trunk(monkeypatch):
    cfg = config_lib.get_config("cpu", **TINY)
    model = model_lib.DualMind(cfg)
    params = model_lib.init_params(cfg, jax.random.PRNGKey(0))
    batch = _batch(cfg, 1)
    loss = lambda: obj_lib.loss_fn(
        params,
        batch,
        jax.random.PRNGKey(3),
        model=model,
        obj=obj_lib.get_objective("dualmind", 1),
        target_obs=obj_lib.init_target(params),
        k_act=2,
    )
    monkeypatch.setattr(obj_lib, "TRUNK_SLICES", {"cpu": 1})
    whole = loss()
    monkeypatch.setattr(obj_lib, "TRUNK_SLICES", {"cpu": 4})
    sliced = loss()
    for k in whole[1]:
        assert float(sliced[1][k]) == pytest.approx(float(whole[1][k]), rel=1e-6, abs=1e-7), k
