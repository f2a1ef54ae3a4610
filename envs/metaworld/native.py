"""The native backend: a batch of one task's envs stepped by the MuJoCo C library on CPU
threads, with observation, reward and success from the same pure functions as MJX.

    env = make("pick-place-v3", 64)              # envs.metaworld.make: a NativeEnv
    state = env.reset(rand_vecs)                 # float [64, R] task variations
    state = env.step(state, actions)             # float [64, 4]
    frames, state = env.render(state)            # uint8 [64, 224, 224, 3], MuJoCo's OpenGL
    env.close()

The physics state lives in the env's MjData objects (one MjModel per thread; the body and
site positions a reset edits are kept per env); `MetaWorldState` carries everything else, so the
evaluators and the collector treat this backend and MJX alike. A done env is not
stepped. Threads split the batch: MuJoCo releases the GIL inside mj_step/mj_forward, so the
workers run only those calls and everything else per step (actions in, snapshot out) runs
vectorised on the calling thread.

`render` draws the MjData as the last reset or step left them (render.py: the tiled
OpenGL path, a GL context per render thread; or, with `render_procs`, a
render_procs.ProcessRenderFarm of that many worker processes), made on first use and
freed by `close`. A GL context is current in one thread: render and close on one thread.
"""

from __future__ import annotations

import copy
import functools
import os
from concurrent.futures import ThreadPoolExecutor

import jax
import mujoco
import numpy as np

from . import tasks as task_lib
from .env import Capabilities, MetaWorldState, initial_state, transition
from .render import CAMERA, FRAME_SIZE
from .sim import FRAME_SKIP, MOCAP_QUAT, Index, NativeSim, Phys, load_model, touch_forces_native
from .task import ACTION_DIM, ACTION_SCALE, MAX_PATH_LENGTH


@functools.cache
def _loaded(task_name: str):
    """The task object and its model, shared by every env of the task (so the jitted
    functions below, which close over the task, compile once per task and batch size)."""
    task = task_lib.make(task_name)
    base = load_model(task.xml_path)
    task.index = Index.from_model(base, task.touch_geoms)
    return task, base


def on_cpu(fn):
    """fn run on the host's first CPU device whatever JAX's default device is. NativeEnv is
    the CPU backend: its physics snapshot is built on the host and read back there every
    step. Where the default is a GPU (the GPU machine), its jitted obs/reward/success
    functions would otherwise compile for the card and, on every step of every task's small
    batch, copy the snapshot in, launch a few dozen tiny kernels and wait to copy the state
    out (eval.metaworld over ML45 does that 45 times a step)."""

    @functools.wraps(fn)
    def run(*args):
        with jax.default_device(_host_cpu()):
            return fn(*args)

    return run


@functools.cache
def _host_cpu():
    return jax.devices("cpu")[0]


@functools.cache
def _jitted(task_name: str, goal_observable: bool, stop_on_success: bool, max_steps: int):
    task, _ = _loaded(task_name)
    init = jax.jit(jax.vmap(functools.partial(initial_state, task, goal_observable=goal_observable)))
    step = jax.jit(
        jax.vmap(
            functools.partial(
                transition, task, goal_observable=goal_observable, stop_on_success=stop_on_success, max_steps=max_steps
            )
        )
    )
    return on_cpu(init), on_cpu(step)


def _check_same_layout(name: str, a: Index, model: mujoco.MjModel) -> None:
    """The jitted obs/reward functions read ids from the shipped model's Index `a`: a
    replacement model must have every one of them at the same place."""
    try:
        b = Index.from_model(model, a.touch_geoms)
    except ValueError as e:
        raise ValueError(f"{name}: the given model does not fit the task: {e}") from e
    for field in ("nq", "nv"):
        if getattr(a, field) != getattr(b, field):
            raise ValueError(
                f"{name}: the given model's {field} is {getattr(b, field)}, the task's is {getattr(a, field)}"
            )
    for field in ("body", "site", "geom", "joint_qpos", "joint_dof"):
        ta, tb = getattr(a, field), getattr(b, field)
        moved = [k for k, v in ta.items() if tb.get(k) != v]
        if moved:
            raise ValueError(f"{name}: the given model moves or lacks {field} {moved[:5]} of the task's model")


# The physics snapshot the jitted obs/reward functions read, copied per env from its MjData
# after every step or reset (touch, the pad forces, is computed apart: _touch).
_FIELDS = ("qpos", "qvel", "xpos", "xquat", "xmat", "site_xpos", "site_xmat", "geom_xpos", "geom_xmat", "mocap_pos")
_BASE = -1  # a model-content key: the base model's body and site positions (see NativeEnv._key)


