"""MazeEnv: the ImageNav stand-in, with pure reset / step over a table of scenes.

    env = MazeEnv.from_names(["Convoy", "Beach"])          # or MazeEnv.from_split("eval")
    keys = jax.random.split(jax.random.key(0), 6)
    scenes = jnp.array([0, 0, 0, 1, 1, 1])                 # indices into env.names
    difficulty = jnp.array([0, 1, 2, 0, 1, 2])             # episodes.DIFFICULTIES
    state = jax.jit(jax.vmap(env.reset))(keys, scenes, difficulty)
    goal = jax.jit(jax.vmap(env.goal_image))(state)        # uint8 [6, 224, 224, 3]
    state = jax.jit(jax.vmap(env.step))(state, actions)    # actions: int32 [6]

The env is a pytree (the scene table are its leaves, the config is static), so it can
also be passed through jit as an argument: jax.jit(MazeEnv.step)(env, state, action).
A step on a done state returns it unchanged (reward 0), so a batch of episodes can run
in lock step until every one is done.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import struct

from .. import core
from . import anyangle, episodes, geodesic, motion, render, splits
from .config import MazeConfig
from .metrics import success
from .scene import Scene, SceneTable, build

# Habitat's reward shaping for ImageNav/PointNav: progress in geodesic distance, a slack
# penalty per step, and a bonus for a successful STOP.
SLACK_REWARD = -0.01
SUCCESS_REWARD = 2.5


@struct.dataclass
class MazeState(core.State):
    """One maze episode (vmap adds a leading batch axis to every field).

    Beyond core.State (obs, proprio, reward, done, steps):
    scene, difficulty: int32 [], the scene's index in the env's table, and the band
                       (-1 for an episode given by reset_to);
    pos: float32 [2] metres (x, y); yaw: float32 [] radians, 0 along +x, counter-clockwise;
    goal_pos, goal_yaw: the goal pose (goal_image renders the view from it);
    field: uint16 [F, F], geodesic centimetres to the goal on the fine grid;
    geodesic: float32 [], the start-goal shortest path length, any-angle (SPL's l, anyangle.py);
    distance_to_goal: float32 [], the geodesic distance now, from the field (success, reward);
    path_length: float32 [], metres walked (SPL's p);
    called_stop, collided: bool [], STOP was taken; the last forward step hit a wall;
    valid: bool [], the draw found a start in the difficulty band (episodes.py).
    """

    scene: jax.Array
    difficulty: jax.Array
    pos: jax.Array
    yaw: jax.Array
    goal_pos: jax.Array
    goal_yaw: jax.Array
    field: jax.Array
    geodesic: jax.Array
    distance_to_goal: jax.Array
    path_length: jax.Array
    called_stop: jax.Array
    collided: jax.Array
    valid: jax.Array


# What a step can change; keep_if_done selects only these, the field passes through.
# The frame is not among them: it is rendered after the selection, from the kept pose, so
# a done episode re-renders its last frame exactly (selecting 150 KB frames instead, XLA
# fuses the select into the renderer's byte conversion and the step runs at half speed).
_STEP_FIELDS = ("done", "steps", "pos", "yaw", "distance_to_goal", "path_length", "called_stop", "collided")


@struct.dataclass
class MazeEnv:
    table: SceneTable
    config: MazeConfig = struct.field(pytree_node=False, default=MazeConfig())

    @classmethod
    def from_names(cls, names: Sequence[str], config: MazeConfig = MazeConfig()) -> MazeEnv:
        """An env over the named scenes (see `python -m envs.maze`), in that order."""
        if isinstance(names, str):
            raise TypeError("from_names takes a sequence of scene names, not one string")
        return cls(table=SceneTable.stack([build(n, config) for n in names]), config=config)

    @classmethod
    def from_scenes(cls, scenes: Sequence[Scene], config: MazeConfig = MazeConfig()) -> MazeEnv:
        """An env over scenes built by hand (scene.from_layout), e.g. for tests."""
        return cls(table=SceneTable.stack(list(scenes)), config=config)

    @classmethod
    def from_split(cls, split: str, config: MazeConfig = MazeConfig()) -> MazeEnv:
        return cls.from_names(splits.scene_names(split), config)

    @property
    def names(self) -> tuple[str, ...]:
        return self.table.names

    @property
    def num_actions(self) -> int:
        return motion.NUM_ACTIONS

    @property
    def max_steps(self) -> int:
        return self.config.max_steps

    def scene_index(self, name: str) -> int:
        if name not in self.table.names:
            splits.split_of(name)  # an unknown name gets the list of valid ones
            raise ValueError(f"scene {name!r} is not in this env; it has {', '.join(self.names)}")
        return self.table.names.index(name)

    # --- pure functions -------------------------------------------------------------

    def render(self, scene: jax.Array, pos: jax.Array, yaw: jax.Array) -> jax.Array:
        """uint8 [H, W, 3]: the camera view from a pose in a scene of the table."""
        return render.render(self.table, scene, pos, yaw, self.config)

    def goal_image(self, state: MazeState) -> jax.Array:
        """The view from the goal pose: ImageNav's goal, the model's prompt."""
        return self.render(state.scene, state.goal_pos, state.goal_yaw)

    def _observe(self, scene, pos, yaw):
        if not self.config.render_obs:
            return jnp.zeros(self.config.obs_shape, jnp.uint8)
        return self.render(scene, pos, yaw)

    def _proprio(self, pos, yaw, goal_pos):
        """The state vector: zero, or with config.pointgoal the goal's (distance, cos bearing,
        sin bearing) in the agent's frame (bearing 0 straight ahead, positive to the left:
        the direction a TURN_LEFT turns towards)."""
        if not self.config.pointgoal:
            return core.zero_proprio()
        delta = goal_pos - pos
        bearing = jnp.arctan2(delta[1], delta[0]) - yaw
        return core.pad_state(jnp.stack([jnp.linalg.norm(delta), jnp.cos(bearing), jnp.sin(bearing)]))

    def reset(self, rng: jax.Array, scene: jax.Array, difficulty: jax.Array = 3) -> MazeState:
        """A new episode in scene `scene` (index into self.names) whose geodesic start-goal
        distance lies in band `difficulty` (index into episodes.DIFFICULTIES; 3 = "any")."""
        scene = jnp.asarray(scene, jnp.int32)
        ep = episodes.sample(self.table, scene, jnp.asarray(difficulty, jnp.int32), rng, self.config)
        return self._begin(scene, difficulty, ep)

    def reset_to(
        self,
        scene: jax.Array,
        start_pos: jax.Array,
        start_yaw: jax.Array,
        goal_pos: jax.Array,
        goal_yaw: jax.Array,
        difficulty: jax.Array = -1,
    ) -> MazeState:
        """An episode with given start and goal poses, for fixed episode lists and
        hand-built tests. The distance field grows from the fine cell holding the goal;
        `valid` is False if the start cannot reach it (or either pose is not free). SPL's l
        is the any-angle length between the two positions."""
        cfg = self.config
        scene = jnp.asarray(scene, jnp.int32)
        start_pos = jnp.asarray(start_pos, jnp.float32)
        goal_pos = jnp.asarray(goal_pos, jnp.float32)
        cell = jnp.clip(jnp.floor(goal_pos / cfg.fine_size).astype(jnp.int32), 0, cfg.fine - 1)
        free = self.table.free[scene]
        units = geodesic.distance_field(free, cell[1] * cfg.fine + cell[0])
        field = geodesic.field_to_cm(units, cfg)
        on_grid = geodesic.lookup(field, start_pos, cfg)
        l = anyangle.length(start_pos, goal_pos, *anyangle.table_graph(self.table, scene), cfg.radius)
        # a start closer than the radius to a wall sees nothing: the lattice's distance then
        l = jnp.where(jnp.isfinite(l), l, on_grid)
        ep = episodes.Episode(
            start_pos=start_pos,
            start_yaw=jnp.asarray(start_yaw, jnp.float32),
            goal_pos=goal_pos,
            goal_yaw=jnp.asarray(goal_yaw, jnp.float32),
            field=field,
            geodesic=l,
            valid=jnp.isfinite(on_grid) & free[cell[1], cell[0]],
        )
        return self._begin(scene, difficulty, ep)

    def _begin(self, scene, difficulty, ep: episodes.Episode) -> MazeState:
        return MazeState(
            obs=self._observe(scene, ep.start_pos, ep.start_yaw),
            proprio=self._proprio(ep.start_pos, ep.start_yaw, ep.goal_pos),
            reward=jnp.float32(0.0),
            done=jnp.bool_(False),
            steps=jnp.int32(0),
            scene=scene,
            difficulty=jnp.asarray(difficulty, jnp.int32),
            pos=ep.start_pos,
            yaw=ep.start_yaw,
            goal_pos=ep.goal_pos,
            goal_yaw=ep.goal_yaw,
            field=ep.field,
            geodesic=ep.geodesic,
            distance_to_goal=geodesic.lookup(ep.field, ep.start_pos, self.config),
            path_length=jnp.float32(0.0),
            called_stop=jnp.bool_(False),
            collided=jnp.bool_(False),
            valid=ep.valid,
        )

    def step(self, state: MazeState, action: jax.Array) -> MazeState:
        cfg = self.config
        action = jnp.clip(jnp.asarray(action, jnp.int32), 0, motion.NUM_ACTIONS - 1)
        stop = action == motion.STOP
        moved, collided = motion.forward(self.table.walls, state.scene, state.pos, state.yaw, cfg)
        is_forward = action == motion.MOVE_FORWARD
        pos = jnp.where(is_forward, moved, state.pos)
        yaw = motion.turn(state.yaw, action, cfg)
        dist = geodesic.lookup(state.field, pos, cfg)
        dist = jnp.where(jnp.isfinite(dist), dist, state.distance_to_goal)
        steps = state.steps + 1
        succeeded = success(stop, dist, cfg.success_distance)  # geodesic, strict: Habitat's Success
        reward = (state.distance_to_goal - dist) + SLACK_REWARD + jnp.where(succeeded, SUCCESS_REWARD, 0.0)
        new = state.replace(
            done=stop | (steps >= cfg.max_steps),
            steps=steps,
            pos=pos,
            yaw=yaw,
            distance_to_goal=dist,
            path_length=state.path_length + jnp.linalg.norm(pos - state.pos),
            called_stop=stop,
            collided=is_forward & collided,
        )
        new = core.keep_if_done(state, new, _STEP_FIELDS)
        return new.replace(
            obs=self._observe(new.scene, new.pos, new.yaw),
            proprio=self._proprio(new.pos, new.yaw, new.goal_pos),
            reward=jnp.where(state.done, 0.0, reward).astype(jnp.float32),
        )
