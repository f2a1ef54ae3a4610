"""What a Meta-World task is here, and the Sawyer mechanics every task shares.

A task is a small object (one file per task family under `tasks/`) that holds its static
data (model file, reset space, hand start) and four functions:

    reset(sim, rand_vec) -> (sim, consts)     place objects/goal from the task variation
    objects(view) -> (pos [3k], quat [4k])    the object part of the observation
    evaluate(view, consts, obs, action) -> (reward, info)   info["success"] among others
    expert(obs) -> action                     the scripted policy, a pure jnp function

`reset` is written once against the `Sim` ops (sim.py) and runs on both backends; the
other three are pure jax.numpy and are jitted and vmapped by the backends. `consts` is a
dict of arrays fixed at reset (target position, initial object and tool positions, ...),
the same keys and shapes for every episode of the task.

The shared mechanics below mirror `SawyerXYZEnv`: mocap end-effector control with the
action scaled by 1/100 and clipped to the mocap box, gripper ctrl (a, -a), 5 physics steps
per env step, the 39-d observation (18-d current frame, 18-d previous frame, 3-d goal),
clipped to the observation space.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from dm_jax.tokenize import HORIZONS

from .rewards import quat_from_xmat
from .sim import Index, View

HAND_SPACE_LOW = np.array([-0.525, 0.348, -0.0525])
HAND_SPACE_HIGH = np.array([0.525, 1.025, 0.7])
OBS_OBJ_MAX_LEN = 14
CURR_OBS_DIM = 18
OBS_DIM = 39
GOAL_SLICE = slice(36, 39)  # the goal's place in the 39-d observation
ACTION_DIM = 4
ACTION_SCALE = 1.0 / 100
MAX_PATH_LENGTH = HORIZONS["metaworld"]


def asset_path(relative: str) -> str:
    """A model file shipped by the installed `metaworld` package."""
    import metaworld

    return os.path.join(os.path.dirname(metaworld.__file__), "assets", relative)


class Task:
    """Static description of one task; subclasses set the class attributes and implement
    reset/objects/evaluate/expert. `index` (the model's name tables) is set by the backend
    that loads the model."""

    name: str = ""
    xml: str = ""  # relative to metaworld/assets
    hand_init_pos: tuple = (0.0, 0.6, 0.2)
    hand_low: tuple = (-0.2, 0.55, 0.05)
    hand_high: tuple = (0.2, 0.75, 0.3)
    mocap_low: tuple | None = None  # default: hand_low / hand_high
    mocap_high: tuple | None = None
    reset_low: tuple = ()  # the task variation space (_random_reset_space)
    reset_high: tuple = ()
    goal_low: tuple = ()  # goal_space: clips the goal in a goal-observable obs
    goal_high: tuple = ()
    touch_geoms: tuple = ()  # geoms `view.touching(...)` is asked about
    index: Index | None = None

    # --- the task's own functions -------------------------------------------------------
    def reset(self, sim, rand_vec) -> tuple[Any, dict]:
        raise NotImplementedError

    def objects(self, v: View):
        raise NotImplementedError

    def evaluate(self, v: View, c: dict, obs, action) -> tuple[Any, dict]:
        raise NotImplementedError

    def expert(self, obs):
        raise NotImplementedError

    def valid_rand_vec(self, rand_vec, xp=jnp):
        """Constraints a drawn variation must meet (rejection sampling in the draw)."""
        return xp.asarray(True)

    def goal(self, v: View, c: dict):
        return c["target_pos"]

    def step_consts(self, v: View, c: dict, obs, first_step):
        """consts for this step's evaluate, kept afterwards: a hook for values upstream fixes
        lazily at the first step (bin-picking's `_target_to_obj_init`). Default: unchanged."""
        return c

    # --- shared -------------------------------------------------------------------------
    @property
    def xml_path(self) -> str:
        return asset_path(self.xml)

    @property
    def mocap_bounds(self):
        low = self.hand_low if self.mocap_low is None else self.mocap_low
        high = self.hand_high if self.mocap_high is None else self.mocap_high
        return np.asarray(low, np.float64), np.asarray(high, np.float64)

    def geom_quat(self, v: View, geom: str):
        """scipy's Rotation.from_matrix(geom xmat).as_quat(), as Meta-World observes it."""
        return quat_from_xmat(v.geom_xmat(geom))

    def curr_obs(self, v: View):
        """The 18-d current frame: hand position, gripper opening, padded object pos/quats."""
        gripper = jnp.clip(jnp.linalg.norm(v.body_pos("rightclaw") - v.body_pos("leftclaw")) / 0.1, 0.0, 1.0)
        pos, quat = self.objects(v)
        pos, quat = jnp.asarray(pos), jnp.asarray(quat)
        k = pos.shape[0] // 3
        parts = [jnp.concatenate([pos[3 * i : 3 * i + 3], quat[4 * i : 4 * i + 4]]) for i in range(k)]
        obj = jnp.concatenate(parts) if parts else jnp.zeros((0,))
        obj = jnp.pad(obj, (0, OBS_OBJ_MAX_LEN - obj.shape[0]))
        return jnp.concatenate([v.hand_pos, gripper[None], obj]).astype(jnp.float32)

    def full_obs(self, curr, prev, goal, goal_observable: bool, clip: bool = True):
        """Frame-stacked 39-d observation (SawyerXYZEnv._get_obs), clipped like step()."""
        goal = jnp.asarray(goal, jnp.float32)
        if not goal_observable:
            goal = jnp.zeros_like(goal)
        obs = jnp.concatenate([curr, prev, goal])
        if not clip:
            return obs
        return jnp.clip(obs, *self.obs_bounds(goal_observable))

    def obs_bounds(self, goal_observable: bool) -> tuple[np.ndarray, np.ndarray]:
        """float32 [39] low and high of the observation space (SawyerXYZEnv.sawyer_observation_space)."""
        hand_lo, hand_hi = HAND_SPACE_LOW, HAND_SPACE_HIGH
        inf = np.full(OBS_OBJ_MAX_LEN, np.inf)
        frame_lo = np.concatenate([hand_lo, [-1.0], -inf])
        frame_hi = np.concatenate([hand_hi, [1.0], inf])
        if goal_observable:
            g_lo, g_hi = np.asarray(self.goal_low, np.float64), np.asarray(self.goal_high, np.float64)
        else:
            g_lo = g_hi = np.zeros(3)
        lo = np.concatenate([frame_lo, frame_lo, g_lo]).astype(np.float32)
        hi = np.concatenate([frame_hi, frame_hi, g_hi]).astype(np.float32)
        return lo, hi


# The task registry: name -> a zero-argument constructor (task family files register here).
TASK_CLASSES: dict[str, Callable[[], Task]] = {}


def register(cls):
    TASK_CLASSES[cls.name] = cls
    return cls
