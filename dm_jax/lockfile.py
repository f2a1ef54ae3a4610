"""One live holder of a directory at a time: an flock on a lock file that names its holder.

    lock = ExclusiveLock(root / ".writer.lock")   # LockHeld if another process holds it
    ...
    lock.release()                                 # or `with ExclusiveLock(...):`

The lock is the kernel's (flock, non-blocking), so it dies with its process: a crashed or
killed holder leaves no stale lock. While held, the file records the holder (pid, host,
command line, start time; one JSON line) so that a refusal names who holds the directory;
the record is only informative, the flock alone decides. The dataset writer
(dm_jax/data/episodes.py) and the training loop (train/loop.py) hold their directories
through it.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path


class LockHeld(ValueError):
    """Another process holds the lock: `path` and `holder`, its record as one line."""

    def __init__(self, path: Path, holder: str, message: str | None = None):
        super().__init__(message or f"{path}: held by {holder}")
        self.path, self.holder = path, holder


def describe(record: dict) -> str:
    """A holder's record as one line: 'pid 12 on host: python -m x --flag (since ...)'."""
    command = " ".join(record.get("argv") or ())
    if len(command) > 300:
        command = command[:300] + " …"
    return f"pid {record.get('pid')} on {record.get('host')}: {command} (since {record.get('since')})"


def _holder(path: Path) -> str:
    try:
        return describe(json.loads(path.read_text()))
    except (OSError, ValueError, AttributeError):  # between its flock and its record, or an old empty file
        return "another process (no record of it)"


class ExclusiveLock:
    """Holds `path` (created if missing) until `release()`; raises LockHeld at once if another
    process, or another open of it in this one, holds it."""

    def __init__(self, path):
        self.path = Path(path)
        self._file = open(self.path, "a")
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._file.close()
            raise LockHeld(self.path, _holder(self.path)) from None
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "argv": list(getattr(sys, "orig_argv", sys.argv)),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        self._file.truncate(0)
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    @property
    def held(self) -> bool:
        return not self._file.closed

    def release(self) -> None:
        if self.held:
            self._file.truncate(0)  # the record goes with the lock
            fcntl.flock(self._file, fcntl.LOCK_UN)
            self._file.close()

    def __enter__(self) -> ExclusiveLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()
