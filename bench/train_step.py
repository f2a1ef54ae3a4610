"""Phase I / Phase II train-step speed, MFU and memory for a preset (a benchmark, not a test).

    python bench/train_step.py --preset tiny --batch 4 8                   # CPU
    python bench/train_step.py --preset paper --bf16 --batch 16 128 --out bench.json   # GPU
    python bench/train_step.py --preset tiny --phase 2 --variant il_only --goal-image --batch 16   # ImageNav IL-only

Each row: a jitted, state-donating update of the real loss on a synthetic batch already on
the device (so the loader is not measured), data-parallel over the first `--devices`
devices. FLOPs per step are counted from the update's jaxpr (bench/flops.py: forward +
backward + optimiser matmuls); MFU = FLOPs / step time / the card's dense bf16 peak. Peak host RSS and
the device's peak bytes in use are reported beside every speed figure.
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
from jax.sharding import Mesh, NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P

from bench.flops import count_flops  # noqa: E402
from bench.jsonout import write_json  # noqa: E402
from bench.memory import TreeMemory  # noqa: E402
from bench.profiling import cpu_op_table, kernel_table  # noqa: E402
from dm_jax.config import get_config  # noqa: E402
from dm_jax.model import DualMind, init_params  # noqa: E402
from dm_jax.objectives import VARIANTS, get_objective, init_target, trainable_labels  # noqa: E402
from dm_jax.vit import resolve_attention  # noqa: E402
from train.loop import TrainConfig, TrainState, describe_params, make_optimizer, make_update_fn  # noqa: E402

# Dense bf16 peak FLOP/s by device kind (the SXM parts' datasheet figures).
PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}
PROMPT_LEN = 16


def peak_flops(device) -> float | None:
    kind = device.device_kind
    for name, peak in PEAK_BF16.items():
        if name in kind:
            return peak
    return None


def synthetic_batch(cfg, batch: int, phase: int, rng: np.random.Generator, goal_image: bool = False) -> dict:
    t, s = cfg.context, cfg.encoder.image_size
    out = dict(
        state=rng.normal(size=(batch, t, 44)).astype(np.float32),
        action=rng.uniform(-1, 1, (batch, t, 5)).astype(np.float32),
        timestep=np.broadcast_to(np.arange(t, dtype=np.int32), (batch, t)).copy(),
        step_mask=np.ones((batch, t), bool),
    )
    if cfg.uses_images:
        out["image"] = rng.integers(0, 256, (batch, t, s, s, 3), dtype=np.uint8)
    if phase == 2 and goal_image:  # an ImageNav batch: one goal image per sample, through the model's own encoder
        out["prompt_image"] = rng.integers(0, 256, (batch, s, s, 3), dtype=np.uint8)
        out["prompt_image_mask"] = np.ones((batch,), bool)
    elif phase == 2:  # a text-prompt batch (Meta-World): 16 frozen text-encoder feature vectors per sample
        out["prompt_features"] = rng.normal(size=(batch, PROMPT_LEN, cfg.text_prompt_dim)).astype(np.float32)
        out["prompt_mask"] = np.ones((batch, PROMPT_LEN), bool)
    return out


def profile_steps(compiled, state, batch, k_act, k_obs, trace_dir: str, steps: int = 3):
    """Run `steps` updates under jax.profiler and summarise the GPU time by kernel."""
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        for _ in range(steps):
            state, m = compiled(state, batch, k_act, k_obs)
        jax.block_until_ready(m["loss"])
    table = kernel_table(trace_dir)
    table["steps"] = steps
    return state, table


def count_flops_with_xla_attention(fn, *args) -> float:
    from unittest import mock

    with mock.patch.dict(os.environ, {"DM_JAX_ATTENTION": "xla"}):  # read at trace time
        return count_flops(fn, *args)


def model_config(preset: str, tokenization: str | None, gelu: str, overrides: dict | None = None):
    """The preset with `--tokenization`, `--gelu` and `--set` applied (dotted keys reach the encoder)."""
    top = {} if tokenization is None else dict(tokenization=tokenization)
    enc = {"gelu": gelu}
    for k, v in (overrides or {}).items():
        if k.startswith("encoder."):
            enc[k.removeprefix("encoder.")] = v
        else:
            top[k] = v
    return get_config(preset, **top).replace(encoder=enc)


def setup(
    preset: str,
    phase: int,
    batch: int,
    bf16: bool,
    devices: list,
    tokenization: str,
    gelu: str,
    schedule_steps: int,
    variant: str = "dualmind",
    goal_image: bool = False,
    overrides: dict | None = None,
):
    """The model, the sharded train state and synthetic batch, and the jitted update, data-parallel
    over `devices` (state replicated, batch split along its first axis). The same arguments give
    the same parameters and batch whatever the device count. Phase 1 is always DualMind's;
    `variant` picks the phase-2 objective (a single-phase baseline trains from random weights)."""
    cfg = model_config(preset, tokenization, gelu, overrides)
    obj = get_objective("dualmind" if phase == 1 else variant, phase)
    model = DualMind(cfg, jnp.bfloat16 if bf16 else jnp.float32)
    mesh = Mesh(np.asarray(devices), ("data",))
    repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    params = init_params(cfg, jax.random.PRNGKey(0))
    labels = trainable_labels(params, cfg, obj)
    tcfg = TrainConfig(workdir="", data=(), phase=phase)  # the phase's lr (train.loop.PHASE_DEFAULTS)
    tx = make_optimizer(tcfg, labels, schedule_steps)
    target = init_target(params) if obj.needs_target else None
    state = jax.device_put(
        TrainState(jnp.zeros((), jnp.int32), params, tx.init(params), target, jax.random.PRNGKey(1)), repl
    )
    host_batch = synthetic_batch(cfg, batch, phase, np.random.default_rng(0), goal_image)
    dev_batch = {k: jax.device_put(v, data) for k, v in host_batch.items()}
    update_fn = make_update_fn(model, obj, tx, labels, 0.005)
    update = jax.jit(update_fn, out_shardings=(repl, repl), donate_argnums=0)
    return dict(
        cfg=cfg,
        model=model,
        labels=labels,
        tx=tx,
        state=state,
        batch=dev_batch,
        update_fn=update_fn,
        update=update,
        keys=(jnp.int32(2), jnp.int32(1)),
        obj=obj,
        batch_sharding=data,
    )


def loader_rate(s: dict, state, data: str, steps: int, rounds: int = 4):
    """The row's update fed by the real Grain loader (dm_jax/data/loader.py) over the episode
    dataset `data`, as train.loop.run feeds it (next batch, prepare_batch, transfer, update; in
    this process, with the loader's default reader threads), against the same update on one of
    its batches kept on the device (the synthetic-batch figure): `rounds` alternating blocks of
    `steps` updates each, after a warm-up; medians over the rounds. Text prompts come from a
    hashed-words table of the model's width (the lookup is the trainer's; only the features
    differ from MiniLM's)."""
    from dm_jax.batches import prepare_batch
    from dm_jax.data import EpisodeDataset, make_loader
    from dm_jax.prompts import TextPromptTable, build_prompt_encoder

    cfg, obj, update = s["cfg"], s["obj"], s["update"]
    batch = next(iter(s["batch"].values())).shape[0]
    loader = make_loader(
        [(EpisodeDataset(data), 1.0)],
        context=cfg.context,
        image_size=cfg.encoder.image_size if cfg.uses_images else 0,
        batch_size=batch,
        seed=0,
        augment=False,
    )
    table = None
    if obj.uses_prompt:
        encoder = build_prompt_encoder("hashed-words", hashed_dim=cfg.text_prompt_dim)
        table = TextPromptTable(loader.prompt_texts, encoder)
    it = iter(loader)
    put = lambda b: {k: jax.device_put(np.asarray(v), s["batch_sharding"]) for k, v in b.items()}
    fed = lambda: put(prepare_batch(next(it), obj, cfg, table))
    kept = fed()
    state, m = update(state, kept, *s["keys"])  # compiles for the loader's batch shapes
    state, m = update(state, fed(), *s["keys"])
    jax.block_until_ready(m["loss"])
    times = {"synthetic": [], "loader": []}
    wait = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(steps):
            state, m = update(state, kept, *s["keys"])
        jax.block_until_ready(m["loss"])
        times["synthetic"].append((time.perf_counter() - t0) / steps)
        t0, waited = time.perf_counter(), 0.0
        for _ in range(steps):
            t1 = time.perf_counter()
            b = fed()
            waited += time.perf_counter() - t1
            state, m = update(state, b, *s["keys"])
        jax.block_until_ready(m["loss"])
        times["loader"].append((time.perf_counter() - t0) / steps)
        wait.append(waited / steps)
    loader.close()
    syn, real = (float(np.median(times[k])) for k in ("synthetic", "loader"))
    return state, {
        "dataset": data,
        "rounds": rounds,
        "steps_per_round": steps,
        "synthetic_step_ms": 1e3 * syn,
        "loader_step_ms": 1e3 * real,
        "synthetic_samples_per_s": batch / syn,
        "loader_samples_per_s": batch / real,
        "loader_vs_synthetic": syn / real,
        "host_batch_ms": 1e3 * float(np.median(wait)),  # next batch + prepare_batch + transfer, on the main thread
        "round_ms": {k: [1e3 * t for t in v] for k, v in times.items()},
    }


def loss_curve(
    preset: str, phase: int, batch: int, bf16: bool, steps: int, devices: list, tokenization: str, gelu: str = "exact"
) -> list[float]:
    """The loss of `steps` updates from the same start on the same global batch, over `devices`:
    run on 1 and on N devices, the curves should agree (data parallelism changes only where the
    batch's gradient is summed)."""
    s = setup(preset, phase, batch, bf16, devices, tokenization, gelu, steps + 10)
    state, losses = s["state"], []
    for _ in range(steps):
        state, m = s["update"](state, s["batch"], *s["keys"])
        losses.append(m["loss"])
    return [float(x) for x in jax.device_get(losses)]


def bench_one(
    preset: str,
    phase: int,
    batch: int,
    bf16: bool,
    steps: int,
    devices: list,
    tokenization: str,
    profile_dir: str | None = None,
    gelu: str = "exact",
    variant: str = "dualmind",
    goal_image: bool = False,
    overrides: dict | None = None,
    data: str | None = None,
):
    s = setup(preset, phase, batch, bf16, devices, tokenization, gelu, steps + 10, variant, goal_image, overrides)
    cfg, model, labels, state, dev_batch, update = (
        s[k] for k in ("cfg", "model", "labels", "state", "batch", "update")
    )
    k_act, k_obs = s["keys"]

    t0 = time.perf_counter()
    compiled = update.lower(state, dev_batch, k_act, k_obs).compile()
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    xla_flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    # Model FLOPs from the traced program (global batch): XLA's GPU cost analysis leaves out
    # the cuBLAS/cuDNN calls (bench/flops.py). Always traced with plain XLA attention, so
    # every attention backend is measured against the same model FLOPs: a Pallas kernel's
    # products are invisible to the jaxpr count, and the cuDNN path's padded tokens are work
    # the model does not need.
    flops = count_flops_with_xla_attention(s["update_fn"], state, dev_batch, k_act, k_obs)

    state, m = compiled(state, dev_batch, k_act, k_obs)  # warm-up
    jax.block_until_ready(m["loss"])
    losses = []
    load_before = os.getloadavg()[0]
    with TreeMemory(interval=0.05) as mem:
        t0 = time.perf_counter()
        for _ in range(steps):
            state, m = compiled(state, dev_batch, k_act, k_obs)
            losses.append(m["loss"])
        jax.block_until_ready(state.params)
        dt = (time.perf_counter() - t0) / steps
    loader = None
    if data:
        state, loader = loader_rate(s, state, data, steps)
    profile = None
    if profile_dir:
        run_dir = os.path.join(
            profile_dir,
            f"{preset}_p{phase}{'' if variant == 'dualmind' else '_' + variant}_b{batch}_"
            f"{os.environ.get('DM_JAX_ATTENTION', 'auto')}" + ("" if gelu == "exact" else f"_{gelu}"),
        )
        state, profile = profile_steps(compiled, state, dev_batch, k_act, k_obs, run_dir)
        # the optimised HLO, to map the profile's fusion names to what they compute
        import gzip

        hlo_path = run_dir + ".hlo.txt.gz"
        with gzip.open(hlo_path, "wt") as f:
            f.write(compiled.as_text())
        profile["hlo"] = hlo_path
        if profile.get("device") == "cpu":  # XLA:CPU op time by what the ops compute
            profile["cpu_ops"] = cpu_op_table(run_dir, compiled.as_text(), profile["steps"])

    stats = devices[0].memory_stats() or {}
    peak = peak_flops(devices[0])
    total_flops = flops
    counts = describe_params(state.params, labels)
    return {
        "preset": preset,
        "overrides": overrides or {},
        "phase": phase,
        "variant": "dualmind" if phase == 1 else variant,
        "prompt": "goal image" if phase == 2 and goal_image else ("text" if phase == 2 else None),
        "tokenization": cfg.tokenization,
        "batch": batch,
        "bf16": bf16,
        "devices": len(devices),
        "device_kind": devices[0].device_kind,
        "attention": resolve_attention(model.dtype, cfg.encoder.width // cfg.encoder.heads),
        "gelu": gelu,
        "step_ms": dt * 1e3,
        "samples_per_s": batch / dt,
        "compile_s": compile_s,
        "flops_per_step": total_flops,
        "xla_cost_analysis_flops": xla_flops,
        "tflops_per_s": total_flops / dt / 1e12,
        "mfu": (total_flops / dt / (peak * len(devices))) if peak else None,
        "final_loss": float(losses[-1]),
        "peak_host_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        # the process's RSS while this row's steps ran (the figure above is the whole process's peak so far)
        "row_peak_rss_mb": mem.summary()["tree_rss_peak_mb"],
        "load_avg_1min": [load_before, os.getloadavg()[0]],
        "loader": loader,
        "device_peak_mb": stats.get("peak_bytes_in_use", 0) / 2**20 if stats else None,
        "device_in_use_mb": stats.get("bytes_in_use", 0) / 2**20 if stats else None,
        "trainable_params": counts["trainable"],
        "total_params": counts["total"],
        "profile": profile,
    }


def matmul_rate(n: int, repeats: int = 10) -> dict:
    """The device's own dense float32 matmul rate: the best of `repeats` jitted N x N products."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    mm(a).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        mm(a).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return dict(n=n, seconds=best, gflops_per_s=2 * n**3 / best / 1e9)


def config_override(text: str) -> tuple[str, int | str]:
    """KEY=VALUE for --set: an integer value where it parses as one."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE, e.g. d_model=128")
    return key, int(value) if value.lstrip("-").isdigit() else value


def scaling(rows: list[dict]) -> list[dict]:
    """Scaling efficiency of every multi-device row: its samples/s over N x the 1-device row's of
    the same phase and per-device batch (weak scaling: N devices take N x the batch)."""
    one = {(r["phase"], r["batch"]): r for r in rows if r["devices"] == 1}
    out = []
    for r in rows:
        base = one.get((r["phase"], r["batch"] // r["devices"]))
        if r["devices"] > 1 and base is not None:
            out.append(
                dict(
                    phase=r["phase"],
                    devices=r["devices"],
                    batch_per_device=base["batch"],
                    samples_per_s=r["samples_per_s"],
                    one_device_samples_per_s=base["samples_per_s"],
                    efficiency=r["samples_per_s"] / (r["devices"] * base["samples_per_s"]),
                    mfu=r["mfu"],
                )
            )
    return out


def compare_losses(curves: dict[int, list[float]], rtol: float) -> dict:
    """Each device count's loss curve against the 1-device curve: the largest relative gap over the
    steps, and whether every curve stays within `rtol` of it."""
    ref = np.asarray(curves[1])
    gaps = {
        n: float(np.max(np.abs(np.asarray(c) - ref) / np.maximum(np.abs(ref), 1e-12)))
        for n, c in curves.items()
        if n != 1
    }
    return dict(
        curves={str(n): c for n, c in curves.items()},
        max_rel_gap={str(n): g for n, g in gaps.items()},
        rtol=rtol,
        match=all(g <= rtol for g in gaps.values()),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python bench/train_step.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python bench/train_step.py --preset tiny --batch 4 8",
    )
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--phase", choices=["1", "2", "both"], default="both")
    ap.add_argument("--batch", type=int, nargs="+", default=[4])
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument(
        "--devices", type=int, nargs="+", default=None, help="device counts to run on (default: all local devices)"
    )
    ap.add_argument("--tokenization", default=None, help="multi, single or state_only (default: the preset's)")
    ap.add_argument(
        "--matmul",
        type=int,
        default=0,
        metavar="N",
        help="also time an N x N float32 matmul under XLA: the device's own matmul rate, beside which the "
        "train step's FLOP/s is read (the cpu preset's target: half of it)",
    )
    ap.add_argument(
        "--loss-steps",
        type=int,
        default=0,
        help="also run this many updates at the global batch --loss-batch on every device count and "
        "check that the loss curves match the 1-device curve",
    )
    ap.add_argument(
        "--loss-batch", type=int, default=None, help="the loss check's global batch (default: --batch's first)"
    )
    ap.add_argument(
        "--loss-rtol",
        type=float,
        default=None,
        help="the loss check's tolerance, relative (default: 2e-2 with --bf16, 1e-4 in float32)",
    )
    ap.add_argument(
        "--variant",
        choices=VARIANTS,
        nargs="+",
        default=["dualmind"],
        help="the phase-2 objective(s), a row each: DualMind's Phase II or a single-phase baseline (which trains "
        "the encoder), e.g. dualmind il_only",
    )
    ap.add_argument(
        "--data",
        default=None,
        metavar="DIR",
        help="also time each row's update fed by the real loader from this episode dataset, against the same "
        "update on a batch kept on the device (interleaved rounds)",
    )
    ap.add_argument(
        "--goal-image",
        action="store_true",
        help="phase 2 prompted by a goal image through the model's own encoder (ImageNav) instead of text features",
    )
    ap.add_argument(
        "--set",
        type=config_override,
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="model config overrides on the preset, e.g. d_model=128 layers=4 encoder.width=128 encoder.depth=4",
    )
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    ap.add_argument(
        "--attention",
        choices=["auto", "xla", "cudnn", "pallas", "lean"],
        default="auto",
        help="the encoder's attention backend (DM_JAX_ATTENTION; cudnn, pallas: fused attention, NVIDIA only; "
        "lean: XLA with bf16 score tensors)",
    )
    ap.add_argument(
        "--gelu",
        choices=["exact", "tanh"],
        default="exact",
        help="the encoder MLP's GELU (tanh: the approximation XLA can fuse into the GEMM)",
    )
    ap.add_argument(
        "--profile",
        default=None,
        metavar="DIR",
        help="also trace 3 steps with jax.profiler into DIR and report GPU time by kernel",
    )
    args = ap.parse_args(argv)
    if args.attention != "auto":
        os.environ["DM_JAX_ATTENTION"] = args.attention
    phases = [1, 2] if args.phase == "both" else [int(args.phase)]
    try:
        model_config(args.preset, args.tokenization, args.gelu, dict(args.set))
    except (TypeError, ValueError) as e:  # an unknown preset or config field, named
        ap.error(f"--preset/--set: {e}")
    counts = args.devices or [jax.local_device_count()]
    if max(counts) > jax.local_device_count() or min(counts) < 1:
        ap.error(f"--devices {counts}: this machine has {jax.local_device_count()} {jax.default_backend()} device(s)")
    loss_batch = args.loss_batch or args.batch[0]
    if args.loss_steps:
        if 1 not in counts:
            ap.error("--loss-steps compares every device count with 1 device: put 1 in --devices")
        if bad := [n for n in counts if loss_batch % n]:
            ap.error(f"--loss-batch {loss_batch} does not split evenly over {bad} devices")
    rows = []
    result = {"rows": rows, "jax": jax.__version__, "backend": jax.default_backend(), "cpu_count": os.cpu_count()}
    if args.matmul:
        result["matmul"] = matmul_rate(args.matmul)
        print(f"{args.matmul}x{args.matmul} float32 matmul: {result['matmul']['gflops_per_s']:.1f} GFLOP/s", flush=True)
    if 2 in phases or args.set:
        prompt = "goal image" if args.goal_image else "text features"
        variants = ", ".join(args.variant)
        print(f"phase 2: {variants}, {prompt} prompts; config overrides: {dict(args.set) or 'none'}", flush=True)
    print(
        f"{'preset':7} {'ph':>2} {'dev':>3} {'batch':>5} {'step ms':>9} {'samples/s':>10} {'TFLOP/s':>8} "
        f"{'MFU':>6} {'host MB':>8} {'dev MB':>8} {'loss':>7}",
        flush=True,
    )
    runs = [(phase, v) for phase in phases for v in (["dualmind"] if phase == 1 else args.variant)]
    for n in counts:
        for phase, variant in runs:
            for b in args.batch:
                r = bench_one(
                    args.preset,
                    phase,
                    b * n if len(counts) > 1 else b,
                    args.bf16,
                    args.steps,
                    jax.local_devices()[:n],
                    args.tokenization,
                    args.profile,
                    args.gelu,
                    variant,
                    args.goal_image,
                    dict(args.set),
                    args.data,
                )
                if "matmul" in result:  # the step's FLOP/s as a fraction of the device's own matmul rate
                    r["of_matmul_rate"] = r["tflops_per_s"] * 1e3 / result["matmul"]["gflops_per_s"]
                rows.append(r)
                mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] is not None else "-"
                dev = f"{r['device_peak_mb']:.0f}" if r["device_peak_mb"] else "-"
                print(
                    f"{r['preset']:7} {phase:>2} {n:>3} {r['batch']:>5} {r['step_ms']:9.2f} "
                    f"{r['samples_per_s']:10.1f} {r['tflops_per_s']:8.2f} {mfu:>6} "
                    f"{r['peak_host_rss_mb']:8.0f} {dev:>8} {r['final_loss']:7.3f}  {r['variant']}, "
                    f"{r['tflops_per_s'] * 1e3:.1f} GFLOP/s, row RSS {r['row_peak_rss_mb']:.0f} MB, "
                    f"load {r['load_avg_1min'][0]:.1f}",
                    flush=True,
                )
                if r["loader"]:
                    ld = r["loader"]
                    print(
                        f"  loader: {ld['loader_samples_per_s']:.1f} samples/s vs {ld['synthetic_samples_per_s']:.1f} "
                        f"on a kept batch ({100 * ld['loader_vs_synthetic']:.1f}%); "
                        f"host batch {ld['host_batch_ms']:.1f} ms",
                        flush=True,
                    )
                prof = r.get("profile") or {}
                for c in prof.get("cpu_ops", {}).get("by_category", []):
                    print(
                        f"    {c['ms_per_step']:8.1f} ms {100 * c['share']:5.1f}% {c['ops_per_step']:6.0f} ops  "
                        f"{c['category']}",
                        flush=True,
                    )
                if prof.get("top"):
                    tot = prof["total_us"] / prof["steps"] / 1e3
                    kinds = ", ".join(
                        f"{k} {v / prof['steps'] / 1e3:.1f}"
                        for k, v in sorted(prof["by_kind_us"].items(), key=lambda kv: -kv[1])
                    )
                    print(f"  device ms/step {tot:.1f}: {kinds}", flush=True)
                    for k in prof["top"][:12]:
                        print(
                            f"    {k['us'] / prof['steps'] / 1e3:7.2f} ms {k['kind']:9s} {k['name'][:90]}", flush=True
                        )
                    for k in prof["top_ops"][:10]:
                        print(f"    op {k['us'] / prof['steps'] / 1e3:7.2f} ms {k['name'][:90]}", flush=True)
                elif prof:
                    print(f"  profile: {prof}", flush=True)
                # after every row, atomically: a run cut short still leaves its numbers
                result["scaling"] = scaling(rows)
                write_json(args.out, result)
    for r in result.get("scaling", []):
        print(
            f"phase {r['phase']} on {r['devices']} devices, {r['batch_per_device']} samples each: "
            f"{r['samples_per_s']:.1f} samples/s, {100 * r['efficiency']:.1f}% of {r['devices']} x "
            f"{r['one_device_samples_per_s']:.1f} (1 device)",
            flush=True,
        )
    if args.loss_steps:
        rtol = args.loss_rtol if args.loss_rtol is not None else (2e-2 if args.bf16 else 1e-4)
        result["loss_check"] = {}
        for phase in phases:
            curves = {}
            for n in sorted(counts):
                curves[n] = loss_curve(
                    args.preset,
                    phase,
                    loss_batch,
                    args.bf16,
                    args.loss_steps,
                    jax.local_devices()[:n],
                    args.tokenization,
                    args.gelu,
                )
                check = dict(compare_losses(curves, rtol), global_batch=loss_batch, steps=args.loss_steps)
                result["loss_check"][str(phase)] = check
                write_json(args.out, result)
            gaps = ", ".join(f"{n} devices {g:.2e}" for n, g in check["max_rel_gap"].items())
            print(
                f"phase {phase} loss over {args.loss_steps} steps at global batch {loss_batch}: "
                f"1 device {curves[1][0]:.4f} -> {curves[1][-1]:.4f}; largest relative gap to it: {gaps} "
                f"({'within' if check['match'] else 'OUTSIDE'} {rtol:g})",
                flush=True,
            )
    return result


if __name__ == "__main__":
    main()
