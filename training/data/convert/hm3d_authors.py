"""HM3D sequences as the authors published them (rendered habitat sequences).

    ROOT/<scene>/<id>.npz        `intrinsics` (3x3), `R_cam2world` (3x3), `t_cam2world` (3)
    ROOT/<scene>/image_<id>.png  RGB
    ROOT/<scene>/depth_<id>.png  uint16 millimetres

One scene folder = one sequence, frames ordered by the integer `<id>`. Marked non-metric as
in the published dataset table (reference/DATASETS.md); the depth is still stored in the
millimetre units it comes in.
"""
from __future__ import annotations

from pathlib import Path

from .base import BadScene, Converter, ConvertError, FrameRef, SequenceData, SequenceSpec, subdirs


class HM3DAuthorsConverter(Converter):
    name = "hm3d_authors"
    metric = False

    def list_sequences(self):
        dirs = subdirs(self.root)
        if not dirs:
            raise ConvertError(f"{self.root}: no scene folders")
        return self.folder_sequences(dirs, lambda d: None if any(p.stem.isdigit() for p in d.glob("*.npz"))
                                     else f"{d}: no <id>.npz camera files")

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        ids = sorted((p.stem for p in d.glob("*.npz") if p.stem.isdigit()), key=int)
        if not ids:
            raise BadScene(f"{d}: no <id>.npz camera files")
        return SequenceData([FrameRef(i, d / f"image_{i}.png", d / f"depth_{i}.png", cam_npz=d / f"{i}.npz") for i in ids])
