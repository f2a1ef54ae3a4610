"""Resumable experiment stages: collect -> phase1 -> phase2 -> eval -> report.

An experiment is plain data (configs as code, one module per experiment): the datasets to
collect, the training runs (each one `train.loop.run` call) and the evaluations. The runner
knows no domain: a dataset item collects itself (`collect(out, progress=, log=)`), an
evaluation item names its evaluator module (`evaluator()`: `evaluate(config) -> rows`, which
raises eval.errors.EvalError, and `write(config, rows, seconds, ...)`) and the evaluator's
`config(checkpoint, data_dir)`, and the experiment names its report module. Meta-World's
items are here (Dataset, Evaluation), the maze's in experiments/maze_items.py. The runner
takes one stage or all of them, in order, over a work directory:

    <workdir>/data/<dataset>/          collected episodes (resumable collections)
    <workdir>/train/<run>/             checkpoints, history.jsonl, TensorBoard scalars
    <workdir>/eval/<evaluation>.json   per-task rows (and .md)
    <workdir>/stages/<stage>.<item>.json   what finished: fingerprint, wall time, hardware

Every item of a stage that finished has a marker; running the stage again skips it, and a
marker whose fingerprint (the item's config) differs from the config asked for is refused,
naming the item, rather than silently mixing two configurations. An item killed part-way has
no marker: collections continue from their progress file and training runs from their last
checkpoint (`--resume` semantics), so the result equals an uninterrupted run's.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import platform
import time
from collections.abc import Callable

STAGES = ("collect", "phase1", "phase2", "eval", "report")


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Meta-World expert episodes of `tasks` (task or set names), `episodes` per task."""

    name: str
    tasks: tuple[str, ...]
    episodes: int
    obs: str = "state"
    batch: int = 64
    full_return_episodes: int = 100
    render_procs: int = 0  # obs "image": frames drawn by that many worker processes (0: in the collector)
    tasks_at_once: int = 1  # tasks collected side by side on threads

    # fields added after experiments had finished stages: out of the fingerprint at their defaults
    LATER = ("render_procs", "tasks_at_once")

    def collect(self, out: str, *, progress: bool, log) -> dict:
        """Collects (or continues collecting) the episodes into `out`; the marker's figures."""
        from envs.metaworld.collect import collect

        rows = collect(
            list(self.tasks),
            out,
            self.episodes,
            obs=self.obs,
            batch=self.batch,
            full_return_episodes=self.full_return_episodes,
            render_procs=self.render_procs,
            tasks_at_once=self.tasks_at_once,
            progress_bar=progress,
            log=log,
        )
        return dict(
            episodes=sum(r["episodes"] for r in rows),
            written=sum(r["written"] for r in rows),
            steps=sum(r["steps"] for r in rows),
            bytes=dir_bytes(out),
        )


# TrainConfig fields a Training leaves to the runner: where the run lives, reads and starts
# from (named in the Training by dataset and run names), and how this invocation runs it
RUNNER_SET = ("workdir", "data", "init_from", "resume", "progress", "deadline")


@dataclasses.dataclass(frozen=True)
class Training:
    """One `train.loop.run` on the experiment's datasets `data` (their names), started from
    the run `init_from` (its name): `config` holds the TrainConfig fields this run sets, as
    sorted (field, value) pairs (model_overrides as pairs too); every other field is
    TrainConfig's default. A field reads as an attribute (`t.steps`, `t.phase`: its value for
    this run); `training(...)` makes one, `t.replace(...)` another."""

    name: str
    data: tuple[str, ...]
    init_from: str | None = None
    config: tuple[tuple[str, object], ...] = ()

    def __getattr__(self, key: str):
        # only reached for names that are not attributes: the TrainConfig fields
        config = dict(object.__getattribute__(self, "config"))
        if key in config:
            return config[key]
        if key == "model_overrides":
            return ()  # TrainConfig's {}, as pairs
        if key in train_fields():
            return getattr(_resolved(object.__getattribute__(self, "config")), key)
        raise AttributeError(f"Training has no attribute {key!r}")

    def replace(self, **changes) -> Training:
        """This run with `changes`: its name, data or init_from, or TrainConfig fields."""
        own = {k: changes.pop(k) for k in ("name", "data", "init_from") if k in changes}
        config = {**dict(self.config), **changes}
        return training(
            own.get("name", self.name),
            config.pop("variant", self.variant),
            config.pop("phase", self.phase),
            data=own.get("data", self.data),
            init_from=own.get("init_from", self.init_from),
            **config,
        )

    def train_config(self, workdir: str, data: tuple[str, ...], init_from: str | None, **runner_set):
        """The run's TrainConfig, with the paths (and `runner_set`: resume, progress, deadline)
        the runner gives."""
        from train.loop import TrainConfig

        config = dict(self.config)
        if "model_overrides" in config:
            config["model_overrides"] = dict(config["model_overrides"])
        return TrainConfig(workdir=workdir, data=data, init_from=init_from, **config, **runner_set)


