"""The batched Meta-World runner: every task's seeds in one env batch a task, all of them
stepped together, so that the policy runs once per step over every env; optionally in lanes.

    out = run_tasks(["reach-v3", "push-v3"], policy, range(10), backend="native")
    out["reach-v3"]["success"], out["reach-v3"]["ret"]            # per seed

The policy is an eval.policy.Policy: init(task_of_env) -> carry, act(carry, obs, key) ->
(actions, carry), obs holding the frames where it needs_frames.

Lanes (`lanes` > 1): the seeds split into that many groups, each with its own envs (one
batch a task), renderer (with render_procs: its own worker processes) and policy carry,
taken in turn. While one lane's actions are computed (on the GPU) and its physics stepped
(on the CPUs), the next lane's frames are drawn on a helper thread, so a step costs about
the larger of drawing and acting + stepping instead of their sum (ML45 x 10 seeds with
images on one H100: 347 s in one lane, 220 s in two; docs/performance.md). The episodes are
the ones one lane gives: each lane's policy carry holds only its own envs' history, and a
lane's frames are drawn after its last step and before its next one (only the lane before
it steps meanwhile). A model's batch is smaller, so its numbers are equal up to rounding.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.metaworld import backends_with, capabilities


def make_env(
    name: str,
    n: int,
    backend: str,
    max_steps: int | None = None,
    threads: int | None = None,
    stop_on_success: bool = True,
):
    """envs.metaworld.make for run_tasks: max_steps, the episode horizon (None: Meta-World's
    500); threads, NativeEnv's physics threads (None: its default, the CPUs; only the native
    backend takes it); stop_on_success: end an episode at its first success (the evaluation
    runs the full horizon: False)."""
    from envs.metaworld import make

    options = {k: v for k, v in dict(max_steps=max_steps, threads=threads).items() if v is not None}
    return make(name, n, backend, stop_on_success=stop_on_success, **options)


def check_frames(backend: str, frames_needed: bool) -> None:
    """Image models and videos need a backend with a renderer: a clear error, before any work."""
    if frames_needed and capabilities(backend).renderer is None:
        raise ValueError(
            f"backend {backend} draws no frames: image models and --video need --backend "
            f"{' or '.join(backends_with('renderer'))}"
        )


def check_lanes(lanes, backend: str, video: bool = False) -> None:
    """`lanes` (the CLI's --lanes) against the backend: a clear error, before any work."""
    if not isinstance(lanes, int) or lanes < 1:
        raise ValueError(f"lanes must be an int >= 1, got {lanes!r}")
    if lanes > 1 and not capabilities(backend).lanes:
        raise ValueError(
            f"lanes > 1 overlaps drawing on the host with the policy and the physics: it needs "
            f"backend {' or '.join(backends_with('lanes'))}, got {backend!r} (an accelerator's calls are "
            "already asynchronous)"
        )
    if lanes > 1 and video:
        raise ValueError("video records one lane's frames: use lanes=1")


def run_tasks(
    names,
    policy,
    seeds,
    *,
    backend: str = "native",
    rng=None,
    video: bool = False,
    render_threads: int | None = None,
    max_steps: int | None = None,
    render_procs: int = 0,
    env_threads: int | None = None,
    lanes: int = 1,
    timings: dict | None = None,
    variations: str = "eval",
) -> dict[str, dict]:
    """One full-horizon episode per (task, seed), every task's seeds in one env batch and all
    of them stepped together, so the policy runs once per step over every env. Returns per
    task the per-seed success (at any step), return (every step's reward), length (steps
    run) and first_success (the step of the first success; -1: none), and with video the
    frames [T, n, H, W, 3].
    Frames are drawn on `render_threads` threads (default: all cores), one GL context per task,
    or with `render_procs` > 0 by that many worker processes (render_procs.ProcessRenderFarm).
    `env_threads` (a backend on CPU threads; default: the CPUs, at most one a task): the tasks'
    envs are built, reset and stepped that many at a time (TaskPool).
    `lanes` > 1: the same episodes with the drawing overlapped (the module doc; at most one a
    seed).
    `variations`: the set the seeds index (envs.metaworld.variations.VARIATION_SETS: upstream's
    evaluation table, or validation variations never collected).
    `timings`: a dict filled with where the wall time went (seconds): build (envs and
    renderers, Warp's compiles included), reset, policy_init, first_step (the first loop
    step whole: the policy's and the envs' first-call compiles), then over the other steps
    obs, render (with lanes: the wait for frames drawn ahead), policy and env_step, and
    steps (the loop's count)."""
    check_lanes(lanes, backend, video)
    names, seeds = list(names), list(seeds)
    frames_needed = policy.needs_frames or video
    check_frames(backend, frames_needed)
    groups = [[seeds[j] for j in idx] for idx in np.array_split(np.arange(len(seeds)), lanes) if len(idx)]
    rng = jax.random.PRNGKey(0) if rng is None else rng
    clock = Stopwatch(timings)
    batches: list[EnvBatch] = []
    recorded = []
    # lane -> the future of its frames, drawn while the lane before it acts and steps
    drawer = ThreadPoolExecutor(1, thread_name_prefix="lane-frames") if frames_needed and len(groups) > 1 else None
    with TaskPool(names, backend, env_threads) as pool:
        try:  # (a ProcessRenderFarm's processes and shared memory: freed on errors too)
            for group in groups:
                batches.append(
                    build_batch(
                        names,
                        group,
                        backend,
                        pool,
                        frames=frames_needed,
                        max_steps=max_steps,
                        render_procs=render_procs,
                        render_threads=render_threads,
                        variations=variations,
                    )
                )
            clock.lap("build")
            for batch in batches:
                batch.reset(pool)
            clock.lap("reset")
            carries = [policy.init(batch.task_of_env) for batch in batches]
            clock.lap("policy_init")
            ahead = {}
            t = 0
            while not all(batch.finished() for batch in batches):
                key = jax.random.fold_in(rng, t)
                for g, batch in enumerate(batches):
                    if batch.finished():
                        continue
                    obs = batch.observations()
                    clock.lap("obs", t)
                    if frames_needed:
                        obs["frames"] = ahead.pop(g).result() if g in ahead else batch.frames()
                    if video:
                        recorded.append(np.asarray(obs["frames"]))
                    clock.lap("render", t)
                    nxt = _next_unfinished(batches, g)
                    if drawer and nxt is not None:  # until this lane has stepped, only this lane changes
                        ahead[nxt] = drawer.submit(batches[nxt].frames)
                    lane_key = key if len(batches) == 1 else jax.random.fold_in(key, g)
                    actions, carries[g] = policy.act(carries[g], obs, lane_key)
                    clock.lap("policy", t)
                    batch.step(actions, pool)
                    clock.lap("env_step", t)
                t += 1
            clock.count("steps", t)
        finally:  # the drawer first: it may still be drawing with a lane's renderer
            if drawer:
                drawer.shutdown(wait=True, cancel_futures=True)
            for batch in batches:
                batch.close()
    out = merge_results(batches)
    if video:
        n = len(seeds)
        for i, name in enumerate(names):
            out[name]["frames"] = np.stack([f[i * n : (i + 1) * n] for f in recorded])
    return out


def _next_unfinished(batches, g: int) -> int | None:
    """The lane that acts after lane g (in turn, wrapping round), or None if none is left."""
    n = len(batches)
    return next((k % n for k in range(g + 1, g + n) if not batches[k % n].finished()), None)


class TaskPool:
    """Runs a function over the tasks' envs side by side: on the native backend `threads`
    tasks at a time (default: the CPUs, at most one a task), each with the CPUs left over as
    its envs' physics threads (`physics_threads`). MuJoCo's physics and XLA release the GIL,
    so the tasks' builds (loading models, XML and meshes), first-call compiles and steps
    overlap; the states are the same as one task after another (NativeEnv gives the same
    numbers on any thread count). Other backends: one task after another."""

    def __init__(self, names, backend: str, threads: int | None = None):
        cpus = os.cpu_count() or 1
        on_threads = capabilities(backend).threads
        self.threads = max(1, min(threads or cpus, len(names))) if on_threads else 1
        self.physics_threads = max(1, cpus // self.threads) if on_threads else None
        self._executor = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def map(self, fn, xs) -> list:
        return list(self._executor.map(fn, xs)) if self._executor else [fn(x) for x in xs]

    def __enter__(self) -> TaskPool:
        return self

    def __exit__(self, *exc) -> None:
        if self._executor:
            self._executor.shutdown()


def build_batch(
    names,
    seeds,
    backend: str,
    pool: TaskPool,
    *,
    frames: bool,
    max_steps: int | None = None,
    render_procs: int = 0,
    render_threads: int | None = None,
    variations: str = "eval",
) -> EnvBatch:
    """Every task's envs for `seeds` of variation set `variations` (one env batch a task, full
    horizon), with a renderer when `frames`."""
    if capabilities(backend).compile_ahead:  # each task's batch in one call; frames from the states themselves
        envs, renderers = _compiled_envs(names, len(seeds), backend, max_steps, frames)
    else:
        envs = pool.map(
            lambda name: make_env(
                name, len(seeds), backend, max_steps, threads=pool.physics_threads, stop_on_success=False
            ),
            names,
        )
        renderers = None
        if frames and render_procs > 0:
            from envs.metaworld.render_procs import ProcessRenderFarm

            renderers = ProcessRenderFarm(envs, render_procs)
        elif frames:
            from envs.metaworld.render import RenderFarm

            renderers = RenderFarm(envs, threads=render_threads or os.cpu_count() or 1)
    return EnvBatch(list(names), list(seeds), envs, renderers, variations=variations)


@dataclasses.dataclass(eq=False)
class EnvBatch:
    """One env batch per task over the same seeds, with their renderer, states (and the host
    copies the loop reads: _on_host), returns and first successes so far."""

    names: list
    seeds: list
    envs: list
    renderers: Any = None
    variations: str = "eval"  # the set the seeds index (envs.metaworld.variations.VARIATION_SETS)
    states: list = None
    host: list = None
    returns: np.ndarray = None
    first_success: np.ndarray = None

    @property
    def task_of_env(self) -> list[str]:
        return [name for name in self.names for _ in self.seeds]

    def reset(self, pool: TaskPool) -> None:
        from envs.metaworld.variations import variations

        self.states = pool.map(
            lambda i: self.envs[i].reset(variations(self.variations, self.envs[i].task, self.seeds)),
            range(len(self.names)),
        )
        self.host = _on_host(self.states)
        self.returns = np.zeros((len(self.names), len(self.seeds)))
        self.first_success = np.full((len(self.names), len(self.seeds)), -1)

    def finished(self) -> bool:
        return all(bool(np.all(h["done"])) for h in self.host)

    def observations(self) -> dict:
        """obs [N, 39], proprio [N, 44], steps [N] of every env, tasks in order."""
        return {k: np.concatenate([h[k] for h in self.host]) for k in ("obs", "proprio", "steps")}

    def frames(self):
        if getattr(self.renderers, "renders_state", False):  # Warp: the frames of the states themselves
            frames, self.states = self.renderers.render(self.states)
            return frames
        return self.renderers.render(self.envs)

    def step(self, actions, pool: TaskPool) -> None:
        """Every unfinished task's envs stepped (all before any state is replaced); a reward
        counts until its env's episode has ended (the horizon)."""
        n = len(self.seeds)
        was_done = [h["done"] for h in self.host]  # (numpy already: _on_host)

        def step(i):
            return None if was_done[i].all() else self.envs[i].step(self.states[i], actions[i * n : (i + 1) * n])

        for i, new in enumerate(pool.map(step, range(len(self.envs)))):
            if new is not None:
                self.states[i] = new
        self.host = _on_host(self.states)
        for i, h in enumerate(self.host):
            self.returns[i] += np.where(was_done[i], 0.0, h["reward"])
            first = (self.first_success[i] < 0) & h["ever_success"]
            self.first_success[i] = np.where(first, h["steps"], self.first_success[i])

    def close(self) -> None:
        """The renderer, then every task's env (a native env's physics threads)."""
        if self.renderers:
            self.renderers.close()
        for env in self.envs:
            env.close()


def merge_results(batches: list[EnvBatch]) -> dict[str, dict]:
    """Per task, the per-seed results of every batch, batches (groups of seeds) in order."""
    out = {}
    for i, name in enumerate(batches[0].names):
        states = [b.states[i] for b in batches]
        out[name] = dict(
            success=np.concatenate([np.asarray(s.ever_success) for s in states]).astype(float),
            ret=np.concatenate([b.returns[i] for b in batches]),
            length=np.concatenate([np.asarray(s.steps) for s in states]),
            first_success=np.concatenate([b.first_success[i] for b in batches]),
        )
    return out


def _on_host(states) -> list[dict]:
    """The fields the loop reads of every task's state, copied to the host in one go: on the
    GPU the copies start together and the loop waits once, not once a field a task (45 tasks
    x 6 fields a step). A done env's reward is its last step's again; the loop counts it once."""
    keys = ("obs", "proprio", "steps", "done", "reward", "ever_success")
    return jax.device_get([{k: getattr(s, k) for k in keys} for s in states])


class Stopwatch:
    """run_tasks' wall-time breakdown into a caller's dict (nothing when it is None): lap(key)
    adds the time since the last lap to key; in the loop, step 0's laps all go to
    first_step, where the first calls compile. `clock`: where the time comes from."""

    def __init__(self, out: dict | None, clock: Callable[[], float] | None = None):
        self.clock = clock or time.perf_counter
        self.out, self.t = out, self.clock()

    def lap(self, key: str, step: int | None = None) -> None:
        if self.out is None:
            return
        now = self.clock()
        key = "first_step" if step == 0 else key
        self.out[key] = self.out.get(key, 0.0) + now - self.t
        self.t = now

    def count(self, key: str, value: int) -> None:
        if self.out is not None:
            self.out[key] = value


def _compiled_envs(names, n: int, backend: str, max_steps, frames: bool, threads: int = 8):
    """Envs (and their renderers) of a backend that compiles ahead (WarpEnv.precompile) for
    every task, compiled in `threads` threads before any runs: ML45's 45 programs compile in
    parallel instead of one after another at their first step. The first is built alone:
    Warp's runtime and its FFI targets are set up on first use, which is not thread-safe."""

    def build(name):
        env = make_env(name, n, backend, max_steps, stop_on_success=False).precompile()
        if frames:  # the env's renderer, made and compiled now too
            env.renderer().precompile(env.state_shape)
        return env

    envs = [build(names[0])] if names else []
    with ThreadPoolExecutor(max(1, min(threads, len(names)))) as pool:
        envs += list(pool.map(build, names[1:]))
    return envs, (_StateFrames([e.renderer() for e in envs]) if frames else None)


class _StateFrames:
    """One renderer of the state per task (WarpRenderer): frames of the tasks' states,
    concatenated in task order (the states come back too: MJX threads the render's execution
    token through their Data). The frames stay on the device: ML45 x 10's are 68 MB a step,
    which a copy to the host and back to the model would move twice (~1.5 GB/s measured for
    the copy out on the H200: ~45 ms a step, ~20 s an eval each way); run_tasks copies them
    only to record a video."""

    renders_state = True

    def __init__(self, renderers):
        self.renderers = renderers

    def render(self, states):
        frames, out = [], []
        for r, s in zip(self.renderers, states):
            f, s = r.render(s)
            frames.append(f)
            out.append(s)
        return jnp.concatenate(frames), out

    def close(self):
        self.renderers = []


def run_task(name: str, policy, seeds, **kw) -> dict:
    return run_tasks([name], policy, seeds, **kw)[name]
