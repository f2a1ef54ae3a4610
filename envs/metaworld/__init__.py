"""Meta-World's 50 tasks as batched environments: a native MuJoCo backend (CPU threads)
and an MJX backend (accelerator), with the same pure observation/reward/success functions.

    from envs.metaworld.native import NativeEnv
    env = NativeEnv("pick-place-v3", num_envs=10)
    state = env.reset(eval_variations("pick-place-v3", range(10)))
    state = env.step(state, actions)

Folders: registry.py (names, sets, prompts), task.py + tasks/ (one file per task family),
sim.py (the physics API tasks use), native.py / mjx_backend.py (backends), render.py,
variations.py, collect.py, reference.py (the `metaworld` package as the parity reference).
"""

import os as _os

# Headless machines: MuJoCo picks its GL backend when it is first imported.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    _os.environ["MUJOCO_GL"] = "egl"
