"""Argument parsing shared by `python -m train.phase1` and `python -m train.phase2`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from cmdline import enable_for_cli, examples
from cmdline.argtypes import float_in, int_at_least, nonnegative_float, positive_float
from cmdline.progress import add_progress_argument
from dm_jax.config import PRESETS
from dm_jax.objectives import VARIANT_PHASES
from dm_jax.prompts.args import add_prompt_args
from train.loop import LOADERS, PHASE_DEFAULTS, RESUME_MAY_CHANGE, NonFiniteLoss, TrainConfig, WriteFailed, run
from train.overrides import parse_pair, set_fields


def default(name: str):
    """TrainConfig's default of a field (the CLI's flags default to None: "TrainConfig's")."""
    return next(f.default for f in dataclasses.fields(TrainConfig) if f.name == name)


def build_parser(phase: int) -> argparse.ArgumentParser:
    """The flags of the common settings (each flag's dest is its TrainConfig field; None: the
    field's default) and --set KEY=VALUE for any other field, the model's included."""
    variants = [v for v, phases in VARIANT_PHASES.items() if phase in phases]
    d = PHASE_DEFAULTS[phase]
    what = (
        "Phase I: self-supervised forward dynamics, inverse dynamics and random masked hindsight "
        "control (docs/design.md, Phase I)"
        if phase == 1
        else "Phase II: prompt-conditioned imitation (docs/design.md, Phase II), and the single-phase baselines"
    )
    example = (
        "python -m train.phase1 --workdir runs/p1 --data data/mw-tiny --preset tiny --steps 200 --no-progress"
        if phase == 1
        else "python -m train.phase2 --workdir runs/p2 --data data/mw-tiny --init-from runs/p1 --steps 500"
    )
    ap = argparse.ArgumentParser(
        prog=f"python -m train.phase{phase}",
        description=what,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples(example),
    )
    ap.add_argument("--workdir", required=True, help="checkpoints, TensorBoard logs and history.jsonl go here")
    ap.add_argument("--data", nargs="+", required=True, help="episode dataset directories")
    ap.add_argument("--data-weights", type=positive_float, nargs="+", default=None, help="mixing weight per dataset")
    ap.add_argument("--preset", choices=sorted(PRESETS), default=None, help=f"default {default('preset')}")
    ap.add_argument(
        "--tokenization",
        choices=["multi", "single", "state_only"],
        default=None,
        help="multi (TokenLearner, the paper), single (the /single ablation), state_only",
    )
    ap.add_argument(
        "--context", type=int_at_least(1), default=None, help="context length in steps (default: the preset's)"
    )
    ap.add_argument(
        "--gelu",
        choices=["exact", "tanh"],
        default=None,
        help="the ViT MLP's GELU (default: the preset's, exact as the pretrained encoders; tanh: the approximation)",
    )
    ap.add_argument("--variant", choices=variants, default=None, help=f"default {default('variant')}")
    length = ap.add_mutually_exclusive_group(required=True)
    length.add_argument("--steps", type=int_at_least(1))
    length.add_argument("--epochs", type=positive_float)
    ap.add_argument("--batch-size", type=int_at_least(1), default=None, help=f"default {d['batch_size']}")
    ap.add_argument("--lr", type=positive_float, default=None, help=f"default {d['lr']:g}")
    ap.add_argument("--weight-decay", type=nonnegative_float, default=None, help=f"default {default('weight_decay')}")
    ap.add_argument("--warmup-steps", type=int_at_least(0), default=None, help=f"default {default('warmup_steps')}")
    ap.add_argument("--schedule", choices=["constant", "cosine"], default=None, help=f"default {default('schedule')}")
    ap.add_argument("--clip-norm", type=positive_float, default=None, help="default: no clipping")
    ap.add_argument("--bf16", action="store_true", default=None, help="bfloat16 compute (parameters stay float32)")
    ap.add_argument("--seed", type=int_at_least(0), default=None, help=f"default {default('seed')}")
    ap.add_argument("--ckpt-every", type=int_at_least(1), default=None, help=f"default {default('ckpt_every')}")
    ap.add_argument("--log-every", type=int_at_least(1), default=None, help=f"default {default('log_every')}")
    ap.add_argument(
        "--num-workers",
        type=int_at_least(0),
        default=None,
        help=f"Grain worker processes (default {default('num_workers')})",
    )
    ap.add_argument(
        "--loader",
        choices=LOADERS,
        default=None,
        help=f"host: the Grain loader; device: the dataset in accelerator memory, batches gathered there "
        f"(default {default('loader')})",
    )
    ap.add_argument("--no-augment", dest="augment", action="store_false", default=None)
    ap.add_argument(
        "--tail-windows",
        action="store_true",
        default=None,
        help="also train on the windows that end past an episode's last step: every step, the last ones "
        "included, is then scored in as many windows as any other (default: each step ends one window)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        default=None,
        help="continue from the last checkpoint in --workdir; only "
        + ", ".join(
            "--" + k.replace("_", "-")
            for k in RESUME_MAY_CHANGE
            if k != "progress" and (phase == 2 or k != "feature_cache")
        )
        + " and --no-progress may differ from the checkpoint's run (any other difference is refused, by name)",
    )
    add_progress_argument(ap)
    if phase == 1:
        ap.add_argument(
            "--ema-tau", type=float_in(0.0, 1.0, low_open=True), default=None, help=f"default {default('ema_tau')}"
        )
        ap.add_argument(
            "--init-encoder",
            default=None,
            help="MultiMAE-B or timm ViT checkpoint (.pth/.pt/.npz/.safetensors) for the image encoder",
        )
    else:
        ap.add_argument(
            "--init-from",
            default=None,
            help="a Phase I checkpoint (workdir or step folder; the Phase II parts start fresh), required for "
            "--variant dualmind; or a Phase II or single-phase one, every weight kept, to fine-tune it",
        )
        ap.add_argument(
            "--train-blocks",
            action=argparse.BooleanOptionalAction,
            default=None,
            help="DualMind's Phase II trains the causal blocks with the cross-attention, prompt projections "
            "and BC head (the default: the paper's 51.1M count, and better on ML45 in docs/results.md); "
            "--no-train-blocks trains only the latter (the original release's set)",
        )
        cache = ap.add_mutually_exclusive_group()
        cache.add_argument(
            "--feature-cache",
            metavar="DIR",
            default=None,
            help="where the frozen image encoder's outputs are cached, one folder per dataset (default "
            "<workdir>/feature_cache). Used wherever the encoder is frozen (--variant dualmind) and the data have "
            "frames: each frame is encoded once, and Phase II trains on un-augmented frames (docs/design.md, "
            "Feature cache)",
        )
        cache.add_argument(
            "--no-feature-cache",
            dest="use_feature_cache",
            action="store_false",
            default=None,
            help="run the frozen encoder on every batch's (augmented) frames instead of reading the cache",
        )
        add_prompt_args(ap, training=True)
    ap.add_argument(
        "--set",
        type=parse_pair,
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="any other TrainConfig field (e.g. curriculum_stages=10 b2=0.99), or a model field as "
        "model.FIELD / model.encoder.FIELD (e.g. model.privileged_state=3 model.d_model=128); "
        "train/overrides.py",
    )
    return ap


def train_config(phase: int, args) -> TrainConfig:
    """The TrainConfig of parsed flags: every flag whose dest is a TrainConfig field and was
    given, the model flags as model overrides, then --set."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    values = {k: v for k, v in vars(args).items() if k in fields and v is not None}
    values.update(phase=phase, data=tuple(args.data), progress=not args.no_progress)
    if args.data_weights:
        values["data_weights"] = tuple(args.data_weights)
    model = {k: v for k, v in (("tokenization", args.tokenization), ("context", args.context)) if v is not None}
    if args.gelu is not None:
        model["encoder"] = {"gelu": args.gelu}
    if model:
        values["model_overrides"] = model
    return TrainConfig(**set_fields(values, args.set))


def main(phase: int, argv=None) -> dict:
    args = build_parser(phase).parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    try:
        tcfg = train_config(phase, args)
        if tcfg.phase == 2 and tcfg.variant == "dualmind" and not tcfg.init_from:
            sys.exit("error: --variant dualmind in Phase II needs --init-from <Phase I workdir>")
        summary = run(tcfg)
    # ValueError: bad data, checkpoints, weights or settings (DatasetError, CheckpointError,
    # WeightError, PromptEncoderError among them); each names the file or setting at fault
    except (ValueError, NonFiniteLoss, WriteFailed) as e:
        sys.exit(f"error: {e}")
    last = summary["history"][-1] if summary["history"] else {}
    print(
        json.dumps(
            {
                "final": {k: round(v, 5) for k, v in last.items()},
                "checkpoint_step": summary["last_checkpoint"],
                "params": summary["param_counts"],
            }
        )
    )
    return summary
