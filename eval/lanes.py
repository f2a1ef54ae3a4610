"""The Meta-World evaluation loop in lanes: the same episodes as `eval.metaworld.run_tasks`,
with the drawing of frames overlapped with the policy and the physics.

The seeds split into `lanes` groups, each with its own envs (one batch a task), renderer
(with render_procs: its own worker processes) and policy carry, taken in turn. While one
lane's actions are computed (on the GPU) and its physics stepped (on the CPUs), the next
lane's frames are drawn on a helper thread, so a step costs about the larger of drawing and
acting + stepping instead of their sum (ML45 x 10 seeds with images on one H100: 347 s in
one lane, 220 s in two; docs/performance.md).

The episodes are the ones one lane gives: each lane's policy carry holds only its own envs'
history, and a lane's frames are drawn after its last step and before its next one (only
the lane before it steps meanwhile). A model's batch is smaller, so its numbers are equal
up to rounding.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from envs.metaworld import backends_with, capabilities
from eval import metaworld as mw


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


def run_tasks_in_lanes(
    names,
    policy: mw.HostPolicy,
    seeds,
    *,
    lanes: int,
    backend: str = "native",
    rng=None,
    render_threads: int | None = None,
    max_steps: int | None = None,
    render_procs: int = 0,
    env_threads: int | None = None,
    timings: dict | None = None,
) -> dict[str, dict]:
    """eval.metaworld.run_tasks' results (see there for the arguments) with the seeds in
    `lanes` lanes (at most one a seed). `timings`' render is the wait for frames drawn ahead."""
    check_lanes(lanes, backend)
    names, seeds = list(names), list(seeds)
    groups = [[seeds[j] for j in idx] for idx in np.array_split(np.arange(len(seeds)), lanes) if len(idx)]
    rng = jax.random.PRNGKey(0) if rng is None else rng
    clock = mw.Stopwatch(timings)
    batches: list[mw.EnvBatch] = []
    drawer = ThreadPoolExecutor(1, thread_name_prefix="lane-frames") if policy.needs_frames else None
    with mw.TaskPool(names, backend, env_threads) as pool:
        try:
            for group in groups:
                batches.append(
                    mw.build_batch(
                        names,
                        group,
                        backend,
                        pool,
                        frames=policy.needs_frames,
                        max_steps=max_steps,
                        render_procs=render_procs,
                        render_threads=render_threads,
                    )
                )
            clock.lap("build")
            for batch in batches:
                batch.reset(pool)
            clock.lap("reset")
            carries = [policy.init(batch.task_of_env) for batch in batches]
            clock.lap("policy_init")
            ahead = {}  # lane -> the future of its frames, drawn while the lane before it acts and steps
            t = 0
            while not all(batch.finished() for batch in batches):
                key = jax.random.fold_in(rng, t)
                for g, batch in enumerate(batches):
                    if batch.finished():
                        continue
                    obs = batch.observations()
                    clock.lap("obs", t)
                    frames = None
                    if drawer:
                        frames = ahead.pop(g).result() if g in ahead else batch.frames()
                    clock.lap("render", t)
                    nxt = _next_unfinished(batches, g)
                    if drawer and nxt is not None:  # until this lane has stepped, only this lane changes
                        ahead[nxt] = drawer.submit(batches[nxt].frames)
                    lane_key = key if len(batches) == 1 else jax.random.fold_in(key, g)
                    actions, carries[g] = policy.act(carries[g], obs, frames, lane_key)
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
    return mw.merge_results(batches)


def _next_unfinished(batches, g: int) -> int | None:
    """The lane that acts after lane g (in turn, wrapping round), or None if none is left."""
    n = len(batches)
    return next((k % n for k in range(g + 1, g + n) if not batches[k % n].finished()), None)
