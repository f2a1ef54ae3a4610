"""Meta-World expert-collection throughput (a benchmark, not a test): `envs.metaworld.collect`
into a fresh directory, timed, with what it wrote.

    MUJOCO_GL=egl python bench/metaworld_collect.py --tasks reach-v3 pick-place-v3 door-open-v3 \
        --episodes 64 --batch 64 --out collect.json                      # GPU machine
    MUJOCO_GL=egl python bench/metaworld_collect.py --tasks reach-v3 --episodes 4 --batch 4   # CPU

Per --obs mode (image, state), a row after each task, cumulative over the tasks so far:
episodes/s, stored frames (steps)/s and MB/s written (the dataset directory's size over the
wall time, compile and the first frames included, as a user of `collect` sees it), expert
SR, peak host RSS (the main process's, and its process tree's with the render workers:
bench/memory.py). The JSON is rewritten (atomically) after every row, so a run cut off by a
time limit keeps the tasks it finished.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.jsonout import write_json  # noqa: E402
from bench.memory import TreeMemory  # noqa: E402


def dir_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def main(argv=None):
    p = argparse.ArgumentParser(
        prog="python bench/metaworld_collect.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: MUJOCO_GL=egl python bench/metaworld_collect.py --tasks reach-v3 --episodes 4 --batch 4",
    )
    p.add_argument("--tasks", nargs="+", default=["reach-v3", "pick-place-v3", "door-open-v3"])
    p.add_argument("--episodes", type=int, default=32, help="episodes per task")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--threads", type=int, default=None, help="physics + render threads (default: all cores)")
    p.add_argument(
        "--render-procs",
        type=int,
        default=0,
        help="draw the frames in this many worker processes (0: threads in this process)",
    )
    p.add_argument("--obs", nargs="+", default=["image", "state"], choices=["image", "state"])
    p.add_argument(
        "--backend",
        default="native",
        choices=["native", "warp"],
        help="native: MuJoCo C + OpenGL frames; warp: MuJoCo Warp physics + ray-cast frames (GPU)",
    )
    p.add_argument(
        "--tasks-at-once",
        type=int,
        default=1,
        help="collect the tasks side by side on threads (collect's tasks_at_once): one row for all",
    )
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)

    import jax

    from envs.metaworld.collect import collect

    rows = []
    meta = dict(jax=jax.__version__, cpu_cores=os.cpu_count(), argv=sys.argv[1:], MUJOCO_GL=os.environ.get("MUJOCO_GL"))
    for obs in args.obs:
        out = tempfile.mkdtemp(prefix=f"mw_collect_{obs}_")
        t, summary = time.perf_counter(), []
        # one task at a time, a row (and the JSON) after each; or all side by side, one row
        groups = [args.tasks] if args.tasks_at_once > 1 else [[name] for name in args.tasks]
        done = []
        for i, group in enumerate(groups):
            t_task = time.perf_counter()
            with TreeMemory() as mem:  # the main process and its render workers
                rows_now = collect(
                    group,
                    out,
                    args.episodes,
                    batch=args.batch,
                    obs=obs,
                    threads=args.threads,
                    render_procs=args.render_procs if obs == "image" else 0,
                    backend=args.backend,
                    progress_bar=False,
                    log=lambda *_: None,
                    tasks_at_once=args.tasks_at_once,
                )
            done += group
            summary = [r for r in rows_now if r["task"] in done]
            task = group[-1]
            task_rows = [r for r in rows_now if r["task"] in group]
            wall = time.perf_counter() - t
            episodes = sum(r["episodes"] for r in summary)
            steps = sum(r["steps"] for r in summary)
            nbytes = dir_bytes(out)
            row = dict(
                backend=args.backend,
                obs=obs,
                render_procs=args.render_procs,
                tasks_at_once=args.tasks_at_once,
                tasks=len(done),
                last_task=task,
                task_seconds=time.perf_counter() - t_task,
                task_steps=sum(r["steps"] for r in task_rows),
                episodes=episodes,
                written=sum(r["written"] for r in summary),
                steps=steps,
                seconds=wall,
                episodes_per_s=episodes / wall,
                steps_per_s=steps / wall,
                mb_written=nbytes / 1e6,
                mb_per_s=nbytes / 1e6 / wall,
                expert_sr=sum(r["written"] for r in summary) / max(episodes, 1),
                rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                **mem.summary(),
            )
            rows.append(row)
            last = obs == args.obs[-1] and i == len(groups) - 1
            write_json(args.out, dict(meta, rows=rows, complete=last))
            print(
                f"{obs:5s} {len(done)}/{len(args.tasks)} tasks ({task}): {episodes:5d} episodes {steps:7d} steps in "
                f"{wall:6.1f} s: {row['episodes_per_s']:6.2f} episodes/s {row['steps_per_s']:8.1f} steps/s "
                f"{row['mb_per_s']:6.1f} MB/s (expert SR {row['expert_sr']:.3f}, rss {row['rss_mb']:.0f} MB, "
                f"{row['tree_max_procs']} processes {row['tree_rss_peak_mb'] or 0:.0f} MB)",
                flush=True,
            )
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
