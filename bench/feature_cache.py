"""The Phase II step with and without the frozen-feature cache (dm_jax/feature_cache.py), in one process.

    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python bench/feature_cache.py \\
        --data /tmp/maze --preset tiny --batch 16 --steps 10 --rounds 3 --out fc.json

A DualMind Phase II step as `train.loop.run` takes it, loader included: the next loader
batch, `prepare_batch`, the transfer to the device and the jitted, state-donating update.
Three ways of feeding it, each with its own loader and jitted update over the same
parameters and data:

  frames+augment  frames decoded, augmented and encoded by the frozen encoder in the step
                  (Phase II without the cache, the loader's default)
  frames          the same without augmentation (what the cache's features are computed from)
  cache           the cached image tokens and goal features, no frames
  early, film     frames+augment with the goal image fused into the image encoder
                  (ModelConfig.goal_fusion), which then trains end to end: no cache can hold
                  goal-conditioned features

After each mode's first step (its compile) and `--warmup` untimed steps, the modes run
back to back in rounds (A B C, A B C, ...) so that a machine shared with other
work loads them alike; a mode's figure is its median step over all rounds. Each row also
gives the update alone on a batch already on the device (the loader's share is the
difference), the model FLOPs of the update (bench/flops.py), the compile time, and the
peak host RSS sampled every 5 ms while that mode ran (the process's memory is shared, so a
later mode's figure includes what earlier ones keep).
The cache is built first (or opened) under --cache; its build time is reported.
Parameters are a fresh init unless --init-from names a Phase I checkpoint.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from bench.flops import count_flops  # noqa: E402
from bench.jsonout import write_json  # noqa: E402
from dm_jax import checkpoint as ckpt_lib  # noqa: E402
from dm_jax import feature_cache as fcache  # noqa: E402
from dm_jax.config import get_config  # noqa: E402
from dm_jax.data import EpisodeDataset, make_loader  # noqa: E402
from dm_jax.model import DualMind, init_params  # noqa: E402
from dm_jax.objectives import get_objective, trainable_labels  # noqa: E402
from dm_jax.prompts import TextPromptTable, build_prompt_encoder  # noqa: E402
from train.loop import (  # noqa: E402
    TrainConfig,
    TrainState,
    make_mesh,
    make_optimizer,
    make_update_fn,
    merge_phase1,
    prepare_batch,
    shard_batch,
)

MODES = ("frames+augment", "frames", "cache", "early", "film")
FUSED = ("early", "film")


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class PeakRSS:
    """The largest VmRSS seen every `interval` s between start() and stop()."""

    def __init__(self, interval: float = 0.005):
        self.interval = interval
        self.peak = 0.0
        self._stop = threading.Event()
        self._thread = None

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_mb())
            time.sleep(self.interval)

    def __enter__(self):
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_mb())


def update_flops(preset: str, batch: int = 2, train_blocks: bool | None = None) -> dict:
    """Model FLOPs per sample of DualMind's Phase II update on goal-image prompts, through the
    frozen encoder (frames) and from cached features, from the traced program alone (abstract
    shapes: nothing is computed, so the `paper` preset costs seconds)."""
    import jax.numpy as jnp

    cfg = get_config(preset).replace(image_prompt_dim=get_config(preset).encoder.width)
    obj = get_objective("dualmind", 2, train_blocks=train_blocks)
    model = DualMind(cfg)
    params = jax.eval_shape(lambda: init_params(cfg, jax.random.PRNGKey(0)))
    labels = trainable_labels(params, cfg, obj)
    tx = make_optimizer(TrainConfig(workdir="", data=(), phase=2), labels, 100)
    state = jax.eval_shape(
        lambda p: TrainState(jnp.zeros((), jnp.int32), p, tx.init(p), None, jax.random.PRNGKey(1)), params
    )
    t, s, p1, c = cfg.context, cfg.encoder.image_size, cfg.encoder.num_patches + 1, cfg.encoder.width
    sd = jax.ShapeDtypeStruct
    common = dict(
        state=sd((batch, t, 44), jnp.float32),
        action=sd((batch, t, 5), jnp.float32),
        timestep=sd((batch, t), jnp.int32),
        step_mask=sd((batch, t), bool),
        prompt_image_mask=sd((batch,), bool),
    )
    frames = dict(common, image=sd((batch, t, s, s, 3), jnp.uint8), prompt_image=sd((batch, s, s, 3), jnp.uint8))
    cached = dict(
        common,
        image_tokens=sd((batch, t, cfg.num_image_tokens, cfg.d_model), jnp.float32),
        prompt_image_features=sd((batch, p1, c), jnp.float32),
    )
    fn = make_update_fn(model, obj, tx, labels, 0.005)
    keys = (jnp.int32(1), jnp.int32(1))
    out = {m: count_flops(fn, state, b, *keys) / batch / 1e9 for m, b in (("frames", frames), ("cache", cached))}
    return dict(preset=preset, gflop_per_sample=out, ratio=out["frames"] / out["cache"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="an episode dataset with frames (e.g. envs.maze.collect's)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--init-from", default=None, help="Phase I checkpoint (default: fresh parameters)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=10, help="timed steps per mode and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps per mode after its first")
    ap.add_argument("--cache", default=None, help="feature cache root (default: <data>/../feature_cache_bench)")
    ap.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument(
        "--jit-cache",
        default=os.path.join(os.path.expanduser("~"), ".cache", "dm_jax_bench_jit"),
        help="JAX's persistent compilation cache (a rerun skips the compiles; compile s is then a cache read)",
    )
    ap.add_argument(
        "--flops-only",
        nargs="+",
        default=None,
        metavar="PRESET",
        help="only count the update's model FLOPs per sample with and without the cache for these presets "
        "(no data, nothing run)",
    )
    ap.add_argument(
        "--no-train-blocks",
        action="store_true",
        help="freeze the causal blocks too (train.phase2 --no-train-blocks: the original release's Phase II set)",
    )
    args = ap.parse_args(argv)
    train_blocks = False if args.no_train_blocks else None
    if args.flops_only:
        rows = [update_flops(p, train_blocks=train_blocks) for p in args.flops_only]
        for r in rows:
            g = r["gflop_per_sample"]
            print(f"{r['preset']:6} GFLOP/sample: frames {g['frames']:.3f}, cache {g['cache']:.3f} ({r['ratio']:.1f}x)")
        write_json(args.out, {"flops": rows})
        return rows
    if args.jit_cache:
        jax.config.update("jax_compilation_cache_dir", args.jit_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    if not args.data:
        ap.error("--data is required (unless --flops-only)")
    cfg = get_config(args.preset)
    obj = get_objective("dualmind", 2, train_blocks=train_blocks)
    enc = build_prompt_encoder("hashed-words", hashed_dim=cfg.text_prompt_dim)
    cfg = cfg.replace(text_prompt_dim=enc.text_dim, image_prompt_dim=cfg.encoder.width)
    model = DualMind(cfg)
    params = init_params(cfg, jax.random.PRNGKey(0))
    if args.init_from:
        _, p1, _ = ckpt_lib.load_params(args.init_from)
        params = merge_phase1(params, p1)
    ds = EpisodeDataset(args.data)
    if not ds.has_frames:
        ap.error(f"--data {args.data} has no frames")

    root = args.cache or os.path.join(os.path.dirname(os.path.abspath(args.data)), "feature_cache_bench")
    t0 = time.perf_counter()
    enc_f, enc_g = fcache.make_encoders(model, params)
    with PeakRSS() as build_mem:
        cache = fcache.open_feature_cache(
            fcache.cache_dir(root, ds),
            ds,
            fcache.identity(cfg, params, ds, model.dtype),
            enc_f,
            enc_g,
            image_size=cfg.encoder.image_size,
            log=print,
        )
    build_s = time.perf_counter() - t0
    frames_total = int(ds.lengths.sum())
    print(f"cache {cache.root}: {len(ds)} episodes, {frames_total} frames, opened/built in {build_s:.1f} s", flush=True)

    mesh = make_mesh()
    tcfg = TrainConfig(workdir="", data=(), phase=2, lr=1e-4, batch_size=args.batch)
    text_table = TextPromptTable(ds.prompt_texts, enc)
    kw = dict(context=cfg.context, image_size=cfg.encoder.image_size, batch_size=args.batch, seed=0)
    runs = {}

    def program(cfg_m, params_m):
        """The update of a model config (the paper's, or one goal fusion) and its own start state."""
        model_m = DualMind(cfg_m)
        labels_m = trainable_labels(params_m, cfg_m, obj)
        tx = make_optimizer(tcfg, labels_m, 10_000)
        update_fn = make_update_fn(model_m, obj, tx, labels_m, 0.005)
        own = jax.tree_util.tree_map(jnp.array, params_m)  # a copy per mode: each update donates its state
        state = TrainState(jnp.zeros((), jnp.int32), own, tx.init(own), None, jax.random.PRNGKey(1))
        return dict(cfg=cfg_m, update_fn=update_fn, state=jax.device_put(state))

    paper = program(cfg, params)
    paper_update = jax.jit(paper["update_fn"], donate_argnums=0)  # one program per batch structure
    for mode in args.modes:
        loader = make_loader(
            [(ds, 1.0)],
            augment=mode in ("frames+augment", *FUSED),
            features=[cache] if mode == "cache" else None,
            prompt_images=False,
            **kw,
        )
        if mode in FUSED:
            cfg_m = cfg.replace(goal_fusion=mode)
            params_m = init_params(cfg_m, jax.random.PRNGKey(0))
            if args.init_from:
                params_m = merge_phase1(params_m, p1)
            r = program(cfg_m, params_m)
            r["update"] = jax.jit(r["update_fn"], donate_argnums=0)
        else:
            r = dict(program(cfg, params), update=paper_update)
        runs[mode] = dict(r, loader=iter(loader))

    keys = (jnp.int32(1), jnp.int32(1))

    def step(r):
        batch = shard_batch(mesh, prepare_batch(next(r["loader"]), obj, r["cfg"], text_table, enc))
        r["state"], m = r["update"](r["state"], batch, *keys)
        return batch, m

    results = {}
    for mode, r in runs.items():  # compile + first step, then untimed warm-up steps
        t0 = time.perf_counter()
        batch, m = step(r)
        jax.block_until_ready(m["loss"])
        r["batch"] = batch
        first_s = time.perf_counter() - t0
        r["gflop"] = count_flops(r["update_fn"], r["state"], batch, *keys) / 1e9
        for _ in range(args.warmup):
            _, m = step(r)
        jax.block_until_ready(m["loss"])
        results[mode] = dict(compile_and_first_step_s=first_s, step_ms=[], update_ms=[], peak_rss_mb=0.0)
    print(f"{'round':>5} " + " ".join(f"{m:>16}" for m in runs), flush=True)
    for rnd in range(args.rounds):
        row = []
        for mode, r in runs.items():
            res = results[mode]
            with PeakRSS() as mem:
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    _, m = step(r)
                jax.block_until_ready(m["loss"])
                res["step_ms"].append((time.perf_counter() - t0) / args.steps * 1e3)
                t0 = time.perf_counter()
                for _ in range(args.steps):  # the update alone, on one batch already on the device
                    r["state"], m = r["update"](r["state"], r["batch"], *keys)
                jax.block_until_ready(m["loss"])
                res["update_ms"].append((time.perf_counter() - t0) / args.steps * 1e3)
            res["peak_rss_mb"] = max(res["peak_rss_mb"], mem.peak)
            row.append(f"{res['step_ms'][-1]:13.1f} ms")
        print(f"{rnd:>5} " + " ".join(f"{x:>16}" for x in row), flush=True)

    summary = {}
    for mode, res in results.items():
        summary[mode] = dict(
            step_ms=statistics.median(res["step_ms"]),
            update_ms=statistics.median(res["update_ms"]),
            samples_per_s=args.batch / statistics.median(res["step_ms"]) * 1e3,
            compile_and_first_step_s=res["compile_and_first_step_s"],
            gflop_per_step=runs[mode]["gflop"],
            peak_rss_mb=res["peak_rss_mb"],
            rounds_step_ms=res["step_ms"],
            rounds_update_ms=res["update_ms"],
        )
    out = dict(
        preset=args.preset,
        train_blocks=obj.trainable == "phase2+blocks",
        batch=args.batch,
        steps=args.steps,
        rounds=args.rounds,
        data=os.path.abspath(args.data),
        episodes=len(ds),
        frames=frames_total,
        frame_size=list(ds.frame_size),
        cache_build_s=build_s,
        cache_build_peak_rss_mb=build_mem.peak,
        jax=jax.__version__,
        backend=jax.default_backend(),
        cpu_count=os.cpu_count(),
        load_average=os.getloadavg(),
        modes=summary,
    )
    if "cache" in summary:
        out["speedup"] = {m: summary[m]["step_ms"] / summary["cache"]["step_ms"] for m in summary if m != "cache"}
    print(
        f"{'mode':16} {'step ms':>9} {'update ms':>10} {'samples/s':>10} {'GFLOP':>7} {'compile s':>10} "
        f"{'peak RSS MB':>12}"
    )
    for mode, s in summary.items():
        print(
            f"{mode:16} {s['step_ms']:9.1f} {s['update_ms']:10.1f} {s['samples_per_s']:10.1f} "
            f"{s['gflop_per_step']:7.2f} "
            f"{s['compile_and_first_step_s']:10.1f} {s['peak_rss_mb']:12.0f}"
        )
    for m, x in out.get("speedup", {}).items():
        print(f"cache vs {m}: {x:.1f}x faster per step")
    write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
