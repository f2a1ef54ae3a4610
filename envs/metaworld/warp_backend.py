"""The Warp route for MJX: a batch of one task's envs stepped by MuJoCo Warp
(`mjx.put_model(..., impl='warp')`) on the *unchanged* Meta-World model, behind MjxEnv's API.

    env = make("pick-place-v3", 65536, backend="warp")   # envs.metaworld.make: a WarpEnv
    state = env.reset(rand_vecs)                 # float [65536, R] task variations
    state = env.step(state, actions)             # float [65536, 4]
    frames, state = env.render(state)            # uint8 [65536, 224, 224, 3], on the card

Why a second MJX route: MJX's JAX implementation cannot collide the shipped models
(cylinder-box, cylinder-mesh and margin box-mesh pairs), so mjx_backend steps adapted
models (mjx_model.py); MuJoCo Warp collides all 50 as shipped and runs each solver stage as
one CUDA kernel over every world instead of XLA's chain of small kernels.

What it needs (docs/metaworld_mjx.md, "The Warp route"): mujoco and mujoco-mjx >= 3.17 and
warp-lang (the `warp` extra of mujoco-mjx), which the pinned `metaworld` 3.1.1
(mujoco==3.3.0) does not allow in one resolver run. It is therefore an optional install; on
mujoco 3.3.0 constructing a WarpEnv raises an error that says so. `sim.load_model` already
writes Meta-World's 11 weld values into the first 11 of mujoco 3.17's 12, so the models load
unchanged.

Differences from mjx_backend, all from how MuJoCo Warp lays out a batch:
  * Contacts of all worlds share one pool of `naconmax` slots (`contacts_per_env` x
    num_envs), tagged with their world; constraint rows stay per world (`njmax` each). A
    world's pad-contact forces (Meta-World's `touching_object`) are therefore summed over
    the whole batch after the vmapped physics (`touch_forces_warp`), not inside it.
  * Geoms on bodies welded to the world get their poses once, in make_data; a reset that
    moves such a body (a fixture) recomputes them (StaticGeoms, WarpSim.set_body_pos).
  * A done env's state (obs, reward, success) is frozen exactly as in MjxEnv, and so are
    its per-world physics fields (`Data.where`); the shared contact pool is simply the one
    the last step computed.
  * Overflowing `naconmax`, `naccdmax` or `njmax` drops contacts: `overflow(state)` reports
    it (with MuJoCo Warp's per-world overflow flags), and the benchmarks record it with every row.
"""

from __future__ import annotations

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from .env import transition
from .mjx_backend import MjxEnv, MjxSim, MjxState, phys_of_data
from .render import CAMERA, FRAME_SIZE
from .render_warp import WARP_SETUP_LOCK, WarpRenderer
from .sim import Index, View, load_model
from .task import ACTION_DIM

# Per-env contact budget: the shipped models make 4 (reach, idle) to ~30 (a grasp against
# the table with the arm's meshes near fixtures) active contacts; 64 leaves headroom, and
# overflow is reported, not silent.
CONTACTS_PER_ENV = 64
# CCD (convex-convex, GJK/EPA) contact slots per env, within the contact pool. MuJoCo Warp's
# default is the whole pool, and its narrow phase allocates naccdmax x (polygon vertices)
# buffers: 1.66 GB at 65,536 envs x 64, which failed on the H200 for pick-place and door-open.
CCD_PER_ENV = 16
# Constraint rows per world: 2 mocap welds (12 rows) + elliptic contacts (3 rows each for
# condim 3, more for condim 4/6) + joint limits. 256 overflowed on window-open/close (the
# H200 run: 247 and 261 rows in a world), so 512.
NJMAX = 512


def warp_available() -> str | None:
    """None when MJX's Warp route can run here, else the reason it cannot."""
    major_minor = tuple(int(x) for x in mujoco.__version__.split(".")[:2])
    if major_minor < (3, 17):
        return (
            f"the Warp route needs mujoco and mujoco-mjx >= 3.17 with warp-lang "
            f"(pip install 'mujoco-mjx[warp]>=3.17'); this is mujoco {mujoco.__version__}"
        )
    try:
        import mujoco.mjx.warp as mjxw
    except ImportError as e:  # pragma: no cover (3.17 ships the module)
        return f"mujoco.mjx.warp is missing ({e})"
    if not mjxw.WARP_INSTALLED:
        return "warp-lang is not importable (pip install warp-lang, the `warp` extra of mujoco-mjx)"
    return None


