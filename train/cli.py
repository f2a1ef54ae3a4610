"""Argument parsing shared by `python -m train.phase1` and `python -m train.phase2`."""

from __future__ import annotations

import argparse
import json
import sys

from dm_jax.argtypes import float_in, int_at_least, nonnegative_float, positive_float
from dm_jax.cli import enable_for_cli, examples
from dm_jax.config import PRESETS
from dm_jax.objectives import VARIANT_PHASES
from dm_jax.progress import add_progress_argument
from dm_jax.prompts import DEFAULT_TEXT_ENCODER
from dm_jax.prompts.args import add_prompt_args
from train.loop import RESUME_MAY_CHANGE, NonFiniteLoss, TrainConfig, WriteFailed, run

PHASE_DEFAULTS = {1: dict(lr=5e-5, batch_size=16), 2: dict(lr=1e-4, batch_size=128)}


def build_parser(phase: int) -> argparse.ArgumentParser:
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
    ap.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    ap.add_argument(
        "--tokenization",
        choices=["multi", "single", "state_only"],
        default=None,
        help="multi (TokenLearner, the paper), single (the /single ablation), state_only",
    )
    ap.add_argument(
        "--context", type=int_at_least(1), default=None, help="context length in steps (default: the preset's 6)"
    )
    ap.add_argument(
        "--gelu",
        choices=["exact", "tanh"],
        default=None,
        help="the ViT MLP's GELU (default exact, as the pretrained encoders; tanh: the approximation)",
    )
    ap.add_argument("--variant", choices=variants, default="dualmind")
    length = ap.add_mutually_exclusive_group(required=True)
    length.add_argument("--steps", type=int_at_least(1))
    length.add_argument("--epochs", type=positive_float)
    ap.add_argument("--batch-size", type=int_at_least(1), default=d["batch_size"])
    ap.add_argument("--lr", type=positive_float, default=d["lr"])
    ap.add_argument("--weight-decay", type=nonnegative_float, default=0.1)
    ap.add_argument("--warmup-steps", type=int_at_least(0), default=0)
    ap.add_argument("--schedule", choices=["constant", "cosine"], default="constant")
    ap.add_argument("--clip-norm", type=positive_float, default=None)
    ap.add_argument("--bf16", action="store_true", help="bfloat16 compute (parameters stay float32)")
    ap.add_argument("--seed", type=int_at_least(0), default=0)
    ap.add_argument("--ckpt-every", type=int_at_least(1), default=500)
    ap.add_argument("--log-every", type=int_at_least(1), default=10)
    ap.add_argument("--num-workers", type=int_at_least(0), default=0, help="Grain worker processes")
    ap.add_argument(
        "--loader",
        choices=("host", "device"),
        default="host",
        help="host: the Grain loader; device: the dataset in accelerator memory, batches gathered there",
    )
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument(
        "--tail-windows",
        action="store_true",
        help="also train on the windows that end past an episode's last step: every step, the last ones "
        "included, is then scored in as many windows as any other (default: each step ends one window)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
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
        ap.add_argument("--ema-tau", type=float_in(0.0, 1.0, low_open=True), default=0.005)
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
            action="store_true",
            help="run the frozen encoder on every batch's (augmented) frames instead of reading the cache",
        )
        add_prompt_args(ap)
    return ap


def main(phase: int, argv=None) -> dict:
    args = build_parser(phase).parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (dm_jax/cli.py)
    overrides = {k: v for k, v in (("tokenization", args.tokenization), ("context", args.context)) if v is not None}
    if args.gelu is not None:
        overrides["encoder"] = {"gelu": args.gelu}
    if phase == 2 and args.variant == "dualmind" and not args.init_from:
        sys.exit("error: --variant dualmind in Phase II needs --init-from <Phase I workdir>")
    try:
        tcfg = TrainConfig(
            workdir=args.workdir,
            data=tuple(args.data),
            phase=phase,
            variant=args.variant,
            preset=args.preset,
            model_overrides=overrides,
            data_weights=tuple(args.data_weights) if args.data_weights else None,
            steps=args.steps,
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            weight_decay=args.weight_decay,
            warmup_steps=args.warmup_steps,
            schedule=args.schedule,
            clip_norm=args.clip_norm,
            bf16=args.bf16,
            seed=args.seed,
            ckpt_every=args.ckpt_every,
            log_every=args.log_every,
            num_workers=args.num_workers,
            loader=args.loader,
            augment=not args.no_augment,
            tail_windows=args.tail_windows,
            resume=args.resume,
            progress=not args.no_progress,
            ema_tau=getattr(args, "ema_tau", 0.005),
            init_from=getattr(args, "init_from", None),
            init_encoder=getattr(args, "init_encoder", None),
            train_blocks=getattr(args, "train_blocks", None),
            prompt_encoder=getattr(args, "prompt_encoder", DEFAULT_TEXT_ENCODER),
            clip_weights=getattr(args, "clip_weights", None),
            clip_act=getattr(args, "clip_act", "quick_gelu"),
            prompt_pooled=getattr(args, "prompt_pooled", False),
            prompt_cache=getattr(args, "prompt_cache", None),
            use_feature_cache=not getattr(args, "no_feature_cache", False),
            feature_cache=getattr(args, "feature_cache", None),
        )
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
