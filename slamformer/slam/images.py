"""Frame preprocessing as published (`load_image`, mode "crop", utils.py:57-115), fed RGB:
width := target, height := round(H * target / W / patch) * patch, bicubic (PIL); a height
above the target is centre-cropped to the target. Output float (3, h, w) in [0, 1].
Imports numpy, PIL and torch.
"""
from __future__ import annotations

import numpy as np
import torch
from PIL import Image


def processed_size(height: int, width: int, target_width: int, patch: int) -> tuple[tuple[int, int], int]:
    """((h, w) after resize and crop, resized height before the crop)."""
    resized_h = max(patch, int(round(height * target_width / width / patch)) * patch)
    return (min(resized_h, target_width // patch * patch), target_width), resized_h


def preprocess(rgb: np.ndarray, target_width: int, patch: int) -> torch.Tensor:
    """uint8 (H, W, 3) RGB -> float32 (3, h, w) in [0, 1]."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB uint8 (H, W, 3) image, got {rgb.dtype} {rgb.shape}")
    if target_width % patch:
        raise ValueError(f"image_width {target_width} is not a multiple of the patch size {patch}")
    (h, w), resized_h = processed_size(rgb.shape[0], rgb.shape[1], target_width, patch)
    img = Image.fromarray(rgb).resize((w, resized_h), Image.Resampling.BICUBIC)
    if resized_h > h:
        top = (resized_h - h) // 2
        img = img.crop((0, top, w, top + h))
    return torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0).permute(2, 0, 1).contiguous()
