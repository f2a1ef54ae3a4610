"""The acting policy: a rolling 6-step context -> one action per env, jitted and batched.

The context caches each step's observation embeddings (the encoders are fixed while acting,
so re-encoding old frames would only repeat work), the actions taken and the timesteps.
Each `act` call pushes the new observation, runs the trunk with the last action slot
empty (the block-causal mask keeps the state token from seeing it anyway), decodes the
BC head at the last state token, and writes the chosen action back into the context.
Inference uses the same layer order as training (cross-attention before every block) and
dropout off (docs/design.md, Departures). `dm_jax.agent.Agent` binds these to a checkpoint's parameters,
objective and prompt encoder; evaluators act through it.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp

from dm_jax import tokenize
from dm_jax.image_ops import resize_jnp
from dm_jax.model import DualMind
from dm_jax.objectives import Objective, prompt_inputs

DOMAINS = ("metaworld", "maze")


@flax.struct.dataclass
class Context:
    obs_emb: jax.Array  # [N, T, obs_tokens, D]
    action: jax.Array  # [N, T, 5]
    timestep: jax.Array  # [N, T] int32
    step_mask: jax.Array  # [N, T] bool


@flax.struct.dataclass
class Prompt:
    tokens: jax.Array  # [N, P, D] (projected)
    mask: jax.Array  # [N, P] bool
    # what a goal-fused image encoder reads of each env's goal image beside every frame
    # (ModelConfig.goal_fusion early / film; DualMind.goal_condition), computed once per episode
    goal: jax.Array | None = None


def init_context(model: DualMind, n: int, dtype=jnp.float32) -> Context:
    c = model.cfg
    return Context(
        obs_emb=jnp.zeros((n, c.context, c.obs_tokens, c.d_model), dtype),
        action=jnp.zeros((n, c.context, c.action_dims), jnp.float32),
        timestep=jnp.zeros((n, c.context), jnp.int32),
        step_mask=jnp.zeros((n, c.context), bool),
    )


def reset_context(ctx: Context, done) -> Context:
    """Clears the context of the envs where `done` [N] is True (a new episode starts)."""
    keep = ~done
    return jax.tree_util.tree_map(
        lambda x: jnp.where(keep.reshape((-1,) + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x)), ctx
    )


def make_prompt(model: DualMind, params, prompt_batch) -> Prompt:
    """Projects the prompt once per episode, as in training: text features (prompt_features +
    prompt_mask), goal-image features (prompt_image_features, e.g. CLIP) and/or raw goal
    images (prompt_image, encoded by the model's own frozen image encoder). A goal-fused model
    (goal_fusion early / film) also conditions its image encoder on the goal images: `goal_image`,
    or else `prompt_image`."""
    prompt_batch = dict(prompt_batch)
    size = model.cfg.encoder.image_size
    if "prompt_image" in prompt_batch and model.cfg.uses_images:
        prompt_batch["prompt_image"] = resize_jnp(prompt_batch["prompt_image"], size)
    goal = None
    if model.cfg.fuses_goal:
        images = prompt_batch.pop("goal_image", prompt_batch.get("prompt_image"))
        if images is None:
            raise ValueError(
                f"the model's goal_fusion is {model.cfg.goal_fusion}: its image encoder reads a goal image, and this "
                f"prompt has none (text prompts cannot condition it)"
            )
        goal = model.apply({"params": params}, resize_jnp(images, size), method=DualMind.goal_condition)
    tokens, mask = prompt_inputs(model, params, prompt_batch)
    return Prompt(tokens, mask, goal)


def _push(ctx: Context, obs_emb, timestep) -> Context:
    shift = lambda x, new: jnp.concatenate([x[:, 1:], new[:, None].astype(x.dtype)], axis=1)
    return Context(
        obs_emb=shift(ctx.obs_emb, obs_emb),
        action=shift(ctx.action, jnp.zeros_like(ctx.action[:, 0])),
        timestep=shift(ctx.timestep, timestep),
        step_mask=shift(ctx.step_mask, jnp.ones_like(ctx.step_mask[:, 0])),
    )


def act(
    params,
    ctx: Context,
    obs,
    prompt: Prompt | None,
    rng,
    *,
    model: DualMind,
    obj: Objective,
    domain: str = "metaworld",
    greedy: bool = True,
    attention: bool = False,
):
    """One step for N envs.

    obs: dict(image uint8 [N,H,W,3] (any size; resized to the model's), state [N, <=44],
    timestep int [N]). Returns (env_action, action_vector [N,5], new context): env_action is
    Meta-World's 4-d continuous action or ImageNav's discrete action (int32).
    `attention`: also return, fourth, the step's attention weights (`attention_of`); the
    first three outputs are the same as without it.
    """
    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; valid: {', '.join(DOMAINS)}")
    cfg = model.cfg
    sown = {}

    def apply(method, *a, **kw):
        if not attention:
            return model.apply({"params": params}, *a, method=method, **kw)
        out, variables = model.apply({"params": params}, *a, method=method, mutable=["intermediates"], **kw)
        sown[method.__name__] = variables.get("intermediates", {})
        return out

    frames = None
    if cfg.uses_images:
        frames = resize_jnp(obs["image"], cfg.encoder.image_size)[:, None]
    state = tokenize.pad_state(jnp.asarray(obs["state"], jnp.float32))[:, None]
    goal_cond = None if prompt is None else prompt.goal
    if cfg.fuses_goal and goal_cond is None:
        raise ValueError(f"goal_fusion {cfg.goal_fusion}: act needs a goal-image prompt (Agent.prompt_for_goal_images)")
    new_emb = apply(DualMind.encode_obs, frames, state, None, goal_cond)[:, 0]
    ctx = _push(ctx, new_emb, jnp.asarray(obs["timestep"], jnp.int32))

    act_emb = apply(DualMind.embed_actions, ctx.action)
    p_tokens, p_mask = (prompt.tokens, prompt.mask) if prompt is not None else (None, None)
    if obj.policy_head == "hindsight":
        # SMART-only: the last action is a masked token, read by the hindsight head.
        act_emb = act_emb.at[:, -1].set(params["mask_embed"].astype(act_emb.dtype))
        tokens = apply(DualMind.sequence, ctx.obs_emb, act_emb, ctx.timestep)
        h = apply(DualMind.run_trunk, tokens, "bidirectional", ctx.step_mask, p_tokens, p_mask, obj.prompt_mode)
        logits = apply(DualMind.hindsight_logits, h)[:, -1]
    else:
        tokens = apply(DualMind.sequence, ctx.obs_emb, act_emb, ctx.timestep)
        h = apply(DualMind.run_trunk, tokens, "main", ctx.step_mask, p_tokens, p_mask, obj.prompt_mode)
        logits = apply(DualMind.bc_logits, h)[:, -1]  # [N, 5, 256]

    if domain == "maze":
        logits4 = tokenize.habitat_logits(logits)
        env_action = (jnp.argmax(logits4, -1) if greedy else _sample(rng, logits4)).astype(jnp.int32)
        vec = tokenize.habitat_action(env_action)
    else:
        toks = jnp.argmax(logits, -1) if greedy else _sample(rng, logits)
        vec = tokenize.decode_action(toks).at[..., 0].set(0.0)
        env_action = tokenize.metaworld_from_action(vec)
    ctx = ctx.replace(action=ctx.action.at[:, -1].set(vec))
    if attention:
        return env_action, vec, ctx, attention_of(cfg, obj, sown, p_mask)
    return env_action, vec, ctx


def _sample(rng, logits):
    """Categorical draws over the last axis of logits [N, ...]: from one key for the batch,
    or, given one key per row (a leading axis of N keys), each row from its own key."""
    typed = jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key)
    if rng.ndim == (1 if typed else 2):
        if rng.shape[0] != logits.shape[0]:
            raise ValueError(f"{rng.shape[0]} per-row keys for a batch of {logits.shape[0]}")
        return jax.vmap(jax.random.categorical)(rng, logits)
    return jax.random.categorical(rng, logits)


def attention_of(cfg, obj: Objective, sown: dict, prompt_mask) -> dict:
    """The attention weights one `act` step sowed, as a dict:

    image_tokens [N, image_tokens, g, g]: the TokenLearner's spatial map of each image token
        over the frame's g x g patch grid (each map sums to 1); only with tokenization "multi".
    prompt [N, layers, heads, P]: each cross-attention layer's weights from the token the
        policy head reads (this step's state token; the action token for a hindsight head)
        over the P prompt tokens (each row sums to 1 over the valid ones); only with
        prompt_mode "xattn".
    prompt_mask [N, P]: the valid prompt tokens (with `prompt`).
    """
    out = {}
    tokenizer = sown.get("encode_obs", {}).get("image_tokenizer", {})
    if "attention_maps" in tokenizer:
        maps = tokenizer["attention_maps"][0].astype(jnp.float32)  # [N*1, K, P]
        grid = cfg.encoder.grid
        out["image_tokens"] = maps.reshape(maps.shape[0], maps.shape[1], grid, grid)
    trunk = sown.get("run_trunk", {}).get("trunk", {})
    if "xattn_0" in trunk:
        k = cfg.tokens_per_step
        query = cfg.context * k - 1 if obj.policy_head == "hindsight" else (cfg.context - 1) * k + cfg.obs_tokens - 1
        layers = [trunk[f"xattn_{i}"]["attn"]["weights"][0][:, :, query] for i in range(cfg.layers)]
        out["prompt"] = jnp.stack(layers, axis=1).astype(jnp.float32)
        out["prompt_mask"] = prompt_mask
    return out


def make_act(model: DualMind, obj: Objective, domain: str = "metaworld", greedy: bool = True, attention: bool = False):
    """`act` with its static arguments bound, jitted: (params, ctx, obs, prompt, rng) -> ..."""
    return jax.jit(functools.partial(act, model=model, obj=obj, domain=domain, greedy=greedy, attention=attention))
