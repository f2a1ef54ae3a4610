"""Wall time of the Meta-World evaluation with images (a benchmark, not a test): the paper-size
image model, untrained, every episode its full 500 steps (as every evaluation runs them),
over a task set x N seeds through eval.metaworld.runner.run_tasks (every env of every task in one
batch, one policy call per step, MuJoCo frames 224x224), next to the same work done
the reference way: a sequential loop over `metaworld`'s own envs rendering through their
own renderer with the policy at batch 1, timed on a few steps and scaled to the same number
of env steps.

    MUJOCO_GL=egl python bench/eval_wall.py --tasks ML45 --seeds 10 --out eval_ml45.json   # GPU machine
    MUJOCO_GL=egl python bench/eval_wall.py --tasks reach-v3 --seeds 2 --preset tiny --max-steps 20   # CPU

With --out the JSON is written (atomically) at the start (the settings, `complete: false`),
after the batched evaluation and after the reference loop, so a run cut off by an outer
timeout leaves what it finished.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.jsonout import write_json  # noqa: E402
from bench.memory import TreeMemory  # noqa: E402


def untrained_policy(preset: str, seed: int = 0):
    """A Phase II agent with random weights and hashed-words text prompts (no learned encoder
    to load: the prompts' cost, a few tokens a task, is what matters here)."""
    from dm_jax.agent import Agent
    from dm_jax.config import get_config
    from dm_jax.model import init_params
    from dm_jax.objectives import get_objective
    from dm_jax.prompts import build_prompt_encoder
    from eval.metaworld import model_policy

    cfg = get_config(preset)
    agent = Agent(
        cfg,
        init_params(cfg, jax.random.PRNGKey(seed)),
        get_objective("dualmind", 2),
        encoder=build_prompt_encoder("hashed-words", hashed_dim=cfg.text_prompt_dim),
        dtype=jnp.bfloat16 if jax.default_backend() == "gpu" else jnp.float32,
    )
    return model_policy(agent), cfg


def reference_loop(names, policy, steps: int) -> dict:
    """`metaworld`'s env.step + env.render (its own MuJoCo renderer, corner2, 224x224) with the
    policy at batch 1, one env after another: seconds per env step over `steps` steps of each task."""
    from envs.metaworld.reference import ReferenceEnv, eval_rand_vecs

    total, n = 0.0, 0
    for name in names:
        ref = ReferenceEnv(
            name, eval_rand_vecs()[name][0], render_mode="rgb_array", camera_name="corner2", width=224, height=224
        )
        obs = ref.reset()
        carry = policy.init([name])
        frame = ref.env.render()
        for k in range(steps + 1):
            if k == 1:  # the first step compiles the batch-1 policy
                t0 = time.perf_counter()
            o = dict(
                obs=obs[None].astype(np.float32), proprio=np.zeros((1, 44), np.float32), steps=np.asarray([k], np.int32)
            )
            o["proprio"][0, :39] = obs
            o["frames"] = np.ascontiguousarray(frame[None])
            a, carry = policy.act(carry, o, jax.random.PRNGKey(k))
            obs, _, _ = ref.step(a[0, :4])
            frame = ref.env.render()
        total += time.perf_counter() - t0
        n += steps
        ref.close()
    return dict(seconds_per_step=total / n, steps=n, tasks=len(names))


def main(argv=None):
    from envs.metaworld.registry import resolve
    from eval.metaworld.runner import run_tasks

    ap = argparse.ArgumentParser(
        prog="python bench/eval_wall.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: MUJOCO_GL=egl python bench/eval_wall.py --tasks reach-v3 --seeds 2 --preset tiny "
        "--max-steps 20",
    )
    ap.add_argument("--tasks", nargs="+", default=["ML45"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--max-steps", type=int, default=None, help="cap the episodes (CPU smoke runs)")
    ap.add_argument("--reference-tasks", type=int, default=3, help="tasks timed in the sequential metaworld loop")
    ap.add_argument("--reference-steps", type=int, default=50)
    ap.add_argument(
        "--render-procs",
        type=int,
        default=0,
        help="draw the frames in this many worker processes (0: threads in this process)",
    )
    ap.add_argument(
        "--lanes",
        type=int,
        default=1,
        help="native: seeds split into N lanes whose frames are drawn while the lane before acts and steps",
    )
    ap.add_argument(
        "--backend",
        default="native",
        choices=["native", "warp"],
        help="native: MuJoCo C + OpenGL frames; warp: MuJoCo Warp physics + its ray-cast frames on the GPU",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    names = resolve(args.tasks)
    write_json(
        args.out,
        dict(
            tasks=len(names),
            seeds=args.seeds,
            preset=args.preset,
            complete=False,
            stage="building the policy and running eval.metaworld.runner.run_tasks",
            device=jax.devices()[0].device_kind,
            mujoco_gl=os.environ.get("MUJOCO_GL"),
        ),
    )
    policy, cfg = untrained_policy(args.preset)

    t0 = time.perf_counter()
    timings = {}
    with TreeMemory() as mem:  # the main process and its render workers
        out = run_tasks(
            names,
            policy,
            range(args.seeds),
            max_steps=args.max_steps,
            render_procs=args.render_procs,
            backend=args.backend,
            lanes=args.lanes,
            timings=timings,
        )
    wall = time.perf_counter() - t0
    env_steps = int(sum(np.asarray(r["length"]).sum() for r in out.values()))
    row = dict(
        backend=args.backend,
        lanes=args.lanes,
        tasks=len(names),
        seeds=args.seeds,
        preset=args.preset,
        env_steps=env_steps,
        wall_s=wall,
        env_steps_per_s=env_steps / wall,
        timings_s=timings,
        device=jax.devices()[0].device_kind,
        peak_host_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        **mem.summary(),
    )
    try:
        row["device_peak_mb"] = (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use", 0) / 2**20
    except Exception:  # noqa: BLE001
        pass
    print(
        f"eval.metaworld run_tasks: {len(names)} tasks x {args.seeds} seeds, {env_steps} env steps "
        f"with frames in {wall:.1f} s ({env_steps / wall:.0f} steps/s); "
        f"host RSS: main {row['peak_host_rss_mb']:.0f} MB, "
        f"tree of {row['tree_max_procs']} processes {row['tree_rss_peak_mb'] or 0:.0f} MB at its peak "
        f"(sum of their own peaks {row['tree_hwm_sum_mb'] or 0:.0f} MB)",
        flush=True,
    )
    loop = max(timings.get("steps", 1) - 1, 1)
    print(
        "  where it went: "
        + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items() if k != "steps")
        + "; per later step: "
        + ", ".join(f"{k} {1e3 * timings.get(k, 0.0) / loop:.1f} ms" for k in ("obs", "render", "policy", "env_step")),
        flush=True,
    )
    row["mujoco_gl"] = os.environ.get("MUJOCO_GL")
    write_json(
        args.out,
        dict(
            row,
            complete=not args.reference_tasks,
            stage="the sequential metaworld reference loop" if args.reference_tasks else "done",
        ),
    )
    if args.reference_tasks:
        ref = reference_loop(names[: args.reference_tasks], policy, args.reference_steps)
        row["reference"] = ref
        row["reference_extrapolated_s"] = ref["seconds_per_step"] * env_steps
        print(
            f"sequential metaworld loop: {1 / ref['seconds_per_step']:.1f} steps/s over {ref['steps']} steps -> "
            f"{row['reference_extrapolated_s']:.0f} s for the same {env_steps} env steps "
            f"({row['reference_extrapolated_s'] / wall:.1f}x)",
            flush=True,
        )
        write_json(args.out, dict(row, complete=True, stage="done"))


if __name__ == "__main__":
    main()
