"""Scripted-expert success rate per task: our jnp experts in our env (native or MJX backend)
next to metaworld's own policies in metaworld's own envs, on the same evaluation variations.

    python bench/metaworld_expert.py --tasks MT50 --seeds 10 --out expert.json --markdown expert.md
    python bench/metaworld_expert.py --tasks reach push --backend mjx --seeds 10       # GPU machine

Episodes stop at the first success, horizon 500 (docs/design.md, Evaluation: Meta-World). Also reports each side's wall
time (ours batched over the seeds, upstream one env after another).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402


def upstream_success(name: str, rand_vecs) -> tuple[list[bool], float]:
    from envs.metaworld.reference import ReferenceEnv, reference_policy

    t0 = time.perf_counter()
    out = []
    for rv in rand_vecs:
        env, policy = ReferenceEnv(name, rv), reference_policy(name)
        obs, ok = env.reset(), False
        for _ in range(500):
            obs, _, info = env.step(policy.get_action(obs))
            if info["success"]:
                ok = True
                break
        out.append(ok)
        env.close()
    return out, time.perf_counter() - t0


def ours_success(name: str, seeds, backend: str) -> tuple[list[bool], float]:
    from eval.metaworld import expert_policy
    from eval.metaworld.runner import run_task

    t0 = time.perf_counter()
    r = run_task(name, expert_policy(), seeds, backend=backend)
    return [bool(s) for s in r["success"]], time.perf_counter() - t0


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def main(argv=None):
    from envs.metaworld import registry
    from envs.metaworld.variations import eval_variations

    ap = argparse.ArgumentParser(
        prog="python bench/metaworld_expert.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python bench/metaworld_expert.py --tasks MT50 --seeds 10 --out expert.json",
    )
    ap.add_argument("--tasks", nargs="+", default=["MT50"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--backend", choices=("native", "mjx"), default="native")
    ap.add_argument("--no-upstream", action="store_true", help="skip metaworld's own policies")
    ap.add_argument("--out", default=None)
    ap.add_argument("--markdown", default=None)
    args = ap.parse_args(argv)
    rows = []
    seeds = list(range(args.seeds))
    print(f"{'task':30s} {'ours':>6s} {'upstream':>8s} {'ours s':>7s} {'up s':>7s}", flush=True)
    for name in registry.resolve(args.tasks):
        ours, t_ours = ours_success(name, seeds, args.backend)
        up, t_up = (None, None) if args.no_upstream else upstream_success(name, eval_variations(name, seeds))
        rows.append(
            dict(
                task=name,
                ours=float(np.mean(ours)),
                upstream=None if up is None else float(np.mean(up)),
                same_episodes=None if up is None else int(sum(a == b for a, b in zip(ours, up))),
                ours_seconds=t_ours,
                upstream_seconds=t_up,
                backend=args.backend,
            )
        )
        r = rows[-1]
        print(
            f"{name:30s} {r['ours']:6.2f} {_fmt(r['upstream'], '.2f'):>8s} {t_ours:7.1f} {t_up or 0:7.1f}", flush=True
        )
    mean_ours = float(np.mean([r["ours"] for r in rows]))
    mean_up = None if args.no_upstream else float(np.mean([r["upstream"] for r in rows]))
    print(f"mean: ours {mean_ours:.3f}" + ("" if mean_up is None else f", upstream {mean_up:.3f}"))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(rows=rows, mean_ours=mean_ours, mean_upstream=mean_up, seeds=args.seeds), f, indent=1)
    if args.markdown:
        lines = ["| task | ours | metaworld | same outcome |", "|---|---|---|---|"]
        for r in rows:
            same = "-" if r["same_episodes"] is None else f"{r['same_episodes']}/{args.seeds}"
            lines.append(f"| {r['task']} | {r['ours']:.1f} | {_fmt(r['upstream'], '.1f')} | {same} |")
        lines.append(f"| **mean** | **{mean_ours:.3f}** | **{_fmt(mean_up, '.3f')}** | |")
        with open(args.markdown, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
