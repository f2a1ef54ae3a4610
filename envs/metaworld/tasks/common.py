"""Helpers shared by the task files: state edits that run on both sims, and the scripted
policies' building blocks (metaworld.policies' `move` and `Action`) as jnp functions."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def put(xp, arr, index, values):
    """arr with arr[index] = values, for numpy (a copy) and jax.numpy alike."""
    if xp is np:
        out = np.array(arr, copy=True)
        out[index] = values
        return out
    return jnp.asarray(arr).at[index].set(values)


def set_obj_xyz(sim, pos, qpos_slice=slice(9, 12), qvel_slice=slice(9, 15)):
    """SawyerXYZEnv._set_obj_xyz: the object's free joint at pos, at rest, then mj_forward."""
    xp = sim.xp
    qpos = put(xp, sim.qpos, qpos_slice, pos)
    qvel = put(xp, sim.qvel, qvel_slice, 0.0)
    return sim.set_state(qpos, qvel)


def move(from_xyz, to_xyz, p):
    """metaworld.policies.move: a proportional step towards to_xyz (the env clips it)."""
    return p * (jnp.asarray(to_xyz) - jnp.asarray(from_xyz))


def action(delta_pos, grab_effort):
    """The 4-d action [dx, dy, dz, grab] as the scripted policies emit it (float32)."""
    return jnp.concatenate([jnp.asarray(delta_pos, jnp.float32), jnp.asarray(grab_effort, jnp.float32)[None]])


def first(conditions, values, default):
    """The value of the first true condition (an if/elif/else chain), else default."""
    return jnp.select(list(conditions), [jnp.asarray(v) for v in values], jnp.asarray(default))


def isclose(a, b, atol):
    """numpy.isclose with rtol 1e-5, as the policies call it."""
    return jnp.abs(jnp.asarray(a) - jnp.asarray(b)) <= atol + 1e-5 * jnp.abs(jnp.asarray(b))


def place_object(sim, hand_init_pos, where):
    """The one-object tasks' reset: the hand reset, then the object and the goal site where
    `where(view) -> (obj, target)` puts them (it sees the scene after the hand reset).
    Returns (sim, consts)."""
    sim = sim.reset_hand(hand_init_pos)
    v = sim.view()
    obj, target = where(v)
    sim = set_obj_xyz(sim, obj)
    sim = sim.set_site_pos("goal", target)
    return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=v.tcp_center)


def place_puck(sim, hand_init_pos, rv, resting_z=None):
    """The puck tasks' reset: the object at rv[:3] and the goal site at rv[3:6] (reach,
    pick-place and their wall variants). `resting_z(view)`: keep the object's height after
    the hand reset for both object and goal, taking only x-y from the variation (push,
    push-back). Returns (sim, consts)."""
    xp = sim.xp
    if resting_z is None:
        return place_object(sim, hand_init_pos, lambda v: (rv[:3], rv[3:]))

    def where(v):
        z = resting_z(v)[None]
        return xp.concatenate([rv[:2], z]), xp.concatenate([rv[3:5], z])

    return place_object(sim, hand_init_pos, where)
