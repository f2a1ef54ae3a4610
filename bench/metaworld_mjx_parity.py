r"""MJX backend vs native backend vs metaworld, task by task (a benchmark, not a test):
scripted-expert episodes on the evaluation variations, jitted on MJX in chunks of --chunk
steps (a task stops once all its episodes have succeeded).

    python bench/metaworld_mjx_parity.py --tasks MT50 --seeds 10 --compile-threads 16 --out p.json   # GPU
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false \
        python bench/metaworld_mjx_parity.py --tasks reach --seeds 2 --steps 30

Per task: expert success on MJX, native and in metaworld itself (the last from
docs/data/metaworld_expert_native_cpu.json when it covers the seeds, else not run), the
number of seeds with the same outcome on MJX and native, and the MJX-native difference
of observations and rewards over the first --compare-steps steps of the episodes (the
same expert in closed loop on each backend: identical until contact, then the adapted
geometry and float32 make them drift). All tasks are compiled first, in parallel threads
(XLA compiles release the GIL), so the wall time is that of the slowest compiles, not
their sum; compile and run times are reported separately. --budget-s stops new compiles and
new task runs past it. With --out the JSON is rewritten (atomically) after every compile and
every task, `complete: false` until the end, so a run cut off by an outer timeout leaves
what it finished.

The native episodes need no GPU: `--native-only ref.npz` runs just them (MuJoCo C, on any
machine with the same mujoco) and saves, per task, the success of each seed and the first
--compare-steps observations and rewards; `--native-ref ref.npz` on the GPU machine then
compares against that file instead of running 500 native steps a task there
(a task missing from the file, or a file made with other seeds, steps or mujoco, is an error).

    .venv-warp/bin/python bench/metaworld_mjx_parity.py --tasks MT50 \
        --native-only docs/data/native_ref_mt50_mujoco317.npz
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.jsonout import write_json  # noqa: E402


def native_episodes(name, rvs, steps):
    from envs.metaworld.native import NativeEnv

    env = NativeEnv(name, len(rvs), stop_on_success=False, max_steps=steps)
    expert = jax.jit(jax.vmap(env.task.expert))
    s = env.reset(rvs)
    obs, rew, suc = [], [], []
    for _ in range(steps):
        s = env.step(s, np.clip(np.asarray(expert(s.obs)), -1, 1))
        obs.append(np.asarray(s.obs))
        rew.append(np.asarray(s.reward))
        suc.append(np.asarray(s.success))
    env.close()
    return np.stack(obs), np.stack(rew), np.stack(suc)


def native_reference(name, seeds, steps, compare_steps):
    """One task's native comparison data: per-seed success within `steps`, first observations and rewards."""
    from envs.metaworld.variations import eval_variations

    obs, rew, suc = native_episodes(name, np.asarray(eval_variations(name, seeds)), steps)
    return dict(success=suc.any(0), obs=obs[:compare_steps], reward=rew[:compare_steps])


