"""Resumable experiment stages: collect -> phase1 -> phase2 -> eval -> report.

An experiment is plain data (configs as code, one module per experiment): the datasets to
collect, the training runs (each one `train.loop.run` call) and the evaluations. The runner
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
import hashlib
import json
import os
import platform
import time
from collections.abc import Callable

STAGES = ("collect", "phase1", "phase2", "eval", "report")


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Expert episodes of `tasks` (task or set names), `episodes` per task."""

    name: str
    tasks: tuple[str, ...]
    episodes: int
    obs: str = "state"
    batch: int = 64
    full_return_episodes: int = 100
    render_procs: int = 0  # obs "image": frames drawn by that many worker processes (0: in the collector)
    tasks_at_once: int = 1  # tasks collected side by side on threads


@dataclasses.dataclass(frozen=True)
class Training:
    """One `train.loop.run`: `phase` 1 is DualMind's Phase I; phase 2 is its Phase II
    (`init_from` a Phase I run) and every single-phase variant."""

    name: str
    variant: str
    phase: int
    data: tuple[str, ...]
    steps: int
    batch_size: int
    lr: float
    preset: str
    seed: int = 0
    init_from: str | None = None
    train_blocks: bool = False  # DualMind Phase II: True trains the causal blocks too (train.phase2's default)
    warmup_steps: int = 0
    schedule: str = "constant"
    clip_norm: float | None = None
    weight_decay: float = 0.1
    model_overrides: tuple[tuple[str, object], ...] = ()
    prompt_encoder: str = "minilm"
    ckpt_every: int = 500
    log_every: int = 50
    curriculum_stages: int | None = None
    bf16: bool = False  # bfloat16 compute (parameters and optimiser state stay float32)
    num_workers: int = 0  # Grain loader worker processes (0: the pipeline in this process)
    loader: str = "host"  # train.loop.TrainConfig.loader: host (Grain) or device (the dataset on the accelerator)


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """`eval.metaworld` of a training run's final checkpoint on `tasks` x `seeds`."""

    name: str
    training: str
    tasks: tuple[str, ...]
    seeds: int
    expert_data: str
    bf16: bool = False  # the policy in bfloat16
    render_procs: int = 0
    lanes: int = 1


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    datasets: tuple[Dataset, ...]
    trainings: tuple[Training, ...]
    evaluations: tuple[Evaluation, ...]
    description: str = ""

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
            if getattr(e, "expert_data", None) is not None and e.expert_data not in names:
                raise ValueError(f"evaluation {e.name!r} names unknown dataset {e.expert_data!r}")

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


# Fields added to the items after experiments had finished stages: left out of the fingerprint
# while at their defaults, so the markers of those stages stay valid.
LATER_FIELDS = {
    Dataset: ("render_procs", "tasks_at_once"),
    Training: ("bf16", "num_workers", "loader"),
    Evaluation: ("bf16", "render_procs", "lanes"),
}


