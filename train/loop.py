"""The training loop shared by `train.phase1` and `train.phase2`.

The pure part is `make_update_fn`: (state, batch, k_act, k_obs) -> (state, metrics), jitted
with the state donated and replicated and the batch sharded over the "data" axis of a
`jax.sharding.Mesh` of all devices (big_vision style). Everything with side effects -- the
data iterator, checkpoints, TensorBoard, the progress bar -- lives in `run`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from cmdline.progress import progress_bar
from dm_jax import checkpoint as ckpt_lib
from dm_jax import feature_cache as fcache
from dm_jax.batches import prepare_batch
from dm_jax.config import ModelConfig, get_config
from dm_jax.lockfile import ExclusiveLock, LockHeld
from dm_jax.model import FUSION_KEYS, XATTN_PREFIX, DualMind, init_params, param_count
from dm_jax.objectives import (
    Objective,
    ema_update,
    get_objective,
    hindsight_curriculum,
    init_target,
    make_loss,
    trainable_labels,
)
from dm_jax.prompts import DEFAULT_TEXT_ENCODER, PromptEncoder, TextPromptTable, build_prompt_encoder
from dm_jax.weights import load_encoder_into


class NonFiniteLoss(RuntimeError):
    pass


class WriteFailed(RuntimeError):
    """A checkpoint or log could not be written (a full disk): the run stopped cleanly, and the
    message names what failed and what was kept."""


# The settings a `--resume` may change (docs/design.md, Training): how long the run goes, how
# often it logs and checkpoints, and how its data are read. Every other TrainConfig field must
# equal the checkpoint's, or the resumed run would not be the run the checkpoint belongs to.
# The feature cache's location is how the data are read too: its features are checked
# against the run's parameters and data wherever it lies.
RESUME_MAY_CHANGE = ("steps", "epochs", "log_every", "ckpt_every", "progress", "num_workers", "feature_cache")
# not settings of the run: where it lives, whether this invocation resumes, test hooks
_NOT_COMPARED = ("workdir", "resume", "stop_after", "deadline")


LOADERS = ("host", "device")
# The phase's lr and batch_size where a TrainConfig leaves them None: Phase I's small batches
# at a low rate, Phase II's larger ones.
PHASE_DEFAULTS = {1: dict(lr=5e-5, batch_size=16), 2: dict(lr=1e-4, batch_size=128)}


@dataclasses.dataclass
class TrainConfig:
    workdir: str
    data: tuple[str, ...]
    phase: int = 1
    variant: str = "dualmind"
    preset: str = "tiny"
    model_overrides: dict = dataclasses.field(default_factory=dict)
    data_weights: tuple[float, ...] | None = None
    steps: int | None = None
    epochs: float | None = None
    batch_size: int | None = None  # None: the phase's (PHASE_DEFAULTS)
    lr: float | None = None  # None: the phase's (PHASE_DEFAULTS)
    weight_decay: float = 0.1
    b1: float = 0.9
    b2: float = 0.95
    warmup_steps: int = 0
    schedule: str = "constant"  # constant | cosine
    clip_norm: float | None = None
    bf16: bool = False
    seed: int = 0
    ckpt_every: int = 500
    log_every: int = 10
    num_workers: int = 0
    # where batches are built: "host" (the Grain loader, dm_jax/data/loader.py) or "device"
    # (the whole dataset in accelerator memory, windows gathered by a jitted function:
    # dm_jax/data/device_loader.py; one dataset, one device)
    loader: str = "host"
    augment: bool = True
    # also the windows that end past an episode's last step, so that every step is scored in
    # `context` windows (dm_jax/data/loader.py); off: each step ends one window
    tail_windows: bool = False
    ema_tau: float = 0.005
    init_from: str | None = None
    init_encoder: str | None = None  # MultiMAE / timm ViT weights for the image encoder
    train_blocks: bool | None = None  # DualMind Phase II: None or True trains the causal blocks too
    # Frozen prompt encoder (dm_jax/prompts, docs/prompts.md): text encoder minilm | clip |
    # hashed-words; CLIP weights (a file the user has) also encode goal images, else the
    # model's own Phase I encoder does. Features are cached under `prompt_cache` (default
    # <first dataset>/prompt_cache).
    prompt_encoder: str = DEFAULT_TEXT_ENCODER
    clip_weights: str | None = None
    clip_act: str = "quick_gelu"
    prompt_pooled: bool = False
    prompt_cache: str | None = None
    # Phase II on cached frozen features (dm_jax/feature_cache.py, docs/design.md, Feature
    # cache): where the objective freezes the image encoder and tokenizer and the data have
    # frames, their output is computed once per dataset into `feature_cache` (default
    # <workdir>/feature_cache) and read instead of the frames; the frames are then not
    # augmented. use_feature_cache=False trains on (augmented) frames through the encoder.
    use_feature_cache: bool = True
    feature_cache: str | None = None
    resume: bool = False
    progress: bool = True
    # Stop after this many steps of THIS invocation (tests use it to emulate a killed run).
    stop_after: int | None = None
    # Stop at the first logged step at or past this time (time.time()), with a checkpoint there:
    # a run cut into parts of limited length, each resumed from the last one's checkpoint.
    deadline: float | None = None
    # The hindsight curriculum over equal parts of the run instead of over data epochs (None):
    # a run of less than one epoch would otherwise mask every step of the window from its
    # first step on (docs/design.md, Hindsight curriculum).
    curriculum_stages: int | None = None

    def __post_init__(self):
        """Numeric settings out of range are refused here, naming the field, not deep in a run;
        an lr or batch_size left None becomes the phase's."""
        if self.phase not in PHASE_DEFAULTS:
            raise ValueError(f"phase must be one of {', '.join(map(str, PHASE_DEFAULTS))}, got {self.phase!r}")
        for name, value in PHASE_DEFAULTS[self.phase].items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        at_least = dict(batch_size=1, warmup_steps=0, seed=0, ckpt_every=1, log_every=1, num_workers=0, phase=1)
        for name, low in at_least.items():
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        for name in ("steps", "stop_after", "curriculum_stages"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (int, np.integer)) or value < 1):
                raise ValueError(f"{name} must be >= 1 or None, got {value!r}")
        positive = dict(lr=self.lr, epochs=self.epochs, clip_norm=self.clip_norm)
        for name, value in positive.items():
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, got {self.weight_decay!r}")
        for name in ("b1", "b2"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)!r}")
        if not 0 < self.ema_tau <= 1:
            raise ValueError(f"ema_tau must be in (0, 1], got {self.ema_tau!r}")
        if self.loader not in LOADERS:
            raise ValueError(f"loader must be one of {', '.join(LOADERS)}, got {self.loader!r}")
        if self.data_weights is not None and not all(math.isfinite(w) and w > 0 for w in self.data_weights):
            raise ValueError(f"data_weights must be finite numbers > 0, got {list(self.data_weights)}")


