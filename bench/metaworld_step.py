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
  mjx        MjxEnv (adapted model, jit(vmap) step) at --batch sizes, in waves of increasing
             batch: a wave's rows (every task at one batch) are compiled ahead of time in
             --compile-threads threads (compile time reported apart) and each is timed as
             soon as its compile is done (the row records how many compiles were still in
             flight on the CPU meanwhile), so the small rows finish first
             (--compile-all-first: one wave of every row, the old order)
  mix        with --mix N: every task of --tasks at N/len(tasks) envs, each stepped in turn:
             the whole set's env steps over its summed step time (a last wave of its own)
Every speed figure comes with the peak host RSS (MB) so far and, for mjx, the device's
peak bytes in use (jax.devices()[0].memory_stats(), when the backend reports it).

--budget-s covers compiles too: no compile starts past it, nor one that the slowest compile
(+ timing) so far says would end past it; skipped rows are listed with the reason. With
--out the JSON is rewritten (atomically) after every row, with the compiles in flight and
`complete: false` until the end, so a run killed by an outer timeout leaves its finished rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import resource
import sys
import threading
import time
from concurrent.futures import Future

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench.jsonout import write_json  # noqa: E402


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
    return dict(
        backend="metaworld", task=name, batch=1, threads=1, steps=steps, steps_per_s=steps / dt, rss_mb=rss_mb()
    )


def bench_native(name: str, batch: int, threads: int, steps: int) -> dict:
    from envs.metaworld.native import NativeEnv

    env = NativeEnv(name, batch, stop_on_success=False, threads=threads, max_steps=10**9)
    state = env.reset(variations(name, batch))
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps + 1, batch, 4)).astype(np.float32)
    state, dt = timed_steps(env.step, state, acts)
    env.close()
    return dict(
        backend="native",
        task=name,
        batch=batch,
        threads=env.threads,
        steps=steps,
        steps_per_s=batch * steps / dt,
        rss_mb=rss_mb(),
    )


# XLA options for programs whose speed does not matter (a row's reset runs once): LLVM at -O0
# without its expensive passes and no GPU autotuning; reset compiles ~1.4x faster on the CPU
FAST_COMPILE = dict(xla_backend_optimization_level=0, xla_llvm_disable_expensive_passes=True, xla_gpu_autotune_level=0)


def compile_fast(lowered):
    try:
        return lowered.compile(FAST_COMPILE)
    except Exception:  # noqa: BLE001 (an XLA that refuses an option: compile as usual)
        return lowered.compile()


