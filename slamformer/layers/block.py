"""Pre-norm transformer block: x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x)).

Used by the encoder (LayerScale, no RoPE), the decoder (LayerScale 0.01, q/k-norm, RoPE) and
the head decoders (no LayerScale, RoPE). `forward_cached` is the streaming form of a global
block: queries of the new frames attend to cached keys/values plus their own.
"""
from __future__ import annotations

import torch
from torch import nn

from slamformer.layers.attention import Attention
from slamformer.layers.layer_scale import LayerScale
from slamformer.layers.mlp import Mlp


def maybe_checkpoint(fn, *args, enabled: bool):
    """fn(*args), recomputed in backward instead of storing activations when `enabled` and
    gradients are on (the grad-checkpointing switch of the encoder, decoder and heads)."""
    if enabled and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, qkv_bias: bool = True,
                 qk_norm: bool = False, init_values: float | None = None, norm_eps: float = 1e-6) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, init_values) if init_values is not None else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values) if init_values is not None else nn.Identity()

    def forward(self, x: torch.Tensor, rope=None, mask=None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope, mask))
        return x + self.ls2(self.mlp(self.norm2(x)))

    def forward_cached(self, x: torch.Tensor, rope, past_k: torch.Tensor | None,
                       past_v: torch.Tensor | None):
        """x (B, L_new, C); past_k/v (B, heads, L_past, head_dim) or None.

        Returns (x_out, k_new, v_new) where k_new/v_new are this call's own keys and values
        (after q/k-norm and RoPE), to be appended to the cache by the caller.
        """
        o, k, v = self.attn.forward_cached(self.norm1(x), rope, past_k, past_v)
        x = x + self.ls1(o)
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x, k, v
