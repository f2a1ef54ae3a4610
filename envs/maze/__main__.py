"""`python -m envs.maze`: list the scene splits; `--split S` prints every name of a split,
`--map NAME` prints a scene's layout (# wall, . room, , corridor, D door, P poster)."""

from __future__ import annotations

import argparse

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
                poster = ((scene.face_tex[y, x] >= textures.POSTER_BASE)
                          & (scene.face_tex[y, x] < textures.DOOR)).any()
                row += "P" if poster else "#"
            else:
                row += {"room": ".", "corridor": ",", "door": "D"}[lay.kinds[scene.region[y, x]]]
        rows.append(row)
    return "\n".join(rows)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m envs.maze", description=__doc__)
    parser.add_argument("--split", choices=sorted(splits.SPLITS), help="print every scene name of a split")
    parser.add_argument("--map", metavar="NAME", help="print the layout of a scene")
    args = parser.parse_args(argv)
    if args.map:
        print(_map(args.map))
    elif args.split:
        print("\n".join(splits.scene_names(args.split)))
    else:
        print(_summary())


if __name__ == "__main__":
    main()
