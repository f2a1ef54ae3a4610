"""Rendered Meta-World env steps/s on MuJoCo Warp (a benchmark, not a test; CUDA only):
WarpEnv physics + the batch ray caster (envs/metaworld/render_warp.py), 224x224 `corner2`,
random actions, at several batch sizes.

    python bench/metaworld_warp_render.py --tasks pick-place-v3 --batch 256 1024 4096 --out r.json --png-dir out/

Per row: env steps/s of step + render with the frames left on the device (what a jitted
collection or evaluation loop on the GPU sees), the same with every frame batch copied to
the host (what a dataset writer sees), render alone, and the peak host RSS / device bytes.
With --png-dir, env 0's first frame is written next to the OpenGL frame of the same state
(render.py's renderer, MUJOCO_GL=egl on the GPU machine) for a side-by-side look; their mean
absolute pixel difference goes into the row.
"""

from __future__ import annotations

import argparse
import copy
import os
import resource
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.jsonout import write_json  # noqa: E402


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def device_peak():
    try:
        return int((jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use", 0)) or None
    except Exception:  # noqa: BLE001
        return None


def opengl_frame(env, state, k: int = 0):
    """The OpenGL (render.py) frame of env k's physics in a batched WarpEnv state."""
    import mujoco

    from envs.metaworld.render import DataBatch, Renderer

    m = copy.copy(env.model)
    m.body_pos[:] = np.asarray(state.body_pos[k], np.float64)
    m.site_pos[:] = np.asarray(state.site_pos[k], np.float64)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(state.data.qpos[k]), np.asarray(state.data.qvel[k])
    d.mocap_pos[:], d.mocap_quat[:] = np.asarray(state.data.mocap_pos[k]), np.asarray(state.data.mocap_quat[k])
    mujoco.mj_forward(m, d)
    batch = DataBatch(m, [d], env.name)
    r = Renderer(batch)
    try:
        return r.render(batch)[0]
    finally:
        r.close()


def bench_row(name: str, batch: int, steps: int, png_dir: str | None) -> dict:
    from bench.metaworld_step import variations
    from envs.metaworld.render_warp import WarpRenderer
    from envs.metaworld.warp_backend import WarpEnv, overflow

    t0 = time.perf_counter()
    env = WarpEnv(name, batch, stop_on_success=False, max_steps=10**9)
    renderer = WarpRenderer(env)
    state = env.reset(variations(name, batch))
    jax.block_until_ready(state.obs)

    def step_render(s, a):
        s = env.batch_step(s, a)
        frames, s = renderer.render_fn(s)
        return s, frames

    step_render = jax.jit(step_render, donate_argnums=0)
    acts = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (steps + 1, batch, 4)).astype(np.float32))
    state, frames = step_render(state, acts[0])  # compile + warm-up
    jax.block_until_ready(frames)
    setup_s = time.perf_counter() - t0
    row = dict(task=name, batch=batch, steps=steps, setup_s=setup_s, frame=list(frames.shape[1:]))
    if png_dir:
        import cv2

        os.makedirs(png_dir, exist_ok=True)
        warp_img = np.asarray(frames[0])
        cv2.imwrite(os.path.join(png_dir, f"{name}_warp.png"), warp_img[..., ::-1])
        try:
            gl_img = opengl_frame(env, state)
            cv2.imwrite(os.path.join(png_dir, f"{name}_opengl.png"), gl_img[..., ::-1])
            row["mean_abs_diff_vs_opengl"] = float(np.abs(warp_img.astype(int) - gl_img.astype(int)).mean())
        except Exception as e:  # noqa: BLE001 (no GL here: the warp frame alone)
            row["opengl"] = f"{type(e).__name__}: {str(e)[:300]}"
    # step + render, frames stay on the device
    t = time.perf_counter()
    for k in range(1, steps + 1):
        state, frames = step_render(state, acts[k])
    jax.block_until_ready(frames)
    dt = time.perf_counter() - t
    row.update(steps_per_s_device=batch * steps / dt, ms_per_step_device=1e3 * dt / steps)
    # the same with each batch of frames copied to the host
    t = time.perf_counter()
    for k in range(1, steps + 1):
        state, frames = step_render(state, acts[k])
        host = np.asarray(frames)
    dt = time.perf_counter() - t
    row.update(steps_per_s_host=batch * steps / dt, host_mb_per_s=host.nbytes * steps / dt / 1e6)
    # render alone
    render = jax.jit(renderer.render_fn, donate_argnums=0)
    frames, state = render(state)
    jax.block_until_ready(frames)
    t = time.perf_counter()
    for _ in range(steps):
        frames, state = render(state)
    jax.block_until_ready(frames)
    dt = time.perf_counter() - t
    row.update(
        frames_per_s_render_only=batch * steps / dt,
        warp_fill=overflow(state),
        rss_mb=rss_mb(),
        device_peak_bytes=device_peak(),
    )
    return row


def main(argv=None):
    p = argparse.ArgumentParser(
        prog="python bench/metaworld_warp_render.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python bench/metaworld_warp_render.py --tasks pick-place-v3 --batch 256 1024 --out r.json",
    )
    p.add_argument("--tasks", nargs="+", default=["pick-place-v3"])
    p.add_argument("--batch", nargs="+", type=int, default=[256, 1024, 4096])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--budget-s", type=float, default=None, help="start no row past this many seconds")
    p.add_argument("--png-dir", default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    from envs.metaworld.registry import resolve

    names = resolve(args.tasks)
    rows, t0 = [], time.perf_counter()
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}", flush=True)
    for name in names:
        for i, b in enumerate(args.batch):
            if args.budget_s and time.perf_counter() - t0 > args.budget_s:
                rows.append(dict(task=name, batch=b, skipped=f"over --budget-s {args.budget_s:.0f}"))
                continue
            try:
                r = bench_row(name, b, args.steps, args.png_dir if i == 0 else None)
            except Exception as e:  # noqa: BLE001 (out of memory at a batch: report, go on)
                r = dict(task=name, batch=b, error=f"{type(e).__name__}: {str(e)[:2000]}")
                print(f"{name} batch {b}: FAILED {r['error'][:300]}", flush=True)
            else:
                peak = r["device_peak_bytes"]
                print(
                    f"{name:22s} batch {b:6d}  step+render {r['steps_per_s_device']:10.0f}/s (device) "
                    f"{r['steps_per_s_host']:10.0f}/s (to host, {r['host_mb_per_s']:.0f} MB/s)  render only "
                    f"{r['frames_per_s_render_only']:10.0f} frames/s  setup {r['setup_s']:.0f}s  rss "
                    f"{r['rss_mb']:.0f}MB  device peak {'-' if peak is None else f'{peak / 2**30:.2f}GiB'}"
                    + (f"  |warp-opengl| {r['mean_abs_diff_vs_opengl']:.1f}" if "mean_abs_diff_vs_opengl" in r else ""),
                    flush=True,
                )
            rows.append(r)
            write_json(
                args.out,
                dict(
                    device=jax.devices()[0].device_kind,
                    jax=jax.__version__,
                    argv=sys.argv[1:],
                    rows=rows,
                    complete=False,
                ),
            )
    write_json(
        args.out,
        dict(device=jax.devices()[0].device_kind, jax=jax.__version__, argv=sys.argv[1:], rows=rows, complete=True),
    )


if __name__ == "__main__":
    main()
