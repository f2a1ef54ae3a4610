"""Meta-World evaluation (spec 6, paper Tables 7/8): per task and seed one episode of at most
500 steps, stopping at the first success, all seeds of a task batched; greedy decoding.

    python -m eval.metaworld --checkpoint runs/p2/ckpt --tasks ML45 --seeds 10
    python -m eval.metaworld --reference expert random --tasks MT10 --seeds 10 --obs state
    python -m eval.metaworld --checkpoint runs/p2/ckpt --tasks ML45 --seeds 10 --render-procs 8 --lanes 2

Seed k of a task is the k-th variation of metaworld.MT50(seed=0) (envs/metaworld/variations),
so episodes start from exactly the placements upstream evaluates. Reported per task: SR
(mean over seeds), return (mean), and the expert score = agent return / expert return,
where the expert return is GATO's: the best mean over W consecutive expert episodes
(`expert_return`, W = --window, default 100) of the task's collected expert episodes
(--expert-data, the collection's progress file) or, without it, of a fresh expert run on
the evaluated seeds. Expert and random policies are reference rows.

Frames (image models, --video) are drawn in this process (render.RenderFarm, one GL context
per task on all cores' threads) or, with --render-procs N, by N worker processes
(render_procs.ProcessRenderFarm): the same frames, but GL contexts of separate processes
draw in parallel where threads of one process do not (the GPU machine: ~2.2k vs ~300
frames/s, and ML45 x 10 seeds draws 450 frames a step). With --backend warp (GPU, MJX's
Warp route: docs/metaworld_mjx.md) physics and frames are MuJoCo Warp's: each task's batch
stepped and ray-cast on the card, every task compiled ahead of time in parallel; its frames
are not OpenGL's, so evaluate a model on the renderer its data was collected with.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.metaworld import BACKENDS

DEFAULT_WINDOW = 100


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


def model_policy(model, params, obj, text_prompt: Callable[[str], tuple[np.ndarray, np.ndarray]] | None,
                 *, greedy: bool = True, goal_hidden: bool = False) -> HostPolicy:
    """The trained model through dm_jax.policy.act, one batch over every env of every task;
    `text_prompt(task)` -> (features [L, d], mask [L]) of the task's description (the
    checkpoint's frozen text encoder). `goal_hidden`: the model sees the goal coordinates as
    zeros (Meta-World's partially observable setting; the env and the reference policies
    still see them)."""
    from dm_jax import policy as policy_lib
    from envs.metaworld.task import GOAL_SLICE

    act_fn = policy_lib.make_act(model, obj, domain="metaworld", greedy=greedy)
    uses_images = model.cfg.uses_images

    def init(task_of_env):
        from envs.metaworld.registry import DESCRIPTIONS

        n = len(task_of_env)
        ctx = policy_lib.init_context(model, n)
        prompt = None
        if obj.uses_prompt:
            per_task = {t: text_prompt(DESCRIPTIONS[t]) for t in dict.fromkeys(task_of_env)}
            length = max(f.shape[0] for f, _ in per_task.values())
            pad = lambda x: np.pad(np.asarray(x), [(0, length - x.shape[0])] + [(0, 0)] * (x.ndim - 1))
            feats = np.stack([pad(per_task[t][0]) for t in task_of_env])
            mask = np.stack([pad(per_task[t][1]) for t in task_of_env])
            prompt = policy_lib.make_prompt(model, params, {"prompt_features": jnp.asarray(feats),
                                                            "prompt_mask": jnp.asarray(mask)})
        return ctx, prompt

    def act(carry, obs, frames, rng):
        ctx, prompt = carry
        state = obs["proprio"]
        if goal_hidden:
            state = np.array(state, copy=True)
            state[:, GOAL_SLICE] = 0.0
        inputs = dict(state=state, timestep=obs["steps"])
        if uses_images:
            inputs["image"] = frames
        a, _, ctx = act_fn(params, ctx, inputs, prompt, rng)
        return np.asarray(a, np.float32), (ctx, prompt)

    return HostPolicy("model", init, act, needs_frames=uses_images)


def make_env(name: str, n: int, backend: str, max_steps: int | None = None, threads: int | None = None):
    """envs.metaworld.make for run_tasks: max_steps, the episode horizon (None: Meta-World's
    500); threads, NativeEnv's physics threads (None: its default, the CPUs; only the native
    backend takes it)."""
    from envs.metaworld import make

    options = {k: v for k, v in dict(max_steps=max_steps, threads=threads).items() if v is not None}
    return make(name, n, backend, **options)


FRAMES_NEED = ("frames come from the native backend's OpenGL renderer or MuJoCo Warp's ray caster: image "
               "models and --video need --backend native or warp")


def check_lanes(lanes, backend: str, video: bool = False, step_behind: bool = False) -> None:
    """run_tasks' `lanes` and `step_behind` (and the CLI's --lanes, --step-behind) against the
    backend: a clear error, before any work."""
    if not isinstance(lanes, int) or lanes < 1:
        raise ValueError(f"lanes must be an int >= 1, got {lanes!r}")
    if lanes > 1 and backend != "native":
        raise ValueError(f"lanes > 1 overlaps OpenGL drawing with the policy and the physics: it needs "
                         f"backend native, got {backend!r} (the Warp route's calls are already asynchronous)")
    if lanes > 1 and video:
        raise ValueError("video records one lane's frames: use lanes=1")
    if step_behind and lanes < 2:
        raise ValueError("step_behind steps one lane's physics while the next lane's policy runs: "
                         f"it needs lanes >= 2, got {lanes}")


def run_tasks(names, policy: HostPolicy, seeds, *, backend: str = "native", rng=None,
              video: bool = False, render_threads: int | None = None,
              max_steps: int | None = None, render_procs: int = 0, env_threads: int | None = None,
              lanes: int = 1, step_behind: bool = False, timings: dict | None = None) -> dict[str, dict]:
    """One episode per (task, seed), every task's seeds in one env batch and all of them
    stepped together, so the policy runs once per step over every env. Returns per task
    the per-seed success / return / length (and, with video, frames [T, n, H, W, 3]).
    Frames are drawn on `render_threads` threads (default: all cores), one GL context per task,
    or with `render_procs` > 0 by that many worker processes (render_procs.ProcessRenderFarm).
    `env_threads` (native backend; default: the CPUs, at most one a task): the tasks' envs
    are reset and stepped that many at a time, each on its own thread with the CPUs left
    over for its own physics threads. MuJoCo's physics and XLA release the GIL, so the
    tasks' first-call compiles and their steps overlap; the states are the same as one task
    after another (NativeEnv gives the same numbers on any thread count).
    `lanes` (native backend, no video): the seeds split into that many groups, each with its
    own envs, renderer (with render_procs: its own worker processes) and policy carry, taken
    in turn. While one lane's actions are computed (on the GPU) and its physics stepped (on
    the CPUs), the next lane's frames are drawn on a helper thread, so drawing overlaps the
    policy and the physics instead of waiting for them. `step_behind` (lanes > 1; not yet
    measured on a GPU, so off by default) also steps a lane's physics on a second helper
    thread while the next lane's policy runs, so the policy and the physics overlap too
    (a lane's frames are then drawn once its step is done). The episodes are the ones a
    single lane gives (the policy sees each env's own history; a model's batch is smaller,
    its numbers equal up to rounding).
    `timings`: a dict filled with where the wall time went (seconds): build (envs and
    renderers, Warp's compiles included), reset, policy_init, first_step (the first loop
    step whole: the policy's and the envs' first-call compiles), then over the other steps
    obs, render (with lanes: waiting for frames drawn ahead), policy and env_step (with
    lanes: waiting for the step run behind), and steps (the loop's count)."""
    from envs.metaworld.variations import eval_variations

    clock = _Clock(timings)
    names, seeds = list(names), list(seeds)
    frames_needed = policy.needs_frames or video
    if backend == "mjx" and frames_needed:
        raise ValueError(FRAMES_NEED)
    check_lanes(lanes, backend, video, step_behind)
    groups = [[seeds[j] for j in idx] for idx in np.array_split(np.arange(len(seeds)), lanes) if len(idx)]
    # native: the tasks' envs side by side on one pool (built, reset and stepped), each with the
    # CPUs left over as its physics threads
    cpus = os.cpu_count() or 1
    env_threads = max(1, min(env_threads or cpus, len(names))) if backend == "native" else 1
    pool = ThreadPoolExecutor(env_threads) if env_threads > 1 else None
    each = (lambda fn, xs: list(pool.map(fn, xs))) if pool else (lambda fn, xs: [fn(x) for x in xs])
    drawer = ThreadPoolExecutor(1) if len(groups) > 1 and frames_needed else None  # the next lane's frames
    stepper = ThreadPoolExecutor(1) if step_behind and len(groups) > 1 else None  # physics behind the next policy
    ln: list[_Lane] = []
    try:
        for group in groups:
            if backend == "warp":  # on the GPU, each task's batch in one call; frames from the states themselves
                envs, renderers = _warp_envs(names, len(group), max_steps, frames_needed)
            else:
                inner = max(1, cpus // env_threads) if backend == "native" else None
                # (loading a task's model, XML and meshes, is most of a build, and runs in parallel)
                envs = each(lambda name: make_env(name, len(group), backend, max_steps, threads=inner), names)
                renderers = None
                if frames_needed and render_procs > 0:
                    from envs.metaworld.render_procs import ProcessRenderFarm

                    renderers = ProcessRenderFarm(envs, render_procs)
                elif frames_needed:
                    from envs.metaworld.render import RenderFarm

                    renderers = RenderFarm(envs, threads=render_threads or os.cpu_count() or 1)
            ln.append(_Lane(group, envs, renderers))
        clock.lap("build")
        rng = jax.random.PRNGKey(0) if rng is None else rng
        tasks = range(len(names))
        for lane in ln:
            lane.states = each(lambda i: lane.envs[i].reset(eval_variations(names[i], lane.seeds)), tasks)
            lane.host = _on_host(lane.states)
            lane.returns = np.zeros((len(names), len(lane.seeds)))
        clock.lap("reset")
        for lane in ln:
            lane.carry = policy.init([name for name in names for _ in lane.seeds])
        clock.lap("policy_init")
        recorded = []
        ahead = {}  # lane -> the future of its frames, drawn while the lane before it acts
        t = 0
        while True:
            acted = False
            for g, lane in enumerate(ln):
                lane.settle()  # its physics, stepped behind while the lane before it acted
                clock.lap("env_step", t)
                if lane.finished():
                    continue
                acted = True
                obs = {k: np.concatenate([h[k] for h in lane.host]) for k in ("obs", "proprio", "steps")}
                clock.lap("obs", t)
                if g in ahead:  # drawn while the lane before acted
                    frames = ahead.pop(g).result()
                else:
                    frames = lane.frames() if frames_needed else None
                if video:
                    recorded.append(np.asarray(frames))
                clock.lap("render", t)
                # the next lane's frames, while this one acts: drawn once that lane's own step
                # (maybe still running behind) is done, so never a frame of the wrong step
                nxt = next((k % len(ln) for k in range(g + 1, g + len(ln)) if not ln[k % len(ln)].finished()), None)
                if drawer and nxt is not None:
                    ahead[nxt] = drawer.submit(ln[nxt].settled_frames)
                key = jax.random.fold_in(rng, t)
                actions, lane.carry = policy.act(lane.carry, obs, frames,
                                                 key if len(ln) == 1 else jax.random.fold_in(key, g))
                clock.lap("policy", t)
                if stepper:  # this lane's physics on the CPUs while the next lane's policy runs
                    lane.pending = stepper.submit(lane.step, actions, each)
                else:
                    lane.step(actions, each)
                clock.lap("env_step", t)
            if not acted:
                break
            t += 1
        clock.count("steps", t)
    finally:  # the pools, and a ProcessRenderFarm (processes, shared memory): freed on errors too
        for ex in (drawer, stepper):
            if ex:
                ex.shutdown(wait=True, cancel_futures=True)
        for lane in ln:
            if lane.renderers:
                lane.renderers.close()
        if pool:
            pool.shutdown()
    out = {}
    for i, name in enumerate(names):
        states = [lane.states[i] for lane in ln]
        out[name] = dict(success=np.concatenate([np.asarray(s.ever_success) for s in states]).astype(float),
                         ret=np.concatenate([lane.returns[i] for lane in ln]),
                         length=np.concatenate([np.asarray(s.steps) for s in states]))
        if video:
            n = len(seeds)
            out[name]["frames"] = np.stack([f[i * n:(i + 1) * n] for f in recorded])
    return out


@dataclasses.dataclass(eq=False)
class _Lane:
    """run_tasks' envs of one group of seeds (one env batch a task), with their renderer, states
    (and their host copies: _on_host), returns so far and the policy's carry."""

    seeds: list
    envs: list
    renderers: Any = None
    states: list = None
    host: list = None
    returns: np.ndarray = None
    carry: Any = None
    pending: Any = None  # the future of its step, running behind (step_behind)

    def settle(self) -> None:
        """Wait for the lane's step running behind, if any (and raise its error). Cleared only
        once done: the drawer thread reads `pending` to wait for the same step."""
        if self.pending is not None:
            self.pending.result()
            self.pending = None

    def finished(self) -> bool:
        return all(bool(np.all(h["done"])) for h in self.host)

    def settled_frames(self):
        """frames() once the lane's own step is done (on the drawer thread, while that step
        may still run on the stepper); None if the step ended the lane's last episode."""
        pending = self.pending  # (read once: the main thread's settle() may clear it meanwhile)
        if pending is not None:
            pending.result()
        return None if self.finished() else self.frames()

    def frames(self):
        if getattr(self.renderers, "renders_state", False):  # Warp: the frames of the states themselves
            frames, self.states = self.renderers.render(self.states)
            return frames
        return self.renderers.render(self.envs)

    def step(self, actions, each):
        """Every unfinished task's envs stepped (all before any state is replaced); a reward
        counts until its env's episode has ended."""
        n = len(self.seeds)
        was_done = [h["done"] for h in self.host]  # (numpy already: _on_host)

        def step(i):
            return None if was_done[i].all() else self.envs[i].step(self.states[i], actions[i * n:(i + 1) * n])

        for i, new in enumerate(each(step, range(len(self.envs)))):
            if new is not None:
                self.states[i] = new
        self.host = _on_host(self.states)
        for i, h in enumerate(self.host):
            self.returns[i] += np.where(was_done[i], 0.0, h["reward"])


def _on_host(states) -> list[dict]:
    """The fields the loop reads of every task's state, copied to the host in one go: on the
    GPU the copies start together and the loop waits once, not once a field a task (45 tasks
    x 5 fields a step). A done env's reward is its last step's again; the loop counts it once."""
    keys = ("obs", "proprio", "steps", "done", "reward")
    return jax.device_get([{k: getattr(s, k) for k in keys} for s in states])


class _Clock:
    """run_tasks' wall-time breakdown into a caller's dict (nothing when it is None): lap(key)
    adds the time since the last lap to key; in the loop, step 0's laps all go to
    first_step, where the first calls compile."""

    def __init__(self, out: dict | None):
        self.out, self.t = out, time.perf_counter()

    def lap(self, key: str, step: int | None = None):
        if self.out is None:
            return
        now = time.perf_counter()
        key = "first_step" if step == 0 else key
        self.out[key] = self.out.get(key, 0.0) + now - self.t
        self.t = now

    def count(self, key: str, value: int):
        if self.out is not None:
            self.out[key] = value


def _warp_envs(names, n: int, max_steps, frames: bool, threads: int = 8):
    """WarpEnvs (and WarpRenderers) for every task, compiled ahead of time in `threads`
    threads before any runs (WarpEnv.precompile): ML45's 45 programs compile in parallel
    instead of one after another at their first step. The first is built alone: Warp's runtime
    and its FFI targets are set up on first use, which is not thread-safe."""
    def build(name):
        env = make_env(name, n, "warp", max_steps).precompile()
        if frames:  # the env's WarpRenderer, made and compiled now too
            env.renderer().precompile(env.state_shape)
        return env

    envs = [build(names[0])] if names else []
    with ThreadPoolExecutor(max(1, min(threads, len(names)))) as pool:
        envs += list(pool.map(build, names[1:]))
    return envs, (_WarpFrames([e.renderer() for e in envs]) if frames else None)


class _WarpFrames:
    """One WarpRenderer per task: frames of the tasks' states, concatenated in task order (the
    states come back too: MJX threads the render's execution token through their Data). The
    frames stay on the device: ML45 x 10's are 68 MB a step, which a copy to the host and back
    to the model would move twice (~1.5 GB/s measured for the copy out on the H200: ~45 ms a
    step, ~20 s an eval each way); run_tasks copies them only to record a video."""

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


def run_task(name: str, policy: HostPolicy, seeds, **kw) -> dict:
    return run_tasks([name], policy, seeds, **kw)[name]


def expert_returns_from_data(path: str) -> dict[str, list[float]]:
    """The collection's per-task expert returns (envs.metaworld.collect progress file)."""
    import os

    from envs.metaworld.collect import PROGRESS_FILE, load_progress

    if not os.path.exists(os.path.join(path, PROGRESS_FILE)):
        raise ValueError(f"{path}: no {PROGRESS_FILE} (made by python -m envs.metaworld.collect)")
    return {k: v["returns"] for k, v in load_progress(path).items()}


def evaluate(tasks, policies: list[HostPolicy], seeds, *, backend="native", window=DEFAULT_WINDOW,
             expert_data: dict | None = None, tasks_per_batch: int | None = None, log=print,
             render_procs: int = 0, lanes: int = 1, step_behind: bool = False) -> list[dict]:
    """Rows (task, policy, sr, ret, expert_score, ...) for every task and policy. Tasks run
    `tasks_per_batch` at a time (default: all at once). `render_procs`, `lanes`, `step_behind`:
    see run_tasks (lanes only for policies that need frames; the others run in one)."""
    tasks, seeds = list(tasks), list(seeds)
    k = tasks_per_batch or len(tasks)
    results: dict[str, dict] = {p.name: {} for p in policies}
    need_expert = "expert" not in results and not (expert_data and all(expert_data.get(t) for t in tasks))
    runs = list(policies) + ([expert_policy()] if need_expert else [])
    for p in runs:
        results.setdefault(p.name, {})
        for i in range(0, len(tasks), k):
            results[p.name].update(run_tasks(tasks[i:i + k], p, seeds, backend=backend,
                                             render_procs=render_procs,
                                             lanes=lanes if p.needs_frames else 1,
                                             step_behind=step_behind and p.needs_frames))
        log(f"{p.name}: mean SR {np.mean([results[p.name][t]['success'].mean() for t in tasks]):.3f}")
    rows = []
    for name in tasks:
        if expert_data and expert_data.get(name):
            ref = expert_return(expert_data[name], window)
        else:
            ref = expert_return(results["expert"][name]["ret"], window)
        for p in policies:
            r = results[p.name][name]
            rows.append(dict(task=name, policy=p.name, sr=float(r["success"].mean()),
                             ret=float(r["ret"].mean()), expert_score=expert_score(float(r["ret"].mean()), ref),
                             expert_return=ref, episodes=len(seeds),
                             per_seed=dict(success=r["success"].tolist(), ret=r["ret"].tolist(),
                                           length=r["length"].tolist())))
    return rows


def means(rows: list[dict]) -> dict[str, dict]:
    out = {}
    for pol in dict.fromkeys(r["policy"] for r in rows):
        rs = [r for r in rows if r["policy"] == pol]
        out[pol] = dict(sr=float(np.mean([r["sr"] for r in rs])),
                        expert_score=float(np.nanmean([r["expert_score"] for r in rs])), tasks=len(rs))
    return out


def markdown(rows: list[dict], title: str = "") -> str:
    """Tables 7/8 layout: one row per task, SR / return / expert score per policy."""
    pols = list(dict.fromkeys(r["policy"] for r in rows))
    by = {(r["task"], r["policy"]): r for r in rows}
    head = ["task"] + [f"{p} {m}" for p in pols for m in ("SR", "return", "score")]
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.metaworld", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="a Phase II (or single-phase) checkpoint directory")
    ap.add_argument("--tasks", nargs="+", default=["ML45"], help="task or set names: ML45, ML45-test, ML10, MT10, MT50")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 per task (at most 50)")
    ap.add_argument("--backend", choices=BACKENDS, default="native",
                    help="native: MuJoCo C on the CPU (frames: OpenGL); mjx: MJX's JAX route (state only); warp: "
                         "MJX's Warp route on the GPU, frames from its ray caster (needs mujoco-mjx[warp] >= 3.17)")
    ap.add_argument("--obs", choices=("state", "image"), default=None,
                    help="what the model sees (default: image if the model has an image encoder)")
    ap.add_argument("--reference", nargs="*", default=[], choices=("expert", "random"),
                    help="reference policies to evaluate beside the model")
    ap.add_argument("--window", type=int, default=DEFAULT_WINDOW, help="expert-return window W (spec 6)")
    ap.add_argument("--expert-data", default=None, metavar="DIR",
                    help="a collected dataset whose expert returns define the expert score")
    ap.add_argument("--sample", action="store_true", help="sample actions instead of greedy decoding")
    ap.add_argument("--goal-hidden", action="store_true",
                    help="the model sees the goal coordinates as zeros (partially observable)")
    ap.add_argument("--tasks-per-batch", type=int, default=None,
                    help="tasks stepped together (default: all; fewer bounds memory)")
    ap.add_argument("--any-renderer", action="store_true",
                    help="evaluate an image model on frames from a renderer its training data did not use")
    ap.add_argument("--render-procs", type=int, default=0,
                    help="draw frames in N worker processes (0: in this process, on threads)")
    ap.add_argument("--lanes", type=int, default=1,
                    help="image models, native backend: split the seeds into N lanes whose frames are drawn "
                         "while the lane before acts and steps (2 overlaps OpenGL drawing with the policy and "
                         "the physics; each lane has its own renderer)")
    ap.add_argument("--step-behind", action="store_true",
                    help="with --lanes 2+: also step a lane's physics while the next lane's policy runs "
                         "(the same episodes; not yet measured on a GPU)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--video", default=None, help="write a GIF of the first policy's episodes of the first task")
    from train.cli import add_prompt_args

    add_prompt_args(ap, defaults=False)
    args = ap.parse_args(argv)

    from envs.metaworld import registry
    from envs.metaworld import tasks as task_lib

    try:
        names = registry.resolve(args.tasks)
        for n in names:
            task_lib.make(n)
        if args.render_procs < 0:
            raise ValueError(f"--render-procs must be >= 0, got {args.render_procs}")
        check_lanes(args.lanes, args.backend, step_behind=args.step_behind)
        if not 1 <= args.seeds <= 50:
            raise ValueError(f"--seeds must be in 1..50 (upstream pre-draws 50 variations), got {args.seeds}")
        policies = []
        meta = None
        if args.checkpoint:
            policies.append(_load_model_policy(args))
        policies += [expert_policy() if r == "expert" else random_policy() for r in args.reference]
        if not policies:
            raise ValueError("nothing to evaluate: give --checkpoint and/or --reference")
        expert_data = expert_returns_from_data(args.expert_data) if args.expert_data else None
        if args.backend == "mjx" and (args.video or any(p.needs_frames for p in policies)):
            raise ValueError(FRAMES_NEED)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    rows = evaluate(names, policies, range(args.seeds), backend=args.backend, window=args.window,
                    expert_data=expert_data, tasks_per_batch=args.tasks_per_batch,
                    render_procs=args.render_procs, lanes=args.lanes, step_behind=args.step_behind)
    dt = time.perf_counter() - t0
    title = (f"Meta-World: {len(names)} tasks x {args.seeds} seeds, {args.backend} backend, "
             f"expert window W={args.window}")
    text = markdown(rows, title)
    print(text)
    print(f"wall time {dt:.1f} s")
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(text)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(rows=rows, means=means(rows), seconds=dt, window=args.window, backend=args.backend,
                           checkpoint=args.checkpoint, tasks=list(names), seeds=args.seeds), f, indent=1)
    if args.video:
        _write_video(args.video, names[0], policies[0], min(args.seeds, 4), args.backend, args.render_procs)
    return 0


def check_frame_renderer(meta: dict, backend: str, where: str = "the checkpoint") -> None:
    """An image model sees frames from the renderer its training data was drawn with: refuse the
    other (OpenGL and MuJoCo Warp pixels differ). A checkpoint that recorded no renderer
    (state data, older runs) is not checked."""
    from envs.metaworld.collect import RENDERER_OF_BACKEND

    trained = meta.get("frame_renderers") or []
    mine = RENDERER_OF_BACKEND.get(backend)
    if trained and mine not in trained:
        other = [b for b, r in RENDERER_OF_BACKEND.items() if r in trained]
        raise ValueError(f"{where} was trained on frames from {', '.join(trained)}; --backend {backend} renders "
                         f"with {mine}: use --backend {' or '.join(other)} (or --any-renderer to evaluate anyway)")


def _load_model_policy(args) -> HostPolicy:
    from dm_jax.model import DualMind
    from dm_jax.prompts import PromptEncoderError, encoder_for_checkpoint
    from eval.rollout import objective_from_meta
    from train.checkpoint import CheckpointError, load_params

    try:
        cfg, params, meta = load_params(args.checkpoint)
    except CheckpointError as e:
        raise ValueError(str(e)) from e
    obj = objective_from_meta(meta)
    model = DualMind(cfg)
    want_images = cfg.uses_images if args.obs is None else args.obs == "image"
    if want_images != cfg.uses_images:
        raise ValueError(f"--obs {args.obs}: the checkpoint's model "
                         f"{'has' if cfg.uses_images else 'has no'} image encoder "
                         f"(tokenization {cfg.tokenization!r})")
    if cfg.uses_images and not args.any_renderer:
        check_frame_renderer(meta, args.backend, where=f"checkpoint {args.checkpoint}")
    text_prompt = None
    if obj.uses_prompt:
        try:
            enc = encoder_for_checkpoint(meta, prompt_encoder=args.prompt_encoder, clip_weights=args.clip_weights,
                                         cache_dir=args.prompt_cache, parts=("text",),
                                         where=f"checkpoint {args.checkpoint}")
        except PromptEncoderError as e:
            raise ValueError(str(e)) from e

        def text_prompt(text):
            feats, mask = enc.encode_texts([text])
            return jnp.asarray(feats[0]), jnp.asarray(mask[0])

    return model_policy(model, params, obj, text_prompt, greedy=not args.sample, goal_hidden=args.goal_hidden)


def _write_video(path: str, name: str, policy: HostPolicy, n: int, backend: str, render_procs: int = 0) -> None:
    from PIL import Image

    r = run_task(name, policy, range(n), backend=backend, video=True, render_procs=render_procs)
    frames = r["frames"]  # [T, n, H, W, 3]
    row = np.concatenate([frames[:, i] for i in range(frames.shape[1])], axis=2)
    images = [Image.fromarray(f) for f in row]
    images[0].save(path, save_all=True, append_images=images[1:], duration=50, loop=0)


if __name__ == "__main__":
    sys.exit(main())
