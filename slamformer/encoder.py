"""DINOv2 ViT image encoder with register tokens (the published SLAM-Former / Pi3 encoder).

Token order: patch-embed, prepend cls, add the position embedding (cls entry + the patch
table resized to the input grid), then insert the registers after cls. The patch table is
resized by output size (bicubic, antialias, in float32) unless the grid equals the table's
own square grid, where it is used unchanged. Output: final-LayerNorm patch tokens only.
No `mask_token` (the published model deletes it). Imports only torch.
"""
from __future__ import annotations


import torch
import torch.nn.functional as F
from torch import nn

from slamformer.layers import Block, PatchEmbed, maybe_checkpoint


class DinoVisionTransformer(nn.Module):
    def __init__(self, patch_size: int = 14, dim: int = 1024, depth: int = 24, num_heads: int = 16,
                 mlp_ratio: float = 4.0, num_register_tokens: int = 4, pos_grid: int = 37,
                 init_values: float = 1.0) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.dim = dim
        self.pos_grid = pos_grid
        self.num_register_tokens = num_register_tokens
        # Parameter registration order matches the published state dict.
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, pos_grid * pos_grid + 1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, dim))
        self.patch_embed = PatchEmbed(patch_size, 3, dim)
        self.blocks = nn.ModuleList([
            Block(dim, num_heads, mlp_ratio, qkv_bias=True, init_values=init_values) for _ in range(depth)
        ])
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.grad_checkpointing = False
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)

    def position_embedding(self, grid_h: int, grid_w: int, dtype: torch.dtype) -> torch.Tensor:
        """(1, 1 + grid_h*grid_w, dim): cls entry + patch table resized to the grid."""
        if grid_h == self.pos_grid and grid_w == self.pos_grid:
            return self.pos_embed.to(dtype)
        table = self.pos_embed.float()
        M = self.pos_grid
        patch = table[:, 1:].reshape(1, M, M, self.dim).permute(0, 3, 1, 2)
        patch = F.interpolate(patch, size=(grid_h, grid_w), mode="bicubic", antialias=True)
        patch = patch.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, self.dim)
        return torch.cat([table[:, :1], patch], dim=1).to(dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W), already ImageNet-normalised -> patch tokens (B, h*w, dim)."""
        B, _, H, W = images.shape
        x = self.patch_embed(images)
        x = torch.cat([self.cls_token.expand(B, -1, -1).to(x.dtype), x], dim=1)
        x = x + self.position_embedding(H // self.patch_size, W // self.patch_size, x.dtype)
        x = torch.cat([x[:, :1], self.register_tokens.expand(B, -1, -1).to(x.dtype), x[:, 1:]], dim=1)
        for blk in self.blocks:
            x = maybe_checkpoint(blk, x, enabled=self.grad_checkpointing)
        x = self.norm(x)
        return x[:, 1 + self.num_register_tokens:]
