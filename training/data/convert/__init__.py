"""Real-dataset converters: a published layout on disk -> our WebDataset shard format.

    python -m training.data.convert --dataset NAME --root DIR --out DIR [--split train]
        [--workers N] [--shard-size-mb 512] [--limit-scenes K] [--quiet] [layout options]

or from Python: `convert_dataset("scannet", root, out, split="train")`.
Each layout is one module (`arkitscenes`, `scannet`, `scannetpp`, `hypersim`, `blendedmvs`,
`megadepth`, `mvs_synth`, `hm3d_authors`, `tum`, `folder`, and the evaluation benchmarks
`sevenscenes`, `replica`); `base` is the shared driver and documents the manifest fields.
Must not import torch or the model.
"""
from __future__ import annotations

import importlib
from typing import Any

from .base import Converter, ConvertError, convert

# dataset name -> (module, class)
CONVERTERS: dict[str, tuple[str, str]] = {
    "arkitscenes": ("arkitscenes", "ARKitScenesConverter"),
    "scannet": ("scannet", "ScanNetConverter"),
    "scannetpp": ("scannetpp", "ScanNetPPConverter"),
    "hypersim": ("hypersim", "HyperSimConverter"),
    "blendedmvs": ("blendedmvs", "BlendedMVSConverter"),
    "megadepth": ("megadepth", "MegaDepthConverter"),
    "mvs_synth": ("mvs_synth", "MVSSynthConverter"),
    "hm3d_authors": ("hm3d_authors", "HM3DAuthorsConverter"),
    "tum": ("tum", "TUMConverter"),
    "folder": ("folder", "FolderConverter"),
    "sevenscenes": ("sevenscenes", "SevenScenesConverter"),
    "replica": ("replica", "ReplicaConverter"),
}


def converter_class(name: str) -> type[Converter]:
    if name not in CONVERTERS:
        raise ConvertError(f"unknown dataset '{name}'; known: {', '.join(sorted(CONVERTERS))}")
    module, cls = CONVERTERS[name]
    return getattr(importlib.import_module(f"{__name__}.{module}"), cls)


def convert_dataset(name: str, root, out, split: str = "train", workers: int = 1, shard_size_mb: float = 512,
                    limit_scenes: int | None = None, **options: Any) -> dict:
    """Convert one split of dataset `name` at `root` into the dataset folder `out`.
    `options` are the layout's own (see its module / `--help`). Returns the manifest."""
    conv = converter_class(name)(root, split, options)
    resolved = {"dataset": name, "root": str(root), "out": str(out), "split": split, "workers": workers,
                "shard_size_mb": shard_size_mb, "limit_scenes": limit_scenes, **options}
    return convert(conv, out, workers=workers, shard_size_mb=shard_size_mb, limit_scenes=limit_scenes,
                   resolved_options=resolved)


__all__ = ["CONVERTERS", "Converter", "ConvertError", "convert", "convert_dataset", "converter_class"]
