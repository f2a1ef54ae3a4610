"""Gymnasium views of the project's envs for the CPU path: `gymnasium.vector.VectorEnv`s over
the native Meta-World backend (MuJoCo C on CPU threads) and over the maze, and `SingleEnv`,
one of their episodes as a `gymnasium.Env` (what Gymnasium's env checker takes).

    from envs.gym_envs import MazeVectorEnv, MetaWorldVectorEnv, SingleEnv

    envs = MetaWorldVectorEnv("pick-place-v3", 8)                  # obs float32 [8, 39]
    envs = MetaWorldVectorEnv("pick-place-v3", 8, obs="image")     # + "image" uint8 [8, 224, 224, 3]
    obs, info = envs.reset(seed=0)
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())

    envs = MazeVectorEnv(16, scenes="eval", difficulty="easy")      # {"rgb", "imagegoal"}, Discrete(4)
    env = SingleEnv(MetaWorldVectorEnv("reach-v3", 1, autoreset_mode=AutoresetMode.DISABLED))

    env = gymnasium.make("DualMind/MetaWorld-pick-place-v3")             # registered on import, one id a task
    envs = gymnasium.make_vec("DualMind/Maze-v0", num_envs=16, scenes="eval")

A batch steps as one call of the project's batched env (NativeEnv's threads; the maze's
jit(vmap)), and episodes that end are reset in place (`autoreset_mode`: Gymnasium's
default NEXT_STEP, SAME_STEP, or DISABLED with `reset(options={"reset_mask": ...})`).
Meta-World episodes truncate at the 500-step horizon and, with `stop_on_success=True`,
terminate at the first success (Meta-World's own Gymnasium envs only truncate); the maze's
terminate at STOP and truncate after `max_steps` (1000). New episodes draw their task
variation (object and goal placement) or scene and start from the env's `np_random`, so
`reset(seed=...)` is reproducible; `reset(options={"rand_vecs": ...})` pins Meta-World's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .maze import DIFFICULTIES, MazeConfig, MazeEnv, difficulty_index, episode_metrics, splits
from .maze.motion import NUM_ACTIONS
from .metaworld import make as make_metaworld
from .metaworld import reference
from .metaworld.registry import ALL_TASKS
from .metaworld.render import FRAME_SIZE
from .metaworld.task import ACTION_DIM, MAX_PATH_LENGTH
from .metaworld.variations import MAX_DRAWS, eval_variations

VARIATIONS = ("sample", "eval")


class _EpisodeBatch(VectorEnv):
    """The auto-reset bookkeeping both vector envs share. A subclass keeps its batch's state
    and provides _begin(mask) (new episodes where mask), _advance(actions, skip) (one step of
    the envs not in skip), _observe() and _outcome() -> (reward, terminated, truncated, info)
    of the last step. RESET_OPTIONS: the options reset passes on to _begin."""

    RESET_OPTIONS: tuple[str, ...] = ()

    def _setup(self, num_envs: int, single_obs: spaces.Space, single_action: spaces.Space, autoreset_mode, render_mode):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"{type(self).__name__}: num_envs must be an int >= 1, got {num_envs!r}")
        autoreset_mode = AutoresetMode(autoreset_mode)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"{type(self).__name__}: render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = single_obs, single_action
        self.observation_space = batch_space(single_obs, num_envs)
        self.action_space = batch_space(single_action, num_envs)
        self.metadata = {"autoreset_mode": autoreset_mode, "render_modes": ["rgb_array"]}
        self.render_mode = render_mode
        self._ended = np.zeros(num_envs, bool)  # NEXT_STEP: reset on the next step
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        unknown = sorted(set(options) - set(self.RESET_OPTIONS))
        if unknown:
            valid = ", ".join(("reset_mask", *self.RESET_OPTIONS))
            raise ValueError(f"{type(self).__name__}: unknown reset option {unknown[0]!r}; valid: {valid}")
        if mask is None:
            mask = np.ones(self.num_envs, bool)
        else:
            mask = np.asarray(mask, bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must be bool [{self.num_envs}], got shape {mask.shape}")
            if not self._started and not mask.all():
                raise ValueError("the first reset must reset every env (reset_mask all True or absent)")
        self._begin(mask, **options)
        self._started = True
        self._ended &= ~mask
        return self._observe(), self._info()

    def step(self, actions):
        if not self._started:
            raise RuntimeError(f"{type(self).__name__}: call reset before step")
        mode = self.metadata["autoreset_mode"]
        skip = self._ended.copy() if mode is AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, bool)
        if skip.any():
            self._begin(skip)
        self._advance(self._check_actions(actions), skip)
        reward, terminated, truncated, info = self._outcome()
        reward[skip], terminated[skip], truncated[skip] = 0.0, False, False
        obs = self._observe()
        ended = terminated | truncated
        if mode is AutoresetMode.NEXT_STEP:
            self._ended = ended
        elif mode is AutoresetMode.SAME_STEP and ended.any():
            info["final_obs"], info["_final_obs"] = obs, ended.copy()
            info["final_info"], info["_final_info"] = {k: np.copy(v) for k, v in info.items()}, ended.copy()
            self._begin(ended)
            obs = self._observe()
        return obs, reward, terminated, truncated, info

    def _check_actions(self, actions) -> np.ndarray:
        actions = np.asarray(actions)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {actions.shape}")
        return actions

    def _info(self) -> dict:
        return {}

    def render(self):
        """The last frames, one uint8 [H, W, 3] per env (render_mode "rgb_array")."""
        if self.render_mode is None:
            return None
        return tuple(self._frames())


def _vector_info(values: dict) -> dict:
    """Gymnasium's vector info layout: each key's per-env array and a '_key' mask (all set)."""
    out = {}
    for k, v in values.items():
        out[k] = np.array(v)
        out[f"_{k}"] = np.ones(len(out[k]), bool)
    return out


# --------------------------------------------------------------------------------------
# Meta-World, native backend
# --------------------------------------------------------------------------------------


class MetaWorldVectorEnv(_EpisodeBatch):
    """A batch of one Meta-World task's episodes on the native backend (see the module doc).

    obs:        "state" (float32 [39], Meta-World's observation) or "image" (a Dict of "state"
                and "image", the uint8 [render_size, render_size, 3] corner2 frame).
    variations: "sample" (uniform in the task's reset space, as envs.metaworld.collect
                draws) or "eval" (one of upstream's 50 MT50 evaluation placements).
    stop_on_success, max_steps, goal_observable, and further keyword arguments (threads,
    camera, render_procs, ...): envs.metaworld.make's native options.
    """

    RESET_OPTIONS = ("rand_vecs",)  # float [num_envs, R]: the placements of the new episodes

    def __init__(
        self,
        task: str,
        num_envs: int = 1,
        *,
        obs: str = "state",
        variations: str = "sample",
        stop_on_success: bool = False,
        max_steps: int = MAX_PATH_LENGTH,
        goal_observable: bool = True,
        render_size: int = FRAME_SIZE,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        **native_options,
    ):
        if obs not in ("state", "image"):
            raise ValueError(f"MetaWorldVectorEnv: obs must be 'state' or 'image', got {obs!r}")
        if variations not in VARIATIONS:
            raise ValueError(
                f"MetaWorldVectorEnv: variations must be one of {', '.join(VARIATIONS)}, got {variations!r}"
            )
        self.env = make_metaworld(
            task,
            num_envs,
            "native",
            stop_on_success=stop_on_success,
            max_steps=max_steps,
            goal_observable=goal_observable,
            render_size=render_size,
            **native_options,
        )
        self.task = self.env.task
        lo, hi = self.task.obs_bounds(goal_observable)
        state_space = spaces.Box(lo, hi, dtype=np.float32)
        single_obs = state_space
        if obs == "image":
            frame = spaces.Box(0, 255, (render_size, render_size, 3), np.uint8)
            single_obs = spaces.Dict({"state": state_space, "image": frame})
        action = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._setup(num_envs, single_obs, action, autoreset_mode, render_mode)
        self.obs_mode, self.variations, self.stop_on_success = obs, variations, stop_on_success
        self._eval_table = None
        if variations == "eval":
            self._eval_table = eval_variations(self.task.name, range(reference.N_VARIATIONS))
        self.state = None
        self._last_frames = None

    def _draw_variation(self) -> np.ndarray:
        """One task variation from np_random (a rejection draw in the reset space, as
        variations.sample_variation, or an evaluation placement)."""
        if self._eval_table is not None:
            return self._eval_table[int(self.np_random.integers(len(self._eval_table)))]
        low, high = np.asarray(self.task.reset_low), np.asarray(self.task.reset_high)
        for _ in range(MAX_DRAWS):
            rv = self.np_random.uniform(low, high)
            if bool(self.task.valid_rand_vec(rv, np)):
                return rv
        raise RuntimeError(f"{self.task.name}: no valid variation in {MAX_DRAWS} draws")

    def _begin(self, mask, rand_vecs=None):
        n_reset = len(self.task.reset_low)
        if rand_vecs is None:
            rand_vecs = np.zeros((self.num_envs, n_reset))
            for i in np.flatnonzero(mask):
                rand_vecs[i] = self._draw_variation()
        if self.state is None or mask.all():
            self.state = self.env.reset(rand_vecs)
        else:
            self.state = self.env.reset_where(mask, self.state, rand_vecs)
        self._last_frames = None

    def _advance(self, actions, skip):
        # a done env is not stepped (NativeEnv), so the just-reset ones are marked done for the
        # step and unmarked after it
        state = self.state.replace(done=np.asarray(self.state.done) | skip)
        new = self.env.step(state, actions.astype(np.float32))
        self.state = new.replace(done=np.where(skip, False, np.asarray(new.done)))
        self._last_frames = None

    def _frames(self) -> np.ndarray:
        if self._last_frames is None:
            frames, self.state = self.env.render(self.state)
            self._last_frames = np.asarray(frames)
        return self._last_frames

    def _observe(self):
        state = np.array(self.state.obs, np.float32)
        if self.obs_mode == "state":
            return state
        return {"state": state, "image": np.array(self._frames())}

    def _outcome(self):
        s = self.state
        done = np.asarray(s.done)
        terminated = done & np.asarray(s.ever_success) if self.stop_on_success else np.zeros_like(done)
        truncated = done & ~terminated
        info = _vector_info({"success": np.asarray(s.success), **{k: np.asarray(v) for k, v in s.info.items()}})
        return np.array(s.reward, np.float64), terminated, truncated, info

    def close(self, **kwargs):
        self.env.close()
        super().close(**kwargs)


# --------------------------------------------------------------------------------------
# The maze
# --------------------------------------------------------------------------------------


class MazeVectorEnv(_EpisodeBatch):
    """A batch of ImageNav maze episodes (see the module doc).

    scenes:     a split ("eval", "heldout", "train"), a scene name or a list of names; each
                new episode draws one uniformly.
    difficulty: "easy", "medium", "hard" or "any" (envs.maze.DIFFICULTIES).
    Observations are Habitat ImageNav's: {"rgb": the camera frame, "imagegoal": the view from
    the goal}, uint8 [image_size, image_size, 3]; actions Discrete(4): STOP, MOVE_FORWARD,
    TURN_LEFT, TURN_RIGHT. info: success and spl (meaningful at an episode's end),
    distance_to_goal.
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        scenes: str | Sequence[str] = "eval",
        difficulty: str = "any",
        image_size: int = MazeConfig.image_size,
        max_steps: int = MazeConfig.max_steps,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
    ):
        if isinstance(scenes, str):
            scenes = splits.scene_names(scenes) if scenes in splits.SPLITS else (scenes,)
        self.maze = MazeEnv.from_names(tuple(scenes), MazeConfig(image_size=image_size, max_steps=max_steps))
        self._difficulty = difficulty_index(difficulty)
        frame = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self._setup(
            num_envs,
            spaces.Dict({"rgb": frame, "imagegoal": frame}),
            spaces.Discrete(NUM_ACTIONS),
            autoreset_mode,
            render_mode,
        )
        self.difficulty = DIFFICULTIES[self._difficulty]
        maze = self.maze

        def start(keys, scene):
            state = jax.vmap(maze.reset, in_axes=(0, 0, None))(keys, scene, self._difficulty)
            return state, jax.vmap(maze.goal_image)(state)

        def where(mask, new, old):
            return jax.tree.map(lambda a, b: jnp.where(mask.reshape((-1,) + (1,) * (b.ndim - 1)), a, b), new, old)

        self._start = jax.jit(start)
        self._where = jax.jit(where)
        self._step = jax.jit(jax.vmap(maze.step))
        self.state, self.goal = None, None

    def _begin(self, mask):
        seeds = self.np_random.integers(0, 2**31, self.num_envs)
        scenes = self.np_random.integers(0, self.maze.table.size, self.num_envs)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.uint32))
        state, goal = self._start(keys, jnp.asarray(scenes, jnp.int32))
        if self.state is None or mask.all():
            self.state, self.goal = state, goal
        else:
            m = jnp.asarray(mask)
            self.state, self.goal = self._where(m, state, self.state), self._where(m, goal, self.goal)

    def _advance(self, actions, skip):
        skip = jnp.asarray(skip)
        frozen = self.state.replace(done=self.state.done | skip)  # a done episode is left as it is
        new = self._step(frozen, jnp.asarray(actions, jnp.int32))
        self.state = new.replace(done=jnp.where(skip, False, new.done))

    def _frames(self) -> np.ndarray:
        return np.asarray(self.state.obs)

    def _observe(self):
        return {"rgb": np.array(self.state.obs), "imagegoal": np.array(self.goal)}

    def _outcome(self):
        s = self.state
        done = np.asarray(s.done)
        terminated = done & np.asarray(s.called_stop)
        m = episode_metrics(s, self.maze.config.success_distance)
        info = _vector_info({k: np.asarray(m[k]) for k in ("success", "spl", "distance_to_goal")})
        return np.array(s.reward, np.float64), terminated, done & ~terminated, info


