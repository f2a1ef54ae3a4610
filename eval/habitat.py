"""ImageNav evaluation on the maze stand-in: SR and SPL by scene and difficulty (paper Table 6).

    python -m eval.habitat --checkpoint runs/p2 [--scenes Convoy Beach ...] [--episodes 100]
        [--seeds 3] [--sample] [--decoy-goals] [--reference expert random] [--json out.json] [--markdown out.md]
        [--video episodes.gif --video-episodes 2] [--clip-weights PATH] [--plot]

For each seed, scene and difficulty (easy 1.5-3 m, medium 3-5 m, hard 5-10 m geodesic),
`--episodes` episodes are drawn (a pure function of seed, scene, difficulty and index) and
run batched and jitted to STOP or 1000 steps. With `--sample`, each episode's actions are
drawn from its own key, derived from the same four numbers, so `--batch` changes nothing.
The table shows the mean +- std over seeds of each seed's SR and SPL. The expert
(shortest-path follower) and a uniformly random policy run on the same episodes as
reference rows; `--decoy-goals` adds the model prompted by another episode's goal image
(same scene and band) and scored at its own goal, which tells whether it reads its prompt.
Beside SR, SPL and the geodesic distance left, the table gives the share of episodes that
called STOP (the rest ran out of steps) and the actions taken. `--plot` draws the table as bars (SR and SPL by
scene and difficulty, a bar per policy), a PNG beside `--json`.

Goal images are encoded as the checkpoint records (its `prompt_encoder` metadata): by CLIP's
image tower when it was trained with --clip-weights (pass the same file again if it moved;
its SHA-256 must match), else by the model's own frozen image encoder (with a warning).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from cmdline import enable_for_cli, examples
from cmdline.argtypes import int_at_least
from dm_jax.agent import Agent
from dm_jax.checkpoint import read_meta
from dm_jax.prompts.args import PromptOptions, add_prompt_args
from envs.domains import task_domains
from envs.maze import DIFFICULTIES, NUM_ACTIONS, MazeConfig, MazeEnv, episode_metrics, expert_action
from envs.maze.splits import EVAL_SCENES
from eval import report
from eval.errors import EvalError
from eval.plots import plot_path_beside, plot_sr_spl
from eval.rollout import (
    expert_policy,
    model_policy,
    random_policy,
    record_episodes,
    run_episodes_pooled,
    write_gif,
)

EVAL_DIFFICULTIES = ("easy", "medium", "hard")
GROUP = ("policy", "scene", "difficulty")
# column -> episode_metrics key: "stopped" is the share of episodes that called STOP (the
# rest ran out of steps), "steps" the actions taken.
METRIC_SOURCES = dict(
    success="success", spl="spl", distance_to_goal="distance_to_goal", stopped="called_stop", steps="steps"
)
METRICS = tuple(METRIC_SOURCES)
# Default env slots: on 2 CPU cores 120 episodes of a sampled policy (mean 46 steps, longest
# 280) took 67.5 s in one lock-step batch, 73.6 s on 120 slots, 24.7 s on 32 and 19.0 s on 16.
CPU_SLOTS, ACCELERATOR_SLOTS = 32, 512
# Episodes reset at once by `evaluate` (their states, 224x224 frames included, held while they run).
EPISODES_PER_CHUNK = 2048


# The stream of an episode's key that its policy's random draws come from (its reset uses
# the key itself).
POLICY_STREAM = 0x7FFF_FFFF


def episode_keys(seed: int, scene: str, difficulty: int, n: int) -> jax.Array:
    """The reset keys of episodes 0..n-1 of (seed, scene, difficulty)."""
    base = jax.random.fold_in(
        jax.random.fold_in(jax.random.PRNGKey(10_000 + seed), zlib.crc32(scene.encode())), difficulty
    )
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


def policy_keys(keys: jax.Array) -> jax.Array:
    """Each episode's policy key, from its reset key: sampled actions are a function of
    (seed, scene, difficulty, episode index) alone, whatever --batch is."""
    return jax.vmap(lambda k: jax.random.fold_in(k, POLICY_STREAM))(keys)


def episode_records(
    env: MazeEnv,
    policies,
    *,
    episodes: int,
    seeds: int,
    difficulties=EVAL_DIFFICULTIES,
    batch: int = 512,
    first_seed: int = 0,
) -> list[dict]:
    """Per-episode records for every policy on the same episodes, of seeds first_seed ..
    first_seed + seeds - 1, run on `batch` env slots (eval.rollout.run_episodes_pooled: a
    slot takes the next episode when its own ends). Episode i's reset and its policy's random
    draws come from its own key, so the records do not depend on `batch`."""
    for name, value in (("episodes", episodes), ("seeds", seeds), ("batch", batch)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if not isinstance(first_seed, int) or first_seed < 0:
        raise ValueError(f"first_seed must be an integer >= 0, got {first_seed!r}")
    jobs = [
        (seed, s, d)
        for seed in range(first_seed, first_seed + seeds)
        for s in range(len(env.names))
        for d in (DIFFICULTIES.index(x) for x in difficulties)
    ]
    keys = jnp.concatenate([episode_keys(seed, env.names[s], d, episodes) for seed, s, d in jobs])
    scenes = jnp.repeat(jnp.asarray([s for _, s, _ in jobs], jnp.int32), episodes)
    diffs = jnp.repeat(jnp.asarray([d for _, _, d in jobs], jnp.int32), episodes)
    seeds_of = np.repeat([seed for seed, _, _ in jobs], episodes)
    reset = jax.jit(jax.vmap(env.reset))
    metrics = lambda st: episode_metrics(st, env.config.success_distance)  # noqa: E731
    # Episodes are reset a chunk at a time (a chunk's reset states are held while its slots
    # run through it), `batch` of them stepping at once.
    chunk = max(batch, EPISODES_PER_CHUNK)
    records = []
    for pol in policies:
        rollout = jax.jit(lambda st, key, pol=pol: run_episodes_pooled(env, pol, st, key, batch, metrics))
        for lo in range(0, len(keys), chunk):
            sl = slice(lo, lo + chunk)
            states = reset(keys[sl], scenes[sl], diffs[sl])
            m = jax.device_get(rollout(states, policy_keys(keys[sl])))
            for i in range(len(m["success"])):
                j = lo + i
                records.append(
                    dict(
                        policy=pol.name,
                        scene=env.names[int(scenes[j])],
                        difficulty=DIFFICULTIES[int(diffs[j])],
                        seed=int(seeds_of[j]),
                        **{k: float(m[src][i]) for k, src in METRIC_SOURCES.items()},
                    )
                )
    return records


def env_config_for(agent: Agent | None) -> MazeConfig:
    """The env a checkpoint acts in: the state vector its training data carried (the
    pointgoal control's goal vector, or none; the checkpoint's `state_sensors`)."""
    return env_config_of(agent.meta if agent is not None else {}, agent.where if agent is not None else "")


def env_config_of(meta: dict, where: str) -> MazeConfig:
    """env_config_for of a checkpoint's record `meta` (at `where`)."""
    sensors = set(meta.get("state_sensors") or ())
    unknown = sensors - {"pointgoal"}
    if unknown:
        raise ValueError(f"{where}: trained on state sensors the maze does not have: {', '.join(sorted(unknown))}")
    return MazeConfig(pointgoal="pointgoal" in sensors)


