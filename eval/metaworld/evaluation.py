"""An evaluation as a function: `evaluate(Config(...)) -> rows`, every setting checked before
any episode runs (`prepare`), EvalError naming what cannot be evaluated."""

from __future__ import annotations

import dataclasses
import os

import jax.numpy as jnp
import numpy as np

from dm_jax.prompts.args import PromptOptions
from envs.domains import task_domains
from envs.metaworld.variations import VARIATION_SETS
from eval.errors import EvalError
from eval.metaworld.policies import expert_policy, model_policy, random_policy
from eval.metaworld.report import DEFAULT_WINDOW, expert_returns_from_data, rows_of
from eval.metaworld.runner import check_frames, check_lanes, run_tasks
from eval.policy import Policy

# The trained model shipped with the repository (experiments/metaworld_state.py, `--ship`):
# DualMind on ML45 with state observations, evaluated when no --checkpoint is given, with the
# full-horizon expert returns of its training data beside it as the expert score's reference.
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SHIPPED_CHECKPOINT = os.path.join(ROOT, "checkpoints", "metaworld_ml45_state")
SHIPPED_EXPERT_RETURNS = "expert_returns.json"


@dataclasses.dataclass(frozen=True)
class Config(PromptOptions):
    """One evaluation: what `python -m eval.metaworld` takes but where it writes. checkpoint:
    a Phase II (or single-phase) checkpoint, None for the reference policies alone; with the
    shipped checkpoint and no expert_data, its expert_returns.json scores. See the CLI's help
    for each field."""

    checkpoint: str | None = SHIPPED_CHECKPOINT
    tasks: tuple[str, ...] = ("ML45",)
    seeds: int = 10
    backend: str = "native"
    obs: str | None = None
    reference: tuple[str, ...] = ()
    window: int = DEFAULT_WINDOW
    expert_data: str | None = None
    sample: bool = False
    bf16: bool = False
    goal_hidden: bool = False
    tasks_per_batch: int | None = None
    any_renderer: bool = False
    render_procs: int = 0
    lanes: int = 1
    variations: str = "eval"


CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(Config))


@dataclasses.dataclass(frozen=True)
class Plan:
    """What `prepare` checked and built: the tasks, the policies and the expert returns."""

    names: list[str]
    policies: list[Policy]
    expert_data: dict | None


def prepare(config: Config) -> Plan:
    """The config's tasks, policies (the model loaded) and expert returns, every setting
    checked first; EvalError names what cannot be evaluated."""
    from envs.metaworld import registry
    from envs.metaworld import tasks as task_lib

    try:
        names = registry.resolve(config.tasks)
        for n in names:
            task_lib.make(n)
        if config.render_procs < 0:
            raise ValueError(f"--render-procs must be >= 0, got {config.render_procs}")
        check_lanes(config.lanes, config.backend)
        if config.variations not in VARIATION_SETS:
            raise ValueError(f"--variations must be one of {', '.join(VARIATION_SETS)}, got {config.variations!r}")
        if config.variations == "eval" and not 1 <= config.seeds <= 50:
            raise ValueError(f"--seeds must be in 1..50 (upstream pre-draws 50 variations), got {config.seeds}")
        if config.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {config.seeds}")
        expert_data = config.expert_data
        if config.checkpoint == SHIPPED_CHECKPOINT:
            if not os.path.isdir(SHIPPED_CHECKPOINT):
                raise ValueError(f"the shipped checkpoint {SHIPPED_CHECKPOINT} is missing: give --checkpoint PATH")
            shipped = os.path.join(SHIPPED_CHECKPOINT, SHIPPED_EXPERT_RETURNS)
            if expert_data is None and os.path.exists(shipped):
                expert_data = shipped
        policies = [_model_policy(config)] if config.checkpoint is not None else []
        policies += [expert_policy() if r == "expert" else random_policy() for r in config.reference]
        if not policies:
            raise ValueError("nothing to evaluate: --checkpoint none needs --reference")
        check_frames(config.backend, any(p.needs_frames for p in policies))
        return Plan(list(names), policies, expert_returns_from_data(expert_data) if expert_data else None)
    except EvalError:
        raise
    except ValueError as e:  # CheckpointError, PromptEncoderError, unknown tasks among them
        raise EvalError(str(e)) from e


