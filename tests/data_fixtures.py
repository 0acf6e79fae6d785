"""Small shard datasets for the training-data tests, written with datagen.shards.

Depth is either an analytic world plane (every valid pixel's world point lies on it exactly) or
"unique": a value that identifies its source pixel, so a test can tell which pixel a resampled
depth came from. Depth is stored as float32 .npy, so it round-trips exactly.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.shards import Frame, shard_name, write_manifest, write_shard
from slamformer.core.geometry import make_pose, quat_wxyz_to_matrix

# World plane n . X = d (normalised n); cameras sit near the origin looking at it.
PLANE_N = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
PLANE_D = 4.0


def make_K(W: int, H: int) -> np.ndarray:
    # Off-centre principal point: the crop around it must not be the image centre.
    return np.array([[0.9 * W, 0.0, 0.46 * W], [0.0, 0.9 * W, 0.53 * H], [0.0, 0.0, 1.0]])


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q = np.array([1.0, *rng.normal(scale=0.08, size=3)])
    return make_pose(quat_wxyz_to_matrix(q), rng.normal(scale=0.3, size=3))


def plane_depth(K: np.ndarray, cam2world: np.ndarray, H: int, W: int) -> np.ndarray:
    """z-depth of the plane n.X = d seen by the camera (0 where it is behind)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    R, t = cam2world[:3, :3], cam2world[:3, 3]
    denom = rays @ (R.T @ PLANE_N)
    z = (PLANE_D - PLANE_N @ t) / denom
    z[(denom <= 1e-6) | (z <= 0)] = 0.0
    return z.astype(np.float32)


def unique_depth(H: int, W: int) -> np.ndarray:
    """Depth 1 + 0.5 * (row-major pixel index) / (H*W): tells which pixel a value came from."""
    return (1.0 + 0.5 * np.arange(H * W, dtype=np.float64).reshape(H, W) / (H * W)).astype(np.float32)


def unique_depth_pixel(depth: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    idx = np.rint((depth.astype(np.float64) - 1.0) / 0.5 * H * W).astype(int)
    return idx % W, idx // W  # (u, v)


def make_frames(n: int, rng: np.random.Generator, H: int = 48, W: int = 64, depth: str = "plane") -> list[Frame]:
    K = make_K(W, H)
    frames = []
    for i in range(n):
        T = random_pose(rng)
        d = plane_depth(K, T, H, W) if depth == "plane" else unique_depth(H, W)
        d[0, :2] = 0.0  # a few invalid pixels
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        frames.append(Frame(rgb, d, K, T, timestamp=0.1 * i))
    return frames


def make_dataset(root: Path, sequences: dict[str, int], seqs_per_shard: int = 2, seed: int = 0,
                 metric: bool | None = None, H: int = 48, W: int = 64) -> Path:
    """A dataset folder: `sequences` {id: num_frames}, `seqs_per_shard` sequences per shard."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    ids = list(sequences)
    entries = []
    for s in range(0, len(ids), seqs_per_shard):
        name = shard_name("train", s // seqs_per_shard)
        chunk = [(sid, make_frames(sequences[sid], rng, H, W)) for sid in ids[s:s + seqs_per_shard]]
        write_shard(root / "shards" / name, chunk, rgb_format="jpg", depth_format="npy")
        entries += [{"id": sid, "shard": name, "num_frames": len(fr)} for sid, fr in chunk]
    manifest = {"seed": seed, "sequences": entries, "source": {"backend": "test"}}
    if metric is not None:
        manifest["source"]["metric"] = metric
    write_manifest(root, manifest)
    return root
