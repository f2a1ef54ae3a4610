"""Meta-World ML45 with state observations: DualMind against IL-only as the training budget grows.

    python -m experiments.metaworld_scaling --stage all --workdir runs/mw_scale
    python -m experiments.metaworld_scaling --stage all --workdir runs/mw_scale --only ml45 il_only_b300
    python -m experiments.metaworld_scaling --stage report --workdir runs/mw_scale --results results/metaworld_scaling
    python -m experiments.metaworld_scaling --stage all --workdir /tmp/mws --scale tiny   # the CI-sized run
    python -m experiments.metaworld_scaling --workdir runs/mw_scale --ship il_only_b10000 --replace  # -> the default

The paper's question: does DualMind's two-phase recipe beat plain imitation, and does the
answer change with compute? Each budget is a number of gradient steps at one batch size,
spent by every method in full: IL-only trains for all of them; DualMind (causal blocks trained
in Phase II, train.phase2's default) spends half as Phase I and half as Phase II. Every run has
its own learning-rate schedule (warmup over the first thirtieth, cosine to 0), so a budget's
run is what a researcher with that budget would train, not a checkpoint part-way through a
longer run. The data, model and optimiser are experiments/metaworld_state.py's, whose
3,000-step runs (three training seeds, evaluated there) the report shows beside this study's
own 3,000-step runs as the reference.

Each run's final checkpoint is scored twice: on the validation variations (`eval.metaworld
--variations validation`: the collection stream's episodes past every collected one, the set
on which anything would be chosen) and on the evaluation seeds (ML45 x 10, the reported SR).
Expert scores use the shipped checkpoint's expert returns (the same expert, episodes 0-99 of
the collection's stream), so the dataset is collected without the full-horizon episodes.
"""

from __future__ import annotations

import os
import sys