@dataclasses.dataclass(frozen=True)
class Config(PromptOptions):
    """One evaluation: what `python -m eval.habitat` takes but where it writes. checkpoint: a
    Phase II workdir or step folder, None for the reference policies alone; batch: the env
    slots (None: CPU_SLOTS on a CPU, ACCELERATOR_SLOTS on an accelerator). See the CLI's help
    for each field."""

    checkpoint: str | None = None
    scenes: tuple[str, ...] = tuple(EVAL_SCENES)
    difficulties: tuple[str, ...] = EVAL_DIFFICULTIES
    episodes: int = 100
    seeds: int = 3
    first_seed: int = 0
    sample: bool = False
    decoy_goals: bool = False
    reference: tuple[str, ...] = ("expert", "random")
    batch: int | None = None


CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(Config))


@dataclasses.dataclass(frozen=True)
class Plan:
    """What `prepare` built: the env (as the checkpoint's data sensed it) and the policies."""

    env: MazeEnv
    policies: list


def prepare(config: Config) -> Plan:
    """The config's env and policies (the model loaded); EvalError names what cannot be
    evaluated."""
    try:
        policies, agent = [], None
        if config.checkpoint:
            agent = Agent.load(
                config.checkpoint,
                prompt_encoder=config.prompt_encoder,
                clip_weights=config.clip_weights,
                prompt_cache=config.prompt_cache,
            )
            agent.require_policy()  # a Phase I checkpoint, named with the command that makes a policy of it
            agent.require_domain("maze", task_domains())  # another domain's checkpoint, named with its evaluator
        env = MazeEnv.from_names(list(config.scenes), env_config_for(agent))
        if agent is not None:
            policies.append(model_policy(agent, env, domain="maze", greedy=not config.sample))
            if config.decoy_goals:
                policies.append(model_policy(agent, env, domain="maze", greedy=not config.sample, decoy_goals=True))
    except ValueError as e:  # CheckpointError and PromptEncoderError included: one line naming the cause
        raise EvalError(str(e)) from e
    if "expert" in config.reference:
        policies.append(expert_policy(env, expert_action))
    if "random" in config.reference:
        policies.append(random_policy(NUM_ACTIONS))
    if not policies:
        raise EvalError("nothing to evaluate: give --checkpoint and/or --reference")
    return Plan(env, policies)


