"""Plain-folder layout: the generic format for fine-tuning on a new domain.

One sequence is a folder::

    SEQ/
      rgb/<stem>.jpg | <stem>.png        8-bit RGB images; frame order = stems sorted
                                         naturally ("2" before "10"; zero-padded names sort
                                         as plain strings would)
      depth/<stem>.png                   uint16 depth in millimetres (0 = invalid)
        or  depth/<stem>.npy             float32 depth in metres (0 / non-finite = invalid)
                                         z-depth (along the optical axis), registered to rgb
      poses.txt                          one line per frame: "<stem> m00 m01 ... m23" (12
                                         numbers: the top 3x4 rows) or "<stem> m00 ... m33"
                                         (16 numbers), row-major camera-to-world, OpenCV
                                         camera axes (x right, y down, z forward), metres
      intrinsics.txt                     either ONE line "fx fy cx cy" for every frame, or
                                         one line per frame "<stem> fx fy cx cy"; pixels,
                                         pixel centres at integer coordinates

Blank lines and lines starting with '#' are ignored in both text files. A single K line
holds for one image size: a sequence whose rgb images differ in size needs per-frame lines and
is skipped (with that reason) otherwise. `--root` is either
one such folder (one sequence named after the folder) or a folder whose sub-folders each are
one (one sequence each, sorted by name). A frame without a pose line, intrinsics, or depth
file is skipped and counted. Depth is metric by default; `--non-metric` marks a source whose
depth and translations share an unknown scale. `--depth-png-scale` changes the PNG unit
(default 1000 units per metre = millimetres; any other scale is stored as float metres).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slamformer.core.geometry import make_intrinsics

from .base import (MISSING_FILE, MISSING_POSE, BAD_INTRINSICS, BadScene, Converter, ConvertError, FrameRef,
                   SequenceData, SequenceSpec, natural_key, read_text_lines, subdirs)

RGB_EXTS = (".jpg", ".jpeg", ".png")
DEPTH_EXTS = (".png", ".npy")


def _numeric_lines(path: Path) -> list[list[str]]:
    rows = []
    for line in read_text_lines(path):
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append(line.replace(",", " ").split())
    return rows


def read_poses(path: Path) -> dict[str, np.ndarray]:
    """poses.txt -> {stem: cam2world 4x4}. Errors name the file and line."""
    poses = {}
    for n, parts in enumerate(_numeric_lines(path), 1):
        stem, values = parts[0], parts[1:]
        if len(values) not in (12, 16):
            raise BadScene(f"{path}: line {n}: expected '<stem>' and 12 or 16 numbers, got {len(values)} values")
        try:
            m = np.array([float(v) for v in values])
        except ValueError:
            raise BadScene(f"{path}: line {n}: not numbers: {' '.join(values)}") from None
        T = np.eye(4)
        T[: len(m) // 4] = m.reshape(-1, 4)
        poses[stem] = T
    return poses


def read_intrinsics(path: Path) -> tuple[np.ndarray | None, dict[str, np.ndarray]]:
    """intrinsics.txt -> (K for all frames or None, {stem: K})."""
    rows = _numeric_lines(path)
    def K_of(vals, n):
        try:
            fx, fy, cx, cy = (float(v) for v in vals)
        except ValueError:
            raise BadScene(f"{path}: line {n}: expected 'fx fy cx cy', got {' '.join(vals)}") from None
        return make_intrinsics(fx, fy, cx, cy)
    if len(rows) == 1 and len(rows[0]) == 4:
        return K_of(rows[0], 1), {}
    per = {}
    for n, parts in enumerate(rows, 1):
        if len(parts) != 5:
            raise BadScene(f"{path}: line {n}: expected '<stem> fx fy cx cy' (or a single 'fx fy cx cy' line)")
        per[parts[0]] = K_of(parts[1:], n)
    return None, per


def _check_one_size(rgbs: list[Path], intrinsics: Path) -> None:
    """BadScene when the images that share intrinsics.txt's single K differ in size.

    K is in pixels of one image size, and the file does not say which: rescaling it to each
    image would guess (right only if the first image is the calibrated size and the others were
    scaled, not cropped), and a wrong K bends every pointmap and pose trained on without a
    sign. So the sequence is refused, with the sizes and the fix (per-frame K lines), rather
    than converted with K wrong for some of its frames. Sizes come from the image headers only
    (Pillow reads no pixels); an unreadable image is left to the frame loader to count."""
    from PIL import Image

    first_of: dict[tuple[int, int], str] = {}
    for rgb in rgbs:
        try:
            with Image.open(rgb) as im:
                first_of.setdefault(im.size, rgb.name)
        except Exception:  # unreadable: skipped and counted when the frame is loaded
            continue
    if len(first_of) > 1:
        sizes = ", ".join(f"{name} is {w}x{h}" for (w, h), name in list(first_of.items())[:3])
        raise BadScene(f"{intrinsics}: one K line for all frames, but the rgb images differ in size ({sizes}); "
                       "K holds for one size: give one line per frame '<stem> fx fy cx cy'")


def _is_sequence(d: Path) -> bool:
    return (d / "rgb").is_dir()


class FolderConverter(Converter):
    name = "folder"
    metric = True

    @classmethod
    def add_arguments(cls, parser) -> None:
        parser.add_argument("--non-metric", action="store_true", help="depth/poses share an unknown scale")
        parser.add_argument("--depth-png-scale", type=float, default=1000.0, help="PNG depth units per metre (default 1000 = mm)")

    def is_metric(self) -> bool:
        return not self.options.get("non_metric", False)

    def list_sequences(self):
        if _is_sequence(self.root):
            dirs = [self.root]
        else:
            dirs = [d for d in subdirs(self.root) if _is_sequence(d)]
        if not dirs:
            raise ConvertError(f"{self.root}: no rgb/ folder here or in any sub-folder (see training/data/convert/folder.py)")

        def problem(d: Path) -> str | None:
            missing = [f for f in ("poses.txt", "intrinsics.txt") if not (d / f).is_file()]
            return f"{d}: missing {', '.join(missing)}" if missing else None

        return self.folder_sequences(dirs, problem)

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        poses = read_poses(d / "poses.txt")
        K_all, K_per = read_intrinsics(d / "intrinsics.txt")
        rgbs = sorted((p for p in (d / "rgb").iterdir() if p.suffix.lower() in RGB_EXTS), key=lambda p: natural_key(p.stem))
        if not rgbs:
            raise BadScene(f"{d / 'rgb'}: no .jpg/.png images")
        if K_all is not None:
            _check_one_size(rgbs, d / "intrinsics.txt")
        scale = float(self.options.get("depth_png_scale", 1000.0))
        frames = []
        for rgb in rgbs:
            stem = rgb.stem
            depth = next((d / "depth" / (stem + e) for e in DEPTH_EXTS if (d / "depth" / (stem + e)).is_file()),
                         d / "depth" / (stem + ".png"))
            ref = FrameRef(stem, rgb, depth, depth_scale=scale, K=K_all if K_all is not None else K_per.get(stem),
                           cam2world=poses.get(stem), camera_file=d / "poses.txt")
            if not depth.is_file():
                ref.bad = (MISSING_FILE, str(d / "depth" / (stem + ".png|.npy")))
            elif ref.cam2world is None:
                ref.bad = (MISSING_POSE, f"{d / 'poses.txt'} (no line for '{stem}')")
            elif ref.K is None:
                ref.bad = (BAD_INTRINSICS, f"{d / 'intrinsics.txt'} (no line for '{stem}')")
            frames.append(ref)
        return SequenceData(frames)
