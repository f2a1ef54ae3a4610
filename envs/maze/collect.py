"""Expert data for the maze: batched shortest-path-follower episodes into the episode format.

    python -m envs.maze.collect --preset tiny --out data/maze-tiny
    python -m envs.maze.collect --preset habitat50k --out data/habitat50k [--batch 256]

Each stored step pairs the observation o_t with the expert's action a_t taken from it
(docs/design.md, Data protocol); the 44-d state vector is zero (ImageNav has none; with
`--pointgoal` it carries the goal's distance and bearing, a control); the prompt is the goal image.
Episodes are drawn in waves of `--batch` envs that step in lock step (jitted chunks of
`--chunk` steps) until every one has stopped; finished episodes are then written
atomically (dm_jax.data.DatasetWriter). Episode k of scene s always comes from the same
key, so an interrupted collection replays the uninterrupted one's waves, passing over
those the disk already decides and running the rest (`_run_waves`): it writes the same
episode files, numbered alike. Failed expert episodes are counted and not written.

The summary table is rebuilt from the dataset (`scene_summary`), so a resumed collection
reports what an uninterrupted one does: per scene the episodes written, their steps and mean
return, and the failed expert episodes, which are the keys below the last written one that
have no episode (a scene's collection ends at a success, so none comes after it). Only the
run's time and frame rate are this invocation's. A full disk (or any failed write) stops the
collection with one line naming the file; the episodes already written are kept, and
rerunning the same command resumes.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cmdline import enable_for_cli, examples
from cmdline.argtypes import int_at_least
from cmdline.progress import add_progress_argument, progress_bar
from dm_jax.data import DatasetWriter, Episode, EpisodeDataset
from dm_jax.tokenize import habitat_action

from . import motion
from .config import MazeConfig
from .env import MazeEnv
from .episodes import DIFFICULTIES
from .expert import expert_action
from .metrics import episode_metrics, success
from .splits import SPLITS, scene_names, split_of

# docs/design.md, Data protocol (paper A.3). The evaluation scenes are in-distribution (the paper collects data
# in every scene it evaluates on), so the training presets include them.
PRESETS = {
    "tiny": dict(scenes=("eval",), episodes=24),
    "habitat50k": dict(scenes=("train", "eval"), episodes=54),
    "habitat10k": dict(scenes=("train[:6]", "eval"), episodes=1000),
    "ood10": dict(scenes=("heldout",), episodes=10),
    "ood100": dict(scenes=("heldout",), episodes=100),
    "ood1000": dict(scenes=("heldout",), episodes=1000),
}


SCENE_GROUP = 16
# The noisy expert's random moves (never STOP), and the stream of an episode's key they
# are drawn from (its reset uses the key itself).
MOVES = (motion.MOVE_FORWARD, motion.TURN_LEFT, motion.TURN_RIGHT)
NOISE_STREAM = 0x401CE


def preset_scenes(preset: str) -> tuple[str, ...]:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    return resolve_scenes(PRESETS[preset]["scenes"])


def resolve_scenes(specs) -> tuple[str, ...]:
    """Scene names from split specs: a split ("train", "eval", "heldout"), the first n of one
    ("train[:12]"), or a scene's own name."""
    names: list[str] = []
    for spec in specs:
        if "[" not in spec and spec not in SPLITS:
            split_of(spec)  # an unknown name: a ValueError listing the valid ones
            names.append(spec)
            continue
        split, _, sl = spec.partition("[")
        part = scene_names(split)
        if sl:
            part = part[: int(sl.strip(":]"))]
        names += part
    return tuple(names)


def episode_key(seed: int, scene: str, k: int) -> jax.Array:
    """The key of episode k of a scene: independent of batching and of what ran before."""
    import zlib

    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(scene.encode())), k)


def executed_actions(expert: jax.Array, noise_keys: jax.Array, steps: jax.Array, noise: float) -> jax.Array:
    """The actions a noisy expert takes (DART, Laskey et al. 2017): at each step, with
    probability `noise`, a uniformly random move (forward, left or right; never STOP) in
    place of the expert's action. The draw of step t of an episode comes from
    fold_in(its noise key, t), so it depends on nothing else in the batch."""
    if noise == 0.0:
        return expert

    def one(a, key, t):
        k_flip, k_move = jax.random.split(jax.random.fold_in(key, t))
        move = jax.random.choice(k_move, jnp.asarray(MOVES, jnp.int32))
        return jnp.where(jax.random.uniform(k_flip) < noise, move, a)

    return jax.vmap(one)(expert, noise_keys, steps)


