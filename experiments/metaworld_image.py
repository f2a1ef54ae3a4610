"""Meta-World ML45 with 224x224 images: DualMind's Phase I and Phase II on one GPU.

    python -m experiments.metaworld_image --stage all --workdir /tmp/mwi --scale gpu          # one GPU
    python -m experiments.metaworld_image --stage phase1 --workdir /tmp/mwi --scale gpu --deadline 480
    python -m experiments.metaworld_image --stage all --workdir /tmp/mwi --scale tiny         # CI-sized
    python -m experiments.metaworld_image --pack /tmp/mwi --pack-to OUT                      # what travels

Data: the 45 ML45 train tasks, scripted-expert episodes with the 224x224 `corner2` frame of
every stored step (OpenGL through EGL, drawn by worker processes, several tasks collected side
by side), JPEG in the episode format; the first episodes of each task also run to the 500-step
horizon for the expert score's reference returns. Model: the `compact` preset (ViT-Ti/16-like
encoder of 4 layers on 224x224 frames, 4 image tokens a frame, a 4-layer CT of D = 128) in
bfloat16, trained on batches built on the GPU (the frames decoded once into device memory,
windows and augmentation gathered by a jitted function: dm_jax/data/device_loader.py).
DualMind: Phase I, then Phase II with MiniLM text prompts and cross-attention, the
causal blocks trained too (`dualmind_frozen`: the original release's freeze set); IL-only, the
same imitation objective from scratch for as many steps as both DualMind phases. Evaluation:
eval.metaworld on the 45 tasks x 10 seeds with the same renderer, the policy in bfloat16.

A GPU host that keeps its files only briefly between runs of limited length runs the stages
in several runs: `--deadline S` stops a training S seconds after the command started, at a logged
step, with a checkpoint, and rerunning the stage continues it; `--pack` writes the workdir's
stage markers, histories and latest checkpoints as parts of at most 15 MiB, which `--unpack`
restores on a fresh host (the data, which are not packed, are collected again there:
collection is deterministic). The MiniLM weights need not be on the GPU host: the text
prompts' features can come from a file (dm_jax/prompts/precomputed.py, DM_PROMPT_FEATURES).
"""

from __future__ import annotations

import sys
import time

from cmdline import enable_for_cli
from dm_jax.checkpoint import CheckpointError
from experiments.runner import (
    Dataset,
    Evaluation,
    Experiment,
    Runner,
    StageError,
    StageStopped,
    stage_parser,
    training,
)

SCALES = {
    # One H100 or H200 (16 host cores) in about 20 minutes: collection ~4 min, each phase a few
    # minutes, evaluation ~3 min (docs/results.md gives the measured figures).
    "gpu": dict(
        tasks=("ML45",),
        eval_tasks=("ML45",),
        episodes=30,
        full_return_episodes=10,
        collect_batch=40,
        render_procs=16,
        tasks_at_once=8,
        preset="compact",
        bf16=True,
        num_workers=12,
        loader="device",
        phase1_steps=3000,
        phase2_steps=3000,
        batch=128,
        lr=5e-4,
        warmup=100,
        clip_norm=1.0,
        eval_seeds=10,
        eval_render_procs=12,
        eval_lanes=2,
        ckpt_every=1000,
        log_every=100,
    ),
    # CI: 2 tasks, 2 episodes each, a few steps of the tiny preset on 64x64 crops of the frames
    "tiny": dict(
        tasks=("reach-v3", "push-v3"),
        eval_tasks=("reach-v3",),
        episodes=2,
        full_return_episodes=1,
        collect_batch=2,
        render_procs=0,
        tasks_at_once=2,
        preset="tiny",
        bf16=False,  # bfloat16 training compiles for minutes on a CPU; the evaluation's policy still runs in it
        num_workers=0,
        loader="device",
        phase1_steps=4,
        phase2_steps=4,
        batch=4,
        lr=1e-3,
        warmup=0,
        clip_norm=1.0,
        eval_seeds=1,
        eval_render_procs=0,
        eval_lanes=1,
        ckpt_every=2,
        log_every=2,
    ),
}


