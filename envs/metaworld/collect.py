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

Episode k of a task always uses the same variation (variations.episode_key), and a task's
waves are always the same ranges of k ([0, b), [b, 2b), ... split at the full-return
boundary), so an interrupted collection reruns the waves it had not finished and writes the
same episodes as an uninterrupted one. What it had finished is rebuilt from the disk, not
from the progress file: every episode's record (success, stored return, stored steps,
full-horizon return) is appended to `collect_episodes.jsonl` once the episode is written,
and each successful episode's file holds the same (`return`, `length`, and `full_return` in
its `extra` for the full-horizon episodes), which covers a kill between the file and its
record line: the resumed collection writes that line from the file. A wave is rerun if any
of its episodes has no record; episodes already on disk are not written again.
`collect_progress.json` and `collect_summary.json` are then functions of the records alone
(no wall-clock figures), so an interrupted and resumed collection leaves the same files, the
episode log included, as an uninterrupted one.

A full disk (or any failed write) stops the collection with one line naming the file; every
episode already written, the records and the last progress file are kept, and rerunning the
same command resumes.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from cmdline import enable_for_cli, examples
from cmdline import progress as progress_lib
from cmdline.argtypes import int_at_least
from dm_jax.data import RENDERER_FILE, DatasetWriter, Episode, EpisodeDataset, dataset_renderer
from dm_jax.tokenize import metaworld_action

from . import BACKENDS, backends_with, capabilities, env_class, make, registry
from . import tasks as task_lib
from .native import on_cpu
from .task import GOAL_SLICE
from .variations import VALIDATION_FIRST_EPISODE, sample_variations

PRESETS = {
    "tiny": dict(tasks=("reach-v3", "push-v3"), episodes=4),
    "ML45": dict(tasks=("ML45",), episodes=1000),
    "ML10": dict(tasks=("ML10",), episodes=1000),
    "ood10": dict(tasks=("ML45-test",), episodes=10),
    "ood100": dict(tasks=("ML45-test",), episodes=100),
    "ood1000": dict(tasks=("ML45-test",), episodes=1000),
}
PROGRESS_FILE = "collect_progress.json"
SUMMARY_FILE = "collect_summary.json"
EPISODES_LOG = "collect_episodes.jsonl"  # one record per collected episode (rebuilds the progress)
# The first episodes of every task also run past their first success to the 500-step horizon:
# evaluation compares an agent's full-horizon return with these (the expert score), and the
# default covers one expert-return window (eval.metaworld's W = 100).
FULL_RETURN_EPISODES = 100


class CollectionStopped(RuntimeError):
    """A write failed (a full disk): the message names the file and what was kept."""


def _write_json_atomic(path: str, obj) -> None:
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:  # the old file stays whole; the partial one goes
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise OSError(e.errno, e.strerror, path) from e


# --------------------------------------------------------------------------------------
# Per-episode records: what the progress and the summary are computed from
# --------------------------------------------------------------------------------------


def _record(success: bool, ret: float, steps: int, full_return: float | None) -> dict:
    return {"success": bool(success), "return": float(ret), "steps": int(steps), "full_return": full_return}


def read_records(out: str, dataset: EpisodeDataset | None, *, complete_log: bool = False) -> dict[str, dict[int, dict]]:
    """task -> episode k -> record, from the episode log and the dataset's episode files (a
    successful episode whose record line a kill cut off is recorded by its own file). A torn
    last line of the log (a kill mid-append) is ignored; damage elsewhere raises ValueError.
    `complete_log` (with the dataset's writer held): the lines the log lacks are appended, in
    the dataset's order, so that it holds what an uninterrupted collection's would."""
    records: dict[str, dict[int, dict]] = {}
    path = os.path.join(out, EPISODES_LOG)
    lines = open(path).read().splitlines() if os.path.exists(path) else []
    for i, line in enumerate(lines):
        try:
            r = json.loads(line)
            rec = _record(r["success"], r["return"], r["steps"], r["full_return"])
            task, k = r["task"], int(r["k"])
        except (ValueError, KeyError, TypeError) as e:
            if i == len(lines) - 1:
                continue
            raise ValueError(f"{path}: line {i + 1} is damaged ({e}); delete the line to recollect its episode") from e
        old = records.setdefault(task, {}).get(k)
        if old is None or old["full_return"] is None:  # a later line may add a full return
            records[task][k] = rec
    if dataset is not None:
        for i in range(len(dataset)):
            m = dataset.meta(i)
            k, extra = int(m["seed"]), m["extra"]
            if k not in records.setdefault(m["task"], {}):
                records[m["task"]][k] = _record(True, m["return"], m["length"], extra.get("full_return"))
                if complete_log:
                    _append_records(out, m["task"], [(k, records[m["task"]][k])])
    return records


