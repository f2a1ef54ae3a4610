"""Write a local Minari dataset as an episode dataset (the reverse of envs.minari_export).

    python -m dm_jax.data.import_minari dualmind/metaworld-tiny-v0 data/mw-back

A dataset that envs.minari_export wrote comes back as it was, frames bit for bit (their
JPEG bytes pass through unchanged); another one needs a vector observation (or a Dict of "state" and "image") of at most
44 dims and a Discrete(4) or at most 4-d Box action (dm_jax/data/minari_io.py).
"""

from __future__ import annotations

import argparse
import os
import sys

from cmdline import examples
from cmdline.progress import add_progress_argument
from dm_jax.data.episodes import DOMAINS, DatasetError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m dm_jax.data.import_minari",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples(
            "python -m dm_jax.data.import_minari dualmind/metaworld-tiny-v0 data/mw-back",
            "python -m dm_jax.data.import_minari --minari-root /tmp/minari --domain metaworld --task reach-v3 "
            "--prompt-text 'reach a goal position' mujoco/pusher/expert-v0 data/pusher",
        ),
    )
    ap.add_argument("dataset_id", help="the local Minari dataset id")
    ap.add_argument("out", help="a new episode dataset directory")
    ap.add_argument("--minari-root", default=None, help="Minari's datasets path (default: $MINARI_DATASETS_PATH)")
    ap.add_argument("--domain", choices=DOMAINS, default=None, help="default: the export's, else from the action space")
    ap.add_argument("--task", default=None, help="the task of episodes whose metadata names none")
    ap.add_argument("--prompt-text", default=None, help="the prompt of episodes whose metadata has none")
    ap.add_argument(
        "--image-format",
        choices=("jpeg", "raw"),
        default=None,
        help="how the episode dataset stores frames (default: as the Minari dataset does; its JPEG bytes "
        "are kept unchanged, so a round trip of envs.minari_export is bit-exact)",
    )
    add_progress_argument(ap)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.minari_root:
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(args.minari_root)
    from dm_jax.data.minari_io import import_minari

    try:
        ds = import_minari(
            args.dataset_id,
            args.out,
            domain=args.domain,
            task=args.task,
            prompt_text=args.prompt_text,
            image_format=args.image_format,
            progress=not args.no_progress,
        )
    except (DatasetError, ValueError, ImportError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"episode dataset {args.out}: {len(ds)} {ds.domain} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
