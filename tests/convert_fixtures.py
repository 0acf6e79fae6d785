"""Tiny fixture trees of every real-dataset layout (for tests/test_convert_*.py), built from
random images and known depths, poses and intrinsics, plus the readback checks.

Each builder writes a layout under `root` and returns `Expect`: what the converter must store
(per sequence id: frames in stored order with exact rgb bytes or pixels, depth in metres, K,
cam2world) and the bad frames it must count.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import webdataset as wds

from datagen.shards import decode_sample, read_manifest, shard_paths

H, W = 12, 16


@dataclass
class Expect:
    sequences: dict = field(default_factory=dict)  # id -> list of frame dicts
    bad: dict = field(default_factory=dict)  # id -> {reason: n}
    metric: bool = True
    extra: dict = field(default_factory=dict)  # id -> {manifest field: value}
    skipped: list = field(default_factory=list)  # sequence ids skipped whole


def random_pose(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3) * 2
    return T


def random_K(rng) -> np.ndarray:
    return np.array([[rng.uniform(10, 30), 0, rng.uniform(6, 9)], [0, rng.uniform(10, 30), rng.uniform(4, 7)], [0, 0, 1.0]])


def random_rgb(rng) -> np.ndarray:
    return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


def random_depth(rng, lo=0.3, hi=9.0) -> np.ndarray:
    d = rng.uniform(lo, hi, (H, W)).astype(np.float32)
    d[0, :3] = 0.0  # some invalid pixels
    return d


def write_jpg(path: Path, rgb: np.ndarray) -> dict:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    path.write_bytes(buf.tobytes())
    return {"rgb_bytes": buf.tobytes(), "rgb_ext": "rgb.jpg"}


def write_png_rgb(path: Path, rgb: np.ndarray) -> dict:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return {"rgb": rgb, "rgb_ext": "rgb.png"}


def write_depth_mm(path: Path, depth_m: np.ndarray, scale: float = 1000.0) -> np.ndarray:
    """uint16 PNG; returns the metres a reader must recover."""
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = np.round(depth_m * scale).astype(np.uint16)
    cv2.imwrite(str(path), raw)
    return raw.astype(np.float32) / np.float32(scale)


def write_npy(path: Path, depth_m: np.ndarray) -> np.ndarray:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, depth_m.astype(np.float32))
    return depth_m.astype(np.float32)


def write_exr(path: Path, depth_m: np.ndarray) -> np.ndarray:
    import OpenEXR

    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"Y": depth_m.astype(np.float32)}) as f:
        f.write(str(path))
    return depth_m.astype(np.float32)


def frame(name, rgb_info, depth, K, T, **kw) -> dict:
    return {"name": name, **rgb_info, "depth": depth, "K": np.asarray(K, float), "cam2world": np.asarray(T, float), **kw}


# ---------------------------------------------------------------- readback
def read_back(out: Path) -> tuple[dict, dict]:
    """(manifest, {sequence id: [(raw sample, DecodedFrame), ...] in stored order}) via plain webdataset."""
    manifest = read_manifest(out)
    urls = [str(p) for p in shard_paths(out, manifest)]
    seqs: dict = {}
    for sample in wds.WebDataset(urls, shardshuffle=False, empty_check=False):
        f = decode_sample(sample)
        seqs.setdefault(f.sequence_id, []).append((sample, f))
    return manifest, seqs


def check_round_trip(out: Path, expect: Expect) -> dict:
    manifest, seqs = read_back(out)
    assert manifest["metric"] is expect.metric and manifest["source"]["metric"] is expect.metric
    entries = {s["id"]: s for s in manifest["sequences"]}
    assert sorted(entries) == sorted(expect.sequences), (sorted(entries), sorted(expect.sequences))
    assert sorted(seqs) == sorted(expect.sequences)
    total_bad: dict = {}
    for sid, frames in expect.sequences.items():
        got = seqs[sid]
        entry = entries[sid]
        assert [f.frame_index for _, f in got] == list(range(len(frames)))
        assert entry["num_frames"] == len(frames) == len(got)
        for want, (sample, f) in zip(frames, got):
            assert f.info["source_name"] == want["name"]
            assert want["rgb_ext"] in sample
            if "rgb_bytes" in want:
                assert sample[want["rgb_ext"]] == want["rgb_bytes"]  # copied through, not re-encoded
            else:
                assert np.array_equal(f.rgb, want["rgb"])
            assert f.depth_m.dtype == np.float32
            assert np.array_equal(f.depth_m, want["depth"]), np.abs(f.depth_m - want["depth"]).max()
            if "depth_member" in want:
                assert want["depth_member"] in sample
            if "depth_bytes" in want:
                assert sample["depth.png"] == want["depth_bytes"]  # unchanged mm PNG copied through
            np.testing.assert_allclose(f.K, want["K"], rtol=0, atol=1e-9)
            np.testing.assert_allclose(f.cam2world, want["cam2world"], rtol=0, atol=1e-9)
            if "timestamp" in want:
                assert f.info["timestamp"] == want["timestamp"]
            assert (f.info["width"], f.info["height"]) == (W, H)
        np.testing.assert_allclose(np.asarray(entry["K"]), frames[0]["K"], atol=1e-9)
        assert (entry["width"], entry["height"]) == (W, H)
        assert entry["bad_frames"] == expect.bad.get(sid, {}), (sid, entry["bad_frames"])
        for k, v in expect.bad.get(sid, {}).items():
            total_bad[k] = total_bad.get(k, 0) + v
        for key, value in expect.extra.get(sid, {}).items():
            assert entry[key] == value, (sid, key, entry[key], value)
    for sid in expect.skipped:
        assert sid in {s.get("sequence_id") for s in manifest["skipped"]}, manifest["skipped"]
    assert manifest["bad_frame_counts"] == total_bad
    return manifest


def manifest_sequences(out: Path) -> list:
    return json.loads((out / "manifest.json").read_text())["sequences"]