def _repair_log(out: str) -> None:
    """Drops a torn last line, so that new records start on a line of their own."""
    path = os.path.join(out, EPISODES_LOG)
    if not os.path.exists(path):
        return
    with open(path, "rb") as f:
        raw = f.read()
    if not raw or raw.endswith(b"\n"):
        return
    head = raw[: raw.rfind(b"\n") + 1]
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        f.write(head)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _append_records(out: str, name: str, recs: list[tuple[int, dict]]) -> None:
    if not recs:
        return
    path = os.path.join(out, EPISODES_LOG)
    with open(path, "a") as f:
        f.write("".join(json.dumps({"task": name, "k": k, **r}) + "\n" for k, r in recs))
        f.flush()
        os.fsync(f.fileno())


def _known(records: dict[int, dict], k: int, full_return_episodes: int) -> bool:
    """Episode k is done: recorded, with its full-horizon return if it needs one."""
    r = records.get(k)
    return r is not None and (k >= full_return_episodes or r["full_return"] is not None)


def task_progress(records: dict[int, dict], full_return_episodes: int) -> dict:
    """A task's progress entry from its records: the episodes [0, next) with no gap, their
    successes, failures, stored returns (every episode's, in order), stored steps, and the
    full-horizon returns of the first `full_return_episodes` of them."""
    n = 0
    while _known(records, n, full_return_episodes):
        n += 1
    done = [records[k] for k in range(n)]
    return dict(
        next=n,
        successes=sum(r["success"] for r in done),
        failures=sum(not r["success"] for r in done),
        returns=[r["return"] for r in done],
        full_returns=[r["full_return"] for r in done[:full_return_episodes]],
        steps=sum(r["steps"] for r in done),
    )


def waves(episodes: int, batch: int, full_return_episodes: int) -> list[list[int]]:
    """A task's waves: consecutive ranges of at most `batch` episodes, none mixing full-horizon
    episodes [0, N) with the others. Fixed by the three numbers, so a resumed collection
    reruns exactly the waves an uninterrupted one ran."""
    out, first = [], 0
    while first < episodes:
        full = first < full_return_episodes
        end = min(episodes, first + batch, full_return_episodes if full else episodes)
        out.append(list(range(first, end)))
        first = end
    return out


