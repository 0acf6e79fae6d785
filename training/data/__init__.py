"""Training data: shard reader (random access and streaming), view sampling, augmentation,
multi-source mixing and the DataLoaders the trainer uses. Imports `datagen.shards` (the format)
and `slamformer.core` (geometry); never the model.

Entry points: `build_train_loader` (random access, exact epochs and resume), `build_stream_loader`
(any URL webdataset opens), and the config dataclasses `DataConfig`, `SourceConfig`,
`BucketConfig`, `JitterConfig`; `check_sources(cfg) -> SourcesReport` (raises `DataSourceError`),
the trainer's start-up check that it can run on its sources. Names are loaded lazily so `python -m training.data.convert`
does not pay for torch and webdataset.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "DataConfig": "config", "SourceConfig": "config", "BucketConfig": "config", "JitterConfig": "config",
    "check_data_config": "config", "RESOLUTIONS_518": "config", "WEIGHTS_518": "config", "RESOLUTIONS_224": "config", "WEIGHTS_224": "config",
    "build_train_loader": "loader", "build_stream_loader": "loader", "TrainLoader": "loader",
    "index_sources": "loader", "collate": "loader", "ARRAY_KEYS": "loader",
    "check_sources": "check", "DataSourceError": "check", "SourcesReport": "check",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
