"""Host memory of a benchmark's whole process tree: the main process and every process it started
(render workers, a farm's children). `ru_maxrss` of the main process alone misses the workers,
which on the GPU machine's OpenGL route are 12-24 processes holding a MuJoCo model and an EGL
context each.

`TreeMemory` samples the tree on a helper thread while a block runs and reports two figures:

- `tree_rss_peak_mb`: the largest sum of the processes' current RSS seen at one sample (a lower
  bound of the true simultaneous peak: a spike between two samples is missed);
- `tree_hwm_sum_mb`: the sum over every process seen of its own peak RSS (/proc VmHWM, an upper
  bound: the processes' peaks need not coincide).

Both count pages shared between processes (the interpreter, libraries, shared memory) once per
process. Linux /proc only; elsewhere the figures are None.

    with TreeMemory() as mem:
        run_the_benchmark()
    row.update(mem.summary())
"""

from __future__ import annotations

import os
import threading


def _status_kb(pid: int | str, field: str) -> int | None:
    """A `/proc/<pid>/status` field in kB (VmRSS, VmHWM), or None if the process is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def process_peak_rss_mb(pid: int | None = None) -> float | None:
    """One process's peak RSS in MB (/proc VmHWM; where there is no /proc, psutil's current RSS)."""
    kb = _status_kb(pid or "self", "VmHWM")
    if kb is not None:
        return kb / 1024
    try:
        import psutil

        return psutil.Process(pid or os.getpid()).memory_info().rss / 2**20
    except Exception:  # noqa: BLE001 (informational only)
        return None


def descendants(root: int) -> list[int]:
    """Every live process below `root` in the process tree (children, their children, ...)."""
    children: dict[int, list[int]] = {}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return []
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        # the command name (field 2) is in parentheses and may hold spaces: ppid follows the last ')'
        ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
        children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


class TreeMemory:
    """Samples the RSS of this process and its descendants every `interval` seconds while the
    `with` block runs (and once at its start and end); see the module's docstring."""

    def __init__(self, interval: float = 0.25):
        self.interval = interval
        self.root = os.getpid()
        self.available = os.path.isdir(f"/proc/{self.root}")
        self.rss_peak_kb = 0
        self.hwm_kb: dict[int, int] = {}  # the last VmHWM read of every process seen
        self.max_procs = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def sample(self) -> None:
        if not self.available:
            return
        pids = [self.root] + descendants(self.root)
        total, alive = 0, 0
        for pid in pids:
            rss = _status_kb(pid, "VmRSS")
            if rss is None:
                continue
            alive += 1
            total += rss
            hwm = _status_kb(pid, "VmHWM")
            if hwm is not None:
                self.hwm_kb[pid] = max(hwm, self.hwm_kb.get(pid, 0))
        self.rss_peak_kb = max(self.rss_peak_kb, total)
        self.max_procs = max(self.max_procs, alive)

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def __enter__(self) -> TreeMemory:
        self.sample()
        self._thread = threading.Thread(target=self._run, name="tree-memory", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.sample()

    def summary(self) -> dict:
        if not self.available:
            return dict(tree_rss_peak_mb=None, tree_hwm_sum_mb=None, tree_max_procs=None)
        return dict(
            tree_rss_peak_mb=self.rss_peak_kb / 1024,
            tree_hwm_sum_mb=sum(self.hwm_kb.values()) / 1024,
            tree_max_procs=self.max_procs,
        )