from dm_jax.checkpoint import CheckpointError
from experiments.metaworld_state import add_ship_arguments, ship
from experiments.runner import (
    Dataset,
    Evaluation,
    Experiment,
    Runner,
    StageError,
    run_stages,
    stage_parser,
    training,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED_EXPERT_RETURNS = os.path.join(ROOT, "checkpoints", "metaworld_ml45_state", "expert_returns.json")
METHODS = ("il_only", "dualmind")

SCALES = {
    "cpu": dict(
        tasks=("ML45",),
        episodes=1000,
        preset="cpu",
        budgets=(100, 300, 1000, 3000, 10000),  # gradient steps
        batch=256,
        lr=1e-3,
        warmup_share=30,  # warmup over the first 1/30 of the steps (metaworld_state's 100 of 3,000)
        eval_seeds=10,
        val_seeds=3,
        log_every=20,
        expert_returns=SHIPPED_EXPERT_RETURNS,
        # hyper-parameters by one procedure for both methods: each sweep trains every (lr, batch)
        # at one budget of samples (a budget's own), the best validation SR per method chosen;
        # the 300-step budget's first, then the 1,000-step budget's, where agents start to succeed
        sweeps=(
            dict(samples=300 * 256, settings=((3e-4, 256), (1e-3, 256), (3e-3, 256), (1e-3, 128))),
            dict(samples=1000 * 256, settings=((3e-4, 256), (1e-3, 256), (3e-3, 256))),
        ),
        # experiments/metaworld_state's runs of the same recipe at 3,000 steps, its committed
        # evaluations (3 training seeds each), shown beside this study's
        reference=dict(
            results=os.path.join(ROOT, "results", "metaworld_state"),
            steps=3000,
            runs=dict(
                il_only=("il_only", "il_only_s1", "il_only_s2"),
                dualmind=("dualmind_blocks", "dualmind_blocks_s1", "dualmind_blocks_s2"),
            ),
        ),
    ),
    "tiny": dict(
        tasks=("reach-v3", "push-v3"),
        episodes=3,
        preset="tiny",
        budgets=(4, 8),
        batch=8,
        lr=1e-3,
        warmup_share=30,
        eval_seeds=1,
        val_seeds=1,
        log_every=2,
        expert_returns=None,  # the dataset's own full-horizon returns
        sweeps=(
            dict(samples=4 * 8, settings=((1e-3, 8), (3e-3, 8))),
            dict(samples=8 * 8, settings=((1e-3, 8), (3e-3, 8))),
        ),
        reference=None,
    ),
}


def runs_of(method: str, tag: str) -> tuple[str, ...]:
    """The training runs of `method` under `tag` (a budget's "b<steps>", a sweep point's), the
    one that acts last."""
    return (f"il_only_{tag}",) if method == "il_only" else (f"dualmind_p1_{tag}", f"dualmind_{tag}")


def sweep_tag(lr: float, batch: int, samples: int | None = None) -> str:
    """A sweep point's tag; `samples` names the sweeps after the first."""
    return f"sweep_lr{lr:g}_bs{batch}" + ("" if samples is None else f"_s{samples}")


def sweep_points(s: dict) -> list[tuple[str, float, int, int]]:
    """(tag, lr, batch, steps) of every hyper-parameter setting each sweep compares, a sweep
    at one budget of samples (steps x batch); the setting the budgets use is that budget's own
    run."""
    out = []
    for n, sweep in enumerate(s["sweeps"]):
        for lr, batch in sweep["settings"]:
            steps = sweep["samples"] // batch
            same = (lr, batch) == (s["lr"], s["batch"]) and steps in s["budgets"]
            tag = f"b{steps}" if same else sweep_tag(lr, batch, sweep["samples"] if n else None)
            out.append((tag, lr, batch, steps))
    return out


def method_runs(s: dict, tag: str, steps: int, lr: float, batch: int, *, evaluate: bool):
    """Both methods' trainings at `steps` x `batch` and `lr` (IL-only all the steps, DualMind
    half Phase I and half Phase II), each scored on validation, and with `evaluate` on the
    evaluation seeds too."""
    expert = s["expert_returns"]
    shared = dict(
        data=("ml45",),
        batch_size=batch,
        lr=lr,
        preset=s["preset"],
        warmup_steps=steps // s["warmup_share"],
        schedule="cosine",
        log_every=s["log_every"],
        model_overrides=(("tokenization", "state_only"),) if s["preset"] != "cpu" else (),
        train_blocks=False,  # as metaworld_state's runs record it; DualMind's Phase II trains them
    )
    (il,), (p1, dm) = runs_of("il_only", tag), runs_of("dualmind", tag)
    half = steps // 2
    trainings = [
        training(il, "il_only", 2, steps=steps, ckpt_every=max(1, steps // 3), **shared),
        training(p1, "dualmind", 1, steps=half, ckpt_every=max(1, half // 2), **shared),
        training(
            dm, "dualmind", 2, steps=steps - half, ckpt_every=max(1, half // 2), init_from=p1,
            **dict(shared, train_blocks=True),
        ),
    ]  # fmt: skip
    scored = dict(tasks=tuple(s["tasks"]), expert_data=expert or "ml45")
    evaluations = []
    for run in (il, dm):
        evaluations.append(Evaluation(f"{run}_val", run, seeds=s["val_seeds"], variations="validation", **scored))
        if evaluate:
            evaluations.append(Evaluation(f"{run}_eval", run, seeds=s["eval_seeds"], **scored))
    return trainings, evaluations


def experiment(scale: str = "cpu") -> Experiment:
    if scale not in SCALES:
        raise StageError(f"unknown scale {scale!r}; valid: {', '.join(SCALES)}")
    s = SCALES[scale]
    data = Dataset("ml45", tuple(s["tasks"]), s["episodes"], full_return_episodes=0 if s["expert_returns"] else 1)
    trainings, evaluations = [], []
    for budget in s["budgets"]:
        t, e = method_runs(s, f"b{budget}", budget, s["lr"], s["batch"], evaluate=True)
        trainings += t
        evaluations += e
    for tag, lr, batch, steps in sweep_points(s):
        if not tag.startswith("b"):
            t, e = method_runs(s, tag, steps, lr, batch, evaluate=False)
            trainings += t
            evaluations += e
    return Experiment(
        name=f"metaworld_scaling ({scale})",  # settings_of reads the scale back
        datasets=(data,),
        trainings=tuple(trainings),
        evaluations=tuple(evaluations),
        description=(
            f"ML45 state observations, {s['episodes']} expert episodes per task; preset {s['preset']}; "
            f"batch {s['batch']}, AdamW lr {s['lr']} (warmup 1/{s['warmup_share']} of the steps, cosine); "
            f"budgets {', '.join(map(str, s['budgets']))} steps, IL-only all of them, DualMind half Phase I "
            f"and half Phase II; {s['val_seeds']} validation and {s['eval_seeds']} evaluation seeds per task; "
            "the sweeps: "
            + "; ".join(f"(lr, batch) in {list(w['settings'])} at {w['samples']:,} samples" for w in s["sweeps"])
            + ", each by validation SR."
        ),
        report="experiments.scaling_report",
    )


def settings_of(exp: Experiment) -> dict:
    """The SCALES entry `exp` was built from."""
    for name, settings in SCALES.items():
        if exp.name == f"metaworld_scaling ({name})":
            return settings
    raise StageError(f"{exp.name!r} is not a metaworld_scaling experiment")


def main(argv=None) -> int:
    ap = stage_parser(
        "python -m experiments.metaworld_scaling",
        __doc__,
        "python -m experiments.metaworld_scaling --stage all --workdir runs/mw_scale",
        SCALES,
        "cpu",
        "cpu: the study on 2 CPU cores; tiny: CI",
    )
    add_ship_arguments(ap)
    args = ap.parse_args(argv)
    if not args.ship:
        return run_stages(experiment, args)
    from eval.metaworld import SHIPPED_CHECKPOINT

    try:
        runner = Runner(experiment(args.scale), args.workdir, progress=False)
        returns = SCALES[args.scale]["expert_returns"]
        out = ship(runner, args.ship, args.ship_to or SHIPPED_CHECKPOINT, expert_returns=returns, replace=args.replace)
    except (StageError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"shipped {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
