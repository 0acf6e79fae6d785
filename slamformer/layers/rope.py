"""2D rotary position embedding (RoPE) for frame tokens, as in the published Pi3 / SLAM-Former.

Each head's channels are split in two halves: the first half rotates with the token's row y,
the second with its column x. Inside a half the pairing is "rotate half" (channel i with
i + d/2). Patch positions start at 1; the special (register) tokens sit at (0, 0), where the
rotation is the identity.

The cos/sin tables are computed in float32 from the integer positions (no data-dependent
table size), and the rotation itself runs in float32 so bf16 autocast cannot degrade it.
"""
from __future__ import annotations

import torch
from torch import nn


def patch_positions(grid_h: int, grid_w: int, num_special: int, device=None) -> torch.Tensor:
    """(num_special + grid_h*grid_w, 2) integer (y, x) positions of one frame's tokens."""
    ys = torch.arange(1, grid_h + 1, device=device)
    xs = torch.arange(1, grid_w + 1, device=device)
    yx = torch.cartesian_prod(ys, xs)  # row-major, like the patch-embed token order
    special = torch.zeros(num_special, 2, dtype=yx.dtype, device=device)
    return torch.cat([special, yx], dim=0)


class RotaryEmbedding2D(nn.Module):
    """Holds no parameters; `tables(pos)` gives (cos, sin), `rotate(x, cos, sin)` applies them."""

    def __init__(self, head_dim: int, base: float = 100.0) -> None:
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"2D RoPE needs a head dim divisible by 4, got {head_dim}")
        self.head_dim = head_dim
        self.base = float(base)

    def tables(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pos (P, 2) integer (y, x) -> cos, sin of shape (P, head_dim), float32."""
        quarter = self.head_dim // 4
        exponents = torch.arange(0, 2 * quarter, 2, device=pos.device).float() / (2 * quarter)
        inv_freq = 1.0 / (self.base ** exponents)  # (head_dim/4,)
        angles = pos.float()[..., None] * inv_freq  # (P, 2, head_dim/4)
        angles = torch.cat([angles, angles], dim=-1).flatten(-2)  # (P, head_dim): [y | x]
        return angles.cos(), angles.sin()

    @staticmethod
    def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        """x (B, H, n*P, D) with n frames of P tokens each; cos/sin (P, D). Returns x's dtype."""
        B, H, L, D = x.shape
        P = cos.shape[0]
        xf = x.float().view(B, H, L // P, P, D)
        halves = xf.unflatten(-1, (2, 2, D // 4))  # [half (y|x)][part][freq]
        rotated = torch.stack([-halves[..., 1, :], halves[..., 0, :]], dim=-2).flatten(-3)
        out = xf * cos + rotated * sin
        return out.view(B, H, L, D).to(x.dtype)
