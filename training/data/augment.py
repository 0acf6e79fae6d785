"""Per-sample augmentation: resolution buckets, crop/resize with exact intrinsics, colour jitter,
and the local/world points of the augmented depth.

The geometric recipe (reference/DATASETS.md): crop the largest window centred on the principal
point, rescale it so it just covers the target (W, H) plus a random zoom of 0..zoom_px pixels,
then centre-crop to (W, H). Intrinsics follow every step exactly (`crop_intrinsics`,
`scale_intrinsics`: pixel centres at integer coordinates); RGB is resampled with area averaging
when shrinking (anti-aliased) and bilinear when enlarging, depth with centre-aligned nearest
neighbour (`INTER_NEAREST_EXACT`: never blends a foreground and a background depth into a
point floating in between). One colour jitter is drawn per sample and applied to all its views.
Numpy + OpenCV only (runs inside DataLoader workers); no torch, no model imports.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slamformer.core.geometry import crop_intrinsics, scale_intrinsics, transform_points, unproject_depth

from .config import JitterConfig


def choose_resolution(resolutions, weights, rng: np.random.Generator) -> tuple[int, int]:
    """One (W, H) from the bucket list with the given (unnormalised) weights."""
    if len(resolutions) == 0 or len(resolutions) != len(weights):
        raise ValueError(f"buckets: {len(resolutions)} resolutions but {len(weights)} weights")
    w = np.asarray(weights, dtype=np.float64)
    if (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"buckets: weights must be >= 0 with a positive sum, got {list(weights)}")
    i = int(rng.choice(len(w), p=w / w.sum()))
    W, H = (int(v) for v in resolutions[i])
    return W, H


def principal_point_crop(width: int, height: int, K: np.ndarray) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1), exclusive ends: the largest window whose centre is the principal point
    (to the nearest pixel). Pixel edges sit at -0.5 and width-0.5."""
    cx, cy = float(K[0, 2]), float(K[1, 2])
    hx = min(cx + 0.5, width - 0.5 - cx)
    hy = min(cy + 0.5, height - 0.5 - cy)
    if hx < 1 or hy < 1:
        raise ValueError(f"principal point ({cx:.1f}, {cy:.1f}) lies outside the {width}x{height} image")
    x0, x1 = max(0, int(round(cx + 0.5 - hx))), min(width, int(round(cx + 0.5 + hx)))
    y0, y1 = max(0, int(round(cy + 0.5 - hy))), min(height, int(round(cy + 0.5 + hy)))
    return x0, y0, x1, y1


def crop_resize(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, size: tuple[int, int], zoom_px: int = 0):
    """Crop around the principal point, rescale to cover `size` = (W, H) plus `zoom_px`, centre-crop.

    Returns (rgb (H, W, 3) uint8, depth (H, W) float32, K (3, 3) float64), the intrinsics exact
    for the returned pixels."""
    W, H = int(size[0]), int(size[1])
    h0, w0 = depth_m.shape
    x0, y0, x1, y1 = principal_point_crop(w0, h0, K)
    rgb, depth_m = rgb[y0:y1, x0:x1], depth_m[y0:y1, x0:x1]
    K = crop_intrinsics(K, x0, y0)
    w, h = x1 - x0, y1 - y0
    s = max((W + zoom_px) / w, (H + zoom_px) / h)
    nw, nh = max(W, int(round(w * s))), max(H, int(round(h * s)))
    if (nw, nh) != (w, h):
        interp = cv2.INTER_AREA if nw < w and nh < h else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (nw, nh), interpolation=interp)
        depth_m = cv2.resize(depth_m, (nw, nh), interpolation=cv2.INTER_NEAREST_EXACT)
        K = scale_intrinsics(K, nw / w, nh / h)  # the exact per-axis factors after rounding
    cx0, cy0 = (nw - W) // 2, (nh - H) // 2
    rgb = rgb[cy0:cy0 + H, cx0:cx0 + W]
    depth_m = depth_m[cy0:cy0 + H, cx0:cx0 + W]
    return np.ascontiguousarray(rgb), np.ascontiguousarray(depth_m, dtype=np.float32), crop_intrinsics(K, cx0, cy0)


