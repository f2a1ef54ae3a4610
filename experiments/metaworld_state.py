"""Meta-World ML45 with state observations: DualMind and its baselines at one shared budget.

    python -m experiments.metaworld_state --stage all --workdir runs/mw            # every run (hours)
    python -m experiments.metaworld_state --stage all --workdir runs/mw --only ml45 dualmind_p1 dualmind dualmind_eval
    python -m experiments.metaworld_state --stage report --workdir runs/mw --results results/metaworld_state
    python -m experiments.metaworld_state --stage all --workdir /tmp/mw --scale tiny   # the CI-sized run
    python -m experiments.metaworld_state --workdir runs/mw --ship dualmind   # -> checkpoints/metaworld_ml45_state

Data: the 45 ML45 train tasks, 1,000 scripted-expert episodes each (about 3.4M steps), state
observations (the 39-d vector; no frames), the first 100 episodes of each task also run to
the 500-step horizon for the expert score's reference returns. Model: the `cpu` preset
(state tokens only, D = 128, 4 causal layers), sized so a phase trains in about an hour on
a 2-core CPU. Every method gets the same data, batch, learning-rate schedule and number of
gradient steps in all: DualMind spends them as Phase I then Phase II (MiniLM text prompts,
cross-attention), the single-phase baselines in one run. Evaluation: eval.metaworld on the
45 tasks x 10 seeds (seed k = the k-th variation of metaworld.MT50(seed=0)), full-horizon
returns, greedy decoding.
"""

from __future__ import annotations

import sys

from cmdline import enable_for_cli
from dm_jax.checkpoint import CheckpointError
from experiments.runner import (
    Dataset,
    Evaluation,
    Experiment,
    Runner,
    StageError,
    Training,
    seed_suffix,
    stage_parser,
    training,
)

# The budget of every method: Phase I and Phase II steps of DualMind; a single-phase
# baseline runs PHASE1 + PHASE2 steps. Shared optimiser settings (not tuned per method).
SCALES = {
    "cpu": dict(
        tasks=("ML45",),
        episodes=1000,
        full_return_episodes=100,
        preset="cpu",
        phase1_steps=1500,
        phase2_steps=1500,
        batch=256,
        lr=1e-3,
        warmup=100,
        eval_seeds=10,
        # training seeds of the ML45 runs in SEEDED (data order, dropout, init); seed 0 is the plain name
        train_seeds=(0, 1, 2),
        ckpt_every=150,
        log_every=20,
        # few-shot fine-tuning on the 5 held-out tasks (paper A.4: batch 64, lr 1e-4, constant;
        # 10,000 steps there, 1,000 here so that the 9 runs fit the CPU next to the rest)
        ood_tasks=("ML45-test",),
        ood_episodes=(10, 100, 1000),
        ood_steps=1000,
        ood_batch=64,
        ood_lr=1e-4,
        ood_seeds=(0, 1),  # training seeds (data order, dropout; Scratch's init too)
    ),
    "tiny": dict(
        tasks=("reach-v3", "push-v3"),
        episodes=3,
        full_return_episodes=1,
        preset="tiny",
        phase1_steps=4,
        phase2_steps=4,
        batch=8,
        lr=1e-3,
        warmup=0,
        eval_seeds=1,
        train_seeds=(0, 1),
        ckpt_every=4,
        log_every=2,
        ood_tasks=("door-lock-v3",),
        ood_episodes=(1, 2),
        ood_steps=2,
        ood_batch=8,
        ood_lr=1e-4,
        ood_seeds=(0,),
    ),
}


