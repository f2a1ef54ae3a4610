"""A tiny learnable domain for tests and smoke runs: a dot that the action moves to a goal.

No simulator is needed, yet every part of the model has something to learn:
- the frames show only the dot, and it moves by STEP * action per step (rendered with
  sub-pixel precision), so consecutive frames reveal the action (inverse dynamics);
- the goal is not in the state or the frames, only in the prompt: the text names the
  corner it lies in, the prompt image shows the dot at the goal (ImageNav-style goal image),
  so a prompt-conditioned policy beats an unconditioned one;
- the expert acts with a clipped proportional step towards the goal plus a little noise,
  in Meta-World's action layout, and the episode ends at first success.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dm_jax.data.episodes import DatasetWriter, Episode, EpisodeDataset
from dm_jax.tokenize import metaworld_action, pad_state

# task name -> (prompt text, corner the goal is drawn around)
TASKS = {
    "reach-top-left": ("move the dot to the top left", (-1.0, -1.0)),
    "reach-top-right": ("move the dot to the top right", (1.0, -1.0)),
    "reach-bottom-left": ("move the dot to the bottom left", (-1.0, 1.0)),
    "reach-bottom-right": ("move the dot to the bottom right", (1.0, 1.0)),
}
STEP = 0.1  # position change per unit action, in a [-1, 1]^2 arena (2.5 px at S=64)
SUCCESS_RADIUS = 0.08
ACTION_NOISE = 0.1
BACKGROUND = (40, 40, 48)  # RGB
DOT = (255, 160, 40)


def render(pos: np.ndarray, frame_size: int) -> np.ndarray:
    """uint8 [S, S, 3]: the dot at `pos` (x right, y down, each in [-1, 1])."""
    img = np.empty((frame_size, frame_size, 3), np.uint8)
    img[:] = BACKGROUND
    margin = 0.1 * frame_size  # the dot stays whole inside the frame at the arena's edge
    centre = margin + (np.asarray(pos) + 1.0) / 2.0 * (frame_size - 1 - 2 * margin)
    radius = max(1.5, 0.06 * frame_size)
    shift = 4  # cv2 draws in 1/16 pixel units, so a sub-pixel move still changes the frame
    cv2.circle(
        img,
        tuple(int(round(c * (1 << shift))) for c in centre),
        int(round(radius * (1 << shift))),
        DOT,
        thickness=-1,
        lineType=cv2.LINE_AA,
        shift=shift,
    )
    return img


def expert_action(pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The 2-d move that lands on the goal, clipped to [-1, 1] per axis."""
    return np.clip((goal - pos) / STEP, -1.0, 1.0)


def make_episode(episode_seed: int, *, frame_size: int = 64, max_len: int = 20) -> Episode:
    """One expert episode, a pure function of `episode_seed` (stored as Episode.seed)."""
    rng = np.random.default_rng(episode_seed)
    names = sorted(TASKS)
    task = names[int(rng.integers(len(names)))]
    text, corner = TASKS[task]
    goal = np.clip(0.55 * np.array(corner) + rng.uniform(-0.3, 0.3, 2), -0.95, 0.95)
    while True:
        start = rng.uniform(-0.9, 0.9, 2)
        if np.linalg.norm(start - goal) > 0.5:
            break

    pos, positions, actions, rewards, successes = start.copy(), [], [], [], []
    for _ in range(max_len):
        a = np.clip(expert_action(pos, goal) + rng.normal(0.0, ACTION_NOISE, 2), -1.0, 1.0)
        positions.append(pos.copy())  # o_t is stored with the a_t taken from it (docs/design.md, Data protocol)
        actions.append(a)
        pos = np.clip(pos + STEP * a, -1.0, 1.0)
        dist = float(np.linalg.norm(pos - goal))
        rewards.append(1.0 - dist / (2 * np.sqrt(2)))
        successes.append(dist < SUCCESS_RADIUS)
        if successes[-1]:
            break

    a4 = np.concatenate([np.array(actions), np.zeros((len(actions), 2))], axis=1)
    frames = None
    prompt_image = None
    if frame_size > 0:
        frames = np.stack([render(p, frame_size) for p in positions])
        prompt_image = render(goal, frame_size)
    return Episode(
        task=task,
        domain="metaworld",
        state=pad_state(np.array(positions, np.float32)),
        action=metaworld_action(a4.astype(np.float32)),
        reward=np.array(rewards, np.float32),
        success=np.array(successes),
        frames=frames,
        prompt_text=text,
        prompt_image=prompt_image,
        seed=episode_seed,
        extra={"goal": goal.tolist(), "start": start.tolist()},
    )


def episode_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def write_synthetic_dataset(
    root, num_episodes: int, *, seed: int, frame_size: int = 64, max_len: int = 20, image_format: str = "jpeg"
) -> EpisodeDataset:
    """Writes episodes 0..num_episodes-1 (episode i from episode_seed(seed, i)) and returns
    the reader. Resumable: episodes already in `root` are kept and not regenerated, so a
    crashed or shorter earlier call just continues. frame_size=0 writes state-only data."""
    with DatasetWriter(Path(root), image_format=image_format) as writer:
        for i in range(writer.num_episodes, num_episodes):
            writer.append(make_episode(episode_seed(seed, i), frame_size=frame_size, max_len=max_len))
    return EpisodeDataset(root)
