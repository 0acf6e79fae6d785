"""ScanNet++, as pre-processed by the authors (DUSt3R/CUT3R layout). Metric.

    ROOT/all_metadata.npz                        `scenes`: the scene folder names
    ROOT/<scene>/new_scene_metadata.npz          `images` ("DSC*" DSLR and "frame*" iPhone names),
                                                 `intrinsics` (N, 3, 3) (or rows), `trajectories`
                                                 (N, 4, 4) cam2world, `image_collection`
                                                 {ref index: [(index, score), ...]}
    ROOT/<scene>/images/<b>.jpg                  RGB
    ROOT/<scene>/depth/<b>.png                   uint16 millimetres

One scene = one sequence, frames in natural name order: all "DSC*" (DSLR) frames, then all
"frame*" (iPhone video) frames. The manifest entry's `frame_groups` gives the stored index
range of each camera ({"dslr": [start, stop), "iphone": [start, stop)}) so that video-like
sampling stays within one; `image_collection` becomes `overlap` (see base.py). `--split` is
not a folder here (all scenes of `all_metadata.npz` are converted).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .arkitscenes import list_metadata_scenes, load_scene_metadata, metadata_intrinsics, metadata_overlap
from .base import Converter, FrameRef, SequenceData, SequenceSpec, natural_key, strip_ext


def camera_group(stem: str) -> str:
    return "dslr" if stem.startswith("DSC") else ("iphone" if stem.startswith("frame") else "other")


class ScanNetPPConverter(Converter):
    name = "scannetpp"
    metric = True

    def list_sequences(self):
        return list_metadata_scenes(self.root, "ScanNet++", self.name)

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        meta_path = d / "new_scene_metadata.npz"
        meta = load_scene_metadata(meta_path)
        stems = [strip_ext(n) for n in meta["images"]]
        order_src = sorted(range(len(stems)), key=lambda i: natural_key(stems[i]))
        frames, groups = [], {}
        for p, i in enumerate(order_src):
            K, K_size = metadata_intrinsics(meta, i, meta_path)
            frames.append(FrameRef(stems[i], d / "images" / f"{stems[i]}.jpg", d / "depth" / f"{stems[i]}.png", K=K,
                                   K_size=K_size, cam2world=np.asarray(meta["trajectories"][i], np.float64),
                                   camera_file=meta_path))
            groups.setdefault(camera_group(stems[i]), []).append(p)
        return SequenceData(frames, overlap=metadata_overlap(meta, order_src), frame_groups=groups)