def touch_forces_warp(data, index: Index, num_envs: int):
    """[num_envs, 2, T] summed normal force of each world's pad-geom contacts with the
    task's touch geoms (sim.touch_forces_native), from a batched warp Data: contact slot c
    (of the shared pool, valid below nacon) belongs to world contact__worldid[c]; its normal
    row is efc_address[c, 0] of that world's constraint rows."""
    T = len(index.touch_geoms)
    if T == 0:
        return jnp.zeros((num_envs, 2, 0), jnp.float32)
    impl = data._impl
    geom = impl.contact__geom  # [C, 2]
    world = impl.contact__worldid  # [C]
    row = impl.contact__efc_address[:, 0]  # [C]
    C = geom.shape[0]
    valid = (jnp.arange(C) < impl.nacon.reshape(-1)[0]) & (row >= 0)
    force = impl.efc__force[jnp.clip(world, 0, num_envs - 1), jnp.clip(row, 0, None)]
    force = jnp.where(valid, force, 0.0)
    pads = jnp.array([index.geom["leftpad_geom"], index.geom["rightpad_geom"]])
    geoms = jnp.array([index.geom[g] for g in index.touch_geoms])
    g1, g2 = geom[:, 0], geom[:, 1]
    has_pad = (g1[None] == pads[:, None]) | (g2[None] == pads[:, None])  # [2, C]
    has_geom = (g1[None] == geoms[:, None]) | (g2[None] == geoms[:, None])  # [T, C]
    per_contact = jnp.where(has_pad[:, None, :] & has_geom[None, :, :], force[None, None, :], 0.0)
    out = jnp.zeros((num_envs, 2, T), jnp.float32)
    return out.at[jnp.clip(world, 0, num_envs - 1)].add(jnp.moveaxis(per_contact, -1, 0))


def _qmul(a, b):
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _qmat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


class StaticGeoms:
    """The geoms MuJoCo Warp treats as static: on a body welded to the world (body_weldid 0)
    that no mocap body carries. Their world poses are computed once, in make_data, and never
    again (mujoco_warp smooth._geom_local_to_global), so a reset that moves such a body
    through model.body_pos (Meta-World's window, drawer and button housings, ...) would leave
    their collision geometry where the shipped model put it: the H200 parity run failed
    drawer-open/close, window-open/close and button-press-topdown that way (the window
    frame's stale geoms blocked the sash). `poses(body_pos)` recomputes them from an env's
    body_pos; WarpSim.set_body_pos writes them into the env's Data."""

    def __init__(self, m: mujoco.MjModel):
        static = [b for b in range(1, m.nbody) if m.body_weldid[b] == 0 and m.body_mocapid[m.body_rootid[b]] == -1]
        self.bodies = static  # parents come first (ids ascend)
        self.parent = {b: int(m.body_parentid[b]) for b in static}
        self.body_quat = np.asarray(m.body_quat, np.float32)
        ok = set(static)
        self.geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in ok], np.int64)
        self.geom_body = [int(m.geom_bodyid[g]) for g in self.geoms]
        self.geom_pos = np.asarray(m.geom_pos[self.geoms], np.float32)
        self.geom_quat = np.asarray(m.geom_quat[self.geoms], np.float32)

    def poses(self, body_pos):
        """(geom_xpos [G, 3], geom_xmat [G, 3, 3]) of the static geoms for this body_pos."""
        xpos = {0: jnp.zeros(3, jnp.float32)}
        xquat = {0: jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32)}
        for b in self.bodies:
            p = self.parent[b]
            xpos[b] = xpos[p] + _qmat(xquat[p]) @ body_pos[b].astype(jnp.float32)
            xquat[b] = _qmul(xquat[p], jnp.asarray(self.body_quat[b]))
        gpos = [xpos[b] + _qmat(xquat[b]) @ jnp.asarray(self.geom_pos[k]) for k, b in enumerate(self.geom_body)]
        gmat = [_qmat(_qmul(xquat[b], jnp.asarray(self.geom_quat[k]))) for k, b in enumerate(self.geom_body)]
        return jnp.stack(gpos), jnp.stack(gmat)


