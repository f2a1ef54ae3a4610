"""Attention maps over an episode, as in the paper's Fig. 14: where each of the TokenLearner's
image tokens looks in the frame, and how the policy's cross-attention weighs the prompt.

    python -m eval.attention --checkpoint runs/p2 --task pick-place-v3 --out att.png
    python -m eval.attention --checkpoint runs/maze/phase2 --scene Convoy --difficulty medium --out att.gif

The agent (dm_jax.agent.Agent) acts through one episode: on Meta-World the task's seed-th
evaluation variation (native backend, frames from its OpenGL renderer, the task description
as the prompt), in the maze the first episode eval.habitat draws for the seed, scene and
difficulty (the goal image as the prompt). Every step's attention weights come from the
forward pass that chose the step's action (Agent.act_with_attention).

A PNG shows `--frames` steps spread over the episode, a row each: the frame; each image
token's spatial map (its softmax over the g x g patches) over the frame, scaled to the map's
own maximum; and the cross-attention from the token the policy head reads (this step's
state token) to the prompt tokens, averaged over heads: for a text prompt one column per
layer over its word pieces, for a goal-image prompt the weights on the goal image's patches
averaged over layers as well. A GIF (`--out *.gif`) shows every step as such a row.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from dm_jax.prompts.args import add_prompt_args

CELL_PX = 130  # one image panel
TEXT_PANEL_PX = 130  # the text prompt's heatmap
WORD_LABELS_PX = 100  # the text prompt's word labels, right of its heatmap
MARGIN_PX = dict(left=34, right=12, top=84, bottom=26)
ROW_GAP_PX, DPI = 26, 100
OUT_SUFFIXES = (".png", ".gif")


@dataclasses.dataclass
class Episode:
    """One episode's frames and attention weights, step by step."""

    title: str
    frames: np.ndarray  # uint8 [T, H, W, 3]: what the agent saw at each step
    maps: np.ndarray  # float [T, K, g, g]: the TokenLearner's spatial maps
    prompt: np.ndarray  # float [T, layers, heads, P]: cross-attention on the valid prompt tokens
    words: list[str] | None = None  # a text prompt's tokens
    goal: np.ndarray | None = None  # uint8 [H, W, 3]: a goal-image prompt

    @property
    def steps(self) -> int:
        return len(self.frames)


class Recorder:
    """Collects each step's frame and attention (Agent.act_with_attention's dict, env 0)."""

    def __init__(self):
        self.frames, self.maps, self.prompt = [], [], []

    def add(self, frame, attention: dict) -> None:
        valid = np.asarray(attention["prompt_mask"][0], bool)
        self.frames.append(np.asarray(frame))
        self.maps.append(np.asarray(attention["image_tokens"][0]))
        self.prompt.append(np.asarray(attention["prompt"][0])[..., valid])

    def episode(self, title: str, **prompt) -> Episode:
        if not self.frames:
            raise ValueError("the episode has no steps")
        return Episode(title, np.stack(self.frames), np.stack(self.maps), np.stack(self.prompt), **prompt)


def check_agent(agent) -> None:
    """The maps need TokenLearner image tokens and a cross-attention prompt."""
    agent.require_policy()
    if agent.cfg.tokenization != "multi":
        raise ValueError(
            f"{agent.where} has tokenization {agent.cfg.tokenization!r}: the spatial attention maps are the "
            f"TokenLearner's, which only tokenization 'multi' has"
        )
    if agent.objective.prompt_mode != "xattn":
        raise ValueError(
            f"{agent.where} takes its prompt by {agent.objective.prompt_mode!r}: the prompt weights shown are "
            f"those of the cross-attention layers (prompt_mode 'xattn')"
        )