class MjxRow:
    """One MJX row: a task's env at a batch size, its step compiled ahead of time (so many
    rows compile in parallel threads: XLA releases the GIL), then timed on its own."""

    def __init__(self, name: str, batch: int, options, reset_chunk: int = 1024, impl: str = "jax"):
        t = time.perf_counter()
        if impl == "warp":  # MuJoCo Warp on the shipped model; the whole batch resets at once (the
            # contact pool is sized for num_envs worlds)
            from envs.metaworld.warp_backend import WarpEnv

            self.env = WarpEnv(name, batch, stop_on_success=False, max_steps=10**9)
            reset_chunk = batch
        else:
            from envs.metaworld.mjx_backend import MjxEnv

            self.env = MjxEnv(name, batch, stop_on_success=False, max_steps=10**9, options=options)
        self.impl = impl
        self.build_s = time.perf_counter() - t
        self.name, self.batch, self.chunk = name, batch, min(batch, reset_chunk)
        self.reset = jax.jit(self.env.batch_reset)
        self.step = jax.jit(self.env.batch_step, donate_argnums=0)  # buffers reused

    # compiled resets by (task, chunk, options): a task's rows at every batch reset in chunks of
    # the same size with the same model constants, so they share one reset program
    _resets: dict = {}
    _resets_lock = threading.Lock()

    def compile(self):
        """AOT-compile reset (one chunk; shared by the task's rows) and step (the whole batch)."""
        t = time.perf_counter()
        key = (self.name, self.chunk, self.env.options, self.impl)
        with MjxRow._resets_lock:
            pending = MjxRow._resets.get(key)
            if pending is None:  # this row compiles it; a row of the same task waits for it
                pending = MjxRow._resets[key] = Future()
                mine = True
            else:
                mine = False
        if mine:
            try:
                rv = jax.ShapeDtypeStruct((self.chunk, len(self.env.task.reset_low)), jax.numpy.float32)
                pending.set_result(compile_fast(self.reset.lower(rv)))
            except BaseException as e:
                pending.set_exception(e)
                with MjxRow._resets_lock:
                    MjxRow._resets.pop(key, None)
                raise
        self.reset_c = pending.result()
        self.reset_compile_s = time.perf_counter() - t if mine else 0.0
        t_step = time.perf_counter()
        state = jax.eval_shape(
            self.env.batch_reset, jax.ShapeDtypeStruct((self.batch, len(self.env.task.reset_low)), jax.numpy.float32)
        )
        act = jax.ShapeDtypeStruct((self.batch, 4), jax.numpy.float32)
        self.step_c = self.step.lower(state, act).compile()
        self.step_compile_s = time.perf_counter() - t_step
        self.compile_s = time.perf_counter() - t
        return self

    def run(self, steps: int, profile_dir: str | None = None) -> dict:
        rv = jax.numpy.asarray(variations(self.name, self.batch), jax.numpy.float32)
        parts = [self.reset_c(rv[i : i + self.chunk]) for i in range(0, self.batch - self.chunk + 1, self.chunk)]
        rest = self.batch % self.chunk
        if rest:  # the last, short chunk: the first `rest` envs of a full one
            parts.append(jax.tree.map(lambda x: x[:rest], self.reset_c(rv[-self.chunk :])))
        state = jax.tree.map(lambda *xs: jax.numpy.concatenate(xs), *parts) if len(parts) > 1 else parts[0]
        del parts
        rng = np.random.default_rng(0)
        acts = jax.numpy.asarray(rng.uniform(-1, 1, (steps + 1, self.batch, 4)).astype(np.float32))
        state, dt = timed_steps(self.step_c, state, acts)
        profile = None
        if profile_dir:  # 2 more steps under the profiler: kernel launches and time by JAX scope
            from bench.profiling import scope_table

            trace = os.path.join(profile_dir, f"{self.name}_b{self.batch}")
            with jax.profiler.trace(trace, create_perfetto_trace=True):
                for k in range(2):
                    state = self.step_c(state, acts[k])
                jax.block_until_ready(state.obs)
            profile = scope_table(trace, self.step_c.as_text(), steps=2)
        opts = self.env.options
        row = dict(
            backend="mjx",
            impl=self.impl,
            task=self.name,
            batch=self.batch,
            threads=None,
            steps=steps,
            iterations=opts.iterations if opts else None,
            ls_iterations=opts.ls_iterations if opts else None,
            steps_per_s=self.batch * steps / dt,
            step_ms=1e3 * dt / steps,
            seconds=dt,
            compile_s=self.compile_s,
            reset_compile_s=self.reset_compile_s,
            step_compile_s=self.step_compile_s,
            build_s=self.build_s,
            contacts=(
                self.env.naconmax // self.batch if self.impl == "warp" else int(self.env._data0.contact.dist.shape[0])
            ),
            rss_mb=rss_mb(),
            device_peak_bytes=device_peak(),
        )
        if self.impl == "warp":  # how full the shared contact pool and the constraint rows got
            from envs.metaworld.warp_backend import overflow

            row["warp_fill"] = overflow(state)
        if profile is not None:
            row["profile"] = profile
        del state, acts
        return row


def compile_wave(specs, options, threads: int, may_start, started, finished, impl: str = "jax"):
    """Build and compile the (task, batch, mix) rows of one wave, `threads` at a time, in order,
    yielding (spec, result) as each compile finishes, so a row is timed as soon as it is ready
    instead of waiting for the wave's slowest compile (on an H100 host: one task's compile took over
    475 s while two others sat compiled). A row starts only if may_start(spec) returns None
    (else its result is ("skipped", reason)); started(spec) / finished(spec, result, seconds)
    are called on the compiling thread. A result is an MjxRow or ("skipped" | "error", message)."""
    from concurrent.futures import ThreadPoolExecutor, as_completed

    def one(spec):
        why = may_start(spec)
        if why:
            return spec, ("skipped", why)
        started(spec)
        t = time.perf_counter()
        try:
            caps = dict(iterations=spec[3][0], ls_iterations=spec[3][1]) if spec[3] else {}
            r = MjxRow(spec[0], spec[1], dataclasses.replace(options, **caps), impl=impl).compile()
        except Exception as e:  # noqa: BLE001 (report, go on)
            r = ("error", f"{type(e).__name__}: {str(e)[:2000]}")
        finished(spec, r, time.perf_counter() - t)
        return spec, r

    with ThreadPoolExecutor(max(1, threads)) as pool:
        futures = []
        if impl == "warp" and specs:  # the first Warp row alone: Warp's runtime and its FFI targets are
            # set up on first use, which is not thread-safe (the H200 mix lost its first 5 rows to it)
            futures.append(pool.submit(one, specs[0]))
            futures[0].result()
        futures += [pool.submit(one, spec) for spec in specs[len(futures) :]]
        for fut in as_completed(futures):
            yield fut.result()


