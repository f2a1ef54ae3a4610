"""The example images of docs/maze.md: `python -m envs.maze.figures [--out docs/img]`.

maze_examples.png: per scene, the top-down map with an expert episode (start, path, goal),
    the first observation, and the goal image.
maze_expert_frames.png: frames along one expert episode, the goal image last.
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from cmdline import examples as example_commands  # this module's examples() draws a figure

from . import textures
from .env import MazeEnv
from .expert import expert_action


def _episode(env: MazeEnv, scene: int, difficulty: int, seed: int, steps: int = 120):
    """One expert episode: the states' positions, yaws and frames, and the goal image."""
    state = env.reset(jax.random.key(seed), scene, difficulty)

    def body(s, _):
        n = env.step(s, expert_action(env, s))
        return n, (n.pos, n.yaw, n.obs, n.done)

    _, (pos, yaw, obs, done) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))(state)
    last = int(np.argmax(np.asarray(done))) + 1 if bool(np.asarray(done).any()) else steps
    pos = np.concatenate([np.asarray(state.pos)[None], np.asarray(pos)[:last]])
    yaw = np.concatenate([np.asarray(state.yaw)[None], np.asarray(yaw)[:last]])
    obs = np.concatenate([np.asarray(state.obs)[None], np.asarray(obs)[:last]])
    return state, pos, yaw, obs, np.asarray(jax.jit(env.goal_image)(state))


def _map_image(env: MazeEnv, scene: int) -> np.ndarray:
    walls = np.asarray(env.table.walls[scene])
    faces = np.asarray(env.table.face_tex[scene])
    poster = ((faces >= textures.POSTER_BASE) & (faces < textures.DOOR)).any(-1) & walls
    img = np.where(walls[..., None], 0.25, 0.93) * np.ones(3)
    img[poster] = (0.85, 0.2, 0.2)
    return img


def _draw_map(ax, env, scene, pos, yaw, state):
    g = env.config.grid * env.config.cell_size
    ax.imshow(_map_image(env, scene), origin="lower", extent=(0, g, 0, g), interpolation="nearest")
    ax.plot(pos[:, 0], pos[:, 1], "-", color="tab:blue", lw=1.5)
    for p, y, c, label in (
        (pos[0], yaw[0], "tab:green", "start"),
        (np.asarray(state.goal_pos), float(state.goal_yaw), "tab:orange", "goal"),
    ):
        ax.plot(*p, "o", color=c, ms=6, label=label)
        ax.arrow(p[0], p[1], 0.6 * np.cos(y), 0.6 * np.sin(y), color=c, width=0.06, length_includes_head=True)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_xticks([])
    ax.set_yticks([])


def examples(env: MazeEnv, path: str, difficulty: int = 2) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(env.names), 3, figsize=(9, 3 * len(env.names)))
    for i, name in enumerate(env.names):
        state, pos, yaw, obs, goal = _episode(env, i, difficulty, seed=i)
        _draw_map(axes[i, 0], env, i, pos, yaw, state)
        axes[i, 0].set_title(f"{name}: expert, l = {float(state.geodesic):.1f} m, {len(pos) - 1} steps", fontsize=8)
        axes[i, 1].imshow(obs[0])
        axes[i, 1].set_title("observation at the start", fontsize=8)
        axes[i, 2].imshow(goal)
        axes[i, 2].set_title("goal image", fontsize=8)
        for ax in axes[i, 1:]:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def expert_frames(env: MazeEnv, path: str, scene: int = 0, frames: int = 6) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state, pos, yaw, obs, goal = _episode(env, scene, 1, seed=100)
    picks = np.linspace(0, len(obs) - 1, frames).round().astype(int)
    fig, axes = plt.subplots(1, frames + 1, figsize=(2.2 * (frames + 1), 2.5))
    for ax, t in zip(axes, picks):
        ax.imshow(obs[t])
        ax.set_title(f"step {t}", fontsize=8)
        ax.axis("off")
    axes[-1].imshow(goal)
    axes[-1].set_title("goal image", fontsize=8)
    axes[-1].axis("off")
    fig.suptitle(f"{env.names[scene]}: an expert episode (medium, l = {float(state.geodesic):.1f} m)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m envs.maze.figures",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=example_commands("python -m envs.maze.figures --out docs/img --scenes Convoy Beach"),
    )
    parser.add_argument("--out", default="docs/img")
    parser.add_argument("--scenes", nargs="+", default=["Convoy", "Beach"])
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    env = MazeEnv.from_names(args.scenes)
    examples(env, os.path.join(args.out, "maze_examples.png"))
    expert_frames(env, os.path.join(args.out, "maze_expert_frames.png"))
    print(f"wrote {args.out}/maze_examples.png, {args.out}/maze_expert_frames.png")


if __name__ == "__main__":
    main()
