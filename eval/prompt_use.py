"""Does a policy read its prompt? Teacher-forced imitation on a dataset, prompted three ways.

    python -m eval.prompt_use --checkpoint runs/demo/phase2 --data runs/demo/data [--batches 8] [--json out.json]

For the same batches of training windows (the loader's sampling, seeded, no augmentation)
the checkpoint's BC head is scored (accuracy of the discrete action and the BC loss, teacher
forced: the true history in the context) with
- `own`: each window's own prompt (goal image or text), as in training;
- `other`: the prompt of the next window in the batch (another episode, as a rule);
- `blank`: an all-black goal image (goal-image prompts only).
A policy that uses its prompt loses accuracy without it; one that has learned to act from
the observation and its history alone scores about the same in all three rows. The closed-
loop counterpart is `python -m eval.habitat --decoy-goals`.

On ImageNav data each row is also split by the expert's action (STOP, MOVE_FORWARD,
TURN_LEFT, TURN_RIGHT): most steps walk straight on, where the view and the history decide,
while the turns and the STOP are where the goal should matter.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cmdline import enable_for_cli, examples
from cmdline.argtypes import int_at_least
from eval.errors import EvalError

# goal_image: what a goal-fused image encoder reads (ModelConfig.goal_fusion early / film)
PROMPT_KEYS = (
    "prompt_image",
    "prompt_image_features",
    "prompt_image_mask",
    "prompt_features",
    "prompt_mask",
    "goal_image",
)


def prompt_variants(batch: dict) -> dict[str, dict]:
    """The batch with its own prompts, with each row's prompt taken from the next row
    (`other`), and, where the prompts are goal images, with black ones (`blank`); a goal-fused
    encoder's goal_image goes with the prompt."""
    out = {"own": batch, "other": {k: (jnp.roll(v, 1, axis=0) if k in PROMPT_KEYS else v) for k, v in batch.items()}}
    image_key = next((k for k in ("prompt_image", "prompt_image_features") if k in batch), None)
    if image_key is not None:
        blank = {k: jnp.zeros_like(batch[k]) for k in (image_key, "goal_image") if k in batch}
        out["blank"] = dict(batch, **blank)
    return out


def habitat_action_classes(batch: dict) -> jnp.ndarray:
    """The discrete ImageNav action (0..3, tokenize.HABITAT_ACTIONS) of every step [B, T]."""
    return jnp.round(batch["action"][..., 0] * 5.0).astype(jnp.int32)


def score(agent, batches, by_action: bool = False) -> dict[str, dict]:
    """Mean BC loss and accuracy (every action dimension right) of `agent` over `batches`
    (prepared as training prepares them), per prompt variant. With `by_action` (ImageNav
    batches), each variant's `by_action` also gives them over the steps of each expert action,
    weighted by its step count, with that count."""
    from dm_jax.objectives import loss_fn
    from dm_jax.tokenize import HABITAT_ACTIONS

    if "bc" not in agent.objective.losses:
        raise ValueError(f"{agent.where}: objective {agent.objective.variant} has no BC head to score")
    model, obj, params = agent.model, agent.objective, agent.params
    one = jax.jit(lambda b: loss_fn(params, b, jax.random.PRNGKey(0), model=model, obj=obj, train=False)[1])
    sums: dict[str, list] = {}
    per_action: dict[str, dict[str, list]] = {}
    for b in batches:
        classes = habitat_action_classes(b) if by_action else None
        for name, variant in prompt_variants(b).items():
            m = one(variant)
            sums.setdefault(name, []).append((float(m["loss_bc"]), float(m["bc_acc"])))
            for c, action in enumerate(HABITAT_ACTIONS if by_action else ()):
                mask = variant["step_mask"].astype(bool) & (classes == c)
                steps = int(mask.sum())
                if steps:
                    mc = one(dict(variant, score_mask=mask))
                    per_action.setdefault(name, {}).setdefault(action, []).append(
                        (float(mc["loss_bc"]), float(mc["bc_acc"]), steps)
                    )
    rows = {
        k: {"loss_bc": float(np.mean([x[0] for x in v])), "accuracy": float(np.mean([x[1] for x in v]))}
        for k, v in sums.items()
    }
    for name, actions in per_action.items():
        rows[name]["by_action"] = {
            a: {
                "loss_bc": float(np.average([x[0] for x in v], weights=[x[2] for x in v])),
                "accuracy": float(np.average([x[1] for x in v], weights=[x[2] for x in v])),
                "steps": int(sum(x[2] for x in v)),
            }
            for a, v in actions.items()
        }
    return rows


