"""Can the maze's views identify places? An oracle localiser for ImageNav goal images.

    python -m eval.maze_localise [--checkpoint RUN] [--scenes Convoy ...] [--episodes 100]
        [--spacing 0.5] [--legible] [--json out.json] [--markdown out.md]

For each evaluation episode (eval.habitat's protocol: seed 0, each scene and band,
`--episodes` a band) the goal image is compared with views rendered over the scene's free
space: positions on a grid of `--spacing` metres (those the agent can stand on) x 12
headings (30 degrees apart, the agent's turn). The best-matching view is the localiser's
guess; it is a hit when its position lies less than 1 m from the goal, geodesically (the
success rule's distance). The views are ranked by
- pixels: the cosine of the mean-centred RGB values, at 64x64 (the model's input, resized as
  the policy resizes) and at 224x224 (the camera's own);
- with `--checkpoint`, the trained model's own image encoder at its input size: its ViT
  tokens (what the goal image becomes, the prompt of the cross-attention) and its image
  tokens (what a view becomes in the observation), each flattened, cosine.
`chance` is the share of the views within 1 m of the goal: a localiser that picks a view at
random hits that often. A hit rate far above chance says the goal image names its place;
near chance, the scene's views repeat (bare walls, repeated finishes, look-alike corridors).
`--legible` builds the scenes with MazeConfig(legible=True) (docs/maze.md, Scenes and splits).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cmdline import enable_for_cli, examples
from cmdline.argtypes import int_at_least
from dm_jax.image_ops import resize_jnp
from envs.maze import DIFFICULTIES, MazeConfig, MazeEnv, geodesic
from envs.maze.splits import EVAL_SCENES

HEADINGS = 12
HIT_DISTANCE = 1.0  # metres, geodesic: the success rule's
PIXEL_SIZES = (64, 224)
BANDS = ("easy", "medium", "hard")


def candidate_poses(free: np.ndarray, config: MazeConfig, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses over a scene's free space: the centres of a `spacing` grid whose fine cell is
    free (the agent can stand there), each at HEADINGS headings. -> pos float32 [M, 2] (x, y
    metres), yaw float32 [M] radians."""
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 metres, got {spacing!r}")
    extent = config.grid * config.cell_size
    centres = (np.arange(int(np.floor(extent / spacing))) + 0.5) * spacing
    xs, ys = np.meshgrid(centres, centres, indexing="xy")
    fx = np.clip((xs / config.fine_size).astype(int), 0, config.fine - 1)
    fy = np.clip((ys / config.fine_size).astype(int), 0, config.fine - 1)
    ok = free[fy, fx]
    points = np.stack([xs[ok], ys[ok]], axis=-1).astype(np.float32)
    yaws = (np.arange(HEADINGS) * 2 * np.pi / HEADINGS).astype(np.float32)
    return np.repeat(points, HEADINGS, axis=0), np.tile(yaws, len(points))


def unit_rows(x: jax.Array) -> jax.Array:
    """[N, ...] -> float32 [N, D], each row flattened, mean-centred and of unit length."""
    x = x.reshape(x.shape[0], -1).astype(jnp.float32)
    x = x - x.mean(-1, keepdims=True)
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-6)


def pixel_descriptor(images: jax.Array, size: int) -> jax.Array:
    """uint8 [N, H, W, 3] -> unit rows of the frames resized to size x size (resize_jnp, the
    policy's resize)."""
    return unit_rows(resize_jnp(images, size).astype(jnp.float32) / 255.0)


def encoder_descriptors(agent) -> dict:
    """The trained model's descriptors, uint8 [N, H, W, 3] -> unit rows: its ViT tokens and
    its image tokens of each frame at the model's input size."""
    from dm_jax.model import DualMind

    size, model, params = agent.cfg.encoder.image_size, agent.model, agent.params

    def via(method):
        return lambda images: unit_rows(model.apply({"params": params}, resize_jnp(images, size), method=method))

    return {"encoder ViT tokens": via(DualMind.image_features), "encoder image tokens": via(DualMind.image_tokens)}