def experiment(scale: str = "cpu") -> Experiment:
    if scale not in SCALES:
        raise StageError(f"unknown scale {scale!r}; valid: {', '.join(SCALES)}")
    s = SCALES[scale]
    data = Dataset("ml45", tuple(s["tasks"]), s["episodes"], full_return_episodes=s["full_return_episodes"])
    shared = dict(
        data=("ml45",),
        batch_size=s["batch"],
        lr=s["lr"],
        preset=s["preset"],
        warmup_steps=s["warmup"],
        schedule="cosine",
        ckpt_every=s["ckpt_every"],
        log_every=s["log_every"],
        model_overrides=(("tokenization", "state_only"),) if s["preset"] != "cpu" else (),
        train_blocks=False,  # DualMind's Phase II freezes the causal blocks unless a run trains them
    )
    p1, p2 = s["phase1_steps"], s["phase2_steps"]
    trainings = [
        training("dualmind_p1", "dualmind", 1, steps=p1, **shared),
        training("dualmind", "dualmind", 2, steps=p2, init_from="dualmind_p1", **shared),
        training(
            "dualmind_blocks", "dualmind", 2, steps=p2, init_from="dualmind_p1", **dict(shared, train_blocks=True)
        ),
    ]
    trainings += [training(v, v, 2, steps=p1 + p2, **shared) for v in ("il_only", "smart_only", "jointly", "gato_ct")]
    trainings += seeded_runs(trainings, s["train_seeds"])
    evaluations = [
        Evaluation(f"{t.name}_eval", t.name, tuple(s["tasks"]), s["eval_seeds"], "ml45")
        for t in trainings
        if t.phase == 2
    ]
    ood_data, ood_trainings = ood_few_shot(s, shared, {t.name: t for t in trainings})
    # the held-out tasks zero-shot (the ML45 runs as they are), then after each few-shot run
    ood_eval = dict(tasks=tuple(s["ood_tasks"]), seeds=s["eval_seeds"], expert_data=ood_data[-1].name)
    evaluations += [Evaluation(f"ood0_{v}_eval", src, **ood_eval) for v, src in OOD_SOURCES.items()]
    evaluations += [Evaluation(f"{t.name}_eval", t.name, **ood_eval) for t in ood_trainings]
    trainings += ood_trainings
    return Experiment(
        name=f"metaworld_state ({scale})",
        datasets=(data, *ood_data),
        trainings=tuple(trainings),
        evaluations=tuple(evaluations),
        description=(
            f"ML45 state observations, {s['episodes']} expert episodes per task; preset {s['preset']}; "
            f"batch {s['batch']}, AdamW lr {s['lr']} (warmup {s['warmup']}, cosine); DualMind "
            f"{p1} Phase I + {p2} Phase II steps, single-phase baselines {p1 + p2} steps; "
            f"{s['eval_seeds']} seeds per task, full-horizon returns."
        ),
    )


# The ML45 runs trained again under other training seeds, reported as mean ± std over seeds:
# DualMind (its default, blocks trained in Phase II) with its own Phase I, and IL-only.
SEEDED = ("dualmind_blocks", "il_only")


def seeded_runs(trainings: list[Training], seeds: tuple[int, ...]) -> list[Training]:
    """The SEEDED runs, and the runs they start from, under each training seed but 0 (the
    runs as named): the same config with `seed` and `_s<seed>` names."""
    by_name = {t.name: t for t in trainings}
    chain: list[str] = []  # every SEEDED run after the runs it starts from
    for name in SEEDED:
        ancestry = []
        while name is not None:
            ancestry.insert(0, name)
            name = by_name[name].init_from
        chain += [n for n in ancestry if n not in chain]
    out = []
    for seed in seeds:
        if seed == 0:
            continue
        tag = seed_suffix(seed)
        for name in chain:
            t = by_name[name]
            init = t.init_from and t.init_from + tag
            out.append(t.replace(name=name + tag, seed=seed, init_from=init))
    return out


# The ML45 runs that the few-shot study fine-tunes: DualMind with the causal blocks trained
# in Phase II (the better of its two freeze sets on ML45, results/metaworld_state) and IL-only.
OOD_SOURCES = {"dualmind": "dualmind_blocks", "il_only": "il_only"}


