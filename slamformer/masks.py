"""Inter-frame attention masks of the three SLAM-Former modes, from per-token frame ids.

Only the decoder's global blocks are masked. With query frame q and key frame k:
- causal (frontend): q may not see k iff q < k and k > 1 (frames 0 and 1 see each other);
- mixed (frontend + backend cache), split m = N // 2: frames [0, m) are map tokens that see
  only [0, m); frames [m, N) see all of [0, m) and are strictly causal among themselves;
- full (backend): no mask.

One predicate (`allowed`) defines each mode. Three executors consume it and must agree:
- "dense": a boolean (L, L) mask for SDPA, the plain reference path used by tests;
- "flex":  FlexAttention with a BlockMask built from the same predicate (GPU default), so
           fully masked tiles are skipped and no dense mask exists;
- "blocks": frame-block SDPA. In every mode a query frame sees one contiguous range of key
           frames, so attention splits into a few unmasked SDPA calls over key prefixes
           (`key_ranges`), again with no dense mask (CPU default).
Imports only torch.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

Mode = Literal["causal", "mixed", "full"]
Impl = Literal["dense", "flex", "blocks"]
MODES = ("causal", "mixed", "full")
IMPLS = ("dense", "flex", "blocks")


def allowed(mode: str, q_frame: torch.Tensor, k_frame: torch.Tensor, split: int) -> torch.Tensor:
    """Boolean: may a query in frame q_frame attend to a key in frame k_frame (broadcasting)."""
    if mode == "causal":
        return ~((q_frame < k_frame) & (k_frame > 1))
    if mode == "mixed":
        return torch.where(q_frame < split, k_frame < split, k_frame <= q_frame)
    if mode == "full":
        return torch.ones_like(q_frame < k_frame)
    raise ValueError(f"unknown attention mode {mode!r}; expected one of {MODES}")


def key_ranges(mode: str, num_frames: int, split: int) -> list[tuple[int, int, int, int]]:
    """Frame-block decomposition: (q_lo, q_hi, k_lo, k_hi) groups, query frames [q_lo, q_hi)
    attending to key frames [k_lo, k_hi) unmasked. Groups cover every query frame once."""
    N = num_frames
    if mode == "full":
        return [(0, N, 0, N)]
    if mode == "causal":
        head = min(2, N)
        return [(0, head, 0, head)] + [(q, q + 1, 0, q + 1) for q in range(head, N)]
    if mode == "mixed":
        groups = [(0, split, 0, split)] if split > 0 else []
        return groups + [(q, q + 1, 0, q + 1) for q in range(split, N)]
    raise ValueError(f"unknown attention mode {mode!r}; expected one of {MODES}")


_compiled_flex = None


def _flex_attention():
    """FlexAttention compiled once on accelerators; eager (unfused, reference) on CPU."""
    global _compiled_flex
    from torch.nn.attention.flex_attention import flex_attention
    if _compiled_flex is None:
        _compiled_flex = torch.compile(flex_attention)
    return flex_attention, _compiled_flex


@dataclass
class FrameMask:
    """The mask of one forward pass: built once, shared by all global blocks."""
    mode: str
    num_frames: int
    tokens_per_frame: int
    split: int = 0
    impl: str = "blocks"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown attention mode {self.mode!r}; expected one of {MODES}")
        if self.impl not in IMPLS:
            raise ValueError(f"unknown attention implementation {self.impl!r}; expected one of {IMPLS}")
        self._block_mask = None
        self._dense = None

    @property
    def num_tokens(self) -> int:
        return self.num_frames * self.tokens_per_frame

    def frame_ids(self, device=None) -> torch.Tensor:
        return torch.arange(self.num_tokens, device=device) // self.tokens_per_frame

    def dense(self, device=None) -> torch.Tensor:
        """(L, L) boolean mask, True = may attend. Reference path only; built once per pass."""
        if self._dense is None or self._dense.device != torch.device(device or "cpu"):
            f = self.frame_ids(device)
            self._dense = allowed(self.mode, f[:, None], f[None, :], self.split)
        return self._dense

    def flex_block_mask(self, device):
        if self._block_mask is None:
            from torch.nn.attention.flex_attention import create_block_mask
            P, mode, split = self.tokens_per_frame, self.mode, self.split

            def mask_mod(b, h, q_idx, kv_idx):
                return allowed(mode, q_idx // P, kv_idx // P, split)

            L = self.num_tokens
            # Compiled on accelerators so the (L, L) predicate grid is never materialised.
            self._block_mask = create_block_mask(mask_mod, None, None, L, L, device=device,
                                                 _compile=torch.device(device).type != "cpu")
        return self._block_mask

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """q, k, v (B, heads, L, D) over all N*P tokens, frame-major -> (B, heads, L, D)."""
        if self.mode == "full":
            return F.scaled_dot_product_attention(q, k, v)
        if self.impl == "dense":
            return F.scaled_dot_product_attention(q, k, v, attn_mask=self.dense(q.device))
        if self.impl == "flex" and not (q.device.type == "cpu" and torch.is_grad_enabled()
                                        and (q.requires_grad or k.requires_grad or v.requires_grad)):
            # (FlexAttention has no CPU backward: CPU training falls through to frame blocks,
            # which compute the same function.)
            eager, compiled = _flex_attention()
            fn = eager if q.device.type == "cpu" else compiled
            return fn(q, k, v, block_mask=self.flex_block_mask(q.device))
        P = self.tokens_per_frame
        outs = [F.scaled_dot_product_attention(q[:, :, q_lo * P:q_hi * P], k[:, :, k_lo * P:k_hi * P],
                                               v[:, :, k_lo * P:k_hi * P])
                for q_lo, q_hi, k_lo, k_hi in key_ranges(self.mode, self.num_frames, self.split)]
        return torch.cat(outs, dim=2)


def default_impl(device: torch.device | str) -> str:
    """FlexAttention where it is compiled and fused (CUDA), frame-block SDPA elsewhere."""
    return "flex" if torch.device(device).type == "cuda" else "blocks"


def resolve_impl(impl: str, device: torch.device | str) -> str:
    """The executor a configured `impl` means on `device` ("auto": `default_impl`)."""
    return default_impl(device) if impl == "auto" else impl
