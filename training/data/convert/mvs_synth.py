"""MVS-Synth, as pre-processed by the authors (CUT3R layout). Non-metric.

    ROOT/<scene>/rgb/<b>.jpg     RGB
    ROOT/<scene>/depth/<b>.npy   float32 depth
    ROOT/<scene>/cam/<b>.npz     `pose` (cam2world 4x4), `intrinsics` (3x3)

One scene = one sequence, frames in natural order of <b>. Depth above the frame's 98th
percentile (of its finite, positive values) or above 1000 is invalid (sky and far
background); stored as float32 (exact). `--split` is not a folder here.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import Converter, ConvertError, FrameRef, SequenceData, SequenceSpec, jpg_stems, subdirs

MAX_DEPTH = 1000.0
PERCENTILE = 98.0


def mvs_synth_valid_depth(depth: np.ndarray) -> np.ndarray:
    """Zero depth above the 98th percentile of the valid values or above 1000."""
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros_like(depth)
    cut = np.percentile(depth[valid], PERCENTILE)
    return np.where(valid & (depth <= cut) & (depth <= MAX_DEPTH), depth, np.float32(0)).astype(np.float32)


class MVSSynthConverter(Converter):
    name = "mvs_synth"
    metric = False

    def filter_depth(self, depth_m: np.ndarray) -> np.ndarray:
        return mvs_synth_valid_depth(depth_m)

    def list_sequences(self):
        scenes = subdirs(self.root)
        if not scenes:
            raise ConvertError(f"{self.root}: no scene folders")

        def problem(d: Path) -> str | None:
            missing = [s for s in ("rgb", "depth", "cam") if not (d / s).is_dir()]
            return f"{d}: missing {', '.join(missing)}/" if missing else None

        return self.folder_sequences(scenes, problem)

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        stems = jpg_stems(d / "rgb")
        return SequenceData([FrameRef(b, d / "rgb" / f"{b}.jpg", d / "depth" / f"{b}.npy", cam_npz=d / "cam" / f"{b}.npz")
                             for b in stems])