def training(name: str, variant: str, phase: int, *, data, init_from: str | None = None, **config) -> Training:
    """A Training: `phase` 1 is DualMind's Phase I; phase 2 is its Phase II (`init_from` a
    Phase I run) and every single-phase variant; `config` any other TrainConfig fields
    (model_overrides as (field, value) pairs). An unknown field is refused by name."""
    config.update(variant=variant, phase=phase)
    fields = train_fields()
    for key in config:
        if key in RUNNER_SET or key not in fields:
            allowed = ", ".join(f for f in fields if f not in RUNNER_SET)
            raise StageError(f"training {name!r}: {key!r} is not a TrainConfig field a run sets; those: {allowed}")
    if "model_overrides" in config:
        config["model_overrides"] = tuple(sorted(dict(config["model_overrides"]).items()))
    # a field at TrainConfig's default is not set: one run has one config
    defaults = train_defaults()
    config = {k: v for k, v in config.items() if k not in defaults or v != defaults[k]}
    return Training(name, tuple(data), init_from, tuple(sorted(config.items())))


def train_fields() -> tuple[str, ...]:
    from train.loop import TrainConfig

    return tuple(f.name for f in dataclasses.fields(TrainConfig))


@functools.cache
def train_defaults() -> dict:
    """TrainConfig's field defaults (model_overrides' as the pairs a Training holds)."""
    from train.loop import TrainConfig

    out = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    return dict(out, model_overrides=())


@functools.cache
def _resolved(config: tuple):
    """The TrainConfig of a Training's config alone (its defaults filled in, lr and batch_size
    by phase): what a field left unset reads as."""
    from train.loop import TrainConfig

    values = dict(config)
    values.pop("model_overrides", None)
    return TrainConfig(workdir="", data=(), **values)


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """`eval.metaworld` of a training run's final checkpoint (or its checkpoint at `step`) on
    `tasks` x `seeds` of variation set `variations` (upstream's evaluation table, or
    validation), scored against the expert returns of dataset `expert_data` (or of an
    expert_returns.json file, named by its path)."""

    name: str
    training: str
    tasks: tuple[str, ...]
    seeds: int
    expert_data: str
    bf16: bool = False  # the policy in bfloat16
    render_procs: int = 0
    lanes: int = 1
    variations: str = "eval"
    step: int | None = None  # a kept checkpoint's step (None: the final one)

    LATER = ("bf16", "render_procs", "lanes", "variations", "step")

    @property
    def datasets(self) -> tuple[str, ...]:
        """The experiment's datasets this evaluation reads."""
        return () if self.expert_data.endswith(".json") else (self.expert_data,)

    @staticmethod
    def evaluator():
        """The evaluator module: evaluate(config) -> rows, write(config, rows, seconds, ...)."""
        from eval import metaworld

        return metaworld

    def config(self, checkpoint: str, data_dir: Callable[[str], str]):
        if self.step is not None:
            checkpoint = os.path.join(checkpoint, "checkpoints", str(self.step))
        return self.evaluator().Config(
            checkpoint=checkpoint,
            tasks=tuple(self.tasks),
            seeds=self.seeds,
            expert_data=data_dir(self.expert_data) if self.datasets else self.expert_data,
            bf16=self.bf16,
            render_procs=self.render_procs,
            lanes=self.lanes,
            variations=self.variations,
        )


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    datasets: tuple[Dataset, ...]
    trainings: tuple[Training, ...]
    evaluations: tuple[Evaluation, ...]
    description: str = ""
    # the module whose write_report(runner, out) the report stage calls
    report: str = "experiments.report"

    def __post_init__(self):
        names = [d.name for d in self.datasets]
        runs = {t.name: t for t in self.trainings}
        for t in self.trainings:
            missing = [d for d in t.data if d not in names]
            if missing:
                raise ValueError(f"training {t.name!r} reads unknown dataset(s) {missing}")
            if t.init_from is not None and t.init_from not in runs:
                raise ValueError(f"training {t.name!r} starts from unknown run {t.init_from!r}")
        for e in self.evaluations:
            if e.training not in runs:
                raise ValueError(f"evaluation {e.name!r} names unknown training {e.training!r}")
            for d in (*getattr(e, "datasets", ()), *getattr(e, "data", ())):
                if d is not None and d not in names:
                    raise ValueError(f"evaluation {e.name!r} names unknown dataset {d!r}")

    def training(self, name: str) -> Training:
        return next(t for t in self.trainings if t.name == name)


