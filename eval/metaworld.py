"""Meta-World evaluation (spec 6, paper Tables 7/8): per task and seed one episode of at most
500 steps, stopping at the first success, all seeds of a task batched; greedy decoding.

    python -m eval.metaworld --checkpoint runs/p2/ckpt --tasks ML45 --seeds 10
    python -m eval.metaworld --reference expert random --tasks MT10 --seeds 10 --obs state

Seed k of a task is the k-th variation of metaworld.MT50(seed=0) (envs/metaworld/variations),
so episodes start from exactly the placements upstream evaluates. Reported per task: SR
(mean over seeds), return (mean), and the expert score = agent return / expert return,
where the expert return is GATO's: the best mean over W consecutive expert episodes
(`expert_return`, W = --window, default 100) of the task's collected expert episodes
(--expert-data, the collection's progress file) or, without it, of a fresh expert run on
the evaluated seeds. Expert and random policies are reference rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_WINDOW = 100


def expert_return(returns, window: int = DEFAULT_WINDOW) -> float:
    """GATO's expert return: max over j of mean(R_j .. R_{j+W-1}) over the expert episodes in
    collection order (all of them when there are fewer than W)."""
    r = np.asarray(returns, np.float64)
    if r.size == 0:
        raise ValueError("no expert returns")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    w = min(window, r.size)
    csum = np.concatenate([[0.0], np.cumsum(r)])
    return float(((csum[w:] - csum[:-w]) / w).max())


def expert_score(agent_return: float, reference: float) -> float:
    return float(agent_return / reference) if reference > 0 else float("nan")


@dataclasses.dataclass(frozen=True)
class HostPolicy:
    """A batched policy driven from the host loop: init(task_name, n) -> carry;
    act(carry, state, frames, rng) -> (actions float32 [n, 4], carry)."""

    name: str
    init: Callable[[str, int], Any]
    act: Callable[[Any, Any, Any, jax.Array], tuple[np.ndarray, Any]]
    needs_frames: bool = False


def expert_policy() -> HostPolicy:
    def init(name, n):
        from envs.metaworld import tasks

        return jax.jit(jax.vmap(tasks.make(name).expert))

    def act(fn, state, frames, rng):
        return np.clip(np.asarray(fn(state.obs)), -1, 1).astype(np.float32), fn

    return HostPolicy("expert", init, act)


def random_policy() -> HostPolicy:
    def act(carry, state, frames, rng):
        return np.asarray(jax.random.uniform(rng, (state.obs.shape[0], 4), minval=-1.0, maxval=1.0)), carry

    return HostPolicy("random", lambda name, n: None, act)


def model_policy(model, params, obj, text_prompt: Callable[[str], tuple[np.ndarray, np.ndarray]] | None,
                 *, greedy: bool = True) -> HostPolicy:
    """The trained model through dm_jax.policy.act; `text_prompt(task)` -> (features [L, d],
    mask [L]) of the task's description (the checkpoint's frozen text encoder)."""
    from dm_jax import policy as policy_lib

    act_fn = policy_lib.make_act(model, obj, domain="metaworld", greedy=greedy)
    uses_images = model.cfg.uses_images

    def init(name, n):
        from envs.metaworld.registry import DESCRIPTIONS

        ctx = policy_lib.init_context(model, n)
        prompt = None
        if obj.uses_prompt:
            feats, mask = text_prompt(DESCRIPTIONS[name])
            batch = {"prompt_features": jnp.broadcast_to(feats, (n,) + feats.shape),
                     "prompt_mask": jnp.broadcast_to(mask, (n,) + mask.shape)}
            prompt = policy_lib.make_prompt(model, params, batch)
        return ctx, prompt

    def act(carry, state, frames, rng):
        ctx, prompt = carry
        obs = dict(state=state.proprio, timestep=state.steps)
        if uses_images:
            obs["image"] = frames
        a, _, ctx = act_fn(params, ctx, obs, prompt, rng)
        return np.asarray(a, np.float32), (ctx, prompt)

    return HostPolicy("model", init, act, needs_frames=uses_images)


def make_env(name: str, n: int, backend: str):
    if backend == "native":
        from envs.metaworld.native import NativeEnv

        return NativeEnv(name, n)
    if backend == "mjx":
        from envs.metaworld.mjx_backend import MjxEnv

        return MjxEnv(name, n)
    raise ValueError(f"unknown backend {backend!r}; valid: native, mjx")


def run_task(name: str, policy: HostPolicy, seeds, *, backend: str = "native", rng=None,
             video: bool = False) -> dict:
    """One episode per seed, batched. Returns per-seed success/return/length (and frames)."""
    from envs.metaworld.variations import eval_variations

    seeds = list(seeds)
    env = make_env(name, len(seeds), backend)
    renderer = None
    if policy.needs_frames or video:
        from envs.metaworld.render import Renderer

        renderer = Renderer(env)
    rng = jax.random.PRNGKey(0) if rng is None else rng
    state = env.reset(eval_variations(name, seeds))
    carry = policy.init(name, len(seeds))
    returns = np.zeros(len(seeds))
    recorded = []
    t = 0
    while not bool(np.all(state.done)):
        frames = renderer.render(env) if renderer is not None else None
        if video:
            recorded.append(frames)
        actions, carry = policy.act(carry, state, frames, jax.random.fold_in(rng, t))
        new = env.step(state, actions)
        returns += np.where(np.asarray(state.done), 0.0, np.asarray(new.reward))
        state, t = new, t + 1
    if renderer is not None:
        renderer.close()
    out = dict(success=np.asarray(state.ever_success).astype(float), ret=returns,
               length=np.asarray(state.steps))
    if video:
        out["frames"] = np.stack(recorded), np.asarray(state.steps)
    return out


def expert_returns_from_data(path: str) -> dict[str, list[float]]:
    """The collection's per-task expert returns (envs.metaworld.collect progress file)."""
    import os

    from envs.metaworld.collect import PROGRESS_FILE, load_progress

    if not os.path.exists(os.path.join(path, PROGRESS_FILE)):
        raise ValueError(f"{path}: no {PROGRESS_FILE} (made by python -m envs.metaworld.collect)")
    return {k: v["returns"] for k, v in load_progress(path).items()}