@struct.dataclass
class WarpSim(MjxSim):
    """MjxSim on a warp Data: the same functional ops, except that moving a body also moves
    its static geoms (StaticGeoms); its view has no touch forces (a task's reset reads
    positions only; step rewards get them from touch_forces_warp)."""

    static: StaticGeoms = struct.field(pytree_node=False, default=None)

    def view(self) -> View:
        touch = jnp.zeros((2, len(self.index.touch_geoms)), jnp.float32)
        return View(phys_of_data(self.data, touch), self.index, jnp)

    def set_body_pos(self, name, pos):
        sim = super().set_body_pos(name, pos)
        st = self.static
        if st is None or len(st.geoms) == 0:
            return sim
        gpos, gmat = st.poses(sim.body_pos)
        d = sim.data
        xmat = d.geom_xmat.reshape(-1, 3, 3).at[st.geoms].set(gmat.astype(d.geom_xmat.dtype))
        d = d.replace(
            geom_xpos=d.geom_xpos.at[st.geoms].set(gpos.astype(d.geom_xpos.dtype)),
            geom_xmat=xmat.reshape(d.geom_xmat.shape),
        )
        return sim.replace(data=d)


# MjxEnv's keyword options but the adaptation's (`options`): WarpEnv takes them as they are
EPISODE_OPTIONS = tuple(
    name
    for name, p in inspect.signature(MjxEnv.__init__).parameters.items()
    if p.kind is p.KEYWORD_ONLY and name != "options"
)