# ------------------------------------------------------------------ episodes
def metaworld_episode(agent, task: str, *, seed: int = 0, max_steps: int | None = None, greedy: bool = True):
    """One episode of a Meta-World task (native backend) with every step's attention."""
    from envs.metaworld import make, registry
    from envs.metaworld.variations import eval_variations

    names = registry.resolve([task])
    if len(names) != 1:
        raise ValueError(f"--task {task!r} names {len(names)} tasks; give one task")
    task = names[0]
    check_agent(agent)
    text = registry.DESCRIPTIONS[task]
    env = make(task, 1, "native", **({"max_steps": max_steps} if max_steps else {}))
    rec = Recorder()
    try:
        state = env.reset(eval_variations(task, [seed]))
        ctx, prompt = agent.init_context(1), agent.prompt_for_texts([text])
        while not bool(np.asarray(state.done)[0]):
            frames, state = env.render(state)
            obs = dict(image=frames, state=np.asarray(state.proprio), timestep=np.asarray(state.steps))
            rng = jax.random.fold_in(jax.random.PRNGKey(seed), len(rec.frames))
            actions, ctx, att = agent.act_with_attention(ctx, obs, prompt, rng, domain="metaworld", greedy=greedy)
            rec.add(frames[0], att)
            state = env.step(state, np.asarray(actions))
        outcome = "success" if bool(np.asarray(state.ever_success)[0]) else "no success"
    finally:
        env.close()
    words = text_token_labels(agent.prompt_encoder("text"), text, rec.prompt[0].shape[-1])
    return rec.episode(f'{task} (seed {seed}): "{text}", {outcome} in {len(rec.frames)} steps', words=words)


def maze_episode(
    agent, scene: str, *, difficulty: str = "easy", seed: int = 0, max_steps: int | None = None, greedy: bool = True
):
    """The first eval.habitat episode of a maze scene and difficulty with every step's attention."""
    from envs.maze import DIFFICULTIES, MazeEnv, episode_metrics
    from eval.habitat import episode_keys

    if difficulty not in DIFFICULTIES:
        raise ValueError(f"unknown difficulty {difficulty!r}; valid: {', '.join(DIFFICULTIES)}")
    check_agent(agent)
    env = MazeEnv.from_names([scene])
    d = DIFFICULTIES.index(difficulty)
    states = jax.jit(jax.vmap(env.reset))(
        episode_keys(seed, scene, d, 1), jnp.zeros(1, jnp.int32), jnp.full(1, d, jnp.int32)
    )
    goals = jax.jit(jax.vmap(env.goal_image))(states)
    ctx, prompt = agent.init_context(1), agent.prompt_for_goal_images(goals)
    step = jax.jit(jax.vmap(env.step))
    rec = Recorder()
    for t in range(max_steps or env.max_steps):
        if bool(states.done[0]):
            break
        obs = dict(image=states.obs, state=states.proprio, timestep=states.steps)
        actions, ctx, att = agent.act_with_attention(
            ctx, obs, prompt, jax.random.fold_in(jax.random.PRNGKey(seed), t), domain="maze", greedy=greedy
        )
        rec.add(states.obs[0], att)
        states = step(states, actions)
    geodesic = float(states.geodesic[0])
    outcome = "success" if bool(episode_metrics(states, env.config.success_distance)["success"][0]) else "no success"
    title = f"{scene}, {difficulty} (seed {seed}, {geodesic:.1f} m to the goal): {outcome} in {len(rec.frames)} steps"
    return rec.episode(title, goal=np.asarray(goals[0]))


def text_token_labels(encoder, text: str, count: int) -> list[str]:
    """The tokens a text prompt's features stand for, as the checkpoint's text encoder splits
    the text; `token i` labels where that split does not give `count` tokens."""
    labels: list[str] = []
    if encoder.pooled:
        labels = ["(pooled prompt)"]
    elif encoder.text.name == "hashed-words":
        from dm_jax.prompts import hashed

        labels = hashed.tokenize_words(text)[:32] or ["<empty>"]  # encode_one's max_len
    elif encoder.text.name == "minilm":
        tok = encoder.text.tokenizer
        vocab = {i: w for w, i in tok.vocab.items()}
        labels = [vocab[i] for i in tok.encode(text)]
    elif encoder.text.name == "clip":
        tok = encoder.text.tokenizer
        ids = [tok.sot_id] + tok.encode(text)[: tok.context - 2] + [tok.eot_id]
        labels = [tok.decoder[i].replace("</w>", "") for i in ids]
    return labels if len(labels) == count else [f"token {i}" for i in range(count)]


