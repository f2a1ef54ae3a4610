"""How far the maze's start-goal lengths are from the exact shortest path (a measurement).

    python bench/maze_shortest_path.py [--episodes 100] [--seeds 1] [--json out.json]

Draws the evaluation episodes of eval.habitat (the 4 evaluation scenes x easy / medium /
hard, `--episodes` per scene, band and seed, the same keys) and compares, per episode,
against the exact shortest path in the free space (envs/maze/anyangle.ExactPlanner):
- `anyangle`: the env's SPL l and band length (the visibility graph, anyangle.py);
- `lattice`: the grid distance field at the start (geodesic.py), what l was before.
Prints the relative error (length / exact - 1) as mean, p95, max and min, and how many
episodes' exact length lies outside their band.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

if "--xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def measure(episodes: int, seeds: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs.maze import BANDS, DIFFICULTIES, MazeConfig, MazeEnv
    from envs.maze import scene as scene_lib
    from envs.maze.anyangle import ExactPlanner
    from envs.maze.splits import EVAL_SCENES
    from eval.habitat import EVAL_DIFFICULTIES, episode_keys

    cfg = MazeConfig(render_obs=False)
    env = MazeEnv.from_names(EVAL_SCENES, cfg)
    reset = jax.jit(jax.vmap(env.reset))
    rows = []
    for s, name in enumerate(EVAL_SCENES):
        planner = ExactPlanner(scene_lib.build(name, cfg).walls, cfg.radius, cfg.cell_size)
        for d in (DIFFICULTIES.index(x) for x in EVAL_DIFFICULTIES):
            for seed in range(seeds):
                keys = episode_keys(seed, name, d, episodes)
                st = jax.device_get(reset(keys, jnp.full(episodes, s, jnp.int32), jnp.full(episodes, d, jnp.int32)))
                for i in range(episodes):
                    exact = planner.length(st.pos[i], st.goal_pos[i])
                    rows.append(
                        dict(
                            scene=name,
                            difficulty=DIFFICULTIES[d],
                            exact=exact,
                            anyangle=float(st.geodesic[i]),
                            lattice=float(st.distance_to_goal[i]),
                            valid=bool(st.valid[i]),
                        )
                    )
    out = {"episodes": len(rows), "invalid": sum(not r["valid"] for r in rows)}
    for method in ("anyangle", "lattice"):
        err = np.array([r[method] / r["exact"] - 1 for r in rows])
        out[method] = {
            "mean": float(err.mean()),
            "p95": float(np.percentile(err, 95)),
            "max": float(err.max()),
            "min": float(err.min()),
        }
    outside = [
        r
        for r in rows
        if not BANDS[DIFFICULTIES.index(r["difficulty"])][0]
        <= r["exact"]
        <= BANDS[DIFFICULTIES.index(r["difficulty"])][1]
    ]
    out["exact_outside_band"] = len(outside)
    out["worst_exact_below_band_m"] = min(
        [r["exact"] - BANDS[DIFFICULTIES.index(r["difficulty"])][0] for r in rows] + [0.0]
    )
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100, help="per scene, band and seed")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.seeds < 1:
        sys.exit("error: --episodes and --seeds must be >= 1")
    t0 = time.perf_counter()
    out = measure(args.episodes, args.seeds)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"{out['episodes']} episodes ({out['invalid']} invalid), {out['seconds']} s")
    print(f"{'method':10} {'mean':>8} {'p95':>8} {'max':>8} {'min':>8}  (length / exact - 1)")
    for m in ("anyangle", "lattice"):
        e = out[m]
        print(f"{m:10} {e['mean']:>8.3%} {e['p95']:>8.3%} {e['max']:>8.3%} {e['min']:>8.3%}")
    print(f"exact length outside the episode's band: {out['exact_outside_band']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