def check_resume_config(tcfg: TrainConfig, saved: dict | None, where: str) -> None:
    """Refuses a resume whose settings differ from those the checkpoint was trained with, naming
    every differing field; only RESUME_MAY_CHANGE may differ. A field the checkpoint does not
    record (written before the field existed) must have its default."""
    if saved is None:
        return
    now = json.loads(json.dumps(dataclasses.asdict(tcfg)))
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    diffs = []
    for key, value in now.items():
        if key in RESUME_MAY_CHANGE or key in _NOT_COMPARED:
            continue
        if key in saved:
            before = saved[key]
        elif key in defaults:
            before = json.loads(json.dumps(defaults[key]))
        else:
            continue
        if value != before:
            diffs.append(f"{key}: {value!r} != {before!r}")
    if diffs:
        raise ckpt_lib.CheckpointError(
            f"--resume: this run's settings differ from those of checkpoint {where} (requested != checkpoint): "
            f"{'; '.join(diffs)}. Only {', '.join(RESUME_MAY_CHANGE)} may change on resume; "
            f"train with other settings in a new --workdir"
        )


def check_frames(cfg: ModelConfig, datasets: dict, preset: str) -> None:
    """An image model needs frames in every dataset: refuse state-only data, naming both."""
    if not cfg.uses_images:
        return
    for path, ds in datasets.items():
        if not ds.has_frames:
            raise ValueError(
                f"the model (preset {preset}, tokenization {cfg.tokenization}) reads image frames, but dataset "
                f"{path} is state-only (no frames): train it with --tokenization state_only, or on data with frames"
            )


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any
    target_obs: Any  # EMA copy of the observation encoders (None without forward dynamics)
    rng: jax.Array


# ------------------------------------------------------------------ optimiser
def make_schedule(tcfg: TrainConfig, total_steps: int) -> optax.Schedule:
    """Linear warmup, then constant (the release) or cosine decay to zero."""
    if tcfg.schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(0.0, tcfg.lr, max(tcfg.warmup_steps, 1), max(total_steps, 2))
    if tcfg.schedule != "constant":
        raise ValueError(f"unknown schedule {tcfg.schedule!r}; valid: constant, cosine")
    if not tcfg.warmup_steps:
        return optax.constant_schedule(tcfg.lr)
    return optax.join_schedules(
        [optax.linear_schedule(0.0, tcfg.lr, tcfg.warmup_steps), optax.constant_schedule(tcfg.lr)], [tcfg.warmup_steps]
    )


def make_optimizer(tcfg: TrainConfig, labels, total_steps: int) -> optax.GradientTransformation:
    """AdamW (weight decay on the Dense/Conv kernels only) on the "train" labels; frozen leaves
    get zero updates."""
    lr = make_schedule(tcfg, total_steps)
    adamw = optax.adamw(lr, b1=tcfg.b1, b2=tcfg.b2, weight_decay=tcfg.weight_decay, mask=decay_mask)
    if tcfg.clip_norm:
        adamw = optax.chain(optax.clip_by_global_norm(tcfg.clip_norm), adamw)
    return optax.multi_transform({"train": adamw, "freeze": optax.set_to_zero()}, labels)


def decay_mask(params):
    """True for the leaves weight decay applies to: the kernels of Dense, DenseGeneral and Conv
    layers. Biases (also the (heads, head_dim) q/k/v biases), LayerNorm scales, embedding
    tables (timestep, action bins), the mask embedding, the global token and the position
    table do not decay, whatever their rank."""
    return jax.tree_util.tree_map_with_path(lambda path, _: getattr(path[-1], "key", None) == "kernel", params)


# optax >= 0.2.5 calls it tree_norm; older releases (as on some GPU images) tree_l2_norm.
_tree_norm = getattr(optax.tree_utils, "tree_norm", None) or optax.tree_utils.tree_l2_norm


