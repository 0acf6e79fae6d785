"""Per-sample augmentation: resolution buckets, crop/resize with exact intrinsics, colour jitter,
and the local/world points of the augmented depth.

The geometric recipe (reference/DATASETS.md): crop the largest window centred on the principal
point, rescale it so it just covers the target (W, H) plus a random zoom of 0..zoom_px pixels,
then centre-crop to (W, H). Intrinsics follow every step exactly (`crop_intrinsics`,
`scale_intrinsics`: pixel centres at integer coordinates); RGB is resampled with area averaging
when shrinking by more than 0.8 (anti-aliased) and bilinear otherwise, depth with centre-aligned nearest
neighbour (`INTER_NEAREST_EXACT`: never blends a foreground and a background depth into a
point floating in between). One colour jitter is drawn per sample and applied to all its views.
Numpy + OpenCV only (runs inside DataLoader workers); no torch, no model imports.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slamformer.core.geometry import crop_intrinsics, scale_intrinsics

from .config import JitterConfig


_AREA_BELOW = 0.8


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
        # Area averaging anti-aliases real shrinks; for mild ones (>= 0.8, e.g. 640 -> 518 px)
        # bilinear's aliasing is negligible and it costs a fifth.
        interp = cv2.INTER_AREA if min(nw / w, nh / h) < _AREA_BELOW else cv2.INTER_LINEAR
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


_GRAY = np.array([0.299, 0.587, 0.114])  # OpenCV's (and torchvision's) RGB -> grey weights
_EYE = np.eye(3)


def apply_jitter(image: np.ndarray, p: JitterParams | None) -> np.ndarray:
    """Jitter a float32 RGB image (H, W, 3) in [0, 1]; clipped to [0, 1] after each operation.

    Brightness (x b), contrast (blend with the mean grey) and saturation (blend with each
    pixel's grey) are affine colour maps, each applied in one `cv2.transform` pass; hue shifts
    H in HSV. Does not modify `image`."""
    if p is None:
        return image
    img = image
    for op in p.order:
        if op == 3:
            if p.hue == 0.0:
                continue
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float input: H in degrees [0, 360)
            # No wrap needed: OpenCV's float HSV -> RGB folds any H back into [0, 360).
            hsv[..., 0] += np.float32(360.0 * p.hue)
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        else:
            if op == 0 and p.brightness != 1.0:
                M, offset = p.brightness * _EYE, 0.0
            elif op == 1 and p.contrast != 1.0:
                mean_gray = float(_GRAY @ np.asarray(cv2.mean(img)[:3]))
                M, offset = p.contrast * _EYE, (1.0 - p.contrast) * mean_gray
            elif op == 2 and p.saturation != 1.0:
                M, offset = p.saturation * _EYE + (1.0 - p.saturation) * np.outer(np.ones(3), _GRAY), 0.0
            else:
                continue
            affine = np.concatenate([M, np.full((3, 1), offset)], axis=1).astype(np.float32)
            img = cv2.transform(img, affine)
        np.clip(img, 0.0, 1.0, out=img)
    return img


# ---------------------------------------------------------------- whole sample
def points_from_depth(depth_m: np.ndarray, K: np.ndarray, cam2world: np.ndarray,
                      local: np.ndarray | None = None, world: np.ndarray | None = None):
    """(local_points, world_points), each (H, W, 3) float32; zeros where depth is invalid.
    Written into `local` / `world` when given (contiguous float32 (H, W, 3)).

    The same maths as `slamformer.core.geometry.unproject_depth` / `transform_points` (tested
    against them), done in float32 with per-row / per-column ray factors: this runs for every
    frame in every worker, and the float64 full-grid version costs ~5x more."""
    depth = np.asarray(depth_m, dtype=np.float32)
    H, W = depth.shape
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = ((np.arange(H) - cy) / fy).astype(np.float32)  # (H,)
    x_u = (np.arange(W) - cx) / fx  # (W,): x = (u - cx - skew * y) / fx
    local = np.empty((H, W, 3), np.float32) if local is None else local
    if skew == 0:
        np.multiply(depth, x_u.astype(np.float32)[None, :], out=local[..., 0])
    else:
        x = (x_u[None, :] - (skew / fx) * y[:, None].astype(np.float64)).astype(np.float32)
        np.multiply(depth, x, out=local[..., 0])
    np.multiply(depth, y[:, None], out=local[..., 1])
    local[..., 2] = depth
    T = np.asarray(cam2world, dtype=np.float64)
    # An affine 3x4 transform per pixel in one OpenCV pass (float32 in, float32 out).
    if world is None:
        world = cv2.transform(local, T[:3, :4].astype(np.float32))
    else:
        cv2.transform(local, T[:3, :4].astype(np.float32), dst=world)
    invalid = depth <= 0
    if invalid.any():
        local[invalid] = 0.0
        world[invalid] = 0.0
    return local, world


VIEW_ARRAYS = {  # name -> (shape after (N,) given H, W; dtype)
    "images": (lambda H, W: (3, H, W), np.float32),
    "depth": (lambda H, W: (H, W), np.float32),
    "valid": (lambda H, W: (H, W), np.bool_),
    "K": (lambda H, W: (3, 3), np.float32),
    "cam2world": (lambda H, W: (4, 4), np.float32),
    "local_points": (lambda H, W: (H, W, 3), np.float32),
    "world_points": (lambda H, W: (H, W, 3), np.float32),
}


def allocate_views(lead: tuple[int, ...], size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Uninitialised arrays for `lead` = (N,) or (B, N) views at `size` = (W, H)."""
    W, H = size
    return {k: np.empty(tuple(lead) + shape(H, W), dtype) for k, (shape, dtype) in VIEW_ARRAYS.items()}


def augment_views(frames, size: tuple[int, int], zoom_px: int, jitter: JitterConfig, rng: np.random.Generator,
                  out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Views of one sample -> numpy arrays at resolution `size` = (W, H).

    `frames` are `datagen.shards.DecodedFrame`s. Each view gets its own zoom; the colour
    jitter is shared. Returns (or fills `out`, from `allocate_views`, so a batch is written in
    place without another copy) images (N, 3, H, W) float32 in [0, 1], depth (N, H, W) float32,
    valid (N, H, W) bool, K (N, 3, 3), cam2world (N, 4, 4), local_points / world_points
    (N, H, W, 3), all float32."""
    out = allocate_views((len(frames),), size) if out is None else out
    jit = draw_jitter(jitter, rng)
    for i, f in enumerate(frames):
        zoom = int(rng.integers(0, zoom_px + 1)) if zoom_px > 0 else 0
        rgb, depth, K = crop_resize(f.rgb, f.depth_m, f.K, size, zoom)
        img = apply_jitter(rgb.astype(np.float32) * np.float32(1.0 / 255.0), jit)
        out["images"][i] = img.transpose(2, 0, 1)
        out["depth"][i] = depth
        np.greater(depth, 0, out=out["valid"][i])
        out["K"][i] = K
        out["cam2world"][i] = f.cam2world
        points_from_depth(depth, K, f.cam2world, out["local_points"][i], out["world_points"][i])
    return out
