"""Why the quick start's maze agent fails, and what each remedy changes: DualMind with the
quick start's recipe (tiny preset, batch 16, lr 1e-3; Phase I then Phase II from it) trained
on variants of its data, context and steps. Each is evaluated closed loop on development
episodes (seed 1000, never the reported protocol's seeds 0-2; actions sampled from the 4-way
softmax) next to the same model prompted by decoy goal images (another episode's goal in the
same scene and band; eval.habitat --decoy-goals), and teacher forced on its training data
with its own, another window's and a blank goal (eval.prompt_use). If the rows agree, the
policy does not use its goal image.

    python -m experiments.maze_remedies --stage all --workdir runs/maze_remedies      # base .. long
    python -m experiments.maze_remedies --stage all --workdir runs/maze_remedies --variants il tail
    python -m experiments.maze_remedies --stage report --workdir runs/maze_remedies --results results/maze_remedies

The variants (VARIANTS: expert episodes per scene, expert noise, context length, Phase I and
Phase II steps):
- base: 60, 0, 6, 300, 2000, the quick start's data and model;
- dart: a noisy expert (envs.maze.collect --noise 0.25): recoveries from off-path states;
- ctx2: a 2-step context, less action history to copy from;
- data: 240 episodes a scene, four times the data; long: also 1000 + 8000 steps;
- tail: base with TrainConfig.tail_windows in Phase II: an episode's last steps (the STOP
  among them) scored in as many windows as its middle ones;
- pointgoal: base with the goal's distance and bearing in the state vector (Habitat
  PointNav's GPS+compass), a control: whether the pipeline navigates once the goal is legible;
- il: IL-only, no Phase I: the image encoder trained by BC itself (on augmented frames), the
  same 2,300 steps in all as base; not among the default variants (0.33 s a step on 2 cores
  shared with another training run, about 44 min in all, against 0.02 s for a cached Phase II
  step).
The stages and their conventions are experiments/runner.py's; the report writes one JSON and
Markdown per variant's closed-loop evaluation (`<variant>.json`), its teacher-forced scoring
(`<variant>.prompt_use.json`) and `summary.md`, for every variant with results.
"""

from __future__ import annotations

import json
import os
import shutil
import sys

from experiments.maze_items import MazeData, MazeEvaluation, PromptUse
from experiments.runner import Experiment, Runner, StageError, run_stages, stage_parser, training

# variant -> its data, context and budget (Phase I steps 0: a single-phase IL-only run)
VARIANTS = {
    "base": dict(episodes=60, noise=0.0, context=6, steps1=300, steps2=2000),
    "dart": dict(episodes=60, noise=0.25, context=6, steps1=300, steps2=2000),
    "ctx2": dict(episodes=60, noise=0.0, context=2, steps1=300, steps2=2000),
    "data": dict(episodes=240, noise=0.0, context=6, steps1=300, steps2=2000),
    "long": dict(episodes=240, noise=0.0, context=6, steps1=1000, steps2=8000),
    "tail": dict(episodes=60, noise=0.0, context=6, steps1=300, steps2=2000, tail_windows=True),
    "pointgoal": dict(episodes=60, noise=0.0, context=6, steps1=300, steps2=2000, pointgoal=True),
    "il": dict(episodes=60, noise=0.0, context=6, steps1=0, steps2=2300),
}
DEFAULT_VARIANTS = ("base", "dart", "ctx2", "data", "long")

SCALES = {
    # the quick start's recipe; 10 development episodes per scene and band, 8 batches of 64 windows
    "cpu": dict(scenes=("eval",), preset="tiny", batch=16, lr=1e-3, log_every=20, eval_episodes=10, batches=8),
    # CI: 2 episodes in one scene, 2 + 2 steps
    "tiny": dict(scenes=("Convoy",), preset="tiny", batch=2, lr=1e-3, log_every=1, eval_episodes=1, batches=1),
}


def dataset_name(v: dict) -> str:
    return f"data_e{v['episodes']}_n{v['noise']}" + ("_pointgoal" if v.get("pointgoal") else "")


def items(name: str, v: dict, s: dict, tiny: bool) -> tuple[MazeData, list, list]:
    """A variant's data, trainings (Phase I and II, or IL-only's one) and evaluations."""
    episodes = 2 if tiny else v["episodes"]
    data = MazeData(
        dataset_name(v), tuple(s["scenes"]), episodes, noise=v["noise"], pointgoal=v.get("pointgoal", False)
    )
    common = dict(
        data=(data.name,),
        preset=s["preset"],
        batch_size=s["batch"],
        lr=s["lr"],
        log_every=s["log_every"],
        model_overrides=(("context", v["context"]),),
    )
    steps1, steps2 = (min(v["steps1"], 2), 2) if tiny else (v["steps1"], v["steps2"])
    every1, every2 = (2, 2) if tiny else (100, 500)  # checkpoints
    if v["steps1"]:
        first = training(f"{name}_p1", "dualmind", 1, steps=steps1, ckpt_every=every1, **common)
        tail = v.get("tail_windows", False)
        second = training(
            name, "dualmind", 2, steps=steps2, ckpt_every=every2, init_from=first.name, tail_windows=tail, **common
        )
        trainings = [first, second]
    else:
        trainings = [training(name, "il_only", 2, steps=steps2, ckpt_every=every2, **common)]
    evaluations = [
        MazeEvaluation(
            f"{name}_eval",
            name,
            tuple(s["scenes"]),
            s["eval_episodes"],
            seeds=1,
            first_seed=1000,
            decoy_goals=True,
        ),
        PromptUse(f"{name}_prompt_use", name, (data.name,), batches=s["batches"]),
    ]
    return data, trainings, evaluations


