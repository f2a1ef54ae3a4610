"""`python -m envs.maze`: list the scene splits; `--split S` prints every name of a split,
`--map NAME` prints a scene's layout (# wall, . room, , corridor, D door, P poster),
`--expert N` measures the expert's SR/SPL over N episodes per eval scene and difficulty."""

from __future__ import annotations

import argparse

from cmdline import enable_for_cli, examples
from cmdline.argtypes import int_at_least

from . import splits


def _summary() -> str:
    lines = []
    for split, names in splits.SPLITS.items():
        if split == "train":
            parts = ", ".join(f"train-{f}-000..{n - 1:03d} ({n})" for f, n in splits.TRAIN_COUNTS.items())
            lines.append(f"{split} ({len(names)} scenes): {parts}")
        else:
            lines.append(f"{split} ({len(names)} scenes): {', '.join(names)}")
    return "\n".join(lines)


def _map(name: str) -> str:
    from . import textures
    from .layout import generate
    from .scene import build

    scene = build(name)
    lay = generate(splits.scene_seed(name), splits.family_of(name))
    rows = []
    for y in range(scene.walls.shape[0] - 1, -1, -1):  # +y up, as seen from above
        row = ""
        for x in range(scene.walls.shape[1]):
            if scene.walls[y, x]:
                poster = ((scene.face_tex[y, x] >= textures.POSTER_BASE) & (scene.face_tex[y, x] < textures.DOOR)).any()
                row += "P" if poster else "#"
            else:
                row += {"room": ".", "corridor": ",", "door": "D"}[lay.kinds[scene.region[y, x]]]
        rows.append(row)
    return "\n".join(rows)


def _expert(episodes: int, split: str, out: str | None) -> None:
    import json

    from .config import MazeConfig
    from .env import MazeEnv
    from .expert import evaluate

    env = MazeEnv.from_split(split, MazeConfig(render_obs=False))
    table = evaluate(env, episodes)
    print(f"expert on {split} ({', '.join(env.names)}), {episodes} episodes per scene x difficulty")
    print(
        f"{'difficulty':<10} {'episodes':>8} {'SR':>6} {'SPL':>6} {'steps':>6} "
        f"{'l (m)':>6} {'p (m)':>6} {'p/covered':>9}"
    )
    for d, r in table.items():
        print(
            f"{d:<10} {r['episodes']:>8} {r['success_rate']:>6.3f} {r['spl']:>6.3f} {r['mean_steps']:>6.1f} "
            f"{r['mean_geodesic_m']:>6.2f} {r['mean_path_m']:>6.2f} {r['path_ratio']:>9.3f}"
        )
    if out:
        with open(out, "w") as f:
            json.dump({"split": split, "scenes": list(env.names), "seed": 0, "table": table}, f, indent=2)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m envs.maze",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("python -m envs.maze --map Convoy", "python -m envs.maze --expert 20 --out expert.json"),
    )
    parser.add_argument("--split", choices=sorted(splits.SPLITS), help="print every scene name of a split")
    parser.add_argument("--map", metavar="NAME", help="print the layout of a scene")
    parser.add_argument(
        "--expert", type=int_at_least(1), metavar="N", help="expert SR/SPL, N episodes per scene x difficulty"
    )
    parser.add_argument("--expert-split", default="eval", help="the split --expert runs on")
    parser.add_argument("--out", help="with --expert: write the table as JSON here")
    args = parser.parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    if args.expert:
        _expert(args.expert, args.expert_split, args.out)
    elif args.map:
        print(_map(args.map))
    elif args.split:
        print("\n".join(splits.scene_names(args.split)))
    else:
        print(_summary())


if __name__ == "__main__":
    main()
