"""RGB frames of a native batch: camera `corner2`, 224x224, MuJoCo's OpenGL renderer.

    frames, state = env.render(state)           # env: make(task, n), a NativeEnv
    renderer = Renderer(env)                    # what env.render delegates to (made on first use)
    frames = renderer.render(env)               # uint8 [num_envs, 224, 224, 3]

Choices (applied identically at collection and evaluation):
- `corner2` as the shipped assets define it looks at the table upside down; frames are
  rotated by 180 degrees (a rotation, not a mirror), so the table is at the bottom.
- Rendered at the frame size directly (the original renders 256 and resizes to 224).
- Shadows, reflections and the skybox are off by default: on a CPU's software GL they
  cost 5x (docs/metaworld.md, Choices: ~12 vs ~50 frames/s at 224x224); `effects=True` keeps them.
On a machine with no display set MUJOCO_GL=egl (or osmesa); the GPU machine renders on the
card through EGL.

Tiled rendering (the default, `tiled=True`): drawing a frame is cheap for a GPU, but reading
it back (glReadPixels) waits for the card to finish, so mujoco.Renderer's one readback per
frame made the H100 machine wait once per env step (render time per frame grew from 0.65 ms
with one process to 4.7 ms with 16). The tiled path reads back once per batch instead: its
GL context's offscreen buffer (made with the model's `vis.global_.offwidth/offheight` set to
the grid's size) holds a grid of size x size tiles, at most 4096x4096 pixels or the GL's
maximum renderbuffer size (18x18 tiles of 224), sized for one thread's share of the batch;
each env's scene is built (`mjv_updateScene`, the fixed camera, the flags above) and drawn
(`mjr_render`), the batch's tiles are read with one glReadPixels, and a batch with more envs
than tiles takes several passes (one readback each). Frames are bit-identical to the
per-frame path's (`tiled=False`: mujoco.Renderer, a frame at a time): each env is drawn at
the buffer's origin, exactly where mujoco.Renderer draws it, and the multisample resolve blit
(the step mjr_readPixels takes for a frame) writes it into its tile. Drawing straight into a
tile's viewport instead shifts the rasteriser's sample positions by the tile's offset: on
Mesa's llvmpipe 1-7 edge pixels a frame changed, by up to 13 of 255. A model without
multisampling (offsamples=0) has no resolve buffer, so it is drawn into the tile viewports,
within 1 of 255 of the per-frame path on llvmpipe but not bit-identical.
Orientation: GL's rows start at the bottom. mujoco.Renderer flips its rows to top-first and
the frame is then turned by 180 degrees, so a frame is its tile as read (bottom-first rows)
with the columns reversed.

`Renderer(env, threads=N)` renders a batch on N threads, each with its own GL context (and,
tiled, its own tile buffer; a context is current in one thread only, so each worker thread
creates and keeps its own) and its chunk of the batch; MuJoCo releases the GIL while it draws.
On the 2-core CPU two threads gave 1.2x one (software GL); the GPU machine is where this is
meant to pay.
"""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

CAMERA = "corner2"
FRAME_SIZE = 224
MAX_BUFFER = 4096  # a tile buffer's largest side, pixels (a GL's own maximum may be lower)
_EFFECTS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX)


def _no_context(e) -> RuntimeError:
    return RuntimeError(
        f"MuJoCo could not open an OpenGL context ({e}); on a machine without a "
        "display set MUJOCO_GL=egl or MUJOCO_GL=osmesa and install the Mesa "
        "EGL/OSMesa libraries"
    )


def _open(model, size: int):
    try:
        return mujoco.Renderer(model, size, size)
    except Exception as e:  # no GL context: say what to set, not a deep GL traceback
        raise _no_context(e) from e


# A tile buffer's size is the model's vis.global_.offwidth/offheight when its MjrContext is
# made. Rather than copy the model (~20 MB with its meshes; RenderFarm holds one renderer per
# task) the size is set on the env's model for the moment the context is made and restored
# after, under this lock (context creation is the only reader of those two fields; per-frame
# renderers take the lock too).
_VIS_LOCK = threading.Lock()


