"""Write an episode dataset in another library's format.

    python -m envs.minari_export --format minari data/mw-tiny dualmind/metaworld-tiny-v0

--format minari: a Minari dataset (dm_jax/data/minari_io.py says what it holds) named OUT
recording the env its episodes come from (envs.gym_envs.dataset_env_spec)
(namespace/name-vN), written under Minari's datasets path: --minari-root, else
$MINARI_DATASETS_PATH, else ~/.minari/datasets; `minari.load_dataset(OUT)` then reads it.
The reverse direction is `python -m dm_jax.data.import_minari`.
"""

from __future__ import annotations

import argparse
import os
import sys

from cmdline import examples
from cmdline.progress import add_progress_argument
from dm_jax.data.episodes import DatasetError

FORMATS = ("minari",)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m envs.minari_export",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples(
            "python -m envs.minari_export --format minari data/mw-tiny dualmind/metaworld-tiny-v0",
            "python -m envs.minari_export --format minari --minari-root /tmp/minari --raw-images "
            "data/maze-tiny dualmind/maze-tiny-v0",
        ),
    )
    ap.add_argument("--format", choices=FORMATS, required=True)
    ap.add_argument("dataset", help="the episode dataset directory")
    ap.add_argument("out", help="the Minari dataset id to write (namespace/name-vN)")
    ap.add_argument("--minari-root", default=None, help="Minari's datasets path (default: $MINARI_DATASETS_PATH)")
    ap.add_argument(
        "--raw-images",
        action="store_true",
        help="store image observations as decoded pixels (default: a JPEG dataset's frames as their stored bytes, "
        "unchanged, in Minari's JPEG encoding, and goal images as PNG)",
    )
    ap.add_argument("--author", default=None)
    ap.add_argument("--author-email", default=None)
    ap.add_argument("--description", default=None)
    ap.add_argument("--algorithm", default=None, help="the policy that collected the data (Minari's algorithm_name)")
    ap.add_argument("--code-permalink", default=None)
    add_progress_argument(ap)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.minari_root:
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(args.minari_root)
    from dm_jax.data.minari_io import export_minari
    from envs.gym_envs import dataset_env_spec

    try:
        ds = export_minari(
            args.dataset,
            args.out,
            jpeg_images=not args.raw_images,
            author=args.author,
            author_email=args.author_email,
            description=args.description,
            algorithm_name=args.algorithm,
            code_permalink=args.code_permalink,
            progress=not args.no_progress,
            env_spec=dataset_env_spec,
        )
    except (DatasetError, ValueError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    where = ds.spec.data_path
    print(f"Minari dataset {ds.spec.dataset_id}: {ds.total_episodes} episodes, {ds.total_steps} steps at {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