# ------------------------------------------------------------------ drawing
def pick_steps(steps: int, count: int) -> list[int]:
    """`count` steps spread evenly over an episode of `steps`, the first and the last included."""
    return sorted(set(np.linspace(0, steps - 1, max(1, min(count, steps))).round().astype(int).tolist()))


def figure_size(num_tokens: int, rows: int, text_prompt: bool) -> tuple[int, int]:
    """(width, height) in pixels of a figure of `rows` steps."""
    m = MARGIN_PX
    prompt = TEXT_PANEL_PX + WORD_LABELS_PX if text_prompt else CELL_PX
    width = m["left"] + (num_tokens + 1) * CELL_PX + prompt + m["right"]
    return width, m["top"] + rows * CELL_PX + (rows - 1) * ROW_GAP_PX + m["bottom"]


def _figure(ep: Episode, steps: list[int]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k, text = ep.maps.shape[1], ep.words is not None
    w, h = figure_size(k, len(steps), text)
    fig = plt.figure(figsize=(w / DPI, h / DPI), dpi=DPI)
    m = MARGIN_PX
    prompt_px = TEXT_PANEL_PX if text else CELL_PX
    gs = fig.add_gridspec(
        len(steps),
        k + 2,
        width_ratios=[CELL_PX] * (k + 1) + [prompt_px],
        left=m["left"] / w,
        right=1 - (m["right"] + (WORD_LABELS_PX if text else 0)) / w,
        top=1 - m["top"] / h,
        bottom=m["bottom"] / h,
        wspace=0.04,
        hspace=ROW_GAP_PX / CELL_PX,
    )
    vmax = float(ep.prompt.mean(2).max()) if text else None
    for row, t in enumerate(steps):
        axes = [fig.add_subplot(gs[row, c]) for c in range(k + 2)]
        _draw_step(ep, t, axes, vmax, titles=row == 0)
    g = ep.maps.shape[-1]
    prompt_mean = "heads" if text else "heads and layers"
    fig.suptitle(
        f"{ep.title}\nimage tokens: the TokenLearner's softmax over the {g}x{g} patches, each map scaled to its "
        f"maximum (a uniform map is 1/{g * g} a patch)\nprompt: cross-attention from the step's state token, "
        f"mean over {prompt_mean}",
        fontsize=8,
    )
    return fig


def _draw_step(ep: Episode, t: int, axes, vmax, titles: bool) -> None:
    frame = ep.frames[t]
    hgt, wid = frame.shape[:2]
    axes[0].imshow(frame)
    axes[0].set_ylabel(f"step {t}", fontsize=8)
    if titles:
        axes[0].set_title("frame", fontsize=8)
    for i, ax in enumerate(axes[1:-1]):
        amap = ep.maps[t, i]
        ax.imshow(frame)
        ax.imshow(
            amap / max(float(amap.max()), 1e-12),
            cmap="jet",
            alpha=0.5,
            vmin=0,
            vmax=1,
            extent=(0, wid, hgt, 0),
            interpolation="bilinear",
        )
        ax.text(2, hgt - 4, f"max {amap.max():.2f}", color="white", fontsize=6)
        if titles:
            ax.set_title(f"image token {i + 1}", fontsize=8)
    for ax in axes[:-1]:
        ax.set_xticks([])
        ax.set_yticks([])
    prompt = ep.prompt[t].mean(1)  # [layers, P]: mean over heads
    ax = axes[-1]
    if ep.words is not None:
        ax.imshow(prompt.T, cmap="viridis", vmin=0, vmax=vmax, aspect="auto")
        ax.set_yticks(range(len(ep.words)), ep.words, fontsize=6)
        ax.set_xticks(range(prompt.shape[0]), [f"layer {i + 1}" for i in range(prompt.shape[0])], fontsize=6)
        ax.yaxis.tick_right()
        if titles:
            ax.set_title("text prompt", fontsize=8)
        for (token, layer), value in np.ndenumerate(prompt.T):  # the weights as numbers: no colour bar to read
            ink = "black" if value > 0.6 * vmax else "white"
            ax.text(layer, token, f"{value:.2f}", ha="center", va="center", fontsize=5, color=ink)
    else:
        _draw_goal(ax, ep.goal, prompt.mean(0), titles)


def _draw_goal(ax, goal, weights, titles: bool) -> None:
    """The goal image with the cross-attention on its patch tokens over it (scaled to the
    maximum); a global token beyond the patch grid is given as a number."""
    n = len(weights)
    g = int(round(n**0.5))
    glob = None
    if g * g != n:
        g = int(round((n - 1) ** 0.5))
        glob = float(weights[-1]) if g * g == n - 1 else None
    ax.imshow(goal)
    if g * g in (n, n - 1) and g > 1:
        patches = weights[: g * g].reshape(g, g)
        hgt, wid = goal.shape[:2]
        ax.imshow(
            patches / max(float(patches.max()), 1e-12),
            cmap="jet",
            alpha=0.5,
            vmin=0,
            vmax=1,
            extent=(0, wid, hgt, 0),
            interpolation="bilinear",
        )
        note = f"patch max {patches.max():.2f}" + (f", global {glob:.2f}" if glob is not None else "")
        ax.text(2, hgt - 4, note, color="white", fontsize=6)
    ax.set_xticks([])
    ax.set_yticks([])
    if titles:
        ax.set_title("goal-image prompt", fontsize=8)


def _image(fig):
    """The figure's pixels as a 256-colour PIL image: a grid of frames and heat maps is
    several times smaller so than as full RGB, with no visible loss."""
    import matplotlib.pyplot as plt
    from PIL import Image

    fig.canvas.draw()
    image = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3]).quantize(256)
    plt.close(fig)
    return image


