"""The task families, one file each; importing this package registers every ported task.

    task = make("pick-place-v3")     # a fresh Task object (its model index is set on load)

Every module in this folder is imported (except `common`), so a new family file only has
to define its classes with `@register`.
"""

from __future__ import annotations

import importlib
import pkgutil

from ..registry import ALL_TASKS, resolve
from ..task import TASK_CLASSES, Task

for _mod in pkgutil.iter_modules(__path__):
    if _mod.name != "common":
        importlib.import_module(f"{__name__}.{_mod.name}")


def ported() -> tuple[str, ...]:
    """The task names that have a port, in registry order."""
    return tuple(t for t in ALL_TASKS if t in TASK_CLASSES)


def make(name: str) -> Task:
    """A fresh Task object for a task name (the `-v3` suffix may be left out)."""
    (name,) = resolve([name])  # unknown names: an error listing the valid ones
    if name not in TASK_CLASSES:
        raise ValueError(f"Meta-World task {name!r} has no port yet; ported: {', '.join(ported())}")
    return TASK_CLASSES[name]()