def best_views(goal_desc: jax.Array, view_desc: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Cosine [G, D] x [V, D] -> (best score [G], best view index [G])."""
    sims = goal_desc @ view_desc.T
    return sims.max(-1), sims.argmax(-1)


def protocol_episodes(env: MazeEnv, scene: int, episodes: int, seed: int = 0):
    """The reset states of eval.habitat's episodes of one scene: `episodes` per band."""
    from eval.habitat import episode_keys

    name = env.names[scene]
    keys = jnp.concatenate([episode_keys(seed, name, DIFFICULTIES.index(b), episodes) for b in BANDS])
    diffs = jnp.repeat(jnp.asarray([DIFFICULTIES.index(b) for b in BANDS], jnp.int32), episodes)
    return jax.jit(jax.vmap(env.reset))(keys, jnp.full(keys.shape[:1], scene, jnp.int32), diffs)


def localise_scene(env: MazeEnv, scene: int, states, methods: dict, spacing: float, chunk: int = 256) -> dict:
    """Per method: hits and distances of the best view of each episode's goal image; and the
    chance of a random view. `methods`: name -> descriptor function (uint8 frames -> unit rows)."""
    cfg = env.config
    pos, yaw = candidate_poses(np.asarray(env.table.free[scene]), cfg, spacing)
    render = jax.jit(jax.vmap(env.render, in_axes=(None, 0, 0)))
    goals = jax.jit(jax.vmap(env.goal_image))(states)
    describe = {m: jax.jit(fn) for m, fn in methods.items()}
    goal_desc = {m: fn(goals) for m, fn in describe.items()}
    n = goals.shape[0]
    best = {m: (np.full(n, -np.inf, np.float32), np.zeros(n, np.int64)) for m in methods}
    for lo in range(0, len(pos), chunk):
        views = render(jnp.int32(scene), jnp.asarray(pos[lo : lo + chunk]), jnp.asarray(yaw[lo : lo + chunk]))
        for m, fn in describe.items():
            score, idx = jax.device_get(best_views(goal_desc[m], fn(views)))
            better = score > best[m][0]
            best[m][0][better], best[m][1][better] = score[better], idx[better] + lo
    lookup = jax.jit(jax.vmap(lambda field, p: geodesic.lookup(field, p, cfg), in_axes=(0, None)))
    dist = np.asarray(lookup(states.field, jnp.asarray(pos)))  # [episodes, views] geodesic metres
    out = {
        "views": len(pos),
        "positions": len(pos) // HEADINGS,
        "episodes": n,
        "chance": float((dist < HIT_DISTANCE).mean()),
        "methods": {},
    }
    for m, (_, idx) in best.items():
        d = dist[np.arange(n), idx]
        hit = d < HIT_DISTANCE
        out["methods"][m] = {
            "hit_rate": float(hit.mean()),
            "hits": int(hit.sum()),
            "median_distance": float(np.median(np.where(np.isfinite(d), d, 99.0))),
            "hit_rate_by_band": {
                b: float(hit[i * (n // len(BANDS)) : (i + 1) * (n // len(BANDS))].mean()) for i, b in enumerate(BANDS)
            },
        }
    return out


def localise(env: MazeEnv, methods: dict, episodes: int, spacing: float, log=print) -> dict:
    """localise_scene for every scene of `env`, and the hit rate over all of them."""
    scenes = {}
    for s, name in enumerate(env.names):
        t0 = time.perf_counter()
        scenes[name] = localise_scene(env, s, protocol_episodes(env, s, episodes), methods, spacing)
        log(f"{name}: {scenes[name]['views']} views, {time.perf_counter() - t0:.1f} s")
    overall = {
        m: float(np.mean([r["methods"][m]["hit_rate"] for r in scenes.values()]))
        for m in methods  # every scene has the same number of episodes
    }
    chance = float(np.mean([r["chance"] for r in scenes.values()]))
    return {"scenes": scenes, "overall": overall, "overall_chance": chance}


def markdown(result: dict, title: str) -> str:
    methods = list(result["overall"])
    head = ["scene", "views", *methods, "chance"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in result["scenes"].items():
        cells = [name, str(r["views"])] + [f"{r['methods'][m]['hit_rate']:.3f}" for m in methods]
        lines.append("| " + " | ".join(cells + [f"{r['chance']:.3f}"]) + " |")
    overall = [f"**{result['overall'][m]:.3f}**" for m in methods]
    lines.append("| " + " | ".join(["overall", ""] + overall + [f"{result['overall_chance']:.3f}"]) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m eval.maze_localise",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples(
            "python -m eval.maze_localise --episodes 20",
            "python -m eval.maze_localise --checkpoint runs/maze/train/dualmind_p1 --json loc.json --markdown loc.md",
        ),
    )
    ap.add_argument("--checkpoint", default=None, help="a run whose image encoder also ranks the views")
    ap.add_argument("--scenes", nargs="+", default=list(EVAL_SCENES))
    ap.add_argument("--episodes", type=int_at_least(1), default=100, help="per scene and band (seed 0)")
    ap.add_argument("--spacing", type=float, default=0.5, help="metres between grid positions")
    ap.add_argument("--legible", action="store_true", help="scenes built with MazeConfig(legible=True)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    args = ap.parse_args(argv)
    enable_for_cli()
    try:
        methods = {f"pixels {s}x{s}": (lambda x, s=s: pixel_descriptor(x, s)) for s in PIXEL_SIZES}
        if args.checkpoint:
            from dm_jax.agent import Agent

            agent = Agent.load(args.checkpoint)
            if not agent.uses_images:
                raise ValueError(f"{args.checkpoint}: the model reads no images")
            methods.update(encoder_descriptors(agent))
        env = MazeEnv.from_names(args.scenes, MazeConfig(legible=args.legible))
        t0 = time.perf_counter()
        result = localise(env, methods, args.episodes, args.spacing)
    except ValueError as e:  # CheckpointError included
        sys.exit(f"error: {e}")
    scenes = "legible scenes" if args.legible else "the default scenes"
    title = (
        f"Oracle localiser, {scenes}: hit rate (best view within {HIT_DISTANCE:g} m of the goal), "
        f"{args.episodes} episodes x {len(BANDS)} bands per scene, grid {args.spacing:g} m x {HEADINGS} headings"
    )
    text = markdown(result, title)
    print(text)
    extra = dict(
        checkpoint=args.checkpoint,
        episodes_per_band=args.episodes,
        spacing=args.spacing,
        headings=HEADINGS,
        legible=args.legible,
        seconds=round(time.perf_counter() - t0, 1),
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(result, **extra), f, indent=1)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(text)
    return result


if __name__ == "__main__":
    main()
