"""Meta-World env steps/s on three backends (a benchmark, not a test): state only, no
rendering, random actions in [-1, 1] (the same physics work per step as a policy's).

    # CPU, tiny:
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python bench/metaworld_step.py \
        --tasks reach-v3 --batch 8 --steps 5 --native-batch 1 8 --out /tmp/mw.json
    # GPU (one H100): three tasks at three batch sizes; then all of ML45 at once
    python bench/metaworld_step.py --tasks reach-v3 pick-place-v3 door-open-v3 --skip metaworld native \
        --batch 1024 8192 65536 --compile-threads 9 --out mjx.json
    python bench/metaworld_step.py --tasks ML45 --skip metaworld native --batch --mix 65536 --out mix.json

Rows:
  metaworld  upstream `env.step` in a Python loop, one process (the reference's speed)
  native     NativeEnv (MuJoCo C), threads=1 and threads=all cores, at --native-batch sizes
  mjx        MjxEnv (adapted model, jit(vmap) step) at --batch sizes; every row is compiled
             ahead of time first (in --compile-threads threads; compile time reported apart)
  mix        with --mix N: every task of --tasks at N/len(tasks) envs, each stepped in turn:
             the whole set's env steps over its summed step time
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


def timed_steps(step, state, acts):
    """One warm-up step (compiles, allocates), then len(acts) - 1 timed ones: (state, seconds)."""
    state = step(state, acts[0])
    jax.block_until_ready(state.obs)
    t = time.perf_counter()
    for k in range(1, len(acts)):
        state = step(state, acts[k])
    jax.block_until_ready(state.obs)
    return state, time.perf_counter() - t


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
    state, dt = timed_steps(env.step, state, acts)
    env.close()
    return dict(backend="native", task=name, batch=batch, threads=env.threads, steps=steps,
                steps_per_s=batch * steps / dt, rss_mb=rss_mb())


class MjxRow:
    """One MJX row: a task's env at a batch size, its step compiled ahead of time (so many
    rows compile in parallel threads: XLA releases the GIL), then timed on its own."""

    def __init__(self, name: str, batch: int, options, reset_chunk: int = 1024):
        from envs.metaworld.mjx_backend import MjxEnv

        t = time.perf_counter()
        self.env = MjxEnv(name, batch, stop_on_success=False, max_steps=10**9, options=options)
        self.build_s = time.perf_counter() - t
        self.name, self.batch, self.chunk = name, batch, min(batch, reset_chunk)
        self.reset = jax.jit(jax.vmap(self.env.reset_one))
        self.step = jax.jit(jax.vmap(self.env.step_one), donate_argnums=0)  # buffers reused

    def compile(self):
        """AOT-compile reset (one chunk) and step (the whole batch) from abstract shapes."""
        t = time.perf_counter()
        rv = jax.ShapeDtypeStruct((self.chunk, len(self.env.task.reset_low)), jax.numpy.float32)
        self.reset_c = self.reset.lower(rv).compile()
        state = jax.eval_shape(jax.vmap(self.env.reset_one), jax.ShapeDtypeStruct(
            (self.batch, len(self.env.task.reset_low)), jax.numpy.float32))
        act = jax.ShapeDtypeStruct((self.batch, 4), jax.numpy.float32)
        self.step_c = self.step.lower(state, act).compile()
        self.compile_s = time.perf_counter() - t
        return self

    def run(self, steps: int) -> dict:
        rv = jax.numpy.asarray(variations(self.name, self.batch), jax.numpy.float32)
        parts = [self.reset_c(rv[i:i + self.chunk]) for i in range(0, self.batch - self.chunk + 1, self.chunk)]
        rest = self.batch % self.chunk
        if rest:  # the last, short chunk: the first `rest` envs of a full one
            parts.append(jax.tree.map(lambda x: x[:rest], self.reset_c(rv[-self.chunk:])))
        state = jax.tree.map(lambda *xs: jax.numpy.concatenate(xs), *parts) if len(parts) > 1 else parts[0]
        del parts
        rng = np.random.default_rng(0)
        acts = jax.numpy.asarray(rng.uniform(-1, 1, (steps + 1, self.batch, 4)).astype(np.float32))
        state, dt = timed_steps(self.step_c, state, acts)
        row = dict(backend="mjx", task=self.name, batch=self.batch, threads=None, steps=steps,
                   steps_per_s=self.batch * steps / dt, step_ms=1e3 * dt / steps, seconds=dt,
                   compile_s=self.compile_s, build_s=self.build_s,
                   contacts=int(self.env._data0.contact.dist.shape[0]),
                   rss_mb=rss_mb(), device_peak_bytes=device_peak())
        del state, acts
        return row


def compile_rows(specs, options, threads: int) -> list:
    """Build and compile every (task, batch) row, `threads` at a time."""
    from concurrent.futures import ThreadPoolExecutor

    def one(spec):
        try:
            return MjxRow(spec[0], spec[1], options).compile()
        except Exception as e:  # noqa: BLE001 (report, go on)
            return (spec, f"{type(e).__name__}: {str(e)[:2000]}")

    with ThreadPoolExecutor(max(1, threads)) as pool:
        return list(pool.map(one, specs))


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
    p.add_argument("--mix", type=int, default=None, metavar="N",
                   help="also one MJX row for the whole task set: N envs split evenly over the tasks, "
                        "each task's batch stepped in turn (steps/s = all env steps / all step time)")
    p.add_argument("--compile-threads", type=int, default=os.cpu_count() or 1,
                   help="MJX rows compiled in parallel (default: all cores)")
    p.add_argument("--solver", default=None, choices=["newton", "cg"], help="MJX solver (model: newton)")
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
    options = MjxOptions(iterations=args.iterations, ls_iterations=args.ls_iterations, solver=args.solver)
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
            extra = f" compile {r['compile_s']:.0f}s step {r['step_ms']:.1f}ms contacts {r['contacts']}"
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
        specs = [(n, b) for n in names for b in args.batch]
        n_sweep = len(specs)
        if args.mix:  # the whole task set at once: args.mix envs split evenly over the tasks
            specs += [(n, max(1, args.mix // len(names))) for n in names]
        t = time.perf_counter()
        built = compile_rows(specs, options, args.compile_threads)
        print(f"compiled {len(specs)} MJX rows in {time.perf_counter() - t:.0f} s "
              f"({args.compile_threads} threads)", flush=True)
        mix_rows = []
        for i, (spec, r) in enumerate(zip(specs, built)):
            if isinstance(r, tuple):
                print(f"{spec[0]:26s} mjx       batch {spec[1]:6d} FAILED: {r[1][:300]}", flush=True)
                rows.append(dict(backend="mjx", task=spec[0], batch=spec[1], error=r[1]))
                continue
            if over_budget(f"{spec[0]} mjx batch {spec[1]}"):
                continue
            try:
                row = r.run(args.steps)
            except Exception as e:  # noqa: BLE001 (out of memory at a batch: report, go on)
                print(f"{spec[0]:26s} mjx       batch {spec[1]:6d} FAILED: {type(e).__name__}: {str(e)[:300]}",
                      flush=True)
                rows.append(dict(backend="mjx", task=spec[0], batch=spec[1], error=f"{type(e).__name__}: {str(e)[:2000]}"))
                continue
            finally:
                built[i] = r = None  # free the compiled programs as we go
            if i >= n_sweep:
                row["mix"] = True
                mix_rows.append(row)
            emit(row)
        built.clear()
        if mix_rows:  # every task stepped once per env step of the set: total steps / total time
            steps = sum(r["batch"] * r["steps"] for r in mix_rows)
            secs = sum(r["seconds"] for r in mix_rows)
            agg = dict(backend="mjx", task=f"mix of {len(mix_rows)} tasks", batch=sum(r["batch"] for r in mix_rows),
                       threads=None, steps=mix_rows[0]["steps"], steps_per_s=steps / secs, tasks=len(mix_rows),
                       missing=[n for n in names if n not in {r["task"] for r in mix_rows}],
                       rss_mb=rss_mb(), device_peak_bytes=device_peak(), step_ms=1e3 * secs / mix_rows[0]["steps"],
                       compile_s=max(r["compile_s"] for r in mix_rows), contacts=-1)
            emit(agg)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(jax=jax.__version__, device=jax.devices()[0].device_kind, cpu_cores=cores,
                           rows=rows), f, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
