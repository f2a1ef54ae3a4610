"""bench/memory.py: the process-tree memory the benchmarks report beside their speeds."""

import os
import subprocess
import sys
import time

import pytest

from bench.memory import TreeMemory, _status_kb, descendants, process_peak_rss_mb

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux /proc")

# A child that starts a grandchild; the grandchild holds 200 MB (pages touched) for a while.
_GRANDCHILD = "b = bytearray(200 * 2**20); import time; print('ready', flush=True); time.sleep(1.0)"
_CHILD = (f"import subprocess, sys; p = subprocess.Popen([sys.executable, '-c', {_GRANDCHILD!r}]); "
          "sys.exit(p.wait())")


def test_tree_memory_counts_a_grandchilds_memory():
    alone_mb = _status_kb("self", "VmRSS") / 1024
    with TreeMemory(interval=0.05) as mem:
        child = subprocess.Popen([sys.executable, "-c", _CHILD])
        deadline = time.time() + 20
        while len(descendants(os.getpid())) < 2 and time.time() < deadline:
            time.sleep(0.02)
        assert child.pid in descendants(os.getpid())
        child.wait(timeout=30)
    out = mem.summary()
    main = process_peak_rss_mb()
    assert out["tree_max_procs"] >= 3  # this process, the child, the grandchild
    # the grandchild's 200 MB were seen on top of this process (which alone has not grown by them)
    assert out["tree_rss_peak_mb"] >= alone_mb + 190
    assert out["tree_hwm_sum_mb"] >= out["tree_rss_peak_mb"] - 1
    assert out["tree_hwm_sum_mb"] >= main + 190


def test_tree_memory_of_a_lone_process_is_its_own():
    with TreeMemory(interval=0.05) as mem:
        time.sleep(0.1)
    out = mem.summary()
    assert out["tree_max_procs"] == 1
    assert out["tree_rss_peak_mb"] <= process_peak_rss_mb() + 1