def _stack(consts: list) -> dict:
    """Per-env consts (dicts of arrays) stacked along a new leading batch axis, float64."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x, np.float64) for x in xs]), *consts)


def _cpus() -> int:
    """The CPUs this process may run on (a container's or taskset's share, where os.cpu_count
    counts the host's)."""
    if hasattr(os, "sched_getaffinity"):  # Linux
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


class NativeEnv:
    backend = "native"
    capabilities = Capabilities(
        renderer="opengl",
        threads=True,
        lanes=True,
        pure_jax=False,
        per_env=False,
        compile_ahead=False,
        shipped_models=True,
    )

    @staticmethod
    def unavailable() -> str | None:
        """None where this backend can run here (always: MuJoCo C is a dependency)."""
        return None

    def __init__(
        self,
        task_name: str,
        num_envs: int,
        *,
        goal_observable: bool = True,
        stop_on_success: bool = True,
        threads: int | None = None,
        max_steps: int = MAX_PATH_LENGTH,
        model: mujoco.MjModel | None = None,
        render_size: int = FRAME_SIZE,
        camera: str = CAMERA,
        render_threads: int | None = None,
        render_procs: int = 0,
    ):
        """`model`: step this MjModel instead of the task's shipped one, e.g. the MJX-adapted
        geometry (mjx_model.adapt_for_mjx) or other solver settings; it must keep the shipped
        model's bodies, sites, geoms and joints at the same ids.
        `threads`: default, the CPUs this process may run on.
        `render_size`, `camera`: the frames of `render`; `render_threads` (default: as many
        as the physics threads) draw them in this process, or `render_procs` > 0 worker
        processes do (the GPU machine's fast path: render_procs.py)."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        render_counts = dict(render_size=(render_size, 1), render_procs=(render_procs, 0))
        if render_threads is not None:
            render_counts["render_threads"] = (render_threads, 1)
        for what, (v, least) in render_counts.items():
            if not isinstance(v, int) or v < least:
                raise ValueError(f"{what} must be an int >= {least}, got {v!r}")
        name = task_lib.make(task_name).name  # unknown / unported names: a clear error
        self.task, base = _loaded(name)
        if model is not None:
            _check_same_layout(name, self.task.index, model)
            base = model
        if mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            cameras = sorted(base.camera(i).name for i in range(base.ncam))
            raise ValueError(f"unknown camera {camera!r} for {name}; cameras: {', '.join(cameras)}")
        self.render_size, self.camera, self.render_procs = render_size, camera, render_procs
        self._renderer = None
        self.name = name
        self.base_model = base
        self.own_model = model is not None  # else base is the task's shipped model, shared by its envs
        self.num_envs = num_envs
        self.goal_observable, self.stop_on_success, self.max_steps = goal_observable, stop_on_success, max_steps
        self.mocap_low, self.mocap_high = self.task.mocap_bounds
        self.threads = max(1, min(threads or _cpus(), num_envs))
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self.render_threads = render_threads or self.threads
        # Thread t steps the envs of chunk t, always with model t (so no two threads share a
        # model); chunk t is one pool task, so one thread at a time uses it.
        self._chunks = np.array_split(np.arange(num_envs), self.threads)
        # One MjModel per thread (a model is ~20 MB with its meshes), not per env: the only
        # fields a reset edits are body_pos and site_pos, kept per env and written into the
        # thread's model before each env's physics.
        self._thread_models = [copy.copy(base) for _ in range(self.threads)]
        self._model_of = np.zeros(num_envs, int)
        for t, chunk in enumerate(self._chunks):
            self._model_of[chunk] = t
        self._body_pos = np.repeat(base.body_pos[None], num_envs, 0)
        self._site_pos = np.repeat(base.site_pos[None], num_envs, 0)
        # Which body/site positions each thread model holds (an env's key: _BASE when they are
        # the base model's, else the env's index), so that envs whose reset edits no position,
        # and a thread's run of one env, skip rewriting them. None: unknown.
        self._key = [_BASE] * num_envs
        self._holds: list[int | None] = [_BASE] * self.threads
        self.datas = [mujoco.MjData(base) for _ in range(num_envs)]
        touch = self.task.touch_geoms
        self._pad_ids = np.array(
            [self.task.index.geom[g] for g in ("leftpad_geom", "rightpad_geom")] if touch else [], int
        )
        self._touch_ids = np.array([self.task.index.geom[g] for g in touch], int)
        self._buf = self._alloc(base)
        self._init, self._transition = _jitted(name, goal_observable, stop_on_success, max_steps)

    # --- batch buffers of the physics snapshot ---------------------------------------------
    # Each step and reset replaces these arrays rather than writing into them, so the ones
    # handed to the jitted functions (Phys) are never changed afterwards and need no copy.
    def _alloc(self, m) -> dict[str, np.ndarray]:
        n = self.num_envs
        shapes = dict(
            qpos=(m.nq,),
            qvel=(m.nv,),
            xpos=(m.nbody, 3),
            xquat=(m.nbody, 4),
            xmat=(m.nbody, 9),
            site_xpos=(m.nsite, 3),
            site_xmat=(m.nsite, 9),
            geom_xpos=(m.ngeom, 3),
            geom_xmat=(m.ngeom, 9),
            mocap_pos=(m.nmocap, 3),
            touch=(2, len(self.task.touch_geoms)),
        )
        return {k: np.zeros((n, *s)) for k, s in shapes.items()}

    def _gather(self, idx: np.ndarray):
        """Copy envs idx's snapshot into the batch buffers, on the calling thread after the
        physics: one array build per field over the envs (np.array of the list; np.stack
        costs twice that), not an indexed copy per env and field as each worker used to do
        while holding the GIL."""
        ds = [self.datas[i] for i in idx.tolist()]
        new = {f: np.array([getattr(d, f) for d in ds]) for f in _FIELDS}
        new["touch"] = self._touch(ds)
        for f, v in new.items():
            if len(idx) == self.num_envs:
                self._buf[f] = v
            else:  # done envs keep their last snapshot
                b = self._buf[f].copy()
                b[idx] = v
                self._buf[f] = b

    def _touch(self, ds: list) -> np.ndarray:
        """touch_forces_native of each data in ds. Most envs have no contact between a pad
        and a touch geom (their forces are 0.0, as the function would sum nothing): one
        vectorised test over all contacts finds the rest, and only those run the function
        (so its numbers, summation order included, are the ones it gives)."""
        out = np.zeros((len(ds), 2, len(self._touch_ids)))
        if not len(self._touch_ids):
            return out
        ncon = np.array([d.ncon for d in ds])
        some = np.flatnonzero(ncon)
        if not len(some):
            return out
        geom = np.concatenate([ds[j].contact.geom[: ncon[j]] for j in some])  # [contacts, 2]
        pair = np.isin(geom, self._pad_ids).any(1) & np.isin(geom, self._touch_ids).any(1)
        for j in np.unique(np.repeat(some, ncon[some])[pair]):
            out[j] = touch_forces_native(None, ds[j], self.task.index)
        return out

    def model(self, i: int) -> mujoco.MjModel:
        """Env i's model: its thread's MjModel with env i's body and site positions."""
        t = int(self._model_of[i])
        m = self._thread_models[t]
        if self._holds[t] != self._key[i]:  # None (unknown) too
            m.body_pos[:] = self._body_pos[i]
            m.site_pos[:] = self._site_pos[i]
            self._holds[t] = self._key[i]
        return m

    def _phys(self) -> Phys:
        return Phys(**self._buf)

    def _map(self, fn, chunks):
        """fn(t, envs) for each thread's chunk (envs: an index array), on the pool."""
        work = [(t, c) for t, c in enumerate(chunks) if len(c)]
        if self._pool is None or len(work) < 2:
            for t, c in work:
                fn(t, c)
        else:
            list(self._pool.map(lambda w: fn(*w), work))

    # --- the env API ---------------------------------------------------------------------
    def reset(self, rand_vecs) -> MetaWorldState:
        rand_vecs = self._check_rand_vecs(rand_vecs)
        consts = self._reset_physics(rand_vecs, np.ones(self.num_envs, bool))
        self._gather(np.arange(self.num_envs))
        return self._init(self._phys(), _stack(consts))

    def reset_where(self, mask, state: MetaWorldState, rand_vecs) -> MetaWorldState:
        """The envs where `mask` (bool [num_envs]) start new episodes from their rows of
        `rand_vecs`; the others carry on from `state` untouched (a Gymnasium vector env's
        auto-reset of the episodes that ended)."""
        rand_vecs = self._check_rand_vecs(rand_vecs)
        mask = np.asarray(mask, bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"{self.name}: mask must have shape {(self.num_envs,)}, got {mask.shape}")
        if mask.all():
            return self.reset(rand_vecs)
        if not mask.any():
            return state
        consts = self._reset_physics(rand_vecs, mask)
        self._gather(np.flatnonzero(mask))
        # the kept envs' initial states are computed and dropped: their consts only fill the batch
        fill = consts[int(np.flatnonzero(mask)[0])]
        fresh = self._init(self._phys(), _stack([c if c is not None else fill for c in consts]))

        def pick(new, old):
            return np.where(mask.reshape((-1,) + (1,) * (np.ndim(old) - 1)), new, old)

        return jax.tree.map(pick, fresh, state)

    def _check_rand_vecs(self, rand_vecs) -> np.ndarray:
        rand_vecs = np.asarray(rand_vecs, np.float64)
        expect = (self.num_envs, len(self.task.reset_low))
        if rand_vecs.shape != expect:
            raise ValueError(f"{self.name}: rand_vecs must have shape {expect}, got {rand_vecs.shape}")
        return rand_vecs

    def _reset_physics(self, rand_vecs: np.ndarray, mask: np.ndarray) -> list:
        """Runs the task's reset on the MjData of the envs in `mask`; their consts (None elsewhere)."""
        consts = [None] * self.num_envs

        # The task's reset is Python around ~250 hand-reset physics steps per env, so unlike a
        # step it gains from running whole on the threads.
        def chunk(t, envs):
            for i in envs.tolist():
                self._body_pos[i] = self.base_model.body_pos
                self._site_pos[i] = self.base_model.site_pos
                self._holds[t] = None  # the reset edits the model in place
                m, d = self.model(i), self.datas[i]
                mujoco.mj_resetData(m, d)
                _, consts[i] = self.task.reset(NativeSim(m, d, self.task.index), rand_vecs[i])
                self._body_pos[i] = m.body_pos
                self._site_pos[i] = m.site_pos
                same = np.array_equal(m.body_pos, self.base_model.body_pos) and np.array_equal(
                    m.site_pos, self.base_model.site_pos
                )
                self._key[i] = self._holds[t] = _BASE if same else i

        self._map(chunk, [c[mask[c]] for c in self._chunks])
        return consts

    def step(self, state: MetaWorldState, actions) -> MetaWorldState:
        actions = np.asarray(actions, np.float32)
        if actions.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(f"{self.name}: actions must have shape {(self.num_envs, ACTION_DIM)}, got {actions.shape}")
        done = np.asarray(state.done)
        # SawyerXYZEnv.set_xyz_action for every env at once: the float32 delta (as upstream
        # computes it) added to the float64 mocap position, clipped to the mocap box. The
        # buffer holds each env's mocap position as of its last step or reset.
        delta = np.clip(actions[:, :3], -1, 1) * ACTION_SCALE
        mocap = np.clip(self._buf["mocap_pos"][:, 0] + delta, self.mocap_low, self.mocap_high)
        ctrl = np.stack([actions[:, 3], -actions[:, 3]], 1).astype(np.float64)  # gripper r, l
        live = np.flatnonzero(~done)  # a done env is not stepped

        # Everything but the C physics runs here, on this thread, before and after the
        # parallel part: the workers then hold the GIL only to enter mj_step/mj_forward (and
        # to swap an env's body/site positions into their model), so they scale with cores
        # instead of queueing for the GIL between envs.
        for d, pos, c in zip([self.datas[i] for i in live.tolist()], mocap[live], ctrl[live]):
            d.mocap_pos[0] = pos
            d.mocap_quat[0] = MOCAP_QUAT
            d.ctrl[:2] = c

        def physics(t, envs):
            for i in envs.tolist():
                m, d = self.model(i), self.datas[i]
                mujoco.mj_step(m, d, nstep=FRAME_SKIP)
                mujoco.mj_forward(m, d)

        self._map(physics, [c[~done[c]] for c in self._chunks])
        if len(live):
            self._gather(live)
        return self._transition(self._phys(), state, actions)

    def renderer(self):
        """What draws this batch, made on first use: a render_procs.ProcessRenderFarm of
        `render_procs` workers, else a render.Renderer on `render_threads` threads. Both draw
        with `render(env)`."""
        if self._renderer is None:
            if self.render_procs > 0:
                from .render_procs import ProcessRenderFarm

                self._renderer = ProcessRenderFarm([self], self.render_procs, self.render_size, self.camera)
            else:
                from .render import Renderer

                self._renderer = Renderer(self, self.render_size, self.camera, threads=self.render_threads)
        return self._renderer

    def render(self, state: MetaWorldState):
        """(frames uint8 [num_envs, render_size, render_size, 3], state): the envs' physics as
        the last reset or step left it, which is `state`'s; the state comes back as it is."""
        return self.renderer().render(self), state

    def close(self):
        """Frees the renderer (GL contexts, or the farm's processes and shared memory) and the
        physics threads; idempotent."""
        if self._renderer is not None:
            renderer, self._renderer = self._renderer, None
            renderer.close()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