# ------------------------------------------------------------------ the pure update
def make_update_fn(model: DualMind, obj: Objective, tx, labels, ema_tau: float):
    loss = make_loss(model, obj)
    is_train = jax.tree_util.tree_map(lambda l: l == "train", labels)

    def update(state: TrainState, batch, k_act, k_obs):
        rng = jax.random.fold_in(state.rng, state.step)
        (value, metrics), grads = jax.value_and_grad(loss, has_aux=True)(
            state.params, batch, rng, state.target_obs, k_act, k_obs
        )
        trained = jax.tree_util.tree_map(lambda g, t: g if t else jnp.zeros((), g.dtype), grads, is_train)
        grad_norm = _tree_norm(trained)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        target = ema_update(state.target_obs, params, ema_tau) if obj.needs_target else state.target_obs
        finite = jnp.isfinite(value) & jnp.isfinite(grad_norm)
        # A non-finite step leaves the state as it was; the host stops the run at the next log.
        keep = lambda new, old: jax.tree_util.tree_map(lambda n, o: jnp.where(finite, n, o), new, old)
        new = TrainState(
            state.step + 1,
            keep(params, state.params),
            keep(opt_state, state.opt_state),
            keep(target, state.target_obs),
            state.rng,
        )
        metrics = dict(metrics, grad_norm=grad_norm, finite=finite)
        return new, metrics

    return update


# ------------------------------------------------------------------ mesh + batches
def make_mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), ("data",))


def shard_batch(mesh: Mesh, batch: dict) -> dict:
    """Host-local numpy batch -> global arrays sharded on their leading (batch) axis."""
    sharding = NamedSharding(mesh, P("data"))
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in batch.items()}


def make_prompt_encoder(tcfg: TrainConfig, cfg: ModelConfig) -> tuple[PromptEncoder, ModelConfig]:
    """The run's frozen prompt encoder, and `cfg` with its prompt widths set from it."""
    cache = tcfg.prompt_cache or (os.path.join(tcfg.data[0], "prompt_cache") if tcfg.data else None)
    enc = build_prompt_encoder(
        tcfg.prompt_encoder,
        tcfg.clip_weights,
        clip_act=tcfg.clip_act,
        pooled=tcfg.prompt_pooled,
        hashed_dim=cfg.text_prompt_dim,
        cache_dir=cache,
    )
    return enc, cfg.replace(text_prompt_dim=enc.text_dim, image_prompt_dim=enc.image_dim or cfg.encoder.width)


# ------------------------------------------------------------------ feature cache
def encoder_frozen(cfg: ModelConfig, labels) -> bool:
    """True when the objective trains none of the image encoder's and tokenizer's parameters
    (`objectives.trainable_labels`: DualMind's Phase II), so their output is a function of
    the frame alone."""
    if not cfg.uses_images:
        return False
    leaves = jax.tree_util.tree_leaves({k: labels[k] for k in fcache.ENCODER_KEYS if k in labels})
    return bool(leaves) and all(l == "freeze" for l in leaves)


def use_feature_cache(tcfg: TrainConfig, cfg: ModelConfig, obj: Objective, labels) -> bool:
    """Whether the run reads the frozen encoder's output from a feature cache: wherever the
    encoder is frozen and the model reads frames, unless use_feature_cache is False. A cache
    directory given for a run that cannot use one is refused, naming why."""
    frozen = encoder_frozen(cfg, labels)
    if tcfg.feature_cache and not tcfg.use_feature_cache:
        raise ValueError("feature_cache is set but use_feature_cache is False: give one or the other")
    if tcfg.feature_cache and not frozen:
        why = (
            f"tokenization {cfg.tokenization} reads no frames"
            if not cfg.uses_images
            else f"goal_fusion {cfg.goal_fusion} conditions every frame's features on its goal image, and trains the "
            f"encoder end to end, so no cache can hold them"
            if cfg.fuses_goal and obj.uses_prompt
            else f"variant {obj.variant} in phase {obj.phase} trains the image encoder"
        )
        raise ValueError(f"--feature-cache needs a frozen image encoder (DualMind's Phase II), but {why}")
    return tcfg.use_feature_cache and frozen


def build_feature_caches(tcfg: TrainConfig, cfg: ModelConfig, model: DualMind, params, datasets) -> list:
    """Opens (building or resuming where needed) one feature cache per dataset under
    tcfg.feature_cache (default <workdir>/feature_cache); a stale one is refused
    (FeatureCacheError names what differs)."""
    import sys

    root = tcfg.feature_cache or os.path.join(tcfg.workdir, "feature_cache")
    log = lambda msg: print(msg, file=sys.stderr, flush=True)
    encode_frames, encode_goals = fcache.make_encoders(model, params)
    caches = [
        fcache.open_feature_cache(
            fcache.cache_dir(root, ds),
            ds,
            fcache.identity(cfg, params, ds, model.dtype),
            encode_frames,
            encode_goals,
            image_size=cfg.encoder.image_size,
            log=log,
        )
        for ds in datasets
    ]
    if tcfg.augment:
        log(
            f"Phase II reads the frozen encoder's cached features ({root}): the frames are not augmented "
            f"(--no-feature-cache trains on augmented frames through the encoder)"
        )
    return caches