def write_png(ep: Episode, path: str, frames: int = 6) -> list[int]:
    """The grid of `frames` steps; returns the steps shown."""
    steps = pick_steps(ep.steps, frames)
    _image(_figure(ep, steps)).save(path, optimize=True)
    return steps


def write_gif(ep: Episode, path: str, fps: int = 4) -> None:
    """Every step as one frame of a GIF (a one-row figure each)."""
    images = [_image(_figure(ep, [t])) for t in range(ep.steps)]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m eval.attention",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python -m eval.attention --checkpoint runs/p2 --task pick-place-v3 --max-steps 80 "
        "--out att.png",
    )
    ap.add_argument("--checkpoint", required=True, help="a Phase II checkpoint of an image model (workdir or step)")
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--task", help="a Meta-World task, e.g. pick-place-v3")
    where.add_argument("--scene", help="a maze scene, e.g. Convoy")
    ap.add_argument("--difficulty", default="easy", help="maze: easy, medium or hard (default easy)")
    ap.add_argument("--seed", type=int, default=0, help="which evaluation episode (default 0)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop the episode here (default: the env's horizon)")
    ap.add_argument("--frames", type=int, default=6, help="PNG: the steps shown, spread over the episode")
    ap.add_argument("--sample", action="store_true", help="sample actions instead of greedy decoding")
    ap.add_argument("--out", required=True, help="a .png (a grid of --frames steps) or .gif (every step)")
    add_prompt_args(ap)
    args = ap.parse_args(argv)

    from dm_jax.agent import Agent

    try:
        suffix = os.path.splitext(args.out)[1].lower()
        if suffix not in OUT_SUFFIXES:
            raise ValueError(f"--out {args.out}: write a {' or a '.join(OUT_SUFFIXES)} file")
        if args.frames < 1 or (args.max_steps is not None and args.max_steps < 1):
            raise ValueError("--frames and --max-steps must be >= 1")
        agent = Agent.load(
            args.checkpoint,
            prompt_encoder=args.prompt_encoder,
            clip_weights=args.clip_weights,
            prompt_cache=args.prompt_cache,
        )
        common = dict(seed=args.seed, max_steps=args.max_steps, greedy=not args.sample)
        if args.task:
            ep = metaworld_episode(agent, args.task, **common)
        else:
            ep = maze_episode(agent, args.scene, difficulty=args.difficulty, **common)
    except ValueError as e:  # CheckpointError and PromptEncoderError included
        print(f"error: {e}", file=sys.stderr)
        return 2
    if suffix == ".gif":
        write_gif(ep, args.out)
        print(f"attention over {ep.steps} steps -> {args.out}")
    else:
        shown = write_png(ep, args.out, args.frames)
        print(f"attention at steps {', '.join(map(str, shown))} of {ep.steps} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
