"""ImageNav in the maze: DualMind against its baselines, the ablations and few-shot
transfer to held-out scenes, with goal-image prompts (paper Table 6, B.2, B.3, Fig. 12).

    python -m experiments.maze_nav --stage all --workdir runs/maze            # the CPU-scale study
    python -m experiments.maze_nav --stage all --workdir runs/maze --only maze dualmind_p1 dualmind dualmind_eval
    python -m experiments.maze_nav --stage report --workdir runs/maze --results results/maze_nav

The stages and their conventions are experiments/runner.py's (resumable, a marker per
finished item, a changed config refused): collect runs envs.maze.collect, phase1/phase2
train.loop (DualMind's Phase II and every run whose image encoder is frozen read the
feature cache), eval runs eval.habitat, and report writes the tables and figures
(experiments/maze_report.py).

What is trained and evaluated (scale `cpu`; every run at one shared budget, nothing tuned per
method, batch 16 and lr 1e-3 as the quick start):
- data: expert episodes in the 4 evaluation scenes and the first 12 training scenes;
- main: DualMind (Phase I, then Phase II with goal-image prompts through cross-attention),
  IL-only, SMART-only and Jointly; DualMind and IL-only under 2 training seeds. Scratch is
  IL-only's objective from random weights, the same run as IL-only on the training scenes, so
  it appears in the few-shot study only;
- ablations under 2 training seeds: prefix prompting (GATO-CT) against cross-attention, one
  state token a frame against TokenLearner's, and DualMind at context 2 / 4 / 6 / 10;
- a control under 2 training seeds: DualMind trained and evaluated with the goal's distance and
  bearing in its state vector (Habitat PointNav's GPS+compass; data `maze_pointgoal`, the same
  episodes), which tells whether the pipeline navigates once the goal is legible, and the same
  three ablations on it, where a direction can show;
- a remedy under 2 training seeds: DualMind from the goal image alone, trained in Phase II to
  predict the goal's distance and bearing too (hidden from the policy; `privileged_state`);
- few-shot: DualMind and IL-only fine-tuned, and Scratch trained, on 10 / 100 / 1,000 expert
  episodes of each of the 5 held-out scenes;
- evaluation by the protocol: 4 scenes x 3 difficulty bands x 100 episodes per evaluation
  seed (the 5 held-out scenes for few-shot), actions sampled from the 4-way softmax, SR and SPL.
"""

from __future__ import annotations

import dataclasses
import re
import sys

from experiments.maze_items import MazeData, MazeEvaluation
from experiments.runner import (
    Experiment,
    StageError,
    Training,
    run_stages,
    seed_suffix,
    stage_parser,
    training,
)

SCALES = {
    "cpu": dict(
        scenes=("eval", "train[:12]"),
        episodes=120,
        preset="tiny",
        phase1_steps=500,
        phase2_steps=2500,
        batch=16,
        lr=1e-3,
        ckpt_every=250,
        log_every=20,
        train_seeds=(0, 1),
        contexts=(2, 4, 10),  # beside the preset's 6
        # the ablations again on the pointgoal control, where the agent navigates and a
        # difference can show (from the goal image alone every method sits at chance)
        control_ablations=True,
        # where the goal image enters the image encoder too (ModelConfig.goal_fusion): DualMind's
        # Phase II from the same Phase I run, and IL-only, each under these training seeds
        fusions=("early", "film"),
        fusion_seeds=(0,),
        eval_scenes=("eval",),
        eval_episodes=100,
        # greedy episodes a scene and band: a greedy policy that never calls STOP runs every
        # episode to the 1,000-step cap (120 episodes with decoys: ~11 min on 2 cores)
        greedy_episodes=10,
        eval_seeds=1,
        difficulties=("easy", "medium", "hard"),
        ood_scenes=("heldout",),
        ood_episodes=(10, 100, 1000),
        ood_steps=1000,
        ood_batch=16,
        ood_lr=1e-4,
        # held-out evaluation: 5 scenes x 3 bands x 50 = 750 episodes a run (11 runs to evaluate)
        ood_eval_episodes=50,
    ),
    "tiny": dict(
        scenes=("Convoy",),
        episodes=2,
        preset="tiny",
        phase1_steps=2,
        phase2_steps=2,
        batch=2,
        lr=1e-3,
        ckpt_every=2,
        log_every=1,
        train_seeds=(0, 1),
        contexts=(2,),
        control_ablations=False,
        fusions=("early",),
        fusion_seeds=(0,),
        eval_scenes=("Convoy",),
        eval_episodes=1,
        greedy_episodes=1,
        eval_seeds=1,
        difficulties=("easy",),
        ood_scenes=("Goffs",),
        ood_episodes=(1,),
        ood_steps=2,
        ood_batch=2,
        ood_lr=1e-4,
        ood_eval_episodes=1,
    ),
}

