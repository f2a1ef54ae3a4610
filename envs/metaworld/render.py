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
"""

from __future__ import annotations

import mujoco
import numpy as np

CAMERA = "corner2"
FRAME_SIZE = 224
_EFFECTS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
            mujoco.mjtRndFlag.mjRND_SKYBOX)


class Renderer:
    def __init__(self, env, size: int = FRAME_SIZE, camera: str = CAMERA, effects: bool = False):
        self.size, self.camera, self.effects = size, camera, effects
        if mujoco.mj_name2id(env.base_model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise ValueError(f"{env.name}: the model has no camera {camera!r}")
        try:
            self._r = mujoco.Renderer(env.base_model, size, size)
        except Exception as e:  # no GL context: say what to set, not a deep GL traceback
            raise RuntimeError(f"MuJoCo could not open an OpenGL context ({e}); on a machine "
                               "without a display set MUJOCO_GL=egl or MUJOCO_GL=osmesa and "
                               "install the Mesa EGL/OSMesa libraries") from e

    def frame(self, data) -> np.ndarray:
        self._r.update_scene(data, self.camera)
        if not self.effects:
            for flag in _EFFECTS:
                self._r.scene.flags[flag] = False
        return np.ascontiguousarray(self._r.render()[::-1, ::-1])

    def render(self, env, which=None) -> np.ndarray:
        """Frames of all envs (or of the indices in `which`), uint8 [N, H, W, 3]."""
        idx = range(env.num_envs) if which is None else which
        return np.stack([self.frame(env.datas[i]) for i in idx]) if len(idx) else \
            np.zeros((0, self.size, self.size, 3), np.uint8)

    def close(self):
        self._r.close()
