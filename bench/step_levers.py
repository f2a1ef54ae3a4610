"""Levers of the CPU training step, compared in one process (a benchmark, not a test).

    python bench/step_levers.py --phase 2 --configs default slices=1 xla_cpu_prefer_vector_width=512
    python bench/step_levers.py --phase 1 --configs default jax_default_matmul_precision=bfloat16

Each config is the update of bench/train_step.py's row (preset, phase, variant, batch) with
one lever changed: `default` (none), `slices=N` (the trunk on N batch slices,
objectives.TRUNK_SLICES), a JAX option (`jax_...=VALUE`, set while the update is traced) or an
XLA option (`xla_...=VALUE`, the compiler options of this compile only; repeated enum flags
take their enum names, e.g. xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_ELTWISE).
Every config is compiled, then rounds of `--steps` updates run config after config, so each
round sees the machine's load alike: the medians over rounds of the step's wall and CPU time
and of its ratio to the first config within each round are printed (a shared machine's
load moves the absolute times, far less the ratios).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench.train_step import setup  # noqa: E402
from dm_jax import objectives  # noqa: E402


def parse_value(text: str):
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return int(text) if text.lstrip("-").isdigit() else text


def build(args, config: str) -> dict:
    """The compiled update of one config, with its own state and batch."""
    key, _, value = config.partition("=")
    slices = saved = None
    options = {}
    if key == "slices":
        slices = {"cpu": int(value)}
    elif key.startswith("jax_"):
        saved = (key, getattr(jax.config, key))
        jax.config.update(key, parse_value(value))
    elif key.startswith("xla_"):
        options[key] = parse_value(value)
    elif config != "default":
        raise SystemExit(f"--configs: {config!r} is not default, slices=N, jax_OPTION=V or xla_OPTION=V")
    before, objectives.TRUNK_SLICES = objectives.TRUNK_SLICES, slices or objectives.TRUNK_SLICES
    try:
        s = setup(args.preset, args.phase, args.batch, False, jax.local_devices()[:1], None, "exact", 100, args.variant)
        t0 = time.perf_counter()
        compiled = s["update"].lower(s["state"], s["batch"], *s["keys"]).compile(compiler_options=options or None)
        compile_s = time.perf_counter() - t0
    finally:
        objectives.TRUNK_SLICES = before
        if saved:
            jax.config.update(*saved)
    state, m = compiled(s["state"], s["batch"], *s["keys"])
    jax.block_until_ready(m["loss"])
    return dict(config=config, compiled=compiled, state=state, s=s, compile_s=compile_s, loss=float(m["loss"]))


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python bench/step_levers.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--phase", type=int, choices=[1, 2], default=2)
    ap.add_argument("--variant", default="dualmind", help="the phase-2 objective (bench/train_step.py --variant)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=2, help="updates a config runs in each round")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--configs", nargs="+", default=["default", "slices=1"])
    args = ap.parse_args(argv)
    runs = [build(args, c) for c in args.configs]
    wall = {r["config"]: [] for r in runs}
    cpu = {r["config"]: [] for r in runs}
    for _ in range(args.rounds):
        for r in runs:
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.steps):
                r["state"], m = r["compiled"](r["state"], r["s"]["batch"], *r["s"]["keys"])
            jax.block_until_ready(m["loss"])
            wall[r["config"]].append((time.perf_counter() - t0) / args.steps)
            cpu[r["config"]].append((time.process_time() - c0) / args.steps)
    first = np.asarray(wall[runs[0]["config"]])
    print(f"phase {args.phase} ({args.variant}), batch {args.batch}, load average {os.getloadavg()[0]:.1f}")
    for r in runs:
        w, c = np.asarray(wall[r["config"]]), np.asarray(cpu[r["config"]])
        print(
            f"{r['config']:60s} {1e3 * np.median(w):8.1f} ms  {args.batch / np.median(w):7.1f} samples/s  "
            f"cpu {1e3 * np.median(c):8.1f} ms  speed vs first {np.median(first / w):5.2f}  "
            f"compile {r['compile_s']:5.1f} s  first loss {r['loss']:.6f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
