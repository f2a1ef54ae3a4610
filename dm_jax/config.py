"""Model presets `paper`, `small`, `compact`, `cpu` and `tiny` as frozen dataclasses (docs/design.md, Model).

A config is plain data: hashable, so it can be a static argument of a jitted function,
and serialisable to JSON, so a checkpoint records exactly what it was trained with.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Literal

Tokenization = Literal["multi", "single", "state_only"]
PromptMode = Literal["xattn", "prefix", "none"]
GoalFusion = Literal["xattn", "early", "film"]
GOAL_FUSIONS = ("xattn", "early", "film")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """ViT image encoder (docs/design.md, Image encoder). `paper` is ViT-B/16 on 224x224."""

    image_size: int = 224
    patch_size: int = 16
    width: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: int = 4
    layernorm_eps: float = 1e-6
    # The MLP's GELU: "exact" (erf, as MultiMAE/timm ViT-B) or "tanh" (the approximation,
    # which XLA can fuse into cuBLAS's GEMM epilogue on GPUs; a speed option, differing from
    # exact by < 1e-3 per activation)
    gelu: str = "exact"

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The Enc-Dec Control Transformer (docs/design.md, Model)."""

    encoder: EncoderConfig = EncoderConfig()
    # "multi": TokenLearner -> `image_tokens` tokens per frame (the paper);
    # "single": the `/single` ablation (mean-pool -> LN -> Linear -> one token);
    # "state_only": no image tokens at all (state + action per step; not in the paper).
    tokenization: Tokenization = "multi"
    image_tokens: int = 8
    tokenlearner_groups: int = 4
    d_model: int = 512
    layers: int = 8
    heads: int = 8
    mlp_ratio: int = 4
    dropout: float = 0.1
    context: int = 6
    max_timestep: int = 1000
    state_dim: int = 44
    action_dims: int = 5
    action_bins: int = 256
    # Widths of the frozen prompt features (docs/design.md, Prompts): text features go through `prompt_proj`
    # (all-MiniLM-L6-v2 384, CLIP text 512, hashed-words any), goal-image features through
    # `goal_proj` (CLIP image patches 768, or the model's own image encoder: encoder.width).
    # Training sets both from the chosen prompt encoder (dm_jax/prompts).
    text_prompt_dim: int = 384
    image_prompt_dim: int = 768
    # Privileged state: the first `privileged_state` entries of the state vector are hidden
    # from the model (zeroed wherever it reads a state) and, in every phase with the BC loss,
    # predicted from each step's state token by a regression head, `privileged_weight` times
    # its mean squared error added to the loss. Training may thus use a reading the policy
    # never sees, e.g. the maze's goal distance and bearing (`MazeConfig(pointgoal=True)`) as a
    # target that makes the trunk locate the goal from the goal image and the views.
    privileged_state: int = 0
    privileged_weight: float = 1.0
    # Where a goal image enters (docs/design.md, Goal fusion). "xattn": only as the frozen
    # encoder's features through the cross-attention (the paper). "early": also into the image
    # encoder, its channels concatenated with the view's in the patch embedding; "film": also
    # into the image encoder, each block's output modulated by a FiLM of the goal image's
    # embedding. Both make every frame's features goal-conditioned: Phase II then trains the
    # image encoder too, and the frozen-feature cache cannot be used.
    goal_fusion: GoalFusion = "xattn"

    def __post_init__(self):
        if self.tokenization not in ("multi", "single", "state_only"):
            raise ValueError(f"tokenization must be one of multi, single, state_only; got {self.tokenization!r}")
        if self.d_model % self.heads:
            raise ValueError(f"d_model={self.d_model} is not divisible by heads={self.heads}")
        if self.encoder.width % self.encoder.heads:
            raise ValueError(
                f"encoder.width={self.encoder.width} is not divisible by encoder.heads={self.encoder.heads}"
            )
        if self.encoder.image_size % self.encoder.patch_size:
            raise ValueError("encoder.image_size must be a multiple of encoder.patch_size")
        if self.encoder.gelu not in ("exact", "tanh"):
            raise ValueError(f"encoder.gelu must be exact or tanh; got {self.encoder.gelu!r}")
        if self.encoder.width % self.tokenlearner_groups:
            raise ValueError("encoder.width must be divisible by tokenlearner_groups")
        if self.text_prompt_dim < 1 or self.image_prompt_dim < 1:
            raise ValueError("text_prompt_dim and image_prompt_dim must be positive")
        if self.goal_fusion not in GOAL_FUSIONS:
            raise ValueError(f"goal_fusion must be one of {', '.join(GOAL_FUSIONS)}; got {self.goal_fusion!r}")
        if self.goal_fusion != "xattn" and not self.uses_images:
            raise ValueError(
                f"goal_fusion {self.goal_fusion} fuses the goal image into the image encoder: it needs image tokens"
            )
        if not 0 <= self.privileged_state <= self.state_dim:
            raise ValueError(f"privileged_state must be in 0..state_dim={self.state_dim}; got {self.privileged_state}")

    @property
    def uses_images(self) -> bool:
        return self.tokenization != "state_only"

    @property
    def fuses_goal(self) -> bool:
        """The image encoder reads the goal image beside each frame (goal_fusion early or film)."""
        return self.goal_fusion != "xattn"

    @property
    def num_image_tokens(self) -> int:
        return {"multi": self.image_tokens, "single": 1, "state_only": 0}[self.tokenization]

    @property
    def obs_tokens(self) -> int:
        """Observation tokens per step: image tokens + one state token."""
        return self.num_image_tokens + 1

    @property
    def tokens_per_step(self) -> int:
        """Observation tokens + one action token (10 for the paper, 3 for /single)."""
        return self.obs_tokens + 1

    @property
    def seq_len(self) -> int:
        return self.context * self.tokens_per_step

    def replace(self, **changes: Any) -> ModelConfig:
        if "encoder" in changes and isinstance(changes["encoder"], dict):
            changes["encoder"] = dataclasses.replace(self.encoder, **changes["encoder"])
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        enc = EncoderConfig(**d.pop("encoder"))
        if "prompt_dim" in d:  # checkpoints written before text/image prompt widths were split
            legacy = d.pop("prompt_dim")
            d.setdefault("text_prompt_dim", legacy)
            d.setdefault("image_prompt_dim", legacy)
        return cls(encoder=enc, **d)


