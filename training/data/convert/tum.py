"""TUM RGB-D layout (generic fine-tuning source and the trajectory benchmark's format).

One sequence is a folder as TUM publishes it::

    rgbd_dataset_freiburg1_desk/
      rgb.txt            "timestamp filename" per colour image (e.g. "1305031452.791720 rgb/1305031452.791720.png")
      depth.txt          "timestamp filename" per depth image (uint16 PNG, 5000 units per metre)
      groundtruth.txt    "timestamp tx ty tz qx qy qz qw": camera-to-world of the colour camera's
                         optical centre (OpenCV axes), quaternion in (x, y, z, w) order
      rgb/  depth/

Lines starting with '#' are comments. `--root` is one such folder or a folder of them.
Every colour image is a frame (its timestamp is kept); its depth image and pose are the ones
with the nearest timestamp within `--max-dt` seconds (default 0.02, as TUM's associate.py);
a colour image with no depth or pose that close is skipped and counted (`missing_file` /
`missing_pose`, e.g. the first frames before the motion-capture trajectory starts).
TUM depth is registered to the colour image already.

Intrinsics: `--intrinsics "fx fy cx cy"`, else the published defaults picked by the folder
name: freiburg1 517.3 516.5 318.6 255.3, freiburg2 520.9 521.0 325.1 249.7, freiburg3
535.4 539.2 320.1 247.6 (a name with none of those needs `--intrinsics`). The lens
distortion of freiburg1/2 is not applied (the images are stored as published).
Depth is stored as float32 metres (TUM's 0.2 mm steps do not fit millimetre PNGs). Metric.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slamformer.core.geometry import make_pose, quat_xyzw_to_matrix

from .base import (MISSING_FILE, MISSING_POSE, BadScene, Converter, ConvertError, FrameRef, SequenceData,
                   SequenceSpec, intrinsics_option, read_text_lines, subdirs)

TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEPTH_SCALE = 5000.0
TUM_FRAME_SIZE = (640, 480)  # the freiburg calibrations are for the Kinect's 640x480 frames


def read_list(path: Path) -> tuple[np.ndarray, list[list[str]]]:
    """A TUM text file -> (timestamps, the remaining fields of each line)."""
    stamps, rest = [], []
    for n, line in enumerate(read_text_lines(path), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise BadScene(f"{path}: line {n}: timestamp '{parts[0]}' is not a number") from None
        rest.append(parts[1:])
    return np.asarray(stamps, dtype=np.float64), rest


def nearest(stamps: np.ndarray, t: float, max_dt: float) -> int | None:
    """Index of the timestamp nearest `t` within `max_dt`, or None. `stamps` sorted."""
    if stamps.size == 0:
        return None
    i = int(np.searchsorted(stamps, t))
    best = min((j for j in (i - 1, i) if 0 <= j < stamps.size), key=lambda j: abs(stamps[j] - t))
    return best if abs(stamps[best] - t) <= max_dt else None


def default_intrinsics(name: str) -> tuple[float, float, float, float] | None:
    for key, vals in TUM_INTRINSICS.items():
        if key in name:
            return vals
    return None


class TUMConverter(Converter):
    name = "tum"
    metric = True

    @classmethod
    def add_arguments(cls, parser) -> None:
        parser.add_argument("--intrinsics", default=None, help='"fx fy cx cy" (default: by freiburg1/2/3 in the name)')
        parser.add_argument("--max-dt", type=float, default=0.02, help="association tolerance in seconds")
        parser.add_argument("--depth-scale", type=float, default=TUM_DEPTH_SCALE, help="depth PNG units per metre")

    def _intrinsics(self, seq_name: str) -> np.ndarray | None:
        default = default_intrinsics(seq_name)
        if default is None and not self.options.get("intrinsics"):
            return None
        return intrinsics_option(self.options.get("intrinsics"), default)

    def list_sequences(self):
        if (self.root / "rgb.txt").is_file():
            dirs = [self.root]
        else:
            dirs = [d for d in subdirs(self.root) if (d / "rgb.txt").is_file()]
        if not dirs:
            raise ConvertError(f"{self.root}: no rgb.txt here or in any sub-folder (not a TUM RGB-D sequence)")
        self._intrinsics("")  # validate --intrinsics early

        def problem(d: Path) -> str | None:
            missing = [f for f in ("depth.txt", "groundtruth.txt") if not (d / f).is_file()]
            if missing:
                return f"{d}: missing {', '.join(missing)}"
            if self._intrinsics(d.name) is None:
                return f"{d}: no freiburg1/2/3 in the name: pass --intrinsics 'fx fy cx cy'"
            return None

        return self.folder_sequences(dirs, problem)

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        d = Path(spec.args["dir"])
        K = self._intrinsics(d.name)
        # the defaults are scaled to resized images; --intrinsics describes the images as stored
        K_size = None if self.options.get("intrinsics") else TUM_FRAME_SIZE
        max_dt = float(self.options.get("max_dt", 0.02))
        scale = float(self.options.get("depth_scale", TUM_DEPTH_SCALE))
        rgb_t, rgb_rest = read_list(d / "rgb.txt")
        depth_t, depth_rest = read_list(d / "depth.txt")
        gt_t, gt_rest = read_list(d / "groundtruth.txt")
        for path, rest, n in ((d / "rgb.txt", rgb_rest, 1), (d / "depth.txt", depth_rest, 1), (d / "groundtruth.txt", gt_rest, 7)):
            bad = [r for r in rest if len(r) != n]
            if bad:
                raise BadScene(f"{path}: expected timestamp and {n} field(s) per line, got {' '.join(bad[0])}")
        order = np.argsort(depth_t, kind="stable")
        depth_t, depth_rest = depth_t[order], [depth_rest[i] for i in order]
        order = np.argsort(gt_t, kind="stable")
        gt_t = gt_t[order]
        try:
            gt = np.array([[float(v) for v in gt_rest[i]] for i in order]).reshape(-1, 7)
        except ValueError:
            raise BadScene(f"{d / 'groundtruth.txt'}: non-numeric pose values") from None
        frames = []
        for i in np.argsort(rgb_t, kind="stable"):
            t, rgb_rel = float(rgb_t[i]), rgb_rest[i][0]
            rgb = d / rgb_rel
            j = nearest(depth_t, t, max_dt)
            k = nearest(gt_t, t, max_dt)
            ref = FrameRef(Path(rgb_rel).stem, rgb, d / depth_rest[j][0] if j is not None else d / "depth",
                           depth_scale=scale, K=K, K_size=K_size, timestamp=t, camera_file=d / "groundtruth.txt")
            if j is None:
                ref.bad = (MISSING_FILE, f"{d / 'depth.txt'} (no depth within {max_dt} s of {t:.6f})")
            elif k is None:
                ref.bad = (MISSING_POSE, f"{d / 'groundtruth.txt'} (no pose within {max_dt} s of {t:.6f})")
            else:
                q = gt[k]
                ref.cam2world = make_pose(quat_xyzw_to_matrix(q[3:7]), q[0:3])
            frames.append(ref)
        return SequenceData(frames)