def seed_suffix(seed: int) -> str:
    """A run trained under training seed k is named `<run>_s<k>`; seed 0 is the plain name."""
    return "" if seed == 0 else f"_s{seed}"


def seed_zero_name(t: Training) -> str:
    """The name of run `t` under training seed 0: what a report groups its seeds by."""
    return t.name.removesuffix(seed_suffix(t.seed)) if t.seed else t.name


class StageError(ValueError):
    pass


def stage_parser(prog: str, doc: str, example: str, scales, default_scale: str, scale_help: str, *, workdir=True):
    """An experiment CLI's parser: --workdir (required unless `workdir` is False), the stage
    options (add_stage_arguments) and --no-progress; the caller adds its own."""
    import argparse

    from cmdline.progress import add_progress_argument

    ap = argparse.ArgumentParser(
        prog=prog,
        description=doc.split("\n\n")[0],
        epilog=f"example: {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--workdir", required=workdir, help="data, runs, evaluations and stage markers go here")
    add_stage_arguments(ap, scales, default_scale, scale_help)
    add_progress_argument(ap)
    return ap


def run_stages(make_experiment, args, only=None) -> int:
    """An experiment CLI's stages (`args` from stage_parser; `make_experiment(scale)`, and
    `only(exp)` the items to limit them to, default --only): an error in one line, exit 2."""
    import sys

    from cmdline import enable_for_cli
    from dm_jax.checkpoint import CheckpointError

    enable_for_cli()  # the persistent compilation cache
    try:
        exp = make_experiment(args.scale)
        items = tuple(args.only) if only is None else only(exp)
        Runner(exp, args.workdir, results=args.results, only=items, progress=not args.no_progress).run(args.stage)
    except (StageError, CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def add_stage_arguments(ap, scales, default_scale: str, scale_help: str) -> None:
    """The options every experiment's CLI shares: --stage, --scale, --only, --results."""
    ap.add_argument("--stage", default="all", choices=("all",) + STAGES)
    ap.add_argument("--scale", default=default_scale, choices=sorted(scales), help=scale_help)
    ap.add_argument(
        "--only",
        nargs="+",
        default=(),
        metavar="ITEM",
        help="limit the stages to these datasets, trainings and evaluations",
    )
    ap.add_argument("--results", default=None, help="where the report stage writes (default <workdir>/results)")


class StageStopped(StageError):
    """A training stopped at the runner's deadline, its checkpoint written: rerunning the
    stage continues it."""


# The TrainConfig fields that a training's fingerprint holds whatever their value (those the
# first experiments' markers hold); any other field counts only where the run sets it off
# TrainConfig's default, so that a field added later leaves finished markers valid.
MARKED_TRAINING_FIELDS = (
    "variant",
    "phase",
    "steps",
    "batch_size",
    "lr",
    "preset",
    "seed",
    "train_blocks",
    "warmup_steps",
    "schedule",
    "clip_norm",
    "weight_decay",
    "model_overrides",
    "prompt_encoder",
    "ckpt_every",
    "log_every",
    "curriculum_stages",
)


def record(item) -> dict:
    """An item's config as its fingerprint hashes it: each field added later (its class's
    LATER) only where it is off its default."""
    if not isinstance(item, Training):
        config = dataclasses.asdict(item)
        defaults = {f.name: f.default for f in dataclasses.fields(item)}
        later = getattr(type(item), "LATER", ())
        return {k: v for k, v in config.items() if k not in later or v != defaults[k]}
    out = dict(name=item.name, data=item.data, init_from=item.init_from)
    out.update({k: getattr(item, k) for k in MARKED_TRAINING_FIELDS})
    defaults = _resolved(())
    out.update({k: v for k, v in item.config if k not in out and v != getattr(defaults, k)})
    return out


def describe(item) -> dict:
    """An item's whole config, as its marker and the report record it (a training: every
    TrainConfig field it sets or leaves at its default, but those the runner sets)."""
    if not isinstance(item, Training):
        return dataclasses.asdict(item)
    out = dict(name=item.name, data=item.data, init_from=item.init_from)
    return out | {f: getattr(item, f) for f in train_fields() if f not in RUNNER_SET}


def fingerprint(item) -> str:
    """A short hash of an item's config: a finished item is reused only for the same config."""
    text = json.dumps(record(item), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def hardware() -> str:
    """The machine a stage ran on, in words: CPU model and cores, and JAX's devices."""
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    return f"{cpu}, {os.cpu_count()} cores; JAX {jax.default_backend()}: {len(devices)} x {', '.join(kinds)}"


def dir_bytes(path: str) -> int:
    """The bytes of every file under `path`."""
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


class Runner:
    """Runs an experiment's stages over `workdir`; `only` limits every stage to the named
    items (datasets, trainings or evaluations), e.g. one training and its evaluation."""

    def __init__(
        self,
        exp: Experiment,
        workdir: str,
        *,
        results: str | None = None,
        only: tuple[str, ...] = (),
        log: Callable[[str], None] = print,
        progress: bool = True,
        deadline: float | None = None,
    ):
        """`deadline` (a time.time() value): trainings stop at their first logged step past it,
        with a checkpoint, and the stage raises StageStopped (no marker; a rerun continues)."""
        self.exp, self.workdir, self.results, self.log, self.progress = exp, workdir, results, log, progress
        self.deadline = deadline
        known = {d.name for d in exp.datasets} | {t.name for t in exp.trainings} | {e.name for e in exp.evaluations}
        unknown = [n for n in only if n not in known]
        if unknown:
            raise StageError(f"unknown item(s) {unknown} in experiment {exp.name!r}; known: {', '.join(sorted(known))}")
        self.only = set(only)

    # ------------------------------------------------------------------ paths
    def data_dir(self, name: str) -> str:
        return os.path.join(self.workdir, "data", name)

    def train_dir(self, name: str) -> str:
        return os.path.join(self.workdir, "train", name)

    def eval_path(self, name: str, ext: str = "json") -> str:
        return os.path.join(self.workdir, "eval", f"{name}.{ext}")

    def _marker(self, stage: str, item: str) -> str:
        return os.path.join(self.workdir, "stages", f"{stage}.{item}.json")

    # ------------------------------------------------------------------ stage bookkeeping
    def done(self, stage: str, item) -> bool:
        """Whether `item` of `stage` finished with this config; refuses a different config."""
        path = self._marker(stage, item.name)
        if not os.path.exists(path):
            return False
        with open(path) as f:
            mark = json.load(f)
        if mark["fingerprint"] != fingerprint(item):
            raise StageError(
                f"{stage} {item.name!r} in {self.workdir} finished with another config "
                f"(fingerprint {mark['fingerprint']}, asked {fingerprint(item)}): use a new --workdir "
                f"or delete {path} and the item's outputs"
            )
        return True

    def _finish(self, stage: str, item, seconds: float, **extra) -> None:
        """The item's stage marker; `seconds` plus the extra's `seconds_before` (the earlier
        parts of a training continued after a deadline)."""
        seconds += extra.pop("seconds_before", 0.0)
        os.makedirs(os.path.dirname(self._marker(stage, item.name)), exist_ok=True)
        mark = dict(
            stage=stage,
            item=item.name,
            fingerprint=fingerprint(item),
            seconds=round(seconds, 1),
            hardware=hardware(),
            finished=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            config=describe(item),
            **extra,
        )
        path = self._marker(stage, item.name)
        with open(path + ".tmp", "w") as f:
            json.dump(mark, f, indent=1, default=str)
        os.replace(path + ".tmp", path)
        self.log(f"[{stage}] {item.name}: finished in {seconds:.1f} s on {mark['hardware']}")

    def _selected(self, items) -> list:
        return [i for i in items if not self.only or i.name in self.only]

    def _each(self, stage: str, items, fn) -> None:
        for item in self._selected(items):
            if self.done(stage, item):
                self.log(f"[{stage}] {item.name}: already finished, skipped")
                continue
            self.log(f"[{stage}] {item.name}: running on {hardware()}")
            t0 = time.perf_counter()
            extra = fn(item) or {}
            self._finish(stage, item, time.perf_counter() - t0, **extra)

    # ------------------------------------------------------------------ stages
    def run(self, stage: str) -> None:
        if stage == "all":
            for s in STAGES:
                self.run(s)
            return
        if stage not in STAGES:
            raise StageError(f"unknown stage {stage!r}; valid: all, {', '.join(STAGES)}")
        t0 = time.perf_counter()
        getattr(self, f"stage_{stage}")()
        self.log(f"stage {stage}: {time.perf_counter() - t0:.1f} s wall on {hardware()}")

    def stage_collect(self) -> None:
        def one(d):
            return d.collect(self.data_dir(d.name), progress=self.progress, log=self.log)

        self._each("collect", self.exp.datasets, one)

    def _train(self, t: Training) -> dict:
        from train.loop import run

        init = None
        if t.init_from is not None:
            init = self.train_dir(t.init_from)
            if not self.done(f"phase{self.exp.training(t.init_from).phase}", self.exp.training(t.init_from)):
                raise StageError(f"training {t.name!r} starts from {t.init_from!r}, which has not finished")
        tcfg = t.train_config(
            self.train_dir(t.name),
            tuple(self.data_dir(d) for d in t.data),
            init,
            resume=True,
            progress=self.progress,
            deadline=self.deadline,
        )
        segments = os.path.join(tcfg.workdir, "segments.jsonl")  # the parts stopped at a deadline
        t0 = time.perf_counter()
        summary = run(tcfg)
        if summary["stopped_at_deadline"]:
            with open(segments, "a") as f:
                f.write(json.dumps(dict(to_step=summary["last_checkpoint"], seconds=time.perf_counter() - t0)) + "\n")
            raise StageStopped(
                f"training {t.name!r} stopped at the deadline at step {summary['last_checkpoint']} of "
                f"{summary['total_steps']} ({summary.get('steady_samples_per_s') or 0:.1f} samples/s), its "
                f"checkpoint written: rerun the stage to continue"
            )
        last = summary["history"][-1] if summary["history"] else {}
        before = [json.loads(line) for line in open(segments)] if os.path.exists(segments) else []
        earlier = sum(b["seconds"] for b in before)
        return dict(
            final={k: v for k, v in last.items()},
            seconds_before=earlier,  # _finish adds it: the stage's seconds are all its parts'
            segments=len(before) + 1,
            train_seconds=round(time.perf_counter() - t0 + earlier, 1),
            checkpoint_step=summary["last_checkpoint"],
            params=summary["param_counts"],
            steady_samples_per_s=summary.get("steady_samples_per_s"),
        )

    def stage_phase1(self) -> None:
        self._each("phase1", [t for t in self.exp.trainings if t.phase == 1], self._train)

    def stage_phase2(self) -> None:
        self._each("phase2", [t for t in self.exp.trainings if t.phase == 2], self._train)

    def stage_eval(self) -> None:
        from eval.errors import EvalError

        def one(e):
            t = self._evaluated_run(e)
            config = e.config(self.train_dir(t.name), self.data_dir)
            evaluator = e.evaluator()
            t0 = time.perf_counter()
            try:
                rows = evaluator.evaluate(config)
            except EvalError as err:
                raise StageError(f"evaluation {e.name!r} failed: {err}") from None
            seconds = time.perf_counter() - t0
            tmp = self.eval_path(e.name) + ".tmp"
            evaluator.write(config, rows, seconds, json_path=tmp, markdown_path=self.eval_path(e.name, "md"))
            os.replace(tmp, self.eval_path(e.name))
            return dict(eval_seconds=round(seconds, 1))

        self._each("eval", self.exp.evaluations, one)

    def _evaluated_run(self, e) -> Training:
        """Evaluation `e`'s training run, refused unless it finished; the eval folder made."""
        t = self.exp.training(e.training)
        if not self.done(f"phase{t.phase}", t):
            raise StageError(f"evaluation {e.name!r} needs training {t.name!r}, which has not finished")
        os.makedirs(os.path.dirname(self.eval_path(e.name)), exist_ok=True)
        return t

    def stage_report(self) -> None:
        import importlib

        out = self.results or os.path.join(self.workdir, "results")
        written = importlib.import_module(self.exp.report).write_report(self, out)
        self.log(f"[report] wrote {len(written)} files under {out}")
