"""Maze env throughput: batched steps including the 224x224 render (a benchmark, not a test).

    python bench/maze_render.py --quick                                  # CPU, a minute
    python bench/maze_render.py --jemalloc --out maze_cpu.json           # CPU, all sizes
    python bench/maze_render.py --out maze_gpu.json                      # GPU

Each row is one batch size: a jitted, state-donating `vmap(env.step)` over the four eval
scenes mixed in one batch, with random forward/turn actions (no STOP, so no episode ends
and every env renders every step), timed over whole steps until the frames are on the
device. Beside it: the renderer alone (vmap(env.render) at the same poses), the peak host
RSS and, where the device reports it, the device's bytes in use. A size whose estimated
memory does not fit is skipped (and so is one that fails to allocate), and recorded so.
Reset cost is measured once, at --reset-batch envs; the larger batches tile those
episodes (a step costs the same whichever episode it is in).

CPU notes (docs/maze.md): XLA_FLAGS=--xla_cpu_use_fusion_emitters=false is set here on a
host without an NVIDIA device, unless XLA_FLAGS already says otherwise (2x on this
renderer; a CUDA jaxlib refuses the flag); --jemalloc re-runs the script with
jemalloc preloaded and MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1,retain:true, which
keeps the large frame buffers mapped between calls instead of page-faulting them anew
(Debian: apt-get install libjemalloc2). Needs only jax, flax and numpy (and scipy, which
jax itself depends on).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time

_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _gpu_host() -> bool:
    """Decided before jax starts: a CUDA build of jaxlib (0.11.2 on the GPU machine) aborts
    on the CPU-only flag ("Unknown flag in XLA_FLAGS"), so it is set on CPU hosts only."""
    platforms = os.environ.get("JAX_PLATFORMS", "")
    if platforms:
        return "cpu" not in platforms.split(",")[0]
    return os.path.exists("/dev/nvidiactl") or os.path.exists("/dev/nvidia0")


if not _gpu_host() and "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

_JEMALLOC_PATHS = (
    "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2",
    "/usr/lib/aarch64-linux-gnu/libjemalloc.so.2",
    "/usr/lib64/libjemalloc.so.2",
    "/usr/lib/libjemalloc.so.2",
)
_MALLOC_CONF = "dirty_decay_ms:-1,muzzy_decay_ms:-1,retain:true"

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from envs.maze import MazeEnv, scene_names  # noqa: E402

ALL_SIZES = (1, 4, 16, 64, 256, 1024, 4096, 16384, 65536)
QUICK_SIZES = (1, 16, 256, 1024)
# Live bytes per env during a step: old and new frame (150 KB each), the uint32 frame
# before its byte conversion and its byte view (200 KB each), the distance field (51 KB),
# with a margin for the per-column arrays.
BYTES_PER_ENV = 850_000


def _maybe_reexec_with_jemalloc() -> None:
    if "jemalloc" in os.environ.get("LD_PRELOAD", ""):
        return
    lib = next((p for p in _JEMALLOC_PATHS if os.path.exists(p)), None)
    if lib is None:
        print(
            "--jemalloc: no libjemalloc.so.2 found (apt-get install libjemalloc2); running without it", file=sys.stderr
        )
        return
    env = dict(os.environ, LD_PRELOAD=lib, MALLOC_CONF=_MALLOC_CONF)
    os.execve(sys.executable, [sys.executable] + sys.argv, env)


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


def device_memory() -> dict | None:
    stats = jax.devices()[0].memory_stats()
    if not stats:
        return None
    return {k: int(stats[k]) for k in ("bytes_in_use", "peak_bytes_in_use", "bytes_limit") if k in stats}


def memory_budget() -> int:
    """Bytes a batch may use: the device's free memory, or on CPU 70% of MemAvailable."""
    stats = device_memory()
    if stats and "bytes_limit" in stats:
        return int(0.9 * (stats["bytes_limit"] - stats.get("bytes_in_use", 0)))
    with open("/proc/meminfo") as f:
        avail = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable"))
    return int(0.7 * avail)


