"""The backend-independent half of a Meta-World env: its State, the pure functions that
turn a physics snapshot into observation, reward and success, and what a backend can do
(`Capabilities`, a class attribute of every env class).

Both backends (native.py: MuJoCo C on CPU threads; mjx_backend.py: MJX on the accelerator)
produce a `Phys` snapshot after each env step and call `initial_state` / `transition`
below, jitted and vmapped over envs, so observations, rewards and success are the same
functions of the same physics on both.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from .. import core
from ..core import pad_state
from .sim import Phys, View
from .task import MAX_PATH_LENGTH, Task

INFO_KEYS = (
    "success",
    "near_object",
    "grasp_success",
    "grasp_reward",
    "in_place_reward",
    "obj_to_target",
    "unscaled_reward",
)


@dataclasses.dataclass(frozen=True)
class Capabilities:
    """What a backend can do, as its env class's `capabilities`: the evaluators and the
    collector read these, never the backend's name (envs.metaworld.capabilities).

    renderer:       whose pixels `render` gives, as datasets and checkpoints record them
                    ("opengl": MuJoCo's OpenGL, "warp": MuJoCo Warp's ray caster); None: no frames.
    threads:        the physics runs on the host's CPU threads (the `threads` option), so
                    several tasks' envs can be built, reset and stepped side by side on threads.
    lanes:          frames are drawn on the host, so one group of envs' drawing can overlap
                    another's acting and stepping (eval.metaworld.runner, lanes).
    pure_jax:       reset and step are pure JAX functions of a pytree state (batch_reset /
                    batch_step, which jit, vmap and scan take). False: the physics is MuJoCo C
                    on the host, and the jitted functions that read its observations run on
                    the CPU device (native.on_cpu).
    per_env:        with pure_jax, reset_one / step_one are pure per-env functions (brax's
                    VmapWrapper); False: only whole batches step.
    compile_ahead:  `precompile()` compiles reset and step (and its renderer's, `precompile`
                    of `renderer()`) before any run: needed where running a program captures
                    CUDA graphs, which another thread's compile breaks.
    shipped_models: the tasks' models are stepped as shipped (False: adapted for the backend,
                    docs/metaworld_mjx.md), so the episodes are Meta-World's own.
    """

    renderer: str | None
    threads: bool
    lanes: bool
    pure_jax: bool
    per_env: bool
    compile_ahead: bool
    shipped_models: bool


@struct.dataclass
class MetaWorldState(core.State):
    """One Meta-World episode (vmap adds a batch axis to every field).

    core.State's fields, here:
    obs:        float32 [39], the observation after the last step (clipped as upstream).
    proprio:    float32 [44], obs zero-padded (core.pad_state: the state vector, docs/design.md, Tokens).
    reward:     float32 [], reward of the last step.
    done:       bool [], episode over (horizon, or first success when stop_on_success).
    steps:      int32 [], actions taken.
    and Meta-World's own:
    success:    bool [], the last step's info["success"]; ever_success: at any step so far.
    prev:       float32 [18], the current frame of the last obs (the next obs's stacked frame).
    consts:     dict of arrays fixed at reset (target_pos, obj_init_pos, init_tcp, ...).
    info:       dict of float32 [], the last step's info (INFO_KEYS).
    """

    success: jax.Array
    ever_success: jax.Array
    prev: jax.Array
    consts: dict
    info: dict


def _zero_info():
    return {k: jnp.zeros((), jnp.float32) for k in INFO_KEYS}


def initial_state(task: Task, phys: Phys, consts: dict, *, goal_observable: bool) -> MetaWorldState:
    """The state right after reset: both stacked frames are the current one (as
    SawyerXYZEnv.reset does), not clipped."""
    v = View(phys, task.index)
    consts = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), consts)
    curr = task.curr_obs(v)
    obs = task.full_obs(curr, curr, task.goal(v, consts), goal_observable, clip=False)
    return MetaWorldState(
        obs=obs,
        proprio=pad_state(obs),
        reward=jnp.zeros((), jnp.float32),
        done=jnp.zeros((), bool),
        steps=jnp.zeros((), jnp.int32),
        success=jnp.zeros((), bool),
        ever_success=jnp.zeros((), bool),
        prev=curr,
        consts=consts,
        info=_zero_info(),
    )


def transition(
    task: Task,
    phys: Phys,
    state: MetaWorldState,
    action,
    *,
    goal_observable: bool,
    stop_on_success: bool,
    max_steps: int = MAX_PATH_LENGTH,
) -> MetaWorldState:
    """Observation, reward and success after one env step (SawyerXYZEnv.step), given the
    physics after it. A state that was already done is returned unchanged."""
    v = View(phys, task.index)
    curr = task.curr_obs(v)
    obs = task.full_obs(curr, state.prev, task.goal(v, state.consts), goal_observable, clip=True)
    action = jnp.asarray(action, jnp.float32)
    consts = task.step_consts(v, state.consts, obs, state.steps == 0)
    reward, info = task.evaluate(v, consts, obs, action)
    info = {k: jnp.asarray(info.get(k, 0.0), jnp.float32) for k in INFO_KEYS}
    success = info["success"] > 0
    steps = state.steps + 1
    ever = state.ever_success | success
    done = steps >= max_steps
    if stop_on_success:
        done = done | ever
    new = MetaWorldState(
        obs=obs,
        proprio=pad_state(obs),
        reward=jnp.asarray(reward, jnp.float32),
        done=done,
        steps=steps,
        success=success,
        ever_success=ever,
        prev=curr,
        consts=consts,
        info=info,
    )
    return jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)
