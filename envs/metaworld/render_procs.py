"""Frames of native Meta-World batches drawn in worker processes: the physics stays in the
calling process (NativeEnv), only the drawing moves.

    farm = ProcessRenderFarm(envs, procs=8)     # envs: NativeEnvs (one per task), or one
    frames = farm.render(envs)                  # uint8 [sum of num_envs, 224, 224, 3]
    farm.close()                                # or: with ProcessRenderFarm(envs, 8) as farm:

The frames are those of `RenderFarm(envs).render(envs)` and of each env's
`Renderer(env).render(env)` concatenated, bit for bit (same camera, size, effects, tiled or
not; tests/envs/metaworld/test_render_procs.py).

Why processes: on the GPU machine (H100 host, 16 cores, EGL on the card) MuJoCo drew 224x224
Meta-World frames at up to ~2.2k frames/s over 8-16 processes, each with its own GL
context, but at only ~300 frames/s over render threads inside one process. The collector
(`python -m envs.metaworld.collect --render-procs N`) and the evaluator (`eval.metaworld
--render-procs N`, ML45 x 10 seeds = 450 envs in lock step) hold their envs in one process;
with a ProcessRenderFarm their physics stays there and the drawing gets the processes' rate.

Workers: `procs` processes started with multiprocessing's 'spawn' (never fork: nothing of the
caller's CUDA/JAX/GL state is inherited), each given a balanced contiguous share
(np.array_split) of the flattened (env k, index i) list. For each task in its share a worker
holds the task's model (sim.load_model of the task's XML, as NativeEnv loads it; an env built
with its own `model=` has that model sent, pickled), one MjData per env it owns and a
render.Renderer (tiled: one readback per pass; its own GL context, so one context per task
in its share) over those MjData. A worker needs no JAX but imports it (sim.py does, and
spawn runs the caller's __main__ module again in the child): JAX_PLATFORMS=cpu is in its
environment from the start, so it never touches the accelerator through JAX. SIGINT is
ignored there: Ctrl-C reaches the caller, which closes the farm.

Shared-memory protocol (multiprocessing.shared_memory; one Pipe per worker for messages):
- the input block holds, per task and field, a float64 array [num_envs, ...] at a fixed
  offset; the output block is the frames, uint8 [N, size, size, 3] in env order;
- render(): the caller writes every env's drawing state into the input block, sends
  ("render", seq, which) to each worker with envs to draw, and waits for ("done", seq, s);
- a worker copies its envs' rows into its MjData, draws them and writes each frame into its
  row of the output block; the caller returns a copy of it.
What travels: the positions MuJoCo's scene update reads with the Renderer's options
(geom/site/camera xpos and xmat, light position and direction; DRAWN_FIELDS, ~5 KB an env),
so the worker's MjData are drawn exactly as the env's are, whatever state they are in. Not
the state (qpos, mocap, the model edits) with the positions recomputed in the worker: that
is ~1.2 KB an env, but right after a reset 22 of the 50 tasks hold positions that are not
those of their qpos (15 resets move the goal site after their last mj_forward, 7 end with
physics steps, whose positions are those of the start of the last substep), and the
in-process Renderer draws the data as they are.

Failures are one RuntimeError in the caller, never a hang: a worker that cannot start (no
GL: the message names MUJOCO_GL, the stage and the GL libraries found), reports an error,
dies (its exit code; faulthandler prints a native crash's stack on its stderr) or gives no
answer within `timeout` seconds; the farm is then closed. close() stops the workers and
unlinks the shared memory (also on exiting a `with` block; __del__ and, for a farm still
open then, interpreter exit do it too).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import sys
import threading
import time
import weakref
from multiprocessing import connection as mp_connection
from multiprocessing import get_context, shared_memory

import numpy as np

from .gl_info import failure

# The positions mjv_updateScene reads from an MjData with the Renderer's options (a default
# mjvOption: no frames, joints, contacts or labels; Meta-World models have no tendons, flexes
# or skins), and the state that determines them.
DRAWN_FIELDS = ("geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat", "light_xpos", "light_xdir")
_GL_STAGES = ("import mujoco", "renderer", "first frames", "render")
_ENV_LOCK = threading.Lock()
_OPEN = weakref.WeakSet()  # farms not closed yet: closed at interpreter exit


@atexit.register
def _close_open_farms():
    for farm in list(_OPEN):
        try:
            farm.close()
        except Exception:  # noqa: BLE001 (best effort at exit)
            pass


@contextlib.contextmanager
def _environ(overrides: dict):
    """os.environ with `overrides` while workers are started (spawn's children inherit the
    caller's environment at their start and read it before any code of theirs runs)."""
    with _ENV_LOCK:
        old = {k: os.environ.get(k) for k in overrides}
        _set_environ(overrides)
        try:
            yield
        finally:
            _set_environ(old)


def _set_environ(values: dict):
    """os.environ[k] = v for each item, v None: k unset."""
    for k, v in values.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _exit_text(code) -> str:
    if code is not None and code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


# --- the worker -------------------------------------------------------------------------------


def _worker(
    w: int,
    jobs: list,
    in_name: str,
    out_name: str,
    n_total: int,
    size: int,
    camera: str,
    effects: bool,
    tiled: bool,
    conn,
    env: dict,
):
    _set_environ(env)  # already inherited; again in case the platform did not pass it
    if "jax" in sys.modules:  # the caller's __main__ imported it: keep it off the accelerator
        try:
            sys.modules["jax"].config.update("jax_platforms", "cpu")
        except Exception:  # noqa: BLE001 (the worker never uses JAX)
            pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import faulthandler

    faulthandler.enable()  # a native crash prints the Python stack of every thread (stderr)
    stage = "start"
    blocks, renderers, out = [], [], None

    def say(*msg):
        conn.send(msg)

    def enter(s):
        nonlocal stage
        stage = s
        say("stage", s)

    try:
        enter("import mujoco")  # it picks its GL backend (MUJOCO_GL) here
        import mujoco

        enter("shared memory")
        blocks = [shared_memory.SharedMemory(name=in_name), shared_memory.SharedMemory(name=out_name)]
        out = np.ndarray((n_total, size, size, 3), np.uint8, buffer=blocks[1].buf)
        enter("model")
        parts = []  # per job: model, its datas, the input rows of its envs, first flat index
        for job in jobs:
            if job["model"] is not None:
                import pickle

                model = pickle.loads(job["model"])
            else:
                from envs.metaworld.sim import load_model

                model = load_model(job["xml_path"])
            n = job["i1"] - job["i0"]
            datas = [mujoco.MjData(model) for _ in range(n)]
            rows = {
                f: np.ndarray((job["num_envs"], *shape), np.float64, buffer=blocks[0].buf, offset=off)[
                    job["i0"] : job["i1"]
                ]
                for f, (off, shape) in job["layout"].items()
            }
            parts.append((model, datas, rows, job["g0"], job["name"]))
        enter("renderer")
        from envs.metaworld.render import DataBatch, Renderer

        batches = [DataBatch(m, ds, name) for m, ds, _, _, name in parts]
        for b in batches:
            renderers.append(Renderer(b, size=size, camera=camera, effects=effects, tiled=tiled))
        enter("first frames")  # the GL work of a render, before the caller counts on it
        for r, b in zip(renderers, batches):
            r.render(b, [0])
        gl_renderer = None
        try:
            from OpenGL import GL

            gl_renderer = GL.glGetString(GL.GL_RENDERER).decode()
        except Exception:  # noqa: BLE001 (informational)
            pass
        say("ready", dict(pid=os.getpid(), gl_renderer=gl_renderer))

        def copy_in(datas, rows, js):
            for j in js:
                d = datas[j]
                for f in DRAWN_FIELDS:
                    getattr(d, f)[:] = rows[f][j]

        while True:
            stage = "waiting"
            try:
                msg = conn.recv()
            except (EOFError, OSError):  # the caller is gone
                break
            if msg[0] == "close":
                break
            _, seq, which = msg
            stage = "render"
            t0 = time.perf_counter()
            for (_, datas, rows, g0, _), r, b in zip(parts, renderers, batches):
                n = len(datas)
                if which is None:
                    js = np.arange(n)
                else:
                    js = np.asarray(which, np.int64) - g0
                    js = js[(js >= 0) & (js < n)]
                    if not len(js):
                        continue
                copy_in(datas, rows, js.tolist())
                out[g0 + js] = r.render(b, js.tolist())
            say("done", seq, time.perf_counter() - t0)
    except BaseException as e:  # noqa: BLE001 (one clear line to the caller, not a traceback)
        msg = failure(f"render worker {w}", stage, e, _GL_STAGES)
        try:
            say("error", stage, msg)
        except Exception:  # noqa: BLE001 (the caller is gone)
            pass
    finally:
        for r in renderers:
            try:
                r.close()
            except Exception:  # noqa: BLE001
                pass
        out = parts = rows = None  # no buffer exports left, so the blocks can close
        for b in blocks:
            try:
                b.close()
            except Exception:  # noqa: BLE001
                pass


# --- the caller's side ------------------------------------------------------------------------


def _as_envs(envs) -> list:
    return [envs] if hasattr(envs, "datas") else list(envs)


class ProcessRenderFarm:
    """Frames of several NativeEnvs (one per task, or a single env) drawn by `procs` worker
    processes (see the module docstring). `render(envs)`: the frames of every env of every
    batch, concatenated, uint8 [N, size, size, 3]; `which` (flat indices into that
    concatenation) draws only those. `mujoco_gl`: the workers' MUJOCO_GL (default: this
    process's). `timeout`: seconds the workers may take to start, and to answer a render.
    Attributes: names and sizes (the tasks and batch sizes it draws), shares (each worker's
    [start, stop) of the flat env list), pids, gl_renderers (each worker's GL_RENDERER),
    worker_seconds (each worker's time in the last render)."""

    def __init__(
        self,
        envs,
        procs: int,
        size: int = 224,
        camera: str = "corner2",
        effects: bool = False,
        tiled: bool = True,
        *,
        timeout: float = 300.0,
        mujoco_gl: str | None = None,
    ):
        self._closed, self._lock, self._seq = True, threading.Lock(), 0
        self._procs, self._conns, self._blocks, self._in, self._out = [], [], [], None, None
        import mujoco

        envs = _as_envs(envs)
        if not envs:
            raise ValueError("no envs to render")
        if procs < 1:
            raise ValueError(f"procs must be >= 1, got {procs}")
        self.size, self.camera, self.timeout = size, camera, timeout
        self.names = [e.name for e in envs]
        self.sizes = [e.num_envs for e in envs]
        self._models = [e.base_model for e in envs]
        for e in envs:
            m = e.base_model
            if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
                raise ValueError(f"{e.name}: the model has no camera {camera!r}")
            if m.ntendon or m.nskin or m.nflex:  # drawn from fields the farm does not send
                raise ValueError(f"{e.name}: models with tendons, skins or flexes are not supported")
        # the input block's layout: per task and field [num_envs, ...] float64
        layouts, off = [], 0
        for e in envs:
            lay = {}
            for f in DRAWN_FIELDS:
                shape = tuple(getattr(e.datas[0], f).shape)
                lay[f] = (off, shape)
                off += 8 * e.num_envs * int(np.prod(shape))
            layouts.append(lay)
        total = sum(self.sizes)
        self.procs = min(procs, total)
        shares = np.array_split(np.arange(total), self.procs)
        self.shares = [(int(s[0]), int(s[-1]) + 1) for s in shares]
        starts = np.cumsum([0] + self.sizes)
        gl = mujoco_gl if mujoco_gl is not None else os.environ.get("MUJOCO_GL")
        self.mujoco_gl = gl or "<unset>"
        self._stage = ["start"] * self.procs  # each worker's last reported stage
        self._closed = False
        _OPEN.add(self)
        try:
            self._blocks = [
                shared_memory.SharedMemory(create=True, size=max(off, 8)),
                shared_memory.SharedMemory(create=True, size=total * size * size * 3),
            ]
            self._in = [
                {
                    f: np.ndarray((e.num_envs, *shape), np.float64, buffer=self._blocks[0].buf, offset=o)
                    for f, (o, shape) in lay.items()
                }
                for e, lay in zip(envs, layouts)
            ]
            self._out = np.ndarray((total, size, size, 3), np.uint8, buffer=self._blocks[1].buf)
            ctx = get_context("spawn")
            env = {"JAX_PLATFORMS": "cpu"}
            if mujoco_gl is not None:  # and the PyOpenGL platform that mujoco picks for it
                env.update(MUJOCO_GL=mujoco_gl, PYOPENGL_PLATFORM=None)
            pickled = {}
            for w, (a, b) in enumerate(self.shares):
                jobs = []
                for k, e in enumerate(envs):
                    lo, hi = max(a, starts[k]), min(b, starts[k + 1])
                    if lo >= hi:
                        continue
                    model = None
                    if e.own_model:  # a model of its own, not the task's shipped one: sent as it is
                        if k not in pickled:
                            import pickle

                            pickled[k] = pickle.dumps(e.base_model)
                        model = pickled[k]
                    jobs.append(
                        dict(
                            name=e.name,
                            xml_path=e.task.xml_path,
                            model=model,
                            num_envs=e.num_envs,
                            i0=int(lo - starts[k]),
                            i1=int(hi - starts[k]),
                            g0=int(lo),
                            layout=layouts[k],
                        )
                    )
                mine, theirs = ctx.Pipe()
                p = ctx.Process(
                    target=_worker,
                    name=f"render-worker-{w}",
                    daemon=True,
                    args=(
                        w,
                        jobs,
                        self._blocks[0].name,
                        self._blocks[1].name,
                        total,
                        size,
                        camera,
                        effects,
                        tiled,
                        theirs,
                        env,
                    ),
                )
                with _environ(env):
                    p.start()
                theirs.close()
                self._procs.append(p)
                self._conns.append(mine)
            info = self._wait(range(self.procs), "ready", timeout)
        except BaseException:
            self.close()
            raise
        self.pids = [p.pid for p in self._procs]
        self.gl_renderers = [info[w][0].get("gl_renderer") for w in range(self.procs)]
        self.worker_seconds = [0.0] * self.procs  # each worker's time in the last render

    # --- messages -----------------------------------------------------------------------------
    def _fail(self, msg: str):
        self.close()
        raise RuntimeError(msg)

    def _wait(self, workers, want: str, timeout: float, seq=None) -> dict:
        """Each worker's `want` answer (its payload), or one RuntimeError: a worker's error,
        its death, or no answer within `timeout` s."""
        pending, got = set(workers), {}
        deadline = time.monotonic() + timeout
        while pending:
            left = deadline - time.monotonic()
            if left <= 0:
                ws = sorted(pending)
                stages = sorted({self._stage[w] for w in ws})
                self._fail(
                    f"render worker(s) {ws} gave no answer within {timeout:g} s (stage: "
                    f"{'/'.join(stages)}; MUJOCO_GL={self.mujoco_gl})"
                )
            objs = [self._conns[w] for w in pending] + [self._procs[w].sentinel for w in pending]
            mp_connection.wait(objs, timeout=min(left, 1.0))
            for w in sorted(pending):
                conn, dead = self._conns[w], False
                while not dead and conn.poll():
                    try:
                        msg = conn.recv()
                    except (EOFError, OSError):
                        dead = True
                        break
                    if msg[0] == "stage":
                        self._stage[w] = msg[1]
                    elif msg[0] == "error":
                        failed = sum(1 for v in pending if v != w and self._procs[v].exitcode not in (None, 0))
                        self._fail(msg[2] + (f" (and {failed} more worker(s) stopped)" if failed else ""))
                    elif msg[0] == want and (seq is None or msg[1] == seq):
                        got[w] = msg[1:]
                        pending.discard(w)
                        break
                if w in pending and (dead or self._procs[w].exitcode is not None):
                    self._procs[w].join(1.0)
                    stage = self._stage[w]
                    hint = (
                        "; it stopped before its first message: while Python started or re-imported "
                        "this program's __main__ module (as 'spawn' does), where an `import mujoco` fails "
                        "if MUJOCO_GL is invalid or its GL library is missing"
                        if stage == "start"
                        else ""
                    )
                    self._fail(
                        f"render worker {w} (pid {self._procs[w].pid}) {_exit_text(self._procs[w].exitcode)} "
                        f"(stage: {stage}; MUJOCO_GL={self.mujoco_gl}){hint}; its stderr above has the "
                        "traceback or native stack"
                    )
        return got

    # --- the API ------------------------------------------------------------------------------
    def render(self, envs, which=None) -> np.ndarray:
        """Frames of all envs (or of the flat indices in `which`), uint8 [N, size, size, 3]."""
        envs = _as_envs(envs)
        with self._lock:
            if self._closed:
                raise RuntimeError("this ProcessRenderFarm is closed (close() was called or a worker failed)")
            if [e.name for e in envs] != self.names or [e.num_envs for e in envs] != self.sizes:
                raise ValueError(
                    f"the farm draws {list(zip(self.names, self.sizes))} (task, envs), got "
                    f"{[(e.name, e.num_envs) for e in envs]}"
                )
            for e, m in zip(envs, self._models):
                if e.base_model is not m:
                    raise ValueError(f"{e.name}: the env's model is not the one the farm was built for")
            total = self._out.shape[0]
            idx = None
            if which is not None:
                idx = np.asarray(which, np.int64).reshape(-1)
                if idx.size and (idx.min() < 0 or idx.max() >= total):
                    raise IndexError(f"which: indices must be in [0, {total}), got {idx.min()}..{idx.max()}")
                if not idx.size:
                    return np.zeros((0, self.size, self.size, 3), np.uint8)
            for e, rows in zip(envs, self._in):
                for f, view in rows.items():
                    np.stack([getattr(d, f) for d in e.datas], out=view)
            self._seq += 1
            todo = []
            for w, (a, b) in enumerate(self.shares):
                mine = None if idx is None else idx[(idx >= a) & (idx < b)]
                if mine is not None and not len(mine):
                    continue
                self._stage[w] = "render"
                try:
                    self._conns[w].send(("render", self._seq, None if mine is None else mine.tolist()))
                except (OSError, ValueError):  # its end of the pipe is gone: _wait says why
                    pass
                todo.append(w)
            got = self._wait(todo, "done", self.timeout, seq=self._seq)
            self.worker_seconds = [got[w][1] if w in got else 0.0 for w in range(self.procs)]
            return self._out.copy() if idx is None else self._out[idx]

    def close(self):
        """Stop the workers and free the shared memory (idempotent)."""
        self._closed = True
        _OPEN.discard(self)
        procs, conns, blocks = getattr(self, "_procs", []), getattr(self, "_conns", []), getattr(self, "_blocks", [])
        self._procs, self._conns, self._blocks = [], [], []
        self._in = self._out = None  # drop the views before closing the blocks
        for c in conns:
            try:
                c.send(("close",))
            except Exception:  # noqa: BLE001 (already gone)
                pass
        deadline = time.monotonic() + 10.0
        for p in procs:
            p.join(max(0.0, deadline - time.monotonic()))
        for p in procs:
            if p.exitcode is None:
                p.terminate()
                p.join(5.0)
            if p.exitcode is None:
                p.kill()
                p.join(5.0)
        for c in conns:
            c.close()
        for b in blocks:
            try:
                b.close()
            except Exception:  # noqa: BLE001
                pass
            try:
                b.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 (best effort, e.g. at interpreter exit)
            pass
