"""The common driver of the real-dataset converters: source layout -> our shard format.

A converter (one module per layout) only says where things are: `list_sequences` names the
sequences of a split with a size estimate, `open_sequence` lists one sequence's frames as
`FrameRef`s (rgb file, depth file, camera) plus any covisibility the source publishes. This
module does the rest, identically for every layout:

- loads and checks each frame; a bad frame (missing file, unreadable or corrupt image or depth
  (a decoder warning counts: libjpeg decodes a damaged JPEG with only a warning), missing or
  non-finite or non-rigid pose, bad intrinsics, empty or all-invalid depth, rgb/depth size mismatch) is
  skipped, counted by reason and logged with the file it concerns, never dropped silently;
  a bad sequence (missing or unreadable metadata, no valid frame) is skipped with a reason;
- RGB JPEG (and 8-bit RGB PNG) bytes are copied through unchanged: no re-encode, lossless
  (so are 16-bit millimetre depth PNGs that need no change);
- depth: a uint16 PNG in millimetres is stored as `depth.png` (exact); every other source
  (float `.npy`/`.exr`, PNG with another scale such as TUM's 5000) as `depth.npy` float32
  metres (exact). Non-finite and negative depth become 0 (invalid);
- groups whole sequences into shards of at most `shard_size_mb` (estimated from the source
  file sizes, so the plan is deterministic and the same on a rerun), writes each shard
  atomically followed by a done-record `convert/<shard>.json` holding the tar's size and
  sha256; a rerun skips every shard whose done-record matches and whose tar still has that
  size and sha256 (`datagen.shards.shard_damage`, as `datagen generate` checks its own), converts
  a missing, truncated or corrupt one again, and rebuilds `manifest.json` from the records;
- refuses (ConvertError, exit 2) to write into a folder holding a generated dataset or a
  manifest.json of another producer, before writing anything;
- frames are renumbered 0..n-1 in stored order; each frame's json keeps `source_name` (the
  source file stem) and `source_index` (its position in the source sequence).

The manifest follows `datagen.manifest` (its schema, writer and reader; it is rebuilt from
`convert/header.json` and the done-records by `datagen.manifest.merge_converted`, which
`python -m datagen merge` also runs). Fields set here:
  `generator` {`name`: "training.data.convert", `dataset`, `version`},
  `source`: {`dataset`, `root`, `split`, `converter_version`, `metric`}, `metric` (the same
  bool at top level: depth and translations in metres), `config` (the resolved options) and
  `config_hash` (of the options that change what the shards hold: not out, workers, shard size),
  `bad_frame_counts` ({reason: n} over the whole run), `skipped` ([{`scene_id`, `sequence_id`,
  `reason`}]), and per sequence: `id`, `scene_id`, `shard`, `num_frames`, `source_frames`,
  `width`, `height` (first frame), `sizes_vary` (true when frames differ in size), `K` (first
  frame), `bad_frames` ({reason: n}), `bad_frame_examples` ([[source_name, reason], ...], at
  most 20), `depth_resized_from` ([[w, h], ...] source depth sizes that were nearest-resized
  to the rgb; only when that happened), and where the source publishes covisibility (indices are STORED frame indices,
  entries touching a skipped frame are dropped):
    `overlap`: [[i, j, score], ...] directed pairs "frame j overlaps reference frame i with
      this score" (ARKitScenes / ScanNet++ `image_collection`, BlendedMVS `new_overlap.h5`);
    `covisible_sets`: [[i0, i1, ...], ...] sets of mutually covisible frames (MegaDepth's
      64-image sets), sets left with fewer than 2 frames are dropped;
    `frame_groups`: {name: [start, stop)} contiguous stored-index ranges of frames from one
      camera (ScanNet++ "DSC" DSLR vs "frame" iPhone) that video-like sampling must not cross.

Must not import torch or the model (`slamformer` beyond `slamformer.core`).
"""
from __future__ import annotations

import concurrent.futures
import hashlib
import json
import logging
import os
import re
import signal
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # must precede the cv2 import
import cv2  # noqa: E402

from datagen import manifest as manifest_mod  # noqa: E402
from datagen.manifest import CONVERT_DIR, CONVERT_HEADER, FORMAT_VERSION, merge_converted, write_if_changed  # noqa: E402
from datagen.manifest import MANIFEST as MANIFEST_NAME  # noqa: E402
from datagen.shards import (SHARD_DIR, encode_depth, encode_info, file_digest, imdecode_with_warnings,  # noqa: E402
                            shard_damage, shard_name, write_shard)
from slamformer.core.geometry import make_intrinsics, make_pose, scale_intrinsics  # noqa: E402
from slamformer.core.io import atomic_write_json  # noqa: E402
from slamformer.core.logs import progress  # noqa: E402

log = logging.getLogger(__name__)

CONVERTER_VERSION = "1"
STATE_DIR = CONVERT_DIR  # the header and the done-records, one per shard
OPTIONS_FILE = "convert_options.json"
MAX_EXAMPLES = 20

