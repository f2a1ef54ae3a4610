"""The MJX backend: a batch of one task's envs stepped by MJX (`impl='jax'`) on the
accelerator, behind NativeEnv's API, with the physics inside the state.

    env = MjxEnv("pick-place-v3", num_envs=4096)
    state = env.reset(rand_vecs)                 # float [4096, R] task variations
    state = env.step(state, actions)             # float [4096, 4]

`MjxSim` is the functional twin of sim.NativeSim (every op returns a new MjxSim,
`xp = jax.numpy`), so a task's `reset` runs unchanged on it. It carries the MJX model,
one env's mjx.Data and that env's model overrides `body_pos` / `site_pos` (the only model
fields Meta-World's resets edit). `MjxEnv.reset_one` / `step_one` are pure per-env
functions, jit(vmap)-ed by `reset` / `step`; `MjxState` is a MetaWorldState with the
physics (data, body_pos, site_pos) as extra fields. The model is adapted for MJX by
mjx_model.adapt_for_mjx (docs/metaworld_mjx.md); float32 is MJX's default precision.
Constructing an MjxEnv swaps MJX's elliptic-cone Newton Hessian for mjx_solver's (the same
matrix without a dense nefc x nefc intermediate; `mjx_solver.install`); importing this
module does not. MJX's JAX route has no renderer: `render` says which backends draw.

MjxEnv's construction is split so that warp_backend.WarpEnv reuses it: `_physics_model`
(the MjModel stepped) and `_device_model` (the MJX model and a Data) are what differ.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from . import mjx_solver
from . import tasks as task_lib
from .env import Capabilities, MetaWorldState, initial_state, transition
from .mjx_model import MjxOptions, adapt_for_mjx
from .sim import FRAME_SKIP, HAND_RESET_STEPS, MOCAP_QUAT, Index, Phys, View
from .task import ACTION_DIM, ACTION_SCALE, MAX_PATH_LENGTH


def _touch_ids(index: Index):
    pads = np.array([index.geom["leftpad_geom"], index.geom["rightpad_geom"]])
    geoms = np.array([index.geom[g] for g in index.touch_geoms], dtype=np.int64)
    return pads, geoms


def touch_forces_mjx(d: mjx.Data, index: Index):
    """[2, T] summed efc_force of pad-geom contacts, as sim.touch_forces_native. MJX keeps a
    slot per possible contact; an inactive slot (dist >= margin) has a zeroed constraint
    row, so its efc_force is 0 and it adds nothing."""
    if not index.touch_geoms:
        return jnp.zeros((2, 0), jnp.float32)
    pads, geoms = _touch_ids(index)
    g1, g2 = d.contact.geom1, d.contact.geom2
    if g1.shape[0] == 0:
        return jnp.zeros((2, len(geoms)), jnp.float32)
    force = d.efc_force[d.contact.efc_address]
    has_pad = (g1[None] == pads[:, None]) | (g2[None] == pads[:, None])  # [2, C]
    has_geom = (g1[None] == geoms[:, None]) | (g2[None] == geoms[:, None])  # [T, C]
    sel = has_pad[:, None, :] & has_geom[None, :, :]  # [2, T, C]
    return jnp.sum(jnp.where(sel, force[None, None, :], 0.0), axis=-1)


def phys_of_data(d, touch) -> Phys:
    """Phys of one env's MJX Data (either route's, inside vmap) with its touch forces given."""
    nb, ns, ng = d.xpos.shape[0], d.site_xpos.shape[0], d.geom_xpos.shape[0]
    return Phys(
        qpos=d.qpos,
        qvel=d.qvel,
        xpos=d.xpos,
        xquat=d.xquat,
        xmat=d.xmat.reshape(nb, 9),
        site_xpos=d.site_xpos,
        site_xmat=d.site_xmat.reshape(ns, 9),
        geom_xpos=d.geom_xpos,
        geom_xmat=d.geom_xmat.reshape(ng, 9),
        mocap_pos=d.mocap_pos,
        touch=touch,
    )


def phys_mjx(d: mjx.Data, index: Index) -> Phys:
    return phys_of_data(d, touch_forces_mjx(d, index))


@struct.dataclass
class MjxSim:
    """The Sim ops (sim.py) on one env's mjx.Data; functional: `sim = sim.op(...)`."""

    model: Any  # mjx.Model (shared by all envs; closed over, not batched)
    data: Any  # mjx.Data
    body_pos: Any  # [nbody, 3] this env's model.body_pos
    site_pos: Any  # [nsite, 3] this env's model.site_pos
    index: Index = struct.field(pytree_node=False)

    xp = jnp

    def _m(self):
        return self.model.replace(body_pos=self.body_pos, site_pos=self.site_pos)

    def view(self) -> View:
        return View(phys_mjx(self.data, self.index), self.index, jnp)

    def set_body_pos(self, name, pos):
        return self.replace(body_pos=self.body_pos.at[self.index.body[name]].set(jnp.asarray(pos, self.body_pos.dtype)))

    def set_site_pos(self, name, pos):
        return self.replace(site_pos=self.site_pos.at[self.index.site[name]].set(jnp.asarray(pos, self.site_pos.dtype)))

    def body_pos_model(self, name):
        return self.body_pos[self.index.body[name]]

    def site_pos_model(self, name):
        return self.site_pos[self.index.site[name]]

    def set_state(self, qpos, qvel):
        d = self.data.replace(
            qpos=jnp.asarray(qpos, self.data.qpos.dtype), qvel=jnp.asarray(qvel, self.data.qvel.dtype)
        )
        return self.replace(data=mjx.forward(self._m(), d))

    def forward(self):
        return self.replace(data=mjx.forward(self._m(), self.data))

    def write_qpos(self, qpos):
        """data.qpos = qpos without a forward (NativeSim.write_qpos; the window resets)."""
        return self.replace(data=self.data.replace(qpos=jnp.asarray(qpos, self.data.qpos.dtype)))

    def simulate(self, ctrl, n_frames=FRAME_SKIP):
        m = self._m()
        d = self.data.replace(ctrl=jnp.asarray(ctrl, self.data.ctrl.dtype))
        d, _ = jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=n_frames)
        return self.replace(data=d)

    def set_mocap(self, pos, quat=MOCAP_QUAT):
        d = self.data
        return self.replace(
            data=d.replace(
                mocap_pos=d.mocap_pos.at[0].set(jnp.asarray(pos, d.mocap_pos.dtype)),
                mocap_quat=d.mocap_quat.at[0].set(jnp.asarray(quat, d.mocap_quat.dtype)),
            )
        )

    def reset_hand(self, hand_init_pos, steps: int = HAND_RESET_STEPS):
        """SawyerXYZEnv._reset_hand: hold the mocap at the start pose, gripper open."""
        ctrl = jnp.array([-1.0, 1.0])
        return jax.lax.fori_loop(0, steps, lambda _, s: s.set_mocap(hand_init_pos).simulate(ctrl), self)

    @property
    def qpos(self):
        return self.data.qpos

    @property
    def qvel(self):
        return self.data.qvel