@functools.partial(jax.jit, static_argnames=("chunk", "noise"))
def _run_chunk(env: MazeEnv, state, noise_keys, chunk: int, noise: float = 0.0):
    """`chunk` steps of the (noisy) expert for a batch; per step: o_t, the expert's action
    a*_t at o_t (the label, whatever was executed), r_t, success_t, real_t."""

    def body(s, _):
        a = jax.vmap(lambda x: expert_action(env, x))(s)
        new = jax.vmap(env.step)(s, executed_actions(a, noise_keys, s.steps, noise))
        ok = success(new.called_stop, new.distance_to_goal, env.config.success_distance) & ~s.done
        return new, (s.obs, s.proprio, a, new.reward, ok, ~s.done)

    return jax.lax.scan(body, state, None, length=chunk)


@jax.jit
def _reset(env: MazeEnv, keys, scenes, difficulty):
    state = jax.vmap(env.reset)(keys, scenes, difficulty)
    return state, jax.vmap(env.goal_image)(state)


def collect_wave(env: MazeEnv, keys, scenes, difficulty, chunk: int = 50, noise: float = 0.0):
    """Runs one batch of expert episodes to the end (with `noise`, a noisy expert:
    executed_actions); returns host-side per-episode dicts."""
    state, goal = _reset(env, keys, scenes, jnp.full(scenes.shape, difficulty, jnp.int32))
    noise_keys = jax.vmap(lambda k: jax.random.fold_in(k, NOISE_STREAM))(keys)
    valid = np.asarray(state.valid)
    parts = []
    while True:
        state, rec = _run_chunk(env, state, noise_keys, chunk, noise)
        parts.append(jax.device_get(rec))
        if bool(state.done.all()) or sum(len(p[0]) for p in parts) >= env.max_steps:
            break
    obs, proprio, act, rew, ok, real = (np.concatenate([p[i] for p in parts]) for i in range(6))
    metrics = jax.device_get(episode_metrics(state, env.config.success_distance))
    goal = np.asarray(goal)
    out = []
    for i in range(len(scenes)):
        n = int(real[:, i].sum())
        out.append(
            dict(
                frames=obs[:n, i],
                state=proprio[:n, i],
                action=act[:n, i],
                reward=rew[:n, i],
                success=ok[:n, i],
                goal=goal[i],
                valid=bool(valid[i]),
                metrics={k: float(v[i]) for k, v in metrics.items()},
            )
        )
    return out


def scene_summary(ds: EpisodeDataset | None, scenes) -> dict[str, dict]:
    """Per scene, from the episodes on disk: episodes, steps, failed (keys 0..last written with
    no episode), expert_sr and mean_return (None where nothing was attempted)."""
    by_scene: dict[str, list[dict]] = {s: [] for s in scenes}
    if ds is not None:
        for task, seed, length, ret in zip(ds.column("task"), ds.column("seed"), ds.lengths, ds.column("return")):
            if task in by_scene:
                by_scene[task].append(dict(k=int(seed), steps=int(length), ret=float(ret)))
    out = {}
    for s, eps in by_scene.items():
        attempts = max((e["k"] for e in eps), default=-1) + 1
        out[s] = dict(
            episodes=len(eps),
            failed=attempts - len(eps),
            steps=sum(e["steps"] for e in eps),
            expert_sr=len(eps) / attempts if attempts else None,
            mean_return=float(np.mean([e["ret"] for e in eps])) if eps else None,
        )
    return out


class CollectionStopped(RuntimeError):
    """A write failed (a full disk): the message names the file and what was kept."""