def evaluate(tasks, policies: list[HostPolicy], seeds, *, backend="native", window=DEFAULT_WINDOW,
             expert_data: dict | None = None, log=print) -> list[dict]:
    """Rows (task, policy, sr, return, expert_score, episodes) for every task and policy."""
    rows = []
    fresh_expert = {}
    for name in tasks:
        results = {}
        for p in policies:
            results[p.name] = run_task(name, p, seeds, backend=backend)
        if expert_data is not None and name in expert_data and expert_data[name]:
            ref = expert_return(expert_data[name], window)
        else:
            if "expert" not in results:
                results["expert"] = fresh_expert[name] = run_task(name, expert_policy(), seeds, backend=backend)
            ref = expert_return(results["expert"]["ret"], window)
        for p in policies:
            r = results[p.name]
            rows.append(dict(task=name, policy=p.name, sr=float(r["success"].mean()),
                             ret=float(r["ret"].mean()), expert_score=expert_score(float(r["ret"].mean()), ref),
                             expert_return=ref, episodes=len(seeds),
                             per_seed=dict(success=r["success"].tolist(), ret=r["ret"].tolist(),
                                           length=r["length"].tolist())))
        log(" ".join(f"{name} {p.name}: SR {rows[-len(policies) + i]['sr']:.2f}" for i, p in enumerate(policies)))
    return rows


def means(rows: list[dict]) -> dict[str, dict]:
    out = {}
    for pol in dict.fromkeys(r["policy"] for r in rows):
        rs = [r for r in rows if r["policy"] == pol]
        out[pol] = dict(sr=float(np.mean([r["sr"] for r in rs])),
                        expert_score=float(np.nanmean([r["expert_score"] for r in rs])), tasks=len(rs))
    return out