def experiment(scale: str = "gpu") -> Experiment:
    if scale not in SCALES:
        raise StageError(f"unknown scale {scale!r}; valid: {', '.join(SCALES)}")
    s = SCALES[scale]
    data = Dataset(
        "ml45_images",
        tuple(s["tasks"]),
        s["episodes"],
        obs="image",
        batch=s["collect_batch"],
        full_return_episodes=s["full_return_episodes"],
        render_procs=s["render_procs"],
        tasks_at_once=s["tasks_at_once"],
    )
    shared = dict(
        data=(data.name,),
        batch_size=s["batch"],
        lr=s["lr"],
        preset=s["preset"],
        warmup_steps=s["warmup"],
        schedule="cosine",
        clip_norm=s["clip_norm"],
        ckpt_every=s["ckpt_every"],
        log_every=s["log_every"],
        bf16=s["bf16"],
        num_workers=s["num_workers"],
        loader=s["loader"],
        train_blocks=False,  # DualMind's Phase II freezes the causal blocks unless a run trains them
    )
    p1, p2 = s["phase1_steps"], s["phase2_steps"]
    trainings = (
        training("dualmind_p1", "dualmind", 1, steps=p1, **shared),
        # Phase II with the causal blocks trained (train.phase2's default), and with them frozen
        training("dualmind", "dualmind", 2, steps=p2, init_from="dualmind_p1", **dict(shared, train_blocks=True)),
        training("dualmind_frozen", "dualmind", 2, steps=p2, init_from="dualmind_p1", **shared),
        # imitation alone, the encoder trained end to end: as many gradient steps as both DualMind phases
        training("il_only", "il_only", 2, steps=p1 + p2, **shared),
    )
    evaluations = tuple(
        Evaluation(
            f"{t.name}_eval",
            t.name,
            tuple(s["eval_tasks"]),
            s["eval_seeds"],
            data.name,
            bf16=True,
            render_procs=s["eval_render_procs"],
            lanes=s["eval_lanes"],
        )
        for t in trainings
        if t.phase == 2
    )
    return Experiment(
        name=f"metaworld_image ({scale})",
        datasets=(data,),
        trainings=trainings,
        evaluations=evaluations,
        description=(
            f"ML45 with 224x224 corner2 frames (OpenGL), {s['episodes']} expert episodes per task; preset "
            f"{s['preset']}{' in bfloat16' if s['bf16'] else ''}; batch {s['batch']}, AdamW lr {s['lr']} "
            f"(warmup {s['warmup']}, cosine, clip {s['clip_norm']}); DualMind {p1} Phase I + {p2} Phase II "
            f"steps, IL-only {p1 + p2} steps; batches from the {s['loader']} loader; {s['eval_seeds']} seeds per "
            f"task, full-horizon returns, policy in bfloat16."
        ),
    )


def main(argv=None) -> int:
    ap = stage_parser(
        "python -m experiments.metaworld_image",
        __doc__,
        "python -m experiments.metaworld_image --stage all --workdir /tmp/mwi --scale gpu",
        SCALES,
        "gpu",
        "gpu: one GPU; tiny: CI",
        workdir=False,
    )
    ap.add_argument(
        "--deadline",
        type=float,
        default=None,
        metavar="S",
        help="trainings stop at their first logged step S seconds after the start, with a checkpoint "
        "(exit code 3; rerun the stage to continue)",
    )
    ap.add_argument("--pack", default=None, metavar="WORKDIR", help="instead of a stage: pack WORKDIR into --pack-to")
    ap.add_argument("--pack-to", default=None, metavar="DIR")
    ap.add_argument(
        "--unpack", default=None, metavar="DIR", help="instead of a stage: unpack DIR's parts into --workdir"
    )
    args = ap.parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    from experiments import transfer

    t_start = time.time()
    try:
        if args.pack:
            if not args.pack_to:
                raise StageError("--pack needs --pack-to DIR")
            parts = transfer.pack(args.pack, args.pack_to)
            print(f"packed {args.pack} into {len(parts)} part(s) in {args.pack_to}")
            return 0
        if not args.workdir:
            raise StageError("--workdir is required")
        if args.unpack:
            names = transfer.unpack(args.unpack, args.workdir)
            print(f"unpacked {len(names)} files into {args.workdir}")
            return 0
        deadline = None if args.deadline is None else t_start + args.deadline
        runner = Runner(
            experiment(args.scale),
            args.workdir,
            results=args.results,
            only=tuple(args.only),
            progress=not args.no_progress,
            deadline=deadline,
        )
        runner.run(args.stage)
    except StageStopped as e:
        print(f"stopped: {e}", file=sys.stderr)
        return 3
    except (StageError, CheckpointError, transfer.TransferError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