def run(config: Config, plan: Plan) -> list[dict]:
    """The prepared evaluation's rows: SR, SPL and the rest, mean and std over seeds, per
    policy, scene and difficulty, with each policy's overall row."""
    records = episode_records(
        plan.env,
        plan.policies,
        episodes=config.episodes,
        seeds=config.seeds,
        difficulties=config.difficulties,
        batch=config.batch or (CPU_SLOTS if jax.default_backend() == "cpu" else ACCELERATOR_SLOTS),
        first_seed=config.first_seed,
    )
    return report.aggregate(records, GROUP, METRICS)


def evaluate(config: Config) -> list[dict]:
    """Rows of the evaluation `config` describes (`run`); EvalError for what cannot be
    evaluated, before any episode runs."""
    return run(config, prepare(config))


def sensors_label(pointgoal: bool) -> str:
    """What the policy is told of its goal, for a table's title."""
    return "goal image + pointgoal sensor (distance, bearing)" if pointgoal else "goal image alone"


def write(config: Config, rows: list[dict], seconds: float, *, json_path=None, markdown_path=None) -> str:
    """The evaluation's record (`json_path`: rows and the settings that made them, the
    checkpoint's step and state sensors) and table (`markdown_path`); returns the table."""
    seed_range = (
        f"seeds {config.first_seed}..{config.first_seed + config.seeds - 1}"
        if config.first_seed
        else f"{config.seeds} seeds"
    )
    meta = read_meta(config.checkpoint)[0] if config.checkpoint else {}
    pointgoal = env_config_of(meta, config.checkpoint or "").pointgoal
    title = (
        f"ImageNav (maze), {sensors_label(pointgoal)}: {config.episodes} episodes x {seed_range} per scene and "
        "difficulty"
    )
    report.write(
        rows,
        json_path=json_path,
        markdown_path=markdown_path,
        group_keys=GROUP,
        metrics=METRICS,
        extra={
            "seconds": seconds,
            "checkpoint": config.checkpoint,
            "greedy": not config.sample,
            "step": meta.get("step") if config.checkpoint else None,
            # what the env ran with
            "state_sensors": ["pointgoal"] if pointgoal else [],
        },
        title=title,
    )
    return report.markdown(rows, GROUP, METRICS, title)


