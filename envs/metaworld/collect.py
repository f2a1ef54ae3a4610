"""Meta-World expert data: batched scripted-policy episodes into the episode format.

    python -m envs.metaworld.collect --preset tiny --out data/mw-tiny
    python -m envs.metaworld.collect --preset ML45 --out data/ml45 [--obs state] [--batch 64]
    python -m envs.metaworld.collect --preset ML45 --out data/ml45 --render-procs 8  # GPU machine

Per task, episodes are drawn in waves of `--batch` envs (one task's native batch) that step
in lock step until every one has stopped. Each stored step pairs the observation o_t (the
39-d vector zero-padded to 44, and the 224x224 corner2 frame) with the expert action a_t
taken from it (docs/design.md, Data protocol); episodes end at the first success. Failed
expert episodes are not written but counted, and every episode's return goes into the
per-task summary. The first `--full-return-episodes` episodes of each task (default 100) run
on past their first success to the 500-step horizon, still storing steps only up to it:
their full-horizon returns (`full_returns` in the progress file) are the expert score's
reference (docs/design.md, Evaluation: Meta-World), since evaluation runs every episode over
the whole horizon too.

Frames are drawn in this process (render.Renderer, on as many threads as the physics) or,
with `--render-procs N`, by N worker processes (render_procs.ProcessRenderFarm, one farm
per task, kept across its waves of the same size): the same frames either way, but GL
contexts of separate processes draw in parallel where threads of one process do not (the
GPU machine: ~2.2k vs ~300 frames/s).

With `--backend warp` (GPU, mujoco-mjx[warp] >= 3.17: docs/metaworld_mjx.md) the physics is
MuJoCo Warp's and the frames come from its batch ray caster (render_warp.py): every env of
a wave stepped and drawn on the card. Its pixels are not OpenGL's, so a dataset records its
renderer (`renderer.json`) and a collection that would mix the two is refused.

Episode k of a task always uses the same variation (variations.episode_key), so an
interrupted collection resumes from its progress file and writes the same episodes as an
uninterrupted one.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from dm_jax import progress as progress_lib
from dm_jax.cli import examples
from dm_jax.data import RENDERER_FILE, DatasetWriter, Episode, EpisodeDataset, dataset_renderer
from dm_jax.tokenize import metaworld_action

from . import make, registry
from . import tasks as task_lib
from .native import on_cpu
from .task import GOAL_SLICE
from .variations import sample_variations

PRESETS = {
    "tiny": dict(tasks=("reach-v3", "push-v3"), episodes=4),
    "ML45": dict(tasks=("ML45",), episodes=1000),
    "ML10": dict(tasks=("ML10",), episodes=1000),
    "ood10": dict(tasks=("ML45-test",), episodes=10),
    "ood100": dict(tasks=("ML45-test",), episodes=100),
    "ood1000": dict(tasks=("ML45-test",), episodes=1000),
}
PROGRESS_FILE = "collect_progress.json"
# The first episodes of every task also run past their first success to the 500-step horizon:
# evaluation compares an agent's full-horizon return with these (the expert score), and the
# default covers one expert-return window (eval.metaworld's W = 100).
FULL_RETURN_EPISODES = 100


def _write_json_atomic(path: str, obj) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_progress(out: str) -> dict:
    """Per task: next episode index, successes, failures, returns, steps (resumable)."""
    path = os.path.join(out, PROGRESS_FILE)
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable progress file ({e}); delete it to recount from the dataset") from e


# which renderer draws a backend's frames (recorded in a dataset, checked by eval.metaworld)
RENDERER_OF_BACKEND = {"native": "opengl", "warp": "warp"}


def check_renderer(out: str, renderer: str) -> None:
    """Record the dataset's frame renderer ('opengl' | 'warp'); refuse to add the other's frames."""
    path = os.path.join(out, RENDERER_FILE)
    if os.path.exists(path):
        have = dataset_renderer(out)
        if have != renderer:
            raise ValueError(
                f"{out} holds frames rendered by {have!r}; this collection would add {renderer!r} "
                f"frames (the two renderers' pixels differ): use a new --out or the same --backend"
            )
    else:
        _write_json_atomic(path, dict(renderer=renderer))


def run_wave(env, expert, rand_vecs, renderer=None):
    """One batch of expert episodes to the end (a NativeEnv or a WarpEnv). Returns per env:
    lists of per-step state/action/reward/success (and frames) up to and including its first
    success (what the dataset stores), the final success flag, and each env's return over
    every step the env ran. An env built with `stop_on_success=False` runs the whole horizon:
    its stored steps still end at the first success, and its return is the full-horizon
    return that evaluation compares an agent with."""
    state = env.reset(rand_vecs)
    n = env.num_envs
    steps = [dict(state=[], action=[], reward=[], success=[], frames=[]) for _ in range(n)]
    returns = np.zeros(n)
    while not bool(np.all(state.done)):
        live = ~np.asarray(state.done)
        stored = live & ~np.asarray(state.ever_success)  # steps up to the first success are written
        obs = np.asarray(state.obs)
        actions = np.clip(np.asarray(expert(obs)), -1.0, 1.0).astype(np.float32)
        if renderer is None or not stored.any():
            frames = None
        elif getattr(renderer, "renders_state", False):  # WarpRenderer: the frames of the state itself
            frames, state = renderer.render(state)  # (and the state, with MJX's render token)
            frames.copy_to_host_async()  # the copy to the host runs while the card steps (below)
        else:
            frames = renderer.render(env)
        new = env.step(state, actions)
        frames = None if frames is None else np.asarray(frames)
        reward, success = np.asarray(new.reward), np.asarray(new.success)
        returns += np.where(live, reward, 0.0)
        for i in np.flatnonzero(stored):
            s = steps[i]
            s["state"].append(obs[i])
            s["action"].append(actions[i])
            s["reward"].append(reward[i])
            s["success"].append(success[i])
            if frames is not None:
                s["frames"].append(frames[i])
        state = new
    return steps, np.asarray(state.ever_success), returns


def collect_task(
    name: str,
    out: str,
    episodes: int,
    *,
    seed: int,
    batch: int,
    obs: str,
    progress: dict,
    writer: DatasetWriter,
    threads: int | None,
    written: set,
    bar=None,
    goal_hidden: bool = False,
    render_procs: int = 0,
    backend: str = "native",
    lock=None,
    stop=None,
    full_return_episodes: int = 0,
) -> dict:
    """Episodes [next, episodes) of one task. `written`: the (task, k) already in the
    dataset, which a wave interrupted before its progress update would otherwise repeat.
    `render_procs` > 0: frames from a ProcessRenderFarm of that many processes. `lock`
    (tasks collected at once on threads): held while the shared writer, progress, `written`
    and bar are used; `stop` (a threading.Event): no new wave once it is set.
    `full_return_episodes`: episodes [0, N) run the whole 500-step horizon (their stored steps
    still end at the first success) and their full-horizon returns are recorded in
    `full_returns`, the expert score's reference; a wave never mixes the two kinds."""
    lock = lock or contextlib.nullcontext()
    with lock:
        task_progress = progress.setdefault(
            name, dict(next=0, successes=0, failures=0, returns=[], full_returns=[], steps=0, seconds=0.0)
        )
        task_progress.setdefault("full_returns", [])
        if task_progress["next"] == 0:  # no progress file: continue after what the dataset holds
            task_progress["next"] = max([k + 1 for t, k in written if t == name], default=0)
    if task_progress["next"] >= episodes:
        return task_progress
    t0 = time.time()
    # One env per task and wave size, kept across the task's waves: a Warp env compiles once,
    # and a native env's renderer (GL contexts, or a farm's worker processes) starts once.
    env = None
    options = {} if threads is None else dict(threads=threads)
    if render_procs > 0:
        options["render_procs"] = render_procs
    text = registry.DESCRIPTIONS[name]
    try:
        while task_progress["next"] < episodes and not (stop and stop.is_set()):
            first = task_progress["next"]
            full = first < full_return_episodes
            ks = list(range(first, min(episodes, first + batch, full_return_episodes if full else episodes)))
            # one env per wave size and horizon, kept across waves: the first waves run the whole
            # horizon (full-horizon returns), the rest stop at the first success
            if env is None or env.num_envs != len(ks) or env.stop_on_success == full:
                if env is not None:
                    env.close()
                    env = None
                env = make(name, len(ks), backend, stop_on_success=not full, **options)
            renderer = env.renderer() if obs == "image" else None
            expert = jax.jit(jax.vmap(env.task.expert))
            if env.backend == "native":  # host observations: the expert runs beside them (native.on_cpu)
                expert = on_cpu(expert)
            rvs = sample_variations(env.task, seed, ks)
            steps, ok, full_ret = run_wave(env, expert, rvs, renderer)
            with lock:  # the wave's stats, episodes and progress together: a resume sees all or none
                _store_wave(name, ks, rvs, steps, ok, task_progress, writer, written, text, goal_hidden)
                if full:
                    task_progress["full_returns"] += [float(r) for r in full_ret]
                task_progress["next"] = ks[-1] + 1
                task_progress["seconds"] += time.time() - t0
                if bar is not None:
                    bar.update(len(ks))
                t0 = time.time()
                _write_json_atomic(os.path.join(out, PROGRESS_FILE), progress)
    finally:
        if env is not None:  # threads, GL contexts, a farm's processes and shared memory: freed however it ends
            env.close()
    return task_progress