def fingerprint(item) -> str:
    """A short hash of an item's config: a finished item is reused only for the same config."""
    config = dataclasses.asdict(item)
    defaults = {f.name: f.default for f in dataclasses.fields(item)}
    for name in LATER_FIELDS.get(type(item), ()):
        if config[name] == defaults[name]:
            del config[name]
    text = json.dumps(config, sort_keys=True, default=str)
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
        os.makedirs(os.path.dirname(self._marker(stage, item.name)), exist_ok=True)
        mark = dict(
            stage=stage,
            item=item.name,
            fingerprint=fingerprint(item),
            seconds=round(seconds, 1),
            hardware=hardware(),
            finished=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            config=dataclasses.asdict(item),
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
        from envs.metaworld.collect import collect

        def one(d: Dataset):
            rows = collect(
                list(d.tasks),
                self.data_dir(d.name),
                d.episodes,
                obs=d.obs,
                batch=d.batch,
                full_return_episodes=d.full_return_episodes,
                render_procs=d.render_procs,
                tasks_at_once=d.tasks_at_once,
                progress_bar=self.progress,
                log=self.log,
            )
            return dict(
                episodes=sum(r["episodes"] for r in rows),
                written=sum(r["written"] for r in rows),
                steps=sum(r["steps"] for r in rows),
                bytes=dir_bytes(self.data_dir(d.name)),
            )

        self._each("collect", self.exp.datasets, one)

    def _train(self, t: Training) -> dict:
        from train.loop import TrainConfig, run

        init = None
        if t.init_from is not None:
            init = self.train_dir(t.init_from)
            if not self.done(f"phase{self.exp.training(t.init_from).phase}", self.exp.training(t.init_from)):
                raise StageError(f"training {t.name!r} starts from {t.init_from!r}, which has not finished")
        tcfg = TrainConfig(
            workdir=self.train_dir(t.name),
            data=tuple(self.data_dir(d) for d in t.data),
            phase=t.phase,
            variant=t.variant,
            preset=t.preset,
            model_overrides=dict(t.model_overrides),
            steps=t.steps,
            batch_size=t.batch_size,
            lr=t.lr,
            weight_decay=t.weight_decay,
            warmup_steps=t.warmup_steps,
            schedule=t.schedule,
            clip_norm=t.clip_norm,
            seed=t.seed,
            ckpt_every=t.ckpt_every,
            log_every=t.log_every,
            init_from=init,
            train_blocks=t.train_blocks,
            prompt_encoder=t.prompt_encoder,
            bf16=t.bf16,
            num_workers=t.num_workers,
            loader=t.loader,
            resume=True,
            progress=self.progress,
            deadline=self.deadline,
        )
        t0 = time.perf_counter()
        summary = run(tcfg)
        if summary["stopped_at_deadline"]:
            raise StageStopped(
                f"training {t.name!r} stopped at the deadline at step {summary['last_checkpoint']} of "
                f"{summary['total_steps']} ({summary.get('steady_samples_per_s') or 0:.1f} samples/s), its "
                f"checkpoint written: rerun the stage to continue"
            )
        last = summary["history"][-1] if summary["history"] else {}
        return dict(
            final={k: v for k, v in last.items()},
            train_seconds=round(time.perf_counter() - t0, 1),
            checkpoint_step=summary["last_checkpoint"],
            params=summary["param_counts"],
            steady_samples_per_s=summary.get("steady_samples_per_s"),
        )

    def stage_phase1(self) -> None:
        self._each("phase1", [t for t in self.exp.trainings if t.phase == 1], self._train)

    def stage_phase2(self) -> None:
        self._each("phase2", [t for t in self.exp.trainings if t.phase == 2], self._train)

    def stage_eval(self) -> None:
        from eval import metaworld as mw_eval

        def one(e: Evaluation):
            t = self._evaluated_run(e)
            argv = [
                "--checkpoint",
                self.train_dir(t.name),
                "--tasks",
                *e.tasks,
                "--seeds",
                str(e.seeds),
                "--expert-data",
                self.data_dir(e.expert_data),
                "--json",
                self.eval_path(e.name) + ".tmp",
                "--markdown",
                self.eval_path(e.name, "md"),
                "--render-procs",
                str(e.render_procs),
                "--lanes",
                str(e.lanes),
            ] + (["--bf16"] if e.bf16 else [])
            rc = mw_eval.main(argv)
            if rc:
                raise StageError(f"evaluation {e.name!r} failed (eval.metaworld exit code {rc})")
            return self._publish_eval(e.name)

        self._each("eval", self.exp.evaluations, one)

    def _evaluated_run(self, e) -> Training:
        """Evaluation `e`'s training run, refused unless it finished; the eval folder made."""
        t = self.exp.training(e.training)
        if not self.done(f"phase{t.phase}", t):
            raise StageError(f"evaluation {e.name!r} needs training {t.name!r}, which has not finished")
        os.makedirs(os.path.dirname(self.eval_path(e.name)), exist_ok=True)
        return t

    def _publish_eval(self, name: str) -> dict:
        """An evaluator's finished `<name>.json.tmp` in place (never a half-written file as
        the result); its wall time, for the stage marker."""
        os.replace(self.eval_path(name) + ".tmp", self.eval_path(name))
        with open(self.eval_path(name)) as f:
            return dict(eval_seconds=round(json.load(f)["seconds"], 1))

    # the module whose write_report(runner, out) the report stage calls
    report_module = "experiments.report"

    def stage_report(self) -> None:
        import importlib

        out = self.results or os.path.join(self.workdir, "results")
        written = importlib.import_module(self.report_module).write_report(self, out)
        self.log(f"[report] wrote {len(written)} files under {out}")
