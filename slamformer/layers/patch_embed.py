"""Patch embedding: a stride-p convolution turning (B, 3, H, W) into (B, H/p * W/p, dim) tokens."""
from __future__ import annotations

import torch
from torch import nn


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, in_chans: int, dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Row-major (y, x) token order, matching the RoPE position grid.
        return self.proj(x).flatten(2).transpose(1, 2)
