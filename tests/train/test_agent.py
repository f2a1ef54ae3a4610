"""dm_jax.agent.Agent on checkpoints of a tiny training run: the same actions as the policy
functions driven by hand, a save/load round trip, and Phase I checkpoints refused."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dm_jax import policy
from dm_jax.agent import Agent
from dm_jax.checkpoint import CheckpointError, load_params, objective_from_meta
from dm_jax.data.synthetic import TASKS
from dm_jax.model import DualMind
from dm_jax.prompts import GoalImageFallbackWarning, encoder_for_checkpoint
from tests.train.test_train import dataset, tcfg  # noqa: F401 (dataset: the tiny run's data, a fixture)
from train.loop import run

TEXTS = [TASKS["reach-top-left"][0], TASKS["reach-bottom-right"][0], TASKS["reach-top-left"][0]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, dataset):  # noqa: F811
    root = tmp_path_factory.mktemp("runs")
    p1, p2 = str(root / "p1"), str(root / "p2")
    run(tcfg(p1, dataset, steps=2, ckpt_every=2))
    run(tcfg(p2, dataset, phase=2, steps=2, ckpt_every=2, init_from=p1, prompt_encoder="hashed-words"))
    return p1, p2


def _inputs(n: int, step: int, size: int):
    r = np.random.default_rng(step)
    return dict(
        image=r.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        state=r.normal(size=(n, 44)).astype(np.float32),
        timestep=np.full(n, step, np.int32),
    )


def _two_steps(act, ctx, prompt, size):
    out = []
    for step in range(2):
        a, ctx = act(ctx, _inputs(len(TEXTS), step, size), prompt, jax.random.PRNGKey(step))
        out.append(np.asarray(a))
    return out


def test_agent_acts_as_the_policy_functions_on_its_checkpoint(runs):
    """Agent.load's config, params, objective and prompt encoder are the checkpoint's: its
    actions (two steps, so the context carries over) equal dm_jax.policy's driven by hand."""
    _, p2 = runs
    cfg, params, meta = load_params(p2)
    model = DualMind(cfg)
    feats, mask = encoder_for_checkpoint(meta, parts=("text",)).encode_texts(TEXTS)
    prompt = policy.make_prompt(
        model, params, {"prompt_features": jnp.asarray(feats), "prompt_mask": jnp.asarray(mask)}
    )
    step = policy.make_act(model, objective_from_meta(meta), "metaworld", greedy=True)

    def by_hand(ctx, inputs, prompt, rng):
        a, _, ctx = step(params, ctx, inputs, prompt, rng)
        return a, ctx

    size = cfg.encoder.image_size
    want = _two_steps(by_hand, policy.init_context(model, len(TEXTS)), prompt, size)

    agent = Agent.load(p2)
    assert agent.cfg == cfg and agent.objective == objective_from_meta(meta) and agent.can_act
    got = _two_steps(agent.act, agent.init_context(len(TEXTS)), agent.prompt_for_texts(TEXTS), size)
    for a, b in zip(want, got):
        np.testing.assert_array_equal(a, b)
    assert want[0].shape == (3, 4) and not np.array_equal(want[0], want[1])
    # goal images: the model's own frozen encoder (no CLIP recorded), pure, so also inside jit
    goals = jnp.asarray(_inputs(3, 7, size)["image"])
    ref = policy.make_prompt(model, params, {"prompt_image": goals})
    with pytest.warns(GoalImageFallbackWarning):
        jitted = jax.jit(agent.prompt_for_goal_images)(goals)
    np.testing.assert_allclose(jitted.tokens, ref.tokens, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(jitted.mask, ref.mask)


def test_save_then_load_gives_the_same_params_and_actions(runs, tmp_path):
    _, p2 = runs
    agent = Agent.load(p2)
    saved = str(tmp_path / "saved")
    agent.save(saved)
    again = Agent.load(saved)
    assert again.meta == agent.meta and again.cfg == agent.cfg and again.objective == agent.objective
    leaves = jax.tree_util.tree_leaves_with_path(agent.params)
    assert len(leaves) == len(jax.tree_util.tree_leaves(again.params))
    for (path, a), b in zip(leaves, jax.tree_util.tree_leaves(again.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))
    size = agent.cfg.encoder.image_size
    want = _two_steps(agent.act, agent.init_context(3), agent.prompt_for_texts(TEXTS), size)
    got = _two_steps(again.act, again.init_context(3), again.prompt_for_texts(TEXTS), size)
    for a, b in zip(want, got):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(CheckpointError, match="already holds a checkpoint"):
        again.save(saved)


def test_a_phase1_checkpoint_loads_but_refuses_to_act(runs, capsys):
    from eval import metaworld as E

    p1, _ = runs
    agent = Agent.load(p1)
    assert agent.objective.phase == 1 and not agent.can_act
    fix = rf"cannot act; make a policy from it with python -m train\.phase2 --init-from {p1}"
    for call in (
        lambda: agent.init_context(2),
        lambda: agent.prompt_for_texts(TEXTS),
        lambda: agent.act(None, {}, None, jax.random.PRNGKey(0)),
    ):
        with pytest.raises(CheckpointError, match=fix):
            call()
    assert E.main(["--checkpoint", p1, "--tasks", "reach", "--seeds", "1"]) == 2
    err = capsys.readouterr().err
    assert "Phase I checkpoint" in err and "--init-from" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(CheckpointError, match="does not exist"):
        Agent.load(str(p1) + "-missing")
