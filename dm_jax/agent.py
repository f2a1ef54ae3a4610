"""A trained policy and everything acting needs, in one object (after Octo's `OctoModel`).

    agent = Agent.load("runs/p2")              # config, params, objective and the checkpoint's record
    context = agent.init_context(num_envs)
    prompt = agent.prompt_for_texts(texts)     # or agent.prompt_for_goal_images(goal_images)
    actions, context = agent.act(context, dict(image=..., state=..., timestep=...), prompt, rng)
    actions, context, attention = agent.act_with_attention(context, inputs, prompt, rng)  # eval.attention

Every evaluator acts through an Agent. The prompt encoder the checkpoint records is rebuilt
and verified on first use, and only the side that is used (a Meta-World evaluation never
needs the CLIP image tower, a maze evaluation never the text encoder). `act` is the pure
`dm_jax.policy.act` with the parameters passed in, jitted once per domain and decoding;
called inside a jitted rollout it traces into it. A Phase I checkpoint loads (its
parameters start Phase II) but refuses to act: its BC head was never trained.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import jax.numpy as jnp
import numpy as np

from dm_jax import checkpoint as ckpt_lib
from dm_jax import policy
from dm_jax.checkpoint import CheckpointError
from dm_jax.config import ModelConfig
from dm_jax.image_ops import resize_jnp
from dm_jax.model import DualMind
from dm_jax.objectives import Objective
from dm_jax.prompts import PromptEncoder, encoder_for_checkpoint

PROMPT_KINDS = ("text", "image")
# The evaluator of each domain's checkpoints (named when a checkpoint of another domain is refused)
EVALUATORS = {"metaworld": "python -m eval.metaworld", "maze": "python -m eval.habitat"}


class DomainUnknownWarning(UserWarning):
    """A checkpoint records no domain and none can be inferred: it is evaluated unchecked."""


def checkpoint_domains(meta: dict, task_domains: dict | None = None) -> tuple[str, ...] | None:
    """The domains of a checkpoint's training data: its record (`domains`), else, for a
    checkpoint written before the record, the domains of the datasets its run names (where
    each is still at that path), else those of its task names by `task_domains` (domain ->
    its task names: envs.task_domains(), Meta-World's tasks and the maze's scenes); None when
    none of these tells."""
    if meta.get("domains"):
        return tuple(meta["domains"])
    from dm_jax.data.episodes import dataset_domain

    found = [dataset_domain(path) for path in (meta.get("train_config") or {}).get("data") or ()]
    if found and None not in found:
        return tuple(sorted(set(found)))
    names = task_domains or {}
    tasks = meta.get("tasks") or []
    of_task = [next((d for d, known in names.items() if t in known), None) for t in tasks]
    if not tasks or None in of_task:
        return None
    return tuple(sorted(set(of_task)))


class Agent:
    """A DualMind policy: `cfg`, `params`, `objective` and `meta` (the checkpoint's JSON record).

    Built directly (an untrained model, a test) it records its config and objective, and
    `encoder`, if given, as its prompt encoder for texts and goal images alike."""

    def __init__(
        self,
        cfg: ModelConfig,
        params,
        objective: Objective,
        meta: dict | None = None,
        *,
        encoder: PromptEncoder | None = None,
        dtype=jnp.float32,
        path: str | None = None,
    ):
        self.cfg, self.params, self.objective = cfg, params, objective
        self.meta = dict(meta) if meta else {"model_config": cfg.to_dict(), "objective": dataclasses.asdict(objective)}
        if encoder is not None:
            self.meta.setdefault("prompt_encoder", encoder.identity)
        self.model = DualMind(cfg, dtype)
        self.path = path
        self._encoder = encoder
        self._encoder_options: dict = {}
        self._encoders: dict[str, PromptEncoder] = {}
        self._programs: dict[tuple[str, bool, bool], object] = {}

    @classmethod
    def load(
        cls,
        path: str,
        *,
        prompt_encoder: str | None = None,
        clip_weights: str | None = None,
        prompt_cache: str | None = None,
        dtype=jnp.float32,
    ) -> Agent:
        """The latest step under a workdir (or the given step folder). `prompt_encoder`: the text
        encoder you expect (checked against the record); `clip_weights`: where the recorded
        CLIP file lies now (its SHA-256 must match); `prompt_cache`: a feature cache folder."""
        cfg, params, meta = ckpt_lib.load_params(path)
        agent = cls(cfg, params, ckpt_lib.objective_from_meta(meta, path=path), meta, dtype=dtype, path=path)
        agent._encoder_options = dict(prompt_encoder=prompt_encoder, clip_weights=clip_weights, cache_dir=prompt_cache)
        return agent

    def save(self, path: str) -> None:
        """Params and metadata as `<path>/checkpoints/<step>/`, readable by `Agent.load` and by
        `--init-from` (training's own checkpoints also hold the optimiser state for --resume)."""
        mgr = ckpt_lib.manager(path)
        if mgr.latest_step() is not None:
            raise CheckpointError(
                f"{os.path.abspath(path)} already holds a checkpoint (step {mgr.latest_step()}): "
                f"save the agent to a new directory"
            )
        ckpt_lib.save(mgr, int(self.meta.get("step", 0)), self.params, None, self.meta)

    # ---------------------------------------------------------------- what it is
    @property
    def where(self) -> str:
        return f"checkpoint {self.path}" if self.path else "the agent"

    @property
    def uses_images(self) -> bool:
        return self.cfg.uses_images

    @property
    def uses_prompt(self) -> bool:
        return self.objective.uses_prompt

    @property
    def can_act(self) -> bool:
        """False for Phase I: its objective never trains the head that `act` decodes."""
        head_loss = "bc" if self.objective.policy_head == "bc" else "hindsight"
        return head_loss in self.objective.losses

    def require_policy(self) -> None:
        """Raises CheckpointError unless the agent can act (the act paths call it)."""
        if not self.can_act:
            raise CheckpointError(
                f"{self.where} is a Phase I checkpoint (objective {self.objective.variant}, phase "
                f"{self.objective.phase}, losses {', '.join(self.objective.losses)}): its BC head was never trained, "
                f"so it cannot act; make a policy from it with python -m train.phase2 --init-from "
                f"{self.path or 'PATH'} ..."
            )

    @property
    def domains(self) -> tuple[str, ...] | None:
        """The domains its training data came from (`checkpoint_domains`), None if unknown."""
        return checkpoint_domains(self.meta)

    def require_domain(self, domain: str, task_domains: dict | None = None) -> None:
        """Raises CheckpointError, naming its domain and that domain's evaluator, unless the
        agent was trained on `domain`'s data (`task_domains`: see checkpoint_domains); an agent
        whose domain is unknown passes with a DomainUnknownWarning."""
        domains = checkpoint_domains(self.meta, task_domains)
        if domains is None:
            warnings.warn(
                f"{self.where} records no domain and none can be inferred (no task names, datasets gone): "
                f"evaluating it as a {domain} policy unchecked",
                DomainUnknownWarning,
                stacklevel=2,
            )
        elif domain not in domains:
            use = " or ".join(EVALUATORS.get(d, d) for d in domains)
            raise CheckpointError(
                f"{self.where} was trained on {', '.join(domains)} data, not {domain}: evaluate it with {use}"
            )

    def prompt_encoder(self, kind: str) -> PromptEncoder | None:
        """The frozen encoder of `kind` ("text" or "image") prompts, built and checked against the
        record on first use; None when the objective takes no prompt."""
        if kind not in PROMPT_KINDS:
            raise ValueError(f"unknown prompt kind {kind!r}; valid: {', '.join(PROMPT_KINDS)}")
        if not self.uses_prompt:
            return None
        if self._encoder is not None:
            return self._encoder
        if kind not in self._encoders:
            self._encoders[kind] = encoder_for_checkpoint(
                self.meta, parts=(kind,), where=self.where, **self._encoder_options
            )
        return self._encoders[kind]

    # ---------------------------------------------------------------- acting
    def init_context(self, num_envs: int) -> policy.Context:
        """An empty context for `num_envs` envs (`policy.reset_context` clears finished ones)."""
        self.require_policy()
        return policy.init_context(self.model, num_envs)

    def prompt_for_texts(self, texts) -> policy.Prompt | None:
        """One prompt per text (task descriptions), encoded by the recorded text encoder; each
        distinct text is encoded once. None when the objective takes no prompt."""
        self.require_policy()
        encoder = self.prompt_encoder("text")
        if encoder is None:
            return None
        texts = list(texts)
        distinct = list(dict.fromkeys(texts))
        feats, mask = encoder.encode_texts(distinct)
        row = np.asarray([distinct.index(t) for t in texts], int)
        return policy.make_prompt(
            self.model, self.params, {"prompt_features": jnp.asarray(feats[row]), "prompt_mask": jnp.asarray(mask[row])}
        )

    def prompt_for_goal_images(self, images) -> policy.Prompt | None:
        """Goal images uint8 [N, H, W, 3] -> their prompt, pure (usable inside a jitted
        rollout). With recorded CLIP weights CLIP's image tower encodes each goal image at the
        model's frame size (what the training loader gave it); without, the model's own frozen
        image encoder does (with a warning, once). A goal-fused model (ModelConfig.goal_fusion
        early / film) also conditions its image encoder on them. None when the objective takes
        no prompt."""
        self.require_policy()
        encoder = self.prompt_encoder("image")
        if encoder is None:
            return None
        clip = encoder.image_graph_fn()
        if clip is not None:
            feats, _ = clip(resize_jnp(images, self.cfg.encoder.image_size))
            batch = {"prompt_image_features": feats}
            if self.cfg.fuses_goal:  # the goal images themselves condition the image encoder too
                batch["goal_image"] = images
            return policy.make_prompt(self.model, self.params, batch)
        encoder.note_goal_images()
        return policy.make_prompt(self.model, self.params, {"prompt_image": images})

    def act(
        self,
        context: policy.Context,
        inputs: dict,
        prompt: policy.Prompt | None,
        rng,
        *,
        domain: str = "metaworld",
        greedy: bool = True,
    ):
        """One step for N envs: inputs dict(image uint8 [N,H,W,3] (image models), state [N, <=44],
        timestep int [N]) -> (env actions, new context). Meta-World's actions are float32 [N, 4],
        the maze's int32 [N]. `greedy`: argmax decoding, else sampled with `rng`: one key for
        the batch, or N keys (one per env), each env's action then drawn from its own key."""
        env_action, _, context = self._program(domain, greedy, False)(self.params, context, inputs, prompt, rng)
        return env_action, context

    def act_with_attention(
        self,
        context: policy.Context,
        inputs: dict,
        prompt: policy.Prompt | None,
        rng,
        *,
        domain: str = "metaworld",
        greedy: bool = True,
    ):
        """`act`, and the step's attention weights: (env actions, new context, attention), the
        attention as `dm_jax.policy.attention_of` describes (TokenLearner maps, cross-attention
        on the prompt tokens). The actions and context are `act`'s."""
        env_action, _, context, attention = self._program(domain, greedy, True)(
            self.params, context, inputs, prompt, rng
        )
        return env_action, context, attention

    def _program(self, domain: str, greedy: bool, attention: bool):
        self.require_policy()
        key = (domain, greedy, attention)
        if key not in self._programs:
            self._programs[key] = policy.make_act(self.model, self.objective, domain, greedy, attention)
        return self._programs[key]
