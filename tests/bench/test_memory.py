"""bench/memory.py: the process-tree memory the benchmarks report beside their speeds."""

import json
import os
import subprocess
import sys

import pytest

from bench.memory import TreeMemory, _status_kb, descendants, process_peak_rss_mb

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux /proc")

# A child that starts a grandchild; the grandchild holds 200 MB (pages touched) until its stdin closes.
_GRANDCHILD = "import sys; b = bytearray(200 * 2**20); print('ready', flush=True); sys.stdin.read()"
_CHILD = f"import subprocess, sys; p = subprocess.Popen([sys.executable, '-c', {_GRANDCHILD!r}]); sys.exit(p.wait())"


def test_tree_memory_counts_a_grandchilds_memory():
    """Sampled while the grandchild is known to hold its memory (it said so, and waits to be
    let go): what the sampler's thread sees on its own schedule only adds to it."""
    alone_mb = _status_kb("self", "VmRSS") / 1024
    with TreeMemory(interval=0.05) as mem:
        child = subprocess.Popen(
            [sys.executable, "-c", _CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        assert child.stdout.readline().strip() == "ready"  # (the grandchild's, through the shared pipe)
        assert child.pid in descendants(os.getpid()) and len(descendants(os.getpid())) >= 2
        mem.sample()
        child.stdin.close()  # the grandchild's stdin too: it exits
        child.wait(timeout=60)
    out = mem.summary()
    main = process_peak_rss_mb()
    assert out["tree_max_procs"] >= 3  # this process, the child, the grandchild
    # the grandchild's 200 MB were seen on top of this process (which alone has not grown by them)
    assert out["tree_rss_peak_mb"] >= alone_mb + 190
    assert out["tree_hwm_sum_mb"] >= out["tree_rss_peak_mb"] - 1
    assert out["tree_hwm_sum_mb"] >= main + 190


_LONE = (
    "import json, time; from bench.memory import TreeMemory, process_peak_rss_mb\n"
    "with TreeMemory(interval=0.05) as mem:\n    time.sleep(0.1)\n"
    "print(json.dumps(dict(mem.summary(), own_peak_mb=process_peak_rss_mb())))"
)


def test_tree_memory_of_a_lone_process_is_its_own():
    # (in a fresh interpreter: this one may hold children of earlier tests, render workers)
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    res = subprocess.run(
        [sys.executable, "-c", _LONE],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=repo),
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.splitlines()[-1])
    assert out["tree_max_procs"] == 1
    assert out["tree_rss_peak_mb"] <= out["own_peak_mb"] + 1