# --------------------------------------------------------------------------------------
# One episode as a gymnasium.Env
# --------------------------------------------------------------------------------------


class SingleEnv(gym.Env):
    """Env 0 of a one-env vector env as a gymnasium.Env: observations, rewards and flags
    unbatched; no auto-reset (the vector env's autoreset_mode must be DISABLED). The vector
    env draws its episodes from this env's np_random, so `reset(seed=...)` seeds both."""

    def __init__(self, vector_env: _EpisodeBatch):
        if vector_env.num_envs != 1:
            raise ValueError(f"SingleEnv needs a vector env of num_envs=1, got {vector_env.num_envs}")
        if vector_env.metadata["autoreset_mode"] is not AutoresetMode.DISABLED:
            raise ValueError("SingleEnv needs a vector env with autoreset_mode=AutoresetMode.DISABLED")
        self.vector_env = vector_env
        self.observation_space = vector_env.single_observation_space
        self.action_space = vector_env.single_action_space
        self.metadata = {"render_modes": ["rgb_array"]}
        self.render_mode = vector_env.render_mode

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.vector_env._np_random = self.np_random  # one generator: the draws follow this env's seed
        obs, info = self.vector_env.reset(options=options)
        return _first(obs), _first(info)

    def step(self, action):
        batched = np.asarray(action)[None]
        obs, reward, terminated, truncated, info = self.vector_env.step(batched)
        return _first(obs), float(reward[0]), bool(terminated[0]), bool(truncated[0]), _first(info)

    def render(self):
        frames = self.vector_env.render()
        return None if frames is None else frames[0]

    def close(self):
        self.vector_env.close()