@struct.dataclass
class MjxState(MetaWorldState):
    """A MetaWorldState with the env's physics: data (mjx.Data), body_pos, site_pos."""

    data: Any = None
    body_pos: Any = None
    site_pos: Any = None

    def base(self) -> MetaWorldState:
        return MetaWorldState(**{f: getattr(self, f) for f in _BASE_FIELDS})

    @classmethod
    def wrap(cls, st: MetaWorldState, sim: MjxSim) -> MjxState:
        return cls(
            **{f: getattr(st, f) for f in _BASE_FIELDS}, data=sim.data, body_pos=sim.body_pos, site_pos=sim.site_pos
        )


_BASE_FIELDS = tuple(f.name for f in MetaWorldState.__dataclass_fields__.values())


# MjxOptions' fields: MjxEnv (and so make(backend="mjx")) takes each as a keyword argument too
ADAPT_OPTIONS = tuple(f.name for f in dataclasses.fields(MjxOptions))


class MjxEnv:
    """A batch of one task's envs on MJX's JAX route (see the module doc). `options` (or any
    of its fields as keyword arguments, e.g. `cone="pyramidal"`): how the model is adapted
    for MJX (mjx_model.MjxOptions); None where a subclass steps the shipped model (WarpEnv)."""

    backend = "mjx"
    capabilities = Capabilities(
        renderer=None,
        threads=False,
        lanes=False,
        pure_jax=True,
        per_env=True,
        compile_ahead=False,
        shipped_models=False,
    )
    KEYWORD_OPTIONS = ADAPT_OPTIONS  # what **adapt_options takes (envs.metaworld.backend_options)

    def __init__(
        self,
        task_name: str,
        num_envs: int,
        *,
        goal_observable: bool = True,
        stop_on_success: bool = True,
        max_steps: int = MAX_PATH_LENGTH,
        options: MjxOptions | None = MjxOptions(),
        **adapt_options,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if adapt_options:
            unknown = sorted(set(adapt_options) - set(ADAPT_OPTIONS))
            if unknown:
                raise ValueError(
                    f"{type(self).__name__}: unknown option {unknown[0]!r}; the adaptation's options: "
                    f"{', '.join(ADAPT_OPTIONS)}"
                )
            options = dataclasses.replace(options or MjxOptions(), **adapt_options)
        self.task = task_lib.make(task_name)
        self.name = self.task.name
        self.options = options
        self.model = self._physics_model()
        self.task.index = Index.from_model(self.model, self.task.touch_geoms)
        self.mx, d0 = self._device_model(num_envs)
        mocap_body = np.nonzero(self.model.body_mocapid >= 0)[0]
        order = self.model.body_mocapid[mocap_body]
        mpos, mquat = np.zeros((self.model.nmocap, 3)), np.zeros((self.model.nmocap, 4))
        mpos[order], mquat[order] = self.model.body_pos[mocap_body], self.model.body_quat[mocap_body]
        # mj_resetData puts the mocap bodies at their model pose; mjx.make_data leaves zeros
        self._data0 = d0.replace(
            mocap_pos=jnp.asarray(mpos, d0.mocap_pos.dtype), mocap_quat=jnp.asarray(mquat, d0.mocap_quat.dtype)
        )
        self.num_envs = num_envs
        self.goal_observable, self.stop_on_success, self.max_steps = goal_observable, stop_on_success, max_steps
        low, high = self.task.mocap_bounds
        self._low, self._high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
        self.reset_batch = jax.jit(self.batch_reset)
        self.step_batch = jax.jit(self.batch_step)

    @staticmethod
    def unavailable() -> str | None:
        """None where this backend can run here, else why not."""
        return None

    # --- what a subclass changes of the construction -------------------------------------
    def _physics_model(self) -> mujoco.MjModel:
        """The MjModel the envs step: the task's, adapted for MJX by `self.options`."""
        if not isinstance(self.options, MjxOptions):
            raise TypeError(f"options must be an mjx_model.MjxOptions, got {type(self.options).__name__}")
        return adapt_for_mjx(self.task.xml_path, self.task, self.options)

    def _device_model(self, num_envs: int):
        """(the MJX model, one env's initial Data) of self.model. The JAX route's solver gets
        mjx_solver's Newton Hessian here, before any of this env's functions is traced."""
        self.batched_elliptic_hessian = mjx_solver.install()
        mx = mjx.put_model(self.model)
        return mx, mjx.make_data(mx)

    def _sim(self, data, body_pos, site_pos) -> MjxSim:
        return MjxSim(model=self.mx, data=data, body_pos=body_pos, site_pos=site_pos, index=self.task.index)

    # --- the pure per-env functions ------------------------------------------------------
    def reset_one(self, rand_vec) -> MjxState:
        """One env's state after reset (its sim's view: on the Warp route, without touch forces,
        which a task's reset does not read)."""
        sim = self._sim(self._data0, self.mx.body_pos, self.mx.site_pos)
        sim, consts = self.task.reset(sim, jnp.asarray(rand_vec, jnp.float32))
        st = initial_state(self.task, sim.view().p, consts, goal_observable=self.goal_observable)
        return MjxState.wrap(st, sim)

    def _act(self, state: MjxState, a) -> MjxSim:
        """One env's physics after action `a`: SawyerXYZEnv.set_xyz_action (a float32 delta,
        the mocap clipped to the task's box) and the gripper, FRAME_SKIP steps, a forward."""
        sim = self._sim(state.data, state.body_pos, state.site_pos)
        delta = jnp.clip(a[:3], -1, 1) * ACTION_SCALE
        pos = sim.data.mocap_pos + delta[None]
        pos = pos.at[0].set(jnp.clip(pos[0], self._low, self._high))
        sim = sim.set_mocap(pos[0], MOCAP_QUAT)
        return sim.simulate(jnp.stack([a[3], -a[3]]), FRAME_SKIP).forward()

    def step_one(self, state: MjxState, action) -> MjxState:
        a = jnp.asarray(action, jnp.float32)
        sim = self._act(state, a)
        new = transition(
            self.task,
            phys_mjx(sim.data, self.task.index),
            state.base(),
            a,
            goal_observable=self.goal_observable,
            stop_on_success=self.stop_on_success,
            max_steps=self.max_steps,
        )
        new = MjxState.wrap(new, sim)
        # a done env is not stepped: its physics stays too (transition kept the rest)
        return jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)

    # the batch functions (pure; jitted by reset / step; the expert rollouts scan them)
    def batch_reset(self, rand_vecs) -> MjxState:
        return jax.vmap(self.reset_one)(rand_vecs)

    def batch_step(self, state: MjxState, actions) -> MjxState:
        return jax.vmap(self.step_one)(state, actions)

    # --- the env API ---------------------------------------------------------------------
    def reset(self, rand_vecs) -> MjxState:
        rand_vecs = jnp.asarray(np.asarray(rand_vecs), jnp.float32)
        expect = (self.num_envs, len(self.task.reset_low))
        if rand_vecs.shape != expect:
            raise ValueError(f"{self.name}: rand_vecs must have shape {expect}, got {rand_vecs.shape}")
        return self.reset_batch(rand_vecs)

    def step(self, state: MjxState, actions) -> MjxState:
        actions = jnp.asarray(actions, jnp.float32)
        if actions.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(f"{self.name}: actions must have shape {(self.num_envs, ACTION_DIM)}, got {actions.shape}")
        return self.step_batch(state, actions)

    def renderer(self):
        raise NotImplementedError(
            f"{self.name}: backend {self.backend!r} (MJX's JAX route) has no renderer; frames "
            "come from backend 'native' (OpenGL) or 'warp' (MuJoCo Warp's ray caster)"
        )

    def render(self, state: MjxState):
        """(frames, state) of the batch from the backend's renderer (the Warp route's); this
        route has none, and says so."""
        return self.renderer().render(state)

    def close(self):
        """Nothing to free: the batch's arrays go with the env."""