# ------------------------------------------------------------------ state init
def merge_phase1(fresh, phase1):
    """Phase II init (docs/design.md, Phase II): encoders, causal blocks and Phase I heads from the Phase I
    checkpoint; cross-attention, prompt projection, goal fusion and BC head fresh."""
    out = dict(fresh)
    for key, value in phase1.items():
        if key in ("prompt_proj", "goal_proj", "bc_head", *FUSION_KEYS):
            continue
        if key == "trunk":
            blocks = {k: v for k, v in value.items() if not k.startswith(XATTN_PREFIX)}
            out["trunk"] = {**fresh["trunk"], **blocks}
        else:
            out[key] = value
    return out


def keep_all(fresh, loaded, *, path: str = ""):
    """Fine-tuning init (`init_from` a Phase II or single-phase run): every parameter from the
    checkpoint, the policy included. The trees must agree leaf for leaf; a mismatch (another
    prompt encoder's width, another preset) is named."""
    fresh_leaves = jax.tree_util.tree_leaves_with_path(fresh)
    loaded_leaves = dict(jax.tree_util.tree_leaves_with_path(loaded))
    for key, leaf in fresh_leaves:
        name = jax.tree_util.keystr(key)
        if key not in loaded_leaves:
            raise ValueError(f"{path}: the checkpoint has no parameter {name}; it cannot be fine-tuned by this run")
        if loaded_leaves[key].shape != leaf.shape:
            raise ValueError(
                f"{path}: parameter {name} has shape {tuple(loaded_leaves[key].shape)} in the checkpoint but "
                f"{tuple(leaf.shape)} in this run (another prompt encoder or model setting?)"
            )
    if len(loaded_leaves) != len(fresh_leaves):
        raise ValueError(f"{path}: the checkpoint holds parameters this run's model does not have")
    return loaded


def init_from_run(fresh, loaded, meta: dict, *, path: str = ""):
    """Parameters to start from another run's checkpoint: a Phase I run's encoders, causal blocks
    and heads with the Phase II parts fresh (`merge_phase1`); a Phase II or single-phase run's
    every parameter, to fine-tune it (e.g. on held-out tasks)."""
    if ckpt_lib.objective_from_meta(meta, path=path).phase == 1:
        return merge_phase1(fresh, loaded)
    return keep_all(fresh, loaded, path=path)


def describe_params(params, labels) -> dict:
    leaves = jax.tree_util.tree_leaves(params)
    lab = jax.tree_util.tree_leaves(labels)
    trainable = int(sum(np.prod(x.shape) for x, l in zip(leaves, lab) if l == "train"))
    total = param_count(params)
    return {"total": total, "trainable": trainable, "frozen": total - trainable}


# ------------------------------------------------------------------ the run
def make_data_loader(tcfg: TrainConfig, cfg: ModelConfig, obj: Objective, encoder, sources, caches):
    """The run's batches: the Grain loader on the host, or the dataset on the device."""
    from dm_jax.data import make_loader  # the data stack is a host-side edge
    from dm_jax.data.device_loader import DeviceWindowLoader

    image_size = cfg.encoder.image_size if cfg.uses_images else 0
    augment = tcfg.augment and caches is None
    if tcfg.loader == "host":
        return make_loader(
            sources,
            context=cfg.context,
            image_size=image_size,
            batch_size=tcfg.batch_size // jax.process_count(),
            seed=tcfg.seed + jax.process_index(),
            num_workers=tcfg.num_workers,
            augment=augment,
            features=caches,
            # a CLIP goal-image encoder encodes the goal images themselves
            prompt_images=encoder is not None and encoder.image is not None,
            tail_windows=tcfg.tail_windows,
        )
    if len(sources) != 1 or jax.device_count() != 1:
        raise ValueError(
            f"loader='device' reads one dataset on one device (here {len(sources)} datasets, "
            f"{jax.device_count()} devices): use loader='host'"
        )
    if encoder is not None and encoder.image is not None:
        raise ValueError("loader='device' does not encode goal images with CLIP weights: use loader='host'")
    loader = DeviceWindowLoader(
        sources[0][0],
        context=cfg.context,
        image_size=image_size,
        batch_size=tcfg.batch_size,
        seed=tcfg.seed,
        augment=augment,
        feature_cache=None if caches is None else caches[0],
        tail_windows=tcfg.tail_windows,
        uses_prompt=obj.uses_prompt,
    )
    if encoder is not None and obj.uses_prompt and loader.goal_images:
        encoder.note_goal_images()  # the model's own frozen encoder encodes them (announced once)
    return loader


RUN_LOCK = ".run.lock"  # in the workdir: held by its one live run (dm_jax/lockfile.py), naming it


def run(tcfg: TrainConfig, loader_factory=None) -> dict:
    """Trains per `tcfg`; returns a summary (losses by step, final checkpoint step).

    `loader_factory(seed) -> loader` overrides the dataset loader (benchmarks/tests). The run
    holds its workdir from start to end: a second run there is refused (ValueError naming the
    first), so two runs never write one workdir's checkpoints and history.
    """
    os.makedirs(tcfg.workdir, exist_ok=True)
    try:
        lock = ExclusiveLock(os.path.join(tcfg.workdir, RUN_LOCK))
    except LockHeld as e:
        raise LockHeld(
            e.path,
            e.holder,
            f"--workdir {tcfg.workdir} is in use by another training run ({e.holder}): wait for it to end, "
            f"or train in another --workdir",
        ) from None
    with lock:
        return _run(tcfg, loader_factory)


