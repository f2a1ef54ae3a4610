"""The maze's physical and camera constants, as one frozen (hashable) dataclass.

The defaults follow Habitat ImageNav as the paper ran it: a LoCoBot-sized agent
(radius 0.18 m), 0.25 m forward steps, 30 degree turns, 1000 steps, success within 1.0 m,
a 90 degree camera at 1.25 m, 224x224 RGB (docs/design.md, Evaluation: ImageNav maze). Being hashable, a config can be a
static argument of a jitted function and a key of the scene cache.
"""

from __future__ import annotations

import dataclasses
import math

from dm_jax.tokenize import HORIZONS


@dataclasses.dataclass(frozen=True)
class MazeConfig:
    # Scene grid: every scene is padded to grid x grid cells of cell_size metres.
    grid: int = 16
    cell_size: float = 1.0
    # Geodesic distance field resolution: fine cells per grid cell (0.1 m at the default).
    fine_per_cell: int = 10

    # Agent (Habitat's LoCoBot defaults).
    radius: float = 0.18
    forward_step: float = 0.25
    turn_degrees: float = 30.0
    max_steps: int = HORIZONS["maze"]
    success_distance: float = 1.0

    # Camera and walls.
    image_size: int = 224
    hfov_degrees: float = 90.0
    camera_height: float = 1.25
    wall_height: float = 2.5
    # Render an observation in reset/step. Off for expert-only rollouts (metrics, tests),
    # which then carry a [0, 0, 3] placeholder `obs` and skip the raycaster entirely.
    render_obs: bool = True
    # Habitat PointNav's GPS+compass sensor in the state vector: the goal's straight-line
    # distance and bearing in the agent's frame, as (distance m, cos bearing, sin bearing) in
    # its first three entries (the rest stay zero). Off, the maze's state vector is all zero,
    # as ImageNav's is; on, it is a control that tells whether the training pipeline learns
    # to navigate once the goal is legible without the goal image.
    pointgoal: bool = False
    # Legible scenes (docs/maze.md, Scenes and splits): every straight wall of a room or
    # corridor its own finish and, where it is two cells or longer, a poster, where the default
    # gives a room one finish and one or two posters. Off, the scenes the recorded results used.
    legible: bool = False

    def __post_init__(self):
        if self.radius >= self.cell_size / 2:
            raise ValueError("radius must be below half a cell: corridors are one cell wide")
        if self.forward_step / 2 >= self.radius:
            # Collision handling moves in two half steps; each must stay shorter than the
            # radius so that the centre never enters a wall cell (see motion.py).
            raise ValueError("forward_step must be less than twice the radius")

    @property
    def fine(self) -> int:
        """Fine cells per side of the distance field."""
        return self.grid * self.fine_per_cell

    @property
    def fine_size(self) -> float:
        return self.cell_size / self.fine_per_cell

    @property
    def turn(self) -> float:
        return math.radians(self.turn_degrees)

    @property
    def focal(self) -> float:
        """Focal length in pixels of a pinhole camera with the horizontal FOV."""
        return self.image_size / 2 / math.tan(math.radians(self.hfov_degrees) / 2)

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (self.image_size, self.image_size, 3) if self.render_obs else (0, 0, 3)