def _grid(tiles: int, size: int, side: int) -> tuple[int, int, int]:
    """(cols, rows, n): a near-square grid for n = min(tiles, what fits) tiles of size px, its
    sides at most side px; a pass draws n tiles (n <= cols * rows)."""
    per_side = side // size
    if per_side < 1:
        raise ValueError(f"frames of {size} px do not fit a {side} px buffer")
    t = max(1, min(tiles, per_side * per_side))
    cols = math.isqrt(t - 1) + 1  # ceil(sqrt(t)) <= per_side
    return cols, -(-t // cols), t


def _gl():
    """PyOpenGL's GL (a MuJoCo dependency), imported after mujoco chose the GL platform."""
    from OpenGL import GL

    return GL


def _open_gl(width: int, height: int):
    """A GL context, current on the calling thread."""
    if mujoco.GLContext is None:
        raise _no_context("MUJOCO_GL disables MuJoCo's GL contexts")
    try:
        ctx = mujoco.GLContext(width, height)
    except Exception as e:  # noqa: BLE001 (no GL context: say what to set)
        raise _no_context(e) from e
    try:
        ctx.make_current()
    except Exception as e:  # noqa: BLE001
        ctx.free()
        raise _no_context(e) from e
    return ctx


def _max_side(default: int) -> int:
    """The largest buffer side the current context allows (renderbuffer and viewport)."""
    try:
        GL = _gl()
        rb = int(GL.glGetIntegerv(GL.GL_MAX_RENDERBUFFER_SIZE))
        vp = int(min(np.ravel(GL.glGetIntegerv(GL.GL_MAX_VIEWPORT_DIMS))))
        return min(default, rb, vp)
    except Exception:  # noqa: BLE001 (a GL that will not say: keep the default)
        return default


class _Tiles:
    """Frames of many MjData with one readback per pass: a GL context whose offscreen buffer
    holds cols x rows tiles (see the module docstring). Made, used and closed on one thread;
    it takes over `gl` (a context current on that thread) and frees it if it fails."""

    def __init__(self, model, size: int, cam_id: int, effects: bool, grid: tuple[int, int, int], gl):
        self.size, (self.cols, self.rows, self.per_pass) = size, grid
        self._model, self._gl, self._con = model, gl, None
        try:
            gl.make_current()
            with _VIS_LOCK:
                g = model.vis.global_
                old = g.offwidth, g.offheight
                g.offwidth, g.offheight = self.cols * size, self.rows * size
                try:
                    self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
                finally:
                    g.offwidth, g.offheight = old
        except BaseException as e:
            self.close()
            if isinstance(e, Exception):
                raise _no_context(e) from e
            raise
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        # Multisampled (the models' default, offsamples=4): draw at the origin and resolve into
        # the tile (bit-identical to mujoco.Renderer); else draw into the tile's viewport.
        self._resolve = self._con.offSamples > 0
        self._GL = _gl() if self._resolve else None
        self._scene = mujoco.MjvScene(model, maxgeom=10000)  # mujoco.Renderer's default
        if not effects:  # mjv_updateScene leaves the scene's flags alone
            for flag in _EFFECTS:
                self._scene.flags[flag] = False
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = cam_id
        self._origin = mujoco.MjrRect(0, 0, size, size)

    def _draw(self, data, row: int, col: int):
        S, con = self.size, self._con
        mujoco.mjv_updateScene(
            self._model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
        )
        if not self._resolve:
            mujoco.mjr_render(mujoco.MjrRect(col * S, row * S, S, S), self._scene, con)
            return
        GL = self._GL
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, con)  # the blit rebinds
        mujoco.mjr_render(self._origin, self._scene, con)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, con.offFBO)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, con.offFBO_r)
        x, y = col * S, row * S
        GL.glBlitFramebuffer(0, 0, S, S, x, y, x + S, y + S, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)

    def _read(self, width: int, height: int) -> np.ndarray:
        """The buffer's [0, width) x [0, height) pixels, uint8 [height, width, 3], bottom row first."""
        raw = np.empty((height, width, 3), np.uint8)
        if not self._resolve:
            mujoco.mjr_readPixels(raw, None, mujoco.MjrRect(0, 0, width, height), self._con)
            return raw
        GL = self._GL  # mjr_readPixels would resolve the multisample buffer over the tiles
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._con.offFBO_r)
        GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, raw)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        return raw

    def render(self, datas) -> np.ndarray:
        S, n, per_pass = self.size, len(datas), self.per_pass
        out = np.empty((n, S, S, 3), np.uint8)
        self._gl.make_current()
        for start in range(0, n, per_pass):  # a pass: up to per_pass tiles, one readback
            part = datas[start : start + per_pass]
            for k, d in enumerate(part):
                self._draw(d, *divmod(k, self.cols))  # tile k: row k // cols (from the bottom)
            rows = -(-len(part) // self.cols)
            cols = self.cols if rows > 1 else len(part)
            raw = self._read(cols * S, rows * S)
            tiles = raw.reshape(rows, S, cols, S, 3).swapaxes(1, 2).reshape(rows * cols, S, S, 3)
            # mujoco.Renderer's frame is the tile with its rows flipped; turned by 180 degrees,
            # the tile as read with its columns reversed
            out[start : start + len(part)] = tiles[: len(part), :, ::-1]
        return out

    def close(self):
        if self._con is not None and self._gl is not None:
            self._gl.make_current()  # free its GL objects in their own context
            self._con.free()
        self._con = None
        if self._gl is not None:
            self._gl.free()
        self._gl = None


class _PerFrame:
    """mujoco.Renderer, one frame (one draw and one readback) at a time."""

    def __init__(self, model, size: int, camera: str, effects: bool):
        with _VIS_LOCK:
            self._r = _open(model, size)
        self.camera, self.effects = camera, effects

    def frame(self, data) -> np.ndarray:
        r = self._r
        r.update_scene(data, self.camera)
        if not self.effects:
            for flag in _EFFECTS:
                r.scene.flags[flag] = False
        return np.ascontiguousarray(r.render()[::-1, ::-1])

    def render(self, datas) -> np.ndarray:
        out = np.empty((len(datas), self._r.height, self._r.width, 3), np.uint8)
        for j, d in enumerate(datas):
            out[j] = self.frame(d)
        return out

    def close(self):
        self._r.close()


class DataBatch:
    """What a Renderer reads of a NativeEnv, for MjData that no NativeEnv holds (a render
    worker's copies, envs/metaworld/render_procs.py): the model (`base_model`), the MjData
    (`datas`, drawn as they are) and a name for error messages. `Renderer(batch)` makes a
    renderer for it, `render(batch)` draws it."""

    def __init__(self, model, datas, name: str = "model"):
        self.base_model, self.datas, self.name = model, list(datas), name

    @property
    def num_envs(self) -> int:
        return len(self.datas)


class Renderer:
    """Frames of a NativeEnv's batch (or of a DataBatch). `tiled` (default):
    one readback per batch (or per pass of at most `max_tiles` tiles, and of a buffer of at most
    `max_buffer` px a side), else mujoco.Renderer frame by frame; the same frames either way.
    `threads`: see the module docstring. Close it on the thread that made it."""

    def __init__(
        self,
        env,
        size: int = FRAME_SIZE,
        camera: str = CAMERA,
        effects: bool = False,
        threads: int = 1,
        tiled: bool = True,
        max_tiles: int | None = None,
        max_buffer: int = MAX_BUFFER,
    ):
        self.size, self.camera, self.effects, self.tiled = size, camera, effects, tiled
        self._cam_id = mujoco.mj_name2id(env.base_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._cam_id < 0:
            raise ValueError(f"{env.name}: the model has no camera {camera!r}")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if max_tiles is not None and max_tiles < 1:
            raise ValueError(f"max_tiles must be >= 1, got {max_tiles}")
        self._model, self.threads = env.base_model, threads
        self.grid = None
        if tiled:
            # tiles for one thread's chunk of the batch (every thread's buffer the same size)
            want = -(-env.num_envs // threads)
            if max_tiles is not None:
                want = min(want, max_tiles)
            cols, rows, _ = _grid(want, size, max_buffer)
            gl = _open_gl(cols * size, rows * size)  # the calling thread's
            try:  # the GL may allow less than max_buffer
                self.grid = _grid(want, size, _max_side(max_buffer))
            except BaseException:
                gl.free()
                raise
            self._r = _Tiles(self._model, size, self._cam_id, effects, self.grid, gl)
        else:
            self._r = _PerFrame(self._model, size, camera, effects)
        self._pool = ThreadPoolExecutor(threads) if threads > 1 else None
        self._local = threading.local()

    def _open(self):
        """A new renderer (GL context and, tiled, its tile buffer) for the calling thread."""
        if not self.tiled:
            return _PerFrame(self._model, self.size, self.camera, self.effects)
        gl = _open_gl(self.grid[0] * self.size, self.grid[1] * self.size)
        return _Tiles(self._model, self.size, self._cam_id, self.effects, self.grid, gl)

    def frame(self, data) -> np.ndarray:
        return self._r.render([data])[0]

    def _thread_renderer(self):
        r = getattr(self._local, "r", None)
        if r is None:  # first task on this worker thread: its own context, kept for good
            r = self._local.r = self._open()
        return r

    def render(self, env, which=None) -> np.ndarray:
        """Frames of all envs (or of the indices in `which`), uint8 [N, H, W, 3]."""
        idx = list(range(env.num_envs) if which is None else which)
        datas = [env.datas[i] for i in idx]
        if self._pool is None or len(idx) < 2:
            if not datas:
                return np.zeros((0, self.size, self.size, 3), np.uint8)
            return self._r.render(datas)
        out = np.empty((len(idx), self.size, self.size, 3), np.uint8)

        def chunk(js):
            if len(js):
                out[js] = self._thread_renderer().render([datas[j] for j in js])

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
