"""Meta-World env steps/s on three backends (a benchmark, not a test): state only, no
rendering, random actions in [-1, 1] (the same physics work per step as a policy's).

    # CPU, tiny:
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python bench/metaworld_step.py \
        --tasks reach-v3 --batch 8 --steps 5 --native-batch 1 8 --out /tmp/mw.json
    # GPU (one H100), all ported tasks, about 6 minutes (no new row after 330 s):
    python bench/metaworld_step.py --quick --out bench_metaworld.json

Rows:
  metaworld  upstream `env.step` in a Python loop, one process (the reference's speed)
  native     NativeEnv (MuJoCo C), threads=1 and threads=all cores, at --native-batch sizes
  mjx        MjxEnv (adapted model, jit(vmap) step) at --batch sizes; compile time (the
             first call) is reported apart from the timed steps
Every speed figure comes with the peak host RSS (MB) so far and, for mjx, the device's
peak bytes in use (jax.devices()[0].memory_stats(), when the backend reports it).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KB


def device_peak() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 (CPU backends may not implement it)
        return None
    return None if not stats else int(stats.get("peak_bytes_in_use", 0)) or None


def variations(name: str, n: int) -> np.ndarray:
    from envs.metaworld.reference import eval_rand_vecs

    rv = eval_rand_vecs()[name]
    return rv[np.arange(n) % len(rv)]


def bench_metaworld(name: str, steps: int) -> dict:
    from envs.metaworld.reference import ReferenceEnv

    ref = ReferenceEnv(name, variations(name, 1)[0])
    ref.reset()
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    t = time.perf_counter()
    for k in range(steps):
        ref.step(acts[k])
    dt = time.perf_counter() - t
    ref.close()
    return dict(backend="metaworld", task=name, batch=1, threads=1, steps=steps,
                steps_per_s=steps / dt, rss_mb=rss_mb())


def bench_native(name: str, batch: int, threads: int, steps: int) -> dict:
    from envs.metaworld.native import NativeEnv

    env = NativeEnv(name, batch, stop_on_success=False, threads=threads, max_steps=10**9)
    state = env.reset(variations(name, batch))
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps + 1, batch, 4)).astype(np.float32)
    state = env.step(state, acts[0])  # warm the jitted obs/reward functions
    jax.block_until_ready(state.obs)
    t = time.perf_counter()
    for k in range(steps):
        state = env.step(state, acts[k + 1])
    jax.block_until_ready(state.obs)
    dt = time.perf_counter() - t
    env.close()
    return dict(backend="native", task=name, batch=batch, threads=env.threads, steps=steps,
                steps_per_s=batch * steps / dt, rss_mb=rss_mb())


def bench_mjx(name: str, batch: int, steps: int, options) -> dict:
    from envs.metaworld.mjx_backend import MjxEnv

    t = time.perf_counter()
    env = MjxEnv(name, batch, stop_on_success=False, max_steps=10**9, options=options)
    build = time.perf_counter() - t
    rv = variations(name, batch)
    t = time.perf_counter()
    state = env.reset(rv)
    jax.block_until_ready(state.obs)
    reset_first = time.perf_counter() - t
    rng = np.random.default_rng(0)
    acts = jax.numpy.asarray(rng.uniform(-1, 1, (steps + 1, batch, 4)).astype(np.float32))
    step = jax.jit(jax.vmap(env.step_one), donate_argnums=0)  # the state's buffers are reused
    t = time.perf_counter()
    state = step(state, acts[0])
    jax.block_until_ready(state.obs)
    step_first = time.perf_counter() - t
    t = time.perf_counter()
    for k in range(steps):
        state = step(state, acts[k + 1])
    jax.block_until_ready(state.obs)
    dt = time.perf_counter() - t
    return dict(backend="mjx", task=name, batch=batch, threads=None, steps=steps,
                steps_per_s=batch * steps / dt, step_ms=1e3 * dt / steps,
                compile_reset_s=reset_first, compile_step_s=step_first, build_s=build,
                contacts=int(env._data0.contact.dist.shape[0]),
                rss_mb=rss_mb(), device_peak_bytes=device_peak())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="*", default=None, help="task names or sets (default: the ported tasks)")
    p.add_argument("--batch", nargs="*", type=int, default=[1024, 4096], help="MJX batch sizes")
    p.add_argument("--native-batch", nargs="*", type=int, default=[1, 16, 64, 256])
    p.add_argument("--steps", type=int, default=20, help="timed env steps per row")
    p.add_argument("--metaworld-steps", type=int, default=500)
    p.add_argument("--skip", nargs="*", default=[], choices=["metaworld", "native", "mjx"])
    p.add_argument("--iterations", type=int, default=None, help="MJX solver iterations (model: 50)")
    p.add_argument("--ls-iterations", type=int, default=None, help="MJX line-search iterations (model: 50)")
    p.add_argument("--quick", action="store_true",
                   help="GPU: all ported tasks, MJX at batch 4096 only, native 1 thread + all at 64, "
                        "10 timed steps (about 6 min on one H100)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="start no new row after this many seconds (--quick: 330); skipped rows are listed")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)

    from envs.metaworld import tasks as task_lib
    from envs.metaworld.mjx_model import MjxOptions
    from envs.metaworld.registry import resolve

    if args.quick:
        args.batch, args.native_batch, args.steps, args.metaworld_steps = [4096], [64], 10, 200
        args.budget_s = 330.0 if args.budget_s is None else args.budget_s
    names = resolve(args.tasks) if args.tasks else task_lib.ported()
    names = [n for n in names if n in task_lib.TASK_CLASSES]
    options = MjxOptions(iterations=args.iterations, ls_iterations=args.ls_iterations)
    cores = os.cpu_count() or 1
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}; tasks: {', '.join(names)}", flush=True)
    rows = []
    t_start = time.perf_counter()

    def over_budget(what: str) -> bool:
        if args.budget_s is not None and time.perf_counter() - t_start > args.budget_s:
            print(f"skipped (over --budget-s {args.budget_s:.0f}): {what}", flush=True)
            rows.append(dict(skipped=what))
            return True
        return False

    def emit(r):
        rows.append(r)
        peak = r.get("device_peak_bytes")
        extra = ""
        if r["backend"] == "mjx":
            extra = (f" compile reset {r['compile_reset_s']:.1f}s step {r['compile_step_s']:.1f}s"
                     f" step {r['step_ms']:.1f}ms contacts {r['contacts']}")
        print(f"{r['task']:26s} {r['backend']:9s} batch {r['batch']:6d} threads {str(r['threads']):4s} "
              f"{r['steps_per_s']:12.1f} steps/s  rss {r['rss_mb']:.0f}MB  device peak "
              f"{'-' if peak is None else f'{peak / 2**30:.2f}GiB'}{extra}", flush=True)

    for name in names:
        if "metaworld" not in args.skip and not over_budget(f"{name} metaworld"):
            emit(bench_metaworld(name, args.metaworld_steps))
        if "native" not in args.skip:
            for b in args.native_batch:
                for th in sorted({1, min(cores, b)}):
                    if not over_budget(f"{name} native batch {b} threads {th}"):
                        emit(bench_native(name, b, th, args.steps))
        if "mjx" not in args.skip:
            for b in args.batch:
                if over_budget(f"{name} mjx batch {b}"):
                    continue
                try:
                    emit(bench_mjx(name, b, args.steps, options))
                except Exception as e:  # noqa: BLE001 (out of memory at a batch: report, go on)
                    print(f"{name:26s} mjx       batch {b:6d} FAILED: {type(e).__name__}: {str(e)[:300]}", flush=True)
                    rows.append(dict(backend="mjx", task=name, batch=b, error=f"{type(e).__name__}: {str(e)[:2000]}"))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(jax=jax.__version__, device=jax.devices()[0].device_kind, cpu_cores=cores,
                           rows=rows), f, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
