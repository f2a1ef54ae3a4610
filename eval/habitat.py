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
import sys
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from cmdline import enable_for_cli, examples
from cmdline.argtypes import int_at_least
from dm_jax.agent import Agent
from dm_jax.prompts.args import add_prompt_args
from envs.maze import DIFFICULTIES, NUM_ACTIONS, MazeConfig, MazeEnv, episode_metrics, expert_action
from envs.maze.splits import EVAL_SCENES
from eval import report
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


def evaluate(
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
    sensors = set(agent.meta.get("state_sensors") or ()) if agent is not None else set()
    unknown = sensors - {"pointgoal"}
    if unknown:
        raise ValueError(
            f"{agent.where}: trained on state sensors the maze does not have: {', '.join(sorted(unknown))}"
        )
    return MazeConfig(pointgoal="pointgoal" in sensors)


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


def main(argv=None):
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
    ap.add_argument("--scenes", nargs="+", default=list(EVAL_SCENES))
    ap.add_argument("--difficulties", nargs="+", default=list(EVAL_DIFFICULTIES), choices=EVAL_DIFFICULTIES)
    ap.add_argument("--episodes", type=int_at_least(1), default=100, help="per scene, difficulty and seed")
    ap.add_argument("--seeds", type=int_at_least(1), default=3)
    ap.add_argument(
        "--first-seed",
        type=int_at_least(0),
        default=0,
        help="evaluate seeds FIRST_SEED.. (default 0, the reported protocol's; development runs take others, "
        "e.g. 1000, so that choices are not made on the evaluation episodes)",
    )
    ap.add_argument("--sample", action="store_true", help="sample from the 4-way softmax (default: greedy)")
    ap.add_argument(
        "--decoy-goals",
        action="store_true",
        help="also run the model prompted by another episode's goal image (same scene and band), scored at "
        "its own goal: whether the policy uses its prompt",
    )
    ap.add_argument("--reference", nargs="*", default=["expert", "random"], choices=["expert", "random"])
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
    args = ap.parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)

    try:
        plot_path = plot_path_beside(args.json) if args.plot else None
        policies = []
        agent = None
        if args.checkpoint:
            agent = Agent.load(
                args.checkpoint,
                prompt_encoder=args.prompt_encoder,
                clip_weights=args.clip_weights,
                prompt_cache=args.prompt_cache,
            )
            agent.require_policy()  # a Phase I checkpoint, named with the command that makes a policy of it
            agent.require_domain("maze")  # another domain's checkpoint, named with its evaluator
        env = MazeEnv.from_names(args.scenes, env_config_for(agent))
        if agent is not None:
            policies.append(model_policy(agent, env, domain="maze", greedy=not args.sample))
            if args.decoy_goals:
                policies.append(model_policy(agent, env, domain="maze", greedy=not args.sample, decoy_goals=True))
    except ValueError as e:  # CheckpointError and PromptEncoderError included: one line naming the cause
        sys.exit(f"error: {e}")
    if "expert" in args.reference:
        policies.append(expert_policy(env, expert_action))
    if "random" in args.reference:
        policies.append(random_policy(NUM_ACTIONS))
    if not policies:
        sys.exit("error: nothing to evaluate: give --checkpoint and/or --reference")

    t0 = time.perf_counter()
    records = evaluate(
        env,
        policies,
        episodes=args.episodes,
        seeds=args.seeds,
        difficulties=args.difficulties,
        batch=args.batch or (CPU_SLOTS if jax.default_backend() == "cpu" else ACCELERATOR_SLOTS),
        first_seed=args.first_seed,
    )
    dt = time.perf_counter() - t0
    if args.video:
        write_video(env, policies[0], args.video, args.video_episodes, args.difficulties[0])
    rows = report.aggregate(records, GROUP, METRICS)
    seed_range = (
        f"seeds {args.first_seed}..{args.first_seed + args.seeds - 1}" if args.first_seed else f"{args.seeds} seeds"
    )
    title = f"ImageNav (maze): {args.episodes} episodes x {seed_range} per scene and difficulty"
    print(report.markdown(rows, GROUP, METRICS, title))
    print(f"{len(records)} episodes in {dt:.1f} s")
    report.write(
        rows,
        json_path=args.json,
        markdown_path=args.markdown,
        group_keys=GROUP,
        metrics=METRICS,
        extra={
            "seconds": dt,
            "checkpoint": args.checkpoint,
            "greedy": not args.sample,
            "step": agent.meta.get("step") if agent else None,
            "state_sensors": ["pointgoal"] if env.config.pointgoal else [],  # what the env ran with
        },
        title=title,
    )
    if plot_path:
        plot_sr_spl(
            rows,
            plot_path,
            title=f"ImageNav (maze): {args.episodes} episodes x {args.seeds} seeds a bar "
            f"(the bar: mean over seeds, its error bar: std over seeds)",
        )
        print(f"plot -> {plot_path}")
    return rows


if __name__ == "__main__":
    main()
