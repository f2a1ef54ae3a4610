"""Exports a frozen text encoder's features of the Meta-World task texts (and any others) to
one small file, for hosts that lack the encoder's weights (dm_jax/prompts/precomputed.py:
`DM_PROMPT_FEATURES=FILE` then serves them to training and evaluation).

    python -m train.prompt_features --out minilm_mt50.npz            # every Meta-World text
    python -m train.prompt_features --out f.npz --tasks ML10 --texts "open the door"
"""

from __future__ import annotations

import argparse
import os
import sys

from cmdline import examples
from dm_jax.prompts.encoders import build_prompt_encoder
from dm_jax.prompts.precomputed import ENV_VAR, PrecomputedTextError, export_text_features
from envs.metaworld import registry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m train.prompt_features",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("python -m train.prompt_features --out minilm_mt50.npz"),
    )
    ap.add_argument("--out", required=True, help="the .npz file to write")
    ap.add_argument("--encoder", default="minilm", choices=("minilm", "hashed-words"))
    ap.add_argument(
        "--tasks",
        nargs="+",
        default=["MT50", "ML45-test"],
        help="Meta-World task or set names whose descriptions to encode",
    )
    ap.add_argument("--texts", nargs="*", default=[], help="further texts to encode")
    args = ap.parse_args(argv)
    try:
        texts = [registry.DESCRIPTIONS[n] for n in registry.resolve(args.tasks)] + list(args.texts)
        if os.environ.get(ENV_VAR):
            raise PrecomputedTextError(f"unset {ENV_VAR} to export features from the encoder's own weights")
        export_text_features(build_prompt_encoder(args.encoder), texts, args.out)
    except ValueError as e:  # PromptEncoderError, unknown task names
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{len(dict.fromkeys(texts))} texts -> {args.out} ({os.path.getsize(args.out) / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
