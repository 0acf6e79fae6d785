"""Microsoft 7-Scenes, as downloaded and unzipped (a trajectory and reconstruction benchmark).

    ROOT/<scene>/seq-XX/frame-NNNNNN.color.png   8-bit RGB, 640x480
    ROOT/<scene>/seq-XX/frame-NNNNNN.depth.png   uint16 depth in millimetres, 65535 = invalid, 640x480
    ROOT/<scene>/seq-XX/frame-NNNNNN.pose.txt    4x4 camera-to-world, row-major, one row per line

`--root` is the dataset root (scene folders holding `seq-XX` folders), one scene folder, or one
`seq-XX` folder. One sequence per `seq-XX` folder, id `7scenes-<scene>-seq-XX`, scene id
`<scene>` (so `--limit-scenes` counts scenes); `--sequences "seq-01"` keeps only the named
sequence folders (the peers evaluate `seq-01` of each scene, OFFICIAL_SLAM.md section 7).
Frames are every frame number that has any of the three files, in numeric order; a frame
missing its colour or depth file is skipped and counted (`missing_file`), one missing its pose
file `missing_pose`, one whose pose file is not 16 numbers `unreadable_camera`, a NaN / inf
pose `nonfinite_pose`. The timestamp of a frame is its frame number (`frame-000123` -> 123.0),
as the published runner derives it from the file name.

Poses are used as published: the dataset readme calls them camera-to-world (metres), and the
field's loaders read the four lines as the matrix rows (`np.loadtxt`) and unproject the depth
with them in OpenCV camera axes (x right, y down, z forward), our shard convention: no axis
change is applied. tests/test_convert_benchmarks.py checks the reading (row-major, not inverted,
not transposed); the axes are the dataset's, taken from its readme and those loaders.
Depth 65535 becomes 0 (invalid); depth is stored as millimetre `depth.png`.

Intrinsics: `--intrinsics "fx fy cx cy"`, default 585 585 320 240 for the 640x480 frames (the
readme's values, the defaults KinectFusion used for the depth camera; scaled if the images were
resized to the same aspect ratio). NOT REGISTERED: the readme says the colour and depth cameras
were not calibrated to each other, so depth pixel (u, v) is not exactly colour pixel (u, v)
(the offset shows most at depth edges). The converter, like the peers, uses the raw images as
they are and one K for both.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .base import (MISSING_POSE, UNREADABLE_CAMERA, BadScene, Converter, ConvertError, FrameRef, SequenceData,
                   SequenceSpec, dir_size, intrinsics_option, read_text_lines, sanitize_id, subdirs)

SEVENSCENES_INTRINSICS = (585.0, 585.0, 320.0, 240.0)
SEVENSCENES_FRAME_SIZE = (640, 480)
SEVENSCENES_DEPTH_SCALE = 1000.0  # millimetres
SEVENSCENES_INVALID_MM = 65535
_FRAME_FILE = re.compile(r"^frame-(\d+)\.(color\.png|depth\.png|pose\.txt)$")


def _is_sequence(d: Path) -> bool:
    return any(_FRAME_FILE.match(p.name) for p in d.glob("frame-*"))


def read_pose(path: Path) -> tuple[np.ndarray | None, tuple[str, str] | None]:
    """(cam2world 4x4, None) from a `frame-NNNNNN.pose.txt`, or (None, (reason, what)) when the
    file is missing or not 16 numbers. Row-major: line i holds row i."""
    if not path.is_file():
        return None, (MISSING_POSE, str(path))
    try:
        values = " ".join(read_text_lines(path)).replace(",", " ").split()
        T = np.array([float(v) for v in values], dtype=np.float64)
    except BadScene as exc:
        return None, (UNREADABLE_CAMERA, str(exc))
    except ValueError:
        return None, (UNREADABLE_CAMERA, f"{path} (not numbers)")
    if T.size != 16:
        return None, (UNREADABLE_CAMERA, f"{path} ({T.size} numbers, expected a 4x4 matrix)")
    return T.reshape(4, 4), None


class SevenScenesConverter(Converter):
    name = "sevenscenes"
    metric = True

    @classmethod
    def add_arguments(cls, parser) -> None:
        parser.add_argument("--intrinsics", default=None,
                            help='"fx fy cx cy" of the images as stored (default 585 585 320 240 at 640x480)')
        parser.add_argument("--sequences", default=None,
                            help='sequence folders to keep, e.g. "seq-01" or "seq-01,seq-02" (default: all)')

    def _K(self) -> np.ndarray:
        return intrinsics_option(self.options.get("intrinsics"), SEVENSCENES_INTRINSICS)

    def _sequence_dirs(self) -> list[tuple[str, Path]]:
        """(scene name, seq folder) for the three accepted roots."""
        if _is_sequence(self.root):
            return [(self.root.resolve().parent.name, self.root)]
        inside = [d for d in subdirs(self.root) if _is_sequence(d)]
        if inside:
            return [(self.root.resolve().name, d) for d in inside]
        return [(scene.name, d) for scene in subdirs(self.root) for d in subdirs(scene) if _is_sequence(d)]

    def list_sequences(self):
        self._K()  # a bad --intrinsics stops the run before anything is written
        found = self._sequence_dirs()
        if not found:
            raise ConvertError(f"{self.root}: no frame-NNNNNN.color.png / .depth.png / .pose.txt files here, in its "
                               "sub-folders or theirs (not 7-Scenes, or the seq-XX.zip files are not unzipped)")
        wanted = self.options.get("sequences")
        if wanted:
            names = set(str(wanted).replace(",", " ").split())
            found = [(scene, d) for scene, d in found if d.name in names]
            if not found:
                raise ConvertError(f"{self.root}: no sequence folder named {' or '.join(sorted(names))}")
        specs = [SequenceSpec(sanitize_id(f"7scenes-{scene}-{d.name}"), scene, dir_size(d), {"dir": str(d)})
                 for scene, d in found]
        return specs, []

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        K = self._K()
        # the default is for 640x480 and is scaled to resized images; --intrinsics is for the images as stored
        K_size = None if self.options.get("intrinsics") else SEVENSCENES_FRAME_SIZE
        # every stem that has any of the three files: one missing the others is a counted bad frame
        stems = {m.group(1): int(m.group(1)) for m in map(_FRAME_FILE.match, (p.name for p in d.iterdir())) if m}
        if not stems:
            raise BadScene(f"{d}: no frame-NNNNNN files")
        frames = []
        for digits, n in sorted(stems.items(), key=lambda kv: kv[1]):
            stem = f"frame-{digits}"
            cam2world, bad = read_pose(d / f"{stem}.pose.txt")
            frames.append(FrameRef(stem, d / f"{stem}.color.png", d / f"{stem}.depth.png",
                                   depth_scale=SEVENSCENES_DEPTH_SCALE, K=K, K_size=K_size, cam2world=cam2world,
                                   timestamp=float(n), bad=bad, camera_file=d / f"{stem}.pose.txt"))
        return SequenceData(frames)

    def filter_depth(self, depth_m: np.ndarray) -> np.ndarray:
        # the base reads the PNG as raw / 1000 in float32: 65535 arrives as exactly this value
        invalid = np.float32(SEVENSCENES_INVALID_MM) / np.float32(SEVENSCENES_DEPTH_SCALE)
        return np.where(depth_m >= invalid, np.float32(0), depth_m)
