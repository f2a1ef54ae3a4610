"""Episode datasets on disk (episodes.py), the Grain window loader (loader.py) and a small
synthetic domain for tests and smoke runs (synthetic.py). Layout: docs/dataset.md."""

from dm_jax.data.episodes import (
    DOMAINS,
    DatasetError,
    DatasetWriter,
    Episode,
    EpisodeDataset,
)
from dm_jax.data.loader import WindowLoader, make_loader
from dm_jax.data.synthetic import write_synthetic_dataset

__all__ = [
    "DOMAINS",
    "DatasetError",
    "DatasetWriter",
    "Episode",
    "EpisodeDataset",
    "WindowLoader",
    "make_loader",
    "write_synthetic_dataset",
]
