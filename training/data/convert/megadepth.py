"""MegaDepth, as pre-processed by the authors (DUSt3R layout). Non-metric (SfM scale).

    ROOT/megadepth_sets_64.npz              `scenes` ("<scene> <subscene>", e.g. "0001 0"),
                                            `images` (image names), `sets` rows
                                            [scene index, 64 image indices] of covisible images
    ROOT/<scene>/<subscene>/<img>.jpg       RGB
    ROOT/<scene>/<subscene>/<img>.exr       float depth
    ROOT/<scene>/<subscene>/<img>.npz       `intrinsics` (3x3), `cam2world` (4x4)

One "<scene> <subscene>" = one sequence holding every `.jpg` of its folder (natural name
order; the photos are unordered, the order carries no meaning). The sets become the
sequence's `covisible_sets` (stored frame indices, see base.py). Scenes 0015 and 0022 are
the held-out validation scenes: `--split train` skips them unless `--include-held-out`;
`--split val` (or `test`) converts only them. Depth is stored as float32 (exact).
"""
from __future__ import annotations

from pathlib import Path

from .base import (BadScene, Converter, ConvertError, FrameRef, SequenceData, SequenceSpec, as_text, dir_size, jpg_stems,
                   load_npz, natural_key, sanitize_id, strip_ext)

HELD_OUT = ("0015", "0022")
SETS_FILE = "megadepth_sets_64.npz"


class MegaDepthConverter(Converter):
    name = "megadepth"
    metric = False

    @classmethod
    def add_arguments(cls, parser) -> None:
        parser.add_argument("--include-held-out", action="store_true", help="also convert the held-out scenes 0015 and 0022")

    def list_sequences(self):
        path = self.root / SETS_FILE
        try:
            data = load_npz(path, allow_pickle=True)
            scenes, images, sets = [as_text(s) for s in data["scenes"]], data["images"], data["sets"]
        except (BadScene, KeyError) as exc:
            raise ConvertError(f"{path}: needs 'scenes', 'images' and 'sets': {exc}") from None
        by_scene: dict[int, list[list[str]]] = {}
        for row in sets:
            by_scene.setdefault(int(row[0]), []).append([strip_ext(images[int(i)]) for i in row[1:]])
        want_held_out = self.split in ("val", "test")
        specs, skipped = [], []
        order = sorted(range(len(scenes)), key=lambda i: natural_key(scenes[i]))
        for i in order:
            parts = scenes[i].split()
            if len(parts) != 2:
                raise ConvertError(f"{path}: scene '{scenes[i]}' is not '<scene> <subscene>'")
            scene, sub = parts
            sid = sanitize_id(f"megadepth-{scene}-{sub}")
            held = scene in HELD_OUT
            if held and not want_held_out and not self.options.get("include_held_out", False):
                skipped.append({"scene_id": scenes[i], "sequence_id": sid, "reason": "held-out validation scene (pass --include-held-out)"})
                continue
            if want_held_out and not held:
                continue
            d = self.root / scene / sub
            if not d.is_dir():
                skipped.append({"scene_id": scenes[i], "sequence_id": sid, "reason": f"{d}: missing"})
                continue
            specs.append(SequenceSpec(sid, scenes[i], dir_size(d), {"dir": str(d), "sets": by_scene.get(i, [])}))
        return specs, skipped

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        stems = jpg_stems(d)
        pos = {s: p for p, s in enumerate(stems)}
        sets = [[pos[n] for n in names if n in pos] for names in spec.args["sets"]]
        frames = [FrameRef(b, d / f"{b}.jpg", d / f"{b}.exr", cam_npz=d / f"{b}.npz") for b in stems]
        return SequenceData(frames, covisible_sets=sets)