def save_native_ref(path, refs: dict, meta: dict) -> None:
    """All tasks so far in one .npz, written next to `path` and moved over it (never half-written)."""
    arrays = {f"{t}/{k}": v for t, r in refs.items() for k, v in r.items()}
    arrays.update({f"meta/{k}": np.asarray(v) for k, v in meta.items()})
    tmp = f"{path}.tmp{os.getpid()}.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_native_ref(path, names, meta: dict) -> dict:
    """The native comparison data of `names` from a --native-only file, checked against this run's settings."""
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 (a clear message, not numpy's traceback)
        raise SystemExit(f"--native-ref {path}: not a readable native reference file ({type(e).__name__}: {e})") from e
    for k, want in meta.items():
        got = arrays.get(f"meta/{k}")
        ok = got is not None and (
            int(got) >= int(want) if k == "compare_steps" else got.tolist() == np.asarray(want).tolist()
        )
        if not ok:
            raise SystemExit(
                f"--native-ref {path}: made with {k}={None if got is None else got.tolist()}, "
                f"this run has {k}={np.asarray(want).tolist()}"
            )
    missing = [n for n in names if f"{n}/success" not in arrays]
    if missing:
        raise SystemExit(f"--native-ref {path}: no native episodes for {', '.join(missing)}")
    return {n: {k: arrays[f"{n}/{k}"] for k in ("success", "obs", "reward")} for n in names}


def main(argv=None):
    from bench.metaworld_step import compile_fast
    from envs.metaworld import registry
    from envs.metaworld.mjx_backend import MjxEnv, expert_chunk_fn
    from envs.metaworld.variations import eval_variations

    ap = argparse.ArgumentParser(
        prog="python bench/metaworld_mjx_parity.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python bench/metaworld_mjx_parity.py --tasks reach --seeds 2 --steps 30",
    )
    ap.add_argument("--tasks", nargs="+", default=["MT50"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--compare-steps", type=int, default=50)
    ap.add_argument("--compile-threads", type=int, default=os.cpu_count())
    ap.add_argument(
        "--budget-s", type=float, default=None, help="start no compile and run no new task after this many seconds"
    )
    ap.add_argument(
        "--chunk",
        type=int,
        default=25,
        help="MJX env steps per compiled chunk; the episodes stop at the first chunk after which every "
        "one has succeeded (success is 'ever within --steps', so stopping early changes no outcome)",
    )
    ap.add_argument("--caps", default=None, metavar="I/L", help="MJX solver caps, e.g. 10/10 (default: as shipped)")
    ap.add_argument(
        "--impl",
        default="jax",
        choices=["jax", "warp"],
        help="MJX route: 'jax' (MjxEnv, adapted models) or 'warp' (WarpEnv, MuJoCo Warp, shipped models)",
    )
    ap.add_argument("--no-native", action="store_true")
    ap.add_argument(
        "--native-only",
        default=None,
        metavar="NPZ",
        help="run only the native episodes and save them here (for --native-ref on another machine)",
    )
    ap.add_argument(
        "--native-ref",
        default=None,
        metavar="NPZ",
        help="compare against the native episodes saved by --native-only instead of running them",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    names = registry.resolve(args.tasks)
    from envs.metaworld.mjx_model import MjxOptions

    caps = tuple(int(x) for x in args.caps.split("/")) if args.caps else (None, None)
    options = MjxOptions(iterations=caps[0], ls_iterations=caps[1])
    seeds = list(range(args.seeds))
    import mujoco

    ref_meta = dict(seeds=seeds, steps=args.steps, compare_steps=args.compare_steps, mujoco=mujoco.__version__)
    if args.native_only:
        refs, t0 = {}, time.perf_counter()
        for name in names:
            t = time.perf_counter()
            refs[name] = native_reference(name, seeds, args.steps, args.compare_steps)
            save_native_ref(args.native_only, refs, ref_meta)
            print(
                f"{name:30s} native SR {refs[name]['success'].mean():.2f} ({time.perf_counter() - t:.1f} s)", flush=True
            )
        print(f"{len(refs)} tasks in {time.perf_counter() - t0:.0f} s -> {args.native_only}")
        return
    native_refs = load_native_ref(args.native_ref, names, ref_meta) if args.native_ref else None
    t_start = time.perf_counter()
    rows, compile_s, not_compiled = [], {}, {}

    def summary(complete=False):
        out = dict(
            impl=args.impl,
            rows=rows,
            complete=complete,
            compile_s=compile_s,
            not_compiled=not_compiled,
            total_s=time.perf_counter() - t_start,
            device=jax.devices()[0].device_kind,
            rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            mean_mjx_sr=float(np.mean([r["mjx_sr"] for r in rows])) if rows else None,
        )
        try:
            out["device_peak_bytes"] = (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use")
        except Exception:  # noqa: BLE001
            pass
        return out

    def build(name):
        if args.budget_s and time.perf_counter() - t_start > args.budget_s:
            return name, None, None, f"over --budget-s {args.budget_s:.0f}: not compiled", None
        t = time.perf_counter()
        if args.impl == "warp":
            from envs.metaworld.warp_backend import WarpEnv

            env = WarpEnv(name, len(seeds), stop_on_success=False)
        else:
            env = MjxEnv(name, len(seeds), stop_on_success=False, options=options)
        rvs = jnp.asarray(eval_variations(name, seeds), jnp.float32)
        reset = compile_fast(jax.jit(env.batch_reset).lower(rvs))  # runs once: fast XLA options
        state = jax.eval_shape(env.batch_reset, rvs)
        chunk = jax.jit(expert_chunk_fn(env, min(args.chunk, args.steps))).lower(state).compile()
        return name, env, rvs, (reset, chunk), time.perf_counter() - t

    def build_or_error(name):
        try:
            return build(name)
        except Exception as e:  # noqa: BLE001 (report, go on)
            return name, None, None, f"{type(e).__name__}: {str(e)[:2000]}", None

    compiled = {}
    write_json(args.out, summary())
    first = []
    if args.impl == "warp" and names:  # the first Warp build alone: Warp's runtime and its FFI targets
        first = [names[0]]  # are set up on first use, which is not thread-safe
    with ThreadPoolExecutor(max(1, args.compile_threads)) as pool:
        futures = [pool.submit(build_or_error, n) for n in first]
        for f in futures:
            f.result()
        futures += [pool.submit(build_or_error, n) for n in names if n not in first]
        for fut in as_completed(futures):  # as they finish
            name, env, rvs, fn, dt = fut.result()
            if env is None:
                not_compiled[name] = fn
                print(f"not compiled {name}: {fn[:300]}", flush=True)
            else:
                compiled[name] = (env, rvs, fn, dt)
                compile_s[name] = dt
                print(f"compiled {name} in {dt:.0f} s", flush=True)
            write_json(args.out, summary())
    t_compiled = time.perf_counter() - t_start
    upstream = {}
    ref_path = os.path.join(os.path.dirname(__file__), "..", "docs", "data", "metaworld_expert_native_cpu.json")
    if os.path.exists(ref_path):
        ref = json.load(open(ref_path))
        if ref.get("seeds") == args.seeds:
            upstream = {r["task"]: r["upstream"] for r in ref["rows"]}
    print(
        f"{'task':30s} {'mjx':>5s} {'native':>6s} {'upstr':>5s} {'same':>5s} "
        f"{'obs diff':>9s} {'rew diff':>9s} {'run s':>6s}"
    )
    for name in names:
        if args.budget_s and time.perf_counter() - t_start > args.budget_s:
            print(f"budget reached; not run: {name}", flush=True)
            continue
        if name not in compiled:
            continue
        env, rvs, fn, dt_compile = compiled.pop(name)
        t = time.perf_counter()
        reset, chunk = fn
        state, parts, ever = reset(rvs), [], np.zeros(len(seeds), bool)
        for _ in range(-(-args.steps // min(args.chunk, args.steps))):  # chunks until every episode succeeded
            state, tr = chunk(state)
            parts.append(jax.tree.map(np.asarray, tr))
            ever |= parts[-1]["success"].any(0)
            if ever.all():
                break
        traj = {k: np.concatenate([p[k] for p in parts])[: args.steps] for k in parts[0]}
        dt_run = time.perf_counter() - t
        mjx_ok = traj["success"].any(0)
        ran = len(traj["success"])
        row = dict(
            task=name,
            seeds=args.seeds,
            mjx_sr=float(mjx_ok.mean()),
            compile_s=dt_compile,
            run_s=dt_run,
            mjx_steps_run=ran,
            caps=args.caps,
            mjx_env_steps_per_s=args.seeds * ran / dt_run,
            upstream_sr=upstream.get(name),
        )
        if not args.no_native:
            nat = native_refs[name] if native_refs else native_reference(name, seeds, args.steps, args.compare_steps)
            nat_ok = nat["success"]
            k = min(args.compare_steps, ran)
            row.update(
                native_sr=float(nat_ok.mean()),
                same_outcome=int((nat_ok == mjx_ok).sum()),
                obs_diff=float(np.abs(nat["obs"][:k] - traj["obs"][:k]).max()),
                reward_diff=float(np.abs(nat["reward"][:k] - traj["reward"][:k]).max()),
                native_from=args.native_ref or "this run",
            )
        rows.append(row)
        print(
            f"{name:30s} {row['mjx_sr']:5.2f} {row.get('native_sr', float('nan')):6.2f} "
            f"{row['upstream_sr'] if row['upstream_sr'] is not None else float('nan'):5.2f} "
            f"{row.get('same_outcome', -1):5d} {row.get('obs_diff', float('nan')):9.2e} "
            f"{row.get('reward_diff', float('nan')):9.2e} {dt_run:6.1f}",
            flush=True,
        )
        write_json(args.out, dict(summary(), compile_wall_s=t_compiled))
    out = dict(summary(complete=True), compile_wall_s=t_compiled)
    write_json(args.out, out)
    print(f"compile wall {t_compiled:.0f} s, total {out['total_s']:.0f} s, mean MJX SR {out['mean_mjx_sr']}")


if __name__ == "__main__":
    main()
