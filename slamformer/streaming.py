"""Streaming (KV-cache) inference of SLAM-Former: the frontend and the backend.

The cache is an explicit `KVCache` value passed in and returned; nothing is stored on the
model. Per global decoder block it holds the keys (after q/k-norm and RoPE) and values of all
cached keyframes, frame-major, which is exactly what a new frame's global attention reads.

- `Frontend.init(images)`: the first keyframes (1 or 2) processed jointly (frames 0 and 1 see
  each other, as in the causal mask); returns their outputs and the cache.
- `Frontend.step(images, cache)`: one new keyframe attends to cache + itself; its K/V are
  appended. Init followed by steps equals the batched `causal` pass.
- `Backend(map_tokens, image_size)`: all keyframes' map tokens (block -2 halves) refined with
  full attention (= batched `full`); its K/V replace the frontend cache, after which steps
  equal the batched `mixed` pass with those map tokens as the first half. As in the published
  code, each backend pass starts again from the frontend's map tokens (backend outputs are
  not fed back as map tokens).

Why (b) holds: in the mixed mask the first N//2 frames see only each other, so their K/V in
every global block are those of a full-attention pass over them alone, i.e. the backend's; the
second half attends to all of them and causally to itself, which is what successive frontend
steps on that cache do. Frame blocks and heads are per frame, so they agree trivially.
Imports only torch and the model modules; never `datagen` or `training`.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from slamformer.model import SLAMFormer


@dataclass(frozen=True)
class KVCache:
    keys: tuple[torch.Tensor, ...]      # per global block: (B, heads, L, head_dim)
    values: tuple[torch.Tensor, ...]    # per global block: (B, heads, L, head_dim)
    frame_tokens: tuple[int, ...]       # tokens cached per keyframe, in frame order (sum = L)
    image_size: tuple[int, int]

    @property
    def num_frames(self) -> int:
        return len(self.frame_tokens)

    @property
    def num_tokens(self) -> int:
        return sum(self.frame_tokens)

    @classmethod
    def from_kv(cls, kv: list, num_frames: int, tokens_per_frame: int, image_size) -> "KVCache":
        return cls(tuple(k for k, _ in kv), tuple(v for _, v in kv),
                   (tokens_per_frame,) * num_frames, tuple(image_size))

    def as_past(self) -> list:
        return list(zip(self.keys, self.values))

    def append(self, kv: list, num_frames: int, tokens_per_frame: int) -> "KVCache":
        if len(kv) != len(self.keys):
            raise ValueError(f"cache has {len(self.keys)} global blocks, got {len(kv)}")
        return KVCache(tuple(torch.cat([k0, k], dim=2) for k0, (k, _) in zip(self.keys, kv)),
                       tuple(torch.cat([v0, v], dim=2) for v0, (_, v) in zip(self.values, kv)),
                       self.frame_tokens + (tokens_per_frame,) * num_frames, self.image_size)

    def select_tokens(self, index: torch.Tensor) -> "KVCache":
        """Keep only the cached tokens at `index` (sorted positions in [0, L)), e.g. after
        KV pruning; queries are unaffected, only what later frames can attend to shrinks."""
        index = index.to(self.keys[0].device).long()
        frame_of = torch.repeat_interleave(torch.arange(self.num_frames, device=index.device),
                                           torch.tensor(self.frame_tokens, device=index.device))
        counts = torch.bincount(frame_of[index], minlength=self.num_frames).tolist()
        return KVCache(tuple(k.index_select(2, index) for k in self.keys),
                       tuple(v.index_select(2, index) for v in self.values),
                       tuple(counts), self.image_size)


def _as_frames(images: torch.Tensor) -> torch.Tensor:
    return images[:, None] if images.dim() == 4 else images


def _decode_cached(model: SLAMFormer, tokens: torch.Tensor, image_size, past: list | None) -> tuple[dict, list]:
    """Cached decoder pass and heads on tokens (B, n, P, C): (outputs incl. map_tokens, the
    n frames' [(k, v)] per global block)."""
    map_tokens, kv = model.decoder.forward_cached(tokens, model.rope_tables(image_size, tokens.device), past)
    out = model.predict(map_tokens, image_size)
    out["map_tokens"] = map_tokens
    return out, kv


class Frontend:
    """Incremental tracking and mapping against a KV cache. Holds only the model."""

    def __init__(self, model: SLAMFormer) -> None:
        self.model = model

    def init(self, images: torch.Tensor) -> tuple[dict, KVCache]:
        """images (B, n, 3, H, W) with n in {1, 2}: the initialisation keyframes, jointly."""
        images = _as_frames(images)
        if images.shape[1] not in (1, 2):
            raise ValueError(f"the frontend initialises from 1 or 2 keyframes, got {images.shape[1]}")
        m = self.model
        image_size = tuple(images.shape[-2:])
        tokens = m.embed_images(images)
        out, kv = _decode_cached(m, tokens, image_size, None)
        return out, KVCache.from_kv(kv, images.shape[1], tokens.shape[2], image_size)

    def step(self, images: torch.Tensor, cache: KVCache) -> tuple[dict, KVCache]:
        """One new keyframe, images (B, 3, H, W) or (B, 1, 3, H, W); returns (outputs, new cache)."""
        images = _as_frames(images)
        if images.shape[1] != 1:
            raise ValueError(f"the frontend takes one keyframe per step, got {images.shape[1]}")
        image_size = tuple(images.shape[-2:])
        if image_size != cache.image_size:
            raise ValueError(f"image size {image_size} differs from the cache's {cache.image_size}")
        tokens = self.model.embed_images(images)
        out, kv = _decode_cached(self.model, tokens, image_size, cache.as_past())
        return out, cache.append(kv, 1, tokens.shape[2])


class Backend:
    """Global refinement of all keyframes' map tokens with full attention."""

    def __init__(self, model: SLAMFormer) -> None:
        self.model = model

    def __call__(self, map_tokens: torch.Tensor, image_size: tuple[int, int]) -> tuple[dict, KVCache]:
        """map_tokens (B, n, P, 2C) (frontend outputs; only the block -2 half is read) ->
        (refined outputs incl. map_tokens, the cache that replaces the frontend's)."""
        m = self.model
        m._check_image_size(*image_size)
        m._check_map_tokens(map_tokens, image_size, 1)
        out, kv = _decode_cached(m, map_tokens[..., : m.config.dim], image_size, None)
        return out, KVCache.from_kv(kv, map_tokens.shape[1], map_tokens.shape[2], image_size)