# Reasons a frame is skipped (the keys of `bad_frames` / `bad_frame_counts`).
MISSING_FILE = "missing_file"
MISSING_POSE = "missing_pose"
NONFINITE_POSE = "nonfinite_pose"
INVALID_POSE = "invalid_pose"  # finite but not a rigid transform (e.g. an all-zero placeholder)
BAD_INTRINSICS = "bad_intrinsics"
UNREADABLE_IMAGE = "unreadable_image"
UNREADABLE_DEPTH = "unreadable_depth"
UNREADABLE_CAMERA = "unreadable_camera"
EMPTY_DEPTH = "empty_depth"
SHAPE_MISMATCH = "shape_mismatch"
DEPTH_8BIT = "depth_8bit"  # an 8-bit depth PNG: no unit it could be stored in
INTRINSICS_SIZE = "intrinsics_size"  # K is for an image of another aspect ratio (or clearly another size)
# A principal point further than this share of the image size from its centre means K was
# calibrated for another image size (real cameras: a few per cent).
MAX_PRINCIPAL_OFFSET = 0.2


class ConvertError(RuntimeError):
    """A problem that stops the conversion (bad root, bad options); names the file."""


class BadFrame(Exception):
    def __init__(self, reason: str, path: str | os.PathLike | None, detail: str = ""):
        self.reason, self.path, self.detail = reason, str(path) if path else "", detail
        super().__init__(f"{reason}: {self.path} {detail}".strip())


class BadScene(Exception):
    """A sequence that cannot be converted at all (missing / unreadable metadata)."""


@dataclass
class FrameRef:
    """Where one source frame lives. Camera from `K`/`cam2world` or from `cam_npz`.

    `cam2world` is 4x4 OpenCV axes; `K` a 3x3 pixel matrix valid for an image of `K_size`
    (w, h) when given (it is rescaled if the stored rgb has another size), else for the rgb."""

    name: str
    rgb: Path
    depth: Path
    depth_scale: float = 1000.0  # PNG depth units per metre (ignored for npy / exr)
    K: np.ndarray | None = None
    cam2world: np.ndarray | None = None
    cam_npz: Path | None = None
    timestamp: float | None = None
    K_size: tuple[int, int] | None = None
    bad: tuple[str, str] | None = None  # (reason, path) known before loading (e.g. no pose line)
    camera_file: Path | None = None  # where K / cam2world came from, for error messages


@dataclass
class SequenceSpec:
    """One sequence to convert, as listed (cheaply) before any frame is read."""

    sequence_id: str
    scene_id: str
    size_bytes: int
    args: dict = field(default_factory=dict)  # layout-specific, picklable


@dataclass
class SequenceData:
    """A sequence's frames in stored order, and covisibility in positions of `frames`."""

    frames: list[FrameRef]
    overlap: list[tuple[int, int, float]] | None = None
    covisible_sets: list[list[int]] | None = None
    frame_groups: dict[str, list[int]] | None = None  # name -> positions in `frames`
    extra: dict = field(default_factory=dict)  # copied into the manifest entry


# ---------------------------------------------------------------- helpers for converters
_NATURAL = re.compile(r"(\d+)")


def natural_key(name: str) -> list:
    """Sort key: digit runs compare as integers ("frame2" < "frame10"); zero-padded names
    sort as plain strings would."""
    return [int(p) if p.isdigit() else p for p in _NATURAL.split(str(name))]


def sanitize_id(text: str) -> str:
    """A sequence id (letters, digits, '_' and '-') from a source name."""
    out = re.sub(r"[^A-Za-z0-9_\-]+", "-", str(text)).strip("-")
    return out or "x"


def as_text(value) -> str:
    """A name from a metadata array entry (str, numpy str or bytes)."""
    return value.decode() if isinstance(value, bytes) else str(value)


def strip_ext(name) -> str:
    """A frame name without its image or camera file extension (metadata lists name either form)."""
    name = as_text(name)
    for ext in (".jpg", ".jpeg", ".png", ".npz"):
        if name.lower().endswith(ext):
            return name[: -len(ext)]
    return name


def subdirs(path: Path) -> list[Path]:
    """The folders directly inside `path`, in natural name order."""
    return sorted((d for d in Path(path).iterdir() if d.is_dir()), key=lambda d: natural_key(d.name))


def jpg_stems(folder: Path) -> list[str]:
    """Stems of the `.jpg` files in `folder`, in natural order; BadScene when there are none."""
    stems = sorted((p.stem for p in Path(folder).glob("*.jpg")), key=natural_key)
    if not stems:
        raise BadScene(f"{folder}: no .jpg images")
    return stems


def dir_size(path: Path, recursive: bool = True) -> int:
    """Total bytes of the files under `path` (the shard-planning size estimate)."""
    total = 0
    try:
        with os.scandir(path) as it:
            for entry in it:
                if entry.is_file(follow_symlinks=True):
                    total += entry.stat().st_size
                elif recursive and entry.is_dir(follow_symlinks=True):
                    total += dir_size(Path(entry.path))
    except OSError:
        pass
    return total


