"""Shared helpers for the model tests: a tiny SLAMFormer whose random weights actually mix
frames (LayerScale 1 instead of 0.01, visible registers), so mask mistakes show up far above
the 1e-5 equivalence tolerance."""
from __future__ import annotations

import torch

from slamformer.model import SLAMFormer

IMAGE_SIZE = (28, 42)  # 2 x 3 patches of 14 px
TOL = dict(atol=1e-5, rtol=1e-5)
OUTPUT_KEYS = ("local_points", "conf", "camera_poses", "points", "map_tokens")


def active_tiny(seed: int = 0, **overrides) -> SLAMFormer:
    torch.manual_seed(seed)
    model = SLAMFormer("tiny", **overrides).eval()
    with torch.no_grad():
        for module in model.modules():
            if hasattr(module, "gamma"):
                module.gamma.fill_(1.0)
        model.register_token.normal_(std=1.0)
    return model


def images(n: int, seed: int = 1, batch: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, n, 3, *IMAGE_SIZE, generator=g)


def max_abs_diff(a: dict, b: dict, keys=OUTPUT_KEYS) -> float:
    return max((a[k] - b[k]).abs().max().item() for k in keys)


def assert_outputs_close(got: dict, ref: dict, keys=OUTPUT_KEYS) -> None:
    for k in keys:
        torch.testing.assert_close(got[k], ref[k], **TOL, msg=lambda m, k=k: f"{k}: {m}")
