"""Scene names, their splits, and the stable seed each name's maze is generated from.

The maze stands in for Habitat ImageNav, so its scene names mirror the paper's (A.3, A.5):
- "eval":     the four evaluation scenes, Convoy, Beach, Cooperstown, Eagerville;
- "heldout":  the five out-of-distribution Gibson scenes, Goffs, Hominy, Hillsdale,
              Micanopy, Rosser;
- "train":    a training pool with the original's counts, 72 Gibson + 61 MP3D + 800 HM3D
              scenes, named train-gibson-000..071, train-mp3d-000..060, train-hm3d-000..799.
The original's real Gibson/MP3D/HM3D names are not needed: only the counts and the
dataset family (which sets the layout style, see layout.py) carry over. The training
pool is disjoint from the eval and held-out scenes.

A name's seed is the first 8 bytes of its SHA-256, never Python's hash() (salted per
process), so a scene is the same maze on every machine and in every run.
"""

from __future__ import annotations

import hashlib

EVAL_SCENES = ("Convoy", "Beach", "Cooperstown", "Eagerville")
HELDOUT_SCENES = ("Goffs", "Hominy", "Hillsdale", "Micanopy", "Rosser")
TRAIN_COUNTS = {"gibson": 72, "mp3d": 61, "hm3d": 800}


def _train_names() -> tuple[str, ...]:
    return tuple(f"train-{family}-{i:03d}" for family, n in TRAIN_COUNTS.items() for i in range(n))


SPLITS: dict[str, tuple[str, ...]] = {
    "eval": EVAL_SCENES,
    "heldout": HELDOUT_SCENES,
    "train": _train_names(),
}
_SPLIT_OF = {name: split for split, names in SPLITS.items() for name in names}


def _valid_names_text() -> str:
    ranges = ", ".join(f"train-{f}-000..{n - 1:03d}" for f, n in TRAIN_COUNTS.items())
    return f"eval: {', '.join(EVAL_SCENES)}; heldout: {', '.join(HELDOUT_SCENES)}; train: {ranges}"


def scene_names(split: str) -> tuple[str, ...]:
    """All scene names of a split ("eval", "heldout" or "train"), in a fixed order."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; splits are {', '.join(SPLITS)}")
    return SPLITS[split]


def split_of(name: str) -> str:
    """The split a scene belongs to; a ValueError listing the valid names otherwise."""
    try:
        return _SPLIT_OF[name]
    except KeyError:
        raise ValueError(f"unknown maze scene {name!r}. Valid scenes: {_valid_names_text()}") from None


def family_of(name: str) -> str:
    """The dataset family whose layout style a scene uses: gibson, mp3d or hm3d.
    The eval and held-out scenes are Gibson scenes in the original."""
    split_of(name)
    return name.split("-")[1] if name.startswith("train-") else "gibson"


def scene_seed(name: str) -> int:
    """A stable 64-bit seed for a scene name."""
    split_of(name)
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "little")