def read_text_lines(path: Path) -> list[str]:
    """The lines of a metadata text file: UTF-8 with or without a byte-order mark, LF or CRLF
    line ends. Anything else (UTF-16, a binary file) raises BadScene naming the file, which
    skips that sequence rather than the whole conversion."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise BadScene(f"{path}: missing") from None
    except OSError as exc:
        raise BadScene(f"{path}: cannot read: {exc}") from None
    if b"\x00" in data:  # UTF-16/32 text and binary files; no UTF-8 text holds a NUL byte
        raise BadScene(f"{path}: not UTF-8 text (holds NUL bytes: UTF-16 or a binary file?)")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise BadScene(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return text.splitlines()


def load_npz(path: Path, allow_pickle: bool = False) -> dict:
    """All arrays of an `.npz` (metadata files of the published layouts hold pickled dicts,
    hence `allow_pickle` for those trusted files only). Raises BadScene naming the file."""
    try:
        with np.load(path, allow_pickle=allow_pickle) as data:
            return {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise BadScene(f"{path}: missing") from None
    except Exception as exc:  # zip / pickle / value errors: all mean "cannot read this file"
        raise BadScene(f"{path}: unreadable npz: {exc}") from None


def intrinsics_from_array(a: np.ndarray) -> tuple[np.ndarray, tuple[int, int] | None]:
    """K (3, 3) from the forms the layouts use: 3x3; 4x4 (top-left 3x3); `[fx, fy, cx, cy]`;
    ARKitScenes' `[w, h, fx, fy, cx, cy]` (then also returns (w, h))."""
    a = np.asarray(a, dtype=np.float64)
    if a.shape == (3, 3):
        return a, None
    if a.shape == (4, 4):
        return a[:3, :3].copy(), None
    flat = a.reshape(-1)
    if flat.size == 4:
        return make_intrinsics(*flat), None
    if flat.size == 6:
        w, h, fx, fy, cx, cy = flat
        return make_intrinsics(fx, fy, cx, cy), (int(round(w)), int(round(h)))
    raise ValueError(f"intrinsics of shape {a.shape} are none of 3x3, 4x4, [fx fy cx cy], [w h fx fy cx cy]")


def intrinsics_option(text, default: tuple[float, float, float, float]) -> np.ndarray:
    """K from an `--intrinsics "fx fy cx cy"` value (spaces or commas), or from `default`
    when the option is not given. ConvertError (exit 2) when it is not four numbers."""
    if not text:
        return make_intrinsics(*default)
    try:
        fx, fy, cx, cy = (float(v) for v in str(text).replace(",", " ").split())
    except ValueError:
        raise ConvertError(f"--intrinsics '{text}': expected four numbers 'fx fy cx cy'") from None
    return make_intrinsics(fx, fy, cx, cy)


