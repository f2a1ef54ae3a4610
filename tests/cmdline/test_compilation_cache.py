"""The shared persistent-compilation-cache switch of the CLIs."""

import jax
import pytest

from cmdline import COMPILATION_CACHE_ENV as ENV_VAR
from cmdline import default_cache_dir, enable_compilation_cache


@pytest.fixture
def restore_jax_cache_config():
    saved = jax.config.jax_compilation_cache_dir, jax.config.jax_enable_compilation_cache
    yield
    jax.config.update("jax_compilation_cache_dir", saved[0])
    jax.config.update("jax_enable_compilation_cache", saved[1])


def test_env_var_path_off_and_default(tmp_path, monkeypatch, restore_jax_cache_config):
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "cache"))
    assert enable_compilation_cache() == str(tmp_path / "cache")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "cache") and (tmp_path / "cache").is_dir()
    assert jax.config.jax_enable_compilation_cache

    for off in ("off", "OFF"):
        monkeypatch.setenv(ENV_VAR, off)
        assert enable_compilation_cache() is None
        assert not jax.config.jax_enable_compilation_cache

    # Unset: a directory configured already (the test suite's) is kept and switched on ...
    monkeypatch.delenv(ENV_VAR)
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "suite"))
    assert enable_compilation_cache() == str(tmp_path / "suite") and jax.config.jax_enable_compilation_cache
    # ... and with none, the user cache directory.
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == str(tmp_path / "xdg" / "dualmind-jax" / "jax")
    assert enable_compilation_cache() == default_cache_dir()
    assert jax.config.jax_compilation_cache_dir == default_cache_dir()
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == str(tmp_path / "home" / ".cache" / "dualmind-jax" / "jax")


def test_unusable_directory_is_named(tmp_path, monkeypatch, restore_jax_cache_config):
    (tmp_path / "file").write_text("x")
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "file" / "cache"))
    with pytest.raises(ValueError, match=f"{ENV_VAR}.*file/cache"):
        enable_compilation_cache()