def expert_chunk_fn(env: MjxEnv, steps: int):
    """A pure function state -> (state, trajectory) running the task's scripted expert for
    `steps` env steps in one `lax.scan` from a batched MjxState. trajectory: obs [T, B, 39],
    reward [T, B], success [T, B], done [T, B] (after each step). Called in chunks from the
    host, it lets a caller stop once every episode is over (bench/metaworld_mjx_parity.py)."""
    expert = jax.vmap(env.task.expert)

    def run(state):
        def body(s, _):
            a = jnp.clip(expert(s.obs), -1.0, 1.0)
            s = env.batch_step(s, a)
            return s, (s.obs, s.reward, s.success, s.done)

        final, (obs, reward, success, done) = jax.lax.scan(body, state, None, length=steps)
        return final, dict(obs=obs, reward=reward, success=success, done=done)

    return run


def expert_rollout_fn(env: MjxEnv, steps: int = MAX_PATH_LENGTH):
    """A pure function rand_vecs [B, R] -> (final MjxState, trajectory): reset, then the
    task's scripted expert for `steps` env steps (expert_chunk_fn), the whole episode one
    program (PureJaxRL style). Jit it, or lower/compile it ahead of time."""
    chunk = expert_chunk_fn(env, steps)

    def run(rand_vecs):
        return chunk(env.batch_reset(rand_vecs))

    return run
