"""SLAM-Former: the model, its torch geometry, checkpoint import and streaming SLAM.

`slamformer.core` is torch-free (numpy geometry, config, logging, atomic IO) and is the only
part `datagen` may import. Importing `slamformer` itself does not import torch: the model
entry points below load lazily on first access.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> module that defines it; filled in as the model modules land.
_LAZY = {
    "SLAMFormer": "slamformer.model",
    "load_pretrained": "slamformer.checkpoint",
    "SLAMFormerConfig": "slamformer.model",
    "Frontend": "slamformer.streaming",
    "Backend": "slamformer.streaming",
    "KVCache": "slamformer.streaming",
    "SLAM": "slamformer.slam",
    "save_model": "slamformer.checkpoint",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'slamformer' has no attribute {name!r}")
