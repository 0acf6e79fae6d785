"""The shard format: the contract between datagen (and the real-dataset converters) and the
training reader. Torch-free.

A dataset folder holds `manifest.json` and `shards/<split>-NNNNNN.tar` (WebDataset tar files).
One WebDataset sample = one frame, key `<sequence_id>/<frame:06d>`, members
`rgb.jpg` | `rgb.png` (uint8 RGB), `depth.png` (uint16 millimetres) | `depth.npy` (float32
metres), and `json` (per frame: `K`, `cam2world`, `width`, `height`, `timestamp`,
`is_keyframe`, plus anything in `Frame.meta`, e.g. the unperturbed pose and the perturbation of
synthetic keyframes). Depth 0 = invalid. A sequence is never split across shards and its frames
are stored in order.

Everything that encodes or decodes a member lives here, so the writer and every reader agree;
`wds_decoders` gives plain webdataset the same decoding (`.decode(*wds_decoders)`: rgb uint8,
depth float32 metres, K and cam2world arrays), where its own `.decode("rgb8")` would read the
uint16 depth.png as 8-bit RGB.
Shards are written to a hidden temporary file and renamed when complete: an interrupted writer
never leaves a visible, truncated shard. What can happen to a shard afterwards (a partial copy,
a flipped byte) is found by `shard_damage` (size and sha256 against what its writer recorded)
and, where nothing was recorded, by `decode_sample(..., strict=True)`.
"""
from __future__ import annotations

import io
import json
import os
import re
import sys
import tarfile
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import cv2
import numpy as np

from slamformer.core.io import atomic_path

from . import manifest as manifest_mod
from .manifest import FORMAT_VERSION, MANIFEST, Manifest, ManifestError, file_digest, shard_damage, to_jsonable  # noqa: F401 (re-exported)

SHARD_DIR = "shards"
MEMBERS = ("rgb.jpg", "rgb.png", "depth.png", "depth.npy", "depth.exr", "json")  # every member a sample may hold
_SEQUENCE_ID = re.compile(r"^[A-Za-z0-9_\-]+$")
DEPTH_PNG_MAX_M = 65.535  # uint16 millimetres


class ShardFormatError(ValueError):
    """A sample, shard or manifest that does not follow the format."""