def markdown(rows: list[dict], title: str = "") -> str:
    """Tables 7/8 layout: one row per task, SR / return / expert score per policy."""
    pols = list(dict.fromkeys(r["policy"] for r in rows))
    by = {(r["task"], r["policy"]): r for r in rows}
    head = ["task"] + [f"{p} {m}" for p in pols for m in ("SR", "return", "score")]
    lines = [f"### {title}", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in dict.fromkeys(r["task"] for r in rows):
        cells = [task]
        for p in pols:
            r = by[(task, p)]
            cells += [f"{r['sr']:.1f}", f"{r['ret']:.1f}", f"{r['expert_score']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    m = means(rows)
    cells = ["**mean**"]
    for p in pols:
        cells += [f"**{m[p]['sr']:.3f}**", "", f"**{m[p]['expert_score']:.2f}**"]
    lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.metaworld", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="a Phase II (or single-phase) checkpoint directory")
    ap.add_argument("--tasks", nargs="+", default=["ML45"], help="task or set names: ML45, ML45-test, ML10, MT10, MT50")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 per task (at most 50)")
    ap.add_argument("--backend", choices=("native", "mjx"), default="native")
    ap.add_argument("--obs", choices=("state", "image"), default=None,
                    help="what the model sees (default: image if the model has an image encoder)")
    ap.add_argument("--reference", nargs="*", default=[], choices=("expert", "random"),
                    help="reference policies to evaluate beside the model")
    ap.add_argument("--window", type=int, default=DEFAULT_WINDOW, help="expert-return window W (spec 6)")
    ap.add_argument("--expert-data", default=None, metavar="DIR",
                    help="a collected dataset whose expert returns define the expert score")
    ap.add_argument("--sample", action="store_true", help="sample actions instead of greedy decoding")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--video", default=None, help="write a GIF of the first policy's episodes of the first task")
    from train.cli import add_prompt_args

    add_prompt_args(ap, defaults=False)
    args = ap.parse_args(argv)

    from envs.metaworld import registry
    from envs.metaworld import tasks as task_lib

    try:
        names = registry.resolve(args.tasks)
        for n in names:
            task_lib.make(n)
        if not 1 <= args.seeds <= 50:
            raise ValueError(f"--seeds must be in 1..50 (upstream pre-draws 50 variations), got {args.seeds}")
        policies = []
        meta = None
        if args.checkpoint:
            policies.append(_load_model_policy(args))
        policies += [expert_policy() if r == "expert" else random_policy() for r in args.reference]
        if not policies:
            raise ValueError("nothing to evaluate: give --checkpoint and/or --reference")
        expert_data = expert_returns_from_data(args.expert_data) if args.expert_data else None
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    rows = evaluate(names, policies, range(args.seeds), backend=args.backend, window=args.window,
                    expert_data=expert_data)
    dt = time.perf_counter() - t0
    title = (f"Meta-World: {len(names)} tasks x {args.seeds} seeds, {args.backend} backend, "
             f"expert window W={args.window}")
    text = markdown(rows, title)
    print(text)
    print(f"wall time {dt:.1f} s")
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(text)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(rows=rows, means=means(rows), seconds=dt, window=args.window, backend=args.backend,
                           checkpoint=args.checkpoint, tasks=list(names), seeds=args.seeds), f, indent=1)
    if args.video:
        _write_video(args.video, names[0], policies[0], min(args.seeds, 4), args.backend)
    return 0


def _load_model_policy(args) -> HostPolicy:
    from dm_jax.model import DualMind
    from dm_jax.prompts import PromptEncoderError, encoder_for_checkpoint
    from eval.rollout import objective_from_meta
    from train.checkpoint import CheckpointError, load_params

    try:
        cfg, params, meta = load_params(args.checkpoint)
    except CheckpointError as e:
        raise ValueError(str(e)) from e
    obj = objective_from_meta(meta)
    model = DualMind(cfg)
    want_images = cfg.uses_images if args.obs is None else args.obs == "image"
    if want_images != cfg.uses_images:
        raise ValueError(f"--obs {args.obs}: the checkpoint's model "
                         f"{'has' if cfg.uses_images else 'has no'} image encoder "
                         f"(tokenization {cfg.tokenization!r})")
    text_prompt = None
    if obj.uses_prompt:
        try:
            enc = encoder_for_checkpoint(meta, prompt_encoder=args.prompt_encoder, clip_weights=args.clip_weights,
                                         cache_dir=args.prompt_cache, parts=("text",),
                                         where=f"checkpoint {args.checkpoint}")
        except PromptEncoderError as e:
            raise ValueError(str(e)) from e

        def text_prompt(text):
            feats, mask = enc.encode_texts([text])
            return jnp.asarray(feats[0]), jnp.asarray(mask[0])

    return model_policy(model, params, obj, text_prompt, greedy=not args.sample)


def _write_video(path: str, name: str, policy: HostPolicy, n: int, backend: str) -> None:
    from PIL import Image

    r = run_task(name, policy, range(n), backend=backend, video=True)
    frames, lengths = r["frames"]  # [T, n, H, W, 3]
    row = np.concatenate([frames[:, i] for i in range(frames.shape[1])], axis=2)
    images = [Image.fromarray(f) for f in row]
    images[0].save(path, save_all=True, append_images=images[1:], duration=50, loop=0)


if __name__ == "__main__":
    sys.exit(main())