def load_progress(out: str) -> dict:
    """The progress file: per task, `task_progress` of its records (as of the last wave)."""
    path = os.path.join(out, PROGRESS_FILE)
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable progress file ({e}); delete it to recount from the dataset") from e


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
    records: dict,
    writer: DatasetWriter,
    threads: int | None,
    written: set,
    on_wave=None,
    goal_hidden: bool = False,
    render_procs: int = 0,
    backend: str = "native",
    lock=None,
    stop=None,
    full_return_episodes: int = 0,
) -> dict[int, dict]:
    """The waves of one task (`waves`) that hold an episode without a record in
    `records[name]`; returns the task's records. `written`: the (task, k) already in the
    dataset, which are not written again. `render_procs` > 0: frames from a ProcessRenderFarm
    of that many processes. `lock` (tasks collected at once on threads): held while the
    shared writer, records, `written` and the log are used; `on_wave(name, n)` is called under
    it after each wave of n episodes; `stop` (a threading.Event): no new wave once it is set.
    `full_return_episodes`: episodes [0, N) run the whole 500-step horizon (their stored steps
    still end at the first success) and record their full-horizon return, the expert score's
    reference; a wave never mixes the two kinds."""
    lock = lock or contextlib.nullcontext()
    with lock:
        mine = records.setdefault(name, {})
        todo = [
            ks
            for ks in waves(episodes, batch, full_return_episodes)
            if not all(_known(mine, k, full_return_episodes) for k in ks)
        ]
    # One env per task and wave size, kept across the task's waves: a Warp env compiles once,
    # and a native env's renderer (GL contexts, or a farm's worker processes) starts once.
    env = None
    options = {} if threads is None else dict(threads=threads)
    if render_procs > 0:
        options["render_procs"] = render_procs
    sink = _TaskSink(name, out, mine, full_return_episodes, writer, written, registry.DESCRIPTIONS[name], goal_hidden)
    try:
        for ks in todo:
            if stop and stop.is_set():
                break
            full = ks[0] < full_return_episodes
            # one env per wave size and horizon, kept across waves: the first waves run the whole
            # horizon (full-horizon returns), the rest stop at the first success
            if env is None or env.num_envs != len(ks) or env.stop_on_success == full:
                if env is not None:
                    env.close()
                    env = None
                env = make(name, len(ks), backend, stop_on_success=not full, **options)
            renderer = env.renderer() if obs == "image" else None
            expert = jax.jit(jax.vmap(env.task.expert))
            if not env.capabilities.pure_jax:  # host observations: the expert runs beside them (native.on_cpu)
                expert = on_cpu(expert)
            rvs = sample_variations(env.task, seed, ks)
            steps, ok, full_ret = run_wave(env, expert, rvs, renderer)
            with lock:  # each episode's file, then its record line: a resume sees every written episode
                _store_wave(sink, ks, rvs, steps, ok, full_ret if full else None)
                if on_wave is not None:
                    on_wave(name, len(ks))
    finally:
        if env is not None:  # threads, GL contexts, a farm's processes and shared memory: freed however it ends
            env.close()
    return mine


@dataclasses.dataclass
class _TaskSink:
    """Where one task's episodes and records go."""

    name: str
    out: str
    records: dict  # k -> record, this task's
    full_return_episodes: int
    writer: DatasetWriter
    written: set  # (task, k) in the dataset
    text: str
    goal_hidden: bool


def _store_wave(sink: _TaskSink, ks, rvs, steps, ok, full_ret) -> None:
    """A wave's episodes that have no record yet: the successful ones not already in the
    dataset written, then each one's record appended to the log and to the task's records."""
    for i, (k, rv, s, good) in enumerate(zip(ks, rvs, steps, ok)):
        if _known(sink.records, k, sink.full_return_episodes):
            continue
        ret = float(np.sum(s["reward"]))
        full_return = None if full_ret is None else float(full_ret[i])
        if good and (sink.name, k) not in sink.written:
            state = np.stack(s["state"])
            if sink.goal_hidden:  # stored partially observable; the expert acted on the full obs
                state[:, GOAL_SLICE] = 0.0
            extra = dict(rand_vec=rv.tolist(), goal_hidden=sink.goal_hidden)
            if full_return is not None:
                extra["full_return"] = full_return
            sink.writer.append(
                Episode(
                    task=sink.name,
                    domain="metaworld",
                    state=state,
                    action=metaworld_action(np.stack(s["action"])),
                    reward=np.asarray(s["reward"]),
                    success=np.asarray(s["success"]),
                    frames=np.stack(s["frames"]) if s["frames"] else None,
                    prompt_text=sink.text,
                    seed=k,
                    return_=ret,
                    extra=extra,
                )
            )
            sink.written.add((sink.name, k))
        rec = _record(bool(good), ret, len(s["action"]), full_return)
        _append_records(sink.out, sink.name, [(k, rec)])
        sink.records[k] = rec


