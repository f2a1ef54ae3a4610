"""Meta-World's 50 tasks as batched environments: one entry point, `make`, and one protocol
(envs.core.BatchEnv) whatever physics backend steps them, with the same pure observation,
reward and success functions on all of them (env.py).

    from envs.metaworld import make
    from envs.metaworld.variations import eval_variations

    env = make("pick-place-v3", 10)                  # backend="native"
    state = env.reset(eval_variations("pick-place-v3", range(10)))
    state = env.step(state, actions)                 # float [10, 4]
    frames, state = env.render(state)                # uint8 [10, 224, 224, 3]
    env.close()

    env = make("pick-place-v3", 4096, backend="mjx", cone="pyramidal")

Backends (the argument, as MuJoCo Playground's `impl`):
  native  MuJoCo C on CPU threads; frames from MuJoCo's OpenGL renderer (native.py, render.py).
  mjx     MJX's JAX route on models adapted for it (mjx_backend.py, mjx_model.py); no renderer.
  warp    MJX's Warp route on the shipped models, GPU; frames from MuJoCo Warp's ray caster
          (warp_backend.py, render_warp.py; needs mujoco-mjx[warp] >= 3.17).
Options (keyword arguments of make; one a backend does not take is an error naming both):
  every backend: goal_observable, stop_on_success, max_steps;
  native: threads, model, render_size, camera, render_threads, render_procs;
  mjx: options (an mjx_model.MjxOptions) or any of its fields;
  warp: contacts_per_env, njmax, ccd_per_env, render_size, camera.
The classes (NativeEnv, MjxEnv, WarpEnv) stay public for code that needs one backend.
What a backend can do (its renderer, threads, lanes, ...) is its class's `capabilities`
(env.Capabilities): `capabilities("warp").renderer`, `backends_with("lanes")`.

Folders: registry.py (names, sets, prompts), task.py + tasks/ (one file per task family),
sim.py (the physics API tasks use), native.py / mjx_backend.py / warp_backend.py (backends),
render.py / render_procs.py / render_warp.py (frames), variations.py, collect.py,
reference.py (the `metaworld` package as the parity reference).
"""

import importlib as _importlib
import inspect as _inspect
import os as _os

# Headless machines: MuJoCo picks its GL backend when it is first imported.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    _os.environ["MUJOCO_GL"] = "egl"

BACKENDS = ("native", "mjx", "warp")
# backend -> (module, env class); imported on first use: the MJX routes load JAX's MJX
_ENV_CLASSES = {
    "native": ("native", "NativeEnv"),
    "mjx": ("mjx_backend", "MjxEnv"),
    "warp": ("warp_backend", "WarpEnv"),
}


def env_class(backend: str) -> type:
    """The env class of a backend ("native", "mjx" or "warp")."""
    if backend not in _ENV_CLASSES:
        raise ValueError(f"unknown Meta-World backend {backend!r}; valid: {', '.join(BACKENDS)}")
    module, name = _ENV_CLASSES[backend]
    return getattr(_importlib.import_module(f".{module}", __name__), name)


def capabilities(backend: str):
    """What a backend can do (env.Capabilities), from its env class."""
    return env_class(backend).capabilities


def backends_with(capability: str) -> tuple[str, ...]:
    """The backends whose `capability` (a field of env.Capabilities) is set, in BACKENDS order."""
    return tuple(b for b in BACKENDS if getattr(capabilities(b), capability))


def backend_options(backend: str) -> tuple[str, ...]:
    """The options `make` takes for a backend: its env class's keyword-only arguments, and
    where the class takes further keywords, those it names (KEYWORD_OPTIONS: MjxEnv the
    adaptation's fields, WarpEnv the episode options it passes on)."""
    cls = env_class(backend)
    params = _inspect.signature(cls.__init__).parameters.values()
    names = [p.name for p in params if p.kind is p.KEYWORD_ONLY]
    if any(p.kind is p.VAR_KEYWORD for p in params):
        names += list(cls.KEYWORD_OPTIONS)
    return tuple(names)


def make(task: str, num_envs: int, backend: str = "native", **options):
    """A batch of `num_envs` envs of one task on `backend` (see the module doc), with the
    protocol envs.core.BatchEnv: reset(rand_vecs), step(state, actions),
    render(state) -> (frames, state), close()."""
    valid = backend_options(backend)
    for name in options:
        if name not in valid:
            raise ValueError(f"Meta-World backend {backend!r} has no option {name!r}; its options: {', '.join(valid)}")
    return env_class(backend)(task, num_envs, **options)
