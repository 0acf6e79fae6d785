"""Multi-head self-attention with optional per-head q/k LayerNorm and 2D RoPE.

`forward_cached` is the streaming form: the new tokens' queries attend to cached keys/values
plus their own, and their own are returned for the cache, after q/k-norm and RoPE (exactly
what attention consumes).
The masked variants (dense reference, FlexAttention, frame-block SDPA) live in
`slamformer.masks`; this module only calls `FrameMask.attend`.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from slamformer.layers.rope import RotaryEmbedding2D

if TYPE_CHECKING:
    from slamformer.masks import FrameMask

scaled_dot_product_attention = F.scaled_dot_product_attention


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, qk_norm: bool = False,
                 qk_norm_eps: float = 1e-5) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=qk_norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=qk_norm_eps) if qk_norm else nn.Identity()

    def project_qkv(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None = None):
        """x (B, L, C) -> q, k, v each (B, heads, L, head_dim); q/k normed and rotated."""
        B, L, C = x.shape
        qkv = self.qkv(x).view(B, L, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype)
        if rope is not None:
            q = RotaryEmbedding2D.rotate(q, *rope)
            k = RotaryEmbedding2D.rotate(k, *rope)
        return q, k, v

    def output(self, o: torch.Tensor) -> torch.Tensor:
        """o (B, heads, L, head_dim) -> (B, L, C) through the output projection."""
        B, _, L, _ = o.shape
        return self.proj(o.transpose(1, 2).reshape(B, L, self.num_heads * self.head_dim))

    def forward(self, x: torch.Tensor, rope=None, mask: "FrameMask | None" = None) -> torch.Tensor:
        q, k, v = self.project_qkv(x, rope)
        o = scaled_dot_product_attention(q, k, v) if mask is None else mask.attend(q, k, v)
        return self.output(o)

    def forward_cached(self, x: torch.Tensor, rope, past_k: torch.Tensor | None, past_v: torch.Tensor | None):
        """x (B, L_new, C); past_k/v (B, heads, L_past, head_dim) or None -> (out (B, L_new, C),
        k_new, v_new): x's own keys and values, to be appended to the cache by the caller."""
        q, k, v = self.project_qkv(x, rope)
        keys = k if past_k is None else torch.cat([past_k.to(k.dtype), k], dim=2)
        values = v if past_v is None else torch.cat([past_v.to(v.dtype), v], dim=2)
        return self.output(scaled_dot_product_attention(q, keys, values)), k, v