def main(argv=None):
    p = argparse.ArgumentParser(
        prog="python bench/metaworld_step.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python bench/metaworld_step.py --tasks reach-v3 pick-place-v3 --skip metaworld native --batch",
    )
    p.add_argument("--tasks", nargs="*", default=None, help="task names or sets (default: the ported tasks)")
    p.add_argument("--batch", nargs="*", type=int, default=[1024, 4096], help="MJX batch sizes")
    p.add_argument("--native-batch", nargs="*", type=int, default=[1, 16, 64, 256])
    p.add_argument("--steps", type=int, default=20, help="timed env steps per row")
    p.add_argument("--metaworld-steps", type=int, default=500)
    p.add_argument("--skip", nargs="*", default=[], choices=["metaworld", "native", "mjx"])
    p.add_argument("--iterations", type=int, default=None, help="MJX solver iterations (model: 50)")
    p.add_argument("--ls-iterations", type=int, default=None, help="MJX line-search iterations (model: 50)")
    p.add_argument(
        "--caps",
        nargs="+",
        default=None,
        metavar="I/L",
        help="MJX rows for each solver cap, e.g. 50/50 10/10 ('model': as shipped); overrides "
        "--iterations/--ls-iterations",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="GPU: all ported tasks, MJX at batch 4096 only, native 1 thread + all at 64, "
        "10 timed steps (about 6 min on one H100)",
    )
    p.add_argument(
        "--budget-s",
        type=float,
        default=None,
        help="start no new row or MJX compile after this many seconds, nor a compile that would "
        "end past it going by the slowest so far (--quick: 330); skipped rows are listed",
    )
    p.add_argument(
        "--mix",
        type=int,
        default=None,
        metavar="N",
        help="also one MJX row for the whole task set: N envs split evenly over the tasks, "
        "each task's batch stepped in turn (steps/s = all env steps / all step time)",
    )
    p.add_argument(
        "--compile-threads",
        type=int,
        default=os.cpu_count() or 1,
        help="MJX rows compiled in parallel (default: all cores)",
    )
    p.add_argument(
        "--compile-all-first",
        action="store_true",
        help="MJX: compile every row before timing any (one wave) instead of wave by batch size",
    )
    p.add_argument(
        "--impl",
        default="jax",
        choices=["jax", "warp"],
        help="MJX rows: 'jax' (MjxEnv, adapted models) or 'warp' (WarpEnv: MuJoCo Warp, shipped models; "
        "needs mujoco-mjx[warp] >= 3.17, compiles its kernels itself: use --compile-threads 1)",
    )
    p.add_argument("--solver", default=None, choices=["newton", "cg"], help="MJX solver (model: newton)")
    p.add_argument(
        "--profile",
        default=None,
        metavar="DIR",
        help="MJX: after timing a row, trace 2 steps with jax.profiler into DIR and record the kernel "
        "launches and GPU kernel time per step by JAX scope (collision, solver, line search...)",
    )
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
    compiling = {}  # (task, batch, mix) -> start time, for the JSON of a run killed mid-compile
    slowest = dict(compile=0.0, run=0.0)  # the slowest MJX compile and timing so far (s)

    def elapsed() -> float:
        return time.perf_counter() - t_start

    def save(complete: bool = False):
        write_json(
            args.out,
            dict(
                jax=jax.__version__,
                device=jax.devices()[0].device_kind,
                cpu_cores=cores,
                argv=sys.argv[1:],
                complete=complete,
                elapsed_s=round(elapsed(), 1),
                rows=rows,
                compiling=[
                    dict(task=k[0], batch=k[1], mix=k[2], caps=k[3], started_at_s=round(t - t_start, 1))
                    for k, t in list(compiling.items())
                ],
            ),
        )

    def skip(what: str, why: str, **extra):
        print(f"skipped ({why}): {what}", flush=True)
        rows.append(dict(skipped=what, reason=why, **extra))
        save()

    def over_budget(what: str) -> bool:
        if args.budget_s is not None and elapsed() > args.budget_s:
            skip(what, f"over --budget-s {args.budget_s:.0f} at {elapsed():.0f} s")
            return True
        return False

    def may_start(spec) -> str | None:  # on a compile thread, before a row's compile
        if args.budget_s is None:
            return None
        el, est = elapsed(), slowest["compile"] + slowest["run"]
        if el > args.budget_s:
            return f"over --budget-s {args.budget_s:.0f} at {el:.0f} s"
        if slowest["compile"] and el + est > args.budget_s:
            return (
                f"would end past --budget-s {args.budget_s:.0f}: at {el:.0f} s, slowest compile + timing "
                f"so far {est:.0f} s"
            )
        return None

    def label(spec) -> str:
        return spec[0] + (f" {spec[3][0]}/{spec[3][1]}" if spec[3] else "")

    def started(spec):
        compiling[spec] = time.perf_counter()
        print(f"{label(spec):26s} mjx       batch {spec[1]:6d} compiling (at {elapsed():.0f} s)", flush=True)
        save()

    def finished(spec, r, dt):
        compiling.pop(spec, None)
        if isinstance(r, tuple):
            print(
                f"{label(spec):26s} mjx       batch {spec[1]:6d} compile FAILED after {dt:.0f} s: {r[1][:300]}",
                flush=True,
            )
        else:
            slowest["compile"] = max(slowest["compile"], dt)
            print(
                f"{label(spec):26s} mjx       batch {spec[1]:6d} compiled in {dt:.1f} s (build {r.build_s:.1f} s, "
                f"reset {r.reset_compile_s:.1f} s, step {r.step_compile_s:.1f} s; at {elapsed():.0f} s)",
                flush=True,
            )
        save()

    def emit(r):
        rows.append(r)
        save()
        peak = r.get("device_peak_bytes")
        extra = ""
        if r["backend"] == "mjx":
            extra = f" compile {r['compile_s']:.0f}s step {r['step_ms']:.1f}ms contacts {r['contacts']}"
            if "warp_fill" in r:
                extra += (
                    f" (warp: {r['warp_fill']['nacon']} of {r['warp_fill']['naconmax']} contact slots, "
                    f"nefc max {r['warp_fill']['nefc_max']} of {r['warp_fill']['njmax']})"
                )
            prof = r.get("profile") or {}
            if "by_scope" in prof:
                extra += (
                    f"\n    profile: {prof['launches_per_step']:.0f} kernel launches, "
                    f"{prof['kernel_us_per_step'] / 1e3:.1f} ms of kernels a step; by scope:"
                )
                for e in prof["by_scope"][:12]:
                    extra += (
                        f"\n    {e['us_per_step'] / 1e3:8.2f} ms {e['launches_per_step']:7.0f} launches  {e['scope']}"
                    )
            elif prof:
                extra += f"\n    profile: {prof.get('error')}"
        caps = f" {r['iterations']}/{r['ls_iterations']}" if r.get("iterations") else ""
        backend = r["backend"] + ("-warp" if r.get("impl") == "warp" else "")
        print(
            f"{r['task'] + caps:26s} {backend:9s} batch {r['batch']:6d} threads {str(r['threads']):4s} "
            f"{r['steps_per_s']:12.1f} steps/s  rss {r['rss_mb']:.0f}MB  device peak "
            f"{'-' if peak is None else f'{peak / 2**30:.2f}GiB'}{extra}",
            flush=True,
        )

    save()
    for name in names:
        if "metaworld" not in args.skip and not over_budget(f"{name} metaworld"):
            emit(bench_metaworld(name, args.metaworld_steps))
        if "native" not in args.skip:
            for b in args.native_batch:
                for th in sorted({1, min(cores, b)}):
                    if not over_budget(f"{name} native batch {b} threads {th}"):
                        emit(bench_native(name, b, th, args.steps))
    if "mjx" not in args.skip:
        caps = (
            [None if c == "model" else tuple(int(x) for x in c.split("/")) for c in args.caps] if args.caps else [None]
        )
        sweep = sorted(((n, b, False, c) for c in caps for n in names for b in args.batch), key=lambda s: s[1])
        waves = [list(g) for _, g in itertools.groupby(sweep, key=lambda s: s[1])]
        if args.mix:  # the whole task set at once: args.mix envs split evenly over the tasks
            waves.append([(n, max(1, args.mix // len(names)), True, caps[0]) for n in names])
        if args.compile_all_first:
            waves = [[s for w in waves for s in w]]
        mix_rows = []
        for wave in waves:
            t, n_ok = time.perf_counter(), 0
            results = compile_wave(wave, options, args.compile_threads, may_start, started, finished, impl=args.impl)
            if args.impl == "warp":  # MuJoCo Warp captures CUDA graphs: another thread's device work (a
                # model upload, a compile) during a capture invalidates it, so build all, then time
                results = list(results)
            for spec, r in results:
                what = f"{label(spec)} mjx batch {spec[1]}"
                if isinstance(r, tuple):
                    if r[0] == "skipped":
                        skip(what, r[1], backend="mjx", task=spec[0], batch=spec[1])
                    else:
                        print(f"{label(spec):26s} mjx       batch {spec[1]:6d} FAILED: {r[1][:300]}", flush=True)
                        rows.append(dict(backend="mjx", task=spec[0], batch=spec[1], error=r[1]))
                        save()
                    continue
                n_ok += 1
                if args.budget_s is not None and elapsed() > args.budget_s:
                    skip(
                        what,
                        f"compiled, but over --budget-s {args.budget_s:.0f} at {elapsed():.0f} s",
                        backend="mjx",
                        task=spec[0],
                        batch=spec[1],
                        compile_s=r.compile_s,
                    )
                    continue
                t_run, in_flight = time.perf_counter(), len(compiling)
                try:
                    row = r.run(args.steps, args.profile if spec[1] == min(args.batch or [spec[1]]) else None)
                except Exception as e:  # noqa: BLE001 (out of memory at a batch: report, go on)
                    print(
                        f"{label(spec):26s} mjx       batch {spec[1]:6d} FAILED: {type(e).__name__}: {str(e)[:300]}",
                        flush=True,
                    )
                    rows.append(
                        dict(
                            backend="mjx",
                            task=spec[0],
                            batch=spec[1],
                            compile_s=r.compile_s,
                            error=f"{type(e).__name__}: {str(e)[:2000]}",
                        )
                    )
                    save()
                    continue
                finally:
                    r = None  # free the compiled programs as we go
                    slowest["run"] = max(slowest["run"], time.perf_counter() - t_run)
                row["compiles_in_flight"] = in_flight  # other rows compiling (on the CPU) while this one ran
                if spec[2]:
                    row["mix"] = True
                    mix_rows.append(row)
                emit(row)
            print(
                f"compiled {n_ok} of {len(wave)} MJX rows (batch {', '.join(sorted({str(s[1]) for s in wave}))}) "
                f"in {time.perf_counter() - t:.0f} s ({args.compile_threads} threads; at {elapsed():.0f} s)",
                flush=True,
            )
        if mix_rows:  # every task stepped once per env step of the set: total steps / total time
            steps = sum(r["batch"] * r["steps"] for r in mix_rows)
            secs = sum(r["seconds"] for r in mix_rows)
            agg = dict(
                backend="mjx",
                impl=args.impl,
                task=f"mix of {len(mix_rows)} tasks",
                batch=sum(r["batch"] for r in mix_rows),
                threads=None,
                steps=mix_rows[0]["steps"],
                steps_per_s=steps / secs,
                tasks=len(mix_rows),
                missing=[n for n in names if n not in {r["task"] for r in mix_rows}],
                rss_mb=rss_mb(),
                device_peak_bytes=device_peak(),
                step_ms=1e3 * secs / mix_rows[0]["steps"],
                compile_s=max(r["compile_s"] for r in mix_rows),
                contacts=-1,
            )
            emit(agg)
    save(complete=True)
    if args.out:
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