# The report's main table: (label, run) pairs, each run evaluated as <run>_eval and trained
# under seed k as <run>_s<k> (tables() gives the ablations').
MAIN = (("DualMind", "dualmind"), ("IL-only", "il_only"), ("SMART-only", "smart_only"), ("Jointly", "jointly"))


def experiment(scale: str = "cpu") -> Experiment:
    if scale not in SCALES:
        raise StageError(f"unknown scale {scale!r}; valid: {', '.join(SCALES)}")
    s = SCALES[scale]
    data = MazeData("maze", tuple(s["scenes"]), s["episodes"])
    # the same episodes with the goal's distance and bearing in the state vector
    pointgoal_data = dataclasses.replace(data, name="maze_pointgoal", pointgoal=True)
    shared = dict(
        data=(data.name,),
        batch_size=s["batch"],
        lr=s["lr"],
        preset=s["preset"],
        ckpt_every=s["ckpt_every"],
        log_every=s["log_every"],
        train_blocks=False,  # DualMind's Phase II freezes the causal blocks unless a run trains them
    )
    p1, p2 = s["phase1_steps"], s["phase2_steps"]

    def dualmind(name: str, seed: int, data: MazeData = data, **overrides) -> list[Training]:
        tag, mo = seed_suffix(seed), tuple(sorted(overrides.items()))
        common = dict(shared, data=(data.name,))
        first = training(f"{name}_p1{tag}", "dualmind", 1, steps=p1, seed=seed, model_overrides=mo, **common)
        # Phase II trains the causal blocks too (the default freeze set, chosen on Meta-World ML45)
        second = training(
            name + tag, "dualmind", 2, steps=p2, seed=seed, init_from=first.name, model_overrides=mo,
            **dict(common, train_blocks=True),
        )  # fmt: skip
        return [first, second]

    def single(name: str, variant: str, seed: int, data: MazeData = data) -> Training:
        common = dict(shared, data=(data.name,))
        return training(name + seed_suffix(seed), variant, 2, steps=p1 + p2, seed=seed, **common)

    def fused(name: str, seed: int, fusion: str) -> Training:
        """DualMind's Phase II with the goal fused into the image encoder, which it trains end to
        end, from the same Phase I run as the paper's cross-attention alone."""
        tag, mo = seed_suffix(seed), (("goal_fusion", fusion),)
        return training(
            name + tag, "dualmind", 2, steps=p2, seed=seed, init_from=f"dualmind_p1{tag}", model_overrides=mo,
            **dict(shared, train_blocks=True),
        )  # fmt: skip

    trainings: list[Training] = []
    for seed in s["train_seeds"]:
        trainings += dualmind("dualmind", seed)
        trainings.append(single("il_only", "il_only", seed))
        if seed == 0:
            trainings += [single(v, v, seed) for v in ("smart_only", "jointly")]
        trainings.append(single("gato_ct", "gato_ct", seed))
        trainings += dualmind("dualmind_single", seed, tokenization="single")
        for c in s["contexts"]:
            trainings += dualmind(f"dualmind_ctx{c}", seed, context=c)
        trainings += dualmind("dualmind_pointgoal", seed, data=pointgoal_data)
        # ImageNav with the goal's distance and bearing as a training target only: hidden from
        # the policy, predicted by an auxiliary head in Phase II (ModelConfig.privileged_state)
        trainings += dualmind("dualmind_privileged", seed, data=pointgoal_data, privileged_state=3)
        if s["control_ablations"]:
            trainings.append(single("gato_ct_pointgoal", "gato_ct", seed, data=pointgoal_data))
            trainings += dualmind("dualmind_pointgoal_single", seed, data=pointgoal_data, tokenization="single")
            for c in s["contexts"]:
                trainings += dualmind(f"dualmind_pointgoal_ctx{c}", seed, data=pointgoal_data, context=c)

    for seed in s["fusion_seeds"]:
        for fusion in s["fusions"]:
            trainings.append(fused(f"dualmind_{fusion}", seed, fusion))
        il_early = single("il_only_early", "il_only", seed)
        trainings.append(il_early.replace(model_overrides=(("goal_fusion", "early"),)))
    fusion_runs = {t.name for t in trainings if dict(t.model_overrides).get("goal_fusion")}

    main_eval = dict(
        scenes=tuple(s["eval_scenes"]),
        episodes=s["eval_episodes"],
        seeds=s["eval_seeds"],
        difficulties=tuple(s["difficulties"]),
    )
    evaluations = [
        MazeEvaluation(
            f"{t.name}_eval", t.name, reference=t.name == "dualmind", decoy_goals=t.name in fusion_runs, **main_eval
        )
        for t in trainings
        if t.phase == 2
    ]
    # the goal-fusion comparison: each run sampled and greedy, both with the decoy-goal test (the
    # paper's cross-attention alone as the reference row)
    evaluations.append(MazeEvaluation("dualmind_decoy_eval", "dualmind", decoy_goals=True, **main_eval))
    evaluations += [
        MazeEvaluation(
            f"{run}_greedy_eval", run, sample=False, decoy_goals=True, **dict(main_eval, episodes=s["greedy_episodes"])
        )
        for run in ["dualmind", *sorted(fusion_runs)]
    ]
    ood_data, ood_trainings = few_shot(s, shared)
    ood_eval = dict(main_eval, scenes=tuple(s["ood_scenes"]), episodes=s["ood_eval_episodes"])
    evaluations += [
        MazeEvaluation(f"ood0_{run}_eval", run, reference=run == "dualmind", **ood_eval) for run in OOD_SOURCES
    ]
    evaluations += [MazeEvaluation(f"{t.name}_eval", t.name, **ood_eval) for t in ood_trainings]
    trainings += ood_trainings
    return Experiment(
        report="experiments.maze_report",
        name=f"maze_nav ({scale})",
        datasets=(data, pointgoal_data, *ood_data),
        trainings=tuple(trainings),
        evaluations=tuple(evaluations),
        description=(
            f"ImageNav maze, goal-image prompts; {s['episodes']} expert episodes in each of the scenes "
            f"{', '.join(s['scenes'])}; preset {s['preset']}; batch {s['batch']}, AdamW lr {s['lr']} (constant); "
            f"DualMind {p1} Phase I + {p2} Phase II steps, single-phase runs {p1 + p2} steps; "
            f"training seeds {', '.join(map(str, s['train_seeds']))}; evaluation {s['eval_episodes']} episodes per "
            f"scene and band x {s['eval_seeds']} seed(s), actions sampled; few-shot on the held-out scenes with "
            f"{', '.join(map(str, s['ood_episodes']))} episodes per scene, {s['ood_steps']} steps, evaluated on "
            f"{s['ood_eval_episodes']} episodes per scene and band."
        ),
    )