def collect(
    out: str,
    scenes: tuple[str, ...],
    episodes: int,
    *,
    seed: int = 0,
    batch: int = 64,
    difficulty: str = "any",
    chunk: int = 50,
    noise: float = 0.0,
    pointgoal: bool = False,
    progress: bool = True,
) -> dict:
    """Collects `episodes` successful expert episodes per scene (resuming) into `out`; returns
    `scene_summary` of the dataset and this run's time and frames. With `noise` > 0 the
    expert is noisy (executed_actions): the frames follow its perturbed path, the actions
    stored are its labels, so the data shows recoveries from off-path states. With
    `pointgoal` the env's state vector carries the goal's distance and bearing
    (MazeConfig.pointgoal) and the episodes store it."""
    diff = DIFFICULTIES.index(difficulty) if difficulty in DIFFICULTIES else None
    if diff is None:
        raise ValueError(f"unknown difficulty {difficulty!r}; valid: {', '.join(DIFFICULTIES)}")
    for name, value in (("episodes", episodes), ("batch", batch), ("chunk", chunk)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if not 0.0 <= noise < 1.0:
        raise ValueError(f"noise must be in [0, 1), got {noise!r}")
    if not scenes:
        raise ValueError("no scenes to collect")
    writer = None
    try:
        with DatasetWriter(out) as writer:
            t0 = time.perf_counter()
            config = MazeConfig(pointgoal=pointgoal)
            frames = _collect_into(writer, out, scenes, episodes, seed, batch, diff, chunk, noise, config, progress)
            dt = time.perf_counter() - t0
    except OSError as e:  # a full disk: what is on disk stays as it was
        n = writer.num_episodes if writer is not None else None
        kept = f"the {n} episode{'s' * (n != 1)} in {out}" if n is not None else f"everything in {out}"
        raise CollectionStopped(
            f"{e.filename or out}: {e.strerror or e}; the collection stopped. Kept: {kept}; free space and "
            f"rerun the same command to resume"
        ) from e
    ds = EpisodeDataset(out) if writer.num_episodes else None
    return {
        "scenes": scene_summary(ds, scenes),
        "seconds": dt,
        "frames_written": frames,
        "frames_per_s": frames / dt if dt > 0 else None,
    }


def _collect_into(writer, out, scenes, episodes, seed, batch, diff, chunk, noise, config, progress) -> int:
    """The waves still needed, into the open `writer`; returns the frames written."""
    have = writer.count_by_task()
    on_disk: set[tuple[str, int]] = set()  # (scene, k) of the episodes already written
    if sum(have.values()):
        ds = EpisodeDataset(out)
        for i in range(len(ds)):
            m = ds.meta(i)
            on_disk.add((m["task"], int(m["seed"])))
            if m["extra"].get("expert_noise", 0.0) != noise:
                raise ValueError(
                    f"{out} holds episodes of expert noise {m['extra'].get('expert_noise', 0.0)}, not {noise}: "
                    f"collect into another folder"
                )
            held = bool(m["extra"].get("pointgoal", False))
            if held != config.pointgoal:
                raise ValueError(
                    f"{out} holds episodes {'with' if held else 'without'} the pointgoal state vector: collect "
                    f"into another folder or pass the same --pointgoal"
                )
    todo = sum(max(0, episodes - have.get(s, 0)) for s in scenes)
    with progress_bar(todo, desc="maze expert episodes", enabled=progress) as bar:
        return _run_waves(writer, scenes, episodes, on_disk, seed, batch, diff, chunk, noise, config, bar)


def _wave_items(group, need: dict, next_k: dict, batch: int) -> list[tuple[str, int]]:
    """The next wave: round-robin over the group's scenes, up to `batch` episodes still needed
    (each scene's keys in order; `next_k` advances past those taken)."""
    items, queued = [], dict.fromkeys(group, 0)
    while len(items) < batch and any(need[s] > queued[s] for s in group):
        for s in group:
            if need[s] > queued[s] and len(items) < batch:
                items.append((s, next_k[s]))
                next_k[s] += 1
                queued[s] += 1
    return items


def _run_waves(writer, scenes, episodes, on_disk, seed, batch, diff, chunk, noise, config, bar) -> int:
    """The waves of an uninterrupted collection, in its order. Episode k of a scene is written
    or failed for good (episode_key), and a scene's keys are tried and written in order, so
    the disk decides a wave already run: an episode there was written, one missing below a
    later written key of its scene failed. Such waves are passed over; the first one the disk
    does not decide (where the collection stopped) and the rest are run, writing what is not
    on disk yet, so a resumed collection writes the files, and numbers them, as an
    uninterrupted one does."""
    difficulty = DIFFICULTIES[diff]
    last_k = {}
    for s, k in on_disk:
        last_k[s] = max(last_k.get(s, -1), k)
    decided = lambda s, k: (s, k) in on_disk or k < last_k.get(s, -1)  # noqa: E731
    need = {s: episodes for s in scenes}
    next_k = {s: 0 for s in scenes}
    frames = 0
    # Scenes go in groups of a fixed size (the last one padded with repeats), so every
    # group's stacked scene table has the same shapes and the jitted rollout compiles once.
    size = min(len(scenes), SCENE_GROUP)
    for g in range(0, len(scenes), size):
        group = scenes[g : g + size]
        env = None
        while any(need[s] for s in group):
            items = _wave_items(group, need, next_k, batch)
            if all(decided(s, k) for s, k in items):  # run before: what the disk holds of it stands
                for s, k in items:
                    need[s] -= (s, k) in on_disk
                continue
            if env is None:
                padded = tuple(group) + tuple(group[: size - len(group)]) * (size // max(len(group), 1) + 1)
                env = MazeEnv.from_names(padded[:size], config)
            keys = jnp.stack([episode_key(seed, s, k) for s, k in items])
            scene_ids = jnp.asarray([group.index(s) for s, _ in items], jnp.int32)
            for (s, k), ep in zip(items, collect_wave(env, keys, scene_ids, diff, chunk, noise)):
                if (s, k) in on_disk:  # written before the collection stopped
                    need[s] -= 1
                    continue
                if not (ep["valid"] and ep["metrics"]["success"] > 0) or need[s] == 0:
                    continue  # a failed expert episode (scene_summary counts the keys skipped)
                n = len(ep["action"])
                writer.append(
                    Episode(
                        task=s,
                        domain="maze",
                        frames=ep["frames"],
                        state=ep["state"],
                        action=habitat_action(ep["action"].astype(np.int64)),
                        reward=ep["reward"],
                        success=ep["success"],
                        timestep=np.arange(n, dtype=np.int32),
                        prompt_image=ep["goal"],
                        seed=k,
                        extra=dict(
                            difficulty=difficulty,
                            expert_noise=noise,
                            pointgoal=config.pointgoal,
                            **{m: ep["metrics"][m] for m in ("geodesic", "spl", "path_length")},
                        ),
                    )
                )
                need[s] -= 1
                frames += n
                bar.update(1)
    return frames


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m envs.maze.collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("python -m envs.maze.collect --preset tiny --out data/maze-tiny --no-progress"),
    )
    ap.add_argument("--preset", default="tiny", help=f"one of {', '.join(PRESETS)}")
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int_at_least(1), default=None, help="per scene (default: the preset's)")
    ap.add_argument("--scenes", nargs="+", default=None, help="scene names (default: the preset's)")
    ap.add_argument("--difficulty", default="any", choices=DIFFICULTIES)
    ap.add_argument("--batch", type=int_at_least(1), default=64)
    ap.add_argument("--seed", type=int_at_least(0), default=0)
    ap.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="probability of a random move in place of the expert's at each step (DART); the label stays the expert's",
    )
    ap.add_argument(
        "--pointgoal",
        action="store_true",
        help="store the goal's distance and bearing in the state vector (Habitat PointNav's GPS+compass; "
        "a control: the goal legible without the goal image)",
    )
    add_progress_argument(ap)
    args = ap.parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    try:
        scenes = tuple(args.scenes) if args.scenes else preset_scenes(args.preset)
        if args.scenes:
            MazeEnv.from_names(scenes)  # unknown names: a clear error before any work
        episodes = PRESETS[args.preset]["episodes"] if args.episodes is None else args.episodes
        res = collect(
            args.out,
            scenes,
            episodes,
            seed=args.seed,
            batch=args.batch,
            difficulty=args.difficulty,
            noise=args.noise,
            pointgoal=args.pointgoal,
            progress=not args.no_progress,
        )
    except (ValueError, CollectionStopped) as e:
        sys.exit(f"error: {e}")
    print(f"{'scene':24} {'episodes':>8} {'steps':>7} {'failed':>6} {'expert SR':>9} {'mean return':>11}")
    for s, v in res["scenes"].items():
        sr = f"{v['expert_sr']:.3f}" if v["expert_sr"] is not None else "-"
        ret = f"{v['mean_return']:.2f}" if v["mean_return"] is not None else "-"
        print(f"{s:24} {v['episodes']:>8} {v['steps']:>7} {v['failed']:>6} {sr:>9} {ret:>11}")
    print("this run:", json.dumps({k: v for k, v in res.items() if k != "scenes"}))
    return res


if __name__ == "__main__":
    main()