def progress_of(records: dict, names, full_return_episodes: int) -> dict:
    """The progress file's content: a `task_progress` entry per task of `records`, in the
    order of `_in_file_order`."""
    return _in_file_order({n: task_progress(r, full_return_episodes) for n, r in records.items()}, names)


def _in_file_order(progress: dict, names) -> dict:
    """`progress` ordered as the progress file lists it: the tasks asked for in their order,
    then any others the dataset holds, by name (tasks collected side by side finish in any
    order, and an interrupted collection's file must equal an unbroken one's)."""
    order = list(dict.fromkeys([n for n in names if n in progress] + sorted(progress)))
    return {n: progress[n] for n in order}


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
    for what, value, low in (
        ("episodes", episodes, 1),
        ("batch", batch, 1),
        ("full_return_episodes", full_return_episodes, 0),
    ):
        if not isinstance(value, int) or value < low:
            raise ValueError(f"{what} must be an int >= {low}, got {value!r}")
    if episodes > VALIDATION_FIRST_EPISODE:
        raise ValueError(
            f"episodes must be at most {VALIDATION_FIRST_EPISODE:,} a task (the validation variations "
            f"start there), got {episodes:,}"
        )
    if render_procs < 0:
        raise ValueError(f"render_procs must be >= 0, got {render_procs}")
    if not isinstance(tasks_at_once, int) or tasks_at_once < 1:
        raise ValueError(f"tasks_at_once must be an int >= 1, got {tasks_at_once!r}")
    caps = capabilities(backend)  # (an unknown backend: an error naming the valid ones)
    if not caps.shipped_models:
        choices = backends_with("shipped_models")
        raise ValueError(f"backend must be one of {', '.join(choices)} (the shipped models), got {backend!r}")
    if tasks_at_once > 1 and not caps.threads:
        raise ValueError(
            f"tasks_at_once > 1 needs backend {' or '.join(backends_with('threads'))} (CPU threads), got {backend!r}"
        )
    why = env_class(backend).unavailable()
    if why:
        raise RuntimeError(f"--backend {backend}: {why}")
    names = registry.resolve(tasks)
    for n in names:
        task_lib.make(n)  # unported or unknown tasks fail before any work
    if obs not in ("image", "state"):
        raise ValueError(f"obs must be 'image' or 'state', got {obs!r}")
    writer = None
    try:
        os.makedirs(out, exist_ok=True)
        if obs == "image":
            check_renderer(out, caps.renderer)
        with DatasetWriter(out) as writer:
            rows = _collect_into(
                writer,
                names,
                out,
                episodes,
                seed=seed,
                batch=batch,
                obs=obs,
                threads=threads,
                log=log,
                progress_bar=progress_bar,
                goal_hidden=goal_hidden,
                render_procs=render_procs,
                backend=backend,
                tasks_at_once=tasks_at_once,
                full_return_episodes=full_return_episodes,
            )
    except OSError as e:  # a full disk: what is on disk stays as it was
        n = writer.num_episodes if writer is not None else None
        kept = f"the {n} episode{'s' * (n != 1)} in {out}" if n is not None else f"everything in {out}"
        raise CollectionStopped(
            f"{e.filename or out}: {e.strerror or e}; the collection stopped. Kept: {kept}, their records and "
            f"the last progress file; free space and rerun the same command to resume"
        ) from e
    return rows


