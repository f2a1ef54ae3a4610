"""Meta-World evaluation (docs/design.md, Evaluation: Meta-World; paper Tables 7/8): per task
and seed one episode over the full 500-step horizon, all seeds of a task batched; greedy decoding.

    python -m eval.metaworld --seeds 10                  # the shipped ML45 state model on ML45
    python -m eval.metaworld --checkpoint runs/p2/ckpt --tasks ML45 --seeds 10
    python -m eval.metaworld --reference expert random --tasks MT10 --seeds 10 --obs state
    python -m eval.metaworld --checkpoint runs/p2/ckpt --tasks ML45 --seeds 10 --render-procs 8 --lanes 2

Seed k of a task is the k-th variation of metaworld.MT50(seed=0) (envs/metaworld/variations),
so episodes start from exactly the placements upstream evaluates. With --variations
validation, seed k is instead episode 1,000,000 + k of the collection's own stream (seed 0):
placements drawn as the training data's were, never collected, for choosing checkpoints and
hyper-parameters without touching the evaluation seeds. Every episode runs all 500
steps, also after a success, so that every return sums the rewards of the same horizon: an
episode that stopped at its first success would collect fewer rewards than a failing one,
and a failing agent could outscore the expert. Reported per task: SR (mean over seeds of
success at any step), return (mean full-horizon return), and the expert score = agent
return / expert return, where the expert return is GATO's: the best mean over W consecutive
expert episodes (`expert_return`, W = --window, default 100) of the full-horizon returns
of the task's collected expert episodes (--expert-data: the collection's progress file,
`full_returns`) or, without it, of a fresh expert run on the evaluated seeds. Expert and
random policies are reference rows.

Frames (image models, --video) are drawn in this process (render.RenderFarm, one GL context
per task on all cores' threads) or, with --render-procs N, by N worker processes
(render_procs.ProcessRenderFarm): the same frames, but GL contexts of separate processes
draw in parallel where threads of one process do not (the GPU machine: ~2.2k vs ~300
frames/s, and ML45 x 10 seeds draws 450 frames a step). --lanes N (runner.py) draws
one group of seeds' frames while another group acts and steps. With --backend warp (GPU,
MJX's Warp route: docs/metaworld_mjx.md) physics and frames are MuJoCo Warp's: each task's
batch stepped and ray-cast on the card, every task compiled ahead of time in parallel; its
frames are not OpenGL's, so evaluate a model on the renderer its data was collected with."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from cmdline import enable_for_cli
from cmdline.argtypes import int_at_least
from dm_jax.prompts.args import add_prompt_args
from envs.metaworld import BACKENDS
from envs.metaworld.variations import VARIATION_SETS
from eval import plots
from eval.metaworld.evaluation import CONFIG_FIELDS, Config, prepare, run
from eval.metaworld.report import DEFAULT_WINDOW, write
from eval.metaworld.runner import check_frames, run_task
from eval.policy import Policy


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m eval.metaworld",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python -m eval.metaworld --seeds 10 --tasks reach-v3 push-v3 --json eval.json",
    )
    ap.add_argument(
        "--checkpoint",
        default=None,
        help="a Phase II (or single-phase) checkpoint directory (default: the shipped ML45 state model, "
        "checkpoints/metaworld_ml45_state; 'none': reference policies only)",
    )
    ap.add_argument(
        "--tasks", nargs="+", default=None, help="task or set names: ML45, ML45-test, ML10, MT10, MT50 (default ML45)"
    )
    ap.add_argument(
        "--seeds",
        type=int_at_least(1),
        default=None,
        help="seeds 0..N-1 per task (at most 50 of the evaluation variations; default 10)",
    )
    ap.add_argument(
        "--variations",
        choices=VARIATION_SETS,
        default=None,
        help="eval: upstream's evaluation variations (default); validation: the collection stream's "
        "episodes past every collected one",
    )
    ap.add_argument(
        "--backend",
        choices=BACKENDS,
        default=None,
        help="native: MuJoCo C on the CPU (frames: OpenGL); mjx: MJX's JAX route (state only); warp: "
        "MJX's Warp route on the GPU, frames from its ray caster (needs mujoco-mjx[warp] >= 3.17)",
    )
    ap.add_argument(
        "--obs",
        choices=("state", "image"),
        default=None,
        help="what the model sees (default: image if the model has an image encoder)",
    )
    ap.add_argument(
        "--reference",
        nargs="*",
        default=None,
        choices=("expert", "random"),
        help="reference policies to evaluate beside the model",
    )
    ap.add_argument(
        "--window",
        type=int_at_least(1),
        default=None,
        help=f"expert-return window W (docs/design.md; default {DEFAULT_WINDOW})",
    )
    ap.add_argument(
        "--expert-data",
        default=None,
        metavar="DIR",
        help="a collected dataset (or an expert_returns.json) whose full-horizon expert returns define "
        "the expert score (default with the shipped model: its expert_returns.json)",
    )
    ap.add_argument("--sample", action="store_true", default=None, help="sample actions instead of greedy decoding")
    ap.add_argument(
        "--bf16",
        action="store_true",
        default=None,
        help="run the policy in bfloat16 (the float32 parameters cast per use)",
    )
    ap.add_argument(
        "--goal-hidden",
        action="store_true",
        default=None,
        help="the model sees the goal coordinates as zeros (partially observable)",
    )
    ap.add_argument(
        "--tasks-per-batch",
        type=int_at_least(1),
        default=None,
        help="tasks stepped together (default: all; fewer bounds memory)",
    )
    ap.add_argument(
        "--any-renderer",
        action="store_true",
        default=None,
        help="evaluate an image model on frames from a renderer its training data did not use",
    )
    ap.add_argument(
        "--render-procs",
        type=int_at_least(0),
        default=None,
        help="draw frames in N worker processes (0: in this process, on threads)",
    )
    ap.add_argument(
        "--lanes",
        type=int_at_least(1),
        default=None,
        help="image models, native backend: split the seeds into N lanes whose frames are drawn "
        "while the lane before acts and steps (2 overlaps OpenGL drawing with the policy and "
        "the physics; each lane has its own renderer)",
    )
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    ap.add_argument(
        "--plot", action="store_true", help="also write the SR per task per policy as bars, a PNG beside --json"
    )
    ap.add_argument("--video", default=None, help="write a GIF of the first policy's episodes of the first task")
    add_prompt_args(ap)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    try:
        config = config_from_args(args)
        plot_path = plots.plot_path_beside(args.json) if args.plot else None
        plan = prepare(config)
        check_frames(config.backend, bool(args.video))
    except ValueError as e:  # EvalError, and plot_path_beside's
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = run(config, plan)
    dt = time.perf_counter() - t0
    print(write(config, rows, dt, json_path=args.json, markdown_path=args.markdown))
    print(f"wall time {dt:.1f} s")
    if plot_path:
        plots.plot_sr_per_task(
            plots.sr_series_of_rows(rows),
            plot_path,
            title=f"Meta-World: success rate per task\n({config.backend} backend, full 500-step episodes)",
            ylabel=f"success rate ({config.seeds} seed{'s' if config.seeds > 1 else ''} a task)",
        )
        print(f"plot -> {plot_path}")
    if args.video:
        _write_video(
            args.video, plan.names[0], plan.policies[0], min(config.seeds, 4), config.backend, config.render_procs
        )
    return 0


def config_from_args(args) -> Config:
    """The Config of parsed flags: each flag given sets its field ('none' as --checkpoint: no
    model); the others keep Config's defaults."""
    values = {k: v for k, v in vars(args).items() if k in CONFIG_FIELDS and v is not None}
    for k in ("tasks", "reference"):
        if k in values:
            values[k] = tuple(values[k])
    if str(values.get("checkpoint", "")).lower() == "none":
        values["checkpoint"] = None
    return Config(**values)


def _write_video(path: str, name: str, policy: Policy, n: int, backend: str, render_procs: int = 0) -> None:
    from PIL import Image

    r = run_task(name, policy, range(n), backend=backend, video=True, render_procs=render_procs)
    frames = r["frames"]  # [T, n, H, W, 3]
    row = np.concatenate([frames[:, i] for i in range(frames.shape[1])], axis=2)
    images = [Image.fromarray(f) for f in row]
    images[0].save(path, save_all=True, append_images=images[1:], duration=50, loop=0)
