"""A pure-JAX maze standing in for Habitat ImageNav (docs/maze.md).

from envs.maze import MazeEnv, expert_action, episode_metrics
"""

from .config import MazeConfig
from .env import MazeEnv, MazeState
from .episodes import BANDS, DIFFICULTIES, difficulty_index
from .expert import expert_action, rollout
from .metrics import episode_metrics, spl, success
from .motion import MOVE_FORWARD, NUM_ACTIONS, STOP, TURN_LEFT, TURN_RIGHT
from .splits import SPLITS, scene_names, split_of

__all__ = [
    "MazeConfig",
    "MazeEnv",
    "MazeState",
    "BANDS",
    "DIFFICULTIES",
    "difficulty_index",
    "expert_action",
    "rollout",
    "episode_metrics",
    "spl",
    "success",
    "STOP",
    "MOVE_FORWARD",
    "TURN_LEFT",
    "TURN_RIGHT",
    "NUM_ACTIONS",
    "SPLITS",
    "scene_names",
    "split_of",
]
