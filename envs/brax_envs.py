"""The project's JAX envs as brax environments (`brax.envs.base.Env`), registered by name.

    import brax.envs
    import envs.brax_envs  # registers "dualmind_maze" and "metaworld_<task>" (50 tasks)

    env = brax.envs.get_environment("dualmind_maze", scenes="eval", difficulty="easy")
    env = brax.envs.get_environment("metaworld_pick_place_v3", backend="mjx")
    env = brax.envs.training.wrap(env, episode_length=500)   # vmap, time limit, auto-reset
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 256))
    state = jax.jit(env.step)(state, actions)                  # float [256, 4]

`reset(rng) -> State`, `step(state, action) -> State` are pure and unbatched (brax's
VmapWrapper adds the batch); brax's `State` carries the project's own state as its
`pipeline_state` (envs.maze.MazeState, envs.metaworld.mjx_backend.MjxState), so everything
the project's code reads of a state is there.

What these envs leave to brax's wrappers, and why:
  * The time limit: `done` is the episode's termination only (the maze's STOP; Meta-World's
    first success with `stop_on_success=True`, else never), and the project's own step
    limit is lifted (NO_LIMIT), so `EpisodeWrapper(episode_length=...)` truncates and records
    `info["truncation"]` as brax's PPO and SAC expect (Meta-World's horizon is 500 steps,
    the maze's 1000).
  * Auto-reset: `AutoResetWrapper` swaps a done episode's state for its first one. The
    project's own collectors and evaluators do not auto-reset: their episodes are fixed
    variations (upstream's MT50 evaluation seeds, one dataset key per episode) run in lock
    step with a done episode frozen (envs.core.keep_if_done), which a fresh random draw on
    every reset would not reproduce.
  * The batch: the envs here are unbatched so that `VmapWrapper` vmaps them; the project's
    MjxEnv batches with its own jit(vmap) for the reason above. The Warp route cannot be
    vmapped by brax at all (a world's contact forces come from the batch's shared contact
    pool, warp_backend.WarpEnv.batch_step), so `backend="warp"` needs `num_envs` and is a
    batched env: `reset` takes keys [num_envs, 2], and `wrap_batched` wraps it without the
    VmapWrapper (brax's EpisodeWrapper and AutoResetWrapper handle a leading batch axis).
    `num_envs` works on `backend="mjx"` too.

Actions: Meta-World's 4-d float action in [-1, 1]. The maze's actions are discrete
(STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT): brax's agents emit float vectors, so the maze
takes one score per action (action_size 4) and acts on the largest.

Observations: Meta-World's 39-d vector. The maze: `obs="pixels"` gives brax's vision
convention, {"pixels/view": float32 [S, S, 3], "pixels/goal": float32 [S, S, 3]} in [0, 1]
(ImageNav: the camera and the goal image); `obs="pointgoal"` gives Habitat's PointGoal
with GPS+compass as a float32 [5] vector (distance and bearing to the goal, the geodesic
distance, whether the last forward step hit a wall) and draws no frames (fast).

Metrics (summed over an episode by EpisodeWrapper): `success` is 1 on the step an episode
first succeeds (its sum is the episode's success); the maze adds `spl` on that step.

brax's own training code (PPO, SAC: `brax.training.agents.*`) replicates its state over the
devices with `jax.device_put_replicated`, which the pinned jax no longer has; importing this
module supplies it (`supply_device_put_replicated`, a no-op where jax has it), so
`ppo.train(environment=brax.envs.get_environment("dualmind_maze"), ...)` runs with nothing
else to import or patch.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import brax.envs
import jax
import jax.numpy as jnp
from brax.envs import training as brax_training
from brax.envs.base import Env, State
from flax import struct

from . import maze
from .maze import motion, splits
from .maze.config import MazeConfig
from .metaworld import backends_with, reference, registry
from .metaworld import capabilities as metaworld_capabilities
from .metaworld import make as make_metaworld
from .metaworld.task import ACTION_DIM, OBS_DIM
from .metaworld.variations import eval_variations, sample_variation


def supply_device_put_replicated() -> None:
    """Gives jax `device_put_replicated(x, devices)` where it lacks it (jax >= 0.8 removed it;
    brax 0.14.2's PPO and SAC call it): every array of `x` with a new leading axis of
    len(devices), one slice on each device, as pmap takes it."""
    if "device_put_replicated" in vars(jax):
        return
    import numpy as np

    def device_put_replicated(x, devices):
        mesh = jax.sharding.Mesh(np.asarray(devices), ("devices",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))
        return jax.tree.map(lambda a: jax.device_put(jnp.stack([a] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated


supply_device_put_replicated()

# The project's own step limits, lifted: brax's EpisodeWrapper owns the time limit here.
NO_LIMIT = 2**31 - 1
MAZE_OBS = ("pixels", "pointgoal")
POINTGOAL_DIM = 5
METAWORLD_VARIATIONS = ("sample", "eval")


def _f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


# --------------------------------------------------------------------------------------
# The maze
# --------------------------------------------------------------------------------------


@struct.dataclass
class MazeGoalState(maze.MazeState):
    """A MazeState that keeps its goal image (drawn once at reset), for pixel observations."""

    goal_image: jax.Array = None


def _scene_names(scenes: str | Sequence[str]) -> tuple[str, ...]:
    if isinstance(scenes, str):
        return splits.scene_names(scenes) if scenes in splits.SPLITS else (scenes,)
    names = tuple(scenes)
    if not names:
        raise ValueError("scenes must name at least one maze scene")
    return names


class MazeBraxEnv(Env):
    """The ImageNav maze as a brax env (see the module doc).

    scenes:     a split ("eval", "heldout", "train": 933 scenes, slow to build), one scene
                name, or a list of names; each reset draws one of them uniformly.
    difficulty: "easy", "medium", "hard" or "any" (envs.maze.DIFFICULTIES), the band of the
                start-goal geodesic distance.
    obs:        "pixels" or "pointgoal" (see the module doc).
    image_size: the frames' side in pixels (pixels only).
    """

    def __init__(
        self,
        scenes: str | Sequence[str] = "eval",
        difficulty: str = "any",
        obs: str = "pixels",
        image_size: int = MazeConfig.image_size,
    ):
        if obs not in MAZE_OBS:
            raise ValueError(f"dualmind_maze: unknown obs {obs!r}; choose one of {', '.join(MAZE_OBS)}")
        if not isinstance(image_size, int) or image_size < 8:
            raise ValueError(f"dualmind_maze: image_size must be an int >= 8, got {image_size!r}")
        self._difficulty = maze.difficulty_index(difficulty)
        self._obs = obs
        config = MazeConfig(image_size=image_size, max_steps=NO_LIMIT, render_obs=obs == "pixels")
        self.maze = maze.MazeEnv.from_names(_scene_names(scenes), config)

    @property
    def observation_size(self):
        if self._obs == "pointgoal":
            return POINTGOAL_DIM
        side = self.maze.config.image_size
        return {"pixels/view": (side, side, 3), "pixels/goal": (side, side, 3)}

    @property
    def action_size(self) -> int:
        return motion.NUM_ACTIONS

    @property
    def backend(self) -> str:
        return "jax"

    def _observe(self, ms: maze.MazeState):
        if self._obs == "pixels":
            return {"pixels/view": _f32(ms.obs) / 255.0, "pixels/goal": _f32(ms.goal_image) / 255.0}
        delta = ms.goal_pos - ms.pos
        bearing = jnp.arctan2(delta[1], delta[0]) - ms.yaw
        return jnp.stack(
            [jnp.linalg.norm(delta), jnp.cos(bearing), jnp.sin(bearing), ms.distance_to_goal, _f32(ms.collided)]
        ).astype(jnp.float32)

    def reset(self, rng: jax.Array) -> State:
        scene_key, episode_key = jax.random.split(rng)
        scene = jax.random.randint(scene_key, (), 0, self.maze.table.size)
        ms = self.maze.reset(episode_key, scene, self._difficulty)
        if self._obs == "pixels":
            fields = {f: getattr(ms, f) for f in ms.__dataclass_fields__}
            ms = MazeGoalState(**fields, goal_image=self.maze.goal_image(ms))
        zero = jnp.zeros((), jnp.float32)
        return State(
            pipeline_state=ms,
            obs=self._observe(ms),
            reward=zero,
            done=zero,
            metrics={"success": zero, "spl": zero},
        )

    def step(self, state: State, action: jax.Array) -> State:
        ms = self.maze.step(state.pipeline_state, jnp.argmax(action, axis=-1))
        m = maze.episode_metrics(ms, self.maze.config.success_distance)
        ended_now = ms.done & ~state.pipeline_state.done
        succeeded = ended_now & m["success"]
        return state.replace(
            pipeline_state=ms,
            obs=self._observe(ms),
            reward=ms.reward,
            done=_f32(ms.done),
            # updated, not replaced: brax's wrappers keep their own entries here (EvalWrapper's reward)
            metrics={
                **state.metrics,
                "success": _f32(succeeded),
                "spl": jnp.where(succeeded, m["spl"], 0.0).astype(jnp.float32),
            },
        )


# --------------------------------------------------------------------------------------
# Meta-World (MJX's JAX route, or MJX's Warp route batched)
# --------------------------------------------------------------------------------------


class MetaWorldBraxEnv(Env):
    """One Meta-World task on MJX as a brax env (see the module doc).

    backend:    "mjx" (MJX's JAX route, models adapted for it) or "warp" (MuJoCo Warp on the
                shipped models; needs mujoco-mjx[warp] >= 3.17 and `num_envs`).
    variations: "sample" (each reset draws the task's object and goal placement uniformly from
                its reset space, as envs.metaworld.collect does) or "eval" (one of upstream's
                50 MT50 evaluation placements, drawn uniformly).
    stop_on_success: end the episode (done) at the first success; off by default, as
                Meta-World, which only truncates at its 500-step horizon.
    num_envs:   None: unbatched (brax's VmapWrapper batches it); N: a batched env of N
                episodes whose reset takes keys [N, 2] (wrap it with `wrap_batched`).
    options:    the backend's options of envs.metaworld.make (e.g. cone="pyramidal").
    """

    def __init__(
        self,
        task: str,
        backend: str = "mjx",
        *,
        variations: str = "sample",
        goal_observable: bool = True,
        stop_on_success: bool = False,
        num_envs: int | None = None,
        **options,
    ):
        caps = metaworld_capabilities(backend)
        if not caps.pure_jax:
            pure = " or ".join(repr(b) for b in backends_with("pure_jax"))
            raise ValueError(
                f"metaworld brax env: backend must be {pure} (pure JAX), got {backend!r}; "
                "the native backend's CPU envs are envs.gym_envs.MetaWorldVectorEnv (Gymnasium)"
            )
        if not caps.per_env and num_envs is None:
            raise ValueError(f"metaworld brax env: backend {backend!r} steps whole batches only; pass num_envs")
        if num_envs is not None and (not isinstance(num_envs, int) or num_envs < 1):
            raise ValueError(f"metaworld brax env: num_envs must be None or an int >= 1, got {num_envs!r}")
        if variations not in METAWORLD_VARIATIONS:
            raise ValueError(
                f"metaworld brax env: unknown variations {variations!r}; "
                f"choose one of {', '.join(METAWORLD_VARIATIONS)}"
            )
        self.env = make_metaworld(
            task,
            num_envs or 1,
            backend,
            goal_observable=goal_observable,
            stop_on_success=stop_on_success,
            max_steps=NO_LIMIT,
            **options,
        )
        self.task = self.env.task
        self.num_envs = num_envs
        self._backend = backend
        self._eval_table = None
        if variations == "eval":
            seeds = range(reference.N_VARIATIONS)
            self._eval_table = jnp.asarray(eval_variations(self.task.name, seeds), jnp.float32)

    @property
    def batched(self) -> bool:
        return self.num_envs is not None

    @property
    def observation_size(self) -> int:
        return OBS_DIM

    @property
    def action_size(self) -> int:
        return ACTION_DIM

    @property
    def backend(self) -> str:
        return self._backend

    def _variation(self, rng: jax.Array) -> jax.Array:
        if self._eval_table is None:
            return sample_variation(self.task, rng)
        return self._eval_table[jax.random.randint(rng, (), 0, self._eval_table.shape[0])]

    def _brax_state(self, ms, old=None) -> State:
        """brax's State of a MjxState; `old`: the state it was stepped from (None: a reset)."""
        newly = jnp.zeros_like(ms.done) if old is None else ms.ever_success & ~old.ever_success
        metrics = {"success": _f32(newly)}
        return State(pipeline_state=ms, obs=ms.obs, reward=ms.reward, done=_f32(ms.done), metrics=metrics)

    def reset(self, rng: jax.Array) -> State:
        if self.batched:
            if rng.shape[:1] != (self.num_envs,):
                raise ValueError(f"{self.task.name}: a batched env's reset takes {self.num_envs} keys, got {rng.shape}")
            return self._brax_state(self.env.batch_reset(jax.vmap(self._variation)(rng)))
        return self._brax_state(self.env.reset_one(self._variation(rng)))

    def step(self, state: State, action: jax.Array) -> State:
        old = state.pipeline_state
        action = _f32(action)
        ms = self.env.batch_step(old, action) if self.batched else self.env.step_one(old, action)
        new = self._brax_state(ms, old)  # the wrappers' info and metrics entries are kept
        metrics = {**state.metrics, **new.metrics}
        return state.replace(
            pipeline_state=new.pipeline_state, obs=new.obs, reward=new.reward, done=new.done, metrics=metrics
        )


def wrap_batched(env: Env, episode_length: int = 500, action_repeat: int = 1) -> Env:
    """brax.envs.training.wrap for an env that is already batched (MetaWorldBraxEnv with
    num_envs): the time limit and auto-reset, without the VmapWrapper."""
    if not getattr(env.unwrapped, "batched", False):
        raise ValueError("wrap_batched is for batched envs (num_envs=...); use brax.envs.training.wrap")
    env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
    return brax_training.AutoResetWrapper(env)


# --------------------------------------------------------------------------------------
# Registration
# --------------------------------------------------------------------------------------

MAZE_NAME = "dualmind_maze"


def metaworld_name(task: str) -> str:
    """The brax name of a Meta-World task: "pick-place-v3" -> "metaworld_pick_place_v3"."""
    return "metaworld_" + task.replace("-", "_")


def register() -> tuple[str, ...]:
    """Registers the maze and the 50 Meta-World tasks with brax (done on import); the names."""
    brax.envs.register_environment(MAZE_NAME, MazeBraxEnv)
    names = [MAZE_NAME]
    for task in registry.ALL_TASKS:
        names.append(metaworld_name(task))
        brax.envs.register_environment(names[-1], functools.partial(MetaWorldBraxEnv, task))
    return tuple(names)


REGISTERED = register()

__all__ = [
    "MAZE_NAME",
    "MazeBraxEnv",
    "MazeGoalState",
    "MetaWorldBraxEnv",
    "NO_LIMIT",
    "REGISTERED",
    "metaworld_name",
    "register",
    "wrap_batched",
]