def ood_few_shot(s: dict, shared: dict, runs: dict[str, Training]) -> tuple[list[Dataset], list[Training]]:
    """The held-out tasks at each few-shot size: a dataset of that many expert episodes per
    task (the same seeds, so the smaller sets are the larger ones' first episodes), then
    DualMind and IL-only fine-tuned from their ML45 runs and Scratch from random weights, all
    at one shared budget (paper A.4). A fine-tuned run trains what its ML45 run trained."""
    sizes = s["ood_episodes"]
    datasets = [
        Dataset(f"ood{n}", tuple(s["ood_tasks"]), n, full_return_episodes=min(n, s["full_return_episodes"]))
        for n in sizes
    ]
    budget = dict(
        shared,
        batch_size=s["ood_batch"],
        lr=s["ood_lr"],
        warmup_steps=0,
        schedule="constant",
        ckpt_every=max(1, s["ood_steps"] // 4),
    )
    trainings = []
    for seed in s["ood_seeds"]:
        tag = seed_suffix(seed)
        for n in sizes:
            common = dict(budget, data=(f"ood{n}",), steps=s["ood_steps"], seed=seed)
            trainings += [
                training(f"ood{n}_{v}{tag}", v, 2, init_from=src, **dict(common, train_blocks=runs[src].train_blocks))
                for v, src in OOD_SOURCES.items()
            ]
            trainings.append(training(f"ood{n}_scratch{tag}", "scratch", 2, **common))
    return datasets, trainings


def ship(runner: Runner, training: str, out: str, *, expert_returns: str | None = None, replace: bool = False) -> str:
    """A finished training run as the shipped checkpoint `out` (what `python -m eval.metaworld`
    evaluates by default): its parameters and record (dm_jax.agent.Agent.save), and beside them
    the full-horizon expert returns of its training data (or the file `expert_returns`), the
    expert score's reference. An existing `out` is refused unless `replace`: then the new
    checkpoint is written beside it and swapped in whole."""
    import json
    import os
    import shutil

    from dm_jax.agent import Agent
    from eval.metaworld import SHIPPED_EXPERT_RETURNS, expert_returns_from_data

    t = runner.exp.training(training)
    if not runner.done(f"phase{t.phase}", t):
        raise StageError(f"training {training!r} has not finished in {runner.workdir}")
    if os.path.exists(out) and not replace:
        raise StageError(f"{out} exists: remove it first (or pass --replace) to ship another checkpoint there")
    agent = Agent.load(runner.train_dir(training))
    agent.require_policy()
    if expert_returns:
        with open(expert_returns) as f:
            returns = json.load(f)
    else:
        returns = expert_returns_from_data(runner.data_dir(t.data[0]))
    tmp, old = out + ".tmp", out + ".old"
    for leftover in (tmp, old):
        if os.path.exists(leftover):
            shutil.rmtree(leftover)
    agent.save(tmp)
    with open(os.path.join(tmp, SHIPPED_EXPERT_RETURNS), "w") as f:
        json.dump(returns, f)
    if os.path.exists(out):
        os.replace(out, old)
    os.replace(tmp, out)
    if os.path.exists(old):
        shutil.rmtree(old)
    return out


def add_ship_arguments(ap) -> None:
    """--ship RUN, --ship-to and --replace: a finished run as the shipped checkpoint."""
    ap.add_argument(
        "--ship",
        default=None,
        metavar="RUN",
        help="instead of a stage: write finished training RUN as the shipped checkpoint (--ship-to)",
    )
    ap.add_argument("--ship-to", default=None, help="default: the checkpoint eval.metaworld evaluates by default")
    ap.add_argument("--replace", action="store_true", help="with --ship: replace the checkpoint already there")


def main(argv=None) -> int:
    ap = stage_parser(
        "python -m experiments.metaworld_state",
        __doc__,
        "python -m experiments.metaworld_state --stage all --workdir runs/mw",
        SCALES,
        "cpu",
        "cpu: the reproduction; tiny: CI",
    )
    add_ship_arguments(ap)
    args = ap.parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    try:
        runner = Runner(
            experiment(args.scale),
            args.workdir,
            results=args.results,
            only=tuple(args.only),
            progress=not args.no_progress,
        )
        if args.ship:
            from eval.metaworld import SHIPPED_CHECKPOINT

            print(f"shipped {ship(runner, args.ship, args.ship_to or SHIPPED_CHECKPOINT, replace=args.replace)}")
            return 0
        runner.run(args.stage)
    except (StageError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
