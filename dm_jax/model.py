"""The Enc-Dec Control Transformer: one Flax module, called through its methods.

Data flow for a window of T steps (docs/design.md, Model):
  frames [B,T,S,S,3] --ViT--> [B*T, P+1, C] --TokenLearner--> image tokens [B,T,n,D]
  state  [B,T,44]    --Linear(no bias)-->                          state token [B,T,1,D]
  action [B,T,5]     --mu-law tokens -> 5 x Embed -> tanh -> concat -> Linear--> [B,T,D]
  tokens = [img_1..img_n, state, action] per step + timestep embedding -> [B, T*K, D]
  ControlTransformer (main / inverse / bidirectional mask; XAttn or prefix prompt) -> heads.

Every method is pure: `model.apply({"params": p}, ..., method=DualMind.<name>)`.
The parameter tree's top-level keys are fixed names (see OBS_ENCODER_KEYS etc.), which the
freeze sets, the EMA target and the checkpoint loader rely on.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dm_jax import masks as masks_lib
from dm_jax import tokenize
from dm_jax.config import ModelConfig
from dm_jax.tokenlearner import SingleTokenPool, TokenLearner
from dm_jax.transformer import ControlTransformer
from dm_jax.vit import PatchEmbed, ViTEncoder, normalize_frames

# The observation encoders: trained in Phase I, EMA-tracked for the forward-dynamics target.
OBS_ENCODER_KEYS = ("image_encoder", "image_tokenizer", "state_proj")
# Phase II adds these; they are not used by the Phase I objectives.
PROMPT_KEYS = ("prompt_proj", "goal_proj")
XATTN_PREFIX = "xattn_"
# The goal-fusion parameters (ModelConfig.goal_fusion early / film): unused before Phase II,
# so a Phase II run starts them fresh whatever its Phase I was.
FUSION_KEYS = ("goal_patch_embed", "goal_film")
HEAD_KEYS = ("bc_head", "inverse_head", "hindsight_head", "forward_head")


class ActionEmbed(nn.Module):
    """5-d action vector -> ONE token: per-dim Embed(256, D) -> tanh -> concat -> Linear."""

    d_model: int
    dims: int
    bins: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens):  # int32 [..., dims]
        embs = [
            jnp.tanh(nn.Embed(self.bins, self.d_model, dtype=self.dtype, name=f"embed_{i}")(tokens[..., i]))
            for i in range(self.dims)
        ]
        return nn.Dense(self.d_model, dtype=self.dtype, name="proj")(jnp.concatenate(embs, axis=-1))


class GoalFiLM(nn.Module):
    """A goal embedding [N, C] -> FiLM parameters [N, depth, 2, C] (gamma, beta for each
    encoder block), zero at initialisation: the encoder starts as it was, unconditioned."""

    depth: int
    width: int
    eps: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, emb):
        h = nn.LayerNorm(self.eps, dtype=self.dtype, name="norm")(emb)
        zeros = nn.initializers.zeros_init()
        out = nn.Dense(2 * self.depth * self.width, kernel_init=zeros, dtype=self.dtype, name="proj")(h)
        return out.reshape(emb.shape[0], self.depth, 2, self.width)


def hide_privileged(state, n: int):
    """`state` with its first `n` entries zeroed: what the model sees of a privileged state."""
    if not n:
        return state
    return jnp.concatenate([jnp.zeros_like(state[..., :n]), state[..., n:]], axis=-1)


class DualMind(nn.Module):
    cfg: ModelConfig
    dtype: Any = jnp.float32

    def setup(self):
        c = self.cfg
        if c.uses_images:
            self.image_encoder = ViTEncoder(c.encoder, self.dtype)
            if c.tokenization == "multi":
                self.image_tokenizer = TokenLearner(c.image_tokens, c.d_model, c.tokenlearner_groups, self.dtype)
            else:
                self.image_tokenizer = SingleTokenPool(c.d_model, self.dtype)
            if c.goal_fusion == "early":  # the goal's channels of a patch embedding over both images
                zeros = nn.initializers.zeros_init()
                self.goal_patch_embed = PatchEmbed(c.encoder.width, c.encoder.patch_size, self.dtype, kernel_init=zeros)
            elif c.goal_fusion == "film":
                self.goal_film = GoalFiLM(c.encoder.depth, c.encoder.width, c.encoder.layernorm_eps, self.dtype)
        self.state_proj = nn.Dense(c.d_model, use_bias=False, dtype=self.dtype)
        self.action_embed = ActionEmbed(c.d_model, c.action_dims, c.action_bins, self.dtype)
        self.timestep_embed = nn.Embed(
            c.max_timestep, c.d_model, embedding_init=nn.initializers.zeros, dtype=self.dtype
        )
        self.mask_embed = self.param("mask_embed", nn.initializers.normal(0.02), (c.d_model,))
        self.prompt_proj = nn.Dense(c.d_model, dtype=self.dtype)  # text features (text_prompt_dim)
        self.goal_proj = nn.Dense(c.d_model, dtype=self.dtype)  # goal-image features (image_prompt_dim)
        self.trunk = ControlTransformer(c.d_model, c.layers, c.heads, c.mlp_ratio, c.dropout, self.dtype)
        logits = c.action_dims * c.action_bins
        self.bc_head = nn.Dense(logits, dtype=self.dtype)
        self.inverse_head = nn.Dense(logits, dtype=self.dtype)
        self.hindsight_head = nn.Dense(logits, dtype=self.dtype)
        self.forward_head = nn.Dense(c.obs_tokens * c.d_model, dtype=self.dtype)
        if c.privileged_state:
            self.privileged_head = nn.Dense(c.privileged_state, dtype=self.dtype)

    # ---------------------------------------------------------------- encoders
    def goal_condition(self, goal_images):
        """uint8 goal images [B, S, S, 3] -> what the image encoder reads of each beside every
        frame of its sample (ModelConfig.goal_fusion): "early", the goal's share of the patch
        embedding [B, P, C]; "film", each block's FiLM [B, depth, 2, C] from the goal's
        embedding (the mean of its own ViT tokens, unconditioned)."""
        c = self.cfg
        if not c.fuses_goal:
            raise ValueError("goal_condition: the model's goal_fusion is xattn (the goal enters by the prompt only)")
        s = c.encoder.image_size
        if goal_images.shape[-3:] != (s, s, 3):
            raise ValueError(f"goal images must be [..., {s}, {s}, 3] (the encoder's input), got {goal_images.shape}")
        if c.goal_fusion == "early":
            return self.goal_patch_embed(normalize_frames(goal_images).astype(self.dtype))
        return self.goal_film(self.image_encoder(goal_images).mean(axis=-2))

    def _encode(self, frames, goal_cond=None):
        """frames [..., S, S, 3] -> the ViT's tokens [N, P+1, C], N the frames' count; each
        frame conditioned on its sample's goal where `goal_cond` [B, ...] (B the lead axis) is given."""
        flat = frames.reshape((-1,) + frames.shape[-3:])
        if goal_cond is None:
            return self.image_encoder(flat)
        lead, tail = frames.shape[:-3], goal_cond.shape[1:]
        cond = goal_cond.reshape(goal_cond.shape[:1] + (1,) * (len(lead) - 1) + tail)
        cond = jnp.broadcast_to(cond, lead + tail).reshape((-1,) + tail)
        fused = {"patch_add": cond} if self.cfg.goal_fusion == "early" else {"film": cond}
        return self.image_encoder(flat, **fused)

    def image_features(self, frames, goal_cond=None):
        """uint8 [..., S, S, 3] -> the ViT's tokens [..., P+1, C] (patches, then global);
        `goal_cond` (goal_condition's) conditions them on each sample's goal image."""
        lead = frames.shape[:-3]
        out = self._encode(frames, goal_cond)
        return out.reshape(lead + out.shape[-2:])

    def image_tokens(self, frames, goal_cond=None):
        """uint8 frames [..., S, S, 3] -> the image tokens [..., num_image_tokens, D] (ViT, then
        TokenLearner or the single-token pool): what the Phase II feature cache stores."""
        c = self.cfg
        lead = frames.shape[:-3]
        feats = self._encode(frames, goal_cond)
        return self.image_tokenizer(feats).reshape(lead + (c.num_image_tokens, c.d_model))

    def encode_obs(self, frames, state, image_tokens=None, goal_cond=None):
        """Observation tokens at input level (no time embedding): [B, T, obs_tokens, D].
        `image_tokens` [B, T, num_image_tokens, D], when given, replaces the image encoder's
        output for `frames` (precomputed by the frozen encoder: dm_jax/feature_cache.py).
        `goal_cond` [B, ...] (goal_condition's) conditions every frame on its sample's goal."""
        c = self.cfg
        state = hide_privileged(state, c.privileged_state)
        state_tok = self.state_proj(state.astype(self.dtype))[..., None, :]
        if not c.uses_images:
            return state_tok
        if image_tokens is not None and goal_cond is not None:
            raise ValueError("cached image tokens cannot be goal-conditioned (goal_fusion early / film reads frames)")
        img = self.image_tokens(frames, goal_cond) if image_tokens is None else image_tokens.astype(self.dtype)
        return jnp.concatenate([img, state_tok], axis=-2)

    def embed_actions(self, action):
        """[..., 5] float action vector -> [..., D] action token embedding."""
        return self.action_embed(tokenize.encode_action(action))

    def project_prompt(self, features):
        """Text prompt feature sequence [B, P, text_prompt_dim] -> [B, P, D]."""
        if features.shape[-1] != self.cfg.text_prompt_dim:
            raise ValueError(
                f"text prompt features have width {features.shape[-1]}, the model's text_prompt_dim is "
                f"{self.cfg.text_prompt_dim} (was the model trained with another prompt encoder?)"
            )
        return self.prompt_proj(features.astype(self.dtype))

    def project_goal(self, features):
        """Goal-image feature sequence [B, P, image_prompt_dim] -> [B, P, D]."""
        if features.shape[-1] != self.cfg.image_prompt_dim:
            raise ValueError(
                f"goal-image features have width {features.shape[-1]}, the model's image_prompt_dim "
                f"is {self.cfg.image_prompt_dim} (CLIP image features vs the model's own encoder?)"
            )
        return self.goal_proj(features.astype(self.dtype))

    # ---------------------------------------------------------------- sequence + trunk
    def sequence(self, obs_emb, act_emb, timestep):
        """[B,T,No,D] + [B,T,D] + [B,T] -> [B, T*K, D] with the per-step time embedding."""
        tokens = jnp.concatenate([obs_emb, act_emb[..., None, :].astype(obs_emb.dtype)], axis=-2)
        t = jnp.clip(timestep, 0, self.cfg.max_timestep - 1)
        tokens = tokens + self.timestep_embed(t)[..., None, :]
        b, steps, k, d = tokens.shape
        return tokens.reshape(b, steps * k, d)

    def run_trunk(
        self,
        tokens,
        mask_kind,
        step_mask,
        prompt=None,
        prompt_mask=None,
        prompt_mode="none",
        deterministic=True,
        rows=None,
    ):
        """Runs the Control Transformer over [B, T*K, D] tokens.

        `step_mask` [B, T] marks real (not left-padding) steps; padded keys are hidden, and every
        token keeps itself as a key so no softmax row is empty. `prompt` [B, P, D] (projected)
        with `prompt_mask` [B, P] enters through cross-attention ("xattn") or as a prefix.
        `rows` (start, total): these are rows start.. of a batch of `total` run in slices, each
        slice drawing its rows of the whole batch's dropout masks (dm_jax/dropout.py).
        """
        k = self.cfg.tokens_per_step
        b, length, _ = tokens.shape
        static = masks_lib.get_mask(mask_kind, length // k, k)
        key_valid = jnp.repeat(step_mask.astype(bool), k, axis=1)
        if prompt_mode == "prefix":
            p = prompt.shape[1]
            static = masks_lib.with_prefix(static, p)
            key_valid = jnp.concatenate([prompt_mask.astype(bool), key_valid], axis=1)
            tokens = jnp.concatenate([prompt.astype(tokens.dtype), tokens], axis=1)
        n = tokens.shape[1]
        mask = (jnp.asarray(static)[None] & key_valid[:, None, :]) | jnp.eye(n, dtype=bool)[None]
        mask = mask[:, None]  # heads axis
        if prompt_mode == "xattn":
            out = self.trunk(tokens, mask, prompt, prompt_mask.astype(bool), deterministic=deterministic, rows=rows)
        elif prompt_mode in ("none", "prefix"):
            out = self.trunk(tokens, mask, deterministic=deterministic, rows=rows)
        else:
            raise ValueError(f"unknown prompt_mode {prompt_mode!r}; valid: none, xattn, prefix")
        return out[:, n - length :]

    # ---------------------------------------------------------------- heads
    def _logits(self, head, h):
        c = self.cfg
        return head(h).astype(jnp.float32).reshape(h.shape[:-1] + (c.action_dims, c.action_bins))

    def bc_logits(self, h):
        """Behaviour cloning, read at each step's state token: [B,T*K,D] -> [B,T,5,256]."""
        k, state_idx = self.cfg.tokens_per_step, self.cfg.obs_tokens - 1
        return self._logits(self.bc_head, h.reshape(h.shape[0], -1, k, h.shape[-1])[:, :, state_idx])

    def privileged_prediction(self, h):
        """The hidden privileged state entries, read at each step's state token: -> [B,T,n]."""
        k, state_idx = self.cfg.tokens_per_step, self.cfg.obs_tokens - 1
        h_state = h.reshape(h.shape[0], -1, k, h.shape[-1])[:, :, state_idx]
        return self.privileged_head(h_state).astype(jnp.float32)

    def hindsight_logits(self, h):
        """Masked hindsight control, read at each action token: -> [B,T,5,256]."""
        k = self.cfg.tokens_per_step
        return self._logits(self.hindsight_head, h.reshape(h.shape[0], -1, k, h.shape[-1])[:, :, -1])

    def inverse_logits(self, h_causal, h_inverse):
        """a_t from [obs tokens of t (causal pass), obs tokens of t+1 (inverse pass)] -> [B,T-1,5,256]."""
        k, no = self.cfg.tokens_per_step, self.cfg.obs_tokens
        b, d = h_causal.shape[0], h_causal.shape[-1]
        obs_c = h_causal.reshape(b, -1, k, d)[:, :-1, :no].reshape(b, -1, no * d)
        obs_i = h_inverse.reshape(b, -1, k, d)[:, 1:, :no].reshape(b, -1, no * d)
        return self._logits(self.inverse_head, jnp.concatenate([obs_c, obs_i], axis=-1))

    def forward_prediction(self, h_causal):
        """Next step's obs embeddings from [obs tokens of t, action token of t]: [B,T,No,D]."""
        k, no = self.cfg.tokens_per_step, self.cfg.obs_tokens
        b, d = h_causal.shape[0], h_causal.shape[-1]
        pred = self.forward_head(h_causal.reshape(b, -1, k * d))
        return pred.astype(jnp.float32).reshape(b, -1, no, d)

    # ---------------------------------------------------------------- init
    def __call__(self, frames, state, action, timestep, step_mask, prompt_features, prompt_mask):
        """Touches every parameter once (used by `init_params`); returns BC logits."""
        goal_cond = self.goal_condition(frames[:, 0]) if self.cfg.fuses_goal else None
        obs = self.encode_obs(frames, state, goal_cond=goal_cond)
        if self.cfg.uses_images:
            self.image_features(frames[:, 0])
        tokens = self.sequence(obs, self.embed_actions(action), timestep)
        prompt = self.project_prompt(prompt_features)
        self.project_goal(jnp.zeros(prompt_features.shape[:2] + (self.cfg.image_prompt_dim,), self.dtype))
        h = self.run_trunk(tokens, "main", step_mask, prompt, prompt_mask, "xattn")
        _ = self.inverse_logits(h, h), self.hindsight_logits(h), self.forward_prediction(h)
        if self.cfg.privileged_state:
            self.privileged_prediction(h)
        return self.bc_logits(h)


def dummy_inputs(cfg: ModelConfig, batch: int = 1, prompt_len: int = 1):
    s = cfg.encoder.image_size
    t = cfg.context
    frames = jnp.zeros((batch, t, s, s, 3), jnp.uint8) if cfg.uses_images else jnp.zeros((batch, t, 0, 0, 3), jnp.uint8)
    return dict(
        frames=frames,
        state=jnp.zeros((batch, t, cfg.state_dim), jnp.float32),
        action=jnp.zeros((batch, t, cfg.action_dims), jnp.float32),
        timestep=jnp.zeros((batch, t), jnp.int32),
        step_mask=jnp.ones((batch, t), bool),
        prompt_features=jnp.zeros((batch, prompt_len, cfg.text_prompt_dim), jnp.float32),
        prompt_mask=jnp.ones((batch, prompt_len), bool),
    )


def init_params(cfg: ModelConfig, rng: jax.Array, dtype=jnp.float32):
    """The full parameter tree (every phase's parameters), float32."""
    model = DualMind(cfg, dtype)
    return model.init({"params": rng}, **dummy_inputs(cfg))["params"]


def param_count(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))