# ---------------------------------------------------------------- colour jitter
@dataclass(frozen=True)
class JitterParams:
    brightness: float
    contrast: float
    saturation: float
    hue: float  # fraction of the hue circle
    order: tuple[int, ...]  # order of the four operations, as torchvision draws it


def draw_jitter(cfg: JitterConfig, rng: np.random.Generator) -> JitterParams | None:
    """One jitter for a whole sample, or None (not applied this time)."""
    if cfg.prob <= 0 or rng.random() >= cfg.prob:
        return None

    def factor(x: float) -> float:
        return float(rng.uniform(max(0.0, 1 - x), 1 + x)) if x > 0 else 1.0

    return JitterParams(
        brightness=factor(cfg.brightness),
        contrast=factor(cfg.contrast),
        saturation=factor(cfg.saturation),
        hue=float(rng.uniform(-cfg.hue, cfg.hue)) if cfg.hue > 0 else 0.0,
        order=tuple(int(i) for i in rng.permutation(4)),
    )


def apply_jitter(image: np.ndarray, p: JitterParams | None) -> np.ndarray:
    """Jitter a float32 RGB image (H, W, 3) in [0, 1]; clipped to [0, 1] after each operation."""
    if p is None:
        return image
    img = image
    for op in p.order:
        if op == 0 and p.brightness != 1.0:
            img = img * np.float32(p.brightness)
        elif op == 1 and p.contrast != 1.0:
            mean = np.float32(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).mean())
            img = (img - mean) * np.float32(p.contrast) + mean
        elif op == 2 and p.saturation != 1.0:
            gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None]
            img = (img - gray) * np.float32(p.saturation) + gray
        elif op == 3 and p.hue != 0.0:
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float input: H in degrees [0, 360)
            hsv[..., 0] = np.mod(hsv[..., 0] + np.float32(360.0 * p.hue), np.float32(360.0))
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        else:
            continue
        np.clip(img, 0.0, 1.0, out=img)
    return img


# ---------------------------------------------------------------- whole sample
def points_from_depth(depth_m: np.ndarray, K: np.ndarray, cam2world: np.ndarray):
    """(local_points, world_points), each (H, W, 3) float32; zeros where depth is invalid."""
    local = unproject_depth(depth_m, K)
    world = transform_points(cam2world, local)
    invalid = depth_m <= 0
    local[invalid] = 0.0
    world[invalid] = 0.0
    return local.astype(np.float32), world.astype(np.float32)


def augment_views(frames, size: tuple[int, int], zoom_px: int, jitter: JitterConfig, rng: np.random.Generator) -> dict:
    """Views of one sample -> numpy arrays at resolution `size` = (W, H).

    `frames` are `datagen.shards.DecodedFrame`s. Each view gets its own zoom; the colour
    jitter is shared. Returns images (N, 3, H, W) float32 in [0, 1], depth (N, H, W) float32,
    valid (N, H, W) bool, K (N, 3, 3), cam2world (N, 4, 4), local_points / world_points
    (N, H, W, 3), all float32."""
    jit = draw_jitter(jitter, rng)
    out = {k: [] for k in ("images", "depth", "valid", "K", "cam2world", "local_points", "world_points")}
    for f in frames:
        zoom = int(rng.integers(0, zoom_px + 1)) if zoom_px > 0 else 0
        rgb, depth, K = crop_resize(f.rgb, f.depth_m, f.K, size, zoom)
        img = apply_jitter(rgb.astype(np.float32) * np.float32(1.0 / 255.0), jit)
        local, world = points_from_depth(depth, K, f.cam2world)
        out["images"].append(img.transpose(2, 0, 1))
        out["depth"].append(depth)
        out["valid"].append(depth > 0)
        out["K"].append(K.astype(np.float32))
        out["cam2world"].append(np.asarray(f.cam2world, dtype=np.float32))
        out["local_points"].append(local)
        out["world_points"].append(world)
    return {k: np.stack(v) for k, v in out.items()}
