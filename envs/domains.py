"""Each domain's task names, what tells a checkpoint's domain where its record does not
(dm_jax.agent.checkpoint_domains): Meta-World's 50 tasks and the maze's scenes."""

from __future__ import annotations

import functools


@functools.cache
def task_domains() -> dict[str, frozenset[str]]:
    from .maze.splits import SPLITS
    from .metaworld.registry import ALL_TASKS

    return {"metaworld": frozenset(ALL_TASKS), "maze": frozenset(n for split in SPLITS.values() for n in split)}