class WarpEnv(MjxEnv):
    """MjxEnv's API on MuJoCo Warp with the task's shipped model (see the module doc).
    `render_size`, `camera`: the frames of `render` (render_warp.WarpRenderer, made on its
    first use)."""

    backend = "warp"
    # MJX's, but with frames, whole batches only (the shared contact pool), compiled ahead
    # (MuJoCo Warp captures CUDA graphs) and on the shipped models
    capabilities = dataclasses.replace(
        MjxEnv.capabilities, renderer="warp", per_env=False, compile_ahead=True, shipped_models=True
    )

    KEYWORD_OPTIONS = EPISODE_OPTIONS  # what **episode takes (envs.metaworld.backend_options)

    def __init__(
        self,
        task_name: str,
        num_envs: int,
        *,
        contacts_per_env: int = CONTACTS_PER_ENV,
        njmax: int = NJMAX,
        ccd_per_env: int = CCD_PER_ENV,
        render_size: int = FRAME_SIZE,
        camera: str = CAMERA,
        **episode,
    ):
        """`episode`: MjxEnv's episode options (EPISODE_OPTIONS: goal_observable,
        stop_on_success, max_steps), passed on."""
        unknown = sorted(set(episode) - set(EPISODE_OPTIONS))
        if unknown:
            raise TypeError(
                f"WarpEnv: unknown option {unknown[0]!r}; its own: contacts_per_env, njmax, ccd_per_env, "
                f"render_size, camera; passed on to MjxEnv: {', '.join(EPISODE_OPTIONS)}"
            )
        for what, v in (
            ("num_envs", num_envs),
            ("contacts_per_env", contacts_per_env),
            ("njmax", njmax),
            ("ccd_per_env", ccd_per_env),
            ("render_size", render_size),
        ):
            if int(v) < 1:
                raise ValueError(f"{what} must be >= 1, got {v}")
        why = warp_available()
        if why:
            raise RuntimeError(f"WarpEnv: {why}")
        # the contact pool and constraint rows that _device_model allocates
        self.naconmax, self.njmax = int(contacts_per_env) * num_envs, int(njmax)
        self.naccdmax = min(int(ccd_per_env) * num_envs, self.naconmax)
        super().__init__(task_name, num_envs, options=None, **episode)  # the shipped model: nothing adapted
        cameras = [self.model.camera(i).name for i in range(self.model.ncam)]
        if camera not in cameras:
            raise ValueError(f"unknown camera {camera!r} for {self.name}; cameras: {', '.join(sorted(cameras))}")
        self.render_size, self.camera = int(render_size), camera
        self._renderer = None
        # read by _sim, which runs when reset or step is first traced (MjxEnv's jits are lazy)
        self.static = StaticGeoms(self.model)

    @staticmethod
    def unavailable() -> str | None:
        return warp_available()

    def _physics_model(self) -> mujoco.MjModel:
        return load_model(self.task.xml_path)

    def _device_model(self, num_envs: int):
        with WARP_SETUP_LOCK:
            mx = mjx.put_model(self.model, impl="warp")
            d0 = mjx.make_data(
                self.model, impl="warp", naconmax=self.naconmax, njmax=self.njmax, naccdmax=self.naccdmax
            )
        return mx, d0

    def renderer(self):
        """The batch's render_warp.WarpRenderer (made on first use: it holds a render context
        sized for the batch)."""
        if self._renderer is None:
            self._renderer = WarpRenderer(self, self.render_size, self.camera)
        return self._renderer

    def close(self):
        """Drops the renderer (its render context goes with it)."""
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None

    def precompile(self) -> WarpEnv:
        """Compile reset and step for this batch now (ahead of time) instead of at their first
        call, so that many envs can be compiled in parallel threads before any runs: MuJoCo Warp
        captures CUDA graphs when a program runs, and device work from another thread during a
        capture breaks it, so compiles must not overlap runs (eval.metaworld does this)."""
        rv = jax.ShapeDtypeStruct((self.num_envs, len(self.task.reset_low)), jnp.float32)
        state = jax.eval_shape(self.batch_reset, rv)
        act = jax.ShapeDtypeStruct((self.num_envs, ACTION_DIM), jnp.float32)
        self.reset_batch = jax.jit(self.batch_reset).lower(rv).compile()
        self.step_batch = jax.jit(self.batch_step).lower(state, act).compile()
        self.state_shape = state
        return self

    def _sim(self, data, body_pos, site_pos) -> WarpSim:
        return WarpSim(
            model=self.mx, data=data, body_pos=body_pos, site_pos=site_pos, index=self.task.index, static=self.static
        )

    # --- the pure functions (batched: the touch forces need the whole batch) ----------------
    def _physics_one(self, state: MjxState, action) -> MjxState:
        sim = self._act(state, jnp.asarray(action, jnp.float32))
        # a done env's per-world physics stays (Data.where keeps the shared contact pool)
        return state.replace(data=sim.data.where(state.done, state.data))

    def _transition_one(self, old: MjxState, stepped: MjxState, touch, action) -> MjxState:
        phys = phys_of_data(stepped.data, touch)
        new = transition(
            self.task,
            phys,
            old.base(),
            jnp.asarray(action, jnp.float32),
            goal_observable=self.goal_observable,
            stop_on_success=self.stop_on_success,
            max_steps=self.max_steps,
        )
        return stepped.replace(**{f: getattr(new, f) for f in new.__dataclass_fields__})

    def batch_step(self, state: MjxState, actions) -> MjxState:
        stepped = jax.vmap(self._physics_one)(state, actions)
        touch = touch_forces_warp(stepped.data, self.task.index, self.num_envs)
        return jax.vmap(self._transition_one)(state, stepped, touch, actions)

    def step_one(self, state, action):
        raise NotImplementedError(
            "WarpEnv steps whole batches (batch_step): a world's touch "
            "forces are read from the batch's shared contact pool"
        )


def overflow(state: MjxState) -> dict:
    """How full the batch's contact pool and constraint rows are (a batched warp state):
    contacts in use / naconmax, the largest per-world nefc / njmax, and MuJoCo Warp's
    per-world overflow flags of the last step as {flag: worlds} (NEFC, CCD, NARROWPHASE: rows or
    contacts dropped; ITERATIONS / LS_ITERATIONS: the solver stopped at its iteration cap)."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    impl = state.data._impl
    nacon = int(np.asarray(impl.nacon).reshape(-1)[0])
    naconmax = int(impl.contact__geom.shape[0])
    nefc = int(np.asarray(impl.nefc).max())
    njmax = int(impl.efc__force.shape[-1])
    flags = np.asarray(impl.overflow).reshape(-1).astype(np.int64)
    hit = {
        t.name: int(((flags & int(t.value)) != 0).sum())
        for t in OverflowType
        if t.name not in ("NONE", "ALL") and ((flags & int(t.value)) != 0).any()
    }
    return dict(
        nacon=nacon,
        naconmax=naconmax,
        contact_fill=nacon / max(naconmax, 1),
        nefc_max=nefc,
        njmax=njmax,
        efc_fill=nefc / max(njmax, 1),
        flags=hit,
    )