def run(config: Config, plan: Plan) -> list[dict]:
    """The prepared evaluation's rows (evaluate_policies)."""
    return evaluate_policies(
        plan.names,
        plan.policies,
        range(config.seeds),
        backend=config.backend,
        window=config.window,
        expert_data=plan.expert_data,
        tasks_per_batch=config.tasks_per_batch,
        render_procs=config.render_procs,
        lanes=config.lanes,
        variations=config.variations,
    )


def evaluate(config: Config) -> list[dict]:
    """Rows (task, policy, sr, ret, expert_score, ...) of the evaluation `config` describes;
    EvalError for what cannot be evaluated, before any episode runs."""
    return run(config, prepare(config))


def evaluate_policies(
    tasks,
    policies: list[Policy],
    seeds,
    *,
    backend="native",
    window=DEFAULT_WINDOW,
    expert_data: dict | None = None,
    tasks_per_batch: int | None = None,
    log=print,
    render_procs: int = 0,
    lanes: int = 1,
    variations: str = "eval",
) -> list[dict]:
    """Rows (task, policy, sr, ret, expert_score, ...) for every task and policy on `seeds` of
    variation set `variations` (upstream's evaluation table or validation). Tasks run
    `tasks_per_batch` at a time (default: all at once). `expert_data`: per task the expert's
    full-horizon returns (expert_returns_from_data); a task without them gets a fresh expert
    run. `render_procs`, `lanes`: see run_tasks (lanes only for policies that need frames;
    the others run in one)."""
    tasks, seeds = list(tasks), list(seeds)
    k = tasks_per_batch or len(tasks)
    results: dict[str, dict] = {p.name: {} for p in policies}
    need_expert = "expert" not in results and not (expert_data and all(expert_data.get(t) for t in tasks))
    runs = list(policies) + ([expert_policy()] if need_expert else [])
    for p in runs:
        results.setdefault(p.name, {})
        for i in range(0, len(tasks), k):
            results[p.name].update(
                run_tasks(
                    tasks[i : i + k],
                    p,
                    seeds,
                    backend=backend,
                    render_procs=render_procs,
                    lanes=lanes if p.needs_frames else 1,
                    variations=variations,
                )
            )
        log(f"{p.name}: mean SR {np.mean([results[p.name][t]['success'].mean() for t in tasks]):.3f}")
    return rows_of(tasks, [p.name for p in policies], results, len(seeds), expert_data, window)


def check_frame_renderer(meta: dict, backend: str, where: str = "the checkpoint") -> None:
    """An image model sees frames from the renderer its training data was drawn with: refuse the
    other (OpenGL and MuJoCo Warp pixels differ). A checkpoint that recorded no renderer
    (state data, older runs) is not checked."""
    from envs.metaworld import BACKENDS, capabilities

    trained = meta.get("frame_renderers") or []
    mine = capabilities(backend).renderer
    if trained and mine not in trained:
        other = [b for b in BACKENDS if capabilities(b).renderer in trained]
        raise ValueError(
            f"{where} was trained on frames from {', '.join(trained)}; --backend {backend} renders "
            f"with {mine}: use --backend {' or '.join(other)} (or --any-renderer to evaluate anyway)"
        )


def _model_policy(config: Config) -> Policy:
    from dm_jax.agent import Agent

    agent = Agent.load(
        config.checkpoint,
        prompt_encoder=config.prompt_encoder,
        clip_weights=config.clip_weights,
        prompt_cache=config.prompt_cache,
        dtype=jnp.bfloat16 if config.bf16 else jnp.float32,
    )
    agent.require_policy()
    agent.require_domain("metaworld", task_domains())  # another domain's checkpoint, named with its evaluator
    cfg = agent.cfg
    want_images = cfg.uses_images if config.obs is None else config.obs == "image"
    if want_images != cfg.uses_images:
        raise ValueError(
            f"--obs {config.obs}: the checkpoint's model "
            f"{'has' if cfg.uses_images else 'has no'} image encoder "
            f"(tokenization {cfg.tokenization!r})"
        )
    if cfg.uses_images and not config.any_renderer:
        check_frame_renderer(agent.meta, config.backend, where=f"checkpoint {config.checkpoint}")
    return model_policy(agent, greedy=not config.sample, goal_hidden=config.goal_hidden)