def experiment(scale: str = "cpu") -> Experiment:
    if scale not in SCALES:
        raise StageError(f"unknown scale {scale!r}; valid: {', '.join(SCALES)}")
    s = SCALES[scale]
    datasets, trainings, evaluations = {}, [], []
    for name, v in VARIANTS.items():
        data, runs, evals = items(name, v, s, scale == "tiny")
        datasets[data.name] = data
        trainings += runs
        evaluations += evals
    return Experiment(
        name=f"maze_remedies ({scale})",
        datasets=tuple(datasets.values()),
        trainings=tuple(trainings),
        evaluations=tuple(evaluations),
        description="The quick start's maze recipe on variants of its data, context and budget, each evaluated "
        "closed loop with its own and decoy goal images and teacher forced with its own, another and a blank goal.",
        report="experiments.maze_remedies",
    )


def variant_items(exp: Experiment, names) -> tuple[str, ...]:
    """Every item of the named variants: their data, trainings and evaluations."""
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise StageError(f"unknown variant(s) {unknown}; valid: {', '.join(VARIANTS)}")
    runs = [t for t in exp.trainings if t.name in names or t.name.removesuffix("_p1") in names]
    evals = [e for e in exp.evaluations if e.training in names]
    return tuple(dict.fromkeys([d for t in runs for d in t.data] + [t.name for t in runs] + [e.name for e in evals]))


def summary_markdown(out: str, names) -> str:
    """The variants' closed-loop rows (own and decoy goal) beside their teacher-forced
    accuracies (own, another window's and a blank goal), for every variant with results."""
    lines = [
        "| variant | prompt | SR | SPL | geodesic left (m) | called STOP | steps | teacher-forced BC accuracy | "
        "teacher-forced accuracy at the expert's STOP |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def at_stop(row):  # prompt_use files written before its split by action have none
        return f"{row['by_action']['STOP']['accuracy']:.3f}" if "STOP" in row.get("by_action", {}) else ""

    for v in names:
        path = os.path.join(out, f"{v}.json")
        if not os.path.exists(path):
            continue
        with open(os.path.join(out, f"{v}.prompt_use.json")) as f:
            tf = json.load(f)["rows"]
        with open(path) as f:
            rows = json.load(f)["rows"]
        for r in rows:
            if r["scene"] == "overall":
                decoy = "decoy" in r["policy"]
                tfr = tf["other" if decoy else "own"]
                lines.append(
                    f"| {v} | {'decoy' if decoy else 'own'} goal | {r['success']:.3f} | {r['spl']:.3f} | "
                    f"{r['distance_to_goal']:.2f} | {r['stopped']:.2f} | {r['steps']:.1f} | "
                    f"{tfr['accuracy']:.3f} | {at_stop(tfr)} |"
                )
        lines.append(f"| {v} | blank goal | | | | | | {tf['blank']['accuracy']:.3f} | {at_stop(tf['blank'])} |")
    return "\n".join(lines) + "\n"


def write_report(runner: Runner, out: str) -> list[str]:
    """`<variant>.json` / `.md` (closed loop) and `<variant>.prompt_use.json` of every variant
    whose evaluations finished, and summary.md over them."""
    os.makedirs(out, exist_ok=True)
    written = []
    for name in VARIANTS:
        sources = {
            f"{name}.json": runner.eval_path(f"{name}_eval"),
            f"{name}.md": runner.eval_path(f"{name}_eval", "md"),
            f"{name}.prompt_use.json": runner.eval_path(f"{name}_prompt_use"),
        }
        if not all(os.path.exists(p) for p in sources.values()):
            continue
        for target, source in sources.items():
            shutil.copyfile(source, os.path.join(out, target))
            written.append(os.path.join(out, target))
    path = os.path.join(out, "summary.md")
    with open(path, "w") as f:
        f.write(summary_markdown(out, VARIANTS))
    return written + [path]


def main(argv=None) -> int:
    ap = stage_parser(
        "python -m experiments.maze_remedies",
        __doc__,
        "python -m experiments.maze_remedies --stage all --workdir runs/maze_remedies",
        SCALES,
        "cpu",
        "cpu: the remedies on 2 CPU cores; tiny: CI",
    )
    ap.add_argument(
        "--variants",
        nargs="+",
        default=None,
        help=f"run these variants' items (default {' '.join(DEFAULT_VARIANTS)}; all: {' '.join(VARIANTS)}); "
        "--only names items one by one instead",
    )
    args = ap.parse_args(argv)
    if args.only:
        return run_stages(experiment, args)
    return run_stages(experiment, args, only=lambda exp: variant_items(exp, args.variants or DEFAULT_VARIANTS))


if __name__ == "__main__":
    sys.exit(main())