def timed(fn, calls: int, repeats: int, block_each: bool) -> list[float]:
    """Seconds per call over `repeats` rounds of `calls` calls each. Chained calls (each
    step consumes the last state) block once per round, so dispatch overlaps compute as in
    a real rollout; independent ones block on every call."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            y = fn()
            if block_each:
                jax.block_until_ready(y)
        jax.block_until_ready(y)
        out.append((time.perf_counter() - t0) / calls)
    return out


def calls_for(seconds_per_call: float, target: float) -> int:
    return int(min(200, max(3, target / max(seconds_per_call, 1e-6))))


def measure_batch(row: dict, step, render, base, r: int, target: float, repeats: int) -> None:
    """Times one batch size, row["batch"] envs tiled from the `r` reset episodes in `base`:
    the jitted `step` under random forward/turn actions, then `render` alone at the final
    poses. Fills `row` as it goes, so a size that fails to allocate part way keeps what it
    measured before."""
    b = row["batch"]
    idx = jnp.arange(b) % r
    state = jax.tree.map(lambda x: x[idx], base)
    p_actions = jnp.array([0.0, 0.7, 0.15, 0.15])
    actions = jax.random.choice(jax.random.key(b), 4, (64, b), p=p_actions).astype(jnp.int32)
    t0 = time.perf_counter()
    state = jax.block_until_ready(step(state, actions[0]))
    row["step_compile_s"] = time.perf_counter() - t0
    i = 0

    def one_step():
        nonlocal state, i
        i += 1
        state = step(state, actions[i % 64])
        return state.obs

    calls = calls_for(min(timed(one_step, 1, 2, True)), target)
    step_s = timed(one_step, calls, repeats, False)
    pos, yaw, sc = state.pos, state.yaw, state.scene
    jax.block_until_ready(render(sc, pos, yaw))
    render_s = timed(lambda: render(sc, pos, yaw), calls, repeats, True)
    row.update(
        step_fps=b / statistics.median(step_s),
        step_fps_best=b / min(step_s),
        render_fps=b / statistics.median(render_s),
        render_fps_best=b / min(render_s),
        ms_per_step=statistics.median(step_s) * 1e3,
        calls_per_round=calls,
        peak_rss_bytes=peak_rss_bytes(),
        device_memory=device_memory(),
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python bench/maze_render.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python bench/maze_render.py --quick",
    )
    parser.add_argument("--sizes", type=int, nargs="+", help=f"batch sizes (default {ALL_SIZES})")
    parser.add_argument("--quick", action="store_true", help=f"sizes {QUICK_SIZES}, shorter timing")
    parser.add_argument("--reset-batch", type=int, default=64, help="distinct episodes reset (and timed)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--jemalloc", action="store_true", help="re-run with jemalloc preloaded (CPU)")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args()
    if args.jemalloc:
        _maybe_reexec_with_jemalloc()
    sizes = args.sizes or (QUICK_SIZES if args.quick else ALL_SIZES)
    target = 0.5 if args.quick else 1.5  # seconds per timing round

    device = jax.devices()[0]
    env = MazeEnv.from_names(scene_names("eval"))
    n_scenes = len(env.names)

    # Distinct episodes, reset once and timed; bigger batches tile them.
    r = args.reset_batch
    reset = jax.jit(jax.vmap(env.reset))
    keys = jax.random.split(jax.random.key(0), r)
    scenes = jnp.arange(r, dtype=jnp.int32) % n_scenes
    difficulty = jnp.full((r,), 3, jnp.int32)
    t0 = time.perf_counter()
    base = jax.block_until_ready(reset(keys, scenes, difficulty))
    reset_compile_s = time.perf_counter() - t0
    reset_s = min(timed(lambda: reset(keys, scenes, difficulty), 1, 2, True))

    step = jax.jit(jax.vmap(env.step), donate_argnums=0)
    render = jax.jit(jax.vmap(env.render))
    rows = []
    load_before = os.getloadavg()
    print(
        f"device: {device.device_kind} ({device.platform}); XLA_FLAGS={os.environ.get('XLA_FLAGS')!r}; "
        f"LD_PRELOAD={os.environ.get('LD_PRELOAD', '')!r}; load average {load_before[0]:.2f}"
    )
    print(f"reset: {r} envs in {reset_s:.3f} s = {reset_s / r * 1e3:.2f} ms/env (compile {reset_compile_s:.1f} s)")
    header = (
        f"{'batch':>7} {'step frames/s':>14} {'render frames/s':>16} {'ms/step':>9} "
        f"{'peak RSS GB':>12} {'device peak GB':>15}"
    )
    print(header)
    for b in sizes:
        row = {"batch": b}
        need = b * BYTES_PER_ENV
        if need > memory_budget():
            row["skipped"] = f"needs ~{need / 2**30:.1f} GiB, more than this machine has free"
            rows.append(row)
            print(f"{b:>7} skipped: {row['skipped']}")
            continue
        try:
            measure_batch(row, step, render, base, r, target, args.repeats)
        except Exception as e:  # an allocation failure skips the size, anything else is a bug
            if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower():
                raise
            row["skipped"] = f"allocation failed: {str(e).splitlines()[0][:200]}"
            rows.append(row)
            print(f"{b:>7} skipped: {row['skipped']}")
            continue
        rows.append(row)
        dev = row["device_memory"]
        dev_gb = f"{dev['peak_bytes_in_use'] / 2**30:15.2f}" if dev and "peak_bytes_in_use" in dev else f"{'-':>15}"
        print(
            f"{b:>7} {row['step_fps']:>14.0f} {row['render_fps']:>16.0f} {row['ms_per_step']:>9.2f} "
            f"{row['peak_rss_bytes'] / 2**30:>12.2f} {dev_gb}",
            flush=True,
        )

    result = {
        "benchmark": "maze_render",
        "device": f"{device.device_kind} ({device.platform})",
        "devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "host": platform.node(),
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "ld_preload": os.environ.get("LD_PRELOAD", ""),
        "malloc_conf": os.environ.get("MALLOC_CONF", ""),
        "image": list(env.config.obs_shape),
        "scenes": list(env.names),
        "reset": {"batch": r, "seconds": reset_s, "ms_per_env": reset_s / r * 1e3, "compile_s": reset_compile_s},
        "timing": "median of --repeats rounds (best also given); frames/s = batch / seconds per step",
        "rows": rows,
        "peak_rss_bytes": peak_rss_bytes(),
        # Other processes on the machine slow a CPU run: the 1-minute load before and after.
        "loadavg_1min": [load_before[0], os.getloadavg()[0]],
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
