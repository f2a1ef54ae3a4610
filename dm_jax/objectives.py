"""Phase I and Phase II objectives and the training variants (docs/design.md, Variants).

One pure loss function, `loss_fn(params, batch, rng, ...)`, whose terms are chosen by an
`Objective` (a variant in a phase). Terms:
  forward   - forward dynamics: MSE to the EMA target encoder's next-step obs embeddings
  inverse   - inverse dynamics: CE of a_t from o_t (causal pass) and o_{t+1} (inverse pass)
  hindsight - random masked hindsight control: CE at masked action tokens, bidirectional pass
  bc        - prompt-conditioned behaviour cloning: CE at every step's state token
The loss is the mean of the chosen terms (plus, with ModelConfig.privileged_state, the
weighted MSE of the hidden state entries wherever BC is a term). Which parameters train is also part of the
Objective (`trainable_labels`), applied by the optimiser through an optax mask.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from dm_jax import tokenize
from dm_jax.config import ModelConfig
from dm_jax.model import FUSION_KEYS, OBS_ENCODER_KEYS, XATTN_PREFIX, DualMind

SELF_SUPERVISED = ("forward", "inverse", "hindsight")


@dataclasses.dataclass(frozen=True)
class Objective:
    variant: str
    phase: int
    losses: tuple[str, ...]
    prompt_mode: str  # "none" | "xattn" | "prefix"
    # "used": every parameter the losses touch trains; "phase2": the Phase II set (docs/design.md, Phase II)
    # (cross-attention, the text and goal-image prompt projections, BC head); "phase2+blocks": that plus the causal
    # blocks (what the paper's 51.1M Phase II count corresponds to).
    trainable: str = "used"
    # The head that acts at inference: BC, or hindsight (a masked last action) for
    # SMART-only, which never trains a BC head.
    policy_head: str = "bc"

    @property
    def needs_target(self) -> bool:
        return "forward" in self.losses

    @property
    def uses_prompt(self) -> bool:
        return self.prompt_mode != "none"


VARIANT_PHASES: dict[str, dict[int, Objective]] = {
    "dualmind": {
        1: Objective("dualmind", 1, SELF_SUPERVISED, "none"),
        2: Objective("dualmind", 2, ("bc",), "xattn", trainable="phase2"),
    },
    "il_only": {2: Objective("il_only", 2, ("bc",), "xattn")},
    "smart_only": {2: Objective("smart_only", 2, SELF_SUPERVISED, "xattn", policy_head="hindsight")},
    "jointly": {2: Objective("jointly", 2, SELF_SUPERVISED + ("bc",), "xattn")},
    "gato_ct": {2: Objective("gato_ct", 2, ("bc",), "prefix")},
    # Few-shot IL from random init on held-out tasks: IL-only's objective, no Phase I init.
    "scratch": {2: Objective("scratch", 2, ("bc",), "xattn")},
}
VARIANTS = tuple(VARIANT_PHASES)


def get_objective(variant: str, phase: int, *, train_blocks: bool | None = None) -> Objective:
    """The objective of `variant` in `phase`. DualMind's Phase II trains the causal blocks with the
    cross-attention, prompt projections and BC head unless `train_blocks` is False (the original
    release's smaller set; docs/design.md, Phase II); `train_blocks=True` elsewhere is refused."""
    if variant not in VARIANT_PHASES:
        raise ValueError(f"unknown variant {variant!r}; valid variants: {', '.join(VARIANTS)}")
    phases = VARIANT_PHASES[variant]
    if phase not in phases:
        have = ", ".join(f"phase {p}" for p in phases)
        raise ValueError(
            f"variant {variant!r} has no phase {phase} (it has {have}); single-phase "
            f"prompt-conditioned variants run in train.phase2"
        )
    obj = phases[phase]
    if obj.trainable != "phase2":
        if train_blocks:
            raise ValueError("--train-blocks only applies to DualMind's Phase II")
        return obj
    if train_blocks is False:
        return obj
    return dataclasses.replace(obj, trainable="phase2+blocks")


# ------------------------------------------------------------------ trainable sets
def _used_top_keys(cfg: ModelConfig, obj: Objective) -> set[str]:
    keys = {"action_embed", "timestep_embed", "state_proj"}
    if cfg.uses_images:
        keys |= {"image_encoder", "image_tokenizer"}
    heads = {"forward": "forward_head", "inverse": "inverse_head", "hindsight": "hindsight_head", "bc": "bc_head"}
    keys |= {heads[l] for l in obj.losses}
    if "bc" in obj.losses and cfg.privileged_state:
        keys.add("privileged_head")
    if "hindsight" in obj.losses:
        keys.add("mask_embed")
    if obj.uses_prompt:
        keys |= {"prompt_proj", "goal_proj"}
        if cfg.fuses_goal:
            keys |= set(FUSION_KEYS)
    return keys


def trainable_labels(params, cfg: ModelConfig, obj: Objective):
    """A pytree like `params` of "train" / "freeze" labels (for optax.multi_transform)."""

    def label(path) -> str:
        top = path[0].key
        sub = path[1].key if len(path) > 1 and hasattr(path[1], "key") else ""
        is_xattn = top == "trunk" and sub.startswith(XATTN_PREFIX)
        is_block = top == "trunk" and not is_xattn
        if top == "image_encoder" and sub == "pos_embed":
            return "freeze"  # a fixed position code (docs/design.md, Image encoder)
        if obj.trainable in ("phase2", "phase2+blocks"):
            train = (
                is_xattn
                or top in ("prompt_proj", "goal_proj", "bc_head", "privileged_head")
                or (obj.trainable == "phase2+blocks" and is_block)
                # a goal-fused encoder is trained end to end with the policy (ModelConfig.goal_fusion)
                or (cfg.fuses_goal and top in ("image_encoder", "image_tokenizer", *FUSION_KEYS))
            )
        else:
            if top == "trunk":
                train = is_block or (is_xattn and obj.prompt_mode == "xattn")
            else:
                train = top in _used_top_keys(cfg, obj)
        return "train" if train else "freeze"

    return jax.tree_util.tree_map_with_path(lambda p, _: label(p), params)


# ------------------------------------------------------------------ curriculum + masks
def hindsight_curriculum(epoch: int, epochs: int, context: int) -> tuple[int, int]:
    """(k_actions, k_obs) for epoch e of E (docs/design.md, Hindsight curriculum)."""
    k = max(1, (context * (epoch + 1)) // max(epochs, 1))
    return min(k, context), min(context // 2, k)


def draw_hindsight_masks(rng, step_mask, k_act, k_obs):
    """Per sample: k_act random real steps get their action masked; the first k_obs of those
    drawn steps also get their observation masked (obs masking aimed at the drawn step)."""
    u = jax.random.uniform(rng, step_mask.shape) + jnp.where(step_mask, 0.0, 2.0)  # padding last
    rank = jnp.argsort(jnp.argsort(u, axis=-1), axis=-1)
    act = (rank < k_act) & step_mask
    obs = (rank < jnp.minimum(k_obs, k_act)) & step_mask
    return act, obs


# ------------------------------------------------------------------ losses
def first_argmax(x):
    """`jnp.argmax(x, -1)` for arrays without NaN (the first index of the maximum), as a max and a
    min reduction: XLA's CPU backend runs argmax's (value, index) reduction several times slower."""
    idx = jax.lax.broadcasted_iota(jnp.int32, x.shape, x.ndim - 1)
    return jnp.min(jnp.where(x == x.max(-1, keepdims=True), idx, x.shape[-1]), axis=-1)


def action_ce(logits, target_tokens, weight):
    """Mean over the 5 dims, then a weighted mean over steps. logits [...,5,256]."""
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, target_tokens).mean(-1)
    acc = (first_argmax(logits) == target_tokens).all(-1).astype(jnp.float32)
    w = weight.astype(jnp.float32)
    denom = jnp.maximum(w.sum(), 1.0)
    return (ce * w).sum() / denom, (acc * w).sum() / denom


def prompt_inputs(model: DualMind, params, batch):
    """The projected prompt sequence [B, P, D] and its mask for a batch.

    Text prompts arrive as frozen features (`prompt_features` [B, L, text_prompt_dim] with
    `prompt_mask` [B, L], looked up on the host from the cached text encoder) and go through
    `prompt_proj`. Goal images go through `goal_proj`, either as host-computed CLIP features
    (`prompt_image_features` [B, P, image_prompt_dim]) or, without CLIP, as uint8
    `prompt_image` [B, S, S, 3] encoded here by the model's own image encoder as frozen
    features (stop-gradient); `prompt_image_mask` [B] marks the samples that have one. A
    batch may hold both (domain mixing): the projected sequences are concatenated, each
    masked where the sample has none.
    """
    cfg = model.cfg
    apply = lambda method, *a: model.apply({"params": params}, *a, method=method)
    toks, masks = [], []
    if "prompt_features" in batch:
        toks.append(apply(DualMind.project_prompt, batch["prompt_features"].astype(jnp.float32)))
        masks.append(batch["prompt_mask"].astype(bool))
    img = None
    if "prompt_image_features" in batch:
        img = jax.lax.stop_gradient(batch["prompt_image_features"].astype(jnp.float32))
    elif "prompt_image" in batch and cfg.uses_images:
        if cfg.image_prompt_dim != cfg.encoder.width:
            raise ValueError(
                f"goal images would be encoded by the model's own image encoder (width {cfg.encoder.width}), but "
                f"the model's image_prompt_dim is {cfg.image_prompt_dim}: it was built for CLIP goal-image "
                f"features; pass prompt_image_features (--clip-weights) instead of prompt_image"
            )
        img = apply(DualMind.image_features, batch["prompt_image"])
        img = jax.lax.stop_gradient(img.astype(jnp.float32))
    if img is not None:
        has = batch.get("prompt_image_mask", jnp.ones(img.shape[0], bool))
        toks.append(apply(DualMind.project_goal, img))
        masks.append(jnp.broadcast_to(has.astype(bool)[:, None], img.shape[:2]))
    if not toks:
        raise ValueError(
            "this objective is prompt-conditioned but the batch has no prompt "
            "(prompt_features/prompt_mask, prompt_image_features or prompt_image)"
        )
    tokens = jnp.concatenate(toks, axis=1)
    mask = jnp.concatenate(masks, axis=1)
    # A sample with no valid prompt token would give an empty softmax: keep token 0 as a key.
    mask = mask.at[:, 0].set(mask[:, 0] | ~mask.any(-1))
    return tokens, mask


# How many slices of the batch the trunk runs on, side by side (`batch_slices`), by JAX backend:
# on a CPU, XLA runs one op on one core and independent ops on the cores at once, so two
# slices keep two cores busy (docs/performance.md, `cpu` preset); a GPU runs each op on the
# whole card, where slices would only halve the matmuls.
TRUNK_SLICES = {"cpu": 2}


def batch_slices(run, batch: int, slices: int | None = None):
    """`run(slice, rows)` over `slices` equal slices of a batch of `batch` rows, concatenated
    (one call with rows None where the batch does not split evenly). Each sample's trunk output
    depends on its own row only, and each slice draws its rows of the whole batch's dropout
    masks, so the result is the whole batch's. The slices are independent programs that XLA's
    CPU runtime runs on different cores at once, where one op of the whole batch runs on one."""
    slices = TRUNK_SLICES.get(jax.default_backend(), 1) if slices is None else slices
    if slices < 2 or batch % slices or batch < 2 * slices:
        return run(slice(None), None)
    n = batch // slices
    return jnp.concatenate([run(slice(i * n, (i + 1) * n), (i * n, batch)) for i in range(slices)])


def goal_condition(model: DualMind, params, batch):
    """What a goal-fused image encoder (ModelConfig.goal_fusion early / film) reads of each
    sample's goal image, from the batch's uint8 `goal_image` [B, S, S, 3]; None for the
    paper's cross-attention alone, or where the batch has no goal (Phase I, which takes no prompt)."""
    if not model.cfg.fuses_goal or "goal_image" not in batch:
        return None
    return model.apply({"params": params}, batch["goal_image"], method=DualMind.goal_condition)


def loss_fn(
    params, batch, rng, *, model: DualMind, obj: Objective, target_obs=None, k_act=1, k_obs=1, train: bool = True
):
    """Returns (loss, metrics). `batch`: frames/image [B,T,S,S,3] uint8 (absent for
    state-only) or, with a frozen image encoder, its cached output image_tokens
    [B,T,num_image_tokens,D] instead; state [B,T,44], action [B,T,5], timestep [B,T],
    step_mask [B,T], and the prompt inputs of `prompt_inputs`; with ModelConfig.goal_fusion
    early / film also goal_image uint8 [B,S,S,3], read by the image encoder beside every frame.
    `target_obs`: the EMA observation encoders."""
    apply = lambda method, *a, rngs=None, **kw: model.apply({"params": params}, *a, method=method, rngs=rngs, **kw)
    frames = batch.get("image")
    state, action, timestep = batch["state"], batch["action"], batch["timestep"]
    step_mask = batch["step_mask"].astype(bool)
    rng_drop, rng_mask = jax.random.split(rng)
    det = not train

    cached = batch.get("image_tokens")  # the frozen encoder's output, read from the feature cache
    if cached is not None and obj.needs_target:
        raise ValueError(
            "cached image tokens (image_tokens) cannot feed the forward-dynamics target: its EMA encoder "
            "trains, so it needs the frames (image)"
        )
    goal_cond = goal_condition(model, params, batch)
    if goal_cond is None and model.cfg.fuses_goal and obj.uses_prompt:
        raise ValueError(
            f"goal_fusion {model.cfg.goal_fusion} reads each sample's goal image beside its frames: the batch "
            f"needs goal_image (dm_jax.batches.prepare_batch adds it from prompt_image)"
        )
    obs = apply(DualMind.encode_obs, frames, state, cached, goal_cond)
    act = apply(DualMind.embed_actions, action)
    act_tokens = tokenize.encode_action(action)
    prompt, prompt_mask = prompt_inputs(model, params, batch) if obj.uses_prompt else (None, None)
    trunk_slice = lambda sl, rows, tokens, kind, drop_rng: model.apply(
        {"params": params},
        tokens[sl],
        kind,
        step_mask[sl],
        None if prompt is None else prompt[sl],
        None if prompt_mask is None else prompt_mask[sl],
        obj.prompt_mode,
        det,
        rows,
        method=DualMind.run_trunk,
        rngs={"dropout": drop_rng} if train else None,
    )
    trunk = lambda tokens, kind, drop_rng: batch_slices(
        lambda sl, rows: trunk_slice(sl, rows, tokens, kind, drop_rng), tokens.shape[0]
    )
    drop_rngs = jax.random.split(rng_drop, 3)

    terms, metrics = {}, {}
    aux = 0.0  # added beside the mean of the terms: the privileged-state regression
    pair_valid = step_mask[:, :-1] & step_mask[:, 1:]
    tokens = apply(DualMind.sequence, obs, act, timestep)  # shared by the causal and inverse passes
    need_causal = any(l in obj.losses for l in ("forward", "inverse", "bc"))
    if need_causal:
        h = trunk(tokens, "main", drop_rngs[0])
    if "bc" in obj.losses:
        # `score_mask` [B,T] (evaluation only, eval.prompt_use): the steps the BC loss and accuracy
        # average over, a subset of step_mask; the trunk still attends to every valid step.
        scored = batch.get("score_mask", step_mask).astype(bool) & step_mask
        terms["bc"], metrics["bc_acc"] = action_ce(apply(DualMind.bc_logits, h), act_tokens, scored)
        n_priv = model.cfg.privileged_state
        if n_priv:  # the hidden entries as a regression target (ModelConfig.privileged_state)
            err = (apply(DualMind.privileged_prediction, h) - state[..., :n_priv].astype(jnp.float32)) ** 2
            w = scored.astype(jnp.float32)
            metrics["loss_privileged"] = (err.mean(-1) * w).sum() / jnp.maximum(w.sum(), 1.0)
            aux = model.cfg.privileged_weight * metrics["loss_privileged"]
    if "forward" in obj.losses:
        if target_obs is None:
            raise ValueError("the forward-dynamics loss needs the EMA target encoder (target_obs)")
        # the targets are the next steps' embeddings: step 0's frame is never a target, so
        # the EMA encoder sees steps 1..T-1 only (a sixth less encoder work than all T)
        tgt = model.apply(
            {"params": {**params, **target_obs}},
            None if frames is None else frames[:, 1:],
            state[:, 1:],
            None,
            None if goal_cond is None else jax.lax.stop_gradient(goal_cond),
            method=DualMind.encode_obs,
        )
        tgt = jax.lax.stop_gradient(tgt.astype(jnp.float32))
        pred = apply(DualMind.forward_prediction, h)[:, :-1]
        mse = ((pred - tgt) ** 2).mean((-1, -2))
        terms["forward"] = (mse * pair_valid).sum() / jnp.maximum(pair_valid.sum(), 1)
    if "inverse" in obj.losses:
        h_inv = trunk(tokens, "inverse", drop_rngs[1])
        logits = apply(DualMind.inverse_logits, h, h_inv)
        terms["inverse"], metrics["inverse_acc"] = action_ce(logits, act_tokens[:, :-1], pair_valid)
    if "hindsight" in obj.losses:
        act_m, obs_m = draw_hindsight_masks(rng_mask, step_mask, k_act, k_obs)
        mask_vec = params["mask_embed"].astype(obs.dtype)
        obs_h = jnp.where(obs_m[..., None, None], mask_vec, obs)
        act_h = jnp.where(act_m[..., None], mask_vec, act)
        h_bi = trunk(apply(DualMind.sequence, obs_h, act_h, timestep), "bidirectional", drop_rngs[2])
        logits = apply(DualMind.hindsight_logits, h_bi)
        terms["hindsight"], metrics["hindsight_acc"] = action_ce(logits, act_tokens, act_m)

    loss = sum(terms.values()) / len(terms) + aux
    metrics.update({f"loss_{k}": v for k, v in terms.items()})
    metrics["loss"] = loss
    return loss, metrics


def make_loss(model: DualMind, obj: Objective) -> Callable:
    """Binds the static parts: (params, batch, rng, target_obs, k_act, k_obs) -> (loss, metrics)."""

    def fn(params, batch, rng, target_obs=None, k_act=1, k_obs=1, train=True):
        return loss_fn(
            params, batch, rng, model=model, obj=obj, target_obs=target_obs, k_act=k_act, k_obs=k_obs, train=train
        )

    return fn


def obs_encoder_params(params):
    """The subtree the EMA target tracks."""
    return {k: params[k] for k in OBS_ENCODER_KEYS if k in params}


def init_target(params):
    """A fresh EMA target: a copy (not an alias) of the observation encoders."""
    return jax.tree_util.tree_map(jnp.array, obs_encoder_params(params))


def ema_update(target, online, tau: float):
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, obs_encoder_params(online))
