"""RGB frames of a WarpEnv batch, rendered on the GPU by MuJoCo Warp's batch ray caster
(`mjx.create_render_context` / `mjx.refit_bvh` / `mjx.render`): camera `corner2`, 224x224,
every world of the batch in one kernel, the frames never leaving the device unless asked.

    env = make("pick-place-v3", 4096, backend="warp")   # envs.metaworld.make
    frames, state = env.render(state)            # uint8 [4096, 224, 224, 3] on the device
    renderer = WarpRenderer(env)                 # what env.render delegates to (made on first use)
    frames, state = renderer.render(state)

Same framing as render.py's OpenGL frames (the camera as shipped, turned by 180 degrees so
the table is at the bottom; no shadows, reflections or skybox), but not the same pixels: a
ray caster shades differently from MuJoCo's OpenGL pipeline (no multisampling, its own
lighting model), so a dataset and the evaluation that reads it must use the same renderer
(docs/metaworld_mjx.md, "The Warp route"). MuJoCo Warp renders on CUDA only.

`render` is a pure function of the state as far as JAX sees it: the BVH refit and the
ray cast are ordered by the execution token MJX threads through `Data`, which is why the
state comes back with the frames.
"""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
from mujoco import mjx

from .render import CAMERA, FRAME_SIZE

# MJX's Warp put_model / make_data switch Warp's process-wide default device to the CPU
# while they run (`with wp.ScopedDevice("cpu")`, then back), and create_render_context
# allocates and launches on whatever the default is at that moment. Two threads setting up
# at once (eval.metaworld builds ML45's 45 envs and renderers in 8) can therefore build a
# render context on the CPU: on an H100 (2026-12-13) that failed in Warp's CPU compiler,
# which the GPU bundle leaves out. Every Warp host-side setup (WarpEnv's put_model and
# make_data, the render contexts here) takes this lock; the compiles (precompile) run
# outside it, in parallel.
WARP_SETUP_LOCK = threading.Lock()


def unpack_rgb(packed, size: int):
    """uint32 [..., size*size] packed pixels (MuJoCo Warp: 0x..RRGGBB) -> uint8 [..., size, size, 3],
    turned by 180 degrees as render.py's frames are."""
    rgb = jnp.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=-1).astype(jnp.uint8)
    rgb = rgb.reshape(packed.shape[:-1] + (size, size, 3))
    return rgb[..., ::-1, ::-1, :]


class WarpRenderer:
    renders_state = True  # render(state) -> (frames, state), not render(env) as render.py's renderers

    def __init__(self, env, size: int = FRAME_SIZE, camera: str = CAMERA, shadows: bool = False):
        if getattr(getattr(env, "capabilities", None), "renderer", None) != "warp":
            raise TypeError(f"WarpRenderer renders a WarpEnv, got {type(env).__name__}")
        if camera not in [env.model.camera(i).name for i in range(env.model.ncam)]:
            names = sorted(env.model.camera(i).name for i in range(env.model.ncam))
            raise ValueError(f"unknown camera {camera!r} for {env.name}; cameras: {', '.join(names)}")
        self.env, self.size, self.camera = env, size, camera
        # the context holds warp arrays sized for num_envs worlds (not visible to JAX): keep it alive
        with WARP_SETUP_LOCK:  # not while another thread's put_model has Warp's default device on the CPU
            self._context = mjx.create_render_context(
                mjm=env.model,
                nworld=env.num_envs,
                cam_res=(size, size),
                render_rgb=True,
                render_depth=False,
                cam_active=[camera],
                use_textures=True,
                use_shadows=shadows,
                render_skybox=False,
            )
        self.ctx = self._context.pytree()
        self.render = jax.jit(self.render_fn)

    def precompile(self, state_shape) -> WarpRenderer:
        """Compile render for a batched state of this shape now (WarpEnv.precompile's twin)."""
        self.render = jax.jit(self.render_fn).lower(state_shape).compile()
        return self

    def close(self):
        pass

    def render_fn(self, state):
        """(batched MjxState) -> (uint8 [num_envs, size, size, 3], state with the post-render Data)."""
        d = mjx.refit_bvh(self.env.mx, state.data, self.ctx)
        packed, _, d = mjx.render(self.env.mx, d, self.ctx)
        frames = unpack_rgb(packed[..., : self.size * self.size], self.size)  # one active camera: offset 0
        return frames, state.replace(data=d)
