"""Rendered Meta-World env steps/s: native physics + a 224x224 corner2 frame per env step,
over several processes (a benchmark, not a test).

    MUJOCO_GL=egl python bench/metaworld_render.py --procs 1 2 --batch 8 --steps 20          # CPU
    MUJOCO_GL=egl python bench/metaworld_render.py --procs 1 8 16 --batch 16 --steps 100 --out r.json  # GPU machine
    MUJOCO_GL=egl python bench/metaworld_render.py --procs 1 --batch 16 --tiled on off   # tiled vs per-frame
    MUJOCO_GL=egl python bench/metaworld_render.py --procs --farm-procs 1 8 16 --farm-batch 450 --steps 20  # farm only

Each process owns one NativeEnv (threads=1) and a MuJoCo renderer on --threads threads (each its own GL context:
EGL on the GPU machine's card, Mesa's software EGL on a CPU) and steps its batch with the
scripted expert (envs that finish are reset, so every step is a real one). A row reports
the total rendered env steps/s over all processes, the per-process rate, the share of time
spent rendering, the peak host RSS summed over processes, the GPU memory in use
(nvidia-smi, where there is one) and the GL renderer string (the card or Mesa's llvmpipe),
for each process count and rendering mode (--tiled on: the Renderer's tiled path, one
readback per batch; off: mujoco.Renderer one frame at a time; rows for each given).

Workers are started with 'spawn' (nothing of the parent's state is inherited) and run JAX
on the CPU (--worker-jax cpu: JAX_PLATFORMS=cpu): their JAX work is NativeEnv's per-step
rewards and the expert, tiny host-side programs, and a JAX process on the card would
preallocate most of its memory, so a second one would fail. A worker that cannot create
its renderer (or fails otherwise) reports one line naming MUJOCO_GL, the platform, the EGL
libraries found and the exception; the configuration becomes an error row and the next one
runs. With --out the JSON is rewritten (atomically) after every configuration.

Two designs, rows marked `design` in the table and the JSON:
- procs (--procs P): P processes, each with its own NativeEnv of --batch envs and its own
  renderer, as above (physics and drawing in every process);
- farm (--farm-procs P, default none): the collector's and evaluator's arrangement with
  --render-procs: one main process (spawned like the workers, its JAX as --worker-jax) with
  a NativeEnv of --farm-batch envs (default --batch; physics on --farm-threads threads,
  default all cores) stepping with the expert, and a render_procs.ProcessRenderFarm over P
  processes drawing its frames. The row's steps/s are rendered env steps/s of that one
  batch, render% the main process's share of time waiting for frames, RSS the peak RSS of
  the main process plus its P workers (/proc VmHWM, else psutil's current RSS; each also
  counts the shared-memory pages it touched).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import resource
import subprocess
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.jsonout import write_json  # noqa: E402
from bench.memory import process_peak_rss_mb  # noqa: E402
from envs.metaworld.gl_info import describe as _describe  # noqa: E402
from envs.metaworld.gl_info import failure, gl_setup


def _gl_renderer() -> str | None:
    """GL_RENDERER of the context current on this thread (the card, or llvmpipe for software)."""
    try:
        from OpenGL import GL

        return GL.glGetString(GL.GL_RENDERER).decode()
    except Exception:  # noqa: BLE001 (informational only)
        return None


def timed_loop(env, expert, render, state, steps: int, seed: int, k: int, size: int):
    """`steps` expert env steps of `env`, each after rendering its frames with `render(env)`;
    finished episodes restart (new variations from k on) so every step is a real one.
    Returns (seconds, seconds spent in render)."""
    import numpy as np

    from envs.metaworld.variations import sample_variations

    t_render, t0 = 0.0, time.perf_counter()
    for _ in range(steps):
        if bool(np.any(state.done)):
            state = env.reset(sample_variations(env.task, seed, range(k, k + env.num_envs)))
            k += env.num_envs
        t1 = time.perf_counter()
        frames = render(env)
        t_render += time.perf_counter() - t1
        state = env.step(state, np.asarray(expert(state.obs)))
    assert frames.shape == (env.num_envs, size, size, 3), frames.shape
    return time.perf_counter() - t0, t_render


def _worker(
    task: str,
    batch: int,
    steps: int,
    size: int,
    seed: int,
    barrier,
    out_q,
    threads: int = 1,
    worker_jax: str = "cpu",
    tiled: bool = True,
):
    # Before JAX is imported: its per-step programs run on the CPU (see the module docstring).
    if worker_jax == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
    else:  # JAX on the default backend: several processes share a card, so no preallocation
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    import faulthandler

    faulthandler.enable()  # a native crash prints the Python stack of every thread
    stage = "imports"
    try:
        import jax
        import numpy as np

        if worker_jax == "cpu":
            jax.config.update("jax_platforms", "cpu")  # in case something imported jax already
        stage = "import mujoco"  # it loads its GL backend (MUJOCO_GL) here
        import mujoco  # noqa: F401

        stage = "imports"
        from envs.metaworld.native import NativeEnv
        from envs.metaworld.render import Renderer
        from envs.metaworld.variations import sample_variations

        stage = "NativeEnv"
        env = NativeEnv(task, batch, threads=1)
        stage = "renderer"
        renderer = Renderer(env, size=size, threads=threads, tiled=tiled)
        gl_renderer = _gl_renderer()
        stage = "expert"
        expert = jax.jit(jax.vmap(env.task.expert))
        k = seed * 100000
        state = env.reset(sample_variations(env.task, seed, range(k, k + batch)))
        k += batch
        stage = "first frames"  # warm up: compile, first frames (threads > 1: their GL contexts)
        for _ in range(3):
            renderer.render(env)
            state = env.step(state, np.asarray(expert(state.obs)))
    except BaseException as e:  # noqa: BLE001 (one clear line to the parent, not a deep traceback)
        msg = failure(f"worker {seed}", stage, e)
        out_q.put(dict(worker=seed, stage=stage, error=msg))
        barrier.abort()  # the parent and the other workers stop waiting
        return
    try:
        barrier.wait()
    except threading.BrokenBarrierError:  # another worker failed: the parent reports it
        renderer.close()
        return
    stage = "timed steps"
    try:
        dt, t_render = timed_loop(env, expert, renderer.render, state, steps, seed, k, size)
    except BaseException as e:  # noqa: BLE001
        out_q.put(dict(worker=seed, stage=stage, error=f"worker {seed}: {stage} failed: {_describe(e)}"))
        return
    out_q.put(
        dict(
            worker=seed,
            seconds=dt,
            steps=steps * batch,
            render_seconds=t_render,
            gl_renderer=gl_renderer,
            jax_backend=jax.default_backend(),
            rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        )
    )
    renderer.close()


def gpu_memory_mb():
    try:
        out = subprocess.run(
            ["nvidia-smi", "--query-gpu=memory.used", "--format=csv,noheader,nounits"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout
        return float(out.split()[0])
    except Exception:
        return None


def _farm_main(
    task: str,
    batch: int,
    steps: int,
    size: int,
    procs: int,
    threads: int | None,
    out_q,
    worker_jax: str = "cpu",
    tiled: bool = True,
    setup_timeout: float = 300.0,
):
    """The farm design's main process: a NativeEnv of `batch` envs stepping with the expert,
    its frames drawn by a ProcessRenderFarm of `procs` processes."""
    if worker_jax == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
    else:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    import faulthandler

    faulthandler.enable()
    stage, farm = "imports", None
    try:
        t_setup = time.perf_counter()
        import jax
        import numpy as np

        if worker_jax == "cpu":
            jax.config.update("jax_platforms", "cpu")
        from envs.metaworld.native import NativeEnv
        from envs.metaworld.render_procs import ProcessRenderFarm
        from envs.metaworld.variations import sample_variations

        stage = "NativeEnv"
        env = NativeEnv(task, batch, threads=threads)
        stage = "render farm"  # its own errors name MUJOCO_GL and the worker's stage
        farm = ProcessRenderFarm(env, procs, size=size, tiled=tiled, timeout=setup_timeout)
        stage = "expert"
        expert = jax.jit(jax.vmap(env.task.expert))
        k = 0
        state = env.reset(sample_variations(env.task, 0, range(k, k + batch)))
        k += batch
        stage = "first frames"
        for _ in range(3):
            farm.render(env)
            state = env.step(state, np.asarray(expert(state.obs)))
        setup = time.perf_counter() - t_setup
        stage = "timed steps"
        dt, t_render = timed_loop(env, expert, farm.render, state, steps, 0, k, size)
        rss = [process_peak_rss_mb()] + [process_peak_rss_mb(pid) for pid in farm.pids]
        out_q.put(
            dict(
                seconds=dt,
                steps=steps * batch,
                render_seconds=t_render,
                setup_s=setup,
                gl_renderer=farm.gl_renderers[0],
                jax_backend=jax.default_backend(),
                physics_threads=env.threads,
                rss_mb=None if None in rss else sum(rss),
                main_rss_mb=rss[0],
                gpu_mem_used_mb=gpu_memory_mb(),
            )
        )
    except BaseException as e:  # noqa: BLE001 (one line to the parent)
        out_q.put(dict(error=f"farm main: {stage} failed: {_describe(e)}"))
    finally:
        if farm is not None:
            farm.close()


def run_farm(
    task: str,
    procs: int,
    batch: int,
    steps: int,
    size: int,
    threads: int | None = None,
    worker_jax: str = "cpu",
    setup_timeout: float = 300.0,
    tiled: bool = True,
) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(
        target=_farm_main, args=(task, batch, steps, size, procs, threads, q, worker_jax, tiled, setup_timeout)
    )
    row = dict(
        design="farm",
        task=task,
        procs=procs,
        threads=1,
        tiled=tiled,
        batch=batch,
        size=size,
        steps_per_proc=steps * batch,
    )
    p.start()
    t0 = time.perf_counter()
    r = None
    while r is None:
        try:
            r = q.get(timeout=1.0)
        except queue.Empty:
            if p.exitcode is not None:
                try:
                    r = q.get(timeout=2.0)
                except queue.Empty:
                    r = dict(
                        error=f"farm main exited with code {p.exitcode} and no result "
                        "(a native crash: its stack is on stderr above)"
                    )
            elif time.perf_counter() - t0 > setup_timeout + 60 + 10 * steps:
                p.terminate()
                r = dict(error=f"farm main gave no result within {setup_timeout + 60 + 10 * steps:.0f} s")
    p.join(30)
    if p.exitcode is None:
        p.terminate()
        p.join(5)
    if "error" in r:
        row.update(error=r["error"], worker_errors=[r["error"]])
        return row
    row.update(
        rendered_steps_per_s=r["steps"] / r["seconds"],
        per_proc_steps_per_s=r["steps"] / r["seconds"] / procs,
        render_share=r["render_seconds"] / r["seconds"],
        host_rss_mb_sum=r["rss_mb"],
        main_rss_mb=r["main_rss_mb"],
        gpu_mem_used_mb=r["gpu_mem_used_mb"],
        gl_renderer=r["gl_renderer"],
        worker_jax_backend=r["jax_backend"],
        physics_threads=r["physics_threads"],
        setup_s=r["setup_s"],
    )
    return row


def run(
    task: str,
    procs: int,
    batch: int,
    steps: int,
    size: int,
    threads: int = 1,
    worker_jax: str = "cpu",
    setup_timeout: float = 300.0,
    tiled: bool = True,
) -> dict:
    ctx = mp.get_context("spawn")  # never fork: no CUDA/JAX/GL state of this process in the workers
    barrier, q = ctx.Barrier(procs + 1), ctx.Queue()
    ps = [
        ctx.Process(target=_worker, args=(task, batch, steps, size, i, barrier, q, threads, worker_jax, tiled))
        for i in range(procs)
    ]
    for p in ps:
        p.start()
    row = dict(
        design="procs",
        task=task,
        procs=procs,
        threads=threads,
        tiled=tiled,
        batch=batch,
        size=size,
        steps_per_proc=steps * batch,
    )
    # Wait at the barrier on a helper thread, watching for a worker that died without a word
    # (a native crash) or a setup that hangs: either breaks the barrier.
    passed = threading.Event()

    def wait():
        try:
            barrier.wait()
            passed.set()
        except threading.BrokenBarrierError:
            pass

    waiter = threading.Thread(target=wait, daemon=True)
    waiter.start()
    t_setup = time.perf_counter()
    while waiter.is_alive():
        waiter.join(0.5)
        if waiter.is_alive() and (
            any(p.exitcode is not None for p in ps) or time.perf_counter() - t_setup > setup_timeout
        ):
            barrier.abort()
    t0 = time.perf_counter()
    row["setup_s"] = t0 - t_setup
    results, errors = [], []
    while len(results) + len(errors) < procs:
        try:
            r = q.get(timeout=1.0)
        except queue.Empty:
            if all(p.exitcode is not None for p in ps):  # drain what is left, then give up on the rest
                try:
                    r = q.get(timeout=2.0)
                except queue.Empty:
                    break
            else:
                continue
        (errors if "error" in r else results).append(r)
    wall = time.perf_counter() - t0
    mem = gpu_memory_mb()
    for p in ps:
        p.join(30)
        if p.exitcode is None:
            p.terminate()
            p.join(5)
    heard = {r["worker"] for r in results + errors}
    errors += [
        dict(
            worker=i,
            error=f"worker {i} exited with code {p.exitcode} and no result "
            "(a native crash: its stack is on stderr above)",
        )
        for i, p in enumerate(ps)
        if i not in heard and p.exitcode not in (0, None)
    ]
    if not passed.is_set() and not errors:
        errors.append(dict(worker=None, error=f"the workers were not ready after {setup_timeout:.0f} s"))
    if errors or len(results) < procs:
        row["error"] = errors[0]["error"] if errors else f"only {len(results)} of {procs} workers reported"
        row["worker_errors"] = [e["error"] for e in errors]
        return row
    total = sum(r["steps"] for r in results)
    row.update(
        rendered_steps_per_s=total / wall,
        per_proc_steps_per_s=sum(r["steps"] / r["seconds"] for r in results) / procs,
        render_share=sum(r["render_seconds"] for r in results) / sum(r["seconds"] for r in results),
        host_rss_mb_sum=sum(r["rss_mb"] for r in results),
        gpu_mem_used_mb=mem,
        gl_renderer=results[0]["gl_renderer"],
        worker_jax_backend=results[0]["jax_backend"],
    )
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python bench/metaworld_render.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: MUJOCO_GL=egl python bench/metaworld_render.py --procs 1 2 --batch 8 --steps 20",
    )
    ap.add_argument("--tasks", nargs="+", default=["pick-place-v3"])
    ap.add_argument(
        "--procs",
        type=int,
        nargs="*",
        default=[1],
        help="procs design rows: P processes each stepping and drawing its own batch (none: no rows)",
    )
    ap.add_argument(
        "--farm-procs",
        type=int,
        nargs="*",
        default=[],
        help="farm design rows: one main process, frames from a ProcessRenderFarm of P processes",
    )
    ap.add_argument("--farm-batch", type=int, default=None, help="the farm main's envs (default: --batch)")
    ap.add_argument(
        "--farm-threads", type=int, default=None, help="the farm main's physics threads (default: all cores)"
    )
    ap.add_argument("--batch", type=int, default=8, help="envs per process")
    ap.add_argument("--steps", type=int, default=20, help="timed env steps per process")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=[1],
        help="render threads per process (each its own GL context); rows for every procs x threads",
    )
    ap.add_argument(
        "--tiled",
        nargs="+",
        choices=["on", "off"],
        default=["on"],
        help="on: tiled rendering (one readback per batch), off: one frame at a time; rows for each",
    )
    ap.add_argument(
        "--worker-jax",
        choices=["cpu", "default"],
        default="cpu",
        help="JAX backend of the workers: cpu (JAX_PLATFORMS=cpu), or JAX's default (the GPU "
        "where there is one; no memory preallocation)",
    )
    ap.add_argument(
        "--setup-timeout",
        type=float,
        default=300.0,
        help="seconds the workers may take to get ready (imports, env, renderer, first frames)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    rows = []
    info = dict(cpu_count=os.cpu_count(), worker_jax=args.worker_jax, gl=gl_setup(), argv=sys.argv[1:])

    def save(complete=False):
        write_json(args.out, dict(rows=rows, complete=complete, **info))

    print(f"MUJOCO_GL={info['gl']['MUJOCO_GL']}, workers' JAX: {args.worker_jax}", flush=True)
    print(
        f"{'design':6s} {'task':18s} {'procs':>5s} {'thr':>4s} {'tiled':>5s} {'batch':>5s} {'steps/s':>9s} "
        f"{'per proc':>9s} {'render%':>8s} {'RSS MB':>8s} {'GPU MB':>8s}  GL renderer",
        flush=True,
    )
    save()
    farm_batch = args.farm_batch or args.batch
    for task in args.tasks:
        configs = [("procs", n, th, tl, args.batch) for n in args.procs for th in args.threads for tl in args.tiled]
        configs += [("farm", n, 1, tl, farm_batch) for n in args.farm_procs for tl in args.tiled]
        for design, n, th, tl, batch in configs:
            if design == "procs":
                r = run(
                    task, n, batch, args.steps, args.size, th, args.worker_jax, args.setup_timeout, tiled=tl == "on"
                )
            else:
                r = run_farm(
                    task,
                    n,
                    batch,
                    args.steps,
                    args.size,
                    args.farm_threads,
                    args.worker_jax,
                    args.setup_timeout,
                    tiled=tl == "on",
                )
            rows.append(r)
            save()
            head = f"{design:6s} {task:18s} {n:5d} {th:4d} {tl:>5s} {batch:5d}"
            if "error" in r:
                print(f"{head} FAILED: {r['error']}", flush=True)
                for e in r["worker_errors"][1:4]:
                    print(f"{'':25s}   also: {e}", flush=True)
                continue
            print(
                f"{head} {r['rendered_steps_per_s']:9.0f} {r['per_proc_steps_per_s']:9.0f} "
                f"{100 * r['render_share']:7.0f}% {r['host_rss_mb_sum'] or 0:8.0f} "
                f"{r['gpu_mem_used_mb'] or 0:8.0f}  {r['gl_renderer']}",
                flush=True,
            )
    save(complete=True)
    failed = sum("error" in r for r in rows)
    if failed:
        print(f"{failed} of {len(rows)} configurations failed", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
