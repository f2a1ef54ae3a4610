"""ModelConfig.goal_fusion: the paper's cross-attention unchanged, early and FiLM fusion reading
the goal image in the encoder, through the loss, the policy, checkpoints, training and the
evaluators."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dm_jax import objectives as O
from dm_jax import policy as policy_lib
from dm_jax.agent import Agent
from dm_jax.config import get_config
from dm_jax.model import FUSION_KEYS, DualMind, init_params
from dm_jax.prompts import build_prompt_encoder
from tests.train.test_train import MICRO, dataset, losses, tcfg  # noqa: F401 (dataset: a fixture)
from train.loop import run

FUSIONS = ("early", "film")
# the top-level parameters of the paper's model: a goal-fused model adds one of FUSION_KEYS
PAPER_KEYS = {
    "action_embed", "bc_head", "forward_head", "goal_proj", "hindsight_head", "image_encoder",
    "image_tokenizer", "inverse_head", "mask_embed", "prompt_proj", "state_proj", "timestep_embed", "trunk",
}  # fmt: skip


def micro(fusion: str):
    return get_config("tiny", goal_fusion=fusion, layers=1, encoder={"depth": 1})


def batch(seed=0, b=2, cfg=None):
    cfg = cfg or micro("xattn")
    r = np.random.default_rng(seed)
    t, s = cfg.context, cfg.encoder.image_size
    goal = jnp.asarray(r.integers(0, 256, (b, s, s, 3)), jnp.uint8)
    return dict(
        image=jnp.asarray(r.integers(0, 256, (b, t, s, s, 3)), jnp.uint8),
        state=jnp.asarray(r.normal(size=(b, t, 44)), jnp.float32),
        action=jnp.asarray(r.uniform(-1, 1, (b, t, 5)), jnp.float32),
        timestep=jnp.broadcast_to(jnp.arange(t), (b, t)),
        step_mask=jnp.ones((b, t), bool),
        prompt_image=goal,
        goal_image=goal,
    )


def perturbed(params, seed=1):
    """Params with the goal-fusion parts moved off their zero initialisation."""
    out = dict(params)
    r = np.random.default_rng(seed)
    for key in FUSION_KEYS:
        if key in out:
            out[key] = jax.tree_util.tree_map(lambda x: x + 0.05 * r.normal(size=x.shape).astype(x.dtype), out[key])
    return out


def bc_loss(model, params, b):
    """The BC loss of an IL-only objective, teacher forced, dropout off (jitted: faster than op by op)."""
    obj = O.get_objective("il_only", 2)
    loss = jax.jit(lambda p, x: O.loss_fn(p, x, jax.random.PRNGKey(0), model=model, obj=obj, train=False)[1])
    return float(loss(params, b)["loss_bc"])


def test_xattn_is_the_default_and_unchanged():
    """The default is the paper's: no fusion parameter, the goal image read only through the
    prompt (a goal_image in the batch changes nothing), and goal_condition refused; a fused
    model starts as that model (its fusion parameters are zero at initialisation)."""
    assert get_config("tiny").goal_fusion == "xattn" and not get_config("tiny").fuses_goal
    cfg = micro("xattn")
    model, params = DualMind(cfg), init_params(cfg, jax.random.PRNGKey(0))
    assert set(params) == PAPER_KEYS
    b = batch()
    without = {k: v for k, v in b.items() if k != "goal_image"}
    assert bc_loss(model, params, b) == bc_loss(model, params, without)
    with pytest.raises(ValueError, match="goal_fusion is xattn"):
        model.apply({"params": params}, b["prompt_image"], method=DualMind.goal_condition)
    for fusion in FUSIONS:
        fcfg = micro(fusion)
        fparams = init_params(fcfg, jax.random.PRNGKey(0))
        assert set(fparams) - PAPER_KEYS == {"goal_patch_embed" if fusion == "early" else "goal_film"}
        shared = dict(fparams, **{k: params[k] for k in PAPER_KEYS})
        np.testing.assert_allclose(bc_loss(DualMind(fcfg), shared, b), bc_loss(model, params, b), rtol=1e-6)
    with pytest.raises(ValueError, match="goal_fusion must be one of"):
        get_config("tiny", goal_fusion="late")
    with pytest.raises(ValueError, match="needs image tokens"):
        get_config("tiny", goal_fusion="early", tokenization="state_only")


@pytest.mark.parametrize("fusion", FUSIONS)
def test_fused_features_depend_on_the_goal_and_the_view(fusion):
    """Every frame's image tokens, and so the BC prediction, change with the goal image (the
    prompt's cross-attention held fixed) and with the view; the loss without a goal image is
    refused by name."""
    cfg = micro(fusion)
    model, params = DualMind(cfg), perturbed(init_params(cfg, jax.random.PRNGKey(0)))
    b = batch(cfg=cfg)
    ap = lambda method, *a: model.apply({"params": params}, *a, method=method)  # noqa: E731
    cond = ap(DualMind.goal_condition, b["goal_image"])
    other = ap(DualMind.goal_condition, b["goal_image"][::-1])
    tokens = ap(DualMind.image_tokens, b["image"], cond)
    assert tokens.shape == (2, cfg.context, cfg.num_image_tokens, cfg.d_model)
    assert not np.allclose(tokens, ap(DualMind.image_tokens, b["image"], other), atol=1e-5)
    assert not np.allclose(tokens, ap(DualMind.image_tokens, b["image"][:, ::-1], cond), atol=1e-5)
    # only the fused goal differs: the cross-attention's prompt is the same image
    swapped = dict(b, goal_image=b["goal_image"][::-1])
    assert bc_loss(model, params, b) != bc_loss(model, params, swapped)
    with pytest.raises(ValueError, match="needs goal_image"):
        bc_loss(model, params, {k: v for k, v in b.items() if k != "goal_image"})
    with pytest.raises(ValueError, match="cannot be goal-conditioned"):
        ap(DualMind.encode_obs, None, b["state"], tokens, cond)


@pytest.mark.parametrize("fusion", FUSIONS)
def test_policy_checkpoint_round_trip_and_maze_evaluation(fusion, tmp_path):
    """Agent.act conditions on the goal image (another goal, other actions' logits), a saved
    agent loads with its goal_fusion and acts the same, and eval.habitat's rollout (own and
    decoy goals) runs it; a text prompt cannot condition the encoder."""
    from envs.maze import MazeConfig, MazeEnv
    from eval.habitat import episode_records
    from eval.rollout import model_policy

    cfg = micro(fusion)
    params = perturbed(init_params(cfg, jax.random.PRNGKey(0)))
    encoder = build_prompt_encoder("hashed-words", hashed_dim=cfg.text_prompt_dim)
    agent = Agent(cfg, params, O.get_objective("dualmind", 2, train_blocks=True), encoder=encoder)
    b = batch(cfg=cfg, b=3)
    obs = dict(image=b["image"][:, 0], state=b["state"][:, 0], timestep=jnp.zeros(3, jnp.int32))
    prompt = agent.prompt_for_goal_images(b["goal_image"])
    program = policy_lib.make_act(agent.model, agent.objective, "maze", greedy=True)
    _, vec, ctx = program(agent.params, agent.init_context(3), obs, prompt, jax.random.PRNGKey(0))
    moved = prompt.replace(goal=agent.prompt_for_goal_images(b["goal_image"][::-1]).goal)
    _, _, ctx2 = program(agent.params, agent.init_context(3), obs, moved, jax.random.PRNGKey(0))
    assert not np.allclose(ctx.obs_emb, ctx2.obs_emb, atol=1e-5)

    agent.save(str(tmp_path / "agent"))
    again = Agent.load(str(tmp_path / "agent"))
    assert again.cfg.goal_fusion == fusion and again.cfg == cfg
    want, _ = agent.act(agent.init_context(3), obs, prompt, jax.random.PRNGKey(0), domain="maze")
    prompt_again = again.prompt_for_goal_images(b["goal_image"])
    got, _ = again.act(again.init_context(3), obs, prompt_again, jax.random.PRNGKey(0), domain="maze")
    np.testing.assert_array_equal(want, got)
    with pytest.raises(ValueError, match="text prompts cannot condition it"):
        agent.prompt_for_texts(["reach the goal"])

    env = MazeEnv.from_names(("Convoy",), MazeConfig(max_steps=4))
    policies = [model_policy(again, env), model_policy(again, env, decoy_goals=True)]
    recs = episode_records(env, policies, episodes=1, seeds=1, difficulties=("easy",))
    assert sorted(r["policy"] for r in recs) == ["model", "model (decoy goals)"]


@pytest.mark.parametrize("fusion", FUSIONS)
def test_phase2_with_fusion_trains_the_encoder_without_a_cache(fusion, tmp_path, dataset):  # noqa: F811
    """DualMind's Phase II from a plain Phase I run: the fusion parameters start fresh, the
    image encoder trains end to end, no feature cache is built (an explicit one is refused,
    naming the option), the loss falls, and the checkpoint records the option."""
    from dm_jax import checkpoint as ckpt_lib
    from eval.prompt_use import prompt_variants

    p1 = str(tmp_path / "p1")
    run(tcfg(p1, dataset, steps=2, ckpt_every=2))
    over = dict(MICRO, goal_fusion=fusion)
    with pytest.raises(ValueError, match=f"goal_fusion {fusion} conditions every frame"):
        run(tcfg(tmp_path / "cached", dataset, phase=2, steps=1, init_from=p1, model_overrides=over,
                 feature_cache=str(tmp_path / "fc")))  # fmt: skip
    p2 = str(tmp_path / "p2")
    s = run(tcfg(p2, dataset, phase=2, steps=40, batch_size=8, ckpt_every=40, init_from=p1, model_overrides=over))
    l2 = losses(s)
    assert np.mean(l2[-5:]) < 0.8 * np.mean(l2[:5]), l2
    cfg, params, meta = ckpt_lib.load_params(p2)
    _, params1, _ = ckpt_lib.load_params(p1)
    assert cfg.goal_fusion == fusion and meta["feature_caches"] is None and meta["frames_augmented"]
    moved = [not np.allclose(a, b) for a, b in zip(*(jax.tree.leaves(p["image_encoder"]) for p in (params1, params)))]
    assert any(moved)
    key = "goal_patch_embed" if fusion == "early" else "goal_film"
    assert any(np.abs(np.asarray(x)).sum() > 0 for x in jax.tree.leaves(params[key]))
    # the teacher-forced evaluator's other and blank goals replace the fused goal image too
    b = batch(b=3)
    v = prompt_variants(b)
    assert np.array_equal(v["other"]["goal_image"], jnp.roll(b["goal_image"], 1, axis=0))
    assert not v["blank"]["goal_image"].any() and not v["blank"]["prompt_image"].any()