def camera_from_npz(path: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """(K, cam2world, K_size) from a per-frame camera npz: `intrinsics` plus `cam2world`, or
    `pose`, or `R_cam2world` and `t_cam2world` (all camera-to-world, OpenCV axes)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
            if "intrinsics" not in keys:
                raise BadFrame(UNREADABLE_CAMERA, path, f"no 'intrinsics' (has {sorted(keys)})")
            K, K_size = intrinsics_from_array(data["intrinsics"])
            if "cam2world" in keys:
                T = np.asarray(data["cam2world"], dtype=np.float64)
            elif "pose" in keys:
                T = np.asarray(data["pose"], dtype=np.float64)
            elif "R_cam2world" in keys and "t_cam2world" in keys:
                T = make_pose(data["R_cam2world"], np.asarray(data["t_cam2world"]).reshape(3))
            else:
                raise BadFrame(UNREADABLE_CAMERA, path, f"no 'cam2world', 'pose' or 'R_cam2world'+'t_cam2world' (has {sorted(keys)})")
    except BadFrame:
        raise
    except FileNotFoundError:
        raise BadFrame(MISSING_FILE, path) from None
    except Exception as exc:
        raise BadFrame(UNREADABLE_CAMERA, path, str(exc)) from None
    if T.shape == (3, 4):
        T = np.vstack([T, [0, 0, 0, 1.0]])
    if T.shape != (4, 4):
        raise BadFrame(UNREADABLE_CAMERA, path, f"pose of shape {T.shape}")
    return K, T, K_size


# ---------------------------------------------------------------- frame loading
_JPEG_MAGIC = b"\xff\xd8"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_EXR_BACKEND: str | None = None


def _exr_backend() -> str:
    global _EXR_BACKEND
    if _EXR_BACKEND is None:
        info = [line for line in cv2.getBuildInformation().splitlines() if line.strip().startswith("OpenEXR:")]
        cv2_ok = bool(info) and not info[0].split(":", 1)[1].strip().upper().startswith("NO")
        _EXR_BACKEND = "cv2" if cv2_ok else "openexr"
    return _EXR_BACKEND


def read_exr(path: Path) -> np.ndarray:
    """Single-channel float depth from an EXR (OpenCV when built with OpenEXR, else the
    `openexr` package; the pip opencv-python-headless wheels lack EXR)."""
    if _exr_backend() == "cv2":
        depth = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise ValueError("opencv cannot read it")
        return depth[..., 0] if depth.ndim == 3 else depth
    import OpenEXR  # the `openexr` package

    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        for name in ("Z", "Y", "R", "depth", "RGB", "RGBA"):
            if name in channels:
                px = channels[name].pixels
                return px[..., 0] if px.ndim == 3 else px
        if len(channels) == 1:
            return next(iter(channels.values())).pixels
        raise ValueError(f"no depth channel among {sorted(channels)}")


def _rgb_member(path: Path) -> tuple[str, bytes, int, int]:
    """(member extension, bytes, width, height). JPEG and 8-bit 3-channel PNG bytes pass
    through; anything else is decoded and written as PNG (lossless)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise BadFrame(MISSING_FILE, path) from None
    except OSError as exc:
        raise BadFrame(UNREADABLE_IMAGE, path, str(exc)) from None
    buf = np.frombuffer(data, np.uint8)
    # with the decoder's warnings: a JPEG with damaged data still decodes (libjpeg only warns),
    # and its bytes would be copied into the shard for `datagen validate` to refuse later
    bgr, warning = imdecode_with_warnings(data, cv2.IMREAD_COLOR) if data else (None, "")
    if warning:
        raise BadFrame(UNREADABLE_IMAGE, path, f"corrupt or truncated image data (decoder: {warning.splitlines()[0]})")
    if bgr is None:
        raise BadFrame(UNREADABLE_IMAGE, path, "does not decode as an image")
    h, w = bgr.shape[:2]
    if data.startswith(_JPEG_MAGIC):
        return "rgb.jpg", data, w, h
    if data.startswith(_PNG_MAGIC):
        raw = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if raw is not None and raw.dtype == np.uint8 and raw.ndim == 3 and raw.shape[2] == 3:
            return "rgb.png", data, w, h
    ok, enc = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise BadFrame(UNREADABLE_IMAGE, path, "cannot re-encode as PNG")
    return "rgb.png", enc.tobytes(), w, h


def _read_depth(ref: FrameRef) -> tuple[np.ndarray, np.ndarray | None, bytes | None]:
    """(depth in metres float32, raw uint16 millimetres and the file's bytes when the source is
    a 16-bit millimetre PNG else None, None)."""
    path = ref.depth
    if not path.is_file():
        raise BadFrame(MISSING_FILE, path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".png":
            data = path.read_bytes()
            raw, warning = imdecode_with_warnings(data, cv2.IMREAD_UNCHANGED) if data else (None, "")
            if warning:
                raise ValueError(f"corrupt or truncated image data (decoder: {warning.splitlines()[0]})")
            if raw is None:
                raise ValueError("does not decode")
            if raw.dtype == np.uint8:  # 0..255 cannot be millimetres (or any depth unit): a visualisation?
                raise BadFrame(DEPTH_8BIT, path, f"8-bit PNG {raw.shape}; depth must be a 16-bit PNG or .npy/.exr")
            if raw.ndim != 2 or raw.dtype != np.uint16:
                raise ValueError(f"expected a single-channel 16-bit PNG, got {raw.dtype} {raw.shape}")
            is_mm16 = ref.depth_scale == 1000.0
            depth = raw.astype(np.float32) / np.float32(ref.depth_scale)
            return depth, (raw if ref.depth_scale == 1000.0 else None), (data if is_mm16 else None)
        if suffix == ".npy":
            depth = np.load(path, allow_pickle=False)
        elif suffix == ".exr":
            depth = read_exr(path)
        else:
            raise ValueError(f"unknown depth file type '{suffix}'")
        depth = np.asarray(depth, dtype=np.float32)
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2:
            raise ValueError(f"depth of shape {depth.shape}")
        return depth, None, None
    except BadFrame:
        raise
    except Exception as exc:
        raise BadFrame(UNREADABLE_DEPTH, path, str(exc)) from None


@dataclass
class EncodedFrame:
    members: dict[str, bytes]  # {"rgb.jpg": ..., "depth.png": ..., "json": ...}
    K: np.ndarray
    width: int
    height: int
    depth_source_size: tuple[int, int] | None = None  # (w, h) of a source depth resized to the rgb


def encode_members(rgb_ext: str, rgb_bytes: bytes, depth_m: np.ndarray, depth_mm: np.ndarray | None,
                   K: np.ndarray, cam2world: np.ndarray, width: int, height: int, timestamp: float,
                   meta: dict, depth_png: bytes | None = None) -> dict[str, bytes]:
    """Members of one sample with pre-encoded rgb, in the shard schema (`datagen.shards`). The
    depth PNG's source bytes pass through when they already hold exactly `depth_mm`; otherwise
    millimetre depth is written as PNG and other float depth as exact npy."""
    if depth_png is not None:
        depth_ext, depth_bytes = "depth.png", depth_png
    elif depth_mm is not None:
        depth_ext, depth_bytes = encode_depth(depth_mm.astype(np.float32) / 1000.0, "png")
    else:
        depth_ext, depth_bytes = encode_depth(depth_m, "npy")
    return {rgb_ext: rgb_bytes, depth_ext: depth_bytes,
            "json": encode_info(K, cam2world, width, height, timestamp, True, meta)}


# ---------------------------------------------------------------- the converter interface
class Converter:
    """Base class of a layout. Subclasses set `name`, `metric` and implement `list_sequences`
    and `open_sequence`; they may override `filter_depth` and add CLI options."""

    name = ""
    metric = True

    def __init__(self, root: str | os.PathLike, split: str = "train", options: dict | None = None):
        self.root = Path(root)
        self.split = split
        self.options = dict(options or {})
        if not self.root.is_dir():
            raise ConvertError(f"{self.root}: dataset root is not a folder")

    @classmethod
    def add_arguments(cls, parser) -> None:
        """Layout-specific CLI options (their values arrive in `self.options`)."""

    def list_sequences(self) -> tuple[list[SequenceSpec], list[dict]]:
        """(sequences of the split in a deterministic order, skipped [{scene_id, reason}])."""
        raise NotImplementedError

    def open_sequence(self, spec: SequenceSpec) -> SequenceData:
        """Frames of one sequence in stored order; raises BadScene when it cannot be read."""
        raise NotImplementedError

    def folder_sequences(self, dirs: Iterable[Path], problem: Callable[[Path], str | None]
                         ) -> tuple[list[SequenceSpec], list[dict]]:
        """`list_sequences` for layouts with one sequence per folder: id `<name>-<folder>`, scene
        id the folder name, args {"dir"}; a folder for which `problem` gives a reason is skipped."""
        specs, skipped = [], []
        for d in dirs:
            sid = sanitize_id(f"{self.name}-{d.name}")
            reason = problem(d)
            if reason:
                skipped.append({"scene_id": d.name, "sequence_id": sid, "reason": reason})
            else:
                specs.append(SequenceSpec(sid, d.name, dir_size(d), {"dir": str(d)}))
        return specs, skipped

    def filter_depth(self, depth_m: np.ndarray) -> np.ndarray:
        """Layout-specific invalidation (MVS-Synth's far-depth cut); 0 = invalid."""
        return depth_m

    def is_metric(self) -> bool:
        return bool(self.metric)

    # -- one frame
    @staticmethod
    def _intrinsics_for(K: np.ndarray, K_size: tuple[int, int] | None, w: int, h: int, cam_file) -> np.ndarray:
        """K for the stored w x h rgb. K given for another size of the same aspect ratio is
        scaled; another aspect ratio (a crop) is refused; K given without a size must have its
        principal point near the image centre (else it belongs to another image size)."""
        if K_size is not None and tuple(K_size) != (w, h):
            kw, kh = K_size
            if abs(kw / kh - w / h) > 0.01 * (w / h):
                raise BadFrame(INTRINSICS_SIZE, cam_file, f"intrinsics are for {kw}x{kh}, the rgb is {w}x{h} "
                                                          "(another aspect ratio: a crop cannot be undone by scaling)")
            return scale_intrinsics(K, w / kw, h / kh)
        off_x, off_y = abs(K[0, 2] - (w - 1) / 2) / w, abs(K[1, 2] - (h - 1) / 2) / h
        if max(off_x, off_y) > MAX_PRINCIPAL_OFFSET:
            raise BadFrame(INTRINSICS_SIZE, cam_file, f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is far from the "
                                                      f"centre of the {w}x{h} rgb: intrinsics for another image size?")
        return K

    def load_frame(self, ref: FrameRef, source_index: int) -> EncodedFrame:
        if ref.bad is not None:
            raise BadFrame(ref.bad[0], ref.bad[1])
        for p in (ref.rgb, ref.depth, ref.cam_npz):
            if p is not None and not Path(p).is_file():
                raise BadFrame(MISSING_FILE, p)
        K_size = ref.K_size
        if ref.cam_npz is not None:
            K, T, npz_size = camera_from_npz(ref.cam_npz)
            K_size = K_size or npz_size
            cam_file = ref.cam_npz
        else:
            if ref.cam2world is None:
                raise BadFrame(MISSING_POSE, ref.rgb, "no pose for this frame")
            if ref.K is None:
                raise BadFrame(BAD_INTRINSICS, ref.rgb, "no intrinsics for this frame")
            K, T = np.asarray(ref.K, np.float64), np.asarray(ref.cam2world, np.float64)
            cam_file = ref.camera_file or ref.rgb
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise BadFrame(NONFINITE_POSE, cam_file, "cam2world is not a finite 4x4")
        R = T[:3, :3]
        if (np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0
                or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6):
            raise BadFrame(INVALID_POSE, cam_file, "cam2world is not a rigid transform (rotation not orthonormal or bottom row not 0 0 0 1)")
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise BadFrame(BAD_INTRINSICS, cam_file, f"K = {K.tolist()}")
        rgb_ext, rgb_bytes, w, h = _rgb_member(ref.rgb)
        depth, depth_mm, depth_png = _read_depth(ref)
        depth_source_size = None
        if depth.shape != (h, w):
            depth_source_size = (int(depth.shape[1]), int(depth.shape[0]))
            dh, dw = depth.shape
            if abs(dw / dh - w / h) > 0.01 * (w / h):
                raise BadFrame(SHAPE_MISMATCH, ref.depth, f"depth {dw}x{dh} vs rgb {w}x{h}")
            # Same aspect, other resolution (e.g. low-res sensor depth): nearest neighbour keeps
            # every value a measured one instead of blending across depth edges.
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
            if depth_mm is not None:
                depth_mm = cv2.resize(depth_mm, (w, h), interpolation=cv2.INTER_NEAREST)
            depth_png = None
        valid = np.isfinite(depth) & (depth > 0)
        depth = np.where(valid, depth, np.float32(0)).astype(np.float32)
        depth = np.asarray(self.filter_depth(depth), dtype=np.float32)
        valid = depth > 0
        if not valid.any():
            raise BadFrame(EMPTY_DEPTH, ref.depth, "no valid depth pixel")
        if depth_mm is not None:
            n_source = np.count_nonzero(depth_mm)
            depth_mm = np.where(valid, depth_mm, 0).astype(np.uint16)
            if np.count_nonzero(depth_mm) != n_source:
                depth_png = None  # the layout's filter invalidated pixels: encode what is kept
        # Unchanged millimetre PNGs are copied through like the JPEGs (saves the slow encode).
        K = self._intrinsics_for(K, K_size, w, h, cam_file)
        ts = float(ref.timestamp) if ref.timestamp is not None else float(source_index)
        members = encode_members(rgb_ext, rgb_bytes, depth, depth_mm, K, T, w, h, ts,
                                 {"source_name": ref.name, "source_index": int(source_index)}, depth_png)
        return EncodedFrame(members, K, w, h, depth_source_size)


# ---------------------------------------------------------------- planning and running
def plan_shards(specs: list[SequenceSpec], shard_size_mb: float) -> list[list[SequenceSpec]]:
    """Consecutive sequences packed greedily into shards of at most `shard_size_mb` estimated
    source bytes (a larger sequence gets a shard of its own). Deterministic."""
    if not shard_size_mb > 0:
        raise ConvertError(f"--shard-size-mb must be > 0, got {shard_size_mb}")
    limit = float(shard_size_mb) * 1024 * 1024
    shards_: list[list[SequenceSpec]] = []
    current: list[SequenceSpec] = []
    size = 0
    for spec in specs:
        if current and size + spec.size_bytes > limit:
            shards_.append(current)
            current, size = [], 0
        current.append(spec)
        size += spec.size_bytes
    if current:
        shards_.append(current)
    return shards_


def _remap_covisibility(data: SequenceData, kept: dict[int, int], entry: dict) -> None:
    if data.overlap is not None:
        entry["overlap"] = [[kept[i], kept[j], round(float(s), 4)] for i, j, s in data.overlap if i in kept and j in kept]
    if data.covisible_sets is not None:
        sets = [[kept[i] for i in s if i in kept] for s in data.covisible_sets]
        entry["covisible_sets"] = [s for s in sets if len(s) >= 2]
    if data.frame_groups is not None:
        groups = {}
        for name, positions in data.frame_groups.items():
            stored = sorted(kept[p] for p in positions if p in kept)
            if stored:
                groups[name] = [stored[0], stored[-1] + 1]
        entry["frame_groups"] = groups


class _SequenceRun:
    """Iterates the encoded frames of one sequence and records what was kept and skipped."""

    def __init__(self, converter: Converter, spec: SequenceSpec, data: SequenceData, show_progress: bool):
        self.converter, self.spec, self.data, self.show_progress = converter, spec, data, show_progress
        self.kept: dict[int, int] = {}
        self.bad = Counter()
        self.examples: list[list[str]] = []
        self.first: EncodedFrame | None = None
        self.sizes: set[tuple[int, int]] = set()
        self.depth_sizes: set[tuple[int, int]] = set()

    def __iter__(self) -> Iterator[dict[str, bytes]]:
        frames = self.data.frames
        it = progress(frames, desc=self.spec.sequence_id, total=len(frames)) if self.show_progress else frames
        for pos, ref in enumerate(it):
            try:
                enc = self.converter.load_frame(ref, pos)
            except BadFrame as exc:
                self.bad[exc.reason] += 1
                if len(self.examples) < MAX_EXAMPLES:
                    self.examples.append([ref.name, exc.reason])
                    log.warning("%s: skipped frame '%s': %s", self.spec.sequence_id, ref.name, exc)
                continue
            self.kept[pos] = len(self.kept)
            self.first = self.first or enc
            self.sizes.add((enc.width, enc.height))
            if enc.depth_source_size is not None:
                self.depth_sizes.add(enc.depth_source_size)
            yield enc.members
        extra = sum(self.bad.values()) - len(self.examples)
        if extra > 0:
            log.warning("%s: %d more bad frames not listed (%s)", self.spec.sequence_id, extra, dict(self.bad))

    def entry(self, shard: str) -> dict:
        first = self.first
        entry = {"id": self.spec.sequence_id, "scene_id": self.spec.scene_id, "shard": shard,
                 "num_frames": len(self.kept), "source_frames": len(self.data.frames),
                 "width": first.width, "height": first.height, "sizes_vary": len(self.sizes) > 1,
                 "K": first.K.tolist(), "bad_frames": dict(sorted(self.bad.items())),
                 "bad_frame_examples": self.examples}
        if self.depth_sizes:
            entry["depth_resized_from"] = sorted(list(s) for s in self.depth_sizes)
        _remap_covisibility(self.data, self.kept, entry)
        entry.update(self.data.extra)
        return entry


def convert_shard(converter: Converter, out: Path, shard: str, specs: list[SequenceSpec], show_progress: bool = True,
                  options_hash: str = "") -> dict:
    """Write one shard and its done-record; returns the record."""
    runs: list[_SequenceRun] = []
    skipped: list[dict] = []

    def sequences():
        for spec in specs:
            try:
                data = converter.open_sequence(spec)
            except BadScene as exc:
                log.warning("%s: skipped sequence: %s", spec.sequence_id, exc)
                skipped.append({"scene_id": spec.scene_id, "sequence_id": spec.sequence_id, "reason": str(exc)})
                continue
            run = _SequenceRun(converter, spec, data, show_progress)
            runs.append(run)
            yield spec.sequence_id, run

    write_shard(out / SHARD_DIR / shard, sequences())
    shard_bytes, shard_sha256 = file_digest(out / SHARD_DIR / shard)
    entries, bad_total = [], Counter()
    for run in runs:
        bad_total.update(run.bad)
        if not run.kept:
            reason = f"no valid frame ({len(run.data.frames)} in the source, bad: {dict(run.bad)})"
            log.warning("%s: skipped sequence: %s", run.spec.sequence_id, reason)
            skipped.append({"scene_id": run.spec.scene_id, "sequence_id": run.spec.sequence_id, "reason": reason})
            continue
        entries.append(run.entry(shard))
    record = {"shard": shard, "dataset": converter.name, "converter_version": CONVERTER_VERSION,
              "options_hash": options_hash, "planned": [s.sequence_id for s in specs], "sequences": entries, "skipped": skipped,
              "bad_frame_counts": dict(sorted(bad_total.items())), "shard_bytes": shard_bytes, "shard_sha256": shard_sha256}
    atomic_write_json(out / STATE_DIR / (Path(shard).stem + ".json"), record)
    return record


def remove_stale_temporaries(out: Path, split: str) -> None:
    """Delete the hidden temporary files a killed run (kill -9: no cleanup ran) left in the
    shard and record folders. Only this split's names: another split may share the folder."""
    for folder, pattern in ((out / SHARD_DIR, f".{split}-*.tar.*.tmp"), (out / STATE_DIR, f".{split}-*.json.*.tmp"),
                            (out, f".{MANIFEST_NAME}.*.tmp")):
        if folder.is_dir():
            for tmp in folder.glob(pattern):
                log.info("removing %s (left by an interrupted run)", tmp)
                tmp.unlink(missing_ok=True)


def _record_if_done(out: Path, shard: str, converter: Converter, specs: list[SequenceSpec], options_hash: str) -> dict | None:
    """The shard's done-record when it is finished for this plan and options and the tar is
    the one the record describes (size, sha256); None when it must be converted (again)."""
    rec_path = out / STATE_DIR / (Path(shard).stem + ".json")
    if not rec_path.is_file():
        return None
    try:
        record = json.loads(rec_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(record, dict):
        return None
    same = (record.get("planned") == [s.sequence_id for s in specs] and record.get("dataset") == converter.name
            and record.get("converter_version") == CONVERTER_VERSION and record.get("options_hash") == options_hash)
    if not same:
        return None
    if record.get("shard_sha256") is None:  # a record from before digests were kept: nothing to check the tar by
        log.info("%s: done-record without the shard's sha256; converting the shard again", rec_path)
        return None
    problem = shard_damage(out / SHARD_DIR / shard, record.get("shard_bytes"), record["shard_sha256"])
    if problem:
        log.warning("%s: %s; converting it again", out / SHARD_DIR / shard, problem)
        return None
    return record


_NOT_CONTENT = {"workers", "out", "limit_scenes", "shard_size_mb", "quiet", "verbose", "root"}


def _without_location(obj):
    """A JSON object with the options that are not content (out, workers, ...) left out, at the
    top level and in its "config"."""
    obj = manifest_mod.to_jsonable(obj)
    if not isinstance(obj, dict):
        return obj
    obj = {k: v for k, v in obj.items() if k not in _NOT_CONTENT}
    if isinstance(obj.get("config"), dict):
        obj["config"] = {k: v for k, v in obj["config"].items() if k not in _NOT_CONTENT}
    return obj


def _record_unless_same_content(out: Path, name: str, obj: dict) -> None:
    """Write `out/name` unless it already records the same content: where and how fast a run
    went (out, workers, ...) is not what the dataset holds, so a rerun of a finished dataset
    mounted read-only at another path writes nothing. Where a write is needed and the folder
    refuses it: one line (DatasetNotWritable) naming the folder."""
    try:
        recorded = json.loads((out / name).read_text())
    except (OSError, ValueError):
        recorded = None
    if recorded is not None and _without_location(recorded) == _without_location(obj):
        return
    with manifest_mod.writing(out, f"{name} has to record this run"):
        write_if_changed(out / name, obj)


def _options_hash(options: dict) -> str:
    return hashlib.sha256(json.dumps(options, sort_keys=True, default=str).encode()).hexdigest()[:16]


def convert(converter: Converter, out: str | os.PathLike, workers: int = 1, shard_size_mb: float = 512,
            limit_scenes: int | None = None, resolved_options: dict | None = None) -> dict:
    """Convert `converter`'s split into the dataset folder `out`; returns the manifest dict.

    Resumable: shards with a matching done-record and an intact tar are kept as they are."""
    out = Path(out)
    refusal = manifest_mod.other_dataset(out, manifest_mod.CONVERTED)  # a generated or foreign dataset
    if refusal:
        raise ConvertError(refusal)
    out.mkdir(parents=True, exist_ok=True)
    specs, skipped = converter.list_sequences()
    ids = [s.sequence_id for s in specs]
    dupes = sorted(i for i, n in Counter(ids).items() if n > 1)
    if dupes:
        raise ConvertError(f"{converter.root}: sequence ids collide after sanitising: {dupes[:5]}")
    if limit_scenes is not None and limit_scenes >= 0:
        scenes = list(dict.fromkeys(s.scene_id for s in specs))  # first-seen order
        keep = set(scenes[:limit_scenes])
        specs = [s for s in specs if s.scene_id in keep]
    options = dict(resolved_options or {})
    _record_unless_same_content(out, OPTIONS_FILE, options)
    # Options that change what a shard holds; the others (workers, plan size, output) do not.
    content = {k: v for k, v in options.items() if k not in _NOT_CONTENT}
    content["root"] = str(converter.root.resolve())
    content_hash = _options_hash(content)
    split = converter.split
    plan = [(shard_name(split, i), group) for i, group in enumerate(plan_shards(specs, shard_size_mb))]
    remove_stale_temporaries(out, split)
    # The manifest's header, written before any shard: `datagen merge` rebuilds the manifest
    # from it and the done-records (datagen.manifest.merge_converted), as this run does at its end.
    header = {
        "format_version": FORMAT_VERSION,
        "generator": {"name": manifest_mod.CONVERTED, "dataset": converter.name, "version": CONVERTER_VERSION},
        "source": {"dataset": converter.name, "root": str(converter.root.resolve()), "split": split,
                   "converter_version": CONVERTER_VERSION, "metric": converter.is_metric()},
        "metric": converter.is_metric(),
        "config": options,
        "config_hash": content_hash,
        "seed": None,
        "split": split,
        "skipped": skipped,
        "planned_shards": [shard for shard, _ in plan],
        "planned_sequences": len(specs) + len(skipped),
    }
    (out / STATE_DIR).mkdir(parents=True, exist_ok=True)
    _record_unless_same_content(out, f"{STATE_DIR}/{CONVERT_HEADER}", header)
    records: dict[str, dict] = {}
    todo = []
    for shard, group in plan:
        record = _record_if_done(out, shard, converter, group, content_hash)
        if record is not None:
            records[shard] = record
        else:
            todo.append((shard, group))
    if records:
        log.info("resume: %d of %d shards already done", len(records), len(plan))
    log.info("%s: %d sequences in %d shards to write", converter.name, sum(len(g) for _, g in todo), len(todo))
    if workers <= 1 or len(todo) <= 1:
        for shard, group in progress(todo, desc=f"{converter.name} shards", total=len(todo)):
            records[shard] = convert_shard(converter, out, shard, group, True, content_hash)
    else:
        pool = concurrent.futures.ProcessPoolExecutor(max_workers=workers)
        try:
            # Workers are started while SIGINT is ignored and keep ignoring it: a Ctrl-C is
            # handled once, by this process, instead of printing a traceback per worker.
            default_sigint = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                futures = {pool.submit(convert_shard, converter, out, shard, group, False, content_hash): shard
                           for shard, group in todo}
            finally:
                signal.signal(signal.SIGINT, default_sigint)
            for fut in progress(concurrent.futures.as_completed(futures), desc=f"{converter.name} shards", total=len(futures)):
                records[futures[fut]] = fut.result()
        except BaseException:
            # Ctrl-C or a failed shard: stop the other workers now (their shards are written
            # atomically; a rerun removes the temporaries). No public API before Python 3.14.
            for proc in list(pool._processes.values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
    planned = {shard for shard, _ in plan}
    stale = sorted(p.name for p in (out / SHARD_DIR).glob(f"{split}-*.tar") if p.name not in planned) if (out / SHARD_DIR).is_dir() else []
    if stale:
        log.warning("%s: shards not in the current plan are left on disk and not in the manifest: %s", out, stale[:10])
    manifest_obj = merge_converted(out)
    manifest_mod.write(out, manifest_obj)
    manifest = manifest_obj.to_dict()
    sequences, all_skipped, bad_total = manifest["sequences"], manifest["skipped"], manifest["bad_frame_counts"]
    n_bad = sum(bad_total.values())
    log.info("%s: %d sequences, %d frames, %d bad frames skipped %s, %d sequences skipped -> %s",
             converter.name, len(sequences), sum(s["num_frames"] for s in sequences), n_bad,
             dict(bad_total) if n_bad else "", len(all_skipped), out)
    return manifest
