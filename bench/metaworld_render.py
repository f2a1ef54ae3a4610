"""Rendered Meta-World env steps/s: native physics + a 224x224 corner2 frame per env step,
over several processes (a benchmark, not a test).

    MUJOCO_GL=egl python bench/metaworld_render.py --procs 1 2 --batch 8 --steps 20          # CPU
    MUJOCO_GL=egl python bench/metaworld_render.py --procs 1 8 16 --batch 16 --steps 100 --out r.json  # GPU machine

Each process owns one NativeEnv (threads=1) and a MuJoCo renderer on --threads threads (each its own GL context:
EGL on the GPU machine's card, Mesa's software EGL on a CPU) and steps its batch with the
scripted expert (envs that finish are reset, so every step is a real one). A row reports
the total rendered env steps/s over all processes, the per-process rate, the share of time
spent rendering, the peak host RSS summed over processes and the GPU memory in use
(nvidia-smi, where there is one), for each process count.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _worker(task: str, batch: int, steps: int, size: int, seed: int, barrier, out_q, threads: int = 1):
    import jax
    import numpy as np

    from envs.metaworld.native import NativeEnv
    from envs.metaworld.render import Renderer
    from envs.metaworld.variations import sample_variations

    env = NativeEnv(task, batch, threads=1)
    renderer = Renderer(env, size=size, threads=threads)
    expert = jax.jit(jax.vmap(env.task.expert))
    k = seed * 100000
    state = env.reset(sample_variations(env.task, seed, range(k, k + batch)))
    k += batch
    # warm up: compile, first frames
    for _ in range(3):
        renderer.render(env)
        state = env.step(state, np.asarray(expert(state.obs)))
    barrier.wait()
    t_render = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        if bool(np.any(state.done)):  # restart finished episodes so every step is real
            state = env.reset(sample_variations(env.task, seed, range(k, k + batch)))
            k += batch
        t1 = time.perf_counter()
        frames = renderer.render(env)
        t_render += time.perf_counter() - t1
        state = env.step(state, np.asarray(expert(state.obs)))
    dt = time.perf_counter() - t0
    assert frames.shape == (batch, size, size, 3)
    out_q.put(dict(seconds=dt, steps=steps * batch, render_seconds=t_render,
                   rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))
    renderer.close()


def gpu_memory_mb():
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=memory.used", "--format=csv,noheader,nounits"],
                             capture_output=True, text=True, timeout=10).stdout
        return float(out.split()[0])
    except Exception:
        return None


def run(task: str, procs: int, batch: int, steps: int, size: int, threads: int = 1) -> dict:
    ctx = mp.get_context("spawn")
    barrier, q = ctx.Barrier(procs + 1), ctx.Queue()
    ps = [ctx.Process(target=_worker, args=(task, batch, steps, size, i, barrier, q, threads)) for i in range(procs)]
    for p in ps:
        p.start()
    barrier.wait()
    t0 = time.perf_counter()
    mem = None
    results = [q.get() for _ in ps]
    wall = time.perf_counter() - t0
    mem = gpu_memory_mb()
    for p in ps:
        p.join()
    total = sum(r["steps"] for r in results)
    return dict(task=task, procs=procs, threads=threads, batch=batch, size=size, steps_per_proc=steps * batch,
                rendered_steps_per_s=total / wall,
                per_proc_steps_per_s=sum(r["steps"] / r["seconds"] for r in results) / procs,
                render_share=sum(r["render_seconds"] for r in results) / sum(r["seconds"] for r in results),
                host_rss_mb_sum=sum(r["rss_mb"] for r in results), gpu_mem_used_mb=mem)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["pick-place-v3"])
    ap.add_argument("--procs", type=int, nargs="+", default=[1])
    ap.add_argument("--batch", type=int, default=8, help="envs per process")
    ap.add_argument("--steps", type=int, default=20, help="timed env steps per process")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--threads", type=int, nargs="+", default=[1],
                    help="render threads per process (each its own GL context); rows for every procs x threads")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    rows = []
    print(f"{'task':18s} {'procs':>5s} {'thr':>4s} {'batch':>5s} {'steps/s':>9s} {'per proc':>9s} {'render%':>8s} "
          f"{'RSS MB':>8s} {'GPU MB':>8s}")
    for task in args.tasks:
        for n, th in [(n, th) for n in args.procs for th in args.threads]:
            r = run(task, n, args.batch, args.steps, args.size, th)
            rows.append(r)
            print(f"{task:18s} {n:5d} {th:4d} {args.batch:5d} {r['rendered_steps_per_s']:9.0f} {r['per_proc_steps_per_s']:9.0f} "
                  f"{100 * r['render_share']:7.0f}% {r['host_rss_mb_sum']:8.0f} {r['gpu_mem_used_mb'] or 0:8.0f}",
                  flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(rows=rows, cpu_count=os.cpu_count()), f, indent=1)


if __name__ == "__main__":
    main()
