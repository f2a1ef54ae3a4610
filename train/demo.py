"""The quick-start job: maze expert data, Phase I, Phase II and eval.habitat, `tiny` preset.

    python -m train.demo [--workdir runs/demo] [--episodes 60] [--steps1 300] [--steps2 2000] [--greedy]

1. collects expert (shortest-path follower) episodes in the four evaluation scenes of the
   ImageNav maze (envs/maze), 224x224 RGB with the goal image as the prompt;
2. trains DualMind's Phase I (self-supervised) on them, then Phase II (goal-image prompted
   imitation through cross-attention) from that checkpoint;
3. evaluates the model with eval.habitat next to the expert and a random policy (actions
   sampled from the 4-way softmax: docs/design.md, Evaluation: ImageNav maze), and prints the SR/SPL
   table. Nothing is downloaded; every stage resumes from what it wrote.
"""

from __future__ import annotations

import argparse
import os
import time

from dm_jax.argtypes import int_at_least
from dm_jax.cli import examples
from dm_jax.progress import add_progress_argument
from envs.maze.collect import collect, preset_scenes
from train.loop import TrainConfig, run


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m train.demo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("python -m train.demo --workdir runs/demo --no-progress"),
    )
    ap.add_argument("--workdir", default="runs/demo")
    ap.add_argument("--episodes", type=int_at_least(1), default=60, help="expert episodes per scene")
    ap.add_argument("--steps1", type=int_at_least(1), default=300, help="Phase I gradient steps")
    ap.add_argument("--steps2", type=int_at_least(1), default=2000, help="Phase II gradient steps")
    ap.add_argument("--batch-size", type=int_at_least(1), default=16)
    ap.add_argument("--eval-episodes", type=int_at_least(1), default=8, help="per scene and difficulty")
    ap.add_argument(
        "--greedy", action="store_true", help="greedy decoding (default: sample the 4-way softmax, as the release does)"
    )
    add_progress_argument(ap)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()

    data = os.path.join(args.workdir, "data")
    summary = collect(data, preset_scenes("tiny"), args.episodes, seed=0, batch=48, progress=not args.no_progress)
    print(f"[demo] data: {summary['frames_written']} new frames at {data} ({time.perf_counter() - t0:.0f} s)")

    common = dict(
        data=(data,), preset="tiny", batch_size=args.batch_size, lr=1e-3, log_every=20, progress=not args.no_progress
    )
    p1, p2 = os.path.join(args.workdir, "phase1"), os.path.join(args.workdir, "phase2")
    # Checkpoints a few times per phase, so a killed demo resumes mid-phase.
    s1 = run(
        TrainConfig(workdir=p1, phase=1, steps=args.steps1, ckpt_every=max(1, args.steps1 // 3), resume=True, **common)
    )
    s2 = run(
        TrainConfig(
            workdir=p2,
            phase=2,
            steps=args.steps2,
            ckpt_every=max(1, args.steps2 // 4),
            resume=True,
            init_from=p1,
            **common,
        )
    )
    for name, s in (("Phase I", s1), ("Phase II", s2)):
        if s["history"]:
            h = s["history"]
            print(f"[demo] {name}: loss {h[0]['loss']:.3f} -> {h[-1]['loss']:.3f} over {h[-1]['step']} steps")
    print(f"[demo] training done ({time.perf_counter() - t0:.0f} s); evaluating")

    from eval.habitat import main as eval_main

    eval_args = [
        "--checkpoint",
        p2,
        "--episodes",
        str(args.eval_episodes),
        "--seeds",
        "1",
        "--json",
        os.path.join(args.workdir, "eval.json"),
        "--markdown",
        os.path.join(args.workdir, "eval.md"),
    ]
    eval_main(eval_args + ([] if args.greedy else ["--sample"]))
    print(f"[demo] total {time.perf_counter() - t0:.0f} s; results in {args.workdir}/eval.md")


if __name__ == "__main__":
    main()
