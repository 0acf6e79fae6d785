"""ScanNet, as pre-processed by the authors (DUSt3R/CUT3R layout). Metric.

    ROOT/scans_train/scene0000_00/new_scene_metadata.npz   `images`: the frame names
    ROOT/scans_train/scene0000_00/color/<b>.jpg            RGB
    ROOT/scans_train/scene0000_00/depth/<b>.png            uint16 millimetres
    ROOT/scans_train/scene0000_00/cam/<b>.npz              `pose` (cam2world 4x4), `intrinsics` (3x3)

`--split train` reads `scans_train/`, `test` (or `val`) `scans_test/`. One scene = one
sequence, frames in natural name order. A scene without `new_scene_metadata.npz` is skipped.
"""
from __future__ import annotations

from pathlib import Path

from .base import (BadScene, Converter, ConvertError, FrameRef, SequenceData, SequenceSpec, load_npz,
                   natural_key, strip_ext, subdirs)

SPLIT_DIRS = {"train": "scans_train", "test": "scans_test", "val": "scans_test"}


class ScanNetConverter(Converter):
    name = "scannet"
    metric = True

    def list_sequences(self):
        base = self.root / SPLIT_DIRS.get(self.split, self.split)
        if not base.is_dir():
            raise ConvertError(f"{base}: missing (ScanNet split folder for --split {self.split})")
        return self.folder_sequences(subdirs(base), lambda d: None if (d / "new_scene_metadata.npz").is_file()
                                     else f"{d / 'new_scene_metadata.npz'}: missing")

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        meta = load_npz(d / "new_scene_metadata.npz", allow_pickle=True)
        if "images" not in meta:
            raise BadScene(f"{d / 'new_scene_metadata.npz'}: no 'images' (has {sorted(meta)})")
        names = sorted({strip_ext(n) for n in meta["images"]}, key=natural_key)
        return SequenceData([FrameRef(b, d / "color" / f"{b}.jpg", d / "depth" / f"{b}.png", cam_npz=d / "cam" / f"{b}.npz")
                             for b in names])