@dataclasses.dataclass
class _Model:
    """What a run trains: its objective, model config and module, prompt encoder, device mesh,
    parameters (fresh, with a pretrained encoder, or from another run) and trainable labels."""

    obj: Objective
    cfg: ModelConfig
    model: DualMind
    encoder: PromptEncoder | None
    mesh: Mesh
    rng: jax.Array
    params: Any
    labels: Any
    init_meta: dict | None  # the record of the run it starts from (init_from)


@dataclasses.dataclass
class _Data:
    """What a run reads: its loader and the facts of its data (feature caches, domains, state
    sensors), and the run's length in steps with its curriculum over them."""

    loader: Any
    caches: list | None
    domains: list[str] | None
    state_sensors: tuple[str, ...]
    steps_per_epoch: int
    total_steps: int
    curriculum_epochs: int
    text_table: TextPromptTable | None
    on_device: bool  # batches already the model's, on the device
    own_data: bool  # the run's own datasets (not a loader_factory's)


def _run(tcfg: TrainConfig, loader_factory) -> dict:
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize()
    m = build_model(tcfg)
    d = open_data(tcfg, m, loader_factory)
    mgr = ckpt_lib.manager(tcfg.workdir)
    tx = make_optimizer(tcfg, m.labels, d.total_steps)
    state, start_step = restore_or_start(tcfg, m, d, mgr, tx)
    repl = NamedSharding(m.mesh, P())
    state = jax.device_put(state, repl)
    update = jax.jit(
        make_update_fn(m.model, m.obj, tx, m.labels, tcfg.ema_tau), out_shardings=(repl, repl), donate_argnums=0
    )
    return train_steps(tcfg, m, d, mgr, update, state, start_step)


def build_model(tcfg: TrainConfig) -> _Model:
    """The run's objective, model and prompt encoder on a device mesh, and its parameters:
    fresh, with a pretrained image encoder, or from another run (a resumed run restores its
    own later)."""
    obj = get_objective(tcfg.variant, tcfg.phase, train_blocks=tcfg.train_blocks)
    cfg = get_config(tcfg.preset, **tcfg.model_overrides)
    encoder = None
    if obj.uses_prompt:
        encoder, cfg = make_prompt_encoder(tcfg, cfg)  # PromptEncoderError names what is missing
    elif tcfg.clip_weights:
        raise ValueError("--clip-weights only applies to prompt-conditioned (Phase II) objectives")
    model = DualMind(cfg, jnp.bfloat16 if tcfg.bf16 else jnp.float32)
    mesh = make_mesh()
    if tcfg.batch_size % mesh.size:
        raise ValueError(f"batch size {tcfg.batch_size} is not divisible by the {mesh.size} devices")
    rng = jax.random.PRNGKey(tcfg.seed)
    params = init_params(cfg, jax.random.fold_in(rng, 1))
    init_meta = None
    if tcfg.init_encoder:
        if not cfg.uses_images:
            raise ValueError("--init-encoder needs a model with image tokens (tokenization multi or single)")
        params = load_encoder_into(params, tcfg.init_encoder, cfg.encoder)
    if tcfg.init_from:
        _, start_params, init_meta = ckpt_lib.load_params(tcfg.init_from)
        ignore = ("text_prompt_dim", "image_prompt_dim", "dropout")
        if ckpt_lib.objective_from_meta(init_meta, path=tcfg.init_from).phase == 1:
            ignore += ("goal_fusion",)  # Phase I reads no goal: any Phase II fusion starts from it
        ckpt_lib.check_config(cfg, init_meta, ignore=ignore, path=tcfg.init_from)
        params = init_from_run(params, start_params, init_meta, path=tcfg.init_from)
    labels = trainable_labels(params, cfg, obj)
    return _Model(obj, cfg, model, encoder, mesh, rng, params, labels, init_meta)


def open_data(tcfg: TrainConfig, m: _Model, loader_factory) -> _Data:
    """The run's loader (its datasets', or `loader_factory`'s), their facts, and the run's
    length and curriculum."""
    caches, state_sensors, domains = None, (), None
    if loader_factory is None:
        from dm_jax.data import EpisodeDataset  # the data stack is a host-side edge

        if not tcfg.data:
            raise ValueError("no dataset given (--data PATH [PATH ...])")
        weights = tcfg.data_weights or (1.0,) * len(tcfg.data)
        if len(weights) != len(tcfg.data):
            raise ValueError(f"{len(tcfg.data)} datasets but {len(weights)} mixing weights")
        datasets = {p: EpisodeDataset(p) for p in tcfg.data}
        domains = sorted({ds.domain for ds in datasets.values()})  # an evaluator refuses another domain's checkpoint
        check_frames(m.cfg, datasets, tcfg.preset)
        state_sensors = check_state_sensors(tcfg, datasets, m.init_meta)
        if use_feature_cache(tcfg, m.cfg, m.obj, m.labels):
            caches = build_feature_caches(tcfg, m.cfg, m.model, m.params, [datasets[p] for p in tcfg.data])
        sources = [(datasets[p], w) for p, w in zip(tcfg.data, weights)]
        loader = make_data_loader(tcfg, m.cfg, m.obj, m.encoder, sources, caches)
    else:
        if tcfg.feature_cache:
            raise ValueError("feature_cache needs the run's own datasets (not a loader_factory)")
        if tcfg.loader != "host":
            raise ValueError("loader='device' needs the run's own datasets (not a loader_factory)")
        loader = loader_factory(tcfg.seed)
    on_device = bool(getattr(loader, "on_device", False))
    steps_per_epoch = max(1, int(loader.steps_per_epoch))
    if tcfg.steps is None and tcfg.epochs is None:
        raise ValueError("give the run length as steps or epochs")
    total_steps = int(tcfg.steps if tcfg.steps is not None else math.ceil(tcfg.epochs * steps_per_epoch))
    curriculum_epochs = max(1, math.ceil(total_steps / steps_per_epoch))
    if tcfg.curriculum_stages is not None:  # a run shorter than its data: the masking grows over its steps
        curriculum_epochs = tcfg.curriculum_stages
    text_table = TextPromptTable(getattr(loader, "prompt_texts", []), m.encoder) if m.obj.uses_prompt else None
    if on_device:
        loader.set_text_table(text_table)
    return _Data(
        loader,
        caches,
        domains,
        state_sensors,
        steps_per_epoch,
        total_steps,
        curriculum_epochs,
        text_table,
        on_device,
        own_data=loader_factory is None,
    )