def tables(exp: Experiment) -> dict[str, tuple[tuple[str, str], ...]]:
    """The report's comparisons: table name -> (label, run) rows (the context rows: the
    contexts `exp` trains)."""

    def contexts(run: str) -> list[int]:
        found = (re.fullmatch(rf"{run}_ctx(\d+)", t.name) for t in exp.trainings)
        return sorted({6} | {int(m.group(1)) for m in found if m})

    tables = {
        "Main result": MAIN,
        "Prompting: cross-attention against prefix (paper B.3)": (
            ("DualMind (XAttn)", "dualmind"),
            ("GATO-CT (prefix)", "gato_ct"),
        ),
        "State tokens: TokenLearner against one (paper B.2)": (
            ("DualMind, TokenLearner tokens", "dualmind"),
            ("DualMind, one token a frame", "dualmind_single"),
        ),
        "Context length (paper Fig. 12)": tuple(
            (f"DualMind, context {c}", "dualmind" if c == 6 else f"dualmind_ctx{c}") for c in contexts("dualmind")
        ),
        "Goal legibility: the goal image alone against PointNav's GPS+compass beside it (a control)": (
            ("DualMind, goal image (ImageNav)", "dualmind"),
            ("DualMind, goal image + goal distance and bearing", "dualmind_pointgoal"),
            ("DualMind, goal image; distance and bearing a training target only", "dualmind_privileged"),
        ),
    }
    names = {t.name for t in exp.trainings}
    if any(run in names for _, run, *_ in FUSION[1:]):
        tables["Goal fusion: cross-attention alone against the goal in the image encoder"] = tuple(
            (label, run) for label, run, *_ in FUSION if run in names
        )
    if "gato_ct_pointgoal" in names:  # the ablations on the control
        pg = "dualmind_pointgoal"
        tables["On the pointgoal control: cross-attention against prefix"] = (
            ("DualMind (XAttn) + pointgoal", pg),
            ("GATO-CT (prefix) + pointgoal", "gato_ct_pointgoal"),
        )
        tables["On the pointgoal control: TokenLearner against one state token"] = (
            ("DualMind + pointgoal, TokenLearner tokens", pg),
            ("DualMind + pointgoal, one token a frame", f"{pg}_single"),
        )
        tables["On the pointgoal control: context length"] = tuple(
            (f"DualMind + pointgoal, context {c}", pg if c == 6 else f"{pg}_ctx{c}") for c in contexts(pg)
        )
    return tables


