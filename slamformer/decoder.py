"""The decoder ("backbone f"): blocks alternating frame attention (even) and global attention
(odd), whose last frame block and last global block are concatenated into the map tokens.

`Decoder` is an `nn.ModuleList` so its state-dict keys are `decoder.<i>.*` as published.
Two entry points:
- `forward(tokens, rope, mask)`: the batched pass over all N frames of a sequence, global
  blocks masked by a `FrameMask` (causal / mixed / full);
- `forward_cached(tokens, rope, past)`: the streaming pass over n new frames whose global
  blocks attend to per-block cached keys/values plus their own (no mask inside the n frames,
  so n = 2 is the initialisation pair and n = all keyframes is the backend). It returns the
  new frames' keys/values per global block; the caller owns the cache.
Imports only torch.
"""
from __future__ import annotations

import torch
from torch import nn

from slamformer.layers import Block, maybe_checkpoint
from slamformer.masks import FrameMask


class Decoder(nn.ModuleList):
    def __init__(self, dim: int, depth: int, num_heads: int, mlp_ratio: float = 4.0,
                 init_values: float = 0.01) -> None:
        if depth < 2 or depth % 2:
            raise ValueError(f"decoder depth must be even and >= 2 (frame/global pairs), got {depth}")
        super().__init__([
            Block(dim, num_heads, mlp_ratio, qkv_bias=True, qk_norm=True, init_values=init_values)
            for _ in range(depth)
        ])
        self.dim = dim
        self.grad_checkpointing = False

    @property
    def num_global_blocks(self) -> int:
        return len(self) // 2

    def pairs(self):
        """(frame block, global block) pairs, in order."""
        blocks = list(self)  # (slicing a ModuleList would construct another Decoder)
        return zip(blocks[0::2], blocks[1::2])

    def forward(self, tokens: torch.Tensor, rope, mask: FrameMask | None) -> torch.Tensor:
        """tokens (B, N, P, C) -> map tokens (B, N, P, 2C)."""
        B, N, P, C = tokens.shape
        x = tokens
        for frame_blk, global_blk in self.pairs():
            frame_out = maybe_checkpoint(frame_blk, x.reshape(B * N, P, C), rope, enabled=self.grad_checkpointing)
            x = maybe_checkpoint(global_blk, frame_out.reshape(B, N * P, C), rope, mask, enabled=self.grad_checkpointing)
        return torch.cat([frame_out.reshape(B, N, P, C), x.reshape(B, N, P, C)], dim=-1)

    def forward_cached(self, tokens: torch.Tensor, rope, past: list | None):
        """tokens (B, n, P, C); past: per global block (k, v) of shape (B, heads, L, D), or None.

        Returns (map tokens (B, n, P, 2C), [(k_new, v_new)] per global block)."""
        B, n, P, C = tokens.shape
        x = tokens
        new_kv = []
        for j, (frame_blk, global_blk) in enumerate(self.pairs()):
            frame_out = frame_blk(x.reshape(B * n, P, C), rope)
            past_k, past_v = past[j] if past is not None else (None, None)
            x, k, v = global_blk.forward_cached(frame_out.reshape(B, n * P, C), rope, past_k, past_v)
            new_kv.append((k, v))
        return torch.cat([frame_out.reshape(B, n, P, C), x.reshape(B, n, P, C)], dim=-1), new_kv