def _collect_into(writer: DatasetWriter, names, out: str, episodes: int, *, log, progress_bar, tasks_at_once, **kw):
    """`collect` with the dataset's writer open: records rebuilt from the disk, the tasks'
    missing waves run, the progress file rewritten after each wave and the summary at the end."""
    full_return_episodes = kw["full_return_episodes"]
    _repair_log(out)  # with the writer's lock held: no other collection appends to the log
    ds = EpisodeDataset(out) if writer.num_episodes else None
    written = set() if ds is None else {(t, int(k)) for t, k in zip(ds.column("task"), ds.column("seed"))}
    records = read_records(out, ds, complete_log=True)
    progress = progress_of(records, names, full_return_episodes)
    todo = sum(not _known(records.get(n, {}), k, full_return_episodes) for n in names for k in range(episodes))
    at_once = min(tasks_at_once, len(names))
    if at_once > 1:  # each task its share of the cores and render processes
        kw["threads"] = kw["threads"] or max(1, (os.cpu_count() or 1) // at_once)
        kw["render_procs"] = max(1, kw["render_procs"] // at_once) if kw["render_procs"] else 0
    lock, stop, finished = threading.Lock(), threading.Event(), []

    def wave_done(name, n):  # called with the lock held
        progress[name] = task_progress(records[name], full_return_episodes)
        for other, recs in records.items():  # a task begun beside this one is listed too
            progress.setdefault(other, task_progress(recs, full_return_episodes))
        _write_json_atomic(os.path.join(out, PROGRESS_FILE), _in_file_order(progress, names))
        bar.update(n)

    def one(name):
        t0 = time.time()
        try:
            collect_task(
                name,
                out,
                episodes,
                records=records,
                writer=writer,
                written=written,
                on_wave=wave_done,
                lock=lock,
                stop=stop,
                **kw,
            )
        except BaseException:
            stop.set()  # the other tasks end after their current wave
            raise
        with lock:
            finished.append(name)
            p = progress[name] = task_progress(records[name], full_return_episodes)
            n = p["successes"] + p["failures"]
            log(
                f"[{len(finished)}/{len(names)}] {name}: {n} episodes, {p['successes']} successful, "
                f"expert SR {p['successes'] / max(n, 1):.3f}, {p['steps']} steps ({time.time() - t0:.1f} s)"
            )

    with progress_lib.progress_bar(todo, desc="Meta-World expert episodes", enabled=progress_bar) as bar:
        if at_once == 1:
            for name in names:
                one(name)
        else:
            with ThreadPoolExecutor(at_once) as pool:
                for f in [pool.submit(one, name) for name in names]:
                    f.result()
    progress = _in_file_order(progress, names)
    _write_json_atomic(os.path.join(out, PROGRESS_FILE), progress)
    rows = summary(progress)
    _write_json_atomic(os.path.join(out, SUMMARY_FILE), rows)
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
    ap.add_argument("--episodes", type=int_at_least(1), default=None, help="episodes per task (overrides the preset's)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--obs", choices=("image", "state"), default="image", help="state: no rendering")
    ap.add_argument("--batch", type=int_at_least(1), default=32, help="envs stepped together")
    ap.add_argument("--threads", type=int_at_least(1), default=None, help="physics threads (default: all cores)")
    ap.add_argument(
        "--render-procs",
        type=int_at_least(0),
        default=0,
        help="draw frames in N worker processes (0: in this process, on the physics threads)",
    )
    ap.add_argument(
        "--backend",
        choices=BACKENDS,
        default="native",
        help="native: MuJoCo C + OpenGL frames; warp: MuJoCo Warp physics + ray-cast frames (GPU); "
        "mjx is refused: it steps models adapted for it, not the shipped ones",
    )
    ap.add_argument(
        "--tasks-at-once",
        type=int_at_least(1),
        default=1,
        help="native: collect N tasks side by side on threads, each with its share of the "
        "physics threads and of --render-procs",
    )
    ap.add_argument("--seed", type=int_at_least(0), default=0)
    ap.add_argument(
        "--full-return-episodes",
        type=int_at_least(0),
        default=FULL_RETURN_EPISODES,
        help="the first N episodes of each task run the whole horizon and record their full-horizon "
        "returns (the expert score's reference)",
    )
    progress_lib.add_progress_argument(ap)
    ap.add_argument(
        "--goal-hidden", action="store_true", help="store the goal coordinates as zeros (the expert still sees them)"
    )
    args = ap.parse_args(argv)
    enable_for_cli()  # the persistent compilation cache (cmdline)
    preset = PRESETS[args.preset]
    try:
        rows = collect(
            args.tasks or preset["tasks"],
            args.out,
            preset["episodes"] if args.episodes is None else args.episodes,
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
