"""Test-wide settings: CPU, the XLA:CPU flag MJX-style workloads need, and a persistent
compilation cache so the many small training runs of the suite compile each program once."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "--xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()

import jax  # noqa: E402

_CACHE = os.environ.get("DM_JAX_TEST_CACHE", "/tmp/dm_jax_test_jit_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
# The CLIs the tests start as subprocesses use it too (cmdline/__init__.py), not ~/.cache.
os.environ.setdefault("DM_JAX_COMPILATION_CACHE", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