def _store_wave(name, ks, rvs, steps, ok, task_progress, writer, written, text, goal_hidden):
    """A wave's episodes into the task's stats (every stored episode's return) and the dataset
    (the successful ones not already written)."""
    for k, rv, s, good in zip(ks, rvs, steps, ok):
        ret = float(np.sum(s["reward"]))
        task_progress["returns"].append(ret)
        task_progress["steps"] += len(s["action"])
        if not good:
            task_progress["failures"] += 1
            continue
        task_progress["successes"] += 1
        if (name, k) in written:
            continue
        written.add((name, k))
        state = np.stack(s["state"])
        if goal_hidden:  # stored partially observable; the expert acted on the full obs
            state[:, GOAL_SLICE] = 0.0
        writer.append(
            Episode(
                task=name,
                domain="metaworld",
                state=state,
                action=metaworld_action(np.stack(s["action"])),
                reward=np.asarray(s["reward"]),
                success=np.asarray(s["success"]),
                frames=np.stack(s["frames"]) if s["frames"] else None,
                prompt_text=text,
                seed=k,
                return_=ret,
                extra=dict(rand_vec=rv.tolist(), goal_hidden=goal_hidden),
            )
        )


def summary(progress: dict) -> list[dict]:
    rows = []
    for name, p in progress.items():
        n = p["successes"] + p["failures"]
        rows.append(
            dict(
                task=name,
                episodes=n,
                written=p["successes"],
                steps=p["steps"],
                expert_sr=p["successes"] / max(n, 1),
                mean_return=float(np.mean(p["returns"])) if p["returns"] else 0.0,
                full_return_episodes=len(p.get("full_returns", [])),
                mean_full_return=float(np.mean(p["full_returns"])) if p.get("full_returns") else None,
                seconds=round(p["seconds"], 2),
            )
        )
    return rows


