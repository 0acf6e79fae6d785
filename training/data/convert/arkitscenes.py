"""ARKitScenes, as pre-processed by the authors (DUSt3R/CUT3R layout). Metric.

    ROOT/Training/all_metadata.npz                   `scenes`: the scene folder names
    ROOT/Training/<scene>/new_scene_metadata.npz     `images` (frame names, e.g. "<video>_<time>.png"),
                                                     `intrinsics` rows [w, h, fx, fy, cx, cy],
                                                     `trajectories` (N, 4, 4) cam2world,
                                                     `image_collection` {ref index: [(index, score), ...]}
    ROOT/Training/<scene>/vga_wide/<stem>.jpg        RGB
    ROOT/Training/<scene>/lowres_depth/<stem>.png    uint16 millimetres

`--split train` reads `Training/`, `test` `Test/`, `val` `Validation/` (or any folder name).
One scene = one sequence, frames in time order (the number after the last '_' of the name;
natural name order when a name has none). `image_collection` becomes the sequence's
`overlap` ([[i, j, score], ...] in stored frame indices, see base.py). K is rescaled when the
stored rgb is not the [w, h] the intrinsics row names; depth of another resolution but the
same aspect is resized to the rgb by nearest neighbour.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import (BadScene, Converter, ConvertError, FrameRef, SequenceData, SequenceSpec, dir_size, intrinsics_from_array,
                   load_npz, natural_key, sanitize_id, strip_ext)

SPLIT_DIRS = {"train": "Training", "test": "Test", "val": "Validation"}


def _time_key(stem: str):
    try:
        return (0, float(stem.rsplit("_", 1)[-1]), stem)
    except ValueError:
        return (1, natural_key(stem), stem)


def collection_to_overlap(collection, order: dict[int, int]) -> list[tuple[int, int, float]]:
    """{ref source index: [(source index, score), ...]} -> [(ref pos, pos, score)] in `order`."""
    out = []
    for ref, items in dict(collection).items():
        if int(ref) not in order:
            continue
        for item in items:
            j, score = int(item[0]), float(item[1])
            if j in order:
                out.append((order[int(ref)], order[j], score))
    return sorted(out)


def metadata_overlap(meta: dict, order_src: list[int]) -> list[tuple[int, int, float]] | None:
    """The scene's `image_collection` as overlap in stored positions (frames stored in
    `order_src` order), or None when the metadata has no collection."""
    coll = meta.get("image_collection")
    if coll is None:
        return None
    return collection_to_overlap(coll, {src: p for p, src in enumerate(order_src)})


def metadata_intrinsics(meta: dict, i: int, path: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """(K, K_size) of source frame i of a scene metadata file; BadScene naming `path`."""
    try:
        return intrinsics_from_array(meta["intrinsics"][i])
    except ValueError as exc:
        raise BadScene(f"{path}: {exc}") from None


def load_scene_metadata(path: Path) -> dict:
    meta = load_npz(path, allow_pickle=True)
    missing = [k for k in ("images", "intrinsics", "trajectories") if k not in meta]
    if missing:
        raise BadScene(f"{path}: no {missing} (has {sorted(meta)})")
    n = len(meta["images"])
    if len(meta["intrinsics"]) != n or len(meta["trajectories"]) != n:
        raise BadScene(f"{path}: {n} images but {len(meta['intrinsics'])} intrinsics and {len(meta['trajectories'])} trajectories")
    coll = meta.get("image_collection")
    meta["image_collection"] = coll.item() if isinstance(coll, np.ndarray) and coll.dtype == object and coll.ndim == 0 else coll
    return meta


def list_metadata_scenes(base: Path, label: str, prefix: str) -> tuple[list[SequenceSpec], list[dict]]:
    """Scenes of an `all_metadata.npz` scene list (ARKitScenes, ScanNet++): one sequence per
    scene folder holding `new_scene_metadata.npz`; folders without it are skipped with reason."""
    meta_path = base / "all_metadata.npz"
    if not meta_path.is_file():
        raise ConvertError(f"{meta_path}: missing (the {label} scene list)")
    try:
        scenes = load_npz(meta_path, allow_pickle=True)["scenes"]
    except (BadScene, KeyError) as exc:
        raise ConvertError(f"{meta_path}: no readable 'scenes': {exc}") from None
    specs, skipped = [], []
    for scene in sorted({strip_ext(s) for s in scenes}, key=natural_key):
        d = base / scene
        sid = sanitize_id(f"{prefix}-{scene}")
        if not (d / "new_scene_metadata.npz").is_file():
            skipped.append({"scene_id": scene, "sequence_id": sid, "reason": f"{d / 'new_scene_metadata.npz'}: missing"})
            continue
        specs.append(SequenceSpec(sid, scene, dir_size(d), {"dir": str(d)}))
    return specs, skipped


class ARKitScenesConverter(Converter):
    name = "arkitscenes"
    metric = True
    rgb_dir, depth_dir = "vga_wide", "lowres_depth"

    def _base(self) -> Path:
        return self.root / SPLIT_DIRS.get(self.split, self.split)

    def list_sequences(self):
        return list_metadata_scenes(self._base(), "ARKitScenes", self.name)

    def _frame(self, d: Path, stem: str, K, K_size, T) -> FrameRef:
        untimed, t, _ = _time_key(stem)  # (0, seconds, stem) or (1, natural key, stem)
        return FrameRef(stem, d / self.rgb_dir / f"{stem}.jpg", d / self.depth_dir / f"{stem}.png", K=K, K_size=K_size,
                        cam2world=T, timestamp=None if untimed else t, camera_file=d / "new_scene_metadata.npz")

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        meta_path = d / "new_scene_metadata.npz"
        meta = load_scene_metadata(meta_path)
        stems = [strip_ext(n) for n in meta["images"]]
        order_src = sorted(range(len(stems)), key=lambda i: _time_key(stems[i]))
        frames = [self._frame(d, stems[i], *metadata_intrinsics(meta, i, meta_path),
                              np.asarray(meta["trajectories"][i], np.float64)) for i in order_src]
        return SequenceData(frames, overlap=metadata_overlap(meta, order_src))
