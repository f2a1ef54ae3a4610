"""The quick-start job: maze expert data, Phase I, Phase II and eval.habitat, `tiny` preset.

    python -m train.demo [--workdir runs/demo] [--episodes 60] [--steps1 300] [--steps2 2000] [--greedy]
        [--pointgoal]

1. collects expert (shortest-path follower) episodes in the four evaluation scenes of the
   ImageNav maze (envs/maze), 224x224 RGB with the goal image as the prompt: ImageNav proper,
   the goal image all the agent has of its goal. This recipe does not learn to read it (SR
   below 0.1 against the expert's 1.0; the navigation study measures why, docs/maze.md).
   With `--pointgoal` the state vector also holds the goal's distance and bearing (Habitat
   PointNav's GPS+compass: the maze's pointgoal control), from which the same recipe navigates;
2. trains DualMind's Phase I (self-supervised) on them, then Phase II (goal-image prompted
   imitation through cross-attention) from that checkpoint;
3. evaluates the model with eval.habitat next to the expert and a random policy (actions
   sampled from the 4-way softmax: docs/design.md, Evaluation: ImageNav maze), and prints the SR/SPL
   table. Nothing is downloaded; every stage resumes from what it wrote.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from cmdline import enable_for_cli, examples
from cmdline.argtypes import int_at_least
from cmdline.progress import add_progress_argument
from envs.maze.collect import collect, preset_scenes
from eval.report import overall_row
from train.loop import TrainConfig, run

# The full navigation study's DualMind evaluations (python -m experiments.maze_nav; its report
# copies each evaluation here), which the demo's result is printed beside: the run with the
# demo's sensors (the goal image, with or without the goal's distance and bearing), trained on
# more scenes for more steps, both budgets printed.
STUDY_RESULTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results", "maze_nav")
STUDY_EVAL = os.path.join(STUDY_RESULTS, "dualmind_eval.json")
STUDY_POINTGOAL_EVAL = os.path.join(STUDY_RESULTS, "dualmind_pointgoal_eval.json")


def study_eval_for(pointgoal: bool) -> str:
    """The study's evaluation of the run with the demo's sensors: the pointgoal sensor, or the
    goal image alone."""
    return STUDY_POINTGOAL_EVAL if pointgoal else STUDY_EVAL


def beside_the_study(rows: list[dict], study_path: str = STUDY_EVAL, demo_label: str = "this demo") -> str:
    """A Markdown table of the demo's overall SR and SPL (its row named `demo_label`, which
    says how it was trained) beside the full navigation study's DualMind (its preset, steps,
    batch and data named; 1,200 protocol episodes), with the gap, or a line saying the study's
    results are not here."""
    demo = overall_row(rows)
    if demo is None:
        raise ValueError("the demo's evaluation has no overall model row")
    if not os.path.exists(study_path):
        return f"(the navigation study's results are not at {study_path}: python -m experiments.maze_nav)"
    with open(study_path) as f:
        study = json.load(f)
    full = overall_row(study["rows"])
    if full is None:
        raise ValueError(f"{study_path} has no overall model row")
    budget = study.get("budget", {})
    cfg = study.get("config", {})
    label = (
        f"navigation study, DualMind ({cfg.get('preset', '?')} preset, {budget.get('total_steps', '?')} steps at "
        f"batch {cfg.get('batch_size', '?')}, {', '.join(cfg.get('data', [])) or '?'} data)"
    )
    lines = [
        "| run | episodes | SR | SPL |",
        "|---|---|---|---|",
        f"| {demo_label} | {demo['episodes']} | {demo['success']:.3f} | {demo['spl']:.3f} |",
        f"| {label} | {full['episodes']} | {full['success']:.3f} | {full['spl']:.3f} |",
        f"| demo minus study | | {demo['success'] - full['success']:+.3f} | {demo['spl'] - full['spl']:+.3f} |",
    ]
    return "\n".join(lines)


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
    ap.add_argument(
        "--pointgoal",
        action="store_true",
        help="the control: the goal's distance and bearing in the state vector beside the goal image "
        "(runs under <workdir>/pointgoal; the default, the goal image alone, under <workdir>/imagenav)",
    )
    add_progress_argument(ap)
    args = ap.parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    t0 = time.perf_counter()
    pointgoal = args.pointgoal
    workdir = os.path.join(args.workdir, "pointgoal" if pointgoal else "imagenav")
    print(
        "[demo] the goal image and the goal's distance and bearing (PointNav's GPS+compass)"
        if pointgoal
        else "[demo] the goal image alone (ImageNav)"
    )

    data = os.path.join(workdir, "data")
    summary = collect(
        data, preset_scenes("tiny"), args.episodes, seed=0, batch=48, pointgoal=pointgoal, progress=not args.no_progress
    )
    print(f"[demo] data: {summary['frames_written']} new frames at {data} ({time.perf_counter() - t0:.0f} s)")

    common = dict(
        data=(data,), preset="tiny", batch_size=args.batch_size, lr=1e-3, log_every=20, progress=not args.no_progress
    )
    p1, p2 = os.path.join(workdir, "phase1"), os.path.join(workdir, "phase2")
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
        os.path.join(workdir, "eval.json"),
        "--markdown",
        os.path.join(workdir, "eval.md"),
    ]
    rows = eval_main(eval_args + ([] if args.greedy else ["--sample"]))
    print("[demo] beside the navigation study's run with the same sensors (results/maze_nav):")
    label = (
        f"this demo (tiny preset, {args.steps1} + {args.steps2} steps at batch {args.batch_size}, "
        f"{args.episodes} episodes in each of {len(preset_scenes('tiny'))} scenes)"
    )
    print(beside_the_study(rows, study_eval_for(pointgoal), label))
    print(f"[demo] total {time.perf_counter() - t0:.0f} s; results in {workdir}/eval.md")


if __name__ == "__main__":
    main()
