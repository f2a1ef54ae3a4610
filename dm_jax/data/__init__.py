"""Episode datasets on disk (episodes.py), the Grain window loader (loader.py) and a small
synthetic domain for tests and smoke runs (synthetic.py). Layout: docs/dataset.md."""

from dm_jax.data.episodes import (
    DOMAINS,
    RENDERER_FILE,
    DatasetError,
    DatasetWriter,
    Episode,
    EpisodeDataset,
    dataset_renderer,
    dataset_state_sensors,
)
from dm_jax.data.synthetic import write_synthetic_dataset


def __getattr__(name):  # the loader (and Grain) only when asked for: writers need neither
    if name in ("WindowLoader", "make_loader"):
        from dm_jax.data import loader

        return getattr(loader, name)
    raise AttributeError(f"module 'dm_jax.data' has no attribute {name!r}")


__all__ = [
    "DOMAINS",
    "DatasetError",
    "DatasetWriter",
    "Episode",
    "EpisodeDataset",
    "RENDERER_FILE",
    "WindowLoader",
    "dataset_renderer",
    "dataset_state_sensors",
    "make_loader",
    "write_synthetic_dataset",
]
