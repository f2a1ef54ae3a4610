"""Orbax checkpoints: parameters, optimiser/EMA state and a JSON record of the run.

Layout: `<workdir>/checkpoints/<step>/{params, train, meta}`. `params` alone is enough to act
(`dm_jax.agent.Agent.load` and Phase II initialisation read only it and `meta`); `train`
holds what `--resume` needs (optimiser state, EMA target encoder, PRNG key) and is absent
from a checkpoint written by `Agent.save`; `meta` is JSON: the model config, the objective,
the loader's iterator state at that step, the prompt texts and the prompt encoder's record
(names, weight/vocabulary SHA-256; checked on resume and by evaluators). Orbax writes each
step into a temporary directory and renames it when complete, so a killed run never
leaves a half checkpoint that reads as whole.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from dm_jax.config import ModelConfig, diff_configs
from dm_jax.model import init_params
from dm_jax.objectives import Objective

ITEMS = ("params", "train", "meta")


class CheckpointError(ValueError):
    pass


def manager(workdir: str, max_to_keep: int = 3) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(workdir, "checkpoints")),
        item_names=ITEMS,
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False),
    )


def save(mgr: ocp.CheckpointManager, step: int, params, train_state: dict | None, meta: dict) -> None:
    """One step's items; `train_state` None writes an acting-only checkpoint (params + meta)."""
    items = dict(params=ocp.args.StandardSave(params), meta=ocp.args.JsonSave(meta))
    if train_state is not None:
        items["train"] = ocp.args.StandardSave(train_state)
    mgr.save(step, args=ocp.args.Composite(**items), force=True)
    mgr.wait_until_finished()


def _resolve(path: str) -> tuple[str, int]:
    """A workdir, its checkpoints/ folder or one step folder -> (checkpoints dir, step)."""
    path = os.path.abspath(path)
    if not os.path.exists(path):
        raise CheckpointError(f"checkpoint path {path} does not exist")
    for cand in (os.path.join(path, "checkpoints"), path):
        if os.path.isdir(cand) and any(n.isdigit() for n in os.listdir(cand)):
            steps = sorted(int(n) for n in os.listdir(cand) if n.isdigit())
            return cand, steps[-1]
    base = os.path.basename(path)
    if base.isdigit():
        return os.path.dirname(path), int(base)
    raise CheckpointError(f"no checkpoint found under {path} (expected <workdir>/checkpoints/<step>/)")


def read_meta(path: str) -> tuple[dict, str, int]:
    ckpt_dir, step = _resolve(path)
    mgr = ocp.CheckpointManager(ckpt_dir, item_names=ITEMS)
    try:
        meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many kinds here; the user needs the path
        raise CheckpointError(f"cannot read checkpoint metadata at {ckpt_dir}/{step}: {e}") from e
    return meta, ckpt_dir, step


def check_config(expected: ModelConfig, meta: dict, *, ignore: tuple[str, ...] = (), path: str = "") -> None:
    found = ModelConfig.from_dict(meta["model_config"])
    diffs = [d for d in diff_configs(expected, found) if d.split(":")[0] not in ignore]
    if diffs:
        raise CheckpointError(
            f"checkpoint {path} does not match the requested model config; "
            f"differing fields (requested != checkpoint): {'; '.join(diffs)}"
        )


def check_prompt_encoder(expected: dict, meta: dict, *, path: str = "") -> None:
    """The checkpoint's prompt-encoder record must equal `expected` (weights/vocabulary
    hashes, settings); a mismatch names every differing field."""
    from dm_jax.prompts import PromptEncoderError, check_identity

    try:
        check_identity(expected, meta.get("prompt_encoder"), where=f"checkpoint {path}")
    except PromptEncoderError as e:
        raise CheckpointError(str(e)) from None


def load_params(path: str, expected: ModelConfig | None = None) -> tuple[ModelConfig, Any, dict]:
    """Params of the latest (or given) step. Checks the config against `expected` if given."""
    meta, ckpt_dir, step = read_meta(path)
    cfg = ModelConfig.from_dict(meta["model_config"])
    if expected is not None:
        check_config(expected, meta, path=f"{ckpt_dir}/{step}")
    abstract = jax.eval_shape(lambda: init_params(cfg, jax.random.PRNGKey(0)))
    mgr = ocp.CheckpointManager(ckpt_dir, item_names=ITEMS)
    try:
        params = mgr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(abstract)))["params"]
    except Exception as e:
        msg = str(e)
        raise CheckpointError(
            f"cannot restore parameters from {ckpt_dir}/{step} (written by an incompatible "
            f"version or config?): {msg[:400]}{' …' if len(msg) > 400 else ''}"
        ) from e
    return cfg, params, meta


def objective_from_meta(meta: dict, *, path: str = "") -> Objective:
    """The Objective a checkpoint's metadata records (JSON turned the losses into a list)."""
    try:
        d = dict(meta["objective"])
        d["losses"] = tuple(d["losses"])
        return Objective(**d)
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint {path or '(metadata)'} records no readable objective: {e}") from None
