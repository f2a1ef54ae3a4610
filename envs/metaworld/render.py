"""RGB frames of a native batch: camera `corner2`, 224x224, MuJoCo's OpenGL renderer.

    renderer = Renderer(env)                    # env: a NativeEnv
    frames = renderer.render(env)               # uint8 [num_envs, 224, 224, 3]

Choices (applied identically at collection and evaluation):
- `corner2` as the shipped assets define it looks at the table upside down; frames are
  rotated by 180 degrees (a rotation, not a mirror), so the table is at the bottom.
- Rendered at the frame size directly (the original renders 256 and resizes to 224).
- Shadows, reflections and the skybox are off by default: on a CPU's software GL they
  cost 5x (measurements.md: ~12 vs ~50 frames/s at 224x224); `effects=True` keeps them.
On a machine with no display set MUJOCO_GL=egl (or osmesa); the GPU machine renders on the
card through EGL.

`Renderer(env, threads=N)` renders a batch on N threads, each with its own MuJoCo renderer
and GL context (a context is current in one thread only, so each worker thread creates and
keeps its own); MuJoCo releases the GIL while it draws. On the 2-core CPU two threads gave
1.2x one (software GL); the GPU machine is where this is meant to pay.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

CAMERA = "corner2"
FRAME_SIZE = 224
_EFFECTS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
            mujoco.mjtRndFlag.mjRND_SKYBOX)


def _open(model, size: int):
    try:
        return mujoco.Renderer(model, size, size)
    except Exception as e:  # no GL context: say what to set, not a deep GL traceback
        raise RuntimeError(f"MuJoCo could not open an OpenGL context ({e}); on a machine "
                           "without a display set MUJOCO_GL=egl or MUJOCO_GL=osmesa and "
                           "install the Mesa EGL/OSMesa libraries") from e


class Renderer:
    def __init__(self, env, size: int = FRAME_SIZE, camera: str = CAMERA, effects: bool = False,
                 threads: int = 1):
        self.size, self.camera, self.effects = size, camera, effects
        if mujoco.mj_name2id(env.base_model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise ValueError(f"{env.name}: the model has no camera {camera!r}")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self._model, self.threads = env.base_model, threads
        self._r = _open(env.base_model, size)  # the calling thread's
        self._pool = ThreadPoolExecutor(threads) if threads > 1 else None
        self._local = threading.local()

    def _draw(self, r, data) -> np.ndarray:
        r.update_scene(data, self.camera)
        if not self.effects:
            for flag in _EFFECTS:
                r.scene.flags[flag] = False
        return np.ascontiguousarray(r.render()[::-1, ::-1])

    def frame(self, data) -> np.ndarray:
        return self._draw(self._r, data)

    def _thread_renderer(self):
        r = getattr(self._local, "r", None)
        if r is None:  # first task on this worker thread: its own context, kept for good
            r = self._local.r = _open(self._model, self.size)
        return r

    def render(self, env, which=None) -> np.ndarray:
        """Frames of all envs (or of the indices in `which`), uint8 [N, H, W, 3]."""
        idx = list(range(env.num_envs) if which is None else which)
        out = np.zeros((len(idx), self.size, self.size, 3), np.uint8)
        if self._pool is None or len(idx) < 2:
            for j, i in enumerate(idx):
                out[j] = self.frame(env.datas[i])
            return out

        def chunk(js):
            r = self._thread_renderer()
            for j in js:
                out[j] = self._draw(r, env.datas[idx[j]])

        list(self._pool.map(chunk, np.array_split(np.arange(len(idx)), self.threads)))
        return out

    def close(self):
        if self._pool is not None:
            # a context is closed by the thread it is current in: one task per worker
            # thread, held at a barrier so that no thread takes two
            barrier = threading.Barrier(self.threads)

            def close_own(_):
                barrier.wait()
                r = getattr(self._local, "r", None)
                if r is not None:
                    r.close()
                    self._local.r = None

            list(self._pool.map(close_own, range(self.threads)))
            self._pool.shutdown()
        self._r.close()


class RenderFarm:
    """Frames of several envs (one per task, as the evaluator holds them) on `threads`
    threads: env k's renderer is created on, and only ever used by, worker k % threads
    (a GL context is current in one thread), so there is one context per env however many
    threads draw. `render(envs)` -> the frames of every env of every batch, concatenated."""

    def __init__(self, envs, threads: int = 1, **renderer_kw):
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.threads = min(threads, len(envs)) or 1
        self._workers = [ThreadPoolExecutor(1) for _ in range(self.threads)]
        futures = [self._worker(k).submit(Renderer, env, **renderer_kw) for k, env in enumerate(envs)]
        self._renderers = [f.result() for f in futures]

    def _worker(self, k: int) -> ThreadPoolExecutor:
        return self._workers[k % self.threads]

    def render(self, envs) -> np.ndarray:
        futures = [self._worker(k).submit(r.render, env) for k, (r, env) in enumerate(zip(self._renderers, envs))]
        return np.concatenate([f.result() for f in futures])

    def close(self):
        for f in [self._worker(k).submit(r.close) for k, r in enumerate(self._renderers)]:
            f.result()
        for w in self._workers:
            w.shutdown()