def check_state_sensors(tcfg: TrainConfig, datasets: dict, init_meta: dict | None) -> tuple[str, ...]:
    """What the datasets' state vectors carry beyond their domain's own (the same for all of
    them, and for the run this one starts from)."""
    from dm_jax.data import dataset_state_sensors

    sensors = {p: dataset_state_sensors(ds) for p, ds in datasets.items()}
    if len(set(sensors.values())) > 1:
        raise ValueError(
            "the datasets' state vectors differ: "
            + "; ".join(f"{p}: {', '.join(v) or 'plain'}" for p, v in sensors.items())
            + " (train on data collected alike, e.g. all or none with --pointgoal)"
        )
    state_sensors = next(iter(sensors.values()))
    # a run fine-tuned from another acts on the state vectors that run learnt (older
    # checkpoints record none: their data had the plain vector)
    if init_meta is not None and list(init_meta.get("state_sensors") or ()) != list(state_sensors):
        raise ValueError(
            f"--init-from {tcfg.init_from} was trained on state vectors with "
            f"{', '.join(init_meta.get('state_sensors') or ()) or 'no sensor'}, this run's data has "
            f"{', '.join(state_sensors) or 'no sensor'}: collect the data alike"
        )
    return state_sensors


def restore_or_start(tcfg: TrainConfig, m: _Model, d: _Data, mgr, tx) -> tuple[TrainState, int]:
    """The run's state at its first step: fresh (from the model's parameters), or with
    --resume the workdir's last checkpoint's, its settings checked against this run's."""
    target = init_target(m.params) if m.obj.needs_target else None
    state = TrainState(jnp.zeros((), jnp.int32), m.params, tx.init(m.params), target, jax.random.fold_in(m.rng, 2))
    if not tcfg.resume or mgr.latest_step() is None:
        return state, 0
    step = mgr.latest_step()
    where = f"{os.path.abspath(tcfg.workdir)}/checkpoints/{step}"
    meta = mgr.restore(step, args=ckpt_lib.ocp.args.Composite(meta=ckpt_lib.ocp.args.JsonRestore()))["meta"]
    if m.encoder is not None:
        ckpt_lib.check_prompt_encoder(m.encoder.identity, meta, path=where)
    ckpt_lib.check_config(m.cfg, meta, path=where)
    if meta["objective"] != json.loads(json.dumps(dataclasses.asdict(m.obj))):
        raise ckpt_lib.CheckpointError(
            f"--resume: the checkpoint in {tcfg.workdir} was trained with "
            f"{meta['objective']}, this run asks for {dataclasses.asdict(m.obj)}"
        )
    check_resume_config(tcfg, meta.get("train_config"), where)
    try:
        d.loader.set_state(meta["loader_state"])
    except ValueError as e:  # the data on disk changed since the checkpoint (episodes added or removed)
        raise ckpt_lib.CheckpointError(f"--resume from {where}: {e}") from None
    abstract_train = jax.eval_shape(
        lambda: {"opt_state": state.opt_state, "target_obs": state.target_obs, "rng": state.rng, "step": state.step}
    )
    params, tr = ckpt_lib.restore_train(mgr, step, jax.eval_shape(lambda: state.params), abstract_train, meta, where)
    if d.caches is not None and fcache.params_sha256(params) != d.caches[0].manifest["params_sha256"]:
        raise ckpt_lib.CheckpointError(
            f"--resume from {where}: its frozen image encoder differs from the one the feature cache "
            f"{d.caches[0].root} was computed with (--init-from {tcfg.init_from})"
        )
    return TrainState(tr["step"], params, tr["opt_state"], tr["target_obs"], tr["rng"]), int(step)


def run_record(tcfg: TrainConfig, m: _Model, d: _Data, counts: dict) -> dict:
    """What every checkpoint of the run records beside its step and loader state."""
    from dm_jax.data import dataset_renderer

    return {
        "model_config": m.cfg.to_dict(),
        "preset": tcfg.preset,
        "objective": dataclasses.asdict(m.obj),
        "train_config": {
            k: v for k, v in dataclasses.asdict(tcfg).items() if k not in ("progress", "stop_after", "deadline")
        },
        "prompt_texts": list(getattr(d.loader, "prompt_texts", [])),
        "tasks": list(getattr(d.loader, "tasks", [])),
        "domains": d.domains,
        "prompt_encoder": m.encoder.identity if m.encoder is not None else None,
        "param_counts": counts,
        # the frozen encoder's outputs read from these caches instead of frames (not augmented)
        "feature_caches": None if d.caches is None else [str(c.root) for c in d.caches],
        "frames_augmented": bool(tcfg.augment and d.caches is None and m.cfg.uses_images),
        # what the state vectors carry beyond the domain's own (eval.habitat builds its env to match)
        "state_sensors": list(d.state_sensors),
        # which renderer drew each dataset's frames (eval.metaworld checks an image model against it)
        "frame_renderers": sorted({r for r in (dataset_renderer(p) for p in (tcfg.data or ()) if d.own_data) if r}),
    }


