"""Atomic JSON results for the benchmarks: each write goes to a temporary file next to the
target and is moved over it with os.replace, so a run killed at any moment (a `timeout`,
a lost machine) leaves either the previous complete file or the new one, never a
half-written one. The benchmarks call it after every finished row."""

from __future__ import annotations

import json
import os
import threading

_lock = threading.Lock()  # rows may finish on several threads


def write_json(path: str | None, obj) -> None:
    if not path:
        return
    with _lock:
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1, default=str)
        os.replace(tmp, path)
