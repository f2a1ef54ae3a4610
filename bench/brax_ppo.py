"""brax's PPO (brax.training.agents.ppo) on the project's envs: an RL library training on
them through brax's registry and wrappers (envs/brax_envs.py; a benchmark, not a test).

    python bench/brax_ppo.py --env maze --out brax_ppo_maze.json                  # GPU, ~1 minute
    python bench/brax_ppo.py --env metaworld --task reach-v3 --out brax_ppo_mw.json   # GPU, MJX
    python bench/brax_ppo.py --env maze --smoke        # CPU: build it and take one tiny update

Each run makes the env with `brax.envs.get_environment`, hands it to `ppo.train` (which wraps
it with brax.envs.training.wrap: vmap, episode length, auto-reset) and trains for a few PPO
iterations, evaluating before, between and after them. The row records the eval episode
reward and success (envs/brax_envs.py's `success` metric, summed over an episode) at each
evaluation, the env steps taken, and the wall time of the whole run and of the training
after its first compile. The maze runs with `obs="pointgoal"` (PointGoal with GPS+compass,
no frames), Meta-World with the MJX backend's 39-d state.

`--smoke` runs `ppo.train` for one PPO update on a batch of 4 envs x 5 steps x 2 minibatches
and no evaluation: the env, its wrappers, the networks and the training epoch are traced,
compiled and run once (what the CPU test runs). Without a GPU and without --smoke the script
refuses to run: PPO on MJX on a CPU takes hours. (`num_timesteps=0` would not do: ppo.train
returns before it builds the training epoch.)

brax 0.14.2's training code replicates its state over the devices with
`jax.device_put_replicated`, which the pinned jax (0.10) no longer has; importing
envs.brax_envs supplies it (`envs.brax_envs.supply_device_put_replicated`).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# brax's PPO settings per env: large batches of short unrolls, as brax's own MJX examples use
PPO = {
    "maze": dict(
        num_envs=2048,
        episode_length=200,
        unroll_length=10,
        batch_size=256,
        num_minibatches=8,
        num_updates_per_batch=4,
        learning_rate=3e-4,
        entropy_cost=1e-2,
        discounting=0.99,
        num_evals=4,
        num_eval_envs=256,
        num_timesteps=2_000_000,
    ),
    "metaworld": dict(
        num_envs=1024,
        episode_length=500,
        unroll_length=10,
        batch_size=256,
        num_minibatches=8,
        num_updates_per_batch=4,
        learning_rate=3e-4,
        entropy_cost=1e-3,
        discounting=0.99,
        num_evals=3,
        num_eval_envs=128,
        num_timesteps=1_000_000,
    ),
}
# --smoke: one PPO update on the smallest batch that satisfies ppo.train's divisibility checks
# (batch_size * num_minibatches a multiple of num_envs; one update takes 4 * 5 * 2 env steps)
SMOKE = dict(num_envs=4, batch_size=4, num_minibatches=2, unroll_length=5, num_timesteps=40, num_evals=1)


def make_env(env: str, task: str = "reach-v3"):
    """The brax env of a bench row, by its registered name."""
    import brax.envs

    import envs.brax_envs as brax_envs

    if env == "maze":
        return brax.envs.get_environment(brax_envs.MAZE_NAME, scenes="eval", obs="pointgoal")
    if env == "metaworld":
        return brax.envs.get_environment(brax_envs.metaworld_name(task), backend="mjx")
    raise ValueError(f"unknown env {env!r}; choose maze or metaworld")


def run(env: str = "maze", task: str = "reach-v3", *, smoke: bool = False, seed: int = 0, **overrides) -> dict:
    """One PPO run; returns the bench row (see the module doc)."""
    import jax
    import numpy as np
    from brax.training.agents.ppo import train as ppo

    import envs.brax_envs  # noqa: F401 -- the registered envs, and what brax's training code needs of jax

    settings = dict(PPO[env])
    if smoke:
        settings.update(SMOKE, run_evals=False)
    settings.update(overrides)
    evals = []
    t0 = time.perf_counter()

    def progress(step, metrics):
        evals.append(
            dict(
                env_steps=int(step),
                seconds=round(time.perf_counter() - t0, 2),
                episode_reward=float(metrics.get("eval/episode_reward", float("nan"))),
                episode_success=float(metrics.get("eval/episode_success", float("nan"))),
            )
        )
        print(f"  {evals[-1]}", flush=True)

    snapshots = []  # (env steps, policy parameters) before training and after each epoch

    def keep_params(step, make_policy, params):
        snapshots.append((int(step), jax.tree.map(np.asarray, params[1])))

    brax_env = make_env(env, task)
    _, params, _ = ppo.train(
        environment=brax_env, seed=seed, progress_fn=progress, policy_params_fn=keep_params, **settings
    )
    wall = time.perf_counter() - t0
    leaves = [x for x in jax.tree.leaves(params) if hasattr(x, "shape")]  # arrays, not counters
    first, last = snapshots[0][1], snapshots[-1][1]
    moved = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(last)))
    row = dict(
        env=env if env == "maze" else f"metaworld {task} (mjx)",
        smoke=smoke,
        device=str(jax.devices()[0].device_kind),
        settings=settings,
        evals=evals,
        params=int(sum(x.size for x in leaves)),
        params_finite=bool(all(bool(jax.numpy.isfinite(x).all()) for x in leaves)),
        trained_env_steps=snapshots[-1][0],
        policy_change=moved,  # the largest change of a policy parameter over the run
        wall_s=round(wall, 2),
    )
    if len(evals) >= 2:
        trained = evals[-1]["env_steps"] - evals[0]["env_steps"]
        # after the first evaluation, which includes the compiles
        row["train_env_steps_per_s"] = round(trained / max(evals[-1]["seconds"] - evals[0]["seconds"], 1e-9), 1)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python bench/brax_ppo.py",
        description=__doc__.split("\n\n")[0],
        epilog="example: python bench/brax_ppo.py --env maze --out brax_ppo_maze.json",
    )
    ap.add_argument("--env", choices=sorted(PPO), default="maze")
    ap.add_argument("--task", default="reach-v3", help="the Meta-World task of --env metaworld")
    ap.add_argument("--smoke", action="store_true", help="build the training program and take one tiny update")
    ap.add_argument("--timesteps", type=int, default=None, help="override the row's num_timesteps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON file for the row")
    args = ap.parse_args(argv)
    import jax

    from bench.jsonout import write_json

    if not args.smoke and jax.default_backend() != "gpu":
        print("error: a PPO run needs a GPU (or pass --smoke to only build it and take one update)", file=sys.stderr)
        return 2
    overrides = {} if args.timesteps is None else dict(num_timesteps=args.timesteps)
    row = run(args.env, args.task, smoke=args.smoke, seed=args.seed, **overrides)
    row["host"] = platform.node()
    write_json(args.out, row)
    print({k: v for k, v in row.items() if k != "settings"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