def write_video(env: MazeEnv, policy, path: str, n: int, difficulty: str) -> None:
    """The first `n` episodes of seed 0 (scenes in turn) at `difficulty`, as one GIF: the
    same episodes, actions included, as the evaluation's."""
    scenes = jnp.arange(n, dtype=jnp.int32) % len(env.names)
    d = DIFFICULTIES.index(difficulty)
    keys = jnp.stack([episode_keys(0, env.names[int(s)], d, n)[i] for i, s in enumerate(scenes)])
    states = jax.jit(jax.vmap(env.reset))(keys, scenes, jnp.full((n,), d, jnp.int32))
    goals = np.asarray(jax.jit(jax.vmap(env.goal_image))(states))
    frames, lengths = record_episodes(env, policy, states, policy_keys(keys))
    write_gif(path, frames, goals, lengths)
    print(f"video of {n} {policy.name} episodes ({int(lengths.max())} steps) -> {path}")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m eval.habitat",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples(
            "python -m eval.habitat --episodes 20 --seeds 1",
            "python -m eval.habitat --checkpoint runs/demo/phase2 --json eval.json --plot",
        ),
    )
    ap.add_argument("--checkpoint", default=None, help="Phase II workdir or step folder (omit: references only)")
    ap.add_argument("--scenes", nargs="+", default=None, help="default: the evaluation scenes")
    ap.add_argument("--difficulties", nargs="+", default=None, choices=EVAL_DIFFICULTIES, help="default: all three")
    ap.add_argument(
        "--episodes",
        type=int_at_least(1),
        default=None,
        help=f"per scene, difficulty and seed (default {Config.episodes})",
    )
    ap.add_argument("--seeds", type=int_at_least(1), default=None, help=f"default {Config.seeds}")
    ap.add_argument(
        "--first-seed",
        type=int_at_least(0),
        default=None,
        help="evaluate seeds FIRST_SEED.. (default 0, the reported protocol's; development runs take others, "
        "e.g. 1000, so that choices are not made on the evaluation episodes)",
    )
    ap.add_argument(
        "--sample", action="store_true", default=None, help="sample from the 4-way softmax (default: greedy)"
    )
    ap.add_argument(
        "--decoy-goals",
        action="store_true",
        default=None,
        help="also run the model prompted by another episode's goal image (same scene and band), scored at "
        "its own goal: whether the policy uses its prompt",
    )
    ap.add_argument("--reference", nargs="*", default=None, choices=["expert", "random"], help="default: expert random")
    ap.add_argument(
        "--batch",
        type=int_at_least(1),
        default=None,
        help="env slots stepping at once, each taking the next episode when its own ends (default: "
        f"{CPU_SLOTS} on a CPU, where a step's cost follows the slots, {ACCELERATOR_SLOTS} on an accelerator)",
    )
    ap.add_argument("--video", default=None, help="write a GIF of the first policy's first episodes here")
    ap.add_argument("--video-episodes", type=int_at_least(1), default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--plot", action="store_true", help="also write SR and SPL as bars, a PNG beside --json")
    add_prompt_args(ap)
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    try:
        plot_path = plot_path_beside(args.json) if args.plot else None
        config = config_from_args(args)
        plan = prepare(config)
    except ValueError as e:  # EvalError, and plot_path_beside's
        sys.exit(f"error: {e}")
    t0 = time.perf_counter()
    rows = run(config, plan)
    dt = time.perf_counter() - t0
    if args.video:
        write_video(plan.env, plan.policies[0], args.video, args.video_episodes, config.difficulties[0])
    print(write(config, rows, dt, json_path=args.json, markdown_path=args.markdown))
    print(f"{sum(r['episodes'] for r in rows if r['scene'] == 'overall')} episodes in {dt:.1f} s")
    if plot_path:
        plot_sr_spl(
            rows,
            plot_path,
            title=f"ImageNav (maze), {sensors_label(plan.env.config.pointgoal)}: {config.episodes} episodes x "
            f"{config.seeds} seeds a bar "
            f"(the bar: mean over seeds, its error bar: std over seeds)",
        )
        print(f"plot -> {plot_path}")
    return rows


def config_from_args(args) -> Config:
    """The Config of parsed flags: each flag given sets its field, the others keep Config's defaults."""
    values = {k: v for k, v in vars(args).items() if k in CONFIG_FIELDS and v is not None}
    for k in ("scenes", "difficulties", "reference"):
        if k in values:
            values[k] = tuple(values[k])
    return Config(**values)


if __name__ == "__main__":
    main()
