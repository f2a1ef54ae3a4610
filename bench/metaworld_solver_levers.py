"""What MJX's speed levers do to the tasks, measured in MuJoCo C (a benchmark, not a test):
the scripted expert on the evaluation variations with the shipped model, the MJX-adapted
geometry, and the adapted geometry with fewer solver / line-search iterations or the CG
solver. Per setting: expert success rate, episodes whose outcome differs from the shipped
model's, the largest observation drift from the shipped run over the first
--compare-steps steps (hand, gripper, object positions: obs[0:7]), and native steps/s.

    python bench/metaworld_solver_levers.py --tasks MT50 --seeds 10 --out levers.json

MuJoCo C runs these models in float64 with the same constraint solver MJX implements
(Newton/CG with a line search, stopping at the model's tolerance or the iteration cap), so
what a cap does to the physics shows here; what it buys in speed shows on the GPU
(bench/metaworld_step.py --iterations/--ls-iterations/--solver). Capping iterations matters
more on MJX: under vmap the solver loop runs until the slowest env of the batch converges.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

# name -> MjxOptions fields (None: the shipped model, unadapted)
SETTINGS = {
    "shipped": None,
    "adapted 50/50": dict(),
    "adapted 10/10": dict(iterations=10, ls_iterations=10),
    "adapted 4/8": dict(iterations=4, ls_iterations=8),
    "adapted 2/4": dict(iterations=2, ls_iterations=4),
    "adapted 1/4": dict(iterations=1, ls_iterations=4),
    "adapted CG 10/10": dict(solver="cg", iterations=10, ls_iterations=10),
    "adapted pyramidal 50/50": dict(cone="pyramidal"),
    "adapted pyramidal 10/10": dict(cone="pyramidal", iterations=10, ls_iterations=10),
}


def expert_run(name: str, rvs, steps: int, model=None, compare_steps: int = 100) -> dict:
    """Our expert in closed loop on a NativeEnv (optionally on another model); returns the
    per-seed success, the first compare_steps observations and the steps/s."""
    from envs.metaworld.native import NativeEnv

    env = NativeEnv(name, len(rvs), threads=1, stop_on_success=True, max_steps=steps, model=model)
    expert = jax.jit(jax.vmap(env.task.expert))
    s = env.reset(rvs)
    obs = [np.asarray(s.obs)]
    n_steps, t = 0, 0.0
    for k in range(steps):
        if bool(np.all(s.done)):
            break
        a = np.clip(np.asarray(expert(s.obs)), -1, 1)
        live = int((~np.asarray(s.done)).sum())
        t0 = time.perf_counter()
        s = env.step(s, a)
        if k:  # the first step compiles the jitted obs/reward functions
            t += time.perf_counter() - t0
            n_steps += live
        if k < compare_steps:
            obs.append(np.asarray(s.obs))
    env.close()
    return dict(
        success=np.asarray(s.ever_success).astype(bool),
        obs=np.stack(obs),
        steps_per_s=n_steps / t if t else float("nan"),
        wall_s=t,
    )


def main(argv=None):
    from envs.metaworld import tasks as task_lib
    from envs.metaworld.mjx_model import MjxOptions, adapt_for_mjx
    from envs.metaworld.registry import resolve
    from envs.metaworld.variations import eval_variations

    ap = argparse.ArgumentParser(
        prog="python bench/metaworld_solver_levers.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python bench/metaworld_solver_levers.py --tasks MT50 --seeds 10 --out levers.json",
    )
    ap.add_argument("--tasks", nargs="+", default=["MT50"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--compare-steps", type=int, default=100)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    names = resolve(args.tasks)
    rows = []
    print(f"{'task':28s} " + " ".join(f"{s[:16]:>16s}" for s in args.settings), flush=True)
    for name in names:
        rvs = np.asarray(eval_variations(name, list(range(args.seeds))))
        task = task_lib.make(name)
        runs = {}
        for setting in args.settings:
            opts = SETTINGS[setting]
            model = None if opts is None else adapt_for_mjx(task.xml_path, task, MjxOptions(**opts))
            runs[setting] = expert_run(name, rvs, args.steps, model, args.compare_steps)
        ref = runs.get("shipped")
        cells = []
        for setting, r in runs.items():
            row = dict(
                task=name,
                setting=setting,
                seeds=args.seeds,
                sr=float(r["success"].mean()),
                steps_per_s=r["steps_per_s"],
            )
            if ref is not None:
                k = min(len(ref["obs"]), len(r["obs"]))
                row["outcome_changed"] = int((ref["success"] != r["success"]).sum())
                row["pos_drift"] = float(np.abs(ref["obs"][:k, :, 0:7] - r["obs"][:k, :, 0:7]).max())
            rows.append(row)
            cells.append(f"{row['sr']:.1f} {row.get('outcome_changed', 0):d} {row.get('pos_drift', 0):.0e}")
        print(f"{name:28s} " + " ".join(f"{c:>16s}" for c in cells), flush=True)
    summary = {}
    for setting in args.settings:
        rs = [r for r in rows if r["setting"] == setting]
        summary[setting] = dict(
            sr=float(np.mean([r["sr"] for r in rs])),
            outcome_changed=int(sum(r.get("outcome_changed", 0) for r in rs)),
            worst_pos_drift=float(max(r.get("pos_drift", 0.0) for r in rs)),
            median_pos_drift=float(np.median([r.get("pos_drift", 0.0) for r in rs])),
            steps_per_s=float(np.mean([r["steps_per_s"] for r in rs])),
        )
    print(
        f"\n{'setting':18s} {'expert SR':>9s} {'changed':>8s} "
        f"{'median drift':>12s} {'worst drift':>11s} {'steps/s':>8s}"
    )
    for setting, v in summary.items():
        print(
            f"{setting:18s} {v['sr']:9.3f} {v['outcome_changed']:8d} {v['median_pos_drift']:12.2e} "
            f"{v['worst_pos_drift']:11.2e} {v['steps_per_s']:8.0f}"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(rows=rows, summary=summary, seeds=args.seeds, tasks=names), f, indent=1)


if __name__ == "__main__":
    main()
