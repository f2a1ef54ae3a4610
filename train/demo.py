"""The quick-start job: a built-in dataset, Phase I, then Phase II, with the `tiny` preset.

    python -m train.demo [--workdir runs/demo] [--steps 150]

It writes a small synthetic dataset (dm_jax/data/synthetic.py: a dot that the expert steers
to a goal shown in the prompt image), trains DualMind's Phase I on it, initialises Phase II
from that checkpoint, and prints how each loss fell. Nothing is downloaded.
"""

from __future__ import annotations

import argparse
import os
import time

from dm_jax.data import EpisodeDataset, write_synthetic_dataset
from train.loop import TrainConfig, run


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default="runs/demo")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--steps", type=int, default=150, help="gradient steps per phase")
    ap.add_argument("--batch-size", type=int, default=16)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    data = os.path.join(args.workdir, "data")
    if not os.path.exists(os.path.join(data, "dataset.json")):
        write_synthetic_dataset(data, args.episodes, seed=0, frame_size=64, max_len=20)
    ds = EpisodeDataset(data)
    print(f"dataset: {len(ds)} episodes, {int(ds.lengths.sum())} steps at {data}")
    common = dict(data=(data,), preset="tiny", steps=args.steps, batch_size=args.batch_size, lr=1e-3,
                  ckpt_every=args.steps, log_every=10)
    s1 = run(TrainConfig(workdir=os.path.join(args.workdir, "phase1"), phase=1, **common))
    s2 = run(TrainConfig(workdir=os.path.join(args.workdir, "phase2"), phase=2,
                         init_from=os.path.join(args.workdir, "phase1"), **common))

    def row(name, hist, key):
        first, last = hist[0][key], hist[-1][key]
        print(f"  {name:28} {first:8.4f} -> {last:8.4f}")

    print("\nloss (first logged -> last):")
    for key in ("loss_forward", "loss_inverse", "loss_hindsight", "loss"):
        row(f"phase I {key}", s1["history"], key)
    row("phase II loss_bc", s2["history"], "loss_bc")
    row("phase II bc_acc", s2["history"], "bc_acc")
    print(f"\ntrainable parameters: phase I {s1['param_counts']['trainable']:,}, "
          f"phase II {s2['param_counts']['trainable']:,}; checkpoints under {args.workdir}; "
          f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
