"""HyperSim, as pre-processed by the authors (CUT3R layout). Metric.

    ROOT/<scene>/<subscene>/<b>rgb.png     RGB (e.g. "000000_rgb.png": <b> = "000000_")
    ROOT/<scene>/<subscene>/<b>depth.npy   float32 metres
    ROOT/<scene>/<subscene>/<b>cam.npz     `intrinsics` (3x3), `pose` (cam2world 4x4)

One subscene (camera trajectory, e.g. `ai_001_001/cam_00`) = one sequence, frames in natural
order of <b>. Depth is stored as float32 metres (exact). `--split` is not a folder here.
"""
from __future__ import annotations

from pathlib import Path

from .base import (BadScene, Converter, ConvertError, FrameRef, SequenceData, SequenceSpec, dir_size, natural_key,
                   sanitize_id, subdirs)

RGB_SUFFIX = "rgb.png"


class HyperSimConverter(Converter):
    name = "hypersim"
    metric = True

    def list_sequences(self):
        specs, skipped = [], []
        for scene in subdirs(self.root):
            subs = subdirs(scene)
            if not subs:
                skipped.append({"scene_id": scene.name, "sequence_id": sanitize_id(f"hypersim-{scene.name}"),
                                "reason": f"{scene}: no subscene folders"})
            for sub in subs:
                sid = sanitize_id(f"hypersim-{scene.name}-{sub.name}")
                if not any(p.name.endswith(RGB_SUFFIX) for p in sub.iterdir()):
                    skipped.append({"scene_id": f"{scene.name}/{sub.name}", "sequence_id": sid, "reason": f"{sub}: no *{RGB_SUFFIX}"})
                    continue
                specs.append(SequenceSpec(sid, f"{scene.name}/{sub.name}", dir_size(sub), {"dir": str(sub)}))
        if not specs and not skipped:
            raise ConvertError(f"{self.root}: no <scene>/<subscene>/ folders")
        return specs, skipped

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        prefixes = sorted((p.name[: -len(RGB_SUFFIX)] for p in d.iterdir() if p.name.endswith(RGB_SUFFIX)), key=natural_key)
        if not prefixes:
            raise BadScene(f"{d}: no *{RGB_SUFFIX}")
        return SequenceData([FrameRef(b.rstrip("_.") or b, d / f"{b}rgb.png", d / f"{b}depth.npy", cam_npz=d / f"{b}cam.npz")
                             for b in prefixes])
