"""The Meta-World task registry: the 50 v3 task names, the benchmark sets, and each task's
text description (the Phase II prompt, docs/design.md, Prompts).

    resolve(["ML10", "reach-v3"])   -> the task names, in set order, deduplicated
    DESCRIPTIONS["reach-v3"]        -> "reach a goal position"

The set lists are those of `metaworld.env_dict` (a test checks they agree); the names are
spelled out here so that a reader finds every task in one file.
"""

from __future__ import annotations

from collections.abc import Iterable

ALL_TASKS = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "hand-insert-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-open-v3",
    "faucet-close-v3",
    "hammer-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "pick-place-wall-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "plate-slide-v3",
    "plate-slide-side-v3",
    "plate-slide-back-v3",
    "plate-slide-back-side-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "soccer-v3",
    "stick-push-v3",
    "stick-pull-v3",
    "push-v3",
    "push-wall-v3",
    "push-back-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-open-v3",
    "window-close-v3",
)

# The 5 held-out tasks of ML45 (DualMind's few-shot tasks: docs/design.md, Data protocol).
ML45_TEST = ("bin-picking-v3", "box-close-v3", "hand-insert-v3", "door-lock-v3", "door-unlock-v3")
ML45_TRAIN = tuple(t for t in ALL_TASKS if t not in ML45_TEST)
ML10_TRAIN = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "sweep-v3",
    "basketball-v3",
)
ML10_TEST = ("drawer-open-v3", "door-close-v3", "shelf-place-v3", "sweep-into-v3", "lever-pull-v3")
MT10 = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

SETS = {
    "ML45": ML45_TRAIN,
    "ML45-train": ML45_TRAIN,
    "ML45-test": ML45_TEST,
    "ML10": ML10_TRAIN + ML10_TEST,
    "ML10-train": ML10_TRAIN,
    "ML10-test": ML10_TEST,
    "MT10": MT10,
    "MT50": ALL_TASKS,
}

# One instruction per task, in the imperative (what the Phase II text encoder reads).
DESCRIPTIONS = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "grasp the puck from one bin and place it into the other bin",
    "box-close-v3": "grasp the cover and close the box with it",
    "button-press-topdown-v3": "press a button from the top",
    "button-press-topdown-wall-v3": "bypass a wall and press a button from the top",
    "button-press-v3": "press a button",
    "button-press-wall-v3": "bypass a wall and press a button",
    "coffee-button-v3": "push a button on the coffee machine",
    "coffee-pull-v3": "pull a mug from the coffee machine",
    "coffee-push-v3": "push a mug under the coffee machine",
    "dial-turn-v3": "rotate a dial 180 degrees",
    "disassemble-v3": "pick the nut out of the peg",
    "door-close-v3": "close a door with a revolving joint",
    "door-lock-v3": "lock the door by rotating the lock clockwise",
    "door-open-v3": "open a door with a revolving joint",
    "door-unlock-v3": "unlock the door by rotating the lock counter-clockwise",
    "hand-insert-v3": "insert the gripper into a hole",
    "drawer-close-v3": "push and close a drawer",
    "drawer-open-v3": "open a drawer",
    "faucet-open-v3": "rotate the faucet counter-clockwise",
    "faucet-close-v3": "rotate the faucet clockwise",
    "hammer-v3": "hammer a screw on the wall",
    "handle-press-side-v3": "press a handle down sideways",
    "handle-press-v3": "press a handle down",
    "handle-pull-side-v3": "pull a handle up sideways",
    "handle-pull-v3": "pull a handle up",
    "lever-pull-v3": "pull a lever down 90 degrees",
    "pick-place-wall-v3": "pick a puck, bypass a wall and place the puck",
    "pick-out-of-hole-v3": "pick up a puck from a hole",
    "pick-place-v3": "pick and place a puck to a goal",
    "plate-slide-v3": "slide a plate into a cabinet",
    "plate-slide-side-v3": "slide a plate into a cabinet sideways",
    "plate-slide-back-v3": "get a plate from the cabinet",
    "plate-slide-back-side-v3": "get a plate from the cabinet sideways",
    "peg-insert-side-v3": "insert a peg sideways",
    "peg-unplug-side-v3": "unplug a peg sideways",
    "soccer-v3": "kick a soccer ball into the goal",
    "stick-push-v3": "grasp a stick and push a box using the stick",
    "stick-pull-v3": "grasp a stick and pull a box with the stick",
    "push-v3": "push the puck to a goal",
    "push-wall-v3": "bypass a wall and push a puck to a goal",
    "push-back-v3": "push the puck back to a goal",
    "reach-v3": "reach a goal position",
    "reach-wall-v3": "bypass a wall and reach a goal",
    "shelf-place-v3": "pick and place a puck onto a shelf",
    "sweep-into-v3": "sweep a puck into a hole",
    "sweep-v3": "sweep a puck off the table",
    "window-open-v3": "push and open a window",
    "window-close-v3": "push and close a window",
}


class UnknownTaskError(ValueError):
    pass


def resolve(names: Iterable[str] | str) -> tuple[str, ...]:
    """Task or set names -> task names (sets expanded, order kept, duplicates dropped).

    A name without the `-v3` suffix is accepted ("reach" = "reach-v3").
    """
    if isinstance(names, str):
        names = [n for n in names.replace(",", " ").split() if n]
    out: list[str] = []
    for name in names:
        if name in SETS:
            tasks = SETS[name]
        elif name in DESCRIPTIONS:
            tasks = (name,)
        elif f"{name}-v3" in DESCRIPTIONS:
            tasks = (f"{name}-v3",)
        else:
            raise UnknownTaskError(
                f"unknown Meta-World task or set {name!r}. Sets: {', '.join(SETS)}. Tasks: {', '.join(ALL_TASKS)}"
            )
        out.extend(t for t in tasks if t not in out)
    if not out:
        raise UnknownTaskError("no Meta-World task given")
    return tuple(out)