PRESETS: dict[str, ModelConfig] = {
    # ViT-B/16 + TokenLearner(8) + CT 8x8 heads, D=512 (paper A.1).
    "paper": ModelConfig(),
    # A ViT-S/16-like encoder and a 4-layer CT: a single GPU trains it in hours.
    "small": ModelConfig(
        encoder=EncoderConfig(image_size=224, patch_size=16, width=384, depth=6, heads=6),
        d_model=256,
        layers=4,
        heads=4,
        text_prompt_dim=384,
        image_prompt_dim=384,
    ),
    # 224x224 frames through a ViT-Ti/16-like encoder (width 192, 4 layers), 4 image tokens a
    # frame and a 4-layer CT of D = 128: 6.5M parameters (26 MB in float32), sized for ML45 with
    # images in minutes a phase on one GPU (experiments/metaworld_image.py).
    "compact": ModelConfig(
        encoder=EncoderConfig(image_size=224, patch_size=16, width=192, depth=4, heads=3),
        image_tokens=4,
        d_model=128,
        layers=4,
        heads=4,
        text_prompt_dim=384,
        image_prompt_dim=192,
    ),
    # State tokens only (no image encoder in use), D = 128, 4 causal layers: a 2-core CPU trains
    # it on ML45's 3.4M state steps (experiments/metaworld_state.py); chosen by measurement
    # (bench/train_step.py, docs/performance.md).
    "cpu": ModelConfig(
        encoder=EncoderConfig(image_size=64, patch_size=8, width=64, depth=2, heads=2),
        tokenization="state_only",
        image_tokens=4,
        d_model=128,
        layers=4,
        heads=4,
        text_prompt_dim=384,
        image_prompt_dim=64,
    ),
    # Small enough for CPU tests and the quick-start demo: 64x64 frames, 8x8 patches.
    "tiny": ModelConfig(
        encoder=EncoderConfig(image_size=64, patch_size=8, width=64, depth=2, heads=2),
        image_tokens=4,
        d_model=64,
        layers=2,
        heads=2,
        text_prompt_dim=384,
        image_prompt_dim=64,
    ),
}


def get_config(name: str, **overrides: Any) -> ModelConfig:
    """Returns preset `name`, with field overrides (e.g. tokenization="single")."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(sorted(PRESETS))}")
    cfg = PRESETS[name]
    return cfg.replace(**overrides) if overrides else cfg


def diff_configs(expected: ModelConfig, found: ModelConfig) -> list[str]:
    """Names of the fields (dotted for the encoder) where two configs differ."""
    a, b = expected.to_dict(), found.to_dict()
    out = []
    for k in a:
        if k == "encoder":
            out += [f"encoder.{ek}: {a[k][ek]!r} != {b[k].get(ek)!r}" for ek in a[k] if a[k][ek] != b[k].get(ek)]
        elif a[k] != b.get(k):
            out.append(f"{k}: {a[k]!r} != {b.get(k)!r}")
    return out