def collect(
    tasks,
    out: str,
    episodes: int,
    *,
    seed: int = 0,
    batch: int = 32,
    obs: str = "image",
    threads: int | None = None,
    log=print,
    progress_bar: bool = True,
    goal_hidden: bool = False,
    render_procs: int = 0,
    backend: str = "native",
    tasks_at_once: int = 1,
    full_return_episodes: int = FULL_RETURN_EPISODES,
) -> list[dict]:
    """`render_procs`: 0 draws frames in this process (render.Renderer), N > 0 in N worker
    processes (render_procs.ProcessRenderFarm); the same frames. `backend`: 'native'
    (MuJoCo C, OpenGL frames) or 'warp' (MuJoCo Warp physics and ray-cast frames).
    `tasks_at_once` (native): that many tasks collected side by side on threads, each with
    its share of the physics threads and of the render processes. A task's wave is a chain
    of short waits (physics, frames, expert, writing); several tasks' chains fill each
    other's gaps. Every (task, episode) is the same as one task after another; only the
    order of the episode files differs. `full_return_episodes`: the first N episodes of each
    task run the whole horizon, recording their full-horizon returns (`full_returns`)."""
    if not isinstance(full_return_episodes, int) or full_return_episodes < 0:
        raise ValueError(f"full_return_episodes must be an int >= 0, got {full_return_episodes!r}")
    if render_procs < 0:
        raise ValueError(f"render_procs must be >= 0, got {render_procs}")
    if not isinstance(tasks_at_once, int) or tasks_at_once < 1:
        raise ValueError(f"tasks_at_once must be an int >= 1, got {tasks_at_once!r}")
    if tasks_at_once > 1 and backend != "native":
        raise ValueError(f"tasks_at_once > 1 needs backend native, got {backend!r} (a Warp wave runs on the card)")
    if backend not in RENDERER_OF_BACKEND:
        raise ValueError(f"backend must be one of {', '.join(RENDERER_OF_BACKEND)}, got {backend!r}")
    if backend == "warp":
        from .warp_backend import warp_available

        why = warp_available()
        if why:
            raise RuntimeError(f"--backend warp: {why}")
    names = registry.resolve(tasks)
    for n in names:
        task_lib.make(n)  # unported or unknown tasks fail before any work
    if obs not in ("image", "state"):
        raise ValueError(f"obs must be 'image' or 'state', got {obs!r}")
    os.makedirs(out, exist_ok=True)
    if obs == "image":
        check_renderer(out, RENDERER_OF_BACKEND[backend])
    progress = load_progress(out)
    with DatasetWriter(out) as writer:
        written = set()
        if writer.num_episodes:
            ds = EpisodeDataset(out)
            written = {(t, int(k)) for t, k in zip(ds.column("task"), ds.column("seed"))}
        todo = sum(max(0, episodes - progress.get(n, {}).get("next", 0)) for n in names)
        at_once = min(tasks_at_once, len(names))
        if at_once > 1:  # each task its share of the cores and render processes
            threads = threads or max(1, (os.cpu_count() or 1) // at_once)
            render_procs = max(1, render_procs // at_once) if render_procs else 0
        lock, stop, finished = threading.Lock(), threading.Event(), []

        def one(name):
            try:
                p = collect_task(
                    name,
                    out,
                    episodes,
                    seed=seed,
                    batch=batch,
                    obs=obs,
                    progress=progress,
                    writer=writer,
                    threads=threads,
                    written=written,
                    bar=bar,
                    goal_hidden=goal_hidden,
                    render_procs=render_procs,
                    backend=backend,
                    lock=lock,
                    stop=stop,
                    full_return_episodes=full_return_episodes,
                )
            except BaseException:
                stop.set()  # the other tasks end after their current wave
                raise
            with lock:
                finished.append(name)
                n = p["successes"] + p["failures"]
                log(
                    f"[{len(finished)}/{len(names)}] {name}: {n} episodes, {p['successes']} successful, "
                    f"expert SR {p['successes'] / max(n, 1):.3f}, {p['steps']} steps"
                )

        with progress_lib.progress_bar(todo, desc="Meta-World expert episodes", enabled=progress_bar) as bar:
            if at_once == 1:
                for name in names:
                    one(name)
            else:
                with ThreadPoolExecutor(at_once) as pool:
                    for f in [pool.submit(one, name) for name in names]:
                        f.result()
    # the summary in the order asked for (tasks side by side enter the progress in any order)
    progress = {**{n: progress[n] for n in names if n in progress}, **progress}
    rows = summary(progress)
    _write_json_atomic(os.path.join(out, "collect_summary.json"), rows)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m envs.metaworld.collect",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples(
            "python -m envs.metaworld.collect --preset tiny --out data/mw-tiny",
            "python -m envs.metaworld.collect --tasks reach-v3 --episodes 2 --obs state --out data/reach --no-progress",
        ),
    )
    ap.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    ap.add_argument("--tasks", nargs="+", default=None, help="task or set names (overrides the preset's)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes per task (overrides the preset's)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--obs", choices=("image", "state"), default="image", help="state: no rendering")
    ap.add_argument("--batch", type=int, default=32, help="envs stepped together")
    ap.add_argument("--threads", type=int, default=None, help="physics threads (default: all cores)")
    ap.add_argument(
        "--render-procs",
        type=int,
        default=0,
        help="draw frames in N worker processes (0: in this process, on the physics threads)",
    )
    ap.add_argument(
        "--backend",
        choices=("native", "warp"),
        default="native",
        help="native: MuJoCo C + OpenGL frames; warp: MuJoCo Warp physics + ray-cast frames (GPU)",
    )
    ap.add_argument(
        "--tasks-at-once",
        type=int,
        default=1,
        help="native: collect N tasks side by side on threads, each with its share of the "
        "physics threads and of --render-procs",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--full-return-episodes",
        type=int,
        default=FULL_RETURN_EPISODES,
        help="the first N episodes of each task run the whole horizon and record their full-horizon "
        "returns (the expert score's reference)",
    )
    progress_lib.add_progress_argument(ap)
    ap.add_argument(
        "--goal-hidden", action="store_true", help="store the goal coordinates as zeros (the expert still sees them)"
    )
    args = ap.parse_args(argv)
    preset = PRESETS[args.preset]
    try:
        rows = collect(
            args.tasks or preset["tasks"],
            args.out,
            args.episodes or preset["episodes"],
            seed=args.seed,
            batch=args.batch,
            obs=args.obs,
            threads=args.threads,
            goal_hidden=args.goal_hidden,
            render_procs=args.render_procs,
            backend=args.backend,
            tasks_at_once=args.tasks_at_once,
            full_return_episodes=args.full_return_episodes,
            progress_bar=not args.no_progress,
        )
    except (ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{'task':32s} {'episodes':>8s} {'written':>8s} {'steps':>8s} {'expert SR':>9s} {'return':>8s}")
    for r in rows:
        print(
            f"{r['task']:32s} {r['episodes']:8d} {r['written']:8d} {r['steps']:8d} {r['expert_sr']:9.3f} "
            f"{r['mean_return']:8.1f}"
        )
    print(f"dataset: {args.out} ({len(EpisodeDataset(args.out))} episodes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