def _first(x):
    """Env 0 of a batched observation or info (info masks '_key' are dropped)."""
    if isinstance(x, dict):
        return {k: _first(v) for k, v in x.items() if not k.startswith("_")}
    return np.array(x[0])


# --------------------------------------------------------------------------------------
# Gymnasium's registry: gym.make / gym.make_vec
# --------------------------------------------------------------------------------------

MAZE_ID = "DualMind/Maze-v0"


def metaworld_id(task: str) -> str:
    """A Meta-World task's Gymnasium id: DualMind/MetaWorld-<task>, its -v3 the id's version."""
    return f"DualMind/MetaWorld-{task}"


def maze_env(**options) -> SingleEnv:
    """gym.make's entry point for MAZE_ID: one maze episode at a time (MazeVectorEnv's options)."""
    return SingleEnv(MazeVectorEnv(1, autoreset_mode=AutoresetMode.DISABLED, **options))


def metaworld_env(task: str, **options) -> SingleEnv:
    """gym.make's entry point for metaworld_id(task): one episode at a time (MetaWorldVectorEnv's options)."""
    return SingleEnv(MetaWorldVectorEnv(task, 1, autoreset_mode=AutoresetMode.DISABLED, **options))


def register_envs() -> None:
    """Registers MAZE_ID and metaworld_id(task) for each of the 50 tasks with Gymnasium (done
    on import; again, it changes nothing). gym.make builds a SingleEnv, gym.make_vec the
    vector env itself (its vector entry point); keyword arguments are the env's options.
    The envs truncate at their own horizon (max_steps), so the specs set no
    max_episode_steps (which would add a TimeLimit wrapper)."""
    specs = [(MAZE_ID, "maze_env", "MazeVectorEnv", {})]
    specs += [(metaworld_id(t), "metaworld_env", "MetaWorldVectorEnv", {"task": t}) for t in ALL_TASKS]
    for env_id, single, vector, kwargs in specs:
        if env_id not in gym.registry:
            gym.register(
                env_id,
                entry_point=f"{__name__}:{single}",
                vector_entry_point=f"{__name__}:{vector}",
                kwargs=kwargs,
            )


register_envs()


def dataset_env_spec(ds):
    """The Gymnasium spec of the env a dataset's episodes come from (this module's ids),
    which the export records so that Minari's `recover_environment()` builds it: the maze
    over the dataset's scenes at its frame size; the task of a one-task Meta-World dataset,
    with image observations at the frame size where it has frames. None where no one
    registered env runs them all (several Meta-World tasks, tasks of neither env)."""
    tasks = list(ds.tasks)
    if ds.domain == "maze" and ds.has_frames and set(tasks) <= {n for names in splits.SPLITS.values() for n in names}:
        h, w = ds.frame_size
        if h != w:
            return None
        return dataclasses.replace(gym.spec(MAZE_ID), kwargs={"scenes": tasks, "image_size": h})
    if ds.domain == "metaworld" and len(tasks) == 1 and tasks[0] in ALL_TASKS:
        base = gym.spec(metaworld_id(tasks[0]))
        options = {"obs": "state"}
        if ds.has_frames and ds.frame_size[0] == ds.frame_size[1]:
            options = {"obs": "image", "render_size": ds.frame_size[0]}
        return dataclasses.replace(base, kwargs={**base.kwargs, **options})
    return None
