"""What every command-line entry point of the project shares in its --help.

    ap = argparse.ArgumentParser(
        prog="python -m envs.maze.collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("python -m envs.maze.collect --preset tiny --out data/maze-tiny"),
    )

The raw formatter keeps the examples one per line (argparse would otherwise join them into
one paragraph). The progress flag is cmdline.progress.add_progress_argument.

JAX's persistent compilation cache, on by default for the trainers, evaluators and
collectors: `enable_for_cli()` first thing in their main(), before anything compiles. A
program compiled once (minutes on a CPU for a training step) is then read back from disk
by every later process that compiles the same program. Where the cache lives:
- DM_JAX_COMPILATION_CACHE=off (or 0, false, none): no persistent cache;
- DM_JAX_COMPILATION_CACHE=PATH: that directory;
- else a directory set already (JAX_COMPILATION_CACHE_DIR, or a test harness's
  jax.config.update) is kept;
- else $XDG_CACHE_HOME/dualmind-jax/jax, or ~/.cache/dualmind-jax/jax without XDG_CACHE_HOME.
Only programs that took at least jax_persistent_cache_min_compile_time_secs (JAX's
default, 1 s) to compile are written.
"""

from __future__ import annotations

import os
import sys


def examples(*commands: str) -> str:
    """An argparse epilog listing example commands, one per line."""
    if not commands:
        raise ValueError("examples() needs at least one command")
    head = "example:" if len(commands) == 1 else "examples:"
    return "\n".join([head, *(f"  {c}" for c in commands)])


COMPILATION_CACHE_ENV = "DM_JAX_COMPILATION_CACHE"
CACHE_OFF = ("off", "0", "false", "none")


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "dualmind-jax", "jax")


def enable_compilation_cache() -> str | None:
    """Turns the persistent cache on (or off) as described above; returns its directory,
    None when off. A directory that cannot be created is a ValueError naming it."""
    import jax  # here, so that importing this module for --help stays light

    value = os.environ.get(COMPILATION_CACHE_ENV, "").strip()
    if value.lower() in CACHE_OFF:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    if value:
        path = os.path.abspath(os.path.expanduser(value))
    elif jax.config.jax_compilation_cache_dir:
        path = jax.config.jax_compilation_cache_dir
    else:
        path = default_cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise ValueError(
            f"{COMPILATION_CACHE_ENV}: cannot create the compilation cache directory {path}: {e.strerror}"
        ) from None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", path)
    return path


def enable_for_cli() -> str | None:
    """enable_compilation_cache() for a CLI's main(): an unusable directory exits with one
    line naming it."""
    try:
        return enable_compilation_cache()
    except ValueError as e:
        sys.exit(f"error: {e}")
