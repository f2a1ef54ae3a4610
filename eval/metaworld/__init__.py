"""Meta-World evaluation (docs/design.md, Evaluation: Meta-World; paper Tables 7/8): per task
and seed one episode over the full 500-step horizon, all seeds of a task batched; greedy decoding.

    python -m eval.metaworld --seeds 10                  # the shipped ML45 state model on ML45
    python -m eval.metaworld --checkpoint runs/p2/ckpt --tasks ML45 --seeds 10
    python -m eval.metaworld --reference expert random --tasks MT10 --seeds 10 --obs state
    python -m eval.metaworld --checkpoint runs/p2/ckpt --tasks ML45 --seeds 10 --render-procs 8 --lanes 2

Seed k of a task is the k-th variation of metaworld.MT50(seed=0) (envs/metaworld/variations),
so episodes start from exactly the placements upstream evaluates. Every episode runs all 500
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
frames are not OpenGL's, so evaluate a model on the renderer its data was collected with.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cmdline import enable_for_cli
from cmdline.argtypes import int_at_least
from dm_jax.prompts.args import PromptOptions, add_prompt_args
from envs.metaworld import BACKENDS
from eval import plots
from eval.errors import EvalError
from eval.metaworld.runner import check_frames, check_lanes, run_task, run_tasks

DEFAULT_WINDOW = 100
# The trained model shipped with the repository (experiments/metaworld_state.py, `--ship`):
# DualMind on ML45 with state observations, evaluated when no --checkpoint is given, with the
# full-horizon expert returns of its training data beside it as the expert score's reference.
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SHIPPED_CHECKPOINT = os.path.join(ROOT, "checkpoints", "metaworld_ml45_state")
SHIPPED_EXPERT_RETURNS = "expert_returns.json"


def expert_return(returns, window: int = DEFAULT_WINDOW) -> float:
    """GATO's expert return: max over j of mean(R_j .. R_{j+W-1}) over the expert episodes in
    collection order (all of them when there are fewer than W)."""
    r = np.asarray(returns, np.float64)
    if r.size == 0:
        raise ValueError("no expert returns")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    w = min(window, r.size)
    csum = np.concatenate([[0.0], np.cumsum(r)])
    return float(((csum[w:] - csum[:-w]) / w).max())


def expert_score(agent_return: float, reference: float) -> float:
    return float(agent_return / reference) if reference > 0 else float("nan")


@dataclasses.dataclass(frozen=True)
class HostPolicy:
    """A batched policy driven from the host loop over envs of several tasks at once.

    init(task_of_env: list[str]) -> carry;
    act(carry, obs: dict(obs [N,39], proprio [N,44], steps [N]), frames [N,H,W,3] or None,
        rng) -> (actions float32 [N, 4], carry).
    Frames are uint8: a numpy array from the OpenGL renderers, a jax.Array on the device on
    the Warp route (rendered there; a model on the same device reads them where they are,
    `np.asarray(frames)` copies them to the host).
    """

    name: str
    init: Callable[[list], Any]
    act: Callable[[Any, dict, Any, jax.Array], tuple[np.ndarray, Any]]
    needs_frames: bool = False


def _task_slices(task_of_env):
    """[(task, slice)] of consecutive runs of the same task."""
    out, start = [], 0
    for i in range(1, len(task_of_env) + 1):
        if i == len(task_of_env) or task_of_env[i] != task_of_env[start]:
            out.append((task_of_env[start], slice(start, i)))
            start = i
    return out


def expert_policy() -> HostPolicy:
    """The scripted experts (each task's jnp expert on its own envs' observations)."""

    def init(task_of_env):
        from envs.metaworld import tasks
        from envs.metaworld.native import on_cpu

        # host observations of a few envs a task: on the CPU device, not a round trip to a GPU per task
        return [(sl, on_cpu(jax.jit(jax.vmap(tasks.make(name).expert)))) for name, sl in _task_slices(task_of_env)]

    def act(parts, obs, frames, rng):
        out = np.zeros((obs["obs"].shape[0], 4), np.float32)
        for sl, fn in parts:
            out[sl] = np.asarray(fn(obs["obs"][sl]))
        return np.clip(out, -1, 1), parts

    return HostPolicy("expert", init, act)


def random_policy() -> HostPolicy:
    def act(carry, obs, frames, rng):
        return np.asarray(jax.random.uniform(rng, (obs["obs"].shape[0], 4), minval=-1.0, maxval=1.0)), carry

    return HostPolicy("random", lambda task_of_env: None, act)


def model_policy(agent, *, greedy: bool = True, goal_hidden: bool = False) -> HostPolicy:
    """A `dm_jax.agent.Agent` acting on every env of every task in one batch, each env prompted
    by its task's description. `goal_hidden`: the model sees the goal coordinates as zeros
    (Meta-World's partially observable setting; the env and the reference policies still
    see them)."""
    from envs.metaworld.task import GOAL_SLICE

    agent.require_policy()
    agent.prompt_encoder("text")  # rebuilt and checked now: a missing or changed encoder fails before any env is built

    def init(task_of_env):
        from envs.metaworld.registry import DESCRIPTIONS

        return agent.init_context(len(task_of_env)), agent.prompt_for_texts([DESCRIPTIONS[t] for t in task_of_env])

    def act(carry, obs, frames, rng):
        ctx, prompt = carry
        state = obs["proprio"]
        if goal_hidden:
            state = np.array(state, copy=True)
            state[:, GOAL_SLICE] = 0.0
        inputs = dict(state=state, timestep=obs["steps"])
        if agent.uses_images:
            inputs["image"] = frames
        actions, ctx = agent.act(ctx, inputs, prompt, rng, domain="metaworld", greedy=greedy)
        return np.asarray(actions, np.float32), (ctx, prompt)

    return HostPolicy("model", init, act, needs_frames=agent.uses_images)


def expert_returns_from_data(path: str) -> dict[str, list[float]]:
    """Per task, the full-horizon returns of the collection's expert episodes in collection
    order (`full_returns` of the envs.metaworld.collect progress file), from a dataset folder
    or from a JSON file {task: [returns]} (a shipped checkpoint's `expert_returns.json`)."""
    from envs.metaworld.collect import PROGRESS_FILE, load_progress

    if os.path.isfile(path):
        try:
            with open(path) as f:
                table = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: unreadable expert returns ({e})") from e
        if not isinstance(table, dict) or not all(isinstance(v, list) for v in table.values()):
            raise ValueError(f"{path}: expected a JSON object of task -> list of full-horizon returns")
        return table
    if not os.path.exists(os.path.join(path, PROGRESS_FILE)):
        raise ValueError(f"{path}: no {PROGRESS_FILE} (made by python -m envs.metaworld.collect)")
    progress = load_progress(path)
    missing = [task for task, p in progress.items() if "full_returns" not in p]
    if missing:
        raise ValueError(
            f"{path}: its {PROGRESS_FILE} has no full-horizon expert returns (full_returns) for "
            f"{', '.join(missing)}, so its returns are not comparable with the evaluation's "
            f"500-step ones: recollect the dataset with python -m envs.metaworld.collect"
        )
    return {task: p["full_returns"] for task, p in progress.items()}


def evaluate_policies(
    tasks,
    policies: list[HostPolicy],
    seeds,
    *,
    backend="native",
    window=DEFAULT_WINDOW,
    expert_data: dict | None = None,
    tasks_per_batch: int | None = None,
    log=print,
    render_procs: int = 0,
    lanes: int = 1,
) -> list[dict]:
    """Rows (task, policy, sr, ret, expert_score, ...) for every task and policy. Tasks run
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
                )
            )
        log(f"{p.name}: mean SR {np.mean([results[p.name][t]['success'].mean() for t in tasks]):.3f}")
    rows = []
    for name in tasks:
        if expert_data and expert_data.get(name):
            ref = expert_return(expert_data[name], window)
        else:
            ref = expert_return(results["expert"][name]["ret"], window)
        for p in policies:
            r = results[p.name][name]
            rows.append(
                dict(
                    task=name,
                    policy=p.name,
                    sr=float(r["success"].mean()),
                    ret=float(r["ret"].mean()),
                    expert_score=expert_score(float(r["ret"].mean()), ref),
                    expert_return=ref,
                    episodes=len(seeds),
                    per_seed=dict(
                        success=r["success"].tolist(),
                        ret=r["ret"].tolist(),
                        length=r["length"].tolist(),
                        first_success=r["first_success"].tolist(),
                    ),
                )
            )
    return rows


def means(rows: list[dict]) -> dict[str, dict]:
    out = {}
    for pol in dict.fromkeys(r["policy"] for r in rows):
        rs = [r for r in rows if r["policy"] == pol]
        out[pol] = dict(
            sr=float(np.mean([r["sr"] for r in rs])),
            expert_score=float(np.nanmean([r["expert_score"] for r in rs])),
            tasks=len(rs),
        )
    return out


def markdown(rows: list[dict], title: str = "") -> str:
    """Tables 7/8 layout: one row per task, SR / full-horizon return / expert score per policy."""
    pols = list(dict.fromkeys(r["policy"] for r in rows))
    by = {(r["task"], r["policy"]): r for r in rows}
    head = ["task"] + [f"{p} {m}" for p in pols for m in ("SR", "return (500 steps)", "score")]
    lines = [f"### {title}", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in dict.fromkeys(r["task"] for r in rows):
        cells = [task]
        for p in pols:
            r = by[(task, p)]
            cells += [f"{r['sr']:.1f}", f"{r['ret']:.1f}", f"{r['expert_score']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    m = means(rows)
    cells = ["**mean**"]
    for p in pols:
        cells += [f"**{m[p]['sr']:.3f}**", "", f"**{m[p]['expert_score']:.2f}**"]
    lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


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


CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(Config))


@dataclasses.dataclass(frozen=True)
class Plan:
    """What `prepare` checked and built: the tasks, the policies and the expert returns."""

    names: list[str]
    policies: list[HostPolicy]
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
        if not 1 <= config.seeds <= 50:
            raise ValueError(f"--seeds must be in 1..50 (upstream pre-draws 50 variations), got {config.seeds}")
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
    )


def evaluate(config: Config) -> list[dict]:
    """Rows (task, policy, sr, ret, expert_score, ...) of the evaluation `config` describes;
    EvalError for what cannot be evaluated, before any episode runs."""
    return run(config, prepare(config))


def write(config: Config, rows: list[dict], seconds: float, *, json_path=None, markdown_path=None) -> str:
    """The evaluation's record (`json_path`: rows, means and the settings that made them) and
    table (`markdown_path`); returns the table."""
    from envs.metaworld import registry

    names = registry.resolve(config.tasks)
    title = (
        f"Meta-World: {len(names)} tasks x {config.seeds} seeds, full-horizon returns (500 steps), "
        f"{config.backend} backend, expert window W={config.window}"
    )
    text = markdown(rows, title)
    if markdown_path:
        with open(markdown_path, "w") as f:
            f.write(text)
    if json_path:
        record = dict(
            rows=rows,
            means=means(rows),
            seconds=seconds,
            window=config.window,
            backend=config.backend,
            checkpoint=config.checkpoint or "none",
            tasks=list(names),
            seeds=config.seeds,
            policy_dtype="bfloat16" if config.bf16 else "float32",
        )
        with open(json_path, "w") as f:
            json.dump(record, f, indent=1)
    return text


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
        "--seeds", type=int_at_least(1), default=None, help="seeds 0..N-1 per task (at most 50; default 10)"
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


def _model_policy(config: Config) -> HostPolicy:
    from dm_jax.agent import Agent

    agent = Agent.load(
        config.checkpoint,
        prompt_encoder=config.prompt_encoder,
        clip_weights=config.clip_weights,
        prompt_cache=config.prompt_cache,
        dtype=jnp.bfloat16 if config.bf16 else jnp.float32,
    )
    agent.require_policy()
    agent.require_domain("metaworld")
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


def _write_video(path: str, name: str, policy: HostPolicy, n: int, backend: str, render_procs: int = 0) -> None:
    from PIL import Image

    r = run_task(name, policy, range(n), backend=backend, video=True, render_procs=render_procs)
    frames = r["frames"]  # [T, n, H, W, 3]
    row = np.concatenate([frames[:, i] for i in range(frames.shape[1])], axis=2)
    images = [Image.fromarray(f) for f in row]
    images[0].save(path, save_all=True, append_images=images[1:], duration=50, loop=0)
