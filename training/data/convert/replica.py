"""Replica as released by NICE-SLAM (a trajectory and reconstruction benchmark).

    ROOT/<scene>/results/frameNNNNNN.jpg    8-bit RGB, 1200x680
    ROOT/<scene>/results/depthNNNNNN.png    uint16 depth, 6553.5 units per metre, 0 = invalid
    ROOT/<scene>/traj.txt                   one camera-to-world 4x4 per line, 16 numbers,
                                            row-major; line i is frame i
    ROOT/cam_params.json, ROOT/<scene>_mesh.ply   (not read)

`--root` is the Replica folder (scene folders holding `results/`) or one scene folder. One
sequence per scene, id `replica-<scene>` (`room0`..`room2`, `office0`..`office4` in the
release). Frames are every frame number that has a colour or a depth file, in numeric order;
frame N's pose is line N of traj.txt (counting from 0, blank lines at the end ignored). A frame
missing its colour or depth file is skipped and counted (`missing_file`), one beyond the end of
traj.txt `missing_pose`, a NaN / inf line `nonfinite_pose`; a line that is not 16 numbers skips
the whole sequence (the line-to-frame numbering can no longer be trusted). The timestamp of a
frame is its frame number (`frame000123` -> 123.0), as the published runner derives it.

Poses are used as published: camera-to-world in metres with OpenCV camera axes (x right, y
down, z forward), our shard convention, so no axis change is applied. NICE-SLAM's own loader
flips the y and z columns to reach its OpenGL-style rays, and SLAM3R's loader uses the matrix
unchanged with OpenCV unprojection. tests/test_convert_benchmarks.py checks the reading
(row-major, not inverted, not transposed); the axes are the dataset's, taken from those loaders.

Intrinsics: `--intrinsics "fx fy cx cy"`, default 600 600 599.5 339.5 at 1200x680 (NICE-SLAM's
configs/Replica/replica.yaml; scaled if the images were resized to the same aspect ratio).
Depth is rendered z-depth, registered to the colour image; `--depth-scale` (default 6553.5) is
its PNG unit, and it is stored as float32 metres (`depth.npy`: 1/6553.5 m steps do not fit
millimetre PNGs).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .base import (MISSING_POSE, BadScene, Converter, ConvertError, FrameRef, SequenceData, SequenceSpec,
                   intrinsics_option, read_text_lines, subdirs)

REPLICA_INTRINSICS = (600.0, 600.0, 599.5, 339.5)
REPLICA_FRAME_SIZE = (1200, 680)
REPLICA_DEPTH_SCALE = 6553.5
_FRAME_FILE = re.compile(r"^(frame|depth)(\d+)\.(jpg|png)$")


def read_trajectory(path: Path) -> list[np.ndarray]:
    """traj.txt -> cam2world 4x4 per line (row-major). BadScene naming the line when a line is
    not 16 numbers (NaN / inf are numbers here: the frame loader counts them)."""
    lines = read_text_lines(path)
    while lines and not lines[-1].strip():
        lines.pop()
    poses = []
    for n, line in enumerate(lines, 1):
        values = line.replace(",", " ").split()
        if len(values) != 16:
            raise BadScene(f"{path}: line {n}: expected 16 numbers (a row-major 4x4), got {len(values)}")
        try:
            poses.append(np.array([float(v) for v in values], dtype=np.float64).reshape(4, 4))
        except ValueError:
            raise BadScene(f"{path}: line {n}: not numbers: {line.strip()[:80]}") from None
    return poses


def _is_scene(d: Path) -> bool:
    return (d / "results").is_dir()


class ReplicaConverter(Converter):
    name = "replica"
    metric = True

    @classmethod
    def add_arguments(cls, parser) -> None:
        parser.add_argument("--intrinsics", default=None,
                            help='"fx fy cx cy" of the images as stored (default 600 600 599.5 339.5 at 1200x680)')
        parser.add_argument("--depth-scale", type=float, default=REPLICA_DEPTH_SCALE,
                            help="depth PNG units per metre (default 6553.5)")

    def _K(self) -> np.ndarray:
        return intrinsics_option(self.options.get("intrinsics"), REPLICA_INTRINSICS)

    def list_sequences(self):
        self._K()  # a bad --intrinsics stops the run before anything is written
        dirs = [self.root] if _is_scene(self.root) else [d for d in subdirs(self.root) if _is_scene(d)]
        if not dirs:
            raise ConvertError(f"{self.root}: no results/ folder here or in any sub-folder (not NICE-SLAM's Replica)")
        return self.folder_sequences(dirs, lambda d: None if (d / "traj.txt").is_file() else f"{d / 'traj.txt'}: missing")

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        K = self._K()
        # the default is for 1200x680 and is scaled to resized images; --intrinsics is for the images as stored
        K_size = None if self.options.get("intrinsics") else REPLICA_FRAME_SIZE
        scale = float(self.options.get("depth_scale", REPLICA_DEPTH_SCALE))
        poses = read_trajectory(d / "traj.txt")
        files: dict[int, dict[str, Path]] = {}
        for p in (d / "results").iterdir():
            m = _FRAME_FILE.match(p.name)
            if m and (m.group(1), m.group(3)) in (("frame", "jpg"), ("depth", "png")):
                files.setdefault(int(m.group(2)), {})[m.group(1)] = p
        if not files:
            raise BadScene(f"{d / 'results'}: no frameNNNNNN.jpg or depthNNNNNN.png files")
        frames = []
        for n in sorted(files):
            rgb = files[n].get("frame", d / "results" / f"frame{n:06d}.jpg")
            depth = files[n].get("depth", d / "results" / f"depth{n:06d}.png")
            ref = FrameRef(rgb.stem if "frame" in files[n] else f"frame{n:06d}", rgb, depth, depth_scale=scale, K=K,
                           K_size=K_size, timestamp=float(n), camera_file=d / "traj.txt")
            if n < len(poses):
                ref.cam2world = poses[n]
            else:
                ref.bad = (MISSING_POSE, f"{d / 'traj.txt'} (no line {n + 1}: it has {len(poses)})")
            frames.append(ref)
        return SequenceData(frames)