# The goal-fusion comparison: (label, run, its sampled evaluation, its greedy one), each with the
# decoy-goal rows; the paper's cross-attention alone first, the reference.
FUSION = (
    ("DualMind, cross-attention (the paper)", "dualmind", "dualmind_decoy_eval", "dualmind_greedy_eval"),
    ("DualMind, early fusion", "dualmind_early", "dualmind_early_eval", "dualmind_early_greedy_eval"),
    ("DualMind, FiLM", "dualmind_film", "dualmind_film_eval", "dualmind_film_greedy_eval"),
    ("IL-only, early fusion", "il_only_early", "il_only_early_eval", "il_only_early_greedy_eval"),
)


# The runs the few-shot study fine-tunes, by method; Scratch starts from random weights.
OOD_SOURCES = {"dualmind": "dualmind", "il_only": "il_only"}


def few_shot(s: dict, shared: dict) -> tuple[list[MazeData], list[Training]]:
    """Held-out scenes at each few-shot size (the same episode keys, so the smaller sets are
    the larger ones' first episodes); DualMind and IL-only fine-tuned from their training-scene
    runs (training what those trained), Scratch from random weights, one shared budget."""
    datasets = [MazeData(f"ood{n}", tuple(s["ood_scenes"]), n) for n in s["ood_episodes"]]
    budget = dict(shared, batch_size=s["ood_batch"], lr=s["ood_lr"], ckpt_every=max(1, s["ood_steps"] // 4))
    trainings = []
    for n in s["ood_episodes"]:
        common = dict(budget, data=(f"ood{n}",), steps=s["ood_steps"])
        trainings += [
            training(f"ood{n}_{method}", method, 2, init_from=src, **dict(common, train_blocks=method == "dualmind"))
            for method, src in OOD_SOURCES.items()
        ]
        trainings.append(training(f"ood{n}_scratch", "scratch", 2, **common))
    return datasets, trainings


def main(argv=None) -> int:
    ap = stage_parser(
        "python -m experiments.maze_nav",
        __doc__,
        "python -m experiments.maze_nav --stage all --workdir runs/maze",
        SCALES,
        "cpu",
        "cpu: the study on 2 CPU cores; tiny: CI",
    )
    return run_stages(experiment, ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
