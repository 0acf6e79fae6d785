"""BlendedMVS, as pre-processed by the authors (DUSt3R/CUT3R layout). Non-metric.

    ROOT/new_overlap.h5        one group per scene: datasets `basenames` (frame names),
                               `indices` (2, nnz) and `values` (nnz), attribute `shape`: the
                               sparse overlap-score matrix S[i, j] between basenames i and j
    ROOT/<scene>/<b>.jpg       RGB
    ROOT/<scene>/<b>.exr       float depth
    ROOT/<scene>/<b>.npz       `intrinsics` (3x3), `R_cam2world` (3x3), `t_cam2world` (3)

One scene folder = one sequence holding its `.jpg` frames in natural name order. The overlap
matrix becomes the sequence's `overlap` [[i, j, score], ...] (stored frame indices, every
stored non-zero entry; see base.py); a scene absent from the h5 gets no `overlap` (logged),
an h5 scene without a folder is listed in `skipped`. `--split` is not a folder here.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .base import (BadScene, Converter, ConvertError, FrameRef, SequenceData, SequenceSpec, as_text, dir_size, jpg_stems,
                   natural_key, sanitize_id)

log = logging.getLogger(__name__)
OVERLAP_FILE = "new_overlap.h5"


def read_overlap(path: Path, scene: str) -> tuple[list[str], np.ndarray, np.ndarray] | None:
    """(basenames, indices (2, nnz), values) of one scene, or None when it is not in the file."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if scene not in f:
                return None
            g = f[scene]
            names = [as_text(b) for b in g["basenames"][:]]
            indices = np.asarray(g["indices"][:]).reshape(2, -1).astype(np.int64)
            values = np.asarray(g["values"][:], dtype=np.float64).reshape(-1)
    except (OSError, KeyError) as exc:
        raise BadScene(f"{path}: group '{scene}' unreadable: {exc}") from None
    if indices.shape[1] != values.size:
        raise BadScene(f"{path}: group '{scene}': {indices.shape[1]} indices but {values.size} values")
    return names, indices, values


class BlendedMVSConverter(Converter):
    name = "blendedmvs"
    metric = False

    def list_sequences(self):
        h5 = self.root / OVERLAP_FILE
        if not h5.is_file():
            raise ConvertError(f"{h5}: missing (BlendedMVS overlap file)")
        import h5py

        try:
            with h5py.File(h5, "r") as f:
                h5_scenes = set(f.keys())
        except OSError as exc:
            raise ConvertError(f"{h5}: not a readable HDF5 file: {exc}") from None
        dirs = {d.name: d for d in self.root.iterdir() if d.is_dir()}
        specs, skipped = [], []
        for scene in sorted(set(dirs) | h5_scenes, key=natural_key):
            sid = sanitize_id(f"blendedmvs-{scene}")
            if scene not in dirs:
                skipped.append({"scene_id": scene, "sequence_id": sid, "reason": f"{self.root / scene}: missing (listed in {OVERLAP_FILE})"})
                continue
            specs.append(SequenceSpec(sid, scene, dir_size(dirs[scene]), {"dir": str(dirs[scene]), "in_h5": scene in h5_scenes}))
        return specs, skipped

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        stems = jpg_stems(d)
        frames = [FrameRef(b, d / f"{b}.jpg", d / f"{b}.exr", cam_npz=d / f"{b}.npz") for b in stems]
        overlap = None
        ov = read_overlap(self.root / OVERLAP_FILE, spec.scene_id) if spec.args.get("in_h5") else None
        if ov is None:
            log.info("%s: not in %s, no overlap recorded", spec.scene_id, OVERLAP_FILE)
        else:
            names, indices, values = ov
            pos = {s: p for p, s in enumerate(stems)}
            to_pos = [pos.get(n) for n in names]
            overlap = []
            for i, j, v in zip(indices[0], indices[1], values):
                if 0 <= i < len(to_pos) and 0 <= j < len(to_pos) and to_pos[i] is not None and to_pos[j] is not None and v != 0:
                    overlap.append((to_pos[i], to_pos[j], float(v)))
            overlap.sort()
        return SequenceData(frames, overlap=overlap)