@dataclass
class Frame:
    """One frame to write. `cam2world` is OpenCV axes, world Y-up; `depth_m` z-depth, 0 = invalid."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32 metres
    K: np.ndarray  # (3, 3)
    cam2world: np.ndarray  # (4, 4)
    timestamp: float = 0.0
    is_keyframe: bool = True
    meta: dict = field(default_factory=dict)


def shard_name(split: str, index: int) -> str:
    return f"{split}-{index:06d}.tar"


def sample_key(sequence_id: str, frame_index: int) -> str:
    if not _SEQUENCE_ID.match(sequence_id):
        raise ShardFormatError(f"sequence id '{sequence_id}' may only hold letters, digits, '_' and '-'")
    return f"{sequence_id}/{frame_index:06d}"


def split_key(key: str) -> tuple[str, int]:
    """`<sequence_id>/<frame:06d>` -> (sequence_id, frame index)."""
    seq, _, frame = key.rpartition("/")
    if not seq or not frame.isdigit():
        raise ShardFormatError(f"sample key '{key}' is not <sequence_id>/<frame:06d>")
    return seq, int(frame)


def split_member(name: str) -> tuple[str, str]:
    """Tar member name -> (sample key, member extension), as webdataset splits it: the
    extension starts at the first dot after the last slash (`seq/000003.rgb.jpg` ->
    (`seq/000003`, `rgb.jpg`))."""
    head, slash, base = name.rpartition("/")
    stem, _, ext = base.partition(".")
    return head + slash + stem, ext


def encode_rgb(rgb: np.ndarray, rgb_format: str = "jpg", jpeg_quality: int = 95) -> tuple[str, bytes]:
    """uint8 (H, W, 3) RGB -> (member extension, bytes)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ShardFormatError(f"rgb must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if rgb_format == "jpg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif rgb_format == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        raise ShardFormatError(f"rgb_format must be 'jpg' or 'png', got '{rgb_format}'")
    if not ok:
        raise ShardFormatError("opencv failed to encode rgb")
    return f"rgb.{rgb_format}", buf.tobytes()


def encode_depth(depth_m: np.ndarray, depth_format: str = "png") -> tuple[str, bytes]:
    """float z-depth in metres (0 / non-finite = invalid) -> (member extension, bytes).
    `png` stores uint16 millimetres (depth beyond 65.535 m becomes invalid, not clipped);
    `npy` stores float32 metres exactly."""
    depth = np.asarray(depth_m, dtype=np.float32)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    if depth_format == "png":
        mm = np.round(depth * 1000.0)
        mm[mm > 65535] = 0
        ok, buf = cv2.imencode(".png", mm.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise ShardFormatError("opencv failed to encode depth")
        return "depth.png", buf.tobytes()
    if depth_format == "npy":
        bio = io.BytesIO()
        np.save(bio, depth, allow_pickle=False)
        return "depth.npy", bio.getvalue()
    raise ShardFormatError(f"depth_format must be 'png' or 'npy', got '{depth_format}'")


def encode_info(K: np.ndarray, cam2world: np.ndarray, width: int, height: int, timestamp: float = 0.0,
                is_keyframe: bool = True, meta: dict | None = None) -> bytes:
    """The per-frame `json` member."""
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(cam2world, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ShardFormatError(f"K must be 3x3 and cam2world 4x4, got {K.shape} and {T.shape}")
    if not (np.isfinite(K).all() and np.isfinite(T).all()):
        raise ShardFormatError("K or cam2world holds non-finite values")
    info = {"K": K.tolist(), "cam2world": T.tolist(), "width": int(width), "height": int(height),
            "timestamp": float(timestamp), "is_keyframe": bool(is_keyframe)}
    for k, v in (meta or {}).items():
        if k in info:
            raise ShardFormatError(f"frame meta key '{k}' collides with a reserved field")
        info[k] = to_jsonable(v)
    return json.dumps(info).encode()


def encode_frame(frame: Frame, rgb_format: str = "jpg", depth_format: str = "png", jpeg_quality: int = 95) -> dict[str, bytes]:
    """Frame -> {member extension: bytes} (without the key)."""
    rgb_ext, rgb_bytes = encode_rgb(frame.rgb, rgb_format, jpeg_quality)
    depth = np.asarray(frame.depth_m)
    if depth.shape != frame.rgb.shape[:2]:
        raise ShardFormatError(f"depth shape {depth.shape} does not match rgb {frame.rgb.shape[:2]}")
    depth_ext, depth_bytes = encode_depth(depth, depth_format)
    info = encode_info(frame.K, frame.cam2world, frame.rgb.shape[1], frame.rgb.shape[0], frame.timestamp,
                       frame.is_keyframe, frame.meta)
    return {rgb_ext: rgb_bytes, depth_ext: depth_bytes, "json": info}


@dataclass
class DecodedFrame:
    sequence_id: str
    frame_index: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, 0 = invalid
    K: np.ndarray  # (3, 3) float64
    cam2world: np.ndarray  # (4, 4) float64
    info: dict  # the whole per-frame json


# The codec libraries write to the process's file descriptor 2; only one decode may point it
# elsewhere at a time.
_STDERR_LOCK = threading.Lock()


def imdecode_with_warnings(data: bytes, flags: int) -> tuple[np.ndarray | None, str]:
    """cv2.imdecode, and what the codec library printed while decoding.

    Why this way: libjpeg treats damaged entropy-coded data (bytes overwritten inside a JPEG)
    as a *warning* ("Corrupt JPEG data: 897 extraneous bytes before marker 0xd9", "premature
    end of data segment", "bad Huffman code"): it prints it to C's stderr and returns an image
    with garbage blocks, and OpenCV, which keeps libjpeg's default message handler, returns
    that image as a success. Pillow's handler drops warnings altogether (its `load()` with
    LOAD_TRUNCATED_IMAGES off catches a truncated file and some broken streams, not bytes
    overwritten with zeros). No binding exposes libjpeg's warning count, so the warning is read
    where libjpeg writes it: descriptor 2, pointed at a temporary file for this call. libpng
    is caught the same way (its CRC and zlib checks are errors already: imdecode gives None).
    Process-wide, hence the lock; any other writer to descriptor 2 during the call is reported
    with the image (a false alarm that names itself, never a corrupt image let through)."""
    with _STDERR_LOCK, tempfile.TemporaryFile() as captured:
        sys.stderr.flush()
        saved = os.dup(2)
        try:  # the redirect inside the try: a Ctrl-C right after it must still restore fd 2
            os.dup2(captured.fileno(), 2)
            image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        message = captured.read().decode("utf-8", "replace").strip()
    return image, message


def _imdecode(data: bytes, flags: int, member: str, strict: bool) -> np.ndarray | None:
    if not strict:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    image, message = imdecode_with_warnings(data, flags)
    if message:
        raise ShardFormatError(f"member {member}: corrupt or truncated image data (decoder: {message.splitlines()[0]})")
    return image


def _decode_rgb(ext: str, data: bytes, strict: bool) -> np.ndarray:
    """An rgb.jpg / rgb.png member -> uint8 (H, W, 3) RGB."""
    bgr = _imdecode(data, cv2.IMREAD_COLOR, ext, strict)
    if bgr is None:
        raise ShardFormatError(f"rgb does not decode{f' (member {ext})' if strict else ''}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _decode_depth(ext: str, data: bytes, strict: bool) -> np.ndarray:
    """A depth.png (uint16 millimetres) / depth.npy / depth.exr (float metres) member -> float32
    (H, W) metres, 0 = invalid (also for a non-finite or negative value from any writer)."""
    if ext == "depth.png":
        mm = _imdecode(data, cv2.IMREAD_UNCHANGED, "depth.png", strict)
        if mm is None or mm.dtype != np.uint16:
            raise ShardFormatError("depth.png is not a uint16 PNG")
        depth = mm.astype(np.float32) / 1000.0
    elif ext == "depth.npy":
        depth = np.load(io.BytesIO(data), allow_pickle=False).astype(np.float32)
    elif ext == "depth.exr":
        depth = _imdecode(data, cv2.IMREAD_ANYDEPTH, "depth.exr", strict)
        if depth is None:
            raise ShardFormatError("depth.exr does not decode (opencv needs OPENCV_IO_ENABLE_OPENEXR=1)")
        depth = depth.astype(np.float32)
    else:
        raise ShardFormatError(f"{ext} is not a depth member (depth.png, depth.npy or depth.exr)")
    depth[~(np.isfinite(depth) & (depth >= 0))] = 0.0
    return depth


def check_camera(info: dict) -> tuple[np.ndarray, np.ndarray]:
    """(K float64 3x3, cam2world float64 4x4) of a decoded json member, checked: a NaN in a
    pose or intrinsics made the whole batch's scale NaN and its targets zero, trained on
    silently, so such a frame does not decode (a bad frame, skipped and counted, or an error)."""
    K = np.asarray(info["K"], dtype=np.float64)
    T = np.asarray(info["cam2world"], dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ShardFormatError(f"K must be 3x3 and cam2world 4x4, got K {K.shape} cam2world {T.shape}")
    if not (np.isfinite(K).all() and np.isfinite(T).all()):
        raise ShardFormatError(f"non-finite {'K' if not np.isfinite(K).all() else 'cam2world'}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or np.abs(T[3] - (0, 0, 0, 1)).max() > 1e-6:
        raise ShardFormatError(f"not a pinhole K with positive focal lengths and a rigid cam2world "
                               f"(K {K.tolist()}, last row of cam2world {T[3].tolist()})")
    # A mirrored, scaled or sheared rotation would be trained on as a pose. The tolerance is the
    # converters' (training.data.convert accepts 1e-3: poses stored as text in float32).
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-3:
        raise ShardFormatError(f"cam2world's rotation is not orthonormal (max |R^T R - I| = {err:.2e})")
    det = float(np.linalg.det(R))
    if det <= 0:
        raise ShardFormatError(f"cam2world's rotation has determinant {det:.4f}, not +1 (a mirror)")
    return K, T


def decode_sample(sample: dict[str, Any], strict: bool = False) -> DecodedFrame:
    """A raw WebDataset sample ({"__key__": ..., "rgb.jpg": bytes, ...}) -> DecodedFrame.

    strict (validation): every member present must be one of MEMBERS and decode completely,
    and a decoder warning (a corrupt JPEG that libjpeg still turns into an image) is an error.
    Errors name the sample key and, where webdataset provides it, the shard (`__url__`)."""
    key = sample.get("__key__", "?")
    where = f"{sample.get('__url__', '?')}: sample '{key}'"
    try:
        seq, idx = split_key(key)
        if strict:
            members = [k for k in sample if not k.startswith("__")]
            unknown = [k for k in members if k not in MEMBERS]
            if unknown:
                raise ShardFormatError(f"unknown member(s) {unknown} (a sample holds only {list(MEMBERS)})")
            # a second rgb or depth member would go unread below (and unchecked)
            doubled = [k for k in members if k.startswith("rgb.")], [k for k in members if k.startswith("depth.")]
            if any(len(d) > 1 for d in doubled):
                raise ShardFormatError(f"members {doubled[0] + doubled[1]}: more than one rgb or depth member")
        rgb_ext = "rgb.jpg" if "rgb.jpg" in sample else "rgb.png"
        if rgb_ext not in sample:
            raise ShardFormatError("no rgb.jpg or rgb.png member")
        rgb = _decode_rgb(rgb_ext, sample[rgb_ext], strict)
        depth_ext = next((e for e in _DEPTH_MEMBERS if e in sample), None)
        if depth_ext is None:
            raise ShardFormatError("no depth.png, depth.npy or depth.exr member")
        depth = _decode_depth(depth_ext, sample[depth_ext], strict)
        if "json" not in sample:
            raise ShardFormatError("no json member")
        info = json.loads(sample["json"])
        K, T = check_camera(info)
        if depth.shape != rgb.shape[:2]:
            raise ShardFormatError(f"inconsistent shapes rgb {rgb.shape} depth {depth.shape}")
    except ShardFormatError as exc:
        raise ShardFormatError(f"{where}: {exc}") from None
    except (KeyError, TypeError, ValueError) as exc:  # TypeError: a json that is not an object
        raise ShardFormatError(f"{where}: malformed: {exc}") from None
    return DecodedFrame(seq, idx, rgb, depth, K, T, info)


_DEPTH_MEMBERS = ("depth.png", "depth.npy", "depth.exr")  # the first one a sample holds is read


def decode_wds_member(key: str, data: bytes) -> Any:
    """A decoder handler for stock webdataset (`wds.WebDataset(url).decode(*wds_decoders)`):
    webdataset calls it with each member's extension (with a leading dot: ".rgb.jpg") and
    bytes. rgb.jpg / rgb.png -> uint8 (H, W, 3) RGB; depth.png / depth.npy / depth.exr ->
    float32 (H, W) metres, 0 = invalid; json -> the per-frame dict with `K` (3, 3) and
    `cam2world` (4, 4) as float64 arrays (checked as decode_sample checks them). None for any
    other member (webdataset's own handlers take it). The same code as decode_sample, so both
    give the same arrays; the one thing left to the caller is that rgb and depth have the same
    size. Why it exists: webdataset's image handlers (`.decode("rgb8")`) read depth.png as an
    8-bit image and clip every depth beyond 0.255 m to 255."""
    name = key.lower().removeprefix(".")
    if name in ("rgb.jpg", "rgb.png"):
        return _decode_rgb(name, data, strict=False)
    if name in _DEPTH_MEMBERS:
        return _decode_depth(name, data, strict=False)
    if name == "json":
        info = json.loads(data)
        if not isinstance(info, dict):
            raise ShardFormatError("json member is not an object")
        info["K"], info["cam2world"] = check_camera(info)
        return info
    return None


wds_decoders = [decode_wds_member]  # `.decode(*wds_decoders)`: see decode_wds_member


def write_shard(path: str | os.PathLike, sequences: Iterable[tuple[str, Iterable[Frame | dict[str, bytes]]]],
                rgb_format: str = "jpg", depth_format: str = "png", jpeg_quality: int = 95) -> list[dict]:
    """Write whole sequences into one tar shard, atomically. A frame is a `Frame` (encoded here)
    or an already-encoded {member extension: bytes} dict (converters passing source JPEGs
    through). Returns per-sequence summaries ({"id", "num_frames"}). Member mtimes are fixed so
    the same frames give identical bytes."""
    summaries = []
    with atomic_path(path) as tmp:
        with tarfile.open(tmp, "w", format=tarfile.USTAR_FORMAT) as tar:
            for sequence_id, frames in sequences:
                n = 0
                for i, frame in enumerate(frames):
                    key = sample_key(sequence_id, i)
                    members = frame if isinstance(frame, dict) else encode_frame(frame, rgb_format, depth_format, jpeg_quality)
                    for ext, data in members.items():
                        ti = tarfile.TarInfo(f"{key}.{ext}")
                        ti.size = len(data)
                        ti.mtime = 0
                        ti.mode = 0o444
                        tar.addfile(ti, io.BytesIO(data))
                    n += 1
                summaries.append({"id": sequence_id, "num_frames": n})
    return summaries


def iter_shard(path: str | os.PathLike) -> Iterator[dict[str, Any]]:
    """Raw samples of one local shard in stored order, as webdataset would group them
    (used by validation tools; training reads through webdataset)."""
    path = Path(path)
    current: dict[str, Any] | None = None
    try:
        with tarfile.open(path, "r") as tar:
            for member in tar:
                if not member.isfile():
                    continue
                key, ext = split_member(member.name)
                if current is None or current["__key__"] != key:
                    if current is not None:
                        yield current
                    current = {"__key__": key, "__url__": str(path)}
                current[ext] = tar.extractfile(member).read()
    except tarfile.TarError as exc:
        raise ShardFormatError(f"{path}: not a readable tar shard: {exc}") from None
    if current is not None:
        yield current


# ---------------------------------------------------------------- integrity
# ---------------------------------------------------------------- manifest
# The schema, writer and reader live in datagen.manifest; these are the dict-shaped entry points.
def write_manifest(dataset_dir: str | os.PathLike, manifest: dict | Manifest) -> Path:
    """Write `manifest.json` atomically through `datagen.manifest.write` (a dict is read as a
    current-version manifest: its totals and write time are filled in)."""
    if not isinstance(manifest, Manifest):
        try:
            manifest = Manifest.from_dict(dict(manifest), "manifest to write")
        except ManifestError as exc:
            raise ShardFormatError(str(exc)) from None
    manifest_mod.write(dataset_dir, manifest)
    return Path(dataset_dir) / MANIFEST


def read_manifest(dataset_dir: str | os.PathLike) -> dict:
    """`manifest.json` read and checked by `datagen.manifest.read` (older versions upgraded),
    as the current version's JSON-shaped dict; errors name the file and the problem."""
    try:
        return manifest_mod.read(dataset_dir).to_dict()
    except ManifestError as exc:
        raise ShardFormatError(str(exc)) from None


def shard_paths(dataset_dir: str | os.PathLike, manifest: dict | None = None) -> list[Path]:
    """Shard files of a dataset in manifest order (each listed once)."""
    dataset_dir = Path(dataset_dir)
    manifest = manifest or read_manifest(dataset_dir)
    return [dataset_dir / SHARD_DIR / n for n in dict.fromkeys(s["shard"] for s in manifest["sequences"])]