class _Log:
    """A run's logged steps: the metrics of the steps since the last log point (`pending`),
    written at each log point to history.jsonl (appended as they come, so a killed run keeps
    what it had; cut back first to the step the run starts from, so a resumed run's history is
    an unbroken run's) and TensorBoard; and the steady rate between the first and the last log
    point (both sync points: the metrics come to the host there)."""

    def __init__(self, tcfg: TrainConfig, d: _Data, schedule, start_step: int, last_good):
        self.tcfg, self.d, self.schedule = tcfg, d, schedule
        self.path = os.path.join(tcfg.workdir, "history.jsonl")
        _truncate_history(self.path, start_step)
        self.file = open(self.path, "a")
        self.writer = _summary_writer(tcfg.workdir)
        self.history: list[dict] = []
        self.pending: list[tuple[int, dict]] = []
        self.logged, self.last_good = start_step, last_good  # history.jsonl is complete to `logged`
        self.t0, self.steps_done = None, 0
        self.warm: tuple[float, int] | None = None
        self.last_sync: tuple[float, int] | None = None

    def start(self) -> None:
        """The clock of the rate starts (with the loader's first batch asked for)."""
        self.t0 = time.perf_counter()

    def flush(self, step: int, bar) -> None:
        """The pending steps' metrics into the history (a non-finite loss stops the run, naming
        the last good checkpoint), and the rate so far."""
        for s, m in jax.device_get(self.pending):
            m = {k: float(v) for k, v in m.items()}
            if not m.pop("finite"):
                raise NonFiniteLoss(
                    f"loss became non-finite at step {s} (loss={m['loss']}); the run stopped and the "
                    f"last good checkpoint is {'step ' + str(self.last_good) if self.last_good else 'none'} "
                    f"in {os.path.abspath(self.tcfg.workdir)}/checkpoints"
                )
            m.update(step=s, epoch=(s - 1) // self.d.steps_per_epoch, lr=float(self.schedule(s - 1)))
            self.history.append(m)
            self.file.write(json.dumps(m) + "\n")
            for k, v in m.items():
                if k != "step":
                    self.writer.add_scalar(f"train/{k}", v, s)
        self.pending.clear()
        self.file.flush()
        self.logged = self.history[-1]["step"]
        now = time.perf_counter()
        if self.warm is None:
            self.warm = (now, self.steps_done)
        self.last_sync = (now, self.steps_done)
        rate = self.steps_done / (now - self.t0)
        self.writer.add_scalar("train/steps_per_s", rate, step + 1)
        bar.set_postfix(loss=f"{self.history[-1]['loss']:.4f}", steps_s=f"{rate:.2f}")

    def steady_samples_per_s(self) -> float | None:
        if self.warm is None or self.last_sync is None or self.last_sync[1] <= self.warm[1]:
            return None
        return (self.last_sync[1] - self.warm[1]) * self.tcfg.batch_size / (self.last_sync[0] - self.warm[0])


def train_steps(tcfg: TrainConfig, m: _Model, d: _Data, mgr, update, state: TrainState, start_step: int) -> dict:
    """The run's steps from `start_step`: batches in, the update, metrics logged and
    checkpoints written on their schedules, to the end, --stop-after or the deadline; the
    run's summary. A failed write stops the run cleanly (WriteFailed naming what was kept)."""
    counts = describe_params(m.params, m.labels)
    record = run_record(tcfg, m, d, counts)
    os.makedirs(tcfg.workdir, exist_ok=True)
    log = _Log(tcfg, d, make_schedule(tcfg, d.total_steps), start_step, mgr.latest_step())
    bar = _progress(tcfg, start_step, d.total_steps)
    it = iter(d.loader)
    log.start()
    durations: list[float] = []  # seconds of this run's first TIMED_STEPS updates
    end_step = d.total_steps if tcfg.stop_after is None else min(d.total_steps, start_step + tcfg.stop_after)
    try:
        for step in range(start_step, end_step):
            epoch = step // d.steps_per_epoch
            stage = epoch if tcfg.curriculum_stages is None else step * d.curriculum_epochs // d.total_steps
            k_act, k_obs = hindsight_curriculum(stage, d.curriculum_epochs, m.cfg.context)
            if d.on_device:  # already the model's batch, on the device
                batch = next(it)
            else:
                batch = shard_batch(m.mesh, prepare_batch(next(it), m.obj, m.cfg, d.text_table, m.encoder))
            t_update = time.perf_counter()
            state, metrics = update(state, batch, jnp.int32(k_act), jnp.int32(k_obs))
            if log.steps_done < TIMED_STEPS:  # the first of them compiles (or reads the persistent cache)
                jax.block_until_ready(metrics)
                durations.append(time.perf_counter() - t_update)
                if len(durations) == min(TIMED_STEPS, end_step - start_step):
                    _report_timing(tcfg, start_step, durations, bar)
            log.pending.append((step + 1, metrics))
            log.steps_done += 1
            at_ckpt = (step + 1) % tcfg.ckpt_every == 0 or step + 1 == d.total_steps
            if (step + 1) % tcfg.log_every == 0 or at_ckpt or step + 1 == end_step:
                log.flush(step, bar)
            bar.update(1)
            past_deadline = tcfg.deadline is not None and log.logged == step + 1 and time.time() >= tcfg.deadline
            if at_ckpt or past_deadline:
                save_checkpoint(mgr, step + 1, state, record, d.loader)
                log.last_good = step + 1
            if past_deadline:
                break
    except (ckpt_lib.CheckpointWriteError, OSError) as e:  # a full disk: what is on disk stays as it was
        raise write_failed(tcfg, e, log) from e
    finally:
        bar.close()
        _close_all(log.writer.close, log.file.close, mgr.close, getattr(d.loader, "close", None))
    return {
        "history": log.history,
        "steady_samples_per_s": log.steady_samples_per_s(),
        "stopped_at_deadline": bool(
            tcfg.deadline is not None and log.last_good != d.total_steps and log.logged < end_step
        ),
        "last_checkpoint": log.last_good,
        "param_counts": counts,
        "total_steps": d.total_steps,
        "steps_per_epoch": d.steps_per_epoch,
    }


def save_checkpoint(mgr, step: int, st: TrainState, record: dict, loader) -> None:
    train_part = {"opt_state": st.opt_state, "target_obs": st.target_obs, "rng": st.rng, "step": st.step}
    ckpt_lib.save(mgr, step, st.params, train_part, dict(record, step=step, loader_state=loader.get_state()))


def write_failed(tcfg: TrainConfig, e: Exception, log: _Log) -> WriteFailed:
    """The error of a run stopped by a failed write, naming what was kept."""
    kept = f"checkpoint step {log.last_good}" if log.last_good else "no checkpoint"
    # an OSError in the loop is a history.jsonl write (the data reader raises DatasetError)
    what = str(e) if isinstance(e, ckpt_lib.CheckpointWriteError) else f"{e.filename or log.path}: {e.strerror}"
    return WriteFailed(
        f"{what}; the run stopped. Kept: {kept} in {os.path.abspath(tcfg.workdir)}/checkpoints and "
        f"history.jsonl to step {log.logged}; free space and rerun with --resume"
    )


def _close_all(*closers) -> None:
    for close in closers:
        if close is None:
            continue
        try:  # a full disk can fail the flush in close too; the first error is the one reported
            close()
        except Exception:  # noqa: BLE001 -- cleanup: the run's own outcome is what gets reported
            pass


TIMED_STEPS = 5  # a run's first updates, timed one by one: compile time = first - steady (median of the rest)


def step_timing(durations: list[float]) -> dict:
    """Compile and step time from a run's first updates (seconds each, the first one
    compiling): the steady step is the median of the others, the compile time the first
    update minus it. With one update only, the steady step and compile time are None."""
    first = durations[0]
    steady = float(np.median(durations[1:])) if len(durations) > 1 else None
    return {
        "first_step_seconds": round(first, 4),
        "steady_step_seconds": None if steady is None else round(steady, 4),
        "compile_seconds": None if steady is None else round(first - steady, 4),
        "timed_steps": len(durations),
    }


def _report_timing(tcfg: TrainConfig, start_step: int, durations: list[float], bar) -> None:
    """One log line, and a line of timing.jsonl in the workdir, per run (a resumed run adds
    its own). Wall-clock times stay out of history.jsonl and the returned summary, which a
    resumed run reproduces exactly."""
    t = step_timing(durations)
    cache = jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None
    record = dict(start_step=start_step, **t, backend=jax.default_backend(), compilation_cache=cache)
    record["date"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if t["steady_step_seconds"] is None:
        line = f"first step {t['first_step_seconds']:.2f} s (compile included)"
    else:
        line = f"compile {t['compile_seconds']:.2f} s, step {t['steady_step_seconds']:.3f} s"
    line = f"[phase {tcfg.phase} {tcfg.variant}] {line}; compilation cache: {cache or 'off'}"
    write = getattr(bar, "write", None)  # tqdm's, on a terminal: the line goes above the bar
    if tcfg.progress and write is not None:
        write(line)
    else:
        print(line, file=sys.stderr, flush=True)
    with open(os.path.join(tcfg.workdir, "timing.jsonl"), "a") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_history(path: str, last_step: int) -> None:
    """Keeps the lines of history.jsonl up to `last_step` (a killed run may have logged steps
    past its last checkpoint, which the resumed run logs again); a torn last line goes too."""
    if not os.path.exists(path):
        return
    kept = []
    with open(path) as f:
        for line in f:
            try:
                if json.loads(line)["step"] <= last_step:
                    kept.append(line if line.endswith("\n") else line + "\n")
            except (ValueError, KeyError, TypeError):
                continue
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.writelines(kept)
    os.replace(tmp, path)


def _summary_writer(workdir: str):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # the GPU image has no tensorboardX; scalars still go to history.jsonl

        class _Null:
            def add_scalar(self, *a, **k): ...
            def close(self): ...

        return _Null()
    return SummaryWriter(os.path.join(workdir, "tb"))


def _progress(tcfg: TrainConfig, start: int, total: int):
    return progress_bar(total, initial=start, enabled=tcfg.progress, desc=f"phase {tcfg.phase} {tcfg.variant}")