def training_batches(agent, data: list[str], n: int, batch_size: int, seed: int):
    """`n` batches of windows of `data` as training reads them (no augmentation), prepared
    for the loss with the agent's prompt encoder."""
    from dm_jax.batches import prepare_batch
    from dm_jax.data import EpisodeDataset, make_loader
    from dm_jax.prompts import TextPromptTable

    datasets = [EpisodeDataset(p) for p in data]
    encoder = agent.prompt_encoder("text") if any(d.domain != "maze" for d in datasets) else None
    image_size = agent.cfg.encoder.image_size if agent.cfg.uses_images else 0
    loader = make_loader(
        [(d, 1.0) for d in datasets],
        context=agent.cfg.context,
        image_size=image_size,
        batch_size=batch_size,
        seed=seed,
        augment=False,
    )
    table = TextPromptTable(getattr(loader, "prompt_texts", []), encoder) if encoder is not None else None
    it = iter(loader)
    for _ in range(n):
        b = prepare_batch(next(it), agent.objective, agent.cfg, table, agent.prompt_encoder("image"))
        yield {k: jnp.asarray(v) for k, v in b.items()}


@dataclasses.dataclass(frozen=True)
class Config:
    """One scoring: a Phase II (or single-phase) checkpoint on batches of its data's windows."""

    checkpoint: str
    data: tuple[str, ...]
    batches: int = 8
    batch_size: int = 64
    seed: int = 0  # the loader's sampling seed


def evaluate(config: Config) -> dict[str, dict]:
    """The rows of `score` (own, other and blank prompts; on ImageNav data each split by the
    expert's action); EvalError for a checkpoint or dataset that cannot be scored."""
    from dm_jax.agent import Agent
    from dm_jax.data import EpisodeDataset

    try:
        agent = Agent.load(config.checkpoint)
        agent.require_policy()
        if not agent.objective.uses_prompt:
            raise ValueError(f"{config.checkpoint}: objective {agent.objective.variant} takes no prompt")
        data = list(config.data)
        by_action = all(EpisodeDataset(p).domain == "maze" for p in data)  # discrete ImageNav actions
        batches = training_batches(agent, data, config.batches, config.batch_size, config.seed)
        return score(agent, batches, by_action)
    except (ValueError, OSError) as e:  # CheckpointError, DatasetError, PromptEncoderError included
        raise EvalError(str(e)) from e


def write(config: Config, rows: dict, seconds: float, *, json_path=None, markdown_path=None) -> str:
    """The scoring's record (`json_path`) and tables (`markdown_path`); returns the tables."""
    lines = [
        f"teacher-forced BC on {config.batches} batches of {config.batch_size} windows of {', '.join(config.data)}"
    ]
    lines += ["| prompt | BC accuracy | BC loss |", "|---|---|---|"]
    lines += [f"| {name} | {r['accuracy']:.3f} | {r['loss_bc']:.4f} |" for name, r in rows.items()]
    actions = list(next(iter(rows.values())).get("by_action", {}))
    if actions:
        lines += ["", "BC accuracy by the expert's action (steps scored)"]
        lines += ["| prompt | " + " | ".join(actions) + " |", "|---|" + "---|" * len(actions)]
        for name, r in rows.items():
            cells = [f"{r['by_action'][a]['accuracy']:.3f} ({r['by_action'][a]['steps']})" for a in actions]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    if markdown_path:
        with open(markdown_path, "w") as f:
            f.write(text)
    if json_path:
        record = dict(checkpoint=config.checkpoint, data=list(config.data), batches=config.batches, rows=rows)
        with open(json_path, "w") as f:
            json.dump(dict(record, seconds=seconds), f, indent=1)
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m eval.prompt_use",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("python -m eval.prompt_use --checkpoint runs/demo/phase2 --data runs/demo/data --batches 4"),
    )
    ap.add_argument("--checkpoint", required=True, help="a Phase II (or single-phase) workdir or step folder")
    ap.add_argument("--data", nargs="+", required=True, help="dataset folder(s), e.g. the training data")
    ap.add_argument("--batches", type=int_at_least(1), default=None, help=f"default {Config.batches}")
    ap.add_argument("--batch-size", type=int_at_least(2), default=None, help=f"default {Config.batch_size}")
    ap.add_argument("--seed", type=int_at_least(0), default=None, help="the loader's sampling seed (default 0)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    enable_for_cli()
    fields = {f.name for f in dataclasses.fields(Config)}
    values = {k: v for k, v in vars(args).items() if k in fields and v is not None}
    config = Config(**dict(values, data=tuple(args.data)))
    t0 = time.perf_counter()
    try:
        rows = evaluate(config)
    except EvalError as e:
        sys.exit(f"error: {e}")
    print(write(config, rows, time.perf_counter() - t0, json_path=args.json), end="")
    return rows


if __name__ == "__main__":
    main()
