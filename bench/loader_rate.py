"""The trainer's real rate on each loader beside the synthetic-batch rate (a benchmark, not a test).

    python bench/loader_rate.py --preset tiny --batch 8 --steps 40 --frame-size 64                # CPU
    python bench/loader_rate.py --preset compact --bf16 --batch 128 --steps 300 --out rate.json   # GPU

Each row is one `train.loop.run` in its own process (so its peak memory is its own) on a
dataset of synthetic episodes with JPEG frames (dm_jax/data/synthetic.py), Phase I and Phase
II (DualMind, from fresh parameters; Phase II on the frozen encoder's cached features), with
`--loader host` (Grain, `--num-workers` processes) and `--loader device`: its steady samples/s
(from the first logged step to the last, the loader and the update included), peak host RSS
of the process tree and the device's peak bytes in use. The synthetic row is
bench/train_step.py's update on a batch already on the device, same preset, batch and
precision. real / synthetic is the share of the update's own rate that the loader lets through.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.jsonout import write_json  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def one_run(args, phase: int, loader: str, data: str) -> dict:
    """Runs in a child process: one training run, its rate and peak memory as JSON on stdout."""
    import jax

    from bench.memory import TreeMemory
    from train.loop import TrainConfig, run

    with tempfile.TemporaryDirectory() as work, TreeMemory() as mem:
        cfg = TrainConfig(
            workdir=work,
            data=(data,),
            phase=phase,
            preset=args.preset,
            bf16=args.bf16,
            batch_size=args.batch,
            steps=args.steps,
            log_every=max(1, args.steps // 10),
            ckpt_every=10**9,
            loader=loader,
            num_workers=args.num_workers if loader == "host" else 0,
            prompt_encoder="hashed-words",
            progress=False,
        )
        summary = run(cfg)
    stats = jax.devices()[0].memory_stats() or {}
    return {
        "phase": phase,
        "loader": loader,
        "samples_per_s": summary["steady_samples_per_s"],
        "device_peak_mb": stats.get("peak_bytes_in_use", 0) / 2**20 or None,
        **mem.summary(),
    }


def synthetic(args, phase: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "rows.json")
        cmd = [sys.executable, os.path.join(HERE, "train_step.py"), "--preset", args.preset, "--phase", str(phase)]
        cmd += ["--batch", str(args.batch), "--steps", "20", "--out", out] + (["--bf16"] if args.bf16 else [])
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        rows = json.load(open(out))
        rows = rows["rows"] if isinstance(rows, dict) else rows
        return float(rows[0]["samples_per_s"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--frame-size", type=int, default=64, help="the synthetic episodes' JPEG frames, pixels a side")
    ap.add_argument("--num-workers", type=int, default=0, help="the host loader's Grain worker processes")
    ap.add_argument("--phases", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--loaders", nargs="+", default=["host", "device"], choices=["host", "device"])
    ap.add_argument("--data", default=None, help="where the synthetic dataset is written (default: a temporary folder)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--child", nargs=3, metavar=("PHASE", "LOADER", "DATA"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(one_run(args, int(args.child[0]), args.child[1], args.child[2])))
        return 0

    from dm_jax.data import write_synthetic_dataset

    data = args.data or tempfile.mkdtemp(prefix="loader_rate_")
    ds = write_synthetic_dataset(data, args.episodes, seed=0, frame_size=args.frame_size, max_len=60)
    rows = []
    for phase in args.phases:
        synth = synthetic(args, phase)
        for loader in args.loaders:
            child = [sys.executable, os.path.abspath(__file__), *(argv if argv is not None else sys.argv[1:])]
            child += ["--child", str(phase), loader, data]
            out = subprocess.run(child, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
            row = json.loads(out)
            row.update(synthetic_samples_per_s=synth, real_over_synthetic=(row["samples_per_s"] or 0) / synth)
            row.update(preset=args.preset, bf16=args.bf16, batch=args.batch, steps=args.steps)
            row.update(dataset_steps=int(ds.lengths.sum()), frame_size=args.frame_size, num_workers=args.num_workers)
            rows.append(row)
            write_json(args.out, {"rows": rows})
            print(
                f"phase {phase} {loader:6s} {row['samples_per_s']:9.1f} samples/s  synthetic {synth:9.1f}  "
                f"ratio {row['real_over_synthetic']:.2f}  host {row.get('tree_rss_peak_mb') or 0:7.0f} MB  "
                f"device {row['device_peak_mb'] or 0:7.0f} MB",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
